"""Interval estimates and paired tests for benchmark comparisons (Agarwal et al., NeurIPS 2021).

* :data:`SEEDS`: the three disjoint seed sets of the project: ``training`` (what training
  scripts draw their environments from), ``tuning`` (baselines/tune.py) and ``held_out``
  (every reported comparison).  :func:`check_disjoint` asserts they do not overlap.
* :func:`iqm`: the interquartile mean, the mean of the middle 50 % (scipy's ``trim_mean``).
* :func:`bootstrap_ci`: a 95 % percentile interval of a statistic by the stratified bootstrap
  (resampling within each stratum, e.g. within each training run; one stratum by default).
* :func:`paired_test`: the Wilcoxon signed-rank test of paired per-episode figures (same seeds),
  two-sided, with the median difference; :func:`compare` does it per metric.

rliable (the paper's library) pulls pandas, seaborn, statsmodels and arch; these few lines of
numpy and scipy give the same estimators without them.
"""

from __future__ import annotations

import numpy as np
from scipy import stats as _stats

SEEDS = {
    "training": range(0, 10_000),
    "tuning": range(20_000, 21_000),
    "held_out": range(30_000, 31_000),
}


def check_disjoint(seed_sets=None) -> None:
    """ValueError if two of the seed sets overlap."""
    sets = SEEDS if seed_sets is None else seed_sets
    names = list(sets)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            common = set(sets[a]) & set(sets[b])
            if common:
                raise ValueError(f"seeds: {a} and {b} share {len(common)} seeds, "
                                 f"e.g. {min(common)}")


def iqm(values) -> float:
    """Interquartile mean of the finite values (NaN if there are none)."""
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    return float(_stats.trim_mean(x, 0.25)) if x.size else float("nan")


def bootstrap_ci(values, statistic=iqm, strata=None, resamples=2000, confidence=0.95,
                 seed=0) -> tuple[float, float, float]:
    """``(point, low, high)``: ``statistic`` of ``values`` and its percentile interval by the
    stratified bootstrap (each resample draws, with replacement, as many values from each
    stratum as it has).  ``strata`` labels each value (None: one stratum)."""
    x = np.asarray(values, dtype=float).ravel()
    if x.size == 0:
        raise ValueError("values: expected at least one value")
    labels = np.zeros(x.size, int) if strata is None else np.asarray(strata).ravel()
    if labels.shape != x.shape:
        raise ValueError(f"strata: expected one label per value ({x.size}), got {labels.size}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence: expected a number in (0, 1), got {confidence!r}")
    rng = np.random.default_rng(seed)
    groups = [np.flatnonzero(labels == g) for g in np.unique(labels)]
    picks = np.concatenate([g[rng.integers(0, len(g), (resamples, len(g)))] for g in groups],
                           axis=1)
    if statistic is iqm and np.isfinite(x).all():  # one vectorised call (~100x faster)
        boots = _stats.trim_mean(x[picks], 0.25, axis=1)
    else:
        boots = np.array([statistic(x[row]) for row in picks])
    tail = 100 * (1 - confidence) / 2
    low, high = np.nanpercentile(boots, [tail, 100 - tail])
    return float(statistic(x)), float(low), float(high)


def paired_test(a, b) -> dict:
    """Wilcoxon signed-rank test of paired samples ``a`` and ``b`` (the same episodes under two
    policies), two-sided; pairs with a non-finite member are dropped.  Returns ``n``,
    ``median_difference`` (of ``a - b``), ``statistic`` and ``p_value`` (1.0 when every
    difference is zero)."""
    a, b = np.asarray(a, dtype=float).ravel(), np.asarray(b, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected paired samples of one length, got {a.size} and "
                         f"{b.size}")
    keep = np.isfinite(a) & np.isfinite(b)
    d = a[keep] - b[keep]
    if d.size == 0:
        return dict(n=0, median_difference=float("nan"), statistic=float("nan"),
                    p_value=float("nan"))
    if not np.any(d):
        return dict(n=int(d.size), median_difference=0.0, statistic=0.0, p_value=1.0)
    res = _stats.wilcoxon(a[keep], b[keep])
    return dict(n=int(d.size), median_difference=float(np.median(d)),
                statistic=float(res.statistic), p_value=float(res.pvalue))


def compare(figures_a: dict, figures_b: dict, keys) -> dict:
    """:func:`paired_test` per metric key of two dicts of per-episode arrays."""
    return {k: paired_test(figures_a[k], figures_b[k]) for k in keys}
