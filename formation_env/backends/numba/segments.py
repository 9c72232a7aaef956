"""Compiled segment loop of the leader-choice env (numba): ``LeaderSelectVecEnv._drive`` in one
call.

One call of :func:`drive` runs, for every driving environment, the paper's controller
(``kernels.reference_actions``), the plant and the zone tests (``kernels._advance_envs``, the
step of ``Simulation.step``), the evaluation (``kernels._evaluate_envs``, that of
``Simulation.evaluate``) and the segment's statistics, step after step, until the environment
enters a zone or its episode ends; only then does it return to Python, where the switch
(``Simulation._switch``), the decision and the plan set-up stay.  A second call resumes the
environments that entered a zone: it evaluates their entering step after the switch, adds it to
their statistics and stops (a decision, or the episode's end).

Nothing here is a formula: the step is kernels.py's, the offsets of planned re-formations are
:func:`formation_env.planning.reform.planned_axis` (its inputs gathered by :func:`planned_inputs`:
the one place this module depends on the plans), and
the statistics are the ones the Python loop of ``wrappers/leader.py`` keeps (its docstring),
written here in the same order of operations.  Environments are independent, so each runs its
whole segment on its own, in shares over a few threads (:func:`_run`; one thread per
environment: the same bits for any thread count): the same numbers as the batch stepping in lockstep
(``tests/test_leader.py`` compares both loops decision for decision on several scenarios).

Supported: the numba backend, every re-formation (``exchange``, ``planned``, ``blend``: the
blend's profile is tabulated by numpy before the call, :func:`blend_inputs`), no barrier filter
(``control.safety != "cbf"``); otherwise :func:`supports` is False and the env keeps its Python
loop (the reference the tests compare with).
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numba
import numpy as np

from formation_env.backends.numba import step as kernels
from formation_env.core import formation
from formation_env.planning import reform

# statuses of an environment after drive()
IDLE, ENTERED, ENDED, DECISION = 0, 1, 2, 3
REFORMS = ("exchange", "planned", "blend")  # control.reform, by its index in the loop
_EXCHANGE, _PLANNED, _BLEND = range(3)


def supports(sim, max_cycles) -> bool:
    """Whether :func:`drive` runs the segments of ``sim`` (else the Python loop does)."""
    ctl = sim.scenario.control
    if sim.backend != "numba" or ctl.safety == "cbf" or ctl.reform not in REFORMS:
        return False
    frames, _ = sim._frame_table()
    return len(frames) > max_cycles and frames.shape[0] > int(sim.steps.max())


def planned_inputs(sim):
    """The plan arrays :func:`drive` reads (``control.reform = "planned"``): the current
    plans' ``(start, target, duration, windows, switch_time)`` and those of the interrupted
    ones, still completing."""
    start, target, prior, windows, switched = sim.prior_plan
    return ((sim.offset_start, sim.offset_target, sim.reform_duration, sim.reform_windows,
             sim.switch_time), (start, target, prior, windows, switched))


def blend_inputs(sim):
    """The blend's profile (``formation.blend_profile``) of every environment at its steps from
    now until the blend is complete, ``(B, K, 4)``, and the step of row 0 ``(B,)``: the loop
    reads row ``steps - first`` (the last row beyond: the completed blend's)."""
    duration, dt, first = sim.scenario.control.reform_time, sim.dt, sim.steps.copy()
    if sim.scenario.control.reform != "blend":
        return np.zeros((len(first), 1, 4)), first
    count = int(np.ceil(duration / dt)) + 3
    elapsed = (first[:, None] + np.arange(count)) * dt - sim.switch_time[:, None]
    if not (elapsed[:, -1] >= duration).all():  # (a switch is never in the future)
        raise RuntimeError("blend_inputs: the blend's table ends before the blend")
    return np.stack(formation.blend_profile(elapsed, duration), -1), first


@kernels._inline
def _planned(b, time, plan, prior, offsets, rate1, rate2, rate3):
    """``Simulation.slot_offsets`` of environment ``b`` (planned re-formation) into the
    buffers; whether it has rates (a transition under way)."""
    start, target, duration, windows, switched = plan
    p_start, p_target, p_duration, p_windows, p_switched = prior
    N = duration.shape[1]
    elapsed, prior_elapsed = time[b] - switched[b], time[b] - p_switched[b]
    running = prior_running = False
    for i in range(N):
        running = running or elapsed < duration[b, i]
        prior_running = prior_running or prior_elapsed < p_duration[b, i]
    if not (running or prior_running):
        for i in range(N):
            offsets[b, i, 0], offsets[b, i, 1] = target[b, i, 0], target[b, i, 1]
        return False
    for i in range(N):
        for a in range(2):
            o, o1, o2, o3 = reform.planned_axis(
                start[b, i, a], target[b, i, a], elapsed, duration[b, i], windows[b, i, a, 0],
                windows[b, i, a, 1])
            if prior_running:  # an interrupted plan completes beside the new one
                q, q1, q2, q3 = reform.planned_axis(
                    p_start[b, i, a], p_target[b, i, a], prior_elapsed, p_duration[b, i],
                    p_windows[b, i, a, 0], p_windows[b, i, a, 1])
                o, o1, o2, o3 = o + (q - p_target[b, i, a]), o1 + q1, o2 + q2, o3 + q3
            offsets[b, i, a], rate1[b, i, a], rate2[b, i, a], rate3[b, i, a] = o, o1, o2, o3
    return True


def _make_drive(formulas):
    def _drive(driving, resume, sim_arrays, advance_constants, evaluate_constants, weights,
               controller, reform_mode, plan, prior, blend, wrapper, stats, status,
               entry_zone):
        """The loop of :func:`drive` (its arguments packed in tuples)."""
        assert formulas  # the sources' digest: in the closure, so in numba's cache key
        (state, memo, obs, time, steps, current_zone, active_zone, leader, mbar_v, mbar_w, coriolis,
         viscous, coulomb, disturbance, frame_table, offset_target, switch_time) = sim_arrays
        (num_robots, num_tasks, k1, k2, k3, K1, K2, gain, reach_c, nominal_mbar_v, nominal_mbar_w,
         nominal_coriolis, wheel_radius, half_axle, d_c, torque_limit) = controller
        (d, zone_flags, task_led_table, high, body_gap, reach, path_end, terminate_on_collision) = (
            evaluate_constants)
        w_formation, w_separation, w_task, w_collision, thr, safe, dt, max_cycles = wrapper
        (reward, fe_sum, seg_steps, held_steps, last_above, final_fe, min_sep, hit, terminated,
         truncated) = stats
        B, N = state.shape[0], state.shape[1]
        low = -high
        torque, action = np.zeros((B, N, 2)), np.zeros((B, N, 2))
        offsets, rate1, rate2, rate3 = (np.zeros((B, N, 2)), np.zeros((B, N, 2)),
                                        np.zeros((B, N, 2)), np.zeros((B, N, 2)))
        switch_zone, entered = np.empty(B, np.int64), np.zeros(B, np.bool_)
        # the evaluation writes its observations into the wrapper's own (obs), not a new array
        (_, rewards, separations, min_separation, gaps, collision, robot_collision, tracking,
         formation_error, intrusion, task_led, path_complete) = kernels._evaluation_outputs(
            B, N, obs.shape[2])
        memo_flat = memo.reshape(3, B * N)
        advance_inputs = (state, memo_flat, torque, time, steps, active_zone, mbar_v, mbar_w,
                          coriolis, viscous, coulomb, disturbance)
        advance_outputs = (state, time, current_zone, switch_zone, entered)  # in place
        evaluate_outputs = (obs, rewards, separations, min_separation, gaps, collision,
                            robot_collision, tracking, formation_error, intrusion, task_led,
                            path_complete)
        for b in range(B):
            if not driving[b]:
                continue
            stepped = not resume[b]  # a resumed env has stepped and switched: evaluate it
            while True:
                if stepped:
                    # ReferencePolicy.act, as env.py applies it: float32 actions, then float64
                    act = kernels.reference_actions(
                        obs[b], num_robots, num_tasks, k1, k2, k3, K1, K2, gain, reach_c,
                        nominal_mbar_v, nominal_mbar_w, nominal_coriolis, wheel_radius, half_axle,
                        d_c, torque_limit)
                    for i in range(N):
                        for k in range(2):
                            action[b, i, k] = np.float64(act[i, k])
                            torque[b, i, k] = action[b, i, k] * torque_limit
                    kernels._advance_envs(b, b + 1, advance_inputs, advance_constants,
                                          advance_outputs)
                    if entered[b]:  # the switch is Python's (Simulation._switch)
                        status[b], entry_zone[b] = ENTERED, switch_zone[b]
                        break
                # Simulation.slot_offsets, then Simulation.evaluate
                if reform_mode == _PLANNED:
                    has_rates = _planned(b, time, plan, prior, offsets, rate1, rate2, rate3)
                elif reform_mode == _BLEND:
                    profile, first = blend
                    row = min(steps[b] - first[b], profile.shape[1] - 1)
                    s, r1, r2, r3 = (profile[b, row, 0], profile[b, row, 1], profile[b, row, 2],
                                     profile[b, row, 3])
                    for i in range(N):
                        for a in range(2):
                            (offsets[b, i, a], rate1[b, i, a], rate2[b, i, a],
                             rate3[b, i, a]) = formation.blend_offset(
                                plan[0][b, i, a], offset_target[b, i, a], s, r1, r2, r3)
                    has_rates = True
                else:  # the instant exchange: the target offsets
                    has_rates = False
                    for i in range(N):
                        offsets[b, i, 0], offsets[b, i, 1] = offset_target[b, i, 0], \
                            offset_target[b, i, 1]
                collision[b] = False
                for i in range(N):
                    robot_collision[b, i] = False
                kernels._evaluate_envs(
                    b, b + 1, (state, memo_flat, frame_table, steps, offsets, rate1, rate2, rate3,
                               leader, active_zone, time, switch_time, action),
                    (has_rates, d, zone_flags, task_led_table, low, high, body_gap, reach, path_end,
                     terminate_on_collision), kernels._weights(weights), evaluate_outputs)
                # the segment's statistics (LeaderSelectVecEnv._drive's Python loop)
                fe, sep = formation_error[b], min_separation[b]
                gap = safe - sep
                gap = gap if (gap >= 0.0 or gap != gap) else 0.0  # np.maximum(gap, 0.0)
                cost = w_formation * fe
                cost += w_separation * gap * gap
                cost += w_task * (0.0 if task_led[b] else 1.0)
                cost *= dt
                cost += w_collision * (1.0 if collision[b] else 0.0)
                term = path_complete[b] or (terminate_on_collision and collision[b])
                trunc = not term and steps[b] >= max_cycles
                ended = term or trunc
                held = stepped or ended  # the entering step measures the next formation
                reward[b] -= cost
                fe_sum[b] += fe
                m = min_sep[b]
                min_sep[b] = m if (m <= sep or m != m) else sep  # np.minimum
                hit[b] = hit[b] or collision[b]
                seg_steps[b] += 1
                if held:
                    if not fe < thr:
                        last_above[b] = held_steps[b]
                    final_fe[b] = fe
                    held_steps[b] += 1
                if ended:
                    terminated[b], truncated[b], status[b] = term, trunc, ENDED
                    break
                if not stepped:
                    status[b] = DECISION
                    break
                stepped = True

    return _drive


# (error_model "numpy": a plan's division by a duration of 0, discarded by its select, is no error)
# numba's cache of a function sees changes to its own file only: the loop is a closure over a
# digest of every source it compiles in (kernels.FORMULAS: the formula modules), as kernels' are
_SOURCES = int.from_bytes(hashlib.sha256(b"".join(
    Path(m.__file__).read_bytes() for m in (kernels, reform))).digest()[:7], "little")
_drive = numba.njit(cache=True, nogil=True, error_model="numpy")(
    _make_drive(kernels.FORMULAS ^ _SOURCES))
_pool = None  # (pid, ThreadPoolExecutor): the threads that run shares of the environments


def _run(driving, *args):
    """:func:`_drive` of the environments ``driving``, in shares over :func:`kernels.threads`
    Python threads (the loop releases the GIL; every environment is computed by one thread, so
    the bits are the same for any count), serially in a forked process or for one env."""
    global _pool
    ids = np.flatnonzero(driving)
    count = 1 if kernels._forked else min(kernels.threads(), len(ids))
    if count <= 1:
        return _drive(driving, *args)
    if _pool is None or _pool[0] != os.getpid() or _pool[1]._max_workers < count:
        _pool = os.getpid(), ThreadPoolExecutor(count, thread_name_prefix="segments")
    shares = []
    for k in range(count):  # interleaved: each share gets long and short segments alike
        share = np.zeros_like(driving)
        share[ids[k::count]] = True
        shares.append(share)
    for done in [_pool[1].submit(_drive, share, *args) for share in shares]:
        done.result()


def drive(venv, driving, resume, stats, status, entry_zone):
    """Run :func:`_drive` for ``venv`` (a :class:`LeaderSelectVecEnv`): environments
    ``driving (B,)`` bool until each enters a zone (``status`` ``ENTERED``, its zone in
    ``entry_zone``) or ends (``ENDED``); those with ``resume`` evaluate the step that entered
    and stop (``DECISION`` or ``ENDED``).  ``stats``: the segment's arrays, updated in place."""
    sim = venv.sim
    ctl = sim.scenario.control
    params, _, torque_limit = venv.policy._params()
    p, g = params["nominal"], params["gains"]
    controller = (params["num_robots"], params["num_tasks"], *map(float, g.k), *map(float, g.K),
                  float(g.repulsion_gain), float(g.repulsion_range), float(p.mbar_v),
                  float(p.mbar_w), float(p.coriolis), float(p.wheel_radius), float(p.half_axle),
                  float(p.d), float(torque_limit))
    terms, plant = sim._plant_terms, sim.plant
    (d, zone_flags, task_led, high, _, body_gap, reach, path_end, weights,
     terminate) = sim._evaluate_constants
    plan, prior = planned_inputs(sim)  # (the plans read only when planned)
    frames, _ = sim._frame_table()
    sim_arrays = (sim.state, sim._heading, venv._sim_obs, sim.time, sim.steps, sim.current_zone,
                  sim.active_zone, sim.leader, plant.mbar_v, plant.mbar_w, plant.coriolis,
                  plant.viscous, plant.coulomb, sim.disturbance, frames, sim.offset_target,
                  sim.switch_time)
    w = venv.w
    wrapper = (w["formation"], w["separation"], w["task"], w["collision"],
               venv.settle_threshold, venv.safe_distance, venv.dt, int(venv.max_cycles))
    _run(driving, resume, sim_arrays,
           (terms["coriolis_on"], terms["friction_on"], *sim._advance_constants),
           (d, zone_flags, task_led, high, body_gap, reach, path_end, bool(terminate)), weights,
           controller, REFORMS.index(ctl.reform), plan, prior, blend_inputs(sim), wrapper, stats,
           status, entry_zone)
