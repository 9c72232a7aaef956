"""Residual policies on top of the paper's controller.

``ResidualWrapper(env, scale=0.3, features=("reference", "disturbance", "integral"))`` turns
each agent's action into a *residual* ``r in [-1, 1]^2`` on the reference controller:

``a = clip(tau_ref / torque_limit + scale * r, -1, 1)``

where ``tau_ref`` is :class:`formation_env.ReferencePolicy`'s torque before its clipping, computed
from the same observation the agent sees (with ``control.safety = "cbf"``, after the barrier
filter, as the policy applies it: :func:`formation_env.policies.barrier_filtered`).  A zero
residual therefore gives exactly the ``ReferencePolicy`` action (bit for bit) and the same
trajectory.

It wraps either

* a PettingZoo ``ParallelEnv`` of formation_env (``formation_env.parallel_env(...)``): the result
  is a ``ParallelEnv`` (:class:`ResidualParallelEnv`) with the same agents, or
* a stable-baselines3 ``VecEnv`` whose slots are single robots (``formation_env.make_sb3_vec_env``):
  the result is a ``VecEnvWrapper`` (:class:`formation_env.adapters.sb3.ResidualVecEnv`); SB3 is
  imported only then.

Observation features (optional, appended to each agent's observation in this order)
-----------------------------------------------------------------------------------

=================  ===  =========================================================  =========
feature            dim  meaning                                                    bound
=================  ===  =========================================================  =========
``reference``      2    the reference action ``clip(tau_ref / torque_limit)``       1
``disturbance``    2    disturbance-observer estimate of the unmodelled wheel      2
                        torque (friction, payload, disturbance), per wheel, over
                        ``torque_limit``: the applied torque of the previous
                        step minus the nominal model's torque (eq 19) for the
                        observed acceleration, low-pass filtered
                        (``disturbance_filter``)
``integral``       2    leaky integral of the tracking error ``(e1, e2)`` [m s],   5
                        time constant ``integral_leak`` seconds
=================  ===  =========================================================  =========

The last two are what a residual needs to cancel an unknown constant friction or payload (the
reference controller has no integral action, and a memoryless policy cannot know the
disturbance from one observation).  They use only the agent's own observations and actions.
``features=()`` leaves the observation unchanged.
"""

from __future__ import annotations

import abc

import numpy as np
from gymnasium import spaces
from pettingzoo.utils.wrappers import BaseParallelWrapper

from formation_env import checks
from formation_env.core import control, spec
from formation_env.core.control import controller_from_observation
from formation_env.policies import barrier_filtered, scenario_of

FEATURES = ("reference", "disturbance", "integral")
FEATURE_BOUNDS = {"reference": 1.0, "disturbance": 2.0, "integral": 5.0}
DEFAULT_SCALE = 0.3


def _check_features(features):
    features = tuple(features)
    for f in features:
        if f not in FEATURES:
            raise ValueError(f"features: unknown feature {checks.short(f)}; allowed: "
                             f"{list(FEATURES)}")
    if len(set(features)) != len(features):
        raise ValueError(f"features: repeated entries in {list(features)}")
    return tuple(f for f in FEATURES if f in features)  # canonical order


