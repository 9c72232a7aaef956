"""Learned leader selection: the coordinator as a decision env, batched or single.

``LeaderSelectVecEnv(scenario="six_robots", num_envs=64, seed=0)`` holds ``B`` environments in
one :class:`formation_env.Simulation` (the compiled kernels when numba is installed).  The
paper's controller (:class:`formation_env.ReferencePolicy`) drives every robot; each
environment stops at its own zone entries, where the group must choose its new leader, while
the others wait (``Simulation.step(..., active=...)``).  One ``step`` takes one decision per
environment and drives each to its next decision.  It is a Gymnasium ``VectorEnv``
(same-step autoreset, ``infos["final_obs"]``) and, through :meth:`LeaderSelectVecEnv.sb3`, an
SB3 ``VecEnv`` with ``action_masks()`` for sb3-contrib's ``MaskablePPO``.

``LeaderSelectWrapper(env="six_robots", ...)`` is its ``B = 1`` view, a single-agent Gymnasium
env (registered as ``formation_env/LeaderSelect-v0``).

The chosen robot takes slot 0 of the new zone's shape (``Simulation.assign_leader``), the
others re-form by the scenario's ``slot_assignment`` rule.  Episodes differ by the seeded
start: with ``shuffle_robots`` (default) the robots are dealt to the start slots (and the
scenario's ``start`` poses, if it has them) in a random order each episode
(``Simulation.reset(robot_order=...)``), so which capable robot is where at a switch varies;
``start_jitter`` [m] and ``heading_jitter`` [rad] perturb the start poses.  Robots keep their
skills and names: a zone's specialist stays the scenario's.

Action space
------------
``Discrete(N)``: the robot that leads in the zone just entered.  ``action_masks()`` is ``True``
exactly for the robots whose skills include the zone's task (all, when no decision is pending).
A masked-out choice is allowed but costs the task penalty every step.

Observation space
-----------------
``Box(float32)`` of size ``8 N + Z + T`` (``formation_env.core.spec.LeaderObservationLayout``).  Per
robot ``i`` (distances over ``length_scale``; directions in the path frame at the leader slot,
x along the path), the fields of ``spec.LEADER_ROBOT``:

================  ===========================================================================
``centre_x, _y``  robot ``i`` relative to the formation centre
``slot_x, _y``    robot ``i`` relative to where the new leader must be (slot 0 of the new shape)
``capable``       1 if robot ``i`` has the zone's task (the action mask)
``led_before``    1 if robot ``i`` led before this switch
``total_travel``  total distance all robots travel to their new slots if ``i`` is chosen
``max_travel``    the largest single robot's distance to its new slot if ``i`` is chosen
================  ===========================================================================

then the one-hot of the zone entered (``Z``) and of its task (``T``).  All zero after the end.

**Upcoming zones** (``lookahead=k``, ``formation_env/LeaderSelect-v1`` takes ``k = 2``; the
default ``lookahead=0`` is the observation above, bit for bit): what a lookahead needs, appended
per upcoming zone ``j = 1..k`` (1: the zone the path enters next, from
:func:`formation_env.scenario.schema.zone_schedule`, the nominal entries along the path) as
``spec.LeaderObservationLayout.upcoming[j - 1]``, ``N + T + 2`` columns:

=================  ==========================================================================
``capable_i``      1 if robot ``i`` has zone ``j``'s task (whom it could be led by), ``N``
``task``           the one-hot of zone ``j``'s task, ``T``
``exists``         1 if the path enters a ``j``-th zone after this one (else the block is 0)
``time_to_entry``  nominal seconds from now until zone ``j``'s entry over ``time_scale`` (30 s),
                   >= 0; for ``j = 1`` the time the group has to re-form in this zone
=================  ==========================================================================

Size ``8 N + Z + T + k (N + T + 2)``; ``spec.LeaderObservationLayout.columns()`` names every
column with its bound.

Reward
------
Summed over the steps until the next decision (``dt`` each):
``- dt (w_formation e_shape + w_separation max(safe_distance - R_min, 0)^2
+ w_task [task not led by a capable robot]) - w_collision [bodies overlap]``.
It rewards re-forming quickly and safely with the task led by a capable robot.  A collision
ends the episode (when the scenario says so), which would otherwise save the remaining
negative reward: ``w_collision`` (100) is larger than a whole episode's cost.

With ``reward="reform_time"`` the reward of a decision is instead minus its cost in the task's
score (:mod:`formation_env.analysis.leader_score`: the seconds until the group re-formed,
the segment's length if it never did, the rest of the episode if it collided), so an episode's
return is minus the score's total.

Episode end
-----------
Terminated when the path ends (or on a collision, if the scenario terminates on one); truncated
when ``max_cycles`` simulation steps run out.  An episode that ends before its first decision
(a path that crosses no zone boundary, or a small ``max_cycles``) ends at the first step with
reward 0 and the flag of how it ended.  ``LeaderSelectWrapper.step`` after the end raises
``ValueError`` (call ``reset``).

Infos
-----
``zone`` (the zone entered, awaiting the decision, or None), ``capable`` (robot indices),
``candidates`` by rule (``specialist``, ``nearest_capable``, ``min_travel``,
``min_reform_time``: the leader each of :data:`formation_env.core.leadership.LEADER_RULES`
picks), ``time``, and for the segment just driven:
``segment_steps``, ``segment_formation_error`` (mean), ``segment_final_formation_error`` (just
before the next zone entry), ``settle_time`` (seconds from the switch until the formation error
falls below ``settle_threshold`` and stays below it until the next zone entry or the end, as in
``metrics.zone_visits``; None if it never does), ``leader``, ``collision``, ``min_separation``.
The vector env gives each as a ``(B,)`` array (``capable (B, N)`` bool, ``candidates`` a dict of
``(B,)`` arrays, -1 where no decision is pending, ``settle_time`` NaN for never).
"""

