# Frozen copy of formation_env/envs/leader_choice.py before issue 15 (the per-step numpy drive), the
# baseline of benchmarks/leader_decisions.py.  Not used by the package.
"""Learned leader selection: the coordinator as a single-agent Gymnasium env.

``LeaderSelectWrapper(env="six_robots", shuffle_robots=True, ...)`` drives every robot with the
paper's controller (:class:`formation_env.ReferencePolicy`) and stops at each zone entry, where
the group must choose its new leader.  The chosen robot takes slot 0 of the new zone's shape
(``Simulation.assign_leader``), the others re-form by the scenario's ``slot_assignment``
rule, and the controller drives on to the next zone entry or the end of the path.

Episodes differ by the seeded start: with ``shuffle_robots`` (default) the robots (their
skills, names and colours) are dealt to the start slots in a random order each episode, so
which capable robot is where at a switch varies; ``start_jitter`` [m] and ``heading_jitter``
[rad] perturb the start poses (the controller removes such offsets before the first switch).
A zone's specialist stays the scenario's (a named robot), whatever slot it was dealt.

Action space
------------
``Discrete(N)``: the robot that leads in the zone just entered.  ``action_masks()`` (for
sb3-contrib's ``MaskablePPO``) is ``True`` exactly for the robots whose skills include the
zone's task.  A masked-out choice is allowed but costs the task penalty every step.

Observation space
-----------------
``Box(float32)`` of size ``8 N + Z + T``.  Per robot ``i`` (distances over ``length_scale``;
directions in the path frame at the leader slot, x along the path):

====  =====================================================================================
0-1   robot ``i`` relative to the formation centre
2-3   robot ``i`` relative to where the new leader must be (slot 0 of the new shape)
4     1 if robot ``i`` has the zone's task (the action mask)
5     1 if robot ``i`` led before this switch
6     total distance all robots must travel to their new slots if ``i`` is chosen
7     the largest single robot's distance to its new slot if ``i`` is chosen
====  =====================================================================================

then the one-hot of the zone entered (``Z``) and of its task (``T``).  All zero after the end.

Reward
------
Summed over the steps until the next decision (``dt`` each):
``- dt (w_formation e_shape + w_separation max(safe_distance - R_min, 0)^2
+ w_task [task not led by a capable robot]) - w_collision [bodies overlap]``.
It rewards re-forming quickly and safely with the task led by a capable robot.  A collision
ends the episode (when the scenario says so), which would otherwise save the remaining
negative reward: ``w_collision`` (100) is larger than a whole episode's cost.

Episode end
-----------
Terminated when the path ends (or on a collision, if the scenario terminates on one); truncated
when the inner env's ``max_cycles`` run out.  An episode whose path crosses no zone boundary
ends at the first step with reward 0.

Infos
-----
``zone`` (the zone entered, awaiting the decision, or None), ``capable`` (robot indices),
``candidates`` by rule (``specialist``, ``nearest_capable``, ``min_travel``), and for the
segment just driven: ``segment_steps``, ``segment_formation_error`` (mean),
``segment_final_formation_error`` (just before the next zone entry), ``settle_time`` (seconds
from the switch until the formation error falls below ``settle_threshold`` and stays below it
until the next zone entry or the end, as in ``metrics.zone_visits``; None if it never does),
``leader``, ``collision``, ``min_separation``.

Registered as ``formation_env/LeaderSelect-v0``.
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from formation_env.analysis import metrics
from formation_env.core import formation, zones
from formation_env.scenario import Scenario

PER_ROBOT = 8
RULES = ("specialist", "nearest_capable", "min_travel")
OBS_BOUND = 100.0


class LeaderSelectWrapper(gym.Env):
    """See the module docstring."""

    metadata = {"render_modes": []}

    def __init__(self, env="six_robots", shuffle_robots=True, start_jitter=0.0, heading_jitter=0.0,
                 length_scale=5.0, settle_threshold=0.2, safe_distance=1.0, w_formation=1.0,
                 w_separation=5.0, w_task=1.0, w_collision=100.0, max_cycles=None, **overrides):
        from formation_env.envs.parallel import parallel_env
        from formation_env.policies import ReferencePolicy

        if isinstance(env, (str, Path, Scenario)):
            env = parallel_env(env, max_cycles=max_cycles, **overrides)
        elif overrides or max_cycles is not None:
            raise ValueError("max_cycles and scenario overrides apply only when env is a scenario")
        for name, value in (("start_jitter", start_jitter), ("heading_jitter", heading_jitter),
                            ("settle_threshold", settle_threshold)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
        if not length_scale > 0:
            raise ValueError(f"length_scale: expected > 0, got {length_scale!r}")
        self.env = env
        self.base = env.unwrapped
        self.policy = ReferencePolicy(env)
        self.start_jitter, self.heading_jitter = float(start_jitter), float(heading_jitter)
        self.shuffle_robots = bool(shuffle_robots)
        self._robots_raw = [dict(name=r.name, color=r.color, skills=list(r.skills))
                            for r in self.base.scenario.robots]
        self.length_scale = float(length_scale)
        self.settle_threshold = float(settle_threshold)
        self.safe_distance = float(safe_distance)
        self.w = dict(formation=w_formation, separation=w_separation, task=w_task,
                      collision=w_collision)
        sc = self.base.scenario
        self.agents = list(env.possible_agents)
        self.num_robots = N = len(self.agents)
        self.num_zones, self.num_tasks = len(sc.zones), len(sc.tasks)
        size = PER_ROBOT * N + self.num_zones + self.num_tasks
        self.observation_space = spaces.Box(-OBS_BOUND, OBS_BOUND, (size,), dtype=np.float32)
        self.action_space = spaces.Discrete(N)
        self._obs = None
        self._pending = None  # the decision awaited: dict(zone, old_leader, old_slots)
        self._done = True

    # --- helpers ---------------------------------------------------------------------------------

    @property
    def sim(self):
        return self.base.sim

    def _slot_positions(self, zone):
        sim = self.sim
        offs = sim.shape_offsets[zone][None]
        zero = np.zeros_like(offs)
        pose, _ = formation.formation_references(sim.path, sim.time[0:1], (offs, zero, zero, zero),
                                                 sim.d)
        return pose[0, :, :2], float(pose[0, 0, 2])

    def _candidate_slots(self, j):
        p = self._pending
        if self.base.scenario.control.slot_assignment == "exchange":
            return zones.exchange_slots(p["old_slots"], p["old_leader"], j)
        return zones.min_travel_slots(self.sim.state[0, :, :2], p["slot_pos"], j)

    def _travel(self):
        """``(N, N)``: distance of each robot (column) to its new slot if row ``j`` leads."""
        P = self.sim.state[0, :, :2]
        slot_pos = self._pending["slot_pos"]
        return np.stack([np.linalg.norm(P - slot_pos[self._candidate_slots(j)], axis=-1)
                         for j in range(self.num_robots)])

    def action_masks(self) -> np.ndarray:
        """``True`` for the robots that have the pending zone's task (all before/after)."""
        if self._pending is None:
            return np.ones(self.num_robots, dtype=bool)
        return self.sim.capable[self._pending["zone"]].astype(bool).copy()

    def rule_action(self, rule: str) -> int:
        """The leader a fixed rule picks for the pending decision: ``specialist`` (the paper),
        ``nearest_capable`` (capable robot nearest to the leader slot) or ``min_travel``
        (capable robot minimising the total re-formation travel)."""
        if self._pending is None:
            return 0
        zone, capable = self._pending["zone"], self.action_masks()
        if rule == "specialist":
            return int(self.sim.specialist[zone])
        if rule == "nearest_capable":
            P = self.sim.state[0, :, :2]
            dist = np.linalg.norm(P - self._pending["slot_pos"][0], axis=-1)
            return int(np.argmin(np.where(capable, dist, np.inf)))
        if rule == "min_travel":
            return int(np.argmin(np.where(capable, self._pending["travel"].sum(-1), np.inf)))
        raise ValueError(f"rule: expected one of {list(RULES)}, got {rule!r}")

    def _observation(self):
        N, out = self.num_robots, np.zeros(self.observation_space.shape, dtype=np.float64)
        if self._pending is None:
            return out.astype(np.float32)
        p, sim = self._pending, self.sim
        P = sim.state[0, :, :2]
        c, s = np.cos(p["heading"]), np.sin(p["heading"])
        rot = np.array([[c, s], [-s, c]])
        per = np.zeros((N, PER_ROBOT))
        per[:, 0:2] = (P - P.mean(0)) @ rot.T / self.length_scale
        per[:, 2:4] = (P - p["slot_pos"][0]) @ rot.T / self.length_scale
        per[:, 4] = self.action_masks()
        per[:, 5] = np.arange(N) == p["old_leader"]
        per[:, 6] = p["travel"].sum(-1) / self.length_scale
        per[:, 7] = p["travel"].max(-1) / self.length_scale
        out[:PER_ROBOT * N] = per.reshape(-1)
        out[PER_ROBOT * N + p["zone"]] = 1.0
        out[PER_ROBOT * N + self.num_zones + sim.zone_task[p["zone"]]] = 1.0
        return np.clip(out, -OBS_BOUND, OBS_BOUND).astype(np.float32)

    def _drive(self):
        """Run the reference controller until the next zone entry or the episode's end.

        Steps the simulation directly with the same arithmetic as ``ParallelEnv.step`` under
        ``ReferencePolicy`` (float32 observations clipped into the space, the policy's float32
        action times ``torque_limit``), without building per-agent dicts every step.
        """
        sim, base, dt = self.sim, self.base, self.base.dt
        space = base.observation_space(self.agents[0])
        low, high = space.low, space.high
        reward, steps, fe_sum, settle, min_sep, hit = 0.0, 0, 0.0, None, np.inf, False
        trace = []
        terminated = truncated = False
        self._pending = None
        w = self.w
        stop_on_collision = base.scenario.terminate_on_collision
        while True:
            old_slots, old_leader = sim.slots[0].copy(), int(sim.leader[0])
            obs = np.clip(sim.observe()[0].astype(np.float32), low, high)
            action = self.policy.act(obs).astype(np.float64)
            events = sim.step(action[None] * base.torque_limit)
            m = sim.measurements()
            steps += 1
            fe = float(m["formation_error"][0])
            sep = float(m["min_separation"][0])
            collision = bool(m["collision"][0])
            fe_sum += fe
            trace.append(fe)
            min_sep = min(min_sep, sep)
            hit = hit or collision
            reward -= dt * (w["formation"] * fe
                            + w["separation"] * max(self.safe_distance - sep, 0.0) ** 2
                            + w["task"] * (not m["task_led"][0]))
            reward -= w["collision"] * collision
            terminated = bool(m["path_complete"][0] or (stop_on_collision and collision))
            truncated = not terminated and int(sim.steps[0]) >= base.max_cycles
            if terminated or truncated:
                break
            if events:
                zone = int(sim.active_zone[0])
                slot_pos, heading = self._slot_positions(zone)
                self._pending = dict(zone=zone, old_leader=old_leader, old_slots=old_slots,
                                     slot_pos=slot_pos, heading=heading)
                self._pending["travel"] = self._travel()
                break
        # settled: from this step on the error stays below the threshold until the segment ends
        # (the step that enters the next zone already measures the next formation: left out)
        held = trace[:-1] if self._pending is not None else trace
        k = metrics.settling_index(held, self.settle_threshold) if held else None
        settle = None if k is None else (k + 1) * dt
        seg = dict(segment_steps=steps, segment_formation_error=fe_sum / max(steps, 1),
                   segment_final_formation_error=float(held[-1]) if held else float("nan"),
                   settle_time=settle, leader=int(sim.leader[0]), collision=bool(hit),
                   min_separation=float(min_sep))
        self._done = terminated or truncated
        return float(reward), terminated, truncated, seg

    def _info(self, seg=None):
        p = self._pending
        info = dict(zone=None if p is None else self.base.scenario.zones[p["zone"]].name,
                    capable=[] if p is None else np.flatnonzero(self.action_masks()).tolist(),
                    candidates={} if p is None else {r: self.rule_action(r) for r in RULES},
                    time=float(self.sim.time[0]))
        if seg is not None:
            info.update(seg)
        return info

    # --- Gymnasium API ---------------------------------------------------------------------------

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        opts = {}
        if self.shuffle_robots:
            order = self.np_random.permutation(self.num_robots)
            opts["scenario"] = {"robots": [self._robots_raw[k] for k in order]}
        obs, infos = self.env.reset(seed=seed, options=opts)
        if self.start_jitter > 0 or self.heading_jitter > 0:
            poses = np.array([infos[a]["pose"] for a in self.agents])
            poses[:, :2] += self.np_random.uniform(-self.start_jitter, self.start_jitter,
                                                   (self.num_robots, 2))
            poses[:, 2] += self.np_random.uniform(-self.heading_jitter, self.heading_jitter,
                                                  self.num_robots)
            obs, infos = self.env.reset(seed=seed, options={**opts, "poses": poses})
        self._obs = obs  # marks the env as reset
        _, _, _, seg = self._drive()
        seg["settle_time"] = None
        return self._observation(), self._info(seg)

    def step(self, action):
        if self._obs is None:
            raise ValueError("step: call reset() before the first step()")
        if self._pending is None:  # no decision left: the episode ended while driving
            return self._observation(), 0.0, True, False, self._info()
        try:  # an integer (1.0 too), not 1.5, "1", None or NaN
            index = int(action)
            integral = bool(index == action)
        except (TypeError, ValueError, OverflowError):
            index, integral = -1, False
        if not integral or not 0 <= index < self.num_robots:
            raise ValueError(f"action: expected a robot index 0..{self.num_robots - 1}, "
                             f"got {action!r}")
        self.sim.assign_leader(0, index)
        reward, terminated, truncated, seg = self._drive()
        return self._observation(), reward, terminated, truncated, self._info(seg)

    def close(self):
        self.env.close()
