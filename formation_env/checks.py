"""Validation of what users hand the envs: actions, poses, seeds, ``max_cycles``, reset options.

One place, used by the ParallelEnv, the AEC env, the batched env, the SB3 VecEnv and every
wrapper, so they accept and refuse the same things with the same words.  Every refusal is a
``ValueError`` that names the argument (and the agent or environment) and says what is allowed;
nothing is coerced silently.

Reset options: the keys an env supports are validated; a key that another formation env
supports but this one does not raises ``ValueError`` (it would otherwise be dropped silently);
any other key is ignored with a ``UserWarning`` naming it (PettingZoo's own API tests pass
``{"options": 1}``, and Gymnasium envs ignore options they do not know).
"""

from __future__ import annotations

import difflib
import reprlib
import warnings
from collections.abc import Mapping

import numpy as np

from formation_env.core import spec

NUMERIC_KINDS = "biuf"  # NumPy dtype kinds accepted as numbers: bool, int, uint, float
RESET_OPTIONS = ("poses", "scenario", "robot_order")  # every key some formation env understands


def short(value, limit: int = 80) -> str:
    """A bounded repr of ``value`` for an error message: at most ``limit`` characters, and
    the work bounded too (a hostile value may be a huge or deeply nested structure, or an
    integer of a million digits)."""
    r = reprlib.Repr()
    r.maxlevel, r.maxtuple, r.maxlist, r.maxdict, r.maxset = 3, 6, 6, 6, 6
    r.maxstring, r.maxother, r.maxlong = limit, limit, 40
    try:
        text = r.repr(value)
    except Exception as exc:  # a failing __repr__
        text = f"<{type(value).__name__}: repr failed: {type(exc).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _is_int(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, np.integer))


def seed(value, name: str = "seed") -> int | None:
    """``None`` or a non-negative integer, as a Python int."""
    if value is not None and (not _is_int(value) or value < 0):
        raise ValueError(f"{name}: expected None or a non-negative integer, got {short(value)}")
    return None if value is None else int(value)


def positive_int(value, name: str) -> int:
    if not _is_int(value) or value < 1:
        raise ValueError(f"{name}: expected a positive integer, got {short(value)}")
    return int(value)


def max_cycles(value) -> int | None:
    """``None`` (the scenario's length) or a positive integer."""
    if value is not None and (not _is_int(value) or value < 1):
        raise ValueError(f"max_cycles: expected None or a positive integer, got "
                         f"{short(value)}")
    return None if value is None else int(value)


def numbers(value, name: str, what: str) -> np.ndarray:
    """``value`` as a numeric array, or ValueError saying ``what`` was expected."""
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged, or a failing __array__ (e.g. a tensor needing grad)
        raise ValueError(f"{name}: expected {what}, got {type(value).__name__} "
                         f"({type(exc).__name__}: {exc})") from exc
    if arr.dtype.kind not in NUMERIC_KINDS:  # not strings, complex, objects, None
        raise ValueError(f"{name}: expected {what}, got dtype {arr.dtype} ({short(value)})")
    return arr


def clip_unit(arr: np.ndarray) -> np.ndarray:
    """Clip float actions into ``[-1, 1]`` in place (ufuncs: cheaper than ``np.clip``)."""
    np.minimum(arr, 1.0, out=arr)
    return np.maximum(arr, -1.0, out=arr)


# --- actions ----------------------------------------------------------------------------------

def agent_actions(actions, agents: list[str]) -> np.ndarray:
    """A dict ``{agent: (right, left)}`` with every agent -> ``(N, 2)`` float64, clipped."""
    if not isinstance(actions, Mapping):
        raise ValueError(f"actions: expected a dict {{agent: array of 2}}, "
                         f"got {type(actions).__name__}")
    missing = [a for a in agents if a not in actions]
    unknown = [a for a in actions if a not in agents]
    if missing and unknown:  # e.g. robots' display names ("red") for the agent names
        raise ValueError(f"actions: missing agent {missing[0]!r} and unknown agent "
                         f"{unknown[0]!r}; the agents are {agents} (the scenario's robot "
                         f"names are display names)")
    if missing:
        raise ValueError(f"actions: missing agent {missing[0]!r} (every agent in {agents} "
                         f"needs an action)")
    if unknown:
        raise ValueError(f"actions: unknown agent {unknown[0]!r}; agents are {agents}")
    try:
        arr = np.asarray([actions[a] for a in agents])
    except Exception:  # ragged shapes, or a failing __array__: explained agent by agent
        arr = None
    if (arr is None or arr.dtype.kind not in NUMERIC_KINDS
            or arr.shape != (len(agents), spec.ACTION_SIZE)
            or not np.isfinite(arr).all()):  # not arr.sum(): huge finite values overflow it
        for a in agents:
            agent_action(actions[a], a)
        raise AssertionError("no bad action found")  # pragma: no cover
    return clip_unit(arr.astype(np.float64))


