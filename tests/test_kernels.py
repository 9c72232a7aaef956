"""The numba kernels against the numpy code: the same numbers, bit for bit.

Every per-element formula the kernels compile is checked against its numpy use on random
arguments (hypothesis).  Every scenario feature the kernels branch on is run side by side under
both backends with random (also saturating) torques and resets: straight and curved paths,
fixed and blended slots, the ``paper`` variant's Coriolis term, substeps, torque disturbances,
friction, switch margins, the leader and slot rules, formations outside every zone, 3 to 300
robots, large batches, one and two threads.  The package must also import and run without
numba, and a fresh process must load the compiled step from numba's cache.
"""

import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formation_env
from benchmarks.bench import scaled_scenario
from formation_env.core import control, formation, measures, ops, robot, zones
from formation_env.core.simulation import Simulation
from formation_env.scenario import load_scenario

numba = pytest.importorskip("numba")  # the optional ``fast`` extra
kernels = pytest.importorskip("formation_env.backends.numba.step")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENVS = 400  # of the paper scenario: a batch the kernels step in parallel
assert ENVS * 3 >= kernels.PARALLEL_MIN_ROBOTS


def with_path(name, path):
    """Scenario ``name`` with its leader path replaced (a table of another ``type`` replaces)."""
    return load_scenario(name, path=path)


def same_bits(a, b):
    """Equal dtype, shape and bytes: -0.0 differs from 0.0 (np.array_equal would not say)."""
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def assert_same_runs(scenario, num_envs=4, steps=300, seed=0, poses=None):
    """Step a numpy and a numba simulation side by side; every array equal at every step."""
    sims = [Simulation(scenario, num_envs, backend=b) for b in ("numpy", "numba")]
    for sim in sims:
        sim.reset(seeds=range(num_envs), poses=poses)
    assert [s.backend for s in sims] == ["numpy", "numba"]
    rng = np.random.default_rng(seed)
    n = sims[0].num_robots
    resets = switches = 0
    for k in range(steps):
        # odd envs: random torques, also beyond the limits (clipped); even envs: the paper's
        # controller with noise, so formations travel through the zones and switch leaders
        action = rng.uniform(-1.3, 1.3, (num_envs, n, 2))
        action[::2] = (sims[0].reference_torques()[::2] / sims[0].torque_limit
                       + 0.2 * action[::2])
        events = [s.step(action * s.torque_limit) for s in sims]
        assert events[0] == events[1], f"step {k}: switch events differ"
        switches += len(events[0])
        for name in ("state", "time", "steps", "current_zone", "active_zone", "leader", "slots"):
            a, b = (getattr(s, name) for s in sims)
            assert same_bits(a, b), f"step {k}: {name} differs by {np.abs(a - b).max()}"
        (obs_a, m_a, r_a), (obs_b, m_b, r_b) = (s.evaluate(np.clip(action, -1, 1)) for s in sims)
        assert obs_b.dtype == np.float32 and obs_b.shape == obs_a.shape
        assert same_bits(obs_a, obs_b), f"step {k}: observations differ"
        assert same_bits(r_a, r_b), f"step {k}: rewards differ"
        assert list(m_a) == list(m_b)
        for key in m_a:
            assert same_bits(m_a[key], m_b[key]), f"step {k}: {key} differs"
        done = m_a["collision"] | m_a["path_complete"] | (sims[0].steps >= 450)
        if done.any():
            resets += int(done.sum())
            for sim in sims:
                sim.reset(env_ids=np.flatnonzero(done))
    return resets, switches


