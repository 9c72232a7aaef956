"""The batched simulation: the only place that holds state, for ``B`` environments of ``N`` robots.

Everything per step is array code over ``(B, N, ...)``; the only Python loops are over the
environments that reset or switch leader in that step (rare events).  The PettingZoo env is a
``B = 1`` view of this class and the vector env a ``B > 1`` view, so both give the same numbers.

Randomness: one ``numpy.random.Generator`` per environment (``gymnasium.utils.seeding``), used
only at reset to draw that episode's disturbances, so a batch equals separate runs bit for bit.
"""

from __future__ import annotations

import numpy as np
from gymnasium.utils import seeding

from formation_env import control, formation, robot, zones
from formation_env.robot import Plant
from formation_env.scenario import Scenario, load_scenario

# Observation layout per robot, in its own body frame (see env.py for the documented table).
OWN = ("v", "omega", "e1", "e2", "sin_e3", "cos_e3", "v_r", "omega_r", "dv_r", "domega_r",
       "is_leader", "has_skill")
NEIGHBOUR = ("dx", "dy", "dvx", "dvy")  # other robot's P_j - P_i and its rate, body frame
OWN_BOUNDS = (10.0, 20.0, 100.0, 100.0, 1.0, 1.0, 10.0, 20.0, 100.0, 1000.0, 1.0, 1.0)
NEIGHBOUR_BOUNDS = (1000.0, 1000.0, 100.0, 100.0)


def observation_size(num_robots: int, num_tasks: int) -> int:
    return len(OWN) + num_tasks + len(NEIGHBOUR) * (num_robots - 1)


def observation_bounds(num_robots: int, num_tasks: int) -> np.ndarray:
    """Symmetric bounds of the observation vector (flags and one-hots are in [0, 1])."""
    return np.concatenate([OWN_BOUNDS, np.ones(num_tasks),
                           np.tile(NEIGHBOUR_BOUNDS, num_robots - 1)])


def unpack_observation(obs, num_robots: int, num_tasks: int):
    """Split observations ``(..., obs_dim)`` into the controller's inputs (float64)."""
    obs = np.asarray(obs, dtype=float)
    own = obs[..., : len(OWN)]
    rest = obs[..., len(OWN) + num_tasks:].reshape(obs.shape[:-1] + (num_robots - 1, 4))
    return own, rest[..., :2], rest[..., 2:]


def controller_from_observation(obs, num_robots: int, num_tasks: int, gains: control.Gains,
                                nominal: Plant):
    """The paper's controller acting on observations alone: wheel torques ``(..., 2)`` [N m].

    Neighbour rows hold ``R_i^T (P_j - P_i)`` and its world rate rotated, so ``P_i - P_j`` is
    their negation.
    """
    own, rel_pos, rel_vel = unpack_observation(obs, num_robots, num_tasks)
    v, w, e1, e2, s3, c3 = (own[..., k] for k in range(6))
    ref = tuple(own[..., k] for k in range(6, 10))
    mask = np.ones(rel_pos.shape[:-1], dtype=bool)
    return control.reference_torque(e1, e2, s3, c3, v, w, ref, -rel_pos, -rel_vel, mask, gains,
                                    nominal)


