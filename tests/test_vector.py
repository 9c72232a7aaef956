"""The batched envs: the raw array API against B ParallelEnvs, and the SB3 VecEnv of robot slots."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import formation_env
from formation_env.envs.batched import BatchedFormationEnv

ROOT = Path(__file__).resolve().parents[1]


def stack(d, names):
    return np.stack([d[a] for a in names])


def compare_with_parallel_envs(scenario, num_envs, steps, seed, action_scale=1.1, **kwargs):
    """Step a batch and ``num_envs`` ParallelEnvs with the same random actions (some out of
    range, so clipping is exercised); every output must be equal bit for bit.  ParallelEnvs are
    reset without a seed when their episode ends, which is what the batch's autoreset does."""
    venv = BatchedFormationEnv(scenario, num_envs, **kwargs)
    envs = [formation_env.parallel_env(scenario, **kwargs) for _ in range(num_envs)]
    names = envs[0].possible_agents
    obs, infos = venv.reset(seed=seed)
    for b, e in enumerate(envs):
        o, inf = e.reset(seed=seed + b)
        assert np.array_equal(obs[b], stack(o, names))
        assert infos["min_separation"][b] == inf[names[0]]["min_separation"]
    rng = np.random.default_rng(seed)
    ends = {"terminated": 0, "truncated": 0}
    for t in range(steps):
        act = rng.uniform(-action_scale, action_scale, (num_envs, venv.num_robots, 2))
        act = act.astype(np.float32)
        obs, rewards, terminated, truncated, infos = venv.step(act)
        assert obs.dtype == np.float32 and rewards.shape == (num_envs, venv.num_robots)
        np.testing.assert_array_equal(infos["_final_obs"], terminated | truncated)
        for b, e in enumerate(envs):
            o, r, te, tr, inf = e.step({a: act[b, i] for i, a in enumerate(names)})
            first = inf[names[0]]
            if infos["_final_obs"][b]:
                assert np.array_equal(infos["final_obs"][b], stack(o, names)), (t, b)
            else:
                assert infos["final_obs"][b] is None, (t, b)
            assert np.array_equal(rewards[b], [r[a] for a in names]), (t, b)
            assert (terminated[b], truncated[b]) == (te[names[0]], tr[names[0]]), (t, b)
            assert np.array_equal(infos["pose"][b], [inf[a]["pose"] for a in names])
            assert infos["min_separation"][b] == first["min_separation"]
            assert infos["formation_error"][b] == first["formation_error"]
            assert infos["leader"][b] == first["leader"]  # indices in both (numeric infos)
            if te[names[0]] or tr[names[0]]:
                ends["terminated" if te[names[0]] else "truncated"] += 1
                o, _ = e.reset()
                assert np.array_equal(obs[b], stack(o, names)), ("autoreset", t, b)
            else:
                assert np.array_equal(obs[b], stack(o, names)), (t, b)
    return ends


def test_batched_equals_parallel_envs_bit_for_bit_over_500_steps():
    ends = compare_with_parallel_envs("paper", 4, 500, seed=3)
    assert ends["terminated"] >= 4  # random torques collide: resets happened in between


def test_batched_equals_parallel_envs_with_truncations():
    ends = compare_with_parallel_envs("paper", 3, 120, seed=11, action_scale=0.3, max_cycles=25)
    assert ends["truncated"] >= 6


@pytest.mark.parametrize("scenario", ["six_robots", "paper_disturbed"])
def test_batched_equals_parallel_envs_other_scenarios(scenario):
    ends = compare_with_parallel_envs(scenario, 3, 150, seed=5, max_cycles=60)
    assert sum(ends.values()) >= 3


def test_batch_size_does_not_change_an_environment():
    """Env b of a batch of 5 equals env 0 of a batch of 1 reset with seed + b, bit for bit."""
    big = BatchedFormationEnv("paper_disturbed", 5)
    small = BatchedFormationEnv("paper_disturbed", 1)
    obs_big, _ = big.reset(seed=7)
    obs_small, _ = small.reset(seed=7 + 3)
    assert np.array_equal(obs_big[3], obs_small[0])
    rng = np.random.default_rng(0)
    for _ in range(200):
        act = rng.uniform(-1, 1, (5, 3, 2))
        obs_big, r_big, *_ = big.step(act)
        obs_small, r_small, *_ = small.step(act[3:4])
        assert np.array_equal(obs_big[3], obs_small[0]) and np.array_equal(r_big[3], r_small[0])


