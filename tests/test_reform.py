"""Planned re-formation (planning.reform, control.reform): continuity and bounds of the
planned references over randomly drawn switches, the keys' validation, and the paper's literal
exchange still giving the Fig. 5 numbers of docs/reproduction.md."""

import math
from pathlib import Path

import numpy as np
import pytest

from formation_env.core import formation
from formation_env.core.robot import Plant
from formation_env.core.simulation import Simulation
from formation_env.planning import reform
from formation_env.scenario import load_scenario

PAPER = load_scenario("paper")
MODEL, NOMINAL, D = PAPER.model, PAPER.model.plant(), PAPER.model.d


def random_switches(rng, count):
    """Switches drawn at random: a shape, a robot count, a spacing, robots dealt to its slots
    before and after (the leader's slot 0 going to a random robot)."""
    cases = []
    for _ in range(count):
        n = int(rng.integers(3, 7))
        shapes = rng.choice(["wedge", "line_abreast", "column", "diamond"], 2)
        spacing = rng.uniform(1.7, 2.6, 2)
        a = formation.shape_offsets(shapes[0], n, spacing)[rng.permutation(n)]
        b = formation.shape_offsets(shapes[1], n, spacing[::-1])[rng.permutation(n)]
        cases.append((a, b, float(rng.uniform(0.3, 1.0))))
    return cases


def test_smooth_trapezoid_is_c3_rest_to_rest():
    x = np.linspace(0.0, 1.0, 200001)
    s, s1, s2, s3 = reform.smooth_trapezoid(x)
    assert s[0] == 0.0 and s[-1] == 1.0 and np.all(np.diff(s) >= 0)
    for k, (f, df) in enumerate(((s, s1), (s1, s2), (s2, s3))):
        assert np.abs(np.gradient(f, x) - df).max() < [1e-8, 1e-6, 1e-4][k]
    ends = np.array([reform.smooth_trapezoid(t) for t in (0.0, 1.0)])[:, 1:]
    assert np.abs(ends).max() == 0.0  # rates vanish at both ends
    assert s1.max() == pytest.approx(1.0 / (1.0 - reform.RAMP), rel=1e-12)


def test_planned_offsets_are_continuous_and_end_on_the_targets_over_random_switches():
    rng = np.random.default_rng(7)
    for start, target, speed in random_switches(rng, 12):
        base = np.broadcast_to([speed, 0.0], start.shape)[None]
        bounds = reform.bounds_from_model(np.array([speed]), MODEL)
        p = reform.plan(start[None], target[None], base, bounds, NOMINAL, D)
        T = p.duration[0]
        assert T.max() > 0 and np.all(T[np.abs(target - start).max(-1) == 0] == 0)
        h = 1e-3
        t = np.arange(-0.5, T.max() + 0.5, h)
        o, o1, o2, o3 = reform.planned_offsets(start[None], target[None], t, p.duration,
                                               p.windows)
        # the analytic rates are the derivatives of the offsets (no jump anywhere, also at the
        # start and the end of every robot's move)
        for k, (f, df) in enumerate(((o, o1), (o1, o2), (o2, o3))):
            scale = np.abs(df).max() + 1e-12
            err = np.abs(np.gradient(f, h, axis=0) - df).max()
            assert err < 2e-2 * scale + 1e-6, (k, err, scale)
        for f, df in ((o, o1), (o1, o2), (o2, o3)):  # steps of size <= max rate * h
            assert np.abs(np.diff(f, axis=0)).max() <= 1.01 * np.abs(df).max() * h + 1e-12
        assert np.array_equal(o[t < 0][0], start) and np.array_equal(o[-1], target)
        assert np.abs(o1[t < 0]).max() == 0 and np.abs(o1[-1]).max() == 0


