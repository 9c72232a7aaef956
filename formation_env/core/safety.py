"""Control-barrier safety filter at the torque level (``control.safety = "cbf"`` and
:class:`formation_env.wrappers.SafetyFilterWrapper`).

The point kept apart.  Robot ``i``'s body is a disc of ``body_radius`` about its axle midpoint
``C_i``.  The point ``Q_i = C_i + l h_i`` a small ``lookahead`` ``l`` ahead of the axle is,
under the feedback linearisation of eq (19), an exact double integrator (model-notes section 1
with ``d`` replaced by ``l``):

    ``d^2 Q_i / dt^2 = (u_v - l w^2) h + (v w + l u_w) n``,  ``dv/dt = u_v``, ``dw/dt = u_w``,

a bijection between the acceleration ``a_i`` of ``Q_i`` and ``(u_v, u_w)`` for ``l > 0``, and by
eq (19) an affine map ``tau_i = M_i a_i + tau0_i`` to wheel torques.  Since ``|Q_i - C_i| = l``,
keeping ``|Q_i - Q_j| >= D_s = 2 body_radius + 2 l + margin`` keeps the bodies apart.  (The
paper's point ``P``, ``d = 0.8`` m ahead, would need ``D_s >= 2.7`` m, more than the formations'
own spacing; a small lookahead is the near-identity diffeomorphism of the Robotarium's
unicycle barrier certificates, Wilson et al., IEEE Control Systems 2020.)

The barrier.  For a pair with ``dp = Q_i - Q_j``, ``dv`` its rate, ``r = |dp|``,
``rdot = dp . dv / r`` and braking accelerations ``alpha`` each, the second-order barrier of
Wang, Ames and Egerstedt, "Safety barrier certificates for collisions-free multirobot systems",
IEEE T-RO 33(3) 2017, eq (9),

    ``h_ij = sqrt(2 (alpha_i + alpha_j) (r - D_s)) + rdot``,

is non-negative iff the pair can still stop before ``r = D_s`` by braking at ``alpha`` each.
Requiring ``dh/dt >= -gamma h^3`` (their eq (11)) gives one half-plane on the relative
acceleration, ``-dp . (a_i - a_j) <= b_ij`` with

    ``b_ij = gamma h^3 r + (alpha_i + alpha_j) rdot r / sqrt(2 (alpha_i + alpha_j) (r - D_s))
    + |dv|^2 - rdot^2``,

which each robot takes half of (their decentralised split, eq (18)): ``-dp . a_i <= b_ij / 2``.

The filter (their QP, eq (20), at the torque level).  Each robot solves

    ``min |a_i - a_nom_i|^2  s.t.  -dp_ij . a_i <= b_ij / 2`` for its ``K`` most critical
    neighbours (smallest ``h``), and ``|M_i a_i + tau0_i| <= torque_limit`` per wheel,

a 2-variable QP, solved exactly in closed form and batched over environments and robots by
enumerating its KKT candidates (the unconstrained point, the projections on each constraint
line, the vertices of each pair of lines) and keeping the nearest feasible one
(:func:`solve_qp_2d`).  When the torque limit leaves no point that keeps every pair's
constraint (robots squeezed from two sides, or already inside ``D_s``), the fallback relaxes all
of the robot's pair constraints by the least common margin that makes the QP feasible
(bisection), so it still moves as near to safety as the torque limit allows, and the case is
counted.  Batched numpy, with a compiled twin for the numba backend (``backends/numba/
barrier.py``, equal to 1e-9); the simulation and the wrapper only call :func:`filter_torque`.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env.core import control, robot
from formation_env.core.robot import Plant

SAFETY_MODES = ("potential", "cbf", "none")

try:
    from formation_env.backends.numba import barrier as _kernels
except ModuleNotFoundError as exc:  # numba is optional (the ``fast`` extra)
    if exc.name not in ("numba", "llvmlite"):
        raise
    _kernels = None


class Barrier(NamedTuple):
    """The barrier's parameters (:func:`barrier_from_model`)."""

    lookahead: float  # l [m]: the point Q = C + l h kept apart
    distance: float  # D_s [m]: least distance between two Q
    braking: float  # alpha [m/s^2]: the braking each robot is assumed to have
    gain: float  # gamma [1/(m^2 s)] of the class-K function gamma h^3
    neighbours: int  # K: the most critical neighbours each robot's QP takes
    max_speed: float  # m/s, |v| kept below by a first-order barrier
    max_turn_rate: float  # rad/s, |w| likewise
    limit_gain: float  # 1/s, gamma of those two barriers