from __future__ import annotations

import copy
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding

from formation_env import checks
from formation_env.analysis import leader_score
from formation_env.core import geometry, leadership, measures, spec
from formation_env.core.simulation import Simulation
from formation_env.policies import ReferencePolicy
from formation_env.scenario import Scenario, generate, load_scenario
from formation_env.scenario.schema import zone_schedule

try:
    from formation_env.backends.numba import segments as segment_kernels
except ModuleNotFoundError as exc:  # numba is optional (the ``fast`` extra)
    if exc.name not in ("numba", "llvmlite"):
        raise
    segment_kernels = None

RULES = leadership.LEADER_RULES
SEGMENT_KEYS = ("segment_steps", "segment_formation_error", "segment_final_formation_error",
                "settle_time", "leader", "collision", "min_separation")
RENDER_FPS = 2  # frames are decisions, seconds apart
MAX_LOOKAHEAD = 4  # upcoming zones the observation can carry
REWARDS = ("shaped", "reform_time")


def _non_negative(name, value):
    if isinstance(value, bool) or not (np.isreal(value) and np.isfinite(value) and value >= 0):
        raise ValueError(f"{name}: expected a finite number >= 0, got {checks.short(value)}")
    return float(value)


# Gymnasium >= 1.1 names the mode with an enum; 1.0 (our floor) has only the string
_SAME_STEP = getattr(getattr(gym.vector, "AutoresetMode", None), "SAME_STEP", "same-step")


