"""``SafetyFilterWrapper``: any policy's actions through the control-barrier filter.

``SafetyFilterWrapper(env)`` passes every action through
:func:`formation_env.core.safety.filter_torque` (a second-order pairwise barrier on the point 0.2 m
ahead of each axle, a per-robot QP under the torque limit, a braking fallback where the limit
leaves no safe torque; see ``formation_env/core/safety.py``) before the wrapped env steps.  The
filter reads the simulation's state (every robot's pose and velocity), as Robotarium's barrier
certificates do: it is a layer between the policy and the robots, not part of the policy.

It wraps

* a PettingZoo ``ParallelEnv`` of formation_env (:class:`SafetyFilterParallelEnv`): each agent's
  ``infos[agent]["safety"]`` is a dict ``intervened`` (bool), ``correction`` (the action's
  change ``|a - a_policy|``, in action units), ``infeasible`` (braked: no action within the
  torque limit kept the barrier) and ``barrier`` (the least barrier value ``h`` over the pairs
  before the step, >= 0 while safe); and ``infos[agent]["filter_feasible"]`` (bool: this
  robot's QP was feasible this step; when not, the least-violation fallback acted) and
  ``infos[agent]["filter_infeasible_steps"]`` (its infeasible steps in this episode, this one
  included);
* a :class:`formation_env.BatchedFormationEnv` (:class:`SafetyFilterBatchedEnv`): the infos gain
  ``safety_intervened``, ``safety_correction``, ``safety_infeasible``, ``filter_feasible``
  (``= ~safety_infeasible``), ``filter_infeasible_steps`` (per episode, as above; an
  autoreset environment starts again from 0) ``(B, N)`` and ``barrier (B,)``;
* an SB3 ``VecEnv`` of robot slots, :func:`formation_env.make_sb3_vec_env`
  (:class:`SafetyFilterVecEnv`, a ``VecEnvWrapper``): each slot's info gets the robot's
  ``safety`` dict.

The per-agent safe-RL ``cost`` of the infos (the barrier violation after the step, see
:func:`formation_env.core.safety.violation_cost`) is the wrapped env's own, so it means the same
with and without the filter; the intervention size is ``safety_correction``.

Observations, rewards and episode ends are the wrapped env's.  Out-of-range actions are clipped
into ``[-1, 1]`` first (as the env would); malformed actions raise the ``ValueError`` of
``formation_env.checks`` (the env's own).
"""

from __future__ import annotations

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from formation_env import checks
from formation_env.core import safety


def _filter(sim, actions):
    """Filtered normalised actions ``(B, N, 2)`` and the :class:`safety.Filtered` record."""
    limit = sim.torque_limit
    sim.observe_disturbance = True  # the filter's disturbance observer, from the next step on
    out = sim.safety_filter(np.clip(actions, -1.0, 1.0) * limit)
    return out.torque / limit, out


def _robot_info(f: safety.Filtered, b, i):
    return dict(intervened=bool(f.intervened[b, i]), correction=float(f.correction[b, i]),
                infeasible=bool(f.infeasible[b, i]), barrier=float(f.h_min[b]))


class SafetyFilterParallelEnv(BaseParallelWrapper):
    """The filter on a formation ``ParallelEnv`` (see the module docstring)."""

    def __init__(self, env):
        super().__init__(env)
        if getattr(env.unwrapped, "sim", None) is None:
            raise ValueError(f"env: expected a formation_env ParallelEnv, got "
                             f"{type(env).__name__}")
        self.interventions = 0  # robot-steps changed, since construction
        self.infeasible = 0  # robot-steps braked
        self.episode_infeasible = np.zeros(len(env.unwrapped.possible_agents), int)

    def reset(self, seed=None, options=None):
        self.episode_infeasible = np.zeros(len(self.env.unwrapped.possible_agents), int)
        return self.env.reset(seed=seed, options=options)

    def step(self, actions):
        sim = self.env.unwrapped.sim  # rebuilt when a reset overrides the scenario
        agents = self.env.unwrapped.possible_agents
        arr = checks.agent_actions(actions, agents)  # ValueError naming the agent
        safe, f = _filter(sim, arr[None])
        self.interventions += int(f.intervened.sum())
        self.infeasible += int(f.infeasible.sum())
        self.episode_infeasible += f.infeasible[0]
        dtype = np.asarray(actions[agents[0]]).dtype
        dtype = dtype if dtype.kind == "f" else np.float32
        out = self.env.step({a: safe[0, i].astype(dtype) for i, a in enumerate(agents)})
        for i, a in enumerate(agents):
            if a in out[4]:
                out[4][a]["safety"] = _robot_info(f, 0, i)
                out[4][a]["filter_feasible"] = not bool(f.infeasible[0, i])
                out[4][a]["filter_infeasible_steps"] = int(self.episode_infeasible[i])
        return out


