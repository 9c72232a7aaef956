"""Training smoke runs: checkpoint, resume (same VecNormalize statistics and timestep count),
and evaluate.py loading the result.  Tiny settings, so they check plumbing, not learning."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from formation_env.wrappers import LeaderSelectWrapper  # noqa: E402
from training import checkpoints, evaluate, train_leader, train_residual  # noqa: E402

TINY = ["--num-envs", "2", "--n-steps", "64", "--batch-size", "128", "--n-epochs", "1",
        "--max-cycles", "150", "--checkpoint-every", "1000", "--eval-episodes", "0",
        "--no-progress", "--net-arch", "16"]


def _vecnorm(path):
    """The saved statistics, shaped like a VecNormalize's (``obs_rms.mean`` etc.)."""
    from types import SimpleNamespace as NS

    a = checkpoints.read_vecnormalize(path)
    return NS(obs_rms=NS(mean=a["obs_mean"], var=a["obs_var"], count=float(a["obs_count"])),
              ret_rms=NS(mean=a["ret_mean"], var=a["ret_var"], count=float(a["ret_count"])))


def test_residual_checkpoint_resume_and_evaluate(tmp_path):
    out = tmp_path / "run"
    model = train_residual.main(["--total-timesteps", "2000", "--out-dir", str(out), *TINY])
    ckpt = out / "checkpoints"
    info = json.loads((ckpt / "latest.json").read_text())
    steps = info["num_timesteps"]
    assert steps == model.num_timesteps >= 2000
    assert (ckpt / info["model"]).exists() and (ckpt / info["vecnormalize"]).exists()
    assert not list(ckpt.glob("*.tmp*"))  # written through temporary files, all replaced
    saved = _vecnorm(ckpt / info["vecnormalize"])

    # resuming with nothing left to do: the same statistics and timestep count come back
    resumed = train_residual.main(["--total-timesteps", "2000", "--out-dir", str(out),
                                   "--resume", *TINY])
    assert resumed.num_timesteps == steps
    # final/ written again: under new names (the old ones stay until config.json switches)
    again = _vecnorm(checkpoints.model_dir_policy(out / "final")["vecnormalize_path"])
    assert np.array_equal(again.obs_rms.mean, saved.obs_rms.mean)
    assert np.array_equal(again.obs_rms.var, saved.obs_rms.var)
    assert again.obs_rms.count == saved.obs_rms.count
    assert np.array_equal(again.ret_rms.var, saved.ret_rms.var)

    # resuming with more steps continues the count and the statistics
    more = train_residual.main(["--total-timesteps", "3500", "--out-dir", str(out),
                                "--resume", *TINY])
    assert more.num_timesteps >= 3500 and more.num_timesteps - steps < 3500
    later = _vecnorm(checkpoints.model_dir_policy(out / "final")["vecnormalize_path"])
    assert later.obs_rms.count > saved.obs_rms.count

    evaluate.main([str(out / "final"), "--compare", "reference", "observer", "--episodes", "2",
                   "--max-cycles", "60", "--out", str(tmp_path / "eval"), "--quiet"])
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    # the headroom rows (the privileged oracle, the no-disturbance floor) come with every table
    assert set(res["summary"]) == {"final", "reference", "observer", "oracle", "floor"}
    for row in res["episodes_detail"]["final"]:
        assert row["steps"] == 60 and np.isfinite(row["formation_error"])


def test_leader_training_and_evaluate(tmp_path, fast_shared_scenario):
    scenario = fast_shared_scenario
    out = tmp_path / "leader"
    model = train_leader.main(["--scenario", str(scenario), "--total-timesteps", "8",
                               "--n-steps", "4", "--batch-size", "4", "--num-envs", "1",
                               "--eval-episodes", "0", "--out-dir", str(out),
                               "--no-progress"])
    assert model.num_timesteps == 8  # two rollouts of 4 decisions, nothing more
    # the rollouts updated the weights: a fresh model of the same seed starts elsewhere
    from sb3_contrib import MaskablePPO

    fresh = MaskablePPO("MlpPolicy", train_leader.make_vec_env(str(scenario), 1, 1, 0), seed=1,
                        device="cpu", policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64])))
    trained, initial = model.policy.state_dict(), fresh.policy.state_dict()
    assert trained.keys() == initial.keys()
    assert any(not np.array_equal(trained[k].numpy(), initial[k].numpy()) for k in trained)
    # the saved policy chooses only capable robots when masked
    w = LeaderSelectWrapper(str(scenario))
    obs, _ = w.reset(seed=3)
    saved = checkpoints.load_model_dir(MaskablePPO, out / "final")
    for _ in range(2):
        a, _ = saved.predict(obs, action_masks=w.action_masks(), deterministic=True)
        assert w.action_masks()[int(a)]
        obs, *_ = w.step(int(a))
    evaluate.main([str(out / "final"), "--compare", "specialist", "--episodes", "2",
                   "--out", str(tmp_path / "eval"), "--quiet"])
    res = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert set(res["summary"]) == {"final", "specialist"}


def test_steady_training_reward_counts_tracking_only_after_the_steady_delay():
    import formation_env
    from formation_env.core import spec

    TrainingReward = train_residual._training_reward_wrapper()
    plain = TrainingReward(formation_env.make_sb3_vec_env("paper_disturbed", 1, seed=0), 3, 3,
                           2.0, 50.0)
    steady = TrainingReward(formation_env.make_sb3_vec_env("paper_disturbed", 1, seed=0), 3, 3,
                            2.0, 50.0, steady_after=1.0, dt=0.05)
    plain.reset(), steady.reset()
    act = np.full((3, 2), 0.3, np.float32)  # off the reference: a tracking error
    for k in range(1, 31):
        obs, r_plain, _, _ = plain.step(act)
        _, r_steady, _, _ = steady.step(act)
        err = np.hypot(obs[:, spec.TRACKING_ERROR][:, 0], obs[:, spec.TRACKING_ERROR][:, 1])
        if k * 0.05 < 1.0 - 1e-9:  # before 1 s: the tracking term is left out
            np.testing.assert_allclose(r_steady, r_plain + err, rtol=1e-5, atol=1e-6)
        else:
            np.testing.assert_array_equal(r_steady, r_plain)
