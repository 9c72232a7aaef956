"""One validation module (formation_env/checks.py) behind every env and wrapper, and the
defects found in the architecture read (issue 12), each shown by a test that failed before."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import formation_env
from formation_env import checks
from formation_env.wrappers import CentralizedWrapper, ResidualWrapper

SCENARIO = "paper"


def _envs():
    """One of each env and wrapper that takes reset options, reset through its own API."""
    yield "parallel", lambda o: formation_env.parallel_env(SCENARIO).reset(seed=0, options=o)
    yield "aec", lambda o: formation_env.env(SCENARIO).reset(seed=0, options=o)
    yield "batched", lambda o: formation_env.BatchedFormationEnv(SCENARIO, 2).reset(seed=0,
                                                                                   options=o)

    def sb3(o):
        venv = formation_env.make_sb3_vec_env(SCENARIO, num_envs=2, seed=0)
        venv.set_options(o)
        return venv.reset()

    yield "sb3", sb3
    yield "residual", lambda o: ResidualWrapper(formation_env.parallel_env(SCENARIO)).reset(
        seed=0, options=o)
    yield "centralized", lambda o: CentralizedWrapper(SCENARIO).reset(seed=0, options=o)


ENVS = dict(_envs())


@pytest.mark.parametrize("name", list(ENVS))
def test_unknown_reset_option_warns_the_same_everywhere(name):
    with pytest.warns(UserWarning, match=r"reset options \['colour'\] are not used"):
        ENVS[name]({"colour": "red"})


@pytest.mark.parametrize("name", list(ENVS))
def test_bad_known_reset_option_raises_everywhere(name):
    with pytest.raises(ValueError, match=r"options\['poses'\]"):
        ENVS[name]({"poses": "north"})


@pytest.mark.parametrize("name", list(ENVS))
def test_no_warning_without_unknown_options(name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ENVS[name](None)
        ENVS[name]({"poses": None})


def test_an_option_the_env_does_not_support_is_refused_not_dropped():
    venv = formation_env.BatchedFormationEnv(SCENARIO, 2)
    with pytest.raises(ValueError, match=r"'scenario' is not supported by this env "
                                         r"\(supported: \['poses'\]\)"):
        venv.reset(options={"scenario": {"dt": 0.1}})


def test_checks_name_the_field():
    with pytest.raises(ValueError, match=r"seed: expected None or a non-negative integer"):
        checks.seed(True)
    with pytest.raises(ValueError, match=r"max_cycles: expected None or a positive integer"):
        checks.max_cycles(0)
    with pytest.raises(ValueError, match=r"num_envs: expected a positive integer"):
        checks.positive_int(2.0, "num_envs")
    assert checks.seed(np.int64(3)) == 3 and type(checks.seed(np.int64(3))) is int
    with pytest.raises(ValueError, match=r"options\['poses'\]\[1, 2\] \(env 1, robot_2\)"):
        poses = np.zeros((2, 3, 3))
        poses[1, 2, 0] = np.nan
        checks.poses(poses, 3, 2)
    np.testing.assert_array_equal(checks.poses(np.ones((3, 3)), 3, 2), np.ones((2, 3, 3)))
    with pytest.raises(ValueError, match=r"actions\['robot_1'\]: expected shape \(2,\)"):
        checks.agent_actions({"robot_0": [0, 0], "robot_1": [0, 0, 0]}, ["robot_0", "robot_1"])
    np.testing.assert_array_equal(
        checks.agent_actions({"robot_0": [5, -0.5], "robot_1": [True, -9]},
                             ["robot_0", "robot_1"]), [[1.0, -0.5], [1.0, -1.0]])


# --- the SB3 VecEnv -------------------------------------------------------------------------------

def test_sb3_vec_env_uses_every_environments_options():
    """It used to take slot 0's options for every environment."""
    B, N = 2, 3
    venv = formation_env.make_sb3_vec_env(SCENARIO, num_envs=B, seed=0)
    start = formation_env.parallel_env(SCENARIO).reset(seed=0)[1]
    base = np.array([start[f"robot_{i}"]["pose"] for i in range(N)])
    moved = base + [0.0, 0.3, 0.0]
    venv.set_options([{"poses": base}] * N + [{"poses": moved}] * N)
    venv.reset()
    pose = venv.batched.sim.state[..., :3]
    np.testing.assert_allclose(pose[0], base, atol=1e-12)
    np.testing.assert_allclose(pose[1], moved, atol=1e-12)


