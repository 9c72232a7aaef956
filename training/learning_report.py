"""The tables of docs/learning.md, from the training runs' held-out figures and fresh rollouts.

    python training/learning_report.py                  # in distribution -> docs/data/learning/
    python training/learning_report.py --ood            # + the OOD suite (benchmarks.ood)

In distribution: 100 held-out episodes of ``paper_disturbed`` (seeds 30000-30099) for every
classical baseline with its shipped tuned gains, the disturbance observer on the *tuned
reference* gains (``observer@reference``: two shipped tuning tables combined, no learning),
the privileged oracle, and every learned setting (one row per setting, its training seeds
pooled; the per-episode figures come from ``<run>/eval.json``, written by the training
scripts on the same seeds).  Columns: the benchmark's score (:mod:`formation_env.analysis.
tasks`) IQM with its 95 % interval stratified by run, the per-run IQM range, the worst-5 %
mean, gap closed and the paired Wilcoxon p (per-episode values averaged over the runs) against
the shipped strongest classical baseline (``tuned-observer``) and against
``observer@reference``, the settled formation RMS, collisions.

``--ood``: every condition of :data:`benchmarks.ood.CONDITIONS`, the classical baselines, the
oracle and the adaptation models of ``--adaptation`` (each run; the pooled row), with the
condition's strongest classical baseline and the paired test of the adaptation model against
it (one-sided question "no worse": the median difference and the two-sided p).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

SETTINGS = {  # label: run directories (glob under runs/)
    "adaptation module + oracle controller (relative loss)": "adaptation/seed*",
    "adaptation module + oracle controller (MSE loss)": "adaptation_mse/seed*",
    "residual PPO, asymmetric critic, on observer@reference": "asym/observer_s*",
    "residual PPO, plain critic, on observer@reference": "asym/observer_nopriv_s*",
    "residual PPO, asymmetric critic, on the adaptation policy": "asym/adaptation_s*",
}
CLASSICAL = ("reference", "tuned-reference", "tuned-integral", "tuned-observer")
STRONGEST_SHIPPED = "tuned-observer"
STRONGEST = "observer@reference"
KEY = "rejection_score"


def observer_on_reference(scenario):
    """The disturbance observer (alpha = 1) on the tuned reference gains."""
    from formation_env.learned import AdaptivePolicy

    return AdaptivePolicy(scenario)


def classical_policy(name, scenario):
    from formation_env.policies import make_policy

    if name == STRONGEST:
        return observer_on_reference(scenario)
    if name == "oracle":
        return make_policy("oracle", scenario)
    return make_policy(name.removeprefix("tuned-"), scenario, tuned=name.startswith("tuned-"))


def fmt(x, scale=1e3, digits=3):
    return "-" if x is None or not np.isfinite(x) else f"{scale * x:.{digits}f}"


def load_runs(runs_dir: Path) -> dict:
    out = {}
    for label, pattern in SETTINGS.items():
        runs = []
        for d in sorted(runs_dir.glob(pattern)):
            f = d / "eval.json"
            if f.is_file():
                data = json.loads(f.read_text())
                runs.append({k: np.asarray(v, float) for k, v in data.items()
                             if isinstance(v, list)} | {"name": d.name})
        if runs:
            out[label] = runs
    return out


def summarise(runs, baselines: dict, oracle) -> dict:
    from formation_env.analysis import stats, tasks

    values = np.stack([r[KEY] for r in runs])
    strata = np.repeat(np.arange(len(runs)), values.shape[1])
    point, low, high = stats.bootstrap_ci(values.ravel(), strata=strata)
    per_run = [stats.iqm(v) for v in values]
    row = dict(iqm=point, low=low, high=high, run_min=min(per_run), run_max=max(per_run),
               runs=len(runs), worst5=tasks.worst_mean(values.ravel()),
               settled=stats.iqm(np.stack([r["settled_formation_rms"] for r in runs]).ravel()),
               collided=float(np.mean([np.sum(r["collided"]) for r in runs])))
    top = stats.iqm(oracle[KEY])
    for tag, base in baselines.items():
        row[f"gap_{tag}"] = tasks.gap_closed(point, stats.iqm(base[KEY]), top)
        test = stats.paired_test(values.mean(0), base[KEY])
        row[f"p_{tag}"], row[f"diff_{tag}"] = test["p_value"], test["median_difference"]
    return row


def in_distribution(runs_dir: Path, out: Path) -> str:
    from training import learning_eval

    sc_name = learning_eval.SCENARIO
    rows, figs = {}, {}
    from formation_env.scenario import load_scenario

    sc = load_scenario(sc_name)
    for name in CLASSICAL + (STRONGEST, "oracle"):
        figs[name] = learning_eval.figures(classical_policy(name, sc), sc)
    baselines = {"shipped": figs[STRONGEST_SHIPPED], "strongest": figs[STRONGEST]}
    for name, f in figs.items():
        rows[name] = summarise([f], baselines, figs["oracle"])
    for label, runs in load_runs(runs_dir).items():
        rows[label] = summarise(runs, baselines, figs["oracle"])
    from formation_env.learned import load_adaptive_policy

    soft = [learning_eval.figures(load_adaptive_policy(d, sc, observer_gains(sc)), sc)
            for d in sorted(runs_dir.glob("adaptation/seed*"))]
    if soft:
        rows[SOFT] = summarise(soft, baselines, figs["oracle"])
    head = ("| policy | runs | score IQM [95 % CI] (mm) | per-run IQM | worst 5 % | "
            "gap closed vs tuned-observer | p vs tuned-observer | gap closed vs "
            "observer@reference | p vs observer@reference | settled formation RMS (mm) | "
            "collisions |")
    lines = [head, "|" + "---|" * 11]
    for name, r in rows.items():
        lines.append(
            f"| {name} | {r['runs']} | {fmt(r['iqm'])} [{fmt(r['low'])}, {fmt(r['high'])}] | "
            f"{fmt(r['run_min'])}-{fmt(r['run_max'])} | {fmt(r['worst5'])} | "
            f"{fmt(r['gap_shipped'], 1, 2)} | {r['p_shipped']:.2g} | "
            f"{fmt(r['gap_strongest'], 1, 2)} | {r['p_strongest']:.2g} | "
            f"{fmt(r['settled'])} | {r['collided']:g} |")
    table = "\n".join(lines)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(
        "paper_disturbed, 100 held-out episodes (seeds 30000-30099); "
        "python training/learning_report.py\n\n" + table + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1, default=float) + "\n")
    return table


OOD_CLASSICAL = ("tuned-integral", "tuned-observer", STRONGEST)
SOFT = "adaptation module on the tuned-observer gains"


def observer_gains(scenario) -> dict:
    """The tuned-observer table's controller gains (``k``, ``K``, ``repulsion_gain``)."""
    from formation_env.policies import tuned_parameters

    table = tuned_parameters(scenario)["observer"]
    return {k: table[k] for k in ("k", "K", "repulsion_gain")}