def barrier_from_model(model, lookahead=0.1, margin=0.05, braking=2.0, gain=2.0,
                       neighbours=4, max_speed=2.0, max_turn_rate=2.0,
                       limit_gain=2.0) -> Barrier:
    """The barrier for robots of ``model`` (``scenario.Model``).

    ``D_s = 2 body_radius + 2 lookahead + margin`` (1.35 m for the paper's robots: bodies at
    least 1.15 m apart, 0.05 m more than touching).  ``braking = 2 m/s^2`` is about a half of
    the smallest acceleration of ``Q`` the 10 N m torque limit gives in every direction (the
    diamond ``|u_v| / 40 + |u_w| / 40 <= 1`` maps to ``|a_h| / 40 + |a_n| / 4 <= 1`` at
    ``lookahead = 0.1``: inscribed radius 3.98 m/s^2), so that the drift terms ``v w`` and
    ``l w^2`` and the feedback keep the rest; ``|v| <= 2 m/s`` (2.5 times the fastest cruise
    of the built-in scenarios) and ``|w| <= 2 rad/s`` bound those drift terms.  The small
    lookahead keeps ``D_s`` below the
    formations' spacing (down to 1.5 body diameters, 1.65 m) and the paper's 1.5 m crossing of
    the swapping robots outside the barrier's reach."""
    return Barrier(float(lookahead), 2.0 * model.body_radius + 2.0 * lookahead + margin,
                   float(braking), float(gain), int(neighbours), float(max_speed),
                   float(max_turn_rate), float(limit_gain))


def barrier_points(state, d, lookahead):
    """Positions and velocities ``(..., N, 2)`` of ``Q = P - (d - l) h`` from robot states
    ``(..., N, 5)`` whose ``(x, y)`` is the point ``P`` a distance ``d`` ahead of the axle, and
    the headings' ``(cos, sin)``."""
    c, s = np.cos(state[..., 2]), np.sin(state[..., 2])
    back = d - lookahead
    pos = np.stack([state[..., 0] - back * c, state[..., 1] - back * s], -1)
    vel = np.stack(robot.point_velocity(c, s, state[..., 3], state[..., 4], lookahead), -1)
    return pos, vel, c, s


def pair_barrier(dp, dv, barrier: Barrier):
    """``h`` of every pair (eq (9) of Wang et al.) and the bound ``b`` of its constraint
    ``-dp . (a_i - a_j) <= b``, from ``dp = Q_i - Q_j`` and its rate ``(..., 2)``."""
    r = np.sqrt((dp * dp).sum(-1))
    safe_r = np.maximum(r, 1e-9)
    rdot = (dp * dv).sum(-1) / safe_r
    A = 2.0 * barrier.braking
    root = np.sqrt(2.0 * A * np.maximum(r - barrier.distance, 1e-6))
    inside = np.sqrt(2.0 * A * np.maximum(barrier.distance - r, 0.0))
    h = np.where(r > barrier.distance, root, -inside) + rdot
    b = (barrier.gain * h ** 3 * r + A * rdot * r / root + (dv * dv).sum(-1) - rdot * rdot)
    return h, b


def barrier_values(state, d, barrier: Barrier):
    """``h`` of every pair ``(..., N (N - 1) / 2)`` (``np.triu_indices`` order), from robot
    states ``(..., N, 5)``; negative once two points ``Q`` are closer than ``D_s``."""
    pos, vel, _, _ = barrier_points(state, d, barrier.lookahead)
    i, j = np.triu_indices(state.shape[-2], 1)
    return pair_barrier(pos[..., i, :] - pos[..., j, :], vel[..., i, :] - vel[..., j, :],
                        barrier)[0]