def test_planned_references_keep_the_model_bounds_over_random_switches():
    """On a grid 10 times finer than the planner's: forward speed in [v_min, v_max], heading
    within max_heading of the formation, turn rate, feed-forward torque (eq 19)."""
    rng = np.random.default_rng(11)
    for start, target, speed in random_switches(rng, 12):
        base = np.broadcast_to([speed, 0.0], start.shape)[None]
        bounds = reform.bounds_from_model(np.array([speed]), MODEL)
        p = reform.plan(start[None], target[None], base, bounds, NOMINAL, D)
        tau = np.linspace(0.0, 1.0, 1001)[:, None, None]
        refs, _, _ = reform.reference_profile(start[None], target[None], p.windows, p.duration,
                                           base, D, np.broadcast_to(tau, (1001, 1, len(start))))
        v, w, dv, dw = (refs.rates[..., k] for k in range(4))
        moving = p.duration > 0
        assert v[:, moving].min() >= bounds.v_min.min() * 0.99 > 0  # never reversing
        assert v.max() <= bounds.v_max.max() * 1.01 < 2 * speed
        assert np.degrees(np.abs(refs.pose[..., 2]).max()) <= np.degrees(bounds.max_heading) + 1
        assert np.abs(w).max() <= bounds.max_turn_rate.max() * 1.05
        from formation_env.core import control
        torque = control.feedback_linearizing_torque(dv, dw, w, NOMINAL)
        assert np.abs(torque).max() <= bounds.max_torque * 1.05


def test_paper_planned_switches_keep_clear_and_reference_continuous():
    """The paper scenario with reform = "planned": the plan is the longitudinal-first one
    with each robot's axes split by their time bounds, 11.5 s, planned separation 1.5 m (the
    wedge's row spacing), and the simulated references
    are continuous through both switches."""
    sim = Simulation(load_scenario("paper", control={"reform": "planned"}), 1, "numpy")
    sim.reset(seeds=[0])
    poses, rates, events = [], [], []
    for _ in range(sim.scenario.max_steps):
        events += sim.step(sim.reference_torques())
        refs = sim.reference_state()
        poses.append(refs.pose[0].copy())
        rates.append(refs.rates[0].copy())
        if events and len(poses) == events[-1]["step"] and len(events) == 1:
            assert np.round(sim.reform_duration[0], 2).tolist() == [11.47, 11.47, 0.0]
    poses, rates = np.array(poses), np.array(rates)
    assert [round(e["time"], 2) for e in events] == [12.05, 28.05]
    step = np.sqrt((np.diff(poses[..., :2], axis=0) ** 2).sum(-1)).max()
    assert step < 1.1 * sim.dt  # no reference jump (the exchange jumps by 2.5 m)
    # v_r and w_r continuous: each step's change within the largest rate (dv_r, dw_r) times dt
    for k in (0, 1):
        jump = np.abs(np.diff(rates[..., k], axis=0)).max()
        assert jump <= 1.05 * np.abs(rates[..., k + 2]).max() * sim.dt
    assert rates[..., 0].min() >= 0.1 - 1e-9 and rates[..., 0].max() <= 0.9 + 1e-9
    assert np.degrees(np.abs(poses[..., 2]).max()) < 40.5


def test_reform_keys_are_validated_and_reform_time_alone_means_blend():
    assert load_scenario("paper").control.reform == "exchange"
    assert load_scenario("paper", control={"reform_time": 3.0}).control.reform == "blend"
    assert load_scenario("six_robots").control.reform == "planned"
    assert load_scenario("paper_disturbed").control.reform == "exchange"  # see its file
    with pytest.raises(ValueError, match=r"control\.reform: expected one of"):
        load_scenario("paper", control={"reform": "smooth"})
    with pytest.raises(ValueError, match=r"control\.reform_time: is the blend's duration"):
        load_scenario("paper", control={"reform": "planned", "reform_time": 2.0})
    with pytest.raises(ValueError, match=r"control\.reform_time: is the blend's duration"):
        load_scenario("paper", control={"reform": "blend"})
    with pytest.raises(ValueError, match=r"control\.safety: expected one of"):
        load_scenario("paper", control={"safety": "magic"})


