"""analysis.stats (intervals, paired tests, seed sets) and baselines.tune's objective."""

import numpy as np
import pytest

from formation_env import load_scenario, policies
from formation_env.analysis import stats


def test_seed_sets_are_disjoint_and_overlaps_are_refused():
    stats.check_disjoint()
    assert stats.SEEDS["held_out"].start == 30_000 and stats.SEEDS["tuning"].start == 20_000
    with pytest.raises(ValueError, match="tuning and held_out share 5 seeds"):
        stats.check_disjoint({"tuning": range(0, 10), "held_out": range(5, 20)})


def test_iqm_is_the_mean_of_the_middle_half():
    assert stats.iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert stats.iqm([np.nan, 2.0, 2.0]) == 2.0
    assert np.isnan(stats.iqm([]))


def test_bootstrap_interval_is_deterministic_and_stratified():
    x = np.arange(100.0)
    point, low, high = stats.bootstrap_ci(x, np.mean, resamples=1000, seed=3)
    assert point == pytest.approx(49.5) and low < 49.5 < high
    assert (low, high) == stats.bootstrap_ci(x, np.mean, resamples=1000, seed=3)[1:]
    assert 40 < low < 47 and 52 < high < 59  # the mean's SE is 2.9: +-1.96 SE
    # two strata of constant values, 10 and 90 values: every resample keeps the proportions,
    # so the mean never moves
    strata = np.r_[np.zeros(10), np.ones(90)]
    values = np.r_[np.zeros(10), np.ones(90)]
    assert stats.bootstrap_ci(values, np.mean, strata=strata) == pytest.approx((0.9, 0.9, 0.9))
    with pytest.raises(ValueError, match="strata"):
        stats.bootstrap_ci(values, strata=[0, 1])


def test_paired_test_matches_scipy_and_handles_ties():
    from scipy.stats import wilcoxon

    rng = np.random.default_rng(0)
    a = rng.normal(size=30)
    b = a - 0.5 + 0.1 * rng.normal(size=30)
    res = stats.paired_test(a, b)
    assert res["p_value"] == pytest.approx(wilcoxon(a, b).pvalue) and res["p_value"] < 1e-5
    assert res["median_difference"] == pytest.approx(np.median(a - b))
    assert stats.paired_test([1, 2, np.nan], [1, 2, 3]) == dict(
        n=2, median_difference=0.0, statistic=0.0, p_value=1.0)
    with pytest.raises(ValueError, match="paired"):
        stats.paired_test([1, 2], [1])


def test_tuning_objective_and_safety_constraint():
    from baselines import tune

    good = dict(steady_formation_rms=np.array([0.01, 0.03]), steady_tracking_rms=np.array(
        [0.02, 0.02]), rms_torque=np.array([0.1, 0.3]), min_body_gap=np.array([0.2, 0.1]),
        collided=np.zeros(2), completed=np.ones(2))
    value, violation = tune.objective_terms(good)
    assert value == pytest.approx(0.02 + 0.02 + 0.1 * 0.2) and violation <= 0
    close = {**good, "min_body_gap": np.array([0.2, 0.01])}
    assert tune.objective_terms(close)[1] == pytest.approx(0.04)
    crashed = {**good, "collided": np.array([0.0, 1.0]), "completed": np.array([1.0, 0.0])}
    assert tune.objective_terms(crashed)[1] == 1.0


def test_make_policy_parameters_set_the_policy_gains_not_the_env():
    sc = load_scenario("paper_disturbed")
    pol = policies.make_policy("integral", sc, parameters=dict(k=[4.0, 5.0, 2.0], ki=[3.0, 1.0]))
    assert policies.scenario_of(pol._source).control.k == (4.0, 5.0, 2.0)
    assert sc.control.k == (1.0, 5.0, 2.0) and list(pol.ki) == [3.0, 1.0]
    with pytest.raises(ValueError, match="alpha"):
        policies.make_policy("reference", sc, parameters=dict(alpha=0.3))
    with pytest.raises(ValueError, match="tuned"):
        policies.make_policy("reference", load_scenario("paper", name="untuned"), tuned=True)
