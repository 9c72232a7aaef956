"""Loading a model directory or checkpoint runs no code from it (training/checkpoints.py).

Each test plants a pickle whose unpickling would create a marker file, where a model directory
could carry one, and checks that loading refuses it (or ignores it) and the marker never
appears."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from training import checkpoints, evaluate  # noqa: E402
from training.checkpoints import CheckpointError  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "training" / "models"


class Payload:
    """Unpickling this creates ``marker``: stands in for arbitrary code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _malicious_bytes(marker) -> bytes:
    return pickle.dumps(Payload(marker))


@pytest.fixture
def residual_dir(tmp_path):
    out = tmp_path / "residual"
    shutil.copytree(MODELS / "residual", out)
    return out


def _evaluate(model_dir, tmp_path):
    return evaluate.main([str(model_dir), "--episodes", "1", "--max-cycles", "3", "--quiet",
                          "--out", str(tmp_path / "eval")])


def test_shipped_models_hold_no_pickle():
    assert sorted(p.name for p in MODELS.rglob("*") if p.is_file()) == [
        "config.json", "config.json", "config.json", "config.json", "model.zip", "model.zip",
        "model.zip", "model.zip", "vecnormalize.npz"]  # residual, leader, leader_seed2 and
    # leader_lookahead (issue 25: docs/leader.md)
    cfg = json.loads((MODELS / "residual" / "config.json").read_text())
    assert set(cfg["files"]) == {"model.zip", "vecnormalize.npz"}


def test_the_payload_really_runs_when_unpickled(tmp_path):
    """The test's own yardstick: plain pickle.loads does create the marker."""
    marker = tmp_path / "ran"
    pickle.loads(_malicious_bytes(marker))
    assert marker.exists()


def test_a_vecnormalize_pickle_is_refused_unread(residual_dir, tmp_path):
    marker = tmp_path / "ran"
    (residual_dir / "vecnormalize.npz").unlink()
    (residual_dir / "vecnormalize.pkl").write_bytes(_malicious_bytes(marker))
    with pytest.raises(CheckpointError, match="a pickle, which loading could let run code"):
        _evaluate(residual_dir, tmp_path)
    with pytest.raises(CheckpointError, match="training/checkpoints.py convert"):
        checkpoints.read_vecnormalize(residual_dir / "vecnormalize.pkl")
    assert not marker.exists()


def test_an_npz_with_a_pickled_object_array_is_refused(residual_dir, tmp_path):
    marker = tmp_path / "ran"
    path = residual_dir / "vecnormalize.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["obs_mean"] = np.array([Payload(marker)], dtype=object)  # np.savez pickles it
    np.savez(path, **arrays)
    assert not marker.exists()
    cfg = residual_dir / "config.json"
    obj = json.loads(cfg.read_text())
    obj["files"].pop("vecnormalize.npz")  # no record: the content check itself must refuse
    cfg.write_text(json.dumps(obj))
    with pytest.raises(CheckpointError, match="vecnormalize.npz: not readable") as err:
        _evaluate(residual_dir, tmp_path)
    assert "allow_pickle" in str(err.value)
    assert not marker.exists()


def _rewrite_data(zip_path, edit):
    """Rewrite the ``data`` member (SB3's JSON) of a model archive with ``edit(dict)``."""
    with zipfile.ZipFile(zip_path) as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    edit(data)
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(zip_path, "w") as z:
        for name, content in members.items():
            z.writestr(name, content)


def _serialized(marker):
    return {":type:": "<class 'Payload'>",
            ":serialized:": base64.b64encode(_malicious_bytes(marker)).decode()}


def _drop_model_record(model_dir):
    cfg = model_dir / "config.json"
    obj = json.loads(cfg.read_text())
    obj["files"].pop("model.zip")
    cfg.write_text(json.dumps(obj))


def test_a_model_zip_with_an_unknown_pickled_entry_is_refused(residual_dir, tmp_path):
    marker = tmp_path / "ran"
    _rewrite_data(residual_dir / "model.zip", lambda d: d.update(evil=_serialized(marker)))
    _drop_model_record(residual_dir)
    with pytest.raises(CheckpointError, match="entry 'evil' is a pickled object") as err:
        _evaluate(residual_dir, tmp_path)
    assert str(err.value).startswith(str(residual_dir / "model.zip"))
    assert not marker.exists()


def test_pickled_entries_sb3_would_unpickle_are_replaced_not_read(residual_dir, tmp_path):
    """Poisoning every pickled entry SB3 itself writes (spaces, schedules, policy class,
    buffers): the model still loads, from the replacements, and nothing runs."""
    marker = tmp_path / "ran"

    def poison(data):
        for value in data.values():
            if isinstance(value, dict) and ":serialized:" in value:
                value[":serialized:"] = _serialized(marker)[":serialized:"]

    _rewrite_data(residual_dir / "model.zip", poison)
    _drop_model_record(residual_dir)
    assert _evaluate(residual_dir, tmp_path) == 0
    assert not marker.exists()
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())
    assert rows["episodes_detail"]["residual"][0]["steps"] == 3


def test_a_model_for_other_spaces_is_a_clear_error(tmp_path):
    from stable_baselines3 import PPO

    from formation_env.wrappers import LeaderSelectWrapper

    w = LeaderSelectWrapper("six_robots")
    with pytest.raises(CheckpointError, match="observation_space: the model's is"):
        checkpoints.load_model(PPO, MODELS / "residual" / "model.zip",
                               observation_space=w.observation_space,
                               action_space=w.action_space)


def test_converting_a_trusted_pickle_keeps_the_statistics(tmp_path):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    import formation_env

    venv = VecNormalize(DummyVecEnv([lambda: formation_env.wrappers.CentralizedWrapper(
        "paper", max_cycles=5)]), gamma=0.9, clip_obs=7.0)
    venv.reset()
    for _ in range(3):
        venv.step(np.zeros((1, *venv.action_space.shape), dtype=np.float32))
    pkl = tmp_path / "vecnormalize.pkl"
    pkl.write_bytes(pickle.dumps(venv))
    npz = checkpoints.convert_vecnormalize_pickle(pkl)
    a = checkpoints.read_vecnormalize(npz)
    assert np.array_equal(a["obs_mean"], venv.obs_rms.mean)
    assert np.array_equal(a["obs_var"], venv.obs_rms.var)
    assert float(a["obs_count"]) == venv.obs_rms.count
    assert (float(a["gamma"]), float(a["clip_obs"])) == (0.9, 7.0)
    vn = checkpoints.load_vecnormalize(npz, DummyVecEnv([lambda: formation_env.wrappers.
                                                          CentralizedWrapper("paper")]))
    assert np.array_equal(vn.obs_rms.var, venv.obs_rms.var) and not vn.training
