"""Batched step at B = 1024 (paper, N = 3) on 1 and 2 numba threads in one steady loop, beside
the machine's own ceiling.

``python -m benchmarks.threads`` prints the median agent-steps/s of 9 runs of 0.3 s per thread
count, taken in turns (1, 2, 1, 2, ...), and the median of the 9 rounds' ratios (the two runs of
a round follow each other, so the machine's load drifts less between them), then the fastest run
of each count and their ratio. Then the same for a peer measured in the same run: a parallel
region of pure arithmetic, one per call like the step's, sized to take as long as one step on
one thread, with ~60 us of Python between calls as between steps. The peer shares nothing
between its threads, so its ratio is what this machine gives two threads now, in one region per
call: the ceiling for the step's (a shared VM's second core is often worth less than a whole
one). A second peer does the same with a sine and a cosine per term instead (libm's ``sincos``,
the step's largest single cost): on a shared VM its scaling can differ from the square roots'.
Last, what an empty region costs on 2 threads with that Python between calls: whether a thread
has to be woken at every call. Run it under ``OMP_WAIT_POLICY=passive`` or
``NUMBA_THREADING_LAYER=workqueue`` to compare numba's ways of waiting (README, Limits).
"""

import math
import time

import numba
import numpy as np

import formation_env

B, RUNS, SECONDS, GAP = 1024, 9, 0.3, 60e-6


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
    makes for each heading (about a third of its time on one thread)."""
    for c in numba.prange(out.shape[0]):
        total = 0.0
        for k in range(work):
            x = k * 1e-3 + out[c]
            total += math.sin(x) + math.cos(x)
        out[c] = total * 1e-300


def _rates(call, counts=(1, 2)):
    """``({threads: median calls/s}, median ratio, {threads: fastest run's calls/s})`` of
    ``RUNS`` rounds, each a run of ``SECONDS`` per thread count in turn, after a warm-up; the
    ratio is the last count's over the first's in each round (a round's runs follow each
    other: the machine's load drifts less between them than between two blocks of runs)."""
    for threads in counts:
        numba.set_num_threads(threads)
        for _ in range(50):  # compile, start the threads
            call()
    runs = {t: [] for t in counts}
    for _ in range(RUNS):
        for threads in counts:
            numba.set_num_threads(threads)
            call()
            start, calls = time.perf_counter(), 0
            while time.perf_counter() - start < SECONDS:
                call()
                calls += 1
            runs[threads].append(calls / (time.perf_counter() - start))
    ratios = np.array(runs[counts[-1]]) / np.array(runs[counts[0]])
    return ({t: float(np.median(r)) for t, r in runs.items()}, float(np.median(ratios)),
            {t: max(r) for t, r in runs.items()})


def main():
    venv = formation_env.BatchedFormationEnv("paper", num_envs=B)
    venv.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (B, venv.num_robots, 2)).astype(np.float32)
    steps, ratio, fastest = _rates(lambda: venv.step(actions))
    for t in (1, 2):
        print(f"{t} thread(s): {steps[t] * B * venv.num_robots / 1e6:.2f} M agent-steps/s")
    print(f"2 threads / 1 thread: {ratio:.2f}")
    # the fastest run of each count (timeit's estimator: the noise only ever slows a run)
    print(f"fastest runs: {fastest[1] * B * venv.num_robots / 1e6:.2f} and "
          f"{fastest[2] * B * venv.num_robots / 1e6:.2f} M agent-steps/s, "
          f"2 threads / 1 thread: {fastest[2] / fastest[1]:.2f}")

    for kernel, name in ((_arithmetic, "arithmetic"), (_trigonometry, "sin/cos")):
        calls, ceiling, fastest, peer = _peer(kernel, 1.0 / steps[1])
        print(f"peer ({name}, {1e6 / calls[1]:.0f} us a call on 1 thread): 2 threads / 1 thread: "
              f"{ceiling:.2f} (fastest runs: {fastest[2] / fastest[1]:.2f}); the step's ratio / "
              f"the peer's: {ratio / ceiling:.2f}")
    empty = _rates(_peer(_arithmetic, GAP)[3], (2,))[0][2]  # (a median)
    print(f"an empty region on 2 threads, the same Python between calls: "
          f"{1e6 / empty - GAP * 1e6:.1f} us a call")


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