class LeaderSelectVecEnv(gym.vector.VectorEnv):
    """``B`` leader-choice environments stepped together; see the module docstring.

    ``scenario``: a built-in name, a file or a :class:`Scenario`, with ``**overrides``;
    ``seed``: the seed of the first ``reset()`` without one (env ``b`` gets ``seed + b``);
    ``max_cycles``: simulation steps per episode (None: the scenario's ``max_steps``);
    ``autoreset``: reset an ended environment in the same step (False: it stays ended until
    :meth:`reset`, the single-env view); ``lookahead`` (0-4): upcoming zones in the
    observation, each time over ``time_scale`` [s]; ``reward``: ``"shaped"`` (default) or
    ``"reform_time"`` (see the module docstring).

    ``scenario`` may be a mission family (``"generated"`` or a
    :class:`scenario.generate.MissionFamily`): its missions keep the robot count, zones and
    tasks, so the spaces are the same for all.  Every ``reset`` draws a new mission for all
    environments (mission ``k`` after ``reset(seed=s)`` is ``family.mission_seed(s, k)``); an
    environment that ends restarts in the same mission until every environment has ended once,
    when all move to the next mission and those mid-episode are truncated (their decision
    observation in ``final_obs``, so value bootstrapping stays correct).

    Under planned re-formation (``control.reform = "planned"``) a zone entry's transition is
    planned once, for the leader chosen (``Simulation.defer_plans``): the observation, reward
    and infos at a decision do not depend on the plan, and the switch instant's offsets are the
    same for any plan (``Simulation.hold_plans``), so the numbers are those of planning first
    for the rule's leader, as a plain switch does (``tests/test_leader.py``).

    ``compiled_segments``: whether each segment between decisions is driven by one compiled
    call (:mod:`backends.numba.segments`: the numba backend without the barrier filter),
    else step by step in Python (the same numbers).
    """

    metadata = {"autoreset_mode": _SAME_STEP, "render_modes": []}

    def __init__(self, scenario="six_robots", num_envs=8, seed=None, shuffle_robots=True,
                 start_jitter=0.0, heading_jitter=0.0, length_scale=5.0, settle_threshold=0.2,
                 safe_distance=1.0, w_formation=1.0, w_separation=5.0, w_task=1.0,
                 w_collision=100.0, max_cycles=None, backend=None, autoreset=True, lookahead=0,
                 time_scale=30.0, reward="shaped", **overrides):
        self.family = generate.family(scenario)
        if self.family is None and not isinstance(scenario, (str, Path, Scenario)):
            raise ValueError(f"scenario: expected a scenario name, path, Scenario or mission "
                             f"family, got {type(scenario).__name__}")
        if self.family is not None and overrides:
            raise ValueError(f"overrides {sorted(overrides)}: a mission family takes none")
        max_cycles, seed = checks.max_cycles(max_cycles), checks.seed(seed)
        self._max_cycles, self._backend = max_cycles, backend
        self._mission = 0  # missions drawn so far (a family)
        self._family_seed = seed
        self._mission_seed = None  # the seed of the family's mission loaded
        if self.family is not None:
            self._mission_seed = self.family.mission_seed(0 if seed is None else seed, 0)
            sc = self.family.draw(self._mission_seed)
        else:
            sc = load_scenario(scenario, **overrides) if overrides or not isinstance(
                scenario, Scenario) else scenario
        self.start_jitter = _non_negative("start_jitter", start_jitter)
        self.heading_jitter = _non_negative("heading_jitter", heading_jitter)
        self.settle_threshold = _non_negative("settle_threshold", settle_threshold)
        self.safe_distance = _non_negative("safe_distance", safe_distance)
        if not (np.isreal(length_scale) and length_scale > 0):
            raise ValueError(f"length_scale: expected > 0, got {checks.short(length_scale)}")
        self.length_scale = float(length_scale)
        if isinstance(lookahead, bool) or not isinstance(lookahead, (int, np.integer)) or not (
                0 <= lookahead <= MAX_LOOKAHEAD):
            raise ValueError(f"lookahead: expected an integer 0..{MAX_LOOKAHEAD} (upcoming zones "
                             f"in the observation), got {lookahead!r}")
        if not (np.isreal(time_scale) and np.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale: expected a finite number > 0 [s], got {time_scale!r}")
        self.lookahead, self.time_scale = int(lookahead), float(time_scale)
        if reward not in REWARDS:
            raise ValueError(f"reward: expected one of {list(REWARDS)}, got {reward!r}")
        self.reward = reward
        self.w = {k: _non_negative(f"w_{k}", v) for k, v in (
            ("formation", w_formation), ("separation", w_separation), ("task", w_task),
            ("collision", w_collision))}
        checks.positive_int(num_envs, "num_envs")
        self._load(sc, num_envs)
        sim = self.sim
        self.shuffle_robots, self.autoreset = bool(shuffle_robots), bool(autoreset)
        self.num_envs, self.num_robots = B, N = sim.num_envs, sim.num_robots
        self.layout = spec.LeaderObservationLayout(N, len(sc.zones), len(sc.tasks),
                                                   self.lookahead)
        high = self.layout.high.astype(np.float32)
        self.single_observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.single_action_space = spaces.Discrete(N)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, B)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, B)
        self._seed = seed
        self._rngs = [None] * B
        self._started = False
        self._pending = np.zeros(B, dtype=bool)  # a decision awaited
        self._over = np.zeros(B, dtype=bool)  # ended (no autoreset) and not reset since
        self._early_end = np.zeros((B, 2), dtype=bool)  # (term, trunc) before any decision
        self._old_leader = np.zeros(B, dtype=np.int64)
        self._slot_pos = np.zeros((B, N, 2))
        self._heading = np.zeros(B)
        self._travel = np.zeros((B, N, N))
        self._candidates = {r: np.full(B, -1, dtype=np.int64) for r in RULES}
        self._ended_once = np.zeros(B, dtype=bool)  # since this mission was drawn (a family)
        # the upcoming zones of each pending decision (lookahead): index (-1: none), entry time
        self._upcoming = np.full((B, self.lookahead), -1, dtype=np.int64)
        self._upcoming_time = np.zeros((B, self.lookahead))

    def reseed(self, seed):
        """The seed of the next :meth:`reset` without one (an SB3 VecEnv's ``seed``)."""
        self._seed, self._started = seed, False

    def _load(self, scenario, num_envs):
        """Build the simulation (and controller) of ``scenario``."""

        self.sim = Simulation(scenario, num_envs, self._backend)
        # a zone entry's transition is planned once, for the leader chosen (assign_leader), not
        # first for the rule's (the same numbers: Simulation.hold_plans)
        self.sim.defer_plans = True
        self.scenario, self.dt = scenario, self.sim.dt
        self.policy = ReferencePolicy(self.sim, backend=self.sim.backend)
        self.schedule = zone_schedule(scenario)  # the nominal zone entries (lookahead)
        self.max_cycles = scenario.max_steps if self._max_cycles is None else self._max_cycles
        self.sim_obs = None  # the simulation's observations (B, N, obs) for the controller
        # the compiled segment loop (segment_kernels) where it applies, else the Python loop
        self.compiled_segments = segment_kernels is not None and segment_kernels.supports(
            self.sim, self.max_cycles)

    def _next_mission(self):
        """A family's next mission, for every environment (the spaces stay: the family fixes
        the robots, zones and tasks)."""
        fam = self.family
        seed = fam.mission_seed(self._family_seed, self._mission)
        self._mission += 1
        if seed != self._mission_seed:  # (the constructor's mission is reused)
            self._load(fam.draw(seed), self.num_envs)
            self._mission_seed = seed
        self._ended_once[:] = False

    # --- decisions -------------------------------------------------------------------------------

    def action_masks(self) -> np.ndarray:
        """``(B, N)`` bool: the robots with the pending zone's task (all where none pends)."""
        ids = np.flatnonzero(self._pending)
        masks = np.ones((self.num_envs, self.num_robots), dtype=bool)
        masks[ids] = self.sim.capable_robots(ids)
        return masks

    def rule_actions(self, rule: str) -> np.ndarray:
        """``(B,)``: the leader rule ``rule`` (one of :data:`RULES`) picks for each pending
        decision (0 where none pends)."""
        if rule not in RULES:
            raise ValueError(f"rule: expected one of {list(RULES)}, got {checks.short(rule)}")
        return np.where(self._pending, self._candidates[rule], 0)

    def _decide(self, ids, old_leaders):
        """Record the decisions now pending in environments ``ids``."""
        self._pending[ids] = True
        self._old_leader[ids] = old_leaders
        sim = self.sim
        self._slot_pos[ids], self._heading[ids] = sim.slot_positions(ids)
        self._travel[ids] = sim.travel(ids, self._slot_pos[ids])
        for rule in RULES:
            self._candidates[rule][ids] = sim.rule_leaders(rule, ids, self._slot_pos[ids],
                                                           self._travel[ids].sum(-1))
        if self.lookahead:
            self._upcoming[ids], self._upcoming_time[ids] = self.upcoming_zones(ids)

    def upcoming_zones(self, ids):
        """``(zones, times)``, each ``(len(ids), lookahead)``: the zones the path enters after
        the active zone of environments ``ids`` (-1 past the last) and the nominal time of each
        entry (:func:`scenario.schema.zone_schedule`).  The active zone's place in the schedule
        is its entry nearest in time to now, so a path that visits a zone twice is followed."""
        zone_ids = np.array([z for z, _ in self.schedule], dtype=np.int64)
        times = np.array([t for _, t in self.schedule])
        L = self.lookahead
        out, at = np.full((len(ids), L), -1, dtype=np.int64), np.zeros((len(ids), L))
        for k, b in enumerate(ids):
            here = np.flatnonzero(zone_ids == self.sim.active_zone[b])
            if not len(here):
                continue
            pos = int(here[np.argmin(np.abs(times[here] - self.sim.time[b]))])
            nxt = zone_ids[pos + 1:pos + 1 + L]
            out[k, :len(nxt)], at[k, :len(nxt)] = nxt, times[pos + 1:pos + 1 + L]
        return out, at

    def clone(self):
        """An independent copy of this env in its current state (``copy.deepcopy``): stepping
        it gives the numbers this env would give, and leaves this one as it is (the lookahead
        oracle, :mod:`formation_env.policies.leader_oracle`)."""
        return copy.deepcopy(self)

    def _observations(self):
        """``(B, size)`` float32: the decision observations (zero where none pends)."""
        out = np.zeros((self.num_envs, self.layout.size))
        ids = np.flatnonzero(self._pending)
        if len(ids):
            sim, col = self.sim, spec.LEADER_COLUMN
            P = sim.state[ids, :, :2]
            c, s = np.cos(self._heading[ids]), np.sin(self._heading[ids])
            rot = np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)  # (E, 2, 2)

            def path_frame(vectors):  # (E, N, 2) world -> path frame, over length_scale
                return np.einsum("eij,enj->eni", rot, vectors) / self.length_scale

            per = np.zeros((len(ids), self.num_robots, spec.LEADER_ROBOT_SIZE))
            per[..., spec.LEADER_CENTRE] = path_frame(P - P.mean(1, keepdims=True))
            per[..., spec.LEADER_SLOT] = path_frame(P - self._slot_pos[ids, :1])
            per[..., col["capable"]] = sim.capable_robots(ids)
            per[..., col["led_before"]] = np.arange(self.num_robots) == self._old_leader[ids,
                                                                                         None]
            travel = self._travel[ids]
            per[..., col["total_travel"]] = travel.sum(-1) / self.length_scale
            per[..., col["max_travel"]] = travel.max(-1) / self.length_scale
            out[ids, self.layout.robots] = per.reshape(len(ids), -1)
            zone = sim.active_zone[ids]
            out[ids, self.layout.zones.start + zone] = 1.0
            out[ids, self.layout.tasks.start + sim.zone_task[zone]] = 1.0
            self._upcoming_observations(out, ids)
        high = self.single_observation_space.high
        return np.clip(out, -high, high).astype(np.float32)

    def _upcoming_observations(self, out, ids):
        """Fill the upcoming zones' blocks (``lookahead``) of observations ``out[ids]``."""
        if not self.lookahead:
            return
        sim, N, T = self.sim, self.num_robots, len(self.scenario.tasks)
        capable = self.scenario.capable()
        col = spec.LEADER_UPCOMING_COLUMN
        for j, block in enumerate(self.layout.upcoming):
            zone = self._upcoming[ids, j]
            there = zone >= 0
            rows = np.zeros((len(ids), self.layout.upcoming_size))
            rows[there, :N] = capable[zone[there]]
            rows[np.flatnonzero(there), N + sim.zone_task[zone[there]]] = 1.0
            rows[there, N + T + col["exists"]] = 1.0
            wait = np.maximum(self._upcoming_time[ids, j] - sim.time[ids], 0.0)
            rows[there, N + T + col["time_to_entry"]] = wait[there] / self.time_scale
            out[ids, block] = rows

    # --- driving ---------------------------------------------------------------------------------

    def _drive(self, driving):
        """Run the reference controller in environments ``driving (B,)`` until each reaches its
        next zone entry or its episode's end (the others wait).  Returns the segments' rewards,
        ``terminated``, ``truncated`` and statistics, all ``(B,)``: compiled
        (:mod:`formation_env.backends.numba.segments`) where ``compiled_segments``, else by
        :meth:`_drive_steps`, the same numbers."""
        if not self.compiled_segments:
            return self._drive_steps(driving)
        sim, B = self.sim, self.num_envs
        stats = (np.zeros(B), np.zeros(B), np.zeros(B, dtype=np.int64),
                 np.zeros(B, dtype=np.int64), np.full(B, -1, dtype=np.int64), np.full(B, np.nan),
                 np.full(B, np.inf), np.zeros(B, dtype=bool), np.zeros(B, dtype=bool),
                 np.zeros(B, dtype=bool))
        status, zone = np.zeros(B, dtype=np.int64), np.full(B, geometry.NO_ZONE, dtype=np.int64)
        no = np.zeros(B, dtype=bool)
        segment_kernels.drive(self, driving, no, stats, status, zone)
        entered = np.flatnonzero(status == segment_kernels.ENTERED)
        if len(entered):  # the switches, then the steps that entered, measured after them
            old_leaders = sim.leader[entered].copy()
            sim.switch(entered, zone[entered])
            resume = np.zeros(B, dtype=bool)
            resume[entered] = True
            segment_kernels.drive(self, resume, resume, stats, status, zone)
            decided = status[entered] == segment_kernels.DECISION
            if decided.any():
                self._decide(entered[decided], old_leaders[decided])
            self._plan_held(entered[~decided])
        return self._segments(*stats)

    def _plan_held(self, ids):
        """Plan the held transitions (``Simulation.defer_plans``) of environments ``ids``, which
        entered a zone and ended there (no decision follows), for the rule's leader: the
        simulation is left as a switch without deferral leaves it."""
        if len(ids) and self.sim.scenario.control.reform == "planned":
            self.sim.plan_reform(ids)

    def _segments(self, reward, fe_sum, steps, held_steps, last_above, final_fe, min_sep, hit,
                  terminated, truncated):
        """``_drive``'s results from the segments' running statistics."""
        settled = (held_steps > 0) & (last_above < held_steps - 1)
        seg = dict(segment_steps=steps, segment_formation_error=fe_sum / np.maximum(steps, 1),
                   segment_final_formation_error=final_fe,
                   settle_time=np.where(settled, (last_above + 2) * self.dt, np.nan),
                   leader=self.sim.leader.copy(), collision=hit, min_separation=min_sep)
        return reward, terminated, truncated, seg

    def _drive_steps(self, driving):
        """:meth:`_drive` in Python, step by step for the whole batch (the numpy backend's, and
        the reference the compiled loop is tested against)."""
        sim, B, w, dt = self.sim, self.num_envs, self.w, self.dt
        driving = driving.copy()
        reward, fe_sum = np.zeros(B), np.zeros(B)
        steps, held_steps = np.zeros(B, dtype=np.int64), np.zeros(B, dtype=np.int64)
        last_above = np.full(B, -1, dtype=np.int64)  # last held step with error >= threshold
        final_fe, min_sep = np.full(B, np.nan), np.full(B, np.inf)
        hit, terminated, truncated = (np.zeros(B, dtype=bool) for _ in range(3))
        old_leaders = np.zeros(B, dtype=np.int64)
        obs = self.sim_obs
        thr, safe, torque_limit = self.settle_threshold, self.safe_distance, sim.torque_limit
        while driving.any():
            every = driving.all()
            action = self.policy.act(obs).astype(np.float64)  # as env.py applies it
            events = sim.step(action * torque_limit, None if every else driving)
            obs, m, _ = sim.evaluate(action)
            fe, sep = m["formation_error"], m["min_separation"]
            cost = measures.decision_cost(fe, sep, m["task_led"], m["collision"],
                                          w["formation"], w["separation"], w["task"],
                                          w["collision"], safe, dt)
            term, trunc = sim.episode_end(m, self.max_cycles)
            if not every:
                term &= driving
                trunc &= driving
            ended = term | trunc
            held = driving.copy()
            for e in events:  # the step that enters the next zone measures the next formation
                b = e["env"]
                old_leaders[b] = e["old_leader"]
                if not ended[b]:
                    held[b] = False
            self._plan_held(np.array([e["env"] for e in events if ended[e["env"]]], dtype=int))
            np.subtract(reward, cost, out=reward, where=driving)
            np.add(fe_sum, fe, out=fe_sum, where=driving)
            np.minimum(min_sep, sep, out=min_sep, where=driving)
            hit |= driving & m["collision"]
            steps += driving
            # settling is judged on the segment's own formation (held steps only)
            np.copyto(last_above, held_steps, where=held & ~(fe < thr))
            np.copyto(final_fe, fe, where=held)
            held_steps += held
            if ended.any():
                terminated |= term
                truncated |= trunc
                driving &= ~ended
            if events:
                entered = np.array([e["env"] for e in events])
                entered = entered[driving[entered]]
                if len(entered):
                    self._decide(entered, old_leaders[entered])
                    driving[entered] = False
        self.sim_obs = obs
        return self._segments(reward, fe_sum, steps, held_steps, last_above, final_fe, min_sep,
                              hit, terminated, truncated)

    def _refresh(self, ids):
        """The controller's observations of environments ``ids`` after their state changed."""
        if len(ids):
            self.sim_obs[ids] = self.sim.observations(self.sim.snapshot(ids))

    def _reset_envs(self, ids, seeds):
        """Reset environments ``ids`` (seeds: one int or None each) and drive each to its first
        decision."""
        sim, N = self.sim, self.num_robots
        for b, seed in zip(ids, seeds):
            if seed is not None or self._rngs[b] is None:
                self._rngs[b] = seeding.np_random(seed)[0]
        order = (np.stack([self._rngs[b].permutation(N) for b in ids])
                 if self.shuffle_robots else None)
        sim.reset(ids, seeds=seeds, robot_order=order)
        if self.start_jitter > 0 or self.heading_jitter > 0:
            poses = sim.state[ids, :, :3].copy()
            for k, b in enumerate(ids):
                rng = self._rngs[b]
                poses[k, :, :2] += rng.uniform(-self.start_jitter, self.start_jitter, (N, 2))
                poses[k, :, 2] += rng.uniform(-self.heading_jitter, self.heading_jitter, N)
            sim.reset(ids, seeds=seeds, poses=poses, robot_order=order)
        if self.sim_obs is None:
            self.sim_obs = sim.observations()
        self._refresh(ids)
        self._pending[ids] = False
        self._over[ids] = False
        for rule in RULES:
            self._candidates[rule][ids] = -1
        driving = np.zeros(self.num_envs, dtype=bool)
        driving[ids] = True
        _, term, trunc, _ = self._drive(driving)
        self._early_end[ids] = np.stack([term, trunc], -1)[ids]

    def _infos(self, seg=None):
        p = self._pending
        names = self.sim.zone_names
        infos = dict(
            zone=np.array([names[z] if pend else None
                           for z, pend in zip(self.sim.active_zone, p)], dtype=object),
            capable=self.action_masks() & p[:, None],
            candidates={r: np.where(p, c, -1) for r, c in self._candidates.items()},
            time=self.sim.time.copy())
        if seg is not None:
            infos.update(seg)
        return infos

    # --- Gymnasium VectorEnv API -----------------------------------------------------------------

    def reset(self, seed=None, options=None):
        """Reset every environment: env ``b`` with seed ``seed + b`` (None: the constructor's
        ``seed`` the first time, else each env's own generator), or ``seed[b]`` given a list of
        ``B`` (e.g. the same seed for every env: the same start, for paired comparisons; a
        family's mission then follows ``seed[0]``).  No options are taken."""
        if options:
            raise ValueError(f"options: LeaderSelectVecEnv.reset takes none, got "
                             f"{checks.short(options)}")
        if isinstance(seed, (list, tuple, np.ndarray)):
            if len(seed) != self.num_envs:
                raise ValueError(f"seed: expected one seed per env ({self.num_envs}), got "
                                 f"{len(seed)}")
            seeds = [checks.seed(x, f"seed[{b}]") for b, x in enumerate(seed)]
            if self.family is not None:
                self._family_seed, self._mission = seeds[0] or 0, 0
                self._next_mission()
            self._reset_envs(np.arange(self.num_envs), seeds)
            self._started = True
            return self._observations(), self._infos()
        seed = checks.seed(seed)
        if seed is None and not self._started:
            seed = self._seed
        if self.family is not None:  # a new mission at every reset
            if seed is not None:
                self._family_seed, self._mission = seed, 0
            elif self._family_seed is None:
                self._family_seed = int(np.random.SeedSequence().generate_state(1)[0])
            self._next_mission()
        ids = np.arange(self.num_envs)
        self._reset_envs(ids, [None if seed is None else seed + int(b) for b in ids])
        self._started = True
        return self._observations(), self._infos()

    def step(self, actions):
        if not self._started:
            raise ValueError("step: call reset() before the first step()")
        if self._over.any():
            raise ValueError(f"step: the episode of env {np.flatnonzero(self._over)[0]} has "
                             f"ended; call reset()")
        a = self._check_actions(actions)
        pend = self._pending.copy()
        ids = np.flatnonzero(pend)
        if len(ids):
            self.sim.assign_leader(ids, a[ids])
            self._refresh(ids)
        self._pending[:] = False
        decided_at = self.sim.time.copy()
        reward, terminated, truncated, seg = self._drive(pend)
        if self.reward == "reform_time":  # minus the task's score's cost of each decision
            cost = leader_score.switch_cost(seg["settle_time"], seg["segment_steps"] * self.dt,
                                            seg["collision"],
                                            self.max_cycles * self.dt - decided_at)
            reward = np.where(pend, -cost, 0.0)
        # an episode that ended before any decision ends now, with the flag of how it ended
        terminated[~pend], truncated[~pend] = self._early_end[~pend].T
        done = terminated | truncated
        obs = self._observations()
        infos = self._infos(seg)
        self._ended_once |= done
        if self.autoreset and self.family is not None and self._ended_once.all():
            # every env has ended an episode of this mission: all move on to the next one, those
            # mid-episode truncated (their decision observation in final_obs)
            truncated |= ~done
            final = np.empty(self.num_envs, dtype=object)
            for b in range(self.num_envs):
                final[b] = obs[b].copy()
            self._next_mission()
            ids = np.arange(self.num_envs)
            self._reset_envs(ids, [None] * self.num_envs)
            obs = self._observations()
            fresh = self._infos()
            for key in ("zone", "capable", "time", "candidates"):
                infos[key] = fresh[key]
            infos["final_obs"], infos["_final_obs"] = final, np.ones(self.num_envs, dtype=bool)
        elif done.any():
            ended = np.flatnonzero(done)
            if self.autoreset:
                final = np.empty(self.num_envs, dtype=object)
                for b in ended:
                    final[b] = obs[b].copy()
                self._reset_envs(ended, [None] * len(ended))
                new = self._observations()
                obs[ended] = new[ended]
                infos["final_obs"], infos["_final_obs"] = final, done
                # the reset envs' next decisions
                fresh = self._infos()
                for key in ("zone", "capable", "time"):
                    infos[key][ended] = fresh[key][ended]
                for r in RULES:
                    infos["candidates"][r][ended] = fresh["candidates"][r][ended]
            else:
                self._over[ended] = True
        return obs, reward, terminated, truncated, infos

    def _check_actions(self, actions):
        """``(B,)`` robot indices: integers, or floats with integral values; not bools,
        complex numbers, strings or another shape."""
        try:
            a = np.asarray(actions)
            integral = a.dtype.kind in "iuf" and a.shape == (self.num_envs,) and bool(
                np.isfinite(a).all())
            index = a.astype(np.int64) if integral else None
            integral = integral and bool(np.all(index == a))
        except (TypeError, ValueError, OverflowError):
            integral = False
        if not integral or not np.all((index >= 0) & (index < self.num_robots)):
            raise ValueError(f"actions: expected {self.num_envs} robot indices 0.."
                             f"{self.num_robots - 1} (shape ({self.num_envs},)), got "
                             f"{checks.short(actions)}")
        return index

    def close(self, **kwargs):
        pass

    def sb3(self):
        """This env as a stable-baselines3 ``VecEnv`` (with ``action_masks()``)."""
        return _sb3_class()(self)


