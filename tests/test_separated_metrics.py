"""The benchmark's figures (analysis.metrics.separated_metrics) on synthetic traces, the
batched rollout, and the classical robust policies."""

import numpy as np
import pytest

from formation_env import load_scenario, policies
from formation_env.analysis import metrics
from formation_env.core import spec

DT = 0.5


def trace(formation_error, zone, n_robots=2):
    """A one-episode record: formation error and active zone per step, every robot tracking
    with the same error, zero torques, bodies 1 m apart."""
    fe = np.asarray(formation_error, dtype=float)[:, None]
    T = len(fe)
    return dict(time=DT * np.arange(1, T + 1), alive=np.ones((T, 1), bool),
                active_zone=np.asarray(zone)[:, None], formation_error=fe,
                tracking_error=np.repeat(fe[..., None], n_robots, -1),
                body_gap=np.ones((T, 1)), min_separation=np.full((T, 1), 2.0),
                collision=np.zeros((T, 1), bool), action=np.zeros((T, 1, n_robots, 2)))


def test_reformation_settling_peak_and_overshoot():
    # start in zone 0 (not a re-formation); switch at step 4: 1.0, 0.5, 0.02 (< 0.05), back out
    # to 0.2 (overshoot 0.15), then settled from step 9
    fe = [0.0, 0.0, 0.0, 0.0, 1.0, 0.5, 0.02, 0.2, 0.1, 0.01, 0.01, 0.01]
    zone = [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1]
    m = metrics.separated_metrics(**trace(fe, zone), steady_after=10.0)
    assert m["reform_peak_error"][0] == pytest.approx(1.0)
    assert m["reform_overshoot"][0] == pytest.approx(0.15)
    assert m["reform_settle_time"][0] == pytest.approx(5 * DT)  # step 9 - step 4
    assert m["reform_unsettled"][0] == 0


def test_unsettled_switch_and_no_switch():
    m = metrics.separated_metrics(**trace([0.0, 1.0, 0.9, 0.8], [0, 1, 1, 1]))
    assert m["reform_unsettled"][0] == 1 and np.isnan(m["reform_settle_time"][0])
    assert np.isnan(m["reform_overshoot"][0])  # never came below the threshold
    m = metrics.separated_metrics(**trace([0.1] * 4, [0] * 4))
    assert np.isnan(m["reform_peak_error"][0]) and m["reform_unsettled"][0] == 0


def test_steady_rms_counts_only_samples_long_enough_after_the_start_and_switches():
    # time 0.5 .. 6.0; switch at step 6 (t = 3.5); steady_after = 2.0 s keeps t >= 2.0 before
    # it (steps 3..5, error 0.3) and t >= 5.5 after it (steps 10, 11, error 0.4)
    fe = [9, 9, 9, 0.3, 0.3, 0.3, 9, 9, 9, 9, 0.4, 0.4]
    zone = [0] * 6 + [1] * 6
    m = metrics.separated_metrics(**trace(fe, zone), steady_after=2.0)
    want = np.sqrt((3 * 0.3**2 + 2 * 0.4**2) / 5)
    assert m["steady_formation_rms"][0] == pytest.approx(want)
    assert m["steady_tracking_rms"][0] == pytest.approx(want)
    m = metrics.separated_metrics(**trace(fe, zone), steady_after=100.0)
    assert np.isnan(m["steady_formation_rms"][0])


def test_safety_and_effort():
    t = trace([0.0] * 4, [0] * 4)
    t["body_gap"][:, 0] = [0.5, -0.1, 0.2, 0.3]
    t["min_separation"][:, 0] = [2.0, 1.1, 1.5, 1.8]
    t["collision"][1, 0] = True
    t["action"][:, 0, 0, 0] = [1.0, -1.0, 0.5, 0.0]  # one wheel of 2 robots x 2 wheels
    m = metrics.separated_metrics(**t, completed=[False])
    assert m["min_body_gap"][0] == pytest.approx(-0.1)
    assert m["min_separation"][0] == pytest.approx(1.1)
    assert m["collided"][0] == 1 and m["collision_steps"][0] == 1 and m["completed"][0] == 0
    assert m["rms_torque"][0] == pytest.approx(np.sqrt(2.25 / 16))
    assert m["saturated_fraction"][0] == pytest.approx(2 / 16)


