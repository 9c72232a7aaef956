"""One score per task, defined here once: these docstrings are the definitions.

Every benchmark table (``training/evaluate.py``, ``python -m benchmarks.ood``, docs/benchmark.md)
reports these first, and env v2's reward (``formation_env/<scenario>-v2``,
:func:`formation_env.core.measures.reward` with ``version = 2``) pays exactly the
disturbance-rejection score's per-step terms, so that its episode return ranks policies as
the score does.  Inputs are the per-step arrays of a batched rollout (``baselines.rollout``),
``(T, B, ...)``, with ``alive (T, B)`` marking each episode's samples; outputs are arrays
``(B,)``, one figure per episode.

Disturbance rejection (:func:`rejection_figures`)
-------------------------------------------------
The *settled window* of an episode is the set of its samples at least ``steady_after`` seconds
after the start and after every zone switch, where ``steady_after`` is the scenario's
``reward.steady_after`` key: one number per scenario, the same for every policy, chosen where
the *undisturbed* closed loop has settled (the rule, :data:`SETTLED_TOLERANCE`: the first 2 s
bin after a switch from which the binned RMS formation error of the scenario's reference
controller with its tuned gains, every disturbance off, stays below 0.25 mm;
``python -m benchmarks.settle_window``).  What is left in the window is then the
disturbance's effect, not the re-formation transient, so a policy gains nothing there from a
shorter transient.  On ``paper_disturbed`` that is 12 s (the binned error of that loop is
0.57 mm at 10-12 s, 0.22 mm at 12-14 s, 0.07 mm at 14-16 s after a switch; docs/benchmark.md).

Per sample ``t`` of the window and robot ``i`` the task cost is

``c_i(t) = min(e_f(t)^2 + |e_i(t)|^2 + lambda^2 |a_i(t)|^2, sigma^2)``  [m^2]

with ``e_f`` the formation (shape) error, ``e_i`` robot ``i``'s tracking error, ``a_i`` its
normalised action (two wheels), ``lambda = EFFORT_SCALE`` (1 mm per unit of action: effort
breaks ties, it does not rank controllers that differ by millimetres) and ``sigma =
LOST_ERROR`` (0.1 m: a robot further off than that is lost; clipping bounds the reward).  The
tracking term is there because the shape error alone is zero for robots that stand still in
their start formation (no switch ever happens).  The episode's score is

``rejection_score = sqrt(mean over window samples and robots of c_i(t))``  [m], in ``[0, sigma]``

and ``sigma`` (the worst) for an episode that ended in a collision: a crash never scores.  An
episode that ends before its window has none (NaN, counted by :func:`summary`).  Beside it:
``settled_formation_rms`` (the RMS shape error over the window, the figure the audit quotes),
``settled_tracking_rms``, ``settled_effort`` (RMS of ``|a_i|`` over the window) and
``settled_steps``.

Re-formation and leader choice (:func:`reformation_figures`)
------------------------------------------------------------
Per zone visit that begins with a switch: the time until the formation error falls below
``threshold`` (0.05 m, :data:`formation_env.analysis.metrics.SETTLE_THRESHOLD`) and stays
below to the visit's end.  A visit that never settles is *censored*: it counts with its whole
duration (to the next switch, the episode's end or the collision that ended it), never dropped,
and it counts as a failure.  ``reform_time`` is the mean over the episode's switches (NaN
without a switch), ``reform_failures`` their number, ``reform_switches`` the switches,
``reform_peak_rise`` the mean over switches of how far the robots' formation error rises above
its value at the switch (the reference's jump is not the robots' doing: that peak is the same
for every policy).

Tails and headroom (:func:`summary`, :func:`gap_closed`)
---------------------------------------------------------
Beside the IQM: the mean of the worst 5 % of episodes, the maximum, and the number of NaN
episodes.  ``gap_closed = (strongest classical - policy) / (strongest classical - oracle)`` on
the IQM of the score: 0 is the strongest classical baseline, 1 the privileged oracle.
"""

from __future__ import annotations

import math

import numpy as np

from formation_env.analysis import stats
from formation_env.analysis.metrics import SETTLE_THRESHOLD, runs, settling_index
from formation_env.core import measures

