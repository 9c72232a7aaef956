"""Compiled step (numba): loops over environments and robots around the numpy code's formulas.

Every number of a step is defined once, by the per-element functions of ``robot.py``,
``control.py``, ``formation.py``, ``zones.py`` and ``measures.py`` (``ops.elementwise``): the
numpy backend calls them on whole arrays, and the loops below call the very same functions on
one robot at a time, compiled by numba.  This module holds only what is not a formula: the
loops, the memory layout, the memo of the headings' cosines and sines, and the sums over
robots in the project's order (sequential, as ``ops.sequential_sum``).  One call integrates the
batch (:func:`advance`) and one evaluates it (:func:`evaluate`); the batched env's
:func:`step` does both in one pass per chunk of environments, with the leader switches, episode
ends and autoresets between them.

The environments run in parallel over the cores (numba ``prange``) when the batch is large
enough (:data:`PARALLEL_MIN_ROBOTS`); each environment's numbers are computed by one thread
in a fixed order, so they are the same bits for every thread count (``numba.set_num_threads``;
a forked process steps serially).  Each driver has a serial and a parallel kernel, and both
call one compiled function per chunk of environments (:func:`_step_envs`, ``_advance_chunk``,
:func:`_evaluate_chunk`): the same machine code, compiled once, and a parallel region with
nothing in it but the ``prange`` (numba makes an array expression or ``np.zeros`` in a
parallel kernel a region of its own).  ``tests/test_kernels.py`` checks the equality with the
numpy backend on every scenario feature.

Caching: numba's cache of a function is invalidated by changes to its own file only, not to the
files of the functions it calls, so the drivers are closures over a digest of the formula
modules' sources (:data:`FORMULAS`), which is part of numba's cache key.
"""

from __future__ import annotations

import ctypes
import hashlib
import math
import os
from pathlib import Path

import numba
import numpy as np
from llvmlite import ir
from numba.extending import intrinsic

from formation_env.core import control, formation, measures, ops, robot, spec, zones

# compiled into the drivers, never cached on their own (their cache would not see the formulas);
# the per-chunk functions inlined, as their calls with many arrays cost reference counts
_inner = numba.njit(nogil=True)
_inline = numba.njit(nogil=True, inline="always")
# observation columns (spec.py), as globals numba compiles in as constants
(_V, _OMEGA, _E1, _E2, _SIN_E3, _COS_E3, _V_R, _OMEGA_R, _DV_R, _DOMEGA_R) = (
    spec.OWN_COLUMN[k] for k in ("v", "omega", "e1", "e2", "sin_e3", "cos_e3", "v_r", "omega_r",
                                 "dv_r", "domega_r"))
_IS_LEADER, _HAS_SKILL = spec.IS_LEADER, spec.HAS_SKILL
_DX, _DY, _DVX, _DVY = (spec.NEIGHBOUR_COLUMN[k] for k in ("dx", "dy", "dvx", "dvy"))
_BLOCK = spec.NEIGHBOUR_SIZE
_OWN_SIZE = spec.OWN_SIZE

# below this many robots in a batch (B x N) the step runs on one thread: waking the others
# (~10 us a parallel region, one per step of the batched env) costs more than it saves on a
# step of ~150 us or less (the result is the same bits either way)
PARALLEL_MIN_ROBOTS = 1024

_FORMULA_MODULES = (ops, robot, control, formation, zones, measures, spec)
FORMULAS = int.from_bytes(hashlib.sha256(b"".join(
    Path(m.__file__).read_bytes() for m in _FORMULA_MODULES)).digest()[:7], "little")


# --- helpers (not formulas) ----------------------------------------------------------------------


@_inner
def _sequential_sum(a):
    """``ops.sequential_sum`` of a 1-D array: left to right from its first term (0 for none)."""
    if a.shape[0] == 0:
        return 0.0
    total = a[0]
    for k in range(1, a.shape[0]):
        total += a[k]
    return total


@_inner
def _cos_sin(memo, r, th):
    """``(cos th, sin th)`` of robot ``r`` (``b * N + i``), remembered in ``memo (3, B * N)``
    rows ``(theta, cos, sin)``: a step's end, the evaluation after it and the next step's first
    RK4 stage need the same ones (keyed by the exact angle, so the memo cannot go stale)."""
    key = memo[0, r]
    if key != th or (th == 0.0 and math.copysign(1.0, key) != math.copysign(1.0, th)):
        memo[0, r], memo[1, r], memo[2, r] = th, ops.cos(th), ops.sin(th)  # sin(-0) = -0
    return memo[1, r], memo[2, r]


@_inner
def _zone_of(cx, cy, bounds):
    """``zones.zone_index`` of one point; ``bounds (4, Z)``."""
    for z in range(bounds.shape[1]):
        if zones.contains(cx, cy, bounds[0, z], bounds[1, z], bounds[2, z], bounds[3, z]):
            return z
    return -1


@intrinsic
def _next_double(typingctx, function, state):
    """``function(state)`` for the addresses (integers) of a bit generator's C ``double
    next_double(void *state)`` and of its state: numba types a ctypes function argument in
    Python at every call, an integer in C."""
    def codegen(context, builder, signature, args):
        pointer = ir.IntType(8).as_pointer()
        call = builder.inttoptr(args[0], ir.FunctionType(ir.DoubleType(), [pointer]).as_pointer())
        return builder.call(call, [builder.inttoptr(args[1], pointer)])
    return numba.types.float64(function, state), codegen