CASES = {
    "paper": lambda: load_scenario("paper"),
    "paper_disturbed (friction)": lambda: load_scenario("paper_disturbed"),
    "six_robots (circle, switch margin)": lambda: load_scenario(
        "six_robots", control={"reform": "exchange"}),
    "blended slots on a circle": lambda: load_scenario(
        "six_robots", control={"reform": "blend", "reform_time": 3.0}),
    "planned slots on a circle (six_robots)": lambda: load_scenario("six_robots"),
    "planned slots, no repulsion": lambda: load_scenario(
        "paper", control={"reform": "planned", "safety": "none"}),
    "planned slots, barrier filter (compiled for both backends)": lambda: load_scenario(
        "paper_disturbed", control={"safety": "cbf"}),
    "paper variant (Coriolis), blended": lambda: load_scenario(
        "paper", model={"variant": "paper"}, control={"reform_time": 2.0}),
    "nearest capable, min travel": lambda: load_scenario(
        "paper", control={"leader_rule": "nearest_capable", "slot_assignment": "min_travel"}),
    "substeps": lambda: load_scenario("paper", substeps=3),
    "torque disturbance without friction": lambda: load_scenario(
        "paper", disturbance={"torque_bias": [0.05, 0.1], "torque_amplitude": [0.05, 0.1],
                              "torque_frequency": [0.2, 2.0]}),
    "lemniscate": lambda: with_path("paper", dict(type="lemniscate", centre=[3.0, 0.0],
                                                  size=6.0, rate=0.1)),
    "waypoints": lambda: with_path("paper", dict(
        type="waypoints", points=[[-4.8, 0], [0, 1.5], [5, -1], [10, 0]], speed=0.5)),
    "column, 10 robots": lambda: scaled_scenario(10, "column"),
    "wedge, 17 robots": lambda: scaled_scenario(17),
}


@pytest.mark.parametrize("case", list(CASES))
def test_numba_equals_numpy_bit_for_bit(case):
    resets, switches = assert_same_runs(CASES[case](), steps=500)
    assert resets > 0  # the runs cover resets mid-batch ...
    assert switches > 0  # ... and leader switches


def test_many_robots_and_starts_outside_every_zone():
    """N = 40 and N = 100, some envs starting outside every zone (the observation's no-zone
    flags row, task_led of no zone)."""
    assert_same_runs(scaled_scenario(40), num_envs=3, steps=60)
    sc = scaled_scenario(100)
    poses = np.stack([Simulation(sc, 1, backend="numpy").references()[0][0]] * 2)
    poses[1, :, 0] += 1e4  # far outside the zones
    assert_same_runs(sc, num_envs=2, steps=20, poses=poses)


def test_no_robot_cap():
    """N = 300 (no limit on the robots: sums over them are sequential in both backends), and
    ``backend="auto"`` takes numba for it."""
    sc = scaled_scenario(300)
    assert Simulation(sc, 1).backend == "numba"
    assert 4 * 300 >= kernels.PARALLEL_MIN_ROBOTS  # in parallel
    assert_same_runs(sc, num_envs=4, steps=6)


@pytest.mark.parametrize("scenario, num_envs, steps", [
    ("paper", 1024, 40), ("paper_disturbed", 512, 40), (scaled_scenario(10), 256, 30)])
def test_large_batch(scenario, num_envs, steps):
    """Large batches take the parallel path (more than ``PARALLEL_MIN_ROBOTS`` robots)."""
    if isinstance(scenario, str):
        scenario = load_scenario(scenario)
    assert num_envs * scenario.num_robots >= kernels.PARALLEL_MIN_ROBOTS
    assert_same_runs(scenario, num_envs=num_envs, steps=steps)


def run_batch(scenario, num_envs, steps, seed=1):
    """Bytes of every state, observation, reward and measurement of a numba run."""
    sim = Simulation(scenario, num_envs, backend="numba")
    sim.reset(seeds=range(num_envs))
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        action = rng.uniform(-1.2, 1.2, (num_envs, sim.num_robots, 2))
        sim.step(action * sim.torque_limit)
        obs, m, r = sim.evaluate(np.clip(action, -1, 1))
        out += [sim.state.tobytes(), obs.tobytes(), r.tobytes()]
        out += [np.asarray(v).tobytes() for v in m.values()]
    return out


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="numba runs one thread here")
def test_same_bits_for_every_thread_count(monkeypatch):
    """1 and 2 threads, and the serial path (a batch below the parallel threshold), give the
    same bytes: each environment is computed by one thread in a fixed order."""
    sc = load_scenario("paper_disturbed")
    threads = numba.get_num_threads()
    runs = []
    try:
        for n in (1, 2):
            numba.set_num_threads(n)
            assert kernels._chunks(np.empty((ENVS, 3, 5))) == n
            runs.append(run_batch(sc, ENVS, 40))
    finally:
        numba.set_num_threads(threads)
    monkeypatch.setattr(kernels, "PARALLEL_MIN_ROBOTS", 10**9)
    assert kernels._chunks(np.empty((ENVS, 3, 5))) == 1
    runs.append(run_batch(sc, ENVS, 40))
    assert runs[0] == runs[1] == runs[2]