def violation_cost(state, d, barrier: Barrier):
    """The safe-RL cost of every robot ``(..., N)``: ``max(-h_i, 0)`` with ``h_i`` the least
    barrier value (:func:`pair_barrier`) over the pairs robot ``i`` is in, from robot states
    ``(..., N, 5)``.  It is 0 exactly while the robot's every pair is in the barrier's safe
    set (the pair can still stop short of ``D_s``), and grows with how far inside the set's
    complement the pair is [m/s, the units of ``h``].  A measure of the state, not of the
    action, so it means the same with and without the filter (docs/safety.md, "Safe-RL
    interface").  One robot has no pair: cost 0."""
    state = np.asarray(state, dtype=float)
    N = state.shape[-2]
    if N < 2:
        return np.zeros(state.shape[:-1])
    h = barrier_values(state, d, barrier)
    i, j = np.triu_indices(N, 1)
    least = np.full(state.shape[:-1], np.inf)
    for k in range(N):  # the pairs robot k is in: those with i == k or j == k
        least[..., k] = h[..., (i == k) | (j == k)].min(-1)
    return np.maximum(-least, 0.0)


def solve_qp_2d(a_nom, G, g):
    """``argmin |a - a_nom|^2 s.t. G a <= g`` for ``a (..., 2)``, ``G (..., M, 2)``,
    ``g (..., M)``, exactly: the minimiser is the unconstrained point, a projection on one
    constraint line or a vertex of two (at most two constraints are active in the plane), so
    the nearest feasible of these ``1 + M + M (M - 1) / 2`` candidates is the solution.
    Returns ``a`` and ``feasible (...)`` (where no candidate is feasible, ``a = a_nom``)."""
    M = G.shape[-2]
    norm2 = np.maximum((G * G).sum(-1), 1e-30)  # (..., M); a zero row (at rest) never binds
    slack = (G * a_nom[..., None, :]).sum(-1) - g  # > 0: violated
    proj = a_nom[..., None, :] - (slack / norm2)[..., None] * G  # (..., M, 2)
    k, m = np.triu_indices(M, 1)
    Gk, Gl = G[..., k, :], G[..., m, :]
    det = Gk[..., 0] * Gl[..., 1] - Gk[..., 1] * Gl[..., 0]
    ok = np.abs(det) > 1e-12 * np.sqrt(norm2[..., k] * norm2[..., m])
    det = np.where(ok, det, 1.0)
    gk, gl = g[..., k], g[..., m]
    vertex = np.stack([(gk * Gl[..., 1] - gl * Gk[..., 1]) / det,
                       (Gk[..., 0] * gl - Gl[..., 0] * gk) / det], -1)
    cand = np.concatenate([a_nom[..., None, :], proj, vertex], -2)  # (..., C, 2)
    valid = np.concatenate([np.ones(a_nom.shape[:-1] + (1 + M,), bool), ok], -1)
    tol = 1e-9 * (1.0 + np.abs(g))
    inside = ((G[..., None, :, :] * cand[..., :, None, :]).sum(-1)
              <= (g + tol)[..., None, :]).all(-1) & valid  # (..., C)
    cost = np.where(inside, ((cand - a_nom[..., None, :]) ** 2).sum(-1), np.inf)
    best = np.argmin(cost, -1)
    a = np.take_along_axis(cand, best[..., None, None], -2)[..., 0, :]
    feasible = np.isfinite(np.take_along_axis(cost, best[..., None], -1)[..., 0])
    return np.where(feasible[..., None], a, a_nom), feasible


def _least_violation(a_nom, G, g, pairs, M, tau0, iterations=16):
    """The fallback where no torque within the limit keeps every barrier's constraint (rows
    ``(S, M, 2)``, the first ``pairs`` of them the pairs', speed and spin limits): those
    constraints relaxed by the least common margin ``t |row|`` that makes the QP feasible, found
    by bisection (the torque limit is never relaxed).  ``t`` is bracketed by the acceleration of
    zero torque, which keeps the torque rows."""
    norm = np.maximum(np.sqrt((G[:, :pairs] ** 2).sum(-1)), 1e-30)
    a0 = np.linalg.solve(M, -tau0[..., None])[..., 0]  # zero torque
    hi = np.maximum(((G[:, :pairs] * a0[:, None]).sum(-1) - g[:, :pairs]) / norm, 0.0).max(-1)
    hi = hi + 1e-9
    lo = np.zeros_like(hi)
    best = np.broadcast_to(a0, a_nom.shape).copy()
    for _ in range(iterations):
        t = 0.5 * (lo + hi)
        relaxed = g.copy()
        relaxed[:, :pairs] += t[:, None] * norm
        a, ok = solve_qp_2d(a_nom, G, relaxed)
        best[ok] = a[ok]
        hi, lo = np.where(ok, t, hi), np.where(ok, lo, t)
    return best


