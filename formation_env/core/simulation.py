"""The batched simulation: the only place that holds state, for ``B`` environments of ``N`` robots.

Everything per step is array code over ``(B, N, ...)``; the only Python loops are over the
environments that reset or switch leader in that step (rare events).  The PettingZoo env is a
``B = 1`` view of this class and the vector env a ``B > 1`` view, so both give the same numbers.

The arrays that change are one :class:`formation_env.core.state.SimState` (``sim.s``; each
field also an attribute, ``sim.state``, ``sim.time``, ...); the backend object (``sim.engine``,
:mod:`formation_env.backends`) advances, evaluates and transitions it, filters and plans.
Randomness: :mod:`formation_env.core.rng`.
"""

from __future__ import annotations

import numpy as np

from formation_env import checks
from formation_env.backends import (  # noqa: F401 (re-exported: the old names)
    BACKEND_VARIABLE,
    BACKENDS,
    choose_backend,
    kernels,
    make_backend,
)
from formation_env.core import (
    evaluation,
    formation,
    geometry,
    leadership,
    measures,
    rng,
    robot,
    safety,
    spec,
)
from formation_env.core.control import controller_from_observation  # noqa: F401 (its old path)
from formation_env.core.rng import DISTURBANCE_DRAWS, Generators  # noqa: F401 (re-exported)
from formation_env.core.state import FIELDS, OnState, SimState, Snapshot
from formation_env.planning import transitions
from formation_env.scenario import Scenario, load_scenario

FRAME_TABLE_LIMIT = 1 << 20  # steps; beyond this the path is evaluated directly, not tabulated