def test_sb3_vec_env_refuses_different_options_for_robots_of_one_environment():
    venv = formation_env.make_sb3_vec_env(SCENARIO, num_envs=2, seed=0)
    with pytest.raises(ValueError, match=r"slots 0 and 1 are robots of environment 0"):
        venv.set_options([{}, {"poses": np.zeros((3, 3))}] + [{}] * 4)  # refused when given
    venv.reset()


def test_sb3_vec_env_num_envs_is_not_ambiguous():
    """``venv.num_envs`` counts slots; ``get_attr("num_envs")`` returned B, silently."""
    venv = formation_env.make_sb3_vec_env(SCENARIO, num_envs=2, seed=0)
    assert venv.num_envs == 6 and venv.batched.num_envs == 2
    with pytest.raises(ValueError, match=r"num_envs: ambiguous for a slot; this VecEnv has 6 "
                                         r"slots .* over 2 environments"):
        venv.get_attr("num_envs")


# --- wrappers -------------------------------------------------------------------------------------

def test_residual_wrapper_is_an_instance_of_what_it_returns():
    env = ResidualWrapper(formation_env.parallel_env(SCENARIO))
    venv = ResidualWrapper(formation_env.make_sb3_vec_env(SCENARIO, num_envs=2, seed=0))
    assert isinstance(env, ResidualWrapper) and isinstance(venv, ResidualWrapper)
    assert not isinstance(formation_env.parallel_env(SCENARIO), ResidualWrapper)


def test_centralized_wrapper_refuses_an_array_of_the_right_size_but_wrong_shape():
    w = CentralizedWrapper(SCENARIO, max_cycles=3)
    w.reset(seed=0)
    with pytest.raises(ValueError, match=r"action: expected shape \(6,\)"):
        w.step(np.zeros((3, 2)))


@pytest.mark.parametrize("mode", ["mean", "sum"])
def test_centralized_reward_is_the_mean_or_the_sum_of_the_agents(mode):
    w = CentralizedWrapper(SCENARIO, reward=mode, max_cycles=5)
    env = formation_env.parallel_env(SCENARIO, max_cycles=5)
    obs, _ = w.reset(seed=0)
    env.reset(seed=0)
    action = np.tile([0.3, -0.1], 3).astype(np.float32)
    for _ in range(3):
        _, reward, *_ = w.step(action)
        _, rewards, *_ = env.step({a: action[:2] for a in env.possible_agents})
        values = np.array(list(rewards.values()))
        assert reward == (values.mean() if mode == "mean" else values.sum())
        assert values.sum() != values.mean()  # non-zero: mean and sum are told apart


def test_help_of_the_aec_factory_shows_the_env_page():
    doc = formation_env.envs.parallel.__doc__
    for section in ("Observation space", "Action space", "Rewards", "Episode end", "Arguments",
                    "Version history"):
        assert section in doc, section


def test_training_residual_follows_the_train_overrides():
    """The residual's reference controller was built from the plain scenario, so an override of
    ``dt`` or the gains reached the env but not the controller."""
    pytest.importorskip("stable_baselines3")
    from training import train_residual

    overrides = '{"dt": 0.08, "control": {"repulsion_gain": 3.0}}'
    args = train_residual.Args(num_envs=2, train_overrides=overrides)
    venv = train_residual.make_vec_env(args, seed=0)
    core = venv.core
    assert core.dt == 0.08 and core.params["gains"].repulsion_gain == 3.0
    assert core.scenario.dt == venv.venv.get_attr("scenario", [0])[0].dt