CACHED = f"""
import hashlib, json, numba, numpy as np
from formation_env.backends.numba import step as kernels
from formation_env.core.simulation import Simulation
numba.set_num_threads(2)
sim = Simulation("paper_disturbed", {ENVS}, backend="numba")
sim.reset(seeds=range({ENVS}))
rng = np.random.default_rng(0)
h = hashlib.sha256()
for _ in range(30):
    action = rng.uniform(-1, 1, ({ENVS}, 3, 2))
    sim.step(action * sim.torque_limit)
    obs, m, r = sim.evaluate(action)
    h.update(sim.state.tobytes() + obs.tobytes() + r.tobytes())
hits = sum(d.stats.cache_hits.total() for d in (kernels._ADVANCE[True], kernels._EVALUATE[True]))
print(json.dumps([h.hexdigest(), hits]))
"""


def test_fresh_process_loads_the_parallel_step_from_the_cache():
    """A second fresh process finds both parallel drivers in numba's cache, and both processes
    give the numpy backend's bytes."""
    import hashlib
    import json

    env = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    env["NUMBA_NUM_THREADS"] = "2"  # also on a machine of one core
    runs = [json.loads(subprocess.run([sys.executable, "-c", CACHED], capture_output=True,
                                      text=True, env=env, cwd=ROOT, timeout=300,
                                      check=True).stdout)
            for _ in range(2)]
    assert runs[1][1] == 2  # loaded, not compiled
    sim = Simulation("paper_disturbed", ENVS, backend="numpy")
    sim.reset(seeds=range(ENVS))
    rng = np.random.default_rng(0)
    h = hashlib.sha256()
    for _ in range(30):
        action = rng.uniform(-1, 1, (ENVS, 3, 2))
        sim.step(action * sim.torque_limit)
        obs, m, r = sim.evaluate(action)
        h.update(sim.state.tobytes() + obs.tobytes() + r.tobytes())
    assert runs[0][0] == runs[1][0] == h.hexdigest()


@pytest.mark.parametrize("n", [0, 1, 2, 3, 7, 8, 9, 17, 100, 300])
def test_sums_over_robots_are_sequential(n):
    """``ops.sequential_sum`` and the kernels' loop add left to right, whatever the memory
    layout: terms of wildly different magnitudes, so any other order of additions shows."""
    rng = np.random.default_rng(n)
    for _ in range(20):
        values = rng.normal(size=n) * 10.0 ** rng.uniform(-8, 8, n)
        expected = 0.0
        for k, v in enumerate(values):
            expected = v if k == 0 else expected + v
        assert ops.sequential_sum(values) == kernels._sequential_sum(values) == expected
        fortran = np.asfortranarray(np.stack([values] * 4))  # rows strided in memory
        assert same_bits(ops.sequential_sum(fortran), np.full(4, expected))
        assert kernels._sequential_sum(fortran[2]) == expected


def test_backend_choice_and_errors(monkeypatch):
    assert Simulation("paper", 1, backend="numba").backend == "numba"
    assert Simulation("paper", 1, backend="numpy").backend == "numpy"
    assert Simulation("paper", 1, backend="auto").backend == "numba"
    with pytest.raises(ValueError, match=r"backend: expected one of \('auto', 'numpy', 'numba'\)"):
        Simulation("paper", 1, backend="fast")
    monkeypatch.setenv("FORMATION_ENV_BACKEND", "numpy")
    assert Simulation("paper", 1).backend == "numpy"
    monkeypatch.setenv("FORMATION_ENV_BACKEND", "jit")
    with pytest.raises(ValueError, match="FORMATION_ENV_BACKEND: expected one of"):
        Simulation("paper", 1)
    import formation_env

    with pytest.raises(ValueError, match="backend: expected one of"):
        formation_env.parallel_env("paper", backend="gpu")
    with pytest.raises(ValueError, match="backend: expected one of"):
        formation_env.BatchedFormationEnv("paper", 2, backend="gpu")


