"""BenchMARL's MAPPO / IPPO on the formation env, trained then evaluated on held-out seeds.

    # in the BenchMARL venv (.ci/benchmarl.sh makes one: torch 2.13.0 CPU, benchmarl 1.5.2)
    python training/benchmarl_baselines.py train --algorithm mappo --scenario paper_disturbed \\
        --frames 36000 --out docs/data/benchmarl/mappo_paper_disturbed
    python training/benchmarl_baselines.py train --algorithm ippo --scenario six_robots \\
        --residual --deal-robots --out docs/data/benchmarl/ippo_residual_six_robots
    python training/benchmarl_baselines.py reference --scenario six_robots --deal-robots \\
        --out docs/data/benchmarl/reference_six_robots
    python training/benchmarl_baselines.py table docs/data/benchmarl    # docs/results.md's table

``train`` runs a BenchMARL experiment (:mod:`formation_env.adapters.benchmarl`, default
hyper-parameters from BenchMARL's YAML except the frame budget and ``on_policy_n_minibatch_iters``
, and one torch thread), saves the policy weights (``policy.pt``, loaded with
``weights_only=True``) and evaluates the deterministic policy on ``--episodes`` episodes with
seeds ``--eval-seed ...`` of the plain scenario (training envs are seeded 0..9 and then draw
their episodes from their own generators, so the evaluation episodes are held out), writing
``results.json`` with one row per episode in ``training/evaluate.py``'s format.  ``reference``
runs the paper's controller through the same loop on the same seeds (its rows equal
``training/evaluate.py reference``'s).  ``--deal-robots`` deals the robots to random start slots
(the reset option ``robot_order``): per evaluation seed by :func:`dealt_order`, and at every
training reset; for ``six_robots``, which has no random start or disturbance.  ``table``
reads every ``results.json`` under a directory and prints the comparison with 95% intervals
and paired Wilcoxon signed-rank tests against the reference (pairs: the same seed).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

METRICS = ("completed", "formation_error", "tracking_error", "min_separation", "return")


def train(args) -> None:
    import torch
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment
    from benchmarl.models.mlp import MlpConfig

    from formation_env.adapters.benchmarl import FormationTask, experiment_config

    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    logs = Path(args.logs) / out.name  # BenchMARL's own folder (CSV logs, a config pickle)
    logs.mkdir(parents=True, exist_ok=True)
    algorithm = {"mappo": MappoConfig, "ippo": IppoConfig}[args.algorithm].get_from_yaml()
    task = FormationTask.from_scenario(args.scenario, residual=args.residual,
                                       deal_robots=args.deal_robots)
    cfg = experiment_config(max_n_frames=args.frames, evaluation=False,
                            on_policy_collected_frames_per_batch=args.batch,
                            on_policy_n_minibatch_iters=args.minibatch_iters,
                            save_folder=str(logs))
    experiment = Experiment(task=task, algorithm_config=algorithm,
                            model_config=MlpConfig.get_from_yaml(),
                            critic_model_config=MlpConfig.get_from_yaml(), seed=args.seed,
                            config=cfg)
    start = time.perf_counter()
    if args.frames > 0:  # --frames 0: the policy as initialised, evaluated untrained
        experiment.run()
    train_s = time.perf_counter() - start
    policy = experiment.policy
    torch.save(policy.state_dict(), out / "policy.pt")
    start = time.perf_counter()
    rows = evaluate_policy(policy, task.config, args.episodes, args.eval_seed)
    name = (f"{args.algorithm}{'_residual' if args.residual else ''}"
            f"{'_untrained' if args.frames == 0 else ''}")
    (out / "results.json").write_text(json.dumps(dict(
        policy=name, scenario=args.scenario, episodes=args.episodes, seed=args.eval_seed,
        frames=int(experiment.total_frames), train_seconds=train_s,
        eval_seconds=time.perf_counter() - start, settings=vars(args),
        episodes_detail={name: rows}), indent=1))
    print(f"{name} on {args.scenario}: {experiment.total_frames} frames in {train_s:.0f} s; "
          f"mean return {np.mean([r['return'] for r in rows]):.1f}")


def dealt_order(seed: int, num_robots: int) -> np.ndarray:
    """The start-slot deal of evaluation episode ``seed`` (``--deal-robots``): a permutation drawn
    from the seed apart from the env's own stream, as ``benchmarks/safety_eval.py`` draws it."""
    return np.random.default_rng([seed, 13]).permutation(num_robots)


