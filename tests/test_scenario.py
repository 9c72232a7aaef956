"""Scenario loading and validation: every refusal names the file, the key path and the reason."""

import copy
import math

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
    refuse({**raw, "reward": {"collision": -1}}, "reward.collision", ">= 0")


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
