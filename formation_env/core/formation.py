"""Leader path, formation shapes and the local-to-global references (eqs 23-26).

The formation is a frame that moves along the leader path: its origin is the leader's axle
midpoint ``p(t)`` and its x-axis the path tangent ``theta_r``.  Robot ``i`` holds a slot at offset
``o_i`` in that frame (eq 23: ``P_global = R(theta_ref) P_loc + P_ref``), so its axle midpoint
must follow ``p(t) + R(theta_r) o_i(t)``.  Every robot's reference is the *unicycle* that drives
along its own slot curve, with the reference point ``d`` ahead; this makes each reference
kinematically consistent, ``dq_r/dt = S(theta_r) v_r`` (erratum 8), and its heading, speeds and
their rates come analytically from the curve's derivatives.  Eq (24)'s heading from position
differences and eq (26)'s velocity recovery are replaced by this exact construction (errata 9, 10).

Paths are callables of time returning ``(p, p', p'', p''', p'''')``, each ``(..., 2)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env.core.ops import elementwise, select, sqrt

SHAPES = ("line_abreast", "column", "wedge", "diamond", "custom")
MIN_SPEED = 1e-6  # m/s: floor for the curve speed when reading a heading off it
_MIN_SPEED2 = MIN_SPEED**2


def _cross(a, b):
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a, b):
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


_J = np.array([-1.0, 1.0])


def _perp(vec):
    """``J vec = (-y, x)``: rotate by +90 degrees."""
    return vec[..., ::-1] * _J


def _rotate(c, s, vec):
    """``R(theta) vec = (c x - s y, c y + s x)`` from ``c, s`` broadcast against ``vec[..., 0]``
    (per coordinate: faster than ``(..., 2)`` arithmetic for large batches)."""
    x, y = vec[..., 0], vec[..., 1]
    rx = c * x - s * y
    out = np.empty(rx.shape + (2,))
    out[..., 0] = rx
    out[..., 1] = c * y + s * x
    return out


def rotated(theta, vec):
    """``R(theta) vec`` for planar vectors, ``theta`` broadcast against ``vec[..., 0]``."""
    theta = np.asarray(theta)
    return _rotate(np.cos(theta), np.sin(theta), vec)


@elementwise
def unit_tangent(vx, vy):
    """``(cos, sin)`` of the heading of the velocity ``(vx, vy)``, i.e. ``vel / |vel|`` without
    trigonometry; ``(1, 0)`` where ``vel = 0``, as ``arctan2(0, 0) = 0``."""
    norm = sqrt(vx * vx + vy * vy)
    moving = norm > 0.0
    safe = select(moving, norm, 1.0)
    return select(moving, vx / safe, 1.0), vy / safe


# --- Paths ---------------------------------------------------------------------------------------


class LinePath:
    """Straight line from ``start`` at ``heading`` and constant ``speed``.

    ``straight = True`` tells :func:`path_frame` and :func:`slot_curve` that the path moves at
    constant velocity (``p'' = p''' = 0``, no turning), so those terms need not be computed (a
    path without the attribute is treated as curved).
    """

    straight = True

    def __init__(self, start, heading, speed, length):
        self.start = np.asarray(start, dtype=float)
        self.direction = np.array([np.cos(heading), np.sin(heading)])
        self.speed = float(speed)
        self.duration = float(length) / self.speed

    def __call__(self, t):
        t = np.asarray(t, dtype=float)[..., None]
        zero = np.zeros(t.shape[:-1] + (2,))
        vel = np.broadcast_to(self.speed * self.direction, zero.shape)
        return self.start + t * vel, vel.copy(), zero, zero.copy(), zero.copy()


class CirclePath:
    """Circle about ``centre`` of ``radius``, from angle ``phase``, counter-clockwise if
    ``speed > 0``, for ``turns`` revolutions."""

    def __init__(self, centre, radius, speed, phase=0.0, turns=1.0):
        self.centre = np.asarray(centre, dtype=float)
        self.radius = float(radius)
        self.rate = float(speed) / self.radius
        self.phase = float(phase)
        self.duration = 2.0 * np.pi * float(turns) / abs(self.rate)

    def __call__(self, t):
        phi = self.phase + self.rate * np.asarray(t, dtype=float)
        radial = np.stack([np.cos(phi), np.sin(phi)], -1)
        tangent = _perp(radial)
        r, a = self.radius, self.rate
        return (self.centre + r * radial, r * a * tangent, -r * a**2 * radial,
                -r * a**3 * tangent, r * a**4 * radial)


class LemniscatePath:
    """Lemniscate of Gerono ``p = centre + R(rotation) a (sin phi, sin phi cos phi)``,
    ``phi = rate t``; its speed never vanishes."""

    def __init__(self, centre, size, rate, rotation=0.0, loops=1.0):
        self.centre = np.asarray(centre, dtype=float)
        self.size = float(size)
        self.rate = float(rate)
        self.rotation = float(rotation)
        self.duration = 2.0 * np.pi * float(loops) / abs(self.rate)

    def __call__(self, t):
        phi = self.rate * np.asarray(t, dtype=float)
        a, w = self.size, self.rate
        s1, c1, s2, c2 = np.sin(phi), np.cos(phi), np.sin(2 * phi), np.cos(2 * phi)
        # x = a sin(phi), y = a/2 sin(2 phi): derivatives in phi, times rate^k
        derivs = [
            (s1, 0.5 * s2), (c1, c2), (-s1, -2 * s2), (-c1, -4 * c2), (s1, 8 * s2)
        ]
        out = []
        for k, (x, y) in enumerate(derivs):
            vec = rotated(self.rotation, a * w**k * np.stack([x, y], -1))
            out.append(vec + self.centre if k == 0 else vec)
        return tuple(out)


class WaypointPath:
    """Quintic spline (C4) through ``points``, timed by chord length at ``speed``, starting and
    ending along the first and last segments with zero acceleration."""

    def __init__(self, points, speed):
        from scipy.interpolate import make_interp_spline

        pts = np.asarray(points, dtype=float)
        chords = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        knots = np.concatenate([[0.0], np.cumsum(chords)]) / float(speed)
        v0 = (pts[1] - pts[0]) / chords[0] * speed
        v1 = (pts[-1] - pts[-2]) / chords[-1] * speed
        zero = np.zeros(2)
        self.spline = make_interp_spline(knots, pts, k=5,
                                         bc_type=([(1, v0), (2, zero)], [(1, v1), (2, zero)]))
        self.derivs = [self.spline.derivative(k) for k in range(1, 5)]
        self.duration = float(knots[-1])

    def __call__(self, t):
        t = np.clip(np.asarray(t, dtype=float), 0.0, self.duration)
        return (self.spline(t),) + tuple(f(t) for f in self.derivs)


# --- Slot offsets and their blending -------------------------------------------------------------


def shape_offsets(shape: str, n: int, spacing=(1.5, 2.0), offsets=None) -> np.ndarray:
    """Offsets ``(n, 2)`` of the slots in the formation frame; slot 0 is the leader at (0, 0).

    ``spacing = (longitudinal, lateral)`` in metres.  Followers alternate left (+y) and right.
    """
    sx, sy = spacing
    k = np.arange(1, n)
    rank = (k + 1) // 2
    side = np.where(k % 2 == 1, 1.0, -1.0)
    if shape == "line_abreast":
        follow = np.stack([0.0 * k, side * rank * sy], -1)
    elif shape == "column":
        follow = np.stack([-k * sx, 0.0 * k], -1)
    elif shape == "wedge":
        follow = np.stack([-rank * sx, side * rank * sy], -1)
    elif shape == "diamond":
        # A chain of diamonds behind the leader: rows of two (left, right) and of one (centre).
        row = np.array([1, 1, 2] * n)[: n - 1] + 2 * ((k - 1) // 3)
        lateral = np.array([1.0, -1.0, 0.0] * n)[: n - 1] * sy
        follow = np.stack([-row * sx, lateral], -1)
    elif shape == "custom":
        out = np.asarray(offsets, dtype=float)
        if out.shape != (n, 2):
            raise ValueError(f"offsets: expected {n} pairs [x, y], got shape {out.shape}")
        return out
    else:
        raise ValueError(f"shape: expected one of {SHAPES}, got {shape!r}")
    return np.concatenate([np.zeros((1, 2)), follow.reshape(-1, 2)])


def smoothstep(tau):
    """Quintic blend ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` on [0, 1] and its first three
    derivatives in ``tau``; ``s`` is C2 across both ends."""
    tau = np.clip(tau, 0.0, 1.0)
    inside = (tau > 0.0) & (tau < 1.0)
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    s1 = np.where(inside, 30 * tau**2 * (1 - tau) ** 2, 0.0)
    s2 = np.where(inside, 60 * tau * (1 - tau) * (1 - 2 * tau), 0.0)
    s3 = np.where(inside, 60 * (1 - 6 * tau + 6 * tau**2), 0.0)
    return s, s1, s2, s3


def blended_offsets(start, target, elapsed, duration):
    """Slot offsets moving from ``start`` to ``target`` over ``duration`` seconds after a switch,
    with their first three time derivatives; ``duration = 0`` jumps at once (the paper): the
    offsets are then ``target`` itself (not a copy; read them, do not write), and the rates
    ``None``: exactly zero, so :func:`slot_curve` can skip them.  Per element:
    :func:`blend_offset` of :func:`blend_profile`."""
    if (duration <= 0.0) if isinstance(duration, float) else np.all(duration <= 0.0):
        return target, None, None, None
    s, r1, r2, r3 = (a[..., None, None] for a in blend_profile(elapsed, duration))
    return blend_offset(start, target, s, r1, r2, r3)


def blend_profile(elapsed, duration):
    """The blend's progress ``s`` (:func:`smoothstep` of ``elapsed / duration``) and its time
    derivatives ``s' / T, s'' / T^2, s''' / T^3`` per environment, as numpy computes them (its
    power is not a product of factors): the compiled segment loop tabulates them from here."""
    safe = np.where(duration > 0.0, duration, 1.0)
    tau = np.where(duration > 0.0, elapsed / safe, 1.0)
    s, s1, s2, s3 = smoothstep(tau)
    return s, s1 / safe, s2 / safe**2, s3 / safe**3


@elementwise
def blend_offset(start, target, s, r1, r2, r3):
    """One offset of the blend from ``start`` to ``target`` and its three time derivatives at
    the profile ``(s, r1, r2, r3)`` of :func:`blend_profile`."""
    gap = target - start
    return start + s * gap, r1 * gap, r2 * gap, r3 * gap


# --- References ----------------------------------------------------------------------------------


def turn_rates(p1, p2, p3, p4):
    """Turn rate ``w`` of a curve's tangent and its first two time derivatives, from the
    curve's derivatives ``p', .., p''''``."""
    speed2 = np.maximum(_dot(p1, p1), MIN_SPEED**2)
    x, x1, x2 = _cross(p1, p2), _cross(p1, p3), _cross(p2, p3) + _cross(p1, p4)
    q1, q2 = 2 * _dot(p1, p2), 2 * (_dot(p2, p2) + _dot(p1, p3))
    w = x / speed2
    w1 = x1 / speed2 - x * q1 / speed2**2
    w2 = x2 / speed2 - 2 * x1 * q1 / speed2**2 - x * q2 / speed2**2 + 2 * x * q1**2 / speed2**3
    return w, w1, w2


class PathFrame(NamedTuple):
    """The formation frame at times ``t`` (shape ``(B,)``): the leader path's derivatives
    ``p = (p, p', p'', p''')``, each ``(B, 2)``; its unit tangent ``cos, sin`` (the frame's
    x-axis, eq 23) and turn rate with two derivatives ``w, w1, w2``, each ``(B,)``, or ``None``
    on a straight path (exactly zero)."""

    p: tuple
    cos: np.ndarray
    sin: np.ndarray
    w: np.ndarray | None
    w1: np.ndarray | None
    w2: np.ndarray | None

    def packed(self) -> np.ndarray:
        """The frame as one array ``(B, 10)``, or ``(B, 13)`` on a curved path: columns
        ``p, p', p'', p''', cos, sin[, w, w1, w2]`` (so a table of frames is indexed at once)."""
        cols = [*self.p, self.cos[..., None], self.sin[..., None]]
        if self.w is not None:
            cols += [self.w[..., None], self.w1[..., None], self.w2[..., None]]
        return np.concatenate(cols, -1)

    @staticmethod
    def unpacked(rows) -> PathFrame:
        """The inverse of :meth:`packed` (views into ``rows``)."""
        p = tuple(rows[..., 2 * k:2 * k + 2] for k in range(4))
        curved = rows.shape[-1] > 10
        rates = (rows[..., 10], rows[..., 11], rows[..., 12]) if curved else (None,) * 3
        return PathFrame(p, rows[..., 8], rows[..., 9], *rates)


def path_frame(path, t) -> PathFrame:
    """Evaluate the leader ``path`` at times ``t``: its derivatives and heading (eq 23's frame).

    A path with ``straight = True`` (:class:`LinePath`) has no turn rates to compute."""
    derivs = path(t)
    cos, sin = unit_tangent(derivs[1][..., 0], derivs[1][..., 1])
    rates = (None,) * 3 if getattr(path, "straight", False) else turn_rates(*derivs[1:])
    return PathFrame(tuple(derivs[:4]), cos, sin, *rates)


@elementwise
def slot_point(px, py, c, s, ox, oy):
    """The slot's axle-midpoint target ``p + R(theta_r) o`` (eq 23), ``R = [[c, -s], [s, c]]``."""
    return px + (c * ox - s * oy), py + (c * oy + s * ox)


@elementwise
def slot_rates(p1x, p1y, p2x, p2y, p3x, p3y, c, s, w, w1, w2, ox, oy, o1x, o1y, o2x, o2y, o3x,
               o3y):
    """Derivatives 1..3 of the slot curve ``p(t) + R(theta_r) o(t)`` (eq 23): ``(x1, y1, x2,
    y2, x3, y3)``, from the path's first three derivatives ``p1..p3``, the frame's ``c, s`` and
    turn rate ``w`` with its rates ``w1, w2``, and the offset ``o`` with its rates ``o1..o3``.

    With ``R' = w R J`` and ``J^2 = -1`` (``J o = (-o_y, o_x)``): ``(Ro)' = R(wJo + o')``,
    ``(Ro)'' = R(-w^2 o + 2wJo' + w'Jo + o'')``,
    ``(Ro)''' = R(-w^3 Jo - 3w^2 o' - 3ww'o + 3wJo'' + 3w'Jo' + w''Jo + o''')``.
    """
    jx, jy, j1x, j1y, j2x, j2y = -oy, ox, -o1y, o1x, -o2y, o2x  # J o, J o', J o''
    ww, www = w * w, w * w * w
    l1x, l1y = w * jx + o1x, w * jy + o1y
    l2x = -ww * ox + 2 * w * j1x + w1 * jx + o2x
    l2y = -ww * oy + 2 * w * j1y + w1 * jy + o2y
    l3x = -www * jx - 3 * ww * o1x - 3 * w * w1 * ox + 3 * w * j2x + 3 * w1 * j1x + w2 * jx + o3x
    l3y = -www * jy - 3 * ww * o1y - 3 * w * w1 * oy + 3 * w * j2y + 3 * w1 * j1y + w2 * jy + o3y
    x1, y1 = slot_point(p1x, p1y, c, s, l1x, l1y)
    x2, y2 = slot_point(p2x, p2y, c, s, l2x, l2y)
    x3, y3 = slot_point(p3x, p3y, c, s, l3x, l3y)
    return x1, y1, x2, y2, x3, y3


def slot_curve(frame: PathFrame, offsets):
    """Derivatives 0..3 of every slot's axle-midpoint curve (eq 23: :func:`slot_point`,
    :func:`slot_rates`), each ``(B, N, 2)``.

    ``frame`` is the path's :class:`PathFrame` at ``(B,)`` times; ``offsets = (o, o', o'', o''')``
    ``(B, N, 2)``, the rates ``None`` for fixed slots.  On a straight path (constant velocity)
    with fixed slots, a rigid motion, every term but ``o`` vanishes: the curve moves at the
    path's velocity ``p'``, shaped ``(B, 1, 2)`` to broadcast over the robots, and its higher
    rates are ``None`` (zero).
    """
    p0, p1, p2, p3 = (p[..., None, :] for p in frame.p)
    c, s = frame.cos[..., None], frame.sin[..., None]
    o, o1, o2, o3 = offsets
    c0 = _pair(slot_point(p0[..., 0], p0[..., 1], c, s, o[..., 0], o[..., 1]))
    if frame.w is None and o1 is None:
        return c0, p1, None, None
    zero = np.zeros_like(o)
    o1, o2, o3 = (zero if a is None else a for a in (o1, o2, o3))
    w, w1, w2 = ((np.zeros_like(frame.cos) if a is None else a)[..., None]
                 for a in (frame.w, frame.w1, frame.w2))
    r = slot_rates(p1[..., 0], p1[..., 1], p2[..., 0], p2[..., 1], p3[..., 0], p3[..., 1], c, s,
                   w, w1, w2, o[..., 0], o[..., 1], o1[..., 0], o1[..., 1], o2[..., 0],
                   o2[..., 1], o3[..., 0], o3[..., 1])
    return c0, _pair(r[0:2]), _pair(r[2:4]), _pair(r[4:6])


def _pair(xy):
    """Components ``(x, y)`` as one array ``(..., 2)``."""
    x, y = np.broadcast_arrays(*xy)
    out = np.empty(x.shape + (2,))
    out[..., 0], out[..., 1] = x, y
    return out


class References(NamedTuple):
    """Every robot's reference at one instant: ``pose (..., N, 3)`` of its reference point,
    ``rates (..., N, 4) = (v_r, w_r, dv_r/dt, dw_r/dt)``, and ``cos, sin`` of ``theta_r``
    (broadcastable to ``(..., N)``), so that users need no trigonometry."""

    pose: np.ndarray
    rates: np.ndarray
    cos: np.ndarray
    sin: np.ndarray


@elementwise
def reference_speed(x1, y1):
    """``v_r = |c'|`` of a curve with derivative ``c' = (x1, y1)``, floored at ``MIN_SPEED``."""
    return sqrt(np.maximum(x1 * x1 + y1 * y1, _MIN_SPEED2))


@elementwise
def reference_rates(x1, y1, x2, y2, x3, y3):
    """``(v_r, w_r, dv_r/dt, dw_r/dt)`` of the unicycle driving along a curve with derivatives
    ``c' = (x1, y1)``, ``c''`` and ``c'''`` (eqs 24-26 as corrected, erratum 8)."""
    speed2 = np.maximum(x1 * x1 + y1 * y1, _MIN_SPEED2)
    speed = sqrt(speed2)
    cross12 = x1 * y2 - y1 * x2
    dot12 = x1 * x2 + y1 * y2
    return (speed, cross12 / speed2, dot12 / speed,
            (x1 * y3 - y1 * x3) / speed2 - 2 * cross12 * dot12 / (speed2 * speed2))


@elementwise
def reference_point(x0, y0, c, s, d):
    """The reference point ``d`` ahead of the axle midpoint ``(x0, y0)`` at heading ``(c, s)``."""
    return x0 + d * c, y0 + d * s


def unicycle_reference(c0, c1, c2, c3, d) -> References:
    """The reference a unicycle makes driving along a curve with its point ``d`` ahead.

    From the curve's derivatives ``c0..c3`` (axle midpoint; ``c1..c3`` may broadcast against
    ``c0``, and ``c2 = c3 = None`` means a constant velocity): pose ``(x_r, y_r, theta_r)`` of
    the reference point, ``(v_r, w_r)`` and ``(dv_r/dt, dw_r/dt)``.  By construction
    ``d(x_r, y_r)/dt = v_r h + d w_r n = S_xy(theta_r) (v_r, w_r)``.
    """
    shape = c0.shape[:-1]
    rates = np.zeros(shape + (4,))
    x1, y1 = c1[..., 0], c1[..., 1]
    if c2 is None:
        rates[..., 0] = reference_speed(x1, y1)
    else:
        for k, r in enumerate(reference_rates(x1, y1, c2[..., 0], c2[..., 1], c3[..., 0],
                                              c3[..., 1])):
            rates[..., k] = r
    cos, sin = unit_tangent(x1, y1)
    pose = np.empty(shape + (3,))
    pose[..., 0], pose[..., 1] = reference_point(c0[..., 0], c0[..., 1], cos, sin, d)
    pose[..., 2] = np.arctan2(y1, x1)
    return References(pose, rates, cos, sin)


def formation_references(path, t, offsets, d):
    """References for every robot at times ``t`` (``(B,)``) given slot ``offsets`` (tuple of
    four ``(B, N, 2)`` arrays, value and three rates; the rates may be ``None``).  Returns
    ``pose (B, N, 3)`` and ``ref (B, N, 4) = (v_r, w_r, dv_r/dt, dw_r/dt)``."""
    refs = unicycle_reference(*slot_curve(path_frame(path, t), offsets), d)
    return refs.pose, refs.rates
