"""The control-barrier filter (formation_env.core.safety, control.safety = "cbf") and
SafetyFilterWrapper: the QP's solution, the barrier staying non-negative over whole episodes,
the compiled twin, the wrapper on the three env kinds."""

import numpy as np
import pytest
from scipy.optimize import linprog, minimize

import formation_env
from formation_env.core import safety
from formation_env.core.simulation import Simulation
from formation_env.scenario import load_scenario
from formation_env.wrappers import SafetyFilterWrapper

PAPER = load_scenario("paper")
BARRIER = safety.barrier_from_model(PAPER.model)


def test_barrier_parameters_follow_from_the_model():
    assert BARRIER.distance == pytest.approx(2 * 0.55 + 2 * 0.1 + 0.05)
    # h = sqrt(2 (2 alpha) (r - D_s)) + rdot: at rest 1 m beyond D_s, sqrt(8)
    dp = np.array([BARRIER.distance + 1.0, 0.0])
    h, b = safety.pair_barrier(dp, np.zeros(2), BARRIER)
    assert h == pytest.approx(np.sqrt(8.0)) and b == pytest.approx(BARRIER.gain * h**3 * dp[0])


def test_qp_2d_matches_a_general_solver():
    rng = np.random.default_rng(3)
    a_nom = rng.normal(0, 3, (200, 2))
    G = rng.normal(0, 1, (200, 6, 2))
    g = rng.uniform(-1, 2, (200, 6))
    a, ok = safety.solve_qp_2d(a_nom, G, g)
    solved = 0
    for k in range(200):
        lp = linprog(np.zeros(2), A_ub=G[k], b_ub=g[k], bounds=[(None, None)] * 2)
        assert ok[k] == (lp.status == 0), k  # feasible exactly when the LP says so
        if ok[k]:
            solved += 1
            assert (G[k] @ a[k] <= g[k] + 1e-9).all()
            res = minimize(lambda x, k=k: ((x - a_nom[k]) ** 2).sum(), lp.x, method="SLSQP",
                           constraints=[dict(type="ineq", fun=lambda x, k=k: g[k] - G[k] @ x)],
                           options=dict(ftol=1e-14, maxiter=500))
            assert np.allclose(a[k], res.x, atol=1e-5), k
    assert solved > 50


def run_cbf(name, seeds, overrides=None, **control):
    """The reference controller with reform = planned, safety = cbf: per-step least barrier
    value over the pairs (from the state, all envs) and body collisions."""
    sc = load_scenario(name, control=dict(reform="planned", safety="cbf", **control),
                       **(overrides or {}))
    sim = Simulation(sc, len(seeds), "numpy")
    sim.reset(seeds=list(seeds))
    h_min, collided, changed = np.inf, False, 0
    for _ in range(sc.max_steps):
        torque = sim.reference_torques()
        changed += int(sim.last_filter.intervened.sum())
        sim.step(torque)
        h_min = min(h_min, safety.barrier_values(sim.state, sim.d, sim.barrier).min())
        collided |= bool(sim.measurements()["collision"].any())
    return h_min, collided, changed


def test_barrier_stays_non_negative_over_whole_episodes():
    h_min, collided, _ = run_cbf("paper", [0])
    assert h_min > 1.0 and not collided  # the planned crossing is outside D_s: h >= 1.03
    # the paper's instant exchange: the filter acts, and keeps the barrier
    sc = load_scenario("paper", control={"safety": "cbf"})
    sim = Simulation(sc, 1, "numpy")
    sim.reset(seeds=[0])
    h, acted = [], 0
    for _ in range(sc.max_steps):
        torque = sim.reference_torques()
        acted += int(sim.last_filter.intervened.sum())
        sim.step(torque)
        h.append(safety.barrier_values(sim.state, sim.d, sim.barrier).min())
    assert acted > 20 and 0.2 < min(h) < 1.0


# paper_disturbed before it was grounded (docs/disturbances.md): a 10 N m limit and disturbance
# torques of 5-10 % of it, under which the planned re-formation alone collided in 37 of 100
STRESS = dict(model={"torque_limit": 10.0},
              disturbance={"torque_bias": [0.0, 0.05], "torque_amplitude": [0.05, 0.10]})


@pytest.mark.parametrize("overrides", [None, STRESS], ids=["grounded", "stress"])
def test_barrier_with_the_disturbance_observer_on_paper_disturbed(overrides):
    """Unknown payload, friction and disturbance torques: the observer keeps the barrier
    (seeds 20000-20003)."""
    h_min, collided, changed = run_cbf("paper_disturbed", range(20000, 20004), overrides)
    assert not collided and h_min > 0.0
    assert changed > 0 or overrides is None  # under the stress disturbances the filter acts


