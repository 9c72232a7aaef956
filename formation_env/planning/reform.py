"""Planned re-formation: each robot's slot offset moves from its old slot to its new one along a
trajectory that a nonholonomic robot riding with the formation can follow, and no two robots
come close while it does (``control.reform = "planned"``).  docs/safety.md has the method, its
sources and the lower bounds; in short:

* **Bounds** (:func:`bounds_from_model`): forward speed in ``[0.2, 1.8]`` x cruise, heading
  within 40 degrees of the direction in which the formation carries the slot, turn rate and
  feed-forward wheel torque from the model and the torque limit.
* **Time bound of a move** (:func:`move_time_bound`): the allowed reference velocities form a
  convex set, so a move's least duration is that of its mean velocity, in closed form.
* **Assignment** (:func:`assign_slots`, under ``slot_assignment = "min_travel"``): the leader
  keeps its slot, the others are dealt the rest by the least sum of squared time bounds (the
  Hungarian method; CAPT's assignment, Turpin, Michael and Kumar, IJRR 2014, with times).
* **Profile**: each axis of the offset follows a rest-to-rest smooth trapezoid of progress
  (minimum-snap ramps, Mellinger and Kumar, ICRA 2011; a double-S profile, Biagiotti and
  Melchiorri 2008) over its own window of the plan, so the offset is C3 and the reference
  point is continuous in position, velocity and acceleration (eqs 23-26).
* **Candidates**: the axis timings of :data:`PATTERNS` and :data:`BALANCED`, each robot
  time-scaled to its shortest feasible duration (bisection on :data:`DURATIONS`), taken as
  they are, synchronised, or staggered in time by prioritised planning (:func:`stagger`,
  Erdmann and Lozano-Perez, Algorithmica 1987); the shortest that keeps ``clearance`` wins,
  else the shortest that keeps ``min_clearance``, else the most separated.

Pure batched functions, each row of a batch planned on its own (the same bits alone or in any
batch: ``tests/test_reform.py`` replays plans recorded from the first, unbatched version), so
:func:`plan` keeps the plans of recent distinct rows.  With numba (the ``fast`` extra) the
planner's loops are compiled (``backends/numba/planner.py``: :func:`stagger`, the choice
among the candidates, and the bisection's curve and bounds, whose heading numpy's ``arctan2``
decides where the compiled angle is within :data:`HEADING_MARGIN` of the bound) and compute a
separation only as far as the choice needs it; the per-element reference point
:func:`move_point` and the bisection's curve :func:`axis_curve` are the formulas of both
forms, which give the same bits (tested on the recorded plans).  The simulation keeps the
plan (``duration``, ``windows``, and a prior plan it waits for; ``planning/transitions.py``
plans at a switch) and evaluates
:func:`planned_offsets` (the ``ops.elementwise`` formula :func:`planned_axis`) every step,
which both backends consume (``Simulation.slot_offsets``).
"""

from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple

import numpy as np

from formation_env.core import control, formation, leadership, ops

REFORMS = ("exchange", "blend", "planned")
LONGITUDINAL, LATERAL = 0, 1

# Candidate timings: for each axis (x, y) the window (begin, end) as fractions of T, for robots
# that move back in the formation (dx < 0) and for the others; "x" first then "y" with overlap.
_FULL = ((0.0, 1.0), (0.0, 1.0))


def _first(axis, overlap):
    """Windows ``((x0, x1), (y0, y1))`` moving ``axis`` first, the other after, overlapping."""
    early, late = (0.0, 0.5 * (1 + overlap)), (0.5 * (1 - overlap), 1.0)
    return (early, late) if axis == LONGITUDINAL else (late, early)


def _both(begin, end):
    return ((begin, end), (begin, end))


PATTERNS = {  # name: (windows of robots moving back, windows of the others)
    "together": (_FULL, _FULL),
    "longitudinal_first": (_first(LONGITUDINAL, 0.4), _first(LONGITUDINAL, 0.4)),
    "lateral_first": (_first(LATERAL, 0.4), _first(LATERAL, 0.4)),
    "back_longitudinal_first": (_first(LONGITUDINAL, 0.4), _first(LATERAL, 0.4)),
    "back_lateral_first": (_first(LATERAL, 0.4), _first(LONGITUDINAL, 0.4)),
    "longitudinal_first_late": (_first(LONGITUDINAL, 0.0), _first(LONGITUDINAL, 0.0)),
    "back_first": (_both(0.0, 0.65), _both(0.35, 1.0)),
    "forward_first": (_both(0.35, 1.0), _both(0.0, 0.65)),
}
_PATTERN_WINDOWS = np.array(list(PATTERNS.values()))  # (P, 2 groups, 2 axes, 2)


class Bounds(NamedTuple):
    """What a planned reference must respect (see :func:`bounds_from_model`)."""

    v_min: float  # m/s, slowest forward speed (>= 0: no reversing)
    v_max: float  # m/s
    max_heading: float  # rad, largest angle between reference heading and the formation's
    max_turn_rate: float  # rad/s
    max_torque: float  # N m, largest feed-forward wheel torque of the reference
    clearance: float  # m, least distance between any two planned reference points or bodies
    min_clearance: float = 0.0  # m, the least accepted when no plan keeps ``clearance``


MAX_HEADING = np.radians(40.0)  # rad, the plans' heading limit against the formation's


