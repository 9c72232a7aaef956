"""Tune the classical controllers' gains per scenario with Optuna, on the tuning seeds.

    python -m baselines.tune --scenario paper_disturbed --trials 150 --episodes 16

For each policy of :data:`formation_env.policies.CLASSICAL` (``reference``, ``observer``,
``integral``) it searches the paper controller's gains ``k = (k1, k2, k3)``, ``K = (K_v, K_w)``
and the repulsion gain ``K_a`` (the repulsion range ``L`` stays: the reward uses it too; ``K``
at most ``1 / dt``, see below), plus
the observer's filter ``alpha`` or the integral gains ``ki``, and writes the best of each to
``formation_env/scenario/files/tuned/<scenario>.toml``, which ships with the scenarios and which
:func:`formation_env.policies.make_policy` reads with ``tuned=True``.

Objective (minimised), the mean over the tuning episodes of
``steady formation RMS + steady tracking RMS + 0.1 * RMS normalised torque`` (metres; the effort
term costs 1 cm per 0.1 of RMS torque, about the reference's whole RMS torque on
``paper_disturbed``), i.e. steady tracking under disturbance plus effort
(:func:`analysis.metrics.separated_metrics`).  Safety is a constraint, not a cost: a trial is
feasible only if no tuning episode has a collision, every episode completes and the smallest
body gap over all of them is at least ``MIN_GAP = 0.05 m``.  Optuna's TPE sampler
(``Trial.set_constraint``, seeded) handles the constraint; the scenario's own gains and the
hand-tuned set of issue 14 are the first trials.

Seeds: the tuning set of :data:`analysis.stats.SEEDS` (the first ``--episodes`` of it),
disjoint from the training and held-out sets.  Each trial is one batched rollout of all the
tuning episodes (:mod:`baselines.rollout`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from baselines.rollout import episode_figures, rollout
from formation_env import policies
from formation_env.analysis import stats
from formation_env.scenario import load_scenario

# The velocity loop dv/dt = K (v_c - v) is closed once per step dt = 0.05 s, so its discrete pole
# is 1 - K dt: K above 1 / dt = 20 s^-1 makes it oscillate at the step rate (and K -> 40 at the
# stability edge), which a real drive with current-loop delay would not survive.  An untied
# search drove K to 40; the search is capped at K dt <= 1 (K <= 20 s^-1 at dt = 0.05 s).
MIN_GAP = 0.05  # m, the smallest body gap a tuned controller may leave in any tuning episode
EFFORT_WEIGHT = 0.1  # m per unit of RMS normalised torque
OUT_DIR = Path(policies.TUNED_DIR)


def objective_terms(figures) -> tuple[float, float]:
    """``(objective, constraint)`` of a rollout's figures; feasible when ``constraint <= 0``."""
    value = (np.mean(figures["steady_formation_rms"]) + np.mean(figures["steady_tracking_rms"])
             + EFFORT_WEIGHT * np.mean(figures["rms_torque"]))
    violation = max(MIN_GAP - float(np.min(figures["min_body_gap"])),
                    float(np.sum(figures["collided"])), 1.0 - float(np.min(figures["completed"])))
    if not np.isfinite(value):
        value, violation = 10.0, max(violation, 1.0)
    return float(value), float(violation)


def evaluate_parameters(scenario, name, params, seeds, max_cycles=None):
    """Figures of policy ``name`` with ``params`` (the tuned-file table) on ``seeds``."""
    policy = policies.make_policy(name, scenario, parameters=params)
    return episode_figures(rollout(scenario, policy, seeds, max_cycles=max_cycles))


def suggest(trial, name, k_max=20.0):
    p = dict(k=[trial.suggest_float("k1", 0.2, 8.0, log=True),
                trial.suggest_float("k2", 0.5, 40.0, log=True),
                trial.suggest_float("k3", 0.2, 20.0, log=True)],
             K=[trial.suggest_float("K_v", 1.0, k_max, log=True),
                trial.suggest_float("K_w", 1.0, k_max, log=True)],
             repulsion_gain=trial.suggest_float("repulsion_gain", 0.5, 20.0, log=True))
    if name == "observer":
        p["alpha"] = trial.suggest_float("alpha", 0.02, 1.0, log=True)
    if name == "integral":
        p["ki"] = [trial.suggest_float("ki_v", 0.05, 30.0, log=True),
                   trial.suggest_float("ki_w", 0.05, 30.0, log=True)]
    return p


