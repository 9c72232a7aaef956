"""The numpy backend: a step as array code over ``(B, N, ...)``, the formulas of
``formation_env.core`` called on whole arrays (the reference the numba backend equals)."""

from __future__ import annotations

import numpy as np

from formation_env.core import geometry, robot, safety
from formation_env.planning import reform


class NumpyBackend:
    """See :mod:`formation_env.backends` for the entry points."""

    name = "numpy"
    fuses = False  # no one-pass transition

    def __init__(self, sim):
        pass

    def advance(self, sim, torque):
        """One ``dt`` of every environment under wheel torques ``(B, N, 2)`` [N m]: the plant
        (saturation, disturbance, RK4), then ``current_zone`` from the formation centres.
        Returns the zones that count for a switch (``current_zone``, or the zones shrunk by
        ``switch_margin``) and whether each environment entered a new one."""
        s = sim.s
        bias, amp, freq, phase = np.moveaxis(s.disturbance, 2, 0)
        applied = robot.applied_torque(torque, sim.torque_limit, bias, amp, freq, phase,
                                       s.time[:, None, None], sim.disturbed)
        s.state = robot.rk4_step(s.state, applied, s.plant, sim.dt, sim.substeps,
                                 **s.plant_terms)
        s.steps += 1
        s.time = s.steps * sim.dt
        centre = geometry.formation_centre(s.state[..., :2])
        s.current_zone = geometry.zone_index(centre, *sim.zone_bounds)
        now = (geometry.zone_index(centre, *sim.switch_bounds)
               if sim.scenario.control.switch_margin else s.current_zone)
        return now, (now != geometry.NO_ZONE) & (now != s.active_zone)

    def evaluate(self, sim, action):
        """:meth:`Simulation.evaluate`: one snapshot, its measurements, observations, rewards."""
        snap = sim.snapshot()
        m = sim.measurements(snap)
        return sim.observations(snap), m, sim.rewards(m, action)

    def transition(self, sim, action, max_cycles, name="actions"):
        raise ValueError("transition: needs Simulation.fused; use step, evaluate and reset")

    def filter_torque(self, *args):
        """:func:`formation_env.core.safety.filter_torque` in numpy."""
        return safety.filter_torque(*args, compiled=False)

    def plan(self, *args):
        """:func:`formation_env.planning.reform.plan` in numpy."""
        return reform.plan(*args, compiled=False)

    def uniforms(self, sim, ids, count):
        """None: the draws are made one generator at a time."""
        return None

    def rng_table(self, sim):
        return None