def test_envs_take_the_backend_and_agree():
    import formation_env

    envs = [formation_env.BatchedFormationEnv("paper", 8, backend=b) for b in ("numpy", "numba")]
    assert [e.sim.backend for e in envs] == ["numpy", "numba"]
    outs = [e.reset(seed=3)[0] for e in envs]
    rng = np.random.default_rng(3)
    for _ in range(250):
        action = rng.uniform(-1, 1, (8, 3, 2))
        steps = [e.step(action) for e in envs]
        for a, b in zip(steps[0][:4], steps[1][:4], strict=True):
            assert same_bits(a, b)
        outs.append(steps[1][0])
    assert np.isfinite(np.array(outs)).all()
    env = formation_env.parallel_env("paper", backend="numba")
    assert env.sim.backend == "numba"
    env.reset(seed=0)  # rebuilt for a reset's scenario override, the backend stays
    env.reset(seed=0, options={"scenario": {"dt": 0.04}})
    assert env.sim.backend == "numba" and env.dt == 0.04


PROGRAM = """
import sys
sys.modules["numba"] = None  # as if numba were not installed
import numpy as np
import formation_env
from formation_env.core import simulation as sim
assert sim.kernels is None and sim.choose_backend() == "numpy"
env = formation_env.parallel_env("paper")
obs, _ = env.reset(seed=0)
policy = formation_env.ReferencePolicy(env)
for _ in range(50):
    obs, rewards, *_ = env.step(policy(obs))
try:
    formation_env.parallel_env("paper", backend="numba")
except ValueError as exc:
    print("refused:", exc)
print("ran", env.sim.backend, round(sum(rewards.values()), 9))
"""


def test_package_imports_and_runs_without_numba():
    env = {k: v for k, v in os.environ.items() if k != "FORMATION_ENV_BACKEND"}
    out = subprocess.run([sys.executable, "-c", PROGRAM], capture_output=True, text=True,
                         env=env, timeout=120, check=True).stdout
    assert "refused: backend: 'numba' needs the numba package" in out
    assert "ran numpy" in out
    # and the numba backend gives that run's very numbers
    import formation_env

    e = formation_env.parallel_env("paper", backend="numba")
    obs, _ = e.reset(seed=0)
    policy = formation_env.ReferencePolicy(e)
    for _ in range(50):
        obs, rewards, *_ = e.step(policy(obs))
    assert out.strip().endswith(f"ran numpy {round(sum(rewards.values()), 9)}")


# --- each compiled formula against its numpy use ---------------------------------------------



def uniform(low, high):
    """Floats spread uniformly over ``[low, high]``, with random low bits (hypothesis's own
    floats favour round numbers, on which most functions agree anyway)."""
    return st.integers(0, 2**53).map(lambda k: low + (high - low) * (k / 2**53))


def floats(low, high):
    return st.one_of(st.floats(low, high), uniform(low, high))


# reals of several scales, 0.0 and -0.0 included
REAL = st.one_of(st.floats(-1e3, 1e3), uniform(-1e3, 1e3), uniform(-2.0, 2.0),
                 uniform(-0.05, 0.05))
ANGLE = floats(-20.0, 20.0)
POSITIVE = st.one_of(floats(1e-3, 1e3), uniform(0.01, 2.0))
FLAG = st.booleans()
WEIGHTS = st.builds(measures.RewardWeights, *[st.floats(0.0, 1e4)] * 6,
                    st.sampled_from([1.0, 2.0]), st.floats(0.0, 20.0))