# lambda (m per unit of normalised action |a_i|) and sigma (m, where the cost saturates): kept
# beside the reward formula, which env v2 derives its weights from (measures.REWARD_V2)
EFFORT_SCALE, LOST_ERROR = measures.EFFORT_SCALE, measures.LOST_ERROR
SETTLED_TOLERANCE = 2.5e-4  # m: the undisturbed loop's binned error that counts as settled
BIN = 2.0  # s: the bins of the binned error after a switch (benchmarks.settle_window)
WORST_SHARE = 0.05  # the worst 5 % of episodes, beside the IQM

REJECTION_KEYS = ("rejection_score", "settled_formation_rms", "settled_tracking_rms",
                  "settled_effort", "settled_steps")
REFORMATION_KEYS = ("reform_time", "reform_failures", "reform_switches", "reform_peak_rise")


def time_since_switch(time, active_zone, alive) -> np.ndarray:
    """Seconds since the episode's start or its last change of ``active_zone``, ``(T, B)``
    (a switch counts from the sample at which it is seen; the start from time 0)."""
    time = np.asarray(time, dtype=float)
    active_zone, alive = np.asarray(active_zone), np.asarray(alive, dtype=bool)
    change = np.zeros(active_zone.shape, dtype=bool)
    change[1:] = (active_zone[1:] != active_zone[:-1]) & alive[1:]
    steps = np.where(change, np.arange(len(time))[:, None], -1)
    last = np.maximum.accumulate(steps, axis=0)
    start = np.where(last < 0, 0.0, time[np.maximum(last, 0)])
    return time[:, None] - start


def settled_window(time, active_zone, alive, steady_after: float) -> np.ndarray:
    """The settled window ``(T, B)`` bool: alive samples at least ``steady_after`` s after the
    start and after every switch (module docstring)."""
    return np.asarray(alive, bool) & (time_since_switch(time, active_zone, alive)
                                      >= steady_after - 1e-9)


def step_cost(formation_error, tracking_error, action) -> np.ndarray:
    """``c_i(t)`` of the module docstring, ``(T, B, N)`` [m^2], from ``formation_error (T, B)``,
    ``tracking_error (T, B, N)`` [m] and ``action (T, B, N, 2)``."""
    fe = np.asarray(formation_error, dtype=float)[..., None]
    te = np.asarray(tracking_error, dtype=float)
    effort = (np.asarray(action, dtype=float) ** 2).sum(-1)
    return np.minimum(fe * fe + te * te + EFFORT_SCALE**2 * effort, LOST_ERROR**2)


def rejection_figures(time, alive, active_zone, formation_error, tracking_error, action,
                      collided, steady_after: float) -> dict:
    """The disturbance-rejection score and its parts per episode (module docstring), arrays
    ``(B,)``: ``rejection_score``, ``settled_formation_rms``, ``settled_tracking_rms`` [m],
    ``settled_effort``, ``settled_steps``."""
    window = settled_window(time, active_zone, alive, steady_after)
    n = window.sum(0)
    fe = np.asarray(formation_error, dtype=float)
    te = np.asarray(tracking_error, dtype=float)
    act = np.asarray(action, dtype=float)
    N = te.shape[-1]
    cost = step_cost(fe, te, act)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = dict(
            rejection_score=np.sqrt(np.where(window[..., None], cost, 0.0).sum((0, 2))
                                    / (n * N)),
            settled_formation_rms=np.sqrt(np.where(window, fe * fe, 0.0).sum(0) / n),
            settled_tracking_rms=np.sqrt(np.where(window[..., None], te * te, 0.0).sum((0, 2))
                                         / (n * N)),
            settled_effort=np.sqrt(np.where(window[..., None], (act**2).sum(-1), 0.0)
                                   .sum((0, 2)) / (n * N)))
    for k in out:
        out[k][n == 0] = np.nan
    out["rejection_score"][np.asarray(collided, bool)] = LOST_ERROR  # a crash never scores
    out["settled_steps"] = n.astype(float)
    return out