def settle_times(formation_error, switch_steps, dt, threshold=0.05):
    out = []
    for q, k0 in enumerate(switch_steps):
        k1 = switch_steps[q + 1] if q + 1 < len(switch_steps) else len(formation_error)
        above = np.flatnonzero(formation_error[k0:k1] >= threshold)
        out.append(round((above[-1] + 1) * dt, 2))
    return out


def test_exchange_still_gives_the_fig5_numbers():
    """docs/reproduction.md: switches at 12.05 s and 28.00 s, red's P at (2.03, 0.00) when the
    centre enters B, closest reference points 1.764 m, settled below 0.05 m 6.65 s after each
    switch, peak torque 6.5 N m; and the old leader's reversing that planned re-formation
    removes (-0.36 m/s, 111 degrees)."""
    sim = Simulation(PAPER, 1, "numpy")
    sim.reset(seeds=[0])
    events, fe, sep, torque, v_old, swing = [], [], [], [], [], []
    for _ in range(PAPER.max_steps):
        tq = sim.reference_torques()
        torque.append(np.abs(tq).max())
        new = sim.step(tq)
        if new and not events:
            red_at_switch = sim.state[0, 0, :2].copy()
        events += new
        m = sim.measurements()
        fe.append(m["formation_error"][0])
        sep.append(m["min_separation"][0])
        v_old.append(sim.state[0, :, 3].copy())
        swing.append(np.abs(sim.state[0, :, 2]))
    assert [e["time"] for e in events] == pytest.approx([12.05, 28.00])
    assert np.allclose(red_at_switch, [2.03, 0.00], atol=0.005)
    assert min(sep) == pytest.approx(1.764, abs=5e-4)
    steps = [e["step"] - 1 for e in events]
    assert settle_times(np.array(fe), steps, PAPER.dt) == [6.65, 6.65]
    assert max(torque) == pytest.approx(6.5, abs=0.05)
    v_old, swing = np.array(v_old), np.degrees(np.array(swing))
    first = slice(steps[0], steps[1])
    assert v_old[first, 0].min() == pytest.approx(-0.364, abs=0.002)  # red reverses
    assert swing[first, 0].max() == pytest.approx(110.9, abs=0.2)


def test_move_time_bound_is_the_least_duration_of_the_mean_velocity():
    """The closed form against a brute-force search: the least T on a 1 ms grid whose mean
    velocity (V + dx/T, dy/T) keeps the heading cone, the speed bound and v_min."""
    rng = np.random.default_rng(3)
    heading = reform.MAX_HEADING
    for _ in range(30):
        dx, dy = rng.uniform(-5, 5, 2)
        V = rng.uniform(0.2, 1.0)
        T = np.arange(1e-3, 200.0, 1e-3)
        ux, uy = V + dx / T, dy / T
        ok = ((np.abs(uy) <= np.tan(heading) * ux) & (ux * ux + uy * uy <= (1.8 * V) ** 2)
              & (ux >= 0.2 * V))
        bound = reform.move_time_bound(np.array([dx, dy]), V, 0.2 * V, 1.8 * V, heading)
        assert T[ok][0] == pytest.approx(bound, abs=2e-3)
    # the paper's old leader: back 1.5 m and out 2 m at 0.5 m/s within 45 degrees: 7.0 s
    assert reform.move_time_bound(np.array([-1.5, 2.0]), 0.5, 0.0, 1.0,
                                  np.radians(45.0)) == pytest.approx(7.0)


