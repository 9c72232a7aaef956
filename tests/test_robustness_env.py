"""Hostile actions and determinism of the envs (issue 7), property-based (hypothesis) where it fits.

Actions, on the ParallelEnv, the AEC env, the batched env, the SB3 VecEnv and the wrappers:
every way of getting an action wrong (NaN, inf, wrong shape or dtype, ragged lists, ``None``,
objects, tensors that refuse conversion, missing or extra agents) is refused with a
``ValueError`` naming the agent or the field, and the env is left exactly as it was (the next
valid step gives what a fresh env with the same seed and actions gives); everything else
(NumPy arrays of any int, float or bool dtype, Python lists and tuples, torch tensors, any
finite magnitude) is accepted and gives exactly what passing ``clip(a, -1, 1)`` as float64 gives.

Determinism: the same seed gives the same episode in another process, after pickling
mid-episode, in SB3's ``SubprocVecEnv`` against ``DummyVecEnv``, and through
``reset(seed=None)``.  Not repeated here: the batched env against separate ParallelEnvs, bit for
bit (``tests/test_vector.py::test_batched_equals_parallel_envs_*``), the SB3 ``FormationVecEnv``
pickled mid-episode (``test_vector.py::test_vec_env_pickles_and_continues_identically``) and a
fresh ParallelEnv copied into a subprocess (``test_env.py::test_copy_in_a_subprocess_...``).
"""

from __future__ import annotations

import collections
import functools
import math
import os
import pickle
import subprocess
import sys
import types
from decimal import Decimal
from fractions import Fraction
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import data_equivalence
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import formation_env
from formation_env.envs.batched import BatchedFormationEnv, make_sb3_vec_env
from formation_env.envs.parallel import env as aec_env
from formation_env.envs.parallel import parallel_env
from formation_env.wrappers import CentralizedWrapper, LeaderSelectWrapper, ResidualWrapper

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "paper_disturbed"  # disturbances drawn from the seed, so the seed matters
AGENTS = [f"robot_{i}" for i in range(3)]
B, N = 2, 3  # batched envs: environments, robots
FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# Simulation fields that make up an env's state (plus the generators and the drawn plant)
STATE_FIELDS = ("state", "time", "steps", "leader", "active_zone", "current_zone", "slots",
                "offset_start", "offset_target", "switch_time", "disturbance")


def sim_state(sim):
    """A comparable copy of everything a step could change."""
    out = {name: np.copy(getattr(sim, name)) for name in STATE_FIELDS}
    out["plant"] = [np.copy(x) for x in sim.plant]
    out["rngs"] = [None if g is None else g.bit_generator.state for g in sim.np_random]
    return out


