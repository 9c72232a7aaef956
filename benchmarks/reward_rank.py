"""Does env v2's return rank policies as the task's score does?  The whole zoo, one command.

    python -m benchmarks.reward_rank --episodes 100 --out docs/data/reward_rank

Runs every policy of the zoo on ``paper_disturbed`` with env v2's reward
(``formation_env/paper_disturbed-v2``: ``reward = formation_env.core.measures.REWARD_V2``)
and, for comparison, v1's, on the held-out seeds: the classical baselines untuned and tuned,
the privileged oracle, the shipped residual (``--models``) and the trivial policies of
:mod:`baselines.trivial` (zero torque, brake, spin, drive away, ramming).  Per policy: the
mean over episodes of the disturbance-rejection score (:mod:`formation_env.analysis.tasks`;
a collision scores the worst, 0.1 m), the mean v2 and v1 returns (sum over steps of the
agents' mean reward) and the collisions; then the Spearman rank correlation between the mean
return and the score (negated: a lower score is better), for v2 and v1.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats as sps

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from baselines.rollout import rollout  # noqa: E402
from baselines.trivial import TRIVIAL, make_trivial  # noqa: E402
from formation_env.analysis import stats, tasks  # noqa: E402
from formation_env.core import measures  # noqa: E402
from formation_env.scenario import load_scenario  # noqa: E402
from training import evaluate  # noqa: E402

MODELS = ("training/models/residual",)


def zoo(models=MODELS) -> list[str]:
    return list(evaluate.CLASSICAL_BASELINES) + ["oracle"] + list(models) + list(TRIVIAL)


def make(name, scenario):
    if name in TRIVIAL:
        return make_trivial(name, scenario)
    return evaluate.make_control_policy(name, evaluate.kind_of(name), scenario)


def figures(name, scenario, seeds) -> dict:
    """Per episode: the score, the return (sum of the agents' mean reward) and collisions."""
    ep = rollout(scenario, make(name, scenario), seeds)
    collided = (ep.alive & ep.collision).any(0)
    f = tasks.rejection_figures(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                                ep.tracking_error, ep.action, collided,
                                scenario.reward.steady_after)
    ret = np.where(ep.alive, ep.reward.mean(-1), 0.0).sum(0)
    return dict(score=f["rejection_score"], ret=ret, collided=collided.astype(float))


def rank_check(episodes=100, seed=None, models=MODELS, progress=True) -> dict:
    """``{policy: {score, return_v2, return_v1, collided}}`` (means over episodes) and the
    Spearman correlations ``spearman_v2``, ``spearman_v1`` of return against -score."""
    seed = stats.SEEDS["held_out"].start if seed is None else seed
    seeds = range(seed, seed + episodes)
    v1 = load_scenario("paper_disturbed")
    v2 = load_scenario(v1, reward=measures.REWARD_V2)
    rows = {}
    for name in zoo(models):
        a, b = figures(name, v2, seeds), figures(name, v1, seeds)
        key = Path(name).name if "/" in name else name
        rows[key] = dict(score=float(np.nanmean(a["score"])), return_v2=float(a["ret"].mean()),
                         return_v1=float(b["ret"].mean()), collided=int(a["collided"].sum()),
                         nan=int(np.isnan(a["score"]).sum()))
        if progress:
            print(key, rows[key], flush=True)
    score = np.array([r["score"] for r in rows.values()])
    out = dict(rows=rows)
    for v in ("v2", "v1"):
        ret = np.array([r[f"return_{v}"] for r in rows.values()])
        out[f"spearman_{v}"] = float(sps.spearmanr(ret, -score).statistic)
    return out


def table(result) -> str:
    lines = ["| policy | mean score [mm] | mean v2 return | mean v1 return | collided |",
             "|---|---|---|---|---|"]
    for name, r in sorted(result["rows"].items(), key=lambda kv: kv[1]["score"]):
        lines.append(f"| {name} | {1e3 * r['score']:.4g} | {r['return_v2']:.3f} | "
                     f"{r['return_v1']:.1f} | {r['collided']} |")
    lines.append(f"\nSpearman rank correlation of the mean return with the score (negated): "
                 f"v2 {result['spearman_v2']:.3f}, v1 {result['spearman_v1']:.3f}")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=stats.SEEDS["held_out"].start)
    p.add_argument("--models", nargs="*", default=list(MODELS))
    p.add_argument("--out", default="docs/data/reward_rank")
    args = p.parse_args(argv)
    result = rank_check(args.episodes, args.seed, args.models)
    text = (f"paper_disturbed, {args.episodes} held-out episodes per policy (seeds {args.seed}.."
            f"{args.seed + args.episodes - 1}); python -m benchmarks.reward_rank --episodes "
            f"{args.episodes}\n\n" + table(result) + "\n")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps(result, indent=1))
    print(text)


if __name__ == "__main__":
    main()