def bounds_from_model(speed, model, slot_speed=None, torque_share=0.3, min_speed_ratio=0.2,
                      max_speed_ratio=1.8, max_heading=MAX_HEADING,
                      clearance_margin=0.7, min_clearance_margin=0.35) -> Bounds:
    """Bounds for formations cruising at ``speed`` [m/s] (a number or one per environment,
    ``(E,)``) with robot ``model`` (``scenario.Model``).

    * speeds: at least ``0.2 * slot_speed`` (each slot's own cruise, ``(E, N)``, slower than
      ``speed`` on the inside of a turn; ``speed`` by default) and at most ``1.8 * speed``
      (inside the targets ``>= 0`` and ``<= 2 speed``, leaving room for the tracking
      transient); heading within :data:`MAX_HEADING` (40 degrees) of the formation;
    * turn rate: both wheels keep rolling forward at the slowest speed, ``|w| <= v_max / R``
      (``R`` the half axle), a kinematic bound of the model;
    * feed-forward torque: ``torque_share`` of the torque limit per wheel (eq 19 of the
      reference's accelerations), so that the feedback and the safety filter keep the rest;
    * clearance: the body diameter ``2 body_radius`` plus ``clearance_margin`` (1.8 m for the
      paper's robots: the barrier filter's 1.6 m between the points 0.2 m ahead of the axles,
      :func:`formation_env.core.safety.barrier_from_model`, plus 0.2 m so that it need not act).
    """
    speed = np.asarray(speed, dtype=float)[..., None]  # per environment, against (..., N)
    slot_speed = speed if slot_speed is None else np.asarray(slot_speed, dtype=float)
    return Bounds(v_min=min_speed_ratio * slot_speed, v_max=max_speed_ratio * speed,
                  max_heading=float(max_heading),
                  max_turn_rate=max_speed_ratio * speed / model.half_axle,
                  max_torque=torque_share * model.torque_limit,
                  clearance=2.0 * model.body_radius + clearance_margin,
                  min_clearance=2.0 * model.body_radius + min_clearance_margin)


@ops.elementwise
def _snap(x):
    """The minimum-snap polynomial ``35 x^4 - 84 x^5 + 70 x^6 - 20 x^7`` of ``x`` in [0, 1],
    its three derivatives and its integral ``7 x^5 - 14 x^6 + 10 x^7 - 5/2 x^8`` (per
    element)."""
    y = 1.0 - x
    x2 = x * x
    x3 = x2 * x
    s = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    s1 = 140.0 * x3 * y * y * y
    s2 = 420.0 * x2 * y * y * (1.0 - 2.0 * x)
    s3 = 840.0 * x * y * (1.0 - 5.0 * x + 5.0 * x2)
    integral = x2 * x2 * x * (7.0 - 14.0 * x + 10.0 * x2 - 2.5 * x3)
    return s, s1, s2, s3, integral


RAMP = 0.25  # fraction of a move spent speeding up (and as much slowing down)


@ops.elementwise(inline=False)
def _progress(sigma, ramp):
    """:func:`smooth_trapezoid` of one element: ``s`` and three derivatives in ``sigma``."""
    x = ops.clip(sigma, 0.0, 1.0)
    c = 1.0 / (1.0 - ramp)
    late = x > 0.5  # by symmetry s(x) = 1 - s(1 - x): evaluate the first half
    y = ops.select(late, 1.0 - x, x)
    ramping = y < ramp
    S, S1, S2, _, integral = _snap(np.minimum(y / ramp, 1.0))
    s = c * ops.select(ramping, ramp * integral, 0.5 * ramp + (y - ramp))
    s1 = c * ops.select(ramping, S, 1.0)
    s2 = c * ops.select(ramping, S1 / ramp, 0.0)
    s3 = c * ops.select(ramping, S2 / (ramp * ramp), 0.0)
    return ops.select(late, 1.0 - s, s), s1, ops.select(late, -s2, s2), s3


def smooth_trapezoid(sigma, ramp=RAMP):
    """Rest-to-rest progress ``s(sigma)`` on [0, 1] whose rate is a smooth trapezoid: it rises
    along the minimum-snap curve over ``[0, ramp]``, holds ``1 / (1 - ramp)`` and falls back
    over ``[1 - ramp, 1]`` (a double-S profile, Biagiotti and Melchiorri, "Trajectory Planning
    for Automatic Machines and Robots", Springer 2008, ch. 3).  Returns ``s`` and three
    derivatives in ``sigma``; all three vanish at both ends and ``s`` is C3.  Its peak rate is
    ``1 / (1 - ramp)`` (1.33 at the default), against 2.19 for the minimum-snap curve alone, so
    the same speed bound allows a move 1.6 times faster."""
    return _progress(np.asarray(sigma, dtype=float), ramp)


@ops.elementwise(inline=False)
def planned_axis(start, target, elapsed, duration, begin, end):
    """One robot's planned offset along one axis and its three time derivatives, ``elapsed``
    seconds into its plan of ``duration`` seconds from ``start`` to ``target``, the axis moving
    over the window ``[begin, end]`` (fractions of the duration) along :func:`smooth_trapezoid`.
    Per element (``ops.elementwise``): :func:`planned_offsets` calls it on arrays, and a numba
    loop may compile it.  After the plan (or with ``duration = 0``) the offset is exactly
    ``target`` and the rates are zero."""
    moving = (elapsed < duration) & (duration > 0.0)
    T = ops.select(moving, duration, 1.0)
    tau = ops.select(moving, elapsed / T, 1.0)
    width = ops.select(end > begin, end - begin, 1.0)  # unset windows (no plan): any width
    s, s1, s2, s3 = _progress((tau - begin) / width, RAMP)
    gap = target - start
    scale = 1.0 / (width * T)
    return (ops.select(moving, start + s * gap, target),
            ops.select(moving, s1 * gap * scale, 0.0),
            ops.select(moving, s2 * gap * (scale * scale), 0.0),
            ops.select(moving, s3 * gap * (scale * scale * scale), 0.0))


