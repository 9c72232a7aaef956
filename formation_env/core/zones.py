"""Zones, zone detection and leader switching (eq 27, Table 1, errata 11-12).

A zone is the half-open rectangle ``[x, x + width) x [y, y + height)``, so a shared edge belongs
to exactly one zone.  The formation is in the zone that contains its centre (the centroid of the
robots' reference points, eq 27 with the sum from 1 to ``a``).  When the centre enters a zone
other than the current one, that zone's leader takes over; outside every zone nothing changes.
"""

from __future__ import annotations

import numpy as np

from formation_env.core.ops import elementwise, sequential_sum

NO_ZONE = -1
LEADER_RULES = ("specialist", "nearest_capable", "min_travel", "min_reform_time")
REFORM_TOLERANCE = 0.2  # m: a robot within this of its slot has re-formed (min_reform_time)
REFORM_TIE = 0.05  # s: slowest-robot times this close count as a tie (then the total decides)
SLOT_RULES = ("exchange", "min_travel")


def formation_centre(points):
    """``p_center = (1/a) sum_{i=1}^{a} p_i`` (eq 27, erratum 11); ``points (..., N, 2)``, summed
    in robot order (:func:`ops.sequential_sum`, as the kernels do)."""
    n = points.shape[-2]
    centre = np.empty(points.shape[:-2] + (2,))
    centre[..., 0] = sequential_sum(points[..., 0]) / n  # per coordinate: faster than (N, 2)
    centre[..., 1] = sequential_sum(points[..., 1]) / n
    return centre


def zone_of(points, rects, margin=0.0):
    """Index of the zone containing each point ``(..., 2)``, or ``NO_ZONE``.

    ``rects (Z, 4)`` rows are ``(x, y, width, height)``; zones do not overlap (the scenario
    checks), so the first match is the only one.  ``margin > 0`` shrinks every zone by that much
    on each side: the hysteresis that keeps a re-formation, which moves the centre, from
    switching straight back (the paper has none; its default is 0).
    """
    return zone_index(points, *zone_bounds(rects, margin))


def zone_bounds(rects, margin=0.0):
    """Edges ``(x_low, y_low, x_high, y_high)`` of the zones ``rects`` shrunk by ``margin``, each
    ``(Z, 1)``, to broadcast against a row of points."""
    rects = np.asarray(rects, dtype=float).reshape(-1, 4)
    x, y, w, h = (rects[:, k:k + 1] for k in range(4))
    return x + margin, y + margin, x + w - margin, y + h - margin


@elementwise
def contains(x, y, x_low, y_low, x_high, y_high):
    """Whether ``(x, y)`` is in the zone ``[x_low, x_high) x [y_low, y_high)``."""
    return (x >= x_low) & (x < x_high) & (y >= y_low) & (y < y_high)


def zone_index(points, x_low, y_low, x_high, y_high):
    """:func:`zone_of` given :func:`zone_bounds`: the first zone that :func:`contains` a point.

    Zones lead the ``(Z, points)`` comparisons, so each runs along all the points at once."""
    flat = points.reshape(-1, 2)
    inside = contains(flat[:, 0], flat[:, 1], x_low, y_low, x_high, y_high)
    return np.where(inside.any(0), inside.argmax(0), NO_ZONE).reshape(points.shape[:-1])


def exchange_slots(slot_of_robot, old_leader, new_leader):
    """The paper's re-formation: old and new leader swap slots (section V.C.3), others stay.

    ``slot_of_robot (N,)`` and two leaders, or ``(E, N)`` and two ``(E,)`` arrays of leaders."""
    before = np.asarray(slot_of_robot)
    rows = () if before.ndim == 1 else (np.arange(len(before)),)
    old, new = rows + (old_leader,), rows + (new_leader,)
    slots = before.copy()
    slots[old], slots[new] = before[new], before[old]
    return slots


def hungarian_slots(cost, leader, leader_slot):
    """The slots ``(N,)`` that minimise the sum of ``cost (N robots, N slots)`` over the robots
    (:func:`scipy.optimize.linear_sum_assignment`, the Hungarian method), robot ``leader`` kept
    in slot ``leader_slot``."""
    from scipy.optimize import linear_sum_assignment

    n = cost.shape[0]
    robots = np.array([i for i in range(n) if i != leader], dtype=int)
    slots = np.array([k for k in range(n) if k != leader_slot], dtype=int)
    out = np.empty(n, dtype=np.int64)
    out[leader] = leader_slot
    if len(robots):
        r, c = linear_sum_assignment(cost[np.ix_(robots, slots)])
        out[robots[r]] = slots[c]
    return out


