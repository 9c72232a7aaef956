"""Leader choice on held-out generated missions: a learned coordinator against the fixed rules,
paired mission by mission.

    python training/evaluate_leader.py training/models/leader --missions 200 \\
        --out docs/data/leader_generated

Mission ``k`` is ``formation_env.scenario.generate.FAMILIES["generated"].draw(first_seed + k)``
(``--first-seed`` 1,000,000 by default; training draws its missions from 32-bit hashes of
``(run seed, mission index)``, see ``MissionFamily.mission_seed``, so the sets are disjoint
with overwhelming probability).  Every policy runs the same mission from the same start (the
same robot order and seed), in one batched env (``LeaderSelectVecEnv``, one environment per
policy); each policy's first episode is scored:

* ``reform_time`` [s]: the mean over the episode's decisions of the time until the formation
  error falls below 0.2 m and stays below it until the next zone entry (``settle_time``); a
  decision whose formation never settles counts as its whole segment (censored: a lower bound
  of the true time);
* ``completed``: the path's end reached with no body overlap; ``collision``: a body overlap
  (it ends the episode); ``formation_error`` [m]: the step-weighted mean shape error;
  ``return``: the leader env's reward.

Policies: ``specialist`` (the paper), ``nearest_capable``, ``min_travel`` (least total travel),
``min_reform_time`` (the classical assignment: Hungarian slots, the leader minimising the
predicted re-formation time of the slowest robot), and each model directory given.  For every
rule against the learned policy: the mean paired difference (learned - rule) with a 95%
bootstrap interval (10,000 resamples of missions) and the Wilcoxon signed-rank p-value
(``scipy.stats.wilcoxon``, zero differences dropped).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RULES = ("specialist", "nearest_capable", "min_travel", "min_reform_time")
METRICS = ("reform_time", "completed", "collision", "formation_error", "return")


def run_mission(scenario, seed, policies, models):
    """Each policy's first episode on ``scenario`` from the same start: a dict of metrics per
    policy."""
    from formation_env.wrappers import LeaderSelectVecEnv

    P = len(policies)
    venv = LeaderSelectVecEnv(scenario, P)
    obs, infos = venv.reset(seed=[seed] * P)
    acc = {name: dict(settle=[], steps=0, fe=0.0, ret=0.0, collision=False, done=False,
                      completed=False) for name in policies}
    while not all(a["done"] for a in acc.values()):
        masks = venv.action_masks()
        actions = np.zeros(P, dtype=np.int64)
        for b, name in enumerate(policies):
            if name in RULES:
                actions[b] = venv.rule_actions(name)[b]
            else:
                a, _ = models[name].predict(obs[b], action_masks=masks[b], deterministic=True)
                actions[b] = int(a)
        obs, reward, term, trunc, infos = venv.step(actions)
        for b, name in enumerate(policies):
            a = acc[name]
            if a["done"]:
                continue
            steps = int(infos["segment_steps"][b])
            settle = infos["settle_time"][b]
            a["settle"].append(steps * venv.dt if np.isnan(settle) else float(settle))
            a["steps"] += steps
            a["fe"] += float(infos["segment_formation_error"][b]) * steps
            a["ret"] += float(reward[b])
            a["collision"] |= bool(infos["collision"][b])
            if term[b] or trunc[b]:
                a["done"] = True
                a["completed"] = bool(term[b]) and not a["collision"]
    return {name: dict(reform_time=float(np.mean(a["settle"])), completed=float(a["completed"]),
                       collision=float(a["collision"]),
                       formation_error=a["fe"] / max(a["steps"], 1), decisions=len(a["settle"]),
                       **{"return": a["ret"]})
            for name, a in acc.items()}


def bootstrap_ci(x, rng, resamples=10_000):
    idx = rng.integers(0, len(x), (resamples, len(x)))
    means = x[idx].mean(1)
    return float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired(learned, rule, rng):
    from scipy.stats import wilcoxon

    d = np.asarray(learned) - np.asarray(rule)
    p = float(wilcoxon(d).pvalue) if np.any(d != 0) else 1.0
    return dict(mean_difference=float(d.mean()), ci95=bootstrap_ci(d, rng), wilcoxon_p=p,
                better=int((d != 0).sum()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("models", nargs="*", help="model directories (model.zip inside)")
    p.add_argument("--missions", type=int, default=200)
    p.add_argument("--first-seed", type=int, default=1_000_000)
    p.add_argument("--family", default="generated")
    p.add_argument("--out", default="")
    args = p.parse_args(argv)
    from formation_env.scenario import generate

    models = {}
    if args.models:
        from sb3_contrib import MaskablePPO

        for path in args.models:
            models[Path(path).name] = MaskablePPO.load(Path(path) / "model.zip", device="cpu")
    policies = list(RULES) + list(models)
    fam = generate.family(args.family)
    if fam is None:
        raise ValueError(f"--family: expected one of {list(generate.FAMILIES)}")
    start = time.time()
    rows = []
    for k in range(args.missions):
        seed = args.first_seed + k
        rows.append(dict(seed=seed, **run_mission(fam.draw(seed), seed, policies, models)))
    wall = time.time() - start
    rng = np.random.default_rng(0)
    summary = {}
    for name in policies:
        summary[name] = {}
        for m in METRICS:
            x = np.array([r[name][m] for r in rows])
            summary[name][m] = dict(mean=float(x.mean()), ci95=bootstrap_ci(x, rng))
    comparisons = {}
    for learned in models:
        for rule in RULES:
            comparisons[f"{learned} - {rule}"] = {
                m: paired([r[learned][m] for r in rows], [r[rule][m] for r in rows], rng)
                for m in METRICS}
    table = format_tables(summary, comparisons, args.missions)
    print(table)
    print(f"{args.missions} missions, {len(policies)} policies in {wall:.0f} s")
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(dict(
            args=vars(args), wall_time_s=wall, summary=summary, comparisons=comparisons,
            missions=rows), indent=1))
        (out / "table.md").write_text(table + "\n")
    return summary, comparisons


def format_tables(summary, comparisons, n):
    lines = [f"Per policy, mean [95% bootstrap interval] over {n} held-out missions:", "",
             "| policy | " + " | ".join(METRICS) + " |", "|---" * (len(METRICS) + 1) + "|"]
    for name, s in summary.items():
        cells = [f"{s[m]['mean']:.3f} [{s[m]['ci95'][0]:.3f}, {s[m]['ci95'][1]:.3f}]"
                 for m in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if comparisons:
        lines += ["", "Paired differences (learned - rule): mean [95% bootstrap interval], "
                      "Wilcoxon p:", "",
                  "| comparison | " + " | ".join(METRICS) + " |",
                  "|---" * (len(METRICS) + 1) + "|"]
        for name, c in comparisons.items():
            cells = [f"{c[m]['mean_difference']:+.3f} [{c[m]['ci95'][0]:+.3f}, "
                     f"{c[m]['ci95'][1]:+.3f}], p={c[m]['wilcoxon_p']:.2g}" for m in METRICS]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