def test_seeds_matter_and_reset_is_reproducible():
    venv = BatchedFormationEnv("paper_disturbed", 2)
    first, _ = venv.reset(seed=1)
    rollout = [venv.step(np.zeros((2, 3, 2)))[0] for _ in range(5)]
    again, _ = venv.reset(seed=1)
    assert np.array_equal(first, again)
    assert all(np.array_equal(a, venv.step(np.zeros((2, 3, 2)))[0]) for a in rollout)
    venv.reset(seed=2)  # env 0 now has seed 2, as env 1 had before
    assert np.array_equal(venv.step(np.zeros((2, 3, 2)))[0][0], rollout[0][1])


def test_action_fn_with_zero_residual_reproduces_the_reference_policy():
    ref = formation_env.ReferencePolicy("paper")
    plain = BatchedFormationEnv("paper", 3)
    hooked = BatchedFormationEnv("paper", 3, action_fn=lambda obs, a: ref.act(obs) + 0.3 * a)
    obs, _ = plain.reset(seed=0)
    hooked.reset(seed=0)
    for _ in range(300):
        obs, r1, te, tr, _ = plain.step(ref.act(obs))
        obs2, r2, *_ = hooked.step(np.zeros((3, 3, 2)))
        assert np.array_equal(obs, obs2) and np.array_equal(r1, r2)
    assert not te.any() and not tr.any()  # the reference controller keeps them apart
    # and a residual changes the actions (within the clip)
    obs3, *_ = hooked.step(np.ones((3, 3, 2)))
    assert not np.array_equal(obs3, plain.step(ref.act(obs))[0])


def test_bad_actions_and_arguments_raise_value_errors_naming_the_problem():
    venv = BatchedFormationEnv("paper", 2)
    with pytest.raises(ValueError, match="reset"):
        venv.step(np.zeros((2, 3, 2)))
    venv.reset(seed=0)
    bad = np.zeros((2, 3, 2))
    bad[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"env 1, robot_2"):
        venv.step(bad)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="num_envs"):
        BatchedFormationEnv("paper", 0)
    with pytest.raises(ValueError, match="max_cycles"):
        BatchedFormationEnv("paper", 2, max_cycles=0)
    with pytest.raises(ValueError, match="poses"):
        venv.reset(options={"poses": np.zeros((2, 3))})
    # one rule for every env (formation_env/checks.py): an option another env supports but this
    # one does not is refused; an unknown one is ignored with a warning, as the ParallelEnv does
    with pytest.raises(ValueError, match=r"'scenario' is not supported by this env"):
        venv.reset(options={"scenario": {"dt": 0.1}})
    with pytest.warns(UserWarning, match=r"\['speed'\] are not used"):
        venv.reset(options={"speed": 1})


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_non_finite_action_raises_before_the_step_naming_its_source(backend):
    """The compiled step tests the actions it is given are finite (numba backend) before it
    changes anything: a NaN from ``action_fn`` raises naming ``action_fn(obs, a)`` and the env
    and robot, as the numpy path does, and the batch is left as it was; a NaN in the actions
    themselves is refused before ``action_fn`` sees them."""
    if backend == "numba":
        pytest.importorskip("numba")
    seen = []

    def residual(obs, a):
        seen.append(a.copy())
        out = a.copy()
        out[2, 1, 1] = np.inf if len(seen) == 2 else out[2, 1, 1]
        return out

    venv = BatchedFormationEnv("paper", 400, action_fn=residual, backend=backend)
    assert venv._fused == (backend == "numba")
    venv.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (400, 3, 2))
    venv.step(actions)
    before = [a.copy() for a in (venv.sim.state, venv.sim.time, venv.sim.steps, venv.sim.leader)]
    with pytest.raises(ValueError, match=r"action_fn\(obs, a\)\[2, 1\] \(env 2, robot_1\): "
                                         r"expected finite numbers, got \[.*, inf\]"):
        venv.step(actions)
    for was, now in zip(before, (venv.sim.state, venv.sim.time, venv.sim.steps, venv.sim.leader)):
        assert np.array_equal(was, now)
    bad = actions.copy()
    bad[399, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"^actions\[399, 0\] \(env 399, robot_0\)"):
        venv.step(bad)
    assert len(seen) == 2  # the NaN never reached action_fn
    venv.step(actions)  # and the env steps on
    assert len(seen) == 3 and not np.array_equal(venv.sim.time, before[1])


