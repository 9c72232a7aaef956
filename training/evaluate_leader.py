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

* ``reform_time`` [s], the task's score (:mod:`formation_env.analysis.leader_score`): per
  decision the time until the formation error falls below 0.2 m and stays below it until the
  next zone entry (``settle_time``), a decision whose formation never settles counting as its
  whole segment (censored: a lower bound) and one whose segment collides as the rest of the
  episode; summed, over the switches the mission schedules;
* ``unsettled``: the decisions that never re-formed (collisions included);
* ``completed``: the path's end reached with no body overlap; ``collision``: a body overlap
  (it ends the episode); ``formation_error`` [m]: the step-weighted mean shape error;
  ``return``: the leader env's reward.

Policies: ``specialist`` (the paper), ``nearest_capable``, ``min_travel`` (least total travel),
``min_reform_time`` (the classical assignment: Hungarian slots, the leader minimising the
predicted re-formation time of the slowest robot), and each model directory given.  The
headroom (:mod:`formation_env.policies.leader_oracle`, each in its own single env from the
same start): ``lookahead`` (each capable candidate simulated to the next decision, the best
taken) and ``oracle`` (the best sequence of capable leaders for the whole mission, never worse
than a rule); and ``best_rule``, per mission the rule with the lowest ``reform_time`` (its
metrics).  ``gap_closed`` = (best single rule - policy) / (best single rule - oracle) on the
mean ``reform_time``, the best single rule being the rule with the lowest mean.  For every rule
(and ``best_rule``, ``lookahead``, ``oracle``) against each learned policy: the mean paired
difference (learned - rule) with a 95% bootstrap interval (10,000 resamples of missions) and
the Wilcoxon signed-rank p-value (``scipy.stats.wilcoxon``, zero differences dropped).
``--no-oracle`` leaves the lookahead policies out.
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

from training import checkpoints  # noqa: E402

RULES = ("specialist", "nearest_capable", "min_travel", "min_reform_time")
ORACLES = {"lookahead": 1, "oracle": None}  # name: search horizon in decisions (None: all)
METRICS = ("reform_time", "unsettled", "completed", "collision", "formation_error", "return")


def _tally(venv):
    from formation_env.analysis.leader_score import EpisodeTally, scheduled_switches

    return EpisodeTally(scheduled_switches(venv.scenario), venv.max_cycles * venv.dt, venv.dt)


def run_mission(scenario, seed, policies, models):
    """Each policy's first episode on ``scenario`` from the same start: a dict of metrics per
    policy (:meth:`EpisodeTally.result`).  A model sees the first columns of the observation,
    as many as its observation space has (an observation with upcoming zones extends the
    one without, ``LeaderSelectVecEnv(lookahead=...)``)."""
    from formation_env.wrappers import LeaderSelectVecEnv

    P = len(policies)
    sizes = {name: int(np.prod(m.observation_space.shape)) for name, m in models.items()}
    venv = LeaderSelectVecEnv(scenario, P, lookahead=_lookahead_for(scenario, sizes))
    obs, infos = venv.reset(seed=[seed] * P)
    acc = {name: _tally(venv) for name in policies}
    while not all(a.done for a in acc.values()):
        masks = venv.action_masks()
        actions = np.zeros(P, dtype=np.int64)
        for b, name in enumerate(policies):
            if name in RULES:
                actions[b] = venv.rule_actions(name)[b]
            else:
                a, _ = models[name].predict(obs[b, :sizes[name]], action_masks=masks[b],
                                            deterministic=True)
                actions[b] = int(a)
        start = venv.sim.time.copy()
        obs, reward, term, trunc, infos = venv.step(actions)
        for b, name in enumerate(policies):
            if not acc[name].done:
                acc[name].add(float(start[b]), reward[b], term[b], trunc[b],
                              float(infos["settle_time"][b]), infos["segment_steps"][b],
                              infos["segment_formation_error"][b], infos["collision"][b])
    return {name: a.result() for name, a in acc.items()}


def _lookahead_for(scenario, sizes):
    """The ``lookahead`` whose observation is as long as the longest model's."""
    from formation_env.core import spec

    n, z, t = scenario.num_robots, len(scenario.zones), len(scenario.tasks)
    base = spec.LeaderObservationLayout(n, z, t)
    longest = max(sizes.values(), default=base.size)
    for k in range(5):
        if spec.LeaderObservationLayout(n, z, t, k).size == longest:
            return k
    raise ValueError(f"models: an observation of {longest} columns is no leader layout of "
                     f"this family (v1: {base.size})")