class Filtered(NamedTuple):
    """What :func:`filter_torque` returns: the safe wheel torques ``(..., N, 2)`` [N m],
    ``intervened (..., N)`` (the torques changed by more than 1e-9 of the limit),
    ``correction (..., N)`` ``|tau - tau_nom| / torque_limit`` (in action units),
    ``infeasible (..., N)`` (no torque within the limit satisfies every pair's constraint: the
    least-violation fallback acted) and the
    least barrier value ``h_min (...)`` over the pairs now."""

    torque: np.ndarray
    intervened: np.ndarray
    correction: np.ndarray
    infeasible: np.ndarray
    h_min: np.ndarray


def _torque_map(c, s, v, w, lookahead, nominal: Plant):
    """``tau = M a + tau0`` (eq 19 of ``u`` from ``a``, the world acceleration of ``Q``):
    ``M (..., 2 wheels, 2)``, ``tau0 (..., 2)``.  Eq (19) is linear in ``u``, so its columns are
    its values at unit ``a`` less ``tau0``."""
    def torque(ax, ay):  # u from a: a_h = u_v - l w^2, a_n = v w + l u_w (body frame)
        a_h, a_n = c * ax + s * ay, -s * ax + c * ay
        return control.feedback_linearizing_torque(a_h + lookahead * w * w,
                                                   (a_n - v * w) / lookahead, w, nominal)
    zero = np.zeros_like(c)
    tau0 = torque(zero, zero)
    M = np.stack([torque(zero + 1.0, zero) - tau0, torque(zero, zero + 1.0) - tau0], -1)
    return M, tau0


def _nominal_acceleration(torque, c, s, v, w, lookahead, nominal: Plant):
    """The world acceleration of ``Q`` that ``torque`` gives on the nominal model (eq 14)."""
    u_v, u_w = robot.acceleration(v, w, robot.torque_force(torque, nominal), nominal, True, False)
    a_h, a_n = u_v - lookahead * w * w, v * w + lookahead * u_w
    return np.stack([c * a_h - s * a_n, s * a_h + c * a_n], -1)