def planned_offsets(start, target, elapsed, duration, windows):
    """Slot offsets ``(..., N, 2)`` and their first three time derivatives, ``elapsed (...,)``
    seconds into plans of each robot's ``duration (..., N)`` from ``start`` to ``target``
    (:func:`planned_axis` per robot and axis, ``windows (..., N, 2, 2)`` = ``[axis, (begin,
    end)]``).  After its plan (or with ``duration = 0``) a robot's offset is exactly its
    ``target`` and its rates zero."""
    elapsed = np.asarray(elapsed, dtype=float)[..., None, None]
    duration = np.asarray(duration, dtype=float)[..., None]
    return planned_axis(start, target, elapsed, duration, windows[..., 0], windows[..., 1])


def move_time_bound(delta, speed, v_min, v_max, max_heading):
    """The least duration [s] of a move of a slot offset by ``delta (..., 2)`` (along, across
    the formation) for a slot cruising at ``speed (...)``, under the convex bounds on the
    reference point's velocity ``u = (speed + dx/dt, dy/dt)``: ``|u_y| <= tan(max_heading)
    u_x`` (heading), ``|u| <= v_max`` (speed) and ``u_x >= v_min`` (forward speed).  The set
    of allowed ``u`` is convex, so a move of duration ``T`` exists iff the mean velocity
    ``(speed + dx / T, dy / T)`` is in it (a straight move at constant rate, ramps aside):

    * heading: ``T >= (|dy| / tan(max_heading) - dx) / speed``;
    * speed: ``(speed T + dx)^2 + dy^2 <= v_max^2 T^2``, the larger root of that quadratic;
    * forward speed: ``T >= -dx / (speed - v_min)`` when moving back.

    The assignment's cost (:func:`assign_slots`); the profile's ramps multiply it by
    ``1 / (1 - RAMP)``."""
    dx, dy = delta[..., 0], delta[..., 1]
    V = np.maximum(speed, 1e-6)
    heading = (np.abs(dy) / np.tan(max_heading) - dx) / V
    a = np.maximum(v_max * v_max - V * V, 1e-12)
    fast = (V * dx + np.sqrt(V * V * dx * dx + a * (dx * dx + dy * dy))) / a
    back = -dx / np.maximum(V - v_min, 1e-6)
    return np.maximum(np.maximum(heading, fast), np.maximum(back, 0.0))


def assign_slots(cost, leader, leader_slot):
    """The slots ``(N,)`` that minimise the sum of squared move times ``cost (N robots, N
    slots)`` (:func:`leadership.hungarian_slots`), robot ``leader`` kept in ``leader_slot`` (the
    leader rule's choice).  Squares favour several short moves over one long one: the slowest
    move sets the transition's length."""
    return leadership.hungarian_slots(cost ** 2, leader, leader_slot)


BALANCED = ("longitudinal_then_lateral", "lateral_then_longitudinal")  # after PATTERNS


def _pattern_windows(start, target, speed=None, bounds=None):
    """Windows ``(P, E, N, 2, 2)`` of every candidate pattern for plans ``(E, N, 2)``: those of
    :data:`PATTERNS`, then (given the slots' ``speed (E, N)`` and the ``bounds``) the two of
    :data:`BALANCED`: one axis after the other, each robot's split in proportion to the least
    time of each axis's move alone (:func:`move_time_bound`), so neither half waits."""
    back = (target[..., 0] - start[..., 0]) < 0.0  # (E, N)
    fixed = np.where(back[None, ..., None, None], _PATTERN_WINDOWS[:, None, None, 0],
                     _PATTERN_WINDOWS[:, None, None, 1])
    if speed is None:
        return fixed
    gap = target - start
    along, across = gap * [1.0, 0.0], gap * [0.0, 1.0]
    tx, ty = (move_time_bound(g, speed, bounds.v_min, bounds.v_max, bounds.max_heading)
              for g in (along, across))
    f = np.where(tx + ty > 0.0, tx / np.maximum(tx + ty, 1e-12), 0.5)
    f = np.clip(f, 0.1, 0.9)
    zero, one = np.zeros_like(f), np.ones_like(f)
    x_first = np.stack([np.stack([zero, f], -1), np.stack([f, one], -1)], -2)
    y_first = np.stack([np.stack([1.0 - f, one], -1), np.stack([zero, 1.0 - f], -1)], -2)
    return np.concatenate([fixed, x_first[None], y_first[None]])


@ops.elementwise(inline=False)
def axis_curve(start, target, begin, end, tau):
    """One axis of :func:`_curve` (per element): the offset from ``start`` to ``target`` at
    fraction ``tau`` of the plan, the axis moving over ``[begin, end]`` (:func:`smooth_trapezoid`),
    and the duration-free rates ``s1 gap, s2 gap, s3 gap`` (``s_k`` the progress's rates in
    ``tau``, ``gap = target - start``)."""
    width = ops.select(end > begin, end - begin, 1.0)  # unset windows (no plan): any width
    s, s1, s2, s3 = _progress((tau - begin) / width, RAMP)
    gap = target - start
    return (start + s * gap, s1 / width * gap, s2 / (width * width) * gap,
            s3 / (width * width * width) * gap)


def _curve(start, target, windows, tau, base, turn):
    """The duration-free part of :func:`reference_profile`: the axle-midpoint curve ``c0``,
    the frame's own velocity there (``rigid``) and the rates ``(g1, g2, g3) = (s1, s2, s3) gap``
    (:func:`axis_curve`); the curve's rates are ``rigid + g1 / T``, ``g2 / T^2`` and
    ``g3 / T^3``.  (``reform_kernels.curve`` is its compiled form.)"""
    c0, g1, g2, g3 = axis_curve(start, target, windows[..., 0], windows[..., 1],
                                 tau[..., None])
    rigid = base + 0.0 * c0
    if turn is not None:
        w = np.asarray(turn, dtype=float)[..., None]
        rigid = np.stack([base[..., 0] - w * c0[..., 1], base[..., 1] + w * c0[..., 0]], -1)
    return c0, rigid, (g1, g2, g3)