def flat(params) -> dict:
    """A tuned-file table as Optuna's flat parameter names (for ``enqueue_trial``)."""
    out = dict(k1=params["k"][0], k2=params["k"][1], k3=params["k"][2], K_v=params["K"][0],
               K_w=params["K"][1], repulsion_gain=params["repulsion_gain"])
    if "alpha" in params:
        out["alpha"] = params["alpha"]
    if "ki" in params:
        out["ki_v"], out["ki_w"] = params["ki"]
    return out


def starting_points(scenario, name):
    ctl = scenario.control
    base = dict(k=list(ctl.k), K=list(ctl.K), repulsion_gain=ctl.repulsion_gain)
    issue = dict(k=[4.0, ctl.k[1], ctl.k[2]], K=[16.0, 16.0], repulsion_gain=8.0)
    extra = {"observer": dict(alpha=0.5), "integral": dict(ki=[2.0, 2.0])}.get(name, {})
    return [{**base, **extra}, {**issue, **extra}]


def tune(scenario_name, name, trials, episodes, seed=0, max_cycles=None, progress=True):
    """Best parameters of policy ``name`` on ``scenario_name``; returns ``(params, record)``."""
    import optuna

    scenario = load_scenario(scenario_name)
    seeds = list(stats.SEEDS["tuning"])[:episodes]

    def run(trial):
        params = suggest(trial, name, 1.0 / scenario.dt)
        value, violation = objective_terms(evaluate_parameters(scenario, name, params, seeds,
                                                               max_cycles))
        trial.set_constraint("safety", violation)
        trial.set_user_attr("constraint", violation)
        return value

    sampler = optuna.samplers.TPESampler(seed=seed)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.create_study(direction="minimize", sampler=sampler)
    for start in starting_points(scenario, name):
        study.enqueue_trial(flat(start))
    t0 = time.perf_counter()
    study.optimize(run, n_trials=trials, show_progress_bar=False)
    feasible = [t for t in study.trials if t.value is not None
                and t.user_attrs["constraint"] <= 0]
    if not feasible:
        raise RuntimeError(f"{scenario_name}/{name}: no feasible trial in {trials}")
    best = min(feasible, key=lambda t: t.value)
    params = suggest(optuna.trial.FixedTrial(best.params), name, 1.0 / scenario.dt)
    first = study.trials[0]
    record = dict(objective=best.value, start_objective=first.value,
                  start_feasible=first.user_attrs["constraint"] <= 0, trials=trials,
                  feasible_trials=len(feasible), seeds=[seeds[0], seeds[-1] + 1],
                  seconds=round(time.perf_counter() - t0, 1))
    if progress:
        print(f"{scenario_name}/{name}: {record}")
    return params, record


def _toml_value(v):
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, float):
        return repr(round(v, 6))
    return json.dumps(v)


def write_tuned(scenario_name, results, command, path=None):
    """Write ``{policy: (params, record)}`` as the scenario's tuned-gains file."""
    path = Path(path or OUT_DIR / f"{scenario_name}.toml")
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"# Tuned gains of the classical controllers on {scenario_name}, written by",
             f"#   {command}",
             "# Objective: mean over the tuning episodes of steady formation RMS + steady "
             "tracking RMS",
             f"# + {EFFORT_WEIGHT} * RMS normalised torque; feasible only with no collision, "
             f"every episode complete", f"# and a body gap >= {MIN_GAP} m (baselines/tune.py).",
             ""]
    for name, (params, record) in results.items():
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in params.items()]
        lines.append(f"[{name}.tuning]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in record.items()]
        lines.append("")
    path.write_text("\n".join(lines))
    return path


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="paper_disturbed")
    p.add_argument("--policies", nargs="*", default=list(policies.CLASSICAL))
    p.add_argument("--trials", type=int, default=150)
    p.add_argument("--episodes", type=int, default=16, help="tuning episodes per trial")
    p.add_argument("--seed", type=int, default=0, help="the sampler's seed")
    p.add_argument("--out", default=None, help="file (default: the shipped tuned file)")
    args = p.parse_args(argv)
    results = {}
    for name in args.policies:
        results[name] = tune(args.scenario, name, args.trials, args.episodes, args.seed)
    command = ("python -m baselines.tune --scenario " + args.scenario + " --policies "
               + " ".join(args.policies) + f" --trials {args.trials} --episodes {args.episodes}"
               + f" --seed {args.seed}")
    print(write_tuned(args.scenario, results, command, args.out))


if __name__ == "__main__":
    main()
