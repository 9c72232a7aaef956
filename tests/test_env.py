"""The PettingZoo envs (parallel and AEC), the reference policy and the registry."""

from __future__ import annotations

import functools
import pickle
import re
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import data_equivalence
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    seed_test,
    state_test,
)

import formation_env
from formation_env.core import safety, spec
from formation_env.core.simulation import Simulation
from formation_env.envs.parallel import FormationParallelEnv, env, parallel_env

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = formation_env.builtin_scenarios()
PAPER_LEADERS = ["robot_0", "robot_1", "robot_2"]
FLOAT32_ACTION_TOL = 1e-6  # normalised torque: the policy sees float32 observations
FLOAT32_STATE_TOL = 1e-5  # m, rad, m/s over a whole episode
RANDOM_ROLLOUT_STEPS = 500


def noisy_reference_actions(policy, obs, rng, noise=0.1):
    """The reference policy plus seeded noise: stays on track, yet exercises the actions."""
    return {a: np.clip(v + rng.normal(0.0, noise, 2), -1, 1).astype(np.float32)
            for a, v in policy(obs).items()}


def rollout(e, seed, steps, action_seed=0):
    """``steps`` steps of noisy reference actions; returns the list of step outputs."""
    rng = np.random.default_rng(action_seed)
    policy = formation_env.ReferencePolicy(e)
    obs, infos = e.reset(seed=seed)
    out = [(obs, infos)]
    for _ in range(steps):
        if not e.agents:
            break
        result = e.step(noisy_reference_actions(policy, obs, rng))
        obs = result[0]
        out.append(result)
    return out


# --- PettingZoo's test battery, over every built-in scenario ----------------------------------


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.filterwarnings("ignore:reset options")  # parallel_api_test passes {"options": 1}
def test_parallel_api(scenario):
    parallel_api_test(parallel_env(scenario), num_cycles=200)


@pytest.mark.parametrize("scenario", SCENARIOS)
@pytest.mark.filterwarnings("ignore:reset options")
def test_aec_api(scenario):
    api_test(env(scenario), num_cycles=60)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_seed(scenario):
    parallel_seed_test(functools.partial(parallel_env, scenario))
    seed_test(functools.partial(env, scenario), num_cycles=40)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_max_cycles(scenario):
    module = types.SimpleNamespace(parallel_env=functools.partial(parallel_env, scenario),
                                   env=functools.partial(env, scenario))
    max_cycles_test(module)


def test_max_cycles_on_the_package():
    max_cycles_test(formation_env)  # formation_env.parallel_env / .env, as PettingZoo expects


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_state(scenario):
    state_test(env(scenario), parallel_env(scenario), num_cycles=20)


# --- determinism -----------------------------------------------------------------------------


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_500_steps_deterministic(scenario):
    """parallel_seed_test only compares one step; this compares 500, bit for bit."""
    a = rollout(parallel_env(scenario, terminate_on_collision=False, info_mode="full"), seed=7,
                steps=500)
    b = rollout(parallel_env(scenario, terminate_on_collision=False, info_mode="full"), seed=7,
                steps=500)
    assert len(a) == len(b) == 501
    for step_a, step_b in zip(a, b, strict=True):
        assert data_equivalence(step_a, step_b)
    switches = [ev for out in a[1:] for ev in out[4]["robot_0"]["switch_events"]]
    if scenario == "paper":
        assert [ev["new_leader"] for ev in switches] == ["robot_1"]  # B entered at t = 12.05 s


def test_seed_changes_disturbed_episode():
    disturbed = [s for s in SCENARIOS
                 if formation_env.load_scenario(s).disturbance.active]
    if not disturbed:
        pytest.skip("no built-in scenario with disturbances yet")
    e = parallel_env(disturbed[0])
    a = rollout(e, seed=1, steps=50)
    b = rollout(e, seed=2, steps=50)
    assert not np.array_equal(a[-1][0]["robot_0"], b[-1][0]["robot_0"])


def test_reseeding_the_same_env_repeats_the_episode():
    e = parallel_env("paper_disturbed" if "paper_disturbed" in SCENARIOS else "paper")
    first = rollout(e, seed=3, steps=20)
    rollout(e, seed=None, steps=20)  # an unseeded episode in between
    again = rollout(e, seed=3, steps=20)
    assert data_equivalence(first, again)


