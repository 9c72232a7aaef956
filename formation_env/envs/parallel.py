"""Formation: specialised robots that hand over the lead as their formation crosses task zones.

A PettingZoo ``ParallelEnv`` (and its AEC version) over :class:`formation_env.Simulation`
with one environment (``B = 1``).  This module only translates between dicts of agents and the
simulation's arrays; all the physics and every number lives in ``sim.py``, so this env and the
batched vector env give identical figures for the same seed.

.. code-block:: python

    import formation_env

    env = formation_env.parallel_env("paper")
    obs, infos = env.reset(seed=0)
    policy = formation_env.ReferencePolicy(env)       # the paper's controller
    while env.agents:
        obs, rewards, terminations, truncations, infos = env.step(policy(obs))

Description
-----------
``N`` differential-drive robots (a torque-level Euler-Lagrange model, corrected as in
``docs/model-notes.md``) drive in leader-follower formation along a leader path.  The plane is
cut into rectangular zones, each needing a task; when the formation's centre enters a zone, the
robot with that zone's skill becomes the leader and the group re-forms around it.  Each agent is
one robot and chooses its two wheel torques every ``dt`` seconds.  The paper's controller
(backstepping into feedback linearisation plus repulsive potentials) is available as
:class:`formation_env.ReferencePolicy`, acting from these observations alone.

Agents
------
``"robot_0" .. "robot_{N-1}"`` in scenario order (the scenario's robot names, e.g. ``red``,
are display names used by the renderer).  All agents start together and end together.

Action space
------------
``Box(-1, 1, (2,), float32)`` per agent: normalised wheel torques, held for ``dt``.

==  =========  ===================================================================
0   a_right    right wheel torque / ``torque_limit``
1   a_left     left wheel torque / ``torque_limit``
==  =========  ===================================================================

Wheel torque = ``clip(a, -1, 1) * env.unwrapped.torque_limit`` [N m].  Out-of-range actions
are clipped (the clipped action is what the effort penalty sees), however large.  Any array-like
of two numbers is accepted (NumPy arrays of any integer, float or bool dtype, Python lists and
tuples; booleans count as 0 and 1, as in Gymnasium's ``Box.contains``).  A NaN or infinite
entry, a shape other than ``(2,)``, a non-numeric dtype (strings, complex, objects, ``None``,
Python integers beyond 64 bits), or a missing or unknown agent key raises ``ValueError`` naming
the agent, and the step is not taken: the env is left as it was.  Unlike MPE2, the AEC factory
adds no ``ClipOutOfBoundsWrapper``: the env clips by itself; the AEC env checks each action as
it is given, so a refused action names its agent at once and that agent may simply act again.

Observation space
-----------------
``Box(-bound, bound, (12 + T + 4 (N - 1),), float32)`` per agent, with ``T`` the number of
distinct zone tasks; values are clipped into the bounds.  Everything is in the robot's own body
frame (x ahead, y to the left), so the paper's controller can act from it alone.

=========================  ==========================================================  =======
index                      observation                                                 bound
=========================  ==========================================================  =======
0  ``v``                   forward speed of the axle midpoint [m/s]                    10
1  ``omega``               turn rate [rad/s]                                           20
2  ``e1``                  tracking error to the own reference, along x [m] (eq 22)    100
3  ``e2``                  tracking error, along y [m]                                 100
4  ``sin_e3``              sine of the heading error ``theta_r - theta``               1
5  ``cos_e3``              cosine of the heading error                                 1
6  ``v_r``                 reference forward speed [m/s]                               10
7  ``omega_r``             reference turn rate [rad/s]                                 20
8  ``dv_r``                rate of ``v_r`` [m/s^2] (controller feed-forward)           100
9  ``domega_r``            rate of ``omega_r`` [rad/s^2] (controller feed-forward)     1000
10 ``is_leader``           1 if this robot leads now                                   1
11 ``has_skill``           1 if this robot has the active zone's task                  1
12 .. 11+T                 one-hot of the active zone's task (tasks sorted by name;    1
                           all zero before the formation enters any zone)
12+T+4k, 12+T+4k+1        ``dx``, ``dy``: ``R_i^T (P_j - P_i)`` for the k-th other    1000
                           robot ``j`` (in index order, skipping ``i``) [m]
12+T+4k+2, 12+T+4k+3      ``dvx``, ``dvy``: ``R_i^T (dP_j/dt - dP_i/dt)`` [m/s]       100
=========================  ==========================================================  =======

``P`` is the robot's reference point, ``d`` ahead of the axle; ``R_i`` its rotation.  The
layout is ``spec.OWN``, the task one-hot, then ``spec.NEIGHBOUR`` per other robot
(``formation_env/core/spec.py``, which this table is tested against).

State space (``env.state()``, for centralised critics)
------------------------------------------------------
``Box(float32)`` of size ``12 N + N + Z + 1``: per robot ``[x, y, theta, v, omega, x_r, y_r,
theta_r, v_r, omega_r, dv_r, domega_r]`` (world frame, robot then reference; positions bounded
by 1000 m, angles by pi, rates as above), then the leader one-hot (``N``), the active zone
one-hot (``Z``, all zero before the first zone) and the elapsed fraction of the path time
(``[0, 1]``).  Clipped into the bounds.

Rewards
-------
Per agent ``i``, each step (weights from the scenario's ``[reward]`` table, ``sim.rewards``),
with the cost

``c_i = w_tracking |P_i - P_ref,i|^2 + w_formation e_shape^2 + w_separation sum_j
max(L - R_ij, 0)^2 + w_effort |a_i|^2 >= 0``

(``e_shape`` the RMS over followers of their position error relative to the leader's,
``R_ij`` the distance between reference points, ``L`` the repulsion range):

* ``r_i = (1 - w_task) / (1 + c_i) + w_task [the active zone's task is led by a robot that
  has the skill]``, in ``[0, 1]`` (``w_task`` in ``[0, 1]``), on a step without a collision;
* ``r_i = -1`` while robot ``i``'s body overlaps another and the episode goes on
  (``terminate_on_collision = false``);
* ``r_i = -w_collision (max_steps + 1)`` for **every** agent on the step whose collision ends
  the episode (``terminate_on_collision = true``, the default; ``w_collision >= 1``).

Default weights: tracking 1, formation 1, separation 5, effort 0.01, task 0.1, collision 1.
Why this cannot be gamed: a completed collision-free episode returns ``>= 0`` for every agent,
and an episode that a crash ends at any step ``k <= max_steps`` returns at most
``(k - 1) - w_collision (max_steps + 1) < 0``, for every agent and so in the mean over agents
(``tests/test_reward_property.py`` checks it on every built-in scenario and on random ones).

Episode end
-----------
* Termination (all agents): the path ends (``time >= episode_time``), or two robot bodies
  overlap when the scenario has ``terminate_on_collision = true`` (the default).
* Truncation (all agents): ``max_cycles`` steps were taken without a termination.  At most one
  of the two flags is set: a termination on the last allowed step is reported as a termination.
* After the end ``env.agents`` is empty; calling ``step`` again raises ``ValueError`` (so does
  ``step`` before the first ``reset``).  Call ``reset()``.

Arguments
---------
``parallel_env(scenario="paper", render_mode=None, max_cycles=None, backend=None,
info_mode="numeric", **overrides)`` and ``env(...)`` (AEC) take:

* ``scenario``: a built-in name (``formation_env.builtin_scenarios()``), a path to a TOML/YAML
  file, or a :class:`formation_env.Scenario`.
* ``render_mode``: ``None``, ``"human"`` (a pygame window, drawn every step) or
  ``"rgb_array"`` (``render()`` returns ``H x W x 3`` uint8).  pygame-ce is imported only when
  a frame is first drawn.
* ``max_cycles``: steps before truncation; ``None`` means ``scenario.max_steps``, the length of
  the path, so by default episodes end by termination.
* ``backend``: ``"auto"`` (numba's compiled step when the ``fast`` extra is installed, else
  numpy), ``"numpy"`` or ``"numba"``; ``None`` reads ``FORMATION_ENV_BACKEND``, else ``"auto"``.
  Both give the same numbers bit for bit (``backends/numba/step.py``); numba is faster.
* ``info_mode``: ``"numeric"`` (the default: every info value a number of a fixed type, which
  every client takes: TorchRL, BenchMARL, AgileRL's vector env, Tianshou, RLlib) or ``"full"``
  (zone and agent names and the switch events' dicts, for scripts that read them, e.g. the
  scripted baseline).  See Infos.
* ``**overrides``: scenario keys to replace, e.g. ``dt=0.02`` or
  ``control={"reform_time": 2.0}`` (see :func:`formation_env.load_scenario`).

``reset(seed=None, options=None)``: ``seed`` is a non-negative int (same seed, same episode,
including the disturbances drawn for it).  ``options`` may hold ``"poses"``, ``N x 3`` start
poses ``[x, y, theta]`` of the reference points, at rest; and ``"scenario"``, a dict of scenario
overrides for this episode (later resets without it return to the constructor's scenario); it
must keep the number of robots and the task set, which fix the spaces; and ``"robot_order"``,
a permutation of the robot indices: robot ``robot_order[k]`` starts in robot ``k``'s start
slot and start pose (skills and names stay with the robots).  A bad value raises
``ValueError`` naming the option, and so does a near-miss of a known key (``"pose"``: did you
mean ``"poses"``?); other unknown keys are ignored with a warning (PettingZoo's
``parallel_api_test`` passes one).

Infos
-----
Each agent's info (a fresh dict every call) holds, by default (``info_mode="numeric"``), numbers
whose type never changes from step to step or from env to env (so that vector envs can stack
them and TorchRL can turn them into tensors):

=====================  ================================================================
``pose``               ``(x, y, theta)`` of the robot's reference point ``P`` (floats)
``velocity``           ``(v, omega)`` (floats)
``zone``               index of the zone the formation centre is in, ``-1`` outside every zone
``active_zone``        index of the zone whose formation holds (the last one entered), or
                       ``-1`` before the first
``leader``             index ``i`` of the current leader (agent ``robot_<i>``)
``min_separation``     smallest distance between reference points at this step [m]
``collision``          any two robot bodies overlap (bool)
``tracking_error``     this robot's ``|P - P_ref|`` [m]
``cost``               with ``safety_cost=True`` only: the safe-RL cost ``max(-h_i, 0)``,
                       ``h_i`` the least barrier value of the robot's pairs after the step
                       (``core.safety.violation_cost``; 0 inside the barrier's safe set;
                       docs/safety.md, "Safe-RL interface"; not the reward's cost of
                       "Rewards")
``formation_error``    RMS follower shape error [m] (shared)
``task_led``           the active zone's task is led by a capable robot (bool)
``switch_events``      the number of leader switches during this step (int)
=====================  ================================================================

Names: zone ``k`` is ``env.unwrapped.scenario.zones[k].name``, and
``env.unwrapped.info_names(info)`` gives ``{"zone", "active_zone", "leader"}`` of an info as
names (``None`` for ``-1``).  With ``info_mode="full"`` the keys are the same but ``zone`` and
``active_zone`` are zone names or ``None``, ``leader`` the agent name, and ``switch_events`` a
list of dicts with ``time``, ``step``, ``from_zone``, ``to_zone``, ``old_leader`` and
``new_leader`` (names), one per switch of this step.  These types change within an episode
(``None``, then a name; an empty list, then a list of dicts), which AgileRL's vector env,
Tianshou's buffer and TorchRL refuse: ``"full"`` is for scripts that read the names.

Registration
------------
``import formation_env`` registers every built-in scenario in PettingZoo's registry as
``formation_env/<scenario>-v1`` and ``formation_env/<scenario>-v2`` (parallel and AEC), e.g.
``pettingzoo.make("parallel", "formation_env/paper_disturbed-v2")``; v2 is v1 with the
overrides ``reward=measures.REWARD_V2`` (the same as ``parallel_env(name,
reward=formation_env.core.measures.REWARD_V2)``, or ``reward.version = 2`` in a file).
The ids exist only after ``import formation_env`` and with PettingZoo >= 1.27 (older
releases have no registry; call ``parallel_env(name)`` directly).

Copies
------
``pickle`` and ``copy.deepcopy`` copy the whole env, mid-episode included (simulation, episode
generator, flags): the copy continues the episode exactly as the original does.  A renderer is
rebuilt with its trails; its window or surface is not copied.

Version history
---------------
* v0: initial release (name ``formation_v0``).
* v1 (issue 14): rewards bounded and crash-proof (see "Rewards"): per-step ``1 / (1 + cost)``
  in ``[0, 1]`` instead of minus the cost, ``-1`` per overlap step without termination, and a
  terminal crash penalty of ``w_collision (max_steps + 1)`` for every agent; the ``collision``
  weight is now in units of the best episode return (default 1, was 2000 per step) and must be
  ``>= 1``, ``task`` a share in ``[0, 1]``.  Name ``formation_v1``.
* v1, infos (issue 29; package 0.2.0): the default ``info_mode`` is ``"numeric"`` (numbers of
  fixed types, above), so that every client takes the default env; the previous default, with
  names and event lists, is ``info_mode="full"``.  Dynamics, spaces and rewards are unchanged,
  so the id stays ``-v1``.
* v2 (issue 25; v1 stays registered and is the default of ``parallel_env``): the reward
  pays the disturbance-rejection score (``formation_env/analysis/tasks.py``), so that the
  episode return ranks policies as the benchmark's tables do.  Per agent ``i`` on a step
  without a collision, ``r_i = 1 - min(c_i / sigma^2, 1)`` on the steps of the settled window
  (at least ``reward.steady_after`` s after the start and the last zone switch) and ``0``
  before, with ``c_i = e_f^2 + |e_i|^2 + lambda^2 |a_i|^2`` (shape error, own tracking
  error, ``lambda = 1 mm``, ``sigma = 0.1 m``: weights ``tracking = formation = 100``,
  ``effort = 1e-4``); ``separation`` and ``task`` are not paid.  A completed episode returns
  ``|W| (1 - score^2 / sigma^2)`` in the mean over agents (``|W|`` its window's steps), a
  decreasing function of its score; the collision terms are v1's, so a crash still never
  pays.  Derivation: docs/benchmark.md.

Privileged information (``env.unwrapped.privileged()``)
--------------------------------------------------------
The true plant, friction and wheel disturbance of the episode's robots as named arrays
``(N, ...)`` (keys and units: :mod:`formation_env.core.privileged`), for the privileged oracle
(``formation_env.policies.make_policy("oracle", env)``), an asymmetric critic or a teacher.
No observation carries it.  ``BatchedFormationEnv.privileged()`` gives ``(B, N, ...)``.
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from formation_env import checks
from formation_env.core import measures, privileged, safety, simulation, spec
from formation_env.core.zones import NO_ZONE
from formation_env.scenario import Scenario, load_scenario

ENV_NAME = "formation_v1"
VERSION = 1
# the registered versions: their overrides of the scenario (v2: the reward that pays the task's
# score, measures.REWARD_V2; see "Version history")
VERSIONS = {1: {}, 2: {"reward": measures.REWARD_V2}}
RENDER_MODES = ("human", "rgb_array")
MAX_RENDER_FPS = 60
POSITION_BOUND = spec.POSITION_BOUND  # m, world positions in the state vector
RESET_OPTIONS = ("poses", "scenario", "robot_order")  # the reset options this env supports
INFO_MODES = ("numeric", "full")  # numeric (default): numbers of fixed types; full: names


def agent_names(num_robots: int) -> list[str]:
    return [f"robot_{i}" for i in range(num_robots)]


class FormationParallelEnv(ParallelEnv, EzPickle):
    """The formation env as a PettingZoo ``ParallelEnv``: a ``B = 1`` view of ``Simulation``.

    See the module docstring for spaces, rewards, episode end, arguments and infos.
    """

    metadata = {
        "name": ENV_NAME,
        "render_modes": list(RENDER_MODES),
        "render_fps": 20,  # real time for the default dt = 0.05 s; set per instance from dt
        "is_parallelizable": True,
    }

    def __init__(self, scenario="paper", render_mode=None, max_cycles=None, backend=None,
                 info_mode="numeric", safety_cost=False, **overrides):
        EzPickle.__init__(self, scenario, render_mode, max_cycles, backend, info_mode,
                          safety_cost, **overrides)
        if not isinstance(safety_cost, bool):
            raise ValueError(f"safety_cost: expected True or False, got "
                             f"{checks.short(safety_cost)}")
        # the safe-RL cost is numpy on tiny arrays, about half of a step: asked for, not default
        self.safety_cost = safety_cost
        if info_mode not in INFO_MODES:
            raise ValueError(f"info_mode: expected one of {list(INFO_MODES)}, got "
                             f"{checks.short(info_mode)}")
        self.info_mode = info_mode
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode: expected None or one of {list(RENDER_MODES)}, "
                             f"got {checks.short(render_mode)}")
        self.render_mode = render_mode
        self._max_cycles_arg = checks.max_cycles(max_cycles)
        simulation.choose_backend(backend)  # a bad value is refused before any work
        self._backend = backend
        self._base_scenario = load_scenario(scenario, **overrides)
        self._renderer = None
        self._last_override = None  # (overrides, scenario) of the last reset that gave some
        self._build(self._base_scenario)
        self.possible_agents = agent_names(self.num_robots)
        self.agents = []
        self._started = False
        self._ended = False

        bound = spec.ObservationLayout(self.num_robots, len(self.scenario.tasks)).high
        self._obs_high = bound.astype(np.float32)
        self._obs_low = -self._obs_high
        self.observation_spaces = {
            a: spaces.Box(self._obs_low, self._obs_high, dtype=np.float32)
            for a in self.possible_agents}
        self.action_spaces = {a: spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
                              for a in self.possible_agents}
        self._state_low, self._state_high = self._state_bounds()
        self.state_space = spaces.Box(self._state_low, self._state_high, dtype=np.float32)

    # --- construction ----------------------------------------------------------------------------

    def _build(self, scenario: Scenario):
        """(Re)create the simulation for ``scenario`` and everything derived from it."""
        old = getattr(self, "sim", None)
        self.scenario = scenario
        self.sim = simulation.Simulation(scenario, 1, self._backend)
        if old is not None:  # keep the episode generator running across a scenario change
            self.sim.np_random = old.np_random
        self.num_robots = scenario.num_robots
        self.dt = scenario.dt
        self.torque_limit = scenario.model.torque_limit
        self.max_cycles = (scenario.max_steps if self._max_cycles_arg is None
                           else self._max_cycles_arg)
        self.metadata = {**type(self).metadata,
                         "render_fps": int(min(max(round(1.0 / self.dt), 1), MAX_RENDER_FPS))}
        if self.render_mode is not None:
            if self._renderer is not None:
                self._renderer.close()
            from formation_env.analysis.render import Renderer

            self._renderer = Renderer(scenario, self.render_mode, self.metadata["render_fps"])

    def _state_bounds(self):
        return spec.state_bounds(self.num_robots, len(self.scenario.zones))

    # --- spaces ----------------------------------------------------------------------------------

    def observation_space(self, agent):
        try:
            return self.observation_spaces[agent]
        except KeyError:
            raise ValueError(f"agent: unknown agent {checks.short(agent)}; agents are "
                             f"{self.possible_agents}") from None

    def action_space(self, agent):
        try:
            return self.action_spaces[agent]
        except KeyError:
            raise ValueError(f"agent: unknown agent {checks.short(agent)}; agents are "
                             f"{self.possible_agents}") from None

    # --- reset -----------------------------------------------------------------------------------

    def reset(self, seed=None, options=None):
        seed = checks.seed(seed)
        poses, scenario, order = self._parse_options(options)  # all checked: nothing changed
        if scenario is not self.scenario:
            self._build(scenario)
        self.sim.reset(seeds=[seed], poses=poses, robot_order=order)
        self.agents = self.possible_agents[:]
        self._started, self._ended = True, False
        if self._renderer is not None:
            self._renderer.reset()
            self._renderer.record(self.sim)
        snap = self.sim.snapshot()
        m = self.sim.measurements(snap)
        obs = self._observations(snap)
        infos = self._infos(m, [])
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def _parse_options(self, options):
        """Validate every ``reset`` option before any is used; returns ``(poses or None,
        scenario for this episode, robot order or None)``."""
        options = checks.reset_options(options, RESET_OPTIONS, stacklevel=4)
        scenario = self._base_scenario
        if options.get("scenario") is not None:
            scenario = self._override_scenario(options["scenario"])
        poses = options.get("poses")
        if poses is not None:
            poses = checks.poses(poses, scenario.num_robots)
        order = options.get("robot_order")
        if order is not None:
            order = checks.robot_order(order, scenario.num_robots)
        return poses, scenario, order

    def _override_scenario(self, overrides):
        if not isinstance(overrides, Mapping):
            raise ValueError(f"options['scenario']: expected a dict of scenario overrides, "
                             f"got {type(overrides).__name__}")
        if not overrides:
            return self._base_scenario
        if self._last_override is not None and self._last_override[0] == overrides:
            return self._last_override[1]  # same overrides as last time: no re-parse
        try:
            scenario = load_scenario(self._base_scenario, **overrides)
        except ValueError as exc:
            raise ValueError(f"options['scenario']: {exc}") from exc
        base = self._base_scenario
        if scenario.num_robots != base.num_robots or scenario.tasks != base.tasks:
            raise ValueError(
                f"options['scenario']: must keep the {base.num_robots} robots and the tasks "
                f"{list(base.tasks)} (they fix the observation spaces); got "
                f"{scenario.num_robots} robots and tasks {list(scenario.tasks)}")
        if len(scenario.zones) != len(base.zones):
            raise ValueError(f"options['scenario']: must keep the {len(base.zones)} zones (they "
                             f"fix the state space); got {len(scenario.zones)}")
        self._last_override = (copy.deepcopy(dict(overrides)), scenario)
        return scenario

    # --- step ------------------------------------------------------------------------------------

    def step(self, actions):
        if not self._started:
            raise ValueError("step: call reset() before the first step()")
        if self._ended:
            raise ValueError("step: the episode has ended (all agents terminated or truncated); "
                             "call reset()")
        action = self._check_actions(actions)
        sim = self.sim
        events = sim.step(action[None] * self.torque_limit)
        obs, m, rewards = sim.evaluate(action[None])
        rewards = dict(zip(self.possible_agents, rewards[0].tolist(), strict=True))
        terminated, truncated = (bool(x[0]) for x in sim.episode_end(m, self.max_cycles))
        obs = dict(zip(self.possible_agents, obs[0], strict=True))
        infos = self._infos(m, events)
        terminations = dict.fromkeys(self.possible_agents, terminated)
        truncations = dict.fromkeys(self.possible_agents, truncated)
        if terminated or truncated:
            self._ended = True
            self.agents = []
        if self._renderer is not None:
            self._renderer.record(sim)
            if self.render_mode == "human":
                self.render()
        return obs, rewards, terminations, truncations, infos

    def _check_actions(self, actions):
        """Actions dict -> ``(N, 2)`` float64 array clipped to [-1, 1]; ValueError otherwise."""
        return checks.agent_actions(actions, self.possible_agents)

    # --- observations and infos ------------------------------------------------------------------

    def _observations(self, snap=None):
        obs = self.sim.observations(snap)[0]  # float32, clipped into the bounds (sim.py)
        return dict(zip(self.possible_agents, obs, strict=True))

    def _infos(self, m, events):
        sim = self.sim
        names = self.possible_agents
        state = sim.state[0].tolist()
        tracking = m["tracking_error"][0].tolist()
        costs = (safety.violation_cost(sim.state[0], sim.d, sim.barrier).tolist()
                 if self.safety_cost else None)
        shared = dict(
            zone=sim.zone_names[int(sim.current_zone[0])],
            active_zone=sim.zone_names[int(sim.active_zone[0])],
            leader=names[int(sim.leader[0])],
            min_separation=float(m["min_separation"][0]),
            collision=bool(m["collision"][0]),
            formation_error=float(m["formation_error"][0]),
            task_led=bool(m["task_led"][0]),
        )
        if self.info_mode == "numeric":  # fixed types: names as indices (see the docstring)
            shared.update(zone=int(sim.current_zone[0]), active_zone=int(sim.active_zone[0]),
                          leader=int(sim.leader[0]))
            infos = {a: dict(shared, pose=tuple(row[:3]), velocity=tuple(row[3:]),
                             tracking_error=err, switch_events=len(events))
                     for a, row, err in zip(names, state, tracking, strict=True)}
        else:
            switches = [dict(time=e["time"], step=e["step"], from_zone=e["from_zone"],
                             to_zone=e["to_zone"], old_leader=names[e["old_leader"]],
                             new_leader=names[e["new_leader"]]) for e in events]
            infos = {a: dict(shared, pose=tuple(row[:3]), velocity=tuple(row[3:]),
                             tracking_error=err, switch_events=[dict(e) for e in switches])
                     for a, row, err in zip(names, state, tracking, strict=True)}
        if costs is not None:
            for a, cost in zip(names, costs, strict=True):
                infos[a]["cost"] = cost
        return infos

    def privileged(self) -> dict:
        """Privileged information of this episode, for an oracle, an asymmetric critic or a
        teacher: the true plant, friction and disturbance of every robot, named arrays ``(N,
        ...)`` (keys, units: :mod:`formation_env.core.privileged`).  No policy observes it."""
        return {k: v[0] for k, v in privileged.privileged(self.sim).items()}

    def info_names(self, info):
        """The names in one agent's info: ``{"zone", "active_zone", "leader"}`` as zone names
        (``None`` outside every zone / before the first) and the leader's agent name.  Takes an
        info of either ``info_mode``."""
        out = {}
        for key in ("zone", "active_zone"):
            value = info[key]
            if isinstance(value, str) or value is None:  # info_mode="full"
                out[key] = value
            else:
                out[key] = self.sim.zone_names[int(value)]  # NO_ZONE (-1) -> None
        leader = info["leader"]
        out["leader"] = leader if isinstance(leader, str) else self.possible_agents[int(leader)]
        return out

    def state(self):
        """Global state for centralised critics (layout in the module docstring)."""
        sim = self.sim
        n = self.num_robots
        pose_r, ref = sim.references()
        per_robot = np.concatenate([sim.state[0], pose_r[0], ref[0]], -1).reshape(-1)
        leader = np.zeros(n)
        leader[int(sim.leader[0])] = 1.0
        zone = np.zeros(len(self.scenario.zones))
        if sim.active_zone[0] != NO_ZONE:
            zone[int(sim.active_zone[0])] = 1.0
        progress = [sim.time[0] / self.scenario.episode_time]
        out = np.concatenate([per_robot, leader, zone, progress]).astype(np.float32)
        return np.clip(out, self._state_low, self._state_high, out=out)

    # --- rendering -------------------------------------------------------------------------------

    def render(self):
        if self.render_mode is None:
            warnings.warn("render() called with render_mode=None; pass render_mode='human' or "
                          "'rgb_array' to parallel_env()", stacklevel=2)
            return None
        return self._renderer.draw(self.sim)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()

    # --- pickling --------------------------------------------------------------------------------

    def __getstate__(self):
        """The whole env (simulation, generators, episode flags), so that a copy made mid-episode
        continues it exactly; not the renderer's pygame objects (its trails are kept)."""
        state = self.__dict__.copy()
        renderer = state.pop("_renderer")
        state["_trails"] = None if renderer is None else [list(t) for t in renderer.trails]
        return state

    def __setstate__(self, state):
        state = dict(state)
        trails = state.pop("_trails", None)
        if "sim" not in state:  # an EzPickle state (constructor arguments only)
            EzPickle.__setstate__(self, state)
            return
        self.__dict__.update(state, _renderer=None)
        if self.render_mode is not None:
            from formation_env.analysis.render import Renderer

            self._renderer = Renderer(self.scenario, self.render_mode, self.metadata["render_fps"])
            for trail, points in zip(self._renderer.trails, trails or [], strict=False):
                trail.extend(points)


