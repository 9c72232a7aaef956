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


def test_shipped_models_are_data_only():
    """Weights in an .npz of plain arrays, everything else JSON: no file needs unpickling."""
    files = sorted(str(p.relative_to(MODELS)) for p in MODELS.rglob("*") if p.is_file())
    assert files == ["adaptation/config.json", "adaptation/weights.npz", "leader/config.json",
                     "leader/policy.npz", "leader_lookahead/config.json",
                     "leader_lookahead/policy.npz", "leader_seed2/config.json",
                     "leader_seed2/policy.npz", "residual/config.json", "residual/policy.npz",
                     "residual/vecnormalize.npz"]
    for npz in MODELS.rglob("*.npz"):
        with np.load(npz, allow_pickle=False) as z:
            assert all(z[k].dtype.kind in "fbiu" for k in z.files)
    cfg = json.loads((MODELS / "residual" / "config.json").read_text())
    assert set(cfg["files"]) == {"policy.npz", "vecnormalize.npz"}


@pytest.mark.parametrize("name", ["leader", "leader_seed2", "residual"])
def test_shipped_models_act_as_the_sb3_archives_they_were_converted_from(name):
    """tests/data/shipped_model_actions.npz: the deterministic actions, action logits / means
    and values of the archives (model.zip) shipped before the conversion, on 64 fixed
    observations; the data-only models give the same numbers bit for bit."""
    import torch
    from sb3_contrib import MaskablePPO
    from stable_baselines3 import PPO

    ref = np.load(ROOT / "tests" / "data" / "shipped_model_actions.npz")
    cls = PPO if name == "residual" else MaskablePPO
    model = checkpoints.load_model_dir(cls, MODELS / name)
    obs = ref[f"{name}/obs"]
    with torch.no_grad():
        values = model.policy.predict_values(torch.as_tensor(obs)).numpy()
        if cls is PPO:
            actions, _ = model.predict(obs, deterministic=True)
            dist = model.policy.get_distribution(torch.as_tensor(obs)).distribution.mean
            assert np.array_equal(dist.numpy(), ref[f"{name}/mean"])
        else:
            masks = ref[f"{name}/masks"]
            actions, _ = model.predict(obs, action_masks=masks, deterministic=True)
            logits = model.policy.get_distribution(torch.as_tensor(obs), action_masks=masks)
            assert np.array_equal(logits.distribution.logits.numpy(), ref[f"{name}/logits"])
    assert np.array_equal(actions, ref[f"{name}/actions"])
    assert np.array_equal(values, ref[f"{name}/values"])
    assert model.num_timesteps == json.loads((MODELS / name / "config.json").read_text())[
        "num_timesteps"]


def test_the_payload_really_runs_when_unpickled(tmp_path):
    """The test's own yardstick: plain pickle.loads does create the marker."""
    marker = tmp_path / "ran"
    pickle.loads(_malicious_bytes(marker))
    assert marker.exists()


def test_a_vecnormalize_pickle_is_refused_unread(residual_dir, tmp_path):
    marker = tmp_path / "ran"
    (residual_dir / "vecnormalize.npz").unlink()
    (residual_dir / "vecnormalize.pkl").write_bytes(_malicious_bytes(marker))
    cfg = json.loads((residual_dir / "config.json").read_text())
    cfg["policy"]["vecnormalize"] = "vecnormalize.pkl"
    (residual_dir / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="policy.vecnormalize: expected an .npz file"):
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
    obj["files"]["vecnormalize.npz"] = {}  # no record: the content check itself must refuse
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


def _old_model_dir(name, tmp_path):
    """A model directory as an earlier version wrote it: SB3's ``model.zip`` (its ``data``
    holds cloudpickled spaces, schedules, classes, buffers) and a ``config.json`` without the
    data-only ``"policy"`` entry."""
    from sb3_contrib import MaskablePPO
    from stable_baselines3 import PPO

    out = tmp_path / f"old_{name}"
    out.mkdir()
    cls = PPO if name == "residual" else MaskablePPO
    checkpoints.export_zip(cls, MODELS / name, out / "model.zip")
    cfg = json.loads((MODELS / name / "config.json").read_text())
    cfg.pop("policy")
    cfg["files"] = {}
    if name == "residual":
        shutil.copy(MODELS / name / "vecnormalize.npz", out)
    (out / "config.json").write_text(json.dumps(cfg))
    return out


