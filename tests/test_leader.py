"""Leader choice: the simulation's rules, the batched decision env and its single-env view."""

import numpy as np
import pytest

import formation_env
from formation_env.analysis import metrics
from formation_env.core import spec
from formation_env.policies import ReferencePolicy
from formation_env.wrappers import LeaderSelectVecEnv, LeaderSelectWrapper

pytest.importorskip("numba")


def plain_episode(scenario, seed, max_cycles, **overrides):
    """Per-step infos of robot_0 of the plain env under ReferencePolicy."""
    env = formation_env.parallel_env(scenario, max_cycles=max_cycles, info_mode="full",
                                     **overrides)
    policy = ReferencePolicy(env)
    obs, _ = env.reset(seed=seed)
    rows = []
    while env.agents:
        obs, _, _, _, infos = env.step(policy(obs))
        rows.append(infos["robot_0"])
    return env, rows


def test_rewards_settle_times_and_segments_match_the_plain_env():
    w = LeaderSelectWrapper("six_robots", shuffle_robots=False, max_cycles=1900)
    env, rows = plain_episode("six_robots", 0, 1900)
    switch_steps = [e["step"] for r in rows for e in r["switch_events"]]
    assert len(switch_steps) >= 3
    obs, info = w.reset(seed=0)
    assert info["time"] == pytest.approx(switch_steps[0] * w.sim.dt)
    bounds = switch_steps + [len(rows)]
    dt = w.sim.dt
    for k in range(len(switch_steps)):
        _, reward, term, trunc, info = w.step(w.rule_action("specialist"))
        seg = rows[bounds[k]:bounds[k + 1]]  # steps bounds[k] + 1 .. bounds[k + 1]
        cost = sum(dt * (r["formation_error"] + 5.0 * max(1.0 - r["min_separation"], 0.0) ** 2
                         + (not r["task_led"])) + 100.0 * r["collision"] for r in seg)
        assert reward == pytest.approx(-cost, rel=1e-12, abs=1e-12)
        assert info["segment_steps"] == len(seg)
        held = [r["formation_error"] for r in (seg if k == len(switch_steps) - 1 else seg[:-1])]
        assert info["segment_formation_error"] == pytest.approx(
            np.mean([r["formation_error"] for r in seg]), rel=1e-12)
        assert info["segment_final_formation_error"] == pytest.approx(held[-1], rel=1e-12)
        i = metrics.settling_index(held, w.venv.settle_threshold)
        assert info["settle_time"] == (None if i is None else pytest.approx((i + 1) * dt))
        assert info["min_separation"] == pytest.approx(min(r["min_separation"] for r in seg))
    assert term and not trunc  # the path's end
    assert np.array_equal(w.sim.state, env.unwrapped.sim.state)
    with pytest.raises(ValueError, match="ended; call reset"):
        w.step(0)


def test_settle_time_is_measured_on_some_segment():
    w = LeaderSelectWrapper("six_robots", shuffle_robots=False, max_cycles=1900)
    w.reset(seed=0)
    times = [w.step(w.rule_action("specialist"))[4]["settle_time"] for _ in range(3)]
    assert any(t is not None and 0 < t < 30 for t in times)


def test_truncation_is_reported_as_truncation_and_stepping_after_the_end_raises():
    w = LeaderSelectWrapper("six_robots", max_cycles=5)
    obs, info = w.reset(seed=0)
    assert info["zone"] is None and not obs.any()
    assert w.step(0)[1:4] == (0.0, False, True)
    with pytest.raises(ValueError, match="ended; call reset"):
        w.step(0)
    w.reset(seed=1)  # a reset starts over
    assert w.step(0)[1:4] == (0.0, False, True)


