"""Seeds, options and actions of every VecEnv are checked as :mod:`formation_env.checks` does,
before anything is kept (issue 27, 7): ``LeaderSelectVecEnv(...).sb3().seed(-1)`` was kept and
``reset()`` then raised gymnasium.error.Error with the env stuck; ``set_options("x")`` raised
IndexError (``1``: TypeError) at the next reset with the bad options still set; ``seed(1.5)``
became 1, ``seed("7")`` 7; leader actions ``2+0j``, ``True`` and shape ``(3, 1)`` were
accepted and a wrong length gave "cannot reshape array"."""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import formation_env  # noqa: E402
from formation_env.wrappers import LeaderSelectVecEnv, ResidualWrapper  # noqa: E402

BAD_SEEDS = [-1, 1.5, "0", "7", math.nan, True, [1]]


@pytest.fixture
def leader_vec():
    return LeaderSelectVecEnv("paper", 3).sb3()


@pytest.fixture
def slots():
    return formation_env.make_sb3_vec_env("paper", num_envs=2, seed=0)


@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
def test_vec_env_seeds_are_checked_when_given(leader_vec, slots, seed):
    for venv in (leader_vec, slots, ResidualWrapper(slots)):
        with pytest.raises(ValueError, match="seed: expected None or a non-negative integer"):
            venv.seed(seed)
        venv.reset()  # not stuck: the refused seed was not kept


def test_a_refused_seed_keeps_the_one_set_before(slots):
    slots.seed(5)
    with pytest.raises(ValueError):
        slots.seed(1.5)
    first = slots.reset()
    other = formation_env.make_sb3_vec_env("paper", num_envs=2, seed=5)
    assert np.array_equal(first, other.reset())


@pytest.mark.parametrize("options, fragment", [
    ("x", "options: expected None, a dict for every slot or a list of 6 dicts, got str"),
    (1, "got int"),
    ([{}] * 5, "expected 6 dicts"),
    ([1] * 6, r"options\[0\]: expected a dict or None, got int"),
    ({"robot_order": [0, 1, 2]}, "'robot_order' is not supported"),
    ({"poses": [[0, 0]]}, r"options\['poses'\]: expected shape"),
    ([{"poses": np.zeros((3, 3))}] + [{}] * 5, "must have the same reset options"),
])
def test_set_options_is_checked_when_given(slots, options, fragment):
    poses = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [6.0, 0.0, 0.0]])
    slots.set_options({"poses": poses})
    for venv in (slots, ResidualWrapper(slots)):
        with pytest.raises(ValueError, match=fragment):
            venv.set_options(options)
    obs = slots.reset()  # the options set before the refused calls are the ones used
    assert np.allclose(slots.batched.sim.state[0, :, :2], poses[:, :2])
    assert obs.shape[0] == 6


def test_leader_vec_env_takes_no_options(leader_vec):
    leader_vec.set_options(None)
    leader_vec.set_options({})
    for options in ({"poses": 1}, "x", [{"a": 1}] * 3):
        with pytest.raises(ValueError, match="takes no reset options"):
            leader_vec.set_options(options)


@pytest.mark.parametrize("actions", [[0, 1], [0, 1, 2, 0], [2 + 0j] * 3, [True] * 3,
                                     np.zeros((3, 1), dtype=int), ["1"] * 3, [0.5] * 3,
                                     [math.nan] * 3, [0, 1, 99]], ids=repr)
def test_leader_step_async_checks_the_actions(leader_vec, actions):
    leader_vec.reset()
    with pytest.raises(ValueError, match=r"actions: expected 3 robot indices 0..2 \(shape"):
        leader_vec.step_async(actions)
    leader_vec.step_async(np.array([0, 1, 2]))  # and the env goes on
    leader_vec.step_wait()
