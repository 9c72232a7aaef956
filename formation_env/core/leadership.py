"""Leader switching (Table 1, erratum 12): the leader rules and the slot assignment.

When the formation centre enters a zone other than the current one
(:mod:`formation_env.core.geometry`), a new leader takes over by the scenario's
``leader_rule``, one of :data:`LEADER_RULES`: ``specialist`` (the zone's named robot, the
paper's), ``nearest_capable``, ``min_travel`` or ``min_reform_time`` (:func:`choose_leader`);
the robots then take slots by ``slot_assignment`` (:data:`SLOT_RULES`: the paper's
:func:`exchange_slots`, or :func:`min_travel_slots` by the Hungarian method).  Outside every
zone nothing changes.
"""

from __future__ import annotations

import numpy as np

from formation_env.core import formation, geometry

LEADER_RULES = ("specialist", "nearest_capable", "min_travel", "min_reform_time")
REFORM_TOLERANCE = 0.2  # m: a robot within this of its slot has re-formed (min_reform_time)
REFORM_TIE = 0.05  # s: slowest-robot times this close count as a tie (then the total decides)
SLOT_RULES = ("exchange", "min_travel")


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


class LeaderChoice:
    """The leader rules on a :class:`formation_env.Simulation`'s state (a base class of it):
    where the slots are, who would go where, and which robot each rule picks, for the
    environments that switched zone (``envs``), after their last switch."""

    # --- leader choice: where the slots are, who would go where, and the rules -------------------

    def slot_positions(self, envs):
        """Where each slot of the active zone's shape is now (reference points) ``(E, N, 2)``,
        and the path heading at the leader slot ``(E,)``, for environments ``envs``."""
        envs = np.atleast_1d(envs)
        offsets = self.shape_offsets[self.active_zone[envs]]
        curve = formation.slot_curve(self.path_frame(envs), (offsets, None, None, None))
        refs = formation.unicycle_reference(*curve, self.d)
        return refs.pose[..., :2], refs.pose[:, 0, 2]

    def candidate_slots(self, envs, leaders, slot_positions=None):
        """``(E, K, N)``: each robot's slot in environments ``envs`` after their last switch if
        robot ``leaders[e, k]`` led, by the scenario's ``slot_assignment`` (``exchange``: the
        old and the new leader swap; ``min_travel``: Hungarian on the distances to the slots)."""
        envs, leaders = np.atleast_1d(envs), np.asarray(leaders)
        old_slots, old_leaders = self._prior_slots[envs], self._prior_leader[envs]
        E, K = leaders.shape
        if self.scenario.control.slot_assignment == "exchange":
            rows = np.repeat(old_slots[:, None], K, 1).reshape(E * K, -1)
            slots = exchange_slots(rows, np.repeat(old_leaders, K), leaders.ravel())
            return slots.reshape(E, K, -1)
        if slot_positions is None:
            slot_positions = self.slot_positions(envs)[0]
        return min_travel_slots(self.state[envs, None, :, :2], slot_positions[:, None],
                                      leaders).astype(np.int64)

    def travel(self, envs, slot_positions=None):
        """``(E, N, N)``: the distance of each robot (last axis) to its new slot if robot ``j``
        (middle axis) led environments ``envs`` after their last switch."""
        envs = np.atleast_1d(envs)
        if slot_positions is None:
            slot_positions = self.slot_positions(envs)[0]
        every = np.broadcast_to(self._robot_index, (len(envs), self.num_robots))
        slots = self.candidate_slots(envs, every, slot_positions)  # (E, N leaders, N robots)
        target = np.take_along_axis(slot_positions[:, None], slots[..., None], 2)
        return np.linalg.norm(self.state[envs, None, :, :2] - target, axis=-1)

    def capable_robots(self, envs):
        """``(E, N)`` bool: the robots with the active zone's task (all, outside every zone)."""
        zone = self.active_zone[np.atleast_1d(envs)]
        return np.where((zone == geometry.NO_ZONE)[:, None], True, self.task_led[zone])

    def rule_leaders(self, rule, envs, slot_positions=None, total_travel=None):
        """The leaders ``(E,)`` that rule ``rule`` (:data:`LEADER_RULES`)
        picks for environments ``envs`` after their last switch (:func:`choose_leader`);
        ``slot_positions`` and ``total_travel`` (``travel(envs).sum(-1)``), when at hand."""
        envs = np.atleast_1d(envs)
        zone = self.active_zone[envs]
        if rule == "specialist":  # needs no geometry
            return self.specialist[zone]
        if slot_positions is None:
            slot_positions = self.slot_positions(envs)[0]
        lead_gap = np.linalg.norm(self.state[envs, :, :2] - slot_positions[:, :1], axis=-1)
        if rule == "min_travel" and total_travel is None:
            total_travel = self.travel(envs, slot_positions).sum(-1)
        reform = self.predicted_reform_time(envs, slot_positions) if (
            rule == "min_reform_time") else None
        return choose_leader(rule, self.task_led[zone], self.specialist[zone], lead_gap,
                                   total_travel, reform)

    def predicted_reform_time(self, envs, slot_positions=None):
        """``(E, N, N)``: :func:`predicted_reform_time` of each robot (last axis) if robot
        ``j`` (middle axis) led environments ``envs`` after their last switch (slots by the
        scenario's ``slot_assignment``)."""
        envs = np.atleast_1d(envs)
        if slot_positions is None:
            slot_positions = self.slot_positions(envs)[0]
        every = np.broadcast_to(self._robot_index, (len(envs), self.num_robots))
        slots = self.candidate_slots(envs, every, slot_positions)
        target = np.take_along_axis(slot_positions[:, None], slots[..., None], 2)
        world = target - self.state[envs, None, :, :2]  # (E, leaders, robots, 2)
        frame = self.path_frame(envs)
        c, s = frame.cos[:, None, None], frame.sin[:, None, None]
        along = c * world[..., 0] + s * world[..., 1]
        across = c * world[..., 1] - s * world[..., 0]
        speed = np.linalg.norm(frame.p[1], axis=-1)[:, None]
        k1, _, k3 = self.gains.k
        return predicted_reform_time(np.stack([along, across], -1), speed, k1, k3)