def agent_action(value, agent: str) -> np.ndarray:
    """One agent's action: 2 finite numbers -> ``(2,)`` float64, clipped; ValueError naming
    ``agent`` otherwise."""
    name = f"actions[{agent!r}]"
    arr = numbers(value, name, "2 numbers (right, left)")
    if arr.shape != (spec.ACTION_SIZE,):
        raise ValueError(f"{name}: expected shape (2,) (right, left), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite numbers, got {arr.tolist()}")
    return clip_unit(arr.astype(np.float64))


def batch_actions(actions, num_envs: int, num_robots: int, name: str = "actions",
                  finite: bool = True) -> np.ndarray:
    """``(B, N, 2)`` or slot rows ``(B * N, 2)`` -> a ``(B, N, 2)`` float64 copy, unclipped.
    ``finite=False`` leaves :func:`finite_batch` to the caller (the compiled step tests it)."""
    shape = (num_envs, num_robots, spec.ACTION_SIZE)
    arr = numbers(actions, name, f"numbers of shape {shape}")
    if arr.shape != shape:
        slots = (num_envs * num_robots, spec.ACTION_SIZE)
        if arr.shape != slots:
            raise ValueError(f"{name}: expected shape {shape} (envs, robots, (right, left)) or "
                             f"{slots} (slots b * N + i), got shape {arr.shape}")
        arr = arr.reshape(shape)
    arr = arr.astype(np.float64)  # a copy
    return finite_batch(arr, name) if finite else arr


def finite_batch(arr: np.ndarray, name: str = "actions") -> np.ndarray:
    """``arr (B, N, 2)`` if its numbers are finite, else ValueError naming the first robot."""
    if not np.isfinite(arr).all():
        b, i = np.argwhere(~np.isfinite(arr).all(-1))[0]
        raise ValueError(f"{name}[{b}, {i}] (env {b}, robot_{i}): expected finite numbers, "
                         f"got {arr[b, i].tolist()}")
    return arr


def slot_actions(actions, num_slots: int, name: str = "actions") -> np.ndarray:
    """An SB3 VecEnv's ``(slots, 2)`` actions -> float64 copy, finite, unclipped."""
    shape = (num_slots, spec.ACTION_SIZE)
    arr = numbers(actions, name, f"finite numbers of shape {shape}")
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape} (one (right, left) per slot), got "
                         f"shape {arr.shape}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        k = int(np.argwhere(~np.isfinite(arr).all(-1))[0, 0])
        raise ValueError(f"{name}[{k}] (slot {k}): expected finite numbers, got "
                         f"{arr[k].tolist()}")
    return arr


def flat_actions(action, agents: list[str], name: str = "action") -> np.ndarray:
    """All agents' actions concatenated, ``(2 N,)`` (one Gymnasium env) -> float64, finite,
    unclipped; an error names the entry and its agent."""
    size = spec.ACTION_SIZE * len(agents)
    arr = numbers(action, name, f"{size} numbers, (right, left) per agent in {agents}")
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected shape ({size},), (right, left) per agent, got shape "
                         f"{arr.shape}")
    if not np.isfinite(arr).all():
        k = int(np.flatnonzero(~np.isfinite(arr))[0])
        raise ValueError(f"{name}[{k}] ({agents[k // spec.ACTION_SIZE]}): expected finite "
                         f"numbers, got {arr[k]}")
    return arr.astype(np.float64)


# --- reset options ----------------------------------------------------------------------------

def reset_options(options, supported: tuple[str, ...], stacklevel: int = 3) -> dict:
    """The reset options as a dict (``{}`` for None); see the module docstring for keys."""
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise ValueError(f"options: expected a dict with keys {list(supported)} (or None), got "
                         f"{type(options).__name__}")
    unsupported = [k for k in options if k in RESET_OPTIONS and k not in supported]
    if unsupported:
        raise ValueError(f"options: {unsupported[0]!r} is not supported by this env "
                         f"(supported: {list(supported)})")
    unknown = sorted(str(k) for k in options if k not in RESET_OPTIONS)
    for key in unknown:  # a near-miss of a known key is a typo: resetting anyway would hide it
        close = difflib.get_close_matches(key, RESET_OPTIONS, n=1, cutoff=0.75)
        if close:
            raise ValueError(f"options: unknown key {key!r}; did you mean {close[0]!r}? "
                             f"(known: {list(supported)})")
    if unknown:
        warnings.warn(f"reset options {unknown} are not used (known: {list(supported)})",
                      stacklevel=stacklevel)
    return {k: v for k, v in options.items() if k in supported}