_SB3_CLASS = None


def drive_mission(scenario, seed: int = 0, shuffle: bool = False) -> dict:
    """Drive ``scenario`` with the reference controller and the paper's ``specialist`` rule
    (``shuffle``: the robots dealt to the start slots in a seeded random order):
    ``completed`` (the path's end reached with no body overlap and every zone entered),
    ``collision``, ``zones_entered`` (names), ``decisions``, ``steps``
    (:func:`formation_env.scenario.generate.check_mission`)."""
    start = Simulation(scenario, 1)  # the zone the formation starts in (no decision there)
    start.reset(seeds=[seed])
    entered = {start.zone_names[int(start.active_zone[0])]} - {None}
    venv = LeaderSelectVecEnv(scenario, 1, shuffle_robots=shuffle, autoreset=False)
    _, infos = venv.reset(seed=seed)
    collision, done, decisions = False, False, 0
    while not done:
        if infos["zone"][0] is not None:
            entered.add(infos["zone"][0])
            decisions += 1
        _, _, term, trunc, infos = venv.step(venv.rule_actions("specialist"))
        done = bool(term[0] or trunc[0])
        collision |= bool(infos["collision"][0])
    complete = bool(venv.sim.time[0] >= scenario.episode_time - 1e-9)
    return dict(completed=complete and not collision and len(entered) == len(scenario.zones),
                collision=collision, zones_entered=sorted(entered), decisions=decisions,
                steps=int(venv.sim.steps[0]))


