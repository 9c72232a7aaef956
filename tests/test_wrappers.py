"""Wrappers: residual (ParallelEnv and SB3 VecEnv), leader selection, centralized."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import formation_env
from formation_env.wrappers import (
    CentralizedWrapper,
    LeaderSelectWrapper,
    ResidualParallelEnv,
    ResidualWrapper,
)


def _slot_vec_env(scenario, num_envs, seed, max_cycles):
    return formation_env.make_sb3_vec_env(scenario, num_envs=num_envs, seed=seed,
                                          max_cycles=max_cycles)


# A fast leader-choice scenario: the paper's line through zones A, B, C at 2 m/s (10 s), with
# every task shared by two robots; two decisions per episode.
FAST_LEADER = dict(env="paper", path={"speed": 2.0}, robots=[
    dict(name="red", color="#d62728", skills=["survey", "sampling"]),
    dict(name="green", color="#2ca02c", skills=["sampling", "manipulation"]),
    dict(name="pink", color="#e377c2", skills=["manipulation", "survey"])])


# --- residual ------------------------------------------------------------------------------------


@pytest.mark.parametrize("features", [(), ("reference", "disturbance", "integral")])
def test_zero_residual_is_reference_policy_bit_for_bit(features):
    # 320 steps include the zone switch at t = 13.6 s and its re-formation transient
    plain = formation_env.parallel_env("paper_disturbed", max_cycles=320)  # numeric infos
    policy = formation_env.ReferencePolicy(plain)
    wrapped = ResidualWrapper(formation_env.parallel_env("paper_disturbed", max_cycles=320),
                              scale=0.5, features=features)
    assert isinstance(wrapped, ResidualParallelEnv)
    o1, _ = plain.reset(seed=7)
    o2, _ = wrapped.reset(seed=7)
    zero = {a: np.zeros(2, np.float32) for a in wrapped.possible_agents}
    k, switches = len(o1["robot_0"]), 0
    while plain.agents:
        actions = policy(o1)
        o1, r1, t1, tr1, i1 = plain.step(actions)
        o2, r2, t2, tr2, i2 = wrapped.step(zero)
        switches += i1["robot_0"]["switch_events"]
        for a in plain.possible_agents:
            assert np.array_equal(o1[a], o2[a][:k])
            assert r1[a] == r2[a] and t1[a] == t2[a] and tr1[a] == tr2[a]
            assert np.array_equal(actions[a], i2[a]["action"])
    assert switches == 1
    assert np.array_equal(plain.unwrapped.sim.state, wrapped.unwrapped.sim.state)


def test_residual_is_scaled_and_added_before_clipping():
    env = ResidualWrapper(formation_env.parallel_env("paper", max_cycles=5), scale=0.25,
                          features=("reference",))
    obs, _ = env.reset(seed=0)
    ref = formation_env.ReferencePolicy(env)
    raw = {a: o[:-2] for a, o in obs.items()}
    residual = {a: np.array([1.0, -0.6], np.float32) for a in env.possible_agents}
    _, _, _, _, infos = env.step(residual)
    for a in env.possible_agents:
        expected = np.clip(ref.act(raw[a]) + 0.25 * np.array([1.0, -0.6]), -1, 1)
        # the reference feature is the clipped reference action
        assert np.allclose(obs[a][-2:], ref.act(raw[a]))
        assert np.allclose(infos[a]["action"], expected, atol=1e-6)


def test_residual_rejects_bad_arguments():
    env = formation_env.parallel_env("paper")
    with pytest.raises(ValueError, match="features"):
        ResidualWrapper(env, features=("integrall",))
    with pytest.raises(ValueError, match="scale"):
        ResidualWrapper(env, scale=-1.0)


def test_zero_residual_batched_vec_env_bit_for_bit():
    """The SB3 VecEnv of robot slots: same observations (raw part), rewards and dones as the
    ReferencePolicy on an identical VecEnv, across automatic resets."""
    a = _slot_vec_env("paper_disturbed", 3, 11, 60)
    b = ResidualWrapper(_slot_vec_env("paper_disturbed", 3, 11, 60), scale=0.3)
    policy = formation_env.ReferencePolicy("paper_disturbed")
    oa, ob = a.reset(), b.reset()
    k = oa.shape[1]
    assert b.observation_space.shape == (k + 6,)
    assert np.array_equal(oa, ob[:, :k])
    resets = 0
    for _ in range(130):
        a.step_async(policy.act(oa))
        b.step_async(np.zeros((b.num_envs, 2), np.float32))
        oa, ra, da, ia = a.step_wait()
        ob, rb, db, ib = b.step_wait()
        assert np.array_equal(oa, ob[:, :k]) and np.array_equal(ra, rb)
        assert np.array_equal(da, db)
        for i in np.flatnonzero(db):
            assert np.array_equal(ia[i]["terminal_observation"],
                                  ib[i]["terminal_observation"][:k])
            # features restart with the new episode
            assert np.all(ob[i, k + 2:] == 0.0)
        resets += int(db.any())
    assert resets == 2


# --- leader selection ----------------------------------------------------------------------------


def test_action_mask_marks_exactly_robots_without_the_skill():
    w = LeaderSelectWrapper("six_robots", max_cycles=400)
    for seed in (0, 1, 2):
        obs, info = w.reset(seed=seed)
        sc = w.scenario
        zone = sc.zones[[z.name for z in sc.zones].index(info["zone"])]
        expected = np.array([zone.task in r.skills for r in sc.robots])
        assert np.array_equal(w.action_masks(), expected)
        assert 0 < expected.sum() < w.num_robots
        assert info["capable"] == np.flatnonzero(expected).tolist()
        assert np.array_equal(obs[4:8 * w.num_robots:8], expected.astype(np.float32))


def test_leader_choice_is_applied_and_specialist_reproduces_the_plain_env():
    w = LeaderSelectWrapper("six_robots", shuffle_robots=False, max_cycles=700)
    w.reset(seed=0)
    other = [i for i in np.flatnonzero(w.action_masks()) if i != w.rule_action("specialist")][0]
    _, _, _, _, info = w.step(other)
    assert info["leader"] == other == int(w.sim.leader[0])
    # the paper's rule at every decision = the plain env under ReferencePolicy
    w.reset(seed=0)
    done = False
    while not done:
        _, _, term, trunc, _ = w.step(w.rule_action("specialist"))
        done = term or trunc
    env = formation_env.parallel_env("six_robots", max_cycles=700)
    policy = formation_env.ReferencePolicy(env)
    obs, _ = env.reset(seed=0)
    while env.agents:
        obs, *_ = env.step(policy(obs))
    assert np.array_equal(env.unwrapped.sim.state, w.sim.state)


# --- checkers ------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id, kwargs", [
    ("formation_env/Centralized-v0", {"max_cycles": 40}),
    ("formation_env/CentralizedResidual-v0", {"max_cycles": 40}),
    ("formation_env/LeaderSelect-v0", FAST_LEADER),
])
def test_single_agent_wrappers_pass_the_checkers(env_id, kwargs):
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = gym.make(env_id, **kwargs)
    check_env(env.unwrapped, skip_render_check=True)
    sb3_check_env(env.unwrapped, warn=False)
    env.close()


def test_centralized_concatenates_agents():
    w = CentralizedWrapper("paper", max_cycles=3)
    obs, info = w.reset(seed=0)
    n = len(w.agents)
    assert obs.shape == (n * w.parallel_env.unwrapped.sim.obs_size,)
    assert w.action_space.shape == (2 * n,)
    policy = formation_env.ReferencePolicy(w.parallel_env)
    per_agent = {a: o for a, o in zip(w.agents, np.split(obs, n))}
    _, reward, term, trunc, info = w.step(np.concatenate(list(policy(per_agent).values())))
    assert np.isfinite(reward) and not term and not trunc
    assert set(info["agents"]) == set(w.agents)


def test_residual_parallel_env_passes_the_pettingzoo_api_test():
    from pettingzoo.test import parallel_api_test

    env = ResidualWrapper(formation_env.parallel_env("paper_disturbed", max_cycles=50))
    with pytest.warns(UserWarning, match="not used"):  # the test passes an unknown option
        parallel_api_test(env, num_cycles=60)
    assert env.state().shape == env.unwrapped.state_space.shape


def test_zero_residual_follows_scenario_overrides_given_at_reset():
    """The residual's reference controller takes the episode's gains, not the constructor's."""
    env = ResidualWrapper(formation_env.parallel_env("paper"))
    plain = formation_env.parallel_env("paper")
    options = {"scenario": {"control": {"k": [2.0, 3.0, 1.0], "K": [2.0, 2.0]}}}
    env.reset(seed=0, options=options)
    obs, _ = plain.reset(seed=0, options=options)
    policy = formation_env.ReferencePolicy(plain)
    for _ in range(50):
        _, _, _, _, info = env.step({a: np.zeros(2) for a in env.possible_agents})
        obs, _, _, _, plain_info = plain.step(policy(obs))
        for a in env.possible_agents:
            assert info[a]["pose"] == plain_info[a]["pose"]