def ood(adaptation_dirs, out: Path, episodes: int, conditions=None) -> str:
    from benchmarks.ood import CONDITIONS
    from formation_env.analysis import stats, tasks
    from formation_env.learned import load_adaptive_policy
    from formation_env.scenario import load_scenario
    from training import learning_eval

    seeds = range(learning_eval.HELD_OUT.start, learning_eval.HELD_OUT.start + episodes)
    names = OOD_CLASSICAL
    variants = {"adaptation, reference gains": adaptation_dirs[:1],  # the shipped seed
                "adaptation, observer gains": adaptation_dirs}
    head = ("| condition | strongest classical: IQM (max) [c] | "
            + " | ".join(f"{v} ({len(d)} run{'s' * (len(d) > 1)}): IQM (max) [c]; median "
                         f"difference, p" for v, d in variants.items()) + " |")
    lines = [head, "|" + "---|" * (2 + len(variants))]
    record = {}
    for label in conditions or list(CONDITIONS):
        sc = load_scenario(learning_eval.SCENARIO, **CONDITIONS[label])
        figs = {n: learning_eval.figures(classical_policy(n, sc), sc, seeds) for n in names}
        iqm = {n: stats.iqm(f[KEY]) for n, f in figs.items()}
        best = min(names, key=iqm.get)
        coll = lambda f: int(np.sum(f["collided"]))  # noqa: E731
        cells = [label, f"{best} {fmt(iqm[best])} ({fmt(np.nanmax(figs[best][KEY]))}) "
                        f"[{coll(figs[best])}]"]
        record[label] = {n: {"iqm": iqm[n], "worst5": tasks.worst_mean(f[KEY]),
                             "collided": coll(f)} for n, f in figs.items()}
        record[label]["strongest"] = best
        for v, dirs in variants.items():
            gains = observer_gains(sc) if "observer" in v else None
            runs = [learning_eval.figures(load_adaptive_policy(d, sc, gains), sc, seeds)
                    for d in dirs]
            values = np.stack([r[KEY] for r in runs])
            test = stats.paired_test(values.mean(0), figs[best][KEY])
            cells.append(f"{fmt(stats.iqm(values.ravel()))} ({fmt(np.nanmax(values))}) "
                         f"[{sum(coll(r) for r in runs)}]; "
                         f"{fmt(test['median_difference'], 1e3, 3)}, {test['p_value']:.2g}")
            record[label][v] = {"iqm": stats.iqm(values.ravel()),
                                "runs": [stats.iqm(r) for r in values],
                                "collided": sum(coll(r) for r in runs), "test": test}
        lines.append("| " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)
        table = "\n".join(lines)  # written after every condition: a long run keeps its rows
        out.mkdir(parents=True, exist_ok=True)
        (out / "ood.md").write_text(
            f"paper_disturbed out of distribution (benchmarks.ood.CONDITIONS), {episodes} "
            f"held-out episodes per cell; python training/learning_report.py --ood "
            f"--no-in-distribution --episodes {episodes}\n\n"
            f"Score [mm]: IQM (max) [episodes with a collision]; median difference [mm] "
            f"and paired Wilcoxon p against the strongest classical baseline\n\n"
            + table + "\n")
        (out / "ood.json").write_text(json.dumps(record, indent=1, default=float) + "\n")
    return "\n".join(lines)


