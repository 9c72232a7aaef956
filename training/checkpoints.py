"""Crash-safe checkpoints and model directories for the training scripts.

Shared by ``train_residual.py``, ``train_leader.py`` and ``evaluate.py``.

Writing.  Every file goes to a temporary file in its own directory (``<name>.<random>.tmp``),
is flushed and ``fsync``ed, then renamed over the final name with ``os.replace`` (atomic on
POSIX and Windows), and the directory is ``fsync``ed so the rename itself survives a power
loss (POSIX only).  A checkpoint is ``model_<steps>.zip`` (+ ``vecnormalize_<steps>.npz``)
written that way, then ``latest.json`` naming those files with their sizes and SHA-256,
written the same way and last: whatever instant a run is killed at, ``latest.json`` names a
complete set (the previous one until the new ``latest.json`` is in place).  Older checkpoint
files and stale temporary files are deleted only after that.  A model directory (``final/``,
``--save-to``) is the same with fixed names and ``config.json`` last.

Data only.  Loading a checkpoint or model directory never runs code from it, so a model
received from someone else is safe to evaluate.  The ``VecNormalize`` statistics are plain
arrays in an ``.npz`` read with ``allow_pickle=False`` (:func:`vecnormalize_arrays`), never a
pickle; an old ``vecnormalize.pkl`` is refused (:func:`convert_vecnormalize_pickle` converts a
trusted one).  SB3's ``model.zip`` keeps its weights in ``torch.load(weights_only=True)``
files, but its ``data`` member holds cloudpickled objects (spaces, schedules, the policy
class) that ``PPO.load`` would unpickle: :func:`load_model` hands SB3 a replacement for every
one of them (:func:`safe_custom_objects`), so nothing is unpickled, and refuses a model with
any other pickled entry.

Reading.  :func:`read_latest`, :func:`load_model`, :func:`load_vecnormalize` and
:func:`read_json` check what they read (JSON syntax and fields, files present, size and
SHA-256 when recorded, zip structure and CRCs, array names, shapes and dtypes) and raise
:class:`CheckpointError`, a ``ValueError`` whose message starts with the offending file's
path, instead of an exception from deep inside zipfile, pickle or SB3.  :func:`run_cli` turns
it into ``error: <path>: ...`` on stderr and exit status 2.

Never rewritten.  A file that ``latest.json`` or a model directory's ``config.json`` names
is never written again: a new save picks a free name (``model_768_1.zip``,
``policy_1.npz``), switches the pointer atomically, and only then deletes the old files, so a
reader, or a resume after a kill at any instant, always finds the set the pointer names.

One training run per output directory: :func:`run_lock` makes a second run refuse.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import re
import secrets
import sys
from pathlib import Path

import numpy as np

from formation_env.checks import short as _short

LATEST = "latest.json"
FORMAT = 2  # 2: VecNormalize statistics as .npz (1: a pickle, refused)
VECNORM_FILE = "vecnormalize.npz"
_MODEL_DIR_FILE = re.compile(r"^(policy|vecnormalize)(_\d+)?\.npz$")  # what save_model_dir writes
_CHECKPOINT_FILE = re.compile(r"^(model|vecnormalize)_\d+(_\d+)?\.(zip|pkl|npz)$")

# Test hook (tests/test_checkpoints.py), off unless set: "<n>:<stage>" SIGKILLs this process
# during its n-th checkpoint (1-based, counted per process), after the temporary file of
# <stage> (model, vecnormalize or latest) has been written and before it is renamed, or at
# "prune" (latest.json switched, the old files not yet deleted); the stages of the n-th model
# directory are "dir:policy", "dir:vecnormalize", "dir:config" and "dir:prune".
# "<n>:<stage>:<seconds>" sleeps there instead, for a test to kill the process from outside.
KILL_HOOK = "FORMATION_ENV_CHECKPOINT_KILL"
_checkpoints_started = 0
_model_dirs_started = 0


class CheckpointError(ValueError):
    """A missing, truncated or corrupted checkpoint or model file; the message starts with
    the file's path."""


# --- writing -------------------------------------------------------------------------------------


