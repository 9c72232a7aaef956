"""Tianshou (2.1) takes the env through its own PettingZoo wrapper, ``tianshou.env.PettingZooEnv``
(an AEC env: ``formation_env.env``, or the ParallelEnv through PettingZoo's ``parallel_to_aec``),
with one policy per robot under ``MultiAgentPolicy``; its ``Collector`` fills a replay buffer.

Runs in the BenchMARL venv (.ci/benchmarl.sh installs tianshou there); skipped where Tianshou is
not installed, except the check that the README's compatibility table cites files that exist."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from episodes import SCENARIO, check_infos, reference_episode
from episodes import STEPS as EPISODE_STEPS

import formation_env
from formation_env import extras
from formation_env.policies import ReferencePolicy

ROOT = Path(__file__).resolve().parents[1]
STEPS = 12  # env steps (max_cycles); the collector counts one transition per agent turn


def test_compatibility_table_cites_what_exists():
    """Every test file and CI script a row of the README's compatibility table is backed by
    exists, and the Tianshou row is there."""
    text = (ROOT / "README.md").read_text()
    table = text[text.index("| client | version | status |"):]
    table = table[:table.index("\n\n")]
    rows = [line for line in table.splitlines()[2:] if line.startswith("| ")]
    assert any(row.startswith("| Tianshou ") for row in rows)
    cited = set()
    for row in rows:
        cited |= set(re.findall(r"`((?:tests|\.ci)/[\w./]+)`", row.split(" | ")[-1]))
    assert {"tests/test_tianshou.py", ".ci/benchmarl.sh", "tests/test_benchmarl.py"} <= cited
    assert [c for c in sorted(cited) if not (ROOT / c).is_file()] == []


if extras.available("tianshou"):
    from pettingzoo.utils import parallel_to_aec
    from tianshou.algorithm.algorithm_base import Policy
    from tianshou.algorithm.multiagent.marl import MultiAgentPolicy
    from tianshou.data import Batch, Collector, VectorReplayBuffer
    from tianshou.env import DummyVectorEnv, PettingZooEnv
else:
    Policy = object
needs_tianshou = pytest.mark.skipif(not extras.available("tianshou"),
                                    reason="tianshou is not installed (.ci/benchmarl.sh)")


class ControllerPolicy(Policy):
    """One robot's Tianshou policy: the paper's controller on that robot's observation."""

    def __init__(self, env):
        super().__init__(action_space=env.action_space, observation_space=env.observation_space,
                         action_bound_method=None)
        self.controller = ReferencePolicy(env.env)

    def forward(self, batch, state=None, **kwargs):
        return Batch(act=self.controller.act(np.asarray(batch.obs)))


def _tianshou_episode(make_aec, buffer_size=1000):
    env = PettingZooEnv(make_aec())
    policy = MultiAgentPolicy({agent: ControllerPolicy(env) for agent in env.agents})
    venv = DummyVectorEnv([lambda: PettingZooEnv(make_aec())])
    collector = Collector(policy, venv, VectorReplayBuffer(buffer_size, 1))
    collector.reset()
    stats = collector.collect(n_episode=1)
    buffer = collector.buffer
    return env.agents, stats, buffer[np.arange(len(buffer))]


def _own_episode(scenario):
    """The same controller on our ParallelEnv, the plain loop: per-step reward rows."""
    env = formation_env.parallel_env(scenario, max_cycles=STEPS)
    policy = ReferencePolicy(env)
    obs, _ = env.reset()
    rewards = []
    while env.agents:
        obs, rew, *_ = env.step(policy(obs))
        rewards.append([rew[a] for a in env.possible_agents])
    return np.array(rewards)


@needs_tianshou
@pytest.mark.parametrize("kind", ["aec", "parallel_to_aec"])
def test_collector_rewards_are_the_envs_own(kind):
    scenario = "paper"
    make = {"aec": lambda: formation_env.env(scenario, max_cycles=STEPS),
            "parallel_to_aec": lambda: parallel_to_aec(
                formation_env.parallel_env(scenario, max_cycles=STEPS))}[kind]
    agents, stats, data = _tianshou_episode(make)
    n = len(agents)
    assert agents == ["robot_0", "robot_1", "robot_2"]
    # one transition per agent turn, one episode of STEPS cycles
    assert stats.n_collected_episodes == 1
    assert stats.n_collected_steps == len(data) == n * STEPS
    assert list(data.obs.agent_id) == agents * STEPS
    assert data.rew.shape == (n * STEPS, n)
    # PettingZoo's AEC convention: a cycle's rewards land at its last agent's turn, zero before
    own = _own_episode(scenario)
    assert own.shape == (STEPS, n)
    np.testing.assert_array_equal(data.rew[n - 1::n], own)
    assert not data.rew.reshape(STEPS, n, n)[:, :-1].any()
    assert data.rew.sum() == pytest.approx(own.sum())
    assert 0 < own.min() and own.max() <= 1  # reward v1: each step in [0, 1]
    # the episode ends on the time limit at the last turn, not before
    assert not data.terminated.any()
    assert list(np.nonzero(data.truncated)[0]) == [n * STEPS - 1]
    # the actions in the buffer are the controller's on each robot's observation
    env = formation_env.parallel_env(scenario, max_cycles=STEPS)
    first, _ = env.reset()
    np.testing.assert_array_equal(data.act[:n], ReferencePolicy(env).act(
        np.stack([first[a] for a in agents])))