def assert_same_state(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if k == "rngs":
            assert a[k] == b[k]
        elif k == "plant":
            assert all(np.array_equal(x, y) for x, y in zip(a[k], b[k], strict=True))
        else:
            assert np.array_equal(a[k], b[k]), k


def clipped(value):
    """What an accepted action means: float64, clipped to [-1, 1]."""
    return np.clip(np.asarray(value, dtype=np.float64), -1.0, 1.0)


def calm_actions(rng, shape=(2,)):
    return rng.uniform(-0.4, 0.4, shape)


# --- per-agent action values ---------------------------------------------------------------------

NEAR = st.floats(-1.5, 1.5)
ANY_FINITE = st.floats(allow_nan=False, allow_infinity=False)  # up to +-1.8e308: clipped
NUMBER = st.one_of(NEAR, ANY_FINITE)
F32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
F16 = st.floats(width=16, allow_nan=False, allow_infinity=False)


def two(elements):
    return st.tuples(elements, elements)


# Accepted: any array-like of two finite numbers (bool counts as 0/1, as Box.contains does).
EXTREME = st.sampled_from([np.finfo(float).max, -np.finfo(float).max, 1e308, -1e308])
GOOD = st.one_of(
    two(NUMBER).map(np.array),
    two(EXTREME).map(list),  # their sum overflows: the finiteness check must not
    two(F32).map(lambda p: np.array(p, np.float32)),
    two(F16).map(lambda p: np.array(p, np.float16)),
    two(NUMBER).map(list),
    two(NUMBER).map(tuple),
    two(st.integers(-3, 3)).map(list),
    two(st.integers(-2**63, 2**63 - 1)).map(lambda p: np.array(p, np.int64)),
    two(st.integers(0, 255)).map(lambda p: np.array(p, np.uint8)),
    two(st.booleans()).map(np.array),
    two(st.booleans()).map(list),
    two(NEAR).map(lambda p: [np.float32(p[0]), np.float64(p[1])]),
    two(NEAR).map(lambda p: torch.tensor(p)),
)


class Unconvertible:
    """An object whose conversion to an array fails with an error of its own."""

    def __array__(self, dtype=None, copy=None):
        raise RuntimeError("no array for you")

    def __repr__(self):
        return "Unconvertible()"


def nonfinite_pair(bad, other, first, container):
    pair = (bad, other) if first else (other, bad)
    return container(pair)


NONFINITE = st.builds(nonfinite_pair, st.sampled_from([math.nan, math.inf, -math.inf]), NEAR,
                      st.booleans(),
                      st.sampled_from([np.array, list, tuple,
                                       lambda p: np.array(p, np.float32),
                                       lambda p: np.array(p, np.float16),
                                       lambda p: torch.tensor(p)]))
WRONG_SHAPE = st.sampled_from([
    lambda: np.zeros(0), lambda: np.zeros(1), lambda: np.zeros(3), lambda: np.zeros((2, 1)),
    lambda: np.zeros((1, 2)), lambda: np.zeros((2, 2)), lambda: 0.5, lambda: np.float32(0.5),
    lambda: np.array(0.5), lambda: 1, lambda: True, lambda: [], lambda: [[0.0, 0.0]],
    lambda: [0.1, 0.2, 0.3], lambda: torch.zeros(3),
]).map(lambda make: make())
NOT_NUMBERS = st.sampled_from([  # wrong dtype, or no array at all
    lambda: np.array(["1", "0"]), lambda: ["0.5", "0.5"], lambda: "ab", lambda: b"ab",
    lambda: np.array([1j, 0]), lambda: [1 + 0j, 0.0], lambda: np.array([1.0, 0.0], object),
    lambda: None, lambda: {}, lambda: {"right": 1.0, "left": 0.0}, lambda: {0.1, 0.2},
    lambda: [Decimal("0.1"), Decimal("0.2")], lambda: [Fraction(1, 2), 0], lambda: [10**30, 0],
    lambda: np.array(["2020-01-01", "2020-01-02"], "datetime64[D]"),
    lambda: np.array([1, 2], "timedelta64[s]"), lambda: object(), lambda: Unconvertible(),
    lambda: [1.0, [2.0, 3.0]], lambda: [[1, 2], [3]], lambda: [np.zeros((2, 2)), np.zeros((2, 3))],
    lambda: torch.zeros(2, requires_grad=True), lambda: (x for x in (0.1, 0.2)),
]).map(lambda make: make())
BAD = st.one_of(NONFINITE.map(lambda v: (v, "finite")), WRONG_SHAPE.map(lambda v: (v, "shape")),
                NOT_NUMBERS.map(lambda v: (v, "expected 2 numbers")))

# Containers of the per-agent actions that are fine, and ways to get the dict itself wrong
CONTAINERS = st.sampled_from([
    dict, types.MappingProxyType,
    lambda d: collections.OrderedDict(reversed(list(d.items()))),
    lambda d: {np.str_(k): v for k, v in d.items()},
])
EXTRA_KEYS = st.sampled_from(["robot_3", "robot_-1", "ROBOT_0", "robot_0 ", 0, None,
                              ("robot_0",)])


def object_array(d):
    out = np.empty(len(d), dtype=object)  # filled, not converted
    for k, v in enumerate(d.values()):
        out[k] = v
    return out


NOT_A_DICT = st.sampled_from([list, tuple, object_array, lambda d: None, lambda d: "robot_0",
                              lambda d: list(d.items())])


def warm_up(envs, steps, rng):
    """The same valid steps on every env of ``envs`` (ParallelEnvs)."""
    for _ in range(steps):
        actions = {a: calm_actions(rng) for a in AGENTS}
        for e in envs:
            e.step(actions)


# --- the ParallelEnv -----------------------------------------------------------------------------


@FAST
@given(data=st.data(), seed=st.integers(0, 2**32), warmup=st.integers(0, 3))
def test_parallel_env_refuses_bad_actions_unchanged_and_clips_the_rest(data, seed, warmup):
    e, fresh = parallel_env(SCENARIO), parallel_env(SCENARIO)
    e.reset(seed=seed)
    fresh.reset(seed=seed)
    rng = np.random.default_rng(seed)
    warm_up([e, fresh], warmup, rng)

    all_good = data.draw(st.booleans())
    values, expected = {}, None  # expected: the error message pattern, None if accepted
    for a in AGENTS:
        if all_good or data.draw(st.booleans()):
            values[a] = data.draw(GOOD)
        else:
            values[a], reason = data.draw(BAD)
            expected = expected or rf"actions\['{a}'\]: .*{reason}"
    actions = data.draw(CONTAINERS)(values)
    corruption = data.draw(st.sampled_from([None, None, "missing", "extra", "not a dict"]))
    if corruption == "missing":
        gone = data.draw(st.lists(st.sampled_from(AGENTS), min_size=1, unique=True))
        actions = {a: v for a, v in values.items() if a not in gone}
        if data.draw(st.booleans()):
            actions[data.draw(EXTRA_KEYS)] = np.zeros(2)
        expected = rf"actions: (unknown agent .* and )?missing agent '{min(gone)}'"
    elif corruption == "extra":
        actions = dict(values)
        actions[data.draw(EXTRA_KEYS)] = data.draw(st.one_of(GOOD, BAD.map(lambda t: t[0])))
        expected = "actions: unknown agent"
    elif corruption == "not a dict":
        actions = data.draw(NOT_A_DICT)(values)
        expected = "actions: expected a dict"

    before = sim_state(e.sim)
    if expected is None:
        result = e.step(actions)
        assert data_equivalence(result, fresh.step({a: clipped(v) for a, v in values.items()}))
    else:
        with pytest.raises(ValueError, match=expected):
            e.step(actions)
        assert_same_state(sim_state(e.sim), before)  # nothing was applied
        assert e.agents == AGENTS
    # and the env goes on exactly like a fresh one given only the valid actions
    valid = {a: calm_actions(rng) for a in AGENTS}
    assert data_equivalence(e.step(valid), fresh.step(valid))
    assert data_equivalence(e.state(), fresh.state())


def test_huge_actions_are_clipped_without_warnings():
    """The finiteness check must not overflow: 1e308 + 1e308 is inf, but each is finite."""
    e, ref = parallel_env(SCENARIO), parallel_env(SCENARIO)
    e.reset(seed=1)
    ref.reset(seed=1)
    huge = {"robot_0": [1e308, 1e308], "robot_1": np.array([-1e308, 1e308]),
            "robot_2": np.full(2, np.finfo(np.float32).max, np.float32)}
    with np.errstate(all="raise"):  # an overflow inside the check would raise here
        result = e.step(huge)
    assert data_equivalence(result, ref.step({a: clipped(v) for a, v in huge.items()}))


def test_python_lists_are_actions_but_not_a_dict_of_them():
    """Decided: an agent's action may be any array-like of two numbers (lists, tuples, numpy
    scalars, ints, bools); the actions themselves must be a mapping from agent names."""
    e, ref = parallel_env("paper"), parallel_env("paper")
    e.reset(seed=0)
    ref.reset(seed=0)
    as_lists = {"robot_0": [0.5, -0.25], "robot_1": (1, 0), "robot_2": [True, False]}
    as_arrays = {"robot_0": np.array([0.5, -0.25]), "robot_1": np.array([1.0, 0.0]),
                 "robot_2": np.array([1.0, 0.0])}
    assert data_equivalence(e.step(as_lists), ref.step(as_arrays))
    with pytest.raises(ValueError, match="actions: expected a dict"):
        e.step(list(as_lists.values()))


def test_step_refusals_outside_an_episode_leave_it_resettable():
    e = parallel_env("paper", max_cycles=1)
    with pytest.raises(ValueError, match="reset"):
        e.step({a: None for a in AGENTS})
    e.reset(seed=0)
    e.step({a: np.zeros(2) for a in AGENTS})
    with pytest.raises(ValueError, match="episode has ended"):
        e.step({a: [np.nan, 0] for a in AGENTS})
    fresh = parallel_env("paper", max_cycles=1)
    assert data_equivalence(e.reset(seed=3), fresh.reset(seed=3))


# --- the AEC env -------------------------------------------------------------------------------


@settings(FAST, max_examples=30)
@given(data=st.data(), seed=st.integers(0, 2**32))
def test_aec_env_refuses_a_bad_action_at_once_and_the_agent_acts_again(data, seed):
    a_env, par = aec_env(SCENARIO), parallel_env(SCENARIO)
    a_env.reset(seed=seed)
    par.reset(seed=seed)
    sim = a_env.unwrapped.sim
    for _ in range(2):  # two cycles
        accepted = {}
        for agent in AGENTS:
            for _ in range(data.draw(st.integers(0, 2))):
                value, reason = data.draw(BAD)
                before = sim_state(sim)
                with pytest.raises(ValueError, match=rf"actions\['{agent}'\]: .*{reason}"):
                    a_env.step(value)
                assert a_env.agent_selection == agent  # not recorded: it acts again
                assert_same_state(sim_state(sim), before)
            value = data.draw(GOOD)
            a_env.step(value)
            accepted[agent] = clipped(value)
        obs, rewards, terms, truncs, infos = par.step(accepted)
        assert a_env.agent_selection == AGENTS[0]
        for agent in AGENTS:
            assert np.array_equal(a_env.observe(agent), obs[agent])
            assert a_env.rewards[agent] == rewards[agent]
            assert data_equivalence(a_env.infos[agent], infos[agent])
            assert (a_env.terminations[agent], a_env.truncations[agent]) == (terms[agent],
                                                                              truncs[agent])


def test_aec_env_dead_steps_take_none_only():
    a_env = aec_env("paper", max_cycles=1)
    a_env.reset(seed=0)
    for _ in AGENTS:
        a_env.step(np.zeros(2))
    assert all(a_env.truncations.values())
    with pytest.raises(ValueError, match=r"actions\['robot_0'\]: the agent is done"):
        a_env.step(np.zeros(2))
    for _ in AGENTS:
        a_env.step(None)
    assert a_env.agents == []


# --- the batched env and the SB3 VecEnv ----------------------------------------------------------

NUMERIC_DTYPES = [np.float64, np.float32, np.float16, np.int64, np.uint8, np.bool_]


def batch_elements(dtype):
    return {np.float64: NUMBER, np.float32: F32, np.float16: F16, np.bool_: st.booleans(),
            np.int64: st.integers(-2**63, 2**63 - 1), np.uint8: st.integers(0, 255)}[dtype]


@st.composite
def good_batch(draw):
    dtype = draw(st.sampled_from(NUMERIC_DTYPES))
    arr = draw(hnp.arrays(dtype, (B, N, 2), elements=batch_elements(dtype)))
    if draw(st.booleans()):
        arr = arr.reshape(B * N, 2)  # slot rows, as SB3 gives them
    container = draw(st.sampled_from(["array", "list", "torch"]))
    if container == "list":
        return arr.tolist()
    if container == "torch" and dtype in (np.float64, np.float32, np.int64, np.bool_):
        return torch.from_numpy(arr.copy())
    return arr


@st.composite
def nonfinite_batch(draw):
    arr = draw(hnp.arrays(np.float64, (B, N, 2), elements=NEAR))
    flat = draw(st.lists(st.integers(0, arr.size - 1), min_size=1, max_size=4, unique=True))
    for k in flat:
        arr[np.unravel_index(k, arr.shape)] = draw(st.sampled_from([math.nan, math.inf,
                                                                     -math.inf]))
    first = min(flat) // 2
    b, i = divmod(first, N)
    value = arr.reshape(B * N, 2) if draw(st.booleans()) else arr
    if draw(st.booleans()):
        value = value.tolist()
    return value, rf"actions\[{b}, {i}\] \(env {b}, robot_{i}\): expected finite"


WRONG_BATCH_SHAPE = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=7).filter(
    lambda s: s not in ((B, N, 2), (B * N, 2))).map(np.zeros)
