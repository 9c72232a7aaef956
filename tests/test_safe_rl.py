"""The safe-RL interface: a per-agent ``cost`` in every env's infos (the barrier violation),
and the filter's per-step feasibility and infeasible-step count (docs/safety.md)."""

import numpy as np
import pytest

import formation_env
from formation_env.core import safety
from formation_env.wrappers import SafetyFilterWrapper

# robots 0 and 1 side by side 1.2 m apart (bodies 0.1 m apart, inside D_s = 1.35 m), at rest and
# heading along x; robot 2 far away.  Q = P - (d - l) h keeps their 1.2 m.
POSES = np.array([[0.0, 0.0, 0.0], [0.0, 1.2, 0.0], [-20.0, 0.0, 0.0]])
# h = -sqrt(2 (alpha_i + alpha_j) (D_s - r)) + rdot = -sqrt(8 * 0.15) at rest
H_CLOSE = -np.sqrt(2.0 * 4.0 * 0.15)


def test_violation_cost_by_hand():
    model = formation_env.load_scenario("paper").model
    barrier = safety.barrier_from_model(model)
    state = np.zeros((2, 3, 5))
    state[:, :, :3] = POSES
    state[1, 1, 1] = 5.0  # env 1: robot 1 far from both others
    cost = safety.violation_cost(state, model.d, barrier)
    np.testing.assert_allclose(cost, [[-H_CLOSE, -H_CLOSE, 0.0], [0.0, 0.0, 0.0]], atol=1e-12)
    assert abs(-H_CLOSE - 1.0954451150103321) < 1e-12
    # receding at 1 m/s: h = -1.0954 + 1 < 0 still; at 2 m/s the pair is safe again
    state[0, 1, 3:] = [0.0, 0.0]
    moving = state[:1].copy()
    moving[0, 1, 2] = np.pi / 2  # robot 1 heading +y, away from robot 0
    back = model.d - barrier.lookahead  # Q = P - back h: robot 0's Q is at (-back, 0)
    moving[0, 1, :2] = [-back, 1.2 + back]  # robot 1's Q stays 1.2 m from it, at (-back, 1.2)
    moving[0, 1, 3] = 1.0
    np.testing.assert_allclose(safety.violation_cost(moving, model.d, barrier)[0, :2],
                               -H_CLOSE - 1.0, atol=1e-9)
    moving[0, 1, 3] = 2.0
    np.testing.assert_allclose(safety.violation_cost(moving, model.d, barrier), 0.0, atol=0)
    assert safety.violation_cost(np.zeros((4, 1, 5)), model.d, barrier).shape == (4, 1)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_cost_and_feasibility_in_the_infos(backend):
    """paper_disturbed (2 N m): at rest side by side 1.2 m apart, the pair needs 1.31 m/s^2 of
    sideways acceleration of Q to leave the barrier's complement at the rate gamma h^3 asks,
    and the torque limit gives at most 0.8 m/s^2 sideways: the pair's QPs are infeasible on
    the first step, the far robot's is not."""
    pytest.importorskip("numba") if backend == "numba" else None
    zero = {f"robot_{i}": np.zeros(2) for i in range(3)}
    plain = formation_env.parallel_env("paper_disturbed", backend=backend, safety_cost=True)
    env = SafetyFilterWrapper(formation_env.parallel_env("paper_disturbed", backend=backend,
                                                         safety_cost=True))
    for e in (plain, env):
        _, infos = e.reset(seed=3, options={"poses": POSES})
        np.testing.assert_allclose([infos[a]["cost"] for a in zero],
                                   [-H_CLOSE, -H_CLOSE, 0.0], atol=1e-12)
    last = -H_CLOSE
    for k in range(4):
        _, _, _, _, infos = env.step(zero)
        # infeasible at rest; once the fallback has them moving apart (rdot > 0) it is not
        assert [infos[a]["filter_feasible"] for a in zero] == [k > 0, k > 0, True]
        assert [infos[a]["filter_infeasible_steps"] for a in zero] == [1, 1, 0]
        cost = safety.violation_cost(env.unwrapped.sim.state[0], env.unwrapped.sim.d,
                                     env.unwrapped.sim.barrier)
        assert [infos[a]["cost"] for a in zero] == cost.tolist()
        assert 0.9 < cost[0] < last - 0.008  # pushed apart, back into the set ~0.01 a step
        assert cost[2] == 0.0
        last = cost[0]
        _, _, _, _, plain_infos = plain.step(zero)
        assert plain_infos["robot_0"]["cost"] > cost[0]  # unfiltered: nothing pushes apart
        assert "filter_feasible" not in plain_infos["robot_0"]
    env.reset(seed=3, options={"poses": POSES})
    _, _, _, _, infos = env.step(zero)
    assert infos["robot_0"]["filter_infeasible_steps"] == 1  # a reset counts anew
    numeric = formation_env.parallel_env("paper_disturbed", backend=backend, info_mode="numeric",
                                       safety_cost=True)
    _, infos = numeric.reset(seed=3, options={"poses": POSES})
    assert isinstance(infos["robot_0"]["cost"], float)


@pytest.mark.parametrize("backend", ["numpy", "numba"])
def test_batched_cost_equals_the_parallel_envs(backend):
    """The batched env's ``cost (B, N)`` (the fused numba step included) is each parallel env's,
    bit for bit, under random actions; the wrapper adds ``filter_feasible`` and counts."""
    pytest.importorskip("numba") if backend == "numba" else None
    B, steps = 3, 40
    rng = np.random.default_rng(5)
    actions = rng.uniform(-1, 1, (steps, B, 3, 2))
    plain = formation_env.BatchedFormationEnv("paper_disturbed", B, backend=backend)
    assert "cost" not in plain.reset(seed=0)[1]  # asked for only (it costs a pass over pairs)
    batched = formation_env.BatchedFormationEnv("paper_disturbed", B, backend=backend,
                                                safety_cost=True)
    _, infos = batched.reset(seed=10, options={"poses": POSES})
    np.testing.assert_allclose(infos["cost"], [[-H_CLOSE, -H_CLOSE, 0.0]] * B, atol=1e-12)
    singles = [formation_env.parallel_env("paper_disturbed", backend=backend, safety_cost=True)
               for _ in range(B)]
    for b, e in enumerate(singles):
        e.reset(seed=10 + b, options={"poses": POSES})
    seen = 0.0
    for a in actions:
        _, _, _, _, infos = batched.step(a)
        for b, e in enumerate(singles):
            out = e.step({f"robot_{i}": a[b, i] for i in range(3)})[4]
            assert infos["cost"][b].tolist() == [out[f"robot_{i}"]["cost"] for i in range(3)]
        seen += infos["cost"].sum()
    assert seen > 0.0

    env = SafetyFilterWrapper(formation_env.BatchedFormationEnv("paper_disturbed", B,
                                                                backend=backend,
                                                                safety_cost=True))
    env.reset(seed=10, options={"poses": POSES})
    count = np.zeros((B, 3), int)
    for a in np.zeros((3, B, 3, 2)):
        _, _, term, trunc, infos = env.step(a)
        count += ~infos["filter_feasible"]
        np.testing.assert_array_equal(infos["filter_feasible"], ~infos["safety_infeasible"])
        np.testing.assert_array_equal(infos["filter_infeasible_steps"], count)
        sim = env.unwrapped.sim
        assert infos["cost"].tolist() == safety.violation_cost(sim.state, sim.d,
                                                               sim.barrier).tolist()
    np.testing.assert_array_equal(count, [[1, 1, 0]] * B)
