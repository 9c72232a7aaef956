"""Figures of docs/safety.md: the paper scenario (seed 0) under each re-formation and collision
avoidance, from the simulation's own state.

    python -m benchmarks.safety_figures --out docs/figures

writes ``safety_paths.png`` (the reference points' paths around the two switches) and
``safety_timeseries.png`` (the old leaders' forward speed, every robot's heading, the closest
approach of reference points and bodies, and the barrier filter's corrections).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from formation_env.core import safety
from formation_env.core.simulation import Simulation
from formation_env.scenario import load_scenario

VARIANTS = {  # label: control overrides
    "exchange + potential (the paper)": dict(reform="exchange", safety="potential"),
    "blend 3 s + potential": dict(reform="blend", reform_time=3.0, safety="potential"),
    "planned + potential": dict(reform="planned", safety="potential"),
    "exchange + cbf": dict(reform="exchange", safety="cbf"),
    "planned + cbf": dict(reform="planned", safety="cbf"),
}


def record(control, seed=0):
    sc = load_scenario("paper", control=control)
    sim = Simulation(sc, 1, "numpy")
    sim.reset(seeds=[seed])
    rows = dict(t=[], state=[], sep=[], gap=[], correction=[], barrier=[], leader=[])
    events = []
    for _ in range(sc.max_steps):
        torque = sim.reference_torques()
        f = sim.last_filter
        events += sim.step(torque)
        m = sim.measurements()
        rows["t"].append(sim.time[0])
        rows["state"].append(sim.state[0].copy())
        rows["sep"].append(m["min_separation"][0])
        rows["gap"].append(m["body_gap"][0].min() + 2 * sc.model.body_radius)
        rows["correction"].append(np.zeros(3) if f is None else f.correction[0])
        rows["barrier"].append(safety.barrier_values(sim.state, sim.d, sim.barrier)[0].min())
        rows["leader"].append(sim.leader[0])
    out = {k: np.array(v) for k, v in rows.items()}
    out["events"] = events
    out["colors"] = [r.color for r in sc.robots]
    out["names"] = [r.name for r in sc.robots]
    return out


def main(argv=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("docs/figures"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs = {label: record(c) for label, c in VARIANTS.items()}

    fig, axes = plt.subplots(len(runs), 1, figsize=(11, 2.3 * len(runs)), sharex=True)
    for ax, (label, r) in zip(axes, runs.items(), strict=True):
        for i, color in enumerate(r["colors"]):
            ax.plot(r["state"][:, i, 0], r["state"][:, i, 1], color=color, lw=1.2,
                    label=r["names"][i])
        for e in r["events"]:
            k = e["step"] - 1
            ax.plot(*r["state"][k, :, :2].T, "kx", ms=5)
        ax.set_title(label, fontsize=9, loc="left")
        ax.set_aspect("equal")
        ax.set_ylim(-3.5, 3.5)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper left", fontsize=7, ncol=3)
    axes[-1].set_xlabel("x [m] (reference points P; x: robots at each switch)")
    fig.tight_layout()
    fig.savefig(args.out / "safety_paths.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(4, len(runs), figsize=(3.3 * len(runs), 9), sharex=True,
                             sharey="row")
    for col, (label, r) in enumerate(runs.items()):
        t = r["t"]
        ax = axes[0, col]
        for e in r["events"]:  # the old leader's forward speed from its switch on
            k = e["step"] - 1
            i = e["old_leader"]
            ax.plot(t[k:k + 200], r["state"][k:k + 200, i, 3], color=r["colors"][i])
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_title(label, fontsize=8)
        ax = axes[1, col]
        for i, color in enumerate(r["colors"]):
            ax.plot(t, np.degrees(r["state"][:, i, 2]), color=color, lw=1)
        ax.axhline(45, color="k", lw=0.6, ls=":")
        ax.axhline(-45, color="k", lw=0.6, ls=":")
        ax = axes[2, col]
        ax.plot(t, r["sep"], "k", lw=1, label="reference points")
        ax.plot(t, r["gap"], "tab:red", lw=1, label="body centres")
        ax.axhline(1.1, color="tab:red", lw=0.6, ls=":")
        ax = axes[3, col]
        for i, color in enumerate(r["colors"]):
            ax.plot(t, r["correction"][:, i], color=color, lw=1)
        axes[3, col].set_xlabel("t [s]")
    axes[0, 0].set_ylabel("old leader's v [m/s]")
    axes[1, 0].set_ylabel("heading [deg]")
    axes[2, 0].set_ylabel("closest [m]")
    axes[2, 0].legend(fontsize=7)
    axes[3, 0].set_ylabel("filter correction")
    for ax in axes.flat:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.out / "safety_timeseries.png", dpi=100)
    plt.close(fig)
    for label, r in runs.items():
        i = r["events"][0]["old_leader"]
        k = r["events"][0]["step"] - 1
        print(f"{label}: old leader v_min {r['state'][k:, i, 3].min():.3f} m/s, closest P "
              f"{r['sep'].min():.3f} m, bodies {r['gap'].min():.3f} m, barrier min "
              f"{r['barrier'].min():.3f}")


if __name__ == "__main__":
    main()