def filter_torque(state, torque, nominal: Plant, torque_limit, d, barrier: Barrier,
                  disturbance=None, compiled=False) -> Filtered:
    """The barrier filter: the wheel torques nearest (in the acceleration of ``Q``) to
    ``torque (..., N, 2)`` that keep every pair's barrier (module docstring), for robot states
    ``(..., N, 5)`` whose ``(x, y)`` is ``d`` ahead of the axle, with the controller's
    ``nominal`` model.

    ``disturbance (..., N, 2)``: the accelerations ``(dv/dt, dw/dt)`` the plant adds to the
    nominal model's (an observer's estimate, e.g. the last step's mismatch); the barrier then
    holds for the acceleration the robots will have, nominal plus this (a disturbance-observer
    CBF, Das and Murray, "Robust safe control synthesis with disturbance observer-based control
    barrier functions", CDC 2022).

    ``compiled``: run the numba twin (``safety_kernels.py``, the same numbers to 1e-9) on
    ``(B, N, ...)`` arrays with a scalar nominal model, when numba is installed (else this
    numpy code)."""
    if compiled and _kernels is not None and np.ndim(state) == 3 and np.ndim(nominal.mbar_v) == 0:
        state = np.ascontiguousarray(state, dtype=float)
        dist = np.zeros((1, 1, 2)) if disturbance is None else np.ascontiguousarray(
            disturbance, dtype=float)
        out, change, infeasible, h_min = _kernels.filter_torque(
            state, np.ascontiguousarray(np.broadcast_to(torque, state.shape[:-1] + (2,)),
                                        dtype=float),
            float(nominal.mbar_v), float(nominal.mbar_w), float(nominal.coriolis),
            float(nominal.wheel_radius), float(nominal.half_axle), float(torque_limit),
            float(d), barrier.lookahead, barrier.distance, barrier.braking, barrier.gain,
            barrier.neighbours, barrier.max_speed, barrier.max_turn_rate, barrier.limit_gain,
            dist, disturbance is not None)
        return Filtered(out, change > 1e-9, change, infeasible, h_min)
    state = np.asarray(state, dtype=float)
    torque = np.minimum(np.maximum(np.asarray(torque, dtype=float), -torque_limit), torque_limit)
    N = state.shape[-2]
    v, w = state[..., 3], state[..., 4]
    pos, vel, c, s = barrier_points(state, d, barrier.lookahead)
    l = barrier.lookahead
    M, tau0 = _torque_map(c, s, v, w, l, nominal)
    a_nom = _nominal_acceleration(torque, c, s, v, w, l, nominal)
    # speed and spin limits, first-order barriers h = v_max^2 - v^2 and w_max^2 - w^2
    # (dh/dt >= -gamma_v h): they keep the drift terms v w and l w^2 of Q's acceleration, which
    # the torque limit cannot cancel at once, within what the pair barrier's braking assumes
    gv = barrier.limit_gain
    speed_row = 2.0 * v[..., None] * np.stack([c, s], -1)
    speed_bound = gv * (barrier.max_speed**2 - v * v) - 2.0 * v * l * w * w
    spin_row = (2.0 * w / l)[..., None] * np.stack([-s, c], -1)
    spin_bound = gv * (barrier.max_turn_rate**2 - w * w) + 2.0 * w * v * w / l
    rows = [np.stack([speed_row, spin_row], -2), np.concatenate([M, -M], -2)]
    bounds = [np.stack([speed_bound, spin_bound], -1),
              np.concatenate([torque_limit - tau0, torque_limit + tau0], -1)]
    h_min = np.full(state.shape[:-2], np.inf)
    if N > 1:
        others = np.array([[j for j in range(N) if j != i] for i in range(N)]).reshape(N, N - 1)
        dp = pos[..., :, None, :] - pos[..., others, :]  # (..., N, N-1, 2): Q_i - Q_j
        dv = vel[..., :, None, :] - vel[..., others, :]
        h, b = pair_barrier(dp, dv, barrier)
        h_min = h.min((-1, -2))
        K = min(barrier.neighbours, N - 1)
        if K < N - 1:  # the K most critical neighbours
            pick = np.argpartition(h, K - 1, -1)[..., :K]
            dp = np.take_along_axis(dp, pick[..., None], -2)
            b = np.take_along_axis(b, pick, -1)
        bound = 0.5 * b
        if disturbance is not None:  # -dp . (a + a_dist) <= b / 2
            du, dw = disturbance[..., 0], disturbance[..., 1]
            a_h, a_n = du, l * dw
            extra = np.stack([c * a_h - s * a_n, s * a_h + c * a_n], -1)  # (..., N, 2)
            bound = bound + (dp * extra[..., None, :]).sum(-1)
        rows.insert(0, -dp)
        bounds.insert(0, bound)
    G, g = np.concatenate(rows, -2), np.concatenate(bounds, -1)
    a, feasible = solve_qp_2d(a_nom, G, g)
    if not feasible.all():
        a[~feasible] = _least_violation(a_nom[~feasible], G[~feasible], g[~feasible],
                                        G.shape[-2] - 4, M[~feasible], tau0[~feasible])
    out = np.einsum("...kj,...j->...k", M, a) + tau0
    out = np.minimum(np.maximum(out, -torque_limit), torque_limit)
    # where the nominal acceleration is safe, its torque passes exactly as given
    keep = feasible & ((G * a_nom[..., None, :]).sum(-1) <= g + 1e-9 * (1.0 + np.abs(g))).all(-1)
    out = np.where(keep[..., None], torque, out)
    change = np.sqrt(((out - torque) ** 2).sum(-1)) / torque_limit
    return Filtered(out, change > 1e-9, change, ~feasible, h_min)