def test_shuffle_keeps_the_scenario_start_poses():
    start = [[-6.0, 1.0, 0.3], [-7.0, -2.0, 0.0], [-5.0, -1.0, -0.2]]
    robots = [dict(name=n, skills=[s], start=p) for n, s, p in
              zip(("red", "green", "pink"), ("survey", "sampling", "manipulation"), start)]
    w = LeaderSelectWrapper("paper", max_cycles=1, robots=robots)
    seen = set()
    for seed in range(6):
        w.reset(seed=seed)  # one step from rest: the robots have barely moved
        P = w.sim.state[0, :, :2]
        order = [int(np.argmin(np.linalg.norm(P - p[:2], axis=-1))) for p in start]
        assert sorted(order) == [0, 1, 2]
        np.testing.assert_allclose(P[order], np.array(start)[:, :2], atol=0.1)
        seen.add(tuple(order))
    assert len(seen) > 1  # the robots were dealt to the start poses in different orders


def test_robot_order_reset_option():
    env = formation_env.parallel_env("paper")
    _, plain = env.reset(seed=0)
    _, infos = env.reset(seed=0, options={"robot_order": [2, 0, 1]})
    poses = np.array([infos[f"robot_{i}"]["pose"] for i in range(3)])
    base = np.array([plain[f"robot_{i}"]["pose"] for i in range(3)])
    # robot order[k] is dealt slot k (2, 0, 1 in slots 0, 1, 2), then zone A's specialist
    # (robot 0) swaps into slot 0 with robot 2: slots 0, 1, 2 hold robots 0, 2, 1
    np.testing.assert_array_equal(poses[[0, 2, 1]], base)
    assert infos["robot_0"]["leader"] == plain["robot_0"]["leader"] == 0  # zone A's, robot_0
    for bad in ([0, 1], [0, 0, 1], [0, 1, 3], "abc", [0.5, 1, 2]):
        with pytest.raises(ValueError, match=r"options\['robot_order'\]: expected a permutation"):
            env.reset(seed=0, options={"robot_order": bad})


def test_observation_columns_and_rules():
    for slot_rule in ("exchange", "min_travel"):
        venv = LeaderSelectVecEnv("six_robots", 3, seed=4, max_cycles=1500,
                                  control={"slot_assignment": slot_rule})
        obs, infos = venv.reset()
        sim, lay, col = venv.sim, venv.layout, spec.LEADER_COLUMN
        assert obs.shape == (3, lay.size) == (3, 8 * 6 + 4 + 4)
        for _ in range(3):
            rows = lay.robots_of(obs)
            masks = venv.action_masks()
            zone = sim.active_zone
            for b in range(3):
                np.testing.assert_array_equal(rows[b, :, col["capable"]], masks[b])
                np.testing.assert_array_equal(masks[b], sim.capable[zone[b]])
                assert obs[b, lay.zones].tolist() == [float(z == zone[b]) for z in range(4)]
                task = sim.zone_task[zone[b]]
                assert obs[b, lay.tasks].tolist() == [float(t == task) for t in range(4)]
                assert rows[b, :, col["led_before"]].sum() == 1
                # the slots: leader slot and heading from the path at this time
                slots, heading = sim.slot_positions([b])
                P = sim.state[b, :, :2]
                c, s = np.cos(heading[0]), np.sin(heading[0])
                rel = (P - slots[0, 0]) @ np.array([[c, -s], [s, c]]) / venv.length_scale
                np.testing.assert_allclose(rows[b, :, spec.LEADER_SLOT], rel, atol=1e-5)
                cen = (P - P.mean(0)) @ np.array([[c, -s], [s, c]]) / venv.length_scale
                np.testing.assert_allclose(rows[b, :, spec.LEADER_CENTRE], cen, atol=1e-5)
                # travel if robot j leads: exchange swaps the old and the new leader's slots
                old = int(np.argmax(rows[b, :, col["led_before"]]))
                prior = sim.slots[b].copy()  # still the specialist's assignment
                total = []
                for j in range(6):
                    if slot_rule == "exchange":
                        before = prior.copy()
                        spec_leader = sim.specialist[zone[b]]
                        before[[old, spec_leader]] = before[[spec_leader, old]]  # undo it
                        after = before.copy()
                        after[[old, j]] = before[[j, old]]
                    else:
                        after = formation_env.core.zones.min_travel_slots(P, slots[0], j)
                    total.append(np.linalg.norm(P - slots[0][after], axis=-1).sum())
                np.testing.assert_allclose(rows[b, :, col["total_travel"]],
                                           np.array(total) / venv.length_scale, rtol=1e-5)
                # the rules, from the columns
                gap = np.hypot(rows[b, :, col["slot_x"]], rows[b, :, col["slot_y"]])
                cand = {r: infos["candidates"][r][b] for r in ("specialist", "nearest_capable",
                                                                "min_travel")}
                assert cand["specialist"] == sim.specialist[zone[b]]
                assert cand["nearest_capable"] == np.argmin(np.where(masks[b], gap, np.inf))
                assert cand["min_travel"] == np.argmin(
                    np.where(masks[b], rows[b, :, col["total_travel"]], np.inf))
            obs, _, _, _, infos = venv.step(venv.rule_actions("min_travel"))