def reference_profile(start, target, windows, T, base, d, tau, turn=None):
    """The planned references in the formation frame for windows ``(..., N, 2, 2)`` and
    durations ``T (..., N)``, at fractions ``tau (G, ..., N)`` of each robot's duration: the
    :class:`formation.References` of :func:`formation.unicycle_reference`, the axle-midpoint
    curve ``c0`` and the frame's own velocity at ``c0`` (``rigid``), with a leading ``G`` axis.
    The frame moves at ``base (..., N, 2)`` and turns at ``turn (...)`` [rad/s] (none: it
    translates), so a slot at offset ``c0`` moves at ``base + turn x c0 = (b_x - w y,
    b_y + w x)``; the planned rates add to that (the rotation's acceleration terms are left
    out: the torque bound has margin for them).  Offsets are relative to the moving frame."""
    Tn = np.maximum(T, 1e-9)[..., None]
    c0, rigid, (g1, g2, g3) = _curve(start, target, windows, tau, base, turn)
    c1 = rigid + g1 / Tn
    c2, c3 = g2 / Tn**2, g3 / Tn**3
    return formation.unicycle_reference(c0, c1, c2, c3, d), c0, rigid


@ops.elementwise(inline=False)
def move_point(sx, sy, tx, ty, x0, x1, y0, y1, T, bx, by, w, turning, tau, d):
    """One robot's reference point and axle midpoint ``(px, py, cx, cy)`` at fraction ``tau``
    of its plan of duration ``T`` from offset ``(sx, sy)`` to ``(tx, ty)``, its axes moving
    over the windows ``[x0, x1]`` and ``[y0, y1]``, the frame moving at ``(bx, by)`` and, if
    ``turning``, turning at ``w``: :func:`reference_profile`'s pose (the same numbers, per
    element; :func:`_reference_points` on arrays, the compiled planner per robot)."""
    wx = ops.select(x1 > x0, x1 - x0, 1.0)  # unset windows (no plan): any width
    wy = ops.select(y1 > y0, y1 - y0, 1.0)
    s_x, r_x, _, _ = _progress((tau - x0) / wx, RAMP)
    s_y, r_y, _, _ = _progress((tau - y0) / wy, RAMP)
    r_x, r_y = r_x / wx, r_y / wy
    gx, gy = tx - sx, ty - sy
    cx, cy = sx + s_x * gx, sy + s_y * gy
    vx = ops.select(turning, bx - w * cy, bx + 0.0 * cx)
    vy = ops.select(turning, by + w * cx, by + 0.0 * cy)
    Tn = np.maximum(T, 1e-9)
    vx, vy = vx + r_x * gx / Tn, vy + r_y * gy / Tn
    cos, sin = formation.unit_tangent(vx, vy)
    px, py = formation.reference_point(cx, cy, cos, sin, d)
    return px, py, cx, cy


def _reference_points(start, target, windows, T, base, d, tau, turn=None):
    """``(point, c0)``: the reference points ``pose[..., :2]`` of :func:`reference_profile`
    (the same numbers) and the axle-midpoint curve, without the rates (:func:`move_point`)."""
    w = 0.0 if turn is None else np.asarray(turn, dtype=float)[..., None]
    px, py, cx, cy = move_point(start[..., 0], start[..., 1], target[..., 0], target[..., 1],
                            windows[..., 0, 0], windows[..., 0, 1], windows[..., 1, 0],
                            windows[..., 1, 1], T, base[..., 0], base[..., 1], w,
                            turn is not None, tau, d)
    return np.stack([px, py], -1), np.stack([cx, cy], -1)


def _feasible(rigid, frame, rates, T, bounds, nominal, compiled=True):
    """Whether the references of durations ``T (U, 1)`` (``U`` robot moves, each a row of one)
    keep every bound at every grid instant (the heading against the frame's own direction of
    motion there, ``frame``): ``(U, 1)``.  ``rigid, frame`` and the duration-free ``rates =
    (s1 gap, s2 gap, s3 gap)`` over ``(G, U, 1)`` (:func:`_curve`); ``bounds`` with per-move
    fields ``(U, 1)``.  The cheap bounds are checked first, the heading only where they hold
    (the same booleans as all at once).  ``compiled``: the compiled bounds where numba is
    installed (the same booleans)."""
    Tn = np.maximum(T, 1e-9)[..., None]
    g1, g2, g3 = rates
    if compiled and _kernels is not None and all(np.ndim(x) == 0 for x in (
            bounds.max_heading, bounds.max_torque, nominal.mbar_v, nominal.mbar_w, nominal.coriolis,
            nominal.wheel_radius, nominal.half_axle)):
        return _feasible_compiled(rigid, frame, rates, Tn, bounds, nominal)
    c1 = rigid + g1 / Tn
    c2, c3 = g2 / Tn**2, g3 / Tn**3
    v, w, dv, dw = formation.reference_rates(c1[..., 0], c1[..., 1], c2[..., 0], c2[..., 1],
                                             c3[..., 0], c3[..., 1])
    torque = control.feedback_linearizing_torque(dv, dw, w, nominal)
    ok = ((v >= bounds.v_min) & (v <= bounds.v_max) & (np.abs(w) <= bounds.max_turn_rate)
          & (np.abs(torque).max(-1) <= bounds.max_torque)).all(0)
    rows = np.flatnonzero(ok.ravel())  # (p, m) whose other bounds hold: their headings
    if len(rows):
        G = c1.shape[0]
        pose = np.arctan2(c1[..., 1], c1[..., 0]).reshape(G, -1)[:, rows]
        heading = np.abs(np.angle(np.exp(1j * (pose - frame.reshape(G, -1)[:, rows]))))
        ok.ravel()[rows] = (heading <= bounds.max_heading).all(0)
    return ok


