"""The privileged oracle: the paper's controller with exact feed-forward of what the episode hides.

:class:`OraclePolicy` bounds what any policy of the disturbance-rejection benchmark can reach
(the "headroom" of docs/benchmark.md).  It runs the paper's controller (backstepping (21-22)
into feedback linearisation (19), repulsion (28-35)) with the tuned reference gains
(``scenario/files/tuned/<scenario>.toml``, ``[reference]``; the scenario's own gains if none
ships) and replaces everything the reference controller does not know by its true value, read
each step from the env's privileged information (:mod:`formation_env.core.privileged`):

* the feedback linearisation (19) uses the *true* plant: ``Mbar`` with this episode's payload,
  and its reduced Coriolis coefficient;
* the friction torque at the current wheel speeds is added, ``+ r (c_v v_w + mu sgn v_w)``;
* the wheel disturbance torque the plant adds over the next step is subtracted,
  ``- (bias + A sin(2 pi f t + phase))``.

Unsaturated, the plant then sees the controller's torque on the nominal-free model, so what is
left is the closed loop's own error without disturbance (the no-disturbance floor of the same
gains) plus the friction's change within a step.  It is *not* a policy a robot could run: it
reads ``env.privileged()``.  Built from a scenario, it must be bound to the env that runs it
(``policy.bind(env)``; :func:`baselines.rollout.rollout` does it).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from formation_env.core import spec
from formation_env.core.robot import Plant
from formation_env.core.simulation import controller_from_observation
from formation_env.policies.reference import act_on_agents, scenario_of, tuned_parameters
from formation_env.scenario import load_scenario


class OraclePolicy:
    """Tuned-reference controller plus exact feed-forward of the true payload, friction and
    disturbance torque (module docstring).  ``act(obs)`` maps ``(..., N, obs_dim)`` (the bound
    env's batch shape: ``(N, obs_dim)`` for a ParallelEnv, ``(B, N, obs_dim)`` for a
    ``BatchedFormationEnv``) to normalised actions ``(..., N, 2)``; ``policy(obs_dict)`` as the
    other policies.  ``gains``: a tuned-file table (``k``, ``K``, ``repulsion_gain``) or None
    for the scenario's tuned reference gains."""

    def __init__(self, env, gains: Mapping | None = None):
        scenario = scenario_of(env)
        if gains is None:
            gains = tuned_parameters(scenario).get("reference", {})
        unknown = sorted(set(gains) - {"k", "K", "repulsion_gain"})
        if unknown:
            raise ValueError(f"gains: unknown keys {unknown}; allowed: ['k', 'K', "
                             f"'repulsion_gain']")
        self.gains_table = dict(gains)
        self.scenario = load_scenario(scenario, control=dict(gains)) if gains else scenario
        self._env = None
        if hasattr(getattr(env, "unwrapped", env), "privileged"):
            self.bind(env)

    def bind(self, env):
        """Read the privileged information of ``env`` (a ParallelEnv, any wrapper of one with
        ``.unwrapped``, or a ``BatchedFormationEnv``) from now on."""
        base = getattr(env, "unwrapped", env)
        if not hasattr(base, "privileged"):
            raise ValueError(f"env: expected a formation env with privileged(), got "
                             f"{type(env).__name__}")
        self._env = base
        return self

    def reset(self, num_envs=None):
        """No state."""

    def reset_envs(self, ids):
        """No state."""

    def torques(self, obs, info: Mapping) -> np.ndarray:
        """Wheel torques ``(..., N, 2)`` [N m] for observations ``(..., N, obs_dim)`` and the
        privileged arrays ``info`` of the same shape (:mod:`formation_env.core.privileged`)."""
        sc = self.scenario
        obs = np.asarray(obs, dtype=np.float64)
        size = spec.ObservationLayout(sc.num_robots, len(sc.tasks)).size
        if obs.ndim < 2 or obs.shape[-1] != size or obs.shape[:-1] != np.shape(info["mbar_v"]):
            raise ValueError(f"obs: expected observations {np.shape(info['mbar_v']) + (size,)} "
                             f"(the bound env's batch), got {obs.shape}")
        n = sc.model.plant()
        true = Plant(info["mbar_v"], info["mbar_w"], info["coriolis"], n.wheel_radius,
                     n.half_axle, n.d)
        torque = controller_from_observation(obs, sc.num_robots, len(sc.tasks),
                                             sc.control.gains, true)
        return torque + info["friction_torque"] - info["disturbance_torque"]

    def act(self, obs) -> np.ndarray:
        """Normalised actions ``(..., N, 2)`` float32 (see the class docstring)."""
        if self._env is None:
            raise ValueError("OraclePolicy: not bound to an env; policy.bind(env) first (it "
                             "reads env.privileged())")
        torque = self.torques(obs, self._env.privileged())
        limit = self.scenario.model.torque_limit
        return np.clip(torque / limit, -1.0, 1.0).astype(np.float32)

    def __call__(self, observations):
        return act_on_agents(self.act, observations)