def fsync_dir(directory) -> None:
    """Make renames in ``directory`` durable (POSIX; a no-op where directories cannot be
    opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path, write, stage: str | None = None) -> str:
    """Write ``path`` through a temporary file in the same directory: ``write(f)`` fills the
    open binary file ``f``; it is fsynced and ``os.replace``d over ``path``, then the directory
    is fsynced.  Returns the SHA-256 of the written bytes.  On an exception the temporary file
    is removed and ``path`` is untouched; an ``OSError`` (disk full, a file-size limit, no
    permission) becomes a :class:`CheckpointError` naming ``path``."""
    path = Path(path)
    try:
        fd, tmp = _create_temp(path)
    except OSError as e:
        raise _write_error(path, e) from e
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        digest = sha256(tmp)
        if stage is not None:
            _test_hook(stage)
        os.replace(tmp, path)
    except BaseException as e:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(e, OSError):
            raise _write_error(path, e) from e
        raise
    fsync_dir(path.parent)
    return digest


def _write_error(path: Path, e: OSError) -> CheckpointError:
    import errno

    why = {errno.ENOSPC: "the disk is full", errno.EFBIG: "over the file-size limit",
           errno.EDQUOT: "over the disk quota"}.get(e.errno, e.strerror or str(e))
    return CheckpointError(f"{path}: cannot write: {why} ({type(e).__name__} "
                           f"{errno.errorcode.get(e.errno, e.errno)}); the files written "
                           f"before it are unchanged")


def _create_temp(path: Path):
    """A new ``<name>.<random>.tmp`` next to ``path``, mode 0666 minus the umask (unlike
    ``tempfile.mkstemp``'s 0600, so checkpoints get the permissions of ordinary files)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = path.with_name(f"{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            return os.open(tmp, flags, 0o666), tmp
        except FileExistsError:
            continue


def _test_hook(stage: str) -> None:
    spec = os.environ.get(KILL_HOOK)
    if not spec:
        return
    n, *where = spec.split(":")
    pause = where.pop() if len(where) > 1 and where[-1].replace(".", "", 1).isdigit() else ""
    count = _model_dirs_started if stage.startswith("dir:") else _checkpoints_started
    if int(n) != count or ":".join(where) != stage:
        return
    if pause:
        import time

        time.sleep(float(pause))
        return
    import signal

    os.kill(os.getpid(), getattr(signal, "SIGKILL", signal.SIGTERM))


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _json_bytes(obj) -> bytes:
    return (json.dumps(obj, indent=1) + "\n").encode()


def save_checkpoint(ckpt_dir, model, vecnormalize=None, **extra) -> dict:
    """``model_<steps>.zip`` (+ ``vecnormalize_<steps>.npz``), then ``latest.json`` naming
    them, then the older checkpoint files and stale temporary files are deleted.  A file
    ``latest.json`` names is never rewritten: if the name is taken (resuming a finished run
    saves the same step count again) the new file is ``model_<steps>_<k>.zip``.  ``extra``
    (JSON-serialisable) goes into ``latest.json``.  Returns its content.  A failed write (disk
    full, size limit) is a :class:`CheckpointError` naming the file; the previous checkpoint
    stays as it was and the new files are removed."""
    global _checkpoints_started
    _checkpoints_started += 1
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        fsync_dir(ckpt_dir.parent)
    steps = int(model.num_timesteps)
    keep = _latest_names(ckpt_dir)
    files = {"model": _fresh_name(ckpt_dir, f"model_{steps}.zip", keep)}
    if vecnormalize is not None:
        files["vecnormalize"] = _fresh_name(ckpt_dir, f"vecnormalize_{steps}.npz", keep)
    digests = {}
    try:
        digests[files["model"]] = atomic_write(ckpt_dir / files["model"], model.save, "model")
        if vecnormalize is not None:
            digests[files["vecnormalize"]] = atomic_write(
                ckpt_dir / files["vecnormalize"], _npz_writer(vecnormalize), "vecnormalize")
        info = dict(format=FORMAT, num_timesteps=steps, model=files["model"],
                    vecnormalize=files.get("vecnormalize"),
                    files={name: dict(size=(ckpt_dir / name).stat().st_size, sha256=digest)
                           for name, digest in digests.items()},
                    **extra)
        atomic_write(ckpt_dir / LATEST, lambda f: f.write(_json_bytes(info)), "latest")
    except CheckpointError as e:
        for name in digests:  # complete but named by nothing: free the space
            (ckpt_dir / name).unlink(missing_ok=True)
        kept = f"{ckpt_dir / LATEST} still names {sorted(keep)}" if keep else "no checkpoint"
        raise CheckpointError(f"{e}; {kept}") from e
    _test_hook("prune")
    for p in ckpt_dir.iterdir():  # only now: latest.json names the new, complete set
        if (_CHECKPOINT_FILE.match(p.name) and p.name not in digests) or p.name.endswith(".tmp"):
            p.unlink(missing_ok=True)
    return info


def _latest_names(ckpt_dir: Path) -> set:
    """The files ``latest.json`` names now (never to be rewritten), or none."""
    try:
        info = json.loads((ckpt_dir / LATEST).read_text())
    except (OSError, ValueError, RecursionError):
        return set()
    if not isinstance(info, dict):
        return set()
    names = {info.get("model"), info.get("vecnormalize")}
    if isinstance(info.get("files"), dict):
        names |= set(info["files"])
    return {n for n in names if isinstance(n, str) and Path(n).name == n}


@contextlib.contextmanager
def run_lock(out_dir):
    """Hold ``out_dir/.run.lock`` for one training run: a second run on the same directory
    (which would prune the first one's checkpoints) is refused with a
    :class:`CheckpointError`.  An OS lock (``flock``): released when the process ends, however
    it ends, so a killed run leaves no stale lock.  POSIX only (a no-op elsewhere)."""
    try:
        import fcntl
    except ImportError:  # Windows
        yield
        return
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(out_dir / ".run.lock", os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        raise CheckpointError(f"{out_dir}: cannot create the run lock: {e}") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            raise CheckpointError(f"{out_dir}: another training run (pid {other}) is using "
                                  f"this --out-dir; wait for it to end, or pass another "
                                  f"--out-dir") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


def save_model_dir(directory, model, config: dict, vecnormalize=None,
                   vecnormalize_file=None) -> dict:
    """A data-only model directory (:func:`load_model_dir`): the policy's weights as
    ``policy.npz``, (+ ``vecnormalize.npz``), then ``config.json`` describing them (algorithm,
    spaces, hyperparameters under ``"policy"``; sizes and SHA-256 under ``"files"``).  A
    directory that already holds a model keeps it intact until the new ``config.json`` is in
    place: files it names are never rewritten (the new ones get fresh names), and only then
    are they deleted.  ``vecnormalize_file``: the name of statistics already in ``directory``
    to keep as they are (converting a directory), instead of ``vecnormalize``."""
    global _model_dirs_started
    _model_dirs_started += 1
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    keep = _names_in_use(directory)
    weights = _fresh_name(directory, "policy.npz", keep)
    arrays = policy_arrays(model)
    files = {weights: atomic_write(directory / weights, lambda f: np.savez(f, **arrays),
                                   "dir:policy")}
    vn_name = vecnormalize_file
    if vn_name is not None:
        files[vn_name] = sha256(directory / vn_name)
    elif vecnormalize is not None:
        vn_name = _fresh_name(directory, VECNORM_FILE, keep)
        files[vn_name] = atomic_write(directory / vn_name, _npz_writer(vecnormalize),
                                      "dir:vecnormalize")
    config = dict(config, policy=dict(policy_description(model), weights=weights,
                                      vecnormalize=vn_name),
                  files={name: dict(size=(directory / name).stat().st_size, sha256=digest)
                         for name, digest in files.items()})
    atomic_write(directory / "config.json", lambda f: f.write(_json_bytes(config)), "dir:config")
    _test_hook("dir:prune")
    for p in directory.iterdir():  # only now: config.json names the new, complete set
        if p.name not in files and (p.name in keep or _MODEL_DIR_FILE.match(p.name)
                                    or p.name.endswith(".tmp") or p.name == "model.zip"):
            p.unlink(missing_ok=True)
    return config


def _names_in_use(directory: Path) -> set:
    """The files ``directory/config.json`` names (those a reader may be loading), or none."""
    try:
        cfg = json.loads((directory / "config.json").read_text())
    except (OSError, ValueError, RecursionError):
        return set()
    if not isinstance(cfg, dict):
        return set()
    names = set(cfg.get("files") or {}) if isinstance(cfg.get("files"), dict) else set()
    pol = cfg.get("policy")
    if isinstance(pol, dict):
        names |= {v for k, v in pol.items() if k in ("weights", "vecnormalize")
                  and isinstance(v, str)}
    return {n for n in names if isinstance(n, str) and Path(n).name == n}


def _fresh_name(directory: Path, name: str, taken) -> str:
    """``name`` if no file has it and nothing names it, else ``<stem>_<k><suffix>`` with the
    smallest free ``k``: a file a pointer names is never rewritten."""
    stem, suffix = name.rsplit(".", 1)
    candidate, k = name, 0
    while candidate in taken or (directory / candidate).exists():
        k += 1
        candidate = f"{stem}_{k}.{suffix}"
    return candidate


# --- models as data: weights in an .npz, everything else in JSON ---------------------------------

# hyperparameters an SB3 PPO / MaskablePPO model is rebuilt with, and their JSON types
_HYPER = dict(n_envs=int, n_steps=int, batch_size=int, n_epochs=int, gamma=float,
              gae_lambda=float, ent_coef=float, vf_coef=float, max_grad_norm=float,
              learning_rate=float, clip_range=float, clip_range_vf=(float, type(None)),
              normalize_advantage=bool, target_kl=(float, type(None)), use_sde=bool,
              sde_sample_freq=int, seed=(int, type(None)), num_timesteps=int,
              _total_timesteps=int, _n_updates=int)
_ALGORITHMS = ("PPO", "MaskablePPO")
_MAX_UNITS, _MAX_LAYERS, _MAX_DIM = 1 << 14, 32, 1 << 20


def space_description(space) -> dict:
    """A Box or Discrete space as JSON."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return dict(type="Discrete", n=int(space.n), start=int(space.start))
    if isinstance(space, spaces.Box):
        return dict(type="Box", shape=list(space.shape), dtype=str(space.dtype),
                    low=np.asarray(space.low, np.float64).ravel().tolist(),
                    high=np.asarray(space.high, np.float64).ravel().tolist())
    raise ValueError(f"space: only Box and Discrete spaces can be saved as data, got {space}")


def _space_from(desc, where: str):
    from gymnasium import spaces

    if not isinstance(desc, dict):
        raise CheckpointError(f"{where}: expected an object, got {_short(desc)}")
    if desc.get("type") == "Discrete":
        n, start = desc.get("n"), desc.get("start", 0)
        if not (_is_int(n) and 0 < n <= _MAX_DIM and _is_int(start) and abs(start) <= _MAX_DIM):
            raise CheckpointError(f"{where}: n, start: expected integers (0 < n <= {_MAX_DIM}), "
                                  f"got {_short(n)}, {_short(start)}")
        return spaces.Discrete(n, start=start)
    if desc.get("type") == "Box":
        shape, dtype = desc.get("shape"), desc.get("dtype")
        if not (isinstance(shape, list) and len(shape) <= 8 and all(
                _is_int(d) and 0 < d <= _MAX_DIM for d in shape)
                and 0 < int(np.prod(shape)) <= _MAX_DIM):
            raise CheckpointError(f"{where}: shape: expected a list of positive integers, got "
                                  f"{_short(shape)}")
        if dtype not in ("float32", "float64"):
            raise CheckpointError(f"{where}: dtype: expected float32 or float64, got "
                                  f"{_short(dtype)}")
        bounds = []
        for key in ("low", "high"):
            v = desc.get(key)
            if not (isinstance(v, list) and len(v) == int(np.prod(shape)) and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in v)):
                raise CheckpointError(f"{where}: {key}: expected {int(np.prod(shape))} numbers")
            a = np.asarray(v, np.float64).reshape(shape)
            if np.isnan(a).any():
                raise CheckpointError(f"{where}: {key}: NaN")
            bounds.append(a)
        if (bounds[0] > bounds[1]).any():
            raise CheckpointError(f"{where}: low > high")
        return spaces.Box(bounds[0].astype(dtype), bounds[1].astype(dtype), dtype=dtype)
    raise CheckpointError(f"{where}: type: expected 'Box' or 'Discrete', got "
                          f"{_short(desc.get('type'))}")


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def policy_description(model) -> dict:
    """What, besides the weights, rebuilds ``model`` (an SB3 PPO or MaskablePPO) for acting
    and for further training: plain JSON."""
    name = type(model).__name__
    if name not in _ALGORITHMS:
        raise ValueError(f"model: only {_ALGORITHMS} are saved as data, got {name}")
    hyper = {}
    for key in _HYPER:
        value = getattr(model, key)
        if key in ("clip_range", "clip_range_vf") and callable(value):
            value = float(value(1.0))
        elif key == "learning_rate" and callable(value):
            value = float(value(1.0))
        hyper[key] = value.item() if isinstance(value, np.generic) else value
    return dict(format=3, algorithm=name, policy_kwargs=_plain_policy_kwargs(model.policy_kwargs),
                observation_space=space_description(model.observation_space),
                action_space=space_description(model.action_space), hyperparameters=hyper)


def _plain_policy_kwargs(kwargs) -> dict:
    out = {}
    for key, value in (kwargs or {}).items():
        if key not in ("net_arch", "log_std_init"):
            raise ValueError(f"policy_kwargs: {key!r} cannot be saved as data (only net_arch "
                             f"and log_std_init)")
        out[key] = value
    return out


def _check_policy_kwargs(kwargs, where: str) -> dict:
    if not isinstance(kwargs, dict) or set(kwargs) - {"net_arch", "log_std_init"}:
        raise CheckpointError(f"{where}: expected an object with net_arch and log_std_init "
                              f"only, got {_short(kwargs)}")

    def layers(v):
        return isinstance(v, list) and len(v) <= _MAX_LAYERS and all(
            _is_int(u) and 0 < u <= _MAX_UNITS for u in v)

    arch = kwargs.get("net_arch")
    if arch is not None and not (layers(arch) or (isinstance(arch, dict) and set(arch) <= {
            "pi", "vf"} and all(layers(v) for v in arch.values()))):
        raise CheckpointError(f"{where}: net_arch: expected a list of layer sizes (1 to "
                              f"{_MAX_UNITS}) or {{'pi': [...], 'vf': [...]}}, got "
                              f"{_short(arch)}")
    std = kwargs.get("log_std_init")
    if std is not None and not (isinstance(std, (int, float)) and not isinstance(std, bool)
                                and abs(std) <= 20):
        raise CheckpointError(f"{where}: log_std_init: expected a number in [-20, 20], got "
                              f"{_short(std)}")
    return dict(kwargs)


def policy_arrays(model) -> dict:
    """The policy's ``state_dict`` as float arrays (what ``policy.npz`` holds)."""
    return {k: v.detach().cpu().numpy() for k, v in model.policy.state_dict().items()}


def is_model_dir(directory) -> bool:
    """``directory`` looks like a model directory: it has a ``config.json`` (checked when the
    model is loaded, :func:`model_dir_policy`) or an earlier version's ``model.zip`` (refused
    on loading, with the command converting it)."""
    directory = Path(directory)
    return (directory / "model.zip").is_file() or (directory / "config.json").is_file()


def model_dir_policy(directory, config=None) -> dict:
    """The checked ``"policy"`` entry of ``directory/config.json`` (names, spaces,
    hyperparameters), with ``weights_path`` and ``vecnormalize_path`` (or None) added."""
    directory = Path(directory)
    cfg_path = directory / "config.json"
    config = read_json(cfg_path) if config is None else config
    pol = config.get("policy")
    if pol is None:
        if (directory / "model.zip").exists():
            raise CheckpointError(f"{directory / 'model.zip'}: an SB3 archive of an earlier "
                                  f"version (its 'data' holds pickles); convert it to data with: "
                                  f"python training/checkpoints.py convert {directory}")
        raise CheckpointError(f"{cfg_path}: no 'policy' entry (not a model directory)")
    if not isinstance(pol, dict):
        raise CheckpointError(f"{cfg_path}: policy: expected an object, got {_short(pol)}")
    if pol.get("format") != 3:
        raise CheckpointError(f"{cfg_path}: policy.format: expected 3, got "
                              f"{_short(pol.get('format'))}")
    if pol.get("algorithm") not in _ALGORITHMS:
        raise CheckpointError(f"{cfg_path}: policy.algorithm: expected one of {_ALGORITHMS}, "
                              f"got {_short(pol.get('algorithm'))}")
    files = config.get("files", {})  # none: written before records existed; content checked
    if not isinstance(files, dict):
        raise CheckpointError(f"{cfg_path}: files: expected an object of file records, got "
                              f"{_short(files)}")
    out = dict(pol)
    for key, required in (("weights", True), ("vecnormalize", False)):
        name = pol.get(key)
        if name is None and not required:
            out[key + "_path"] = None
            continue
        if not isinstance(name, str) or not name or Path(name).name != name or not (
                name.endswith(".npz")):
            raise CheckpointError(f"{cfg_path}: policy.{key}: expected an .npz file name in "
                                  f"{directory}, got {_short(name)}")
        verify_file(directory / name, files.get(name), cfg_path)
        out[key + "_path"] = directory / name
    hyper = pol.get("hyperparameters")
    if not isinstance(hyper, dict):
        raise CheckpointError(f"{cfg_path}: policy.hyperparameters: expected an object")
    for key, types in _HYPER.items():
        v = hyper.get(key)
        types = types if isinstance(types, tuple) else (types,)
        ok = any(isinstance(v, t) and (t is not int or not isinstance(v, bool)) for t in types)
        if float in types and _is_int(v):
            ok = True
        if ok and isinstance(v, (int, float)) and not isinstance(v, bool):
            ok = abs(v) < 2 ** 62 and bool(np.isfinite(float(v)))
        if not ok:
            raise CheckpointError(f"{cfg_path}: policy.hyperparameters.{key}: expected "
                                  f"{'/'.join(t.__name__ for t in types)}, got {_short(v)}")
    for key in ("n_envs", "n_steps", "batch_size", "n_epochs"):
        if not 0 < hyper[key] <= 1 << 24:
            raise CheckpointError(f"{cfg_path}: policy.hyperparameters.{key}: expected 1 to "
                                  f"{1 << 24}, got {hyper[key]}")
    out["hyperparameters"] = {k: hyper[k] for k in _HYPER}
    out["policy_kwargs"] = _check_policy_kwargs(pol.get("policy_kwargs", {}),
                                                f"{cfg_path}: policy.policy_kwargs")
    out["observation_space"] = _space_from(pol.get("observation_space"),
                                           f"{cfg_path}: policy.observation_space")
    out["action_space"] = _space_from(pol.get("action_space"),
                                      f"{cfg_path}: policy.action_space")
    return out


def _same_space(a, b) -> bool:
    if type(a).__name__ != type(b).__name__ or a.shape != b.shape:
        return False
    if hasattr(a, "n"):
        return int(a.n) == int(b.n) and int(a.start) == int(b.start)
    return bool(np.array_equal(a.low, b.low) and np.array_equal(a.high, b.high))


def load_model_dir(cls, directory, env=None, observation_space=None, action_space=None,
                   device="cpu", config=None):
    """An SB3 ``cls`` (PPO or MaskablePPO) model rebuilt from a data-only model directory:
    nothing is unpickled (the weights are an ``.npz`` read with ``allow_pickle=False``, the
    rest is checked JSON).  The spaces are the model's own, and must equal ``env``'s (or the
    ones given).  Any failure is a :class:`CheckpointError` naming the file."""
    import torch

    directory = Path(directory)
    cfg_path = directory / "config.json"
    pol = model_dir_policy(directory, config)
    if pol["algorithm"] != cls.__name__:
        raise CheckpointError(f"{cfg_path}: policy.algorithm: the model is a "
                              f"{pol['algorithm']}, asked to load it as a {cls.__name__}")
    if env is not None:
        observation_space, action_space = env.observation_space, env.action_space
    for key, given in (("observation_space", observation_space), ("action_space",
                                                                  action_space)):
        if given is not None and not _same_space(pol[key], given):
            raise CheckpointError(f"{cfg_path}: policy.{key}: the model's is {pol[key]}, this "
                                  f"env's is {given}")
    path = pol["weights_path"]
    try:
        with np.load(io.BytesIO(read_bytes(path)), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except CheckpointError:
        raise
    except Exception as e:
        raise CheckpointError(f"{path}: not readable weights (.npz of numeric arrays): "
                              f"{type(e).__name__}: {_short(str(e), 200)}") from e
    hyper = dict(pol["hyperparameters"])
    steps = {k: hyper.pop(k) for k in ("num_timesteps", "_total_timesteps", "_n_updates")}
    model = cls("MlpPolicy", env=env, device=device, _init_setup_model=False)
    model.__dict__.update(hyper, policy_kwargs=pol["policy_kwargs"],
                          observation_space=pol["observation_space"],
                          action_space=pol["action_space"])
    if env is not None:
        model.n_envs = env.num_envs
    model._setup_model()
    model.__dict__.update(steps)
    state = model.policy.state_dict()
    if set(arrays) != set(state):
        raise CheckpointError(f"{path}: arrays {_short(sorted(set(arrays) ^ set(state)), 200)} "
                              f"do not match the policy config.json describes")
    for k, a in arrays.items():
        if a.dtype.kind != "f" or a.shape != tuple(state[k].shape) or not np.isfinite(a).all():
            raise CheckpointError(f"{path}: {k}: expected finite floats of shape "
                                  f"{tuple(state[k].shape)}, got {a.dtype} {a.shape}")
    model.policy.load_state_dict({k: torch.as_tensor(a.astype(np.float32)) for k, a in
                                  arrays.items()}, strict=True)
    return model


def export_zip(cls, directory, out, env=None) -> Path:
    """The SB3 ``model.zip`` of a data-only model directory, built on demand (for tools that
    want SB3's own format; the optimizer state is fresh)."""
    model = load_model_dir(cls, directory, env=env)
    out = Path(out)
    atomic_write(out, model.save)
    return out


def _spaces_from_data(data: dict, path: Path):
    """The spaces of an SB3 ``data`` member, from its plain-text fields (never unpickled)."""
    from gymnasium import spaces

    out = []
    for key in ("observation_space", "action_space"):
        rec = data.get(key) or {}
        kind = str(rec.get(":type:", ""))
        if kind.endswith("Discrete'>"):
            out.append(spaces.Discrete(int(rec["n"]), start=int(rec.get("start", 0))))
        elif kind.endswith("Box'>"):
            shape = tuple(json.loads(str(rec["_shape"]).replace("(", "[").replace(")", "]")
                                     .replace(",]", "]")))
            bounds = [np.array(str(rec[k]).replace("[", " ").replace("]", " ").split(),
                               dtype=rec["dtype"]).reshape(shape) for k in ("low", "high")]
            out.append(spaces.Box(*bounds, dtype=rec["dtype"]))
        else:
            raise CheckpointError(f"{path}: {key}: cannot convert a {kind}")
    return out


def convert_model_zip(directory) -> None:
    """An earlier version's ``model.zip`` of a model directory -> the data-only format
    (``policy.npz`` + ``config.json``), through :func:`load_model` (nothing unpickled); the
    weights are copied exactly, so the policy acts identically."""
    directory = Path(directory)
    cls = _algorithm_class(directory / "model.zip")
    config = read_json(directory / "config.json")
    files = dict(config.get("files") or {})
    obs_space, act_space = _spaces_from_data(_model_data(directory / "model.zip"),
                                             directory / "model.zip")
    model = load_model(cls, directory / "model.zip", files.get("model.zip"),
                       directory / "config.json", observation_space=obs_space,
                       action_space=act_space, device="cpu")
    vn = None
    if (directory / VECNORM_FILE).exists():  # kept as it is, once checked
        read_vecnormalize(directory / VECNORM_FILE, files.get(VECNORM_FILE),
                          directory / "config.json")
        vn = VECNORM_FILE
    config.pop("files", None)
    save_model_dir(directory, model, config, vecnormalize_file=vn)


def _algorithm_class(path: Path):
    policy = str((_model_data(path).get("policy_class") or {}).get("__module__", ""))
    if policy.startswith("sb3_contrib.common.maskable"):
        from sb3_contrib import MaskablePPO

        return MaskablePPO
    from stable_baselines3 import PPO

    return PPO


# --- reading -------------------------------------------------------------------------------------


def read_bytes(path: Path) -> bytes:
    """The bytes of ``path``, or a :class:`CheckpointError` naming it."""
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no such file") from None
    except OSError as e:
        raise CheckpointError(f"{path}: cannot read: {e}") from e


def read_json(path) -> dict:
    """A JSON object from ``path`` (at most 16 MiB, nested at most a few hundred levels), or a
    :class:`CheckpointError` naming it."""
    path = Path(path)
    try:
        text = read_bytes(path).decode()
    except UnicodeDecodeError as e:
        raise CheckpointError(f"{path}: not UTF-8 text (corrupted?): {e}") from e
    if not text.strip():
        raise CheckpointError(f"{path}: empty file (truncated?)")
    if len(text) > 1 << 24:
        raise CheckpointError(f"{path}: larger than 16 MiB; not a config or checkpoint record")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON (truncated or corrupted?): {e}") from e
    except RecursionError:
        raise CheckpointError(f"{path}: nested too deeply") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a JSON object, got {type(obj).__name__}")
    return obj


def has_checkpoint(ckpt_dir) -> bool:
    return (Path(ckpt_dir) / LATEST).exists()


def read_latest(ckpt_dir) -> dict:
    """``latest.json`` of ``ckpt_dir``, checked: the files it names exist and match their
    recorded size and SHA-256.  Adds ``model_path`` and ``vecnormalize_path`` (or None)."""
    ckpt_dir = Path(ckpt_dir)
    path = ckpt_dir / LATEST
    if not path.exists():
        raise CheckpointError(f"{path}: no checkpoint to resume from (run without --resume "
                              f"to start a new run)")
    info = read_json(path)
    steps = info.get("num_timesteps")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
        raise CheckpointError(f"{path}: num_timesteps: expected an integer >= 0, got {steps!r}")
    for key, required in (("model", True), ("vecnormalize", False)):
        name = info.get(key)
        if name is None and not required:
            info[key + "_path"] = None
            continue
        if not isinstance(name, str) or not name or Path(name).name != name:
            raise CheckpointError(f"{path}: {key}: expected a file name in {ckpt_dir}, "
                                  f"got {name!r}")
        target = ckpt_dir / name
        if not target.is_file():
            raise CheckpointError(f"{target}: missing (named by {path})")
        verify_file(target, (info.get("files") or {}).get(name), path)
        info[key + "_path"] = target
    return info


def verify_file(path, record, recorded_in) -> None:
    """Check ``path`` against ``record`` (``{"size": ..., "sha256": ...}``, from
    ``recorded_in``); no record, no check (files written before records existed)."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: missing (named by {recorded_in})")
    if not isinstance(record, dict):
        return
    size = path.stat().st_size
    if "size" in record and size != record["size"]:
        raise CheckpointError(f"{path}: {size} bytes, {recorded_in} records {record['size']} "
                              f"(truncated or replaced)")
    if "sha256" in record and sha256(path) != record["sha256"]:
        raise CheckpointError(f"{path}: SHA-256 differs from the one recorded in {recorded_in} "
                              f"(corrupted or replaced)")


def check_zip(path) -> None:
    """``path`` is a complete SB3 model archive: a zip with intact CRCs and a ``data``
    member."""
    import zipfile

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path}: empty file (truncated model archive)")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a zip archive (truncated or corrupted model file)")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            names = set(z.namelist())
    except Exception as e:  # BadZipFile, EOFError, zlib.error, ... from a damaged archive
        raise CheckpointError(f"{path}: damaged zip archive: {type(e).__name__}: {e}") from e
    if bad is not None:
        raise CheckpointError(f"{path}: member {bad!r} fails its CRC check (corrupted)")
    if "data" not in names:
        raise CheckpointError(f"{path}: not a complete SB3 model archive (no 'data' member; "
                              f"truncated?)")


# The pickled entries of an SB3 ``data`` member and what replaces each: never unpickled.
# Buffers and last observations are rebuilt by ``learn``; the schedules are parsed from their
# recorded text; the policy class is the algorithm's own MlpPolicy; spaces come from the caller.
_RESET_ON_LEARN = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
                   "ep_success_buffer", "rollout_buffer_class")
_SCHEDULES = ("clip_range", "clip_range_vf", "lr_schedule")
_CONSTANT = re.compile(r"^ConstantSchedule\(val=([-+0-9.eE]+|inf|nan)\)$")


def _model_data(path: Path) -> dict:
    import zipfile

    try:
        with zipfile.ZipFile(path) as z:
            return json.loads(z.read("data").decode())
    except Exception as e:
        raise CheckpointError(f"{path}: unreadable 'data' member: {type(e).__name__}: {e}") from e


def _space_matches(space, record) -> bool:
    """``space`` has the shape (and, for ``Discrete``, the ``n``) recorded in plain text."""
    shape, n = record.get("_shape"), record.get("n")
    if shape is not None and str(list(shape) if isinstance(shape, list) else shape) != str(
            list(space.shape)):
        return False
    return n is None or str(n) == str(getattr(space, "n", None))


def safe_custom_objects(cls, path, observation_space, action_space) -> dict:
    """``custom_objects`` for ``cls.load(path)`` replacing every pickled entry of the model's
    ``data`` member, so SB3 unpickles nothing; a :class:`CheckpointError` for an entry with no
    safe replacement, or spaces that differ from the model's."""
    from stable_baselines3.common.utils import FloatSchedule

    path = Path(path)
    out = {}
    for key, value in _model_data(path).items():
        if not (isinstance(value, dict) and ":serialized:" in value):
            continue
        if key in _RESET_ON_LEARN:
            out[key] = None
        elif key == "policy_class":
            out[key] = cls.policy_aliases["MlpPolicy"]
        elif key in _SCHEDULES:
            m = _CONSTANT.match(str(value.get("value_schedule", "")))
            if m is None:
                raise CheckpointError(f"{path}: {key}: only constant schedules load without "
                                      f"unpickling; got {value.get(':type:')}")
            out[key] = FloatSchedule(float(m.group(1)))
        elif key in ("observation_space", "action_space"):
            space = observation_space if key == "observation_space" else action_space
            if space is None:
                raise CheckpointError(f"{path}: {key}: give the env (or its spaces) to load "
                                      f"this model without unpickling")
            if not _space_matches(space, value):
                raise CheckpointError(f"{path}: {key}: the model's is {value.get(':type:')} "
                                      f"of shape {value.get('_shape')}, this env's is {space}")
            out[key] = space
        else:
            raise CheckpointError(f"{path}: entry {key!r} is a pickled object ("
                                  f"{value.get(':type:')}); loading it could run code, refused")
    return out


def load_model(cls, path, record=None, recorded_in=None, env=None, observation_space=None,
               action_space=None, **kwargs):
    """``cls.load(path, env=env, **kwargs)`` (an SB3 algorithm class) after checking the file,
    with nothing unpickled (:func:`safe_custom_objects`; the spaces are ``env``'s, or the ones
    given); any failure is a :class:`CheckpointError` naming it."""
    path = Path(path)
    if record is not None:
        verify_file(path, record, recorded_in)
    check_zip(path)
    if env is not None:
        observation_space, action_space = env.observation_space, env.action_space
    custom = safe_custom_objects(cls, path, observation_space, action_space)
    try:
        return cls.load(path, env=env, custom_objects=custom, **kwargs)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot load as a {cls.__name__} model: "
                              f"{type(e).__name__}: {e}") from e


# --- VecNormalize statistics as plain arrays -----------------------------------------------------

_VN_ARRAYS = ("obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count")
_VN_SCALARS = ("clip_obs", "clip_reward", "gamma", "epsilon")
_VN_FLAGS = ("norm_obs", "norm_reward")


def vecnormalize_arrays(vn) -> dict:
    """The statistics and settings of an SB3 ``VecNormalize`` as named NumPy arrays (what the
    ``.npz`` holds); a Box observation space only."""
    if not hasattr(vn.obs_rms, "mean"):
        raise ValueError("vecnormalize: only Box observation spaces are supported")
    return dict(format=np.array(FORMAT),
                obs_mean=vn.obs_rms.mean, obs_var=vn.obs_rms.var,
                obs_count=np.array(vn.obs_rms.count, dtype=np.float64),
                ret_mean=np.asarray(vn.ret_rms.mean, dtype=np.float64),
                ret_var=np.asarray(vn.ret_rms.var, dtype=np.float64),
                ret_count=np.array(vn.ret_rms.count, dtype=np.float64),
                **{k: np.array(float(getattr(vn, k))) for k in _VN_SCALARS},
                **{k: np.array(bool(getattr(vn, k))) for k in _VN_FLAGS})


def _npz_writer(vn):
    arrays = vecnormalize_arrays(vn)
    return lambda f: np.savez(f, **arrays)


def read_vecnormalize(path, record=None, recorded_in=None) -> dict:
    """The arrays of a ``vecnormalize.npz`` (see :func:`vecnormalize_arrays`), checked: names,
    numeric dtypes, shapes, finite values, non-negative variances; never unpickled."""
    path = Path(path)
    if record is not None:
        verify_file(path, record, recorded_in)
    if path.suffix == ".pkl":
        raise CheckpointError(f"{path}: a pickle, which loading could let run code; refused "
                              f"(convert a model directory you trust with: python "
                              f"training/checkpoints.py convert DIR)")
    data = read_bytes(path)
    if not data:
        raise CheckpointError(f"{path}: empty file (truncated VecNormalize statistics)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # BadZipFile, ValueError (object arrays need pickle), EOFError, ...
        raise CheckpointError(f"{path}: not readable VecNormalize statistics (.npz of numeric "
                              f"arrays; truncated or corrupted?): {type(e).__name__}: {e}") from e
    missing = [k for k in (*_VN_ARRAYS, *_VN_SCALARS, *_VN_FLAGS) if k not in arrays]
    if missing:
        raise CheckpointError(f"{path}: missing arrays {missing}")
    for k in (*_VN_ARRAYS, *_VN_SCALARS):
        a = arrays[k]
        if a.dtype.kind not in "iuf" or not np.isfinite(a).all():
            raise CheckpointError(f"{path}: {k}: expected finite numbers, got dtype {a.dtype}")
    if arrays["obs_mean"].ndim != 1 or arrays["obs_var"].shape != arrays["obs_mean"].shape:
        raise CheckpointError(f"{path}: obs_mean and obs_var: expected two vectors of one "
                              f"length, got shapes {arrays['obs_mean'].shape} and "
                              f"{arrays['obs_var'].shape}")
    if (arrays["obs_var"] < 0).any() or (arrays["ret_var"] < 0).any():
        raise CheckpointError(f"{path}: negative variance")
    for k in ("epsilon", "clip_obs", "clip_reward"):  # epsilon 0 and a variance 0: NaN
        if arrays[k].shape != () or not float(arrays[k]) > 0:
            raise CheckpointError(f"{path}: {k}: expected one number > 0, got "
                                  f"{_short(arrays[k].tolist())}")
    return arrays


def residual_config(config: dict, path) -> dict:
    """The residual settings of a model directory's ``config.json`` (``path``), checked:
    ``scale`` a number in (0, 10], ``features`` a comma-separated list of
    :data:`formation_env.wrappers.FEATURES`, ``base_gains`` a table or absent,
    ``base_observer`` a table of numbers or absent.  Returns ``config``."""
    from formation_env.wrappers import FEATURES

    for key in ("scale", "features"):
        if key not in config:
            raise CheckpointError(f"{path}: no {key!r} (not written by train_residual.py?)")
    scale = config["scale"]
    if not (isinstance(scale, (int, float)) and not isinstance(scale, bool)
            and 0 < scale <= 10):
        raise CheckpointError(f"{path}: scale: expected a number in (0, 10], got "
                              f"{_short(scale)}")
    features = config["features"]
    if not isinstance(features, str) or any(
            f not in FEATURES for f in (features.split(",") if features else ())):
        raise CheckpointError(f"{path}: features: expected a comma-separated list of "
                              f"{list(FEATURES)} (or \"\"), got {_short(features)}")
    for key in ("base_gains", "base_observer"):
        value = config.get(key)
        if value is not None and not isinstance(value, dict):
            raise CheckpointError(f"{path}: {key}: expected a table, got {_short(value)}")
    for k, v in (config.get("base_observer") or {}).items():
        if not (isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
                and abs(v) < 1e6):
            raise CheckpointError(f"{path}: base_observer.{k}: expected a finite number, got "
                                  f"{_short(v)}")
    return config


def statistics_fit(arrays: dict, observation_space, path) -> None:
    """The VecNormalize statistics ``arrays`` (of ``path``) are for observations of
    ``observation_space``'s shape."""
    if arrays["obs_mean"].shape != tuple(observation_space.shape):
        raise CheckpointError(f"{path}: obs_mean: statistics of {arrays['obs_mean'].shape[0]} "
                              f"observations, the model's are {observation_space.shape}")


def load_vecnormalize(path, venv, record=None, recorded_in=None):
    """An SB3 ``VecNormalize`` wrapping ``venv`` (not in training mode) with the statistics of
    ``path`` (:func:`read_vecnormalize`); any failure is a :class:`CheckpointError`."""
    from stable_baselines3.common.vec_env import VecNormalize

    a = read_vecnormalize(path, record, recorded_in)
    try:
        vn = VecNormalize(venv, training=False, norm_obs=bool(a["norm_obs"]),
                          norm_reward=bool(a["norm_reward"]),
                          **{k: float(a[k]) for k in _VN_SCALARS})
        if vn.obs_rms.mean.shape != a["obs_mean"].shape:
            raise ValueError(f"statistics for observations of shape {a['obs_mean'].shape}, "
                             f"the env's are {vn.obs_rms.mean.shape}")
    except Exception as e:
        raise CheckpointError(f"{path}: does not fit this environment: {e}") from e
    vn.obs_rms.mean, vn.obs_rms.var = a["obs_mean"].copy(), a["obs_var"].copy()
    vn.obs_rms.count = float(a["obs_count"])
    vn.ret_rms.mean, vn.ret_rms.var = a["ret_mean"].copy(), a["ret_var"].copy()
    vn.ret_rms.count = float(a["ret_count"])
    return vn


def convert_vecnormalize_pickle(pkl_path, npz_path=None) -> Path:
    """Convert a ``vecnormalize.pkl`` written by an earlier version into the ``.npz``.  This
    UNPICKLES the file: only for files you trust (your own)."""
    import pickle

    pkl_path = Path(pkl_path)
    npz_path = pkl_path.with_suffix(".npz") if npz_path is None else Path(npz_path)
    vn = pickle.loads(read_bytes(pkl_path))  # noqa: S301 -- trusted input, documented
    atomic_write(npz_path, _npz_writer(vn))
    return npz_path


def convert_model_dir(directory) -> None:
    """A model directory of an earlier version -> the data-only format: ``vecnormalize.pkl``
    (UNPICKLED: trusted directories only) -> ``vecnormalize.npz``, then ``model.zip`` ->
    ``policy.npz`` (:func:`convert_model_zip`, nothing unpickled)."""
    directory = Path(directory)
    config = read_json(directory / "config.json")
    pkl = directory / "vecnormalize.pkl"
    files = dict(config.get("files") or {})
    if pkl.exists():
        verify_file(pkl, files.get(pkl.name), directory / "config.json")
        npz = convert_vecnormalize_pickle(pkl, directory / VECNORM_FILE)
        files.pop(pkl.name, None)
        files[npz.name] = dict(size=npz.stat().st_size, sha256=sha256(npz))
        config["files"] = files
        atomic_write(directory / "config.json", lambda f: f.write(_json_bytes(config)))
        pkl.unlink()
    if (directory / "model.zip").exists():
        convert_model_zip(directory)


def load_checkpoint(ckpt_dir, cls, venv=None, **kwargs):
    """Resume from ``ckpt_dir/latest.json``: ``(info, model, vecnormalize or None)``, the
    VecNormalize wrapping ``venv`` (in training mode) and the model attached to it (or to
    ``venv`` when the checkpoint has no VecNormalize)."""
    info = read_latest(ckpt_dir)
    vn = None
    if info["vecnormalize_path"] is not None:
        vn = load_vecnormalize(info["vecnormalize_path"], venv)
        vn.training = True
    env = vn if vn is not None else venv
    model = load_model(cls, info["model_path"], env=env, **kwargs)
    return info, model, vn


def model_file_record(directory, name, config=None):
    """The size/SHA-256 record of ``name`` in ``directory/config.json``, or None."""
    path = Path(directory) / "config.json"
    config = read_json(path) if config is None else config
    files = config.get("files") or {}
    if not isinstance(files, dict):
        raise CheckpointError(f"{path}: files: expected an object of file records, got "
                              f"{_short(files)}")
    return files.get(name)


def refuse_overwrite(ckpt_dir, resume: bool, overwrite: bool) -> None:
    """A new run (no ``--resume``) would prune the checkpoints of an earlier run in the same
    directory: refuse unless ``--overwrite``."""
    if not resume and not overwrite and has_checkpoint(ckpt_dir):
        raise CheckpointError(f"{Path(ckpt_dir) / LATEST}: a checkpoint of an earlier run "
                              f"exists; pass --resume to continue it, --overwrite to replace "
                              f"it, or another --out-dir")


def make_callback(ckpt_dir, every: int, steps_done: int, vecnormalize: bool, extra):
    """An SB3 callback writing a checkpoint every ``every`` timesteps, at the start of a rollout
    (after the previous PPO update, so a checkpoint holds every step it counts).  ``extra()``
    returns the JSON fields added to ``latest.json``."""
    from stable_baselines3.common.callbacks import BaseCallback

    class Checkpoint(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = (steps_done // every + 1) * every

        def _on_rollout_start(self):
            if self.num_timesteps >= self.next:
                env = self.model.get_env()
                save_checkpoint(ckpt_dir, self.model, env if vecnormalize else None, **extra())
                self.next = (self.num_timesteps // every + 1) * every

        def _on_step(self):
            return True

    return Checkpoint()


def run_cli(main, argv=None) -> int:
    """``main(argv)``, with a :class:`CheckpointError` as one line ``error: <path>: ...`` on
    stderr and exit status 2, and likewise a missing optional dependency (naming the extra
    that installs it)."""
    from formation_env.extras import EXTRAS, MissingExtraError, message

    try:
        main(argv)
    except (CheckpointError, MissingExtraError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as e:  # an optional dependency imported by the script itself
        if (e.name or "").split(".")[0] not in EXTRAS:
            raise
        print(f"error: {message(e.name, Path(sys.argv[0]).name or 'this script')}",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    # python training/checkpoints.py convert DIR...: a trusted model directory's pickle -> npz
    if len(sys.argv) < 3 or sys.argv[1] != "convert":
        raise SystemExit("usage: python training/checkpoints.py convert MODEL_DIR... "
                         "(unpickles vecnormalize.pkl: only for directories you trust)")
    for d in sys.argv[2:]:
        convert_model_dir(d)
        print(f"converted {d}")