PLANT = (POSITIVE, POSITIVE, REAL, floats(0.0, 10.0), floats(0.0, 10.0), POSITIVE, REAL)
# (function, strategies of its arguments, which arguments stay scalars in the numpy call)
FORMULAS = {
    # bounds of both signs: on two zeros of opposite signs, numpy's and numba's maximum may
    # return either (no formula compares zeros: the bounds and MIN_SPEED are not zero)
    "ops.clip": (ops.clip, (REAL, floats(-1e3, -1e-3), floats(1e-3, 1e3)), ()),
    "robot.point_velocity": (robot.point_velocity, (REAL,) * 5, ()),
    "robot.body_centre": (robot.body_centre, (REAL,) * 5, ()),
    "robot.wheel_speeds": (robot.wheel_speeds, (REAL,) * 3, ()),
    "robot.smooth_sign": (robot.smooth_sign, (REAL,), ()),
    "robot.friction_force": (robot.friction_force, (REAL, REAL, POSITIVE, POSITIVE, REAL), ()),
    "robot.wheel_force": (robot.wheel_force, (REAL, REAL, POSITIVE, REAL), ()),
    "robot.disturbance": (robot.disturbance, (REAL, REAL, floats(0.0, 10.0), ANGLE,
                                              floats(0.0, 1e3)), ()),
    "robot.applied_torque": (robot.applied_torque, (REAL, POSITIVE, REAL, REAL,
                                                    floats(0.0, 10.0), ANGLE,
                                                    floats(0.0, 1e3), FLAG), (7,)),
    "robot.accelerations": (robot.accelerations, (REAL,) * 4 + PLANT[:-1] + (FLAG, FLAG),
                            (10, 11)),
    "robot.rk4_substep": (robot.rk4_substep, (REAL, REAL, ANGLE, REAL, REAL, floats(-1, 1),
                                              floats(-1, 1), REAL, REAL) + PLANT
                          + (floats(1e-4, 0.1), FLAG, FLAG), (16, 17, 18)),
    "robot.wrap_angle": (robot.wrap_angle, (floats(-1e4, 1e4),), ()),
    "control.to_body": (control.to_body, (floats(-1, 1), floats(-1, 1), REAL, REAL), ()),
    "control.heading_error": (control.heading_error, (floats(-1, 1),) * 4, ()),
    "control.backstepping_terms": (control.backstepping_terms, (REAL,) * 10 + (POSITIVE,) * 4,
                                   (10, 11, 12, 13)),
    # neighbours within, beyond and at the range (gain, reach as the controller passes them)
    "control.repulsion_terms": (control.repulsion_terms,
                                (REAL, REAL, REAL, REAL, POSITIVE, floats(0.5, 5.0)), (4, 5)),
    "control.acceleration_terms": (control.acceleration_terms, (REAL,) * 10 + (POSITIVE,) * 3,
                                   (10, 11, 12)),
    "control.wheel_torques": (control.wheel_torques, (REAL,) * 3 + PLANT[:3] + PLANT[5:6]
                              + (POSITIVE,), (3, 4, 5, 6, 7)),
    "formation.unit_tangent": (formation.unit_tangent, (REAL, REAL), ()),
    "formation.slot_point": (formation.slot_point, (REAL, REAL, floats(-1, 1),
                                                    floats(-1, 1), REAL, REAL), ()),
    "formation.slot_rates": (formation.slot_rates, (REAL,) * 6 + (floats(-1, 1),) * 2
                             + (floats(-10, 10),) * 3 + (REAL,) * 8, ()),
    "formation.reference_speed": (formation.reference_speed, (REAL, REAL), ()),
    "formation.reference_rates": (formation.reference_rates, (REAL,) * 6, ()),
    "formation.reference_point": (formation.reference_point, (REAL,) * 5, ()),
    "zones.contains": (zones.contains, (REAL,) * 6, ()),
    "measures.squared": (measures.squared, (REAL, REAL), ()),
    "measures.distance": (measures.distance, (REAL, REAL), ()),
    "measures.formation_error": (measures.formation_error, (floats(0.0, 1e6),
                                                            st.integers(1, 300)), (1,)),
    "measures.intrusion": (measures.intrusion, (floats(0.0, 1e3), POSITIVE), ()),
    "measures.effort": (measures.effort, (REAL, REAL), ()),
    "measures.reward": (measures.reward, (floats(0.0, 1e3), floats(0.0, 1e3),
                                          floats(0.0, 1e3), FLAG, floats(0.0, 2.0),
                                          st.sampled_from([0.0, 1.0]), FLAG,
                                          floats(0.0, 40.0), WEIGHTS), (8,)),
}
_COMPILED = {}