def test_samples_after_an_episode_end_are_ignored():
    t = trace([0.0, 0.0, 5.0, 5.0], [0] * 4)
    t["alive"][2:] = False
    t["action"][2:] = 1.0
    t["collision"][3] = True
    m = metrics.separated_metrics(**t, steady_after=0.0)
    assert m["steady_formation_rms"][0] == 0.0 and m["rms_torque"][0] == 0.0
    assert m["collided"][0] == 0


def test_rollout_matches_separate_episodes_and_refuses_gaps():
    from baselines.rollout import episode_figures, rollout

    sc = load_scenario("paper_disturbed")
    ep = rollout(sc, policies.ReferencePolicy(sc), range(7, 9), max_cycles=60)
    assert ep.formation_error.shape == (60, 2) and ep.alive.all()
    single = rollout(sc, policies.ReferencePolicy(sc), [8], max_cycles=60)
    assert np.array_equal(single.formation_error[:, 0], ep.formation_error[:, 1])
    figs = episode_figures(ep, steady_after=1.0)
    assert figs["steady_formation_rms"].shape == (2,)
    with pytest.raises(ValueError, match="seeds"):
        rollout(sc, policies.ReferencePolicy(sc), [1, 3])


@pytest.mark.parametrize("name", ["observer", "integral"])
def test_robust_policies_cut_the_steady_error_of_the_reference(name):
    from baselines.rollout import episode_figures, rollout

    sc = load_scenario("paper_disturbed")
    seeds = range(500, 506)
    base = episode_figures(rollout(sc, policies.ReferencePolicy(sc), seeds))
    robust = episode_figures(rollout(sc, policies.make_policy(name, sc), seeds))
    # measured: reference 0.058 m, observer 0.006 m, integral 0.025 m (32 seeds)
    assert robust["steady_formation_rms"].mean() < 0.6 * base["steady_formation_rms"].mean()
    assert robust["collided"].sum() == 0


def test_robust_policies_start_each_episode_fresh_and_check_arguments():
    sc = load_scenario("paper_disturbed")
    pol = policies.IntegralPolicy(sc)
    layout = spec.ObservationLayout(3, len(sc.tasks))
    obs = np.zeros((2, 3, layout.size))
    obs[..., spec.OWN_COLUMN["e1"]] = 0.2  # aligned, 0.2 m behind: a velocity error to integrate
    obs[..., spec.OWN_COLUMN["cos_e3"]] = 1.0
    obs[..., layout.size - 4 * 2:] = 50.0  # neighbours far away: no repulsion
    pol.reset(2)
    first = pol.act(obs)
    pol.act(obs)
    pol.reset_envs([1])
    again = pol.act(obs)
    assert np.array_equal(again[1], first[1]) and not np.array_equal(again[0], first[0])
    for bad in (dict(ki=(-1.0, 1.0)), dict(limit=0.0)):
        with pytest.raises(ValueError, match=list(bad)[0]):
            policies.IntegralPolicy(sc, **bad)
    with pytest.raises(ValueError, match="alpha"):
        policies.DisturbanceObserverPolicy(sc, alpha=0.0)
    with pytest.raises(ValueError, match="policy"):
        policies.make_policy("pid", sc)


def test_residual_core_on_the_observer_base_with_zero_residual_is_the_observer_policy():
    from baselines.rollout import rollout
    from formation_env.wrappers.residual import ResidualCore

    sc = load_scenario("paper_disturbed")

    class ZeroResidual:
        def reset(self, num_envs):
            self.core = ResidualCore(sc, num_envs * sc.num_robots, 0.1, ("disturbance",),
                                     disturbance_filter=0.7, observer_gain=1.0)

        def reset_envs(self, ids):
            pass

        def act(self, obs):
            raw = obs.reshape(-1, obs.shape[-1])
            self.core.observe(raw)
            return self.core.action(raw, np.zeros((len(raw), 2))).reshape(obs.shape[:-1] + (2,))

    a = rollout(sc, ZeroResidual(), range(3, 5), max_cycles=200)
    b = rollout(sc, policies.DisturbanceObserverPolicy(sc, alpha=0.7), range(3, 5),
                max_cycles=200)
    # the same observer; only the float32 rounding of the remembered action differs
    np.testing.assert_allclose(a.tracking_error, b.tracking_error, atol=1e-6)
    assert np.abs(a.action - b.action).max() < 1e-5
    with pytest.raises(ValueError, match="observer_gain"):
        ResidualCore(sc, 3, features=("reference",), observer_gain=1.0)