class SafetyFilterBatchedEnv:
    """The filter on a :class:`formation_env.BatchedFormationEnv` (see the module docstring);
    every other attribute is the wrapped env's."""

    def __init__(self, env):
        if getattr(env, "sim", None) is None or not hasattr(env, "num_envs"):
            raise ValueError(f"env: expected a BatchedFormationEnv, got {type(env).__name__}")
        self.env = env
        self.interventions = 0
        self.infeasible = 0
        self.episode_infeasible = np.zeros((env.num_envs, env.num_robots), int)

    def __getattr__(self, name):
        return getattr(self.env, name)

    @property
    def unwrapped(self):
        return self.env

    def reset(self, seed=None, options=None):
        out = self.env.reset(seed=seed, options=options)
        self.episode_infeasible[:] = 0
        return out

    def step(self, actions):
        arr = checks.batch_actions(actions, self.env.num_envs, self.env.num_robots)
        safe, f = _filter(self.env.sim, arr)
        self.interventions += int(f.intervened.sum())
        self.infeasible += int(f.infeasible.sum())
        out = self.env.step(safe)
        self.episode_infeasible += f.infeasible
        out[4].update(safety_intervened=f.intervened, safety_correction=f.correction,
                      safety_infeasible=f.infeasible, barrier=f.h_min,
                      filter_feasible=~f.infeasible,
                      filter_infeasible_steps=self.episode_infeasible.copy())
        self.episode_infeasible[out[2] | out[3]] = 0  # autoreset: a new episode counts anew
        return out


def _vec_wrapper_class():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class SafetyFilterVecEnv(VecEnvWrapper):
        """The filter on an SB3 ``VecEnv`` of robot slots (see the module docstring)."""

        def __init__(self, venv):
            sim = getattr(venv.unwrapped, "sim", None)
            if sim is None:
                raise ValueError(f"venv: expected formation_env.make_sb3_vec_env(...), got "
                                 f"{type(venv).__name__}")
            super().__init__(venv)
            self._filtered = None
            self.interventions = 0
            self.infeasible = 0

        def reset(self):
            return self.venv.reset()

        def step_async(self, actions):
            sim = self.venv.unwrapped.sim
            arr = checks.slot_actions(actions, self.num_envs)  # ValueError naming the slot
            safe, self._filtered = _filter(sim, arr.reshape(sim.state.shape[:-1] + (2,)))
            self.interventions += int(self._filtered.intervened.sum())
            self.infeasible += int(self._filtered.infeasible.sum())
            self.venv.step_async(safe.reshape(self.num_envs, 2).astype(np.float32))

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            f = self._filtered
            if f is not None:
                n = f.intervened.shape[-1]
                for slot, info in enumerate(infos):
                    info["safety"] = _robot_info(f, slot // n, slot % n)
            return obs, rewards, dones, infos

    return SafetyFilterVecEnv


def _is_vec_env(env):
    try:
        from stable_baselines3.common.vec_env import VecEnv
    except ModuleNotFoundError:
        return False
    return isinstance(env, VecEnv)


class SafetyFilterWrapper:
    """``SafetyFilterWrapper(env)``: :class:`SafetyFilterParallelEnv` for a PettingZoo
    ParallelEnv, :class:`SafetyFilterBatchedEnv` for a ``BatchedFormationEnv``, the
    ``SafetyFilterVecEnv`` for an SB3 VecEnv of robot slots.  See the module docstring."""

    def __new__(cls, env):
        if _is_vec_env(env):
            return _vec_wrapper_class()(env)
        if hasattr(env, "num_envs") and hasattr(env, "sim"):
            return SafetyFilterBatchedEnv(env)
        return SafetyFilterParallelEnv(env)
