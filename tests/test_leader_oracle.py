"""Leader choice's headroom (issue 25, item 7): the lookahead oracles, the task's score, the
observation with upcoming zones, and the missions whose re-formations can settle."""

import re

import numpy as np
import pytest

from formation_env.analysis import leader_score
from formation_env.core import formation, spec
from formation_env.envs import leader_choice
from formation_env.envs.leader_choice import LeaderSelectVecEnv
from formation_env.policies import leader_oracle
from formation_env.scenario import generate, load_scenario
from formation_env.scenario.schema import zone_schedule
from training import evaluate_leader

pytest.importorskip("numba")

MISSIONS = [("generated", 1_000_000), ("generated", 1_000_003), ("generated_spaced", 1_000_001),
            ("generated_spaced", 1_000_012)]


@pytest.mark.parametrize("family, seed", MISSIONS)
def test_the_oracle_is_never_worse_than_a_rule_and_single_envs_replay_batched_ones(family,
                                                                                   seed):
    sc = generate.family(family).draw(seed)
    rules = evaluate_leader.run_mission(sc, seed, list(evaluate_leader.RULES), {})
    oracles = evaluate_leader.run_oracles(sc, seed)
    for rule, got in rules.items():
        assert oracles["oracle"]["reform_time"] <= got["reform_time"] + 1e-12, rule
    # a rule in its own single env (as the oracles run) gives the batched env's numbers
    venv = LeaderSelectVecEnv(sc, 1, autoreset=False)
    _, infos = venv.reset(seed=[seed])
    tally = evaluate_leader._tally(venv)
    while not tally.done:
        start = float(venv.sim.time[0])
        _, r, term, trunc, infos = venv.step(venv.rule_actions("nearest_capable"))
        tally.add(start, r[0], term[0], trunc[0], float(infos["settle_time"][0]),
                  infos["segment_steps"][0], infos["segment_formation_error"][0],
                  infos["collision"][0])
    assert tally.result() == rules["nearest_capable"]


def test_the_greedy_lookahead_takes_the_cheapest_next_segment_and_leaves_the_env_alone():
    sc = generate.family("generated_spaced").draw(1_000_000)
    venv = LeaderSelectVecEnv(sc, 1, autoreset=False)
    _, infos = venv.reset(seed=[1_000_000])
    state = venv.sim.state.copy()
    cost, _, steps, child, _, _ = leader_oracle.search(venv, infos, horizon=1)
    assert np.array_equal(venv.sim.state, state) and venv.sim.time[0] == infos["time"][0]
    costs = {}
    for a in np.flatnonzero(infos["capable"][0]):
        c = venv.clone()
        _, _, _, _, got = c.step(np.array([a]))
        costs[int(a)] = leader_score.switch_cost(
            float(got["settle_time"][0]), got["segment_steps"][0] * c.dt,
            bool(got["collision"][0]), c.max_cycles * c.dt - float(infos["time"][0]))
    assert len(costs) >= 2  # a real choice
    assert cost == min(costs.values()) == steps[0]["cost"]
    assert costs[steps[0]["action"]] == cost and len(steps) == 1
    assert child.sim.time[0] > venv.sim.time[0]
    with pytest.raises(ValueError, match="single env"):
        leader_oracle.search(LeaderSelectVecEnv(sc, 2), infos)


def test_the_score_counts_unsettled_switches_and_a_collision_costs_the_rest():
    assert leader_score.switch_cost(3.5, 20.0, False, 60.0) == 3.5
    assert leader_score.switch_cost(None, 20.0, False, 60.0) == 20.0
    assert leader_score.switch_cost(np.nan, 20.0, False, 60.0) == 20.0
    assert leader_score.switch_cost(3.5, 20.0, True, 60.0) == 60.0
    got = leader_score.switch_cost(np.array([1.0, np.nan, 2.0]), np.array([9.0, 9.0, 9.0]),
                                   np.array([False, False, True]), np.array([50.0, 40.0, 30.0]))
    assert got.tolist() == [1.0, 9.0, 30.0]
    t = leader_score.EpisodeTally(scheduled=3, episode_end=100.0, dt=0.05)
    t.add(20.0, -1.0, False, False, 4.0, 400, 0.1, False)
    t.add(40.0, -2.0, False, False, np.nan, 500, 0.3, False)
    t.add(65.0, -50.0, True, False, np.nan, 10, 2.0, True)
    r = t.result()
    assert r["reform_time"] == pytest.approx((4.0 + 25.0 + 35.0) / 3)
    assert (r["unsettled"], r["collision"], r["completed"], r["decisions"]) == (2, 1, 0, 3)
    assert r["formation_error"] == pytest.approx((40 + 150 + 20) / 910)
    with pytest.raises(ValueError, match="ended"):
        t.add(70.0, 0.0, True, False, 1.0, 1, 0.0, False)