def compiled(name):
    """The formula compiled by numba as the kernels compile it (one element at a time)."""
    if name not in _COMPILED:
        _COMPILED[name] = numba.njit(FORMULAS[name][0])
    return _COMPILED[name]


@pytest.mark.parametrize("name", list(FORMULAS))
def test_each_compiled_formula_equals_its_numpy_use(name):
    """The numpy backend calls a formula on whole arrays (some arguments scalars, as the
    simulation passes them); the kernels call the compiled function per element: same bytes."""
    fn, strategies, scalar = FORMULAS[name]
    row = st.tuples(*strategies)

    @settings(max_examples=100, deadline=None, database=None)
    @given(st.lists(row, min_size=1, max_size=8))
    def check(rows):
        for k in scalar:  # a scalar of the numpy call: the same in every row
            rows = [r[:k] + (rows[0][k],) + r[k + 1:] for r in rows]
        args = [rows[0][k] if k in scalar else np.array([r[k] for r in rows])
                for k in range(len(strategies))]
        expected = fn(*args)
        expected = expected if isinstance(expected, tuple) else (expected,)
        for e, r in enumerate(rows):
            got = compiled(name)(*r)
            got = got if isinstance(got, tuple) else (got,)
            assert len(got) == len(expected)
            for g, x in zip(got, expected, strict=True):
                want = np.broadcast_to(x, (len(rows),))[e]
                assert same_bits(np.float64(g), np.float64(want)), (r, g, want)

    check()


FORKED = f"""
import os, numpy as np
from formation_env.core.simulation import Simulation
B = {ENVS}
sim = Simulation("paper", B, backend="numba")
sim.reset(seeds=range(B))
sim.step(np.zeros((B, 3, 2)))  # numba's threads started
pid = os.fork()
if pid == 0:  # a multiprocessing worker forked now: GNU OpenMP would end it
    sim.step(np.ones((B, 3, 2)))
    os._exit(0 if sim.evaluate(np.zeros((B, 3, 2)))[0].shape == (B, 3, 23) else 1)
print("child exit", os.waitpid(pid, 0)[1])
"""


@pytest.mark.skipif(not hasattr(os, "fork"), reason="no fork on this platform")
def test_a_forked_child_steps_a_large_batch():
    env = dict(os.environ, NUMBA_NUM_THREADS="2")
    out = subprocess.run([sys.executable, "-c", FORKED], capture_output=True, text=True,
                         cwd=ROOT, env=env, timeout=300, check=True).stdout
    assert out.strip() == "child exit 0"


# --- the batched env's one-pass step (Simulation.transition, kernels.step) -----------------------

FUSED_CASES = {  # the CASES the one-pass step takes, and two of its own
    **{name: CASES[name] for name in ("paper", "paper_disturbed (friction)",
                                      "six_robots (circle, switch margin)", "lemniscate")},
    "substeps, torque disturbance": lambda: load_scenario(
        "paper", substeps=3, disturbance={"torque_bias": [0.05, 0.1],
                                          "torque_amplitude": [0.05, 0.1],
                                          "torque_frequency": [0.2, 2.0]}),
    "paper variant (Coriolis)": lambda: load_scenario("paper", model={"variant": "paper"}),
}


