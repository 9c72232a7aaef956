"""Throughput of formation-env, side by side with MPE2 and VMAS measured in the same run.

Run ``python -m benchmarks.bench`` (about two minutes) to print the figures; ``--write-docs``
also rewrites ``docs/performance.md`` (``--out PATH`` writes the page elsewhere);
``--quick`` is a few-second smoke run for CI.  ``--json PATH`` also dumps the raw figures.

What is measured (every figure is the median of ``--repeats`` timed runs of ``--seconds`` each,
after a warm-up; random actions are pre-sampled in blocks, as in ``benchmarks/peers.py``):

* the PettingZoo ``ParallelEnv`` (paper scenario, N = 3): env-steps/s, dict actions in, resets
  included (random torques end an episode by a collision every ~150 steps);
* the raw batched env (:class:`formation_env.BatchedFormationEnv`, same-step autoreset) at
  B = 1, 64, 1024, 8192 (N = 3): agent-steps/s (= env-steps/s x N) and the peak of traced
  memory (``tracemalloc``) over a short separate run, with numba's default thread count (all
  cores) and, where the step runs in parallel, with one thread (``numba.set_num_threads``);
* scaling with the number of robots, N = 3, 10, 30, 100 at B = 64, on a scenario made on the fly
  (:func:`scaled_scenario`: a wedge on a straight 40 m path through three wide zones);
* the peers, when installed (the ``bench`` extra): MPE2 ``simple_spread`` (v4; v3 before
  mpe2 1.2; N = 3, continuous, parallel env) and VMAS ``navigation`` with DiffDrive dynamics
  (N = 3, CPU, 1 torch thread), and our ratios to them.

BLAS and torch are pinned to one thread (environment variables set before numpy is imported,
and threadpoolctl when available); the batched step's own threads are numba's, as the tables
say.  The machine is shared and noisy: compare medians and ratios from one run, not absolute
numbers across runs.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
             "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy is imported anywhere in this process

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

import formation_env  # noqa: E402
from benchmarks.peers import uniform_actions  # noqa: E402
from formation_env.core import formation, simulation  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "performance.md"
COMMAND = "python -m benchmarks.bench --write-docs"
BATCH_SIZES = (1, 64, 1024, 8192)
ROBOT_COUNTS = (3, 10, 30, 100)
SCALING_ENVS = 64
ACTION_BLOCK = 256  # steps of actions pre-sampled per numpy call (fewer for big batches)
NUMPY_COMPARED = ("parallel_env", "batched/1024", "scaling/100")  # also run with numpy
TARGETS = {"parallel_env": 10_000, "batched_B1024_N3": 5_000_000, "scaling_N100_B64": 1_000_000,
           "batched_B1024_N3_threads": 8_000_000, "threads_speedup_B1024": 1.7}


def default_threads() -> int:
    """The threads the numba backend steps a large batch with (numba's default: all cores)."""
    kernels = simulation.kernels
    return kernels.threads() if kernels is not None else 1


def set_threads(threads):
    if threads is not None and simulation.kernels is not None:
        simulation.kernels.numba.set_num_threads(threads)


def pin_threads():
    """One BLAS thread (threadpoolctl if installed) and one torch thread, if torch is loaded."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        limits = None
    else:
        limits = threadpool_limits(1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    return limits


def scaled_scenario(n: int, shape: str = "wedge"):
    """A valid scenario with ``n`` robots: the paper's robots' parameters, a ``shape`` formation
    on a straight 40 m path at 0.5 m/s, and three zones wide enough for the formation whose
    borders the formation's centre crosses at 10 m and 20 m (so leaders switch twice)."""
    tasks = ("survey", "sampling", "manipulation")
    offsets = formation.shape_offsets(shape, n)
    centre = float(offsets[:, 0].mean())  # the centre's x when the leader is at the origin
    wide = 10.0 * (1.0 + float(np.abs(offsets).max()))
    robots = [dict(name=f"robot_{i}", skills=[tasks[i % 3]]) for i in range(n)]
    # whole metres, so that x + width of one zone is exactly the next zone's x
    edges = [float(round(e)) for e in (centre - wide, centre + 10.0, centre + 20.0,
                                       centre + 40.0 + wide)]
    zones = [dict(name=name, x=edges[k], y=-wide, width=edges[k + 1] - edges[k],
                  height=2 * wide, task=tasks[k], shape=shape)
             for k, name in enumerate("ABC")]
    return formation_env.load_scenario(
        "paper", name=f"scaled_{shape}_{n}", robots=robots, zones=zones, initial_shape=shape,
        path=dict(type="line", start=[0.0, 0.0], heading=0.0, speed=0.5, length=40.0))


# --- timing ----------------------------------------------------------------------------------
#
# Every figure comes from a *runner*: a callable ``runner(seconds) -> rate`` built (and warmed up)
# once.  The runners are timed round-robin, one run of each per round, so that a slow patch of a
# shared machine hits every figure alike, and each figure is the median over the rounds.


def _timed(step, seconds):
    """Call ``step()`` for about ``seconds``; returns (calls, elapsed)."""
    calls, t0 = 0, time.perf_counter()
    end = t0 + seconds
    while True:
        step()
        calls += 1
        if time.perf_counter() >= end:
            return calls, time.perf_counter() - t0


def _runner(step, per_call, warmup, threads=None):
    """``threads``: numba's thread count for this figure, set before each timed run."""
    set_threads(threads)
    _timed(step, warmup)

    def runner(seconds):
        set_threads(threads)
        calls, elapsed = _timed(step, seconds)
        return per_call * calls / elapsed

    return runner


def parallel_env_runner(warmup, seed=0, stats=None, backend=None):
    """Env-steps/s of ``formation_env.parallel_env("paper")`` with random actions."""
    env = formation_env.parallel_env("paper", backend=backend)
    agents = env.possible_agents
    n = len(agents)
    rng = np.random.default_rng(seed)
    block = uniform_actions(rng, np.empty((ACTION_BLOCK, n, 2), dtype=np.float32))
    env.reset(seed=seed)
    state = {"i": 0} if stats is None else stats
    state.update(i=0, episodes=0, steps=0)

    def step():
        i = state["i"]
        if i == ACTION_BLOCK:
            uniform_actions(rng, block)
            i = 0
        row = block[i]
        state["i"] = i + 1
        env.step({agents[j]: row[j] for j in range(n)})
        state["steps"] += 1
        if not env.agents:
            env.reset()
            state["episodes"] += 1

    return _runner(step, 1, warmup)


def batched_runner(scenario, num_envs, warmup, seed=0, stats=None, backend=None, threads=None):
    """Agent-steps/s of ``BatchedFormationEnv`` with random actions, autoreset included, on
    ``threads`` of numba's threads (its current count if None)."""
    venv = formation_env.BatchedFormationEnv(scenario, num_envs, backend=backend)
    B, N = venv.num_envs, venv.num_robots
    rng = np.random.default_rng(seed)
    block_len = max(1, min(ACTION_BLOCK, (1 << 21) // (B * N * 2)))
    block = uniform_actions(rng, np.empty((block_len, B, N, 2), dtype=np.float32))
    venv.reset(seed=seed)
    state = {} if stats is None else stats
    state.update(i=0, ends=0, steps=0, num_envs=B, num_robots=N, obs_dim=venv.obs_dim)

    def step():
        i = state["i"]
        if i == block_len:
            uniform_actions(rng, block)
            i = 0
        state["i"] = i + 1
        _, _, term, trunc, _ = venv.step(block[i])
        state["ends"] += int(np.count_nonzero(term | trunc))
        state["steps"] += B

    return _runner(step, B * N, warmup, threads)


def batched_peak_memory(scenario, num_envs, steps=20, seed=0):
    """Peak traced memory [bytes] over ``steps`` batched steps (env construction included)."""
    tracemalloc.start()
    tracemalloc.reset_peak()
    base = tracemalloc.get_traced_memory()[0]
    venv = formation_env.BatchedFormationEnv(scenario, num_envs)
    venv.reset(seed=seed)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        venv.step(rng.uniform(-1.0, 1.0, (venv.num_envs, venv.num_robots, 2)))
    peak = tracemalloc.get_traced_memory()[1] - base
    tracemalloc.stop()
    return peak


def peer_runners(which=("mpe2", "vmas")):
    """Runners for MPE2 and VMAS from ``benchmarks.peers`` (each call warms up by itself)."""
    from benchmarks import peers

    available = peers.available()
    out = {}
    if "mpe2" in which and available["mpe2"]:
        out["mpe2_parallel_env_steps"] = peers.mpe2_parallel_env_steps_per_s
    if "vmas" in which and available["vmas"]:
        for b in (1, 64, 1024):
            out[f"vmas_B{b}_agent_steps"] = (
                lambda seconds, b=b: peers.vmas_agent_steps_per_s(b, seconds))
    return available, out


# --- the whole run ---------------------------------------------------------------------------


def run(quick=False, seconds=None, repeats=None, peers=None, batch_sizes=BATCH_SIZES,
        robot_counts=ROBOT_COUNTS):
    seconds = (0.05 if quick else 1.0) if seconds is None else seconds
    repeats = (1 if quick else 5) if repeats is None else repeats
    warmup = min(0.25, seconds)
    peers = (not quick) if peers is None else peers
    limits = pin_threads()
    threads = default_threads()
    res = dict(quick=quick, seconds=seconds, repeats=repeats, machine=machine(),
               threadpoolctl=limits is not None, threads=threads)
    runners, stats, memory = {}, {}, {}
    stats["parallel_env"] = {}
    runners["parallel_env"] = parallel_env_runner(warmup, stats=stats["parallel_env"])
    for b in batch_sizes:
        if quick and b > 1024:
            continue
        key = f"batched/{b}"
        stats[key] = {}
        runners[key] = batched_runner("paper", b, warmup, stats=stats[key], threads=threads)
        memory[key] = ("paper", b, 3 if quick else 20)
        if threads > 1 and b * 3 >= simulation.kernels.PARALLEL_MIN_ROBOTS:  # a parallel step
            runners[f"threads1/{b}"] = batched_runner("paper", b, warmup, threads=1)
    for n in robot_counts:
        if quick and n > 30:
            continue
        key = f"scaling/{n}"
        scenario = "paper" if n == 3 else scaled_scenario(n)
        stats[key] = {}
        runners[key] = batched_runner(scenario, SCALING_ENVS, warmup, stats=stats[key],
                                      threads=threads)
        memory[key] = (scenario, SCALING_ENVS, 3 if quick else 10)
    # the headline figures again with the numpy backend, when the default is numba's kernels
    compared = [k for k in (("parallel_env", "batched/64") if quick else NUMPY_COMPARED)
                if k in runners and simulation.choose_backend() == "numba"]
    for key in compared:
        if key == "parallel_env":
            runners["numpy/" + key] = parallel_env_runner(warmup, backend="numpy")
        else:
            group, size = key.split("/")
            scenario = "paper" if group == "batched" or size == "3" else scaled_scenario(int(size))
            envs = int(size) if group == "batched" else SCALING_ENVS
            runners["numpy/" + key] = batched_runner(scenario, envs, warmup, backend="numpy",
                                                     threads=threads)
    available = {}
    if peers:
        available, extra = peer_runners()
        pin_threads()  # torch is loaded now
        runners.update(extra)
    runs = {key: [] for key in runners}
    for _ in range(repeats):  # round-robin: one run of every figure per round
        for key, runner in runners.items():
            runs[key].append(runner(seconds if key in stats else max(seconds, 0.5)))

    def figure(key):
        fig = dict(rate=statistics.median(runs[key]), runs=runs[key])
        st = stats.get(key, {})
        if "episodes" in st:
            fig["episode_steps"] = st["steps"] / max(st["episodes"], 1)
        if "ends" in st:
            fig.update(episode_steps=st["steps"] / max(st["ends"], 1),
                       num_envs=st["num_envs"], num_robots=st["num_robots"],
                       obs_dim=st["obs_dim"])
        if key in memory:
            fig["peak_memory_bytes"] = batched_peak_memory(*memory[key])
        return fig

    res["parallel_env"] = figure("parallel_env")
    res["batched"] = {k.split("/")[1]: figure(k) for k in runs if k.startswith("batched/")}
    res["scaling"] = {k.split("/")[1]: figure(k) for k in runs if k.startswith("scaling/")}
    res["numpy_backend"] = {k[len("numpy/"):]: figure(k) for k in runs if k.startswith("numpy/")}
    res["one_thread"] = {k.split("/")[1]: figure(k) for k in runs if k.startswith("threads1/")}
    res["peers"] = {"available": available}
    res["peers"].update({k: figure(k) for k in runs if k.startswith(("mpe2", "vmas"))})
    res["ratios"] = ratios(res)
    return res


def ratios(res):
    out = {}
    p = res.get("peers", {})
    ours_pe = res["parallel_env"]["rate"]
    if "mpe2_parallel_env_steps" in p:
        out["parallel_env / MPE2 simple_spread parallel env"] = (
            ours_pe / p["mpe2_parallel_env_steps"]["rate"])
    if "vmas_B1_agent_steps" in p:
        out["parallel_env / VMAS navigation (1 env)"] = (
            ours_pe / (p["vmas_B1_agent_steps"]["rate"] / 3))
    for b in ("1", "64", "1024"):
        if f"vmas_B{b}_agent_steps" in p and b in res["batched"]:
            out[f"batched B={b} / VMAS B={b} (agent-steps)"] = (
                res["batched"][b]["rate"] / p[f"vmas_B{b}_agent_steps"]["rate"])
    return out


def machine():
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        cpu = platform.processor() or "unknown"
    kernels = simulation.kernels
    return dict(cpu=cpu, cores=os.cpu_count(), python=platform.python_version(),
                numpy=np.__version__, platform=platform.platform(),
                backend=simulation.choose_backend(),
                numba=None if kernels is None else kernels.numba.__version__,
                numba_threads=default_threads(), threading_layer=_threading_layer(),
                formation_env=formation_env.__version__, load_average=_load(),
                numpy_call_ns=numpy_call_ns())


def _threading_layer():
    """numba's threading layer (started by a small parallel step), or None."""
    kernels = simulation.kernels
    if kernels is None or default_threads() < 2:
        return None
    sim = simulation.Simulation("paper", -(-kernels.PARALLEL_MIN_ROBOTS // 3), backend="numba")
    sim.reset(seeds=[0] * sim.num_envs)
    sim.step(np.zeros((sim.num_envs, sim.num_robots, 2)))
    return kernels.numba.threading_layer()


def _load():
    try:
        return list(os.getloadavg())
    except OSError:  # not available on this platform
        return None


def numpy_call_ns(repeats=5, number=20000):
    """The time of one tiny numpy call (a 3-element multiply), best of ``repeats``: the unit
    that small-batch throughput is made of, and a gauge of how busy the machine is."""
    a, b = np.ones(3), np.ones(3)
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            np.multiply(a, b)
        best = min(best, time.perf_counter() - t0)
    return best / number * 1e9


# --- report ----------------------------------------------------------------------------------


def _parallel_min():
    """Robots (B x N) from which the numba backend steps a batch in parallel."""
    kernels = simulation.kernels
    return kernels.PARALLEL_MIN_ROBOTS if kernels is not None else math.inf


def _fmt_load(load):
    if load is None:
        return "n/a"
    return ", ".join(f"{x:.1f}" for x in load) + f" ({os.cpu_count()} cores)"


def _fmt(x):
    return f"{x:,.0f}"


def _mib(x):
    return f"{x / 2**20:,.1f}"


def report(res) -> str:
    m, threads = res["machine"], res["threads"]
    lines = ["# Performance", "",
             "Throughput of formation-env, side by side with MPE2 and VMAS measured in the same "
             "run; the batched env on one thread and on all cores (numba's threads).", "",
             f"Regenerate with `{COMMAND}` (from the repository root, with the `bench` extra "
             "for the peers); this page was written by that command.", "",
             "## Machine", "",
             f"- CPU: {m['cpu']} ({m['cores']} logical cores; BLAS and torch pinned to 1 thread)",
             f"- Python {m['python']}, numpy {m['numpy']}, numba {m['numba'] or 'not installed'},"
             f" formation-env {m['formation_env']}; backend `{m['backend']}`; numba threads:"
             f" {m['numba_threads']} (layer: {m['threading_layer'] or 'none started'})",
             f"- {m['platform']}",
             f"- medians of {res['repeats']} runs of {res['seconds']:g} s each, timed round-robin"
             + (" (--quick)" if res["quick"] else ""),
             f"- load average at the start: {_fmt_load(m['load_average'])}; one tiny numpy call "
             f"(3-element multiply): {m['numpy_call_ns']:.0f} ns", "",
             "The machine is shared and noisy (other jobs ran during this measurement): compare "
             "the ratios measured in one run rather than absolute figures across runs.", "",
             "## Our envs", "",
             "| what | figure | target |", "|---|---|---|"]
    pe = res["parallel_env"]
    lines.append(f"| ParallelEnv, paper scenario (N = 3), random actions, resets included "
                 f"| {_fmt(pe['rate'])} env-steps/s | {_fmt(TARGETS['parallel_env'])} |")
    b1024, one = res["batched"].get("1024"), res["one_thread"].get("1024")
    if one:
        lines.append(f"| BatchedFormationEnv, B = 1024, N = 3, 1 thread | {_fmt(one['rate'])} "
                     f"agent-steps/s | {_fmt(TARGETS['batched_B1024_N3'])} |")
    if b1024:
        lines.append(f"| BatchedFormationEnv, B = 1024, N = 3, {threads} thread(s) | "
                     f"{_fmt(b1024['rate'])} agent-steps/s | "
                     f"{_fmt(TARGETS['batched_B1024_N3_threads'])} (2 cores) |")
    if b1024 and one:
        lines.append(f"| {threads} threads / 1 thread, B = 1024, N = 3 (same run) | "
                     f"{b1024['rate'] / one['rate']:.2f} | "
                     f"{TARGETS['threads_speedup_B1024']} (2 threads) |")
    s100 = res["scaling"].get("100")
    if s100:
        lines.append(f"| BatchedFormationEnv, B = 64, N = 100, {threads} thread(s) | "
                     f"{_fmt(s100['rate'])} agent-steps/s | {_fmt(TARGETS['scaling_N100_B64'])} |")
    lines += ["", f"Random-action episodes of the ParallelEnv last {pe['episode_steps']:.0f} "
              "steps on average (a collision ends them).", "",
              "### Batched env, N = 3 (paper scenario)", "",
              "Threads: numba's, over the environments (batches of fewer than "
              f"{_parallel_min()} robots run on one).  Speed-up: over 1 thread, same run.", "",
              "| B | threads | agent-steps/s | env-steps/s | speed-up | peak traced memory [MiB] |",
              "|---|---|---|---|---|---|"]
    for b, fig in res["batched"].items():
        one = res["one_thread"].get(b)
        if one:
            lines.append(f"| {b} | 1 | {_fmt(one['rate'])} | {_fmt(one['rate'] / 3)} | 1.00 | "
                         f"{_mib(fig['peak_memory_bytes'])} |")
        used = threads if one else 1
        speedup = f"{fig['rate'] / one['rate']:.2f}" if one else "-"
        lines.append(f"| {b} | {used} | {_fmt(fig['rate'])} | {_fmt(fig['rate'] / 3)} | "
                     f"{speedup} | {_mib(fig['peak_memory_bytes'])} |")
    lines += ["", f"### Scaling with the number of robots, B = {SCALING_ENVS}", "",
              "Scenarios from `benchmarks.bench.scaled_scenario(N)` (a wedge on a straight 40 m "
              "path, zones sized for N robots; not the paper scenario).  The observation grows "
              "as 4 (N - 1), so the work per step grows as N^2.", "",
              "| N | obs dim | threads | agent-steps/s | env-steps/s | peak traced memory [MiB] |",
              "|---|---|---|---|---|---|"]
    for n, fig in res["scaling"].items():
        used = threads if SCALING_ENVS * int(n) >= _parallel_min() else 1
        lines.append(f"| {n} | {fig['obs_dim']} | {used} | {_fmt(fig['rate'])} | "
                     f"{_fmt(fig['rate'] / int(n))} | {_mib(fig['peak_memory_bytes'])} |")
    if res["numpy_backend"]:
        lines += ["", "### The numba backend against the numpy one, same run", "",
                  "The same envs with `backend=\"numpy\"` (the definition the kernels are "
                  "tested against bit for bit, `tests/test_kernels.py`).", "",
                  "| what | numba | numpy | ratio |", "|---|---|---|---|"]
        for key, fig in res["numpy_backend"].items():
            ours = _lookup(res, key)["rate"]
            lines.append(f"| {key} | {_fmt(ours)} | {_fmt(fig['rate'])} | "
                         f"{ours / fig['rate']:.1f} |")
    p = res["peers"]
    lines += ["", "## Peers, same run", ""]
    if len(p) <= 1:
        lines.append("Not measured (not installed, or `--quick`).")
    else:
        lines += ["| peer | figure |", "|---|---|"]
        if "mpe2_parallel_env_steps" in p:
            lines.append(f"| MPE2 `simple_spread` (v4), N = 3, continuous, parallel env | "
                         f"{_fmt(p['mpe2_parallel_env_steps']['rate'])} env-steps/s |")
        for b in (1, 64, 1024):
            key = f"vmas_B{b}_agent_steps"
            if key in p:
                lines.append(f"| VMAS `navigation` DiffDrive, N = 3, {b} env(s), CPU | "
                             f"{_fmt(p[key]['rate'])} agent-steps/s "
                             f"({_fmt(p[key]['rate'] / 3)} env-steps/s) |")
        lines += ["", "### Ratios (ours / peer)", "", "| ratio | value |", "|---|---|"]
        for k, v in res["ratios"].items():
            lines.append(f"| {k} | {v:.2f} |")
    lines += ["", NOTES]
    return "\n".join(lines) + "\n"


NOTES = """## Where the time goes, and what was done

A step is RK4 (four derivative evaluations), the zone tests, the references, the observations,
the measurements (pairwise distances, collisions, formation error), the rewards and the
autoresets.  Each formula is one per-element function (`robot.py`, `control.py`,
`formation.py`, `zones.py`, `measures.py`, marked `ops.elementwise`): the numpy backend calls it
on whole `(B, N)` arrays, where a step of a few robots is ~200 calls of ~0.5 us each and a large
batch many passes over memory (the numpy figures above).

The default backend is `backends/numba/step.py` (numba, the `fast` extra): `advance` is
`Simulation.step` (clip, disturbance, RK4 with friction, angle wrap, formation centres and zone
tests) and `evaluate` is `snapshot` + `observations` + `measurements` + `rewards`, each one
compiled loop over environments and robots that calls the very same per-element functions,
compiled.  The batched env calls `step` instead, both in one pass per chunk of environments
with the leader switches, episode ends and autoresets (`Simulation.transition`, for the
exchange and specialist rules).  So both backends run one source line per formula, in the same
order of operations:
numba compiles without fastmath (IEEE arithmetic, no reassociation, no fused multiply-add), the
elementary functions are those whose numpy and libm results agree bit for bit here (`sqrt`,
`sin`, `cos`, `mod`; numpy's vectorised `tanh`, `exp`, `arctan2` and `power` differ from libm
in the last bit, so the smooth Coulomb sign is `x / sqrt(x^2 + eps^2)`, not `tanh`), and sums
over robots are sequential in both (`ops.sequential_sum`).  There is no limit on the robots.
`tests/test_kernels.py` checks every compiled formula against its numpy use on random arguments
(hypothesis), runs both backends side by side on every scenario feature (straight and curved
paths, blended slots, the `paper` variant, substeps, disturbances, friction, margins, leader and
slot rules, formations outside every zone, 3 to 300 robots, B = 1024, 1 and 2 threads) and
requires every state, observation, reward and measurement to be equal, bit for bit, at every
step; the package imports and runs without numba (tested in a subprocess).

- **Threads**: a batch of at least `kernels.PARALLEL_MIN_ROBOTS` robots (B x N) is stepped by
  numba's threads, in chunks of environments (`prange`); each environment is computed by one
  thread in a fixed order, so every thread count gives the same bits.  `numba.set_num_threads`
  or `NUMBA_NUM_THREADS` sets the count (default: all cores).  On a machine whose cores are
  busy with other work, threads wait for each other: use one (numba's usual OpenMP layer spins
  while it waits; `NUMBA_THREADING_LAYER=workqueue` or `OMP_WAIT_POLICY=passive` waits
  quietly).  A process forked from one that started the threads steps serially (GNU OpenMP
  would end it).
- **Small batches (the ParallelEnv)**: `Simulation.step` and `evaluate` take ~5 and ~10 us
  for one environment, of a ParallelEnv step of ~37 us (best of five runs, zero actions); the
  rest is the PettingZoo API: the action checks and the dicts of observations, rewards and
  infos.
- **Large batches (B >= 1024)**: the floor is libm's `sincos`, four per robot and step (RK4
  stages 2-4 and the new heading; the first stage and the evaluation reuse the last one, kept
  in a memo keyed by the exact angle).  Then come the RK4 arithmetic, the observation writes,
  and Python for the events: the leader switches of all environments handled at once,
  autoresets from the scenario start, the infos' copy of the state.  The part in Python does not
  run in parallel, which bounds the speed-up of more threads.
- **Many robots (N = 100)**: each robot observes its 99 neighbours (411 floats) and each
  environment has 4950 pairs: ~2.6 M float32 writes and ~0.6 M square roots per step of
  B = 64.
- Compiled, the elementary functions are libm's scalar calls (`ops.sin`, `ops.select`, ...):
  numba's numpy ufuncs of scalars are slower (`np.where` builds arrays; `np.sin` beside `np.cos`
  is not fused into one `sincos`).  The loops take their arguments packed in tuples, unpacked
  once per chunk of environments: a call per environment with thirty arrays cost more than the
  environment's work (reference counts).
- Tried and dropped, as slower here: integrating robots in chunks, stage by stage (so the
  arithmetic could vectorise between the `sincos` calls), and pair and neighbour loops split
  into branch-free passes.
"""


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--quick", action="store_true", help="few-second smoke run (CI)")
    p.add_argument("--seconds", type=float, default=None, help="length of one timed run")
    p.add_argument("--repeats", type=int, default=None, help="timed runs per figure (median)")
    p.add_argument("--peers", action=argparse.BooleanOptionalAction, default=None,
                   help="measure MPE2 and VMAS (default: yes, except with --quick)")
    p.add_argument("--out", type=Path, default=None,
                   help="write the report to this file (default: print it only)")
    p.add_argument("--write-docs", action="store_true",
                   help=f"rewrite {DOC.relative_to(ROOT)} in the checkout with the report")
    p.add_argument("--json", type=Path, default=None, help="also dump the raw figures here")
    args = p.parse_args(argv)
    res = run(quick=args.quick, seconds=args.seconds, repeats=args.repeats, peers=args.peers)
    text = report(res)
    print(text)
    if args.write_docs and args.out is not None:
        p.error("--write-docs and --out: give one")
    out = DOC if args.write_docs else args.out
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1, default=float))
    bad = [k for k, v in _figures(res) if not (math.isfinite(v) and v > 0)]
    if bad:
        raise SystemExit(f"non-positive or non-finite figures: {bad}")
    return res


def _lookup(res, key):
    """The figure of ``key`` (``parallel_env``, ``batched/B``, ``scaling/N``) in ``res``."""
    if key == "parallel_env":
        return res[key]
    group, size = key.split("/")
    return res[group][size]


def _figures(res):
    yield "parallel_env", res["parallel_env"]["rate"]
    for group in ("batched", "scaling"):
        for k, fig in res[group].items():
            yield f"{group}[{k}]", fig["rate"]
            yield f"{group}[{k}].memory", fig["peak_memory_bytes"]
    for k, fig in res.get("numpy_backend", {}).items():
        yield f"numpy_backend[{k}]", fig["rate"]


if __name__ == "__main__":
    main()
