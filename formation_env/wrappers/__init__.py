"""Wrappers that make the formation env a benchmark for learned policies.

* :class:`ResidualWrapper` (``residual.py``): residual actions on the paper's controller, for a
  PettingZoo ``ParallelEnv`` or an SB3 ``VecEnv`` of robot slots (``vec.py``).
* :class:`LeaderSelectVecEnv`, :class:`LeaderSelectWrapper` (``leader.py``): the coordinator
  choosing each zone's leader, batched (Gymnasium and SB3 VecEnv) or as its single-env view, a
  single-agent Gymnasium env with ``action_masks()``.
* :class:`CentralizedWrapper` (``centralized.py``): all agents as one Gymnasium env.
* :class:`SafetyFilterWrapper` (``safety.py``): any policy's actions through the
  control-barrier filter of ``formation_env.core.safety``, on a ``ParallelEnv``, a
  ``BatchedFormationEnv`` or an SB3 ``VecEnv``, with the interventions in the infos.

Gymnasium ids (registered on ``import formation_env``; entry points are strings, so nothing is
built until ``gymnasium.make``): ``formation_env/LeaderSelect-v0`` (six_robots),
``formation_env/LeaderSelect-v1`` (six_robots, the next two zones in the observation),
``formation_env/Centralized-v0`` (paper) and ``formation_env/CentralizedResidual-v0``
(paper_disturbed).  Keyword arguments of ``gymnasium.make`` go to the wrapper.
"""

from formation_env.envs.leader_choice import LeaderSelectVecEnv, LeaderSelectWrapper
from formation_env.wrappers.centralized import CentralizedWrapper
from formation_env.wrappers.residual import FEATURES, ResidualParallelEnv, ResidualWrapper
from formation_env.wrappers.safety import (
    SafetyFilterBatchedEnv,
    SafetyFilterParallelEnv,
    SafetyFilterWrapper,
)

GYM_ENVS = {
    "formation_env/LeaderSelect-v0": ("formation_env.envs.leader_choice:LeaderSelectWrapper",
                                      {"env": "six_robots"}),
    # v1: the observation carries the next two zones and their tasks (lookahead)
    "formation_env/LeaderSelect-v1": ("formation_env.envs.leader_choice:LeaderSelectWrapper",
                                      {"env": "six_robots", "lookahead": 2}),
    "formation_env/Centralized-v0": ("formation_env.wrappers.centralized:CentralizedWrapper",
                                     {"env": "paper"}),
    "formation_env/CentralizedResidual-v0": (
        "formation_env.wrappers.centralized:CentralizedWrapper",
        {"env": "paper_disturbed", "residual": True}),
}


def register_gym_envs():
    """Register the single-agent wrappers with Gymnasium (idempotent)."""
    import gymnasium

    for env_id, (entry, kwargs) in GYM_ENVS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(env_id, entry_point=entry, kwargs=dict(kwargs),
                               disable_env_checker=False)


__all__ = ["FEATURES", "CentralizedWrapper", "LeaderSelectVecEnv", "LeaderSelectWrapper",
           "ResidualParallelEnv", "ResidualWrapper", "SafetyFilterBatchedEnv",
           "SafetyFilterParallelEnv", "SafetyFilterWrapper", "register_gym_envs"]