def test_batched_envs_equal_single_views_while_others_wait():
    B, seed = 3, 11
    venv = LeaderSelectVecEnv("six_robots", B, seed=seed, max_cycles=900)
    singles = [LeaderSelectWrapper("six_robots", max_cycles=900) for _ in range(B)]
    obs, _ = venv.reset()
    single_obs = [w.reset(seed=seed + b)[0] for b, w in enumerate(singles)]
    np.testing.assert_array_equal(obs, np.stack(single_obs))
    rng = np.random.default_rng(0)
    done = np.zeros(B, dtype=bool)
    while not done.all():
        masks = venv.action_masks()
        actions = np.array([rng.choice(np.flatnonzero(m)) for m in masks])
        obs, reward, term, trunc, infos = venv.step(actions)
        for b, w in enumerate(singles):
            if done[b]:
                continue
            o, r, t, tr, info = w.step(actions[b])
            assert (r, t, tr) == (reward[b], term[b], trunc[b])
            assert info["segment_steps"] == infos["segment_steps"][b]
            if t or tr:
                np.testing.assert_array_equal(infos["final_obs"][b], o)
                done[b] = True
            else:
                np.testing.assert_array_equal(obs[b], o)
    assert infos["_final_obs"].any()


def test_compiled_reference_policy_equals_numpy_for_many_robots():
    rng = np.random.default_rng(3)
    for n in (3, 12):  # 11 neighbours: numpy's pairwise sums beyond 8 terms
        scenario = formation_env.load_scenario("paper", robots=[
            dict(name=f"r{i}", skills=["survey", "sampling", "manipulation"]) for i in range(n)])
        layout = spec.ObservationLayout(n, len(scenario.tasks))
        obs = rng.standard_normal((300, layout.size)).astype(np.float32) * 2
        obs[:5, layout.neighbours] = 0.0  # coincident neighbours
        ref, fast = ReferencePolicy(scenario), ReferencePolicy(scenario, backend="numba")
        assert fast.backend == "numba"
        assert np.array_equal(ref.act(obs), fast.act(obs))
        assert np.array_equal(ref.act(obs[:6].reshape(2, 3, -1)),
                              fast.act(obs[:6].reshape(2, 3, -1)))


def test_sb3_vec_env_and_maskable_ppo():
    pytest.importorskip("sb3_contrib")
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.vec_env import VecEnv

    venv = LeaderSelectVecEnv("six_robots", 4, seed=0, max_cycles=300).sb3()
    assert isinstance(venv, VecEnv) and venv.num_envs == 4
    obs = venv.reset()
    assert obs.shape == (4, 8 * 6 + 8)
    masks = np.stack(venv.env_method("action_masks"))
    assert masks.shape == (4, 6) and (masks.sum(1) == 2).all()
    model = MaskablePPO("MlpPolicy", venv, n_steps=4, batch_size=8, n_epochs=1, seed=0,
                        device="cpu")
    model.learn(16)
    assert model.num_timesteps == 16
    venv.step_async(np.zeros(4, dtype=int))
    _, rewards, dones, infos = venv.step_wait()
    assert rewards.dtype == np.float32 and len(infos) == 4
    for d, info in zip(dones, infos):
        assert ("terminal_observation" in info) == d