@needs_tianshou
def test_ppo_per_robot_collects_and_updates():
    """Tianshou's PPO, one per robot under ``MultiAgentOnPolicyAlgorithm``, trained by its
    ``OnPolicyTrainer`` for two collection-and-update steps: every robot's actor changes."""
    import torch
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentOnPolicyAlgorithm
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.trainer import OnPolicyTrainerParams
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic

    torch.manual_seed(0)

    def make():
        return PettingZooEnv(formation_env.env("paper_disturbed", max_cycles=STEPS))

    env = make()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    def ppo():
        actor = ContinuousActorProbabilistic(
            preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[16]), action_shape=act_dim)
        critic = ContinuousCritic(preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[16]))
        policy = ProbabilisticActorPolicy(
            actor=actor, dist_fn=lambda loc_scale: torch.distributions.Independent(
                torch.distributions.Normal(*loc_scale), 1), action_space=env.action_space,
            observation_space=env.observation_space, action_scaling=False)
        return PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=1e-2))

    algorithm = MultiAgentOnPolicyAlgorithm(algorithms=[ppo() for _ in env.agents], env=env)
    before = {a: [p.detach().clone() for p in algorithm.get_algorithm(a).policy.parameters()]
              for a in env.agents}
    collector = Collector(algorithm, DummyVectorEnv([make]), VectorReplayBuffer(1000, 1))
    turns = len(env.agents) * STEPS  # one episode per collection step
    info = algorithm.run_training(OnPolicyTrainerParams(
        training_collector=collector, max_epochs=1, epoch_num_steps=2 * turns,
        collection_step_num_env_steps=turns, batch_size=12, update_step_num_repetitions=1,
        test_collector=None, verbose=False, show_progress=False,
        multi_agent_return_reduction=lambda r: r.mean(-1)))
    assert info.train_step == 2 * turns and info.update_step == 2
    for a in env.agents:
        after = list(algorithm.get_algorithm(a).policy.parameters())
        assert any(not torch.equal(x, y) for x, y in zip(after, before[a])), a
        assert all(torch.isfinite(x).all() for x in after), a


@needs_tianshou
def test_whole_episode_through_the_collector():
    """README's line, ``PettingZooEnv(formation_env.env("paper"))``, for a whole episode: both
    switches and the end, the infos in Tianshou's buffer (before infos were numeric by default,
    the first switch failed: ``setting an array element with a sequence``)."""
    ref = reference_episode()
    agents, stats, data = _tianshou_episode(lambda: formation_env.env(SCENARIO), 4000)
    n = len(agents)
    assert stats.n_collected_episodes == 1 and len(data) == n * EPISODE_STEPS
    np.testing.assert_array_equal(data.rew[n - 1::n], ref.rewards)
    assert list(np.nonzero(data.terminated)[0]) == [n * EPISODE_STEPS - 1]
    # each turn's info is the next robot's: the cycle's infos after its last robot acted
    info = data.info
    cycle = slice(n - 1, None, n)
    check_infos(info.leader[cycle], info.zone[cycle], info.switch_events[cycle])
    assert all(np.isfinite(np.asarray(info[k], float)).all() for k in info.get_keys())


@needs_tianshou
def test_ppo_collects_a_whole_episode_and_updates():
    """PPO per robot on the residual env (a small residual on the paper's controller, so the
    formation crosses both switches under an untrained policy), one whole episode per update:
    the buffer passes Tianshou's NaN check (names as ``None`` made it ``MalformedBufferError``)."""
    import torch
    from pettingzoo.utils import parallel_to_aec
    from tianshou.algorithm import PPO
    from tianshou.algorithm.modelfree.reinforce import ProbabilisticActorPolicy
    from tianshou.algorithm.multiagent.marl import MultiAgentOnPolicyAlgorithm
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.trainer import OnPolicyTrainerParams
    from tianshou.utils.net.common import Net
    from tianshou.utils.net.continuous import ContinuousActorProbabilistic, ContinuousCritic

    from formation_env.wrappers import ResidualWrapper

    torch.manual_seed(0)

    def make():
        return PettingZooEnv(parallel_to_aec(ResidualWrapper(
            formation_env.parallel_env(SCENARIO), scale=0.05)))

    env = make()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]

    def ppo():
        actor = ContinuousActorProbabilistic(
            preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[16]), action_shape=act_dim)
        critic = ContinuousCritic(preprocess_net=Net(state_shape=obs_dim, hidden_sizes=[16]))
        policy = ProbabilisticActorPolicy(
            actor=actor, dist_fn=lambda loc_scale: torch.distributions.Independent(
                torch.distributions.Normal(*loc_scale), 1), action_space=env.action_space,
            observation_space=env.observation_space, action_scaling=False)
        return PPO(policy=policy, critic=critic, optim=AdamOptimizerFactory(lr=1e-3))

    algorithm = MultiAgentOnPolicyAlgorithm(algorithms=[ppo() for _ in env.agents], env=env)
    buffer = VectorReplayBuffer(4000, 1)
    collector = Collector(algorithm, DummyVectorEnv([make]), buffer)
    turns = len(env.agents) * EPISODE_STEPS  # one whole episode per collection step
    info = algorithm.run_training(OnPolicyTrainerParams(
        training_collector=collector, max_epochs=1, epoch_num_steps=turns,
        collection_step_num_env_steps=turns, batch_size=turns, update_step_num_repetitions=1,
        test_collector=None, verbose=False, show_progress=False,
        multi_agent_return_reduction=lambda r: r.mean(-1)))
    assert info.train_step == turns and info.update_step == 1
    events = np.asarray(buffer.info.switch_events[:turns])
    assert int(events[len(env.agents) - 1::len(env.agents)].sum()) == 2  # A -> B -> C
    assert buffer.terminated[:turns].nonzero()[0].tolist() == [turns - 1]
