"""Zones, zone detection and leader switching (eq 27, Table 1, errata 11-12).

A zone is the half-open rectangle ``[x, x + width) x [y, y + height)``, so a shared edge belongs
to exactly one zone.  The formation is in the zone that contains its centre (the centroid of the
robots' reference points, eq 27 with the sum from 1 to ``a``).  When the centre enters a zone
other than the current one, that zone's leader takes over; outside every zone nothing changes.
"""

from __future__ import annotations

import numpy as np

NO_ZONE = -1
LEADER_RULES = ("specialist", "nearest_capable")
SLOT_RULES = ("exchange", "min_travel")


def formation_centre(points):
    """``p_center = (1/a) sum_{i=1}^{a} p_i`` (eq 27, erratum 11); ``points (..., N, 2)``."""
    return points.mean(axis=-2)


def zone_of(points, rects, margin=0.0):
    """Index of the zone containing each point ``(..., 2)``, or ``NO_ZONE``.

    ``rects (Z, 4)`` rows are ``(x, y, width, height)``; zones do not overlap (the scenario
    checks), so the first match is the only one.  ``margin > 0`` shrinks every zone by that much
    on each side: the hysteresis that keeps a re-formation, which moves the centre, from
    switching straight back (the paper has none; its default is 0).
    """
    px, py = points[..., None, 0], points[..., None, 1]
    x, y, w, h = rects.T
    inside = ((px >= x + margin) & (px < x + w - margin)
              & (py >= y + margin) & (py < y + h - margin))
    return np.where(inside.any(-1), inside.argmax(-1), NO_ZONE)


def exchange_slots(slot_of_robot, old_leader, new_leader):
    """The paper's re-formation: old and new leader swap slots (section V.C.3), others stay."""
    slots = slot_of_robot.copy()
    slots[old_leader], slots[new_leader] = slot_of_robot[new_leader], slot_of_robot[old_leader]
    return slots


def min_travel_slots(positions, slot_positions, new_leader):
    """Slots that minimise the total distance travelled, the new leader fixed to slot 0.

    ``positions (N, 2)`` are the robots', ``slot_positions (N, 2)`` where each slot is now; the
    followers are matched to slots 1..N-1 by the Hungarian method.
    """
    from scipy.optimize import linear_sum_assignment

    n = len(positions)
    followers = np.array([i for i in range(n) if i != new_leader], dtype=int)
    cost = np.linalg.norm(positions[followers, None, :] - slot_positions[None, 1:, :], axis=-1)
    rows, cols = linear_sum_assignment(cost)
    slots = np.zeros(n, dtype=int)
    slots[followers[rows]] = cols + 1
    return slots


def choose_leader(rule, capable, specialist, positions, leader_slot_position):
    """The robot that leads in a zone.

    ``specialist``: the zone's named specialist (the paper).  ``nearest_capable``: of the robots
    whose skills include the zone's task (``capable (N,)`` bool), the one nearest to where the
    leader must be.
    """
    if rule == "specialist":
        return int(specialist)
    if rule == "nearest_capable":
        dist = np.linalg.norm(positions - leader_slot_position, axis=-1)
        return int(np.argmin(np.where(capable, dist, np.inf)))
    raise ValueError(f"leader_rule: expected one of {LEADER_RULES}, got {rule!r}")