HEADING_MARGIN = 1e-9  # rad: compiled headings this near the bound are numpy's to decide


def _feasible_compiled(rigid, frame, rates, Tn, bounds, nominal):
    """:func:`_feasible` with its bounds compiled (:mod:`formation_env.backends.numba.planner`, each
    move until a bound fails), the heading's numpy ``arctan2`` where the compiled angle is
    within 1e-9 rad of the bound: the same booleans."""
    G, U = rigid.shape[:2]
    flat = [np.ascontiguousarray(a.reshape(G, U, 2), dtype=float) for a in (rigid, *rates)]
    Tn = Tn.reshape(U)
    per = [np.ascontiguousarray(np.broadcast_to(np.asarray(f, dtype=float).reshape(-1), (U,)))
           for f in (bounds.v_min, bounds.v_max, bounds.max_turn_rate)]
    n = nominal
    status = np.zeros(U, dtype=np.int8)
    _kernels.run(_kernels.bounds_held, U, *flat, Tn, Tn**2, Tn**3, *per,
                 float(bounds.max_torque), float(n.mbar_v), float(n.mbar_w),
                 float(n.coriolis), float(n.wheel_radius), float(n.half_axle),
                 float(bounds.max_heading), HEADING_MARGIN, _coarse_first(G), status)
    ok = status == 1
    rows = np.flatnonzero(status == 2)  # headings too near the bound: numpy's numbers decide
    if len(rows):
        c1 = flat[0][:, rows] + flat[1][:, rows] / Tn[rows, None]
        pose = np.arctan2(c1[..., 1], c1[..., 0])
        heading = np.abs(np.angle(np.exp(1j * (pose - frame.reshape(G, U)[:, rows]))))
        ok[rows] = (heading <= bounds.max_heading).all(0)
    return ok.reshape(U, 1)


def _separation(points, c0):
    """Least distance over ``(G, ..., N)`` between any two robots' points on the segment from
    the axle midpoint (``c0``) to the reference point (``points``, at 0, 1/4, ..., 1 of the
    way): the reference points, the bodies' centres and the points the barrier filter keeps
    apart.  (The square root after the least square: the same number, sqrt being rounded
    correctly and monotone.)"""
    n = c0.shape[-2]
    i, j = np.triu_indices(n, 1)
    if len(i) == 0:
        return np.full(c0.shape[1:-2], np.inf)
    least = np.inf
    for f in SEGMENT:
        gap2 = 0.0
        for q in (0, 1):
            x = c0[..., q] + f * (points[..., q] - c0[..., q])
            gap2 = gap2 + (x[..., i] - x[..., j]) ** 2
        least = np.minimum(least, gap2.min(-1).min(0))
    return np.sqrt(least)


SEGMENT = (0.0, 0.25, 0.5, 0.75, 1.0)  # points from the axle midpoint to the reference point
DELAYS = np.array([0.0, 0.125, 0.25, 0.375, 0.5, 0.75, 1.0])  # fractions of the longest move
_STAGGER_CHUNK = 360  # robots x rows per batch of stagger's arrays (some 10 MB)