def _poison(zip_path, field, marker):
    def edit(data):  # the plain-text fields kept; SB3 writes some entries only after learning
        data[field] = {**_serialized(marker), **(data.get(field) or {}),
                       ":serialized:": _serialized(marker)[":serialized:"]}

    _rewrite_data(zip_path, edit)


def _pickled_fields(zip_path):
    with zipfile.ZipFile(zip_path) as z:
        data = json.loads(z.read("data"))
    return sorted(k for k, v in data.items() if isinstance(v, dict) and ":serialized:" in v)


# the pickled entries of the MaskablePPO archives shipped before the conversion
LEADER_PICKLED = ["_last_episode_starts", "_last_obs", "action_space", "clip_range",
                  "ep_info_buffer", "ep_success_buffer", "lr_schedule", "observation_space",
                  "policy_class", "rollout_buffer_class"]


def test_sb3_archives_hold_the_pickled_fields_the_tests_poison(tmp_path):
    fields = _pickled_fields(_old_model_dir("leader", tmp_path) / "model.zip")
    assert set(fields) <= set(LEADER_PICKLED) and "lr_schedule" in fields


@pytest.mark.parametrize("field", LEADER_PICKLED)
def test_evaluate_leader_runs_no_payload_from_a_model_directory(tmp_path, field):
    """Issue 27, 1: ``python training/evaluate_leader.py DIR --missions 1`` called plain
    ``MaskablePPO.load``: a payload in ``data["lr_schedule"]`` (or any cloudpickled field)
    ran.  An SB3 archive is now refused, unread, naming the conversion command; the payload
    never runs."""
    from training import evaluate_leader

    model_dir = _old_model_dir("leader", tmp_path)
    marker = tmp_path / "ran"
    _poison(model_dir / "model.zip", field, marker)
    with pytest.raises(CheckpointError, match="training/checkpoints.py convert") as err:
        evaluate_leader.main([str(model_dir), "--missions", "1"])
    assert str(err.value).startswith(str(model_dir / "model.zip"))
    assert not marker.exists()
    assert checkpoints.run_cli(evaluate_leader.main, [str(model_dir), "--missions", "1"]) == 2
    assert not marker.exists()


def test_evaluate_refuses_an_sb3_archive_model_directory(tmp_path):
    model_dir = _old_model_dir("residual", tmp_path)
    marker = tmp_path / "ran"

    def poison(data):
        for value in data.values():
            if isinstance(value, dict) and ":serialized:" in value:
                value[":serialized:"] = _serialized(marker)[":serialized:"]

    _rewrite_data(model_dir / "model.zip", poison)
    with pytest.raises(CheckpointError, match="an SB3 archive of an earlier version"):
        _evaluate(model_dir, tmp_path)
    assert not marker.exists()


@pytest.mark.parametrize("field", LEADER_PICKLED)
def test_the_safe_archive_path_replaces_each_pickled_field_unread(tmp_path, field):
    """Checkpoints (``--resume``) and ``convert`` still read SB3 archives, through
    :func:`checkpoints.load_model`: a payload in any cloudpickled field is replaced, never
    unpickled, and the model loads with the shipped weights."""
    from sb3_contrib import MaskablePPO

    model_dir = _old_model_dir("leader", tmp_path)
    marker = tmp_path / "ran"
    _poison(model_dir / "model.zip", field, marker)
    ref = checkpoints.load_model_dir(MaskablePPO, MODELS / "leader")
    model = checkpoints.load_model(MaskablePPO, model_dir / "model.zip",
                                   observation_space=ref.observation_space,
                                   action_space=ref.action_space)
    assert not marker.exists()
    for k, v in ref.policy.state_dict().items():
        assert np.array_equal(model.policy.state_dict()[k].numpy(), v.numpy())
    checkpoints.convert_model_dir(model_dir)  # and to data, with nothing run either
    assert not marker.exists() and not (model_dir / "model.zip").exists()
    again = checkpoints.load_model_dir(MaskablePPO, model_dir)
    for k, v in ref.policy.state_dict().items():
        assert np.array_equal(again.policy.state_dict()[k].numpy(), v.numpy())


