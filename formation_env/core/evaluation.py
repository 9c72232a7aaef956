"""The evaluation of a simulation's state in numpy (a base class of
:class:`formation_env.Simulation`): the snapshot of what the state implies, the observations,
the measurements, the rewards and the episode ends; the numpy backend's ``evaluate`` and the
reference the compiled one (``backends/numba/step.py``) equals bit for bit."""

from __future__ import annotations

import numpy as np

from formation_env.core import control, measures, ops, robot, spec
from formation_env.core.state import Snapshot


class Evaluation:
    """See the module docstring; every method reads the simulation's current state."""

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
        flags = self.zone_flags[self.active_zone[snap.ids]]  # has_skill, task one-hot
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
        task_led = self.task_led[self.active_zone, lead]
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
            path_complete=self.time >= self.path_end,
        )

    def rewards(self, m, action):
        """Per-robot reward ``(B, N)`` from measurements ``m`` and normalised actions
        (:func:`measures.reward`)."""
        crashed = m["collision"][:, None] & self.scenario.terminate_on_collision
        return measures.reward(m["tracking_error"], m["formation_error"][:, None], m["intrusion"],
                               m["robot_collision"], measures.effort(action[..., 0],
                                                                      action[..., 1]),
                               m["task_led"][:, None], crashed,
                               (self.time - self.switch_time)[:, None], self.reward_weights)
