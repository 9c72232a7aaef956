"""Many seeded episodes at once on :class:`formation_env.BatchedFormationEnv`, recorded as arrays.

``rollout(scenario, policy, seeds)`` runs one episode per seed (environment ``b`` gets seed
``seeds[0] + b``, so the seeds must be consecutive: ``range(first, first + n)``) and returns an
:class:`Episodes` record of every step up to each episode's own end.  The policy is a batched
controller: ``policy.reset(num_envs)`` once, then ``policy.act(obs) -> actions`` on
``(B, N, obs_dim)`` observations (the classes of :mod:`formation_env.policies`); a policy with
``bind`` (the privileged oracle) is first bound to the batched env, whose ``privileged()`` it
reads.  The env's
same-step autoreset is harmless: samples after an episode's end are masked out (``alive``).

The per-episode figures are :func:`formation_env.analysis.metrics.batch_metrics` of the record.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from formation_env.analysis import metrics
from formation_env.envs.batched import BatchedFormationEnv
from formation_env.scenario import load_scenario


@dataclass
class Episodes:
    """``B`` episodes of ``T`` steps at most: the samples after every step (not the reset).

    ``formation_error (T, B)``, ``tracking_error (T, B, N)`` [m]; ``min_separation (T, B)``
    between reference points and ``body_gap (T, B)`` the smallest gap between body discs [m];
    ``collision (T, B)``; ``action (T, B, N, 2)`` the normalised torques applied (clipped);
    ``active_zone (T, B)``; ``alive (T, B)`` marks the samples of each episode (up to and
    including its last step); ``reward (T, B, N)``; ``time (T,)`` [s] after each step;
    ``seeds (B,)``; ``completed (B,)`` the episode reached the path's end."""

    formation_error: np.ndarray
    tracking_error: np.ndarray
    min_separation: np.ndarray
    body_gap: np.ndarray
    collision: np.ndarray
    action: np.ndarray
    active_zone: np.ndarray
    alive: np.ndarray
    reward: np.ndarray
    time: np.ndarray
    seeds: np.ndarray
    completed: np.ndarray

    @property
    def lengths(self) -> np.ndarray:
        return self.alive.sum(0)


def rollout(scenario, policy, seeds, max_cycles=None, backend=None, **overrides) -> Episodes:
    """One episode per seed of ``policy`` on ``scenario`` (see the module docstring)."""
    seeds = np.asarray(list(seeds), dtype=np.int64)
    if seeds.size == 0 or np.any(np.diff(seeds) != 1):
        raise ValueError(f"seeds: expected consecutive integers, got {seeds.tolist()[:5]}...")
    sc = load_scenario(scenario, **overrides)
    B = len(seeds)
    env = BatchedFormationEnv(sc, B, max_cycles=max_cycles, backend=backend)
    if hasattr(policy, "bind"):  # a privileged policy (the oracle) reads this env's privileged()
        policy.bind(env)
    obs, _ = env.reset(seed=int(seeds[0]))
    policy.reset(B)
    T = env.max_cycles
    N = env.num_robots
    d, gap0 = sc.model.d, 2.0 * sc.model.body_radius
    rec = dict(formation_error=np.full((T, B), np.nan), tracking_error=np.full((T, B, N), np.nan),
               min_separation=np.full((T, B), np.nan), body_gap=np.full((T, B), np.nan),
               collision=np.zeros((T, B), bool), action=np.full((T, B, N, 2), np.nan),
               active_zone=np.full((T, B), -1), alive=np.zeros((T, B), bool),
               reward=np.full((T, B, N), np.nan))
    running = np.ones(B, bool)
    completed = np.zeros(B, bool)
    steps = 0
    for t in range(T):
        act = np.clip(np.asarray(policy.act(obs), dtype=np.float32), -1.0, 1.0)
        obs, rew, term, trunc, info = env.step(act)
        rec["alive"][t] = running
        rec["formation_error"][t] = info["formation_error"]
        rec["tracking_error"][t] = info["tracking_error"]
        rec["min_separation"][t] = info["min_separation"]
        gaps = metrics.pairwise_distances(metrics.axle_midpoints(info["pose"], d)) - gap0
        rec["body_gap"][t] = gaps.min(-1) if gaps.shape[-1] else np.inf
        rec["collision"][t] = info["collision"]
        rec["action"][t] = act
        rec["active_zone"][t] = info["active_zone"]
        rec["reward"][t] = rew
        done = term | trunc
        completed |= running & term & ~np.asarray(info["collision"], bool)
        if done.any():
            policy.reset_envs(np.flatnonzero(done))
        running &= ~done
        steps = t + 1
        if not running.any():
            break
    out = {k: v[:steps] for k, v in rec.items()}
    return Episodes(**out, time=np.arange(1, steps + 1) * sc.dt, seeds=seeds,
                    completed=completed)


def episode_figures(ep: Episodes, **kwargs) -> dict:
    """:func:`formation_env.analysis.metrics.separated_metrics` of a rollout, arrays ``(B,)``."""
    return metrics.separated_metrics(ep.time, ep.alive, ep.active_zone, ep.formation_error,
                                     ep.tracking_error, ep.body_gap, ep.min_separation,
                                     ep.collision, ep.action, ep.completed, **kwargs)
