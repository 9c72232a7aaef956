"""Scripted baseline: the paper's controller driving the formation env, and Fig. 5 reproduced.

Runs :class:`formation_env.ReferencePolicy` (the paper's backstepping + feedback-linearising
controller with repulsive potentials, acting from observations alone) for one episode of a
scenario, records the trajectory from the env's infos, and writes to ``--out``:

- ``fig5.png``: robot paths in their colours over the zones, the leader's stretch thick, the
  switch points and the robots at each switch: an overview, then per switch the panels before,
  during and after it (the paper's Fig. 5a-c);
- ``timeseries.png``: separations against ``L`` and the body collision distance, tracking and
  formation errors, the leader, wheel torques;
- ``metrics.json`` (and a table on stdout): per zone the leader, entry time, settling time and
  RMS formation error after settling; minimum separation overall and per pair; collisions; path
  completion; the switch events and where the swapping robots' paths cross;
- with ``--video``: ``video.mp4`` (with imageio-ffmpeg, the ``video`` extra) or ``video.gif``,
  from the env's ``rgb_array`` rendering;
- with ``--save-trajectory``: ``trajectory.npz``, the recorded arrays.

Usage::

    python -m baselines.scripted --scenario paper --seed 0 --out out/paper
    python -m baselines.scripted --scenario my_scenario.toml --leader-rule nearest_capable \\
        --slot-assignment min_travel --out out/mine --video

``--leader-rule`` and ``--slot-assignment`` override the scenario's ``[control]`` choices
(``formation_env.core.zones``): the paper's fixed ``specialist`` or the ``nearest_capable`` robot
with the zone's skill; the paper's ``exchange`` of old and new leader's slots or the
``min_travel`` assignment (Hungarian).  ``--set section.key=value`` overrides any other
scenario key (e.g. ``--set control.repulsion_gain=0`` for a run without repulsion).  Errors in
arguments or the scenario exit with status 2 and a one-line message.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

import formation_env
from formation_env import extras
from formation_env.analysis import metrics, plotting
from formation_env.analysis.metrics import Trajectory
from formation_env.core import zones
from formation_env.scenario import merge_overrides


class UsageError(Exception):
    """A bad command-line argument or scenario: reported in one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line instead of usage + message
        raise UsageError(f"{message} (see --help)")


def _positive(kind):
    def parse(text):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a {kind.__name__}, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
        return value

    return parse


def _non_negative_int(text):
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return value


def _override(text):
    """``section.key=value`` -> ``({"section": {"key": value}})``, the value read as TOML (so
    numbers, booleans, lists and quoted strings work; a bare word is taken as a string)."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    key, sep, raw = text.partition("=")
    parts = key.strip().split(".")
    if not sep or not all(parts):
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE (e.g. control.repulsion_gain=0), "
                                         f"got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    for part in reversed(parts):
        value = {part: value}
    return value


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m baselines.scripted",
                description="Run the paper's controller on a scenario; write Fig. 5, time series, "
                            "metrics (and a video).")
    p.add_argument("--scenario", default="paper",
                   help="built-in scenario name or path to a TOML/YAML file (default: paper)")
    p.add_argument("--seed", type=_non_negative_int, default=0, help="reset seed (default: 0)")
    p.add_argument("--out", type=Path, default=None,
                   help="output directory (default: out/<scenario>, e.g. out/paper)")
    p.add_argument("--leader-rule", choices=zones.LEADER_RULES,
                   help="override the scenario's leader choice on a switch")
    p.add_argument("--slot-assignment", choices=zones.SLOT_RULES,
                   help="override the scenario's slot assignment on a switch")
    p.add_argument("--set", dest="overrides", action="append", default=[], type=_override,
                   metavar="KEY=VALUE",
                   help="override a scenario key, dotted for sections, value in TOML syntax, "
                        "e.g. --set control.repulsion_gain=0 --set dt=0.02 (repeatable)")
    p.add_argument("--max-steps", type=_positive(int),
                   help="stop after this many steps (default: the whole path)")
    p.add_argument("--settle-threshold", type=_positive(float), default=metrics.SETTLE_THRESHOLD,
                   help="formation error [m] below which a re-formation counts as settled "
                        f"(default: {metrics.SETTLE_THRESHOLD})")
    p.add_argument("--video", action="store_true",
                   help="also write a video (MP4 with imageio-ffmpeg, else GIF)")
    p.add_argument("--video-fps", type=_positive(float), default=10.0,
                   help="video frame rate; frames are subsampled to play in real time "
                        "(default: 10)")
    p.add_argument("--dpi", type=_positive(int), default=100,
                   help="figure resolution (default: 100)")
    p.add_argument("--save-trajectory", action="store_true",
                   help="also write the recorded arrays as trajectory.npz")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


# --- running -------------------------------------------------------------------------------------


def make_env(args, render_mode=None):
    """The env for the chosen scenario, with the CLI's control overrides applied."""
    overrides = {}
    for item in args.overrides:
        overrides = merge_overrides(overrides, item)
    if args.leader_rule:
        overrides = merge_overrides(overrides, {"control": {"leader_rule": args.leader_rule}})
    if args.slot_assignment:
        overrides = merge_overrides(overrides,
                                    {"control": {"slot_assignment": args.slot_assignment}})
    return formation_env.parallel_env(args.scenario, render_mode=render_mode,
                                      max_cycles=args.max_steps, info_mode="full", **overrides)