def parallel_env(scenario="paper", render_mode=None, max_cycles=None, backend=None,
                 info_mode="numeric", safety_cost=False, **overrides):
    """The formation env as a PettingZoo ``ParallelEnv`` (see the module docstring)."""
    return FormationParallelEnv(scenario, render_mode=render_mode, max_cycles=max_cycles,
                                backend=backend, info_mode=info_mode, safety_cost=safety_cost,
                                **overrides)


class FormationAECEnv(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec`` of the ParallelEnv, checking each action when it is
    given: a bad one raises ``ValueError`` naming the agent and is not recorded, so the same
    agent is still selected and may act again (without the check, the refusal would come at the
    cycle's last agent, naming another one, and every later step of the cycle would fail)."""

    def step(self, action):
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            if action is not None:
                raise ValueError(f"actions[{checks.short(agent)}]: the agent is done; step(None) "
                                 f"for it, or reset()")
        else:
            checks.agent_action(action, agent)
        super().step(action)


class FormationOrderEnforcingWrapper(OrderEnforcingWrapper):
    """PettingZoo's ``OrderEnforcingWrapper``, except that ``step`` before the first ``reset``
    raises ``ValueError``, as the ParallelEnv's does (PettingZoo's own raises
    ``AssertionError``)."""

    def step(self, action):
        if not self._has_reset:
            raise ValueError("step: call reset() before the first step()")
        super().step(action)

    def reset(self, seed=None, options=None):
        flags = self._has_reset, self._has_updated
        try:
            super().reset(seed=seed, options=options)
        except BaseException:  # a refused reset: not reset, as before
            self._has_reset, self._has_updated = flags
            raise


def env(scenario="paper", render_mode=None, max_cycles=None, backend=None,
        info_mode="numeric", safety_cost=False, **overrides):
    return FormationOrderEnforcingWrapper(FormationAECEnv(parallel_env(
        scenario, render_mode=render_mode, max_cycles=max_cycles, backend=backend,
        info_mode=info_mode, safety_cost=safety_cost, **overrides)))


# ``formation_env.env`` is this factory, and it hides the module of the same name: give it the
# module's documentation page, so that ``help(formation_env.env)`` shows the env's page.
env.__doc__ = ("The AEC version: :class:`FormationAECEnv` (``parallel_to_aec`` of "
               ":func:`parallel_env`, checking each action as it is given) in "
               ":class:`FormationOrderEnforcingWrapper`.\n\n" + __doc__)


raw_env = FormationParallelEnv


def register_builtin_scenarios() -> bool:
    """Register ``formation_env/<scenario>-v<VERSION>`` for every built-in scenario, in both of
    PettingZoo's registries (entry points are strings, so nothing is imported until ``make``).

    PettingZoo before 1.27 has no registry (AgileRL pins ``pettingzoo<1.27``): then nothing is
    registered and this returns False; the factories work the same."""
    try:
        from pettingzoo import aec_registry, parallel_registry, register
    except ImportError:
        return False

    from formation_env.scenario import builtin_scenarios

    for name in builtin_scenarios():
        for version, extra in VERSIONS.items():
            env_id = f"formation_env/{name}-v{version}"
            for kind, entry, registry in (("parallel", "parallel_env", parallel_registry),
                                          ("aec", "env", aec_registry)):
                if env_id not in registry:
                    register(kind, env_id, entry_point=f"formation_env.envs.parallel:{entry}",
                             kwargs={"scenario": name, **copy.deepcopy(extra)})
    return True
