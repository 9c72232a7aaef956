"""Evaluate a saved policy, or a baseline by name, on seeded episodes.

    python training/evaluate.py reference --scenario paper_disturbed --episodes 20
    python training/evaluate.py training/models/residual --episodes 20 --compare reference
    python training/evaluate.py training/models/leader --compare specialist nearest_capable

Policies (``policy`` and ``--compare``):

* the classical controllers of :mod:`formation_env.policies`: ``reference`` (the paper's),
  ``observer`` (plus disturbance-observer compensation), ``integral`` (plus integral action with
  anti-windup), each with the scenario's gains, or as ``tuned-reference``, ``tuned-observer``,
  ``tuned-integral`` with the gains ``python -m baselines.tune`` shipped for the scenario;
* a residual model directory (``model.zip``, ``vecnormalize.npz``, ``config.json`` as written by
  ``train_residual.py``): PPO residual on top of the reference controller;
* ``specialist``, ``nearest_capable``, ``min_travel``: leader-choice rules on
  :class:`formation_env.wrappers.LeaderSelectWrapper` (the paper's rule is ``specialist``);
* a leader model directory (``model.zip``, ``config.json`` from ``train_leader.py``);
* ``oracle``: the privileged oracle (:mod:`formation_env.policies.oracle`, not deployable), and
  ``floor``: the tuned reference on the scenario without disturbances (the oracle's floor);
  both are added to every controller table (``--no-headroom`` leaves them out).

For controllers the first table is the task's score (:mod:`formation_env.analysis.tasks`, whose
docstrings define it): the disturbance-rejection score over the scenario's settled window as
IQM [95 % stratified-bootstrap interval], the mean of the worst 5 % of episodes and the worst,
its parts (settled formation and tracking RMS, effort), the censored re-formation time with the
unsettled switches counted, the episodes with a collision and those without a score (NaN), the
two-sided Wilcoxon p against the first policy, and ``gap closed`` = (strongest classical -
policy) / (strongest classical - oracle) on the score's IQM.

For each policy it runs episodes with seeds ``seed, seed + 1, ...`` (default: the held-out set
of :data:`analysis.stats.SEEDS`, from 30000) and reports the mean and 95% interval (Student
t over episodes) of: the episode-mean formation error, the mean tracking error, the minimum
separation between reference points, the collision steps, the return (sum over steps of the
agents' mean reward).  Controllers run all their episodes at once on the batched env
(:mod:`baselines.rollout`) and get, in a third table, diagnostic figures
(:data:`BENCH_METRICS`, :func:`formation_env.analysis.metrics.separated_metrics`: steady tracking
10 s after every switch, re-formation, safety, effort; not ``reform_peak_error``, the
reference's own jump, nor ``collided``, counted in the first table) as IQM with 95%
stratified-bootstrap intervals and a two-sided Wilcoxon signed-rank p-value against the first
policy on the same seeds
(:mod:`formation_env.analysis.stats`).  For leader choice: ``settle_time``, the episode's mean
re-formation time over the switches that settled (formation error below the threshold, 0.2 m,
and staying below until the next zone); ``settled``, the fraction of switches that settled (a
collision ends an episode unsettled); the median settling time over all switches with the
unsettled ones counted as never; formation error, separation, collisions and the wrapper's
return.  The table is printed and saved as ``table.md`` and ``results.json`` in
``--out``; the trajectory and time-series figures of the first episode (shared plotting
module) are saved there too, with ``--plots``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import formation_env  # noqa: E402
from baselines.rollout import episode_figures, rollout  # noqa: E402
from formation_env import policies  # noqa: E402
from formation_env.analysis import stats, tasks  # noqa: E402
from formation_env.envs.leader_choice import RULES  # noqa: E402
from formation_env.wrappers.residual import ResidualCore, ResidualParallelEnv  # noqa: E402
from training import checkpoints  # noqa: E402

# completed first: an episode cut short by a collision has fewer steps of cost, so its return
# alone can beat a completed one's; tables rank by completed, then return
RESIDUAL_METRICS = ("completed", "formation_error", "tracking_error", "min_separation",
                    "collisions", "return")
LEADER_METRICS = ("settle_time", "settled", "formation_error", "min_separation", "collisions",
                  "return")


# --- loading -------------------------------------------------------------------------------------


def load_config(path) -> dict:
    """``config.json`` of a model directory; a missing or damaged one is a
    :class:`training.checkpoints.CheckpointError` naming it."""
    return checkpoints.read_json(Path(path) / "config.json")


def load_model(cls, model_dir, **kwargs):
    """``model.zip`` of a model directory, checked against the size and SHA-256 recorded in
    its ``config.json`` (if any) and for zip damage: a clear error naming the file."""
    model_dir = Path(model_dir)
    return checkpoints.load_model(cls, model_dir / "model.zip",
                                  record=checkpoints.model_file_record(model_dir, "model.zip"),
                                  recorded_in=model_dir / "config.json", **kwargs)


CLASSICAL_BASELINES = (tuple(policies.CLASSICAL)
                       + tuple(f"tuned-{p}" for p in policies.CLASSICAL))
HEADROOM = ("oracle", "floor")  # the privileged oracle, the tuned reference without disturbance
CONTROL_BASELINES = CLASSICAL_BASELINES + HEADROOM
# the diagnostic figures (formation_env.analysis.metrics.separated_metrics), for every
# controller; reform_peak_error (the reference's jump, equal for every policy) and collided
# (counted in the task table) are left out: they rank no policy
BENCH_METRICS = ("steady_formation_rms", "steady_tracking_rms", "reform_settle_time",
                 "reform_unsettled", "reform_overshoot", "min_body_gap", "rms_torque",
                 "saturated_fraction")
# the task's score and its parts (formation_env.analysis.tasks), reported first
TASK_METRICS = tasks.REJECTION_KEYS + tasks.REFORMATION_KEYS


def kind_of(policy: str) -> str:
    if policy in CONTROL_BASELINES:
        return policy
    if policy in RULES:
        return "rule"
    path = Path(policy)
    if path.is_dir() and not (path / "model.zip").exists():
        raise checkpoints.CheckpointError(f"{path / 'model.zip'}: missing (policy {policy!r} is "
                                          f"a directory but not a model directory)")
    if not (path / "model.zip").exists():
        raise ValueError(f"policy: {policy!r} is neither a baseline (reference, observer, "
                         f"{', '.join(RULES)}) nor a model directory with model.zip")
    return load_config(path).get("kind", "residual")


class ResidualModelPolicy:
    """A trained residual as a policy on the *plain* ParallelEnv: features, VecNormalize
    statistics and PPO's deterministic residual, composed with the reference torque exactly as
    :class:`formation_env.wrappers.ResidualWrapper` does."""

    def __init__(self, model_dir, scenario):
        from stable_baselines3 import PPO

        model_dir = Path(model_dir)
        cfg = load_config(model_dir)
        for key in ("scale", "features"):
            if key not in cfg:
                raise checkpoints.CheckpointError(f"{model_dir / 'config.json'}: no {key!r} "
                                                  f"(not written by train_residual.py?)")
        features = cfg["features"].split(",") if cfg["features"] else ()
        space_env = ResidualParallelEnv(formation_env.parallel_env(scenario), cfg["scale"],
                                        features)  # for the model's spaces only
        agent = space_env.possible_agents[0]
        self.model = load_model(PPO, model_dir, device="cpu",
                                observation_space=space_env.observation_space(agent),
                                action_space=space_env.action_space(agent))
        name = checkpoints.VECNORM_FILE
        if not (model_dir / name).exists() and (model_dir / "vecnormalize.pkl").exists():
            name = "vecnormalize.pkl"  # an earlier version's pickle: refused, with the fix
        vn = checkpoints.read_vecnormalize(
            model_dir / name, record=checkpoints.model_file_record(model_dir, name, cfg),
            recorded_in=model_dir / "config.json")
        self.obs_mean, self.obs_var = vn["obs_mean"], vn["obs_var"]
        self.clip_obs, self.epsilon = float(vn["clip_obs"]), float(vn["epsilon"])
        self.norm_obs = bool(vn["norm_obs"])
        self.cfg = cfg
        if cfg.get("base_gains"):  # trained on top of other gains (train_residual.py --base)
            scenario = formation_env.load_scenario(scenario, control=cfg["base_gains"])
        self.scenario = scenario
        self.reset(1)

    def reset(self, num_envs=1):
        """Feature state for observations ``(num_envs, N, obs_dim)``."""
        n = self.scenario.num_robots
        self.core = ResidualCore(self.scenario, num_envs * n, self.cfg["scale"],
                                 self.cfg["features"].split(",") if self.cfg["features"] else (),
                                 **self.cfg.get("base_observer", {}))

    def reset_envs(self, ids):
        n = self.scenario.num_robots
        slots = (np.asarray(ids)[:, None] * n + np.arange(n)).ravel()
        self.core.reset_state(slots)

    def act(self, obs):
        """Actions ``(B, N, 2)`` for observations ``(B, N, obs_dim)``."""
        obs = np.asarray(obs)
        raw = obs.reshape(-1, obs.shape[-1])
        aug = self.core.observe(raw, update=True)
        if self.norm_obs:
            aug = np.clip((aug - self.obs_mean) / np.sqrt(self.obs_var + self.epsilon),
                          -self.clip_obs, self.clip_obs).astype(np.float32)
        residual, _ = self.model.predict(aug, deterministic=True)
        return self.core.action(raw, residual).reshape(obs.shape[:-1] + (2,))

    def __call__(self, obs):
        names = list(obs)
        return dict(zip(names, self.act(np.stack([obs[a] for a in names])[None])[0]))


def make_control_policy(policy, kind, env):
    """A batched controller (``reset``, ``reset_envs``, ``act``; also callable on one env's
    observation dict): a classical policy of :mod:`formation_env.policies` (``tuned-<name>``:
    with the scenario's shipped tuned gains) or a residual model."""
    if kind == "floor":  # the oracle's loop without disturbance (control_rows drops them)
        return policies.make_policy("reference", env, tuned=True)
    if kind in CONTROL_BASELINES:
        name = kind.removeprefix("tuned-")
        return policies.make_policy(name, env, tuned=kind.startswith("tuned-"))
    return ResidualModelPolicy(policy, policies.scenario_of(env))


def undisturbed(scenario):
    """``scenario`` with every disturbance off (where ``floor`` runs)."""
    off = {k: [0.0, 0.0] for k in ("payload", "viscous", "coulomb", "torque_bias",
                                   "torque_amplitude", "torque_bias_nm", "torque_amplitude_nm")}
    return formation_env.load_scenario(scenario, disturbance=off)


# --- running -------------------------------------------------------------------------------------


def control_rows(scenario, policy, seeds, max_cycles=None) -> list[dict]:
    """Episodes of a batched controller on ``seeds`` (consecutive), all at once on the batched
    env (bit for bit separate ParallelEnvs); per-episode figures: the whole-episode means of
    :data:`RESIDUAL_METRICS` and the benchmark's :data:`BENCH_METRICS`."""
    ep = rollout(scenario, policy, seeds, max_cycles=max_cycles)
    figs = episode_figures(ep)
    sc = formation_env.load_scenario(scenario)
    figs.update(tasks.rejection_figures(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                                        ep.tracking_error, ep.action, figs["collided"],
                                        sc.reward.steady_after))
    figs.update(tasks.reformation_figures(ep.time, ep.alive, ep.active_zone,
                                          ep.formation_error))
    alive = ep.alive
    n = alive.sum(0)
    fe = np.where(alive, ep.formation_error, 0.0).sum(0) / n
    te = np.where(alive[..., None], ep.tracking_error, 0.0).sum((0, 2)) / (
        n * ep.tracking_error.shape[-1])
    ret = np.where(alive, ep.reward.mean(-1), 0.0).sum(0)
    rows = []
    for b, seed in enumerate(ep.seeds):
        # completed: the episode did not end in a collision (it ran its path, or max_cycles)
        row = dict(seed=int(seed), completed=float(not figs["collided"][b]),
                   formation_error=float(fe[b]), tracking_error=float(te[b]),
                   min_separation=float(figs["min_separation"][b]),
                   collisions=int(figs["collision_steps"][b]), steps=int(n[b]),
                   **{"return": float(ret[b])})
        row.update({k: float(figs[k][b]) for k in BENCH_METRICS + TASK_METRICS
                    + ("collided",)})
        rows.append(row)
    return rows


def run_leader_episode(wrapper, choose, seed) -> dict:
    """One episode of leader choice; ``choose(wrapper, obs) -> robot index``.

    Per switch: the settling time (formation error below the wrapper's threshold and staying
    there until the next zone entry), ``None`` if it never settles (a collision ends the
    episode unsettled)."""
    obs, info = wrapper.reset(seed=seed)
    done, ret, fe_sum, steps, col = False, 0.0, 0.0, 0, 0
    switches, ms, choices = [], [], []
    while not done:
        zone = info["zone"]
        a = choose(wrapper, obs)
        choices.append(int(a))
        obs, r, term, trunc, info = wrapper.step(a)
        done = term or trunc
        ret += r
        if "segment_steps" in info:
            switches.append(dict(zone=zone, leader=int(a), settle_time=info["settle_time"],
                                 collision=bool(info["collision"])))
            fe_sum += info["segment_formation_error"] * info["segment_steps"]
            steps += info["segment_steps"]
            ms.append(info["min_separation"])
            col += int(info["collision"])
    settled = [s["settle_time"] for s in switches if s["settle_time"] is not None]
    return dict(seed=seed, settle_time=float(np.mean(settled)) if settled else math.nan,
                settled=len(settled) / max(len(switches), 1),
                formation_error=fe_sum / max(steps, 1),
                min_separation=float(np.min(ms)) if ms else math.nan, collisions=col,
                choices=choices, switches=switches, **{"return": ret})


def pooled_settling(rows) -> dict:
    """Over every switch of every episode: count, settled fraction, median settling time with
    the unsettled ones counted as never (infinite)."""
    times = [s["settle_time"] for r in rows for s in r["switches"]]
    x = np.array([math.inf if t is None else t for t in times])
    return dict(switches=len(x), settled=float(np.isfinite(x).mean()) if len(x) else math.nan,
                median_settle_time=float(np.median(x)) if len(x) else math.nan)


def leader_chooser(policy, wrapper):
    if policy in RULES:
        return lambda w, obs: w.rule_action(policy)
    from sb3_contrib import MaskablePPO

    model = load_model(MaskablePPO, policy, device="cpu",
                       observation_space=wrapper.observation_space,
                       action_space=wrapper.action_space)

    def choose(w, obs):
        a, _ = model.predict(obs, action_masks=w.action_masks(), deterministic=True)
        return int(a)

    return choose


def summarize(rows, keys) -> dict:
    """Mean and 95% interval half-width (Student t) per key."""
    from scipy import stats

    out = {}
    for k in keys:
        x = np.array([r[k] for r in rows], dtype=float)
        x = x[np.isfinite(x)]
        n = len(x)
        mean = float(x.mean()) if n else math.nan
        half = float(stats.t.ppf(0.975, n - 1) * x.std(ddof=1) / math.sqrt(n)) if n > 1 else 0.0
        out[k] = dict(mean=mean, ci95=half, min=float(x.min()) if n else math.nan,
                      max=float(x.max()) if n else math.nan, n=n)
    return out


def evaluate(policy, scenario, episodes=20, seed=10_000, max_cycles=None, leader_kwargs=None,
             progress=False):
    """Run ``episodes`` seeded episodes of ``policy``; returns ``(rows, summary, kind)``."""
    from tqdm import tqdm

    kind = kind_of(policy)
    seeds = range(seed, seed + episodes)
    rows = []
    if kind in CONTROL_BASELINES or kind == "residual":
        sc = formation_env.load_scenario(scenario)
        if kind == "floor":
            sc = undisturbed(sc)
        rows = control_rows(sc, make_control_policy(policy, kind, sc), seeds, max_cycles)
        keys = RESIDUAL_METRICS + BENCH_METRICS + TASK_METRICS
    else:
        from formation_env.wrappers import LeaderSelectWrapper

        kwargs = dict(leader_kwargs or {})
        if kind == "leader":
            kwargs = {**load_config(policy).get("wrapper", {}), **kwargs}
        w = LeaderSelectWrapper(scenario, max_cycles=max_cycles, **kwargs)
        choose = leader_chooser(policy, w)
        for s in tqdm(seeds, desc=str(policy), disable=not progress):
            rows.append(run_leader_episode(w, choose, s))
        keys = LEADER_METRICS
    summary = summarize(rows, keys)
    if kind in ("rule", "leader"):
        summary["pooled"] = pooled_settling(rows)
    return rows, summary, kind


def format_table(results: dict, keys) -> str:
    """Markdown table: one row per policy, ``mean ± ci95`` per metric; controller tables
    ranked by the completed fraction, then the return."""
    if "completed" in keys:  # a crashed episode never ranks above a completed one
        results = dict(sorted(results.items(), key=lambda kv: (-kv[1]["completed"]["mean"],
                                                                 -kv[1]["return"]["mean"])))
    head = "| policy | " + " | ".join(keys) + " |"
    lines = [head, "|" + "---|" * (len(keys) + 1)]
    for name, summ in results.items():
        cells = []
        for k in keys:
            s = summ[k]
            digits = 2 if k in ("return", "collisions", "settle_time", "settled",
                                "completed") else 3
            cells.append(f"{s['mean']:.{digits}f} ± {s['ci95']:.{digits}f}")
        if "pooled" in summ:
            pooled = summ["pooled"]
            cells.append(f"{pooled['median_settle_time']:.2f} ({pooled['switches']})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if any("pooled" in summ for summ in results.values()):
        lines[0] += " median settle over switches [s] (n) |"
        lines[1] += "---|"
    return "\n".join(lines)


def benchmark_table(all_rows: dict, keys) -> str:
    """Markdown: per policy and metric, the IQM over episodes with its 95% stratified-bootstrap
    interval, and the Wilcoxon p-value against the first policy."""
    first = next(iter(all_rows))
    lines = ["| policy | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for name, rows in all_rows.items():
        cells = []
        for k in keys:
            x = np.array([r[k] for r in rows], dtype=float)
            if not np.isfinite(x).any():
                cells.append("n/a")
                continue
            point, low, high = stats.bootstrap_ci(x[np.isfinite(x)])
            cell = f"{point:.4g} [{low:.4g}, {high:.4g}]"
            if name != first:
                p = stats.paired_test(x, [r[k] for r in all_rows[first]])["p_value"]
                cell += f" p={p:.2g}"
            cells.append(cell)
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(x, digits=3, scale=1.0):
    return "n/a" if not np.isfinite(x) else f"{scale * x:.{digits}g}"


def task_table(all_rows: dict, classical=CLASSICAL_BASELINES, oracle="oracle") -> str:
    """Markdown: the task's score first (:mod:`formation_env.analysis.tasks`), per policy: the
    disturbance-rejection score [mm] as IQM [95 % interval], worst-5 % mean and max; its parts
    (IQM, mm: settled formation and tracking RMS; effort); the censored re-formation time
    [s] (IQM) and the unsettled switches (of all); the episodes with a collision and those
    with no score (NaN); the Wilcoxon p against the first policy; ``gap closed`` =
    (strongest classical - policy) / (strongest classical - oracle) on the score's IQM (the
    strongest classical: the lowest IQM among ``classical`` in the table)."""
    first = next(iter(all_rows))
    score = {name: tasks.summary([r["rejection_score"] for r in rows])
             for name, rows in all_rows.items()}
    present = [n for n in all_rows if n in classical]
    strongest = min(present, key=lambda n: score[n]["iqm"]) if present else None
    head = ["policy", "score [mm] IQM [95% CI]", "worst 5% [mm]", "max [mm]",
            "settled formation RMS [mm]", "settled tracking RMS [mm]", "effort RMS a_i",
            "re-form time [s]", "unsettled switches", "collided", "NaN", "p", "gap closed"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, rows in all_rows.items():
        s = score[name]
        parts = [tasks.summary([r[k] for r in rows], interval=False) for k in
                 ("settled_formation_rms", "settled_tracking_rms", "settled_effort",
                  "reform_time")]
        fails = int(np.nansum([r["reform_failures"] for r in rows]))
        switches = int(np.nansum([r["reform_switches"] for r in rows]))
        collided = int(sum(r["collided"] > 0 for r in rows))
        p = ("" if name == first else
             f"{stats.paired_test([r['rejection_score'] for r in rows], [r['rejection_score'] for r in all_rows[first]])['p_value']:.2g}")  # noqa: E501
        gap = ("" if strongest is None or oracle not in score else
               f"{tasks.gap_closed(s['iqm'], score[strongest]['iqm'], score[oracle]['iqm']):.2f}")
        cells = [name, f"{_cell(s['iqm'], 3, 1e3)} [{_cell(s['low'], 3, 1e3)}, "
                       f"{_cell(s['high'], 3, 1e3)}]",
                 _cell(s["worst5"], 3, 1e3), _cell(s["max"], 3, 1e3),
                 _cell(parts[0]["iqm"], 3, 1e3), _cell(parts[1]["iqm"], 3, 1e3),
                 _cell(parts[2]["iqm"], 3), _cell(parts[3]["iqm"], 3),
                 f"{fails} of {switches}", f"{collided} of {len(rows)}", str(s["nan"]), p, gap]
        lines.append("| " + " | ".join(cells) + " |")
    note = (f"strongest classical: {strongest}" if strongest else "no classical baseline")
    return "\n".join(lines) + f"\n\n({note}; gap closed 0 = it, 1 = the oracle)"


def paired_tests(all_rows: dict, keys) -> dict:
    """Wilcoxon signed-rank tests of every policy against the first, per metric."""
    first = next(iter(all_rows))
    base = {k: [r[k] for r in all_rows[first]] for k in keys}
    return {name: {k: stats.paired_test([r[k] for r in rows], base[k]) for k in keys}
            for name, rows in all_rows.items() if name != first}


def save_plots(policy, scenario, out: Path, seed: int, max_cycles=None):
    """Trajectory and time-series figures of one episode of a controller policy."""
    from baselines.scripted import record_episode
    from formation_env.analysis import metrics, plotting

    env = formation_env.parallel_env(scenario, max_cycles=max_cycles)
    kind = kind_of(policy)
    pol = make_control_policy(policy, kind, env)
    pol.reset()
    traj, _ = record_episode(env, pol, seed, progress=False)
    sc = env.unwrapped.scenario
    m = metrics.episode_metrics(traj, episode_time=sc.episode_time, d=sc.model.d,
                                body_radius=sc.model.body_radius)
    tag = kind if kind in CONTROL_BASELINES else Path(policy).name
    paths = []
    for name, fig in (("trajectory", plotting.trajectory_figure(traj, sc, m)),
                      ("timeseries", plotting.timeseries_figure(traj, sc, m))):
        path = out / f"{tag}_{name}.png"
        plotting.save(fig, path)
        paths.append(path)
    return paths


def _evaluate_job(job):
    import torch

    torch.set_num_threads(1)
    return evaluate(*job)


def build_parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policy", help="model directory or baseline name")
    p.add_argument("--compare", nargs="*", default=[], help="more policies for the same table")
    p.add_argument("--scenario", default=None,
                   help="scenario (default: the model's, else paper_disturbed / six_robots)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=stats.SEEDS["held_out"].start,
                   help="first held-out seed (formation_env.analysis.stats.SEEDS)")
    p.add_argument("--max-cycles", type=int, default=None)
    p.add_argument("--out", default="runs/evaluate")
    p.add_argument("--plots", action="store_true", help="save figures of the first episode")
    p.add_argument("--jobs", type=int, default=1, help="policies evaluated in parallel processes")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--no-headroom", action="store_true",
                   help="leave the oracle and floor rows out of a controller table")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    policies = [args.policy, *args.compare]
    kinds = [kind_of(p) for p in policies]
    leader = any(k in ("rule", "leader") for k in kinds)
    if leader and not all(k in ("rule", "leader") for k in kinds):
        raise SystemExit("error: cannot mix leader-choice and controller policies in one table")
    if not leader and not args.no_headroom:  # headroom beside every controller table
        policies += [h for h in HEADROOM if h not in policies]
        kinds = [kind_of(p) for p in policies]
    scenario = args.scenario
    if scenario is None:
        models = [p for p, k in zip(policies, kinds) if k in ("residual", "leader")]
        scenario = (load_config(models[0])["scenario"] if models
                    else ("six_robots" if leader else "paper_disturbed"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results, all_rows = {}, {}
    jobs = [(p, scenario, args.episodes, args.seed, args.max_cycles) for p in policies]
    if args.jobs > 1:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(args.jobs, len(jobs))) as pool:
            outputs = list(pool.map(_evaluate_job, jobs))
    else:
        outputs = [evaluate(*job, progress=not args.quiet) for job in jobs]
    for p, (rows, summ, _) in zip(policies, outputs):
        name = p if kind_of(p) in (*CONTROL_BASELINES, "rule") else Path(p).name
        results[name], all_rows[name] = summ, rows
    keys = LEADER_METRICS if leader else RESIDUAL_METRICS
    table = format_table(results, keys)
    header = (f"scenario {scenario}, {args.episodes} episodes, seeds {args.seed}.."
              f"{args.seed + args.episodes - 1}; mean ± 95% interval over episodes")
    text = header + "\n\n" + table + "\n"
    tests = {}
    if not leader:
        sc = formation_env.load_scenario(scenario)
        text = (header + f"\n\nThe task's score (formation_env.analysis.tasks), settled window "
                f"from {sc.reward.steady_after:g} s after the start and every switch; IQM "
                f"[95% stratified-bootstrap interval] over episodes, worst 5 % and max; p: "
                f"two-sided Wilcoxon signed-rank on the score against {next(iter(all_rows))}"
                f"\n\n" + task_table(all_rows) + "\n\nWhole-episode means:\n\n" + table
                + "\n")
        bench = benchmark_table(all_rows, BENCH_METRICS)
        tests = paired_tests(all_rows, BENCH_METRICS + ("rejection_score",))
        text += ("\nDiagnostics (formation_env.analysis.metrics.separated_metrics): IQM [95% "
                 "stratified-bootstrap interval] over episodes; p: two-sided Wilcoxon "
                 f"signed-rank against {next(iter(all_rows))} on the same seeds\n\n"
                 + bench + "\n")
    print(text)
    (out / "table.md").write_text(text)
    (out / "results.json").write_text(json.dumps(
        dict(scenario=scenario, episodes=args.episodes, seed=args.seed, summary=results,
             paired_tests=tests, episodes_detail=all_rows), indent=1))
    if args.plots and not leader:
        for p in policies:
            for path in save_plots(p, scenario, out, args.seed, args.max_cycles):
                print(f"wrote {path}")
    print(f"wrote {out / 'table.md'} and {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(checkpoints.run_cli(main))