NOT_A_BATCH = st.sampled_from([
    lambda: np.full((B, N, 2), "0.5"), lambda: np.full((B * N, 2), 1 + 0j),
    lambda: np.full((B, N, 2), None), lambda: None, lambda: {}, lambda: "actions",
    lambda: np.zeros((B, N, 2)).astype(object), lambda: [[[Decimal(0)] * 2] * N] * B,
    lambda: [[[10**30, 0]] * N] * B, lambda: [[0.0, 0.0]] * (B * N - 1) + [[0.0]],
    lambda: Unconvertible(), lambda: torch.zeros((B * N, 2), requires_grad=True),
    lambda: np.zeros((B, N, 2), "datetime64[s]"),
]).map(lambda make: make())
BAD_BATCH = st.one_of(nonfinite_batch(), WRONG_BATCH_SHAPE.map(lambda v: (v, "actions: .*shape")),
                      NOT_A_BATCH.map(lambda v: (v, "actions: expected numbers")))


class Sb3Stepper:
    """An SB3 FormationVecEnv seen through the batched env's step signature."""

    def __init__(self, seed):
        self.venv = make_sb3_vec_env(SCENARIO, num_envs=B, seed=seed)
        self.sim = self.venv.batched.sim
        self.venv.reset()

    def step(self, actions):
        return self.venv.step(actions)