def test_the_reform_time_reward_is_minus_the_score():
    sc = generate.family("generated_spaced").draw(1_000_001)
    venv = LeaderSelectVecEnv(sc, 1, autoreset=False, reward="reform_time")
    venv.reset(seed=[3])
    tally = evaluate_leader._tally(venv)
    ret = 0.0
    while not tally.done:
        start = float(venv.sim.time[0])
        _, r, term, trunc, infos = venv.step(venv.rule_actions("specialist"))
        ret += float(r[0])
        tally.add(start, r[0], term[0], trunc[0], float(infos["settle_time"][0]),
                  infos["segment_steps"][0], infos["segment_formation_error"][0],
                  infos["collision"][0])
    assert ret == pytest.approx(-tally.total, rel=1e-12)
    assert tally.result()["decisions"] == 3


def test_upcoming_zones_extend_the_v1_observation_bounded_and_named():
    sc = generate.family("generated").draw(1_000_000)
    v1 = LeaderSelectVecEnv(sc, 2, autoreset=False)
    v2 = LeaderSelectVecEnv(sc, 2, autoreset=False, lookahead=2)
    o1, _ = v1.reset(seed=[5, 6])
    o2, _ = v2.reset(seed=[5, 6])
    layout = v2.layout
    assert o2.shape == (2, 80) and layout.size == 56 + 2 * (6 + 4 + 2)
    names = layout.columns()
    assert len(names) == layout.size and len({n for n, _ in names}) == layout.size
    assert names[layout.upcoming[0].start] == ("next1_capable_0", 1.0)
    assert names[layout.upcoming[1].stop - 1] == ("next2_time_to_entry", 100.0)
    capable, task_of = sc.capable(), [sc.tasks.index(z.task) for z in sc.zones]
    sched = zone_schedule(sc)
    assert [z for z, _ in sched] == [0, 1, 2, 3]
    while True:
        assert np.array_equal(o1, o2[:, :56])  # the v1 observation, bit for bit, first
        assert all(v2.single_observation_space.contains(o) for o in o2)
        zone = int(v2.sim.active_zone[0])
        for j, block in enumerate(layout.upcoming):
            row, nxt = o2[0, block], zone + 1 + j
            if nxt < 4:
                assert np.array_equal(row[:6], capable[nxt])
                assert np.flatnonzero(row[6:10]).tolist() == [task_of[nxt]]
                assert row[10] == 1.0
                assert row[11] == pytest.approx(
                    (sched[nxt][1] - v2.sim.time[0]) / 30.0, abs=1e-6)
            else:
                assert not row.any()  # past the last zone: all zero
        o1, _, term, _, _ = v1.step(v1.rule_actions("min_travel"))
        o2, _, _, _, _ = v2.step(v2.rule_actions("min_travel"))
        if term[0]:
            break
    # the first decision enters Z1 at 18.4 s; Z2's nominal entry is 55.5 s: 37.1 s / 30 s
    assert sched[1][1] == pytest.approx(18.4) and sched[2][1] == pytest.approx(55.5)


def test_the_docstring_names_the_upcoming_fields_and_bad_options_fail():
    doc = leader_choice.__doc__.split("**Upcoming zones**")[1].split("Reward")[0]
    rows = re.findall(r"^``([a-z_]+)``\s", doc, re.M)
    assert rows[2:] == [f.name for f in spec.LEADER_UPCOMING]
    for kwargs, field in [({"lookahead": 5}, "lookahead"), ({"lookahead": True}, "lookahead"),
                          ({"time_scale": 0.0}, "time_scale"), ({"reward": "x"}, "reward")]:
        with pytest.raises(ValueError, match=field):
            LeaderSelectVecEnv("six_robots", 1, **kwargs)
    with pytest.raises(ValueError, match="slot_gap"):
        generate.generate_raw(1, slot_gap=-1.0)


def test_zone_schedule_of_six_robots():
    sched = zone_schedule(load_scenario("six_robots"))
    assert [z for z, _ in sched] == [3, 0, 1, 2, 3]
    assert [t for _, t in sched] == pytest.approx([0.0, 12.15, 38.65, 62.6, 86.95])
    assert leader_score.scheduled_switches(load_scenario("six_robots")) == 4


def closest_gap(zone, n):
    off = formation.shape_offsets(zone.shape, n, zone.spacing)
    d = np.linalg.norm(off[:, None] - off[None], axis=-1)
    return d[np.triu_indices(n, 1)].min()