@pytest.mark.parametrize("env_id, mode, kwargs", [
    ("formation_env/LeaderSelect-v0", "rgb_array", {"max_cycles": 400}),
    ("formation_env/Centralized-v0", "rgb_array", {"max_cycles": 5}),
])
def test_render_modes_are_declared_and_rendered(env_id, mode, kwargs):
    import warnings

    import gymnasium as gym

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        env = gym.make(env_id, render_mode=mode, **kwargs)
    assert not [w for w in caught if "render" in str(w.message)]
    assert mode in type(env.unwrapped).metadata["render_modes"]
    assert env.unwrapped.metadata["render_fps"] > 0
    env.reset(seed=0)
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    env.close()
    with warnings.catch_warnings(), pytest.raises(ValueError, match="render_mode"):
        warnings.simplefilter("ignore")  # gymnasium warns first, then the env refuses
        gym.make(env_id, render_mode="vector", **kwargs)


def test_render_mode_refusals():
    from formation_env.wrappers import CentralizedWrapper

    assert LeaderSelectWrapper.metadata["render_modes"] == ["rgb_array"]
    with pytest.raises(ValueError, match="render_mode"):
        LeaderSelectWrapper("six_robots", render_mode="human")
    assert LeaderSelectWrapper("six_robots").render() is None
    plain = formation_env.parallel_env("paper")
    with pytest.raises(ValueError, match="render_mode: the env given renders None"):
        CentralizedWrapper(plain, render_mode="rgb_array")
    assert CentralizedWrapper(plain).render_mode is None


def test_predicted_reform_time_and_the_rule():
    from formation_env.core import zones

    delta = np.array([[[2.0, 0.0], [0.0, 0.1], [0.1, -4.0]]])
    t = zones.predicted_reform_time(delta, np.array([1.0]), k1=1.0, k3=2.0)
    # along: ln(2 / 0.2) / k1; across: ln(4 / 0.2) / (k3 v / 2); within the tolerance: 0
    np.testing.assert_allclose(t, [[np.log(10.0), 0.0, np.log(20.0)]])
    times = np.array([[[3.0, 1.0, 1.0], [3.01, 0.0, 0.0], [1.0, 1.0, 1.0]]])  # (E, leaders, N)
    capable = np.array([[True, True, False]])
    # robot 2 would be fastest but is not capable; 0 and 1 tie on the slowest robot (within
    # REFORM_TIE), and 1 has the smaller total
    assert zones.choose_leader("min_reform_time", capable, [0], reform_time=times).tolist() == [1]
    venv = LeaderSelectVecEnv("generated", 2, seed=1)
    _, infos = venv.reset()
    sim = venv.sim
    pred = sim.predicted_reform_time(np.arange(2))
    for b in range(2):
        best = infos["candidates"]["min_reform_time"][b]
        capable = sim.capable_robots([b])[0]
        slowest = np.where(capable, pred[b].max(-1), np.inf)
        assert capable[best] and slowest[best] <= slowest.min() + zones.REFORM_TIE


def test_docstring_table_is_the_spec_layout():
    import re

    from formation_env.wrappers import leader

    table = leader.__doc__.split("Observation space")[1].split("then the one-hot")[0]
    rows = re.findall(r"^``([a-z_]+)(?:, _([a-z]))?``\s", table, re.M)
    names = []
    for head, second in rows:
        names.append(head)
        if second:  # "centre_x, _y": two columns
            names.append(head[:-1] + second)
    assert names == [f.name for f in spec.LEADER_ROBOT]
    layout = spec.LeaderObservationLayout(6, 4, 4)
    assert layout.size == 56 and len(layout.columns()) == 56
    assert layout.columns()[spec.LEADER_COLUMN["capable"]] == ("capable_0", 1.0)