def make_stepper(kind, seed):
    if kind == "sb3":
        return Sb3Stepper(seed)
    venv = BatchedFormationEnv(SCENARIO, B)
    venv.reset(seed=seed)
    return venv


@pytest.mark.parametrize("kind", ["batched", "sb3"])
@settings(FAST, max_examples=30)
@given(data=st.data(), seed=st.integers(0, 2**32), warmup=st.integers(0, 3))
def test_vector_envs_refuse_bad_actions_unchanged_and_clip_the_rest(kind, data, seed, warmup):
    venv, fresh = make_stepper(kind, seed), make_stepper(kind, seed)
    rng = np.random.default_rng(seed)
    for _ in range(warmup):
        actions = calm_actions(rng, (B, N, 2))
        venv.step(actions)
        fresh.step(actions)
    before = sim_state(venv.sim)
    if data.draw(st.booleans()):
        value = data.draw(good_batch())
        result = venv.step(value)
        meant = clipped(np.asarray(value, dtype=np.float64)).reshape(B, N, 2)
        assert data_equivalence(result, fresh.step(meant))
    else:
        value, message = data.draw(BAD_BATCH)
        with pytest.raises(ValueError, match=message):
            venv.step(value)
        assert_same_state(sim_state(venv.sim), before)
    valid = calm_actions(rng, (B, N, 2))
    assert data_equivalence(venv.step(valid), fresh.step(valid))