def poses(value, num_robots: int, num_envs: int | None = None) -> np.ndarray:
    """Start poses ``[x, y, theta]`` of the reference points -> ``(B, N, 3)`` float64.

    ``num_envs=None``: one env, ``(N, 3)``; else ``(B, N, 3)`` or ``(N, 3)`` for every env.
    Positions must be finite and within ``spec.POSITION_BOUND`` of the origin.
    """
    one = (num_robots, 3)
    shape = one if num_envs is None else (num_envs, num_robots, 3)
    allowed = f"{shape}" if num_envs is None else f"{shape} or {one}"
    arr = numbers(value, "options['poses']", f"numbers of shape {allowed}, one [x, y, theta] "
                                             f"per robot").astype(float)
    if num_envs is not None and arr.shape == one:
        arr = np.broadcast_to(arr, shape)
    if arr.shape != shape:
        raise ValueError(f"options['poses']: expected shape {allowed}, one [x, y, theta] per "
                         f"robot, got shape {arr.shape}")
    rows = arr.reshape(-1, num_robots, 3)
    bad = np.argwhere(~np.isfinite(rows).all(-1))
    if bad.size:
        b, i = bad[0]
        where = f"[{i}] (robot_{i})" if num_envs is None else f"[{b}, {i}] (env {b}, robot_{i})"
        raise ValueError(f"options['poses']{where}: expected finite numbers, got "
                         f"{rows[b, i].tolist()}")
    if (np.abs(rows[..., :2]) > spec.POSITION_BOUND).any():
        raise ValueError(f"options['poses']: positions must be within +-{spec.POSITION_BOUND} m")
    return rows


def robot_order(value, num_robots: int, num_envs: int | None = None,
                name: str = "options['robot_order']") -> np.ndarray:
    """A permutation of the robot indices ``0..N-1`` -> ``(B, N)`` int64 (``num_envs=None``: one
    env, ``(1, N)``; else ``(B, N)`` or one ``(N,)`` row for every env)."""
    count = 1 if num_envs is None else num_envs
    arr = numbers(value, name, f"a permutation of the robot indices 0..{num_robots - 1}")
    integral = arr.dtype.kind in "iu" or (arr.dtype.kind == "f" and bool(np.all(arr == np.round(
        arr))) and np.isfinite(arr).all())
    if integral and arr.shape == (num_robots,):
        arr = np.broadcast_to(arr, (count, num_robots))
    if not (integral and arr.shape == (count, num_robots)
            and (np.sort(arr, -1) == np.arange(num_robots)).all()):
        rows = "" if num_envs is None else f" (one per env, or one for all {count})"
        raise ValueError(f"{name}: expected a permutation of the robot indices "
                         f"0..{num_robots - 1}{rows}, got {short(value)}")
    return arr.astype(np.int64)


def vec_options(options, num_slots: int, supported: tuple[str, ...]) -> list[dict]:
    """SB3 ``VecEnv.set_options`` input: None, one dict for every slot, or a list / tuple of
    ``num_slots`` dicts (or None) -> ``num_slots`` dicts with the supported keys checked
    (:func:`reset_options`); anything else a ValueError, before anything is set."""
    if options is None or isinstance(options, Mapping):
        one = reset_options(options, supported, stacklevel=4)
        return [dict(one) for _ in range(num_slots)]
    if not isinstance(options, (list, tuple)):
        raise ValueError(f"options: expected None, a dict for every slot or a list of "
                         f"{num_slots} dicts, got {type(options).__name__} ({short(options)})")
    if len(options) != num_slots:
        raise ValueError(f"options: expected {num_slots} dicts (one per slot), got "
                         f"{len(options)}")
    out = []
    for k, o in enumerate(options):
        if o is not None and not isinstance(o, Mapping):
            raise ValueError(f"options[{k}]: expected a dict or None, got "
                             f"{type(o).__name__} ({short(o)})")
        out.append(dict(reset_options(o, supported, stacklevel=4)))
    return out