def _sample(env, infos) -> dict:
    """One row of the trajectory from the infos of every agent (and the simulation's reference
    poses, float64, which infos do not carry)."""
    names = env.possible_agents
    first = env.unwrapped.info_names(infos[names[0]])
    zone_names = [z.name for z in env.unwrapped.scenario.zones]
    reference_pose, _ = env.unwrapped.sim.references()
    pose = np.array([infos[a]["pose"] for a in names])
    return dict(
        pose=pose,
        velocity=np.array([infos[a]["velocity"] for a in names]),
        reference=reference_pose[0],
        leader=names.index(first["leader"]),
        zone=_zone_index(first["zone"], zone_names),
        active_zone=_zone_index(first["active_zone"], zone_names),
        separation=metrics.pairwise_distances(pose[:, :2]),
        tracking_error=np.array([infos[a]["tracking_error"] for a in names]),
        formation_error=infos[names[0]]["formation_error"],
        collision=infos[names[0]]["collision"],
    )


def _zone_index(name, zone_names) -> int:
    return metrics.NO_ZONE if name is None else zone_names.index(name)


def _event(e, names) -> dict:
    """An info's switch event with robot indices (what :mod:`analysis.metrics` uses)."""
    return dict(e, old_leader=names.index(e["old_leader"]), new_leader=names.index(e["new_leader"]))


def record_episode(env, policy, seed, progress=True, frame_every=None):
    """Run ``policy`` in ``env`` from ``reset(seed)`` to the episode's end.

    Returns the :class:`~analysis.metrics.Trajectory` and the rendered frames (the reset
    and every ``frame_every``-th step, if given).
    """
    from tqdm import tqdm

    if env.unwrapped.info_mode != "full":
        raise ValueError("record_episode: needs the switch events' names, an env made with "
                         "info_mode='full'")
    names = env.possible_agents
    obs, infos = env.reset(seed=seed)
    rows, torques, events, frames = [_sample(env, infos)], [], [], []
    dt = env.unwrapped.dt
    if frame_every:
        frames.append(env.render())
    total = min(env.unwrapped.max_cycles, env.unwrapped.scenario.max_steps)
    with tqdm(total=total, desc=env.unwrapped.scenario.name, unit="step", disable=not progress,
              file=sys.stderr) as bar:
        while env.agents:
            actions = policy(obs)
            torques.append(np.clip([actions[a] for a in names], -1.0, 1.0)
                           * env.unwrapped.torque_limit)
            obs, _, _, _, infos = env.step(actions)
            rows.append(_sample(env, infos))
            events += [_event(e, names) for e in infos[names[0]]["switch_events"]]
            if frame_every and (len(rows) - 1) % frame_every == 0:
                frames.append(env.render())
            bar.update()
    torques.append(np.full((len(names), 2), np.nan))  # nothing is applied after the last sample
    columns = {key: np.array([r[key] for r in rows]) for key in rows[0]}
    traj = Trajectory(time=np.arange(len(rows)) * dt, torque=np.array(torques, dtype=float),
                      events=events, agents=[r.name for r in env.unwrapped.scenario.robots],
                      zone_names=[z.name for z in env.unwrapped.scenario.zones], **columns)
    return traj, frames


