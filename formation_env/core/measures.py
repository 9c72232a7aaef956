"""Per-step measurements and the reward, per element (``ops.elementwise``): the formulas of
:meth:`Simulation.measurements` and :meth:`Simulation.rewards`, which both backends run.

A change to the reward is one edit to :func:`reward` (and to :class:`RewardWeights` for a new
weight; a new input is passed by ``Simulation.rewards`` and by ``kernels._evaluate_envs``).
``since_switch``, the seconds since the start or the last zone switch, is env v2's input.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from formation_env.core.ops import elementwise, select, sqrt

# The disturbance-rejection score's constants (defined in formation_env/analysis/tasks.py, kept
# here so that env v2's reward weights, REWARD_V2, are derived from the same numbers)
EFFORT_SCALE = 1e-3  # m per unit of normalised action |a_i|: lambda of the score
LOST_ERROR = 0.1  # m: sigma, the per-step error at which the score's cost saturates
# env v2 (formation_env/<scenario>-v2): [reward] keys that make the per-step cost c_i / sigma^2
REWARD_V2 = dict(version=2, tracking=1.0 / LOST_ERROR**2, formation=1.0 / LOST_ERROR**2,
                 effort=EFFORT_SCALE**2 / LOST_ERROR**2)


class RewardWeights(NamedTuple):
    """The scenario's ``[reward]`` weights (``scenario.Reward``) as the kernels take them, with
    the crash penalty in place of its ``collision`` scale."""

    tracking: float
    formation: float
    separation: float
    crash_penalty: float
    effort: float
    task: float
    version: float  # 1 or 2: which reward (reward)
    steady_after: float  # s: version 2 pays from this long after the start and every switch

    @classmethod
    def of(cls, reward, crash_penalty) -> RewardWeights:
        return cls(float(reward.tracking), float(reward.formation), float(reward.separation),
                   float(crash_penalty), float(reward.effort), float(reward.task),
                   float(reward.version), float(reward.steady_after))


@elementwise
def squared(dx, dy):
    """``dx^2 + dy^2``."""
    return dx * dx + dy * dy


@elementwise
def distance(dx, dy):
    """``sqrt(dx^2 + dy^2)``: the same bits as ``np.linalg.norm`` of ``(dx, dy)`` (``np.hypot``
    is not: it rescales, and it is slower)."""
    return sqrt(squared(dx, dy))


@elementwise
def formation_error(squared_sum, num_robots):
    """The shape error: RMS over the followers of the distance between a robot's tracking error
    and the leader's, from their ``squared_sum`` (the leader's own term is zero)."""
    return sqrt(squared_sum / max(num_robots - 1, 1))


@elementwise
def intrusion(separation, reach):
    """``max(L - R_ij, 0)^2``: how deep a pair is inside the repulsion range ``L`` (eq 30)."""
    depth = np.maximum(reach - separation, 0.0)
    return depth * depth


@elementwise
def effort(a_right, a_left):
    """Squared norm of a normalised action."""
    return a_right * a_right + a_left * a_left


@elementwise
def reward(tracking_error, formation_error, intrusion, collided, effort, task_led, crashed,
           since_switch, w: RewardWeights):
    """A robot's reward for one step (env.py, "Rewards").

    Version 1: ``(1 - w_task) / (1 + cost) + w_task [task led]`` in ``[0, 1]``, the cost from
    its own tracking error [m], the formation's shape error [m], its summed :func:`intrusion`
    [m^2] and its :func:`effort`.  Version 2 (env v2): ``1 - min(w_tracking e_i^2 +
    w_formation e_f^2 + w_effort |a_i|^2, 1)`` in ``[0, 1]`` on a step ``since_switch >=
    steady_after`` seconds after the start and the last switch (the settled window), 0 before:
    with :data:`REWARD_V2`'s weights, ``1 - c_i / sigma^2`` of the disturbance-rejection
    score (``analysis/tasks.py``; separation and task are not paid).  Both: ``-1`` if its body
    overlaps another (``collided``); ``-crash_penalty`` for every robot on a step whose
    collision ends the episode (``crashed``)."""
    squares = (w.tracking * (tracking_error * tracking_error)
               + w.formation * (formation_error * formation_error))
    if w.version == 2.0:
        cost2 = np.minimum(squares + w.effort * effort, 1.0)
        r = select(since_switch >= w.steady_after - 1e-9, 1.0 - cost2, 0.0)
    else:
        cost = squares + w.separation * intrusion + w.effort * effort
        r = (1.0 - w.task) / (1.0 + cost) + w.task * task_led
    return select(crashed, -w.crash_penalty, select(collided, -1.0, r))


@elementwise
def episode_end(path_complete, collision, terminate_on_collision, steps, max_cycles):
    """``(terminated, truncated)`` after a step: terminated at the path's end, or on a body
    collision if the scenario has ``terminate_on_collision``; truncated after ``max_cycles``
    steps and not terminated (at most one of them)."""
    terminated = path_complete | (terminate_on_collision & collision)
    return terminated, select(terminated, False, steps >= max_cycles)
