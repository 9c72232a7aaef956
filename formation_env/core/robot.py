"""Differential-drive robot: the paper's Euler-Lagrange model (eqs 1-16), reduced and integrated.

Every function is pure and batched over leading dimensions; a robot's state is the row
``[x, y, theta, v, omega]`` where ``(x, y)`` is the reference point ``P``, a distance ``d``
*ahead of the axle* (model-notes section 1), ``theta`` the heading, ``v`` the forward speed of
the axle midpoint and ``omega`` the turn rate.

Errata applied (numbers from ``model-notes.md``): n = 3 generalised coordinates (1), the
velocity vector is ``[v, omega]`` (3), the Coriolis vector has a ``+`` sign (5), the reduced
model is ``Mbar dv/dt + Vbar v + Fbar + taubar_d = Bbar tau`` (6).  The paper's literal model
(inertia about the reference point, ``-`` Coriolis sign) is kept as the ``paper`` variant; with
the paper's numbers its ``Mbar[1, 1] = I - m d^2 = -1.4`` is non-physical (erratum 4).

Friction (not in the paper; docs/model-notes.md, section 3a): viscous plus Coulomb at each wheel
contact, the Coulomb sign smoothed as ``x / sqrt(x^2 + eps^2)`` (:func:`smooth_sign`), which
replaced ``tanh(x / eps)`` so that the compiled step gives the numpy backend's bits.

The reduced model's formulas are per-element functions (``ops.elementwise``): the numpy backend
calls them on arrays, the numba kernels on one robot at a time.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env.core.ops import clip, cos, elementwise, mod, sin, sqrt

STATE_DIM = 5  # x, y, theta, v, omega
COULOMB_SMOOTHING = 1e-2  # m/s: the speed scale of the smoothed Coulomb sign (smooth_sign)
_SMOOTHING2 = COULOMB_SMOOTHING * COULOMB_SMOOTHING


class Plant(NamedTuple):
    """Reduced-model coefficients, each broadcastable to the robots' leading shape ``(..., N)``.

    ``mbar_v``/``mbar_w`` are the diagonal of ``Mbar = S^T M S`` (eq 14), ``coriolis`` the
    coefficient ``c`` of ``Vbar v = [c omega^2, 0]`` (``c = (s - 1) m d`` with Coriolis sign
    ``s``: zero for the corrected model), ``viscous``/``coulomb`` the per-wheel friction
    coefficients [N s/m] and [N].
    """

    mbar_v: np.ndarray
    mbar_w: np.ndarray
    coriolis: np.ndarray
    wheel_radius: np.ndarray
    half_axle: np.ndarray
    d: np.ndarray
    viscous: np.ndarray | float = 0.0
    coulomb: np.ndarray | float = 0.0


def reduced_inertia(mass, inertia, d, inertia_about="com"):
    """Diagonal of ``Mbar = S^T M S = diag(m, I_P - m d^2)`` (eq 14, erratum 6).

    ``inertia_about='com'`` reads ``inertia`` as ``I_c`` about the centre of mass at the axle
    midpoint, so ``I_P = I_c + m d^2`` (the corrected default); ``'reference_point'`` reads it
    as ``I_P`` about ``(x, y)``, the paper's literal reading.
    """
    mass = np.asarray(mass, dtype=float)
    inertia = np.asarray(inertia, dtype=float)
    if inertia_about == "com":
        return mass, inertia
    if inertia_about == "reference_point":
        return mass, inertia - mass * np.asarray(d, dtype=float) ** 2
    raise ValueError(f"inertia_about: expected 'com' or 'reference_point', got {inertia_about!r}")


def coriolis_coefficient(mass, d, coriolis_sign):
    """``c`` in ``Vbar v = S^T (M dS/dt v + C dq/dt) = [c omega^2, 0]``, ``c = (s - 1) m d``.

    With the corrected sign ``s = +1`` (erratum 5) the reduced Coriolis term vanishes; the
    paper's ``s = -1`` leaves ``-2 m d omega^2``, a spurious power source.
    """
    return (np.asarray(coriolis_sign, dtype=float) - 1.0) * np.asarray(mass) * np.asarray(d)


def make_plant(mass, inertia, wheel_radius, half_axle, d, inertia_about="com", coriolis_sign=1.0,
               viscous=0.0, coulomb=0.0) -> Plant:
    """Build the reduced-model coefficients from physical parameters."""
    mbar_v, mbar_w = reduced_inertia(mass, inertia, d, inertia_about)
    return Plant(
        mbar_v=mbar_v,
        mbar_w=mbar_w,
        coriolis=coriolis_coefficient(mass, d, coriolis_sign),
        wheel_radius=np.asarray(wheel_radius, dtype=float),
        half_axle=np.asarray(half_axle, dtype=float),
        d=np.asarray(d, dtype=float),
        viscous=np.asarray(viscous, dtype=float),
        coulomb=np.asarray(coulomb, dtype=float),
    )


# --- The full (unreduced) model, eqs (5), (8), (9), (11): for documentation and for tests -----


def constraint_matrix(theta, d):
    """``A(q) = [-sin theta, cos theta, -d]``, the left null space of ``S`` (eq 2)."""
    return np.stack([-np.sin(theta), np.cos(theta), -np.broadcast_to(d, np.shape(theta))], -1)


def kinematic_matrix(theta, d):
    """``S(q)`` of eq (5), shape ``(..., 3, 2)``."""
    c, s = np.cos(theta), np.sin(theta)
    one, zero = np.ones_like(c), np.zeros_like(c)
    return np.stack([np.stack([c, -d * s], -1), np.stack([s, d * c], -1),
                     np.stack([zero, one], -1)], -2)


def inertia_matrix(theta, mass, inertia_p, d):
    """``M(q)`` of eq (8); ``inertia_p`` is the inertia about the reference point ``(x, y)``."""
    c, s = np.cos(theta), np.sin(theta)
    m = np.broadcast_to(mass, np.shape(theta))
    zero = np.zeros_like(c)
    return np.stack([np.stack([m, zero, m * d * s], -1),
                     np.stack([zero, m, -m * d * c], -1),
                     np.stack([m * d * s, -m * d * c, np.broadcast_to(inertia_p, c.shape)], -1)],
                    -2)


def coriolis_vector(theta, theta_dot, mass, d, coriolis_sign=1.0):
    """``C(q, dq) dq = s m d theta_dot^2 [cos theta, sin theta, 0]`` (eq 9, erratum 5: s=+1)."""
    k = coriolis_sign * mass * d * theta_dot**2
    return np.stack([k * np.cos(theta), k * np.sin(theta), np.zeros_like(k)], -1)


def input_matrix(theta, wheel_radius, half_axle):
    """``B(q)`` of eq (11), shape ``(..., 3, 2)``, torques ordered (right, left)."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.broadcast_to(half_axle, c.shape)
    return np.stack([np.stack([c, c], -1), np.stack([s, s], -1), np.stack([R, -R], -1)],
                    -2) / wheel_radius


