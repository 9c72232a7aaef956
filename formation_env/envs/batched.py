"""Batched formation envs for training: ``B`` environments of ``N`` robots as one array program.

Two views of :class:`formation_env.Simulation` with ``B > 1``; like ``env.py`` they only
translate, and every number (observations, rewards, episode ends) comes from the same ``sim.py``
calls (``step``, ``evaluate``, ``episode_end``), so for the same seeds they give, bit for bit,
what ``B`` separate ``formation_env.parallel_env`` give.

.. code-block:: python

    import formation_env

    venv = formation_env.BatchedFormationEnv("paper", num_envs=1024)
    obs, infos = venv.reset(seed=0)                      # (B, N, obs_dim) float32
    obs, rewards, terminated, truncated, infos = venv.step(actions)   # actions (B, N, 2)

    sb3_env = formation_env.make_sb3_vec_env("paper", num_envs=64, seed=0)   # B * N slots
    model = stable_baselines3.PPO("MlpPolicy", VecNormalize(VecMonitor(sb3_env)), seed=0)

Raw batched API: :class:`BatchedFormationEnv`
---------------------------------------------
* ``reset(seed=None, options=None) -> obs, infos``.  Environment ``b`` is reset with seed
  ``seed + b`` (so it equals ``parallel_env(...).reset(seed=seed + b)``); ``seed=None`` keeps
  each environment's generator (seeded from OS entropy the first time).  ``options`` may hold
  ``"poses"``, ``(B, N, 3)`` (or ``(N, 3)`` for every env) start poses at rest, positions
  within +-1000 m.
* ``step(actions) -> obs, rewards, terminated, truncated, infos`` with ``actions (B, N, 2)``
  (or ``(B * N, 2)`` slot rows) normalised wheel torques ``(right, left)`` in ``[-1, 1]``
  (clipped, however large; NaN, inf, another shape or a non-numeric dtype raise ``ValueError``
  and the step is not taken; numeric dtypes are those of ``env.py``: int, float, bool);
  ``obs (B, N, obs_dim)`` float32 (the layout and bounds of ``env.py``),
  ``rewards (B, N)`` float64, ``terminated``, ``truncated (B,)`` bool, with the semantics of
  ``env.py`` (termination at the path end or on a body collision if the scenario says so,
  truncation after ``max_cycles`` steps; at most one of them).
* Autoreset, *same-step* (the convention of stable-baselines3 and of Gymnasium 1.x's
  ``AutoresetMode.SAME_STEP``): an environment whose episode ended in this step is reset at once
  (with its generator, no new seed), and ``obs[b]`` is the first observation of its next
  episode.  As in Gymnasium 1.x, ``infos["_final_obs"] (B,)`` marks the environments that were
  reset (``= terminated | truncated``) and ``infos["final_obs"]`` is a ``(B,)`` object array
  holding, for each of them, its last observation ``(N, obs_dim)`` before the reset (``None``
  for the others, whose observation did not change; not copying the whole batch saves a copy
  of ``B * N * obs_dim`` floats per step).  Every other entry of ``infos`` describes the step
  just taken, before any reset (so it is the "final info" of the ended episodes):
  ``pose (B, N, 3)``, ``velocity (B, N, 2)``, ``zone``, ``active_zone``, ``leader (B,)``
  indices (``-1``: no zone; names in ``zone_names``, robots ``robot_<i>``), ``min_separation``,
  ``collision``, ``formation_error``, ``task_led (B,)``, ``tracking_error (B, N)``,
  with ``safety_cost=True``, ``cost (B, N)``, the safe-RL cost of each robot after the step
  (``max(-h_i, 0)``, ``h_i`` the least barrier value of its pairs,
  :func:`formation_env.core.safety.violation_cost`; 0 inside the barrier's safe set;
  docs/safety.md, "Safe-RL interface"; off by default: a pass over the pairs in numpy costs
  ~15-25 % of a B = 1024 step),
  ``episode_step (B,)`` and ``switch_events``, a list of the step's leader switches (dicts with
  ``env``, ``time``, ``step``, ``from_zone``, ``to_zone``, ``old_leader``, ``new_leader``).
* ``privileged() -> dict``: the true plant, friction and wheel disturbance of every
  environment's current episode, named arrays ``(B, N, ...)`` (keys and units:
  :mod:`formation_env.core.privileged`), for the privileged oracle
  (``formation_env.policies.make_policy("oracle", env)``), an asymmetric critic or a
  teacher; no observation carries it.
* ``action_fn(obs, actions) -> actions``: an optional hook applied to the actions before they
  are clipped and stepped, given the observations ``(B, N, obs_dim)`` the actions were chosen
  from, e.g. a residual on the paper's controller::

      ref = formation_env.ReferencePolicy("paper")
      env = BatchedFormationEnv("paper", 64, action_fn=lambda obs, a: ref.act(obs) + 0.3 * a)

  With ``residual = 0`` this reproduces :class:`formation_env.ReferencePolicy` exactly.

SB3 VecEnv: :class:`FormationVecEnv`, :func:`make_sb3_vec_env`
--------------------------------------------------------------
One slot per (environment, robot), slot ``b * N + i``, for parameter sharing: every robot is an
SB3 "environment" with the per-robot observation space ``Box(-bound, bound, (obs_dim,))`` and
action space ``Box(-1, 1, (2,))``.  Written for stable-baselines3 2.x (SuperSuit's
``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1`` break with SB3 2.9, see
``tests/test_supersuit.py``): ``seed``, ``reset``, ``step_async``/``step_wait``, ``get_attr``,
``set_attr``, ``env_method``, ``env_is_wrapped``, ``close``.  When an environment's episode
ends, each of its ``N`` slots is done, with ``infos[slot]["terminal_observation"]`` (the
observation before the autoreset) and ``infos[slot]["TimeLimit.truncated"]`` (``True`` for a
``max_cycles`` end, so value bootstrapping treats it as a time limit, not a real end); other
slots' infos are empty dicts (per-slot dicts of figures would cost more than the step).  Works
under ``VecMonitor`` and ``VecNormalize`` and with ``PPO(seed=...)``: ``seed(s)`` makes the next
``reset()`` use seeds ``s + b``, exactly like ``BatchedFormationEnv.reset(seed=s)``.
Attributes (``get_attr``/``set_attr``/``env_method``) are those of the one underlying
``BatchedFormationEnv``, shared by all slots.

Arguments
---------
``BatchedFormationEnv(scenario="paper", num_envs=8, max_cycles=None, action_fn=None,
backend=None, **overrides)``, ``FormationVecEnv(...)`` (the same plus ``seed=None``) and
``make_sb3_vec_env(scenario="paper", num_envs=8, seed=0, max_cycles=None, action_fn=None,
backend=None, **overrides)``: ``scenario`` a built-in name, a TOML/YAML path or a
:class:`Scenario`; ``num_envs`` the number ``B`` of environments (the SB3 env has ``B * N``
slots); ``max_cycles`` steps before truncation (``None``: ``scenario.max_steps``); ``backend``
``"auto"``, ``"numpy"`` or ``"numba"`` as in ``env.py`` (the same numbers, bit for bit);
``**overrides`` scenario keys, as in :func:`formation_env.load_scenario`.

Version history
---------------
* v0: initial release.  ``infos["final_obs"]``, first a ``(B, N, obs_dim)`` array, is the
  ``(B,)`` object array of Gymnasium 1.x's same-step autoreset since the numba backend.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
from gymnasium import spaces

from formation_env import checks
from formation_env.core import privileged, safety, simulation, spec
from formation_env.scenario import Scenario, load_scenario

ActionFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
RESET_OPTIONS = ("poses",)  # the reset options the batched envs support


class BatchedFormationEnv:
    """``num_envs`` formation environments stepped together (see the module docstring)."""

    metadata = {"render_modes": [], "autoreset_mode": "same-step"}
    render_mode = None

    def __init__(self, scenario: str | Scenario = "paper", num_envs: int = 8,
                 max_cycles: int | None = None, action_fn: ActionFn | None = None,
                 backend: str | None = None, safety_cost: bool = False, **overrides):
        num_envs = checks.positive_int(num_envs, "num_envs")
        if not isinstance(safety_cost, bool):
            raise ValueError(f"safety_cost: expected True or False, got "
                             f"{checks.short(safety_cost)}")
        # the safe-RL cost is a pairwise pass over the batch in numpy (~15-25 % of a fused step
        # at B = 1024): computed only for the users who ask for it
        self.safety_cost = safety_cost
        max_cycles = checks.max_cycles(max_cycles)
        if action_fn is not None and not callable(action_fn):
            raise ValueError(f"action_fn: expected None or a callable (obs, actions) -> actions, "
                             f"got {type(action_fn).__name__}")
        self.scenario = load_scenario(scenario, **overrides)
        self.sim = simulation.Simulation(self.scenario, int(num_envs), backend)
        self.num_envs, self.num_robots = self.sim.num_envs, self.sim.num_robots
        self.max_cycles = self.scenario.max_steps if max_cycles is None else max_cycles
        self.action_fn = action_fn
        self.dt, self.torque_limit = self.scenario.dt, self.scenario.model.torque_limit
        self.obs_dim = self.sim.obs_size
        self.agents = [f"robot_{i}" for i in range(self.num_robots)]
        self.zone_names = [z.name for z in self.scenario.zones]
        high = self.sim.observation_high
        self.single_observation_space = spaces.Box(-high, high, dtype=np.float32)
        self.single_action_space = spaces.Box(-1.0, 1.0, (spec.ACTION_SIZE,), dtype=np.float32)
        B, N = self.num_envs, self.num_robots
        self.observation_space = spaces.Box(np.broadcast_to(-high, (B, N, self.obs_dim)),
                                            np.broadcast_to(high, (B, N, self.obs_dim)),
                                            dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (B, N, 2), dtype=np.float32)
        self._obs = None  # the observations the next actions are chosen from
        # one compiled pass per step (Simulation.transition); its steps stay below max_cycles
        self._fused = self.sim.fused and self.max_cycles < simulation.FRAME_TABLE_LIMIT - 1

    # --- reset and step --------------------------------------------------------------------------

    def reset(self, seed: int | None = None, options: Mapping | None = None):
        """Reset every environment; env ``b`` gets seed ``seed + b`` (``None``: keep generators)."""
        seed = checks.seed(seed)
        poses = self._poses(options)
        seeds = None if seed is None else [seed + b for b in range(self.num_envs)]
        self.sim.reset(seeds=seeds, poses=poses)
        snap = self.sim.snapshot()
        m = self.sim.measurements(snap)
        self._obs = self.sim.observations(snap)
        return self._obs, self._infos(m, [])

    def step(self, actions):
        """One step of every environment, with same-step autoreset (see the module docstring)."""
        if self._obs is None:
            raise ValueError("step: call reset() before the first step()")
        sim = self.sim
        fused = self._fused and sim.fused  # then the compiled step tests the actions are finite
        name = "actions" if self.action_fn is None else "action_fn(obs, a)"
        action = self._check_actions(actions, finite=not fused or self.action_fn is not None)
        if self.action_fn is not None:
            action = self._check_actions(self.action_fn(self._obs, action), name, not fused)
        if fused:
            return self._fused_step(action, name)
        checks.clip_unit(action)
        events = sim.step(action * self.torque_limit)
        obs, m, rewards = sim.evaluate(action)
        terminated, truncated = sim.episode_end(m, self.max_cycles)
        infos = self._infos(m, events)
        done = terminated | truncated
        final = np.empty(self.num_envs, dtype=object)  # all None: Gymnasium 1.x's same-step form
        if done.any():
            ids = np.flatnonzero(done)
            for b, rows in zip(ids, obs[ids]):  # one copy of the reset environments' rows
                final[b] = rows
            sim.reset(env_ids=ids)
            obs[ids] = self._first_observations(ids)  # obs is this step's own new array
        infos["final_obs"], infos["_final_obs"] = final, done
        self._obs = obs
        return obs, rewards, terminated, truncated, infos

    def _fused_step(self, action, name):
        """:meth:`step` by one compiled pass (``Simulation.transition``): the same numbers."""
        (obs, m, rewards, terminated, truncated, end, info, events, last,
         ended) = self.sim.transition(action, self.max_cycles, name)
        final = np.empty(self.num_envs, dtype=object)  # all None: Gymnasium 1.x's same-step form
        for b, rows in zip(ended.tolist(), last):  # views of last, which holds only these rows
            final[b] = rows
        infos = dict(pose=end[..., :3], velocity=end[..., 3:], zone=info[0], active_zone=info[1],
                     leader=info[2], min_separation=m["min_separation"],
                     collision=m["collision"], formation_error=m["formation_error"],
                     task_led=m["task_led"], tracking_error=m["tracking_error"],
                     episode_step=info[3], switch_events=events, final_obs=final,
                     _final_obs=terminated | truncated)
        if self.safety_cost:
            infos["cost"] = safety.violation_cost(end, self.sim.d, self.sim.barrier)
        self._obs = obs
        return obs, rewards, terminated, truncated, infos

    def _first_observations(self, ids):
        """Observations of the environments ``ids`` just autoreset.  An autoreset starts from
        the scenario's start (``Simulation.reset`` without poses): the same state, formation and
        zone every time, and the observation depends on nothing else (not on the disturbances
        drawn), so it is the one the fused step restarts from (``Simulation.restart_template``)."""
        return self.sim.restart_template()[1]

    def privileged(self) -> dict:
        """Privileged information of every environment's current episode, for an oracle, an
        asymmetric critic or a teacher: the true plant, friction and disturbance of every robot,
        named arrays ``(B, N, ...)`` (keys, units: :mod:`formation_env.core.privileged`); after
        a same-step autoreset, those of the new episode (matching ``obs``)."""
        return privileged.privileged(self.sim)

    def close(self):
        pass

    # --- helpers ---------------------------------------------------------------------------------

    def _check_actions(self, actions, name="actions", finite=True):
        """``(B, N, 2)`` float64 array (a copy), or ValueError."""
        return checks.batch_actions(actions, self.num_envs, self.num_robots, name, finite)

    def _poses(self, options):
        poses = checks.reset_options(options, RESET_OPTIONS, stacklevel=4).get("poses")
        return None if poses is None else checks.poses(poses, self.num_robots, self.num_envs)

    def _infos(self, m, events):
        sim = self.sim
        state = sim.state.copy()  # one copy (an autoreset rewrites rows of sim.state in place)
        infos = dict(
            pose=state[..., :3],
            velocity=state[..., 3:],
            zone=sim.current_zone.copy(),
            active_zone=sim.active_zone.copy(),
            leader=sim.leader.copy(),
            min_separation=m["min_separation"],
            collision=m["collision"],
            formation_error=m["formation_error"],
            task_led=m["task_led"],
            tracking_error=m["tracking_error"],
            episode_step=sim.steps.copy(),
            switch_events=events,
        )
        if self.safety_cost:
            infos["cost"] = safety.violation_cost(state, sim.d, sim.barrier)
        return infos


def _vec_env_class():
    """Build the SB3 class on first use: stable-baselines3 is optional (the ``train`` extra)."""
    from formation_env import extras

    VecEnv = extras.require("stable_baselines3.common.vec_env", "make_sb3_vec_env").VecEnv

    class FormationVecEnv(VecEnv):
        """SB3 ``VecEnv`` with one slot per (environment, robot) (see the module docstring)."""

        def __init__(self, scenario="paper", num_envs=8, seed=None, max_cycles=None,
                     action_fn=None, backend=None, **overrides):
            self.batched = BatchedFormationEnv(scenario, num_envs, max_cycles, action_fn,
                                               backend, **overrides)
            b = self.batched
            self.scenario, self.sim = b.scenario, b.sim
            self.num_robots, self.obs_dim = b.num_robots, b.obs_dim
            self._actions = None
            self._next_seed = None
            super().__init__(b.num_envs * b.num_robots, b.single_observation_space,
                             b.single_action_space)
            if seed is not None:
                self.seed(seed)

        # --- VecEnv API ------------------------------------------------------------------------

        def seed(self, seed=None):
            """The next ``reset()`` seeds environment ``b`` with ``seed + b`` (all of its slots);
            ``None`` draws a seed, as SB3's ``VecEnv.seed`` does.  Returns each slot's env seed."""
            seed = checks.seed(seed)  # not 1.5, "7", nan or -1 (as the env's reset)
            if seed is None:
                # the global generator, as SB3 does, so that set_random_seed() fixes it too
                seed = int(np.random.randint(0, 2**31 - 1))  # noqa: NPY002
            self._next_seed = seed
            n = self.num_robots
            self._seeds = [self._next_seed + slot // n for slot in range(self.num_envs)]
            return list(self._seeds)

        def set_options(self, options=None):
            """The next ``reset()``'s options: one dict for every slot, or one per slot (the
            ``N`` slots of an environment alike); checked here, so a refused call leaves the
            options that were set."""
            slots = checks.vec_options(options, self.num_envs, RESET_OPTIONS)
            self.batched._poses(self._env_options(slots))  # the values, as reset would check
            self._options = slots

        def reset(self):
            obs, _ = self.batched.reset(seed=self._next_seed, options=self._env_options())
            self._next_seed = None
            self._reset_seeds()
            self._reset_options()
            self.reset_infos = [{} for _ in range(self.num_envs)]
            return obs.reshape(self.num_envs, self.obs_dim)

        def step_async(self, actions):
            if actions is None:
                raise ValueError(f"actions: expected numbers of shape ({self.num_envs}, 2), "
                                 f"got None")
            self._actions = actions

        def step_wait(self):
            if self._actions is None:
                raise ValueError("step_wait: call step_async(actions) first")
            actions, self._actions = self._actions, None
            obs, rewards, terminated, truncated, infos = self.batched.step(actions)
            n = self.num_robots
            done = terminated | truncated
            slot_infos = [{} for _ in range(self.num_envs)]
            final = infos["final_obs"]
            for b in np.flatnonzero(done):
                time_limit = bool(truncated[b])
                for i in range(n):
                    slot_infos[b * n + i] = {"terminal_observation": final[b][i].copy(),
                                             "TimeLimit.truncated": time_limit}
            return (obs.reshape(self.num_envs, self.obs_dim),
                    rewards.reshape(-1).astype(np.float32), np.repeat(done, n), slot_infos)

        def close(self):
            self.batched.close()

        def get_attr(self, attr_name, indices=None):
            target = self._target(attr_name)
            return [getattr(target, attr_name) for _ in self._get_indices(indices)]

        def set_attr(self, attr_name, value, indices=None):
            """Sets the attribute of the one underlying batched env (shared by every slot)."""
            list(self._get_indices(indices))  # validates the indices
            setattr(self._target(attr_name, missing_ok=True), attr_name, value)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            """Calls the method of the underlying batched env once per requested slot."""
            method = getattr(self._target(method_name), method_name)
            return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False for _ in self._get_indices(indices)]

        def get_images(self):
            raise NotImplementedError("FormationVecEnv does not render; use "
                                      "formation_env.parallel_env(render_mode='rgb_array')")

        # --- helpers ---------------------------------------------------------------------------

        def _env_options(self, slots=None):
            """The slots' reset options (``set_options``) as the batched env's: the ``N`` slots
            of an environment are one episode, so they must carry the same options; the
            environments may differ in their ``poses`` only (stacked to ``(B, N, 3)``)."""
            slots = self._options if slots is None else slots
            n, B = self.num_robots, self.batched.num_envs
            per_env = []
            for b in range(B):
                first = slots[b * n] or {}
                for slot in range(b * n + 1, (b + 1) * n):
                    if not _same_options(slots[slot] or {}, first):
                        raise ValueError(f"options: slots {b * n} and {slot} are robots of "
                                         f"environment {b}, one episode, and must have the same "
                                         f"reset options")
                per_env.append(first)
            if all(_same_options(o, per_env[0]) for o in per_env):
                return per_env[0] or None
            rest = [{k: v for k, v in o.items() if k != "poses"} for o in per_env]
            if not all("poses" in o for o in per_env) or not all(
                    _same_options(r, rest[0]) for r in rest):
                raise ValueError("options: the environments' reset options may differ in "
                                 "'poses' only, and then every environment needs its poses")
            poses = [checks.poses(o["poses"], n)[0] for o in per_env]
            return {**rest[0], "poses": np.stack(poses)}

        def _target(self, name, missing_ok=False):
            if name == "num_envs":  # means B to the batched env and B * N slots to SB3
                raise ValueError(f"num_envs: ambiguous for a slot; this VecEnv has "
                                 f"{self.num_envs} slots (venv.num_envs) over "
                                 f"{self.batched.num_envs} environments "
                                 f"(venv.batched.num_envs)")
            if missing_ok or hasattr(self.batched, name):
                return self.batched
            raise AttributeError(f"FormationVecEnv: the batched env has no attribute {name!r}")

        def _get_indices(self, indices):
            out = list(super()._get_indices(indices))
            bad = [i for i in out if not 0 <= i < self.num_envs]
            if bad:
                raise IndexError(f"indices: slot {bad[0]} out of range 0..{self.num_envs - 1}")
            return out

    FormationVecEnv.__qualname__ = "FormationVecEnv"  # pickle finds it as a module attribute
    FormationVecEnv.__module__ = __name__
    return FormationVecEnv


def _same_options(a, b) -> bool:
    """Reset options equal key by key (array values compared by value)."""
    return a.keys() == b.keys() and all(
        v is b[k] or (np.shape(v) == np.shape(b[k]) and bool(np.all(np.asarray(v) == b[k])))
        if not isinstance(v, Mapping) else v == b[k] for k, v in a.items())


_VEC_ENV_CLASS = None


def __getattr__(name):  # FormationVecEnv is built on first use, so SB3 stays optional
    global _VEC_ENV_CLASS
    if name == "FormationVecEnv":
        if _VEC_ENV_CLASS is None:
            _VEC_ENV_CLASS = _vec_env_class()
        return _VEC_ENV_CLASS
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def make_sb3_vec_env(scenario="paper", num_envs: int = 8, seed: int | None = 0,
                     max_cycles: int | None = None, action_fn: ActionFn | None = None,
                     backend: str | None = None, **overrides):
    """An SB3 ``VecEnv`` of ``num_envs * N`` robot slots (see the module docstring); the first
    ``reset()`` seeds environment ``b`` with ``seed + b`` (``seed=None``: unseeded)."""
    cls = __getattr__("FormationVecEnv")
    return cls(scenario, num_envs, seed=seed, max_cycles=max_cycles, action_fn=action_fn,
               backend=backend, **overrides)