def test_sb3_vec_env_refuses_none_and_keeps_going():
    venv = make_sb3_vec_env("paper", num_envs=B, seed=0)
    venv.reset()
    with pytest.raises(ValueError, match="actions: expected numbers"):
        venv.step_async(None)
    with pytest.raises(ValueError, match="step_async"):
        venv.step_wait()  # nothing pending
    venv.step_async(np.zeros(5))
    with pytest.raises(ValueError, match=r"actions: expected shape \(2, 3, 2\).* or \(6, 2\)"):
        venv.step_wait()
    with pytest.raises(ValueError, match="step_async"):  # the refused actions were dropped
        venv.step_wait()
    obs, *_ = venv.step(np.zeros((B * N, 2), np.float32))
    assert obs.shape == (B * N, venv.obs_dim)


# --- wrappers ----------------------------------------------------------------------------------

BAD_FLAT = {  # CentralizedWrapper actions (6,) and the message they must raise
    "nan": (np.array([0, 0, np.nan, 0, 0, 0]), r"action\[2\] \(robot_1\): expected finite"),
    "inf as float32": (np.array([0, 0, 0, 0, 0, np.inf], np.float32),
                       r"action\[5\] \(robot_2\): expected finite"),
    "short": (np.zeros(5), r"action: expected shape \(6,\)"),
    "matrix of 4": (np.zeros((2, 2)), r"action: expected shape \(6,\)"),
    "matrix of 6": (np.zeros((3, 2)), r"action: expected shape \(6,\)"),  # not reshaped
    "strings": (np.full(6, "0.1"), "action: expected 6 numbers"),
    "complex": (np.full(6, 1j), "action: expected 6 numbers"),
    "none": (None, "action: expected 6 numbers"),
    "object": (object(), "action: expected 6 numbers"),
    "unconvertible": (Unconvertible(), "action: expected 6 numbers"),
    "ragged": ([[0.0] * 3, [0.0] * 2, [0.0]], "action: expected 6 numbers"),
}


@pytest.mark.parametrize("case", list(BAD_FLAT))
def test_centralized_wrapper_refuses_bad_actions_unchanged(case):
    w, fresh = gym.make("formation_env/Centralized-v0"), gym.make("formation_env/Centralized-v0")
    w.reset(seed=0)
    fresh.reset(seed=0)
    sim = w.unwrapped.parallel_env.sim
    before = sim_state(sim)
    value, message = BAD_FLAT[case]
    with pytest.raises(ValueError, match=message):
        w.step(value)
    assert_same_state(sim_state(sim), before)
    valid = np.full(6, 0.2, np.float32)
    assert data_equivalence(w.step(valid), fresh.step(valid))


def test_centralized_wrapper_clips_huge_actions_instead_of_overflowing_float32():
    """1e39 is finite but not a float32: it must be clipped like in the env, not become inf."""
    w, ref = CentralizedWrapper("paper"), CentralizedWrapper("paper")
    w.reset(seed=0)
    ref.reset(seed=0)
    huge = np.array([1e39, -1e300, 0.5, 2.0, -3.0, 10**30], dtype=np.float64)
    assert data_equivalence(w.step(huge), ref.step(np.clip(huge, -1, 1).astype(np.float32)))
    as_list = [0.1, -0.2, 0.3, True, 0, 1]  # lists and ints are actions too
    assert data_equivalence(w.step(as_list), ref.step(np.array(as_list, np.float32)))