def test_assign_slots_keeps_the_leader_and_minimises_the_squared_times():
    import itertools

    rng = np.random.default_rng(5)
    for _ in range(20):
        n = int(rng.integers(2, 6))
        cost = rng.uniform(0.0, 10.0, (n, n))
        leader, slot = int(rng.integers(n)), int(rng.integers(n))
        got = reform.assign_slots(cost, leader, slot)
        assert got[leader] == slot and sorted(got.tolist()) == list(range(n))
        best = min((p for p in itertools.permutations(range(n)) if p[leader] == slot),
                   key=lambda p: sum(cost[i, p[i]] ** 2 for i in range(n)))
        assert sum(cost[i, got[i]] ** 2 for i in range(n)) == pytest.approx(
            sum(cost[i, best[i]] ** 2 for i in range(n)))


def test_planned_axis_compiles_to_the_same_bits():
    """planned_axis is an ops.elementwise formula: a numba loop over it gives numpy's bits."""
    numba = pytest.importorskip("numba")

    @numba.njit
    def loop(start, target, elapsed, duration, begin, end):
        out = np.empty((4,) + start.shape)
        for k in range(start.size):
            o = reform.planned_axis(start.flat[k], target.flat[k], elapsed.flat[k],
                                    duration.flat[k], begin.flat[k], end.flat[k])
            for q in range(4):
                out[q].flat[k] = o[q]
        return out

    rng = np.random.default_rng(9)
    n = 4000
    duration = np.where(rng.random(n) < 0.2, 0.0, rng.uniform(1.0, 30.0, n))
    begin = rng.uniform(0.0, 0.6, n)
    args = (rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-2.0, 35.0, n), duration,
            begin, begin + rng.uniform(0.0, 0.4, n))
    want = np.array(reform.planned_axis(*args))
    assert np.array_equal(loop(*args), want)
    assert np.isfinite(want).all()


def _drive(sim, rng, steps, switches):
    """Step ``sim`` (robots held, offsets depend only on the plans) and force a switch into a
    random other zone at each of the steps in ``switches``; returns per-step offsets with their
    three rates, the reference rates and headings, and the switch steps."""
    offsets, refs, events = [], [], []
    zones_count = len(sim.scenario.zones)
    for k in range(steps):
        if k in switches:
            zone = (sim.active_zone[0] + int(rng.integers(1, zones_count))) % zones_count
            events += sim._switch(np.array([0]), np.array([zone]))
        o = sim.slot_offsets()
        now = reform.planned_offsets(sim.offset_start, sim.offset_target,
                                     sim.time - sim.switch_time, sim.reform_duration,
                                     sim.reform_windows)[1]
        start, target, prior, windows, switched = sim.prior_plan
        before = reform.planned_offsets(start, target, sim.time - switched, prior, windows)[1]
        assert not (np.abs(now).max() > 0 and np.abs(before).max() > 0)  # one plan moves
        rates = [np.zeros_like(o[0]) if r is None else r for r in o[1:]]
        offsets.append(np.stack([o[0], *rates])[:, 0])
        r = sim.reference_state()
        refs.append(np.concatenate([r.rates[0], r.pose[0, :, 2:]], -1))
        sim.time += sim.dt
        sim.steps += 1
    return np.array(offsets), np.array(refs), events


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_planned_offsets_stay_c3_and_in_bounds_when_switches_come_mid_transition(seed):
    """Random switches on the paper's straight path with reform = "planned", the second and
    third arriving while a transition is under way: the offsets and their first two rates move
    by at most (next rate) x dt per step, so position, velocity and acceleration of every
    reference are continuous, also at the switches; the plans never overlap (at most one
    moving at any time); the references keep v_r in [0.2, 1.8] x cruise and the heading within
    40 degrees (the planner's bounds, inside the targets >= 0, <= 2x, 45 degrees)."""
    rng = np.random.default_rng(100 + seed)
    sim = Simulation(load_scenario("paper", control={"reform": "planned"}), 1, "numpy")
    sim.reset(seeds=[seed])
    dt = sim.dt
    first = int(rng.integers(20, 60))
    second = first + int(rng.integers(40, 120))  # 2-6 s in: the first plan still moves
    third = second + int(rng.integers(10, 60))
    o, r, events = _drive(sim, rng, third + 700, {first, second, third})
    assert len(events) == 3 and sim.reform_restarts >= 2  # two came mid-transition
    for q in range(3):  # offsets, velocity, acceleration: steps bounded by the next rate
        step = np.abs(np.diff(o[:, q], axis=0))
        bound = np.maximum(np.abs(o[1:, q + 1]), np.abs(o[:-1, q + 1])) * dt
        assert (step <= 1.05 * bound + 1e-9).all(), q
    assert np.abs(o[-1, 1:]).max() == 0.0  # every plan done: at rest on the final slots
    assert np.array_equal(o[-1, 0], sim.offset_target[0])
    v, heading = r[..., 0], np.degrees(np.abs(r[..., 4]))
    assert v.min() >= 0.2 * 0.5 - 1e-9 and v.max() <= 1.8 * 0.5 + 1e-9
    assert heading.max() <= 40.0 + 0.1