# --- The reduced model, eqs (13)-(16) ------------------------------------------------------------
#
# Per-element formulas (ops.elementwise): the numpy backend calls them on whole arrays, the numba
# kernels compile them and call them per robot.


@elementwise
def point_velocity(c, s, v, w, d):
    """``dP/dt = v h + d w n`` (eq 7) from the heading's ``c = cos theta``, ``s = sin theta``."""
    dw = d * w
    return v * c - dw * s, v * s + dw * c


@elementwise
def body_centre(x, y, c, s, d):
    """The axle midpoint ``P0 = P - d (cos theta, sin theta)`` of a robot whose reference point
    ``P = (x, y)`` has heading ``(c, s)``: the body's centre, which does not slip."""
    return x - c * d, y - s * d


@elementwise
def generalized_wheel_force(f_right, f_left, half_axle):
    """Map wheel-contact forces [N] to the reduced coordinates: ``[f_r + f_l, R (f_r - f_l)]``."""
    return f_right + f_left, half_axle * (f_right - f_left)


@elementwise
def wheel_speeds(v, w, half_axle):
    """Ground speeds of the right and left wheels."""
    return v + half_axle * w, v - half_axle * w


@elementwise
def smooth_sign(x):
    """``x / sqrt(x^2 + eps^2)``, ``eps = COULOMB_SMOOTHING``: the sign of a wheel speed, smooth
    for RK4, with slope ``1 / eps`` at zero (as ``tanh(x / eps)``, on elementary operations so
    both backends give the same bits; model-notes "Friction")."""
    return x / sqrt(x * x + _SMOOTHING2)