@pytest.mark.parametrize("value, message", [
    ([np.nan, 0.0], r"robot_1.*finite"), ("ab", r"robot_1.*expected 2 numbers"),
    (object(), r"robot_1.*expected 2 numbers"), ([[1, 2], [3]], r"robot_1.*expected 2 numbers"),
    (np.zeros(3), r"robot_1.*shape"),
])
def test_residual_wrapper_refuses_like_the_env(value, message):
    w = ResidualWrapper(parallel_env(SCENARIO))
    w.reset(seed=0)
    before = sim_state(w.unwrapped.sim)
    with pytest.raises(ValueError, match=message):
        w.step({"robot_0": np.zeros(2), "robot_1": value, "robot_2": np.zeros(2)})
    assert_same_state(sim_state(w.unwrapped.sim), before)
    with pytest.raises(ValueError, match="missing agent 'robot_2'"):
        w.step({"robot_0": np.zeros(2), "robot_1": np.zeros(2)})


def test_residual_wrapper_clips_huge_residuals():
    w, ref = ResidualWrapper(parallel_env(SCENARIO)), ResidualWrapper(parallel_env(SCENARIO))
    w.reset(seed=0)
    ref.reset(seed=0)
    huge = {"robot_0": [1e308, -1e308], "robot_1": np.array([5, -5]), "robot_2": (0.5, 0.25)}
    assert data_equivalence(w.step(huge), ref.step({a: clipped(v) for a, v in huge.items()}))


@pytest.mark.parametrize("value", [np.full((B * N, 2), np.nan), np.zeros(5),
                                   np.full((B * N, 2), "1"), None, Unconvertible(),
                                   [[1, 2], [3]]], ids=["nan", "short", "text", "none",
                                                        "unconvertible", "ragged"])
def test_residual_vec_env_refuses_before_its_features_move(value):
    def make():
        venv = ResidualWrapper(make_sb3_vec_env(SCENARIO, num_envs=B, seed=3))
        venv.reset()
        return venv

    venv, fresh = make(), make()
    step = np.full((B * N, 2), 0.3, np.float32)
    assert data_equivalence(venv.step(step), fresh.step(step))
    with pytest.raises(ValueError, match=r"actions(\[0\] \(slot 0\))?: expected (finite|shape)"):
        venv.step(value)
    for _ in range(3):  # the observer and integral features carry on as if nothing happened
        assert data_equivalence(venv.step(-step), fresh.step(-step))
    huge = np.full((B * N, 2), 1e300)
    assert data_equivalence(venv.step(huge), fresh.step(np.ones((B * N, 2))))


def test_leader_select_refuses_non_indices():
    w = LeaderSelectWrapper("six_robots", max_cycles=300)
    w.reset(seed=0)
    before = sim_state(w.sim)
    for value in (None, "1", 1.5, math.nan, math.inf, -1, 6, np.array([[1, 2]]), object()):
        with pytest.raises(ValueError, match=r"action: expected a robot index 0\.\.5"):
            w.step(value)
        assert_same_state(sim_state(w.sim), before)
    ref = LeaderSelectWrapper("six_robots", max_cycles=300)
    ref.reset(seed=0)
    assert data_equivalence(w.step(np.int64(2)), ref.step(2.0))  # integral values are fine


# --- reset options ------------------------------------------------------------------------------

BAD_POSES = {
    "text": "north", "numeric text": [["0", "0", "0"]] * N, "object": object(),
    "unconvertible": Unconvertible(), "ragged": [[0, 0, 0], [1, 1], [2, 2, 2]],
    "complex": np.zeros((N, 3), complex), "nan": [[0, 0, 0], [0, 2, np.nan], [0, 4, 0]],
    "inf": np.full((N, 3), np.inf), "too far": [[0, 0, 0], [0, 2, 0], [1e6, 4, 0]],
    "shape": np.zeros((N, 2)), "scalar": 0.0,
}


@pytest.mark.parametrize("kind", ["parallel", "batched"])
@pytest.mark.parametrize("case", list(BAD_POSES))
def test_bad_reset_poses_are_refused_and_leave_the_env_as_it_was(kind, case):
    e = parallel_env(SCENARIO) if kind == "parallel" else BatchedFormationEnv(SCENARIO, B)
    e.reset(seed=0)
    before = sim_state(e.sim)
    with pytest.raises(ValueError, match=r"options\['poses'\]"):
        e.reset(seed=1, options={"poses": BAD_POSES[case]})
    assert_same_state(sim_state(e.sim), before)