def test_compiled_filter_matches_numpy():
    pytest.importorskip("numba")
    env = SafetyFilterWrapper(formation_env.BatchedFormationEnv("six_robots", 64))
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    sim, infeasible = env.sim, 0
    for _ in range(150):
        a = rng.uniform(-1, 1, (64, 6, 2))
        dist = rng.normal(0, 0.5, (64, 6, 2))
        f0 = safety.filter_torque(sim.state, a * 10, sim.nominal, 10.0, sim.d, sim.barrier, dist)
        f1 = safety.filter_torque(sim.state, a * 10, sim.nominal, 10.0, sim.d, sim.barrier, dist,
                                  compiled=True)
        assert np.abs(f0.torque - f1.torque).max() < 1e-8
        assert np.array_equal(f0.infeasible, f1.infeasible)
        assert np.array_equal(f0.intervened, f1.intervened)
        assert np.allclose(f0.h_min, f1.h_min, rtol=0, atol=1e-12)
        infeasible += int(f0.infeasible.sum())
        env.step(a)
    assert infeasible > 10  # the fallback is exercised too


def test_filter_passes_safe_torques_exactly_and_keeps_the_torque_limit():
    sim = Simulation(PAPER, 1, "numpy")
    sim.reset(seeds=[0])
    torque = np.array([[[1.0, -2.0], [0.5, 0.5], [-3.0, 3.0]]])
    f = sim.safety_filter(torque)
    assert np.array_equal(f.torque, torque) and not f.intervened.any()
    # two robots 1.6 m apart driven at full torque into each other
    state = np.zeros((1, 2, 5))
    state[0, 1, 0] = 1.6
    state[0, 1, 2] = np.pi
    state[0, :, 3] = 1.0
    push = np.full((1, 2, 2), 10.0)
    f = safety.filter_torque(state, push, sim.nominal, 10.0, sim.d, sim.barrier)
    assert f.intervened.all() and np.abs(f.torque).max() <= 10.0
    # the speed limit binds first: 2 v u_v <= gamma (v_max^2 - v^2) = 6, so u_v = 3 m/s^2,
    # 0.75 N m per wheel (eq 19: r m / 2 = 0.25)
    assert np.allclose(f.torque, 0.75, atol=1e-9)
    assert f.h_min[0] == pytest.approx(np.sqrt(8.0 * (3.0 - BARRIER.distance)) - 2.0)


def test_wrapper_on_the_parallel_env_reports_interventions():
    env = SafetyFilterWrapper(formation_env.parallel_env("paper", max_cycles=120))
    obs, _ = env.reset(seed=0)
    hits = 0
    while env.agents:
        # everyone full speed ahead, red turning into green
        actions = {a: np.array([1.0, 1.0], np.float32) for a in env.agents}
        actions["robot_0"] = np.array([1.0, 0.6], np.float32)
        obs, _, term, trunc, infos = env.step(actions)
        s = infos["robot_0"]["safety"]
        assert set(s) == {"intervened", "correction", "infeasible", "barrier"}
        hits += s["intervened"]
        assert not infos["robot_0"]["collision"]
    assert hits > 0 and env.interventions >= hits
    with pytest.raises(ValueError, match="robot_1"):  # malformed actions reach the env
        env.reset(seed=0)
        env.step({"robot_0": np.zeros(2), "robot_1": np.array([np.nan, 0.0]),
                  "robot_2": np.zeros(2)})


def test_wrapper_on_the_batched_and_sb3_envs():
    B = 4
    env = SafetyFilterWrapper(formation_env.BatchedFormationEnv("paper", B))
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(30):
        _, _, _, _, infos = env.step(rng.uniform(-1, 1, (B, 3, 2)))
    assert infos["safety_intervened"].shape == (B, 3) and infos["barrier"].shape == (B,)
    assert infos["safety_correction"].dtype == float
    pytest.importorskip("stable_baselines3")
    venv = SafetyFilterWrapper(formation_env.make_sb3_vec_env("paper", num_envs=2, seed=0))
    venv.reset()
    for _ in range(5):
        venv.step_async(rng.uniform(-1, 1, (6, 2)))
        _, _, _, infos = venv.step_wait()
    assert len(infos) == 6 and all("safety" in i for i in infos)


def test_reference_policy_filters_with_the_env_state():
    env = formation_env.parallel_env("paper", control={"safety": "cbf"})
    policy = formation_env.ReferencePolicy(env)
    obs, _ = env.reset(seed=0)
    actions = policy(obs)
    assert set(actions) == set(env.agents)
    with pytest.raises(ValueError, match="safety = 'cbf'"):
        formation_env.ReferencePolicy(load_scenario("paper", control={"safety": "cbf"})).act(
            np.stack(list(obs.values())))
