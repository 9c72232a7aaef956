"""Re-formation on a simulation (a base class of :class:`formation_env.Simulation`): the slot
offsets every step (the blend, or the planned transitions), and, under ``control.reform =
"planned"``, how a switch plans, holds and interrupts the transitions of
:mod:`formation_env.planning.reform`."""

from __future__ import annotations

import numpy as np

from formation_env.core import formation
from formation_env.planning import reform


class PlannedTransitions:
    """The re-formation offsets (:meth:`slot_offsets`) and the planned transitions of the
    environments that switched (``envs``): see each method."""

    def slot_offsets(self, ids=slice(None)):
        """Slot offsets of every robot with three time derivatives: the re-formation blend, or
        the planned transitions (``None`` rates: none under way, exactly zero)."""
        elapsed = self.time[ids] - self.switch_time[ids]
        if self.scenario.control.reform == "planned":
            duration = self.reform_duration[ids]
            start, target, prior, windows, switched = (a[ids] for a in self.prior_plan)
            prior_elapsed = self.time[ids] - switched
            if (prior_elapsed[:, None] < prior).any():  # an interrupted plan completes too
                now = reform.planned_offsets(self.offset_start[ids], self.offset_target[ids],
                                             elapsed, duration, self.reform_windows[ids])
                rest = reform.planned_offsets(start, target, prior_elapsed, prior, windows)
                return (now[0] + (rest[0] - target),) + tuple(
                    a + b for a, b in zip(now[1:], rest[1:], strict=True))
            if not (elapsed[:, None] < duration).any():
                return self.offset_target[ids], None, None, None
            return reform.planned_offsets(self.offset_start[ids], self.offset_target[ids],
                                          elapsed, duration, self.reform_windows[ids])
        return formation.blended_offsets(self.offset_start[ids], self.offset_target[ids],
                                         elapsed, self.scenario.control.reform_time)

    def _interrupt_plans(self, envs):
        """At a switch of environments ``envs``, before the new plan (:meth:`plan_reform`):
        plans run one after the other, never together.  A transition still under way keeps
        going to its end and becomes the *prior* plan; the new transition starts from its
        target, and waits until it ends (:meth:`plan_reform` delays it).  If the current
        transition is itself still waiting for a prior one, it had not moved yet: it is
        dropped, and the new one waits for that prior plan instead.  The sum that
        :meth:`slot_offsets` evaluates is then one plan at a time, each within its bounds, and
        the offsets stay C3 (position, velocity, acceleration and jerk continuous).
        ``reform_restarts`` counts the switches that came during a transition."""
        start, target, prior, windows, switched = self.prior_plan
        now = self.time[envs]
        waiting = ((now - switched[envs])[:, None] < prior[envs]).any(-1)
        running = ((now - self.switch_time[envs])[:, None] < self.reform_duration[envs]).any(-1)
        origin = self._plan_origin()
        keep = envs[running & ~waiting]  # the current plan moves: it completes first
        start[keep], target[keep] = origin[keep], self.offset_target[keep]
        prior[keep], windows[keep] = self.reform_duration[keep], self.reform_windows[keep]
        switched[keep] = self.switch_time[keep]
        self.offset_start[keep] = self.offset_target[keep]
        drop = envs[waiting]  # the current plan waits: the new one starts where the prior ends
        self.offset_start[drop] = target[drop]
        self.reform_restarts += int((running | waiting).sum())

    def _plan_origin(self):
        """Where each environment's current planned transition started ``(B, N, 2)`` (kept by
        :meth:`plan_reform`; ``offset_start`` is overwritten at a switch)."""
        origin = self.__dict__.get("_reform_origin")
        if origin is None or origin.shape != self.offset_start.shape:
            origin = self._reform_origin = self.offset_start.copy()
        return origin

    def plan_reform(self, envs):
        """Plan the transitions of environments ``envs`` from ``offset_start`` to their new
        slots (:func:`formation_env.planning.reform.plan`), once per distinct case.

        With ``slot_assignment = "min_travel"`` the leader keeps the slot its rule gave it and
        the others are dealt the active shape's other slots by the least sum of squared move
        times (:func:`reform.assign_slots` of :func:`reform.move_time_bound`), which updates
        ``slots`` and ``offset_target``; with ``"exchange"`` the rule's slots stay.  A
        transition waits for a prior one still under way (:meth:`_interrupt_plans`): every
        robot's plan is delayed by its remaining time."""
        speed, turn, start, at_start, at_slot = self._reform_slots(envs)
        target = self.offset_target[envs]
        slot_speed = np.maximum(np.minimum(at_start, np.take_along_axis(
            at_slot, self.slots[envs], 1)), 1e-3)  # (E, N): the slower of start and target
        base = np.zeros_like(start)
        base[..., 0] = speed[:, None]
        key = np.concatenate([start.reshape(len(envs), -1), target.reshape(len(envs), -1),
                              slot_speed, turn[:, None]], -1)
        _, first, which = np.unique(key, axis=0, return_index=True, return_inverse=True)
        bounds = reform.bounds_from_model(speed[first], self.scenario.model, slot_speed[first])
        plan = self.engine.plan(start[first], target[first], base[first], bounds, self.nominal,
                                self.d, turn[first])
        duration, windows = plan.duration[which.ravel()], plan.windows[which.ravel()]
        # wait for a prior plan still under way: shift every moving robot's windows
        _, _, prior, _, switched = self.prior_plan
        delay = np.maximum(prior[envs] - (self.time[envs] - switched[envs])[:, None], 0.0)
        delay = np.where(delay.max(-1) > 0.0, delay.max(-1), 0.0)[:, None]  # (E, 1)
        total = np.where(duration > 0.0, duration + delay, 0.0)
        scale = np.where(total > 0.0, duration / np.maximum(total, 1e-12), 1.0)
        lag = np.where(total > 0.0, delay / np.maximum(total, 1e-12), 0.0)
        self.reform_windows[envs] = lag[..., None, None] + scale[..., None, None] * windows
        self.reform_duration[envs] = total
        self._plan_origin()[envs] = start

    def hold_plans(self, envs):
        """At a switch of environments ``envs`` whose leader is still to be chosen
        (``defer_plans``): the slots as :meth:`plan_reform` deals them, and in place of the
        plan a placeholder, each moving robot's transition of 1 s over the whole window.  At the
        switch instant (elapsed time 0) every plan, this one too, gives each robot its start
        offset and zero rates, to the bit (each axis's progress and its rates are +0 there for
        any window starting at or after the switch, and a robot moves under a plan exactly
        when its start and target differ), so the evaluation of the step that entered the zone
        is that of the planned transition; it must be planned before the next step."""
        _, _, start, _, _ = self._reform_slots(envs)
        moves = np.abs(self.offset_target[envs] - start).max(-1) > 0.0
        self.reform_duration[envs] = np.where(moves, 1.0, 0.0)
        self.reform_windows[envs] = [0.0, 1.0]
        self._plan_origin()[envs] = start

    def _reform_slots(self, envs):
        """:meth:`plan_reform`'s slots (``min_travel``: dealt by the least squared move
        times, into ``slots`` and ``offset_target``; ``exchange``: the rule's) and what it plans
        with: each environment's ``speed`` and ``turn (E,)``, the ``start`` offsets
        ``(E, N, 2)``, and the cruise speeds at the robots' starts and at the shape's slots
        ``(E, N)``."""
        frame = self.path_frame(envs)
        speed = np.sqrt((frame.p[1] ** 2).sum(-1))  # (E,)
        turn = np.zeros_like(speed) if frame.w is None else frame.w
        start = self.offset_start[envs]
        shapes = self.shape_offsets[self.active_zone[envs]]  # (E, N slots, 2)
        # the slot offsets' cruise speeds: a slot at lateral offset y moves at V - w y on a turn
        at_slot = speed[:, None] - turn[:, None] * shapes[..., 1]  # (E, N slots)
        at_start = speed[:, None] - turn[:, None] * start[..., 1]  # (E, N robots)
        if self.scenario.control.slot_assignment == "min_travel":  # the rule leaves freedom
            pair_speed = np.maximum(np.minimum(at_start[:, :, None], at_slot[:, None]), 1e-3)
            probe = reform.bounds_from_model(speed, self.scenario.model)
            cost = reform.move_time_bound(
                shapes[:, None] - start[:, :, None], pair_speed,
                probe.v_min[..., None] * pair_speed / speed[:, None, None],
                probe.v_max[..., None], probe.max_heading)
            leaders = self.leader[envs]
            for e, b in enumerate(envs):
                self.slots[b] = reform.assign_slots(cost[e], leaders[e],
                                                    self.slots[b, leaders[e]])
            self.offset_target[envs] = np.take_along_axis(shapes, self.slots[envs][..., None], 1)
        return speed, turn, start, at_start, at_slot