# --- determinism ---------------------------------------------------------------------------------

# Run here and in a fresh interpreter (with another hash seed): the same code, the same numbers.
EPISODE_CODE = '''
import numpy as np
import formation_env


def episode(seed, steps=600):
    """A ParallelEnv episode (reference policy plus seeded noise, ends and unseeded resets
    included) and a batched run; every number as arrays."""
    env = formation_env.parallel_env("paper_disturbed", max_cycles=280)
    policy = formation_env.ReferencePolicy(env)
    rng = np.random.default_rng(seed)
    names = env.possible_agents
    obs, infos = env.reset(seed=seed)
    rows = {k: [] for k in ("obs", "rewards", "pose", "velocity", "min_separation",
                            "formation_error", "tracking_error", "leader", "ends", "switches",
                            "disturbance")}
    for _ in range(steps):
        actions = {a: v + rng.normal(0.0, 0.2, 2) for a, v in policy(obs).items()}
        obs, rewards, terms, truncs, infos = env.step(actions)
        first = infos[names[0]]
        rows["obs"].append([obs[a] for a in names])
        rows["rewards"].append([rewards[a] for a in names])
        rows["pose"].append([infos[a]["pose"] for a in names])
        rows["velocity"].append([infos[a]["velocity"] for a in names])
        rows["tracking_error"].append([infos[a]["tracking_error"] for a in names])
        rows["min_separation"].append(first["min_separation"])
        rows["formation_error"].append(first["formation_error"])
        rows["leader"].append(first["leader"])  # numeric infos (the default): an index
        rows["switches"].append(first["switch_events"])
        rows["ends"].append((terms[names[0]], truncs[names[0]]))
        rows["disturbance"].append(env.unwrapped.sim.disturbance[0].copy())
        if not env.agents:
            obs, infos = env.reset()  # the episode generator goes on
    batched = formation_env.BatchedFormationEnv("paper_disturbed", 3, max_cycles=40)
    out, _ = batched.reset(seed=seed)
    seen = [out]
    for _ in range(100):
        out, r, *_ = batched.step(rng.uniform(-1.0, 1.0, (3, 3, 2)))
        seen.append(out)
        seen.append(r)
    result = {k: np.array(v) for k, v in rows.items()}
    result["batched"] = np.concatenate([np.ravel(x) for x in seen])
    return result
'''


def run_episode_here(seed):
    namespace = {}
    exec(EPISODE_CODE, namespace)  # noqa: S102 - the same code as the subprocess runs
    return namespace["episode"](seed)


def test_same_seed_same_episode_in_another_process(tmp_path):
    out = tmp_path / "episode.npz"
    code = EPISODE_CODE + "\nimport sys\nnp.savez(sys.argv[1], **episode(int(sys.argv[2])))\n"
    environ = {**os.environ, "PYTHONHASHSEED": "4242",
               "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, "-c", code, str(out), "17"], cwd=tmp_path, env=environ,
                   check=True, timeout=120, capture_output=True)
    theirs = dict(np.load(out))
    ours = run_episode_here(17)
    assert theirs.keys() == ours.keys()
    for k in ours:
        assert ours[k].dtype == theirs[k].dtype and np.array_equal(ours[k], theirs[k]), k
    ends = ours["ends"].any(-1)
    assert ends.sum() == 2 and ours["switches"].sum() >= 2  # resets and switches happened
    starts = np.flatnonzero(ends)[:2] + 1  # each episode drew its own disturbance
    assert not np.array_equal(ours["disturbance"][0], ours["disturbance"][starts[0]])


def test_parallel_env_pickled_mid_episode_continues_identically():
    e = parallel_env(SCENARIO, max_cycles=40)
    obs, _ = e.reset(seed=5)
    rng = np.random.default_rng(0)
    policy = formation_env.ReferencePolicy(e)
    for _ in range(25):
        obs, *_ = e.step(policy(obs))
    copy = pickle.loads(pickle.dumps(e))
    assert copy.agents == e.agents and copy.sim.steps[0] == 25
    for _ in range(60):  # past the end of the episode at 40, and into the next one
        actions = {a: calm_actions(rng) for a in AGENTS}
        if not e.agents:
            assert data_equivalence(e.reset(), copy.reset())  # generators copied too
            continue
        assert data_equivalence(e.step(actions), copy.step(actions))
    assert data_equivalence(e.state(), copy.state())


