"""The task scores (formation_env/analysis/tasks.py), the privileged API and oracle, env v2's
reward and the absolute disturbance keys (issue 25)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import formation_env
from baselines.rollout import rollout
from baselines.trivial import TRIVIAL, make_trivial
from formation_env import policies
from formation_env.analysis import stats, tasks
from formation_env.core import measures, privileged
from formation_env.core.simulation import Simulation

DT = 0.5


def _trajectory():
    """Two episodes, 8 samples at DT = 0.5 s (after each step), 2 robots; a switch at sample
    4 (t = 2.5 s) in episode 0; episode 1 ends (collision) after sample 5."""
    T, B, N = 8, 2, 2
    time = DT * np.arange(1, T + 1)
    alive = np.ones((T, B), bool)
    alive[6:, 1] = False
    zone = np.zeros((T, B), int)
    zone[4:, 0] = 1
    fe = np.full((T, B), 0.003)
    fe[4:6, 0] = [0.2, 0.06]  # the switch's jump, then down to 0.003 by sample 6
    te = np.full((T, B, N), 0.004)
    act = np.full((T, B, N, 2), 0.5)
    return time, alive, zone, fe, te, act


def test_time_since_switch_counts_from_the_start_and_the_switch():
    time, alive, zone, *_ = _trajectory()
    since = tasks.time_since_switch(time, zone, alive)
    np.testing.assert_allclose(since[:, 0], [0.5, 1.0, 1.5, 2.0, 0.0, 0.5, 1.0, 1.5])
    np.testing.assert_allclose(since[:, 1], time)


def test_rejection_score_on_a_hand_made_trajectory():
    time, alive, zone, fe, te, act = _trajectory()
    f = tasks.rejection_figures(time, alive, zone, fe, te, act, collided=[False, False],
                                steady_after=1.0)
    # episode 0: window = samples 1-3 (since 1.0-2.0 s) and 6-7 (since 1.0, 1.5 s): 5 samples
    assert f["settled_steps"].tolist() == [5.0, 5.0]  # episode 1: samples 1-5 (t 1.0-3.0 s)
    # every window sample: c_i = 0.003^2 + 0.004^2 + 1e-6 * (0.25 + 0.25) = 2.55e-5 m^2
    expected = math.sqrt(0.003**2 + 0.004**2 + 1e-6 * 0.5)
    np.testing.assert_allclose(f["rejection_score"], [expected, expected], rtol=1e-12)
    np.testing.assert_allclose(f["settled_formation_rms"], [0.003, 0.003], rtol=1e-12)
    np.testing.assert_allclose(f["settled_tracking_rms"], [0.004, 0.004], rtol=1e-12)
    np.testing.assert_allclose(f["settled_effort"], [math.sqrt(0.5)] * 2, rtol=1e-12)


def test_a_crash_scores_the_worst_and_the_cost_saturates():
    time, alive, zone, fe, te, act = _trajectory()
    te[:, 0] = 1.0  # lost: every cost clipped at sigma^2
    f = tasks.rejection_figures(time, alive, zone, fe, te, act, collided=[False, True],
                                steady_after=1.0)
    assert f["rejection_score"].tolist() == [pytest.approx(tasks.LOST_ERROR)] * 2


def test_no_window_sample_is_nan_and_counted():
    time, alive, zone, fe, te, act = _trajectory()
    f = tasks.rejection_figures(time, alive, zone, fe, te, act, [False, False], steady_after=9)
    assert np.isnan(f["rejection_score"]).all()
    s = tasks.summary(f["rejection_score"])
    assert s["nan"] == 2 and s["n"] == 0


def test_reformation_time_counts_unsettled_switches_censored():
    time, alive, zone, fe, *_ = _trajectory()
    f = tasks.reformation_figures(time, alive, zone, fe, threshold=0.05)
    # the switch at t = 2.5 s settles at t = 3.5 s (sample 6): 1.0 s; episode 1 has none
    assert f["reform_time"][0] == pytest.approx(1.0)
    assert f["reform_failures"].tolist()[0] == 0 and f["reform_switches"].tolist() == [1, 0]
    assert f["reform_peak_rise"][0] == pytest.approx(0.0)  # the jump is the peak
    assert np.isnan(f["reform_time"][1])
    fe[6:, 0] = 0.08  # never settles: censored at the episode's end (4 samples, 2.0 s)
    f = tasks.reformation_figures(time, alive, zone, fe, threshold=0.05)
    assert f["reform_time"][0] == pytest.approx(2.0)
    assert f["reform_failures"][0] == 1


def test_tails_and_gap_closed():
    x = np.r_[np.arange(1.0, 20.0), 100.0, np.nan]
    s = tasks.summary(x)
    assert s["max"] == 100.0 and s["worst5"] == 100.0 and s["nan"] == 1 and s["n"] == 20
    assert s["iqm"] == pytest.approx(stats.iqm(x))
    assert tasks.worst_mean(np.arange(40.0)) == pytest.approx(38.5)  # the worst 2 of 40
    assert tasks.gap_closed(2.0, 2.0, 0.5) == 0.0
    assert tasks.gap_closed(0.5, 2.0, 0.5) == 1.0
    assert tasks.gap_closed(1.25, 2.0, 0.5) == pytest.approx(0.5)
    assert math.isnan(tasks.gap_closed(1.0, 2.0, 2.0))


def test_settled_after_rule():
    edges = np.arange(0.0, 14.0, 2.0)
    rms = np.array([1.0, 0.1, 0.01, 5e-4, 2e-4, np.nan])
    assert tasks.settled_after(edges, rms) == 8.0
    assert math.isnan(tasks.settled_after(edges, np.full(6, 1.0)))


def test_paper_disturbed_window_follows_the_rule():
    """The shipped reward.steady_after is what the rule gives on 4 tuning episodes."""
    from benchmarks.settle_window import binned, undisturbed

    sc = formation_env.load_scenario("paper_disturbed")
    edges, rms, _ = binned(undisturbed(sc), "tuned-reference", list(stats.SEEDS["tuning"])[:4])
    assert tasks.settled_after(edges, rms) == sc.reward.steady_after == 12.0


# --- privileged information and the oracle -------------------------------------------------------


def test_privileged_values_equal_the_simulations():
    env = formation_env.BatchedFormationEnv("paper_disturbed", num_envs=3, backend="numpy")
    env.reset(seed=5)
    for _ in range(7):
        env.step(np.zeros((3, 3, 2)))
    sim, p = env.sim, env.privileged()
    assert set(p) == set(privileged.KEYS)
    np.testing.assert_array_equal(p["mbar_v"], sim.plant.mbar_v)
    np.testing.assert_array_equal(p["viscous"], sim.plant.viscous)
    np.testing.assert_array_equal(p["torque_bias"], sim.disturbance[:, :, 0])
    np.testing.assert_array_equal(p["disturbance_torque"], sim.disturbance_torque())
    nominal = sim.scenario.model.plant()
    assert ((p["payload"] >= 0.2 - 1e-12) & (p["payload"] <= 0.5 + 1e-12)).all()
    np.testing.assert_allclose(p["mbar_v"], float(nominal.mbar_v) * (1 + p["payload"]))
    # the friction torque: r times the wheel-contact friction force of robot.friction_force
    from formation_env.core import robot

    v, w = sim.state[..., 3], sim.state[..., 4]
    fv, fw = robot.friction(v, w, sim.plant)
    r, R = float(nominal.wheel_radius), float(nominal.half_axle)
    total = p["friction_torque"].sum(-1) / r
    np.testing.assert_allclose(total, fv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(R * (p["friction_torque"][..., 0] - p["friction_torque"][..., 1])
                               / r, fw, rtol=1e-12, atol=1e-12)
    assert privileged.features(p).shape == (3, 3, len(privileged.FEATURES))
    # the ParallelEnv: the same arrays without the batch axis (seed 5 = env 0 above)
    par = formation_env.parallel_env("paper_disturbed", backend="numpy")
    par.reset(seed=5)
    q = par.unwrapped.privileged()
    sim0 = Simulation("paper_disturbed", 1, backend="numpy")
    sim0.reset(seeds=[5])
    np.testing.assert_array_equal(q["torque_amplitude"], sim0.disturbance[0, :, 1])
    assert q["mbar_w"].shape == (3,)


def test_undisturbed_privileged_is_nominal_and_zero():
    env = formation_env.BatchedFormationEnv("paper", num_envs=2, backend="numpy")
    env.reset(seed=0)
    p = env.privileged()
    assert not p["payload"].any() and not p["disturbance_torque"].any()
    assert not p["friction_torque"].any()


def test_oracle_beats_the_tuned_observer():
    seeds = range(30_000, 30_004)
    sc = formation_env.load_scenario("paper_disturbed")
    oracle = tasks.rejection_figures
    out = {}
    for name, pol in (("oracle", policies.make_policy("oracle", sc)),
                      ("observer", policies.make_policy("observer", sc, tuned=True))):
        ep = rollout(sc, pol, seeds)
        out[name] = oracle(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                           ep.tracking_error, ep.action, np.zeros(4, bool),
                           sc.reward.steady_after)
    assert (out["oracle"]["rejection_score"] < 0.25 * out["observer"]["rejection_score"]).all()
    assert (out["oracle"]["settled_formation_rms"] < 3e-4).all()  # 0.16-0.2 mm measured


def test_oracle_needs_an_env():
    pol = policies.make_policy("oracle", "paper_disturbed")
    with pytest.raises(ValueError, match="not bound"):
        pol.act(np.zeros((3, 24)))
    env = formation_env.parallel_env("paper_disturbed")
    obs, _ = env.reset(seed=1)
    actions = policies.make_policy("oracle", env)(obs)
    assert set(actions) == set(env.agents) and all(a.shape == (2,) for a in actions.values())


# --- env v2 ---------------------------------------------------------------------------------


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_v2_return_is_the_score_mapped(backend):
    """A completed episode's v2 return (mean over agents) is |W| (1 - score^2 / sigma^2)."""
    sc = formation_env.load_scenario("paper_disturbed", reward=measures.REWARD_V2)
    ep = rollout(sc, policies.make_policy("reference", sc, tuned=True), range(30_000, 30_003),
                 backend=backend)
    ret = np.where(ep.alive, ep.reward.mean(-1), 0.0).sum(0)
    f = tasks.rejection_figures(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                                ep.tracking_error, ep.action, np.zeros(3, bool),
                                sc.reward.steady_after)
    np.testing.assert_allclose(ret, f["settled_steps"] * (1 - f["rejection_score"] ** 2
                                                           / tasks.LOST_ERROR**2), atol=1e-9)


