"""Figures of a recorded episode (matplotlib) and videos of rendered frames (imageio).

Reused by the scripted baseline, training and evaluation.  matplotlib and imageio are imported
inside the functions, so importing this module is cheap and needs neither; figures are drawn
on a bare :class:`matplotlib.figure.Figure` with the Agg canvas, never through pyplot, so they
work headless and leave no global state.

- :func:`trajectory_figure`: the paper's Fig. 5 — robot paths in their colours over the shaded
  zones, the leader's stretch drawn thick, the switch points, and the robots at each switch;
  an overview panel, then per switch the panels before, during and after it (Fig. 5a-c).
- :func:`timeseries_figure`: separations against ``L`` and the body collision distance,
  tracking and formation errors, the leader, wheel torques.
"""

from __future__ import annotations

import numpy as np

from formation_env.analysis import metrics
from formation_env.analysis.metrics import Trajectory

FADED = 0.25  # alpha of the path already travelled before a panel's window
ZONE_FONT = 8  # pt
LABEL_HEADROOM = 0.3  # fraction of a panel's height added on top, where zone labels sit
SNAPSHOT_EVERY = 2.0  # s between the faded poses drawn while the group re-forms


def _figure(width, height):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig, path, dpi=100):
    """Write a figure (PNG, SVG or PDF by the file's suffix).

    PNGs are stored with a 256-colour palette: a third of the size, so the figures can be
    committed, and indistinguishable for line plots.
    """
    from pathlib import Path

    if Path(path).suffix.lower() != ".png":
        fig.savefig(path, dpi=dpi)
        return
    from io import BytesIO

    from PIL import Image

    buffer = BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    buffer.seek(0)
    Image.open(buffer).convert("RGB").quantize(256).save(path, optimize=True)


# --- drawing pieces ------------------------------------------------------------------------------


def _colors(scenario):
    return [r.color for r in scenario.robots]


def _text_width_in(text, fontsize):
    """Rough width of the longest line of ``text`` in inches (0.6 em per character)."""
    return max(len(line) for line in text.split("\n")) * 0.6 * fontsize / 72


def draw_zones(ax, scenario):
    """Shade each zone in its specialist's colour and label it with task and specialist; call
    after the axis limits are set, so the labels land inside the view."""
    from matplotlib.patches import Rectangle

    x0, x1 = ax.get_xlim()
    y0, y1 = ax.get_ylim()
    ax.apply_aspect()  # the box an equal aspect leaves, to fit the labels in
    width_in = ax.get_position().width * ax.figure.get_figwidth()
    for z in scenario.zones:
        color = scenario.robots[z.leader].color
        ax.add_patch(Rectangle((z.x, z.y), z.width, z.height, facecolor=color, alpha=0.08,
                               edgecolor="0.4", linewidth=1.0, linestyle="--", zorder=0))
        left, right = max(z.x, x0), min(z.x + z.width, x1)
        top = min(z.y + z.height, y1)
        if right <= left or top <= max(z.y, y0):
            continue
        # A zone slice narrower than its label gets its name only, so labels never overlap.
        text = f"zone {z.name}: {z.task}\nspecialist {scenario.robots[z.leader].name}"
        if (right - left) / (x1 - x0) * width_in < _text_width_in(text, ZONE_FONT) + 0.15:
            text = z.name
        ax.text(left + 0.02 * (x1 - x0), top - 0.02 * (y1 - y0), text, va="top", ha="left",
                fontsize=ZONE_FONT, color="0.25", zorder=1,
                bbox=dict(facecolor="white", alpha=0.7, edgecolor="none", pad=1.5))


def draw_paths(ax, traj: Trajectory, scenario, start, stop, alpha=1.0):
    """Reference-point paths over samples ``[start, stop]``, thick while the robot leads."""
    window = slice(start, stop + 1)
    xy, leader = traj.pose[window, :, :2], traj.leader[window]
    for i, color in enumerate(_colors(scenario)):
        ax.plot(xy[:, i, 0], xy[:, i, 1], color=color, lw=1.2, alpha=alpha, zorder=2)
        # A leading stretch includes the sample after it, so consecutive stretches join up.
        leads = (leader == i) | np.concatenate([[False], leader[:-1] == i])
        ax.plot(np.where(leads, xy[:, i, 0], np.nan), np.where(leads, xy[:, i, 1], np.nan),
                color=color, lw=3.5, alpha=alpha, solid_capstyle="round", zorder=2)