def test_aec_env_pickled_mid_cycle_continues_identically():
    a = aec_env(SCENARIO)
    a.reset(seed=2)
    for _ in range(4):  # one cycle and one more agent
        a.step(np.full(2, 0.1))
    copy = pickle.loads(pickle.dumps(a))
    assert copy.agent_selection == a.agent_selection == "robot_1"
    for k in range(8):
        value = np.array([0.2, -0.1 * k])
        a.step(value)
        copy.step(value)
        assert data_equivalence(a.last(), copy.last())
    assert data_equivalence(a.state(), copy.state())


def test_batched_env_pickled_mid_episode_continues_identically():
    venv = BatchedFormationEnv(SCENARIO, 3, max_cycles=15)
    venv.reset(seed=9)
    rng = np.random.default_rng(1)
    for _ in range(10):
        venv.step(rng.uniform(-1, 1, (3, N, 2)))
    copy = pickle.loads(pickle.dumps(venv))
    for _ in range(30):  # through autoresets, which use the copied generators
        actions = rng.uniform(-1, 1, (3, N, 2))
        assert data_equivalence(venv.step(actions), copy.step(actions))


def test_gymnasium_made_env_pickled_mid_episode_continues_identically():
    w = gym.make("formation_env/Centralized-v0", env=SCENARIO, max_cycles=30)
    policy = formation_env.ReferencePolicy(SCENARIO)

    def act(obs):  # the paper's controller on the concatenated observations
        return policy.act(obs.reshape(N, -1)).reshape(-1)

    obs, _ = w.reset(seed=4)
    for _ in range(10):
        obs, *_ = w.step(act(obs))
    copy = pickle.loads(pickle.dumps(w))
    for _ in range(20):
        ra = w.step(act(obs))
        assert data_equivalence(ra, copy.step(act(obs)))
        obs = ra[0]
    assert ra[3] and not ra[2]  # truncated at 30, in both


# "module:id" makes gymnasium import formation_env (which registers the id) in a fresh worker
make_centralized = functools.partial(gym.make, "formation_env:formation_env/Centralized-v0",
                                     env=SCENARIO, max_cycles=60)


def vec_rollout(venv, seed, steps=200):
    venv.seed(seed)
    out = [venv.reset()]
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        out.append(venv.step(rng.uniform(-1.2, 1.2, (venv.num_envs, 6)).astype(np.float32)))
    venv.close()
    return out


def test_subproc_vec_env_equals_dummy_vec_env():
    """SB3's SubprocVecEnv (forkserver: SB3's default here, and much faster to start than spawn
    on this machine; fork is unsafe with torch threads) against DummyVecEnv, same seeds, 200
    steps through time-limit ends and collisions (SB3's autoreset: reset() without a seed)."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    sub = vec_rollout(SubprocVecEnv([make_centralized] * 2, start_method="forkserver"), 7)
    dummy = vec_rollout(DummyVecEnv([make_centralized] * 2), 7)
    assert data_equivalence(sub[0], dummy[0])
    dones = 0
    for (o1, r1, d1, i1), (o2, r2, d2, i2) in zip(sub[1:], dummy[1:], strict=True):
        # SB3's own difference: DummyVecEnv keeps rewards in a float32 buffer, SubprocVecEnv
        # stacks the workers' Python floats (float64)
        assert r1.dtype == np.float64 and r2.dtype == np.float32
        assert np.array_equal(r1.astype(np.float32), r2)
        assert np.array_equal(o1, o2) and np.array_equal(d1, d2)
        assert data_equivalence(list(i1), list(i2))
        dones += int(d1.sum())
    assert dones >= 6  # both envs ended episodes a few times
    other = vec_rollout(DummyVecEnv([make_centralized] * 2), 8)
    # the seed matters (the disturbances; the first observation, at rest, is the same)
    assert not np.array_equal([o for o, *_ in other[1:]], [o for o, *_ in dummy[1:]])


def test_unseeded_reset_continues_the_seeded_generator():
    for make in (lambda: parallel_env(SCENARIO), lambda: BatchedFormationEnv(SCENARIO, 2)):
        a, b = make(), make()
        first = a.reset(seed=3)
        assert data_equivalence(first, b.reset(seed=3))
        drawn = sim_state(a.sim)
        for _ in range(3):  # every later unseeded episode is the same in both
            assert data_equivalence(a.reset(), b.reset())
            assert_same_state(sim_state(a.sim), sim_state(b.sim))
        assert not np.array_equal(sim_state(a.sim)["disturbance"], drawn["disturbance"])
    # never seeded: from OS entropy, so two envs differ
    a, b = parallel_env(SCENARIO), parallel_env(SCENARIO)
    a.reset()
    b.reset()
    assert not np.array_equal(a.sim.disturbance, b.sim.disturbance)