@elementwise
def friction_force(v, w, viscous, coulomb, half_axle):
    """``Fbar(v)``: viscous plus smoothed Coulomb friction at each wheel contact, reduced."""
    vr, vl = wheel_speeds(v, w, half_axle)
    fr = viscous * vr + coulomb * smooth_sign(vr)
    fl = viscous * vl + coulomb * smooth_sign(vl)
    return generalized_wheel_force(fr, fl, half_axle)


@elementwise
def wheel_force(t_right, t_left, wheel_radius, half_axle):
    """``Bbar tau = [(tau_r + tau_l) / r, R (tau_r - tau_l) / r]`` (eq 16)."""
    return (t_right + t_left) / wheel_radius, half_axle * (t_right - t_left) / wheel_radius


def torque_force(torque, plant: Plant):
    """:func:`wheel_force` of wheel torques ``(..., 2)``."""
    return wheel_force(torque[..., 0], torque[..., 1], plant.wheel_radius, plant.half_axle)


@elementwise
def disturbance(bias, amplitude, frequency, phase, t):
    """The wheel disturbance torque ``tau_d(t) = bias + A sin(2 pi f t + phase)`` [N m]."""
    return bias + amplitude * sin(2.0 * np.pi * frequency * t + phase)


@elementwise
def applied_torque(torque, limit, bias, amplitude, frequency, phase, t, disturbed):
    """A wheel torque as the plant applies it: saturated at ``limit``, plus the
    :func:`disturbance` if ``disturbed``."""
    saturated = clip(torque, -limit, limit)
    if disturbed:  # (one name per value: numba's SSA check warns on a reassigned one here)
        return saturated + disturbance(bias, amplitude, frequency, phase, t)
    return saturated


@elementwise
def accelerations(v, w, force_v, force_w, mbar_v, mbar_w, coriolis, viscous, coulomb, half_axle,
                  coriolis_on, friction_on):
    """``dv/dt = Mbar^-1 (Bbar tau - Vbar v - Fbar)`` (eq 14, erratum 6) from ``force = Bbar tau``.

    ``coriolis_on``/``friction_on`` may be ``False`` when those coefficients are all zero: the
    terms are then skipped, which changes no bit of a finite result.
    """
    if coriolis_on:
        force_v = force_v - coriolis * w * w
    if friction_on:
        fv, fw = friction_force(v, w, viscous, coulomb, half_axle)
        force_v = force_v - fv
        force_w = force_w - fw
    return force_v / mbar_v, force_w / mbar_w


def acceleration(v, w, force, plant: Plant, coriolis_on: bool = True, friction_on: bool = True):
    """:func:`accelerations` of a :class:`Plant`, ``force = (force_v, force_w)``."""
    p = plant
    return accelerations(v, w, force[0], force[1], p.mbar_v, p.mbar_w, p.coriolis, p.viscous,
                         p.coulomb, p.half_axle, coriolis_on, friction_on)


def derivative(state, torque, plant: Plant, friction_on: bool = True):
    """Time derivative of ``[x, y, theta, v, omega]`` under wheel torques ``(..., 2)``.

    ``Mbar dv/dt + Vbar v + Fbar = Bbar tau`` with ``Bbar = [[1, 1], [R, -R]] / r`` (eqs 14-16);
    the disturbance ``taubar_d`` enters through ``torque`` (it is a wheel torque too).
    """
    theta, v, w = state[..., 2], state[..., 3], state[..., 4]
    xdot, ydot = point_velocity(cos(theta), sin(theta), v, w, plant.d)
    dv, dw = acceleration(v, w, torque_force(torque, plant), plant, True, friction_on)
    return np.stack(np.broadcast_arrays(xdot, ydot, w, dv, dw), -1)


@elementwise(inline=False)
def _stage(c, s, v, w, accel_v, accel_w, plant):
    """An RK4 stage's derivative ``(dx, dy, dtheta, dv, domega)`` at heading ``(c, s)``;
    ``accel_v, accel_w``: the acceleration when it does not depend on the state; ``plant``:
    the rest of :func:`rk4_substep`'s arguments."""
    force_v, force_w, mbar_v, mbar_w, coriolis, viscous, coulomb, half_axle, d, coriolis_on, \
        friction_on = plant
    dx, dy = point_velocity(c, s, v, w, d)
    dv, dw = (accelerations(v, w, force_v, force_w, mbar_v, mbar_w, coriolis, viscous, coulomb,
                            half_axle, coriolis_on, friction_on)
              if coriolis_on or friction_on else (accel_v, accel_w))
    return dx, dy, w, dv, dw


