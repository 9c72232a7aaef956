"""The numba backend: :mod:`formation_env.backends`'s entry points on the compiled loops of
:mod:`.step` (the step, the evaluation, the one-pass transition), :mod:`.barrier` and
:mod:`.planner`, with the packing of their arguments (C-contiguous float64 arrays and the
simulation's constants, as the numpy code computes them)."""

from __future__ import annotations

import numpy as np

from formation_env import checks
from formation_env.backends.numba import step as kernels
from formation_env.core import rng, safety
from formation_env.planning import reform

# a PCG64's next_double (its address): transition() takes one even when it draws nothing
_NEXT_DOUBLE = rng.next_double_address(np.random.PCG64(0))
# the keys of Simulation.measurements, in the order kernels.evaluate returns them
MEASUREMENTS = ("separations", "min_separation", "body_gap", "collision", "robot_collision",
                "tracking_error", "formation_error", "intrusion", "task_led", "path_complete")
# those that transition returns (the batched env's infos), in kernels.step's order
STEP_MEASUREMENTS = ("min_separation", "collision", "tracking_error", "formation_error",
                     "task_led")


class NumbaBackend:
    """See :mod:`formation_env.backends` for the entry points.  ``advance_constants`` and
    ``evaluate_constants``: the kernels' constant arguments; ``heading (3, B, N)``: the memo
    of the headings' cosines and sines (``kernels._cos_sin``)."""

    name = "numba"
    fuses = True  # transition: one compiled pass, under Simulation.fused's rules

    def __init__(self, sim):
        s, p = sim.scenario, sim.nominal
        B, N = sim.num_envs, sim.num_robots
        zone_bounds = tuple(np.concatenate(b, -1).T.copy()  # (4, Z) each
                            for b in (sim.zone_bounds, sim.switch_bounds))
        self.advance_constants = (
            sim.disturbed, sim.torque_limit, float(p.wheel_radius), float(p.half_axle),
            float(p.d), sim.dt, sim.substeps, *zone_bounds, bool(s.control.switch_margin))
        self.evaluate_constants = (
            sim.d, sim.zone_flags, sim.task_led, sim.observation_high, sim.obs_size,
            2 * s.model.body_radius, sim.gains.repulsion_range, sim.path_end,
            np.array(sim.reward_weights, dtype=float), bool(s.terminate_on_collision))
        self._step_constants = self.evaluate_constants[1:]  # (d is in advance_constants)
        self._no_rates = np.zeros((1, 1, 2))
        self.heading = np.full((3, B, N), np.nan)
        self._pointers = rng.PointerTable()
        self._no_rngs = np.zeros(B, dtype=np.uintp)  # transition without compiled draws
        self._drawn = np.empty((B, rng.DISTURBANCE_DRAWS * N))  # transition's compiled draws

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_drawn")  # scratch, made anew
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._drawn = np.empty((len(self._no_rngs), self.heading.shape[2]
                                * rng.DISTURBANCE_DRAWS))

    def kernel_array(self, sim, values, width):
        """``values`` as the kernels take them: C-contiguous float64 ``(B, N, width)``."""
        shape = (sim.num_envs, sim.num_robots, width)
        if (type(values) is np.ndarray and values.dtype == np.float64 and values.shape == shape
                and values.flags.c_contiguous):
            return values
        return np.ascontiguousarray(np.broadcast_to(values, shape), dtype=np.float64)

    def advance(self, sim, torque):
        s, p = sim.s, sim.s.plant
        terms = s.plant_terms
        s.state, s.time, s.current_zone, now, entered = kernels.advance(
            s.state, self.heading, self.kernel_array(sim, torque, 2), s.time, s.steps,
            s.active_zone, p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb,
            terms["coriolis_on"], terms["friction_on"], s.disturbance, *self.advance_constants)
        return now, entered

    def evaluate(self, sim, action):
        s = sim.s
        offsets, *rates = sim.slot_offsets()
        has_rates = rates[0] is not None
        rates = rates if has_rates else [self._no_rates] * 3
        obs, rewards, *values = kernels.evaluate(
            s.state, self.heading, *sim.frame_table(), offsets, *rates, has_rates, s.leader,
            s.active_zone, s.time, s.switch_time, self.kernel_array(sim, action, 2),
            *self.evaluate_constants)
        return obs, dict(zip(MEASUREMENTS, values, strict=True)), rewards

    def transition(self, sim, action, max_cycles, name="actions"):
        """:meth:`Simulation.transition` (its docstring) by ``kernels.step``."""
        if not sim.fused:
            raise ValueError("transition: needs Simulation.fused; use step, evaluate and reset")
        table = self.rng_table(sim)
        addresses, next_double, compiled = (
            (self._no_rngs, _NEXT_DOUBLE, False) if table is None else table)
        s, p = sim.s, sim.s.plant
        terms = s.plant_terms
        while True:  # the frame table is extended only when a step needs a row past its end
            (ready, end, info, switches, ended, obs, rewards, terminated, truncated, final,
             *values) = kernels.step(
                s.state, self.heading, action, s.time, s.steps, s.current_zone, s.active_zone,
                p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb, terms["coriolis_on"],
                terms["friction_on"], s.disturbance, *self.advance_constants,
                sim.frames_to(1), s.leader, s.slots, s.offset_start, s.offset_target,
                s.switch_time, s.prior_leader, s.prior_slots, sim.specialist,
                sim.shape_offsets, *self._step_constants, max_cycles,
                *sim.restart_template(), next_double, addresses, self._drawn)
            if ready:
                break
            checks.finite_batch(action, name)  # raises if the kernel stopped for an action
            last = int(s.steps.max()) + 1
            if last >= sim.frame_table_limit:
                raise ValueError("transition: needs fewer than FRAME_TABLE_LIMIT steps; use "
                                 "step, evaluate and reset")
            sim.frames_to(last)
        dt = sim.dt
        events = sim.switch_events([(b, k * dt, k, z0, z1, l0, l1)
                                    for b, k, z0, z1, l0, l1 in switches.tolist()])
        if len(ended) and (sim.disturbed or not compiled):
            missing = addresses[ended] == 0  # drawn one by one
            if sim.disturbed:
                u = self._drawn[ended]
                if missing.any():
                    u[missing] = sim.uniforms(ended[missing], None, u.shape[1])
                sim.draw_disturbance(ended, u=u)
            elif missing.any():  # nothing to use: the streams move on
                sim.uniforms(ended[missing], None, self._drawn.shape[1])
        return (obs, dict(zip(STEP_MEASUREMENTS, values, strict=True)), rewards, terminated,
                truncated, end, info, events, final, ended)

    def filter_torque(self, *args):
        """:func:`formation_env.core.safety.filter_torque`, compiled (``barrier.py``)."""
        return safety.filter_torque(*args, compiled=True)

    def plan(self, *args):
        """:func:`formation_env.planning.reform.plan` with its compiled loops."""
        return reform.plan(*args, compiled=True)

    def rng_table(self, sim):
        """:class:`formation_env.core.rng.PointerTable` of the simulation's generators; None
        under ``NUMBA_DISABLE_JIT`` (nothing compiled to draw with) or without a PCG64."""
        if kernels.numba.config.DISABLE_JIT:
            return None
        return self._pointers(sim.np_random, sim.num_envs)

    def uniforms(self, sim, ids, count):
        """``(len(ids), count)`` draws by one compiled call (``kernels.uniforms``: the same
        numbers, the generators advanced the same) when each generator is a distinct PCG64,
        else None."""
        table = self.rng_table(sim)
        if table is not None:
            addresses = table[0][ids]
            if addresses.all():
                return kernels.uniforms(table[1], addresses, count)
        return None
