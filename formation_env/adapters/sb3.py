"""``ResidualVecEnv``: the residual wrapper on a stable-baselines3 ``VecEnv`` of robot slots.

Each slot of the wrapped VecEnv is one robot with the formation observation layout (as in
:func:`formation_env.make_sb3_vec_env`, one slot per (env, robot), for parameter sharing).  The
wrapper appends the same features and composes the same action as
:class:`formation_env.wrappers.ResidualParallelEnv` (see ``residual.py``), slot by slot; feature
state is reset for the slots whose episode ended, and ``infos[i]["terminal_observation"]`` gets
the augmented terminal observation.  Importing this module imports stable-baselines3.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnvWrapper

from formation_env import checks
from formation_env.policies import scenario_of
from formation_env.wrappers.residual import DEFAULT_SCALE, FEATURES, ResidualCore, ResidualWrapper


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


class ResidualVecEnv(VecEnvWrapper):
    """Residual actions on an SB3 ``VecEnv`` whose slots are robots (see the module docstring)."""

    def __init__(self, venv, scale=DEFAULT_SCALE, features=FEATURES, scenario=None,
                 disturbance_filter=0.5, integral_leak=5.0, observer_gain=0.0):
        self.scenario = scenario_of(scenario) if scenario is not None else _scenario_of_vec(venv)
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


ResidualWrapper.register(ResidualVecEnv)
