"""Planned re-formation: each robot's slot offset moves from its old slot to its new one along a
trajectory that a nonholonomic robot riding with the formation can follow, and no two robots
come close while it does (``control.reform = "planned"``).

Method (time-parameterised polynomial transitions in the formation frame, with staggered axes):

* Each robot's offset moves separately along the formation's x axis (longitudinal) and y axis
  (lateral), each axis along the rest-to-rest *minimum-snap* polynomial
  ``s(sigma) = 35 sigma^4 - 84 sigma^5 + 70 sigma^6 - 20 sigma^7`` over its own time window.
  The septic is the polynomial of least integrated squared snap between rests (the basis of
  Mellinger and Kumar, "Minimum snap trajectory generation and control for quadrotors",
  ICRA 2011); its first three derivatives vanish at both ends, so the offset is C3 and the
  reference point (whose acceleration needs the offset's third derivative, eqs 23-26) is
  continuous in position, velocity and acceleration at the switch and at the end.
* Which axis moves first is the *staggering* of the formation-reconfiguration literature
  (lateral-first and longitudinal-first moves, as in the lane-change manoeuvres of vehicle
  platoons, and sequenced moves as in prioritised planning, Erdmann and Lozano-Perez,
  "On multiple moving objects", Algorithmica 1987): a handful of candidate timings
  (:data:`PATTERNS`) is tried for all robots at once.
* Each candidate is time-scaled: the smallest duration ``T`` (on a geometric grid) for which the
  planned reference of every robot keeps, at every instant, its forward speed in
  ``[v_min, v_max]``, its heading within ``max_heading`` of the formation's, its turn rate below
  ``max_turn_rate`` and its feed-forward wheel torques (eq 19 applied to the reference's
  ``dv_r/dt, dw_r/dt``) within ``torque_share * torque_limit`` (:func:`bounds_from_model`).
* The candidate whose reference points and bodies stay at least ``clearance`` apart with the
  shortest ``T`` wins; if none does, the one with the largest separation.

The formation frame is taken as translating at the formation's speed (the path's curvature is
ignored while planning, and bounded by lowering each slot's base speed by ``|w_path| |o_y|``).
Pure batched functions; the simulation (``sim.py``) keeps the plan (``duration``, ``windows``)
and evaluates :func:`planned_offsets` every step, which is what the numpy and numba backends
both consume (``Simulation.slot_offsets``).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env import control, formation
from formation_env.ops import clip, elementwise, select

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


MAX_HEADING = np.radians(42.0)  # rad, the plans' heading limit against the formation's


def bounds_from_model(speed, model, slot_speed=None, torque_share=0.3, min_speed_ratio=0.2,
                      max_speed_ratio=1.8, max_heading=MAX_HEADING,
                      clearance_margin=0.7) -> Bounds:
    """Bounds for formations cruising at ``speed`` [m/s] (a number or one per environment,
    ``(E,)``) with robot ``model`` (``scenario.Model``).

    * speeds: at least ``0.2 * slot_speed`` (each slot's own cruise, ``(E, N)``, slower than
      ``speed`` on the inside of a turn; ``speed`` by default) and at most ``1.8 * speed``
      (inside the targets ``>= 0`` and ``<= 2 speed``, leaving room for the tracking
      transient); heading within 42 degrees of the formation (target 45);
    * turn rate: both wheels keep rolling forward at the slowest speed, ``|w| <= v_max / R``
      (``R`` the half axle), a kinematic bound of the model;
    * feed-forward torque: ``torque_share`` of the torque limit per wheel (eq 19 of the
      reference's accelerations), so that the feedback and the safety filter keep the rest;
    * clearance: the body diameter ``2 body_radius`` plus ``clearance_margin`` (1.8 m for the
      paper's robots: the barrier filter's 1.6 m between the points 0.2 m ahead of the axles,
      :func:`formation_env.safety.barrier_from_model`, plus 0.2 m so that it need not act).
    """
    speed = np.asarray(speed, dtype=float)[..., None]  # per environment, against (..., N)
    slot_speed = speed if slot_speed is None else np.asarray(slot_speed, dtype=float)
    return Bounds(v_min=min_speed_ratio * slot_speed, v_max=max_speed_ratio * speed,
                  max_heading=float(max_heading),
                  max_turn_rate=max_speed_ratio * speed / model.half_axle,
                  max_torque=torque_share * model.torque_limit,
                  clearance=2.0 * model.body_radius + clearance_margin)


@elementwise
def minimum_snap(sigma):
    """``s = 35 sigma^4 - 84 sigma^5 + 70 sigma^6 - 20 sigma^7`` on [0, 1] (rest to rest, the
    least integrated squared fourth derivative) and its first three derivatives in ``sigma``;
    ``s', s'', s'''`` are zero at both ends, so ``s`` is C3 across them."""
    x = clip(sigma, 0.0, 1.0)
    y = 1.0 - x
    x2, x3 = x * x, x * x * x
    s = x2 * x2 * (35.0 - 84.0 * x + 70.0 * x2 - 20.0 * x3)
    s1 = 140.0 * x3 * y * y * y
    s2 = 420.0 * x2 * y * y * (1.0 - 2.0 * x)
    s3 = 840.0 * x * y * (1.0 - 5.0 * x + 5.0 * x2)
    return s, s1, s2, s3


@elementwise
def minimum_snap_integral(x):
    """``int_0^x s`` of :func:`minimum_snap`: ``7 x^5 - 14 x^6 + 10 x^7 - 5/2 x^8``."""
    x = clip(x, 0.0, 1.0)
    x2 = x * x
    return x2 * x2 * x * (7.0 - 14.0 * x + 10.0 * x2 - 2.5 * x2 * x)


RAMP = 0.25  # fraction of a move spent speeding up (and as much slowing down)


@elementwise
def smooth_trapezoid(sigma, ramp=RAMP):
    """Rest-to-rest progress ``s(sigma)`` on [0, 1] whose rate is a smooth trapezoid: it rises
    along the minimum-snap curve over ``[0, ramp]``, holds ``1 / (1 - ramp)`` and falls back
    over ``[1 - ramp, 1]`` (a double-S profile, Biagiotti and Melchiorri, "Trajectory Planning
    for Automatic Machines and Robots", Springer 2008, ch. 3).  Returns ``s`` and three
    derivatives in ``sigma``; all three vanish at both ends and ``s`` is C3.  Its peak rate is
    ``1 / (1 - ramp)`` (1.33 at the default), against 2.19 for :func:`minimum_snap` alone, so
    the same speed bound allows a move 1.6 times faster."""
    x = clip(sigma, 0.0, 1.0)
    c = 1.0 / (1.0 - ramp)
    late = x > 0.5  # by symmetry s(x) = 1 - s(1 - x): evaluate the first half
    y = select(late, 1.0 - x, x)
    r = np.minimum(y / ramp, 1.0)
    ramping = y < ramp
    S, S1, S2, _ = minimum_snap(r)
    s = c * select(ramping, ramp * minimum_snap_integral(r), 0.5 * ramp + (y - ramp))
    s1 = c * select(ramping, S, 1.0)
    s2 = c * select(ramping, S1 / ramp, 0.0)
    s3 = c * select(ramping, S2 / (ramp * ramp), 0.0)
    sign = select(late, -1.0, 1.0)
    return select(late, 1.0 - s, s), s1, sign * s2, s3


def axis_profile(tau, windows):
    """The per-axis progress ``s`` and its derivatives in ``tau`` (the fraction of the plan's
    duration) for ``windows (..., N, 2, 2)`` = ``[axis, (begin, end)]``, each axis along
    :func:`smooth_trapezoid` over its window; ``tau`` broadcasts against ``(..., N, 2)``."""
    begin, end = windows[..., 0], windows[..., 1]
    width = np.where(end > begin, end - begin, 1.0)  # unset windows (no plan): any width
    s, s1, s2, s3 = smooth_trapezoid((tau - begin) / width)
    return s, s1 / width, s2 / (width * width), s3 / (width * width * width)


def planned_offsets(start, target, elapsed, duration, windows):
    """Slot offsets ``(..., N, 2)`` and their first three time derivatives, ``elapsed (...,)``
    seconds into plans of each robot's ``duration (..., N)`` from ``start`` to ``target``.
    After its plan (or with ``duration = 0``) a robot's offset is exactly its ``target`` and
    its rates zero.  Per robot and axis: :func:`planned_axis`."""
    elapsed = np.asarray(elapsed)[..., None]
    safe = np.where((elapsed < duration) & (duration > 0.0), duration, 1.0)
    return planned_axis(start, target, elapsed[..., None], duration[..., None], windows[..., 0],
                        windows[..., 1], duration_cubed(safe)[..., None])


def duration_cubed(duration):
    """``duration**3`` as numpy's power gives it (not ``d * d * d``): the compiled evaluation of
    :func:`planned_axis` takes it from here, computed on arrays before its loop."""
    return np.asarray(duration) ** 3


@elementwise(inline=False)  # called twice per robot and axis: compiled once
def planned_axis(start, target, elapsed, duration, begin, end, cubed):
    """One robot's offset along one axis and its first three time derivatives, ``elapsed``
    seconds into its plan of ``duration`` (``cubed``: :func:`duration_cubed` of it) from
    ``start`` to ``target``, that axis moving over the window ``(begin, end)`` (fractions of
    ``duration``) along :func:`smooth_trapezoid`; ``target`` and zero rates outside the plan.
    Per element (``ops.elementwise``): :func:`planned_offsets` calls it on arrays, the compiled
    segment loop (``segment_kernels``) on one robot and axis."""
    moving = (elapsed < duration) & (duration > 0.0)
    safe = select(moving, duration, 1.0)
    tau = select(moving, elapsed / safe, 1.0)
    width = select(end > begin, end - begin, 1.0)  # unset windows (no plan): any width
    s, s1, s2, s3 = smooth_trapezoid((tau - begin) / width, RAMP)
    gap = target - start
    return (select(moving, start + s * gap, target),
            select(moving, s1 / width * gap / safe, 0.0),
            select(moving, s2 / (width * width) * gap / (safe * safe), 0.0),
            select(moving, s3 / (width * width * width) * gap / cubed, 0.0))


def _pattern_windows(start, target):
    """Windows ``(P, E, N, 2, 2)`` of every candidate pattern for plans ``(E, N, 2)``."""
    back = (target[..., 0] - start[..., 0]) < 0.0  # (E, N)
    return np.where(back[None, ..., None, None], _PATTERN_WINDOWS[:, None, None, 0],
                    _PATTERN_WINDOWS[:, None, None, 1])


def reference_profile(start, target, windows, T, base, d, tau):
    """The planned references in the formation frame (translating at ``base`` velocity
    ``(..., N, 2)``) for windows ``(..., N, 2, 2)`` and durations ``T (..., N)``, at fractions
    ``tau (G, ..., N)`` of each robot's duration: the :class:`formation.References` of
    :func:`formation.unicycle_reference` and the axle-midpoint curve ``c0``, with a leading
    ``G`` axis.  Offsets are relative to the moving frame."""
    Tn = np.maximum(T, 1e-9)[..., None]
    s, s1, s2, s3 = axis_profile(tau[..., None], windows)
    gap = target - start
    c0 = start + s * gap
    c1 = base + s1 * gap / Tn
    c2, c3 = s2 * gap / Tn**2, s3 * gap / Tn**3
    return formation.unicycle_reference(c0, c1, c2, c3, d), c0


def _feasible(refs, base, bounds: Bounds, nominal):
    """Whether references ``(G, ..., N)`` keep every bound at every grid instant: ``(..., N)``."""
    v, w, dv, dw = (refs.rates[..., k] for k in range(4))
    frame = np.arctan2(base[..., 1], base[..., 0])
    heading = np.abs(np.angle(np.exp(1j * (refs.pose[..., 2] - frame))))
    torque = control.feedback_linearizing_torque(dv, dw, w, nominal)
    ok = ((v >= bounds.v_min) & (v <= bounds.v_max) & (heading <= bounds.max_heading)
          & (np.abs(w) <= bounds.max_turn_rate)
          & (np.abs(torque).max(-1) <= bounds.max_torque))
    return ok.all(0)


def _separation(refs, c0):
    """Least distance over ``(G, ..., N)`` between any two robots' points on the segment from
    the axle midpoint (``c0``) to the reference point (at 0, 1/4, ..., 1 of the way): the
    reference points, the bodies' centres and the points the barrier filter keeps apart."""
    n = c0.shape[-2]
    i, j = np.triu_indices(n, 1)
    if len(i) == 0:
        return np.full(c0.shape[1:-2], np.inf)
    ahead = refs.pose[..., :2] - c0
    dist = [np.sqrt(((p[..., i, :] - p[..., j, :]) ** 2).sum(-1)).min(-1).min(0)
            for p in (c0 + f * ahead for f in (0.0, 0.25, 0.5, 0.75, 1.0))]
    return np.minimum.reduce(dist)


class Plan(NamedTuple):
    """Planned transitions of ``E`` environments: each robot's ``duration (E, N)`` [s] (0: it
    stays) and ``windows (E, N, 2, 2)``, the least planned ``separation (E,)`` [m] and the
    chosen candidate ``pattern (E,)``: an index into :data:`PATTERNS`, plus ``len(PATTERNS)``
    where every robot takes the group's longest duration (synchronised) instead of its own."""

    duration: np.ndarray
    windows: np.ndarray
    separation: np.ndarray
    pattern: np.ndarray


GRID = np.linspace(0.0, 1.0, 97)
DURATIONS = 0.5 * 1.06 ** np.arange(90)  # s, candidate durations: 0.5 .. about 95


def plan(start, target, base, bounds: Bounds, nominal, d) -> Plan:
    """Plan the transitions from offsets ``start`` to ``target`` ``(E, N, 2)`` for formations
    whose slots move at ``base (E, N, 2)`` [m/s] in the formation frame (``(V, 0)`` on a
    straight path): for each candidate of :data:`PATTERNS`, every robot's shortest feasible
    duration, taken as it is or synchronised to the group's longest; then the candidate chosen
    by clearance and total duration (module docstring).  Robots that do not move have
    duration 0 and impose no bound."""
    start, target = np.asarray(start, float), np.asarray(target, float)
    E, N = start.shape[:2]
    windows = _pattern_windows(start, target)  # (P, E, N, 2, 2)
    P = len(windows)
    moves = np.abs(target - start).max(-1) > 0.0  # (E, N)
    # each robot's shortest feasible duration: bisection on the duration grid (every bound is
    # monotone in the duration: all rates shrink as it grows)
    lo = np.full((P, E, N), -1)  # infeasible (or below the grid)
    hi = np.full((P, E, N), len(DURATIONS) - 1)  # feasible, or the longest duration
    tau = GRID[:, None, None, None]
    while (hi - lo > 1).any():
        mid = (lo + hi) // 2
        refs, _ = reference_profile(start, target, windows, DURATIONS[np.maximum(mid, 0)], base,
                                    d, tau)
        ok = _feasible(refs, base, bounds, nominal)  # (P, E, N)
        search = hi - lo > 1
        hi = np.where(search & ok, mid, hi)
        lo = np.where(search & ~ok, mid, lo)
    own = np.where(moves, DURATIONS[hi], 0.0)
    synced = np.where(moves, own.max(-1, keepdims=True), 0.0)
    duration = np.concatenate([own, synced])  # (2P, E, N)
    windows = np.concatenate([windows, windows])
    total = duration.max(-1)  # (2P, E)
    # every robot on one time grid over the longest duration
    t = GRID[:, None, None, None] * total[..., None]
    frac = np.where(duration > 0.0, t / np.maximum(duration, 1e-9), 1.0)
    refs, c0 = reference_profile(start, target, windows, duration, base, d,
                                 np.minimum(frac, 1.0))
    separation = _separation(refs, c0)  # (2P, E)
    clear = separation >= bounds.clearance
    # clear plans by total duration; otherwise by separation (then duration)
    score = np.where(clear, total, 1e6 - separation * 1e3 + total * 1e-3)
    best = np.argmin(score, 0)
    e = np.arange(E)
    return Plan(duration[best, e], windows[best, e], separation[best, e], best)