def draw_poses(ax, traj: Trajectory, scenario, k, alpha=1.0, label_time=False, leader=None):
    """Each robot at sample ``k``: its body disc around the axle midpoint, the line to its
    reference point P (the heading) and P itself; the leader's P (``leader``, by default the
    leader at ``k``) is a star."""
    from matplotlib.patches import Circle

    pose = traj.pose[k]
    leader = traj.leader[k] if leader is None else leader
    axle = metrics.axle_midpoints(pose, scenario.model.d)
    for i, color in enumerate(_colors(scenario)):
        ax.add_patch(Circle(axle[i], scenario.model.body_radius, facecolor=color,
                            alpha=0.25 * alpha, edgecolor=color, linewidth=1.2, zorder=3))
        ax.plot([axle[i, 0], pose[i, 0]], [axle[i, 1], pose[i, 1]], color=color, lw=1.5,
                alpha=alpha, zorder=4)
        leads = leader == i
        ax.plot(*pose[i, :2], marker="*" if leads else "o", ms=11 if leads else 5,
                color=color, markeredgecolor="black", markeredgewidth=0.6, alpha=alpha,
                zorder=5)
    if label_time:
        top = np.argmax(pose[:, 1])
        ax.annotate(f"t={traj.time[k]:.1f} s", pose[top, :2], xytext=(0, 12),
                    textcoords="offset points", ha="center", fontsize=7, alpha=alpha)


def draw_switch(ax, traj: Trajectory, event):
    """The formation centre at a switch (x) with the time and the new leader."""
    k = event["step"]
    centre = metrics.formation_centre(traj.pose[k])
    ax.plot(*centre, marker="X", ms=10, color="black", zorder=6)
    ax.annotate(f"switch t={traj.time[k]:.2f} s\n-> {traj.agents[event['new_leader']]}",
                centre, xytext=(6, -18), textcoords="offset points", fontsize=7, zorder=6)


def draw_crossing(ax, crossing, names):
    """Where the old and new leader's paths cross, and who passed first."""
    if "point" not in crossing:
        return
    ax.plot(*crossing["point"], marker="D", ms=7, markerfacecolor="none",
            markeredgecolor="black", zorder=6)
    ax.annotate(f"paths cross: {crossing['first']} first", crossing["point"], xytext=(8, -12),
                textcoords="offset points", fontsize=7, zorder=6)


def _limits(ax, points, margin):
    points = np.asarray(points).reshape(-1, 2)
    lo, hi = points.min(0) - margin, points.max(0) + margin
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])


def _window_panel(ax, traj, scenario, start, stop, poses_at, title, last_leader=None):
    """One panel: the path travelled before ``start`` faded, ``[start, stop]`` in full, robot
    poses at the samples ``poses_at`` (the last in full, earlier ones faded)."""
    ax.set_aspect("equal")
    draw_paths(ax, traj, scenario, 0, start, alpha=FADED)
    draw_paths(ax, traj, scenario, start, stop)
    for n, k in enumerate(poses_at[:-1]):
        draw_poses(ax, traj, scenario, k, alpha=0.4, label_time=n == 0)
    draw_poses(ax, traj, scenario, poses_at[-1], label_time=True, leader=last_leader)
    axle = metrics.axle_midpoints(traj.pose[start:stop + 1], scenario.model.d)
    _limits(ax, np.concatenate([traj.pose[start:stop + 1, :, :2], axle], 1),
            scenario.model.body_radius + 0.6)
    y0, y1 = ax.get_ylim()  # headroom above the robots for the zone labels (draw_zones)
    ax.set_ylim(y0, y1 + LABEL_HEADROOM * (y1 - y0))
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)


def _snapshots(start, stop, dt):
    step = max(1, int(round(SNAPSHOT_EVERY / dt)))
    return list(range(start, stop, step)) + [stop]


# --- figures -------------------------------------------------------------------------------------


