"""The paper's controller: backstepping (21-22) into feedback linearization (19), with the
repulsive potential (28-35) for collision avoidance.

Pure batched functions of arrays.  The whole control law is written in each robot's body frame,
so the simulation's built-in controller and :class:`formation_env.ReferencePolicy` (which sees
only body-frame observations) run the very same code.

Errata applied (``model-notes.md``): the reference is kinematically consistent (8), the
repulsive force is ``K_a (L - R) (P_i - P_j) / R`` (13, 14) and enters as a velocity
correction of ``(x, y)`` mapped through ``S_xy^-1`` (15).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env.core import spec
from formation_env.core.ops import elementwise, select, sequential_sum, sqrt
from formation_env.core.robot import Plant

COINCIDENT = 1e-9  # m: closer than this, two reference points count as one (no direction)


class Gains(NamedTuple):
    """Gains: ``k = (k1, k2, k3)`` of (22), ``K = diag(K1, K2)`` of (21), and ``K_a`` [1/s]
    and ``L`` [m] of the potential (30).  The defaults live in ``scenario.Control``."""

    k: tuple[float, float, float]
    K: tuple[float, float]
    repulsion_gain: float
    repulsion_range: float


@elementwise
def to_body(c, s, x, y):
    """``R(theta)^T (x, y)``: a world-frame vector in the body frame of heading ``(c, s)``."""
    return c * x + s * y, c * y - s * x


def tracking_error(q, q_ref, heading=None):
    """``e = R(theta)^T (q_r - q)`` (eq 22): ``(e1, e2, e3)``, each ``(...,)``.

    ``e3`` is not wrapped: only its sine and cosine are used (erratum 16).  ``heading``:
    ``(cos, sin)`` of ``q``'s ``theta`` when already at hand (saves the trigonometry)."""
    c, s = (np.cos(q[..., 2]), np.sin(q[..., 2])) if heading is None else heading
    e1, e2 = to_body(c, s, q_ref[..., 0] - q[..., 0], q_ref[..., 1] - q[..., 1])
    return e1, e2, q_ref[..., 2] - q[..., 2]


@elementwise
def heading_error(c, s, c_r, s_r):
    """``(sin e3, cos e3)`` of the heading error ``e3 = theta_r - theta`` (eq 22) from the
    ``(cos, sin)`` of both headings, by the angle-difference identities (no trigonometry)."""
    return s_r * c - c_r * s, c_r * c + s_r * s


def backstepping(e1, e2, s3, c3, v, w, ref, d, k):
    """Velocity command ``v_c`` (eq 22) and its exact time derivative.

    ``ref = (v_r, omega_r, dv_r/dt, domega_r/dt)``; ``(v, w)`` are the robot's measured velocities.
    The derivative uses the error dynamics of the point ``d`` ahead of the axle (model-notes
    section 1), so no finite differences are needed.
    """
    return backstepping_terms(e1, e2, s3, c3, v, w, *ref, d, *k)


@elementwise
def backstepping_terms(e1, e2, s3, c3, v, w, vr, wr, vr_dot, wr_dot, d, k1, k2, k3):
    """:func:`backstepping` per element: ``(v_c, w_c, dv_c/dt, dw_c/dt)`` (eq 22)."""
    vc = vr * c3 + k1 * e1
    wc = wr + k2 * vr * e2 + k3 * vr * s3
    e1_dot = w * e2 - v + vr * c3 - d * wr * s3
    e2_dot = -w * e1 + vr * s3 + d * (wr * c3 - w)
    e3_dot = wr - w
    vc_dot = vr_dot * c3 - vr * s3 * e3_dot + k1 * e1_dot
    wc_dot = wr_dot + k2 * (vr_dot * e2 + vr * e2_dot) + k3 * (vr_dot * s3 + vr * c3 * e3_dot)
    return vc, wc, vc_dot, wc_dot


def repulsion(delta, delta_dot, mask, gain, reach):
    """Repulsive force on robot ``i`` and its time derivative, summed over neighbours.

    ``delta[..., j, :] = P_i - P_j`` and ``delta_dot`` its rate, in any one frame that does not
    rotate (the caller rotates them into ``i``'s body frame *after* differencing); ``mask`` marks
    real neighbours.  ``F = sum_j K_a (L - R_ij) (P_i - P_j) / R_ij`` for ``R_ij < L``: the
    corrected eq (34), ``-dV/dP_i`` of the potential (30).  Coincident points (``R < 1e-9``) have
    no direction: they push along ``-x`` of the frame given, with zero rate.
    """
    fx, fy, rx, ry, stuck = (np.where(mask, t, 0.0) for t in repulsion_terms(
        delta[..., 0], delta[..., 1], delta_dot[..., 0], delta_dot[..., 1], gain, reach))
    # over neighbours, in order (the kernels add in the same order)
    force = np.stack([sequential_sum(fx) - sequential_sum(stuck), sequential_sum(fy)], -1)
    return force, np.stack([sequential_sum(rx), sequential_sum(ry)], -1)