def test_waiting_envs_keep_their_state_and_do_not_switch():
    from formation_env.core.simulation import Simulation

    batch, single = Simulation("paper", 2), Simulation("paper", 1)
    batch.reset(seeds=[0, 0])
    single.reset(seeds=[0])
    before = batch.state[1].copy()
    events = []
    for _ in range(300):  # the moving env switches into zone B at 13.6 s; the other waits
        events += batch.step(batch.reference_torques(), active=np.array([True, False]))
        single.step(single.reference_torques())
    assert np.array_equal(batch.state[1], before) and batch.steps[1] == 0
    assert np.array_equal(batch.state[0], single.state[0]) and batch.steps[0] == 300
    assert [e["env"] for e in events] == [0] * len(events) and len(events) >= 1


def test_numpy_and_numba_leader_envs_agree_bit_for_bit():
    runs = []
    for backend in ("numpy", "numba"):
        venv = LeaderSelectVecEnv("six_robots", 2, seed=3, max_cycles=700, backend=backend)
        assert venv.sim.backend == venv.policy.backend == backend
        out = [venv.reset()[0]]
        for _ in range(2):
            obs, reward, term, trunc, _ = venv.step(venv.rule_actions("nearest_capable"))
            out += [obs, reward, term, trunc]
        runs.append(out)
    for a, b in zip(*runs):
        assert np.array_equal(a, b)


def _leaves(x, out):
    """Every array of a step's results (dicts by key, object arrays element by element)."""
    if isinstance(x, dict):
        for k in sorted(x):
            _leaves(x[k], out)
    elif isinstance(x, (tuple, list)) or (isinstance(x, np.ndarray) and x.dtype == object):
        for y in x:
            _leaves(y, out)
    else:
        out.append(np.asarray(x))
    return out


