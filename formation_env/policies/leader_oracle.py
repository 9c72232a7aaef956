"""Lookahead oracles for leader choice: the headroom of the leader task.

At a decision of a single leader env (:class:`formation_env.envs.leader_choice.LeaderSelectVecEnv`
with ``num_envs=1``), every capable candidate is simulated on a copy of the env
(:meth:`LeaderSelectVecEnv.clone`) through the next ``horizon`` decisions, every capable
candidate again at each of them, and the first choice of the cheapest sequence is taken; the
cost is the task's score (:mod:`formation_env.analysis.leader_score`: each decision's censored
time to re-form, a collision costing the rest of the episode), ties broken by the larger
return, then the lower robot index.  The dynamics are deterministic given the env's state (its
generators are copied with it), so a copy's future is the env's own.

* ``horizon=1``: the greedy lookahead of issue 25, "each capable candidate simulated to the
  next decision, the best taken";
* ``horizon=None``: the whole episode, searched once at the first decision: the best sequence
  of capable leaders for the mission, so on its mission score it is never worse than any rule
  that picks capable robots (the rules are among the sequences searched;
  ``tests/test_leader_oracle.py``).  With ``C`` capable robots per zone and ``S`` decisions it
  drives ``C + C^2 + ... + C^S`` segments (at most 39 for the ``generated`` family's 3
  decisions of at most 3 candidates).
"""

from __future__ import annotations

import numpy as np

from formation_env.analysis.leader_score import switch_cost


def _step_record(env, action, decision_time, episode_end):
    """Step the single env ``env`` with ``action``: the record ``(cost, step results)``."""
    obs, reward, term, trunc, infos = env.step(np.array([action]))
    settle = float(infos["settle_time"][0])
    cost = switch_cost(settle, int(infos["segment_steps"][0]) * env.dt,
                       bool(infos["collision"][0]), episode_end - decision_time)
    step = dict(action=int(action), decision_time=decision_time, reward=float(reward[0]),
                terminated=bool(term[0]), truncated=bool(trunc[0]), settle_time=settle,
                segment_steps=int(infos["segment_steps"][0]),
                segment_formation_error=float(infos["segment_formation_error"][0]),
                collision=bool(infos["collision"][0]), cost=cost)
    return step, obs, infos


def search(env, infos, horizon=None):
    """The cheapest sequence of capable leaders from the pending decision of the single env
    ``env`` (its latest ``infos``) over the next ``horizon`` decisions (None: to the episode's
    end).  Returns ``(cost, return, steps, env_after_first, obs_after_first,
    infos_after_first)``: ``steps`` the records of the sequence's decisions, and the copy of
    ``env`` after the first one (with its observation and infos), which continues the episode.
    ``env`` itself is left as it is."""
    if env.num_envs != 1:
        raise ValueError(f"env: the oracle searches a single env (num_envs=1), got "
                         f"{env.num_envs}")
    capable = np.flatnonzero(infos["capable"][0])
    if not len(capable):
        raise ValueError("env: no decision is pending (the episode has ended)")
    episode_end = env.max_cycles * env.dt
    decision_time = float(infos["time"][0])
    best = None
    for a in capable:
        child = env.clone()
        step, obs, after = _step_record(child, a, decision_time, episode_end)
        cost, ret, steps = step["cost"], step["reward"], [step]
        if not (step["terminated"] or step["truncated"]) and (horizon is None or horizon > 1):
            sub = search(child, after, None if horizon is None else horizon - 1)
            cost, ret, steps = cost + sub[0], ret + sub[1], steps + sub[2]
        # cheaper first, then the larger return; the first robot on a full tie
        if best is None or (cost, -ret) < (best[0], -best[1]):
            best = (cost, ret, steps, child, obs, after)
    return best


def play(env, infos, horizon=None):
    """The oracle's whole episode from the pending decision of the single env ``env``: the
    records of its decisions (``search``'s ``steps``).  ``env`` is left as it is."""
    records = []
    while True:
        cost, ret, steps, child, _, after = search(env, infos, horizon)
        if horizon is None:  # the whole episode was searched: its best sequence is the play
            return records + steps
        records.append(steps[0])
        if steps[0]["terminated"] or steps[0]["truncated"]:
            return records
        env, infos = child, after