class ResidualCore:
    """Array logic shared by the ParallelEnv and VecEnv wrappers, for ``S`` independent robot
    slots (``(S, obs_dim)`` observations, ``(S, 2)`` residuals); holds the feature state.
    ``env``: the wrapped env, whose robots' states the barrier filter reads under
    ``control.safety = "cbf"`` (its slots are all its robots, in order)."""

    def __init__(self, scenario, num_slots, scale=DEFAULT_SCALE, features=FEATURES,
                 disturbance_filter=0.5, integral_leak=5.0, observer_gain=0.0, env=None):
        if not np.isfinite(scale) or scale < 0:
            raise ValueError(f"scale: expected a finite number >= 0, got {checks.short(scale)}")
        if not 0.0 < disturbance_filter <= 1.0:
            raise ValueError(f"disturbance_filter: expected a number in (0, 1], "
                             f"got {checks.short(disturbance_filter)}")
        if not integral_leak > 0:
            raise ValueError(f"integral_leak: expected seconds > 0, got "
                             f"{checks.short(integral_leak)}")
        self.scale = float(scale)
        self.features = _check_features(features)
        # > 0: the controller under the residual is the disturbance-observer one
        # (formation_env.policies.DisturbanceObserverPolicy): reference + gain * estimate
        if not np.isfinite(observer_gain) or observer_gain < 0:
            raise ValueError(f"observer_gain: expected a finite number >= 0, got "
                             f"{checks.short(observer_gain)}")
        if observer_gain and "disturbance" not in self.features:
            raise ValueError("observer_gain: needs the 'disturbance' feature (its estimate)")
        self.observer_gain = float(observer_gain)
        self.alpha = float(disturbance_filter)
        self.leak = float(integral_leak)
        self.num_slots = int(num_slots)
        self.env = env
        self.set_scenario(scenario)
        self.feature_high = np.repeat([FEATURE_BOUNDS[f] for f in self.features], 2)
        self.reset_state()

    def set_scenario(self, scenario):
        """Take the controller's gains, nominal model and timing from ``scenario`` (again after
        a reset that overrode the scenario for its episode)."""
        if scenario.control.safety == "cbf" and self.env is None:
            raise ValueError("env: with control.safety = 'cbf' the reference is filtered with "
                             "every robot's state; give the env")
        self.scenario = scenario
        self.dt = scenario.dt
        self.torque_limit = scenario.model.torque_limit
        self.nominal = scenario.model.plant()
        self.params = dict(num_robots=scenario.num_robots, num_tasks=len(scenario.tasks),
                           gains=scenario.control.gains, nominal=self.nominal)

    def reset_state(self, slots=slice(None)):
        if isinstance(slots, slice) and slots == slice(None):
            S = self.num_slots
            self.estimate = np.zeros((S, 2))
            self.integral = np.zeros((S, 2))
            self.prev_vel = np.zeros((S, 2))
            self.prev_applied = np.zeros((S, 2))
            self.has_prev = np.zeros(S, dtype=bool)
            return
        for arr in (self.estimate, self.integral, self.prev_vel, self.prev_applied):
            arr[slots] = 0.0
        self.has_prev[slots] = False

    def reference(self, obs, stale=None):
        """Reference torque over ``torque_limit``, unclipped, ``(S, 2)`` float64 (plus
        ``observer_gain`` times the disturbance estimate, when set): ReferencePolicy's, through
        the barrier filter under ``control.safety = "cbf"`` (the env's current states), except
        for the slots ``stale`` (index array) whose observations are not of the current
        state (a VecEnv's terminal observations: their robots were reset)."""
        torque = controller_from_observation(obs, **self.params)
        if self.scenario.control.safety == "cbf":
            filtered = barrier_filtered(self.env, torque)
            if stale is not None:
                filtered[stale] = torque[stale]
            torque = filtered
        ref = torque / self.torque_limit
        return ref + self.observer_gain * self.estimate if self.observer_gain else ref

    def action(self, obs, residual):
        """Normalised action ``(S, 2)`` float32 and remembers it (for the observer)."""
        residual = np.clip(np.asarray(residual, dtype=np.float64), -1.0, 1.0)
        act = np.clip(self.reference(obs) + self.scale * residual, -1.0, 1.0).astype(np.float32)
        self.prev_applied = act.astype(np.float64)
        self.prev_vel = np.asarray(obs, dtype=np.float64)[:, spec.VELOCITY].copy()
        self.has_prev[:] = True
        return act

    def observe(self, obs, update=True, stale=None):
        """Append the features to raw observations ``(S, obs_dim)``; ``update`` advances the
        observer and the integral with this new observation (call once per step); ``stale``:
        as in :meth:`reference`."""
        obs = np.asarray(obs, dtype=np.float64)
        if update:
            self._update(obs)
        parts = [obs]
        for f in self.features:
            if f == "reference":
                parts.append(np.clip(self.reference(obs, stale), -1.0, 1.0))
            elif f == "disturbance":
                parts.append(self.estimate)
            else:
                parts.append(self.integral)
        out = np.concatenate(parts, -1).astype(np.float32)
        k = obs.shape[-1]
        np.clip(out[:, k:], -self.feature_high, self.feature_high, out=out[:, k:])
        return out

    def _update(self, obs):
        nom, TL = self.nominal, self.torque_limit
        if "disturbance" in self.features:
            acc = (obs[:, spec.VELOCITY] - self.prev_vel) / self.dt
            # what the nominal model (eq 19) says the observed acceleration needed
            needed = control.feedback_linearizing_torque(acc[:, 0], acc[:, 1],
                                                         self.prev_vel[:, 1], nom)
            est = (self.prev_applied * TL - needed) / TL
            est = np.clip(est, -FEATURE_BOUNDS["disturbance"], FEATURE_BOUNDS["disturbance"])
            new = (1.0 - self.alpha) * self.estimate + self.alpha * est
            self.estimate = np.where(self.has_prev[:, None], new, 0.0)
        if "integral" in self.features:
            e = obs[:, spec.TRACKING_ERROR]
            self.integral = np.clip(self.integral * (1.0 - self.dt / self.leak) + self.dt * e,
                                    -FEATURE_BOUNDS["integral"], FEATURE_BOUNDS["integral"])

    def observation_bounds(self, low, high):
        return (np.concatenate([low, -self.feature_high]).astype(np.float32),
                np.concatenate([high, self.feature_high]).astype(np.float32))