class _Partial:
    """The oracle with one privileged piece replaced (the headroom's decomposition): ``what``
    is ``payload`` (nominal plant), ``friction`` (no friction feed-forward), ``disturbance``
    (none fed forward), ``lagged`` (the disturbance torque of the step before).  Diagnostic
    only: it reads env.privileged()."""

    def __init__(self, scenario, what):
        from formation_env.policies.oracle import OraclePolicy

        self.oracle, self.what, self.previous = OraclePolicy(scenario), what, None
        self.nominal = self.oracle.scenario.model.plant()

    def bind(self, env):
        self.oracle.bind(env)
        self.env = env

    def reset(self, num_envs=None):
        self.previous = None

    def reset_envs(self, ids):
        if self.previous is not None:  # a new episode: its own disturbance from now on
            self.previous[np.asarray(ids)] = np.nan

    def act(self, obs):
        info = dict(self.env.privileged())
        if self.what == "payload":
            info["mbar_v"] = np.full_like(info["mbar_v"], self.nominal.mbar_v)
            info["mbar_w"] = np.full_like(info["mbar_w"], self.nominal.mbar_w)
        elif self.what == "friction":
            info["friction_torque"] = np.zeros_like(info["friction_torque"])
        elif self.what == "disturbance":
            info["disturbance_torque"] = np.zeros_like(info["disturbance_torque"])
        elif self.what == "lagged":
            now = info["disturbance_torque"]
            old = now if self.previous is None else np.where(np.isnan(self.previous), now,
                                                             self.previous)
            self.previous, info["disturbance_torque"] = now.copy(), old
        torque = self.oracle.torques(obs, info)
        limit = self.oracle.scenario.model.torque_limit
        return np.clip(torque / limit, -1.0, 1.0).astype(np.float32)


