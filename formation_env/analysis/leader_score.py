"""The leader-choice task's score: time to re-form after each switch, unsettled switches counted.

For one episode of the leader env (:class:`formation_env.envs.leader_choice.LeaderSelectVecEnv`)
every decision ``k`` (a zone entry, at time ``t_k``) costs

* its ``settle_time`` when the formation re-formed: the error fell below the env's
  ``settle_threshold`` (0.2 m) and stayed below it until the next zone entry or the end;
* else the whole segment, ``t_{k+1} - t_k`` (censored at the next entry or the episode's
  end: a lower bound of the true time);
* and when its segment ended in a collision, the rest of the episode, ``T - t_k`` (``T``: the
  episode's scheduled length), so that no collision pays: the switches it prevents cost
  nothing else, and the rest of the episode is at least any continuation's total.

The episode's **score** (``reform_time``, seconds, lower is better) is the sum of the costs over
the number of switches the mission schedules (``scheduled``: the zone entries after the start
along the nominal path, :func:`formation_env.scenario.schema.zone_schedule`), so it is an
average per switch and, for a given mission, a fixed multiple of the total: policies on the
same mission rank by their total.  ``unsettled`` counts the decisions that never re-formed
(collisions included); nothing is dropped.
"""

from __future__ import annotations

import math

import numpy as np


def switch_cost(settle_time, segment_time, collided, time_left):
    """Decisions' costs [s] (see the module docstring), elementwise over arrays or for one
    decision (a float); ``settle_time`` NaN (or None) for a segment that never re-formed;
    ``time_left``: ``T - t_k``."""
    if settle_time is None:
        settle_time = math.nan
    settle = np.asarray(settle_time, dtype=float)
    cost = np.where(np.asarray(collided, dtype=bool), time_left,
                    np.where(np.isnan(settle), segment_time, settle))
    return float(cost) if cost.ndim == 0 else cost


def scheduled_switches(scenario) -> int:
    """The zone entries after the start along the nominal path (at least 1)."""
    from formation_env.scenario.schema import zone_schedule

    return max(sum(1 for _, t in zone_schedule(scenario) if t > 0), 1)


class EpisodeTally:
    """One episode's score and metrics, fed one leader-env step (one decision) at a time.

    ``scheduled``: :func:`scheduled_switches` of the mission; ``episode_end`` [s]: when the
    episode ends at the latest (``max_cycles * dt``)."""

    def __init__(self, scheduled: int, episode_end: float, dt: float):
        self.scheduled, self.episode_end, self.dt = int(scheduled), float(episode_end), dt
        self.costs, self.unsettled, self.steps = [], 0, 0
        self.fe, self.ret, self.collision, self.done, self.completed = 0.0, 0.0, False, False, \
            False

    def add(self, decision_time, reward, terminated, truncated, settle_time, segment_steps,
            segment_formation_error, collision):
        """One decision (taken at ``decision_time``) and its segment's results."""
        if self.done:
            raise ValueError("EpisodeTally.add: the episode has ended")
        steps = int(segment_steps)
        collided = bool(collision)
        cost = switch_cost(settle_time, steps * self.dt, collided,
                           self.episode_end - decision_time)
        unsettled = collided or settle_time is None or math.isnan(settle_time)
        self.costs.append(cost)
        self.unsettled += unsettled
        self.steps += steps
        self.fe += float(segment_formation_error) * steps
        self.ret += float(reward)
        self.collision |= collided
        if terminated or truncated:
            self.done = True
            self.completed = bool(terminated) and not self.collision

    @property
    def total(self) -> float:
        return float(np.sum(self.costs))

    def result(self) -> dict:
        """``reform_time`` (the score), ``unsettled``, ``completed``, ``collision``,
        ``formation_error`` (step-weighted mean), ``return``, ``decisions``."""
        return dict(reform_time=self.total / self.scheduled, unsettled=float(self.unsettled),
                    completed=float(self.completed), collision=float(self.collision),
                    formation_error=self.fe / max(self.steps, 1), decisions=len(self.costs),
                    **{"return": self.ret})
