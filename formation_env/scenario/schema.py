"""Typed, validated scenarios: robots and skills, zones and tasks, formation shapes, the leader
path, gains, the model variant, disturbances, timing and reward weights.

Scenarios are TOML (or YAML, with PyYAML installed) files; the built-in ones live in
``formation_env/scenario/files/``.  :func:`load_scenario` reads a built-in name, a path or a
:class:`Scenario`, applies keyword overrides (see its docstring for the merge rule), and checks
every field: an error is a ``ValueError`` naming the file and the key path, e.g.
``paper.toml: zones[1].width: must be > 0, got -2.0``.

The schema is declarative.  Every table of a scenario file is a frozen dataclass below
(:class:`Scenario` for the top level, :class:`Model`, :class:`Control`, ...), and every key is a
field declared with :func:`key`: its default (the dataclass default), its check (a
:class:`Check`, which validates and converts a given value and names what is allowed) and its
doc.  One generic walker, :func:`read_table`, reads any table from these declarations: unknown
keys, nulls, missing required keys, every value's check, in field order.  What ties several keys
together (a zone's task and leader, the friction stiffness against the step, the path visiting
every zone) is a table's ``_finish`` hook, run once the table's keys are read.  The README's
list of keys and ``docs/scenario-keys.md`` (:func:`reference`) are tested against this schema.

**To add a key**, add one field to its table's dataclass, e.g. in :class:`Control`::

    reform: str = key(Text(("none", "smooth")), "how a re-formation runs", default="none")

list it in the README's "Scenarios" section, and regenerate the reference with
:data:`REFERENCE_COMMAND` (tests/test_scenario.py checks both).  The checks at hand:
:class:`Number`, :class:`Vector`, :class:`Interval`, :class:`Text` (optionally a choice),
:class:`Flag`, :class:`Names`, :class:`RobotRef`; a new kind of value is a small
:class:`Check` subclass.  A key whose default depends on keys read before it gets ``auto=``
(see ``Model.inertia_about``); a check that ties keys together goes in the table's
``_finish``.  A new table is a new dataclass, given to its parent as
``key(Table(NewTable), "doc", default_factory=NewTable)``.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
import stat
from collections import ChainMap
from dataclasses import MISSING, dataclass, field
from pathlib import Path

import numpy as np

from formation_env.checks import short
from formation_env.core import formation, zones
from formation_env.core.control import Gains
from formation_env.core.robot import COULOMB_SMOOTHING, make_plant
from formation_env.core.safety import SAFETY_MODES
from formation_env.planning.reform import REFORMS

SCENARIO_DIR = Path(__file__).parent / "files"
VARIANTS = ("corrected", "paper")
PATH_TYPES = ("line", "circle", "lemniscate", "waypoints")


# --- where a value is, and how it is checked ---------------------------------------------------


@dataclass(frozen=True)
class At:
    """Where a value sits: the file, the key path (``zones[1].width``), and ``scope``, the values
    already read in this table and the enclosing ones (a zone's leader needs the robots)."""

    source: str
    path: str = ""
    scope: ChainMap = field(default_factory=ChainMap)  # in a list of tables also `_index`

    def key(self, name) -> At:
        path = f"{self.path}.{name}" if self.path else str(name)
        return dataclasses.replace(self, path=path)

    def item(self, i) -> At:
        return dataclasses.replace(self, path=f"{self.path}[{i}]")

    def fail(self, reason):
        raise ValueError(f"{self.source}: {self.path}: {reason}" if self.path
                         else f"{self.source}: {reason}")


class Check:
    """Validates one given value and converts it (``check(value, at)``); ``allowed`` says what
    is allowed, for the docs.  ``absent`` (if set) is parsed in place of a missing key."""

    allowed = "any"

    def __call__(self, value, at: At):
        raise NotImplementedError


def _is_number(x) -> bool:
    """A bool is not a number here, nor an integer too large for a float's arithmetic."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and (
        isinstance(x, float) or abs(x) < MAX_INT)


def _bound(low, strict):
    return f"{'>' if strict else '>='} {low}"


class Number(Check):
    def __init__(self, low=None, high=None, *, strict=True, integer=False, nonzero=False,
                 choices=None):
        self.low, self.high, self.strict, self.integer = low, high, strict, integer
        self.nonzero, self.choices = nonzero, choices
        kind = "integer" if integer else "number"
        parts = ([_bound(low, strict)] if low is not None else []) + (
            [f"<= {high}"] if high is not None else []) + (["!= 0"] if nonzero else [])
        self.allowed = (" or ".join(f"{c:+g}" for c in choices) if choices
                        else f"{kind} {', '.join(parts)}" if parts else kind)

    def __call__(self, value, at):
        if not _is_number(value):
            at.fail(f"expected a number, got {short(value)}")
        if not math.isfinite(value):
            at.fail(f"must be finite, got {short(value)}")
        if self.integer and value != int(value):
            at.fail(f"expected an integer, got {short(value)}")
        low = self.low
        if low is not None and (value <= low if self.strict else value < low):
            at.fail(f"must be {_bound(low, self.strict)}, got {short(value)}")
        if self.high is not None and value > self.high:
            at.fail(f"must be <= {self.high}, got {short(value)}")
        if self.nonzero and value == 0:
            at.fail("must be non-zero")
        if self.choices is not None and value not in self.choices:
            at.fail(f"expected one of {list(self.choices)}, got {short(value)}")
        return int(value) if self.integer else float(value)


class Vector(Check):
    def __init__(self, length, low=None, *, strict=False, high=None):
        self.length, self.low, self.strict, self.high = length, low, strict, high
        self.allowed = f"{length} numbers" + (f" {_bound(low, strict)}" if low is not None
                                              else "") + (
            f"{',' if low is not None else ''} <= {high:g}" if high is not None else "")

    def __call__(self, value, at):
        if not isinstance(value, (list, tuple)) or len(value) != self.length:
            at.fail(f"expected a list of {self.length} numbers, got {short(value)}")
        out = []
        for i, x in enumerate(value):
            if not _is_number(x) or not math.isfinite(x):
                at.item(i).fail(f"expected a finite number, got {short(x)}")
            if self.low is not None and (x <= self.low if self.strict else x < self.low):
                at.item(i).fail(f"must be {_bound(self.low, self.strict)}, got {short(x)}")
            if self.high is not None and x > self.high:
                at.item(i).fail(f"must be <= {self.high:g}, got {short(x)}")
            out.append(float(x))
        return tuple(out)


class Interval(Vector):
    """``[low, high]`` with ``low <= high``: a range drawn from per robot and episode."""

    def __init__(self, low=0.0, high=None):
        super().__init__(2, low, high=high)
        self.allowed = f"[low, high], low <= high, both >= {low}" + (
            f" and <= {high:g}" if high is not None else "")

    def __call__(self, value, at):
        lo, hi = super().__call__(value, at)
        if hi < lo:
            at.fail(f"expected [low, high] with low <= high, got {[lo, hi]}")
        return lo, hi


class Text(Check):
    def __init__(self, choices=None, *, empty=False):
        self.choices, self.empty = choices, empty
        self.allowed = (", ".join(f"`{c}`" for c in choices) if choices
                        else "string" if empty else "non-empty string")

    def __call__(self, value, at):
        if not isinstance(value, str) or not (value or self.empty):
            at.fail(f"expected a {'' if self.empty else 'non-empty '}string, got {short(value)}")
        if self.choices is not None and value not in self.choices:
            at.fail(f"expected one of {list(self.choices)}, got {short(value)}")
        return value


class Flag(Check):
    allowed = "true or false"

    def __call__(self, value, at):
        if not isinstance(value, bool):
            at.fail(f"expected true or false, got {short(value)}")
        return value


class Names(Check):
    allowed = "list of non-empty strings"

    def __call__(self, value, at):
        if not isinstance(value, list) or not all(isinstance(s, str) and s for s in value):
            at.fail(f"expected a list of non-empty strings, got {short(value)}")
        return tuple(value)


class RobotRef(Check):
    """A robot by name or index; needs the scenario's ``robots`` read before."""

    allowed = "robot name or index"

    def __call__(self, value, at):
        names = [r.name for r in at.scope["robots"]]
        n = len(names)
        if isinstance(value, str) and value in names:
            return names.index(value)
        if isinstance(value, int) and not isinstance(value, bool) and 0 <= value < n:
            return value
        at.fail(f"unknown robot {short(value)}; robots are {names} (or indices 0..{n - 1})")


class Offsets(Check):
    """A custom shape's slots: one ``[x, y]`` per robot, the leader's ``[0, 0]`` first."""

    allowed = "one [x, y] per robot, the first [0, 0]"

    def __call__(self, value, at):
        n = len(at.scope["robots"])
        if not isinstance(value, list) or len(value) != n:
            at.fail(f"expected {n} pairs [x, y] (one per robot, leader's first), got "
                    f"{short(value)}")
        out = []
        for i, pair in enumerate(value):
            if (not isinstance(pair, list) or len(pair) != 2
                    or not all(_is_number(v) and math.isfinite(v) for v in pair)):
                at.item(i).fail(f"expected [x, y] finite numbers, got {short(pair)}")
            out.append((float(pair[0]), float(pair[1])))
        if out[0] != (0.0, 0.0):
            at.item(0).fail(f"the leader's slot must be [0, 0], got {list(out[0])}")
        return tuple(out)


class Points(Check):
    allowed = "at least two [x, y] points, consecutive ones distinct"

    def __call__(self, value, at):
        if (not isinstance(value, list) or len(value) < 2
                or not all(isinstance(q, list) and len(q) == 2 and all(map(_is_number, q))
                           for q in value)):
            at.fail(f"expected at least two [x, y] points, got {short(value)}")
        arr = np.asarray(value, dtype=float)
        if not np.isfinite(arr).all():
            at.fail("must be finite")
        if (np.abs(arr) > WORLD).any():
            at.fail(f"must be within +-{WORLD:g} m")
        if (np.linalg.norm(np.diff(arr, axis=0), axis=1) <= 1e-6).any():
            at.fail("consecutive points must differ")
        return arr.tolist()


class Table(Check):
    """A nested table read by :func:`read_table`; a missing one is read as ``{}``."""

    absent: dict = {}

    def __init__(self, cls):
        self.cls = cls
        self.allowed = f"table [{cls.__name__.lower()}]"

    def __call__(self, value, at):
        return read_table(self.cls, value, at)


class TableList(Check):
    """A non-empty list of tables, each read by :func:`read_table`; ``_finish_list`` of the
    class (if any) checks the list as a whole."""

    def __init__(self, cls):
        self.cls = cls
        self.allowed = f"non-empty list of [[{cls.__name__.lower()}s]] tables"

    def __call__(self, value, at):
        if not isinstance(value, list) or not value:
            at.fail(f"expected a non-empty list of tables, got {short(value)}")
        items = tuple(read_table(self.cls, v, dataclasses.replace(
            at.item(i), scope=at.scope.new_child({"_index": i}))) for i, v in enumerate(value))
        finish = getattr(self.cls, "_finish_list", None)
        if finish is not None:
            finish(items, at)
        return items


class PathTable(Check):
    """The leader path: ``type`` picks the table (:data:`PATHS`) that holds the other keys."""

    absent: dict = {}
    allowed = "table [path]"

    def __call__(self, value, at):
        if not isinstance(value, dict):
            at.fail(f"expected a table, got {type(value).__name__}")
        if "type" not in value:
            at.key("type").fail(f"missing: one of {list(PATH_TYPES)}")
        kind = Text(PATH_TYPES)(value["type"], at.key("type"))
        return dataclasses.asdict(read_table(PATHS[kind], value, at))


def key(check: Check, doc: str, default=MISSING, *, auto=None, implied=False, **kw):
    """A key of a scenario table, as a dataclass field: ``check`` validates a given value,
    ``default`` (or ``default_factory``) stands for a missing one (none: the key is required),
    ``auto(scope)`` computes the default from the keys read before, ``doc`` says what it is.
    ``implied``: :func:`to_raw` leaves the key out where it equals its ``auto`` value, so that
    an override of the keys it follows from still applies (``Control.reform``)."""
    return field(default=default, metadata={"check": check, "doc": doc, "auto": auto,
                                            "implied": implied}, **kw)


def keys_of(cls) -> list[dataclasses.Field]:
    """The scenario keys of table ``cls``, in reading order."""
    return [f for f in dataclasses.fields(cls) if "check" in f.metadata]


def read_table(cls, data, at: At, **extra):
    """Read table ``cls`` from the mapping ``data``: refuse unknown keys and nulls, check every
    given key, fill the defaults, then let ``cls._finish(values, at)`` build the instance (or
    ``cls(**values)``).  ``extra`` are fields that are not keys (the source)."""
    if not isinstance(data, dict):
        at.fail(f"expected a table, got {type(data).__name__}")
    fields = keys_of(cls)
    names = [f.name for f in fields]
    unknown = sorted(set(data) - set(names), key=str)
    if unknown:
        at.key(unknown[0]).fail(f"unknown key (allowed: {sorted(names)})")
    values: dict = {}
    scope = at.scope.new_child(values)
    for f in fields:
        here = dataclasses.replace(at.key(f.name), scope=scope)
        check, auto = f.metadata["check"], f.metadata["auto"]
        if f.name in data:
            if data[f.name] is None:  # YAML's null: an explicit "nothing" is not a default
                here.fail("must not be null; leave the key out to use the default")
            values[f.name] = check(data[f.name], here)
        elif auto is not None:
            values[f.name] = auto(scope)
        elif hasattr(check, "absent"):
            values[f.name] = check(check.absent, here)
        elif f.default is not MISSING:
            values[f.name] = f.default
        elif f.default_factory is not MISSING:
            values[f.name] = f.default_factory()
        else:
            here.fail("missing (required)")
    values.update(extra)
    finish = getattr(cls, "_finish", None)
    return finish(values, dataclasses.replace(at, scope=scope)) if finish else cls(**values)


# --- the tables ----------------------------------------------------------------------------------

_POSITIVE, _NON_NEGATIVE = Number(0.0), Number(0.0, strict=False)
# Ranges that keep the state finite (tests/test_reward_property.py: any accepted scenario gives
# finite states, rewards and reference actions): the physical parameters within a few orders
# of magnitude of the paper's, positions within 1000 km (scaled benchmarks place thousands of
# robots kilometres out; spec.POSITION_BOUND is the observations' scale, not a limit).
WORLD = 1e6  # m
_COORD = Number(-WORLD, WORLD, strict=False)
_EXTENT = Number(0.0, 2 * WORLD)  # a length or radius in the world
_WEIGHT = Number(0.0, 1e6, strict=False)  # a reward weight
_GAIN = Number(0.0, 1e4, strict=False)


@dataclass(frozen=True, kw_only=True)
class Model:
    """Robot parameters (the paper's Fig. 1 values by default) and the model variant."""

    variant: str = key(Text(VARIANTS), "`corrected` (the errata applied) or the `paper`'s "
                       "literal, non-physical model", default="corrected")
    mass: float = key(Number(0.1, 1e4, strict=False), "m [kg]", default=10.0)
    inertia: float = key(Number(1e-3, 1e4, strict=False),
        "I [kg m^2], about the point named by `inertia_about`",
                         default=5.0)
    inertia_about: str = key(
        Text(("com", "reference_point")), "the point `inertia` is about: `com` (axle "
        "midpoint) or `reference_point`; default `reference_point` for variant `paper`",
        default="com", auto=lambda v: "reference_point" if v["variant"] == "paper" else "com")
    coriolis_sign: float = key(
        Number(choices=(-1.0, 1.0)), "+1 corrected (erratum 5), -1 as printed in eq (9); "
        "default -1 for variant `paper`", default=1.0,
        auto=lambda v: -1.0 if v["variant"] == "paper" else 1.0)
    wheel_radius: float = key(Number(1e-3, 10.0, strict=False), "r = alpha [m]", default=0.05)
    half_axle: float = key(Number(1e-2, 100.0, strict=False), "R = delta [m]", default=0.5)
    d: float = key(Number(1e-2, 100.0, strict=False),
        "d_r [m], reference point ahead of the axle", default=0.8)
    body_radius: float = key(Number(0.0, 100.0),
        "m, disc around the axle midpoint used for collisions",
                             default=0.55)
    torque_limit: float = key(Number(0.0, 1e7), "N m per wheel", default=10.0)

    def plant(self):
        """The reduced-model coefficients of these parameters (the controller's nominal model)."""
        return make_plant(self.mass, self.inertia, self.wheel_radius, self.half_axle, self.d,
                          self.inertia_about, self.coriolis_sign)

    @classmethod
    def _finish(cls, values, at):
        model = cls(**values)
        mbar_w = float(model.plant().mbar_w)
        if mbar_w <= 0 and model.variant != "paper":
            at.key("inertia").fail(
                f"reduced inertia I - m d^2 = {mbar_w:.3g} <= 0 about the reference point: "
                "non-physical (model-notes erratum 4); use inertia_about = 'com' or a smaller d, "
                "or variant = 'paper' for the literal, non-physical model")
        return model


@dataclass(frozen=True, kw_only=True)
class Control:
    """Gains and the rules of leader switching (the controller's parameters)."""

    k: tuple[float, float, float] = key(Vector(3, 0.0, strict=True, high=1e4),
                                        "backstepping gains k1, k2, k3", default=(1.0, 5.0, 2.0))
    K: tuple[float, float] = key(Vector(2, 0.0, strict=True, high=1e4),
                                 "feedback-linearisation gains", default=(4.0, 4.0))
    repulsion_gain: float = key(_GAIN, "K_a [1/s]", default=1.0)
    repulsion_range: float = key(Number(0.0, 100.0), "L [m]", default=1.5)
    reform_time: float = key(_NON_NEGATIVE, "s, the blend's duration: > 0 (at least dt) "
                             "exactly when `reform` is `blend`", default=0.0)
    reform: str = key(Text(REFORMS), "how the group re-forms at a switch: `exchange` the "
                      "paper's instant exchange of references, `blend` a blend over "
                      "`reform_time`, `planned` planned transitions (docs/safety.md; under "
                      "`slot_assignment = \"min_travel\"` they also re-deal the slots by "
                      "move time); default "
                      "`blend` if `reform_time` > 0, else `exchange`", default="exchange",
                      auto=lambda v: "blend" if v["reform_time"] > 0 else "exchange",
                      implied=True)
    safety: str = key(Text(SAFETY_MODES), "the reference controller's collision avoidance: "
                      "`potential` the paper's repulsion (28-35), `cbf` the barrier filter "
                      "(docs/safety.md), `none`", default="potential")
    leader_rule: str = key(Text(zones.LEADER_RULES), "who leads a zone",
                           default="specialist")
    slot_assignment: str = key(Text(zones.SLOT_RULES), "who takes which slot at a switch",
                               default="exchange")
    switch_margin: float = key(_NON_NEGATIVE, "m the centre must be inside a new zone before "
                               "it switches (hysteresis)", default=0.0)

    @property
    def gains(self) -> Gains:
        """The controller's gains; the repulsion acts only with ``safety = "potential"``."""
        gain = self.repulsion_gain if self.safety == "potential" else 0.0
        return Gains(tuple(self.k), tuple(self.K), gain, self.repulsion_range)

    @classmethod
    def _finish(cls, values, at):
        dt = at.scope["dt"]
        if 0.0 < values["reform_time"] < dt:
            at.key("reform_time").fail(f"must be 0 (jump at once) or at least dt = {dt}, got "
                                       f"{values['reform_time']}")
        if (values["reform"] == "blend") != (values["reform_time"] > 0.0):
            at.key("reform_time").fail(
                f"is the blend's duration: > 0 with reform = 'blend' and 0 otherwise, got "
                f"{values['reform_time']} with reform = {values['reform']!r}")
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class Disturbance:
    """What the plant has and the controller does not know; each a ``[low, high]`` range drawn
    per robot and episode from the environment's seeded generator."""

    payload: tuple[float, float] = key(Interval(-0.9, 10.0), "fraction added to mass and inertia",
                                       default=(0.0, 0.0))
    viscous: tuple[float, float] = key(Interval(0.0, 1e4), "N s/m per wheel", default=(0.0, 0.0))
    coulomb: tuple[float, float] = key(Interval(0.0, 1e4), "N per wheel", default=(0.0, 0.0))
    torque_bias: tuple[float, float] = key(Interval(0.0, 10.0),
        "fraction of torque_limit, random sign",
                                           default=(0.0, 0.0))
    torque_amplitude: tuple[float, float] = key(Interval(0.0, 10.0), "fraction of torque_limit",
                                                default=(0.0, 0.0))
    torque_frequency: tuple[float, float] = key(Interval(0.0, 1e3), "Hz", default=(0.1, 0.5))
    torque_bias_nm: tuple[float, float] = key(
        Interval(0.0, 1e3), "N m, random sign: `torque_bias` in absolute form, which holds when "
        "`torque_limit` changes (a robustness study); only one of the two may be non-zero",
        default=(0.0, 0.0))
    torque_amplitude_nm: tuple[float, float] = key(
        Interval(0.0, 1e3), "N m: `torque_amplitude` in absolute form; only one of the two may "
        "be non-zero", default=(0.0, 0.0))

    @property
    def active(self) -> bool:
        return any(max(abs(a), abs(b)) > 0 for a, b in (self.payload, self.viscous, self.coulomb,
                                                          self.torque_bias,
                                                          self.torque_amplitude,
                                                          self.torque_bias_nm,
                                                          self.torque_amplitude_nm))

    @classmethod
    def _finish(cls, values, at):
        """Explicit RK4 is stable for real eigenvalues down to about -2.78 / h; the steepest
        one of the wheel friction is ``-2 (c + mu / eps) / mass`` (or ``R^2 / I_c`` for
        turning)."""
        dist, model = cls(**values), at.scope["model"]
        for name in ("torque_bias", "torque_amplitude"):
            if max(getattr(dist, name)) > 0 and max(getattr(dist, name + "_nm")) > 0:
                at.key(name + "_nm").fail(
                    f"give the disturbance as a fraction of torque_limit ({name}) or in N m "
                    f"({name}_nm), not both: got {list(getattr(dist, name))} and "
                    f"{list(getattr(dist, name + '_nm'))}")
        h = at.scope["dt"] / at.scope["substeps"]
        lightest = 1.0 + dist.payload[0]
        slope = 2.0 * (dist.viscous[1] + dist.coulomb[1] / COULOMB_SMOOTHING)
        plant = model.plant()
        rate = slope * max(1.0 / float(plant.mbar_v),
                           model.half_axle * model.half_axle / abs(float(plant.mbar_w)))
        if h * rate / lightest > 2.5:
            at.key("coulomb" if dist.coulomb[1] else "viscous").fail(
                f"friction this steep needs a step dt / substeps <= {2.5 * lightest / rate:.3g} "
                f"s (now {h:.3g} s): raise substeps")
        return dist


@dataclass(frozen=True, kw_only=True)
class Reward:
    """Weights of the reward (env.py, "Rewards"): the costs ``tracking``, ``formation``,
    ``separation``, ``effort`` enter ``1 / (1 + cost)``; ``task`` is the share of the step's
    reward paid for a capable leader; ``collision`` scales the crash penalty, in units of the
    best return an episode can have (``>= 1`` keeps a crash below every completed episode)."""

    tracking: float = key(_WEIGHT, "per m^2 of own position error", default=1.0)
    formation: float = key(_WEIGHT, "per m^2 of shape error", default=1.0)
    separation: float = key(_WEIGHT, "per m^2 of intrusion below L", default=5.0)
    collision: float = key(Number(1.0, 1e6, strict=False),
                           "crash penalty in units of the best episode return, max_steps + 1",
                           default=1.0)
    effort: float = key(_WEIGHT, "per unit squared normalised torque", default=0.01)
    task: float = key(Number(0.0, 1.0, strict=False),
                      "share of a step's reward paid while a capable robot leads the zone's "
                      "task", default=0.1)
    version: int = key(Number(integer=True, choices=(1, 2)),
                       "1: the v1 reward (env.py, \"Rewards\"); 2: env v2's, which pays the "
                       "disturbance-rejection score's terms (analysis/tasks.py); the ids "
                       "`formation_env/<scenario>-v2` set it", default=1)
    steady_after: float = key(_NON_NEGATIVE,
                              "s after the start and every zone switch from which a step is in "
                              "the settled window: the disturbance-rejection score's samples "
                              "and, with `version = 2`, the steps that pay", default=10.0)


@dataclass(frozen=True, kw_only=True)
class Robot:
    name: str = key(Text(), "unique; default `robot_<i>`",
                    auto=lambda v: f"robot_{v['_index']}")
    color: str = key(Text(), "for rendering", default="gray")
    skills: tuple[str, ...] = key(Names(), "the tasks it can lead", default=())
    start: tuple[float, float, float] | None = key(
        Vector(3), "start pose [x, y, theta] (all robots or none; default: on the path's "
        "formation)", default=None)

    @staticmethod
    def _finish_list(robots, at):
        names = [r.name for r in robots]
        if len(set(names)) != len(names):
            at.fail(f"robot names must be unique, got {names}")
        if len(robots) > 1000:
            at.fail(f"at most 1000 robots, got {len(robots)}")
        if len({r.start is None for r in robots}) > 1:
            at.fail("give a start pose for every robot or for none")


@dataclass(frozen=True, kw_only=True)
class Zone:
    name: str = key(Text(), "unique; default `zone_<i>`", auto=lambda v: f"zone_{v['_index']}")
    x: float = key(_COORD, "m, left edge")
    y: float = key(_COORD, "m, bottom edge")
    width: float = key(_EXTENT, "m; the zone is [x, x + width) x [y, y + height)")
    height: float = key(_EXTENT, "m")
    task: str = key(Text(), "the skill the zone needs (default: the leader's first skill)",
                    default=None)
    leader: int = key(RobotRef(), "its specialist (default: the first robot with the task)",
                      default=None)
    shape: str = key(Text(formation.SHAPES), "the formation inside it", default="wedge")
    spacing: tuple[float, float] = key(Vector(2, 0.0), "[back, side] m of the shape",
                                       default=(1.5, 2.0))
    offsets: tuple[tuple[float, float], ...] | None = key(
        Offsets(), "slots [x, y] of shape `custom`, the leader's [0, 0] first", default=None)

    @property
    def rect(self):
        return (self.x, self.y, self.width, self.height)

    @classmethod
    def _finish(cls, v, at):
        robots = at.scope["robots"]
        if v["task"] is None and v["leader"] is None:
            at.key("task").fail("missing: a zone needs a task or a leader")
        if v["task"] is None:
            skills = robots[v["leader"]].skills
            v["task"] = skills[0] if skills else f"lead_{v['name']}"
        capable = [i for i, r in enumerate(robots) if v["task"] in r.skills]
        if v["leader"] is None:
            if not capable:
                at.key("task").fail(f"no robot has the skill {v['task']!r}; skills are "
                                    f"{ {r.name: list(r.skills) for r in robots} }")
            v["leader"] = capable[0]
        elif any(v["task"] in r.skills for r in robots) and v["leader"] not in capable:
            at.key("leader").fail(f"robot {robots[v['leader']].name!r} lacks the zone's task "
                                  f"{v['task']!r}")
        if v["shape"] == "custom" and v["offsets"] is None:
            Offsets()(None, at.key("offsets"))  # refuses, saying what is needed
        if v["shape"] != "custom" and v["offsets"] is not None:
            at.key("offsets").fail("only used with shape = 'custom'")
        return cls(**v)

    @staticmethod
    def _finish_list(zone_list, at):
        znames = [z.name for z in zone_list]
        if len(set(znames)) != len(znames):
            at.fail(f"zone names must be unique, got {znames}")
        for i, a in enumerate(zone_list):
            for j in range(i):
                b = zone_list[j]
                if (a.x < b.x + b.width and b.x < a.x + a.width and a.y < b.y + b.height
                        and b.y < a.y + a.height):
                    at.item(i).fail(f"zone {a.name!r} overlaps zone {b.name!r} (zones[{j}])")


# The leader paths, one table per ``type`` (formation.py's path classes take the other keys).

_PATH_TYPE = Text(PATH_TYPES)


@dataclass(frozen=True, kw_only=True)
class LinePath:
    type: str = key(_PATH_TYPE, "`line`")
    start: tuple[float, float] = key(Vector(2, -WORLD, high=WORLD),
        "m, where the leader starts", default=(0.0, 0.0))
    heading: float = key(Number(), "rad", default=0.0)
    speed: float = key(Number(0.0, 100.0), "m/s", default=0.5)
    length: float = key(_EXTENT, "m")


@dataclass(frozen=True, kw_only=True)
class CirclePath:
    type: str = key(_PATH_TYPE, "`circle`")
    centre: tuple[float, float] = key(Vector(2, -WORLD, high=WORLD), "m", default=(0.0, 0.0))
    radius: float = key(_EXTENT, "m")
    speed: float = key(Number(-100.0, 100.0, nonzero=True), "m/s; negative: clockwise", default=0.5)
    phase: float = key(Number(), "rad, the start's angle about the centre", default=0.0)
    turns: float = key(_POSITIVE, "how many times round", default=1.0)


@dataclass(frozen=True, kw_only=True)
class LemniscatePath:
    type: str = key(_PATH_TYPE, "`lemniscate`")
    centre: tuple[float, float] = key(Vector(2, -WORLD, high=WORLD), "m", default=(0.0, 0.0))
    size: float = key(_EXTENT, "m, half the figure eight's width")
    rate: float = key(Number(-100.0, 100.0, nonzero=True), "rad/s of the parameter", default=0.05)
    rotation: float = key(Number(), "rad", default=0.0)
    loops: float = key(_POSITIVE, "how many times round", default=1.0)


@dataclass(frozen=True, kw_only=True)
class WaypointsPath:
    type: str = key(_PATH_TYPE, "`waypoints`")
    points: list = key(Points(), "[[x, y], ...] m, joined by a spline")
    speed: float = key(_POSITIVE, "m/s", default=0.5)


PATHS = {"line": LinePath, "circle": CirclePath, "lemniscate": LemniscatePath,
         "waypoints": WaypointsPath}


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A validated scenario; its keys in the order they are read (later ones may depend on
    earlier ones: zones on robots, the disturbance check on the model and step)."""

    name: str = key(Text(), "the scenario's name", default="unnamed")
    description: str = key(Text(empty=True), "one line for humans", default="")
    dt: float = key(Number(0.0, 1.0), "s per env step (torques held)", default=0.05)
    substeps: int = key(Number(1, 1000, strict=False, integer=True),
                        "integrator steps per env step", default=1)
    duration: float | None = key(Number(0.0, 1e6), "s (default: the path's)", default=None)
    model: Model = key(Table(Model), "robot parameters", default_factory=Model)
    control: Control = key(Table(Control), "gains and switching rules",
                           default_factory=Control)
    disturbance: Disturbance = key(Table(Disturbance), "what the controller does not know",
                                   default_factory=Disturbance)
    reward: Reward = key(Table(Reward), "reward weights", default_factory=Reward)
    robots: tuple[Robot, ...] = key(TableList(Robot), "the robots, `robot_0` first")
    zones: tuple[Zone, ...] = key(TableList(Zone), "the task zones (must not overlap)")
    initial_leader: int = key(RobotRef(), "who leads before any zone", default=0)
    initial_shape: str = key(Text(formation.SHAPES[:-1]), "the shape before any zone",
                             default="wedge")
    initial_spacing: tuple[float, float] = key(Vector(2, 0.0), "its [back, side] m",
                                               default=(1.5, 2.0))
    terminate_on_collision: bool = key(Flag(), "end the episode when two bodies overlap",
                                       default=True)
    path: dict = key(PathTable(), "the leader's path (a table per `type`)")
    source: str = "<scenario>"  # the file it was read from (not a key)

    # --- derived, for the simulation ---
    @property
    def num_robots(self) -> int:
        return len(self.robots)

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(sorted({z.task for z in self.zones}))

    def make_path(self):
        return build_path(self.path)

    @functools.cached_property
    def episode_time(self) -> float:
        """``duration``, else the path's; computed once (a waypoint spline is slow to build)."""
        return self.duration if self.duration is not None else self.make_path().duration

    @property
    def max_steps(self) -> int:
        return int(math.ceil(self.episode_time / self.dt - 1e-9))

    def zone_offsets(self) -> np.ndarray:
        """``(Z + 1, N, 2)`` slot offsets of every zone's shape; the last row is the shape used
        before the formation has entered any zone."""
        n = self.num_robots
        rows = [formation.shape_offsets(z.shape, n, z.spacing, z.offsets) for z in self.zones]
        rows.append(formation.shape_offsets(self.initial_shape, n, self.initial_spacing))
        return np.stack(rows)

    def capable(self) -> np.ndarray:
        """``(Z, N)``: robot ``i`` has the skill zone ``z`` needs."""
        return np.array([[z.task in r.skills for r in self.robots] for z in self.zones],
                        dtype=bool).reshape(len(self.zones), self.num_robots)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def _finish(cls, values, at):
        s = cls(**values)
        if s.path["type"] == "circle" and s.path["speed"] / s.path["radius"] == 0.0:
            at.key("path").key("speed").fail(
                f"{s.path['speed']} m/s on a radius of {s.path['radius']} m is no angular rate "
                f"(it rounds to 0 rad/s): a larger speed or a smaller radius")
        path = s.make_path()
        if not math.isfinite(path.duration):
            at.key("path").fail(f"the path takes {path.duration} s (its speed or rate rounds "
                                f"its time to infinity): a larger speed or rate")
        if s.path["type"] == "waypoints" and s.duration is not None \
                and s.duration > path.duration + 1e-9:
            at.key("duration").fail(
                f"must be <= {path.duration:.6g} s, the time the waypoint path takes (a spline "
                f"has no reference past its end), got {s.duration}")
        if s.episode_time / s.dt > 10_000_000:
            at.key("dt").fail(f"{s.dt} s gives more than 10^7 steps over {s.episode_time} s")
        _check_path_visits_zones(s, path, at)
        return s


def zone_schedule(s: Scenario, path=None) -> list[tuple[int, float]]:
    """The zones the formation's nominal centre enters along the path, in order, with the time
    of each entry: ``[(zone, t), ...]``, the first ``(zone, 0.0)`` if the path starts in one.
    The nominal centre is the centroid of the robots' reference points (eq 27), each ``d``
    ahead of its slot's axle, in the shape the formation has when it gets there, the shape of
    the last zone it entered (at first, the zone holding the path's start, else the shape
    before any zone); an entry is judged on the zones shrunk by ``control.switch_margin``, as
    the simulation's switches are.  Raises ``OverflowError`` or ``FloatingPointError`` where
    the path overflows."""
    path = s.make_path() if path is None else path
    t = np.arange(0.0, s.episode_time + s.dt, s.dt)
    with np.errstate(over="raise", invalid="raise"):
        frames = path(t)
    if not all(np.isfinite(x).all() for x in frames):
        raise FloatingPointError("the path is not finite along the episode")
    p, p1 = frames[:2]
    heading = np.arctan2(p1[:, 1], p1[:, 0])
    ahead = s.model.d * np.stack([np.cos(heading), np.sin(heading)], -1)
    rects = np.array([z.rect for z in s.zones])
    mean = s.zone_offsets().mean(1)  # (Z + 1, 2): the centre's offset in each shape
    centres = p + ahead + formation.rotated(heading[None], mean[:, None])  # (Z + 1, T, 2)
    zone_at = zones.zone_of(centres, rects, s.control.switch_margin)  # per shape and time
    no_zone = len(s.zones)  # the row of the shape before any zone
    shape = int(zones.zone_of(p[0], rects))
    shape = no_zone if shape == zones.NO_ZONE else shape
    schedule, k = [], 0
    while k < len(t):
        here = zone_at[shape, k:]
        moves = np.flatnonzero((here != zones.NO_ZONE) & (here != shape))
        end = int(moves[0]) if len(moves) else len(here)
        if not schedule and shape != no_zone and (here[:end] == shape).any():
            schedule.append((shape, 0.0))
        if end == len(here):
            break
        shape, k = int(here[end]), k + end + 1  # entered: the centre is inside, in the old shape
        schedule.append((shape, float(t[k - 1])))
    return schedule


def _check_path_visits_zones(s: Scenario, path, at: At):
    """Every zone must hold the formation's nominal centre at some time along the path
    (:func:`zone_schedule`)."""
    try:
        visited = {z for z, _ in zone_schedule(s, path)}
    except (OverflowError, FloatingPointError):
        at.key("path").fail("the path or its derivatives (the references' speed, acceleration, "
                            "jerk) overflow along the episode: smaller speed, rate or size")
    for i, z in enumerate(s.zones):
        if i not in visited:
            at.key(f"zones[{i}]").fail(f"the path never brings the formation's centre into zone "
                                       f"{z.name!r} within {s.episode_time:.4g} s")


def build_path(spec: dict):
    args = {k: v for k, v in spec.items() if k != "type"}
    return {"line": formation.LinePath, "circle": formation.CirclePath,
            "lemniscate": formation.LemniscatePath, "waypoints": formation.WaypointPath}[
        spec["type"]](**args)


# --- loading -------------------------------------------------------------------------------------


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(scenario: str | Path | Scenario = "paper", **overrides) -> Scenario:
    """Load and validate a scenario: a built-in name, a TOML/YAML path, or a :class:`Scenario`.

    ``overrides`` are top-level keys applied on top, by the same rule as a file's
    ``extends = "..."`` applies the file's keys on top of its base (:func:`merge_overrides`):

    - a table (dict) merges into the table it overrides key by key, e.g.
      ``load_scenario("paper", dt=0.02, control={"reform_time": 2.0})`` keeps the paper's gains;
    - except that a table whose ``type`` differs from the overridden table's replaces it whole:
      ``path={"type": "waypoints", "points": [[0, 0], [10, 5]]}`` drops the line's ``heading``;
    - anything else, lists included (``robots``, ``zones``, ``k``), replaces the value.
    """
    if isinstance(scenario, Scenario):
        if not overrides:
            return scenario
        raw, source = to_raw(scenario), scenario.source.split(" (with overrides")[0]
    else:
        raw, source = _read(scenario)
    if overrides:
        raw = merge_overrides(raw, overrides)
        source = f"{source} (with overrides {sorted(overrides)})"
    return parse_scenario(raw, source)


def parse_scenario(raw: dict, source: str = "<scenario>") -> Scenario:
    """Validate a raw scenario mapping (as read from TOML) and build the :class:`Scenario`."""
    return read_table(Scenario, raw, At(source), source=source)


def merge_overrides(base: dict, over: dict) -> dict:
    """``base`` with ``over`` applied: a dict merges into a dict key by key (recursively) unless
    the two name different ``type``s, when it replaces it; everything else replaces."""
    out = copy.deepcopy(base)
    for name, value in over.items():
        old = out.get(name)
        if (isinstance(value, dict) and isinstance(old, dict)
                and value.get("type", old.get("type")) == old.get("type")):
            out[name] = merge_overrides(old, value)
        else:
            out[name] = copy.deepcopy(value)
    return out


def to_raw(s: Scenario) -> dict:
    """The mapping that :func:`parse_scenario` reads back into ``s`` (as a file would give it:
    lists for tuples, robot names for robot indices, no key for a ``None``)."""
    names = [r.name for r in s.robots]

    def raw(value, check):
        if isinstance(check, RobotRef):
            return names[value]
        if dataclasses.is_dataclass(value):
            values = {f.name: getattr(value, f.name) for f in keys_of(type(value))}
            return {f.name: raw(values[f.name], f.metadata["check"])
                    for f in keys_of(type(value)) if values[f.name] is not None
                    and not (f.metadata["implied"]
                             and values[f.name] == f.metadata["auto"](values))}
        if isinstance(value, dict):
            return {k: raw(v, None) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [raw(v, check) if isinstance(check, TableList) else raw(v, None)
                    for v in value]
        return value

    return raw(s, None)


# Limits of a scenario file: a file that passes them parses in bounded time and memory.
MAX_FILE_BYTES = 1 << 20  # 1 MiB (the built-in ones are ~2 KB)
MAX_PATH_CHARS, MAX_NAME_CHARS = 4096, 255
MAX_NESTING = 32  # tables and lists inside each other
MAX_VALUES = 200_000  # numbers, strings, tables and lists in one file
MAX_INT = 2 ** 63  # larger integers are refused (a float's range ends near 1.8e308)


def _regular_file(name_or_path, path: Path) -> Path | None:
    """``path`` if it names a regular file, None if nothing is there; a ValueError for an
    over-long name, a directory, a FIFO, a device (``/dev/zero``) or an unreadable path."""
    text = str(path)
    if len(text) > MAX_PATH_CHARS or any(len(part) > MAX_NAME_CHARS for part in path.parts):
        raise ValueError(f"scenario: {short(str(name_or_path))}: path too long (at most "
                         f"{MAX_PATH_CHARS} characters, {MAX_NAME_CHARS} per name)")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise ValueError(f"scenario: {short(text)}: cannot be read: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        kind = "a directory" if stat.S_ISDIR(st.st_mode) else "not a regular file"
        raise ValueError(f"{text}: {kind}; expected a .toml, .yaml or .yml scenario file")
    return path


def _read_text(path: Path) -> str:
    """The file's UTF-8 text, at most :data:`MAX_FILE_BYTES`; opened without blocking and
    checked again once open (the path may have been swapped for a FIFO meanwhile)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_BINARY", 0))
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read: {exc.strerror}") from exc
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
            raise ValueError(f"{path}: not a regular file")
        data = f.read(MAX_FILE_BYTES + 1)
    if len(data) > MAX_FILE_BYTES:
        raise ValueError(f"{path}: larger than {MAX_FILE_BYTES} bytes; not a scenario file")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text (byte {exc.start}: {exc.reason})") from None


def _safe_yaml(text: str, path: Path):
    """``yaml.safe_load`` after refusing aliases (``*name``: a few hundred bytes of them
    expand to billions of values, or to a table containing itself) and deep nesting."""
    try:
        import yaml
    except ModuleNotFoundError as exc:
        raise ValueError(f"{path}: YAML scenarios need PyYAML "
                         "(pip install 'formation-env[yaml]')") from exc
    depth = 0
    for event in yaml.parse(text, Loader=yaml.SafeLoader):
        where = f"line {event.start_mark.line + 1}" if event.start_mark else "?"
        if isinstance(event, yaml.AliasEvent):
            raise ValueError(f"{path}: {where}: YAML aliases (*{str(event.anchor)[:40]}) are "
                             f"not allowed in a scenario file")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_NESTING:
                raise ValueError(f"{path}: {where}: nested deeper than {MAX_NESTING} levels")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
    return yaml.safe_load(text)


def _check_structure(data, path: Path) -> None:
    """Depth, size, key types and integer range of parsed data, walked without recursion;
    a ValueError naming the file and the key."""
    todo, count = [(data, "", 0)], 0
    while todo:
        value, key_path, depth = todo.pop()
        count += 1
        if count > MAX_VALUES:
            raise ValueError(f"{path}: more than {MAX_VALUES} values; not a scenario file")
        if depth > MAX_NESTING:
            raise ValueError(f"{path}: {key_path}: nested deeper than {MAX_NESTING} levels")
        if isinstance(value, dict):
            for k, v in value.items():
                if not isinstance(k, str):
                    raise ValueError(f"{path}: {key_path or 'top level'}: keys must be text, got "
                                     f"{short(k)}")
                todo.append((v, f"{key_path}.{k}" if key_path else k, depth + 1))
        elif isinstance(value, list):
            todo.extend((v, f"{key_path}[{i}]", depth + 1) for i, v in enumerate(value))
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) >= MAX_INT:
            raise ValueError(f"{path}: {key_path}: integer out of range (|x| < 2**63), got "
                             f"{short(value)}")


def _read(name_or_path, _depth: int = 0) -> tuple[dict, str]:
    if not isinstance(name_or_path, (str, Path)):
        raise ValueError(f"scenario: expected a built-in name {builtin_scenarios()}, a path or a "
                         f"Scenario, got {type(name_or_path).__name__}")
    path = Path(name_or_path)
    builtin = SCENARIO_DIR / f"{name_or_path}.toml"
    if (path.suffix == "" and len(str(name_or_path)) <= MAX_NAME_CHARS
            and "/" not in str(name_or_path) and builtin.is_file()):
        path = builtin
    elif _regular_file(name_or_path, path) is None:
        where = "" if path.is_absolute() else f" (relative to the working directory {Path.cwd()})"
        raise ValueError(f"scenario: {short(str(name_or_path))} is neither a built-in scenario "
                         f"{builtin_scenarios()} nor an existing file{where}")
    if path.suffix not in (".toml", ".yaml", ".yml"):  # before reading anything
        raise ValueError(f"{path}: expected a .toml, .yaml or .yml file")
    text = _read_text(path)
    try:
        if path.suffix == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                import tomli as tomllib
            data = tomllib.loads(text)
        else:
            data = _safe_yaml(text, path)
    except ValueError as exc:
        if str(path) in str(exc):
            raise
        raise ValueError(f"{path}: cannot parse: {short(str(exc), 300)}") from exc
    except RecursionError:
        raise ValueError(f"{path}: nested deeper than {MAX_NESTING} levels") from None
    except Exception as exc:  # yaml.YAMLError and friends
        raise ValueError(f"{path}: cannot parse: {short(str(exc), 300)}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a table of keys at the top level")
    _check_structure(data, path)
    if "extends" in data:
        # A file may build on another: its keys apply on top of the base's, as overrides do.
        base = data.pop("extends")
        if not isinstance(base, str) or _depth > 8:
            raise ValueError(f"{path}: extends: expected the name or path of one scenario "
                             f"(at most 8 levels), got {short(base)}")
        if not Path(base).is_absolute() and len(base) <= MAX_PATH_CHARS:
            try:
                if (path.parent / base).exists():
                    base = str(path.parent / base)
            except OSError:  # an over-long name: _read says so
                pass
        try:
            base_raw, _ = _read(base, _depth + 1)
        except ValueError as exc:
            raise ValueError(f"{path}: extends: {exc}") from exc
        data = merge_overrides(base_raw, data)
    # errors name a built-in file by its name, any other by its full path (which file it was)
    return data, (path.name if path.parent == SCENARIO_DIR else str(path.resolve()))


# --- the schema as documentation ------------------------------------------------------------------


def schema_tables() -> dict[str, type]:
    """Every table of a scenario file by its name in the docs: ``""`` the top level,
    ``"model"``, ..., ``"path.line"``, ..., ``"robots"``, ``"zones"``."""
    out = {"": Scenario}
    for f in keys_of(Scenario):
        check = f.metadata["check"]
        if isinstance(check, (Table, TableList)):
            out[f.name] = check.cls
        elif isinstance(check, PathTable):
            out.update({f"{f.name}.{kind}": cls for kind, cls in PATHS.items()})
    return out


REFERENCE_COMMAND = ("python -c 'import formation_env.scenario as s; "
                     "print(s.reference(), end=\"\")' > docs/scenario-keys.md")


def reference() -> str:
    """The reference of every key, as Markdown (``docs/scenario-keys.md``)."""
    lines = ["# Scenario keys", "",
             "Generated from the schema in `formation_env/scenario/schema.py` by", "",
             f"    {REFERENCE_COMMAND}", "",
             "(tests/test_scenario.py checks that it is current).", ""]
    for name, cls in schema_tables().items():
        title = ("Top level" if not name else f"`[[{name}]]`" if name in ("robots", "zones")
                 else f"`[path]` with `type = \"{name.split('.')[1]}\"`" if "." in name
                 else f"`[{name}]`")
        lines += [f"## {title}", "", "| key | allowed | default | what |", "|---|---|---|---|"]
        for f in keys_of(cls):
            if f.default is not MISSING:
                default = "none" if f.default is None else f"`{_toml(f.default)}`"
            elif f.default_factory is not MISSING:
                default = "the table's defaults"
            elif f.metadata["auto"] is not None:
                default = "from other keys"
            else:
                default = "required"
            lines.append(f"| `{f.name}` | {f.metadata['check'].allowed} | {default} | "
                         f"{f.metadata['doc']} |")
        lines.append("")
    return "\n".join(lines)


def _toml(value) -> str:
    """A default as it would be written in a TOML file."""
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(map(_toml, value)) + "]"
    if isinstance(value, bool):
        return "true" if value else "false"
    return f'"{value}"' if isinstance(value, str) else repr(value)
