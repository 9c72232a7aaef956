"""The numpy and numba backends on every env and wrapper: the same numbers, and the four ways
they diverged (issue 24), each with its regression test.

Bit for bit wherever both backends run the same formulas (``tests/test_kernels.py`` checks the
formulas themselves).  The one stated tolerance is the barrier filter's: its compiled form
(``backends/numba/barrier.py``) sums in another order than numpy's and agrees with it to 1e-9,
not bitwise (``tests/test_safety.py``); under the filter the runs are compared to a tolerance
on runs short enough that the difference stays that small.
"""

import inspect
import types

import numpy as np
import pytest

import formation_env
from formation_env.envs.leader_choice import LeaderSelectVecEnv
from formation_env.scenario import load_scenario
from formation_env.wrappers import (
    CentralizedWrapper,
    ResidualWrapper,
    SafetyFilterWrapper,
)

numba = pytest.importorskip("numba")  # the optional ``fast`` extra
from formation_env.backends import numba as numba_backend  # noqa: E402
from formation_env.backends.numba import barrier, planner, segments, step  # noqa: E402

BACKENDS = ("numpy", "numba")
FILTER_TOLERANCE = 1e-9  # the compiled barrier filter's difference (~1e-14 in the runs below)


def leaves(x, out=None):
    """Every array of a step's results (dicts by key, sequences and object arrays in order)."""
    out = [] if out is None else out
    if isinstance(x, dict):
        for k in sorted(x):
            leaves(x[k], out)
    elif isinstance(x, (tuple, list)) or (isinstance(x, np.ndarray) and x.dtype == object):
        for y in x:
            leaves(y, out)
    elif x is not None:
        out.append(np.asarray(x))
    return out


def assert_same(a, b, tolerance=0.0):
    """Equal leaves: the same bytes (``tolerance`` 0), else floats within ``tolerance``."""
    a, b = leaves(a), leaves(b)
    assert len(a) == len(b)
    for k, (x, y) in enumerate(zip(a, b, strict=True)):
        assert x.shape == y.shape, k
        if tolerance and x.dtype.kind == "f":
            assert np.allclose(x, y, rtol=0.0, atol=tolerance, equal_nan=True), (
                k, np.nanmax(np.abs(x - y)))
        elif x.dtype.kind in "fc" or x.dtype.kind in "biu":
            assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), k
        else:
            assert np.array_equal(x, y), k


# --- (1) the fused step and the filter's disturbance observer --------------------------------


def filtered_batched_run(backend, steps=300, B=4):
    env = SafetyFilterWrapper(formation_env.BatchedFormationEnv("paper_disturbed", B,
                                                                backend=backend))
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    out = []
    for _ in range(steps):
        out.append(env.step(rng.uniform(-1, 1, (B, 3, 2)))[:4])
    return env, float(np.abs(env.sim.disturbance_estimate).max()), out


def test_the_safety_filter_observes_the_disturbance_on_both_backends():
    """SafetyFilterWrapper turns the observer on after the simulation is built; the compiled
    one-pass step does not update the estimate, so it must not be taken then (it was: numba's
    estimate stayed 0 while numpy's reached 2.29, the states ended 1.17 m apart)."""
    runs = {b: filtered_batched_run(b) for b in BACKENDS}
    for env, estimate, _ in runs.values():
        assert not env.sim.fused  # the observer is on
        assert estimate == pytest.approx(2.2883, abs=1e-4)  # numba's was 0 before the fix
    (a, pa, ra), (b, pb, rb) = runs["numpy"], runs["numba"]
    assert abs(pa - pb) < FILTER_TOLERANCE
    assert np.abs(a.sim.state - b.sim.state).max() < FILTER_TOLERANCE
    assert_same(ra, rb, FILTER_TOLERANCE)


def test_fused_follows_the_observer():
    sim = formation_env.Simulation("paper", 2, "numba")
    assert sim.fused
    sim.observe_disturbance = True
    assert not sim.fused
    assert not formation_env.Simulation("paper", 2, "numpy").fused


# --- (2) one cache digest over every formula module a compiled function calls ----------------


def _formation_modules(fn, seen):
    """The formation_env modules whose code compiled function ``fn`` (a Python function) may
    run: the modules it names, and those of the functions it calls, recursively."""
    codes, mods = [fn.__code__], set()
    while codes:
        code = codes.pop()
        codes += [c for c in code.co_consts if isinstance(c, types.CodeType)]
        for name in code.co_names:
            value = fn.__globals__.get(name)
            if isinstance(value, types.ModuleType):
                if value.__name__.startswith("formation_env"):
                    mods.add(value.__name__)
                continue
            inner = getattr(value, "py_func", value)
            if isinstance(inner, types.FunctionType) and id(inner) not in seen:
                seen.add(id(inner))
                mods.add(inner.__module__)
                mods |= _formation_modules(inner, seen)
    for cell in fn.__closure__ or ():
        inner = getattr(cell.cell_contents, "py_func", None)
        if isinstance(inner, types.FunctionType) and id(inner) not in seen:
            seen.add(id(inner))
            mods.add(inner.__module__)
            mods |= _formation_modules(inner, seen)
    return {m for m in mods if m.startswith("formation_env")}