def _is_vec_env(env):
    return all(hasattr(env, a) for a in ("step_async", "step_wait", "num_envs", "env_method"))


class ResidualParallelEnv(BaseParallelWrapper):
    """A formation ``ParallelEnv`` whose actions are residuals on the reference controller.

    See the module docstring.  ``infos[agent]["action"]`` is the normalised torque applied.
    """

    def __init__(self, env, scale=DEFAULT_SCALE, features=FEATURES, disturbance_filter=0.5,
                 integral_leak=5.0, observer_gain=0.0):
        super().__init__(env)
        self.scenario = scenario_of(env)
        self.core = ResidualCore(self.scenario, len(env.possible_agents), scale, features,
                                 disturbance_filter, integral_leak, observer_gain, env)
        self._obs = None
        self.observation_spaces, self.action_spaces = {}, {}
        for a in env.possible_agents:
            base = env.observation_space(a)
            low, high = self.core.observation_bounds(base.low, base.high)
            self.observation_spaces[a] = spaces.Box(low, high, dtype=np.float32)
            self.action_spaces[a] = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)

    @property
    def scale(self):
        return self.core.scale

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def _stack(self, obs):
        return np.stack([obs[a] for a in self.possible_agents])

    def _wrap_obs(self, raw):
        aug = self.core.observe(raw)
        return {a: aug[i].copy() for i, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.scenario = scenario_of(self.env)
        if self.scenario is not self.core.scenario:  # an episode with scenario overrides
            self.core.set_scenario(self.scenario)
        self.core.reset_state()
        self._obs = self._stack(obs)
        return self._wrap_obs(self._obs), infos

    def step(self, actions):
        if self._obs is None:
            raise ValueError("step: call reset() before the first step()")
        names = self.possible_agents
        residual = checks.agent_actions(actions, names)  # (N, 2) clipped, or a ValueError
        act = self.core.action(self._obs, residual)
        obs, rewards, terms, truncs, infos = self.env.step(dict(zip(names, act)))
        self._obs = self._stack(obs)
        for i, a in enumerate(names):
            infos[a]["action"] = act[i].copy()
        return self._wrap_obs(self._obs), rewards, terms, truncs, infos


class ResidualWrapper(abc.ABC):  # noqa: B024 (abstract only to register virtual subclasses)
    """``ResidualWrapper(env, scale=0.3, features=(...))``: a :class:`ResidualParallelEnv` for a
    PettingZoo ParallelEnv, a :class:`~formation_env.adapters.sb3.ResidualVecEnv` for an SB3
    VecEnv of robot slots.  See the module docstring.

    Both are registered as virtual subclasses, so ``isinstance(w, ResidualWrapper)`` holds for
    whatever the call returned."""

    def __new__(cls, env, scale=DEFAULT_SCALE, features=FEATURES, **kwargs):
        if _is_vec_env(env):
            return vec_env_class()(env, scale=scale, features=features, **kwargs)
        return ResidualParallelEnv(env, scale=scale, features=features, **kwargs)


ResidualWrapper.register(ResidualParallelEnv)


def _scenario_of_vec(venv):
    for source in (venv, getattr(venv, "unwrapped", None), getattr(venv, "sim", None)):
        if source is None:
            continue
        try:
            return scenario_of(source)
        except ValueError:
            pass
    try:
        return scenario_of(venv.get_attr("scenario", [0])[0])
    except Exception as exc:  # noqa: BLE001
        raise ValueError("venv: cannot find the scenario of this VecEnv; pass scenario=") from exc


_VEC_ENV_CLASS = []  # the class, built once (SB3 is imported only then)


def vec_env_class():
    """:class:`formation_env.adapters.sb3.ResidualVecEnv`: the residual wrapper on an SB3
    ``VecEnv`` of robot slots (see ``adapters/sb3.py``), built on first use (it subclasses
    SB3's ``VecEnvWrapper``, so this imports stable-baselines3)."""
    if _VEC_ENV_CLASS:
        return _VEC_ENV_CLASS[0]
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ResidualVecEnv(VecEnvWrapper):
        """Residual actions on an SB3 ``VecEnv`` whose slots are robots (``adapters/sb3.py``)."""

        def __init__(self, venv, scale=DEFAULT_SCALE, features=FEATURES, scenario=None,
                     disturbance_filter=0.5, integral_leak=5.0, observer_gain=0.0):
            self.scenario = (scenario_of(scenario) if scenario is not None
                             else _scenario_of_vec(venv))
            self.core = ResidualCore(self.scenario, venv.num_envs, scale, features,
                                     disturbance_filter, integral_leak, observer_gain, venv)
            base = venv.observation_space
            low, high = self.core.observation_bounds(base.low, base.high)
            super().__init__(venv, observation_space=spaces.Box(low, high, dtype=np.float32),
                             action_space=spaces.Box(-1.0, 1.0, (2,), dtype=np.float32))
            self._obs = None

        @property
        def scale(self):
            return self.core.scale

        def reset(self):
            obs = self.venv.reset()
            self.core.reset_state()
            self._obs = np.asarray(obs)
            return self.core.observe(self._obs)

        def step_async(self, actions):
            if self._obs is None:
                raise ValueError("step_async: call reset() first")
            # (slots, 2) finite residuals, refused before the features move on
            residual = checks.slot_actions(actions, self.num_envs, "actions")
            act = self.core.action(self._obs, residual)
            self.venv.step_async(act)

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            obs = np.asarray(obs)
            done = np.flatnonzero(dones)
            current = obs.copy()
            for i in done:
                current[i] = infos[i]["terminal_observation"]
            aug = self.core.observe(current, update=True, stale=done)
            if done.size:
                self.core.reset_state(done)
                fresh = self.core.observe(obs, update=False)
                for i in done:
                    infos[i]["terminal_observation"] = aug[i].copy()
                aug = fresh
            self._obs = obs
            return aug, rewards, dones, infos

    # pickled by its public path
    ResidualVecEnv.__module__, ResidualVecEnv.__qualname__ = "formation_env.adapters.sb3", (
        "ResidualVecEnv")
    ResidualWrapper.register(ResidualVecEnv)
    _VEC_ENV_CLASS.append(ResidualVecEnv)
    return ResidualVecEnv
