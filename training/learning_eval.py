"""The held-out figures of docs/learning.md: one function per row, one for the table.

``figures(policy)`` runs 100 held-out episodes of ``paper_disturbed`` (seeds 30000-30099 of
:data:`formation_env.analysis.stats.SEEDS`) and returns per-episode arrays: the benchmark's
``rejection_score`` (:mod:`formation_env.analysis.tasks`, with the scenario's
``reward.steady_after``), its ``settled_formation_rms``, the older ``steady_formation_rms``
(:func:`formation_env.analysis.metrics.separated_metrics`), ``collided`` and ``rms_torque``.
:func:`row` summarises a set of runs (training seeds) against the strongest classical baseline
and the oracle: IQM over every episode of every run, worst 5 %, gap closed, and the paired
Wilcoxon p against the baseline (per-episode values averaged over the runs first, so the pairs
are the seeds).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SCENARIO = "paper_disturbed"
HELD_OUT = range(30_000, 30_100)
SCORE = "rejection_score"


def figures(policy, scenario=SCENARIO, seeds=HELD_OUT) -> dict:
    """Per-episode figures of ``policy`` (a batched policy) on ``seeds`` (module docstring)."""
    from baselines.rollout import episode_figures, rollout
    from formation_env.analysis import tasks
    from formation_env.scenario import load_scenario

    sc = load_scenario(scenario)
    ep = rollout(sc, policy, seeds)
    old = episode_figures(ep)
    new = tasks.rejection_figures(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                                  ep.tracking_error, ep.action, old["collided"],
                                  sc.reward.steady_after)
    return {**new, "steady_formation_rms": old["steady_formation_rms"],
            "collided": old["collided"], "rms_torque": old["rms_torque"]}


def classical(name, scenario=SCENARIO, seeds=HELD_OUT, **parameters) -> dict:
    """:func:`figures` of ``make_policy(name)``: tuned gains unless ``parameters`` are given
    (the oracle: its tuned reference gains)."""
    from formation_env.policies import make_policy
    from formation_env.scenario import load_scenario

    sc = load_scenario(scenario)
    if parameters:
        return figures(make_policy(name, sc, parameters=parameters), sc, seeds)
    return figures(make_policy(name, sc, tuned=name != "oracle"), sc, seeds)


def row(runs: list[dict], strongest: dict, oracle: dict, key: str = SCORE) -> dict:
    """One table row of the runs' per-episode ``key`` (module docstring)."""
    from formation_env.analysis import stats, tasks

    values = np.stack([np.asarray(r[key], dtype=float) for r in runs])  # (runs, episodes)
    base, top = np.asarray(strongest[key], float), np.asarray(oracle[key], float)
    point = stats.iqm(values.ravel())
    per_run = [stats.iqm(v) for v in values]
    test = stats.paired_test(values.mean(0), base)
    return dict(iqm=point, worst5=tasks.worst_mean(values.ravel()),
                run_min=float(min(per_run)), run_max=float(max(per_run)), runs=len(runs),
                gap_closed=tasks.gap_closed(point, stats.iqm(base), stats.iqm(top)),
                p=float(test["p_value"]),
                collided=float(np.mean([np.sum(r["collided"]) for r in runs])))


def main(argv=None):
    """``python training/learning_eval.py <adaptation model dir>...``: (re)write each one's
    ``eval.json`` (the figures of :func:`figures` on the held-out episodes)."""
    import argparse
    import json

    from formation_env.analysis import stats
    from formation_env.learned import load_adaptive_policy

    p = argparse.ArgumentParser(description=main.__doc__.split(":")[0])
    p.add_argument("models", nargs="+", help="adaptation model directories")
    p.add_argument("--episodes", type=int, default=len(HELD_OUT), help="held-out episodes")
    args = p.parse_args(argv)
    seeds = range(HELD_OUT.start, HELD_OUT.start + args.episodes)
    for d in args.models:
        f = figures(load_adaptive_policy(d), SCENARIO, seeds)
        out = {k: np.asarray(v, float).tolist() for k, v in f.items()}
        Path(d, "eval.json").write_text(json.dumps(out) + "\n")
        print(f"{d}: held-out IQM {SCORE} {stats.iqm(f[SCORE]) * 1e3:.3f} mm", flush=True)


if __name__ == "__main__":
    main()