def run_info(args, scenario) -> dict:
    """What was run, for the JSON: enough to reproduce it."""
    c, m = scenario.control, scenario.model
    return dict(
        scenario=scenario.name, source=scenario.source, seed=args.seed,
        leader_rule=c.leader_rule, slot_assignment=c.slot_assignment,
        repulsion_range_L=c.repulsion_range, repulsion_gain_Ka=c.repulsion_gain,
        reform_time=c.reform_time, model_variant=m.variant, d=m.d, body_radius=m.body_radius,
        dt=scenario.dt, max_steps=args.max_steps,
        robots={f"robot_{i}": r.name for i, r in enumerate(scenario.robots)},
        command=" ".join(["python -m baselines.scripted", *args.argv]),
    )


# --- outputs -------------------------------------------------------------------------------------


def write_outputs(out: Path, traj, scenario, m, info, args, frames) -> list[Path]:
    """Figures, JSON (run info + metrics) and, as requested, trajectory and video."""
    written = []
    fig = plotting.trajectory_figure(traj, scenario, m)
    plotting.save(fig, out / "fig5.png", dpi=args.dpi)
    written.append(out / "fig5.png")
    fig = plotting.timeseries_figure(traj, scenario, m)
    plotting.save(fig, out / "timeseries.png", dpi=args.dpi)
    written.append(out / "timeseries.png")
    with open(out / "metrics.json", "w") as f:
        json.dump(dict(run=info, **m), f, indent=2, allow_nan=False)
    written.append(out / "metrics.json")
    if args.save_trajectory:
        np.savez_compressed(out / "trajectory.npz", **traj.arrays())
        written.append(out / "trajectory.npz")
    if frames:
        video = out / ("video.mp4" if plotting.mp4_available() else "video.gif")
        if video.suffix == ".gif":
            print("--video: writing a GIF; for MP4 install imageio-ffmpeg: "
                  "pip install 'formation-env[video]'")
        plotting.save_video(frames, video, fps=args.video_fps)
        written.append(video)
    return written


def _prepare_out(out: Path):
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"--out: cannot create directory {str(out)!r}: {exc.strerror}") from None


def default_out(scenario) -> Path:
    """``out/<scenario's stem>``: each scenario its own directory, so that no run overwrites
    another scenario's figures (a file ``my/six.toml`` writes to ``out/six``)."""
    return Path("out") / Path(str(scenario)).stem


def run(args) -> int:
    missing = [m for m in ("matplotlib", "tqdm") if not extras.available(m)]
    if missing:
        raise UsageError(extras.message(missing[0], "python -m baselines.scripted"))
    try:
        env = make_env(args, render_mode="rgb_array" if args.video else None)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    if args.out is None:
        args.out = default_out(args.scenario)
    _prepare_out(args.out)
    scenario = env.unwrapped.scenario
    frame_every = None
    if args.video:
        frame_every = max(1, round(1.0 / (scenario.dt * args.video_fps)))
    try:
        traj, frames = record_episode(env, formation_env.ReferencePolicy(env), args.seed,
                                      progress=not args.no_progress, frame_every=frame_every)
    except ModuleNotFoundError as exc:  # pygame-ce, loaded by the first rendered frame
        if not args.video:
            raise
        raise UsageError(f"--video needs {exc.name}: pip install 'formation-env[render]'") from None
    env.close()
    m = metrics.episode_metrics(traj, episode_time=scenario.episode_time, d=scenario.model.d,
                                body_radius=scenario.model.body_radius,
                                threshold=args.settle_threshold)
    print(metrics.format_table(m))
    written = write_outputs(args.out, traj, scenario, m, run_info(args, scenario), args, frames)
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        args = build_parser().parse_args(argv)
        args.argv = argv
        return run(args)
    except UsageError as exc:
        message = " ".join(str(exc).split())  # a scenario error may span lines
        print(f"error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