generate.register_mission_check(drive_mission)


def _sb3_class():
    """The SB3 adapter, built on first use (stable-baselines3 is optional)."""
    global _SB3_CLASS
    if _SB3_CLASS is not None:
        return _SB3_CLASS
    from formation_env import extras

    VecEnv = extras.require("stable_baselines3.common.vec_env", "LeaderSelectVecEnv.sb3()").VecEnv

    class LeaderSelectSB3VecEnv(VecEnv):
        """:class:`LeaderSelectVecEnv` as an SB3 ``VecEnv``: ``step_wait`` gives
        ``(obs, rewards, dones, infos)``, each ``infos[b]`` with ``terminal_observation`` and
        ``TimeLimit.truncated`` at an episode's end; ``action_masks()`` ``(B, N)``."""

        def __init__(self, venv: LeaderSelectVecEnv):
            self.venv = venv
            super().__init__(venv.num_envs, venv.single_observation_space,
                             venv.single_action_space)
            self._actions = None

        def seed(self, seed=None):
            seed = checks.seed(seed)  # not -1, 1.5, "0" or nan: refused before it is kept
            self.venv.reseed(seed)
            return [None if seed is None else seed + b for b in range(self.num_envs)]

        def set_options(self, options=None):
            """No reset options are taken: None, ``{}`` or a list of empty ones only."""
            slots = [options] if options is None or isinstance(options, dict) else options
            if not isinstance(slots, (list, tuple)) or any(o for o in slots):
                raise ValueError(f"options: LeaderSelectVecEnv takes no reset options, got "
                                 f"{checks.short(options)}")

        def reset(self):
            obs, _ = self.venv.reset()
            return obs

        def step_async(self, actions):
            self._actions = self.venv._check_actions(actions)  # (B,) indices, checked now

        def step_wait(self):
            obs, reward, term, trunc, infos = self.venv.step(self._actions)
            dones = term | trunc
            out = []
            for b in range(self.num_envs):
                info = {k: infos[k][b] for k in SEGMENT_KEYS}
                if dones[b]:
                    info["terminal_observation"] = infos["final_obs"][b]
                    info["TimeLimit.truncated"] = bool(trunc[b] and not term[b])
                out.append(info)
            return obs, reward.astype(np.float32), dones, out

        def action_masks(self):
            return self.venv.action_masks()

        def close(self):
            self.venv.close()

        def get_attr(self, attr_name, indices=None):
            value = getattr(self, attr_name) if attr_name == "action_masks" else getattr(
                self.venv, attr_name)
            return [value for _ in self._get_indices(indices)]

        def set_attr(self, attr_name, value, indices=None):
            setattr(self.venv, attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            idx = list(self._get_indices(indices))
            if method_name == "action_masks":
                return list(self.venv.action_masks()[idx])
            result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
            return [result for _ in idx]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False for _ in self._get_indices(indices)]

        def _get_indices(self, indices):
            if indices is None:
                return range(self.num_envs)
            return [indices] if isinstance(indices, (int, np.integer)) else indices

    _SB3_CLASS = LeaderSelectSB3VecEnv
    return _SB3_CLASS