def evaluate_policy(policy, task_config, episodes, seed, max_cycles=None, deal_robots=None
                    ) -> list[dict]:
    """The BenchMARL policy, deterministic, on the plain env (full infos): one env per seed,
    stepped in lockstep so that each step is one policy call for all of them.  Per episode the
    figures of ``training/evaluate.py``'s rows (formation and tracking error, minimum
    separation, return), computed the same way.  ``deal_robots`` (default: the task's): each
    episode's robots dealt to start slots by :func:`dealt_order`."""
    import torch
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    def act(x):
        x = torch.as_tensor(x)
        td = TensorDict({"robot": TensorDict({"observation": x}, batch_size=x.shape[:2])},
                        batch_size=x.shape[:1])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return policy(td)["robot", "action"].numpy()

    if deal_robots is None:
        deal_robots = bool(task_config.get("deal_robots", False))
    return run_lockstep(act, task_config["scenario"], episodes, seed, max_cycles,
                        residual=task_config["residual"] and task_config, deal_robots=deal_robots)


def run_lockstep(act, scenario, episodes, seed, max_cycles=None, residual=None,
                 deal_robots=False) -> list[dict]:
    """Episodes ``seed .. seed + episodes - 1`` of ``act`` (observations ``(E, N, obs_dim)`` ->
    actions ``(E, N, 2)``) on one plain ParallelEnv per seed, stepped in lockstep; ``residual``:
    a task config whose ``residual_scale`` / ``residual_features`` wrap each env in
    :class:`formation_env.wrappers.ResidualParallelEnv`."""
    import formation_env
    from formation_env.wrappers import ResidualParallelEnv

    def make():
        env = formation_env.parallel_env(scenario, max_cycles=max_cycles)
        if residual:
            env = ResidualParallelEnv(env, scale=residual["residual_scale"],
                                      features=residual["residual_features"].split(","))
        return env

    seeds = list(range(seed, seed + episodes))
    envs = [make() for _ in seeds]
    names = envs[0].possible_agents

    def options(s):
        return {"robot_order": dealt_order(s, len(names))} if deal_robots else None

    obs = [env.reset(seed=s, options=options(s))[0] for env, s in zip(envs, seeds)]
    acc = [dict(fe=[], te=[], ms=[], col=0, ret=0.0) for _ in seeds]
    active = list(range(len(envs)))
    while active:
        act_rows = act(np.stack([[obs[i][a] for a in names] for i in active]))
        still = []
        for row, i in enumerate(active):
            o, rewards, _, _, infos = envs[i].step(dict(zip(names, act_rows[row])))
            obs[i], a, first = o, acc[i], infos[names[0]]
            a["fe"].append(first["formation_error"])
            a["te"].append(np.mean([infos[n]["tracking_error"] for n in names]))
            a["ms"].append(first["min_separation"])
            a["col"] += bool(first["collision"])
            a["ret"] += float(np.mean([rewards[n] for n in names]))
            if envs[i].agents:
                still.append(i)
        active = still
    return [dict(seed=s, formation_error=float(np.mean(a["fe"])),
                 tracking_error=float(np.mean(a["te"])), min_separation=float(np.min(a["ms"])),
                 collisions=int(a["col"]), steps=len(a["fe"]), **{"return": a["ret"]},
                 **({"robot_order": dealt_order(s, len(names)).tolist()} if deal_robots else {}))
            for s, a in zip(seeds, acc)]


def reference(args) -> None:
    """The paper's controller (``ReferencePolicy``) through the same lockstep loop."""
    import formation_env
    from formation_env.policies import ReferencePolicy

    env = formation_env.parallel_env(args.scenario)
    if env.scenario.control.safety == "cbf":
        raise ValueError(f"--scenario: {args.scenario!r} has control.safety = 'cbf', whose filter "
                         f"needs each env's own state; this lockstep loop supports the others")
    policy = ReferencePolicy(env)
    start = time.perf_counter()
    rows = run_lockstep(policy.act, args.scenario, args.episodes, args.eval_seed,
                        deal_robots=args.deal_robots)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(dict(
        policy="reference", scenario=args.scenario, episodes=args.episodes, seed=args.eval_seed,
        eval_seconds=time.perf_counter() - start, settings=vars(args),
        episodes_detail={"reference": rows}), indent=1))
    print(f"reference on {args.scenario}: mean return "
          f"{np.mean([r['return'] for r in rows]):.1f}")


# --- the table -----------------------------------------------------------------------------------


def completed(row, max_steps) -> float:
    """1 if the episode ran the whole path without a collision, else 0."""
    return float(row["steps"] >= max_steps and row["collisions"] == 0)


def interval(x) -> tuple[float, float]:
    from scipy import stats

    x = np.asarray(x, dtype=float)
    if len(x) < 2:
        return float(x.mean()), 0.0
    return float(x.mean()), float(stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1)
                                  / math.sqrt(len(x)))