class Simulation:
    """``B`` copies of one scenario, stepped together.

    State (all float64 unless noted): ``state (B, N, 5)`` robot rows ``[x, y, theta, v, omega]``;
    ``time (B,)``; ``steps (B,)`` int; ``active_zone (B,)`` int, the zone whose formation holds;
    ``leader (B,)`` int; ``slots (B, N)`` int, each robot's slot; ``offset_start``,
    ``offset_target (B, N, 2)`` and ``switch_time (B,)`` for the re-formation blend; the plant
    coefficients and disturbance parameters drawn at reset.
    """

    def __init__(self, scenario: Scenario | str = "paper", num_envs: int = 1):
        if not isinstance(scenario, Scenario):
            scenario = load_scenario(scenario)
        if not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs: expected a positive integer, got {num_envs!r}")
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
        self.others = np.array([[j for j in range(N) if j != i] for i in range(N)],
                               dtype=int).reshape(N, N - 1)
        self.obs_size = observation_size(N, len(self.tasks))
        self._pairs = np.triu_indices(N, 1)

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
        self._before_switch = [None] * B  # (leader, slots) before the last switch, per env
        ones = np.ones((B, N))
        self.plant = Plant(self.nominal.mbar_v * ones, self.nominal.mbar_w * ones,
                           self.nominal.coriolis * ones, self.nominal.wheel_radius,
                           self.nominal.half_axle, self.nominal.d, 0.0 * ones, 0.0 * ones)
        self.disturbance = np.zeros((B, N, 4, 2))  # bias, amplitude, frequency [Hz], phase
        self.np_random = [None] * B

    # --- reset -----------------------------------------------------------------------------------

    def reset(self, env_ids=None, seeds=None, poses=None):
        """Reset the listed environments (all by default).

        ``seeds``: one int or None per env (None keeps the env's generator, seeding it from OS
        entropy the first time).  ``poses``: ``(len(env_ids), N, 3)`` start poses at rest, or
        None for the scenario's.
        """
        ids = np.arange(self.num_envs) if env_ids is None else np.atleast_1d(env_ids)
        seeds = [None] * len(ids) if seeds is None else list(seeds)
        for k, b in enumerate(ids):
            if seeds[k] is not None or self.np_random[b] is None:
                self.np_random[b], _ = seeding.np_random(seeds[k])
            self._draw_disturbance(b, self.np_random[b])
        self.time[ids] = 0.0
        self.steps[ids] = 0
        self.switch_time[ids] = 0.0
        self._start_formation(ids)
        if poses is None:
            start = [r.start for r in self.scenario.robots]
            if start[0] is None:
                pose_r, _ = self.references(ids)
                start = pose_r
            self.state[ids, :, :3] = start
        else:
            self.state[ids, :, :3] = poses
        self.state[ids, :, 2] = robot.wrap_angle(self.state[ids, :, 2])
        self.state[ids, :, 3:] = 0.0
        self._enter_start_zone(ids)

    def _start_formation(self, ids):
        s = self.scenario
        first = zones.zone_of(self.path(0.0)[0], self.rects)
        leader = self.specialist[first] if first != zones.NO_ZONE else s.initial_leader
        slots = zones.exchange_slots(np.arange(self.num_robots), 0, leader)
        self.leader[ids] = leader
        self.slots[ids] = slots
        self.active_zone[ids] = first
        offsets = self.shape_offsets[first][slots]
        self.offset_start[ids] = offsets
        self.offset_target[ids] = offsets

    def _enter_start_zone(self, ids):
        """The zone holding the actual start centre is the active one, without a switch event:
        its specialist leads from the start."""
        centre = zones.formation_centre(self.state[ids, :, :2])
        self.current_zone[ids] = zones.zone_of(centre, self.rects)
        for b, z in zip(ids, self.current_zone[ids]):
            if z != zones.NO_ZONE and z != self.active_zone[b]:
                self._switch(b, int(z))
                self.offset_start[b] = self.offset_target[b]
            self._before_switch[b] = None

    def _draw_disturbance(self, b, rng):
        """One fixed-size draw per episode, whatever is enabled, so streams never shift."""
        dist, n = self.scenario.disturbance, self.num_robots
        u = rng.random((n, 12))
        lerp = (lambda rng_, x: rng_[0] + (rng_[1] - rng_[0]) * x)
        payload = lerp(dist.payload, u[:, 0])
        self.plant.mbar_v[b] = self.nominal.mbar_v * (1.0 + payload)
        self.plant.mbar_w[b] = self.nominal.mbar_w * (1.0 + payload)
        self.plant.coriolis[b] = self.nominal.coriolis * (1.0 + payload)
        self.plant.viscous[b] = lerp(dist.viscous, u[:, 1])
        self.plant.coulomb[b] = lerp(dist.coulomb, u[:, 2])
        sign = np.where(u[:, 3:5] < 0.5, -1.0, 1.0)
        self.disturbance[b, :, 0] = sign * lerp(dist.torque_bias, u[:, 5:7]) * self.torque_limit
        self.disturbance[b, :, 1] = lerp(dist.torque_amplitude, u[:, 7:9]) * self.torque_limit
        self.disturbance[b, :, 2] = lerp(dist.torque_frequency, u[:, 9:11])
        self.disturbance[b, :, 3] = 2.0 * np.pi * u[:, 11:12]

    # --- references and control ------------------------------------------------------------------

    def slot_offsets(self, ids=slice(None)):
        """Slot offsets of every robot with three time derivatives (the re-formation blend)."""
        return formation.blended_offsets(self.offset_start[ids], self.offset_target[ids],
                                         self.time[ids] - self.switch_time[ids],
                                         self.scenario.control.reform_time)

    def references(self, ids=slice(None)):
        """Reference pose ``(B, N, 3)`` and ``(v_r, w_r, dv_r, dw_r)`` ``(B, N, 4)`` now."""
        return formation.formation_references(self.path, self.time[ids], self.slot_offsets(ids),
                                              self.d)

    def disturbance_torque(self):
        """Wheel disturbance ``tau_d(t) = bias + A sin(2 pi f t + phase)``, ``(B, N, 2)``."""
        bias, amp, freq, phase = np.moveaxis(self.disturbance, 2, 0)
        return bias + amp * np.sin(2.0 * np.pi * freq * self.time[:, None, None] + phase)

    def observe(self):
        """Raw float64 observations ``(B, N, obs_dim)`` (layout in ``env.py``), unclipped."""
        B, N = self.num_envs, self.num_robots
        pose_r, ref = self.references()
        q = self.state[..., :3]
        e1, e2, e3 = control.tracking_error(q, pose_r)
        obs = np.empty((B, N, self.obs_size))
        obs[..., 0:2] = self.state[..., 3:5]
        obs[..., 2], obs[..., 3] = e1, e2
        obs[..., 4], obs[..., 5] = np.sin(e3), np.cos(e3)
        obs[..., 6:10] = ref
        obs[..., 10] = np.arange(N) == self.leader[:, None]
        zone = self.active_zone
        has_zone = zone != zones.NO_ZONE
        capable = np.where(has_zone[:, None], self.capable[np.maximum(zone, 0)], False)
        obs[..., 11] = capable
        k = len(OWN)
        obs[..., k:k + len(self.tasks)] = 0.0
        if len(self.tasks):
            task = self.zone_task[np.maximum(zone, 0)]
            obs[np.arange(B)[has_zone], :, k + task[has_zone]] = 1.0
        rel_pos, rel_vel = self._neighbours()
        obs[..., k + len(self.tasks):] = np.concatenate([rel_pos, rel_vel], -1).reshape(B, N, -1)
        return obs

    def _neighbours(self):
        """``R_i^T (P_j - P_i)`` and ``R_i^T (dP_j - dP_i)`` for ``j != i``: ``(B, N, N-1, 2)``."""
        P = self.state[..., :2]
        Pdot = robot.point_velocity(self.state, self.d)
        theta = self.state[..., 2:3, None]  # (B, N, 1, 1)
        c, s = np.cos(theta[..., 0]), np.sin(theta[..., 0])
        idx = self.others
        rel = P[:, idx] - P[:, :, None]
        rel_dot = Pdot[:, idx] - Pdot[:, :, None]

        def to_body(vec):
            return np.stack([c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1]],
                            -1)

        return to_body(rel), to_body(rel_dot)

    def reference_torques(self):
        """The built-in controller (the paper's): wheel torques ``(B, N, 2)`` [N m], unclipped."""
        return controller_from_observation(self.observe(), self.num_robots, len(self.tasks),
                                           self.gains, self.nominal)

    # --- stepping --------------------------------------------------------------------------------

    def step(self, torque):
        """Apply wheel torques ``(B, N, 2)`` [N m] for one ``dt``; returns this step's switch events.

        The plant saturates them at ``torque_limit``, then adds the disturbance torque.
        """
        applied = np.clip(torque, -self.torque_limit, self.torque_limit)
        if self.scenario.disturbance.active:
            applied = applied + self.disturbance_torque()
        self.state = robot.rk4_step(self.state, applied, self.plant, self.dt, self.substeps)
        self.steps += 1
        self.time = self.steps * self.dt
        return self._update_zones()

    def _update_zones(self):
        centre = zones.formation_centre(self.state[..., :2])
        self.current_zone = zones.zone_of(centre, self.rects)
        now = zones.zone_of(centre, self.rects, self.scenario.control.switch_margin)
        entered = np.flatnonzero((now != zones.NO_ZONE) & (now != self.active_zone))
        return [self._switch(int(b), int(now[b])) for b in entered]

    def _switch(self, b, zone):
        """The centre of env ``b`` entered ``zone``: its leader takes over, the group re-forms."""
        ctl = self.scenario.control
        old_zone, old_leader = int(self.active_zone[b]), int(self.leader[b])
        self._before_switch[b] = (old_leader, self.slots[b].copy())
        offsets_now = self.slot_offsets(slice(b, b + 1))[0][0]
        self.offset_start[b] = offsets_now
        self.switch_time[b] = self.time[b]
        self.active_zone[b] = zone
        if ctl.leader_rule == "specialist":
            new_leader = int(self.specialist[zone])
        else:
            slot0 = self._slot_positions(b, zone)[0]
            new_leader = zones.choose_leader(ctl.leader_rule, self.capable[zone],
                                             self.specialist[zone], self.state[b, :, :2], slot0)
        self._assign(b, new_leader)
        return dict(env=b, time=float(self.time[b]), step=int(self.steps[b]),
                    from_zone=self._zone_name(old_zone), to_zone=self._zone_name(zone),
                    old_leader=old_leader, new_leader=new_leader)

    def assign_leader(self, b, new_leader):
        """Override the leader chosen at env ``b``'s last switch (for learned leader selection)."""
        if self._before_switch[b] is None:
            raise ValueError(f"env {b}: no zone switch to assign a leader for")
        if not 0 <= new_leader < self.num_robots:
            raise ValueError(f"new_leader: expected 0..{self.num_robots - 1}, got {new_leader}")
        self._assign(b, int(new_leader))

    def _assign(self, b, new_leader):
        old_leader, old_slots = self._before_switch[b]
        zone = int(self.active_zone[b])
        if self.scenario.control.slot_assignment == "exchange":
            slots = zones.exchange_slots(old_slots, old_leader, new_leader)
        else:
            slots = zones.min_travel_slots(self.state[b, :, :2], self._slot_positions(b, zone),
                                           new_leader)
        self.leader[b] = new_leader
        self.slots[b] = slots
        self.offset_target[b] = self.shape_offsets[zone][slots]

    def _slot_positions(self, b, zone):
        """Where each slot of ``zone``'s shape is now (reference points), ``(N, 2)``."""
        offs = self.shape_offsets[zone][None]
        zero = np.zeros_like(offs)
        pose, _ = formation.formation_references(self.path, self.time[b:b + 1],
                                                 (offs, zero, zero, zero), self.d)
        return pose[0, :, :2]

    def _zone_name(self, z):
        return None if z == zones.NO_ZONE else self.scenario.zones[z].name

    # --- measurements ----------------------------------------------------------------------------

    def measurements(self):
        """Per-step figures shared by rewards, infos, metrics and tests (arrays over envs)."""
        P = self.state[..., :2]
        pose_r, _ = self.references()
        i, j = self._pairs
        sep = np.linalg.norm(P[:, i] - P[:, j], axis=-1)  # (B, pairs)
        body = robot.axle_midpoint(self.state, self.d)
        gap = np.linalg.norm(body[:, i] - body[:, j], axis=-1) - 2 * self.scenario.model.body_radius
        hit = gap < 0.0
        collided = np.zeros((self.num_envs, self.num_robots), dtype=bool)
        np.logical_or.at(collided, (slice(None), i), hit)
        np.logical_or.at(collided, (slice(None), j), hit)
        err = P - pose_r[..., :2]
        tracking = np.linalg.norm(err, axis=-1)
        lead = self.leader
        rows = np.arange(self.num_envs)
        shape_err = err - err[rows, lead][:, None]
        followers = np.arange(self.num_robots) != lead[:, None]
        nf = max(self.num_robots - 1, 1)
        formation_err = np.sqrt(np.sum(np.where(followers, np.sum(shape_err**2, -1), 0.0), -1) / nf)
        intrusion = np.maximum(self.gains.repulsion_range - sep, 0.0) ** 2
        intrusion_per_robot = np.zeros((self.num_envs, self.num_robots))
        np.add.at(intrusion_per_robot, (slice(None), i), intrusion)
        np.add.at(intrusion_per_robot, (slice(None), j), intrusion)
        zone = self.active_zone
        task_led = (zone != zones.NO_ZONE) & self.capable[np.maximum(zone, 0), lead]
        return dict(
            separations=sep,
            min_separation=sep.min(-1) if sep.shape[-1] else np.full(self.num_envs, np.inf),
            body_gap=gap,
            collision=hit.any(-1),
            robot_collision=collided,
            tracking_error=tracking,
            formation_error=formation_err,
            intrusion=intrusion_per_robot,
            task_led=task_led,
            path_complete=self.time >= self.episode_time - 1e-9,
        )

    def rewards(self, m, action):
        """Per-robot reward ``(B, N)`` from measurements ``m`` and normalised actions."""
        w = self.scenario.reward
        return (-w.tracking * m["tracking_error"] ** 2
                - w.formation * (m["formation_error"] ** 2)[:, None]
                - w.separation * m["intrusion"]
                - w.collision * m["robot_collision"]
                - w.effort * np.sum(action**2, -1)
                + w.task * m["task_led"][:, None])
