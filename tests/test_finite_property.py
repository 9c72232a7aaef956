"""Accepted means finite (issue 27, 6): any scenario the schema accepts gives finite states,
rewards and reference actions for a whole short episode.  The physical parameters have ranges
(``formation_env/scenario/schema.py``) for that: ``model.torque_limit = 1e308``, mass,
inertia or wheel_radius 1e-308, half_axle 1e308 gave a non-finite state at step 0;
``torque_bias``, ``torque_amplitude``, ``torque_frequency`` ``[0, 1e308]`` too;
``reward.collision = 1e308`` gave -inf and ``repulsion_range = 1e308`` NaN reference actions.
Hypothesis draws every key of the model, control, disturbance and reward tables, mostly at
the ends of their ranges, and the episode runs to its end or 60 steps."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import load_scenario

STEPS = 60


def _in(low, high, log=True):
    """Mostly the ends of ``[low, high]`` (where things break), else anywhere in it."""
    ends = st.sampled_from([low, high])
    inside = (st.floats(np.log10(low), np.log10(high)).map(lambda e: 10.0 ** e) if log and low > 0
              else st.floats(low, high))
    return st.one_of(ends, inside)


def _range(low, high, log=True):
    return st.tuples(_in(low, high, log), _in(low, high, log)).map(sorted).map(list)


TABLES = st.fixed_dictionaries({
    "model": st.fixed_dictionaries({}, optional={
        "mass": _in(0.1, 1e4), "inertia": _in(1e-3, 1e4), "wheel_radius": _in(1e-3, 10.0),
        "half_axle": _in(1e-2, 100.0), "d": _in(1e-2, 100.0), "body_radius": _in(1e-6, 100.0),
        "torque_limit": _in(1e-6, 1e7)}),
    "control": st.fixed_dictionaries({}, optional={
        "k": st.lists(_in(1e-6, 1e4), min_size=3, max_size=3),
        "K": st.lists(_in(1e-6, 1e4), min_size=2, max_size=2),
        "repulsion_gain": _in(0.0, 1e4, log=False), "repulsion_range": _in(1e-6, 100.0)}),
    "disturbance": st.fixed_dictionaries({}, optional={
        "payload": _range(-0.9, 10.0, log=False), "viscous": _range(0.0, 1e4, log=False),
        "coulomb": _range(0.0, 1e4, log=False), "torque_bias": _range(0.0, 10.0, log=False),
        "torque_amplitude": _range(0.0, 10.0, log=False),
        "torque_frequency": _range(0.0, 1e3, log=False)}),
    "reward": st.fixed_dictionaries({}, optional={
        "tracking": _in(0.0, 1e6, log=False), "formation": _in(0.0, 1e6, log=False),
        "separation": _in(0.0, 1e6, log=False), "effort": _in(0.0, 1e6, log=False),
        "collision": _in(1.0, 1e6)}),
    "substeps": st.sampled_from([1, 1000]),
})


def _accepted(overrides):
    try:
        return load_scenario("paper_disturbed", **overrides)
    except ValueError:
        return None  # refused: fine, with a message (other tests check those)


def _episode_is_finite(scenario):
    env = formation_env.BatchedFormationEnv(scenario, 1, max_cycles=STEPS)
    policy = formation_env.ReferencePolicy(env)
    obs, _ = env.reset(seed=0)
    for _ in range(STEPS):
        action = policy.act(obs)
        assert np.isfinite(action).all(), "reference action"
        obs, reward, term, trunc, info = env.step(action)
        assert np.isfinite(obs).all() and np.isfinite(env.sim.state).all(), "state"
        assert np.isfinite(reward).all(), "reward"
        if term[0] or trunc[0]:
            break


@settings(max_examples=60, deadline=None, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(TABLES)
def test_any_accepted_scenario_gives_a_finite_episode(overrides):
    scenario = _accepted(overrides)
    if scenario is not None:
        _episode_is_finite(scenario)


@pytest.mark.parametrize("overrides, key", [
    (dict(model={"torque_limit": 1e308}), "model.torque_limit"),
    (dict(model={"mass": 1e-308}), "model.mass"),
    (dict(model={"inertia": 1e-308}), "model.inertia"),
    (dict(model={"wheel_radius": 1e-308}), "model.wheel_radius"),
    (dict(model={"half_axle": 1e308}), "model.half_axle"),
    (dict(disturbance={"torque_bias": [0, 1e308]}), "disturbance.torque_bias[1]"),
    (dict(disturbance={"torque_amplitude": [0, 1e308]}), "disturbance.torque_amplitude[1]"),
    (dict(disturbance={"torque_frequency": [0, 1e308]}), "disturbance.torque_frequency[1]"),
    (dict(reward={"collision": 1e308}), "reward.collision"),
    (dict(control={"repulsion_range": 1e308}), "control.repulsion_range"),
    (dict(path={"type": "waypoints", "points": [[0, 0], [1e308, 0]]}), "path.points"),
])
def test_the_reported_non_finite_cases_are_refused(overrides, key):
    with pytest.raises(ValueError) as err:
        load_scenario("paper_disturbed", **overrides)
    assert f": {key}: must be" in str(err.value), err.value