@elementwise
def repulsion_terms(dx, dy, ddx, ddy, gain, reach):
    """One neighbour's part of :func:`repulsion` (eqs 28-34), ``delta = (dx, dy)`` and its rate:
    ``(F_x, F_y, dF_x/dt, dF_y/dt, stuck)``, ``stuck`` the push along ``-x`` of a coincident
    neighbour."""
    dist = sqrt(dx * dx + dy * dy)
    active, apart = dist < reach, dist > COINCIDENT
    near = active & apart
    safe = select(apart, dist, 1.0)
    scale = select(near, gain * (reach / safe - 1.0), 0.0)
    radial_rate = (dx * ddx + dy * ddy) / safe
    rate_coef = select(near, gain * reach * radial_rate / (safe * safe), 0.0)
    stuck = select(active & (dist <= COINCIDENT), gain * reach, 0.0)
    return scale * dx, scale * dy, scale * ddx - rate_coef * dx, scale * ddy - rate_coef * dy, stuck


def rotating_frame_rate(force_b, force_rate_rotated, w):
    """``d/dt (R^T F) = R^T dF/dt - w J R^T F``: the rate of a body-frame vector."""
    fx, fy = force_b[..., 0], force_b[..., 1]
    return np.stack([force_rate_rotated[..., 0] + w * fy, force_rate_rotated[..., 1] - w * fx], -1)


def acceleration_command(vc, wc, vc_dot, wc_dot, v, w, force_b, force_b_rate, d, K):
    """``u = dv_c/dt + d(Dv_c)/dt + K (v_c + Dv_c - v)`` (eq 35, erratum 15).

    ``Dv_c = S_xy^-1 F_rep``; in the body frame ``S_xy^-1`` is ``diag(1, 1/d)``, so
    ``Dv_c = (F_bx, F_by / d)`` and its rate is the same map of the body-frame rate of ``F``.
    """
    return acceleration_terms(vc, wc, vc_dot, wc_dot, v, w, force_b[..., 0], force_b[..., 1],
                              force_b_rate[..., 0], force_b_rate[..., 1], d, K[0], K[1])


@elementwise
def acceleration_terms(vc, wc, vc_dot, wc_dot, v, w, fx, fy, fx_rate, fy_rate, d, K1, K2):
    """:func:`acceleration_command` per element, from the body-frame force ``(fx, fy)`` and
    its body-frame rate: ``(u_v, u_w)`` (eq 35)."""
    u_v = vc_dot + fx_rate + K1 * (vc + fx - v)
    u_w = wc_dot + fy_rate / d + K2 * (wc + fy / d - w)
    return u_v, u_w


def feedback_linearizing_torque(u_v, u_w, w, nominal: Plant):
    """``tau = Bbar^-1 (Mbar u + Vbar v)`` (eq 19, as corrected in model-notes section 1).

    With ``Bbar = [[1, 1], [R, -R]] / r``:
    ``tau_{r,l} = r/2 (Mbar_11 u_v + c w^2) +- r/(2R) Mbar_22 u_w``.  Returns ``(..., 2)``.
    """
    n = nominal
    return np.stack(wheel_torques(u_v, u_w, w, n.mbar_v, n.mbar_w, n.coriolis, n.wheel_radius,
                                  n.half_axle), -1)


@elementwise
def wheel_torques(u_v, u_w, w, mbar_v, mbar_w, coriolis, wheel_radius, half_axle):
    """:func:`feedback_linearizing_torque` per element: ``(tau_right, tau_left)`` (eq 19)."""
    f_v = mbar_v * u_v + coriolis * w * w
    f_w = mbar_w * u_w
    half_r = 0.5 * wheel_radius
    turn = f_w / half_axle
    return half_r * (f_v + turn), half_r * (f_v - turn)


def reference_torque(e1, e2, s3, c3, v, w, ref, delta_b, delta_b_dot, mask, gains: Gains,
                     nominal: Plant):
    """The paper's full controller, in body-frame quantities: wheel torques ``(..., 2)``.

    ``delta_b[..., j, :] = R_i^T (P_i - P_j)`` and ``delta_b_dot = R_i^T (dP_i/dt - dP_j/dt)``.
    """
    d = nominal.d
    vc, wc, vc_dot, wc_dot = backstepping(e1, e2, s3, c3, v, w, ref, d, gains.k)
    force_b, rate_rotated = repulsion(delta_b, delta_b_dot, mask, gains.repulsion_gain,
                                      gains.repulsion_range)
    force_b_rate = rotating_frame_rate(force_b, rate_rotated, w)
    u_v, u_w = acceleration_command(vc, wc, vc_dot, wc_dot, v, w, force_b, force_b_rate, d,
                                    gains.K)
    return feedback_linearizing_torque(u_v, u_w, w, nominal)


def controller_from_observation(obs, num_robots: int, num_tasks: int, gains: Gains,
                                nominal: Plant):
    """The paper's controller acting on observations alone: wheel torques ``(..., 2)`` [N m].

    Neighbour rows hold ``R_i^T (P_j - P_i)`` and its world rate rotated, so ``P_i - P_j`` is
    their negation.
    """
    obs = np.asarray(obs, dtype=float)
    col = spec.OWN_COLUMN
    v, w, e1, e2, s3, c3 = (obs[..., col[k]] for k in ("v", "omega", "e1", "e2", "sin_e3",
                                                          "cos_e3"))
    ref = tuple(np.moveaxis(obs[..., spec.REFERENCE_RATES], -1, 0))
    blocks = spec.ObservationLayout(num_robots, num_tasks).neighbours_of(obs)
    rel_pos, rel_vel = blocks[..., spec.RELATIVE_POSITION], blocks[..., spec.RELATIVE_VELOCITY]
    mask = np.ones(rel_pos.shape[:-1], dtype=bool)
    return reference_torque(e1, e2, s3, c3, v, w, ref, -rel_pos, -rel_vel, mask, gains, nominal)