def run_oracles(scenario, seed, names=tuple(ORACLES)):
    """The lookahead policies' first episodes on ``scenario`` from the same start as
    :func:`run_mission`'s (a single env seeded ``seed``)."""
    from formation_env.policies import leader_oracle
    from formation_env.wrappers import LeaderSelectVecEnv

    out = {}
    for name in names:
        venv = LeaderSelectVecEnv(scenario, 1, autoreset=False)
        _, infos = venv.reset(seed=[seed])
        tally = _tally(venv)
        for r in leader_oracle.play(venv, infos, ORACLES[name]):
            tally.add(r["decision_time"], r["reward"], r["terminated"], r["truncated"],
                      r["settle_time"], r["segment_steps"], r["segment_formation_error"],
                      r["collision"])
        out[name] = tally.result()
    return out


def with_best_rule(row):
    """``row`` (one mission's metrics per policy) with ``best_rule``: the metrics of the rule
    with the lowest ``reform_time`` on this mission (the first in :data:`RULES` on a tie)."""
    best = min(RULES, key=lambda r: row[r]["reform_time"])
    return {**row, "best_rule": dict(row[best], rule=best)}


def gap_closed(summary, name):
    """(best single rule - ``name``) / (best single rule - oracle) on the mean reform_time."""
    best = min(summary[r]["reform_time"]["mean"] for r in RULES)
    if "oracle" not in summary:
        return float("nan")
    room = best - summary["oracle"]["reform_time"]["mean"]
    return (best - summary[name]["reform_time"]["mean"]) / room if room > 0 else float("nan")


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
    p.add_argument("models", nargs="*", help="model directories (policy.npz inside)")
    p.add_argument("--missions", type=int, default=200)
    p.add_argument("--first-seed", type=int, default=1_000_000)
    p.add_argument("--family", default="generated")
    p.add_argument("--out", default="")
    p.add_argument("--no-oracle", action="store_true",
                   help="leave out the lookahead and oracle policies (their search is the "
                        "slowest part)")
    args = p.parse_args(argv)
    from formation_env.scenario import generate

    fam = generate.family(args.family)
    if fam is None:
        raise ValueError(f"--family: expected one of {list(generate.FAMILIES)}")
    models = {}
    if args.models:
        from sb3_contrib import MaskablePPO

        from formation_env.wrappers import LeaderSelectVecEnv

        for path in args.models:  # data only: nothing from the directory is unpickled or run
            wrapper = checkpoints.read_json(Path(path) / "config.json").get("wrapper")
            wrapper = wrapper if isinstance(wrapper, dict) else {}  # the leader env's options
            spaces = LeaderSelectVecEnv(fam.draw(args.first_seed), 1,
                                        lookahead=int(wrapper.get("lookahead", 0)))
            models[Path(path).name] = checkpoints.load_model_dir(
                MaskablePPO, path, observation_space=spaces.single_observation_space,
                action_space=spaces.single_action_space)
    policies = list(RULES) + list(models)
    oracles = () if args.no_oracle else tuple(ORACLES)
    start = time.time()
    rows = []
    for k in range(args.missions):
        seed = args.first_seed + k
        sc = fam.draw(seed)
        row = run_mission(sc, seed, policies, models)
        row.update(run_oracles(sc, seed, oracles))
        rows.append(dict(seed=seed, **with_best_rule(row)))
    wall = time.time() - start
    rng = np.random.default_rng(0)
    summary = {}
    names = list(RULES) + ["best_rule", *oracles] + list(models)
    for name in names:
        summary[name] = {}
        for m in METRICS:
            x = np.array([r[name][m] for r in rows])
            summary[name][m] = dict(mean=float(x.mean()), ci95=bootstrap_ci(x, rng))
    for name in names:
        summary[name]["gap_closed"] = gap_closed(summary, name)
    comparisons = {}
    for learned in models:
        for rule in list(RULES) + ["best_rule", *oracles]:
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
    lines = [f"Per policy, mean [95% bootstrap interval] over {n} held-out missions; gap_closed "
             f"on reform_time (the score), from the best single rule (0) to the oracle (1):",
             "", "| policy | " + " | ".join(METRICS) + " | gap_closed |",
             "|---" * (len(METRICS) + 2) + "|"]
    for name, s in summary.items():
        cells = [f"{s[m]['mean']:.3f} [{s[m]['ci95'][0]:.3f}, {s[m]['ci95'][1]:.3f}]"
                 for m in METRICS]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {s['gap_closed']:.2f} |")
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
    raise SystemExit(checkpoints.run_cli(main))