def _cached_dispatchers(module):
    from numba.core.caching import NullCache

    found = {}
    for name, value in vars(module).items():
        for k, d in (value.items() if isinstance(value, dict) else [(None, value)]):
            if hasattr(d, "py_func") and not isinstance(getattr(d, "_cache", None), NullCache):
                if getattr(d.py_func, "__module__", None) == module.__name__:
                    found[f"{name}[{k}]" if k is not None else name] = d
    return found


@pytest.mark.parametrize("module", [step, segments, planner, barrier],
                         ids=lambda m: m.__name__.rpartition(".")[2])
def test_every_cached_compiled_function_is_keyed_by_the_formulas_it_calls(module):
    """numba's cache sees a function's own file only: a cached function that calls another
    module's formulas must close over the one digest, and the digest must cover those modules
    (kernels.reference_actions called control.py uncovered: after an edit of control.py numpy
    gave 0.1525 and numba kept its cached 0.0925)."""
    digest_files = {f"formation_env/{p}" for p in numba_backend.FORMULA_SOURCES}
    dispatchers = _cached_dispatchers(module)
    assert dispatchers or module is barrier
    for name, d in dispatchers.items():
        others = _formation_modules(d.py_func, set()) - {module.__name__}
        if not others:
            continue  # its own file keys its cache
        cells = [c.cell_contents for c in d.py_func.__closure__ or ()]
        assert numba_backend.FORMULAS in cells, f"{name}: not a closure over FORMULAS"
        files = {m.replace(".", "/") + ".py" for m in others}
        assert files <= digest_files, f"{name}: {sorted(files - digest_files)} not in the digest"


def test_the_digest_is_defined_once():
    for module in (step, segments, planner, barrier):
        source = inspect.getsource(module)
        assert "hashlib" not in source, module.__name__


# --- (3) a zero residual is ReferencePolicy, under the barrier filter too -------------------


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("features", [(), ("reference", "disturbance", "integral")])
def test_zero_residual_reproduces_the_reference_policy_under_cbf(backend, features):
    """Under control.safety = "cbf" ResidualCore.reference skipped the barrier filter the
    policy applies (actions differed by up to 0.74, states by 6 m)."""
    sc = load_scenario("paper", control={"safety": "cbf"})
    plain = formation_env.parallel_env(sc, max_cycles=400, backend=backend)
    wrapped = ResidualWrapper(formation_env.parallel_env(sc, max_cycles=400, backend=backend),
                              features=features)
    policy = formation_env.ReferencePolicy(plain)
    obs, _ = plain.reset(seed=3)
    wrapped.reset(seed=3)
    zero = {a: np.zeros(2, np.float32) for a in plain.possible_agents}
    filtered = 0
    while plain.agents:
        actions = policy(obs)
        obs, rewards, term, trunc, _ = plain.step(actions)
        _, w_rewards, w_term, w_trunc, infos = wrapped.step(zero)
        for a in plain.possible_agents:
            assert infos[a]["action"].tobytes() == actions[a].tobytes()
        assert rewards == w_rewards and term == w_term and trunc == w_trunc
        assert plain.unwrapped.sim.state.tobytes() == wrapped.unwrapped.sim.state.tobytes()
        sim = plain.unwrapped.sim
        torque = formation_env.policies.reference.controller_from_observation(
            sim.observe(), sim.num_robots, len(sim.tasks), sim.gains, sim.nominal)
        filtered += int(sim.safety_filter(torque).intervened.sum())
    assert filtered > 0  # the filter acted on the way


def test_zero_residual_on_the_sb3_vec_env_under_cbf():
    pytest.importorskip("stable_baselines3")
    sc = load_scenario("paper", control={"safety": "cbf"})
    plain = formation_env.make_sb3_vec_env(sc, num_envs=2, seed=3, max_cycles=300)
    wrapped = ResidualWrapper(formation_env.make_sb3_vec_env(sc, num_envs=2, seed=3,
                                                             max_cycles=300))
    policy = formation_env.ReferencePolicy(plain)
    obs = plain.reset()
    wrapped.reset()
    filtered = 0
    for _ in range(330):  # past an autoreset
        actions = policy.act(obs)
        sim = plain.sim
        sim.reference_torques()  # filtered under cbf: its record says where
        filtered += int(sim.last_filter.intervened.sum())
        plain.step_async(actions)
        obs, rewards, dones, _ = plain.step_wait()
        wrapped.step_async(np.zeros((6, 2), np.float32))
        _, w_rewards, w_dones, _ = wrapped.step_wait()
        assert np.array_equal(rewards, w_rewards) and np.array_equal(dones, w_dones)
        assert plain.sim.state.tobytes() == wrapped.venv.sim.state.tobytes()
    assert filtered > 0  # the filter acted on the way


# --- (4) backend="numpy" runs no numba code ----------------------------------------------------


