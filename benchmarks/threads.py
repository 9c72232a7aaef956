"""Batched step at B = 1024 (paper, N = 3) on 1 and 2 numba threads in one steady loop, beside the
machine's own ceiling.

``python -m benchmarks.threads`` prints the median agent-steps/s of 9 runs of 0.3 s per thread
count, taken in turns (1, 2, 1, 2, ...), and the median of the 9 rounds' ratios (the two runs of
a round follow each other, so the machine's load drifts less between them), how many rounds
reached the targets (1.7x one thread and 8 M agent-steps/s on two) with each round's figures,
then the fastest run of each count and their ratio. Then the same for a peer measured in the
same run: a parallel region of pure arithmetic, one per call like the step's, sized to take as
long as one step on one thread, with ~60 us of Python between calls as between steps. The peer
shares nothing between its threads, so its ratio is what this machine gives two threads now, in
one region per call: the ceiling for the step's (a shared VM's second core is often worth less
than a whole one). A second peer does the same with a sine and a cosine per term instead (libm's
``sincos``, the step's largest single cost): on a shared VM its scaling can differ from the
square roots'. Then what an empty region costs on 2 threads with that Python between calls:
whether a thread has to be woken at every call. Last, the step's own bound: one thread's step
time as a fixed part plus a part per environment (a line through B = 64 to 4096), and the
speed-up two threads would give at B = 1024 if they shared the second part perfectly and nothing
else. Run it under ``OMP_WAIT_POLICY=passive`` or ``NUMBA_THREADING_LAYER=workqueue`` to compare
numba's ways of waiting (README, Limits).
"""

import math
import time

import numba
import numpy as np

import formation_env

B, RUNS, SECONDS, GAP = 1024, 9, 0.3, 60e-6
TARGET_RATIO, TARGET_RATE = 1.7, 8e6  # the 2-thread targets at B = 1024 (README, Limits)
FIT_SIZES = (64, 256, 1024, 4096)  # the batch sizes of _one_thread_fit


@numba.njit(parallel=True, nogil=True)
def _arithmetic(out, work):
    """``out.shape[0]`` chunks of ``work`` square roots each, one chunk per prange iteration."""
    for c in numba.prange(out.shape[0]):
        total = 0.0
        for k in range(work):
            total += np.sqrt(k + out[c])
        out[c] = total * 1e-300


@numba.njit(parallel=True, nogil=True)
def _trigonometry(out, work):
    """The same with a sine and a cosine per term: one call of libm's ``sincos``, as the step
    makes for each heading (its largest single cost)."""
    for c in numba.prange(out.shape[0]):
        total = 0.0
        for k in range(work):
            x = k * 1e-3 + out[c]
            total += math.sin(x) + math.cos(x)
        out[c] = total * 1e-300


def _rate(call, seconds):
    """Calls/s of ``call`` over a run of about ``seconds``, after one untimed call."""
    call()
    start, calls = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        call()
        calls += 1
    return calls / (time.perf_counter() - start)


def _rates(call, counts=(1, 2), rounds=None):
    """``({threads: median calls/s}, median ratio, {threads: fastest run's calls/s})`` of
    ``RUNS`` rounds, each a run of ``SECONDS`` per thread count in turn, after a warm-up; the
    ratio is the last count's over the first's in each round (a round's runs follow each
    other: the machine's load drifts less between them than between two blocks of runs).
    ``rounds``: a list that gets each round's ``{threads: calls/s}``."""
    for threads in counts:
        numba.set_num_threads(threads)
        for _ in range(50):  # compile, start the threads
            call()
    runs = {t: [] for t in counts}
    for _ in range(RUNS):
        for threads in counts:
            numba.set_num_threads(threads)
            runs[threads].append(_rate(call, SECONDS))
        if rounds is not None:
            rounds.append({t: r[-1] for t, r in runs.items()})
    ratios = np.array(runs[counts[-1]]) / np.array(runs[counts[0]])
    return ({t: float(np.median(r)) for t, r in runs.items()}, float(np.median(ratios)),
            {t: max(r) for t, r in runs.items()})