class Simulation(evaluation.Evaluation, leadership.LeaderChoice,
                 transitions.PlannedTransitions):
    """``B`` copies of one scenario, stepped together.

    State: :class:`formation_env.core.state.SimState` (``s``), each field an attribute too.

    ``defer_plans`` (False; the leader-choice env sets it): under planned re-formation a zone
    switch assigns the rule's leader and slots but does not plan the transition
    (:meth:`hold_plans`): a caller that then chooses the leader (:meth:`assign_leader`)
    plans once, for its choice.  The placeholder gives the switch instant's offsets and rates
    to the bit (see :meth:`hold_plans`); the caller plans every held switch
    (:meth:`assign_leader` or :meth:`plan_reform`) before the next step.
    """

    defer_plans = False
    # (sim.state, sim.time, ...: the fields of sim.s, set below the class)
    _prior_leader, _prior_slots = OnState("prior_leader"), OnState("prior_slots")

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
        self.zone_flags = flags
        self._frames = None  # formation.PathFrame at steps 0, 1, ..., filled on demand
        self.frame_table_limit = FRAME_TABLE_LIMIT
        self._start = None  # (first zone, leader, slots, their offsets) of every episode
        self._start_pose = None  # (start state, its zone) of every episode without poses
        self.disturbed = s.disturbance.active
        self.zone_bounds = geometry.zone_bounds(self.rects)
        self.switch_bounds = geometry.zone_bounds(self.rects, s.control.switch_margin)
        self._env_index = np.arange(B)
        self.task_led = np.concatenate([self.capable, np.zeros((1, N), bool)])  # [zone, leader]
        self.path_end = self.episode_time - 1e-9
        # the reward of every agent on a step whose collision ends the episode: below the best
        # return any episode can have (max_steps + 1 steps of reward 1), see rewards()
        self.crash_penalty = s.reward.collision * (s.max_steps + 1)
        self.reward_weights = measures.RewardWeights.of(s.reward, self.crash_penalty)
        self.s = SimState.zeros(B, N, self.nominal)
        self.barrier = safety.barrier_from_model(s.model)
        self.reform_restarts = 0  # planned transitions restarted mid-way (_interrupt_plans)
        self.last_filter = None  # the barrier filter's last record (reference_torques, "cbf")
        # the accelerations (dv/dt, dw/dt) the plant showed beyond the nominal model's in the
        # last step: the barrier filter's disturbance observer (kept while observe_disturbance)
        self.observe_disturbance = s.control.safety == "cbf"
        self.zone_names = [z.name for z in s.zones] + [None]  # index NO_ZONE -> None
        self.np_random = [None] * B
        ctl = s.control
        # the rules transition()'s one compiled pass covers (switches and restarts included)
        self._fusable = (ctl.reform == "exchange" and ctl.leader_rule == "specialist"
                         and ctl.slot_assignment == "exchange")
        self._restart = None  # the arrays of an environment just reset, see restart_template
        self.engine = make_backend(self.backend, self)

    @property
    def fused(self) -> bool:
        """Whether :meth:`transition` steps in one compiled pass: the numba backend, the rules
        it covers (``reform`` and ``slot_assignment`` "exchange", ``leader_rule``
        "specialist") and no disturbance observer (the compiled pass does not update
        ``disturbance_estimate``).  Derived at every call, as a wrapper may turn
        ``observe_disturbance`` on after construction (``SafetyFilterWrapper`` does);
        otherwise the batched env calls step, evaluate, episode_end and reset."""
        return self.engine.fuses and self._fusable and not self.observe_disturbance

    @property
    def np_random(self) -> Generators:
        """One ``numpy.random.Generator`` per environment (None until its first reset)."""
        return self._np_random

    @np_random.setter
    def np_random(self, generators):
        self._np_random = (generators if isinstance(generators, Generators)
                           else Generators(generators))

    def __setstate__(self, state):
        self.__dict__.update(state)
        if self.backend == "numba" and kernels is None:  # unpickled where numba is missing
            self.backend = "numpy"
            self.engine = make_backend("numpy", self)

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
        self.draw_disturbance(ids, rng.generators(self.np_random, ids, seeds))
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
            self.current_zone[ids] = geometry.zone_index(
                geometry.formation_centre(self.state[ids, :, :2]), *self.zone_bounds)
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
        centre = geometry.formation_centre(state[..., :2])
        return state, geometry.zone_index(centre, *self.zone_bounds)

    def _start_formation(self, ids, order=None):
        """The formation before the start poses exist: the zone at the leader path's start, its
        specialist leading; robot ``order[k]`` in slot ``k`` before the leader takes slot 0.
        Default start poses are this formation's slots, so it must come first;
        ``_enter_start_zone`` then confirms it from the actual centroid (eq 27)."""
        if self._start is None:  # the same for every episode: computed once
            first = geometry.zone_of(self.path(0.0)[0], self.rects)
            leader = (self.specialist[first] if first != geometry.NO_ZONE
                      else self.scenario.initial_leader)
            slots = leadership.exchange_slots(np.arange(self.num_robots), 0, leader)
            self._start = first, leader, slots, self.shape_offsets[first][slots]
        first, leader, slots, offsets = self._start
        if order is not None:  # slot of robot order[k] is k; then the leader swaps into slot 0
            dealt = np.empty_like(order)
            dealt[np.arange(len(order))[:, None], order] = np.arange(self.num_robots)
            slots = leadership.exchange_slots(dealt, order[:, 0], np.full(len(order), leader))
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
        moved = (zone != geometry.NO_ZONE) & (zone != self.active_zone[ids])
        if moved.any():
            envs = ids[moved]
            self.switch(envs, zone[moved])
            self.offset_start[envs] = self.offset_target[envs]
            self.reform_duration[envs] = 0.0
            self.prior_plan[2][envs] = 0.0
        self._prior_leader[ids] = -1


    def uniforms(self, ids, rngs, count):
        """``(len(ids), count)``: ``rngs[k].random(count)`` of the generator of each
        environment ``ids[k]`` (``rngs``: theirs, or None for :attr:`np_random`'s), drawn by
        the backend in one call where it can (the same numbers, the generators advanced the
        same), else one call per generator."""
        u = self.engine.uniforms(self, ids, count)
        if u is not None:
            return u
        return rng.draw(rng.generators(self.np_random, ids) if rngs is None else rngs, count)

    def _rng_table(self):
        """The backend's table of the generators' state addresses (:class:`rng.PointerTable`),
        or None."""
        return self.engine.rng_table(self)

    _uniforms = uniforms  # (the old name)

    def draw_disturbance(self, ids, rngs=None, u=None):
        """One fixed-size draw per episode and env ``ids[k]`` from its generator ``rngs[k]``
        (None: :attr:`np_random`'s, each there already), whatever is enabled, so streams never
        shift; ``u``: those draws, made already."""
        dist, n = self.scenario.disturbance, self.num_robots
        if u is None:
            u = self.uniforms(ids, rngs, n * DISTURBANCE_DRAWS)
        u = u.reshape(len(ids), n, DISTURBANCE_DRAWS)  # (envs, N, 12)
        if not self.disturbed:  # nothing to use: the plant stays nominal, the streams move on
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
        self.plant_terms = dict(friction_on=bool(plant.viscous.any() or plant.coulomb.any()),
                                 coriolis_on=bool(plant.coriolis.any()))

    # --- references and control ------------------------------------------------------------------

    def path_frame(self, ids=slice(None)) -> formation.PathFrame:
        """The leader path's frame at the envs' current times."""
        table, rows = self.frame_table(ids)
        return formation.PathFrame.unpacked(table[rows])

    def frame_table(self, ids=slice(None)):
        """The packed :meth:`path_frame` as ``(table, rows)``: the frames are ``table[rows]``.
        Time is ``steps * dt``, so the table is over step indices, filled on demand with the
        very numbers :func:`formation.path_frame` gives at those times (beyond
        ``FRAME_TABLE_LIMIT`` steps the frames are evaluated directly)."""
        steps = self.steps[ids]
        last = int(steps.max()) if steps.size else 0
        if last >= FRAME_TABLE_LIMIT:
            return formation.path_frame(self.path, self.time[ids]).packed(), np.arange(len(steps))
        return self.frames_to(last), steps

    def frames_to(self, last):
        """The table of :meth:`frame_table`, with rows for steps ``0..last`` at least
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
        # compiled on the numba backend (it agrees with numpy's to 1e-9, not bitwise)
        return self.engine.filter_torque(self.state[ids], torque, self.nominal,
                                         self.torque_limit, self.d, self.barrier,
                                         self.disturbance_estimate[ids])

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
        now, entered = self.engine.advance(self, torque)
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
        return self.switch(envs, now[envs]) if len(envs) else []

    def switch(self, envs, new_zones):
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
        return self.switch_events(zip(envs.tolist(), self.time[envs].tolist(),
                                self.steps[envs].tolist(), old_zones.tolist(), new_zones.tolist(),
                                old_leaders.tolist(), new_leaders.tolist()))

    def switch_events(self, rows):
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
        (:meth:`plan_reform`), or with ``plan=False`` held (:meth:`hold_plans`)."""
        slots = self.candidate_slots(envs, new_leaders[:, None])[:, 0]
        self.leader[envs] = new_leaders
        self.slots[envs] = slots
        self.offset_target[envs] = self.shape_offsets[self.active_zone[envs][:, None], slots]
        if self.scenario.control.reform == "planned":
            (self.plan_reform if plan else self.hold_plans)(envs)

    def evaluate(self, action):
        """What a step hands back, for every environment: ``(observations, measurements,
        rewards)``, which are :meth:`observations`, :meth:`measurements` and
        :meth:`rewards` ``(m, action)`` of one :meth:`snapshot`, computed in one pass by the
        numba backend (bit for bit the same numbers)."""
        return self.engine.evaluate(self, action)

    def transition(self, action, max_cycles, name="actions"):
        """One step of every environment with same-step autoreset, for the batched envs, when
        :attr:`fused` (the numba backend; ``reform``, ``slot_assignment`` "exchange",
        ``leader_rule`` "specialist", no barrier filter): in one compiled pass
        (``kernels.step``) what :meth:`step` ``(clip(action) * torque_limit)``,
        :meth:`evaluate` ``(clip(action))``, :meth:`episode_end` and :meth:`reset` ``(env_ids=
        the ended ones)`` do, with the same bits.  ``action (B, N, 2)`` C-contiguous float64
        normalised torques, clipped into [-1, 1] in place; if one is not finite, ValueError
        (:func:`checks.finite_batch`, naming ``name``) and the step is not taken.

        Returns ``(obs, m, rewards, terminated, truncated, end, info, events, final,
        ended)``: the observations (of the next episode for the ended environments), the
        measurements of ``backends.numba.backend.STEP_MEASUREMENTS`` and the rewards of the
        step; ``end (B, N, 5)`` the state at the step's end; ``info (4, B)`` int64 rows
        ``current_zone``, ``active_zone``, ``leader`` and ``steps`` at the step's end; the
        switch events; ``final (E, N, obs_dim)`` the last observations of the ``ended``
        environments (an index array ``(E,)``), in that order. The simulation's arrays
        (``state``, ``time``, ``current_zone``, ...) are updated in place."""
        return self.engine.transition(self, action, max_cycles, name)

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


for _name in FIELDS:  # sim.state, sim.time, ...: the fields of sim.s
    setattr(Simulation, _name, OnState(_name))
# the old names (tests and benchmarks read them)
Simulation._frame_table, Simulation._frames_to = Simulation.frame_table, Simulation.frames_to
Simulation._switch, Simulation._plan_reform = Simulation.switch, Simulation.plan_reform
