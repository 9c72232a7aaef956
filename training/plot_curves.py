"""Learning curves from the TensorBoard logs of train_residual.py and train_leader.py.

    python training/plot_curves.py --residual runs/residual/tb --leader runs/leader/tb \
        --out docs/figures

Plots ``rollout/ep_rew_mean`` (the env's episode return, mean over the last 100 episodes;
for the residual run it is the return under the training overrides, i.e. without the collision
termination) against the training steps, and writes ``residual_learning_curve.png`` and
``leader_learning_curve.png``.  The scalars are also saved as CSV beside them.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def read_scalars(tb_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    steps, values, walls = [], [], []
    for f in sorted(Path(tb_dir).rglob("events.out.tfevents.*")):
        ea = EventAccumulator(str(f))
        ea.Reload()
        if tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                steps.append(e.step)
                values.append(e.value)
                walls.append(e.wall_time)
    order = sorted(range(len(steps)), key=lambda i: steps[i])
    return [steps[i] for i in order], [values[i] for i in order], [walls[i] for i in order]


def plot(tb_dir, title, xlabel, out_png, reference=None):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from formation_env.analysis import plotting

    steps, values, _ = read_scalars(tb_dir, "rollout/ep_rew_mean")
    fig = Figure(figsize=(7, 3.6), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    ax.plot(steps, values, lw=1.8, label="PPO (mean of last 100 episodes)")
    if reference is not None:
        for name, value in reference.items():
            ax.axhline(value, ls="--", lw=1, color="0.4")
            ax.annotate(name, (steps[0] if steps else 0, value), fontsize=8, va="bottom")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("episode return")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    plotting.save(fig, out_png)
    csv = Path(out_png).with_suffix(".csv")
    csv.write_text("step,ep_rew_mean\n" + "".join(f"{s},{v}\n" for s, v in zip(steps, values)))
    return out_png


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--residual", default="runs/residual/tb")
    p.add_argument("--leader", default="runs/leader/tb")
    p.add_argument("--out", default="docs/figures")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if Path(args.residual).exists():
        print(plot(args.residual, "Residual PPO on paper_disturbed (parameter sharing)",
                   "agent-steps (robot slots)", out / "residual_learning_curve.png"))
    if Path(args.leader).exists():
        print(plot(args.leader, "MaskablePPO leader choice on six_robots", "leader decisions",
                   out / "leader_learning_curve.png"))


if __name__ == "__main__":
    main()