# --- spaces, observations, state -------------------------------------------------------------


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_observations_stay_in_space_under_random_actions(scenario):
    """Up to 500 steps of uniform random torques (no collision termination): every
    observation and state is inside its space, and equals the core's, clipped."""
    e = parallel_env(scenario, max_cycles=RANDOM_ROLLOUT_STEPS, terminate_on_collision=False)
    rng = np.random.default_rng(0)
    obs, _ = e.reset(seed=0)
    space = e.observation_space("robot_0")
    low, high = space.low, space.high
    steps = clipped = 0
    while e.agents:
        actions = {a: rng.uniform(-1, 1, 2).astype(np.float32) for a in e.agents}
        obs, rewards, *_ = e.step(actions)
        steps += 1
        raw = e.unwrapped.sim.observe()[0].astype(np.float32)
        expected = np.clip(raw, low, high)
        clipped += int((expected != raw).any())
        for i, a in enumerate(e.possible_agents):
            assert obs[a].dtype == np.float32
            assert space.contains(obs[a]), (a, steps)
            np.testing.assert_array_equal(obs[a], expected[i])
            assert np.isfinite(rewards[a])
        assert e.state_space.contains(e.state())
    assert steps == min(RANDOM_ROLLOUT_STEPS, e.unwrapped.scenario.max_steps)
    assert clipped < steps  # the bounds are not hit all the time


def test_spaces_match_the_core_layout():
    e = parallel_env("paper")
    n, t = 3, 3
    size = len(spec.OWN) + t + len(spec.NEIGHBOUR) * (n - 1)
    assert e.observation_space("robot_0").shape == (size,) == (23,)
    np.testing.assert_array_equal(e.observation_space("robot_2").high,
                                  [bound for _, bound in spec.ObservationLayout(n, t).columns()])
    assert e.action_space("robot_1").shape == (2,)
    assert e.action_space("robot_1").dtype == np.float32
    np.testing.assert_array_equal(e.action_space("robot_1").low, [-1, -1])
    assert e.state_space.shape == (12 * n + n + 3 + 1,)
    assert np.isfinite(e.state_space.low).all() and np.isfinite(e.state_space.high).all()