def test_six_robots_dealt_at_random_keep_the_per_switch_targets():
    """six_robots, planned + cbf, robots dealt to random start slots (benchmarks.safety_eval's
    protocol, development seeds): after every switch the old leader never reverses, no robot
    swings beyond 45 degrees of the formation's direction, no reference exceeds twice the
    cruise speed or loops, and no bodies touch."""
    from benchmarks import safety_eval

    scenario = safety_eval.scenario_of("six_robots", "planned", "cbf", "specialist")
    result = safety_eval.run_case(scenario, np.array([20000, 20001]))
    m = safety_eval.summary(result)
    assert m["switches"] == 8 and m["collisions"] == 0 and m["targets_met"]
    assert m["old_leader_min_speed"] >= 0.12  # 0.144 m/s
    assert m["max_swing_deg"] <= 41.0  # 40.5: the plan's 40-degree bound, tracked
    assert m["peak_ref_speed_ratio"] <= 1.81 and m["loops"] == 0
    assert m["min_body_gap"] >= 0.35 and m["barrier_min"] >= 0.85  # 0.91: the filter need not act


PLANS = Path(__file__).parent / "data" / "reform_plans.npz"
LIBM_PLANS = PLANS.with_name("reform_plans_libm.npz")


def arctan2_is_libm():
    """Whether numpy's float64 ``arctan2`` gives libm's bits (``math.atan2``) here, on a probe
    of 20,000 random pairs.  It does not on every CPU (numpy dispatches to vectorised code where
    the CPU has it); the planner's headings and frames, so its plans' last bits and the choices
    that turn on them, follow."""
    y, x = np.random.default_rng(0).normal(size=(2, 20_000))
    return np.array_equal(np.arctan2(y, x), [math.atan2(p, q) for p, q in zip(y, x)])


def recorded_plans(path=PLANS, libm=None):
    """The planner's inputs and outputs recorded before its vectorised rewrite (commit
    7ce8c5c's ``reform.plan``): the switches of six_robots (robots dealt at random, the
    specialist and nearest_capable rules, and LeaderSelectVecEnv under random leaders), paper,
    crowded_10 and crowded_20 (benchmarks.safety_eval), four generated missions with
    reform = "planned", and random switches of 2-7 robots (straight and turning, some from part
    way); regenerated by ``python tests/data/make_reform_plans.py``.  Yields ``(args, want)``
    per recorded call (the rows that call planned together).  Where numpy's ``arctan2`` is
    libm's (``libm``, by default :func:`arctan2_is_libm`), ``want`` is the old planner's plans
    of the same inputs there (``reform_plans_libm.npz``, ``make_reform_plans.py --libm``): the
    recording was made where it is not, and 32 of its 70 calls plan differently here (durations
    up to 58% apart: a last bit can turn a choice)."""
    data = dict(np.load(path))
    if arctan2_is_libm() if libm is None else libm:
        data.update(np.load(LIBM_PLANS))
    for group in sorted({k.split("_")[0] for k in data}):
        f = {k[len(group) + 1:]: data[k] for k in data if k.startswith(group + "_")}
        for call in np.unique(f["call"]):
            rows = np.flatnonzero(f["call"] == call)
            heading, torque, clearance, least = f["scalars"][rows[0]]
            bounds = reform.Bounds(f["v_min"][rows], f["v_max"][rows], heading,
                                   f["max_turn_rate"][rows], torque, clearance, least)
            turn = None if np.isnan(f["turn"][rows]).all() else f["turn"][rows]
            args = (f["start"][rows], f["target"][rows], f["base"][rows], bounds,
                    Plant(*f["nominal"][rows[0]]), f["d"][rows[0]], turn)
            yield args, reform.Plan(*(f[k][rows] for k in reform.Plan._fields))


