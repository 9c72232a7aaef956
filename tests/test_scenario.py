"""Scenario loading and validation: every refusal names the file, the key path and the reason."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest

from formation_env import builtin_scenarios, load_scenario
from formation_env.scenario import SCENARIO_DIR, Scenario, parse_scenario


def paper_raw():
    import tomllib

    return tomllib.loads((SCENARIO_DIR / "paper.toml").read_text())


def refuse(raw, *fragments):
    with pytest.raises(ValueError) as info:
        parse_scenario(raw, "bad.toml")
    message = str(info.value)
    assert message.startswith("bad.toml: "), message
    for fragment in fragments:
        assert fragment in message, message
    return message


def test_builtins_load_and_describe_the_paper():
    assert {"paper", "paper_disturbed", "six_robots"} <= set(builtin_scenarios())
    s = load_scenario("paper")
    assert [r.name for r in s.robots] == ["red", "green", "pink"]
    assert [(z.name, z.leader) for z in s.zones] == [("A", 0), ("B", 1), ("C", 2)]
    assert s.model.mass == 10.0 and s.model.wheel_radius == 0.05 and s.model.d == 0.8
    assert s.max_steps == 800
    six = load_scenario("six_robots")
    assert six.num_robots == 6 and len(six.zones) == 4
    assert (six.capable().sum(1) == 2).all()  # every task can be led by two robots


def test_disturbed_extends_paper():
    s = load_scenario("paper_disturbed")
    assert s.name == "paper_disturbed" and s.disturbance.payload == (0.2, 0.5)
    assert s.zones == load_scenario("paper").zones and s.disturbance.active


def test_overrides_merge_into_sections():
    s = load_scenario("paper", dt=0.02, control={"reform_time": 2.0})
    assert s.dt == 0.02 and s.control.reform_time == 2.0
    assert s.control.repulsion_gain == load_scenario("paper").control.repulsion_gain
    assert load_scenario(s) is s
    again = load_scenario(s, dt=0.01)
    assert again.dt == 0.01 and again.control == s.control and again.zones == s.zones


def test_paper_variant_is_the_literal_model():
    s = load_scenario("paper", model={"variant": "paper"})
    assert s.model.inertia_about == "reference_point" and s.model.coriolis_sign == -1.0
    plant = s.model.plant()
    assert float(plant.mbar_w) == pytest.approx(5.0 - 10 * 0.64)  # -1.4, non-physical
    assert float(plant.coriolis) == pytest.approx(-2 * 10 * 0.8)


def test_files_toml_and_yaml(tmp_path):
    yaml = pytest.importorskip("yaml")
    raw = paper_raw()
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(raw))
    assert load_scenario(tmp_path / "s.yaml").zones == load_scenario("paper").zones
    (tmp_path / "child.toml").write_text('extends = "paper"\ndt = 0.1\n')
    assert load_scenario(tmp_path / "child.toml").dt == 0.1
    (tmp_path / "broken.toml").write_text("dt = [\n")
    with pytest.raises(ValueError, match="broken.toml: cannot parse"):
        load_scenario(tmp_path / "broken.toml")
    (tmp_path / "nan.toml").write_text('extends = "paper"\ndt = nan\n')
    with pytest.raises(ValueError, match=r"nan.toml: dt: must be finite"):
        load_scenario(tmp_path / "nan.toml")
    with pytest.raises(ValueError, match="neither a built-in scenario"):
        load_scenario("no_such_scenario")
    with pytest.raises(ValueError, match=r"\.txt"):
        (tmp_path / "s.txt").write_text("")
        load_scenario(tmp_path / "s.txt")


def with_zone(raw, i, **fields):
    raw = copy.deepcopy(raw)
    raw["zones"][i].update(fields)
    return raw


def test_refusals_name_the_key_path():
    raw = paper_raw()
    refuse(with_zone(raw, 1, width=-2.0), "zones[1].width", "must be > 0")
    refuse(with_zone(raw, 1, height=0), "zones[1].height")
    refuse(with_zone(raw, 1, x=0.0), "zones[1]", "overlaps zone 'A'")
    refuse(with_zone(raw, 2, task="welding"), "zones[2].task", "no robot has the skill 'welding'")
    refuse(with_zone(raw, 2, leader="blue"), "zones[2].leader", "unknown robot 'blue'")
    refuse(with_zone(raw, 2, leader="red"), "zones[2].leader", "lacks the zone's task")
    refuse(with_zone(raw, 2, x=40.0), "zones[2]", "never brings the formation's centre")
    refuse(with_zone(raw, 0, shape="blob"), "zones[0].shape", "expected one of")
    refuse(with_zone(raw, 0, shape="custom"), "zones[0].offsets")
    refuse(with_zone(raw, 0, shape="custom", offsets=[[1, 0], [0, 2], [0, -2]]), "offsets[0]")
    refuse(with_zone(raw, 0, colour="red"), "zones[0].colour", "unknown key")
    refuse(with_zone(raw, 0, x=math.nan), "zones[0].x", "finite")
    refuse(with_zone(raw, 0, x="1"), "zones[0].x", "expected a number")
    refuse({**raw, "dt": 0.0}, "dt", "must be > 0")
    refuse({**raw, "dt": 5.0}, "dt", "<= 1.0")
    refuse({**raw, "dt": 1e-6}, "dt", "more than 10^7 steps")
    refuse({**raw, "robots": []}, "robots", "non-empty list")
    refuse({**raw, "zones": []}, "zones", "non-empty list")
    refuse({**raw, "substeps": 1.5}, "substeps", "integer")
    refuse({**raw, "path": {"type": "spiral"}}, "path.type", "expected one of")
    refuse({**raw, "path": {"type": "line"}}, "path.length", "missing")
    refuse({**raw, "path": {"type": "waypoints", "points": [[0, 0], [0, 0]]}}, "path.points")
    refuse({**raw, "control": {"k": [1, 0, 2]}}, "control.k[1]", "must be > 0")
    refuse({**raw, "control": {"leader_rule": "oldest"}}, "control.leader_rule")
    refuse({**raw, "disturbance": {"payload": [0.5, 0.2]}}, "disturbance.payload", "low <= high")
    refuse({**raw, "reward": {"collision": -1}}, "reward.collision", ">= 1")


def test_non_physical_inertia_is_refused_outside_the_paper_variant():
    raw = paper_raw()
    raw["model"] = {"inertia_about": "reference_point"}
    refuse(raw, "model.inertia", "I - m d^2 = -1.4", "non-physical")
    raw["model"] = {"inertia_about": "reference_point", "d": 0.7}  # d < sqrt(I/m) = 0.707
    assert parse_scenario(raw).model.plant().mbar_w > 0
    raw["model"] = {"variant": "paper"}
    assert parse_scenario(raw).model.plant().mbar_w < 0


def test_start_poses_all_or_none():
    raw = paper_raw()
    raw["robots"][0]["start"] = [0.0, 0.0, 0.0]
    refuse(raw, "robots", "every robot or for none")
    for r, y in zip(raw["robots"], (0.0, 2.0, -2.0)):
        r["start"] = [-4.0, y, 0.0]
    s = parse_scenario(raw)
    assert isinstance(s, Scenario) and s.robots[1].start == (-4.0, 2.0, 0.0)
    np.testing.assert_array_equal(s.zone_offsets()[0], [[0, 0], [-1.5, 2.0], [-1.5, -2.0]])


def test_a_path_that_overflows_is_refused():
    # found by tests/test_robustness_core.py: rate^4 overflows in the path's derivatives;
    # now out of the rate's range (issue 27, 6)
    refuse({**paper_raw(), "path": {"type": "lemniscate", "size": 8.0, "rate": 1e77}},
           "path.rate: ", "must be <= 100")


def test_a_path_too_slow_for_floats_is_refused():
    # found by tests/test_robustness_core.py: 5e-324 m/s on a circle is an angular rate of 0
    refuse({**paper_raw(), "path": {"type": "circle", "radius": 8.0, "speed": 5e-324}},
           "path.speed: ", "no angular rate")
    refuse({**paper_raw(), "path": {"type": "lemniscate", "size": 8.0, "rate": 5e-324}},
           "path: ", "takes inf s")


def test_description_must_be_a_string():
    raw = paper_raw()
    refuse({**raw, "description": 5}, "description", "expected a string, got 5")
    refuse({**raw, "description": ["a"]}, "description")
    assert parse_scenario({**raw, "description": ""}).description == ""


# --- override semantics --------------------------------------------------------------------------

POINTS = [[-4.8, 0.0], [5.0, 1.0], [15.0, 0.0]]


def test_a_table_of_another_type_replaces_the_table():
    import formation_env

    env = formation_env.parallel_env("paper", path={"type": "waypoints", "points": POINTS})
    assert env.unwrapped.scenario.path == {"type": "waypoints", "points": POINTS, "speed": 0.5}
    # the same type (or none given) merges key by key
    s = load_scenario("paper", path={"length": 25.0})
    assert s.path == {"type": "line", "start": (-4.8, 0.0), "heading": 0.0, "speed": 0.5,
                      "length": 25.0}
    assert load_scenario("paper", path={"type": "line", "length": 25.0}).path == s.path
    # an override of a Scenario object follows the same rule
    assert load_scenario(s, path={"type": "waypoints", "points": POINTS}).path["points"] == POINTS


def test_lists_replace():
    s = load_scenario("paper", control={"k": [2.0, 3.0, 4.0]},
                      robots=[{"name": "a", "skills": ["survey", "sampling", "manipulation"]},
                              {"name": "b"}, {"name": "c"}])
    assert s.control.k == (2.0, 3.0, 4.0) and s.control.K == (4.0, 4.0)
    assert [r.name for r in s.robots] == ["a", "b", "c"] and s.robots[1].color == "gray"
    assert [z.leader for z in s.zones] == [0, 0, 0]


def test_extends_follows_the_override_rule(tmp_path):
    (tmp_path / "wp.toml").write_text('extends = "paper"\n[path]\ntype = "waypoints"\n'
                                      f'points = {POINTS}\n[control]\nreform_time = 1.0\n')
    s = load_scenario(tmp_path / "wp.toml")
    assert s.path == {"type": "waypoints", "points": POINTS, "speed": 0.5}
    assert s.control.reform_time == 1.0 and s.control.repulsion_gain == 4.0


def test_merge_overrides_rule():
    from formation_env.scenario import merge_overrides

    base = {"a": {"type": "x", "p": 1, "q": [1, 2]}, "b": [1, 2], "c": {"p": 1}}
    assert merge_overrides(base, {"a": {"type": "y", "r": 3}}) == {
        "a": {"type": "y", "r": 3}, "b": [1, 2], "c": {"p": 1}}
    assert merge_overrides(base, {"a": {"q": [3]}, "b": [3], "c": {"r": 2}}) == {
        "a": {"type": "x", "p": 1, "q": [3]}, "b": [3], "c": {"p": 1, "r": 2}}
    assert base["a"] == {"type": "x", "p": 1, "q": [1, 2]}  # not modified


@pytest.mark.parametrize("name", ["paper", "paper_disturbed", "six_robots"])
def test_a_scenario_round_trips_through_its_raw_form(name):
    from formation_env.scenario import to_raw

    s = load_scenario(name)
    assert parse_scenario(to_raw(s), s.source) == s
    assert load_scenario(s, dt=0.04) == dataclass_replace(s, dt=0.04)


def dataclass_replace(s, **changes):
    import dataclasses

    return dataclasses.replace(s, **changes, source=f"{s.source} (with overrides "
                               f"{sorted(changes)})")


# --- defects -------------------------------------------------------------------------------------


def test_episode_time_does_not_rebuild_the_path(monkeypatch):
    import formation_env
    import formation_env.scenario as module

    s = load_scenario("paper", path={"type": "waypoints", "points": POINTS})
    env = formation_env.parallel_env(s)
    env.reset(seed=0)
    builds = []
    real = module.build_path
    monkeypatch.setattr(module, "build_path", lambda spec: builds.append(spec) or real(spec))
    for _ in range(5):
        assert s.episode_time == pytest.approx(real(s.path).duration)
        env.step({a: np.zeros(2, dtype=np.float32) for a in env.agents})
        env.state()
    assert builds == []


def sideways_zone_b(y, height):
    """The paper with zone B a strip at ``[y, y + height)`` whose own (custom) shape has its
    centre 4 m to the left of the path, while the wedge of zone A has it on the path."""
    raw = with_zone(paper_raw(), 1, y=y, height=height, shape="custom",
                    offsets=[[0, 0], [-1.5, 5.0], [-1.5, 7.0]])
    return raw


def test_zones_are_checked_in_the_shape_the_formation_enters_them():
    # In B's own shape the centre would pass through B; but it arrives in A's wedge, on the path
    refuse(sideways_zone_b(3.0, 2.0), "zones[1]", "never brings the formation's centre into "
           "zone 'B'")
    # In B's own shape the centre would miss B; A's wedge brings it in, and C is then entered
    # in B's shape, 4 m to the left: accepted, and the simulation switches as the check says
    s = parse_scenario(sideways_zone_b(-1.0, 2.0), "ok.toml")
    from formation_env.core.simulation import Simulation

    sim = Simulation(s, 1)
    sim.reset(seeds=[0])
    entered = []
    while sim.time[0] < s.episode_time - 1e-9:
        entered += [e["to_zone"] for e in sim.step(sim.reference_torques())]
    assert entered == ["B", "C"]


# --- the docs against the schema -----------------------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]


def readme_keys() -> dict[str, set[str]]:
    """The README's "Scenarios" list: ``- <table>: <keys>`` bullets, where the keys are the
    backticked names outside parentheses (inside them: allowed values and notes)."""
    import re

    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Scenarios\n", 1)[1].split("\n## ", 1)[0]
    bullets = re.split(r"\n- ", "\n- " + section.split("\n\n- ", 1)[1].split("\n\n", 1)[0])[1:]
    tables = {}
    for bullet in bullets:
        while "(" in bullet:  # drop parenthesised notes, innermost first
            stripped = re.sub(r"\([^()]*\)", "", bullet)
            assert stripped != bullet, f"unbalanced parentheses in {bullet!r}"
            bullet = stripped
        head, body = bullet.split(":", 1)
        m = re.fullmatch(r'top level|`\[\[?(\w+)\]\]?`(?: with `type = "(\w+)"`)?',
                         head.strip())
        assert m, f"README bullet head not understood: {head!r}"
        name = "" if head == "top level" else ".".join(filter(None, m.groups()))
        tables[name] = set(re.findall(r"`(\w+)`", body))
    return tables


def test_readme_lists_exactly_the_schema_keys():
    from formation_env.scenario import keys_of, schema_tables

    tables = schema_tables()
    schema = {name: {f.name for f in keys_of(cls)} for name, cls in tables.items()}
    schema[""] -= {name.split(".")[0] for name in tables}  # the tables have their own bullets
    for name in tables:
        if name.startswith("path."):
            schema[name].remove("type")  # named in the bullet's head
    assert set(schema) >= {"", "model", "control", "disturbance", "reward", "path.line",
                           "path.waypoints", "robots", "zones"}
    assert "reform_time" in schema["control"] and "points" in schema["path.waypoints"]
    assert readme_keys() == schema


def test_key_reference_is_current():
    from formation_env.scenario import REFERENCE_COMMAND, reference

    text = (ROOT / "docs" / "scenario-keys.md").read_text()
    assert text == reference(), f"docs/scenario-keys.md is stale: run {REFERENCE_COMMAND}"
    for key in ("`switch_margin`", "`torque_frequency`", "`offsets`", "`rotation`"):
        assert key in text