def test_a_model_zip_with_an_unknown_pickled_entry_is_refused(tmp_path):
    from stable_baselines3 import PPO

    model_dir = _old_model_dir("residual", tmp_path)
    marker = tmp_path / "ran"
    _rewrite_data(model_dir / "model.zip", lambda d: d.update(evil=_serialized(marker)))
    ref = checkpoints.load_model_dir(PPO, MODELS / "residual")
    with pytest.raises(CheckpointError, match="entry 'evil' is a pickled object") as err:
        checkpoints.load_model(PPO, model_dir / "model.zip",
                               observation_space=ref.observation_space,
                               action_space=ref.action_space)
    assert str(err.value).startswith(str(model_dir / "model.zip"))
    assert not marker.exists()


def test_a_torch_pickle_payload_in_the_archive_weights_is_refused(tmp_path):
    """``policy.pth`` is read by ``torch.load(weights_only=True)``: a pickle calling anything
    but tensor constructors is refused."""
    from stable_baselines3 import PPO

    model_dir = _old_model_dir("residual", tmp_path)
    marker = tmp_path / "ran"
    with zipfile.ZipFile(model_dir / "model.zip") as z:
        members = {n: z.read(n) for n in z.namelist()}
    members["policy.pth"] = _malicious_bytes(marker)
    with zipfile.ZipFile(model_dir / "model.zip", "w") as z:
        for name, content in members.items():
            z.writestr(name, content)
    ref = checkpoints.load_model_dir(PPO, MODELS / "residual")
    with pytest.raises(CheckpointError, match="cannot load as a PPO model"):
        checkpoints.load_model(PPO, model_dir / "model.zip",
                               observation_space=ref.observation_space,
                               action_space=ref.action_space)
    assert not marker.exists()


def test_a_model_for_other_spaces_is_a_clear_error(tmp_path):
    from stable_baselines3 import PPO

    from formation_env.wrappers import LeaderSelectWrapper

    w = LeaderSelectWrapper("six_robots")
    with pytest.raises(CheckpointError, match="observation_space: the model's is"):
        checkpoints.load_model_dir(PPO, MODELS / "residual",
                                   observation_space=w.observation_space,
                                   action_space=w.action_space)
    with pytest.raises(CheckpointError, match="the model is a PPO, asked to load it as a "
                                              "MaskablePPO"):
        from sb3_contrib import MaskablePPO

        checkpoints.load_model_dir(MaskablePPO, MODELS / "residual")


@pytest.mark.parametrize("edit, fragment", [
    (lambda p: p.update(policy_kwargs={"activation_fn": "os.system"}), "policy_kwargs"),
    (lambda p: p["policy_kwargs"].update(net_arch=[10 ** 9]), "net_arch"),
    (lambda p: p["hyperparameters"].update(n_steps="16"), "n_steps"),
    (lambda p: p["hyperparameters"].update(gamma=float("nan")), "gamma"),
    (lambda p: p["hyperparameters"].update(batch_size=10 ** 400), "batch_size"),
    (lambda p: p["observation_space"].update(shape=[10 ** 12]), "observation_space: shape"),
    (lambda p: p["action_space"].update(type="Dict"), "action_space: type"),
    (lambda p: p.update(weights="../residual/policy.npz"), "policy.weights"),
    (lambda p: p.update(algorithm="DQN"), "policy.algorithm"),
])
def test_a_hostile_model_config_is_a_clear_error(tmp_path, edit, fragment):
    from stable_baselines3 import PPO

    model_dir = tmp_path / "m"
    shutil.copytree(MODELS / "leader", model_dir)
    cfg = json.loads((model_dir / "config.json").read_text())
    cfg["policy"]["algorithm"] = "PPO"
    edit(cfg["policy"])
    (model_dir / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=fragment) as err:
        checkpoints.load_model_dir(PPO, model_dir)
    assert str(err.value).startswith(str(model_dir / "config.json"))
    assert len(str(err.value)) < 400