@_inner  # a call: in a parallel kernel an array expression is a parallel region of its own
def _negative(a):
    return -a


@_inner
def _weights(w):
    """:class:`measures.RewardWeights` from its fields in an array (numba types a namedtuple
    argument in Python, ~9 us a call; an array in C)."""
    return measures.RewardWeights(w[0], w[1], w[2], w[3], w[4], w[5], w[6], w[7])


assert len(measures.RewardWeights._fields) == 8  # the fields _weights reads


# --- advance: Simulation.step --------------------------------------------------------------------


@_inline
def _advance_envs(first, stop, inputs, constants, outputs):
    """Environments ``first`` to ``stop - 1`` of :func:`advance` (its arguments packed in
    tuples: unpacked once per chunk of environments, not per environment)."""
    state, memo, torque, time, steps, active_zone, mbar_v, mbar_w, coriolis, viscous, coulomb, \
        dist = inputs
    (coriolis_on, friction_on, disturbed, torque_limit, wheel_radius, half_axle, d, dt, substeps,
     zone_bounds, switch_bounds, use_margin) = constants
    out, new_time, current, switch_zone, entered = outputs
    N = state.shape[1]
    h = dt / substeps
    for b in range(first, stop):
        sum_x = sum_y = 0.0
        for i in range(N):
            tr = robot.applied_torque(torque[b, i, 0], torque_limit, dist[b, i, 0, 0],
                                      dist[b, i, 1, 0], dist[b, i, 2, 0], dist[b, i, 3, 0], time[b],
                                      disturbed)
            tl = robot.applied_torque(torque[b, i, 1], torque_limit, dist[b, i, 0, 1],
                                      dist[b, i, 1, 1], dist[b, i, 2, 1], dist[b, i, 3, 1], time[b],
                                      disturbed)
            force_v, force_w = robot.wheel_force(tr, tl, wheel_radius, half_axle)
            x, y, th, v, w = (state[b, i, 0], state[b, i, 1], state[b, i, 2], state[b, i, 3],
                              state[b, i, 4])
            for sub in range(substeps):
                if sub == 0:  # the memo holds the state's own heading
                    c, s = _cos_sin(memo, b * N + i, th)
                else:
                    c, s = ops.cos(th), ops.sin(th)
                x, y, th, v, w = robot.rk4_substep(
                    x, y, th, v, w, c, s, force_v, force_w, mbar_v[b, i], mbar_w[b, i],
                    coriolis[b, i], viscous[b, i], coulomb[b, i], half_axle, d, h, coriolis_on,
                    friction_on)
            th = robot.wrap_angle(th)
            _cos_sin(memo, b * N + i, th)  # for evaluate and the next step
            out[b, i, 0], out[b, i, 1], out[b, i, 2], out[b, i, 3], out[b, i, 4] = x, y, th, v, w
            # the sums of zones.formation_centre, in robot order (ops.sequential_sum)
            sum_x, sum_y = (x, y) if i == 0 else (sum_x + x, sum_y + y)
        steps[b] += 1
        new_time[b] = steps[b] * dt
        # Simulation._update_zones: zones.formation_centre (eq 27), zones.zone_index
        cx, cy = sum_x / N, sum_y / N
        current[b] = _zone_of(cx, cy, zone_bounds)
        now = _zone_of(cx, cy, switch_bounds) if use_margin else current[b]
        switch_zone[b] = now
        entered[b] = now != -1 and now != active_zone[b]


# the serial and the parallel kernel call it: compiled once, the same machine code
_advance_chunk = _inner(_advance_envs.py_func)


