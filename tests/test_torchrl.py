"""TorchRL takes the env as it is: ``PettingZooWrapper`` and ``check_env_specs`` on every
built-in scenario with the default infos, and a whole episode through both switches and past
the end (torchrl is in the ``dev`` and ``torchrl`` extras; skipped where it is not installed;
also run in the BenchMARL venv's torchrl 0.11, .ci/benchmarl.sh)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

torchrl = pytest.importorskip("torchrl")

import torch  # noqa: E402
from episodes import STEPS, check_torchrl_episode, reference_episode, torchrl_episode  # noqa: E402
from torchrl.envs import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

import formation_env  # noqa: E402

warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")


def _wrapped(scenario, **kwargs):
    return PettingZooWrapper(formation_env.parallel_env(scenario, **kwargs), return_state=True)


@pytest.mark.parametrize("scenario", formation_env.builtin_scenarios())
def test_pettingzoo_wrapper_and_check_env_specs(scenario):
    env = _wrapped(scenario, max_cycles=20, terminate_on_collision=False)
    check_env_specs(env, seed=0)
    n = formation_env.load_scenario(scenario).num_robots
    td = env.rollout(30, break_when_any_done=True)
    assert td.batch_size == (20,)  # truncated at max_cycles
    assert td["robot", "observation"].shape[:2] == (20, n)
    leader = td["next", "robot", "info", "leader"]  # TorchRL stores it as float
    assert set(leader.unique().tolist()) <= set(range(n))
    assert td["next", "state"].shape[-1] == env.observation_spec["state"].shape[-1]
    assert bool(td["next", "truncated"][-1]) and not td["next", "truncated"][:-1].any()


def test_whole_episode_with_the_default_infos():
    """Both switches, the end and the reset after it, with ``parallel_env("paper")`` as it is
    (before infos were numeric by default, this failed: ``new(): invalid data type 'str'``)."""
    ref = reference_episode()
    td = torchrl_episode(_wrapped("paper"), STEPS + 5)
    assert td.batch_size == (STEPS + 5,)
    check_torchrl_episode(td, ref)


def test_numeric_infos_encode_the_full_ones():
    """Same episode, both modes: indices for names, a count for the event list, all else
    equal."""
    full, num = formation_env.parallel_env("paper", info_mode="full"), formation_env.parallel_env(
        "paper")  # the default: numeric
    policy = formation_env.ReferencePolicy(full)
    obs, fi = full.reset(seed=3)
    _, ni = num.reset(seed=3)
    zones = [z.name for z in full.unwrapped.scenario.zones]
    switches = 0
    while full.agents:
        act = policy(obs)
        obs, _, _, _, fi = full.step(act)
        _, _, _, _, ni = num.step(act)
        f, n = fi["robot_1"], ni["robot_1"]
        assert set(f) == set(n)
        assert n["leader"] == full.possible_agents.index(f["leader"])
        assert n["zone"] == (-1 if f["zone"] is None else zones.index(f["zone"]))
        assert n["active_zone"] == (-1 if f["active_zone"] is None
                                    else zones.index(f["active_zone"]))
        assert n["switch_events"] == len(f["switch_events"])
        switches += n["switch_events"]
        for k in ("pose", "velocity", "min_separation", "collision", "tracking_error",
                  "formation_error", "task_led"):
            assert n[k] == f[k], k
        assert all(isinstance(v, (int, float, bool, tuple)) for v in n.values())
        assert num.unwrapped.info_names(n) == {k: f[k] for k in ("zone", "active_zone",
                                                                 "leader")}
        assert full.unwrapped.info_names(f) == num.unwrapped.info_names(n)
    assert switches == 2  # A -> B -> C


def test_info_mode_is_checked():
    with pytest.raises(ValueError, match="info_mode: expected one of"):
        formation_env.parallel_env("paper", info_mode="strings")


def test_torchrl_policy_actions_step_the_env():
    """Random actions from the TorchRL spec drive the env and come back as finite rewards."""
    env = _wrapped("paper_disturbed", max_cycles=10)
    td = env.rollout(10, policy=None)  # random actions drawn from the action spec
    reward = td["next", "robot", "reward"]
    assert reward.shape == (10, 3, 1) and torch.isfinite(reward).all()
    assert np.all(np.abs(td["robot", "action"].numpy()) <= 1.0)