def test_weights_that_do_not_fit_are_a_clear_error(tmp_path):
    from sb3_contrib import MaskablePPO

    model_dir = tmp_path / "m"
    shutil.copytree(MODELS / "leader", model_dir)
    with np.load(model_dir / "policy.npz") as z:
        arrays = {k: z[k] for k in z.files}
    key = sorted(arrays)[0]
    arrays[key] = arrays[key][:1]
    np.savez(model_dir / "policy.npz", **arrays)
    cfg = json.loads((model_dir / "config.json").read_text())
    cfg["files"]["policy.npz"] = {}
    (model_dir / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=f"policy.npz: {key}: expected finite floats"):
        checkpoints.load_model_dir(MaskablePPO, model_dir)


def test_an_sb3_archive_is_built_on_demand(tmp_path):
    from sb3_contrib import MaskablePPO

    ref = np.load(ROOT / "tests" / "data" / "shipped_model_actions.npz")
    out = checkpoints.export_zip(MaskablePPO, MODELS / "leader", tmp_path / "model.zip")
    model = checkpoints.load_model(MaskablePPO, out, observation_space=checkpoints.load_model_dir(
        MaskablePPO, MODELS / "leader").observation_space, action_space=__import__(
        "gymnasium").spaces.Discrete(6))
    actions, _ = model.predict(ref["leader/obs"], action_masks=ref["leader/masks"],
                               deterministic=True)
    assert np.array_equal(actions, ref["leader/actions"])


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


def _edit_config(model_dir, edit):
    path = model_dir / "config.json"
    cfg = json.loads(path.read_text())
    edit(cfg)
    path.write_text(json.dumps(cfg))


def _edit_statistics(model_dir, edit):
    path = model_dir / "vecnormalize.npz"
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    edit(arrays)
    np.savez(path, **arrays)
    _edit_config(model_dir, lambda c: c["files"].update({"vecnormalize.npz": {}}))


@pytest.mark.parametrize("damage, fragment", [
    (lambda d: _edit_config(d, lambda c: c.update(files=[1, 2])), "files: expected an object"),
    (lambda d: _edit_config(d, lambda c: c.update(features=1)), "features: expected"),
    (lambda d: _edit_config(d, lambda c: c.update(features="reference,evil")),
     "features: expected"),
    (lambda d: _edit_config(d, lambda c: c.update(scale="0.1")), "scale: expected a number"),
    (lambda d: _edit_config(d, lambda c: c.update(base_observer={"observer_gain": "x"})),
     "base_observer.observer_gain"),
    (lambda d: _edit_config(d, lambda c: c["base_gains"].update(k=[1e308, 1, 1])),
     "control.k[0]: must be <= 10000"),
    (lambda d: (d / "config.json").write_text("[" * 100_000 + "]" * 100_000),
     "nested too deeply"),
    (lambda d: _edit_statistics(d, lambda a: a.update(obs_var=np.zeros_like(a["obs_var"]),
                                                       epsilon=np.array(0.0))),
     "epsilon: expected one number > 0"),
    (lambda d: _edit_statistics(d, lambda a: a.update(obs_mean=a["obs_mean"][:-1],
                                                       obs_var=a["obs_var"][:-1])),
     "obs_mean: statistics of 28 observations, the model's are (29,)"),
], ids=["files", "features-int", "features-unknown", "scale-text", "observer", "gains",
        "nested", "epsilon", "obs-length"])
def test_a_hostile_residual_config_is_a_clear_error(residual_dir, tmp_path, damage, fragment):
    """Issue 27, 7: on the safe model path these were AttributeError, TypeError,
    RecursionError, NaN then a torch error, or a broadcast error / silently absorbed."""
    damage(residual_dir)
    with pytest.raises(ValueError) as err:
        _evaluate(residual_dir, tmp_path)
    assert fragment in str(err.value), err.value
    assert len(str(err.value)) < 500
