"""The reward cannot be gamed by crashing (issue 14): per-step rewards are bounded as
documented, and an episode ended by a collision never scores above the same scenario's
episode completed by the reference controller, at any crash step, per agent and in the mean.

Why it holds (env.py, "Rewards"): a step without a collision pays ``r_i in (0, 1]``; a step
with a body overlap that ends the episode pays ``-w_collision * (max_steps + 1)`` to every
agent.  An episode crashing at step ``k <= max_steps`` therefore returns at most
``(k - 1) - (max_steps + 1) < 0``, while a completed collision-free episode returns > 0.
The tests check both halves on real episodes of every built-in scenario and of random ones.

Env v2 (issue 25) keeps the collision terms and pays ``[0, 1]`` per step (0 outside the settled
window), so the same bound holds with ``>= 0`` for a completed episode: every test runs on both
reward versions.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import formation_env
from formation_env import load_scenario
from formation_env.core import measures


def reference_returns(scenario):
    """Per-agent returns and per-step rewards of the reference controller's episode."""
    env = formation_env.BatchedFormationEnv(scenario, 1)
    obs, _ = env.reset(seed=0)
    policy = formation_env.ReferencePolicy(env)
    rewards, collided = [], False
    for _ in range(env.max_cycles):
        obs, r, term, trunc, info = env.step(policy.act(obs))
        rewards.append(r[0])
        collided |= bool(info["collision"][0])
        if term[0] or trunc[0]:
            break
    return np.sum(rewards, 0), np.array(rewards), collided


def crash(scenario, gap=0.05, backend=None):
    """An episode in which robots 0 and 1 start ``gap`` apart (bodies) facing each other and
    drive at full torque into each other, the others standing still: per-agent return, steps."""
    sc = load_scenario(scenario)
    env = formation_env.BatchedFormationEnv(sc, 1, backend=backend)
    N, d = sc.num_robots, sc.model.d
    centres = np.stack([np.arange(N) * 5.0, np.zeros(N)], -1)  # body centres, well apart
    centres[1] = centres[0] + [2 * sc.model.body_radius + gap + 1.0, 0.0]
    heading = np.zeros(N)
    heading[1] = np.pi
    # poses are of the reference points, d ahead of the body centre
    poses = np.stack([centres[:, 0] + d * np.cos(heading), centres[:, 1] + d * np.sin(heading),
                      heading], -1)
    env.reset(seed=0, options={"poses": poses})
    action = np.zeros((1, N, 2), np.float32)
    action[0, :2] = 1.0
    total = np.zeros(N)
    for k in range(1, env.max_cycles + 1):
        _, r, term, trunc, info = env.step(action)
        total += r[0]
        if term[0] or trunc[0]:
            return total, k, bool(info["collision"][0])
    return total, env.max_cycles, False


def check(scenario):
    sc = load_scenario(scenario)
    assert sc.terminate_on_collision
    ref_total, ref_steps, ref_collided = reference_returns(sc)
    if ref_collided:  # the reference itself crashed: nothing to compare against
        return
    # bounds of every step without a collision (v2: 0 outside the settled window)
    v2 = sc.reward.version == 2
    assert np.all(ref_steps >= 0.0 if v2 else ref_steps > 0.0) and np.all(ref_steps <= 1.0)
    crash_total, k, collided = crash(sc)
    assert collided and k > 1  # a real crash, after some steps of driving
    assert np.all(crash_total < ref_total) and crash_total.mean() < ref_total.mean()
    # the worst case: a crash on the last possible step after max_steps - 1 perfect steps
    worst = (sc.max_steps - 1) * 1.0 - sc.reward.collision * (sc.max_steps + 1)
    assert worst < 0.0 <= ref_total.min() and (v2 or ref_total.min() > 0.0)


VERSIONS = {1: {}, 2: measures.REWARD_V2}


@pytest.mark.parametrize("version", [1, 2])
@pytest.mark.parametrize("name", formation_env.builtin_scenarios())
def test_crashing_never_pays_on_builtin_scenarios(name, version):
    check(load_scenario(name, reward=VERSIONS[version]))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(base=st.sampled_from(formation_env.builtin_scenarios()),
       speed=st.floats(0.3, 1.0), dt=st.sampled_from([0.05, 0.1]),
       weights=st.fixed_dictionaries(dict(
           tracking=st.floats(0.0, 50.0), formation=st.floats(0.0, 50.0),
           separation=st.floats(0.0, 50.0), effort=st.floats(0.0, 5.0),
           task=st.floats(0.0, 1.0), collision=st.floats(1.0, 10.0),
           version=st.sampled_from([1, 2]), steady_after=st.floats(0.0, 20.0))),
       payload=st.floats(0.0, 0.5))
def test_crashing_never_pays_on_random_scenarios(base, speed, dt, weights, payload):
    sc = load_scenario(base, dt=dt, substeps=2 if dt > 0.05 else 1, path={"speed": speed},
                       reward=weights,
                       disturbance={"payload": [0.0, payload]})
    check(sc)


def test_reward_weights_that_would_break_the_guarantee_are_refused():
    with pytest.raises(ValueError, match="collision"):
        load_scenario("paper", reward={"collision": 0.5})
    with pytest.raises(ValueError, match="task"):
        load_scenario("paper", reward={"task": 1.5})


@pytest.mark.parametrize("version", [1, 2])
def test_crash_rewards_are_the_same_on_both_backends(version):
    pytest.importorskip("numba")
    sc = load_scenario("paper_disturbed", reward=VERSIONS[version])
    a = crash(sc, backend="numpy")
    b = crash(sc, backend="numba")
    assert a[1:] == b[1:] and np.array_equal(a[0], b[0])
    # the crash step pays -(max_steps + 1) to all three robots, the earlier steps (0, 1] each
    assert np.all(a[0] <= (a[1] - 1) - (sc.max_steps + 1))
    # (v2: the steps before the settled window pay 0)
    assert np.all(a[0] >= -(sc.max_steps + 1) if version == 2 else a[0] > -(sc.max_steps + 1))


def test_overlap_without_termination_costs_one_per_step():
    sc = load_scenario("paper", terminate_on_collision=False)
    env = formation_env.BatchedFormationEnv(sc, 1, max_cycles=3)
    poses = [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [20.0, 0.0, 0.0]]  # robots 0 and 1 overlap
    env.reset(seed=0, options={"poses": poses})
    _, r, term, _, info = env.step(np.zeros((1, 3, 2), np.float32))
    assert info["collision"][0] and not term[0]
    assert r[0, 0] == -1.0 and r[0, 1] == -1.0 and 0.0 < r[0, 2] <= 1.0
