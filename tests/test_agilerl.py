"""AgileRL's AsyncPettingZooVecEnv runs the env as it is, a whole episode included (AgileRL pins
pettingzoo<1.27, a PettingZoo without a registry).  Runs in .venv-lowest (.ci/lowest.sh);
skipped elsewhere."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("agilerl")

from agilerl.vector.pz_async_vec_env import AsyncPettingZooVecEnv  # noqa: E402
from episodes import (  # noqa: E402
    REVERSE,
    SCENARIO,
    SEED,
    STEPS,
    check_infos,
    controller,
    reference_episode,
)

import formation_env  # noqa: E402

N_ENVS, MAX_CYCLES = 2, 12


def _make():
    return formation_env.parallel_env("paper_disturbed", max_cycles=MAX_CYCLES)


def test_async_vec_env_steps_and_autoresets():
    vec = AsyncPettingZooVecEnv([_make for _ in range(N_ENVS)])
    try:
        obs, _ = vec.reset(seed=7)
        agents = _make().possible_agents
        dim = _make().observation_space("robot_0").shape[0]
        assert sorted(obs) == agents and obs["robot_0"].shape == (N_ENVS, dim)
        # env b was reset with seed 7 + b: the same observations as a plain env
        for b in range(N_ENVS):
            plain, _ = _make().reset(seed=7 + b)
            for a in agents:
                np.testing.assert_array_equal(obs[a][b], plain[a])
        ends = 0
        for _ in range(MAX_CYCLES + 3):
            actions = {a: np.zeros((N_ENVS, 2), dtype=np.float32) for a in agents}
            obs, rewards, term, trunc, _ = vec.step(actions)
            assert rewards["robot_0"].shape == (N_ENVS,)
            assert np.isfinite(rewards["robot_0"]).all()
            ends += int(np.sum(np.asarray(trunc["robot_0"]) | np.asarray(term["robot_0"])))
        assert ends == N_ENVS  # each env truncated once at MAX_CYCLES, then reset by itself
    finally:
        vec.close()


def _make_paper(info_mode="numeric"):
    return lambda: formation_env.parallel_env(SCENARIO, info_mode=info_mode)


def agilerl_episode(info_mode="numeric", steps=STEPS + 3):
    """Two envs that diverge: env 0 backing out of every zone (zone -1 from about step 30), env 1
    under the paper's controller (both switches, the end at step 800 and AgileRL's own reset
    after it).  (AgileRL types an info's array by env 0's value: with names, ``None`` made it a
    float array that env 1's ``"A"`` could not enter.)"""
    act = controller()
    vec = AsyncPettingZooVecEnv([_make_paper(info_mode)] * 2)
    try:
        obs, _ = vec.reset(seed=SEED)
        agents = sorted(obs)
        rows = []
        for _ in range(steps):
            a1 = act(np.stack([obs[a][1] for a in agents]))
            actions = {a: np.stack([REVERSE, a1[i]]) for i, a in enumerate(agents)}
            obs, rewards, term, trunc, infos = vec.step(actions)
            rows.append(dict(reward=[rewards[a][1] for a in agents], obs=obs["robot_0"][1],
                             done=bool(term["robot_0"][1] or trunc["robot_0"][1]),
                             **{k: np.asarray(infos["robot_0"][k]).copy()
                                for k in ("leader", "zone", "switch_events")}))
        return rows
    finally:
        vec.close()


def test_whole_episode_of_diverging_envs_with_the_default_infos():
    """README's line, ``AsyncPettingZooVecEnv([lambda: parallel_env("paper")] * n)``, through
    both switches and the end, with its envs in different zones (before infos were numeric by
    default: ``could not convert string to float: 'A'``)."""
    ref = reference_episode()
    rows = agilerl_episode()
    first = rows[:STEPS]
    # AgileRL resets an env inside the step that ends it: that step's info is the new episode's
    check_infos([r["leader"][1] for r in first[:-1]], [r["zone"][1] for r in first[:-1]],
                [r["switch_events"][1] for r in first[:-1]], steps=STEPS - 1)
    assert (first[-1]["leader"][1], first[-1]["zone"][1]) == (0, 0)
    np.testing.assert_allclose([r["reward"] for r in first], ref.rewards, rtol=1e-6)
    assert [k for k, r in enumerate(rows) if r["done"]] == [STEPS - 1]
    np.testing.assert_array_equal(rows[STEPS - 1]["obs"], ref.first_obs[0])  # AgileRL's reset
    zone0 = [int(r["zone"][0]) for r in rows]
    assert zone0[0] == 0 and zone0[STEPS - 2] == -1  # env 0 left zone A: the zones differ
    assert all(r["zone"].dtype.kind == "i" and r["leader"].dtype.kind == "i" for r in rows)
