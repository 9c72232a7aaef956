"""Hostile scenarios and start poses, property-based (hypothesis): a scenario is either refused
with a ValueError naming the file, or it runs with finite state; no other exception escapes."""

import copy
import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from formation_env.core.simulation import Simulation
from formation_env.scenario import SCENARIO_DIR, parse_scenario

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def paper_raw():
    import tomllib

    return tomllib.loads((SCENARIO_DIR / "paper.toml").read_text())


def leaves(tree, prefix=()):
    """Every (key path, value) of a nested dict/list."""
    if isinstance(tree, dict):
        items = tree.items()
    elif isinstance(tree, list):
        items = enumerate(tree)
    else:
        yield prefix, tree
        return
    yield prefix, tree
    for k, v in items:
        yield from leaves(v, prefix + (k,))


PATHS = [p for p, _ in leaves(paper_raw()) if p]
HOSTILE = st.one_of(st.none(), st.booleans(), st.just(math.nan), st.just(math.inf),
                    st.just(-math.inf), st.integers(-10**6, 10**6),
                    st.floats(-1e308, 1e308), st.text(max_size=5), st.just([]), st.just({}),
                    st.lists(st.floats(-100, 100), max_size=4), st.just([[0, 0], [1, 1]]))


def run_finite(scenario, steps=200, poses=None):
    sim = Simulation(scenario, 1)
    sim.reset(seeds=[0], poses=poses)
    for _ in range(min(steps, scenario.max_steps)):
        sim.step(sim.reference_torques())
        assert np.isfinite(sim.state).all()
        assert (np.abs(sim.state[..., 2]) <= np.pi).all()
        assert np.isfinite(sim.observe()).all()
    return sim


@FAST
@given(st.data())
def test_any_single_corruption_is_refused_or_runs(data):
    raw = paper_raw()
    path = data.draw(st.sampled_from(PATHS))
    value = data.draw(HOSTILE)
    node = raw
    for key in path[:-1]:
        node = node[key]
    if data.draw(st.booleans()) and isinstance(node, dict):
        del node[path[-1]]  # a missing key
    else:
        node[path[-1]] = copy.deepcopy(value)
    try:
        scenario = parse_scenario(raw, "fuzz.toml")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.toml: "), exc
        return
    run_finite(scenario, steps=60)


def schema_keys():
    """``(table, key)`` of every key of the schema, also those paper.toml leaves out."""
    from formation_env.scenario import keys_of, schema_tables

    return [(name, f.name) for name, cls in schema_tables().items() for f in keys_of(cls)]


PATH_REQUIRED = {"line": {"length": 20.0}, "circle": {"radius": 8.0}, "lemniscate": {"size": 8.0},
                 "waypoints": {"points": [[-4.8, 0.0], [15.0, 0.0]]}}


@settings(FAST, max_examples=100)
@given(st.data())
def test_any_schema_key_set_to_anything_is_refused_or_runs(data):
    raw = paper_raw()
    table, key = data.draw(st.sampled_from(schema_keys()))
    if table in ("robots", "zones"):
        node = data.draw(st.sampled_from(raw[table]))
    elif table.startswith("path."):  # a path of that type, with its required key
        kind = table[len("path."):]
        node = raw["path"] = {"type": kind, **PATH_REQUIRED[kind]}
    else:
        node = raw.setdefault(table, {}) if table else raw
    node[key] = copy.deepcopy(data.draw(HOSTILE))
    try:
        scenario = parse_scenario(raw, "fuzz.toml")
    except ValueError as exc:
        assert str(exc).startswith("fuzz.toml: "), exc
        return
    run_finite(scenario, steps=60)


@FAST
@given(n=st.integers(1, 6), shapes=st.lists(st.sampled_from(["line_abreast", "column", "wedge",
                                                              "diamond"]), min_size=1,
                                             max_size=4),
       dt=st.floats(0.01, 0.1), gain=st.floats(0.0, 10.0), reach=st.floats(0.5, 3.0),
       reform=st.floats(0.0, 8.0), payload=st.floats(0.0, 0.8), viscous=st.floats(0.0, 2.0),
       coulomb=st.floats(0.0, 2.0), amplitude=st.floats(0.0, 0.3))
def test_valid_random_scenarios_run_with_finite_state(n, shapes, dt, gain, reach, reform,
                                                      payload, viscous, coulomb, amplitude):
    skills = [f"task{i % len(shapes)}" for i in range(n)]
    zones = [dict(name=f"Z{k}", x=-10.0 + 12.0 * k, y=-15.0, width=12.0, height=30.0,
                  task=skills[k % n], shape=shape, spacing=[1.5, 1.5])
             for k, shape in enumerate(shapes)]
    raw = dict(name="random", dt=dt, substeps=4,  # Coulomb friction up to 2 N is stiff
               control=dict(repulsion_gain=gain, repulsion_range=reach,
                            reform_time=0.0 if reform < dt else reform),
               disturbance=dict(payload=[0.0, payload], viscous=[0.0, viscous],
                                coulomb=[0.0, coulomb], torque_amplitude=[0.0, amplitude]),
               path=dict(type="line", start=[-6.0, 0.0], speed=0.8, length=12.0 * len(shapes)),
               robots=[dict(name=f"r{i}", skills=[skills[i]]) for i in range(n)], zones=zones)
    run_finite(parse_scenario(raw, "random.toml"))


@FAST
@given(poses=st.lists(st.tuples(st.floats(-30, 30), st.floats(-30, 30), st.floats(-10, 10)),
                      min_size=3, max_size=3),
       pile_up=st.booleans())
def test_hostile_start_poses_stay_finite(poses, pile_up):
    """Overlapping robots, robots outside every zone, all robots at one point."""
    poses = np.array(poses)
    if pile_up:
        poses[:] = poses[0]
    run_finite(parse_scenario(paper_raw(), "paper.toml"), steps=100, poses=poses[None])


def test_all_robots_on_one_point_separate():
    sim = run_finite(parse_scenario(paper_raw(), "paper.toml"), steps=200,
                     poses=np.zeros((1, 3, 3)))
    assert sim.measurements()["min_separation"][0] > 0.5
