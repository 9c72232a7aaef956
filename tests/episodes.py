"""The whole-episode reference every client's test compares with: the paper's controller on the
paper scenario from ``reset(seed=0)``, through both leader switches (A -> B at step 241,
B -> C at step 560) to the path's end (termination at step 800), on the plain ParallelEnv
with its default (numeric) infos.  Imported by the client tests (tests/test_torchrl.py,
test_agilerl.py, test_tianshou.py, test_benchmarl.py, test_rllib.py), each in its own venv."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import formation_env

SCENARIO, SEED = "paper", 0
SWITCH_STEPS = (241, 560)  # 1-based steps whose infos report a switch
LEADERS = (0, 1, 2)  # robot indices leading zones A, B, C
STEPS = 800


@dataclass
class Episode:
    rewards: np.ndarray  # (steps, N)
    leader: np.ndarray  # (steps,) robot_0's info after each step
    zone: np.ndarray  # (steps,)
    switch_events: np.ndarray  # (steps,)
    first_obs: np.ndarray  # (N, obs_dim), after reset(seed)


REVERSE = np.array([-1.0, -1.0], np.float32)  # full reverse: the formation backs out of zone A
#                                             (zone -1 from about step 30: infos diverge)


def controller():
    """The paper's controller as a function of the ``(N, obs_dim)`` observations (stateless)."""
    return formation_env.ReferencePolicy(formation_env.parallel_env(SCENARIO)).act


def reference_episode() -> Episode:
    env = formation_env.parallel_env(SCENARIO)
    act = controller()
    names = env.possible_agents
    obs, _ = env.reset(seed=SEED)
    first = np.stack([obs[a] for a in names])
    rows = []
    while env.agents:
        actions = act(np.stack([obs[a] for a in names]))
        obs, rew, _, _, infos = env.step(dict(zip(names, actions, strict=True)))
        i = infos[names[0]]
        rows.append(([rew[a] for a in names], i["leader"], i["zone"], i["switch_events"]))
    rewards, leader, zone, events = (np.array(c) for c in zip(*rows, strict=True))
    return Episode(rewards, leader, zone, events, first)


def check_infos(leader, zone, switch_events, steps=STEPS):
    """What every client must carry through: the leader per step, the zone per step (A, B, C:
    the paper's zones touch) and the switch counts, at the two switch steps only, over the
    first ``steps`` steps (a client that resets inside ``step`` reports the new episode's infos
    at the last one)."""
    leader, zone, events = (np.asarray(x).astype(int).ravel() for x in (leader, zone,
                                                                       switch_events))
    assert len(leader) == len(zone) == len(events) == steps
    assert [int(k) + 1 for k in np.flatnonzero(events)] == list(SWITCH_STEPS)
    runs = [int(a) for k, a in enumerate(leader) if k == 0 or a != leader[k - 1]]
    assert runs == list(LEADERS)
    assert [int(z) for k, z in enumerate(zone) if k == 0 or z != zone[k - 1]] == [0, 1, 2]


def torchrl_episode(env, steps):
    """``env.rollout`` of the paper's controller for ``steps`` steps, resetting at the end."""
    import torch

    act = controller()

    def policy(td):
        obs = td["robot", "observation"].numpy()
        return td.set(("robot", "action"), torch.as_tensor(act(obs)))

    env.set_seed(0)
    return env.rollout(steps, policy=policy, break_when_any_done=False)


def check_torchrl_episode(td, ref):
    """The first STEPS steps are the reference episode; the next one starts a new episode."""
    info = td["next", "robot", "info"]
    check_infos(info["leader"][:STEPS, 0], info["zone"][:STEPS, 0],
                info["switch_events"][:STEPS, 0])
    np.testing.assert_allclose(td["next", "robot", "reward"][:STEPS, :, 0].numpy(), ref.rewards,
                               rtol=1e-6)
    done = td["next", "done"].numpy().ravel()
    assert list(np.flatnonzero(done)) == [STEPS - 1]  # terminated at the path's end, once
    assert td["next", "terminated"][STEPS - 1].all()
    # after the end the rollout reset the env: the same start as reset(seed=0) (paper: no draws)
    np.testing.assert_allclose(td["robot", "observation"][STEPS].numpy(), ref.first_obs)