def _make_advance(parallel, formulas):
    def advance(state, heading, torque, time, steps, active_zone, mbar_v, mbar_w, coriolis,
                viscous, coulomb, coriolis_on, friction_on, disturbance, disturbed, torque_limit,
                wheel_radius, half_axle, d, dt, substeps, zone_bounds, switch_bounds,
                use_margin, chunks):
        """:meth:`Simulation.step` (clip, disturbance, RK4 with friction, angle wrap), then the
        zone tests of ``_update_zones``.  ``heading``: the memo of :func:`_cos_sin`.  Returns
        the new ``state (B, N, 5)`` and ``time (B,)``, the zone of each formation centre, the
        zone that counts for a switch (``switch_bounds`` if ``use_margin``) and whether that
        is a new zone ``(B,)``; increments ``steps`` in place."""
        B, N = state.shape[0], state.shape[1]
        memo = heading.reshape(3, B * N)
        out = np.empty_like(state)
        new_time = np.empty(B)
        current, switch_zone = np.empty(B, np.int64), np.empty(B, np.int64)
        entered = np.empty(B, np.bool_)  # (every env's written; np.zeros: a parallel region)
        assert formulas  # the formulas' digest: in the closure, so in numba's cache key
        size = -(-B // chunks) if parallel else B  # chunks of envs, one prange iteration each
        count = -(-B // size)
        for chunk in numba.prange(count):  # (the tuples in the chunk: see step)
            inputs = (state, memo, torque, time, steps, active_zone, mbar_v, mbar_w, coriolis,
                      viscous, coulomb, disturbance)
            constants = (coriolis_on, friction_on, disturbed, torque_limit, wheel_radius,
                         half_axle, d, dt, substeps, zone_bounds, switch_bounds, use_margin)
            outputs = (out, new_time, current, switch_zone, entered)
            _advance_chunk(chunk * size, min(B, (chunk + 1) * size), inputs, constants, outputs)
        return out, new_time, current, switch_zone, entered

    return numba.njit(cache=True, nogil=True, parallel=parallel)(advance)


# --- evaluate: Simulation.snapshot, observations, measurements and rewards -----------------------


@_inline
def _evaluate_envs(first, stop, inputs, constants, weights, outputs):
    """Environments ``first`` to ``stop - 1`` of :func:`evaluate` (its arguments packed in
    tuples: unpacked once per chunk of environments, not per environment)."""
    (state, memo, frame_table, frame_rows, offsets, rate1, rate2, rate3, leader, active_zone,
     time, switch_time, action) = inputs
    (has_rates, d, zone_flags, task_led_table, low, high, body_gap, reach, path_end,
     terminate_on_collision) = constants
    (obs, rewards, separations, min_separation, gaps, collision, robot_collision, tracking,
     formation_error, intrusion, task_led, path_complete) = outputs
    N = state.shape[1]
    scratch, depth2 = np.empty((11, N)), np.empty(N * (N - 1) // 2)  # per robot, per pair
    c, s, px, py, vx, vy, body_x, body_y, err_x, err_y, shape_sq = (
        scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5], scratch[6],
        scratch[7], scratch[8], scratch[9], scratch[10])
    for b in range(first, stop):
        r = frame_rows[b]  # the frame's row (scalars: a view per environment costs more)
        p0x, p0y, p1x, p1y, p2x, p2y, p3x, p3y = (
            frame_table[r, 0], frame_table[r, 1], frame_table[r, 2], frame_table[r, 3],
            frame_table[r, 4], frame_table[r, 5], frame_table[r, 6], frame_table[r, 7])
        curved = frame_table.shape[1] > 10
        general = curved or has_rates
        fc, fs = frame_table[r, 8], frame_table[r, 9]
        w, w1, w2 = ((frame_table[r, 10], frame_table[r, 11], frame_table[r, 12]) if curved
                     else (0.0, 0.0, 0.0))
        lead = leader[b]
        zone = active_zone[b] if active_zone[b] >= 0 else zone_flags.shape[0] - 1
        n_flags = zone_flags.shape[2]
        first_neighbour = _HAS_SKILL + n_flags  # after has_skill and the task one-hot
        # a rigid motion at the path's velocity (formation.slot_curve): one reference speed for all
        speed, w_r, dv_r, dw_r = formation.reference_speed(p1x, p1y), 0.0, 0.0, 0.0
        rc, rs = formation.unit_tangent(p1x, p1y)
        for i in range(N):
            # Simulation.reference_state: formation.slot_curve (eq 23), unicycle_reference
            ox, oy = offsets[b, i, 0], offsets[b, i, 1]
            x0, y0 = formation.slot_point(p0x, p0y, fc, fs, ox, oy)
            if general:
                if has_rates:
                    o1x, o1y = rate1[b, i, 0], rate1[b, i, 1]
                    o2x, o2y = rate2[b, i, 0], rate2[b, i, 1]
                    o3x, o3y = rate3[b, i, 0], rate3[b, i, 1]
                else:
                    o1x = o1y = o2x = o2y = o3x = o3y = 0.0
                x1, y1, x2, y2, x3, y3 = formation.slot_rates(
                    p1x, p1y, p2x, p2y, p3x, p3y, fc, fs, w, w1, w2, ox, oy, o1x, o1y, o2x, o2y,
                    o3x, o3y)
                speed, w_r, dv_r, dw_r = formation.reference_rates(x1, y1, x2, y2, x3, y3)
                rc, rs = formation.unit_tangent(x1, y1)
            ref_x, ref_y = formation.reference_point(x0, y0, rc, rs, d)
            # Simulation.snapshot: heading, body centre and the reference point's velocity (eq 7)
            th, v, om = state[b, i, 2], state[b, i, 3], state[b, i, 4]
            ci, si = _cos_sin(memo, b * N + i, th)
            c[i], s[i] = ci, si
            px[i], py[i] = state[b, i, 0], state[b, i, 1]
            body_x[i], body_y[i] = robot.body_centre(px[i], py[i], ci, si, d)
            vx[i], vy[i] = robot.point_velocity(ci, si, v, om, d)
            # Simulation.observe, own columns (eq 22)
            e1, e2 = control.to_body(ci, si, ref_x - px[i], ref_y - py[i])
            sin_e3, cos_e3 = control.heading_error(ci, si, rc, rs)
            # float32 now, clipped below (Simulation.observations)
            obs[b, i, _V], obs[b, i, _OMEGA], obs[b, i, _E1], obs[b, i, _E2] = v, om, e1, e2
            obs[b, i, _SIN_E3], obs[b, i, _COS_E3] = sin_e3, cos_e3
            obs[b, i, _V_R], obs[b, i, _OMEGA_R], obs[b, i, _DV_R] = speed, w_r, dv_r
            obs[b, i, _DOMEGA_R], obs[b, i, _IS_LEADER] = dw_r, 1.0 if i == lead else 0.0
            for k in range(n_flags):  # has_skill, then the task one-hot
                obs[b, i, _HAS_SKILL + k] = zone_flags[zone, i, k]
            err_x[i], err_y[i] = px[i] - ref_x, py[i] - ref_y
        # Simulation._neighbours: R_i^T (P_j - P_i) and its rate, j != i in order
        for i in range(N):
            ci, si, xi, yi, vxi, vyi = c[i], s[i], px[i], py[i], vx[i], vy[i]  # (held: stores
            for j in range(N):  # to obs might alias them, for all the compiler knows)
                if j == i:
                    continue
                col = first_neighbour + _BLOCK * (j if j < i else j - 1)
                dx, dy = control.to_body(ci, si, px[j] - xi, py[j] - yi)
                dvx, dvy = control.to_body(ci, si, vx[j] - vxi, vy[j] - vyi)
                obs[b, i, col + _DX], obs[b, i, col + _DY] = dx, dy
                obs[b, i, col + _DVX], obs[b, i, col + _DVY] = dvx, dvy
            # Simulation.observations: clip into the bounds (a loop the compiler vectorises)
            for k in range(obs.shape[2]):
                obs[b, i, k] = ops.clip(obs[b, i, k], low[k], high[k])
        # Simulation.measurements: pairs (i < j) in np.triu_indices order
        nearest, nan = np.inf, False
        p = 0
        for i in range(N):
            for j in range(i + 1, N):
                sep = measures.distance(px[i] - px[j], py[i] - py[j])
                gap = measures.distance(body_x[i] - body_x[j], body_y[i] - body_y[j]) - body_gap
                separations[b, p], gaps[b, p] = sep, gap
                if gap < 0.0:
                    collision[b] = True
                    robot_collision[b, i] = robot_collision[b, j] = True
                nan = nan or sep != sep
                nearest = min(nearest, sep)
                depth2[p] = measures.intrusion(sep, reach)
                p += 1
        min_separation[b] = np.nan if nan else nearest
        for i in range(N):
            # intrusion: i's pairs with the robots j != i in index order, as ops.sequential_sum;
            # pair (j, i) of j < i is at row(j) + i - j - 1 (np.triu_indices order), row(j + 1)
            # = row(j) + N - j - 1, and the pairs (i, j > i) follow row(i)
            total, row = 0.0, 0
            for j in range(i):
                term = depth2[row + i - j - 1]
                total = term if j == 0 else total + term
                row += N - j - 1
            for j in range(i + 1, N):
                term = depth2[row + j - i - 1]
                total = term if (i == 0 and j == 1) else total + term
            intrusion[b, i] = total
            shape_sq[i] = measures.squared(err_x[i] - err_x[lead], err_y[i] - err_y[lead])
            tracking[b, i] = measures.distance(err_x[i], err_y[i])
        fe = formation_error[b] = measures.formation_error(_sequential_sum(shape_sq), N)
        led = task_led[b] = task_led_table[zone, lead]
        path_complete[b] = time[b] >= path_end
        # Simulation.rewards
        crashed = terminate_on_collision and collision[b]
        for i in range(N):
            rewards[b, i] = measures.reward(
                tracking[b, i], fe, intrusion[b, i], robot_collision[b, i],
                measures.effort(action[b, i, 0], action[b, i, 1]), 1.0 if led else 0.0, crashed,
                time[b] - switch_time[b], weights)


@_inner
def _evaluation_outputs(B, N, obs_size):
    """The arrays :func:`_evaluate_envs` writes for ``B`` environments of ``N`` robots, in the
    order of its ``outputs``: observations (float32), rewards, then the ``sim.MEASUREMENTS``
    arrays (separations, min_separation, gaps, collision, robot_collision, tracking,
    formation_error, intrusion, task_led, path_complete)."""
    P = N * (N - 1) // 2
    return (np.empty((B, N, obs_size), np.float32), np.empty((B, N)), np.empty((B, P)),
            np.empty(B), np.empty((B, P)), np.zeros(B, np.bool_), np.zeros((B, N), np.bool_),
            np.empty((B, N)), np.empty(B), np.empty((B, N)), np.empty(B, np.bool_),
            np.empty(B, np.bool_))


@_inner  # the serial and the parallel kernel call it: compiled once, the same machine code
def _evaluate_chunk(first, stop, inputs, constants, weight_array, outputs):
    _evaluate_envs(first, stop, inputs, constants, _weights(weight_array), outputs)


def _make_evaluate(parallel, formulas):
    def evaluate(state, heading, frame_table, frame_rows, offsets, rate1, rate2, rate3,
                 has_rates, leader, active_zone, time, switch_time, action, d, zone_flags,
                 task_led_table,
                 observation_high, obs_size, body_gap, reach, path_end, weight_array,
                 terminate_on_collision, chunks):
        """:meth:`Simulation.snapshot`, ``observations``, ``measurements`` and ``rewards`` at
        once.  ``frame_table[frame_rows]``: the packed :class:`formation.PathFrame` rows
        ``(B, 10 | 13)`` (13 on a curved path: with the turn rates); ``offsets (B, N, 2)``
        and, if ``has_rates``, their rates ``rate1``, ``rate2``, ``rate3 (B, N, 2)``;
        ``weight_array``: :class:`measures.RewardWeights` as an array (:func:`_weights`);
        ``terminate_on_collision``: whether a
        collision ends the episode (the crash penalty).  Returns the observations ``(B, N,
        obs_size)`` float32 (clipped), the rewards and the arrays of ``measurements``
        (``sim.MEASUREMENTS``)."""
        B, N = state.shape[0], state.shape[1]
        memo = heading.reshape(3, B * N)
        (obs, rewards, separations, min_separation, gaps, collision, robot_collision, tracking,
         formation_error, intrusion, task_led, path_complete) = _evaluation_outputs(B, N,
                                                                                 obs_size)
        low = _negative(observation_high)
        assert formulas  # the formulas' digest: in the closure, so in numba's cache key
        size = -(-B // chunks) if parallel else B  # chunks of envs, one prange iteration each
        count = -(-B // size)
        for chunk in numba.prange(count):  # each with its own scratch memory (tuples: see step)
            inputs = (state, memo, frame_table, frame_rows, offsets, rate1, rate2, rate3, leader,
                      active_zone, time, switch_time, action)
            constants = (has_rates, d, zone_flags, task_led_table, low, observation_high,
                         body_gap, reach, path_end, terminate_on_collision)
            outputs = (obs, rewards, separations, min_separation, gaps, collision,
                       robot_collision, tracking, formation_error, intrusion, task_led,
                       path_complete)
            _evaluate_chunk(chunk * size, min(B, (chunk + 1) * size), inputs, constants,
                            weight_array, outputs)
        return (obs, rewards, separations, min_separation, gaps, collision, robot_collision,
                tracking, formation_error, intrusion, task_led, path_complete)

    return numba.njit(cache=True, nogil=True, parallel=parallel)(evaluate)


# --- step: Simulation.transition (step, switch, evaluate, episode end and restart in one pass) --


@_inner  # rare: a call, not inlined
def _exchange_switch(b, zone, time, leader, slots, active_zone, offset_start, offset_target,
                     switch_time, prior_leader, prior_slots, specialist, shape_offsets):
    """:meth:`Simulation._switch` of environment ``b`` into ``zone`` under the rules the fused
    step takes (``Simulation.fused``): the zone's specialist leads (``leader_rule =
    "specialist"``), old and new leader swap slots (``slot_assignment = "exchange"``,
    ``zones.exchange_slots``) and the slots jump (``reform = "exchange"``: the offsets are the
    target's, so a blend would start from the old target)."""
    N = slots.shape[1]
    old, new = leader[b], specialist[zone]
    for i in range(N):
        prior_slots[b, i] = slots[b, i]
        for k in range(2):
            offset_start[b, i, k] = offset_target[b, i, k]
    prior_leader[b] = old
    switch_time[b] = time[b]
    active_zone[b] = zone
    leader[b] = new
    slots[b, old], slots[b, new] = prior_slots[b, new], prior_slots[b, old]
    for i in range(N):
        k = slots[b, i]
        offset_target[b, i, 0], offset_target[b, i, 1] = (shape_offsets[zone, k, 0],
                                                          shape_offsets[zone, k, 1])


@_inner  # rare: a call, not inlined
def _restart(b, start, state, time, steps, switch_time, leader, slots, active_zone, current,
             offset_start, offset_target, prior_leader, prior_slots, obs, final):
    """:meth:`Simulation.reset` of environment ``b`` to the scenario's start, from ``start``
    (``Simulation.restart_template``: the arrays of an environment just reset), except for
    the disturbances (drawn by the caller); its observation row moves to ``final``."""
    (start_state, start_obs, start_slots, start_offset_start, start_offset_target,
     start_prior_slots, start_ints) = start
    N = state.shape[1]
    for i in range(N):
        for k in range(obs.shape[2]):
            final[b, i, k] = obs[b, i, k]
            obs[b, i, k] = start_obs[i, k]
        for k in range(state.shape[2]):
            state[b, i, k] = start_state[i, k]
        slots[b, i] = start_slots[i]
        offset_start[b, i, 0], offset_start[b, i, 1] = start_offset_start[i, 0], \
            start_offset_start[i, 1]
        offset_target[b, i, 0], offset_target[b, i, 1] = start_offset_target[i, 0], \
            start_offset_target[i, 1]
        if start_ints[4]:  # the start switched zone: _prior_slots were written
            prior_slots[b, i] = start_prior_slots[i]
    time[b] = switch_time[b] = 0.0
    steps[b] = 0
    leader[b], active_zone[b], current[b], prior_leader[b] = (start_ints[0], start_ints[1],
                                                              start_ints[2], start_ints[3])


@_inner  # a call, not inlined: the serial and the parallel step run the same machine code
def _step_envs(first, stop, action, weight_array, advance_inputs, advance_constants,
               advance_outputs, switch, evaluate_inputs, evaluate_constants, evaluate_outputs,
               ends, restart):
    """Environments ``first`` to ``stop - 1`` of :func:`step` (its arrays packed in tuples)."""
    state, torque = advance_inputs[0], advance_inputs[2]
    torque_limit = advance_constants[3]
    end_state, new_time, current, switch_zone, entered = advance_outputs
    (left_zone, old_leader, leader, slots, active_zone, offset_start, offset_target, switch_time,
     prior_leader, prior_slots, specialist, shape_offsets) = switch
    obs, collision, path_complete = evaluate_outputs[0], evaluate_outputs[5], evaluate_outputs[11]
    steps = advance_inputs[4]
    terminated, truncated, info, max_cycles, terminate_on_collision = ends
    start, final, rng_states, next_double, drawn = restart
    N = state.shape[1]
    weights = _weights(weight_array)
    for b in range(first, stop):
        for i in range(N):
            for k in range(2):  # checks.clip_unit, then the torque [N m]
                a = action[b, i, k] = ops.clip(action[b, i, k], -1.0, 1.0)
                torque[b, i, k] = a * torque_limit
    _advance_envs(first, stop, advance_inputs, advance_constants, advance_outputs)
    for b in range(first, stop):
        left_zone[b], old_leader[b] = active_zone[b], leader[b]
        if entered[b]:
            _exchange_switch(b, switch_zone[b], new_time, leader, slots, active_zone,
                             offset_start, offset_target, switch_time, prior_leader,
                             prior_slots, specialist, shape_offsets)
    _evaluate_envs(first, stop, evaluate_inputs, evaluate_constants, weights, evaluate_outputs)
    for b in range(first, stop):
        end, cut = measures.episode_end(path_complete[b], collision[b], terminate_on_collision,
                                        steps[b], max_cycles)
        terminated[b], truncated[b] = end, cut
        info[0, b], info[1, b], info[2, b], info[3, b] = (current[b], active_zone[b], leader[b],
                                                          steps[b])
        for i in range(N):  # the state in place (advance read this env's row already)
            for k in range(state.shape[2]):
                state[b, i, k] = end_state[b, i, k]
        if end or cut:
            _restart(b, start, state, new_time, steps, switch_time, leader, slots, active_zone,
                     current, offset_start, offset_target, prior_leader, prior_slots, obs, final)
            if rng_states[b]:  # the next episode's draws, as uniforms() makes them
                for k in range(drawn.shape[1]):
                    drawn[b, k] = _next_double(next_double, rng_states[b])


def _make_step(parallel, formulas):
    def step(state, heading, action, time, steps, current, active_zone, mbar_v, mbar_w, coriolis,
             viscous, coulomb, coriolis_on, friction_on, disturbance, disturbed, torque_limit,
             wheel_radius, half_axle, d, dt, substeps, zone_bounds, switch_bounds, use_margin,
             frame_table, leader, slots, offset_start, offset_target, switch_time, prior_leader,
             prior_slots, specialist, shape_offsets, zone_flags, task_led_table,
             observation_high, obs_size, body_gap, reach, path_end, weight_array,
             terminate_on_collision, max_cycles, start_state, start_obs, start_slots,
             start_offset_start, start_offset_target, start_prior_slots, start_ints,
             next_double, rng_states, drawn, chunks):
        """:meth:`Simulation.transition`: for each environment in one pass, the actions clipped
        into [-1, 1] (in place) and scaled to torques, :func:`advance`, a zone switch
        (:func:`_exchange_switch`), :func:`evaluate`, the episode end
        (``measures.episode_end``) and, if it ended, the restart (:func:`_restart`).  Updates
        ``state``, ``time``, ``steps``, ``current`` (the zone of the centre), ``leader``,
        ``slots``, ``active_zone``, ``offset_start``, ``offset_target``, ``switch_time``,
        ``prior_leader``, ``prior_slots`` in place (restarted where an episode ended: the
        arrays Python would otherwise box anew each step); returns ``ready`` (False, and nothing
        changed, if ``frame_table`` has no row for a step some environment reaches: the caller
        extends it and calls again; the same if an action is not finite: the caller raises),
        the step's end state, ``info (4, B)`` int64 rows
        (``current_zone``, ``active_zone``, ``leader``, ``steps`` at the step's end), the
        switches ``(S, 6)`` (environment, step, zone left, zone entered, old and new leader),
        the ended environments ``(E,)`` in order, the observations (restarted), rewards,
        ``terminated``, ``truncated``, the ended environments' last observations ``(E, N,
        obs_size)`` in that order, and the measurements the infos carry
        (``sim.STEP_MEASUREMENTS``; returning an array costs Python a box per step).  The
        ended environments' next episode's uniforms (``drawn.shape[1]`` each) from the
        generators whose state is at ``rng_states[b]`` (0: none; ``next_double`` as in
        :func:`uniforms`) go to their rows of ``drawn`` (the others' rows are left).  What
        the caller reads per switch and per ended environment is listed here, in one serial
        pass after the parallel one, so that Python does not search the batch for it.  The
        environments' work is :func:`_step_envs`, called per chunk: the serial and the parallel
        kernel run the same compiled code, compiled once."""
        B, N = state.shape[0], state.shape[1]
        memo = heading.reshape(3, B * N)
        torque = np.empty((B, N, 2))
        end_state = np.empty_like(state)
        new_time = time  # in place: each env's time is read before written
        switch_zone = np.empty(B, np.int64)
        entered = np.empty(B, np.bool_)  # (every env's written; np.zeros: a parallel region)
        final = np.empty((B, N, obs_size), np.float32)
        (obs, rewards, separations, min_separation, gaps, collision, robot_collision, tracking,
         formation_error, intrusion, task_led, path_complete) = _evaluation_outputs(B, N,
                                                                                 obs_size)
        terminated, truncated = np.empty(B, np.bool_), np.empty(B, np.bool_)
        info = np.empty((4, B), np.int64)
        left_zone, old_leader = np.empty(B, np.int64), np.empty(B, np.int64)
        low = _negative(observation_high)
        no_rates = np.empty((1, 1, 2))  # (not read: no rates)
        assert formulas  # the formulas' digest: in the closure, so in numba's cache key
        size = -(-B // chunks) if parallel else B  # chunks of envs, one prange iteration each
        count = -(-B // size)
        ready = True
        for b in range(B):
            ready &= steps[b] + 1 < frame_table.shape[0]
        for b in range(B):  # checks.batch_actions' finite test, before anything changes
            for i in range(N):
                ready &= math.isfinite(action[b, i, 0]) & math.isfinite(action[b, i, 1])
        if not ready:
            return (False, end_state, info,
                    np.empty((0, 6), np.int64), np.empty(0, np.int64), obs, rewards, terminated,
                    truncated, np.empty((0, N, obs_size), np.float32), min_separation,
                    collision, tracking, formation_error, task_led)
        for chunk in numba.prange(count):  # chunks of environments, each in the order of step
            # the tuples built in the chunk: a parallel region takes arrays, not tuples of them
            advance_inputs = (state, memo, torque, time, steps, active_zone, mbar_v, mbar_w,
                              coriolis, viscous, coulomb, disturbance)
            advance_constants = (coriolis_on, friction_on, disturbed, torque_limit,
                                 wheel_radius, half_axle, d, dt, substeps, zone_bounds,
                                 switch_bounds, use_margin)
            advance_outputs = (end_state, new_time, current, switch_zone, entered)
            switch = (left_zone, old_leader, leader, slots, active_zone, offset_start,
                      offset_target, switch_time, prior_leader, prior_slots, specialist,
                      shape_offsets)
            evaluate_inputs = (end_state, memo, frame_table, steps, offset_target, no_rates,
                               no_rates, no_rates, leader, active_zone, new_time, switch_time,
                               action)
            evaluate_constants = (False, d, zone_flags, task_led_table, low, observation_high,
                                  body_gap, reach, path_end, terminate_on_collision)
            evaluate_outputs = (obs, rewards, separations, min_separation, gaps, collision,
                                robot_collision, tracking, formation_error, intrusion, task_led,
                                path_complete)
            ends = (terminated, truncated, info, max_cycles, terminate_on_collision)
            start = (start_state, start_obs, start_slots, start_offset_start,
                     start_offset_target, start_prior_slots, start_ints)
            restart = (start, final, rng_states, next_double, drawn)
            _step_envs(chunk * size, min(B, (chunk + 1) * size), action, weight_array,
                       advance_inputs, advance_constants, advance_outputs, switch,
                       evaluate_inputs, evaluate_constants, evaluate_outputs, ends, restart)
        switched, stopped = 0, 0
        for b in range(B):
            switched += entered[b]
            stopped += terminated[b] | truncated[b]
        switches, ended = np.empty((switched, 6), np.int64), np.empty(stopped, np.int64)
        last = np.empty((stopped, N, obs_size), np.float32)  # final's rows that were written
        switched, stopped = 0, 0
        for b in range(B):
            if entered[b]:
                row = switches[switched]
                row[0], row[1], row[2], row[3], row[4], row[5] = (
                    b, info[3, b], left_zone[b], info[1, b], old_leader[b], info[2, b])
                switched += 1
            if terminated[b] | truncated[b]:
                ended[stopped] = b
                last[stopped] = final[b]
                stopped += 1
        return (True, end_state, info, switches, ended, obs,
                rewards, terminated, truncated, last, min_separation, collision,
                tracking, formation_error, task_led)

    return numba.njit(cache=True, nogil=True, parallel=parallel)(step)


# serial and parallel drivers; the closure over FORMULAS keys their numba cache to the formulas
_ADVANCE = {p: _make_advance(p, FORMULAS) for p in (False, True)}
_EVALUATE = {p: _make_evaluate(p, FORMULAS) for p in (False, True)}
_STEP = {p: _make_step(p, FORMULAS) for p in (False, True)}


_forked = False  # in a process forked from one that may have started numba's threads


def _after_fork():
    global _forked
    _forked = True


os.register_at_fork(after_in_child=_after_fork)


def threads() -> int:
    """numba's thread count (``numba.set_num_threads``, ``NUMBA_NUM_THREADS``; default: all
    cores).  Their waiting is OpenMP's own (numba's usual layer): a thread spins a few ms on a
    wait before it sleeps, so one step's region finds the other awake.  Threads that never
    spin (``OMP_WAIT_POLICY=passive``, which this module set before) must be woken at every
    step, which cost more than the second thread gave: 2 threads were 0.70-0.75x one thread at
    B = 1024 on this 2-core VM (an empty region: 85 us a call, against 5 us awake;
    ``python -m benchmarks.threads`` with and without the variable).  On cores busy with other
    work (a learner), use one thread, or that variable (README, Limits)."""
    return numba.get_num_threads()


def _chunks(state):
    """How many chunks of environments to run in parallel: 1 (serial) for a small batch, else
    one per thread (:func:`threads`): each chunk costs its own set-up (its tuples of arrays,
    a call), and the environments' work differs too little for smaller chunks to balance it
    better.  Serial in a forked process: GNU OpenMP, numba's usual threading layer on Linux,
    ends a child forked after it started (a worker of ``multiprocessing`` with the ``fork``
    method)."""
    B, N = state.shape[0], state.shape[1]
    if _forked or B * N < PARALLEL_MIN_ROBOTS:
        return 1
    return min(B, threads())


def advance(state, *args):
    """The compiled :meth:`Simulation.step` (``_make_advance``), parallel over environments
    for a large batch."""
    chunks = _chunks(state)
    return _ADVANCE[chunks > 1](state, *args, chunks)


def evaluate(state, *args):
    """The compiled :meth:`Simulation.evaluate` (``_make_evaluate``), parallel over
    environments for a large batch."""
    chunks = _chunks(state)
    return _EVALUATE[chunks > 1](state, *args, chunks)


def step(state, *args):
    """The compiled :meth:`Simulation.transition` (``_make_step``): one parallel region for a
    large batch, else serial."""
    chunks = _chunks(state)
    return _STEP[chunks > 1](state, *args, chunks)


# --- the paper's controller on observations (policies.ReferencePolicy) ---------------------------


@numba.njit(cache=True, nogil=True)  # calls no formula module: its own file keys its cache
def reference_actions(obs, num_robots, num_tasks, k1, k2, k3, K1, K2, gain, reach, mbar_v, mbar_w,
                      coriolis, wheel_radius, half_axle, d, torque_limit):
    """:meth:`formation_env.ReferencePolicy.act` of observations ``(M, size)`` (any float):
    ``sim.controller_from_observation`` (``control.reference_torque``: eqs 19, 21-22, 28-35)
    over ``torque_limit``, clipped to [-1, 1], float32 ``(M, 2)``.  Neighbour sums run in
    neighbour order, as ``control.repulsion``'s (``ops.sequential_sum``)."""
    M = obs.shape[0]
    out = np.empty((M, 2), np.float32)
    base = _OWN_SIZE + num_tasks
    stuck_terms = np.empty(num_robots - 1)
    for m in range(M):
        v, w = np.float64(obs[m, _V]), np.float64(obs[m, _OMEGA])
        e1, e2 = np.float64(obs[m, _E1]), np.float64(obs[m, _E2])
        s3, c3 = np.float64(obs[m, _SIN_E3]), np.float64(obs[m, _COS_E3])
        vr, wr = np.float64(obs[m, _V_R]), np.float64(obs[m, _OMEGA_R])
        vr_dot, wr_dot = np.float64(obs[m, _DV_R]), np.float64(obs[m, _DOMEGA_R])
        vc, wc, vc_dot, wc_dot = control.backstepping_terms(
            e1, e2, s3, c3, v, w, vr, wr, vr_dot, wr_dot, d, k1, k2, k3)  # eq 22
        # control.repulsion (28-34), delta = P_i - P_j = -(the observed P_j - P_i), summed over
        # the neighbours in order from the first term, as ops.sequential_sum
        fx = fy = rx = ry = 0.0
        for j in range(num_robots - 1):
            col = base + _BLOCK * j
            tx, ty, trx, tr_y, stuck_terms[j] = control.repulsion_terms(
                -np.float64(obs[m, col + _DX]), -np.float64(obs[m, col + _DY]),
                -np.float64(obs[m, col + _DVX]), -np.float64(obs[m, col + _DVY]), gain, reach)
            if j == 0:
                fx, fy, rx, ry = tx, ty, trx, tr_y
            else:
                fx, fy, rx, ry = fx + tx, fy + ty, rx + trx, ry + tr_y
        fx -= _sequential_sum(stuck_terms)
        # control.rotating_frame_rate, then eqs 35 and 19
        u_v, u_w = control.acceleration_terms(vc, wc, vc_dot, wc_dot, v, w, fx, fy, rx + w * fy,
                                              ry - w * fx, d, K1, K2)
        tr, tl = control.wheel_torques(u_v, u_w, w, mbar_v, mbar_w, coriolis, wheel_radius,
                                       half_axle)
        out[m, 0] = np.float32(max(min(tr / torque_limit, 1.0), -1.0))
        out[m, 1] = np.float32(max(min(tl / torque_limit, 1.0), -1.0))
    return out


# --- random numbers (Simulation._draw_disturbance) -----------------------------------------------


@numba.njit(cache=True, nogil=True)  # calls no formula module: its own file keys its cache
def uniforms(next_double, states, count):
    """``(E, count)``: ``count`` doubles from each of ``E`` bit generators, exactly what
    ``numpy.random.Generator.random(count)`` of each would draw (and advancing each the same):
    ``next_double`` is the address of their ``bit_generator.ctypes.next_double`` (one type of
    bit generator for all, :func:`next_double_address`), ``states`` their
    ``bit_generator.ctypes.state_address``."""
    out = np.empty((states.shape[0], count))
    for e in range(states.shape[0]):
        for k in range(count):
            out[e, k] = _next_double(next_double, states[e])
    return out


def next_double_address(bit_generator) -> int:
    """The address of ``bit_generator.ctypes.next_double``, as :func:`uniforms` takes it."""
    return ctypes.cast(bit_generator.ctypes.next_double, ctypes.c_void_p).value
