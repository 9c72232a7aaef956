"""Ablation of ``paper_disturbed``'s disturbances: each component alone, on the tuned baselines.

    python -m baselines.ablate --episodes 100 --out docs/data/ablation

For each of none / payload / viscous / Coulomb / torque bias / torque sinusoid / all, it runs the
tuned reference and the tuned disturbance-observer controllers (``formation_env.policies``,
gains from ``scenarios/tuned/paper_disturbed.toml``) on the held-out seeds and reports the steady
formation and tracking RMS, the RMS torque, and the RMS of the wheel disturbance torque drawn
(``sqrt(bias^2 + amplitude^2 / 2)`` per wheel, over robots and episodes).  Writes ``table.md``
and ``results.json`` to ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from baselines.rollout import episode_figures, rollout
from formation_env import policies
from formation_env.analysis import stats
from formation_env.core.simulation import Simulation
from formation_env.scenario import load_scenario

COMPONENTS = ("payload", "viscous", "coulomb", "torque_bias", "torque_amplitude")
OFF = {"payload": [0.0, 0.0], "viscous": [0.0, 0.0], "coulomb": [0.0, 0.0],
       "torque_bias": [0.0, 0.0], "torque_amplitude": [0.0, 0.0]}


def variants(scenario="paper_disturbed"):
    """``{label: Scenario}``: nothing, each component alone, everything."""
    full = load_scenario(scenario)
    out = {"none": load_scenario(full, disturbance=OFF)}
    for c in COMPONENTS:
        out[c] = load_scenario(full, disturbance={**OFF, c: list(getattr(full.disturbance, c))})
    out["all"] = full
    return out


def disturbance_rms(scenario, seeds) -> float:
    """RMS wheel disturbance torque [N m] of the episodes of ``seeds``."""
    sim = Simulation(scenario, len(seeds), backend="numpy")
    sim.reset(seeds=list(seeds))
    bias, amp = sim.disturbance[:, :, 0], sim.disturbance[:, :, 1]
    return float(np.sqrt(np.mean(bias**2 + amp**2 / 2)))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="paper_disturbed")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--policies", nargs="*", default=["reference", "observer"])
    p.add_argument("--out", default="docs/data/ablation")
    args = p.parse_args(argv)
    seeds = list(stats.SEEDS["held_out"])[:args.episodes]
    rows = []
    for label, sc in variants(args.scenario).items():
        row = dict(component=label, disturbance_rms=disturbance_rms(sc, seeds))
        for name in args.policies:
            f = episode_figures(rollout(sc, policies.make_policy(name, sc, tuned=True), seeds))
            for k in ("steady_formation_rms", "steady_tracking_rms", "rms_torque", "collided"):
                row[f"{name}.{k}"] = stats.bootstrap_ci(f[k], np.mean)
            row[f"{name}.rms_torque_Nm"] = float(np.mean(f["rms_torque"])
                                                 * sc.model.torque_limit)
        rows.append(row)
        print(label, {k: (round(v[0], 5) if isinstance(v, tuple) else round(v, 5))
                      for k, v in row.items() if k != "component"})
    head = ["component", "wheel disturbance RMS [N m]"]
    for name in args.policies:
        head += [f"tuned {name}: steady formation RMS [m]", "steady tracking RMS [m]",
                 "RMS torque [N m]"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["component"], f"{r['disturbance_rms']:.3f}"]
        for name in args.policies:
            for k in ("steady_formation_rms", "steady_tracking_rms"):
                m, lo, hi = r[f"{name}.{k}"]
                cells.append(f"{m:.4f} [{lo:.4f}, {hi:.4f}]")
            cells.append(f"{r[f'{name}.rms_torque_Nm']:.3f}")
        lines.append("| " + " | ".join(cells) + " |")
    table = "\n".join(lines)
    header = (f"{args.scenario}, {len(seeds)} held-out episodes (seeds {seeds[0]}.."
              f"{seeds[-1]}), mean [95% bootstrap interval] over episodes; "
              f"python -m baselines.ablate --episodes {args.episodes}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "table.md").write_text(header + "\n\n" + table + "\n")
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    print(header)
    print(table)


if __name__ == "__main__":
    main()
