"""Generated missions: valid, completable by the reference controller, seeded, in families."""

import numpy as np
import pytest

import formation_env
from formation_env.scenario import generate, parse_scenario, to_raw
from formation_env.scenario.generate import (
    MissionFamily,
    check_mission,
    generate_raw,
    generate_scenario,
)

pytest.importorskip("numba")

SEEDS = range(24)


@pytest.fixture(scope="module")
def missions():
    return {seed: generate_scenario(seed) for seed in SEEDS}


def test_missions_are_completable_and_cover_the_ranges(missions):
    robots, paths, shapes, shares = set(), set(), set(), set()
    for seed, sc in missions.items():
        result = check_mission(sc)
        assert result["completed"], (seed, result)
        assert result["zones_entered"] == sorted(z.name for z in sc.zones)
        assert 4 <= sc.num_robots <= 12 and 2 <= len(sc.zones) <= 5
        for a, b in zip(sc.zones, sc.zones[1:]):
            assert a.task != b.task  # every zone entry is a new task
        capable = sc.capable()
        assert capable.any(1).all()  # every zone has a capable robot, its specialist among them
        assert all(capable[k, z.leader] for k, z in enumerate(sc.zones))
        shares.update(int(capable[[z.task == t for z in sc.zones]][0].sum()) for t in sc.tasks)
        robots.add(sc.num_robots)
        paths.add(sc.path["type"])
        shapes.update(z.shape for z in sc.zones)
    assert min(robots) <= 5 and max(robots) >= 11
    assert paths == {"line", "waypoints", "circle"}
    assert shapes == set(generate.SHAPES)
    assert shares == {1, 2, 3}


def test_unverified_draws_mostly_complete():
    done = [check_mission(generate_scenario(seed, verify=False))["completed"]
            for seed in range(100, 116)]
    assert np.mean(done) >= 0.7


def test_missions_are_a_function_of_the_seed_and_pass_the_file_validation(missions):
    sc = missions[3]
    assert to_raw(generate_scenario(3)) == to_raw(sc)
    assert to_raw(missions[4]) != to_raw(sc)
    assert to_raw(parse_scenario(to_raw(sc), "again")) == to_raw(sc)  # the file path accepts it
    raw = generate_raw(3)
    raw["zones"][0]["width"] = -1.0
    with pytest.raises(ValueError, match=r"zones\[0\]\.width"):
        parse_scenario(raw, "broken")


@pytest.mark.parametrize("ranges, field", [
    (dict(num_robots=3), "num_robots"), (dict(num_robots=(4, 13)), "num_robots"),
    (dict(skill_share=(0, 2)), "skill_share"), (dict(speed=(0.5, "fast")), "speed"),
    (dict(layouts=("maze",)), "layouts"), (dict(shapes=()), "shapes"),
    (dict(zone_depth=5.0), "zone_depth"), (dict(num_zones=3, layouts=("ring",)), "layouts"),
])
def test_bad_ranges_name_the_field(ranges, field):
    with pytest.raises(ValueError, match=field):
        generate_scenario(0, **ranges)
    with pytest.raises(ValueError, match="seed"):
        generate_scenario(-1)


def test_ranges_are_respected():
    for seed in range(6):
        sc = generate_scenario(seed, num_robots=(8, 9), num_zones=4, skill_share=2,
                               layouts=("strip",), shapes=("wedge",), verify=False)
        assert sc.num_robots in (8, 9) and len(sc.zones) == 4
        assert {z.shape for z in sc.zones} == {"wedge"}
        assert sc.path["type"] in ("line", "waypoints")
        assert (sc.capable().sum(1) == 2).all()


def test_family_fixes_the_spaces_and_draws_a_mission_per_reset():
    fam = generate.family("generated")
    assert fam == MissionFamily() and (fam.num_robots, fam.num_zones) == (6, 4)
    w = formation_env.wrappers.LeaderSelectWrapper("generated")
    names = set()
    for seed in range(3):
        obs, info = w.reset(seed=seed)
        sc = w.scenario
        names.add(sc.name)
        assert (sc.num_robots, len(sc.zones), sc.tasks) == (6, 4, fam.tasks)
        assert obs.shape == w.observation_space.shape == (8 * 6 + 4 + 4,)
        assert w.observation_space.contains(obs) and info["zone"] is not None
    assert len(names) == 3
    w.reset(seed=1)  # the same seed, the same mission
    assert w.scenario.name == f"generated_{fam.mission_seed(1, 0)}"
    with pytest.raises(ValueError, match="tasks"):
        MissionFamily(tasks=("survey", "survey"))


def test_family_vec_env_moves_on_when_every_env_has_ended():
    venv = formation_env.wrappers.LeaderSelectVecEnv("generated", 3, seed=5)
    venv.reset()
    first = venv.scenario.name
    for _ in range(30):
        obs, _, term, trunc, infos = venv.step(venv.rule_actions("nearest_capable"))
        if venv.scenario.name != first:
            break
        if (term | trunc).any():  # an env that ended restarts in the same mission
            assert infos["_final_obs"].sum() == (term | trunc).sum()
    else:
        pytest.fail("the family never drew a second mission")
    assert infos["_final_obs"].all()  # every env restarted in the new mission
    assert (term | trunc).all()  # those mid-episode were truncated
    assert all(o is not None for o in infos["final_obs"])
    assert venv.observation_space.contains(obs)
    assert venv.scenario.name == f"generated_{venv.family.mission_seed(5, 1)}"
