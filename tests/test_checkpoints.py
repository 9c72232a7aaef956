"""No lost training data (issue 7, item 4): a training run killed while it writes a checkpoint
resumes from the last complete one, and damaged checkpoints or model directories are clear
errors naming the file.

The kill is made to land inside a checkpoint write deterministically with the test hook of
``training/checkpoints.py``: ``FORMATION_ENV_CHECKPOINT_KILL="<n>:<stage>"`` SIGKILLs the
training process during its n-th checkpoint, after the temporary file of ``<stage>`` (model,
vecnormalize, latest) is written and before its rename; ``"<n>:<stage>:<seconds>"`` sleeps
there instead and the test kills the process from outside.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

from training import checkpoints, evaluate, train_leader, train_residual  # noqa: E402
from training.checkpoints import CheckpointError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SLOTS, N_STEPS = 2 * 3, 64  # 2 envs of 3 robots; agent-steps per rollout:
ROLLOUT = SLOTS * N_STEPS  # 384, one checkpoint per rollout
TINY = ["--num-envs", "2", "--n-steps", str(N_STEPS), "--batch-size", "128", "--n-epochs", "1",
        "--max-cycles", "150", "--checkpoint-every", str(ROLLOUT), "--eval-episodes", "0",
        "--no-progress", "--net-arch", "16"]


def _script(name, *args):
    return [sys.executable, str(ROOT / "training" / name), *map(str, args)]


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != checkpoints.KILL_HOOK}
    return {**env, **extra}


def _vecnorm(path):
    """The saved statistics, shaped like a VecNormalize's (``obs_rms.mean`` etc.)."""
    from types import SimpleNamespace as NS

    a = checkpoints.read_vecnormalize(path)
    return NS(obs_rms=NS(mean=a["obs_mean"], var=a["obs_var"], count=float(a["obs_count"])),
              ret_rms=NS(mean=a["ret_mean"], var=a["ret_var"], count=float(a["ret_count"])))