def wilcoxon(x, y, higher_is_better=True) -> str:
    """Two-sided paired Wilcoxon signed-rank p-value of ``x - y`` and whether ``x`` is better
    or worse than ``y`` by the median of the non-zero differences (the pairs the test ranks; for
    a 0/1 figure such as ``completed``, the sign of the majority); '-' if all pairs are
    equal."""
    from scipy import stats

    d = np.asarray(x, float) - np.asarray(y, float)
    if np.all(d == 0):
        return "-"
    better = (np.median(d[d != 0]) > 0) == higher_is_better
    return f"{stats.wilcoxon(x, y).pvalue:.2g} ({'better' if better else 'worse'})"


def load_rows(directory: Path) -> dict:
    """``{scenario: {policy: {seed: row}}}`` from every results.json under ``directory``."""
    out = {}
    for path in sorted(directory.rglob("results.json")):
        res = json.loads(path.read_text())
        for name, rows in res["episodes_detail"].items():
            info = dict(frames=res.get("frames"), train_seconds=res.get("train_seconds"))
            out.setdefault(res["scenario"], {})[name] = ({r["seed"]: r for r in rows}, info)
    return out


def table(directory) -> str:
    import formation_env

    lines = []
    for scenario, policies in load_rows(Path(directory)).items():
        max_steps = formation_env.load_scenario(scenario).max_steps
        ref_rows, _ = policies["reference"]
        seeds = sorted(ref_rows)
        lines += [f"**{scenario}**, {len(seeds)} held-out episodes (seeds {seeds[0]}.."
                  f"{seeds[-1]}); mean ± 95% interval; p: two-sided paired Wilcoxon "
                  f"signed-rank test against the reference (same seeds); ranked by completed, "
                  f"then return", "",
                  "| policy | frames (train s) | completed | formation error [m] | "
                  "tracking error [m] | min separation [m] | return | p (completed) | "
                  "p (formation error) | p (return) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        means = {name: (np.mean([completed(r, max_steps) for r in rows.values()]),
                        np.mean([r["return"] for r in rows.values()]))
                 for name, (rows, _) in policies.items()}
        for name in sorted(policies, key=lambda p: (-means[p][0], -means[p][1])):
            rows, info = policies[name]
            missing = [s for s in seeds if s not in rows]
            if missing:
                raise ValueError(f"{name} on {scenario}: no episodes for seeds {missing[:5]}")
            r = [rows[s] for s in seeds]
            dealt = [s for s in seeds if rows[s].get("robot_order")
                     != ref_rows[s].get("robot_order")]
            if dealt:
                raise ValueError(f"{name} on {scenario}: seeds {dealt[:5]} started from other "
                                 f"robot orders than the reference's (--deal-robots on both)")
            cells = []
            for k in METRICS:
                x = ([completed(row, max_steps) for row in r] if k == "completed"
                     else [row[k] for row in r])
                m, h = interval(x)
                digits = 2 if k in ("completed", "return") else 3
                cells.append(f"{m:.{digits}f} ± {h:.{digits}f}")
            tests = ["", "", ""] if name == "reference" else [
                wilcoxon([completed(row, max_steps) for row in r],
                         [completed(ref_rows[s], max_steps) for s in seeds]),
                wilcoxon([row["formation_error"] for row in r],
                         [ref_rows[s]["formation_error"] for s in seeds], higher_is_better=False),
                wilcoxon([row["return"] for row in r], [ref_rows[s]["return"] for s in seeds])]
            budget = ("-" if info["frames"] is None
                      else f"{info['frames']} ({info['train_seconds']:.0f})")
            lines.append(f"| {name} | {budget} | " + " | ".join(cells + tests) + " |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--algorithm", choices=("mappo", "ippo"), default="mappo")
    t.add_argument("--scenario", default="paper_disturbed")
    t.add_argument("--residual", action="store_true")
    t.add_argument("--frames", type=int, default=36_000, help="0: evaluate the initial policy")
    t.add_argument("--batch", type=int, default=6000, help="frames collected per iteration")
    t.add_argument("--minibatch-iters", type=int, default=10)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--episodes", type=int, default=100)
    t.add_argument("--eval-seed", type=int, default=10_000)
    t.add_argument("--out", required=True, help="results.json and policy.pt go here")
    t.add_argument("--logs", default="runs/benchmarl", help="BenchMARL's experiment folders")
    r = sub.add_parser("reference", help="the paper's controller, the same evaluation")
    r.add_argument("--scenario", default="paper_disturbed")
    r.add_argument("--episodes", type=int, default=100)
    r.add_argument("--eval-seed", type=int, default=10_000)
    r.add_argument("--out", required=True)
    for q in (t, r):
        q.add_argument("--deal-robots", action="store_true",
                       help="deal the robots to random start slots at every reset (training) "
                            "and per evaluation seed (reset option robot_order)")
    s = sub.add_parser("table")
    s.add_argument("directory")
    args = p.parse_args(argv)
    if args.command == "train":
        train(args)
    elif args.command == "reference":
        reference(args)
    else:
        print(table(args.directory))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