def test_spaced_missions_keep_slots_outside_the_repulsion_range_and_the_draws():
    for seed in range(1_000_000, 1_000_006):
        plain = generate.FAMILIES["generated"].raw(seed)
        spaced = generate.FAMILIES["generated_spaced"].raw(seed)
        for a, b in zip(plain["zones"], spaced["zones"]):
            # the same tasks, leaders and shapes (the rectangles follow the formation's width)
            keys = ("name", "task", "leader", "shape")
            assert [a[k] for k in keys] == [b[k] for k in keys]
            assert b["spacing"] == a["spacing"] or min(b["spacing"]) > min(a["spacing"])
        sc = generate.FAMILIES["generated_spaced"].draw(seed)
        assert min(closest_gap(z, sc.num_robots) for z in sc.zones) >= generate.SPACED_GAP
    assert generate.SPACED_GAP == pytest.approx(2.6)  # the repulsion range 2.4 m + 0.2 m


def steady_errors(family, seed):
    """The formation error's minimum over the last 3 s of each segment (rule nearest_capable)."""
    from benchmarks.leader_settling import switch_traces

    traces = switch_traces(generate.family(family).draw(seed), seed, "nearest_capable")
    return [float(tr[tr[:, 0] >= tr[-1, 0] - 3.0, 1].min()) for tr in traces]


def test_the_settle_criterion_numbers():
    # mission 1000001's second zone is a column 1.95 m deep: inside the 2.4 m repulsion
    # range, the field holds the robots about 1 m off their slots for the whole zone (25 s)
    plain = steady_errors("generated", 1_000_001)
    assert plain[1] == pytest.approx(1.038, abs=0.002)
    # spaced (2.61 m), every re-formation of the mission settles to well under 0.05 m, the
    # line and the curves alike
    spaced = steady_errors("generated_spaced", 1_000_001)
    assert len(spaced) == 3 and max(spaced) < 1e-3
    circle = steady_errors("generated_spaced", 1_000_002)  # a ring: the circle's curvature
    assert generate.family("generated_spaced").draw(1_000_002).path["type"] == "circle"
    assert max(circle) < 1e-3


def test_teacher_cloning_and_the_evaluation_tables(tmp_path):
    import json

    from training import train_leader

    out, cache = tmp_path / "leader", tmp_path / "teacher.npz"
    args = ["--scenario", "generated_spaced", "--lookahead", "2", "--reward", "reform_time",
            "--total-timesteps", "0", "--teacher-missions", "2", "--teacher-epochs", "200",
            "--teacher-cache", str(cache), "--num-envs", "2", "--out-dir", str(out),
            "--no-progress"]
    model = train_leader.main(args)
    data = np.load(cache)
    assert data["obs"].shape[1] == 80 and len(data["actions"]) >= 4
    assert data["masks"][np.arange(len(data["actions"])), data["actions"]].all()  # capable
    a, _ = model.predict(data["obs"], action_masks=data["masks"], deterministic=True)
    assert np.array_equal(a, data["actions"])  # a handful of decisions, learnt by heart
    summary, comparisons = evaluate_leader.main([str(out / "final"), "--missions", "2",
                                                 "--family", "generated_spaced",
                                                 "--out", str(tmp_path / "eval")])
    assert set(summary) == {*evaluate_leader.RULES, "best_rule", "lookahead", "oracle", "final"}
    assert summary["oracle"]["gap_closed"] == 1.0 or np.isnan(summary["oracle"]["gap_closed"])
    best = min(summary[r]["reform_time"]["mean"] for r in evaluate_leader.RULES)
    assert summary["oracle"]["reform_time"]["mean"] <= summary["best_rule"]["reform_time"][
        "mean"] <= best
    assert "final - oracle" in comparisons and "final - best_rule" in comparisons
    table = (tmp_path / "eval" / "table.md").read_text()
    assert "| gap_closed |" in table and "| oracle |" in table
    rows = json.loads((tmp_path / "eval" / "results.json").read_text())["missions"]
    assert rows[0]["best_rule"]["rule"] in evaluate_leader.RULES


def test_the_v1_env_id_carries_two_upcoming_zones():
    import gymnasium

    import formation_env  # noqa: F401  (registers the ids)

    env = gymnasium.make("formation_env/LeaderSelect-v1", max_cycles=400)
    obs, info = env.reset(seed=0)
    assert obs.shape == (8 * 6 + 4 + 4 + 2 * (6 + 4 + 2),) and info["zone"] == "NE"
    assert env.unwrapped.venv.lookahead == 2
    env.close()