def assert_same_batched_runs(scenario, num_envs, steps, max_cycles, seed=0, threads=None,
                             noise=0.2):
    """A numba BatchedFormationEnv (one compiled pass per step) against a numpy one: every
    output, info, final observation and simulation array equal at every step.  Even envs
    follow the paper's controller (with noise: they cross zones and switch leaders), odd ones
    random torques (collisions end their episodes); ``max_cycles`` truncates the others."""
    envs = [formation_env.BatchedFormationEnv(scenario, num_envs, max_cycles, backend=b)
            for b in ("numpy", "numba")]
    assert not envs[0]._fused and envs[1]._fused
    obs = [e.reset(seed=seed)[0] for e in envs]
    policy = formation_env.ReferencePolicy(scenario)
    rng = np.random.default_rng(seed)
    ends = switches = 0
    for t in range(steps):
        action = rng.uniform(-1.3, 1.3, (num_envs, envs[0].num_robots, 2))
        action[::2] = policy.act(obs[0][::2]) + noise * action[::2]
        if threads is not None:
            numba.set_num_threads(threads[t % len(threads)])
        out = [e.step(action) for e in envs]
        obs = [o[0] for o in out]
        for k, name in enumerate(("obs", "rewards", "terminated", "truncated")):
            assert same_bits(out[0][k], out[1][k]), f"step {t}: {name} differs"
        (*_, a), (*_, b) = out
        assert list(a) == list(b)
        for key in a:
            if key == "final_obs":
                assert [x is None for x in a[key]] == [x is None for x in b[key]]
                assert all(same_bits(x, y) for x, y in zip(a[key], b[key]) if x is not None)
            elif key == "switch_events":
                assert a[key] == b[key], f"step {t}: switch events differ"
            else:
                assert same_bits(a[key], b[key]), f"step {t}: infos[{key!r}] differs"
        sims = [e.sim for e in envs]
        for name in ("state", "time", "steps", "current_zone", "active_zone", "leader", "slots",
                     "offset_start", "offset_target", "switch_time", "_prior_leader",
                     "disturbance", "reform_duration", "disturbance_estimate"):
            assert same_bits(*(getattr(s, name) for s in sims)), f"step {t}: {name} differs"
        for name in ("mbar_v", "mbar_w", "coriolis", "viscous", "coulomb"):
            assert same_bits(*(getattr(s.plant, name) for s in sims)), f"step {t}: {name}"
        assert [g.random() for g in sims[0].np_random] == [g.random() for g in sims[1].np_random]
        ends += int(b["_final_obs"].sum())
        switches += len(b["switch_events"])
    return ends, switches


@pytest.mark.parametrize("case", list(FUSED_CASES))
def test_batched_one_pass_step_equals_numpy_bit_for_bit(case):
    ends, switches = assert_same_batched_runs(FUSED_CASES[case](), 6, 400, max_cycles=330)
    assert ends > 6 and switches > 0  # autoresets mid-batch and leader switches


def test_batched_one_pass_step_on_threads():
    """A batch the step runs in parallel, its thread count changed between steps (1, 2), and
    the serial path: the numpy backend's bytes."""
    assert ENVS * 3 >= kernels.PARALLEL_MIN_ROBOTS
    threads = numba.get_num_threads()
    try:
        # the path starts 5 m on: formations cross into zone B within 100 steps
        sc = load_scenario("paper", path={"start": [0.2, 0.0]})
        ends, switches = assert_same_batched_runs(sc, ENVS, 100, max_cycles=90,
                                                  threads=(1, 2))
    finally:
        numba.set_num_threads(threads)
    assert ends > 100 and switches > 0


def test_one_pass_step_extends_the_frame_table_a_step_needs():
    """``kernels.step`` checks the frame table's rows before it changes anything; the step that
    needs a row past the end extends the table and gives the numpy backend's bytes."""
    envs = {b: formation_env.BatchedFormationEnv("paper", 2, backend=b)
            for b in ("numba", "numpy")}
    for venv in envs.values():
        venv.reset(seed=3)
    sim = envs["numba"].sim
    rows = len(sim._frames_to(1))
    for venv in envs.values():
        venv.sim.steps[:] = [rows - 1, 5]  # env 0's next step has no row yet
    out = {b: venv.step(np.full((2, 3, 2), 0.3, np.float32)) for b, venv in envs.items()}
    assert len(sim._frames) > rows
    for x, y in zip(out["numba"][:4], out["numpy"][:4], strict=True):
        np.testing.assert_array_equal(x, y)
    assert out["numba"][4]["episode_step"].tolist() == [rows, 6]
    sim.steps[0] = formation_env.core.simulation.FRAME_TABLE_LIMIT
    with pytest.raises(ValueError, match="FRAME_TABLE_LIMIT"):
        envs["numba"].step(np.zeros((2, 3, 2), np.float32))