def test_reset_poses_option():
    venv = BatchedFormationEnv("paper", 2)
    poses = np.array([[0.0, 0.0, 0.1], [0.0, 3.0, 0.2], [0.0, -3.0, -0.3]])
    _, infos = venv.reset(seed=0, options={"poses": poses})
    np.testing.assert_allclose(infos["pose"], np.broadcast_to(poses, (2, 3, 3)))
    env = formation_env.parallel_env("paper")
    o, _ = env.reset(seed=1, options={"poses": poses})
    venv.reset(seed=0, options={"poses": poses})
    assert np.array_equal(venv.step(np.zeros((2, 3, 2)))[0][1],
                          stack(env.step({a: np.zeros(2) for a in env.possible_agents})[0],
                                env.possible_agents))


def test_sb3_is_imported_only_for_the_vec_env():
    code = ("import sys, formation_env; formation_env.BatchedFormationEnv('paper', 2); "
            "print('stable_baselines3' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


# --- the SB3 VecEnv -----------------------------------------------------------------------------

sb3 = pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, VecNormalize  # noqa: E402
from stable_baselines3.common.vec_env.util import obs_space_info  # noqa: E402


def test_vec_env_api_and_spaces():
    venv = formation_env.make_sb3_vec_env("paper", num_envs=4, seed=0)
    assert isinstance(venv, VecEnv)
    assert venv.num_envs == 12  # 4 environments x 3 robots
    keys, shapes, dtypes = obs_space_info(venv.observation_space)
    assert keys == [None] and shapes[None] == (23,) and dtypes[None] == np.float32
    assert venv.action_space.shape == (2,)
    obs = venv.reset()
    assert obs.shape == (12, 23) and obs.dtype == np.float32
    assert venv.observation_space.contains(obs[5])
    assert len(venv.reset_infos) == 12
    venv.step_async(np.zeros((12, 2), np.float32))
    obs, rewards, dones, infos = venv.step_wait()
    assert obs.shape == (12, 23) and rewards.shape == (12,) and rewards.dtype == np.float32
    assert dones.shape == (12,) and dones.dtype == bool and len(infos) == 12
    # slot b * N + i is robot i of environment b
    batched = formation_env.BatchedFormationEnv("paper", 4)
    o, _ = batched.reset(seed=0)
    o, r, *_ = batched.step(np.zeros((4, 3, 2)))
    assert np.array_equal(obs, o.reshape(12, 23))
    assert np.array_equal(rewards, r.reshape(-1).astype(np.float32))
    # attributes, methods and wrappers, per requested slot
    assert venv.get_attr("max_cycles") == [venv.batched.max_cycles] * 12
    assert venv.get_attr("num_robots", [0, 5]) == [3, 3]
    assert venv.has_attr("scenario") and not venv.has_attr("no_such_attribute")
    with pytest.raises(AttributeError):
        venv.get_attr("no_such_attribute")
    venv.set_attr("max_cycles", 7)
    assert venv.batched.max_cycles == 7
    assert venv.env_method("close", indices=[1, 2]) == [None, None]
    assert venv.env_is_wrapped(VecMonitor) == [False] * 12
    assert venv.get_attr("render_mode") == [None] * 12 and venv.render_mode is None
    venv.close()


def test_time_limit_ends_set_truncated_and_collisions_do_not():
    venv = formation_env.make_sb3_vec_env("paper", num_envs=2, seed=0, max_cycles=5)
    venv.reset()
    for k in range(5):
        obs, _, dones, infos = venv.step(np.zeros((6, 2), np.float32))
        assert dones.all() == (k == 4)
    for i in range(6):
        assert infos[i]["TimeLimit.truncated"] is True
        assert infos[i]["terminal_observation"].shape == (23,)
    assert not np.array_equal(infos[0]["terminal_observation"], obs[0])  # obs is the reset one
    # a body collision is a real end: TimeLimit.truncated False
    touching = [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [-6.0, 4.0, 0.0]]
    venv.set_options({"poses": touching})
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((6, 2), np.float32))
    assert dones.all() and all(info["TimeLimit.truncated"] is False for info in infos)