def main():
    venv = formation_env.BatchedFormationEnv("paper", num_envs=B)
    venv.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (B, venv.num_robots, 2)).astype(np.float32)
    rounds, agents = [], B * venv.num_robots
    steps, ratio, fastest = _rates(lambda: venv.step(actions), rounds=rounds)
    for t in (1, 2):
        print(f"{t} thread(s): {steps[t] * agents / 1e6:.2f} M agent-steps/s")
    print(f"2 threads / 1 thread: {ratio:.2f}")
    met = sum(r[2] >= TARGET_RATIO * r[1] and r[2] * agents >= TARGET_RATE for r in rounds)
    print(f"rounds at the target ({TARGET_RATIO}x one thread and {TARGET_RATE / 1e6:g} M "
          f"agent-steps/s on 2 threads): {met} of {len(rounds)}; each round's 2-thread "
          f"M agent-steps/s and ratio: " + ", ".join(
              f"{r[2] * agents / 1e6:.1f} {r[2] / r[1]:.2f}x" for r in rounds))
    # the fastest run of each count (timeit's estimator: the noise only ever slows a run)
    print(f"fastest runs: {fastest[1] * agents / 1e6:.2f} and "
          f"{fastest[2] * agents / 1e6:.2f} M agent-steps/s, "
          f"2 threads / 1 thread: {fastest[2] / fastest[1]:.2f}")

    for kernel, name in ((_arithmetic, "arithmetic"), (_trigonometry, "sin/cos")):
        calls, ceiling, fastest, peer = _peer(kernel, 1.0 / steps[1])
        print(f"peer ({name}, {1e6 / calls[1]:.0f} us a call on 1 thread): 2 threads / 1 thread: "
              f"{ceiling:.2f} (fastest runs: {fastest[2] / fastest[1]:.2f}); the step's ratio / "
              f"the peer's: {ratio / ceiling:.2f}")
    empty = _rates(_peer(_arithmetic, GAP)[3], (2,))[0][2]  # (a median)
    region = 1.0 / empty - GAP
    print(f"an empty region on 2 threads, the same Python between calls: "
          f"{region * 1e6:.1f} us a call")
    fixed, per_env = _one_thread_fit()
    whole = fixed + per_env * B
    print(f"one thread, a step = {fixed * 1e6:.0f} us + {per_env * 1e9:.0f} ns per environment "
          f"(fastest runs, B = {', '.join(map(str, FIT_SIZES))}): at B = {B} two threads can "
          f"give at most {whole / (fixed + region + per_env * B / 2):.2f}x (the fixed part and "
          f"an empty region on one thread, the rest shared)")


def _one_thread_fit(rounds=5, seconds=0.2):
    """``(fixed, per_env)`` seconds of a step on one thread, a straight line fitted to the
    fastest of ``rounds`` runs at each of ``FIT_SIZES`` (taken in turns): the fixed part runs
    on one thread at any thread count, the per-environment part is what threads share (all of
    it but the compiled step's two short serial passes over the batch, so the bound is a
    little high)."""
    numba.set_num_threads(1)
    steps = []
    for size in FIT_SIZES:
        venv = formation_env.BatchedFormationEnv("paper", num_envs=size)
        venv.reset(seed=0)
        actions = np.random.default_rng(0).uniform(-1, 1, (size, venv.num_robots, 2))
        actions = actions.astype(np.float32)
        steps.append(lambda venv=venv, actions=actions: venv.step(actions))
    fastest = [math.inf] * len(steps)
    for _ in range(rounds):
        for k, step in enumerate(steps):
            fastest[k] = min(fastest[k], 1.0 / _rate(step, seconds))
    per_env, fixed = np.polyfit(FIT_SIZES, fastest, 1)
    return float(fixed), float(per_env)


def _peer(kernel, seconds):
    """``_rates`` of a peer, and the peer: ``kernel`` sized to take ``seconds`` a call on one
    thread with the Python between calls (``GAP``; an empty region when that is the whole
    time)."""
    out = np.zeros(numba.config.NUMBA_NUM_THREADS)  # one chunk per thread, as the step's
    numba.set_num_threads(1)
    kernel(out, 1)
    start = time.perf_counter()
    kernel(out, 100_000)
    per_term = (time.perf_counter() - start) / (100_000 * out.shape[0])
    work = max(0, int((seconds - GAP) / (per_term * out.shape[0])))

    def peer():
        kernel(out, work)
        until = time.perf_counter() + GAP
        while time.perf_counter() < until:  # the Python between two steps
            pass

    return (*_rates(peer), peer)


if __name__ == "__main__":
    main()