def test_rules_the_one_pass_step_does_not_take_use_the_general_step():
    for rules in ({"leader_rule": "nearest_capable"}, {"slot_assignment": "min_travel"},
                    {"reform": "blend", "reform_time": 1.0}, {"reform": "planned"},
                    {"safety": "cbf"}):
        sc = load_scenario("paper", control=rules)
        assert not formation_env.BatchedFormationEnv(sc, 2)._fused, rules
    sc = load_scenario("paper", control={"leader_rule": "nearest_capable"})
    assert_general = formation_env.BatchedFormationEnv(sc, 2)
    with pytest.raises(ValueError, match="transition: needs Simulation.fused"):
        assert_general.sim.transition(np.zeros((2, 3, 2)), 10)


def test_compiled_draws_are_the_generators_own():
    """``Simulation._uniforms``: one compiled call gives each generator's ``random(count)``
    and advances it the same; a generator of another kind, or one shared by two environments,
    takes the per-generator path (the same numbers); a pickled simulation draws the same."""
    from gymnasium.utils import seeding

    sim = Simulation("paper", 5, backend="numba")
    sim.np_random = [seeding.np_random(s)[0] for s in range(5)]
    twins = [seeding.np_random(s)[0] for s in range(5)]
    ids = np.array([4, 0, 2])
    got = sim._uniforms(ids, [sim.np_random[b] for b in ids], 36)
    assert sim._rng_table()[0][ids].all()  # compiled
    assert same_bits(got, np.stack([twins[b].random(36) for b in ids]))
    assert [g.random() for g in sim.np_random] == [g.random() for g in twins]
    for other in (np.random.Generator(np.random.MT19937(1)), sim.np_random[0]):
        sim.np_random[3] = other
        rngs = [sim.np_random[b] for b in (3, 1)]
        assert not sim._rng_table()[0][3]  # drawn per generator
        expected = [copy_of(g).random(7) for g in rngs]
        assert same_bits(sim._uniforms(np.array([3, 1]), rngs, 7), np.stack(expected))
    sim.np_random[3] = seeding.np_random(9)[0]
    clone = pickle.loads(pickle.dumps(sim))
    assert type(clone.np_random).__name__ == "Generators" and clone._rng_table()[0].all()
    assert same_bits(clone._uniforms(ids, None, 5), sim._uniforms(ids, None, 5))


def copy_of(generator):
    import copy

    return copy.deepcopy(generator)


@pytest.mark.parametrize("scenario", ["paper", "paper_disturbed"])
def test_autoresets_with_generators_drawn_one_by_one(scenario):
    """Generators the one-pass step cannot draw from (another kind; one shared by two envs)
    are drawn one by one at its autoresets: the numpy backend's plant and streams."""
    envs = [formation_env.BatchedFormationEnv(scenario, 4, max_cycles=15, backend=b)
            for b in ("numpy", "numba")]
    for env in envs:
        env.reset(seed=0)
        shared = np.random.Generator(np.random.PCG64(7))
        env.sim.np_random[1] = np.random.Generator(np.random.MT19937(5))
        env.sim.np_random[2] = env.sim.np_random[3] = shared
    assert envs[1]._fused
    rng = np.random.default_rng(1)
    ends = 0
    for t in range(40):
        action = rng.uniform(-0.3, 0.3, (4, 3, 2))
        out = [env.step(action) for env in envs]
        ends += int(out[1][4]["_final_obs"].sum())
        assert same_bits(out[0][0], out[1][0]), f"step {t}: observations differ"
        for name in ("mbar_v", "viscous", "coulomb"):
            assert same_bits(*(getattr(e.sim.plant, name) for e in envs)), (t, name)
        assert same_bits(*(e.sim.disturbance for e in envs)), t
    assert ends >= 8  # truncated after 15 steps: every env was reset twice at least
    assert [g.random() for g in envs[0].sim.np_random] == [
        g.random() for g in envs[1].sim.np_random]