def assert_same_bits(got, want):
    for name, a, b in zip(reform.Plan._fields, got, want):
        a = np.asarray(a)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert a.tobytes() == b.tobytes(), (name, np.abs(a - b).max())


def test_plans_are_bit_for_bit_those_recorded_before_the_rewrite():
    """docs/safety.md's tables were measured on this planner: every recorded case gives the
    same durations, windows, separations and choices to the last bit, planned afresh and again
    from the memo."""
    cases = list(recorded_plans())
    assert len(cases) >= 60 and sum(len(a[0]) for a, _ in cases) >= 200
    assert {a[0].shape[1] for a, _ in cases} >= {2, 3, 6, 10, 20}
    assert any(a[6] is None for a, _ in cases) and any(
        a[6] is not None and np.abs(a[6]).max() > 0 for a, _ in cases)
    chosen = np.concatenate([w.pattern for _, w in cases])
    kinds = chosen // (len(reform.PATTERNS) + len(reform.BALANCED))
    assert np.unique(kinds).tolist() == [0, 1, 2]  # own durations, synced, staggered
    reform.clear_memo()
    for args, want in cases:
        assert_same_bits(reform.plan(*args), want)
    for args, want in cases:  # now every row from the memo
        assert_same_bits(reform.plan(*args), want)


def test_each_row_is_planned_as_if_alone(monkeypatch):
    """A row's plan does not depend on the others (what makes the memo exact): rows planned one
    at a time, all of a kind in one batch in another order, and through a memo too small to
    keep a batch give the recorded bits."""
    cases = [c for c in recorded_plans() if c[0][0].shape[1] <= 10]
    for args, want in cases[::3]:
        for e in range(len(args[0])):
            one = [a[e:e + 1] for a in args[:3]] + [reform.Bounds(*(
                f[e:e + 1] if np.ndim(f) else f for f in args[3]))] + list(args[4:6])
            one.append(None if args[6] is None else args[6][e:e + 1])
            assert_same_bits(reform._plan(*one), [w[e:e + 1] for w in want])
    sixes = [c for c in cases if c[0][0].shape[1] == 6 and c[0][6] is not None][:12]
    cat = [np.concatenate([a[q] for a, _ in sixes]) for q in (0, 1, 2, 6)]
    bounds = reform.Bounds(*(np.concatenate([a[3][q] for a, _ in sixes]) if q in (0, 1, 3)
                             else sixes[0][0][3][q] for q in range(7)))
    want = [np.concatenate([w[q] for _, w in sixes]) for q in range(4)]
    order = np.random.default_rng(0).permutation(len(cat[0]))
    got = reform._plan(cat[0][order], cat[1][order], cat[2][order], reform.Bounds(*(
        f[order] if np.ndim(f) else f for f in bounds)), sixes[0][0][4], sixes[0][0][5],
        cat[3][order])
    assert_same_bits(got, [w[order] for w in want])
    monkeypatch.setattr(reform, "MEMO_SIZE", 2)  # fewer than some batches hold
    reform.clear_memo()
    for args, want in sixes:
        assert_same_bits(reform.plan(*args), want)
        assert len(reform._memo) <= 2
    reform.clear_memo()