class LeaderSelectWrapper(gym.Env):
    """The single-env view of :class:`LeaderSelectVecEnv` (``B = 1``, no autoreset); see the
    module docstring.  ``render_mode="rgb_array"`` draws the formation at each decision."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": RENDER_FPS}

    def __init__(self, env="six_robots", render_mode=None, **kwargs):
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode: expected None or one of "
                             f"{self.metadata['render_modes']}, got {checks.short(render_mode)}")
        if generate.family(env) is None and not isinstance(env, (str, Path, Scenario)):
            raise ValueError(f"env: expected a scenario name, path, Scenario or mission family "
                             f"(the wrapper builds its own simulation), got {type(env).__name__}")
        self.render_mode = render_mode
        self.venv = LeaderSelectVecEnv(env, 1, autoreset=False, **kwargs)
        self.num_robots = self.venv.num_robots
        self.observation_space = self.venv.single_observation_space
        self.action_space = self.venv.single_action_space
        self._renderer = None

    @property
    def sim(self):
        return self.venv.sim

    @property
    def scenario(self):
        """The scenario (of a family: this episode's mission)."""
        return self.venv.scenario

    def action_masks(self) -> np.ndarray:
        return self.venv.action_masks()[0]

    def rule_action(self, rule: str) -> int:
        """The leader a fixed rule (:data:`RULES`) picks for the pending decision (0 if none)."""
        return int(self.venv.rule_actions(rule)[0])

    @staticmethod
    def _info(infos):
        zone, capable = infos["zone"][0], infos["capable"][0]
        info = dict(zone=zone, capable=np.flatnonzero(capable).tolist(),
                    candidates={} if zone is None else {r: int(c[0])
                                                        for r, c in infos["candidates"].items()},
                    time=float(infos["time"][0]))
        for k in SEGMENT_KEYS:
            if k in infos:
                v = infos[k][0]
                info[k] = v.item() if hasattr(v, "item") else v
        if "settle_time" in info and np.isnan(info["settle_time"]):
            info["settle_time"] = None
        return info

    def reset(self, seed=None, options=None):
        seed = checks.seed(seed)  # refused before anything changes (not gymnasium's Error)
        if options:
            raise ValueError(f"options: LeaderSelectWrapper.reset takes none, got "
                             f"{checks.short(options)}")
        super().reset(seed=seed)
        if seed is None and self.venv._rngs[0] is None:  # first reset: a seed from gymnasium's
            seed = int(self.np_random.integers(2**31))
        obs, infos = self.venv.reset(seed=seed)
        if self.venv.family is not None and self._renderer is not None:
            self._renderer.close()  # a new mission: a new view
            self._renderer = None
        return obs[0], self._info(infos)

    def step(self, action):
        try:  # an integer (1.0 too), not 1.5, "1", None or NaN
            index = int(action)
            integral = bool(index == action)
        except (TypeError, ValueError, OverflowError):
            index, integral = -1, False
        if not integral or not 0 <= index < self.num_robots:
            raise ValueError(f"action: expected a robot index 0..{self.num_robots - 1}, "
                             f"got {checks.short(action)}")
        decision = bool(self.venv._pending[0])
        obs, reward, term, trunc, infos = self.venv.step(np.array([index]))
        info = self._info(infos)
        if not decision:  # the episode had ended before any decision: no segment was driven
            info = {k: v for k, v in info.items() if k not in SEGMENT_KEYS}
        return obs[0], float(reward[0]), bool(term[0]), bool(trunc[0]), info

    def render(self):
        if self.render_mode is None:
            return None
        if self._renderer is None:
            from formation_env.analysis.render import Renderer

            self._renderer = Renderer(self.scenario, self.render_mode, RENDER_FPS)
        return self._renderer.draw(self.sim, 0)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
        self.venv.close()