@elementwise
def rk4_substep(x, y, th, v, w, c, s, force_v, force_w, mbar_v, mbar_w, coriolis, viscous,
                coulomb, half_axle, d, h, coriolis_on, friction_on):
    """One classical RK4 step of length ``h`` of ``(x, y, theta, v, omega)`` (heading not
    wrapped), the force ``Bbar tau`` held; ``(c, s)``: the cosine and sine of ``th`` (the
    numba backend remembers them from the step before)."""
    # without the Coriolis and friction terms the acceleration is the same at every stage
    a_v, a_w = accelerations(v, w, force_v, force_w, mbar_v, mbar_w, coriolis, viscous, coulomb,
                             half_axle, False, False)
    p = (force_v, force_w, mbar_v, mbar_w, coriolis, viscous, coulomb, half_axle, d, coriolis_on,
         friction_on)
    k1 = _stage(c, s, v, w, a_v, a_w, p)
    t2 = th + 0.5 * h * k1[2]
    k2 = _stage(cos(t2), sin(t2), v + 0.5 * h * k1[3], w + 0.5 * h * k1[4], a_v, a_w, p)
    t3 = th + 0.5 * h * k2[2]
    k3 = _stage(cos(t3), sin(t3), v + 0.5 * h * k2[3], w + 0.5 * h * k2[4], a_v, a_w, p)
    t4 = th + h * k3[2]
    k4 = _stage(cos(t4), sin(t4), v + h * k3[3], w + h * k3[4], a_v, a_w, p)
    return (x + (h / 6.0) * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            y + (h / 6.0) * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            th + (h / 6.0) * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]),
            v + (h / 6.0) * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]),
            w + (h / 6.0) * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4]))


def _any(a) -> bool:
    return bool(a.any()) if isinstance(a, np.ndarray) else bool(a)


@elementwise
def wrap_angle(angle):
    """Wrap to (-pi, pi]."""
    return np.pi - mod(np.pi - angle, 2.0 * np.pi)


def rk4_step(state, torque, plant: Plant, dt: float, substeps: int = 1, *,
             friction_on: bool | None = None, coriolis_on: bool | None = None):
    """Advance ``state`` by ``dt`` with ``substeps`` :func:`rk4_substep`, torque held constant.

    Heading is wrapped to (-pi, pi] once at the end.  Returns a new array.  ``friction_on`` and
    ``coriolis_on`` say whether ``plant`` has any friction or reduced Coriolis coefficient
    (found out when ``None``; a caller that knows saves the look).
    """
    if friction_on is None:
        friction_on = _any(plant.viscous) or _any(plant.coulomb)
    if coriolis_on is None:
        coriolis_on = _any(plant.coriolis)
    state, torque = np.asarray(state, dtype=float), np.asarray(torque, dtype=float)
    p = plant
    lead = np.broadcast_shapes(state.shape[:-1], torque.shape[:-1], *(
        np.shape(a) for a in (p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb, p.d)))
    force_v, force_w = torque_force(torque, plant)
    x, y, th, v, w = (state[..., k] for k in range(STATE_DIM))
    h = dt / substeps
    for _ in range(substeps):
        x, y, th, v, w = rk4_substep(x, y, th, v, w, cos(th), sin(th), force_v, force_w,
                                     p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb,
                                     p.half_axle, p.d, h, coriolis_on, friction_on)
    out = np.empty(lead + (STATE_DIM,))
    out[..., 0], out[..., 1], out[..., 2], out[..., 3], out[..., 4] = x, y, wrap_angle(th), v, w
    return out


def axle_midpoint(state, d):
    """``P0 = (x, y) - d (cos theta, sin theta)``: the body's centre, which does not slip."""
    theta = state[..., 2]
    return np.stack(body_centre(state[..., 0], state[..., 1], cos(theta), sin(theta),
                                np.asarray(d)), -1)
