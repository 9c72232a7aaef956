"""Generated missions: seeded random scenarios for training and held-out evaluation.

``generate_scenario(seed, **ranges)`` draws one mission and builds it through the same parser
as a scenario file (:func:`formation_env.scenario.parse_scenario`), so it passes the same
validation (zones inside the path's reach, skills and specialists consistent, ...).  A mission
has:

* ``num_robots`` robots (4-12), each task shared by ``skill_share`` robots (1-3): which robots
  can lead which zone, and so how much leader choice there is;
* ``num_zones`` zones, each with a task (all ``num_tasks`` tasks appear; two zones in a row
  never share one), its specialist (one of the capable robots), a formation shape
  (``line_abreast``, ``column``, ``wedge``, ``diamond``) and spacing;
* a layout and path type: ``strip`` (zones side by side along x, crossed by a ``line`` or a
  ``waypoints`` spline that wanders in y) or ``ring`` (a ``circle`` through quadrant or
  half-plane zones; 2 or 4 zones only);
* a speed, and the control of ``six_robots`` (repulsion gain 8, range 2.4 m, a 3 m switch
  margin).

Zones are at least 12 m deep along the path, so each re-formation has ~13 s or more at the
highest speed before the next zone; the ring's radius leaves 5 m between the circle's centre and
the formation's inner flank; columns are kept to 6 robots and larger groups get wider spacing.
Every mission is *completable*: :func:`check_mission` drives it with the reference controller
and the paper's rule to the path's end, every zone entered, with no body overlap; a draw that
fails (about one in eight: mostly bodies touching in a re-formation of many robots) is redrawn
from a derived seed (:func:`attempt_seed`), so a mission is still a function of its seed.
tests/test_generate.py checks this on many seeds.

Families
--------
A :class:`MissionFamily` fixes what the spaces depend on, the robot count, the zone count and
the task set, and draws everything else per mission; its missions' observation and action spaces
are therefore identical (no padding or masks needed).  ``"generated"`` (6 robots, 4 zones,
4 tasks) is the built-in family: ``LeaderSelectWrapper("generated")`` draws a new mission at
every reset, and ``LeaderSelectVecEnv("generated", B)`` one per round (see its docstring).
Mission ``k`` of a family seeded ``s`` is ``generate_scenario(family.mission_seed(s, k), ...)``;
evaluate on seeds disjoint from training (e.g. training from 0, evaluation from 10**6).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from formation_env.core import formation
from formation_env.scenario import Scenario, parse_scenario

TASKS = ("survey", "sampling", "manipulation", "transport", "inspection", "mapping", "welding",
         "lifting")
SHAPES = ("line_abreast", "column", "wedge", "diamond")
LAYOUTS = ("strip", "ring")
PATHS = {"strip": ("line", "waypoints"), "ring": ("circle",)}
COLORS = ("#d62728", "#ff7f0e", "#2ca02c", "#1f77b4", "#9467bd", "#8c564b", "#e377c2",
          "#7f7f7f", "#bcbd22", "#17becf", "#393b79", "#637939")
MIN_ZONE_DEPTH = 12.0  # m along the path
RING_CLEARANCE = 5.0  # m from the circle's centre to the formation's inner flank
# six_robots' gains and hysteresis; smooth 4 s re-formations onto the nearest slots (the paper's
# instantaneous exchange sends a new leader straight through a long formation)
CONTROL = dict(repulsion_gain=8.0, repulsion_range=2.4, switch_margin=3.0, reform_time=4.0,
               slot_assignment="min_travel")
LONG_COLUMN = 6  # robots: longer columns make a new leader pass every other robot
DEFAULTS = dict(num_robots=(4, 12), num_zones=(2, 5), num_tasks=(2, 4), skill_share=(1, 3),
                speed=(0.5, 0.9), zone_depth=(MIN_ZONE_DEPTH, 18.0), spacing=(1.6, 2.6),
                layouts=LAYOUTS, shapes=SHAPES)


def _interval(name, value, low, high, integer):
    """``value``: one number or ``(lo, hi)`` within ``[low, high]``."""
    lo, hi = (value, value) if np.isscalar(value) else tuple(value) if len(value) == 2 else (
        None, None)
    ok = lo is not None and all(
        isinstance(v, (int, np.integer)) if integer else isinstance(v, (int, float, np.number))
        for v in (lo, hi)) and not any(isinstance(v, bool) for v in (lo, hi))
    if not (ok and low <= lo <= hi <= high):
        kind = "integers" if integer else "numbers"
        raise ValueError(f"{name}: expected one value or [low, high], {kind} within "
                         f"[{low}, {high}], got {value!r}")
    return lo, hi


def _choices(name, value, allowed):
    value = (value,) if isinstance(value, str) else tuple(value)
    bad = [v for v in value if v not in allowed]
    if not value or bad:
        raise ValueError(f"{name}: expected a non-empty list of {list(allowed)}, got {value!r}")
    return value


def generate_raw(seed: int, num_robots=DEFAULTS["num_robots"], num_zones=DEFAULTS["num_zones"],
                 num_tasks=DEFAULTS["num_tasks"], skill_share=DEFAULTS["skill_share"],
                 speed=DEFAULTS["speed"], zone_depth=DEFAULTS["zone_depth"],
                 spacing=DEFAULTS["spacing"], layouts=LAYOUTS, shapes=SHAPES,
                 slot_gap=None) -> dict:
    """The raw scenario mapping (as a TOML file would give it) of mission ``seed``; each range
    is one value or ``[low, high]`` drawn uniformly (integers inclusive).

    ``slot_gap`` [m]: the least distance between two slots of a zone's shape; a zone whose drawn
    spacing gives less has both its spacings scaled up to it (rounded up to the centimetre).
    None (default): the spacing as drawn, which can put neighbouring slots inside the
    repulsion range (2.4 m), where the potential field holds the robots off their slots (a
    steady formation error of about 1 m that never settles: docs/results.md, section 4).
    The draws are the same either way, so a mission differs only in its spacings."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    n_lo, n_hi = _interval("num_robots", num_robots, 4, 12, True)
    z_lo, z_hi = _interval("num_zones", num_zones, 2, 8, True)
    t_lo, t_hi = _interval("num_tasks", num_tasks, 1, len(TASKS), True)
    s_lo, s_hi = _interval("skill_share", skill_share, 1, 3, True)
    v_lo, v_hi = _interval("speed", speed, 0.1, 1.0, False)
    d_lo, d_hi = _interval("zone_depth", zone_depth, MIN_ZONE_DEPTH, 100.0, False)
    p_lo, p_hi = _interval("spacing", spacing, 1.5, 4.0, False)
    layouts, shapes = _choices("layouts", layouts, LAYOUTS), _choices("shapes", shapes, SHAPES)
    if slot_gap is not None and (isinstance(slot_gap, bool) or not isinstance(
            slot_gap, (int, float, np.number)) or not 0.0 < slot_gap <= 4.0):
        raise ValueError(f"slot_gap: expected None or a number in (0, 4] m, got {slot_gap!r}")

    n = int(rng.integers(n_lo, n_hi + 1))
    z = int(rng.integers(z_lo, z_hi + 1))
    t = int(rng.integers(t_lo, min(t_hi, z) + 1))
    if t_lo > z:
        raise ValueError(f"num_tasks: at least {t_lo} tasks need at least as many zones; "
                         f"num_zones allows {z}")
    if t == 1 and z > 1:
        t = 2 if t_hi >= 2 else 1  # consecutive zones differ in task where they can
    usable = [lay for lay in layouts if lay == "strip" or z in (2, 4)]
    if not usable:
        raise ValueError(f"layouts: 'ring' takes 2 or 4 zones, num_zones gave {z}")
    layout = usable[int(rng.integers(len(usable)))]
    tasks = sorted(rng.choice(TASKS, t, replace=False).tolist())

    # skills: each task shared by skill_share robots (at most all of them)
    skills = [[] for _ in range(n)]
    for task in tasks:
        share = min(int(rng.integers(s_lo, s_hi + 1)), n)
        for i in rng.choice(n, share, replace=False):
            skills[i].append(task)
    robots = [dict(name=f"robot_{i}", color=COLORS[i % len(COLORS)], skills=sorted(s))
              for i, s in enumerate(skills)]

    # zone tasks: every task once (shuffled), the rest drawn, no two in a row alike
    zone_tasks = list(rng.permutation(tasks))
    while len(zone_tasks) < z:
        others = [x for x in tasks if x != zone_tasks[-1]] or tasks
        zone_tasks.append(others[int(rng.integers(len(others)))])
    for k in range(1, z):  # repair a repeat the permutation left at the joint
        if zone_tasks[k] == zone_tasks[k - 1] and t > 1:
            swap = next((j for j in range(z) if zone_tasks[j] != zone_tasks[k]
                         and (j == 0 or zone_tasks[j - 1] != zone_tasks[k])
                         and (j + 1 >= z or zone_tasks[j + 1] != zone_tasks[k])
                         and (zone_tasks[k - 1] != zone_tasks[j])
                         and (k + 1 >= z or zone_tasks[k + 1] != zone_tasks[j])), None)
            if swap is not None:
                zone_tasks[k], zone_tasks[swap] = zone_tasks[swap], zone_tasks[k]

    usable_shapes = [sh for sh in shapes if sh != "column" or n <= LONG_COLUMN] or ["wedge"]
    zone_shapes = [usable_shapes[int(rng.integers(len(usable_shapes)))] for _ in range(z)]
    # larger groups get more room: the low end of the spacing rises 0.1 m per robot beyond 4
    floor = min(p_lo + 0.1 * (n - 4), p_hi)
    zone_spacing = [[round(float(rng.uniform(floor, p_hi)), 2),
                     round(float(rng.uniform(floor, p_hi)), 2)] for _ in range(z)]
    if slot_gap is not None:
        zone_spacing = [_widened(sh, n, sp, slot_gap) for sh, sp in zip(zone_shapes, zone_spacing)]
    v = round(float(rng.uniform(v_lo, v_hi)), 3)
    # the widest flank of any zone's shape: half the robots side by side
    flank = max(((n - 1 + 1) // 2) * sp[1] for sp in zone_spacing)
    # depths on a 0.5 m grid: edges exact in binary, so adjacent zones share them exactly
    depth = [max(np.round(2 * rng.uniform(d_lo, d_hi)) / 2, np.ceil(2 * d_lo) / 2)
             for _ in range(z)]
    if layout == "strip":
        rects, path = _strip(rng, depth, v, PATHS["strip"][int(rng.integers(2))], flank)
    else:
        rects, path = _ring(rng, z, v, flank, d_lo, d_hi)
    zone_list = []
    for k in range(z):
        capable = [i for i in range(n) if zone_tasks[k] in skills[i]]
        x, y, w, h = (float(c) for c in rects[k])
        zone_list.append(dict(name=f"Z{k}", x=x, y=y, width=w, height=h, task=zone_tasks[k],
                              leader=f"robot_{capable[int(rng.integers(len(capable)))]}",
                              shape=zone_shapes[k], spacing=zone_spacing[k]))
    return dict(name=f"generated_{int(seed)}",
                description=f"Generated mission {int(seed)}: {n} robots, {z} zones ({layout}, "
                            f"{path['type']} path), tasks {', '.join(tasks)}.",
                dt=0.05, model=dict(torque_limit=10.0), control=dict(CONTROL), path=path,
                robots=robots, zones=zone_list)


def _widened(shape, n, spacing, gap):
    """``spacing`` scaled up so that no two slots of ``shape`` are closer than ``gap``."""
    off = formation.shape_offsets(shape, n, spacing)
    dist = np.linalg.norm(off[:, None] - off[None], axis=-1)
    closest = dist[np.triu_indices(n, 1)].min()
    if closest >= gap:
        return spacing
    return [float(np.ceil(100 * x * gap / closest) / 100) for x in spacing]


def _strip(rng, depth, speed, kind, flank):
    """Zones side by side along x from x = 0, tall enough for any formation; a line or a spline
    from inside the first zone to near the end of the last."""
    edges = np.concatenate([[0.0], np.cumsum(depth)])
    height = 2 * float(np.ceil(flank + 20.0))
    rects = [(edges[k], -height / 2, depth[k], height) for k in range(len(depth))]
    start, end = 0.5 * depth[0], edges[-1] - 1.0
    if kind == "line":
        return rects, dict(type="line", start=[round(start, 3), 0.0], heading=0.0, speed=speed,
                           length=round(end - start, 3))
    count = max(3, int((end - start) // 10.0) + 1)  # a point every >= 10 m along x
    xs = np.linspace(start, end, count)
    amplitude = float(rng.uniform(0.0, 4.0))
    ys = amplitude * rng.uniform(-1.0, 1.0, count)
    ys[0] = 0.0
    points = [[round(float(x), 3), round(float(y), 3)] for x, y in zip(xs, ys)]
    return rects, dict(type="waypoints", points=points, speed=speed)


def _ring(rng, z, speed, flank, d_lo, d_hi):
    """Quadrants (4 zones) or half-planes (2) about the origin, and a circle through them: one
    turn less most of a zone, from the middle of the first to past the middle of the last."""
    radius = max(float(rng.uniform(10.0, 16.0)), flank + RING_CLEARANCE,
                 2 * d_lo / np.pi)  # a quarter turn is at least the minimum zone depth
    big = float(np.ceil(radius + flank + 30.0))
    if z == 4:  # NE, NW, SW, SE: counter-clockwise
        rects = [(0.0, 0.0, big, big), (-big, 0.0, big, big), (-big, -big, big, big),
                 (0.0, -big, big, big)]
        phase = np.pi / 4
    else:  # north then south
        rects = [(-big, 0.0, 2 * big, big), (-big, -big, 2 * big, big)]
        phase = np.pi / 2
    turns = (z - 1 + 0.2) / z  # from mid-zone 0 to just past the last zone's middle
    return rects, dict(type="circle", centre=[0.0, 0.0], radius=round(radius, 3),
                       speed=speed, phase=round(phase, 4), turns=round(turns, 4))


MAX_ATTEMPTS = 20


def attempt_seed(seed: int, attempt: int) -> int:
    """The generator seed of attempt ``attempt`` of mission ``seed`` (attempt 0: ``seed``)."""
    if attempt == 0:
        return int(seed)
    return int(np.random.SeedSequence([int(seed), int(attempt)]).generate_state(1)[0])


def verified(make_raw, seed: int, source: str, verify: bool = True) -> Scenario:
    """The first of ``make_raw(attempt_seed(seed, k))``, ``k = 0, 1, ...``, that the reference
    controller completes (:func:`check_mission`; without ``verify``, attempt 0 unchecked)."""
    for attempt in range(MAX_ATTEMPTS if verify else 1):
        raw = make_raw(attempt_seed(seed, attempt))
        raw["description"] += f" Attempt {attempt}."
        scenario = parse_scenario(raw, source)
        if not verify or check_mission(scenario, seed=0)["completed"]:
            return scenario
    raise ValueError(f"{source}: no completable mission in {MAX_ATTEMPTS} attempts; widen the "
                     f"ranges (spacing, zone_depth) or lower num_robots")


def generate_scenario(seed: int, verify: bool = True, **ranges) -> Scenario:
    """Mission ``seed`` as a validated :class:`Scenario` (see the module docstring for the
    ``ranges``: ``num_robots``, ``num_zones``, ``num_tasks``, ``skill_share``, ``speed``,
    ``zone_depth``, ``spacing``, ``layouts``, ``shapes``).

    ``verify`` (default): the mission is one the reference controller completes with the
    paper's rule (:func:`check_mission`, about 0.1-0.5 s); draws that it does not complete (about
    one in eight, mostly a body overlap in a re-formation of many robots) are redrawn from the
    seeds :func:`attempt_seed` gives, so the result is still a function of ``seed``."""
    generate_raw(seed, **ranges)  # bad arguments fail here, before any simulation
    return verified(lambda s: generate_raw(s, **ranges), seed, f"generate_scenario({seed})",
                    verify)


@dataclasses.dataclass(frozen=True)
class MissionFamily:
    """Missions with a fixed robot count, zone count and task set (so fixed spaces); every other
    feature drawn per mission from :func:`generate_scenario`'s ranges."""

    name: str = "generated"
    num_robots: int = 6
    num_zones: int = 4
    tasks: tuple = ("manipulation", "sampling", "survey", "transport")
    ranges: tuple = ()  # further (key, value) ranges for generate_raw

    def __post_init__(self):
        _interval("num_robots", self.num_robots, 4, 12, True)
        _interval("num_zones", self.num_zones, 2, 8, True)
        if not (self.tasks and set(self.tasks) <= set(TASKS) and len(set(self.tasks)) == len(
                self.tasks) and len(self.tasks) <= self.num_zones):
            raise ValueError(f"tasks: expected 1..num_zones distinct names of {list(TASKS)}, "
                             f"got {self.tasks!r}")
        object.__setattr__(self, "tasks", tuple(sorted(self.tasks)))

    @staticmethod
    def mission_seed(seed: int, index: int) -> int:
        """The generator seed of mission ``index`` of a family run seeded ``seed``."""
        return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])

    def raw(self, seed: int) -> dict:
        raw = generate_raw(seed, num_robots=self.num_robots, num_zones=self.num_zones,
                           num_tasks=len(self.tasks), **dict(self.ranges))
        drawn = sorted({zone["task"] for zone in raw["zones"]})
        rename = dict(zip(drawn, self.tasks))  # the family's task names, in the same order
        for zone in raw["zones"]:
            zone["task"] = rename[zone["task"]]
        for robot in raw["robots"]:
            robot["skills"] = sorted(rename[s] for s in robot["skills"])
        raw["name"] = f"{self.name}_{seed}"
        head = raw["description"].split(", tasks ")[0].replace("Generated mission", self.name)
        raw["description"] = f"{head}, tasks {', '.join(self.tasks)}."
        return raw

    def draw(self, seed: int, verify: bool = True) -> Scenario:
        """Mission ``seed`` of this family (``verify``: as in :func:`generate_scenario`)."""
        return verified(self.raw, seed, f"{self.name} mission {seed}", verify)


# the repulsion range (CONTROL) plus 0.2 m: neighbouring slots outside the potential field
SPACED_GAP = CONTROL["repulsion_range"] + 0.2
FAMILIES = {"generated": MissionFamily(),
            # the same draws, every zone's slots at least SPACED_GAP apart, so that every
            # re-formation can settle (docs/results.md, section 4)
            "generated_spaced": MissionFamily(name="generated_spaced",
                                              ranges=(("slot_gap", SPACED_GAP),))}


def family(scenario) -> MissionFamily | None:
    """The family ``scenario`` names (a :class:`MissionFamily` or a name in :data:`FAMILIES`),
    else None."""
    if isinstance(scenario, MissionFamily):
        return scenario
    return FAMILIES.get(scenario) if isinstance(scenario, str) else None


_MISSION_CHECK = []  # the check (envs/leader_choice.py's drive_mission), registered on import


def register_mission_check(check) -> None:
    """Set the function :func:`check_mission` calls: the env layer drives a mission with the
    reference controller (``envs/leader_choice.py`` registers its ``drive_mission`` when
    imported, as ``import formation_env`` does), so this layer imports no env."""
    _MISSION_CHECK[:] = [check]


def check_mission(scenario, seed: int = 0, shuffle: bool = False) -> dict:
    """Drive ``scenario`` with the reference controller and the paper's ``specialist`` rule
    (``shuffle``: the robots dealt to the start slots in a seeded random order):
    ``completed`` (the path's end reached with no body overlap and every zone entered),
    ``collision``, ``zones_entered`` (names), ``decisions``, ``steps``
    (:func:`formation_env.envs.leader_choice.drive_mission`)."""
    if not _MISSION_CHECK:
        raise RuntimeError("check_mission: import formation_env first (its env layer drives "
                           "the mission)")
    return _MISSION_CHECK[0](scenario, seed, shuffle)