def test_v2_return_ranks_the_zoo_as_the_score():
    """Spearman >= 0.95 between the mean v2 return and the score over classical, oracle and
    trivial policies (4 held-out episodes each; the 100-episode run with the residual is
    ``python -m benchmarks.reward_rank``), and a crash pays least."""
    from benchmarks.reward_rank import rank_check

    result = rank_check(episodes=4, models=(), progress=False)
    assert result["spearman_v2"] >= 0.95
    rows = result["rows"]
    crashed = [r["return_v2"] for r in rows.values() if r["collided"]]
    assert crashed and max(crashed) < 0 <= min(r["return_v2"] for r in rows.values()
                                                if not r["collided"])


def test_v2_ids_are_registered():
    from pettingzoo import parallel_registry

    env = parallel_registry.make("formation_env/paper_disturbed-v2") \
        if hasattr(parallel_registry, "make") else None
    if env is None:
        import pettingzoo

        env = pettingzoo.make("parallel", "formation_env/paper_disturbed-v2")
    assert env.unwrapped.scenario.reward.version == 2
    v1 = formation_env.parallel_env("paper_disturbed")
    assert v1.unwrapped.scenario.reward.version == 1


def test_trivial_policies_act():
    sc = formation_env.load_scenario("paper")
    obs = np.zeros((2, 3, 24), np.float32)
    for name in TRIVIAL:
        assert make_trivial(name, sc).act(obs).shape == (2, 3, 2)
    with pytest.raises(ValueError, match="name"):
        make_trivial("dance", sc)