@pytest.fixture
def no_numba(monkeypatch):
    """Every entry point of the numba backend raises if called."""

    def refuse(*args, **kwargs):
        raise AssertionError("numba code ran under backend='numpy'")

    for module, names in ((step, ("advance", "evaluate", "step", "uniforms",
                                  "reference_actions")),
                          (barrier, ("filter_torque",)), (planner, ("run",)),
                          (segments, ("drive", "_run"))):
        for name in names:
            monkeypatch.setattr(module, name, refuse)


def _run_parallel(env, steps=60, seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(steps):
        if not env.agents:
            break
        out.append(env.step({a: rng.uniform(-1, 1, 2).astype(np.float32)
                             for a in env.agents})[:4])
    return out


def test_numpy_backend_runs_no_numba_code(no_numba):
    for control in ({"reform": "planned"}, {"safety": "cbf"}, {"reform": "planned",
                                                               "safety": "cbf"}):
        sc = load_scenario("paper_disturbed", control=control)
        env = formation_env.parallel_env(sc, max_cycles=300, backend="numpy")
        policy = formation_env.ReferencePolicy(env)
        obs, _ = env.reset(seed=1)
        while env.agents:
            obs, *_ = env.step(policy(obs))
        assert env.unwrapped.sim.reform_duration.any() or "planned" not in control.values()
    _run_parallel(SafetyFilterWrapper(formation_env.parallel_env("paper", backend="numpy")))
    _run_parallel(ResidualWrapper(formation_env.parallel_env("paper_disturbed",
                                                             backend="numpy")))
    batched = SafetyFilterWrapper(formation_env.BatchedFormationEnv("six_robots", 3,
                                                                    backend="numpy"))
    batched.reset(seed=0)
    for _ in range(50):
        batched.step(np.zeros((3, 6, 2)))
    venv = LeaderSelectVecEnv("six_robots", 2, seed=3, max_cycles=700, backend="numpy")
    venv.reset()
    for _ in range(2):
        venv.step(venv.rule_actions("nearest_capable"))
    assert venv.sim.reform_duration.any()  # the planner ran (in numpy)


# --- backend equality on every env and wrapper ------------------------------------------------


def both(make, run, tolerance=0.0):
    runs = [run(make(b)) for b in BACKENDS]
    assert_same(*runs, tolerance=tolerance)
    return runs[0]


@pytest.mark.parametrize("scenario", ["paper", "paper_disturbed", "six_robots"])
def test_parallel_env(scenario):
    both(lambda b: formation_env.parallel_env(scenario, backend=b),
         lambda env: _run_parallel(env, 200))


@pytest.mark.parametrize("scenario", ["paper", "paper_disturbed"])
def test_safety_filter_on_the_parallel_env(scenario):
    both(lambda b: SafetyFilterWrapper(formation_env.parallel_env(scenario, backend=b)),
         lambda env: _run_parallel(env, 100), FILTER_TOLERANCE)


def test_safety_filter_on_the_batched_env():
    both(lambda b: filtered_batched_run(b, steps=100)[2], lambda out: out, FILTER_TOLERANCE)


def test_residual_wrapper():
    both(lambda b: ResidualWrapper(formation_env.parallel_env("paper_disturbed", backend=b)),
         lambda env: _run_parallel(env, 200))


def test_centralized_wrapper():
    def run(env):
        out = [env.reset(seed=2)]
        rng = np.random.default_rng(2)
        for _ in range(150):
            out.append(env.step(rng.uniform(-1, 1, env.action_space.shape)))
            if out[-1][2] or out[-1][3]:
                break
        return out

    both(lambda b: CentralizedWrapper("paper_disturbed", residual=True, backend=b), run)


@pytest.mark.parametrize("scenario", ["six_robots", "generated"])
def test_leader_choice_env(scenario):
    def run(venv):
        out = [venv.reset()]
        rng = np.random.default_rng(0)
        for k in range(4):
            actions = (venv.rule_actions("nearest_capable") if k % 2 else
                       rng.integers(0, venv.num_robots, venv.num_envs))
            out.append(venv.step(actions))
        return out + [venv.sim.state]

    both(lambda b: LeaderSelectVecEnv(scenario, 2, seed=3, max_cycles=700, backend=b), run)


@pytest.mark.parametrize("fused", [True, False])
def test_batched_env_both_paths(fused):
    """The compiled one-pass step (paper: the rules it covers) and the numba step, evaluate and
    reset beside it (six_robots: planned re-formation), against numpy."""
    scenario = "paper_disturbed" if fused else "six_robots"

    def make(backend):
        env = formation_env.BatchedFormationEnv(scenario, 4, max_cycles=120, backend=backend)
        assert env._fused == (fused and backend == "numba")
        return env

    def run(env):
        out = [env.reset(seed=5)]
        rng = np.random.default_rng(5)
        policy = formation_env.ReferencePolicy(env)
        obs = out[0][0]
        for _ in range(300):  # past the autoresets of max_cycles
            action = policy.act(obs) + 0.2 * rng.uniform(-1, 1, obs.shape[:-1] + (2,))
            out.append(env.step(action))
            obs = out[-1][0]
        return out

    both(make, run)
