"""A refused reset changes nothing (issue 27, 4): every option and the seed are checked before
the env is touched, so after the ValueError the env steps exactly, bit for bit, as a twin that
never saw the call -- on every env and wrapper and both backends.

The reproducer: ``env.reset(seed=0, options={"scenario": {"dt": 0.04}, "robot_order": [0, 0,
0]})`` raised only after the simulation was rebuilt: time 0, every robot at (0, 0, 0), and the
next step a collision (-1001)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import formation_env
from formation_env import BatchedFormationEnv
from formation_env.core import simulation
from formation_env.wrappers import (
    CentralizedWrapper,
    LeaderSelectWrapper,
    ResidualWrapper,
    SafetyFilterWrapper,
)

BACKENDS = ["numpy"] + (["numba"] if simulation.kernels is not None else [])
REPRODUCER = dict(seed=0, options={"scenario": {"dt": 0.04}, "robot_order": [0, 0, 0]})
PARALLEL_REFUSED = [
    REPRODUCER,
    dict(seed=0, options={"scenario": {"dt": 0.04}, "poses": [[0, 0, 0]]}),
    dict(seed=0, options={"scenario": {"dt": -1.0}}),
    dict(seed=0, options={"robot_order": [2, 1, 1]}),
    dict(seed=-1, options={"scenario": {"dt": 0.04}}),
    dict(seed=1.5),
    dict(seed=math.nan),
    dict(seed="7"),
    dict(seed=0, options="x"),
]
BATCHED_REFUSED = [dict(seed=-1), dict(seed=1.5), dict(seed=0, options={"poses": [[0, 0]]}),
                   dict(seed=0, options={"poses": np.full((2, 3, 3), np.nan)}),
                   dict(seed=0, options={"robot_order": [0, 1, 2]})]


def _flat(x):
    """Everything numeric in a (nested) result, for a bitwise comparison."""
    if isinstance(x, dict):
        return [v for k in sorted(x, key=str) for v in [k, *_flat(x[k])]]
    if isinstance(x, (list, tuple)):
        return [v for item in x for v in _flat(item)]
    if isinstance(x, np.ndarray) and x.dtype != object:
        return [x.dtype.str, x.shape, x.tobytes()]
    if isinstance(x, np.ndarray):
        return _flat(list(x))
    if isinstance(x, float):
        return [np.float64(x).tobytes()]
    return [repr(x)]


def _twins(make, steps, act):
    """Two envs made alike, reset with seed 3, stepped ``steps`` times alike."""
    envs = [make(), make()]
    for e in envs:
        e.reset(seed=3)
        for _ in range(steps):
            e.step(act(e))
    return envs


def _same_from_now(a, b, act, steps=4):
    for _ in range(steps):
        assert _flat(a.step(act(a))) == _flat(b.step(act(b)))


def _sim(env):
    while getattr(env, "sim", None) is None:
        env = env.env if hasattr(env, "env") else env.unwrapped
    return env.sim


def _parallel_act(env):
    return {a: np.array([0.3, -0.2]) for a in env.possible_agents}


def _aec_act(env):
    return np.array([0.3, -0.2])


MAKERS = {
    "parallel": (lambda b: formation_env.parallel_env("paper", backend=b), _parallel_act),
    "aec": (lambda b: formation_env.env("paper", backend=b), _aec_act),
    "residual": (lambda b: ResidualWrapper(formation_env.parallel_env("paper", backend=b)),
                 _parallel_act),
    "safety": (lambda b: SafetyFilterWrapper(formation_env.parallel_env("paper", backend=b)),
               _parallel_act),
    "centralized": (lambda b: CentralizedWrapper(formation_env.parallel_env("paper", backend=b)),
                    lambda e: np.tile([0.3, -0.2], 3)),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", list(MAKERS))
@pytest.mark.parametrize("call", PARALLEL_REFUSED, ids=lambda c: repr(c)[:60])
def test_a_refused_reset_leaves_the_env_as_it_was(kind, backend, call):
    make, act = MAKERS[kind]
    a, b = _twins(lambda: make(backend), 5, act)
    with pytest.raises(ValueError) as err:
        a.reset(**call)
    assert len(str(err.value)) < 400  # a bounded message
    sim_a, sim_b = _sim(a), _sim(b)
    assert np.array_equal(sim_a.state, sim_b.state) and np.array_equal(sim_a.time, sim_b.time)
    _same_from_now(a, b, act)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("kind", list(MAKERS))
def test_a_refused_first_reset_leaves_the_env_unreset(kind, backend):
    make, act = MAKERS[kind]
    env = make(backend)
    with pytest.raises(ValueError):
        env.reset(**REPRODUCER)
    with pytest.raises(ValueError, match="reset"):
        env.step(act(env))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("safety", [False, True], ids=["batched", "safety"])
@pytest.mark.parametrize("call", BATCHED_REFUSED, ids=lambda c: repr(c)[:60])
def test_a_refused_batched_reset_leaves_the_env_as_it_was(backend, safety, call):
    def make():
        env = BatchedFormationEnv("paper", 2, backend=backend)
        return SafetyFilterWrapper(env) if safety else env

    def act(env):
        return np.tile([0.3, -0.2], (2, 3, 1))

    a, b = _twins(make, 5, act)
    with pytest.raises(ValueError):
        a.reset(**call)
    _same_from_now(a, b, act)


@pytest.mark.parametrize("seed", [-1, 1.5, math.nan, "0", True])
def test_leader_and_centralized_resets_refuse_bad_seeds_with_a_value_error(seed):
    """Issue 27, 7: gymnasium.error.Error from gymnasium.Env.reset, after nothing was checked."""
    for env in (LeaderSelectWrapper("paper"), CentralizedWrapper("paper")):
        with pytest.raises(ValueError, match="seed: expected None or a non-negative integer"):
            env.reset(seed=seed)