def test_state_layout():
    e = parallel_env("paper")
    e.reset(seed=0)
    for _ in range(10):
        e.step({a: np.zeros(2, np.float32) for a in e.agents})
    state = e.state()
    sim = e.unwrapped.sim
    rows = state[:36].reshape(3, 12)
    np.testing.assert_allclose(rows[:, :5], sim.state[0], rtol=1e-6, atol=1e-6)
    pose_r, ref = sim.references()
    np.testing.assert_allclose(rows[:, 5:8], pose_r[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(rows[:, 8:], ref[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(state[36:39], [1, 0, 0])  # red leads in A
    np.testing.assert_array_equal(state[39:42], [1, 0, 0])  # zone A active
    assert state[42] == pytest.approx(10 * 0.05 / 40.0)


def test_metadata_and_attributes():
    e = parallel_env("paper")
    assert e.metadata["name"] == "formation_v1"
    assert e.metadata["render_modes"] == ["human", "rgb_array"]
    assert e.metadata["is_parallelizable"] is True
    assert e.metadata["render_fps"] == 20
    assert e.possible_agents == PAPER_LEADERS
    assert e.unwrapped.dt == 0.05
    assert e.unwrapped.torque_limit == 10.0
    assert e.max_cycles == e.unwrapped.scenario.max_steps == 800
    a = env("paper")
    assert a.unwrapped.dt == 0.05 and a.unwrapped.torque_limit == 10.0


# --- steps, rewards, infos, episode end ------------------------------------------------------


def test_reference_policy_reproduces_the_paper_run():
    """From observations alone the policy equals the core's built-in controller, step by step
    and over the whole trajectory; with it the paper's Fig. 5 run completes: zones A, B, C led
    by red, green, pink, no collision, ended by termination at the path's end."""
    e = parallel_env("paper", info_mode="full")
    obs, infos = e.reset(seed=0)
    policy = formation_env.ReferencePolicy(e)
    core = Simulation("paper", 1)
    core.reset(seeds=[0])
    worst_action = worst_state = 0.0
    high = e.observation_space("robot_0").high
    leaders, zones_seen, switches, steps = [infos["robot_0"]["leader"]], ["A"], [], 0
    while e.agents:
        actions = policy(obs)
        builtin = np.clip(e.unwrapped.sim.reference_torques()[0] / e.unwrapped.torque_limit,
                          -1, 1)
        got = np.stack([actions[a] for a in e.possible_agents])
        worst_action = max(worst_action, np.abs(got - builtin).max())
        obs, rewards, terms, truncs, infos = e.step(actions)
        core.step(core.reference_torques())
        worst_state = max(worst_state, np.abs(core.state - e.unwrapped.sim.state).max())
        raw = e.unwrapped.sim.observe()[0]
        assert (np.abs(raw) <= high).all()  # the bounds never clip a reference run
        steps += 1
        info = infos["robot_0"]
        assert not info["collision"]
        if info["leader"] != leaders[-1]:
            leaders.append(info["leader"])
        if info["zone"] != zones_seen[-1]:
            zones_seen.append(info["zone"])
        switches += info["switch_events"]
    assert worst_action < FLOAT32_ACTION_TOL
    assert worst_state < FLOAT32_STATE_TOL
    assert leaders == PAPER_LEADERS
    assert zones_seen == ["A", "B", "C"]
    assert [(s["from_zone"], s["to_zone"], s["old_leader"], s["new_leader"]) for s in switches] \
        == [("A", "B", "robot_0", "robot_1"), ("B", "C", "robot_1", "robot_2")]
    assert switches[0]["time"] == pytest.approx(12.05)
    assert steps == core.steps[0] == 800
    assert all(terms.values()) and not any(truncs.values())
    assert infos["robot_2"]["tracking_error"] < 1e-3
    assert infos["robot_0"]["formation_error"] < 1e-2
    assert all(r > 0 for r in rewards.values())  # task bonus outweighs the tiny penalties


def test_reference_policy_on_batched_arrays():
    core = Simulation("paper", 4)
    core.reset(seeds=[0, 1, 2, 3], poses=np.array([[[-4, 0, 0], [-5.5, 2, 0], [-5.5, -2, 0]],
                                                    [[-4, 1, 0.3], [-6, 2, 0], [-5, -3, 0]],
                                                    [[-3, 0, 0], [-5, 1, 1], [-5, -1, -1]],
                                                    [[-4, 0, 3], [-6, 3, 0], [-6, -3, 0]]]))
    policy = formation_env.ReferencePolicy(core)
    obs = core.observe().astype(np.float32)
    batched = policy.act(obs)
    assert batched.shape == (4, 3, 2) and batched.dtype == np.float32
    expected = np.clip(core.reference_torques() / core.torque_limit, -1, 1)
    np.testing.assert_allclose(batched, expected, atol=FLOAT32_ACTION_TOL)
    flat = policy.act(obs.reshape(12, -1)).reshape(4, 3, 2)
    np.testing.assert_array_equal(flat, batched)
    as_dict = policy({f"robot_{i}": obs[1, i] for i in range(3)})
    np.testing.assert_array_equal(np.stack(list(as_dict.values())), batched[1])
    with pytest.raises(ValueError, match="obs"):
        policy.act(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="env"):
        formation_env.ReferencePolicy(object())


def test_infos_hold_the_documented_figures():
    assert "cost" not in parallel_env("paper").reset(seed=0)[1]["robot_0"]  # asked for only
    e = parallel_env("paper", info_mode="full", safety_cost=True)
    obs, infos = e.reset(seed=0)
    keys = {"pose", "velocity", "zone", "active_zone", "leader", "min_separation", "collision",
            "tracking_error", "formation_error", "task_led", "switch_events", "cost"}
    assert set(infos) == set(e.possible_agents)
    assert all(set(i) == keys for i in infos.values())
    assert infos["robot_0"]["pose"] == (-4.0, 0.0, 0.0)
    assert infos["robot_1"]["velocity"] == (0.0, 0.0)
    policy = formation_env.ReferencePolicy(e)
    rects = [z.rect for z in e.unwrapped.scenario.zones]
    names = [z.name for z in e.unwrapped.scenario.zones]
    for _ in range(300):
        obs, rewards, _, _, infos = e.step(policy(obs))
        poses = np.array([infos[a]["pose"] for a in e.possible_agents])
        np.testing.assert_array_equal(poses, e.unwrapped.sim.state[0, :, :3])
        gaps = [np.linalg.norm(poses[i, :2] - poses[j, :2]) for i in range(3) for j in range(i)]
        assert infos["robot_0"]["min_separation"] == pytest.approx(min(gaps), rel=1e-12)
        cx, cy = poses[:, :2].mean(0)
        inside = [n for n, (x, y, w, h) in zip(names, rects, strict=True)
                  if x <= cx < x + w and y <= cy < y + h]
        assert infos["robot_1"]["zone"] == (inside[0] if inside else None)
        assert infos["robot_2"]["leader"] == f"robot_{int(e.unwrapped.sim.leader[0])}"
        m = e.unwrapped.sim.measurements()
        sim = e.unwrapped.sim
        cost = safety.violation_cost(sim.state[0], sim.d, sim.barrier)
        for i, a in enumerate(e.possible_agents):
            assert infos[a]["tracking_error"] == pytest.approx(m["tracking_error"][0, i])
            assert infos[a]["cost"] == cost[i] >= 0.0
    assert infos["robot_0"]["zone"] == "B"  # the centre entered B at t = 12.05 s


def test_fresh_objects_every_step():
    e = parallel_env("paper", info_mode="full")
    obs0, info0 = e.reset(seed=0)
    obs1, _, _, _, info1 = e.step({a: np.zeros(2, np.float32) for a in e.agents})
    assert obs0["robot_0"] is not obs1["robot_0"]
    assert info0["robot_0"] is not info1["robot_0"]
    assert info1["robot_0"] is not info1["robot_1"]
    assert info1["robot_0"]["switch_events"] is not info1["robot_1"]["switch_events"]
    obs1["robot_0"][:] = 0.0
    assert np.any(obs1["robot_1"] != 0.0)


def test_rewards_are_the_core_rewards():
    e = parallel_env("paper")
    e.reset(seed=0)
    actions = {"robot_0": np.array([0.5, -0.2], np.float32),
               "robot_1": np.array([3.0, 1.0], np.float32),  # clipped to (1, 1)
               "robot_2": np.array([0.0, 0.0], np.float32)}
    _, rewards, *_ = e.step(actions)
    sim = e.unwrapped.sim
    applied = np.array([[[0.5, -0.2], [1.0, 1.0], [0.0, 0.0]]], dtype=np.float32)
    expected = sim.rewards(sim.measurements(), applied.astype(float))[0]
    np.testing.assert_allclose([rewards[a] for a in e.possible_agents], expected, rtol=1e-12)


def test_out_of_range_actions_are_clipped():
    big, unit = parallel_env("paper"), parallel_env("paper")
    big.reset(seed=0)
    unit.reset(seed=0)
    for k in range(20):
        sign = 1.0 if k % 2 else -1.0
        out_big = big.step({a: np.array([5.0 * sign, -7.0], np.float32) for a in big.agents})
        out_unit = unit.step({a: np.array([sign, -1.0], np.float32) for a in unit.agents})
        assert data_equivalence(out_big, out_unit)


def test_collision_terminates_when_configured():
    # axle midpoints (-0.8, 0) and (0, 0.5): 0.94 m apart, bodies 1.1 m wide
    poses = [[0.0, 0.0, 0.0], [-0.8, 0.5, np.pi], [-5.0, 4.0, 0.0]]
    e = parallel_env("paper")
    e.reset(seed=0, options={"poses": poses})
    _, _, terms, truncs, infos = e.step({a: np.zeros(2, np.float32) for a in e.agents})
    assert infos["robot_0"]["collision"] and all(terms.values()) and not any(truncs.values())
    assert e.agents == []
    free = parallel_env("paper", terminate_on_collision=False)
    free.reset(seed=0, options={"poses": poses})
    _, _, terms, _, infos = free.step({a: np.zeros(2, np.float32) for a in free.agents})
    assert infos["robot_0"]["collision"] and not any(terms.values())


def test_truncation_at_max_cycles():
    e = parallel_env("paper", max_cycles=5)
    obs, _ = e.reset(seed=0)
    for k in range(5):
        obs, _, terms, truncs, _ = e.step(formation_env.ReferencePolicy(e)(obs))
        assert not any(terms.values())
        assert all(truncs.values()) == (k == 4)
    assert e.agents == []


def test_reset_poses_option():
    poses = [[-4.0, 0.5, 0.1], [-6.0, 2.5, -0.2], [-6.0, -2.5, 7.0]]
    e = parallel_env("paper")
    _, infos = e.reset(seed=0, options={"poses": poses})
    assert infos["robot_0"]["pose"] == pytest.approx((-4.0, 0.5, 0.1), abs=1e-15)
    assert infos["robot_2"]["pose"][2] == pytest.approx(7.0 - 2 * np.pi)  # wrapped
    assert all(i["velocity"] == (0.0, 0.0) for i in infos.values())
    _, infos = e.reset(seed=0)
    assert infos["robot_0"]["pose"] == (-4.0, 0.0, 0.0)  # the next reset uses the scenario's


def test_reset_scenario_option_applies_to_that_episode():
    e = parallel_env("paper")
    e.reset(seed=0, options={"scenario": {"control": {"reform_time": 2.0}, "dt": 0.1}})
    assert e.unwrapped.scenario.control.reform_time == 2.0
    assert e.unwrapped.dt == 0.1 and e.max_cycles == 400
    e.reset(seed=0)
    assert e.unwrapped.scenario.control.reform_time == 0.0
    assert e.unwrapped.dt == 0.05 and e.max_cycles == 800
    override = {"scenario": {"control": {"reform_time": 2.0}}}
    e.reset(seed=0, options=override)
    first = e.unwrapped.scenario
    override["scenario"]["control"]["reform_time"] = 3.0  # the env keeps its own copy
    e.reset(seed=0, options={"scenario": {"control": {"reform_time": 2.0}}})
    assert e.unwrapped.scenario is first  # same overrides: not parsed again


def test_constructor_overrides():
    e = parallel_env("paper", dt=0.1, control={"repulsion_gain": 2.0})
    assert e.unwrapped.dt == 0.1
    assert e.unwrapped.scenario.control.repulsion_gain == 2.0
    assert e.max_cycles == 400


# --- bad input -------------------------------------------------------------------------------


def zero_actions(**replace):
    actions = {f"robot_{i}": np.zeros(2, np.float32) for i in range(3)}
    actions.update(replace)
    return actions


BAD_ACTIONS = {
    "nan": (zero_actions(robot_1=np.array([np.nan, 0.0], np.float32)), "robot_1.*finite"),
    "inf": (zero_actions(robot_2=np.array([0.0, np.inf])), "robot_2.*finite"),
    "long": (zero_actions(robot_0=np.zeros(3, np.float32)), r"robot_0.*shape \(2,\)"),
    "scalar": (zero_actions(robot_1=np.float32(0.5)), r"robot_1.*shape \(2,\)"),
    "matrix": (zero_actions(robot_1=np.zeros((1, 2))), r"robot_1.*shape \(2,\)"),
    "strings": (zero_actions(robot_2=np.array(["1", "0"])), "robot_2.*dtype"),
    "complex": (zero_actions(robot_0=np.array([1j, 0])), "robot_0.*dtype"),
    "none": (zero_actions(robot_1=None), "robot_1.*dtype"),
    "ragged": (zero_actions(robot_1=[1.0, [2.0, 3.0]]), "robot_1"),
    "missing": ({"robot_0": np.zeros(2), "robot_2": np.zeros(2)}, "missing agent 'robot_1'"),
    "unknown": (zero_actions(robot_9=np.zeros(2)), "unknown agent 'robot_9'"),
    "not a dict": ([np.zeros(2)] * 3, "actions: expected a dict"),
}


@pytest.mark.parametrize("case", list(BAD_ACTIONS))
def test_bad_actions_raise_naming_the_agent(case):
    actions, message = BAD_ACTIONS[case]
    e = parallel_env("paper")
    e.reset(seed=0)
    before = e.unwrapped.sim.state.copy()
    with pytest.raises(ValueError, match=message):
        e.step(actions)
    np.testing.assert_array_equal(e.unwrapped.sim.state, before)  # nothing was applied
    e.step(zero_actions())  # still usable


def test_aec_bad_action_names_the_agent():
    a = env("paper")
    a.reset(seed=0)
    a.step(np.zeros(2, np.float32))
    with pytest.raises(ValueError, match="robot_1"):  # checked as it is given
        a.step(np.array([np.nan, 0.0], np.float32))
    assert a.agent_selection == "robot_1"  # not recorded: robot_1 acts again
    a.step(np.zeros(2, np.float32))
    a.step(np.zeros(2, np.float32))
    assert a.agent_selection == "robot_0"  # the cycle completed


def test_step_outside_an_episode_raises():
    a = env("paper")  # PettingZoo's order wrapper would raise an AssertionError here
    with pytest.raises(ValueError, match=r"step: call reset\(\) before the first step"):
        a.step(np.zeros(2, np.float32))
    a.reset(seed=0)
    a.step(np.zeros(2, np.float32))
    e = parallel_env("paper", max_cycles=2)
    with pytest.raises(ValueError, match="reset"):
        e.step(zero_actions())
    e.reset(seed=0)
    e.step(zero_actions())
    e.step(zero_actions())
    assert e.agents == []
    with pytest.raises(ValueError, match="episode has ended"):
        e.step(zero_actions())
    with pytest.raises(ValueError, match="episode has ended"):
        e.step({})
    e.reset(seed=0)
    e.step(zero_actions())  # fine again after reset


BAD_RESETS = {
    "seed": (dict(seed=-1), "seed"),
    "float seed": (dict(seed=1.5), "seed"),
    "options type": (dict(options=[1, 2]), "options: expected a dict"),
    "poses shape": (dict(options={"poses": [[0, 0, 0]]}), r"options\['poses'\].*shape \(3, 3\)"),
    "poses nan": (dict(options={"poses": [[0, 0, 0], [0, 2, np.nan], [0, 4, 0]]}),
                  r"options\['poses'\]\[1\]"),
    "poses text": (dict(options={"poses": "north"}), r"options\['poses'\]"),
    "poses far": (dict(options={"poses": [[0, 0, 0], [0, 2, 0], [1e6, 4, 0]]}),
                  r"options\['poses'\]"),
    "scenario type": (dict(options={"scenario": "paper"}), r"options\['scenario'\]"),
    "scenario field": (dict(options={"scenario": {"dt": -1.0}}), r"options\['scenario'\].*dt"),
    "scenario key": (dict(options={"scenario": {"control": {"gain": 1}}}), "gain"),
    "scenario robots": (dict(options={"scenario": {"robots": [
        {"name": "a", "skills": ["survey", "sampling", "manipulation"]}]}}),
                        r"options\['scenario'\].*robots"),
}


@pytest.mark.parametrize("case", list(BAD_RESETS))
def test_bad_reset_arguments_raise_naming_the_field(case):
    kwargs, message = BAD_RESETS[case]
    e = parallel_env("paper")
    with pytest.raises(ValueError, match=message):
        e.reset(**kwargs)


def test_unknown_reset_option_warns():
    e = parallel_env("paper")
    with pytest.warns(UserWarning, match="colour"):
        e.reset(seed=0, options={"colour": "blue"})


@pytest.mark.parametrize("kwargs, message", [
    (dict(render_mode="ascii"), "render_mode"),
    (dict(max_cycles=0), "max_cycles"),
    (dict(max_cycles=2.5), "max_cycles"),
    (dict(scenario="no_such_scenario"), "scenario"),
    (dict(dt=-0.1), "dt"),
])
def test_bad_constructor_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        parallel_env(**kwargs)


def test_unknown_agent_space_lookup():
    with pytest.raises(ValueError, match="robot_7"):
        parallel_env("paper").observation_space("robot_7")


# --- AEC, pickling, registry -----------------------------------------------------------------


def test_aec_matches_parallel():
    par, aec = parallel_env("paper"), env("paper")
    obs, _ = par.reset(seed=4)
    aec.reset(seed=4)
    rng = np.random.default_rng(1)
    policy = formation_env.ReferencePolicy(par)
    for _ in range(30):
        actions = noisy_reference_actions(policy, obs, rng)
        for agent in aec.possible_agents:
            assert aec.agent_selection == agent
            aec.step(actions[agent])
        obs, rewards, *_ = par.step(actions)
        for agent in par.possible_agents:
            np.testing.assert_array_equal(aec.observe(agent), obs[agent])
            assert aec.rewards[agent] == rewards[agent]
    assert data_equivalence(aec.state(), par.state())


def test_pickle_round_trip_gives_the_same_episode():
    e = parallel_env("paper", max_cycles=100, control={"reform_time": 1.0})
    copy = pickle.loads(pickle.dumps(e))
    assert isinstance(copy, FormationParallelEnv)
    assert copy.max_cycles == 100 and copy.unwrapped.scenario.control.reform_time == 1.0
    assert data_equivalence(rollout(e, seed=5, steps=100), rollout(copy, seed=5, steps=100))
    aec = pickle.loads(pickle.dumps(env("paper", max_cycles=3)))
    aec.reset(seed=0)
    cycles = sum(1 for _ in aec.agent_iter() if aec.step(
        None if any(aec.last()[2:4]) else np.zeros(2, np.float32)) is None)
    assert cycles == 3 * 3 + 3  # three cycles of three agents, then the three dead steps


SUBPROCESS_ROLLOUT = """
import pickle, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
env = pickle.loads(sys.stdin.buffer.read())
obs, _ = env.reset(seed=11)
rng = np.random.default_rng(0)
out = []
for _ in range(100):
    actions = {a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in env.agents}
    obs, rewards, *_ = env.step(actions)
    out.append((obs, rewards))
sys.stdout.buffer.write(pickle.dumps(out))
"""


def test_copy_in_a_subprocess_gives_the_same_episode():
    e = parallel_env("paper", dt=0.04)
    result = subprocess.run([sys.executable, "-c", SUBPROCESS_ROLLOUT, str(ROOT)],
                            input=pickle.dumps(e), capture_output=True, check=True, timeout=120)
    theirs = pickle.loads(result.stdout)
    obs, _ = e.reset(seed=11)
    rng = np.random.default_rng(0)
    for their_obs, their_rewards in theirs:
        actions = {a: rng.uniform(-0.3, 0.3, 2).astype(np.float32) for a in e.agents}
        obs, rewards, *_ = e.step(actions)
        assert data_equivalence((obs, rewards), (their_obs, their_rewards))
    assert len(theirs) == 100


def test_registry_guarded_for_pettingzoo_before_1_27():
    """PettingZoo < 1.27 (AgileRL's pin) has no registry: the package imports, registers
    nothing and says so; 1.27+ registers."""
    has_registry = hasattr(pettingzoo, "parallel_registry")
    assert formation_env.register_builtin_scenarios() is has_registry
    assert formation_env.parallel_env("paper").reset(seed=0)[0]["robot_0"].shape == (
        formation_env.parallel_env("paper").observation_space("robot_0").shape)


@pytest.mark.skipif(not hasattr(pettingzoo, "make"), reason="PettingZoo < 1.27: no registry")
def test_registered_in_pettingzoo():
    for name in SCENARIOS:
        par = pettingzoo.make("parallel", f"formation_env/{name}-v1")
        assert isinstance(par, FormationParallelEnv)
        assert par.unwrapped.scenario.name == formation_env.load_scenario(name).name
        aec = pettingzoo.make("aec", f"formation_env/{name}-v1", max_cycles=7)
        assert isinstance(aec, pettingzoo.AECEnv) and aec.unwrapped.max_cycles == 7
    latest = pettingzoo.make("parallel", "formation_env/paper")  # unversioned: the latest
    assert latest.unwrapped.scenario.name == "paper"


def test_docstring_documents_every_observation_and_info():
    module = sys.modules["formation_env.envs.parallel"]
    assert isinstance(module, types.ModuleType) and callable(formation_env.env)
    doc = module.__doc__
    # the observation table: index, name and bound of every own column, then the neighbours'
    rows = re.findall(r"^(\d+)\s+``(\w+)``.*?\s(\d+)$", doc, re.M)
    assert [(int(k), name, float(b)) for k, name, b in rows] == [
        (k, f.name, f.bound) for k, f in enumerate(spec.OWN)]
    for f in spec.NEIGHBOUR:
        assert re.search(rf"``{f.name}``.*\s{f.bound:g}$", doc, re.M), f.name
    _, infos = parallel_env("paper").reset(seed=0)
    for key in infos["robot_0"]:
        assert f"``{key}``" in doc, key


def test_no_warnings_in_a_normal_episode():
    e = parallel_env("paper", max_cycles=50)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        rollout(e, seed=0, steps=50)