# --- killed mid-checkpoint, then resumed ---------------------------------------------------------


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")
@pytest.mark.parametrize("stage, killer", [("latest", "self"), ("model", "external")])
def test_killed_while_writing_a_checkpoint_resumes_from_the_last_complete_one(
        tmp_path, monkeypatch, capsys, stage, killer):
    out = tmp_path / "run"
    ckpt = out / "checkpoints"
    cmd = _script("train_residual.py", "--total-timesteps", 2000, "--out-dir", out, *TINY)
    if killer == "self":
        # SIGKILL inside the 2nd checkpoint: model_768.zip and vecnormalize_768.npz are complete,
        # latest.json's new version is written to its temporary file but not renamed
        proc = subprocess.run(cmd, env=_env(**{checkpoints.KILL_HOOK: f"2:{stage}"}),
                              capture_output=True, text=True, timeout=180)
        assert proc.returncode == -signal.SIGKILL, proc.stderr
    else:
        # the 2nd checkpoint stops while model_768.zip exists only as a temporary file; kill it
        proc = subprocess.Popen(cmd, env=_env(**{checkpoints.KILL_HOOK: f"2:{stage}:120"}),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            deadline = time.monotonic() + 150
            while not list(ckpt.glob(f"model_{2 * ROLLOUT}.zip.*.tmp")):
                assert proc.poll() is None, f"training ended before the kill: {proc.stderr.read()}"
                assert time.monotonic() < deadline, "the 2nd checkpoint never started"
                time.sleep(0.05)
            proc.kill()
        finally:
            proc.kill()
            proc.wait(timeout=30)
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL

    # the kill landed mid-checkpoint: a temporary file is left; latest.json still names the
    # first (complete) checkpoint
    assert list(ckpt.glob("*.tmp")), sorted(p.name for p in ckpt.iterdir())
    info = checkpoints.read_latest(ckpt)  # size and SHA-256 check out
    assert info["num_timesteps"] == ROLLOUT
    assert (info["model"], info["vecnormalize"]) == (f"model_{ROLLOUT}.zip",
                                                     f"vecnormalize_{ROLLOUT}.npz")
    if stage == "latest":  # newer complete files that latest.json does not name yet
        assert (ckpt / f"model_{2 * ROLLOUT}.zip").exists()
    saved = _vecnorm(ckpt / info["vecnormalize"])

    # resume, recording the state right after loading
    loaded = {}
    real_load = checkpoints.load_checkpoint

    def spy(*args, **kwargs):
        info, model, vn = real_load(*args, **kwargs)
        loaded.update(steps=model.num_timesteps, mean=vn.obs_rms.mean.copy(),
                      var=vn.obs_rms.var.copy(), count=vn.obs_rms.count,
                      ret_var=vn.ret_rms.var.copy(), training=vn.training)
        return info, model, vn

    monkeypatch.setattr(checkpoints, "load_checkpoint", spy)
    model = train_residual.main(["--total-timesteps", "1100", "--out-dir", str(out), "--resume",
                                 *TINY])
    assert f"resumed from model_{ROLLOUT}.zip at {ROLLOUT} steps" in capsys.readouterr().out
    assert loaded["steps"] == ROLLOUT
    assert np.array_equal(loaded["mean"], saved.obs_rms.mean)
    assert np.array_equal(loaded["var"], saved.obs_rms.var)
    assert loaded["count"] == saved.obs_rms.count
    assert np.array_equal(loaded["ret_var"], saved.ret_rms.var)
    assert loaded["training"]

    # the resumed run completed and wrote a newer checkpoint; temporaries and older files gone
    assert model.num_timesteps == 3 * ROLLOUT
    after = checkpoints.read_latest(ckpt)
    assert after["num_timesteps"] == 3 * ROLLOUT
    assert sorted(p.name for p in ckpt.iterdir()) == [
        "latest.json", f"model_{3 * ROLLOUT}.zip", f"vecnormalize_{3 * ROLLOUT}.npz"]
    assert _vecnorm(ckpt / after["vecnormalize"]).obs_rms.count > saved.obs_rms.count
    evaluate.load_config(out / "final")  # and a complete final model directory


# --- damaged checkpoints: clear errors naming the file -------------------------------------------


@pytest.fixture(scope="module")
def good_run(tmp_path_factory):
    """One complete tiny run: checkpoints/ (384 steps) and final/."""
    out = tmp_path_factory.mktemp("good") / "run"
    train_residual.main(["--total-timesteps", str(ROLLOUT), "--out-dir", str(out), *TINY])
    return out


@pytest.fixture
def run(good_run, tmp_path):
    out = tmp_path / "run"
    shutil.copytree(good_run, out)
    return out


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _garbage(path):
    path.write_bytes(np.random.default_rng(0).bytes(path.stat().st_size))


def _flip_middle_byte(path):
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    if path.suffix == ".npz":  # in the arrays, not in a zip header's unused metadata field
        import zipfile

        with zipfile.ZipFile(path) as z:
            info = max(z.infolist(), key=lambda i: i.file_size)
        extra = int.from_bytes(data[info.header_offset + 28:info.header_offset + 30], "little")
        start = info.header_offset + 30 + len(info.filename) + extra  # the member's bytes
        middle = start + info.file_size - 8  # the last array element

    data[middle] ^= 0xFF
    path.write_bytes(bytes(data))


def _empty(path):
    path.write_bytes(b"")


DAMAGE = {"truncated": _truncate, "garbage": _garbage, "bit flip": _flip_middle_byte,
          "empty": _empty}


def _drop_records(json_path):
    """Files from before size/SHA-256 records existed: the deeper checks must catch damage."""
    obj = json.loads(json_path.read_text())
    obj.pop("files", None)
    json_path.write_text(json.dumps(obj))


def _resume(out):
    return train_residual.main(["--total-timesteps", str(2 * ROLLOUT), "--out-dir", str(out),
                                "--resume", *TINY])


@pytest.mark.parametrize("records", [True, False], ids=["recorded", "unrecorded"])
@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("which", ["model", "vecnormalize"])
def test_damaged_checkpoint_file_is_a_clear_error(run, which, damage, records):
    ckpt = run / "checkpoints"
    info = json.loads((ckpt / "latest.json").read_text())
    target = ckpt / info[which]
    if not records:
        _drop_records(ckpt / "latest.json")
    DAMAGE[damage](target)
    with pytest.raises(CheckpointError) as err:
        _resume(run)
    assert str(err.value).startswith(f"{target}: "), err.value


@pytest.mark.parametrize("content, fragment", [
    ("", "empty file"),
    ('{"num_timesteps": 384, "model": "model_38', "not valid JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"num_timesteps": "many", "model": "model_384.zip"}', "num_timesteps"),
    ('{"num_timesteps": 384, "model": "model_999.zip"}', "model_999.zip: missing"),
    ('{"num_timesteps": 384, "model": "../../x.zip"}', "expected a file name"),
])
def test_damaged_latest_json_is_a_clear_error(run, content, fragment):
    latest = run / "checkpoints" / "latest.json"
    latest.write_text(content)
    with pytest.raises(CheckpointError, match=fragment) as err:
        _resume(run)
    assert str(latest) in str(err.value)


def test_resume_without_checkpoint_and_fresh_run_over_one_are_refused(tmp_path, run):
    with pytest.raises(CheckpointError, match="no checkpoint to resume from") as err:
        _resume(tmp_path / "empty")
    assert str(tmp_path / "empty" / "checkpoints" / "latest.json") in str(err.value)
    # a new run would prune the earlier run's checkpoints: refused without --overwrite
    with pytest.raises(CheckpointError, match="--overwrite"):
        train_residual.main(["--total-timesteps", "10", "--out-dir", str(run), *TINY])


def test_cli_errors_are_one_line_without_traceback(run, tmp_path):
    latest = run / "checkpoints" / "latest.json"
    latest.write_text('{"num_timesteps": 3')
    proc = subprocess.run(_script("train_residual.py", "--out-dir", run, "--resume", *TINY),
                          capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: {latest}: not valid JSON"), proc.stderr
    assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1

    proc = subprocess.run(_script("train_residual.py", "--out-dir", tmp_path / "none",
                                  "--resume", *TINY),
                          capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.startswith(f"error: {tmp_path / 'none' / 'checkpoints' / 'latest.json'}")

    model = run / "final" / "policy.npz"
    _truncate(model)
    proc = subprocess.run(_script("evaluate.py", run / "final", "--episodes", 1, "--quiet",
                                  "--out", tmp_path / "eval"),
                          capture_output=True, text=True, timeout=120, env=_env())
    assert proc.returncode == 2
    assert proc.stderr.startswith(f"error: {model}: "), proc.stderr
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("records", [True, False], ids=["recorded", "unrecorded"])
@pytest.mark.parametrize("damage", list(DAMAGE))
@pytest.mark.parametrize("name", ["policy.npz", "vecnormalize.npz", "config.json"])
def test_evaluate_damaged_model_directory_is_a_clear_error(run, tmp_path, name, damage,
                                                           records):
    final = run / "final"
    if not records:
        _drop_records(final / "config.json")
    target = final / name
    DAMAGE[damage](target)
    with pytest.raises(CheckpointError) as err:
        evaluate.main([str(final), "--episodes", "1", "--max-cycles", "5", "--quiet",
                       "--out", str(tmp_path / "eval")])
    assert str(err.value).startswith(f"{target}: "), err.value


def test_evaluate_directory_without_model_is_a_clear_error(run, tmp_path):
    (run / "final" / "policy.npz").unlink()
    with pytest.raises(CheckpointError, match="policy.npz: missing"):
        evaluate.main([str(run / "final"), "--quiet", "--out", str(tmp_path / "eval")])


# --- the helpers ---------------------------------------------------------------------------------


def test_atomic_write_failure_leaves_the_old_file_and_no_temporary(tmp_path):
    path = tmp_path / "f.bin"
    checkpoints.atomic_write(path, lambda f: f.write(b"old"))

    def fail(f):
        f.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        checkpoints.atomic_write(path, fail)
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]
    assert path.stat().st_mode & 0o777 == 0o666 & ~_umask()


def _umask():
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_leader_checkpoint_and_resume(tmp_path, capsys, fast_shared_scenario):
    scenario = fast_shared_scenario
    out = tmp_path / "leader"
    common = ["--scenario", str(scenario), "--n-steps", "4", "--batch-size", "4",
              "--num-envs", "1", "--eval-episodes", "0", "--out-dir", str(out),
              "--no-progress", "--checkpoint-every", "4"]
    train_leader.main(["--total-timesteps", "4", *common])
    ckpt = out / "checkpoints"
    first = checkpoints.read_latest(ckpt)
    assert first["num_timesteps"] == 4 and first["vecnormalize"] is None
    model = train_leader.main(["--total-timesteps", "8", "--resume", *common])
    assert "resumed from model_4.zip at 4 decisions" in capsys.readouterr().out
    assert model.num_timesteps == 8
    assert checkpoints.read_latest(ckpt)["num_timesteps"] == 8
    assert sorted(p.name for p in ckpt.iterdir()) == ["latest.json", "model_8.zip"]
    _truncate(ckpt / "model_8.zip")
    with pytest.raises(CheckpointError, match="model_8.zip"):
        train_leader.main(["--total-timesteps", "12", "--resume", *common])


# --- never rewritten: a kill at every write point leaves a resumable run (issue 27, 3) ----------

CHECKPOINT_STAGES = ["model", "vecnormalize", "latest", "prune"]
MODEL_DIR_STAGES = ["dir:policy", "dir:vecnormalize", "dir:config", "dir:prune"]


@pytest.fixture(scope="module")
def tiny_model():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from formation_env.wrappers import CentralizedWrapper

    venv = VecNormalize(DummyVecEnv([lambda: CentralizedWrapper("paper", max_cycles=5)]))
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu", seed=0,
                policy_kwargs=dict(net_arch=[8]))
    return model, venv


def _killed_in_child(stage, save, n):
    """Run ``save()`` in a forked child with the kill hook at ``stage`` of its n-th save:
    the child must die by SIGKILL there."""
    pid = os.fork()
    if pid == 0:  # the child: killed inside save(), or exits 3 if the hook never fired
        try:
            os.environ[checkpoints.KILL_HOOK] = f"{n}:{stage}"
            save()
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, status


def _weights(model):
    return {k: v.detach().clone().numpy() for k, v in model.policy.state_dict().items()}


@pytest.mark.skipif(not hasattr(os, "fork"), reason="POSIX fork")
@pytest.mark.parametrize("same_steps", [False, True], ids=["newer", "finished-run-resumed"])
@pytest.mark.parametrize("stage", CHECKPOINT_STAGES)
def test_a_kill_at_any_checkpoint_write_point_leaves_a_loadable_checkpoint(
        tmp_path, tiny_model, stage, same_steps):
    """Issue 27, 3: resuming a finished run saved the same ``model_768.zip`` again, in place;
    killed before ``latest.json``, every later resume failed (size differs from the record).
    Now the second save writes new names: at every kill point ``latest.json`` names complete
    files, and the next save succeeds and cleans up."""
    from stable_baselines3 import PPO

    model, venv = tiny_model
    ckpt = tmp_path / "checkpoints"
    model.num_timesteps = 768
    first = checkpoints.save_checkpoint(ckpt, model, venv, tag="first")
    before = _weights(model)
    with torch_no_grad():
        for p in model.policy.parameters():  # the resumed run's model differs
            p.add_(0.5)
    model.num_timesteps = 768 if same_steps else 1152
    _killed_in_child(stage, lambda: checkpoints.save_checkpoint(ckpt, model, venv, tag="second"),
                     checkpoints._checkpoints_started + 1)
    info = checkpoints.read_latest(ckpt)  # sizes and SHA-256 match: a complete set
    assert info["tag"] == ("second" if stage == "prune" else "first")
    _, loaded, _ = checkpoints.load_checkpoint(ckpt, PPO, venv.venv, device="cpu")
    expect = _weights(model) if stage == "prune" else before
    assert all(np.array_equal(v, expect[k]) for k, v in _weights(loaded).items())
    if stage != "prune":
        assert info["model"] == first["model"] == "model_768.zip"
    # the next save (the resumed run's next checkpoint) works and leaves only its own files
    model.num_timesteps += 384
    last = checkpoints.save_checkpoint(ckpt, model, venv, tag="third")
    assert sorted(p.name for p in ckpt.iterdir()) == sorted(["latest.json", last["model"],
                                                             last["vecnormalize"]])
    assert checkpoints.read_latest(ckpt)["tag"] == "third"


@pytest.mark.skipif(not hasattr(os, "fork"), reason="POSIX fork")
@pytest.mark.parametrize("stage", MODEL_DIR_STAGES)
def test_a_kill_at_any_model_directory_write_point_leaves_the_previous_model(
        tmp_path, tiny_model, stage):
    from stable_baselines3 import PPO

    model, venv = tiny_model
    final = tmp_path / "final"
    checkpoints.save_model_dir(final, model, dict(kind="test", tag="first"), vecnormalize=venv)
    before = _weights(model)
    with torch_no_grad():
        for p in model.policy.parameters():
            p.add_(0.25)
    _killed_in_child(stage, lambda: checkpoints.save_model_dir(
        final, model, dict(kind="test", tag="second"), vecnormalize=venv),
        checkpoints._model_dirs_started + 1)
    cfg = checkpoints.read_json(final / "config.json")
    assert cfg["tag"] == ("second" if stage == "dir:prune" else "first")
    loaded = checkpoints.load_model_dir(PPO, final, env=venv)
    expect = _weights(model) if stage == "dir:prune" else before
    assert all(np.array_equal(v, expect[k]) for k, v in _weights(loaded).items())
    vn = checkpoints.model_dir_policy(final)["vecnormalize_path"]
    checkpoints.read_vecnormalize(vn, cfg["files"][vn.name], final / "config.json")
    checkpoints.save_model_dir(final, model, dict(kind="test", tag="third"), vecnormalize=venv)
    cfg = checkpoints.read_json(final / "config.json")
    assert sorted(p.name for p in final.iterdir()) == sorted(["config.json", *cfg["files"]])


def torch_no_grad():
    import torch

    return torch.no_grad()


@pytest.mark.skipif(not hasattr(signal, "SIGKILL"), reason="POSIX signals")
@pytest.mark.parametrize("stage", ["latest", "dir:config"])
def test_resuming_a_finished_run_killed_mid_save_stays_resumable(good_run, tmp_path, stage):
    """The issue's reproducer: train, ``--resume`` the finished run with the kill hook in its
    final checkpoint (or its final/ directory), then resume again: it works."""
    out = tmp_path / "run"
    shutil.copytree(good_run, out)
    cmd = _script("train_residual.py", "--total-timesteps", ROLLOUT, "--out-dir", out,
                  "--resume", *TINY)
    proc = subprocess.run(cmd, env=_env(**{checkpoints.KILL_HOOK: f"1:{stage}"}),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert checkpoints.read_latest(out / "checkpoints")["num_timesteps"] == ROLLOUT
    evaluate.load_model(__import__("stable_baselines3").PPO, out / "final")
    model = train_residual.main(["--total-timesteps", str(ROLLOUT), "--out-dir", str(out),
                                 "--resume", *TINY])
    assert model.num_timesteps == ROLLOUT
    ckpt = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert len(ckpt) == 3 and "latest.json" in ckpt
    assert len(list((out / "final").iterdir())) == 3  # config.json, policy, vecnormalize


def test_a_second_run_on_one_out_dir_is_refused(tmp_path):
    out = tmp_path / "run"
    with checkpoints.run_lock(out):
        with pytest.raises(CheckpointError, match=f"{out}: another training run \\(pid "
                                                  f"{os.getpid()}\\) is using this --out-dir"):
            train_residual.main(["--total-timesteps", "1", "--out-dir", str(out), *TINY])
        with pytest.raises(CheckpointError, match="another training run"):
            train_leader.main(["--total-timesteps", "1", "--out-dir", str(out)])
    with checkpoints.run_lock(out):  # released: the next run goes ahead
        pass


def test_a_full_disk_names_the_file_and_keeps_the_last_checkpoint(tmp_path, tiny_model,
                                                                  monkeypatch):
    import errno

    model, venv = tiny_model
    ckpt = tmp_path / "checkpoints"
    model.num_timesteps = 100
    checkpoints.save_checkpoint(ckpt, model, venv)
    before = sorted(p.name for p in ckpt.iterdir())
    real = checkpoints._npz_writer

    def full(vn):
        def write(f):
            real(vn)(f)
            raise OSError(errno.ENOSPC, "No space left on device")
        return write

    monkeypatch.setattr(checkpoints, "_npz_writer", full)
    model.num_timesteps = 200
    with pytest.raises(CheckpointError) as err:
        checkpoints.save_checkpoint(ckpt, model, venv)
    msg = str(err.value)
    assert msg.startswith(f"{ckpt / 'vecnormalize_200.npz'}: cannot write: the disk is full")
    assert f"{ckpt / 'latest.json'} still names" in msg
    assert sorted(p.name for p in ckpt.iterdir()) == before  # the new model file removed too
    assert checkpoints.read_latest(ckpt)["num_timesteps"] == 100


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX resource limits")
def test_a_file_size_limit_names_the_file(tmp_path):
    """A real ``RLIMIT_FSIZE`` (Python ignores SIGXFSZ, so the write fails with EFBIG)."""
    code = ("import resource, sys; sys.path.insert(0, sys.argv[1]);"
            "resource.setrlimit(resource.RLIMIT_FSIZE, (1000, 1000));"
            "from training import checkpoints;"
            "checkpoints.atomic_write(sys.argv[2], lambda f: f.write(b'x' * 5000))")
    target = tmp_path / "model_1.zip"
    proc = subprocess.run([sys.executable, "-c", code, str(ROOT), str(target)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert f"CheckpointError: {target}: cannot write: over the file-size limit" in proc.stderr
    assert list(tmp_path.iterdir()) == []