class _StudentWithTruth:
    """The adaptation student with its payload (``payload``) or its lumped torque (``lumped``)
    estimate replaced by the true one: where the student's remaining gap is."""

    def __init__(self, policy, what):
        self.policy, self.what = policy, what
        self.estimate = policy.estimate
        policy.estimate = self._estimate

    def bind(self, env):
        self.env = env

    def reset(self, num_envs=None):
        self.policy.reset(num_envs)

    def reset_envs(self, ids):
        self.policy.reset_envs(ids)

    def _estimate(self, window):
        est = self.estimate(window)
        info = self.env.privileged()
        if self.what == "payload":
            est[..., 0] = info["payload"]
        else:
            est[..., 1:] = info["friction_torque"] - info["disturbance_torque"]
        return est

    def act(self, obs):
        return self.policy.act(obs)


def headroom(model, out: Path) -> str:
    """The score of the oracle with one piece missing, and of the student with one estimate
    made exact (module docstring of :class:`_Partial`)."""
    from formation_env.analysis import stats
    from formation_env.learned import load_adaptive_policy
    from formation_env.scenario import load_scenario
    from training import learning_eval

    sc = load_scenario(learning_eval.SCENARIO)
    cases = {"oracle": classical_policy("oracle", sc)}
    for what, label in (("payload", "oracle, nominal payload"),
                        ("friction", "oracle, no friction feed-forward"),
                        ("disturbance", "oracle, no disturbance feed-forward"),
                        ("lagged", "oracle, disturbance torque one step old")):
        cases[label] = _Partial(sc, what)
    cases[STRONGEST + " (no payload, lumped torque one step old)"] = observer_on_reference(sc)
    cases["adaptation student"] = load_adaptive_policy(model, sc)
    cases["student, true payload"] = _StudentWithTruth(load_adaptive_policy(model, sc),
                                                       "payload")
    cases["student, true lumped torque"] = _StudentWithTruth(load_adaptive_policy(model, sc),
                                                             "lumped")
    lines = ["| controller | score IQM (mm) | settled formation RMS IQM (mm) |", "|---|---|---|"]
    for label, policy in cases.items():
        f = learning_eval.figures(policy, sc)
        lines.append(f"| {label} | {fmt(stats.iqm(f[KEY]))} | "
                     f"{fmt(stats.iqm(f['settled_formation_rms']))} |")
        print(lines[-1], flush=True)
    table = "\n".join(lines)
    out.mkdir(parents=True, exist_ok=True)
    (out / "headroom.md").write_text(
        f"paper_disturbed, 100 held-out episodes; python training/learning_report.py "
        f"--headroom --no-in-distribution (student: {model})\n\n" + table + "\n")
    return table


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", default="runs", help="directory of the training runs")
    p.add_argument("--out", default="docs/data/learning", help="where the tables go")
    p.add_argument("--ood", action="store_true", help="also run the OOD suite")
    p.add_argument("--no-in-distribution", action="store_true",
                   help="skip the in-distribution table")
    p.add_argument("--adaptation", nargs="*", default=None,
                   help="adaptation model directories for --ood (default: runs/adaptation/*)")
    p.add_argument("--episodes", type=int, default=100, help="held-out episodes per OOD cell")
    p.add_argument("--conditions", nargs="*", default=None,
                   help="a subset of benchmarks.ood.CONDITIONS' labels, in this order")
    p.add_argument("--headroom", action="store_true",
                   help="the headroom's decomposition (oracle minus one piece; student plus "
                        "one true estimate)")
    p.add_argument("--model", default="training/models/adaptation",
                   help="the adaptation model of --headroom")
    args = p.parse_args(argv)
    out = Path(args.out)
    if args.headroom:
        headroom(args.model, out)
    if not args.no_in_distribution:
        print(in_distribution(Path(args.runs), out), flush=True)
    if args.ood:
        dirs = args.adaptation or sorted(str(d) for d in Path(args.runs).glob("adaptation/seed*"))
        if not dirs:
            raise SystemExit("error: --ood: no adaptation model (runs/adaptation/seed*)")
        ood(dirs, out, args.episodes, args.conditions)


if __name__ == "__main__":
    main()