def stagger(start, target, windows, move, base, d, clearance, turn=None, samples=97,
            compiled=True):
    """Prioritised planning in time (Erdmann and Lozano-Perez 1987; velocity tuning as in
    Kant and Zucker 1986): the moves of durations ``move`` keep their paths and profiles, and
    each robot, the longest move first, starts after the least delay of :data:`DELAYS`
    (fractions of the longest move) at which its segment points keep ``clearance`` from those
    of every robot placed before it (and of the robots that stay), else after the delay that
    keeps them farthest apart.  For ``R`` independent rows (environments and patterns):
    ``start, target, base (R, N, 2)``, ``windows (R, N, 2, 2)``, ``move (R, N)``, ``turn
    (R,)`` or None.  Returns each robot's delay ``(R, N)``.  Every row's numbers are those of
    the row alone (elementwise formulas and exact reductions; the square root after the least
    square, sqrt being monotone).  ``compiled``: the compiled loops where numba is installed
    (the same bits)."""
    R, n = move.shape
    delay = np.zeros((R, n))
    turns = np.zeros(R) if turn is None else np.asarray(turn, dtype=float)
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (start, target, windows, move,
                                                              base, turns)]
    if compiled and _kernels is not None and all(np.isfinite(a).all() for a in arrays):
        _kernels.run(_kernels.stagger, R, *arrays, turn is not None, float(d),
                     float(clearance), int(samples), DELAYS, np.array(SEGMENT),
                     _coarse_first(samples), delay)
        return delay
    longest = move.max(-1) if n else np.zeros(R)
    live = np.flatnonzero(longest > 0.0) if n >= 2 else np.zeros(0, int)
    step = max(1, _STAGGER_CHUNK // max(n, 1))
    for k in range(0, len(live), step):
        rows = live[k:k + step]
        delay[rows] = _stagger_rows(start[rows], target[rows], windows[rows], move[rows],
                                    base[rows], d, clearance,
                                    None if turn is None else turn[rows], samples)
    return delay


def _stagger_rows(start, target, windows, move, base, d, clearance, turn, samples):
    """:func:`stagger` of rows whose longest move is positive, ``n >= 2``.  Each robot's
    points at the other delays are computed only when it does not keep clear at no delay."""
    R, n = move.shape
    longest = move.max(-1)  # (R,)
    candidates = DELAYS * longest[:, None]  # (R, K)
    stop = longest + candidates[:, -1]
    # one time grid for every timing: np.linspace(0, stop, samples) of each row, term by term
    t = np.arange(samples, dtype=float)[:, None] * (stop / (samples - 1))  # (G, R)
    t[-1] = stop
    turn = None if turn is None else np.asarray(turn, dtype=float)

    def points(rows, robots, delays):
        """Segment points per axis ``(A, len(delays), 5 G)`` of robots ``robots`` of rows
        ``rows`` starting after ``candidates[rows, delays]``: a robot at a delay is one row of
        points, two robots' least distance the least over a row."""
        m = move[rows, robots]
        frac = np.clip((t[:, None, rows] - candidates[rows][:, delays].T[None])
                       / np.maximum(m, 1e-9), 0.0, 1.0)  # (G, D, A)
        frac = np.where(m > 0.0, frac, 1.0)[..., None]  # each robot a row of one
        point, c0 = _reference_points(
            start[rows, robots][:, None], target[rows, robots][:, None],
            windows[rows, robots][:, None], m[:, None], base[rows, robots][:, None], d, frac,
            None if turn is None else turn[rows])
        out = []
        for q in (0, 1):
            c, ahead = c0[..., 0, q], point[..., 0, q] - c0[..., 0, q]  # (G, D, A)
            out.append(np.stack([c + f * ahead for f in SEGMENT], 1)  # (G, 5, D, A)
                       .transpose(3, 2, 1, 0).reshape(len(rows), len(delays), -1))
        return out

    every = np.arange(R)
    first = [x.reshape(R, n, -1) for x in points(np.repeat(every, n), np.tile(np.arange(n), R),
                                                  [0])]  # (R, N, 5 G): at no delay
    held = [x.copy() for x in first]  # each placed robot's points at its delay
    later = np.arange(1, len(DELAYS))
    order = np.argsort(-move, axis=-1, kind="stable")
    chosen = np.where(move <= 0.0, 0, -1)  # robots that stay are placed from the start
    for r in range(n):
        i = order[:, r]
        moving = move[every, i] > 0.0
        placed = chosen >= 0  # (R, N)
        some = placed.any(-1)
        chosen[every[moving & ~some], i[moving & ~some]] = 0
        act = np.flatnonzero(moving & some)
        if len(act) == 0:
            continue
        # the placed robots of each row, padded with its first (a repeat leaves a least alone)
        count = placed[act].sum(-1)
        rank = np.argsort(~placed[act], axis=-1, kind="stable")[:, :count.max()]  # (A, M)
        rank = np.where(np.arange(rank.shape[1]) < count[:, None], rank, rank[:, :1])
        theirs = [x[act[:, None], rank] for x in held]  # (A, M, 5 G)
        gap2 = 0.0
        for x, y in zip(first, theirs):
            gap2 = gap2 + (x[act, i[act]][:, None] - y) ** 2
        least = np.sqrt(gap2.min((1, 2)))  # (A,): at no delay
        clear = least >= clearance
        chosen[act[clear], i[act[clear]]] = 0
        if clear.all():
            continue
        bad, ib = act[~clear], i[act[~clear]]
        mine = points(bad, ib, later)  # (B, K - 1, 5 G)
        gap2 = 0.0
        for x, y in zip(mine, theirs):
            gap2 = gap2 + (x[:, None] - y[~clear][:, :, None]) ** 2  # (B, M, K - 1, 5 G)
        least = np.concatenate([least[~clear][:, None], np.sqrt(gap2.min((1, 3)))], -1)
        ok = least >= clearance
        pick = np.where(ok.any(-1), ok.argmax(-1), least.argmax(-1))
        chosen[bad, ib] = pick
        moved = np.flatnonzero(pick > 0)
        for h, x in zip(held, mine):
            h[bad[moved], ib[moved]] = x[moved, pick[moved] - 1]
    return np.take_along_axis(candidates, chosen, -1)


class Plan(NamedTuple):
    """Planned transitions of ``E`` environments: each robot's ``duration (E, N)`` [s] (0: it
    stays) and ``windows (E, N, 2, 2)``, the least planned ``separation (E,)`` [m] and the
    chosen candidate ``pattern (E,)``: ``k`` for the ``k``-th timing of :data:`PATTERNS` then
    :data:`BALANCED` (``K`` of them) with each robot's own duration, ``K + k`` with every robot
    synchronised to the group's longest, ``2 K + k`` with the starts staggered
    (:func:`stagger`)."""

    duration: np.ndarray
    windows: np.ndarray
    separation: np.ndarray
    pattern: np.ndarray


GRID = np.linspace(0.0, 1.0, 97)
DURATIONS = 0.5 * 1.03 ** np.arange(180)  # s, candidate durations: 0.5 .. about 100
MEMO_SIZE = 4096  # distinct cases (rows) whose plans :func:`plan` keeps
_memo: OrderedDict = OrderedDict()


def clear_memo():
    """Forget the plans :func:`plan` keeps."""
    _memo.clear()


def plan(start, target, base, bounds: Bounds, nominal, d, turn=None, compiled=True) -> Plan:
    """Plan the transitions from offsets ``start`` to ``target`` ``(E, N, 2)`` for formations
    whose frame moves at ``base (E, N, 2)`` [m/s] (``(V, 0)``) and turns at ``turn (E,)``
    [rad/s] (None: a straight path): for each timing of :data:`PATTERNS` and
    :data:`BALANCED`, every robot's shortest feasible duration, taken as it is, synchronised
    to the group's longest, or staggered (:func:`stagger`); then the candidate chosen by
    clearance and total duration (module docstring).  Robots that do not move have duration 0
    and impose no bound.

    Each row is planned on its own (its plan does not depend on the other rows), so the plans
    of the last :data:`MEMO_SIZE` distinct rows are kept, keyed on the exact bytes of every
    input of the row, and a row seen before is not planned again (the same numbers).

    ``compiled``: run the compiled loops (``backends/numba/planner.py``, the same bits) where
    numba is installed; False: numpy only (the numpy backend's)."""
    start, target = np.asarray(start, float), np.asarray(target, float)
    base = np.asarray(base, float)
    E, N = start.shape[:2]
    scalars = (bounds.max_heading, bounds.max_torque, bounds.clearance, bounds.min_clearance)
    if any(np.ndim(x) for x in scalars):  # per-row clearances: rows would depend on others
        return _plan(start, target, base, bounds, nominal, d, turn, compiled)
    row = [start, target, np.broadcast_to(base, (E, N, 2))]
    row += [np.broadcast_to(np.asarray(f, float), (E, N))
            for f in (bounds.v_min, bounds.v_max, bounds.max_turn_rate)]
    if turn is not None:
        row.append(np.broadcast_to(np.asarray(turn, float), (E,))[:, None])
    common = b"".join(np.asarray(x, float).tobytes() for x in (
        *scalars, d, -1.0 if turn is None else 1.0, N, *nominal))
    keys = [common + b"".join(np.ascontiguousarray(a[e]).tobytes() for a in row)
            for e in range(E)]
    found = {k: _memo[k] for k in keys if k in _memo}
    for k in found:
        _memo.move_to_end(k)
    new = list({k: e for e, k in enumerate(keys) if k not in found}.values())  # each once
    if new:
        sub = np.array(new)
        fields = list(bounds)
        for q in (0, 1, 3):  # v_min, v_max, max_turn_rate: the rows' own
            fields[q] = np.broadcast_to(np.asarray(fields[q], float), (E, N))[sub]
        part = _plan(start[sub], target[sub], np.broadcast_to(base, (E, N, 2))[sub],
                     Bounds(*fields), nominal, d,
                     None if turn is None else np.broadcast_to(turn, (E,))[sub], compiled)
        for q, e in enumerate(new):
            found[keys[e]] = _memo[keys[e]] = tuple(np.array(a[q]) for a in part)
        while len(_memo) > MEMO_SIZE:
            _memo.popitem(last=False)
    if not E:
        return _plan(start, target, base, bounds, nominal, d, turn, compiled)
    rows = [found[k] for k in keys]
    return Plan(*(np.stack([r[q] for r in rows]) for q in range(4)))


def _plan(start, target, base, bounds: Bounds, nominal, d, turn=None, compiled=True) -> Plan:
    """:func:`plan` without the memo."""
    E, N = start.shape[:2]
    speed = np.sqrt((base ** 2).sum(-1))  # (E, N)
    windows = _pattern_windows(start, target, speed, bounds)  # (P, E, N, 2, 2)
    P = len(windows)
    moves = np.abs(target - start).max(-1) > 0.0  # (E, N)
    # each robot's shortest feasible duration: bisection on the duration grid (every bound is
    # monotone in the duration: all rates shrink as it grows); each distinct robot and timing
    # once (the same move in several patterns or environments), the duration-free parts of the
    # references computed once
    m = np.flatnonzero(moves.ravel())  # the moving robots
    M = len(m)
    own = np.zeros((P, E * N))
    if M:
        def robots(a, shape=()):  # (E, N) + shape -> (M, size)
            a = np.broadcast_to(np.asarray(a, float), (E, N) + shape)
            return a.reshape(E * N, -1)[m]
        turns = np.zeros(E) if turn is None else np.asarray(turn, float)
        inputs = [robots(start, (2,)), robots(target, (2,)), robots(base, (2,)),
                  robots(bounds.v_min), robots(bounds.v_max), robots(bounds.max_turn_rate),
                  robots(turns[:, None])]
        timing = windows.reshape(P, E * N, 4)[:, m]  # (P, M, 4)
        columns = np.concatenate([np.broadcast_to(x, (P,) + x.shape) for x in inputs]
                                 + [timing], -1).reshape(P * M, -1)
        rows = np.ascontiguousarray(columns).view(np.dtype((np.void, 8 * columns.shape[1])))
        _, first, which = np.unique(rows.ravel(), return_index=True,
                                    return_inverse=True)  # the same bits: the same column
        col = [x[first % M][:, None] for x in inputs]  # (U, 1, size): a row of one robot each
        per = Bounds(col[3][..., 0], col[4][..., 0], bounds.max_heading, col[5][..., 0],
                     bounds.max_torque, bounds.clearance, bounds.min_clearance)
        rigid, rates = _curve_of_moves(col[0], col[1], timing.reshape(P * M, 1, 2, 2)[first],
                                       col[2], None if turn is None else col[6][:, 0, 0],
                                       compiled)
        frame = np.arctan2(rigid[..., 1], rigid[..., 0])  # (G, U, 1)
        lo = np.full((len(first), 1), -1)  # infeasible (or below the grid)
        hi = np.full((len(first), 1), len(DURATIONS) - 1)  # feasible, or the longest duration
        while (hi - lo > 1).any():
            mid = (lo + hi) // 2
            ok = _feasible(rigid, frame, rates, DURATIONS[np.maximum(mid, 0)], per, nominal,
                           compiled)
            search = hi - lo > 1
            hi = np.where(search & ok, mid, hi)
            lo = np.where(search & ~ok, mid, lo)
        own[:, m] = DURATIONS[hi[which.ravel(), 0]].reshape(P, M)
    own = own.reshape(P, E, N)
    synced = np.where(moves, own.max(-1, keepdims=True), 0.0)
    # each pattern with the robots' starts staggered (prioritised planning in time)
    clearance = float(np.min(bounds.clearance))
    e = np.repeat(np.arange(E)[None], P, 0).ravel()
    delay = stagger(start[e], target[e], windows.reshape(P * E, N, 2, 2),
                          own.reshape(P * E, N), np.broadcast_to(base, (E, N, 2))[e], d,
                          clearance, None if turn is None else np.asarray(turn, float)[e],
                          compiled=compiled)
    delay = delay.reshape(P, E, N)
    staggered = np.where(moves, own + delay, 0.0)
    lag = np.where(moves, delay / np.maximum(staggered, 1e-12), 0.0)[..., None, None]
    scale = np.where(moves, own / np.maximum(staggered, 1e-12), 1.0)[..., None, None]
    duration = np.concatenate([own, synced, staggered])  # (3P, E, N)
    windows = np.concatenate([windows, windows, lag + scale * windows])
    total = duration.max(-1)  # (3P, E)
    chosen = _choose(start, target, windows, duration, total, np.broadcast_to(base, (E, N, 2)),
                     bounds, d, turn, compiled)
    if chosen is not None:
        best, separation = chosen
        e = np.arange(E)
        return Plan(duration[best, e], windows[best, e], separation, best)
    # every robot on one time grid over the longest duration
    t = GRID[:, None, None, None] * total[..., None]
    frac = np.where(duration > 0.0, t / np.maximum(duration, 1e-9), 1.0)
    points, c0 = _reference_points(start, target, windows, duration, base, d,
                                   np.minimum(frac, 1.0), turn)
    separation = _separation(points, c0)  # (3P, E)
    e = np.arange(E)
    best = _best(separation, total, bounds.clearance, bounds.min_clearance)
    return Plan(duration[best, e], windows[best, e], separation[best, e], best)


def _curve_of_moves(start, target, windows, base, turn, compiled=True):
    """:func:`_curve`'s ``rigid`` and rates ``(G, U, 1, 2)`` over :data:`GRID` for ``U`` moves
    (``start, target, base (U, 1, 2)``, ``windows (U, 1, 2, 2)``, ``turn (U,)`` or None),
    compiled (``reform_kernels.curve``, the same bits) where the loops apply."""
    U = len(start)
    turns = np.zeros(U) if turn is None else np.asarray(turn, dtype=float)
    arrays = [np.ascontiguousarray(a, dtype=float).reshape(U, -1)
              for a in (start, target, windows, base)]
    if not compiled or _kernels is None or not all(
            np.isfinite(a).all() for a in (*arrays, turns)):
        _, rigid, rates = _curve(start, target, windows, GRID[:, None, None], base, turn)
        return rigid, rates
    out = [np.empty((len(GRID), U, 1, 2)) for _ in range(4)]
    _kernels.run(_kernels.curve, U, *arrays, np.ascontiguousarray(turns), turn is not None,
                 GRID, *out)
    return out[0], tuple(out[1:])


def _best(separation, total, clearance, min_clearance):
    """The candidates chosen ``(E,)``: the clear ones (``separation >= clearance``) by total
    duration; then those that keep ``min_clearance``, by duration; otherwise by separation
    (then duration)."""
    clear = separation >= clearance
    near = separation >= min_clearance
    score = np.where(clear, total, np.where(near, 1e4 + total,
                                            1e6 - separation * 1e3 + total * 1e-3))
    return np.argmin(score, 0)


def _coarse_first(samples):
    """The indices ``0 .. samples - 1`` coarse to fine (every 32nd, then the 16th between,
    ...): the order the compiled loops visit a time grid in, so that a close approach is met
    early (the least distance is the same in any order)."""
    order, seen = [], set()
    for stride in (32, 16, 8, 4, 2, 1):
        for g in range(0, samples, stride):
            if g not in seen:
                seen.add(g)
                order.append(g)
    return np.array(order, dtype=np.int64)


def _choose(start, target, windows, duration, total, base, bounds, d, turn, compiled=True):
    """The compiled form of :func:`_plan`'s choice (:mod:`.backends.numba.planner`): the
    chosen candidates ``(E,)`` and their separations, the same numbers as :func:`_best` of
    every candidate's :func:`_separation`, or None where the loops do not apply (non-finite
    inputs)."""
    C, E = total.shape
    turns = np.zeros(E) if turn is None else np.asarray(turn, dtype=float)
    arrays = [np.ascontiguousarray(a, dtype=float) for a in (start, target, windows, duration,
                                                              total, base, turns)]
    if not compiled or _kernels is None or not all(np.isfinite(a).all() for a in arrays):
        return None
    clearance = np.broadcast_to(np.asarray(bounds.clearance, dtype=float), (E,))
    least = np.broadcast_to(np.asarray(bounds.min_clearance, dtype=float), (E,))
    best, separation = np.zeros(E, dtype=np.int64), np.full((C, E), np.nan)
    *arrays, turns = arrays
    _kernels.run(_kernels.choose, E, *arrays, turns, turn is not None, float(d), GRID,
                 np.array(SEGMENT), _coarse_first(len(GRID)), np.ascontiguousarray(clearance),
                 np.ascontiguousarray(least), best, separation)
    rest = np.flatnonzero(best < 0)  # every candidate's separation computed: as numpy chooses
    if len(rest):
        best[rest] = _best(separation[:, rest], total[:, rest], clearance[rest], least[rest])
    return best, separation[best, np.arange(E)]


# the compiled loops (backends/numba/planner.py), set by use_compiled_loops; None: numpy only
_kernels = None


def use_compiled_loops(loops) -> None:
    """Plan with the compiled loops ``loops`` (the module ``backends/numba/planner.py``, which
    the numba backend hands in when numba is installed; None: numpy only) wherever ``compiled``
    is not False.  The planner does not import them itself: they import it."""
    global _kernels
    _kernels = loops