def trajectory_figure(traj: Trajectory, scenario, m: dict | None = None):
    """Fig. 5: an overview of the whole run, then one row per switch with the panels before
    (from the previous switch up to this one), during (until the formation error settles) and
    after (until the next switch or the end).  ``m`` is :func:`metrics.episode_metrics`'s
    output (computed here if not given)."""
    if m is None:
        m = metrics.episode_metrics(traj, episode_time=traj.time[-1], d=scenario.model.d,
                                    body_radius=scenario.model.body_radius)
    events, last = traj.events, len(traj.time) - 1
    fig = _figure(15, 4.2 * (1 + len(events)))
    grid = fig.add_gridspec(1 + len(events), 3)
    ax = fig.add_subplot(grid[0, :])
    ax.set_aspect("equal")
    draw_paths(ax, traj, scenario, 0, last)
    for k in [0] + [e["step"] for e in events] + [last]:
        draw_poses(ax, traj, scenario, k, alpha=0.8, label_time=True)
    for e in events:
        draw_switch(ax, traj, e)
    axle = metrics.axle_midpoints(traj.pose, scenario.model.d)
    _limits(ax, np.concatenate([traj.pose[..., :2], axle], 1), scenario.model.body_radius + 1.0)
    sequence = " -> ".join(m["leader_sequence"])
    ax.set_title(f"{scenario.name}: paths of the reference points P (thick: leading), "
                 f"leader sequence {sequence}", fontsize=10)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    draw_zones(ax, scenario)
    _legend(ax, traj, scenario)

    settled = {v["entry_time"]: v["settled_at"] for v in m["zones"]}
    steps = [0] + [e["step"] for e in events] + [last]
    letters = iter("abcdefghijklmnopqrstuvwxyz" * 4)
    for row, e in enumerate(events, start=1):
        prev, k, nxt = steps[row - 1], steps[row], steps[row + 1]
        settle_t = settled.get(float(traj.time[k]))
        s = nxt if settle_t is None else min(nxt, int(np.searchsorted(traj.time, settle_t)))
        tag = f"{e['from_zone']}->{e['to_zone']}"
        # Never settled: "during" is the whole visit and "after" shows where it ended up.
        after = (s, nxt) if settle_t is not None else (k, nxt)
        panels = [
            (prev, k, [prev, k], f"before: t {traj.time[prev]:.1f}-{traj.time[k]:.1f} s"),
            (k, s, _snapshots(k, s, scenario.dt),
             f"during: re-formation t {traj.time[k]:.1f}-{traj.time[s]:.1f} s"
             + (" (settled)" if settle_t is not None else " (not settled)")),
            (*after, [after[0], nxt], f"after: t {traj.time[after[0]]:.1f}-{traj.time[nxt]:.1f} s"
             + ("" if settle_t is not None else " (not settled)")),
        ]
        for col, (a, b, at, title) in enumerate(panels):
            ax = fig.add_subplot(grid[row, col])
            # "before" shows the moment the centre enters the zone, still under the old leader
            old = e["old_leader"] if col == 0 else None
            _window_panel(ax, traj, scenario, a, b, at, f"({next(letters)}) {tag} {title}",
                          last_leader=old)
            draw_switch(ax, traj, e)
            if col == 1 and row - 1 < len(m["crossings"]):
                draw_crossing(ax, m["crossings"][row - 1], traj.agents)
            draw_zones(ax, scenario)
    return fig


def _legend(ax, traj, scenario):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c, lw=2, label=n) for n, c in
               zip(traj.agents, _colors(scenario), strict=True)]
    handles += [Line2D([], [], color="0.3", lw=3.5, label="while leading"),
                Line2D([], [], color="0.3", marker="*", ms=10, lw=0, label="leader's P"),
                Line2D([], [], color="black", marker="X", ms=8, lw=0, label="centre at switch")]
    ax.legend(handles=handles, loc="lower left", fontsize=8, ncol=len(handles), framealpha=0.8)


