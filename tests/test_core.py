"""The simulation core against the mathematics: model-notes.md's figures, exactness of the
feedback linearization, derivative checks, integrator order, events of the paper scenario."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from formation_env.core import control, formation, robot, zones
from formation_env.core.simulation import Simulation
from formation_env.scenario import load_scenario, parse_scenario

RNG = np.random.default_rng(12345)


def one_robot(dt=0.01, start=(-1.0, -0.5, -0.3), variant="corrected", path=None, **extra):
    """model-notes section 4 setup: v_r = 0.5, w_r = 0.1, q_r(0) = 0, gains (1, 5, 2), K = 4."""
    if path is None:  # the reference point starts at the origin heading +x: axle at (-d, 0)
        path = dict(type="circle", centre=[-0.8, 5.0], radius=5.0, speed=0.5, phase=-np.pi / 2,
                    turns=2.0)
    raw = dict(name="one", dt=dt, model=dict(variant=variant, torque_limit=1e6),
               control=dict(repulsion_gain=0.0), path=path,
               robots=[dict(name="r", skills=["t"], start=list(start))],
               zones=[dict(name="all", x=-50, y=-50, width=100, height=100, task="t")], **extra)
    return parse_scenario(raw)


def errors_at(sim, times):
    sim.reset(seeds=[0])
    out = {}
    last = int(round(max(times) / sim.dt))
    for k in range(last + 1):
        for t in times:
            if abs(sim.time[0] - t) < 1e-9:
                pose, _ = sim.references()
                out[t] = np.array([x[0, 0] for x in control.tracking_error(sim.state[..., :3],
                                                                           pose)])
        if k < last:
            sim.step(sim.reference_torques())
    return out


# --- model -------------------------------------------------------------------------------------


def test_inertia_matrix_definiteness_matches_notes():
    m, d = 10.0, 0.8
    corrected = robot.inertia_matrix(0.3, m, 5.0 + m * d**2, d)
    np.testing.assert_allclose(np.linalg.eigvalsh(corrected), [2.67, 10.0, 18.73], atol=5e-3)
    paper = robot.inertia_matrix(0.3, m, 5.0, d)
    assert np.linalg.det(paper) == pytest.approx(-140.0)
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(paper)), [-0.88, 10.0, 15.88], atol=5e-3)


def test_reduced_model_is_S_transpose_of_full_model():
    """Mbar = S^T M S, Bbar = S^T B, Vbar v = S^T (M dS v + C dq) for both variants."""
    for about, sign in (("com", 1.0), ("reference_point", -1.0)):
        plant = robot.make_plant(10.0, 5.0, 0.05, 0.5, 0.8, about, sign)
        inertia_p = 5.0 + 10 * 0.64 if about == "com" else 5.0
        for _ in range(5):
            theta, v, w = RNG.uniform(-3, 3), RNG.normal(), RNG.normal()
            S = robot.kinematic_matrix(theta, 0.8)
            M = robot.inertia_matrix(theta, 10.0, inertia_p, 0.8)
            np.testing.assert_allclose(S.T @ M @ S, np.diag([plant.mbar_v, plant.mbar_w]),
                                       atol=1e-12)
            np.testing.assert_allclose(S.T @ robot.input_matrix(theta, 0.05, 0.5),
                                       [[20, 20], [10, -10]], atol=1e-12)
            dS = w * np.array([[-np.sin(theta), -0.8 * np.cos(theta)],
                               [np.cos(theta), -0.8 * np.sin(theta)], [0, 0]])
            qdot = S @ [v, w]
            vbar = S.T @ (M @ dS @ [v, w] + robot.coriolis_vector(theta, w, 10.0, 0.8, sign))
            np.testing.assert_allclose(vbar, [plant.coriolis * w * w, 0.0], atol=1e-12)
            assert abs(robot.constraint_matrix(theta, 0.8) @ qdot) < 1e-12


def test_reduced_model_matches_constrained_lagrangian_integration():
    """The default plant against an independent KKT integration of eq (1) (DOP853)."""
    m, ic, r, R, d = 10.0, 5.0, 0.05, 0.5, 0.8
    ip = ic + m * d**2
    dt, steps = 0.05, 120

    def torque(k):
        t = k * dt
        return np.array([1.0 + 0.5 * np.sin(t), 0.8 * np.cos(0.7 * t) - 0.3])

    def rhs(_, y, tau):
        q, qd = y[:3], y[3:]
        M = robot.inertia_matrix(q[2], m, ip, d)
        A = robot.constraint_matrix(q[2], d)
        Adot_qd = -qd[2] * (qd[0] * np.cos(q[2]) + qd[1] * np.sin(q[2]))
        kkt = np.zeros((4, 4))
        kkt[:3, :3], kkt[:3, 3], kkt[3, :3] = M, A, A
        rhs_ = np.concatenate([robot.input_matrix(q[2], r, R) @ tau
                               - robot.coriolis_vector(q[2], qd[2], m, d), [-Adot_qd]])
        return np.concatenate([qd, np.linalg.solve(kkt, rhs_)[:3]])

    q0, v0 = np.array([0.2, -0.1, 0.4]), np.array([0.3, 0.2])
    y = np.concatenate([q0, robot.kinematic_matrix(q0[2], d) @ v0])
    state = np.concatenate([q0, v0])
    plant = robot.make_plant(m, ic, r, R, d)
    for k in range(steps):
        y = solve_ivp(rhs, (0, dt), y, args=(torque(k),), method="DOP853", rtol=1e-11,
                      atol=1e-12).y[:, -1]
        state = robot.rk4_step(state, torque(k), plant, dt, substeps=10)
    np.testing.assert_allclose(state[:2], y[:2], atol=1e-8)
    assert abs(robot.wrap_angle(state[2] - y[2])) < 1e-8
    v_kkt = np.linalg.lstsq(robot.kinematic_matrix(y[2], d), y[3:], rcond=None)[0]
    np.testing.assert_allclose(state[3:], v_kkt, atol=1e-8)


def test_rk4_converges_at_fourth_order():
    plant = robot.make_plant(10.0, 5.0, 0.05, 0.5, 0.8, viscous=0.7)
    start = np.array([0.0, 0.0, 0.1, 0.5, 0.8])
    tau = np.array([1.5, -0.5])
    x = [robot.rk4_step(start.copy(), tau, plant, 2.0, substeps=n) for n in (10, 20, 40)]

    def gap(a, b):
        diff = a - b
        diff[2] = robot.wrap_angle(diff[2])
        return np.linalg.norm(diff)

    assert gap(x[0], x[1]) / gap(x[1], x[2]) == pytest.approx(16.0, rel=0.1)


def test_angles_are_wrapped():
    plant = robot.make_plant(10.0, 5.0, 0.05, 0.5, 0.8)
    state = np.array([[0.0, 0.0, 3.1, 0.0, 2.0]])
    for _ in range(50):
        state = robot.rk4_step(state, np.zeros(2), plant, 0.05)
        assert -np.pi < state[0, 2] <= np.pi


# --- controller ----------------------------------------------------------------------------------


@pytest.mark.parametrize("variant", ["corrected", "paper"])
def test_feedback_linearization_is_exact(variant):
    """dv/dt = u to 1e-9 on random states and inputs (eq 20), any invertible Mbar."""
    scenario = load_scenario("paper", model={"variant": variant})
    plant = scenario.model.plant()
    state = np.concatenate([RNG.normal(size=(200, 3)), RNG.normal(size=(200, 2)) * 2], -1)
    u = RNG.normal(size=(200, 2)) * 3
    tau = control.feedback_linearizing_torque(u[:, 0], u[:, 1], state[:, 4], plant)
    vdot = robot.derivative(state, tau, plant)[:, 3:]
    np.testing.assert_allclose(vdot, u, atol=1e-9)


def test_tracking_converges_as_in_model_notes_run_a():
    errs = errors_at(Simulation(one_robot(dt=0.002), 1), (0.0, 5.0, 10.0, 20.0))
    np.testing.assert_allclose(errs[0.0], [0.808, 0.773, 0.300], atol=1e-3)
    for t, norm in ((5.0, 1.64e-2), (10.0, 5.79e-4), (20.0, 2.74e-6)):
        assert np.linalg.norm(errs[t]) == pytest.approx(norm, rel=0.02), t
    # decay rate matches the slowest linearised eigenvalue, about 0.53 1/s
    rate = np.log(np.linalg.norm(errs[10.0]) / np.linalg.norm(errs[20.0])) / 10.0
    assert rate == pytest.approx(0.53, abs=0.03)


def test_tracking_from_other_start_model_notes_run_b():
    errs = errors_at(Simulation(one_robot(dt=0.002, start=(-2.0, 1.5, np.pi / 2)), 1),
                     (0.0, 5.0, 10.0, 20.0))
    for t, norm in ((0.0, 2.95), (5.0, 0.115), (10.0, 8.7e-3), (20.0, 4.5e-5)):
        assert np.linalg.norm(errs[t]) == pytest.approx(norm, rel=0.03), t


def test_paper_variant_closed_loop_equals_corrected_run_c():
    """Plant and controller both literal: Mbar_22 = -1.4, yet the same e(t) (FBL is exact in
    continuous time; the zero-order hold over dt leaves a difference of order dt)."""
    paper = errors_at(Simulation(one_robot(dt=0.002, variant="paper"), 1), (5.0, 20.0))
    corrected = errors_at(Simulation(one_robot(dt=0.002), 1), (5.0, 20.0))
    for t in (5.0, 20.0):
        np.testing.assert_allclose(paper[t], corrected[t], rtol=5e-4, atol=1e-9)
    assert np.linalg.norm(paper[20.0]) == pytest.approx(2.74e-6, rel=0.02)


@pytest.mark.parametrize("path", [
    dict(type="circle", centre=[-0.8, 5.0], radius=5.0, speed=0.5, phase=-np.pi / 2),
    dict(type="lemniscate", centre=[-0.8, 0.0], size=8.0, rate=0.05),
    dict(type="waypoints", points=[[-0.8, 0], [5, 1], [9, 6], [4, 12]], speed=0.5),
    dict(type="line", start=[-0.8, 0.0], heading=0.3, speed=0.7, length=20.0),
])
def test_consistent_reference_started_on_it_stays_on_it(path):
    """Zero initial error and reference velocity: |e| stays below 1e-6 (erratum 8); the only
    error left is the zero-order hold of the torque over dt."""
    sim = Simulation(one_robot(dt=0.002, path=path), 1)
    sim.reset(seeds=[0])
    pose, ref = sim.references()
    sim.state[..., :3] = pose
    sim.state[..., 3:] = ref[..., :2]
    worst = 0.0
    for _ in range(5000):
        sim.step(sim.reference_torques())
        pose, _ = sim.references()
        e1, e2, e3 = control.tracking_error(sim.state[..., :3], pose)
        worst = max(worst, np.hypot(e1, e2).max(), abs(np.sin(e3)).max())
    assert worst < 1e-6


def test_repulsion_is_minus_gradient_of_potential():
    gain, reach = 2.0, 2.4
    P = RNG.uniform(-1.5, 1.5, size=(6, 2))
    mask = ~np.eye(6, dtype=bool)

    def potential(P):
        dist = np.linalg.norm(P[:, None] - P[None], axis=-1)[np.triu_indices(6, 1)]
        return np.sum(np.where(dist < reach, 0.5 * gain * (dist - reach) ** 2, 0.0))

    force, _ = control.repulsion(P[:, None] - P[None], np.zeros((6, 6, 2)), mask, gain, reach)
    h = 1e-6
    grad = np.zeros_like(P)
    for i in range(6):
        for k in range(2):
            dp = np.zeros_like(P)
            dp[i, k] = h
            grad[i, k] = (potential(P + dp) - potential(P - dp)) / (2 * h)
    np.testing.assert_allclose(force, -grad, atol=1e-7)
    assert np.abs(force).max() > 0.1  # the configuration really has active pairs


def test_repulsion_rate_and_body_frame_rate_match_finite_differences():
    gain, reach, h = 2.0, 2.4, 1e-6
    P0, Pd = RNG.uniform(-1, 1, size=(4, 2)), RNG.normal(size=(4, 2))
    theta0, w = 0.4, 0.7
    mask = ~np.eye(4, dtype=bool)

    def body_force(t):
        P, th = P0 + Pd * t, theta0 + w * t
        c, s = np.cos(th), np.sin(th)
        rot = np.array([[c, s], [-s, c]])  # R^T
        delta = (P[:, None] - P[None]) @ rot.T
        delta_dot = (Pd[:, None] - Pd[None]) @ rot.T
        return control.repulsion(delta, delta_dot, mask, gain, reach)

    force, rate_rotated = body_force(0.0)
    fd = (body_force(h)[0] - body_force(-h)[0]) / (2 * h)
    np.testing.assert_allclose(control.rotating_frame_rate(force, rate_rotated, w), fd,
                               atol=1e-7)


def test_repulsion_with_coincident_robots_is_finite():
    P = np.zeros((3, 2))
    mask = ~np.eye(3, dtype=bool)
    force, rate = control.repulsion(P[:, None] - P[None], np.ones((3, 3, 2)), mask, 1.0, 2.0)
    assert np.isfinite(force).all() and np.isfinite(rate).all()
    np.testing.assert_allclose(force, [[-4.0, 0.0]] * 3)


def test_backstepping_rate_matches_finite_differences_along_a_run():
    """dv_c/dt is analytic (no finite differences inside); check it against them outside."""
    dt = 1e-4
    sim = Simulation(one_robot(dt=dt, path=dict(type="lemniscate", centre=[0, 0], size=8.0,
                                                 rate=0.05)), 1)
    sim.reset(seeds=[0])
    for _ in range(3000):
        sim.step(sim.reference_torques())
    vcs, rates = [], []
    for _ in range(3):
        obs = sim.observe()[0, 0]
        vc, wc, vc_dot, wc_dot = control.backstepping(*obs[2:6], obs[0], obs[1], tuple(obs[6:10]),
                                                      0.8, (1.0, 5.0, 2.0))
        vcs.append((vc, wc))
        rates.append((vc_dot, wc_dot))
        sim.step(sim.reference_torques())
    fd = (np.array(vcs[2]) - np.array(vcs[0])) / (2 * dt)
    np.testing.assert_allclose(rates[1], fd, rtol=1e-3, atol=1e-6)


# --- formation references ------------------------------------------------------------------------


@pytest.mark.parametrize("path", [
    formation.LinePath((0, 0), 0.3, 0.5, 10.0),
    formation.CirclePath((0, 0), 6.0, 0.6, phase=0.2),
    formation.LemniscatePath((1, 2), 9.0, 0.07, rotation=0.5),
    formation.WaypointPath([[0, 0], [4, 1], [8, 5], [6, 10]], 0.5),
])
@pytest.mark.parametrize("blend", [False, True])
def test_references_are_kinematically_consistent(path, blend):
    """d(x_r, y_r)/dt = S_xy(theta_r)(v_r, w_r), dtheta_r/dt = w_r and the rates are exact."""
    d, h = 0.8, 1e-5
    start = formation.shape_offsets("wedge", 4, (1.5, 2.0))[None]
    target = formation.shape_offsets("diamond", 4, (1.2, 1.2))[None]

    def refs(t):
        t = np.array([t])
        duration = 6.0 if blend else 0.0
        offsets = formation.blended_offsets(start, target, t - 1.0, duration) if blend else (
            start, *(np.zeros_like(start),) * 3)
        return formation.formation_references(path, t, offsets, d)

    for t in (2.0, 3.3, 5.1):
        pose, ref = refs(t)
        (pp, _), (pm, _) = refs(t + h), refs(t - h)
        fd_pose = (pp - pm) / (2 * h)
        fd_pose[..., 2] = robot.wrap_angle(pp[..., 2] - pm[..., 2]) / (2 * h)
        fd_ref = (refs(t + h)[1] - refs(t - h)[1]) / (2 * h)
        th, v, w = pose[..., 2], ref[..., 0], ref[..., 1]
        xdot = v * np.cos(th) - d * w * np.sin(th)
        ydot = v * np.sin(th) + d * w * np.cos(th)
        np.testing.assert_allclose(fd_pose[..., 0], xdot, atol=1e-6)
        np.testing.assert_allclose(fd_pose[..., 1], ydot, atol=1e-6)
        np.testing.assert_allclose(fd_pose[..., 2], w, atol=1e-6)
        np.testing.assert_allclose(fd_ref[..., :2], ref[..., 2:], atol=1e-5)


def test_shapes_put_the_leader_at_the_origin():
    for shape in ("line_abreast", "column", "wedge", "diamond"):
        offsets = formation.shape_offsets(shape, 6, (1.5, 2.0))
        assert offsets.shape == (6, 2)
        np.testing.assert_array_equal(offsets[0], [0, 0])
        dist = np.linalg.norm(offsets[:, None] - offsets[None], axis=-1)
        assert dist[np.triu_indices(6, 1)].min() >= 1.5 - 1e-12, shape
    np.testing.assert_array_equal(formation.shape_offsets("wedge", 3, (1.5, 2.0)),
                                  [[0, 0], [-1.5, 2.0], [-1.5, -2.0]])


# --- zones ---------------------------------------------------------------------------------------


def test_zone_detection_is_half_open_on_shared_edges():
    rects = np.array([[0.0, 0.0, 1.0, 1.0], [1.0, 0.0, 1.0, 1.0]])
    points = np.array([[0.0, 0.0], [1.0, 0.5], [0.999, 0.5], [2.0, 0.5], [0.5, 1.0],
                       [-1e-12, 0.5]])
    np.testing.assert_array_equal(zones.zone_of(points, rects), [0, 1, 0, -1, -1, -1])
    np.testing.assert_array_equal(zones.zone_of(points, rects, margin=0.1), [-1, -1, -1, -1,
                                                                             -1, -1])


def test_formation_centre_is_the_mean_of_all_robots():
    P = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 3.0]])
    np.testing.assert_allclose(zones.formation_centre(P), [1.0, 1.0])


def test_exchange_and_min_travel_slots():
    np.testing.assert_array_equal(zones.exchange_slots(np.array([0, 1, 2]), 0, 2), [2, 1, 0])
    positions = np.array([[0.0, 0.0], [5.0, 5.0], [5.0, -5.0]])
    slot_positions = np.array([[6.0, 0.0], [4.0, -4.0], [4.0, 4.0]])
    np.testing.assert_array_equal(zones.min_travel_slots(positions, slot_positions, 0),
                                  [0, 2, 1])


def run_paper(scenario="paper", **overrides):
    sim = Simulation(load_scenario(scenario, **overrides), 1)
    sim.reset(seeds=[0])
    events, poses, min_sep, collided = [], {}, np.inf, False
    for _ in range(sim.scenario.max_steps):
        new = sim.step(sim.reference_torques())
        for e in new:
            poses[e["to_zone"]] = sim.state[0, :, :2].copy()
        events += new
        m = sim.measurements()
        min_sep = min(min_sep, m["min_separation"][0])
        collided |= bool(m["collision"][0])
    return sim, events, poses, min_sep, collided


def test_paper_scenario_switches_and_separations():
    sim, events, poses, min_sep, collided = run_paper()
    assert [(e["from_zone"], e["to_zone"], e["old_leader"], e["new_leader"]) for e in events] == [
        ("A", "B", 0, 1), ("B", "C", 1, 2)]
    assert [e["time"] for e in events] == pytest.approx([12.05, 28.0], abs=1e-9)
    # the paper: at the switch into B the leader is at (2, 0) and green at (0.5, 2)
    np.testing.assert_allclose(poses["B"][0], [2.0, 0.0], atol=0.05)
    np.testing.assert_allclose(poses["B"][1], [0.5, 2.0], atol=0.05)
    assert not collided
    assert 1.5 < min_sep < sim.scenario.control.repulsion_range  # the repulsion was active
    assert sim.measurements()["formation_error"][0] < 0.01  # re-formed at the end


def test_no_zone_keeps_the_formation():
    """Outside every zone the current formation and leader hold."""
    sim, events, *_ = run_paper(zones=[
        dict(name="A", x=-8.0, y=-6.0, width=9.0, height=12.0, task="survey"),
        dict(name="C", x=9.0, y=-6.0, width=9.0, height=12.0, task="manipulation")])
    assert [(e["from_zone"], e["to_zone"], e["new_leader"]) for e in events] == [("A", "C", 2)]


# --- batching ------------------------------------------------------------------------------------


def test_batch_equals_separate_runs_bit_for_bit():
    seeds = [3, 1, 4]
    batch = Simulation("paper_disturbed", 3)
    batch.reset(seeds=seeds)
    singles = [Simulation("paper_disturbed", 1) for _ in seeds]
    for sim, seed in zip(singles, seeds):
        sim.reset(seeds=[seed])
    for k in range(400):
        batch.step(batch.reference_torques())
        for sim in singles:
            sim.step(sim.reference_torques())
        if k == 200:  # reset one env mid-way
            batch.reset([1], seeds=[9])
            singles[1].reset(seeds=[9])
    for b, sim in enumerate(singles):
        np.testing.assert_array_equal(batch.state[b], sim.state[0])
        assert batch.leader[b] == sim.leader[0]
    assert not np.array_equal(batch.state[0], batch.state[2])  # the seeds do matter


def test_disturbances_are_drawn_within_their_ranges():
    sim = Simulation("paper_disturbed", 64)
    sim.reset(seeds=list(range(64)))
    payload = sim.plant.mbar_v / 10.0 - 1.0
    assert payload.min() >= 0.2 and payload.max() <= 0.5 and payload.std() > 0.05
    assert 0.5 <= sim.plant.viscous.min() and sim.plant.viscous.max() <= 1.0
    tau = np.abs(sim.disturbance_torque())
    assert tau.max() <= 1.5 + 1e-12  # bias 5% + amplitude 10% of 10 N m


def test_disturbed_plant_degrades_the_reference_controller():
    sim_nominal, *_ = run_paper()
    sim_disturbed, *_ = run_paper("paper_disturbed")
    assert (sim_disturbed.measurements()["formation_error"][0]
            > 10 * sim_nominal.measurements()["formation_error"][0])