# --- absolute disturbance keys ----------------------------------------------------------------


def test_absolute_disturbance_is_held_in_newton_metres():
    over = dict(torque_bias=[0.0, 0.0], torque_amplitude=[0.0, 0.0],
                torque_bias_nm=[0.0, 0.08], torque_amplitude_nm=[0.04, 0.08])
    draws = {}
    for limit in (2.0, 0.5):
        sc = formation_env.load_scenario("paper_disturbed", model={"torque_limit": limit},
                                         disturbance=over)
        sim = Simulation(sc, 1, backend="numpy")
        sim.reset(seeds=[7])
        draws[limit] = sim.disturbance[0].copy()
    np.testing.assert_array_equal(draws[2.0], draws[0.5])  # the limit does not scale it
    amp = draws[2.0][:, 1]
    assert ((amp >= 0.04) & (amp <= 0.08)).all() and (np.abs(draws[2.0][:, 0]) <= 0.08).all()
    # the fractional form equals it at the nominal 2 N m limit (up to rounding)
    frac = Simulation("paper_disturbed", 1, backend="numpy")
    frac.reset(seeds=[7])
    np.testing.assert_allclose(frac.disturbance[0, :, :2], draws[2.0][:, :2], rtol=1e-12)


@pytest.mark.parametrize("bad, match", [
    (dict(torque_bias_nm=[0.0, 0.1]), "torque_bias_nm: give the disturbance as a fraction"),
    (dict(torque_amplitude_nm=[0.2, 0.1]), "torque_amplitude_nm: expected \\[low, high\\]"),
    (dict(torque_bias_nm=[-0.1, 0.1]), "torque_bias_nm.*>= 0"),
])
def test_absolute_disturbance_keys_are_validated(bad, match):
    with pytest.raises(ValueError, match=match):
        formation_env.load_scenario("paper_disturbed", disturbance=bad)


def test_reward_version_is_validated():
    with pytest.raises(ValueError, match="reward.version"):
        formation_env.load_scenario("paper", reward={"version": 3})
    with pytest.raises(ValueError, match="reward.steady_after"):
        formation_env.load_scenario("paper", reward={"steady_after": -1.0})