@pytest.mark.parametrize("threads", [1, 3])
def test_compiled_and_numpy_planners_give_the_recorded_bits(monkeypatch, threads):
    """The planner's compiled loops (backends/numba/planner.py: stagger, the choice among
    the candidates, the bisection's speed, turn-rate and torque bounds; rows shared over
    threads) and its numpy form give the recorded plans to the last bit, over plans of every
    tier of the choice (clear, keeping min_clearance only, neither)."""
    kernels = pytest.importorskip("formation_env.backends.numba.planner")
    monkeypatch.setattr(kernels.kernels, "threads", lambda: threads)
    cases = list(recorded_plans())
    tiers = np.zeros(3, dtype=int)
    for args, want in cases:
        b, sep = args[3], want.separation
        tiers += [(sep >= b.clearance).sum(), ((sep < b.clearance) & (sep >= b.min_clearance))
                  .sum(), (sep < b.min_clearance).sum()]
    assert tiers.tolist() == [66, 55, 85]
    for compiled in (kernels, None) if threads == 1 else (kernels,):
        monkeypatch.setattr(reform, "_kernels", compiled)
        for args, want in cases:
            assert_same_bits(reform._plan(*args), want)
    if threads == 3:  # every heading left to numpy's arctan2: the same plans
        monkeypatch.setattr(reform, "HEADING_MARGIN", 10.0)
        for args, want in cases[::4]:
            assert_same_bits(reform._plan(*args), want)
    # the compiled loops' inputs must be finite: otherwise numpy plans (the same rule)
    args, want = cases[0]
    monkeypatch.setattr(reform, "_kernels", kernels)
    assert reform._choose(*[np.full_like(a, np.nan) if k == 0 else a for k, a in enumerate(
        (args[0], args[1], np.zeros((1, len(args[0]), args[0].shape[1], 2, 2)),
         np.ones((1, len(args[0]), args[0].shape[1])), np.ones((1, len(args[0]))),
         args[2]))], args[3], args[5], args[6]) is None


@pytest.mark.parametrize("threads", [1, 3])
def test_compiled_and_numpy_planners_agree_with_each_other(monkeypatch, threads):
    """The compiled loops and the numpy forms give each other's bits on the recorded switches,
    whatever this machine's numpy gives for the recording's ``1.03 ** k`` and ``arctan2``
    (the recorded outputs are one machine's): the plans, and stagger's delays on their own
    (its early exits, skipped pairs and branch and bound leave work undone, not numbers)."""
    kernels = pytest.importorskip("formation_env.backends.numba.planner")
    monkeypatch.setattr(kernels.kernels, "threads", lambda: threads)
    calls = []
    stagger = reform.stagger

    def recorded(*args, **kwargs):
        calls.append((args, kwargs))
        return stagger(*args, **kwargs)

    monkeypatch.setattr(reform, "stagger", recorded)
    cases = list(recorded_plans())[::2]
    for args, _ in cases:
        monkeypatch.setattr(reform, "_kernels", kernels)
        compiled = reform._plan(*args)
        monkeypatch.setattr(reform, "_kernels", None)
        assert_same_bits(compiled, reform._plan(*args))
    assert len(calls) == 2 * len(cases)
    delays = 0
    for args, kwargs in calls[::2]:
        monkeypatch.setattr(reform, "_kernels", kernels)
        a = stagger(*args, **kwargs)
        monkeypatch.setattr(reform, "_kernels", None)
        b = stagger(*args, **kwargs)
        assert a.tobytes() == b.tobytes()
        delays += int((a > 0).sum())
    assert delays > 100  # staggered robots: the delays are not all zero
