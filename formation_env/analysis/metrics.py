"""Episode metrics from a recorded trajectory: pure functions of arrays.

Used by the scripted baseline, training/evaluation, the tests and the docs, so every figure the
project reports is computed once, here.  A :class:`Trajectory` holds one episode sampled at the
reset and after every step; :func:`episode_metrics` turns it into a JSON-ready dict and
:func:`format_table` into the table the baseline prints.

Distances are between robots' reference points ``P_i`` (the point ``d`` ahead of the axle that
the controller and the repulsive potential act on) unless the name says ``axle``: body
collisions are between discs of ``body_radius`` around the axle midpoints.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from formation_env.core import robot, zones

NO_ZONE = zones.NO_ZONE
SETTLE_THRESHOLD = 0.05  # m: formation error below which a re-formation counts as settled


@dataclass
class Trajectory:
    """One episode, ``T`` samples: the reset and every step after it.

    Shapes: ``time (T,)``; ``pose (T, N, 3)`` reference points ``(x, y, theta)``;
    ``velocity (T, N, 2)`` ``(v, omega)``; ``reference (T, N, 3)`` the reference poses;
    ``torque (T, N, 2)`` wheel torques [N m] (right, left) applied from ``time[k]`` to
    ``time[k + 1]`` (the last row is NaN); ``leader (T,)`` robot index; ``zone (T,)`` index of
    the zone holding the formation centre, ``-1`` for none; ``active_zone (T,)`` the zone whose
    formation holds (the last one entered: it lags ``zone`` outside every zone and within a
    scenario's ``switch_margin``); ``separation (T, P)`` distances
    between reference points for the pairs ``i < j`` in ``numpy.triu_indices`` order;
    ``tracking_error (T, N)`` [m]; ``formation_error (T,)`` [m]; ``collision (T,)`` bool;
    ``events`` the switch events (dicts with ``time``, ``step``, ``from_zone``, ``to_zone``,
    ``old_leader``, ``new_leader``); ``agents`` and ``zone_names`` name the indices.
    """

    time: np.ndarray
    pose: np.ndarray
    velocity: np.ndarray
    reference: np.ndarray
    torque: np.ndarray
    leader: np.ndarray
    zone: np.ndarray
    active_zone: np.ndarray
    separation: np.ndarray
    tracking_error: np.ndarray
    formation_error: np.ndarray
    collision: np.ndarray
    events: list = field(default_factory=list)
    agents: list = field(default_factory=list)
    zone_names: list = field(default_factory=list)

    @property
    def num_robots(self) -> int:
        return self.pose.shape[1]

    def arrays(self) -> dict:
        """The array fields, e.g. for ``numpy.savez``."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if isinstance(getattr(self, f.name), np.ndarray)}


# --- geometry ------------------------------------------------------------------------------------


def pair_indices(num_robots: int):
    """Robot indices ``(i, j)`` of every pair ``i < j``, in the order of ``separation`` columns."""
    return np.triu_indices(num_robots, 1)


def pair_names(names) -> list[str]:
    i, j = pair_indices(len(names))
    return [f"{names[a]}-{names[b]}" for a, b in zip(i, j, strict=True)]


def pairwise_distances(points) -> np.ndarray:
    """Distances ``(..., P)`` between the points ``(..., N, 2)`` of every pair ``i < j``."""
    points = np.asarray(points, dtype=float)
    i, j = pair_indices(points.shape[-2])
    return np.linalg.norm(points[..., i, :] - points[..., j, :], axis=-1)


def axle_midpoints(pose, d) -> np.ndarray:
    """The body centres behind the reference points of ``pose (..., 3)``."""
    return robot.axle_midpoint(np.asarray(pose, dtype=float), np.asarray(d, dtype=float))


def formation_centre(pose) -> np.ndarray:
    """Mean of the robots' reference points (eq 27): ``(T, N, >=2) -> (T, 2)``."""
    return zones.formation_centre(np.asarray(pose, dtype=float)[..., :2])


# --- time series -------------------------------------------------------------------------------


def rms(values) -> float:
    """Root mean square; NaN for an empty array."""
    values = np.asarray(values, dtype=float)
    return float(np.sqrt(np.mean(values**2))) if values.size else math.nan


def settling_index(error, threshold: float) -> int | None:
    """First index from which ``error`` stays below ``threshold`` to the end, or None if the last
    sample is not below it."""
    error = np.asarray(error, dtype=float)
    above = np.flatnonzero(~(error < threshold))  # NaN counts as not settled
    if above.size == 0:
        return 0
    last = int(above[-1])
    return None if last == len(error) - 1 else last + 1


def runs(labels) -> list[tuple[int, int, int]]:
    """Maximal runs of equal labels as ``(label, start, stop)`` with ``stop`` exclusive."""
    labels = np.asarray(labels)
    if labels.size == 0:
        return []
    cuts = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    starts = np.concatenate([[0], cuts])
    stops = np.concatenate([cuts, [len(labels)]])
    return [(int(labels[a]), int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def zone_visits(time, active_zone, leader, formation_error,
                threshold=SETTLE_THRESHOLD) -> list[dict]:
    """Per visit of a zone (a run of equal ``active_zone``, the zone whose formation holds):
    its leader, entry and exit times, the settling time after entry (formation error below
    ``threshold`` and staying below until the visit ends) and the RMS formation error from
    settling to the end of the visit."""
    time = np.asarray(time, dtype=float)
    leader = np.asarray(leader, dtype=int)
    formation_error = np.asarray(formation_error, dtype=float)
    visits = []
    for z, a, b in runs(active_zone):
        if z == NO_ZONE:
            continue
        k = settling_index(formation_error[a:b], threshold)
        settled = None if k is None else a + k
        visits.append(dict(
            zone=z,
            leader=int(leader[a]),
            entry_time=float(time[a]),
            exit_time=float(time[b - 1]),
            settling_time=None if settled is None else float(time[settled] - time[a]),
            settled_at=None if settled is None else float(time[settled]),
            peak_formation_error=float(np.max(formation_error[a:b])),
            rms_after_settling=None if settled is None else rms(formation_error[settled:b]),
        ))
    return visits


def separation_summary(time, separation, names) -> dict:
    """Smallest distance overall and per pair, with when it happened."""
    time = np.asarray(time, dtype=float)
    separation = np.asarray(separation, dtype=float).reshape(len(time), -1)
    labels = pair_names(names)
    per_pair = {}
    for p, label in enumerate(labels):
        k = int(np.argmin(separation[:, p]))
        per_pair[label] = dict(min=float(separation[k, p]), time=float(time[k]))
    if not labels:
        return dict(min=None, time=None, pair=None, per_pair={})
    pair = min(per_pair, key=lambda key: per_pair[key]["min"])
    return dict(min=per_pair[pair]["min"], time=per_pair[pair]["time"], pair=pair,
                per_pair=per_pair)


def collision_summary(time, collision) -> dict:
    collision = np.asarray(collision, dtype=bool)
    hits = np.flatnonzero(collision)
    return dict(any=bool(hits.size), steps=int(hits.size),
                first_time=float(np.asarray(time)[hits[0]]) if hits.size else None)


def path_completion(time, episode_time: float) -> float:
    """Fraction of the scenario's episode time the run covered, in [0, 1]."""
    return float(min(1.0, np.asarray(time, dtype=float)[-1] / episode_time))


def polyline_crossing(a, b):
    """First point where the polylines ``a (T, 2)`` and ``b (T, 2)`` intersect.

    Returns ``(point, index_a, index_b)`` with fractional sample indices along each polyline
    (so times interpolate linearly), or None if they never meet.  Of several crossings, the
    first that both robots have passed.
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    p, r = a[:-1, None, :], np.diff(a, axis=0)[:, None, :]
    q, s = b[None, :-1, :], np.diff(b, axis=0)[None, :, :]
    denom = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    qp = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (qp[..., 0] * s[..., 1] - qp[..., 1] * s[..., 0]) / denom
        w = (qp[..., 0] * r[..., 1] - qp[..., 1] * r[..., 0]) / denom
    hit = (denom != 0) & (u >= 0) & (u <= 1) & (w >= 0) & (w <= 1)
    if not hit.any():
        return None
    ia, ib = np.nonzero(hit)
    fa, fb = ia + u[ia, ib], ib + w[ia, ib]
    first = int(np.argmin(np.maximum(fa, fb)))
    point = a[ia[first]] + u[ia[first], ib[first]] * (a[ia[first] + 1] - a[ia[first]])
    return point, float(fa[first]), float(fb[first])


def interpolate_time(time, index: float) -> float:
    """Time at a fractional sample index."""
    return float(np.interp(index, np.arange(len(time)), time))


def switch_crossings(traj: Trajectory) -> list[dict]:
    """For each switch: do the old and the new leader's paths (reference points) cross before the
    next switch, where, and who passes first; and how close the two came in that window."""
    out = []
    steps = [e["step"] for e in traj.events] + [len(traj.time) - 1]
    for e, stop in zip(traj.events, steps[1:], strict=True):
        a, b, start = e["old_leader"], e["new_leader"], e["step"]
        window = slice(start, stop + 1)
        gap = np.linalg.norm(traj.pose[window, a, :2] - traj.pose[window, b, :2], axis=-1)
        row = dict(step=start, old_leader=a, new_leader=b, min_distance=float(gap.min()),
                   min_distance_time=float(traj.time[window][int(np.argmin(gap))]))
        cross = polyline_crossing(traj.pose[window, a, :2], traj.pose[window, b, :2])
        if cross is not None:
            point, ia, ib = cross
            ta = interpolate_time(traj.time[window], ia)
            tb = interpolate_time(traj.time[window], ib)
            row.update(point=[float(point[0]), float(point[1])], old_leader_time=ta,
                       new_leader_time=tb, first=a if ta < tb else b)
        out.append(row)
    return out


# --- the episode ---------------------------------------------------------------------------------


def switch_records(traj: Trajectory) -> list[dict]:
    """The switch events with names and every robot's pose and the formation centre then."""
    out = []
    for e in traj.events:
        k = e["step"]
        out.append(dict(
            time=float(e["time"]), step=int(k), from_zone=e["from_zone"], to_zone=e["to_zone"],
            old_leader=traj.agents[e["old_leader"]], new_leader=traj.agents[e["new_leader"]],
            poses={traj.agents[i]: [float(v) for v in traj.pose[k, i]]
                   for i in range(traj.num_robots)},
            centre=[float(v) for v in formation_centre(traj.pose[k])],
        ))
    return out


def leader_sequence(leader) -> list[int]:
    """The leaders in order of taking over (consecutive repeats dropped)."""
    return [label for label, _, _ in runs(leader)]


def episode_metrics(traj: Trajectory, *, episode_time: float, d: float, body_radius: float,
                    threshold: float = SETTLE_THRESHOLD) -> dict:
    """All the figures of one episode, JSON-ready (names, floats, None for "never")."""
    names = traj.agents
    visits = zone_visits(traj.time, traj.active_zone, traj.leader, traj.formation_error,
                         threshold)
    for v in visits:
        v["zone"] = traj.zone_names[v["zone"]]
        v["leader"] = names[v["leader"]]
    axle = pairwise_distances(axle_midpoints(traj.pose, d))
    crossings = switch_crossings(traj)
    for c in crossings:
        for key in ("old_leader", "new_leader", "first"):
            if key in c:
                c[key] = names[c[key]]
    return dict(
        steps=len(traj.time) - 1,
        duration=float(traj.time[-1]),
        path_completion=path_completion(traj.time, episode_time),
        leader_sequence=[names[i] for i in leader_sequence(traj.leader)],
        settle_threshold=threshold,
        zones=visits,
        min_separation=separation_summary(traj.time, traj.separation, names),
        min_axle_distance=separation_summary(traj.time, axle, names),
        collision_distance=2.0 * body_radius,
        collisions=collision_summary(traj.time, traj.collision),
        max_tracking_error=float(np.nanmax(traj.tracking_error)),
        max_abs_torque=float(np.nanmax(np.abs(traj.torque))) if traj.torque.size else None,
        switches=switch_records(traj),
        crossings=crossings,
    )


def _fmt(value, unit="", digits=3) -> str:
    if value is None:
        return "never"
    return f"{value:.{digits}f}{unit}"


def format_table(m: dict) -> str:
    """The metrics as a plain-text table (what the baseline prints)."""
    lines = [f"{'zone':<6}{'leader':<10}{'entry [s]':>10}{'settle [s]':>12}"
             f"{'RMS after [m]':>15}{'peak [m]':>10}"]
    for v in m["zones"]:
        lines.append(f"{v['zone']:<6}{v['leader']:<10}{v['entry_time']:>10.2f}"
                     f"{_fmt(v['settling_time'], digits=2):>12}"
                     f"{_fmt(v['rms_after_settling'], digits=4):>15}"
                     f"{v['peak_formation_error']:>10.3f}")
    lines.append(f"(settled: formation error < {m['settle_threshold']} m until the zone is left)")
    lines.append("")
    for s in m["switches"]:
        poses = ", ".join(f"{n} ({p[0]:.2f}, {p[1]:.2f})" for n, p in s["poses"].items())
        lines.append(f"switch t={s['time']:.2f} s {s['from_zone']}->{s['to_zone']}: "
                     f"{s['old_leader']} -> {s['new_leader']}; {poses}")
    for c in m["crossings"]:
        if "point" in c:
            lines.append(f"  paths of {c['old_leader']} and {c['new_leader']} cross at "
                         f"({c['point'][0]:.2f}, {c['point'][1]:.2f}): {c['first']} first "
                         f"({c['old_leader']} t={c['old_leader_time']:.2f} s, "
                         f"{c['new_leader']} t={c['new_leader_time']:.2f} s); "
                         f"closest {c['min_distance']:.3f} m")
        else:
            lines.append(f"  paths of {c['old_leader']} and {c['new_leader']} do not cross; "
                         f"closest {c['min_distance']:.3f} m")
    lines.append("")
    sep, axle = m["min_separation"], m["min_axle_distance"]
    if sep["min"] is not None:
        pairs = ", ".join(f"{k} {v['min']:.3f}" for k, v in sep["per_pair"].items())
        lines.append(f"min separation (reference points): {sep['min']:.3f} m "
                     f"({sep['pair']}, t={sep['time']:.2f} s); per pair: {pairs}")
        lines.append(f"min axle-midpoint distance: {axle['min']:.3f} m ({axle['pair']}) vs "
                     f"collision distance {m['collision_distance']:.3f} m")
    col = m["collisions"]
    lines.append(f"collisions: {col['steps']} steps"
                 + (f", first at t={col['first_time']:.2f} s" if col["any"] else ""))
    lines.append(f"leader sequence: {' -> '.join(m['leader_sequence'])}; path completion "
                 f"{100 * m['path_completion']:.1f}% ({m['duration']:.2f} s, {m['steps']} steps)")
    return "\n".join(lines)


# --- batched figures that separate effects (issue 14) ---------------------------------------------

STEADY_AFTER = 10.0  # s after the start or a zone switch from which a sample counts as steady
SATURATION = 0.999  # |normalised torque| at or above which a wheel counts as saturated

SEPARATED_KEYS = (
    "reform_settle_time", "reform_peak_error", "reform_overshoot", "reform_unsettled",
    "steady_formation_rms", "steady_tracking_rms", "min_body_gap", "min_separation",
    "collided", "collision_steps", "rms_torque", "saturated_fraction", "completed")


def _since_switch(time, active_zone, alive):
    """Seconds since the episode's start or its last change of ``active_zone``, ``(T, B)``."""
    T = len(time)
    change = np.zeros(active_zone.shape, dtype=bool)
    change[0] = True
    change[1:] = active_zone[1:] != active_zone[:-1]
    change &= alive
    steps = np.where(change, np.arange(T)[:, None], 0)
    last = np.maximum.accumulate(steps, axis=0)
    time = np.asarray(time, dtype=float)
    start = np.where(last == 0, 0.0, time[last])  # a switch happens at the time it is sampled
    return time[:, None] - start


def reformation_figures(time, alive, active_zone, formation_error, threshold=SETTLE_THRESHOLD):
    """Per episode, over the zone visits that begin with a switch (not the start): the mean time
    to settle (formation error below ``threshold`` and staying below until the visit ends) over
    the visits that settled, the mean peak formation error, the mean overshoot (the largest
    formation error after it first came below ``threshold``, minus ``threshold``, 0 if it never
    came back above) and the number of visits that never settled.  Arrays ``(B,)``; NaN where an
    episode has no switch (or no settled one, for the settling time)."""
    time = np.asarray(time, dtype=float)
    B = formation_error.shape[1]
    out = {k: np.full(B, np.nan) for k in ("reform_settle_time", "reform_peak_error",
                                           "reform_overshoot")}
    out["reform_unsettled"] = np.zeros(B)
    for b in range(B):
        n = int(alive[:, b].sum())
        settle, peak, over, unsettled = [], [], [], 0
        for _, a, stop in runs(active_zone[:n, b])[1:]:  # the first run is the start
            e = formation_error[a:stop, b]
            k = settling_index(e, threshold)
            peak.append(float(np.max(e)))
            below = np.flatnonzero(e < threshold)
            over.append(float(max(np.max(e[below[0]:]) - threshold, 0.0)) if below.size else
                        math.nan)
            if k is None:
                unsettled += 1
            else:
                settle.append(float(time[a + k] - time[a]))
        out["reform_unsettled"][b] = unsettled
        if peak:
            out["reform_peak_error"][b] = np.mean(peak)
            finite = [o for o in over if np.isfinite(o)]
            out["reform_overshoot"][b] = np.mean(finite) if finite else math.nan
        if settle:
            out["reform_settle_time"][b] = np.mean(settle)
    return out


def separated_metrics(time, alive, active_zone, formation_error, tracking_error, body_gap,
                      min_separation, collision, action, completed=None,
                      threshold=SETTLE_THRESHOLD, steady_after=STEADY_AFTER) -> dict:
    """Figures of ``B`` episodes that separate re-formation, steady tracking, safety and effort.

    Inputs are per step, ``(T, B, ...)`` (``alive (T, B)`` marks each episode's samples):
    ``formation_error (T, B)``, ``tracking_error (T, B, N)``, ``body_gap (T, B)`` the smallest
    gap between body discs, ``min_separation (T, B)`` between reference points, ``collision
    (T, B)``, ``action (T, B, N, 2)`` the normalised torques applied.  Returns arrays ``(B,)``:

    * re-formation (:func:`reformation_figures`): ``reform_settle_time`` [s],
      ``reform_peak_error``, ``reform_overshoot`` [m], ``reform_unsettled`` (count);
    * steady tracking: ``steady_formation_rms`` and ``steady_tracking_rms`` [m], the RMS
      formation error and the RMS over robots of the tracking error over the samples at least
      ``steady_after`` seconds after the start and after every zone switch (the same samples for
      every policy of a run to the end; NaN if there are none);
    * safety: ``min_body_gap`` [m] (negative: overlap), ``min_separation`` [m], ``collided``
      (0/1), ``collision_steps``;
    * effort: ``rms_torque`` (RMS normalised wheel torque, times ``torque_limit`` for N m) and
      ``saturated_fraction`` (wheel-steps with ``|a| >= 0.999``);
    * ``completed`` (0/1, when given).
    """
    alive = np.asarray(alive, dtype=bool)
    formation_error = np.asarray(formation_error, dtype=float)
    tracking_error = np.asarray(tracking_error, dtype=float)
    action = np.asarray(action, dtype=float)
    active_zone = np.asarray(active_zone)
    out = reformation_figures(time, alive, active_zone, formation_error, threshold)
    steady = alive & (_since_switch(time, active_zone, alive) >= steady_after)
    count = steady.sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out["steady_formation_rms"] = np.sqrt(
            np.where(steady, formation_error**2, 0.0).sum(0) / count)
        out["steady_tracking_rms"] = np.sqrt(
            np.where(steady[..., None], tracking_error**2, 0.0).sum((0, 2))
            / (count * tracking_error.shape[-1]))
    out["steady_formation_rms"][count == 0] = np.nan
    out["steady_tracking_rms"][count == 0] = np.nan
    out["min_body_gap"] = np.where(alive, body_gap, np.inf).min(0)
    out["min_separation"] = np.where(alive, min_separation, np.inf).min(0)
    hits = (alive & np.asarray(collision, dtype=bool)).sum(0)
    out["collided"] = (hits > 0).astype(float)
    out["collision_steps"] = hits.astype(float)
    wheels = alive[..., None, None] & np.ones(action.shape, dtype=bool)
    n = wheels.sum((0, 2, 3))
    out["rms_torque"] = np.sqrt(np.where(wheels, action**2, 0.0).sum((0, 2, 3)) / n)
    out["saturated_fraction"] = (wheels & (np.abs(action) >= SATURATION)).sum((0, 2, 3)) / n
    if completed is not None:
        out["completed"] = np.asarray(completed, dtype=float)
    return out