def reformation_figures(time, alive, active_zone, formation_error,
                        threshold: float = SETTLE_THRESHOLD) -> dict:
    """The re-formation score per episode (module docstring), arrays ``(B,)``:
    ``reform_time`` [s] (censored mean; NaN without a switch), ``reform_failures``,
    ``reform_switches`` (counts), ``reform_peak_rise`` [m]."""
    time = np.asarray(time, dtype=float)
    alive = np.asarray(alive, bool)
    fe = np.asarray(formation_error, dtype=float)
    B = fe.shape[1]
    out = {k: np.full(B, np.nan) for k in REFORMATION_KEYS}
    dt = time[1] - time[0] if len(time) > 1 else 0.0
    for b in range(B):
        n = int(alive[:, b].sum())
        times, fails, rises = [], 0, []
        for _, a, stop in runs(np.asarray(active_zone)[:n, b])[1:]:  # the first run: the start
            e = fe[a:stop, b]
            k = settling_index(e, threshold)
            if k is None:  # censored at the visit's end (next switch, episode end or crash)
                fails += 1
                times.append(float(time[stop - 1] - time[a] + dt))
            else:
                times.append(float(time[a + k] - time[a]))
            rises.append(float(np.nanmax(e) - e[0]) if np.isfinite(e[0]) else math.nan)
        out["reform_switches"][b], out["reform_failures"][b] = len(times), fails
        if times:
            out["reform_time"][b] = np.mean(times)
            out["reform_peak_rise"][b] = np.mean(rises)
    return out


def worst_mean(values, share: float = WORST_SHARE, higher_is_worse: bool = True) -> float:
    """Mean of the worst ``share`` of the finite values (at least one value)."""
    x = np.sort(np.asarray(values, dtype=float).ravel())
    x = x[np.isfinite(x)]
    if not x.size:
        return math.nan
    k = max(1, int(math.ceil(share * x.size)))
    return float(x[-k:].mean() if higher_is_worse else x[:k].mean())


def summary(values, higher_is_worse: bool = True, interval: bool = True) -> dict:
    """Per-episode values as the tables show them: ``iqm`` with its 95 % stratified-bootstrap
    interval (``low``, ``high``; :func:`formation_env.analysis.stats.bootstrap_ci`; NaN with
    ``interval=False``, which saves the resampling), the mean of the worst 5 % (``worst5``),
    the worst (``max``, or the minimum if lower is worse), the ``mean``, ``n`` finite episodes
    and ``nan`` episodes without a value (counted, not hidden)."""
    x = np.asarray(values, dtype=float).ravel()
    finite = x[np.isfinite(x)]
    out = dict(n=int(finite.size), nan=int(x.size - finite.size))
    if not finite.size:
        return {**out, **{k: math.nan for k in ("iqm", "low", "high", "worst5", "max", "mean")}}
    point, low, high = (stats.bootstrap_ci(finite) if interval
                        else (stats.iqm(finite), math.nan, math.nan))
    worst = float(finite.max() if higher_is_worse else finite.min())
    return {**out, "iqm": point, "low": low, "high": high, "mean": float(finite.mean()),
            "worst5": worst_mean(finite, higher_is_worse=higher_is_worse), "max": worst}


def gap_closed(policy: float, strongest: float, oracle: float) -> float:
    """``(strongest - policy) / (strongest - oracle)`` (lower scores are better): 0 for the
    strongest classical baseline, 1 for the oracle, negative below the baseline; NaN if the
    oracle is not better than the baseline."""
    gap = strongest - oracle
    return float((strongest - policy) / gap) if gap > 0 else math.nan


def binned_error(time, alive, active_zone, formation_error, width: float = BIN,
                 horizon: float = 24.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The RMS formation error binned by the time since the start or a switch, over all
    episodes: ``(edges, rms, samples_per_episode)``, bins ``[edges[k], edges[k + 1])``;
    NaN where a bin has no sample.  What ``reward.steady_after`` is chosen from."""
    since = time_since_switch(time, active_zone, alive)
    edges = np.arange(0.0, horizon + width / 2, width)
    fe = np.asarray(formation_error, dtype=float)
    rms, count = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = np.asarray(alive, bool) & (since >= a) & (since < b)
        rms.append(float(np.sqrt(np.mean(fe[m] ** 2))) if m.any() else math.nan)
        count.append(m.sum() / fe.shape[1])
    return edges, np.array(rms), np.array(count)


def settled_after(edges, rms, tolerance: float = SETTLED_TOLERANCE) -> float:
    """The rule for ``reward.steady_after``: the first bin edge from which every later bin
    (with samples) of the undisturbed loop's :func:`binned_error` is below ``tolerance``."""
    ok = ~(np.asarray(rms) >= tolerance)  # NaN (no sample) does not break the run
    for k in range(len(ok)):
        if ok[k:].all() and np.isfinite(rms[k]):
            return float(edges[k])
    return math.nan