def min_travel_slots(positions, slot_positions, new_leader):
    """Slots that minimise the total distance travelled, the new leader fixed to slot 0.

    ``positions (..., N, 2)`` are the robots', ``slot_positions (..., N, 2)`` where each slot
    is now, ``new_leader`` an int or ``(...)``; the followers are matched to slots 1..N-1 by
    the Hungarian method (:func:`hungarian_slots`), one assignment per leading index.  Returns
    ``(..., N)`` slots.
    """
    positions, slot_positions = np.asarray(positions), np.asarray(slot_positions)
    lead = np.asarray(new_leader)
    n = positions.shape[-2]
    shape = np.broadcast_shapes(positions.shape[:-2], slot_positions.shape[:-2], lead.shape)
    robots = np.broadcast_to(positions, shape + (n, 2)).reshape(-1, n, 2)
    slots_now = np.broadcast_to(slot_positions, shape + (n, 2)).reshape(-1, n, 2)
    lead = np.broadcast_to(lead, shape).reshape(-1)
    cost = np.linalg.norm(robots[:, :, None, :] - slots_now[:, None, :, :], axis=-1)  # (M, N, N)
    slots = np.array([hungarian_slots(cost[m], lead[m], 0) for m in range(len(lead))],
                     dtype=np.int64).reshape(len(lead), n)
    return slots.reshape(shape + (n,))


def predicted_reform_time(delta, speed, k1, k3, tolerance=REFORM_TOLERANCE):
    """Seconds until each robot is within ``tolerance`` of its new slot, ``(..., N)``, from its
    displacement to the slot in the path frame ``delta (..., N, 2)`` (along, across the path)
    and the path speed ``speed (...,)``.

    The linearised error dynamics of the backstepping law (eq 22) about the reference: along
    the path ``e1' = -k1 e1``; across it ``e2'' + k3 v e2' + k2 v^2 e2 = 0``, whose envelope
    decays at ``k3 v / 2``.  Each error takes ``ln(|e| / tolerance) / rate`` to shrink to the
    tolerance; the formation has re-formed when its slowest robot has."""
    tol = float(tolerance)
    along = np.log(np.maximum(np.abs(delta[..., 0]), tol) / tol) / k1
    rate = np.maximum(0.5 * k3 * np.asarray(speed, dtype=float), 1e-9)[..., None]
    across = np.log(np.maximum(np.abs(delta[..., 1]), tol) / tol) / rate
    return np.maximum(along, across)


def choose_leader(rule, capable, specialist, leader_gap=None, travel=None, reform_time=None):
    """The robots that lead, ``(E,)``, for ``E`` decisions at once.

    ``specialist``: the zone's named specialist (the paper).  ``nearest_capable``: of the robots
    whose skills include the zone's task (``capable (E, N)`` bool), the one nearest to where the
    leader must be (``leader_gap (E, N)``, each robot's distance to the leader slot).
    ``min_travel``: the capable robot whose lead makes the group travel least to its new slots
    (``travel (E, N)``, the total for each robot leading).  ``min_reform_time``: the capable
    robot whose lead re-forms the group soonest, its slowest robot first, then (within
    ``REFORM_TIE`` s) the total (``reform_time (E, N, N)``: :func:`predicted_reform_time` of
    every robot, last axis, if robot ``j`` leads, its slots assigned by the Hungarian method or
    the exchange).  The specialist ``(E,)`` where no robot has the skill (a zone that only
    names a leader).
    """
    specialist = np.asarray(specialist, dtype=np.int64)
    if rule == "specialist":
        return specialist
    if rule not in LEADER_RULES:
        raise ValueError(f"leader_rule: expected one of {LEADER_RULES}, got {rule!r}")
    capable = np.asarray(capable, dtype=bool)
    if rule == "min_reform_time":
        slowest = np.where(capable, reform_time.max(-1), np.inf)
        near = slowest <= slowest.min(-1, keepdims=True) + REFORM_TIE
        cost = np.where(near, reform_time.sum(-1), np.inf)
    else:
        cost = leader_gap if rule == "nearest_capable" else travel
    best = np.argmin(np.where(capable, cost, np.inf), axis=-1)
    return np.where(capable.any(-1), best, specialist).astype(np.int64)
