"""Crash-safe checkpoints and model directories for the training scripts.

Shared by ``train_residual.py``, ``train_leader.py`` and ``evaluate.py``.

Writing.  Every file goes to a temporary file in its own directory (``<name>.<random>.tmp``),
is flushed and ``fsync``ed, then renamed over the final name with ``os.replace`` (atomic on
POSIX and Windows), and the directory is ``fsync``ed so the rename itself survives a power
loss (POSIX only).  A checkpoint is ``model_<steps>.zip`` (+ ``vecnormalize_<steps>.pkl``)
written that way, then ``latest.json`` naming those files with their sizes and SHA-256,
written the same way and last: whatever instant a run is killed at, ``latest.json`` names a
complete set (the previous one until the new ``latest.json`` is in place).  Older checkpoint
files and stale temporary files are deleted only after that.  A model directory (``final/``,
``--save-to``) is the same with fixed names and ``config.json`` last.

Reading.  :func:`read_latest`, :func:`load_model`, :func:`load_vecnormalize` and
:func:`read_json` check what they read (JSON syntax and fields, files present, size and
SHA-256 when recorded, zip structure and CRCs, unpickled type) and raise
:class:`CheckpointError`, a ``ValueError`` whose message starts with the offending file's
path, instead of an exception from deep inside zipfile, pickle or SB3.  :func:`run_cli` turns
it into ``error: <path>: ...`` on stderr and exit status 2.

One training run per checkpoint directory: two runs writing the same directory would prune
each other's files.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import re
import secrets
import sys
from pathlib import Path

LATEST = "latest.json"
FORMAT = 1
_CHECKPOINT_FILE = re.compile(r"^(model|vecnormalize)_\d+\.(zip|pkl)$")

# Test hook (tests/test_checkpoints.py), off unless set: "<n>:<stage>" SIGKILLs this process
# during its n-th checkpoint (1-based, counted per process), after the temporary file of
# <stage> (model, vecnormalize or latest) has been written and before it is renamed;
# "<n>:<stage>:<seconds>" sleeps there instead, for a test to kill the process from outside.
KILL_HOOK = "FORMATION_ENV_CHECKPOINT_KILL"
_checkpoints_started = 0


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
    is removed and ``path`` is untouched."""
    path = Path(path)
    fd, tmp = _create_temp(path)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        digest = sha256(tmp)
        if stage is not None:
            _test_hook(stage)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return digest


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
    n, where, *pause = spec.split(":")
    if int(n) != _checkpoints_started or where != stage:
        return
    if pause:
        import time

        time.sleep(float(pause[0]))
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
    """``model_<steps>.zip`` (+ ``vecnormalize_<steps>.pkl``), then ``latest.json`` naming
    them, then the older checkpoint files and stale temporary files are deleted.  ``extra``
    (JSON-serialisable) goes into ``latest.json``.  Returns its content."""
    global _checkpoints_started
    _checkpoints_started += 1
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        fsync_dir(ckpt_dir.parent)
    steps = int(model.num_timesteps)
    files = {"model": f"model_{steps}.zip"}
    if vecnormalize is not None:
        files["vecnormalize"] = f"vecnormalize_{steps}.pkl"
    digests = {files["model"]: atomic_write(ckpt_dir / files["model"], model.save, "model")}
    if vecnormalize is not None:
        digests[files["vecnormalize"]] = atomic_write(
            ckpt_dir / files["vecnormalize"], lambda f: pickle.dump(vecnormalize, f),
            "vecnormalize")
    info = dict(format=FORMAT, num_timesteps=steps, model=files["model"],
                vecnormalize=files.get("vecnormalize"),
                files={name: dict(size=(ckpt_dir / name).stat().st_size, sha256=digest)
                       for name, digest in digests.items()},
                **extra)
    atomic_write(ckpt_dir / LATEST, lambda f: f.write(_json_bytes(info)), "latest")
    for p in ckpt_dir.iterdir():  # only now: latest.json names the new, complete set
        if (_CHECKPOINT_FILE.match(p.name) and p.name not in digests) or p.name.endswith(".tmp"):
            p.unlink(missing_ok=True)
    return info


def save_model_dir(directory, model, config: dict, vecnormalize=None) -> dict:
    """A model directory: ``model.zip`` (+ ``vecnormalize.pkl``), then ``config.json`` with
    their sizes and SHA-256 under ``"files"``, each written atomically."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    files = {"model.zip": atomic_write(directory / "model.zip", model.save)}
    if vecnormalize is not None:
        files["vecnormalize.pkl"] = atomic_write(directory / "vecnormalize.pkl",
                                                 lambda f: pickle.dump(vecnormalize, f))
    config = dict(config, files={name: dict(size=(directory / name).stat().st_size,
                                            sha256=digest) for name, digest in files.items()})
    atomic_write(directory / "config.json", lambda f: f.write(_json_bytes(config)))
    return config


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
    """A JSON object from ``path``, or a :class:`CheckpointError` naming it."""
    path = Path(path)
    try:
        text = read_bytes(path).decode()
    except UnicodeDecodeError as e:
        raise CheckpointError(f"{path}: not UTF-8 text (corrupted?): {e}") from e
    if not text.strip():
        raise CheckpointError(f"{path}: empty file (truncated?)")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: not valid JSON (truncated or corrupted?): {e}") from e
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


def load_model(cls, path, record=None, recorded_in=None, **kwargs):
    """``cls.load(path, **kwargs)`` (an SB3 algorithm class) after checking the file; any
    failure is a :class:`CheckpointError` naming it."""
    path = Path(path)
    if record is not None:
        verify_file(path, record, recorded_in)
    check_zip(path)
    try:
        return cls.load(path, **kwargs)
    except Exception as e:
        raise CheckpointError(f"{path}: cannot load as a {cls.__name__} model: "
                              f"{type(e).__name__}: {e}") from e


def load_vecnormalize(path, venv=None, record=None, recorded_in=None):
    """The pickled ``VecNormalize`` at ``path``, attached to ``venv`` if given; any failure is
    a :class:`CheckpointError` naming the file."""
    from stable_baselines3.common.vec_env import VecNormalize

    path = Path(path)
    if record is not None:
        verify_file(path, record, recorded_in)
    data = read_bytes(path)
    if not data:
        raise CheckpointError(f"{path}: empty file (truncated VecNormalize statistics)")
    try:
        vn = pickle.loads(data)
    except Exception as e:  # UnpicklingError, EOFError, ValueError, ... from damaged bytes
        raise CheckpointError(f"{path}: not a readable VecNormalize pickle (truncated or "
                              f"corrupted?): {type(e).__name__}: {e}") from e
    if not isinstance(vn, VecNormalize):
        raise CheckpointError(f"{path}: expected a pickled VecNormalize, got "
                              f"{type(vn).__name__}")
    if venv is not None:
        try:
            vn.set_venv(venv)
        except Exception as e:
            raise CheckpointError(f"{path}: does not fit this environment: {e}") from e
    return vn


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
    config = read_json(Path(directory) / "config.json") if config is None else config
    return (config.get("files") or {}).get(name)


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
    stderr and exit status 2."""
    try:
        main(argv)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0
