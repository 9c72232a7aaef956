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
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

STATE_DIM = 5  # x, y, theta, v, omega
COULOMB_SMOOTHING = 1e-2  # m/s: Coulomb friction uses tanh(v / eps), smooth for RK4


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


def _point_velocity(c, s, v, w, d):
    """``dP/dt = v h + d w n`` (eq 7) from the heading's ``c = cos theta``, ``s = sin theta``."""
    dw = d * w
    return v * c - dw * s, v * s + dw * c


def generalized_wheel_force(f_right, f_left, half_axle):
    """Map wheel-contact forces [N] to the reduced coordinates: ``[f_r + f_l, R (f_r - f_l)]``."""
    return f_right + f_left, half_axle * (f_right - f_left)


def wheel_speeds(v, w, half_axle):
    """Ground speeds of the right and left wheels."""
    return v + half_axle * w, v - half_axle * w


def friction(v, w, plant: Plant):
    """``Fbar(v)``: viscous plus smoothed Coulomb friction at each wheel contact, reduced."""
    vr, vl = wheel_speeds(v, w, plant.half_axle)
    fr = plant.viscous * vr + plant.coulomb * np.tanh(vr / COULOMB_SMOOTHING)
    fl = plant.viscous * vl + plant.coulomb * np.tanh(vl / COULOMB_SMOOTHING)
    return generalized_wheel_force(fr, fl, plant.half_axle)


def torque_force(torque, plant: Plant):
    """``Bbar tau = [(tau_r + tau_l) / r, R (tau_r - tau_l) / r]`` (eq 16) for wheel torques
    ``(..., 2)``."""
    tr, tl = torque[..., 0], torque[..., 1]
    return (tr + tl) / plant.wheel_radius, plant.half_axle * (tr - tl) / plant.wheel_radius


def acceleration(v, w, force, plant: Plant, coriolis_on: bool = True, friction_on: bool = True):
    """``dv/dt = Mbar^-1 (Bbar tau - Vbar v - Fbar)`` (eq 14, erratum 6) from ``force = Bbar tau``.

    ``coriolis_on``/``friction_on`` may be ``False`` when those coefficients are all zero: the
    terms are then skipped, which changes no bit of the result.
    """
    force_v, force_w = force
    if coriolis_on:
        force_v = force_v - plant.coriolis * w * w
    if friction_on:
        fv, fw = friction(v, w, plant)
        force_v = force_v - fv
        force_w = force_w - fw
    return force_v / plant.mbar_v, force_w / plant.mbar_w


def derivative(state, torque, plant: Plant, friction_on: bool = True):
    """Time derivative of ``[x, y, theta, v, omega]`` under wheel torques ``(..., 2)``.

    ``Mbar dv/dt + Vbar v + Fbar = Bbar tau`` with ``Bbar = [[1, 1], [R, -R]] / r`` (eqs 14-16);
    the disturbance ``taubar_d`` enters through ``torque`` (it is a wheel torque too).
    """
    theta, v, w = state[..., 2], state[..., 3], state[..., 4]
    xdot, ydot = _point_velocity(np.cos(theta), np.sin(theta), v, w, plant.d)
    dv, dw = acceleration(v, w, torque_force(torque, plant), plant, True, friction_on)
    return np.stack(np.broadcast_arrays(xdot, ydot, w, dv, dw), -1)


def _rk4_derivative(z, accel, force, plant, coriolis_on, friction_on):
    """:func:`derivative` for :func:`rk4_step`: the same numbers with fewer array operations.

    Component-major: ``z = (theta, v, omega)`` rows ``(3, ...)`` (the derivative depends on
    nothing else); returns rows ``(5, ...)``.  ``force = Bbar tau`` is computed once per step,
    and ``accel`` ``(2, ...)`` is the acceleration when it does not depend on the state (no
    Coriolis term, no friction), else ``None``.
    """
    theta, v, w = z[0], z[1], z[2]
    out = np.empty((5,) + z.shape[1:])
    out[0], out[1] = _point_velocity(np.cos(theta), np.sin(theta), v, w, plant.d)  # eq 7
    out[2] = w
    if accel is None:
        out[3], out[4] = acceleration(v, w, force, plant, coriolis_on, friction_on)
    else:
        out[3:] = accel
    return out


def _any(a) -> bool:
    return bool(a.any()) if isinstance(a, np.ndarray) else bool(a)


def wrap_angle(angle):
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def rk4_step(state, torque, plant: Plant, dt: float, substeps: int = 1, *,
             friction_on: bool | None = None, coriolis_on: bool | None = None):
    """Advance ``state`` by ``dt`` with ``substeps`` classical RK4 steps, torque held constant.

    Heading is wrapped to (-pi, pi] once at the end.  Returns a new array.  ``friction_on`` and
    ``coriolis_on`` say whether ``plant`` has any friction or reduced Coriolis coefficient
    (found out when ``None``; a caller that knows saves the look).
    """
    if friction_on is None:
        friction_on = _any(plant.viscous) or _any(plant.coulomb)
    if coriolis_on is None:
        coriolis_on = _any(plant.coriolis)
    state, torque = np.asarray(state, dtype=float), np.asarray(torque, dtype=float)
    lead = state.shape[:-1]
    if torque.shape[:-1] != lead or np.shape(plant.mbar_v) not in ((), lead):
        fields = (torque[..., 0], plant.mbar_v, plant.mbar_w, plant.coriolis, plant.viscous,
                  plant.coulomb, plant.d)  # inputs may broadcast to a larger batch
        lead = np.broadcast_shapes(lead, *(np.shape(a) for a in fields))
        state = np.broadcast_to(state, lead + state.shape[-1:])
    force = torque_force(torque, plant)
    accel = None
    if not (coriolis_on or friction_on):  # then the acceleration is the same at every stage
        accel = np.empty((2,) + lead)
        accel[0], accel[1] = acceleration(None, None, force, plant, False, False)
    ndim = state.ndim
    y = state.transpose(ndim - 1, *range(ndim - 1)).copy()  # component-major rows (5, ...)
    h = dt / substeps
    args = (accel, force, plant, coriolis_on, friction_on)
    for _ in range(substeps):
        k1 = _rk4_derivative(y[2:], *args)
        k2 = _rk4_derivative(y[2:] + 0.5 * h * k1[2:], *args)
        k3 = _rk4_derivative(y[2:] + 0.5 * h * k2[2:], *args)
        k4 = _rk4_derivative(y[2:] + h * k3[2:], *args)
        y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    y[2] = wrap_angle(y[2])
    return np.ascontiguousarray(y.transpose(*range(1, ndim), 0))


def axle_midpoint(state, d):
    """``P0 = (x, y) - d (cos theta, sin theta)``: the body's centre, which does not slip."""
    theta = state[..., 2]
    return state[..., :2] - np.stack([np.cos(theta), np.sin(theta)], -1) * np.asarray(d)[..., None]


def point_velocity(state, d):
    """World velocity of the reference point ``(x, y)``, ``(..., 2)``."""
    theta = state[..., 2]
    return np.stack(_point_velocity(np.cos(theta), np.sin(theta), state[..., 3], state[..., 4],
                                    d), -1)
