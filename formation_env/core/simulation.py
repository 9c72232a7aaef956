"""The batched simulation: the only place that holds state, for ``B`` environments of ``N`` robots.

Everything per step is array code over ``(B, N, ...)``; the only Python loops are over the
environments that reset or switch leader in that step (rare events).  The PettingZoo env is a
``B = 1`` view of this class and the vector env a ``B > 1`` view, so both give the same numbers.

Randomness: one ``numpy.random.Generator`` per environment (``gymnasium.utils.seeding``), used
only at reset to draw that episode's disturbances, so a batch equals separate runs bit for bit.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np
from gymnasium.utils import seeding

from formation_env import checks
from formation_env.core import control, formation, measures, ops, robot, safety, spec, zones
from formation_env.core.robot import Plant
from formation_env.planning import reform
from formation_env.scenario import Scenario, load_scenario

try:
    from formation_env.backends.numba import step as kernels
except ModuleNotFoundError as exc:  # numba is optional (the ``fast`` extra)
    if exc.name not in ("numba", "llvmlite"):
        raise
    kernels = None

BACKENDS = ("auto", "numpy", "numba")
BACKEND_VARIABLE = "FORMATION_ENV_BACKEND"  # the default backend, "auto" when unset

def controller_from_observation(obs, num_robots: int, num_tasks: int, gains: control.Gains,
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
    return control.reference_torque(e1, e2, s3, c3, v, w, ref, -rel_pos, -rel_vel, mask, gains,
                                    nominal)


class Snapshot(NamedTuple):
    """What ``observe``, ``measurements`` and ``reference_torques`` derive from the state at one
    instant, computed once by :meth:`Simulation.snapshot` and shared: every robot's reference
    (:class:`formation.References`), its heading's unit vector ``heading (B, N, 2)
    = (cos theta, sin theta)`` and the position and world velocity of its reference point
    ``motion (B, N, 4) = (x, y, dx/dt, dy/dt)``, of the environments ``ids`` (all by default).
    Valid until the state changes (a step, a reset, a leader assignment)."""

    refs: formation.References
    heading: np.ndarray
    motion: np.ndarray
    ids: slice | np.ndarray = slice(None)

    @property
    def cos(self):
        return self.heading[..., 0]

    @property
    def sin(self):
        return self.heading[..., 1]


# the keys of Simulation.measurements, in the order kernels.evaluate returns them
MEASUREMENTS = ("separations", "min_separation", "body_gap", "collision", "robot_collision",
                "tracking_error", "formation_error", "intrusion", "task_led", "path_complete")
# those that Simulation.transition returns (the batched env's infos), in kernels.step's order
STEP_MEASUREMENTS = ("min_separation", "collision", "tracking_error", "formation_error",
                     "task_led")


def choose_backend(backend: str | None = None) -> str:
    """``"numba"`` or ``"numpy"`` for a requested ``backend`` (``None``: the environment
    variable ``FORMATION_ENV_BACKEND``, else ``"auto"``: numba when it is installed)."""
    name = "backend"
    if backend is None:
        name, backend = BACKEND_VARIABLE, os.environ.get(BACKEND_VARIABLE) or "auto"
    if backend not in BACKENDS:
        raise ValueError(f"{name}: expected one of {BACKENDS}, got {backend!r}")
    if backend == "numba":
        if kernels is None:
            raise ValueError(f"{name}: 'numba' needs the numba package "
                             f"(pip install 'formation-env[fast]')")
    return "numba" if backend != "numpy" and kernels is not None else "numpy"


# a PCG64's next_double (its address): transition() takes one even when it draws nothing
_NEXT_DOUBLE = None if kernels is None else kernels.next_double_address(np.random.PCG64(0))


class Generators(list):
    """:attr:`Simulation.np_random`: a list of one generator per environment that counts its
    item assignments, so the compiled draws (``Simulation._rng_table``) see a change at once."""

    version = 0

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        self.version += 1


FRAME_TABLE_LIMIT = 1 << 20  # steps; beyond this the path is evaluated directly, not tabulated
DISTURBANCE_DRAWS = 12  # uniforms per robot and episode (_draw_disturbance), drawn if unused


class Simulation:
    """``B`` copies of one scenario, stepped together.

    State (all float64 unless noted): ``state (B, N, 5)`` robot rows ``[x, y, theta, v, omega]``;
    ``time (B,)``; ``steps (B,)`` int; ``active_zone (B,)`` int, the zone whose formation holds;
    ``leader (B,)`` int; ``slots (B, N)`` int, each robot's slot; ``offset_start``,
    ``offset_target (B, N, 2)`` and ``switch_time (B,)`` for the re-formation blend; the plant
    coefficients and disturbance parameters drawn at reset.

    ``defer_plans`` (False; the leader-choice env sets it): under planned re-formation a zone
    switch assigns the rule's leader and slots but does not plan the transition
    (:meth:`_hold_plans`): a caller that then chooses the leader (:meth:`assign_leader`)
    plans once, for its choice.  The placeholder gives the switch instant's offsets and rates
    to the bit (see :meth:`_hold_plans`); the caller plans every held switch
    (:meth:`assign_leader` or :meth:`_plan_reform`) before the next step.
    """

    defer_plans = False

    def __init__(self, scenario: Scenario | str = "paper", num_envs: int = 1,
                 backend: str | None = None):
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: expected a positive integer, got {num_envs!r}")
        self.backend = choose_backend(backend)
        s = self.scenario = scenario
        self.num_envs, self.num_robots = B, N = int(num_envs), s.num_robots
        self.dt, self.substeps = s.dt, s.substeps
        self.torque_limit = s.model.torque_limit
        self.path = s.make_path()
        self.episode_time = s.episode_time
        self.gains = s.control.gains
        self.nominal = s.model.plant()
        self.d = s.model.d
        self.tasks = s.tasks
        self.rects = np.array([z.rect for z in s.zones], dtype=float).reshape(-1, 4)
        self.shape_offsets = s.zone_offsets()  # (Z + 1, N, 2); last row: before any zone
        self.capable = s.capable()
        self.zone_task = np.array([self.tasks.index(z.task) for z in s.zones], dtype=int)
        self.specialist = np.array([z.leader for z in s.zones], dtype=int)
        self._robot_index = np.arange(N)
        self.others = np.array([[j for j in range(N) if j != i] for i in range(N)],
                               dtype=int).reshape(N, N - 1)
        self.layout = spec.ObservationLayout(N, len(self.tasks))
        self.obs_size = self.layout.size
        self.observation_high = self.layout.high.astype(np.float32)
        self.observation_low = -self.observation_high
        self._pairs = np.triu_indices(N, 1)
        pair_id = np.zeros((N, N), dtype=np.int64)  # the pair of robots i and j, either order
        pair_id[self._pairs] = pair_id.T[self._pairs] = np.arange(len(self._pairs[0]))
        self._pairs_of = pair_id[self._robot_index[:, None], self.others]  # (N, N - 1)
        flags = np.zeros((len(s.zones) + 1, N, 1 + len(self.tasks)))  # zone -> has_skill, task
        flags[:-1, :, 0] = self.capable
        flags[np.arange(len(s.zones)), :, 1 + self.zone_task] = 1.0
        self._zone_flags = flags
        self._frames = None  # formation.PathFrame at steps 0, 1, ..., filled on demand
        self._start = None  # (first zone, leader, slots, their offsets) of every episode
        self._start_pose = None  # (start state, its zone) of every episode without poses
        self._disturbed = s.disturbance.active
        self._zone_bounds = zones.zone_bounds(self.rects)
        self._switch_bounds = zones.zone_bounds(self.rects, s.control.switch_margin)
        self._env_index = np.arange(B)
        self._task_led = np.concatenate([self.capable, np.zeros((1, N), bool)])  # [zone, leader]
        self._path_end = self.episode_time - 1e-9
        # the kernels' constant arguments (kernels.py), as the numpy code computes them
        zone_bounds = tuple(np.concatenate(b, -1).T.copy()  # (4, Z) each
                            for b in (self._zone_bounds, self._switch_bounds))
        p = self.nominal
        # the reward of every agent on a step whose collision ends the episode: below the best
        # return any episode can have (max_steps + 1 steps of reward 1), see rewards()
        self.crash_penalty = s.reward.collision * (s.max_steps + 1)
        self._reward_weights = measures.RewardWeights.of(s.reward, self.crash_penalty)
        self._advance_constants = (
            self._disturbed, self.torque_limit, float(p.wheel_radius), float(p.half_axle),
            float(p.d), self.dt, self.substeps, *zone_bounds, bool(s.control.switch_margin))
        self._evaluate_constants = (
            self.d, self._zone_flags, self._task_led, self.observation_high, self.obs_size,
            2 * s.model.body_radius, self.gains.repulsion_range, self._path_end,
            np.array(self._reward_weights, dtype=float), bool(s.terminate_on_collision))
        self._step_constants = self._evaluate_constants[1:]  # (d is in _advance_constants)
        self._no_rates = np.zeros((1, 1, 2))
        self._heading = np.full((3, B, N), np.nan)  # kernels._cos_sin's memo

        self.state = np.zeros((B, N, robot.STATE_DIM))
        self.time = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        self.active_zone = np.full(B, zones.NO_ZONE, dtype=np.int64)
        self.current_zone = np.full(B, zones.NO_ZONE, dtype=np.int64)  # geometric, for infos
        self.leader = np.zeros(B, dtype=np.int64)
        self.slots = np.tile(np.arange(N), (B, 1))
        self.offset_start = np.zeros((B, N, 2))
        self.offset_target = np.zeros((B, N, 2))
        self.switch_time = np.zeros(B)
        # planned re-formation (control.reform = "planned"): duration [s] and each robot's
        # per-axis windows (reform.Plan); duration 0 = no transition under way
        self.reform_duration = np.zeros((B, N))
        self.reform_windows = np.zeros((B, N, 2, 2))
        # the transition a switch interrupted, still completing beside the new one (its start,
        # target, duration, windows and switch time); duration 0: none
        self.prior_plan = [np.zeros((B, N, 2)), np.zeros((B, N, 2)), np.zeros((B, N)),
                           np.zeros((B, N, 2, 2)), np.zeros(B)]
        self.barrier = safety.barrier_from_model(s.model)
        self.reform_restarts = 0  # planned transitions restarted mid-way (_interrupt_plans)
        self.last_filter = None  # the barrier filter's last record (reference_torques, "cbf")
        # the accelerations (dv/dt, dw/dt) the plant showed beyond the nominal model's in the
        # last step: the barrier filter's disturbance observer (kept while observe_disturbance)
        self.observe_disturbance = s.control.safety == "cbf"
        self.disturbance_estimate = np.zeros((B, N, 2))
        # leader and slots before each env's last switch (for assign_leader); -1: no switch
        self._prior_leader = np.full(B, -1, dtype=np.int64)
        self._prior_slots = np.zeros((B, N), dtype=np.int64)
        self.zone_names = [z.name for z in s.zones] + [None]  # index NO_ZONE -> None
        ones = np.ones((B, N))
        self.plant = Plant(self.nominal.mbar_v * ones, self.nominal.mbar_w * ones,
                           self.nominal.coriolis * ones, self.nominal.wheel_radius,
                           self.nominal.half_axle, self.nominal.d, 0.0 * ones, 0.0 * ones)
        self.disturbance = np.zeros((B, N, 4, 2))  # bias, amplitude, frequency [Hz], phase
        self.np_random = [None] * B
        self._plant_terms = dict(friction_on=False, coriolis_on=bool(self.plant.coriolis.any()))
        ctl = s.control
        # transition() steps in one compiled pass (switches and restarts included) under these
        # rules; otherwise the batched env calls step, evaluate, episode_end and reset
        self.fused = (self.backend == "numba" and ctl.reform == "exchange"
                      and ctl.leader_rule == "specialist" and ctl.slot_assignment == "exchange"
                      and not self.observe_disturbance)
        self._restart = None  # the arrays of an environment just reset, see restart_template
        self._rng_states = {}  # the generators' state addresses, see _rng_table
        self._no_rngs = np.zeros(B, dtype=np.uintp)  # transition without compiled draws
        self._drawn = np.empty((B, DISTURBANCE_DRAWS * N))  # transition's compiled draws

    @property
    def np_random(self) -> Generators:
        """One ``numpy.random.Generator`` per environment (None until its first reset)."""
        return self._np_random

    @np_random.setter
    def np_random(self, generators):
        self._np_random = (generators if isinstance(generators, Generators)
                           else Generators(generators))

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_rng_states"] = {}  # addresses in this process's memory
        state.pop("_drawn", None)  # scratch, made anew
        return state

    def __setstate__(self, state):
        if "np_random" in state:  # pickled before np_random was a property
            state["_np_random"] = Generators(state.pop("np_random"))
        self.__dict__.update(state)
        self._rng_states = {}
        self._drawn = np.empty((self.num_envs, DISTURBANCE_DRAWS * self.num_robots))
        if self.backend == "numba" and kernels is None:  # unpickled where numba is missing
            self.backend = "numpy"
            self.fused = False

    # --- reset -----------------------------------------------------------------------------------

    def reset(self, env_ids=None, seeds=None, poses=None, robot_order=None):
        """Reset the listed environments (all by default).

        ``seeds``: one int or None per env (None keeps the env's generator, seeding it from OS
        entropy the first time).  ``poses``: ``(len(env_ids), N, 3)`` start poses at rest, or
        None for the scenario's.  ``robot_order``: ``(len(env_ids), N)`` permutations, or None
        for the scenario's order: robot ``robot_order[k]`` is dealt the start slot (and the
        scenario start pose) of robot ``k``; robots keep their skills and names, so a zone's
        specialist stays the scenario's.
        """
        ids = np.arange(self.num_envs) if env_ids is None else np.atleast_1d(env_ids)
        order = None if robot_order is None else checks.robot_order(robot_order, self.num_robots,
                                                                    len(ids), "robot_order")
        self._draw_disturbance(ids, self._generators(ids, seeds))
        self.time[ids] = 0.0
        self.steps[ids] = 0
        self.switch_time[ids] = 0.0
        self.reform_duration[ids] = 0.0
        self.prior_plan[2][ids] = 0.0
        self.disturbance_estimate[ids] = 0.0
        self._start_formation(ids, order)
        if poses is None and order is not None:  # the scenario's start poses, dealt by order
            self.state[ids], self.current_zone[ids] = self._scenario_start(ids, order)
        elif poses is None:  # the scenario's start, the same every episode
            if self._start_pose is None:
                state, zone = self._scenario_start(ids[:1])
                self._start_pose = state[0], zone[0]
            self.state[ids], self.current_zone[ids] = self._start_pose
        else:
            self.state[ids, :, :3] = poses
            self.state[ids, :, 2] = robot.wrap_angle(self.state[ids, :, 2])
            self.state[ids, :, 3:] = 0.0
            self.current_zone[ids] = zones.zone_index(
                zones.formation_centre(self.state[ids, :, :2]), *self._zone_bounds)
        self._enter_start_zone(ids)

    def _scenario_start(self, ids, order=None):
        """The scenario's start states ``(len(ids), N, 5)``, at rest on its ``start`` poses
        (robot ``order[k]`` on robot ``k``'s) or else on the references at t = 0 of the start
        formation just given; and the zones of their centres."""
        start = [r.start for r in self.scenario.robots]
        state = np.zeros((len(ids), self.num_robots, robot.STATE_DIM))
        if start[0] is None:
            state[..., :3] = self.references(ids)[0]
        elif order is None:
            state[..., :3] = start
        else:
            state[np.arange(len(ids))[:, None], order, :3] = np.asarray(start, dtype=float)
        state[..., 2] = robot.wrap_angle(state[..., 2])
        centre = zones.formation_centre(state[..., :2])
        return state, zones.zone_index(centre, *self._zone_bounds)

    def _start_formation(self, ids, order=None):
        """The formation before the start poses exist: the zone at the leader path's start, its
        specialist leading; robot ``order[k]`` in slot ``k`` before the leader takes slot 0.
        Default start poses are this formation's slots, so it must come first;
        ``_enter_start_zone`` then confirms it from the actual centroid (eq 27)."""
        if self._start is None:  # the same for every episode: computed once
            first = zones.zone_of(self.path(0.0)[0], self.rects)
            leader = (self.specialist[first] if first != zones.NO_ZONE
                      else self.scenario.initial_leader)
            slots = zones.exchange_slots(np.arange(self.num_robots), 0, leader)
            self._start = first, leader, slots, self.shape_offsets[first][slots]
        first, leader, slots, offsets = self._start
        if order is not None:  # slot of robot order[k] is k; then the leader swaps into slot 0
            dealt = np.empty_like(order)
            dealt[np.arange(len(order))[:, None], order] = np.arange(self.num_robots)
            slots = zones.exchange_slots(dealt, order[:, 0], np.full(len(order), leader))
            offsets = self.shape_offsets[first][slots]
        self.leader[ids] = leader
        self.slots[ids] = slots
        self.active_zone[ids] = first
        self.offset_start[ids] = offsets
        self.offset_target[ids] = offsets

    def _enter_start_zone(self, ids):
        """The zone holding the actual start centre is the active one, without a switch event:
        its specialist leads from the start (``current_zone`` is set)."""
        zone = self.current_zone[ids]
        moved = (zone != zones.NO_ZONE) & (zone != self.active_zone[ids])
        if moved.any():
            envs = ids[moved]
            self._switch(envs, zone[moved])
            self.offset_start[envs] = self.offset_target[envs]
            self.reform_duration[envs] = 0.0
            self.prior_plan[2][envs] = 0.0
        self._prior_leader[ids] = -1

    def _generators(self, ids, seeds=None):
        """The generators of environments ``ids``, (re)seeded with ``seeds`` (one int or None
        per env; None keeps the env's generator, seeding it from OS entropy the first time)."""
        gens = self.np_random
        ids = ids.tolist() if isinstance(ids, np.ndarray) else list(ids)
        rngs = [gens[b] for b in ids]
        if seeds is not None or any(r is None for r in rngs):
            for k, b in enumerate(ids):
                seed = None if seeds is None else seeds[k]
                if seed is not None or rngs[k] is None:
                    gens[b] = rngs[k] = seeding.np_random(seed)[0]
        return rngs

    def _uniforms(self, ids, rngs, count):
        """``(len(ids), count)``: ``rngs[k].random(count)`` of the generator of each
        environment ``ids[k]`` (``rngs``: theirs, or None for :attr:`np_random`'s), drawn by
        one compiled call (``kernels.uniforms``: the same numbers, the generators advanced the
        same) when numba is installed and each one is a distinct PCG64 (gymnasium's), else
        one call per generator."""
        table = self._rng_table()
        if table is not None:
            addresses = table[0][ids]
            if addresses.all():
                return kernels.uniforms(table[1], addresses, count)
        rngs = self._generators(ids) if rngs is None else rngs
        return np.stack([rng.random(count) for rng in rngs]) if rngs else np.empty((0, count))

    def _rng_table(self):
        """The state addresses ``(B,)`` of the environments' generators (0: none, not a PCG64,
        or shared by two environments: drawn one by one), the address of their
        ``next_double`` (``kernels.next_double_address``) and whether every address is set,
        rebuilt when :attr:`np_random` changed; None without compiled code or a PCG64."""
        gens, cached = self._np_random, self._rng_states
        if cached.get("key") != (id(gens), gens.version):
            cached.clear()
            addresses = np.zeros(self.num_envs, dtype=np.uintp)
            count, pcg = {}, None
            for g in gens:
                count[id(g)] = count.get(id(g), 0) + 1
            for b, g in enumerate(gens):
                bits = getattr(g, "bit_generator", None)
                if type(bits) is np.random.PCG64 and count[id(g)] == 1:
                    addresses[b], pcg = bits.ctypes.state_address, bits
            compiled = kernels is not None and not kernels.numba.config.DISABLE_JIT
            table = ((addresses, kernels.next_double_address(pcg), bool(addresses.all()))
                     if compiled and pcg is not None else None)
            # the list and its generators kept: their states stay where the addresses point
            cached.update(key=(id(gens), gens.version), gens=gens, seen=list(gens), table=table)
        return cached["table"]

    def _draw_disturbance(self, ids, rngs=None, u=None):
        """One fixed-size draw per episode and env ``ids[k]`` from its generator ``rngs[k]``
        (None: :attr:`np_random`'s, each there already), whatever is enabled, so streams never
        shift; ``u``: those draws, made already."""
        dist, n = self.scenario.disturbance, self.num_robots
        if u is None:
            u = self._uniforms(ids, rngs, n * DISTURBANCE_DRAWS)
        u = u.reshape(len(ids), n, DISTURBANCE_DRAWS)  # (envs, N, 12)
        if not self._disturbed:  # nothing to use: the plant stays nominal, the streams move on
            return

        def lerp(bounds, x):
            return bounds[0] + (bounds[1] - bounds[0]) * x

        payload = lerp(dist.payload, u[..., 0])
        self.plant.mbar_v[ids] = self.nominal.mbar_v * (1.0 + payload)
        self.plant.mbar_w[ids] = self.nominal.mbar_w * (1.0 + payload)
        self.plant.coriolis[ids] = self.nominal.coriolis * (1.0 + payload)
        self.plant.viscous[ids] = lerp(dist.viscous, u[..., 1])
        self.plant.coulomb[ids] = lerp(dist.coulomb, u[..., 2])
        sign = np.where(u[..., 3:5] < 0.5, -1.0, 1.0)
        if max(dist.torque_bias_nm) > 0:  # the absolute form [N m] (schema: not both)
            self.disturbance[ids, :, 0] = sign * lerp(dist.torque_bias_nm, u[..., 5:7])
        else:
            self.disturbance[ids, :, 0] = (sign * lerp(dist.torque_bias, u[..., 5:7])
                                           * self.torque_limit)
        if max(dist.torque_amplitude_nm) > 0:
            self.disturbance[ids, :, 1] = lerp(dist.torque_amplitude_nm, u[..., 7:9])
        else:
            self.disturbance[ids, :, 1] = (lerp(dist.torque_amplitude, u[..., 7:9])
                                           * self.torque_limit)
        self.disturbance[ids, :, 2] = lerp(dist.torque_frequency, u[..., 9:11])
        self.disturbance[ids, :, 3] = 2.0 * np.pi * u[..., 11:12]
        plant = self.plant  # which terms the plant has, for robot.rk4_step
        self._plant_terms = dict(friction_on=bool(plant.viscous.any() or plant.coulomb.any()),
                                 coriolis_on=bool(plant.coriolis.any()))

    # --- references and control ------------------------------------------------------------------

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
        """At a switch of environments ``envs``, before the new plan (:meth:`_plan_reform`):
        plans run one after the other, never together.  A transition still under way keeps
        going to its end and becomes the *prior* plan; the new transition starts from its
        target, and waits until it ends (:meth:`_plan_reform` delays it).  If the current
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
        :meth:`_plan_reform`; ``offset_start`` is overwritten at a switch)."""
        origin = self.__dict__.get("_reform_origin")
        if origin is None or origin.shape != self.offset_start.shape:
            origin = self._reform_origin = self.offset_start.copy()
        return origin

    def _plan_reform(self, envs):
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
        plan = reform.plan(start[first], target[first], base[first], bounds, self.nominal,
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

    def _hold_plans(self, envs):
        """At a switch of environments ``envs`` whose leader is still to be chosen
        (``defer_plans``): the slots as :meth:`_plan_reform` deals them, and in place of the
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
        """:meth:`_plan_reform`'s slots (``min_travel``: dealt by the least squared move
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

    def path_frame(self, ids=slice(None)) -> formation.PathFrame:
        """The leader path's frame at the envs' current times."""
        table, rows = self._frame_table(ids)
        return formation.PathFrame.unpacked(table[rows])

    def _frame_table(self, ids=slice(None)):
        """The packed :meth:`path_frame` as ``(table, rows)``: the frames are ``table[rows]``.
        Time is ``steps * dt``, so the table is over step indices, filled on demand with the
        very numbers :func:`formation.path_frame` gives at those times (beyond
        ``FRAME_TABLE_LIMIT`` steps the frames are evaluated directly)."""
        steps = self.steps[ids]
        last = int(steps.max()) if steps.size else 0
        if last >= FRAME_TABLE_LIMIT:
            return formation.path_frame(self.path, self.time[ids]).packed(), np.arange(len(steps))
        return self._frames_to(last), steps

    def _frames_to(self, last):
        """The table of :meth:`_frame_table`, with rows for steps ``0..last`` at least
        (``last < FRAME_TABLE_LIMIT``)."""
        if self._frames is None or last >= len(self._frames):
            count = min(max(2 * last + 2, self.scenario.max_steps + 2), FRAME_TABLE_LIMIT)
            self._frames = formation.path_frame(self.path, np.arange(count) * self.dt).packed()
        return self._frames

    def reference_state(self, ids=slice(None)) -> formation.References:
        """Every robot's reference now (pose, rates, heading's cos and sin), eqs (23-26)."""
        curve = formation.slot_curve(self.path_frame(ids), self.slot_offsets(ids))
        return formation.unicycle_reference(*curve, self.d)

    def references(self, ids=slice(None)):
        """Reference pose ``(B, N, 3)`` and ``(v_r, w_r, dv_r, dw_r)`` ``(B, N, 4)`` now."""
        refs = self.reference_state(ids)
        return refs.pose, refs.rates

    def snapshot(self, ids=slice(None)) -> Snapshot:
        """The derived quantities of the current state of environments ``ids`` (all by default),
        to share between the calls of a step."""
        state = self.state[ids]
        heading = np.empty(state.shape[:-1] + (2,))
        c = np.cos(state[..., 2], out=heading[..., 0])
        s = np.sin(state[..., 2], out=heading[..., 1])
        motion = np.empty(state.shape[:-1] + (4,))
        motion[..., :2] = state[..., :2]
        motion[..., 2], motion[..., 3] = robot.point_velocity(c, s, state[..., 3], state[..., 4],
                                                              self.d)
        return Snapshot(self.reference_state(ids), heading, motion, ids)

    def disturbance_torque(self):
        """Wheel disturbance ``tau_d(t) = bias + A sin(2 pi f t + phase)``, ``(B, N, 2)``."""
        bias, amp, freq, phase = np.moveaxis(self.disturbance, 2, 0)
        return robot.disturbance(bias, amp, freq, phase, self.time[:, None, None])

    def observe(self, snap: Snapshot | None = None):
        """Raw float64 observations ``(B, N, obs_dim)`` (layout in ``env.py``), unclipped, of
        the environments of ``snap`` (all of them by default)."""
        snap = self.snapshot() if snap is None else snap
        state = self.state[snap.ids]
        B, N, col = len(state), self.num_robots, spec.OWN_COLUMN
        refs, heading = snap.refs, (snap.cos, snap.sin)
        e1, e2, _ = control.tracking_error(state, refs.pose, heading)
        obs = np.empty((B, N, self.obs_size))
        # written column by column: strided (B, N) copies are much faster than (B, N, 2..4)
        obs[..., col["v"]], obs[..., col["omega"]] = state[..., 3], state[..., 4]
        obs[..., col["e1"]], obs[..., col["e2"]] = e1, e2
        obs[..., col["sin_e3"]], obs[..., col["cos_e3"]] = control.heading_error(
            *heading, refs.cos, refs.sin)
        for q, k in enumerate(range(spec.REFERENCE_RATES.start, spec.REFERENCE_RATES.stop)):
            obs[..., k] = refs.rates[..., q]
        obs[..., spec.IS_LEADER] = self._robot_index == self.leader[snap.ids, None]
        flags = self._zone_flags[self.active_zone[snap.ids]]  # has_skill, task one-hot
        for q, k in enumerate(self.layout.zone_flags):
            obs[..., k] = flags[..., q]
        self._neighbours(snap, self.layout.neighbours_of(obs))
        return obs

    def _neighbours(self, snap: Snapshot, out):
        """``R_i^T (P_j - P_i)`` and ``R_i^T (dP_j - dP_i)`` for ``j != i`` into ``out``
        ``(B, N, N-1, 4)``, rows ``(dx, dy, dvx, dvy)``."""
        rel = snap.motion[:, self.others] - snap.motion[:, :, None]  # world frame
        c, s = snap.cos[..., None, None], snap.sin[..., None, None]
        x, y = rel[..., 0::2], rel[..., 1::2]  # motion columns (x, dx/dt) and (y, dy/dt)
        out[..., spec.NEIGHBOUR_X], out[..., spec.NEIGHBOUR_Y] = control.to_body(c, s, x, y)

    def reference_torques(self, snap: Snapshot | None = None):
        """The built-in controller (the paper's): wheel torques ``(B, N, 2)`` [N m], unclipped;
        with ``control.safety = "cbf"`` filtered by :meth:`safety_filter` (and clipped)."""
        torque = controller_from_observation(self.observe(snap), self.num_robots,
                                             len(self.tasks), self.gains, self.nominal)
        if self.scenario.control.safety == "cbf":
            ids = slice(None) if snap is None else snap.ids
            self.last_filter = self.safety_filter(torque, ids)  # for the figures and tests
            return self.last_filter.torque
        return torque

    def safety_filter(self, torque, ids=slice(None)) -> safety.Filtered:
        """The barrier filter (:func:`formation_env.core.safety.filter_torque`) of wheel torques
        ``(B, N, 2)`` [N m] for the current state of environments ``ids``."""
        # compiled whenever numba is installed, whatever the backend: both backends then give
        # the same bits (the compiled filter agrees with the numpy one to 1e-9, not bitwise)
        return safety.filter_torque(self.state[ids], torque, self.nominal, self.torque_limit,
                                    self.d, self.barrier, self.disturbance_estimate[ids],
                                    compiled=True)

    def observations(self, snap: Snapshot | None = None):
        """The envs' observations: :meth:`observe` as float32, clipped into
        ``[-observation_high, observation_high]`` (what ``env.py`` and ``vector.py`` return);
        ``snap = sim.snapshot(ids)`` gives those of environments ``ids`` only."""
        obs = self.observe(snap).astype(np.float32)
        np.maximum(obs, self.observation_low, out=obs)  # ops.clip, in place
        return np.minimum(obs, self.observation_high, out=obs)

    def episode_end(self, m, max_cycles):
        """``(terminated, truncated)`` ``(B,)`` after a step, from measurements ``m``.

        Terminated: the path is complete, or two bodies overlap and the scenario has
        ``terminate_on_collision``.  Truncated: ``max_cycles`` steps taken and not terminated.
        """
        return measures.episode_end(m["path_complete"], m["collision"],
                                    self.scenario.terminate_on_collision, self.steps, max_cycles)

    # --- stepping --------------------------------------------------------------------------------

    def step(self, torque, active=None):
        """Apply wheel torques ``(B, N, 2)`` [N m] for one ``dt``; returns the step's switch events.

        The plant saturates them at ``torque_limit``, then adds the disturbance torque.
        ``active (B,)`` bool: only those environments move; the others keep their state (for
        envs that wait, e.g. for a leader decision).
        """
        if active is not None:
            held = ~np.asarray(active, dtype=bool)
            kept = self.state[held], self.time[held], self.steps[held], self.current_zone[held]
        if self.observe_disturbance:  # what the nominal model predicts, for the estimate below
            before = self.state[..., 3:].copy()
            clipped = np.minimum(np.maximum(torque, -self.torque_limit), self.torque_limit)
            predicted = robot.acceleration(before[..., 0], before[..., 1],
                                           robot.torque_force(clipped, self.nominal),
                                           self.nominal, True, False)
        if self.backend == "numba":
            p, terms = self.plant, self._plant_terms
            self.state, self.time, self.current_zone, now, entered = kernels.advance(
                self.state, self._heading, self._kernel_array(torque, 2), self.time, self.steps,
                self.active_zone, p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb,
                terms["coriolis_on"], terms["friction_on"], self.disturbance,
                *self._advance_constants)
        else:
            bias, amp, freq, phase = np.moveaxis(self.disturbance, 2, 0)
            applied = robot.applied_torque(torque, self.torque_limit, bias, amp, freq, phase,
                                           self.time[:, None, None], self._disturbed)
            self.state = robot.rk4_step(self.state, applied, self.plant, self.dt, self.substeps,
                                        **self._plant_terms)
            self.steps += 1
            self.time = self.steps * self.dt
            now = self._update_zones()
            entered = (now != zones.NO_ZONE) & (now != self.active_zone)
        if active is not None:
            self.state[held], self.time[held], self.steps[held], self.current_zone[held] = kept
            entered = entered & ~held
        if self.observe_disturbance:
            measured = (self.state[..., 3:] - before) / self.dt
            self.disturbance_estimate[..., 0] = measured[..., 0] - predicted[0]
            self.disturbance_estimate[..., 1] = measured[..., 1] - predicted[1]
            if active is not None:  # a held environment did not move
                self.disturbance_estimate[held] = 0.0
        envs = np.flatnonzero(entered)
        return self._switch(envs, now[envs]) if len(envs) else []

    def _update_zones(self):
        """Set ``current_zone`` from the formation centres; return the zones that count for a
        switch (``current_zone``, or the zones shrunk by ``switch_margin``)."""
        centre = zones.formation_centre(self.state[..., :2])
        self.current_zone = zones.zone_index(centre, *self._zone_bounds)
        if self.scenario.control.switch_margin:
            return zones.zone_index(centre, *self._switch_bounds)
        return self.current_zone

    def _kernel_array(self, values, width):
        """``values`` as the kernels take them: C-contiguous float64 ``(B, N, width)``."""
        shape = (self.num_envs, self.num_robots, width)
        if (type(values) is np.ndarray and values.dtype == np.float64 and values.shape == shape
                and values.flags.c_contiguous):
            return values
        return np.ascontiguousarray(np.broadcast_to(values, shape), dtype=np.float64)

    def _switch(self, envs, new_zones):
        """The centres of environments ``envs`` (an index array) entered ``new_zones``: each
        zone's leader takes over and the group re-forms.  Returns the switch events."""
        ctl = self.scenario.control
        old_zones, old_leaders = self.active_zone[envs], self.leader[envs]
        self._prior_leader[envs] = old_leaders
        self._prior_slots[envs] = self.slots[envs]
        self.offset_start[envs] = self.slot_offsets(envs)[0]  # a blend starts where slots are
        if ctl.reform == "planned":
            self._interrupt_plans(envs)
        self.switch_time[envs] = self.time[envs]
        self.active_zone[envs] = new_zones
        new_leaders = self.rule_leaders(ctl.leader_rule, envs)
        self._assign(envs, new_leaders, plan=not self.defer_plans)
        return self._events(zip(envs.tolist(), self.time[envs].tolist(),
                                self.steps[envs].tolist(), old_zones.tolist(), new_zones.tolist(),
                                old_leaders.tolist(), new_leaders.tolist()))

    def _events(self, rows):
        """The switch events (dicts) of rows ``(env, time, step, zone left, zone entered, old
        leader, new leader)`` of Python numbers."""
        names = self.zone_names
        return [dict(env=b, time=t, step=k, from_zone=names[z0], to_zone=names[z1],
                     old_leader=l0, new_leader=l1) for b, t, k, z0, z1, l0, l1 in rows]

    def assign_leader(self, b, new_leader):
        """Override the leader chosen at the last switch (for learned leader selection): env
        ``b`` and robot ``new_leader``, or arrays of both."""
        envs, leaders = np.atleast_1d(b), np.atleast_1d(new_leader)
        if (self._prior_leader[envs] < 0).any():
            raise ValueError(f"env {envs[self._prior_leader[envs] < 0][0]}: no zone switch to "
                             f"assign a leader for")
        if not ((leaders >= 0) & (leaders < self.num_robots)).all():
            raise ValueError(f"new_leader: expected 0..{self.num_robots - 1}, got {new_leader}")
        self._assign(envs, leaders.astype(np.int64))

    def _assign(self, envs, new_leaders, plan=True):
        """``new_leaders`` lead environments ``envs`` after their last switch; the others take
        slots by the scenario's ``slot_assignment``.  Planned re-formations are planned
        (:meth:`_plan_reform`), or with ``plan=False`` held (:meth:`_hold_plans`)."""
        slots = self.candidate_slots(envs, new_leaders[:, None])[:, 0]
        self.leader[envs] = new_leaders
        self.slots[envs] = slots
        self.offset_target[envs] = self.shape_offsets[self.active_zone[envs][:, None], slots]
        if self.scenario.control.reform == "planned":
            (self._plan_reform if plan else self._hold_plans)(envs)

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
            slots = zones.exchange_slots(rows, np.repeat(old_leaders, K), leaders.ravel())
            return slots.reshape(E, K, -1)
        if slot_positions is None:
            slot_positions = self.slot_positions(envs)[0]
        return zones.min_travel_slots(self.state[envs, None, :, :2], slot_positions[:, None],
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
        return np.where((zone == zones.NO_ZONE)[:, None], True, self._task_led[zone])

    def rule_leaders(self, rule, envs, slot_positions=None, total_travel=None):
        """The leaders ``(E,)`` that rule ``rule`` (:data:`formation_env.core.zones.LEADER_RULES`)
        picks for environments ``envs`` after their last switch (:func:`zones.choose_leader`);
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
        return zones.choose_leader(rule, self._task_led[zone], self.specialist[zone], lead_gap,
                                   total_travel, reform)

    def predicted_reform_time(self, envs, slot_positions=None):
        """``(E, N, N)``: :func:`zones.predicted_reform_time` of each robot (last axis) if robot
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
        return zones.predicted_reform_time(np.stack([along, across], -1), speed, k1, k3)

    # --- measurements ----------------------------------------------------------------------------

    def measurements(self, snap: Snapshot | None = None):
        """Per-step figures shared by rewards, infos, metrics and tests (arrays over envs);
        ``snap`` must be a snapshot of every environment."""
        snap = self.snapshot() if snap is None else snap
        if not (isinstance(snap.ids, slice) and snap.ids == slice(None)):
            raise ValueError("measurements: expected a snapshot of every environment, "
                             "sim.snapshot() without ids")
        B, N = self.num_envs, self.num_robots
        # coordinates leading, (4, B, N): x, y of the reference points, then of the axle
        # midpoints (body centres); much faster than (B, N, 2) arithmetic for large batches
        x, y = self.state[..., 0], self.state[..., 1]
        points = np.empty((4, B, N))
        points[0], points[1] = x, y
        points[2], points[3] = x - snap.cos * self.d, y - snap.sin * self.d
        i, j = self._pairs
        delta = points[..., i] - points[..., j]  # (4, B, pairs)
        dist = measures.distance(delta[0::2], delta[1::2])  # (2, B, pairs)
        sep, gap = dist[0], dist[1] - 2 * self.scenario.model.body_radius
        hit = gap < 0.0
        pose = snap.refs.pose
        err_x, err_y = x - pose[..., 0], y - pose[..., 1]
        lead = self.leader
        shape_x = err_x - err_x[self._env_index, lead][:, None]  # zero for the leader itself
        shape_y = err_y - err_y[self._env_index, lead][:, None]
        formation_err = measures.formation_error(
            ops.sequential_sum(measures.squared(shape_x, shape_y)), N)
        # per robot, its pairs with robots j != i in index order
        intrusion = measures.intrusion(sep, self.gains.repulsion_range)[:, self._pairs_of]
        task_led = self._task_led[self.active_zone, lead]
        return dict(
            separations=sep,
            min_separation=sep.min(-1) if sep.shape[-1] else np.full(B, np.inf),
            body_gap=gap,
            collision=hit.any(-1),
            robot_collision=hit[:, self._pairs_of].any(-1),
            tracking_error=measures.distance(err_x, err_y),
            formation_error=formation_err,
            intrusion=ops.sequential_sum(intrusion),
            task_led=task_led,
            path_complete=self.time >= self._path_end,
        )

    def evaluate(self, action):
        """What a step hands back, for every environment: ``(observations, measurements,
        rewards)``, which are :meth:`observations`, :meth:`measurements` and
        :meth:`rewards` ``(m, action)`` of one :meth:`snapshot`, computed in one pass by the
        numba backend (bit for bit the same numbers)."""
        if self.backend == "numpy":
            snap = self.snapshot()
            m = self.measurements(snap)
            return self.observations(snap), m, self.rewards(m, action)
        offsets, *rates = self.slot_offsets()
        has_rates = rates[0] is not None
        rates = rates if has_rates else [self._no_rates] * 3
        obs, rewards, *values = kernels.evaluate(
            self.state, self._heading, *self._frame_table(), offsets, *rates, has_rates,
            self.leader, self.active_zone, self.time, self.switch_time,
            self._kernel_array(action, 2), *self._evaluate_constants)
        return obs, dict(zip(MEASUREMENTS, values, strict=True)), rewards

    def transition(self, action, max_cycles, name="actions"):
        """One step of every environment with same-step autoreset, for the batched envs, when
        :attr:`fused` (the numba backend; ``reform``, ``slot_assignment`` "exchange",
        ``leader_rule`` "specialist", no barrier filter): in one compiled pass
        (``kernels.step``) what :meth:`step` ``(clip(action) * torque_limit)``,
        :meth:`evaluate` ``(clip(action))``, :meth:`episode_end` and :meth:`reset` ``(env_ids=
        the ended ones)`` do, with the same bits.  ``action (B, N, 2)`` C-contiguous float64
        normalised torques, clipped into [-1, 1] in place; if one is not finite, ValueError
        (:func:`checks.finite_batch`, naming ``name``) and the step is not taken.

        Returns ``(obs, m, rewards, terminated, truncated, end, info, events, final, ended)``:
        the observations (of the next episode for the ended environments), the measurements of
        :data:`STEP_MEASUREMENTS` and the rewards of the step; ``end (B, N, 5)`` the state at
        the step's end; ``info (4, B)`` int64 rows ``current_zone``, ``active_zone``,
        ``leader`` and ``steps`` at the step's end; the switch events; ``final (E, N,
        obs_dim)`` the last observations of the ``ended`` environments (an index array
        ``(E,)``), in that order.  The simulation's arrays (``state``, ``time``,
        ``current_zone``, ...) are updated in place."""
        if not self.fused:
            raise ValueError("transition: needs Simulation.fused; use step, evaluate and reset")
        addresses, next_double, compiled = self._compiled_draws()
        p, terms = self.plant, self._plant_terms
        while True:  # the frame table is extended only when a step needs a row past its end
            (ready, end, info, switches, ended, obs, rewards, terminated, truncated, final,
             *values) = kernels.step(
                self.state, self._heading, action, self.time, self.steps, self.current_zone,
                self.active_zone,
                p.mbar_v, p.mbar_w, p.coriolis, p.viscous, p.coulomb, terms["coriolis_on"],
                terms["friction_on"], self.disturbance, *self._advance_constants,
                self._frames_to(1), self.leader, self.slots, self.offset_start,
                self.offset_target, self.switch_time, self._prior_leader, self._prior_slots,
                self.specialist, self.shape_offsets, *self._step_constants, max_cycles,
                *self.restart_template(), next_double, addresses, self._drawn)
            if ready:
                break
            checks.finite_batch(action, name)  # raises if the kernel stopped for an action
            last = int(self.steps.max()) + 1
            if last >= FRAME_TABLE_LIMIT:
                raise ValueError("transition: needs fewer than FRAME_TABLE_LIMIT steps; use "
                                 "step, evaluate and reset")
            self._frames_to(last)
        dt = self.dt
        events = self._events([(b, k * dt, k, z0, z1, l0, l1)
                               for b, k, z0, z1, l0, l1 in switches.tolist()])
        if len(ended) and (self._disturbed or not compiled):
            missing = addresses[ended] == 0  # drawn one by one
            if self._disturbed:
                u = self._drawn[ended]
                if missing.any():
                    u[missing] = self._uniforms(ended[missing], None, u.shape[1])
                self._draw_disturbance(ended, u=u)
            elif missing.any():  # nothing to use: the streams move on
                self._uniforms(ended[missing], None, self._drawn.shape[1])
        return (obs, dict(zip(STEP_MEASUREMENTS, values, strict=True)), rewards, terminated,
                truncated, end, info, events, final, ended)

    def _compiled_draws(self):
        """``(addresses, next_double, all)`` for ``kernels.step``'s draws: the generators'
        state addresses (:meth:`_rng_table`; zeros without one) and whether every environment
        has one (then none is drawn one by one)."""
        table = self._rng_table()
        if table is None:
            return self._no_rngs, _NEXT_DOUBLE, False
        return table

    def restart_template(self):
        """What :meth:`reset` without poses or order writes for an environment, apart from its
        disturbances (the scenario's start: the same every episode), as ``kernels.step``
        takes it: start state, observations, slots, offsets, prior slots and ``(leader,
        active_zone, current_zone, prior leader, whether the start switched zone)``."""
        if self._restart is None:
            probe = Simulation(self.scenario, 1, self.backend)
            probe.np_random = [np.random.default_rng(0)]  # its disturbances are not read
            probe._prior_slots[:] = -1  # written only if the start switches zone
            probe.reset()
            switched = bool((probe._prior_slots >= 0).all())
            ints = np.array([probe.leader[0], probe.active_zone[0], probe.current_zone[0],
                             probe._prior_leader[0], switched], dtype=np.int64)
            self._restart = (probe.state[0].copy(), probe.observations(probe.snapshot())[0],
                             probe.slots[0].copy(), probe.offset_start[0].copy(),
                             probe.offset_target[0].copy(),
                             np.maximum(probe._prior_slots[0], 0), ints)
        return self._restart

    def rewards(self, m, action):
        """Per-robot reward ``(B, N)`` from measurements ``m`` and normalised actions
        (:func:`measures.reward`)."""
        crashed = m["collision"][:, None] & self.scenario.terminate_on_collision
        return measures.reward(m["tracking_error"], m["formation_error"][:, None], m["intrusion"],
                               m["robot_collision"], measures.effort(action[..., 0],
                                                                      action[..., 1]),
                               m["task_led"][:, None], crashed,
                               (self.time - self.switch_time)[:, None], self._reward_weights)