def timeseries_figure(traj: Trajectory, scenario, m: dict | None = None):
    """Separations, errors, leader and torques against time, switch times marked."""
    t, names, colors = traj.time, traj.agents, _colors(scenario)
    i, j = metrics.pair_indices(traj.num_robots)
    labels = metrics.pair_names(names)
    fig = _figure(11, 12)
    axes = fig.subplots(5, 1, sharex=True, gridspec_kw=dict(height_ratios=[2, 2, 2, 1, 2]))

    ax = axes[0]
    for p, label in enumerate(labels):
        ax.plot(t, traj.separation[:, p], label=label, color=_pair_color(colors, i[p], j[p]))
    ax.axhline(scenario.control.repulsion_range, color="black", ls="--", lw=1,
               label=f"L = {scenario.control.repulsion_range:g} m (repulsion range)")
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("|P_i - P_j| [m]")
    ax.set_title("distance between reference points P (d ahead of the axle)", fontsize=9)

    ax = axes[1]
    axle = metrics.pairwise_distances(metrics.axle_midpoints(traj.pose, scenario.model.d))
    for p, label in enumerate(labels):
        ax.plot(t, axle[:, p], label=label, color=_pair_color(colors, i[p], j[p]))
    ax.axhline(2 * scenario.model.body_radius, color="red", ls="--", lw=1,
               label=f"collision: 2 x body radius = {2 * scenario.model.body_radius:g} m")
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("|P0_i - P0_j| [m]")
    ax.set_title("distance between axle midpoints P0 (body centres)", fontsize=9)

    ax = axes[2]
    for k, (n, c) in enumerate(zip(names, colors, strict=True)):
        ax.plot(t, traj.tracking_error[:, k], color=c, label=f"tracking {n}")
    ax.plot(t, traj.formation_error, color="black", lw=1.5, label="formation error")
    threshold = m["settle_threshold"] if m else metrics.SETTLE_THRESHOLD
    ax.axhline(threshold, color="0.5", ls=":", lw=1, label=f"settled < {threshold:g} m")
    ax.set_yscale("symlog", linthresh=1e-2)  # linear near 0, logarithmic above 1 cm
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("error [m]")
    ax.set_title("tracking error |P_i - P_ref,i| and formation (shape) error", fontsize=9)

    ax = axes[3]
    ax.step(t, traj.leader, where="post", color="black")
    for k, c in enumerate(colors):
        ax.fill_between(t, k - 0.4, k + 0.4, where=traj.leader == k, color=c, alpha=0.5,
                        step="post")
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.set_ylabel("leader")

    ax = axes[4]
    for k, c in enumerate(colors):
        ax.step(t, traj.torque[:, k, 0], where="post", color=c, lw=1, label=f"{names[k]} right")
        ax.step(t, traj.torque[:, k, 1], where="post", color=c, lw=1, ls="--",
                label=f"{names[k]} left")
    limit = scenario.model.torque_limit
    for sign in (-1, 1):
        ax.axhline(sign * limit, color="0.5", ls=":", lw=1)
    ax.set_ylabel("wheel torque [N m]")
    ax.set_xlabel("time [s]")

    for ax in axes:
        for e in traj.events:
            ax.axvline(traj.time[e["step"]], color="0.4", lw=0.8, ls="-.")
        ax.grid(alpha=0.3)
        handles = ax.get_legend_handles_labels()[0]
        if handles:  # outside, on the right, so it never hides a curve
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                      ncol=1 if len(handles) <= 8 else 2)
    for e in traj.events:
        axes[0].annotate(f"{e['from_zone']}->{e['to_zone']}", (traj.time[e["step"]], 1.0),
                         xycoords=("data", "axes fraction"), xytext=(3, -10),
                         textcoords="offset points", fontsize=7)
    return fig


def _pair_color(colors, a, b):
    """A pair's line colour: the mix of its two robots' colours."""
    from matplotlib.colors import to_rgb

    return tuple((np.array(to_rgb(colors[a])) + np.array(to_rgb(colors[b]))) / 2)


# --- video ---------------------------------------------------------------------------------------


def save_video(frames, path, fps=20):
    """Write ``rgb_array`` frames ``(H, W, 3)`` uint8 as a GIF or (with imageio-ffmpeg) MP4,
    chosen by the suffix of ``path``."""
    import imageio.v2 as imageio

    path = str(path)
    if path.endswith(".gif"):
        imageio.mimsave(path, list(frames), duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, list(frames), fps=fps)


def mp4_available() -> bool:
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True