def _segments_run(scenario, num_envs, steps, compiled, seed=5, **kwargs):
    """Results of ``steps`` decisions (rule and random choices alternating), the simulation
    state after each, whether an interrupted plan was ever under way and the truncations."""
    venv = LeaderSelectVecEnv(scenario, num_envs, seed=seed, **kwargs)
    assert venv.compiled_segments  # numba: the compiled loop applies
    venv.compiled_segments = compiled
    rng = np.random.default_rng(seed)
    out, prior, truncations = [venv.reset()], False, 0
    for k in range(steps):
        actions = (venv.rule_actions(("nearest_capable", "min_travel")[k % 4 // 2]) if k % 2
                   else rng.integers(0, venv.num_robots, num_envs))
        out.append(venv.step(actions))
        truncations += int(out[-1][3].sum())
        sim = venv.sim
        out.append([a.copy() for a in (sim.state, sim.time, sim.leader, sim.slots,
                                       sim.reform_duration)])
        prior |= bool(((sim.time - sim.prior_plan[4])[:, None] < sim.prior_plan[2]).any())
    return _leaves(out, []), prior, truncations


@pytest.mark.parametrize("scenario, num_envs, steps, kwargs", [
    ("paper", 3, 6, {}),  # the instant exchange, a straight path
    ("six_robots", 5, 9, {}),  # planned re-formation, interrupted plans, a circle
    ("six_robots", 4, 6, dict(max_cycles=500, start_jitter=0.3)),  # truncations, early ends
    ("generated", 6, 10, {}),  # blended re-formation, min_travel slots, new missions
])
def test_compiled_segments_equal_the_python_loop(scenario, num_envs, steps, kwargs):
    # the compiled segment loop (segment_kernels) against LeaderSelectVecEnv._drive_steps,
    # every observation, reward, flag, info and the simulation state, byte for byte
    (fast, prior, truncations), (slow, _, _) = (_segments_run(scenario, num_envs, steps, compiled,
                                                       **kwargs) for compiled in (True, False))
    assert len(fast) == len(slow) > 100
    for k, (a, b) in enumerate(zip(fast, slow)):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), k
    if scenario == "six_robots" and not kwargs:
        assert prior  # an interrupted plan completed beside a new one
    assert (truncations > 0) == ("max_cycles" in kwargs)


def test_compiled_segments_apply_where_they_can():
    from formation_env.backends.numba import segments as segment_kernels

    assert LeaderSelectVecEnv("six_robots", 2, seed=0).compiled_segments
    assert not LeaderSelectVecEnv("six_robots", 2, seed=0, backend="numpy").compiled_segments
    cbf = LeaderSelectVecEnv("six_robots", 2, seed=0, control={"safety": "cbf"})
    assert not cbf.compiled_segments and not segment_kernels.supports(cbf.sim, cbf.max_cycles)
    # beyond the path-frame table's steps the Python loop runs
    long = LeaderSelectVecEnv("paper", 1, seed=0, max_cycles=10**7)
    assert not long.compiled_segments


def _decisions(defer, scenario, num_envs, steps, seed=7, **kwargs):
    """Every result of ``steps`` decisions (random and rule choices alternating), the state
    after each, and the planner's calls: ``(inputs, plan)`` of each ``reform.plan``."""
    from formation_env.planning import reform

    calls, plan = [], reform.plan

    def recording(*args, **kw):
        out = plan(*args, **kw)
        calls.append((args, out))
        return out

    reform.plan = recording
    try:
        venv = LeaderSelectVecEnv(scenario, num_envs, seed=seed, **kwargs)
        venv.sim.defer_plans = defer
        rng = np.random.default_rng(seed)
        out, per_step = [venv.reset()], []
        for k in range(steps):
            pending = int(venv._pending.sum())
            before = len(calls)
            actions = (venv.rule_actions("nearest_capable") if k % 2
                       else rng.integers(0, venv.num_robots, num_envs))
            out.append(venv.step(actions))
            sim = venv.sim
            out.append([a.copy() for a in (sim.state, sim.time, sim.leader, sim.slots)])
            per_step.append((pending, calls[before:]))
    finally:
        reform.plan = plan
    return _leaves(out, []), per_step


@pytest.mark.parametrize("scenario, num_envs, steps, kwargs", [
    ("six_robots", 5, 8, {}),  # interrupted plans, a circle
    ("six_robots", 4, 6, dict(max_cycles=500, start_jitter=0.3, backend="numpy")),
    ("six_robots", 3, 5, dict(control={"slot_assignment": "min_travel"})),  # slots by move time
])
def test_a_decision_is_planned_once_with_the_numbers_of_planning_twice(scenario, num_envs, steps,
                                                                       kwargs):
    # the decision env plans a zone entry's transition once, for the leader chosen
    # (Simulation.defer_plans); planning first for the rule's leader, as a plain switch does,
    # gives the same observations, rewards, flags, infos and states byte for byte, and the same
    # plan bits for the chosen leader
    (once, calls_once), (twice, calls_twice) = (
        _decisions(defer, scenario, num_envs, steps, **kwargs) for defer in (True, False))
    assert len(once) == len(twice) > 100
    for k, (a, b) in enumerate(zip(once, twice)):
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), k
    decided = 0
    for (pending, one), (_, two) in zip(calls_once, calls_twice):
        if not pending:
            continue
        decided += pending
        # assign_leader's plan: the first call of the step with deferral, the last decision's
        # second one without (a switch plans for the rule's leader first)
        rows = len(one[0][0][0])
        assert rows == pending  # one planned row per decision (no two cases alike here)
        chosen = [c for c in two if all(np.array_equal(x, y) for x, y in zip(
            c[0][:3], one[0][0][:3]))]  # the same start, target and frame velocity
        assert chosen, "the chosen leader's plan is among the twice-planning run's calls"
        for a, b in zip(one[0][1], chosen[0][1]):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert decided >= num_envs * (steps - 1)
    # planner rows: one per decision with deferral (plus any entry at an episode's end),
    # about two without
    rows_once = sum(len(c[0][0]) for _, cs in calls_once for c in cs)
    rows_twice = sum(len(c[0][0]) for _, cs in calls_twice for c in cs)
    assert rows_once <= decided + num_envs and rows_twice >= rows_once + decided // 2