def test_seed_then_reset_is_reproducible():
    venv = formation_env.make_sb3_vec_env("paper_disturbed", num_envs=3, seed=None)
    rng = np.random.default_rng(0)  # the same actions for every environment
    actions = np.tile(rng.uniform(-1, 1, (20, 1, 3, 2)), (1, 3, 1, 1)).reshape(20, 9, 2)

    def rollout(seed):
        seeds = venv.seed(seed)
        out = [venv.reset()]
        for a in actions:
            out.append(venv.step(a)[0])
        return seeds, np.stack(out)

    seeds, first = rollout(42)
    assert seeds == [42, 42, 42, 43, 43, 43, 44, 44, 44]  # env b's slots share seed 42 + b
    _, again = rollout(42)
    _, other = rollout(43)
    assert np.array_equal(first, again)
    assert not np.array_equal(first, other)
    assert np.array_equal(first[:, 3:6], other[:, 0:3])  # env 1 of seed 42 is env 0 of seed 43
    # make_sb3_vec_env(seed=s) seeds the first reset like the batched env's reset(seed=s)
    batched = formation_env.BatchedFormationEnv("paper_disturbed", 3)
    o, _ = batched.reset(seed=5)
    assert np.array_equal(formation_env.make_sb3_vec_env("paper_disturbed", 3, seed=5).reset(),
                          o.reshape(9, -1))


def test_vec_monitor_reports_episodes():
    venv = VecMonitor(formation_env.make_sb3_vec_env("paper", num_envs=2, seed=0, max_cycles=4))
    venv.reset()
    for _ in range(4):
        _, rewards, dones, infos = venv.step(np.zeros((6, 2), np.float32))
    assert dones.all()
    assert all(info["episode"]["l"] == 4 for info in infos)


def ppo_run(seed):
    from stable_baselines3 import PPO

    venv = VecNormalize(VecMonitor(formation_env.make_sb3_vec_env("paper", num_envs=2,
                                                                  seed=0, max_cycles=30)))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=seed,
                policy_kwargs=dict(net_arch=[16]), device="cpu")
    model.learn(total_timesteps=384)
    return model, venv


def test_ppo_smoke_run_with_seed_under_vec_normalize():
    import torch

    model, venv = ppo_run(0)
    assert model.num_timesteps >= 384
    assert venv.obs_rms.count > 384  # VecNormalize saw the observations of every slot
    obs = venv.reset()
    assert np.isfinite(obs).all() and obs.shape == (6, 23)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (6, 2)
    again, _ = ppo_run(0)  # PPO(seed=0) on this VecEnv is reproducible
    for p, q in zip(model.policy.parameters(), again.policy.parameters(), strict=True):
        assert torch.equal(p, q)


def test_vec_env_pickles_and_continues_identically():
    import pickle

    from formation_env.envs.batched import FormationVecEnv

    venv = formation_env.make_sb3_vec_env("paper_disturbed", num_envs=2, seed=4)
    venv.reset()
    copy = pickle.loads(pickle.dumps(venv))
    assert isinstance(copy, FormationVecEnv)
    actions = np.full((6, 2), 0.2, np.float32)
    for _ in range(5):
        a, b = venv.step(actions), copy.step(actions)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


@pytest.mark.parametrize("backend", ["numba", "numpy"])
def test_a_steps_outputs_are_not_changed_by_the_next_steps(backend):
    """The step updates the simulation's arrays in place (the fused kernel writes state, time
    and zones into them): what a step returned, observations, rewards, ends and every info
    array, final observations included, must stay as it was through the steps after it,
    autoresets included."""
    if backend == "numba":
        pytest.importorskip("numba")
    B = 1024  # the parallel kernel (B x N >= kernels.PARALLEL_MIN_ROBOTS)
    env = BatchedFormationEnv("paper", num_envs=B, max_cycles=6, backend=backend)
    assert env._fused == (backend == "numba")  # the one-pass kernel, and the numpy path
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    kept, finals = [], 0
    for _ in range(8):  # past max_cycles: every env ends and restarts
        obs, rewards, terminated, truncated, infos = env.step(rng.uniform(-1, 1, (B, 3, 2)))
        arrays = [obs, rewards, terminated, truncated] + [
            v for v in infos.values() if isinstance(v, np.ndarray) and v.dtype != object]
        ended = [f for f in infos["final_obs"] if f is not None]
        finals += len(ended)
        kept.append((arrays + ended, [a.copy() for a in arrays + ended]))
    assert finals >= B  # every env ended once at least
    for arrays, copies in kept:
        for a, c in zip(arrays, copies, strict=True):
            assert a.tobytes() == c.tobytes()
