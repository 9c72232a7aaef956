"""All agents of a formation ``ParallelEnv`` as one Gymnasium env.

``CentralizedWrapper(env="paper", residual=False, **kwargs)``: ``env`` is a formation
``ParallelEnv`` (possibly a :class:`~formation_env.wrappers.ResidualWrapper` of one) or a
scenario for :func:`formation_env.parallel_env`; with ``residual=True`` a scenario is wrapped in
``ResidualWrapper`` first (``residual_kwargs`` go to it).

=============  =================================================================================
observation    the agents' observations concatenated in ``possible_agents`` order, float32
action         ``Box(-1, 1, (2 N,))``: the agents' actions concatenated (torques or residuals)
reward         the mean of the agents' rewards (``reward="sum"`` for the sum)
terminated     the episode terminated (path end or collision); truncated: ``max_cycles``
info           ``{"agents": the per-agent infos}`` plus the shared entries of the first agent
=============  =================================================================================

Registered as ``formation_env/Centralized-v0`` (scenario ``paper``) and
``formation_env/CentralizedResidual-v0`` (scenario ``paper_disturbed``, residual actions).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from formation_env import checks
from formation_env.envs.parallel import RENDER_MODES
from formation_env.scenario import Scenario

SHARED_INFO = ("zone", "active_zone", "leader", "min_separation", "collision",
               "formation_error", "task_led", "switch_events")


def _make_parallel(env, max_cycles, render_mode, residual, residual_kwargs, overrides):
    if isinstance(env, (str, Path, Scenario)):
        from formation_env.envs.parallel import parallel_env

        env = parallel_env(env, render_mode=render_mode, max_cycles=max_cycles, **overrides)
        if residual:
            from formation_env.wrappers.residual import ResidualWrapper

            env = ResidualWrapper(env, **(residual_kwargs or {}))
    elif overrides or max_cycles is not None:
        raise ValueError("max_cycles and scenario overrides apply only when env is a scenario")
    return env


class CentralizedWrapper(gym.Env):
    """See the module docstring.  ``render_mode`` (``"human"``, ``"rgb_array"``) is the
    formation env's; with an env given, it must be the one that env was built with."""

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": 20}  # fps: the env's

    def __init__(self, env="paper", residual=False, reward="mean", max_cycles=None,
                 render_mode=None, residual_kwargs=None, **overrides):
        if reward not in ("mean", "sum"):
            raise ValueError(f"reward: expected 'mean' or 'sum', got {checks.short(reward)}")
        if render_mode not in (None, *RENDER_MODES):
            raise ValueError(f"render_mode: expected None or one of {list(RENDER_MODES)}, got "
                             f"{checks.short(render_mode)}")
        built = not isinstance(env, (str, Path, Scenario))
        if built and render_mode is not None and getattr(env, "render_mode", None) != render_mode:
            raise ValueError(f"render_mode: the env given renders "
                             f"{checks.short(getattr(env, 'render_mode', None))}; build it with "
                             f"render_mode={checks.short(render_mode)} (or pass a scenario)")
        self.env = _make_parallel(env, max_cycles, render_mode, residual, residual_kwargs,
                                  overrides)
        self.agents = list(self.env.possible_agents)
        self.reward_mode = reward
        self.render_mode = getattr(self.env, "render_mode", None)
        fps = getattr(self.env, "metadata", {}).get("render_fps", self.metadata["render_fps"])
        self.metadata = {**type(self).metadata, "render_fps": fps}
        obs_spaces = [self.env.observation_space(a) for a in self.agents]
        self.observation_space = spaces.Box(np.concatenate([s.low for s in obs_spaces]),
                                            np.concatenate([s.high for s in obs_spaces]),
                                            dtype=np.float32)
        act_spaces = [self.env.action_space(a) for a in self.agents]
        self.action_space = spaces.Box(np.concatenate([s.low for s in act_spaces]),
                                       np.concatenate([s.high for s in act_spaces]),
                                       dtype=np.float32)
        self._dims = [s.shape[0] for s in act_spaces]

    @property
    def parallel_env(self):
        return self.env

    def _obs(self, obs):
        return np.concatenate([np.asarray(obs[a], dtype=np.float32) for a in self.agents])

    def _info(self, infos):
        first = infos[self.agents[0]]
        info = {k: first[k] for k in SHARED_INFO if k in first}
        info["agents"] = infos
        return info

    def reset(self, seed=None, options=None):
        seed = checks.seed(seed)  # refused before anything changes (not gymnasium's Error)
        obs, infos = self.env.reset(seed=seed, options=options)  # validates all, then resets
        super().reset(seed=seed)
        return self._obs(obs), self._info(infos)

    def step(self, action):
        # clipped, then cast to the space's float32: a list and a float32 array act the same, and a
        # huge finite value is clipped as in the env instead of overflowing the cast
        action = checks.clip_unit(checks.flat_actions(action, self.agents)).astype(np.float32)
        parts = np.split(action, np.cumsum(self._dims)[:-1])
        obs, rewards, terms, truncs, infos = self.env.step(dict(zip(self.agents, parts)))
        r = np.array([rewards[a] for a in self.agents], dtype=float)
        reward = float(r.mean() if self.reward_mode == "mean" else r.sum())
        terminated = any(terms.values())
        truncated = (not terminated) and any(truncs.values())
        return self._obs(obs), reward, terminated, truncated, self._info(infos)

    def render(self):
        return self.env.render()

    def close(self):
        self.env.close()
