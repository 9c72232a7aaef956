"""The adaptation module and its student policy (formation_env.learned), and the shipped model."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from formation_env.core import control, privileged, spec
from formation_env.envs.batched import BatchedFormationEnv
from formation_env.learned import AdaptationModule, AdaptivePolicy, History, load_adaptive_policy
from formation_env.learned.adaptation import OUTPUTS, STEP_FEATURES
from formation_env.policies import make_policy, tuned_parameters
from formation_env.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "training" / "models" / "adaptation"
SCENARIO = "paper_disturbed"


@pytest.fixture(scope="module")
def sc():
    return load_scenario(SCENARIO)


def _obs_with_velocity(sc, vel):
    """Observations ``(B, N, obs_dim)`` that are zero but for ``(v, omega) = vel``."""
    size = spec.ObservationLayout(sc.num_robots, len(sc.tasks)).size
    obs = np.zeros(vel.shape[:-1] + (size,))
    obs[..., spec.VELOCITY] = vel
    return obs


def test_history_recovers_payload_and_lumped_torque_of_a_synthetic_plant(sc):
    """On a plant with payload p and a constant lumped wheel torque L, integrated exactly over
    each step, the window's raw observer estimate is p * needed + L, so least squares over the
    window gives back p and L."""
    n = sc.model.plant()
    payload, lumped = 0.37, np.array([0.061, -0.023])  # [N m] friction - disturbance
    hist = History(sc, 40)
    rng = np.random.default_rng(0)
    vel = np.zeros((1, 1, 2))
    applied = None
    for _ in range(60):
        hist.update(_obs_with_velocity(sc, vel), applied)
        a = rng.uniform(-0.3, 0.3, (1, 1, 2))
        tau = a * sc.model.torque_limit
        # (1 + p) tau_nominal(acc) = tau - L  ->  acc = tau_nominal^-1((tau - L) / (1 + p))
        f = (tau - lumped) / (1 + payload)
        u_v = (f[..., 0] + f[..., 1]) / (n.wheel_radius * n.mbar_v)
        u_w = (f[..., 0] - f[..., 1]) * n.half_axle / (n.wheel_radius * n.mbar_w)
        check = control.feedback_linearizing_torque(u_v, u_w, vel[..., 1], n)
        np.testing.assert_allclose(check * (1 + payload) + lumped, tau, atol=1e-12)
        vel = vel + sc.dt * np.stack([u_v, u_w], -1)
        applied = a
    window = hist.update(_obs_with_velocity(sc, vel), applied)[0, 0]
    assert window.shape == (40, len(STEP_FEATURES))
    col = {k: i for i, k in enumerate(STEP_FEATURES)}
    assert np.all(window[:, col["valid"]] == 1.0)
    for w, side in enumerate(("right", "left")):
        A = np.stack([window[:, col[f"needed_{side}"]], np.ones(40)], -1)
        (p_hat, l_hat), *_ = np.linalg.lstsq(A, window[:, col[f"raw_{side}"]], rcond=None)
        assert p_hat == pytest.approx(payload, abs=1e-9)
        assert l_hat == pytest.approx(lumped[w], abs=1e-9)


def test_history_starts_empty_and_resets_per_env(sc):
    hist = History(sc, 5)
    obs = _obs_with_velocity(sc, np.ones((2, 3, 2)))
    w = hist.update(obs, None)
    assert w.shape == (2, 3, 5, len(STEP_FEATURES))
    assert np.all(w[..., -1, :4] == 0.0) and np.all(w[..., -1, -1] == 0.0)  # no previous step
    w = hist.update(obs * 1.1, np.full((2, 3, 2), 0.1))
    assert np.all(w[..., -1, -1] == 1.0)
    hist.reset_envs([1])
    w = hist.update(obs, np.full((2, 3, 2), 0.1))
    assert np.all(w[1, ..., -1, -1] == 0.0) and np.all(w[0, ..., -1, -1] == 1.0)
    with pytest.raises(ValueError, match="length"):
        History(sc, 0)


def test_observer_without_module_is_the_disturbance_observer_on_reference_gains(sc):
    """AdaptivePolicy without a module = DisturbanceObserverPolicy(alpha = 1) on the tuned
    reference gains, step by step on the same trajectory."""
    params = {**tuned_parameters(sc)["reference"], "alpha": 1.0}
    dob = make_policy("observer", sc, parameters=params)
    ours = AdaptivePolicy(sc)
    env = BatchedFormationEnv(sc, 2)
    obs, _ = env.reset(seed=5)
    dob.reset(2)
    ours.reset(2)
    for _ in range(60):
        a, b = ours.act(obs), dob.act(obs)
        np.testing.assert_allclose(a, b, atol=2e-6)
        obs, *_ = env.step(a)


def _module(length, hidden=8, seed=0):
    rng = np.random.default_rng(seed)
    size = length * len(STEP_FEATURES)
    return dict(x_mean=np.zeros(size), x_std=np.ones(size), W0=rng.normal(0, 0.1, (size, hidden)),
                b0=np.zeros(hidden), W1=rng.normal(0, 0.1, (hidden, 3)), b1=np.zeros(3),
                y_mean=np.zeros(3), y_std=np.ones(3))


def test_module_shapes_and_its_zero_correction_is_the_observer():
    m = AdaptationModule(_module(4), 4)
    window = np.random.default_rng(1).normal(size=(2, 3, 4, len(STEP_FEATURES)))
    assert m.predict(window).shape == (2, 3, len(OUTPUTS))
    w = _module(4)
    w["W1"][:] = 0.0
    out = AdaptationModule(w, 4).predict(window)
    np.testing.assert_array_equal(out[..., 1:], window[..., -1, 0:2])  # lumped = newest raw
    np.testing.assert_array_equal(out[..., 0], 0.0)


@pytest.mark.parametrize("change, match", [
    (lambda w: w.pop("x_std"), "x_std"),
    (lambda w: w.update(W0=np.zeros((3, 8))), "W0"),
    (lambda w: w.update(W1=np.zeros((8, 2)), b1=np.zeros(2)), "outputs"),
    (lambda w: w.update(b0=np.full(8, np.nan)), "finite"),
])
def test_module_refuses_bad_weights(change, match):
    w = _module(4)
    change(w)
    with pytest.raises(ValueError, match=match):
        AdaptationModule(w, 4)


def test_shipped_model_loads_acts_and_is_deterministic(sc):
    def run():
        pol = load_adaptive_policy(MODEL, sc)
        env = BatchedFormationEnv(sc, 3)
        obs, _ = env.reset(seed=7)
        pol.reset(3)
        out = []
        for _ in range(40):
            a = pol.act(obs)
            out.append(a)
            obs, *_ = env.step(a)
        return np.stack(out)

    a, b = run(), run()
    assert a.shape == (40, 3, sc.num_robots, 2) and a.dtype == np.float32
    assert np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
    np.testing.assert_array_equal(a, b)
    pol = load_adaptive_policy(MODEL)  # the config's scenario
    size = spec.ObservationLayout(sc.num_robots, len(sc.tasks)).size
    act = pol({f"robot_{i}": np.zeros(size) for i in range(sc.num_robots)})
    assert set(act) == {"robot_0", "robot_1", "robot_2"}


def test_shipped_model_estimates_the_lumped_torque_better_than_the_observer(sc):
    """On training-seed episodes, over the settled steps (``reward.steady_after`` s after the
    start and every switch: where the score counts), the module's estimate of friction -
    disturbance at the current step is closer to the true one (env.privileged()) than the
    observer's newest raw estimate, and its payload estimate closer than the nominal 0."""
    pol = load_adaptive_policy(MODEL, sc)
    env = BatchedFormationEnv(sc, 4)
    obs, _ = env.reset(seed=123)
    pol.reset(4)
    since, zone = np.zeros(4), None
    err_module, err_raw, err_p, err_p0 = [], [], [], []
    for _ in range(env.max_cycles):
        info = env.privileged()
        a = pol.act(obs)
        settled = since >= sc.reward.steady_after
        true = info["friction_torque"] - info["disturbance_torque"]
        err_module.append((pol.last_estimate[..., 1:] - true)[settled])
        err_raw.append((pol.history.window[..., -1, 0:2] - true)[settled])
        err_p.append((pol.last_estimate[..., 0] - info["payload"])[settled])
        err_p0.append(info["payload"][settled])
        obs, _, _, _, step = env.step(a)
        z = np.asarray(step["active_zone"])
        since = np.where(z != zone, 0.0, since + sc.dt) if zone is not None else since + sc.dt
        zone = z
    rms = lambda e: float(np.sqrt(np.mean(np.square(np.concatenate(e)))))  # noqa: E731
    assert sum(len(e) for e in err_p) > 200  # robot-steps in the settled window
    assert rms(err_module) < 0.5 * rms(err_raw)
    assert rms(err_p) < 0.5 * rms(err_p0)


def test_loader_refuses_a_bad_directory(tmp_path):
    with pytest.raises(ValueError, match="missing"):
        load_adaptive_policy(tmp_path)
    bad = tmp_path / "m"
    shutil.copytree(MODEL, bad)
    cfg = json.loads((bad / "config.json").read_text())
    (bad / "config.json").write_text(json.dumps({**cfg, "kind": "residual"}))
    with pytest.raises(ValueError, match="kind"):
        load_adaptive_policy(bad)
    (bad / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="JSON"):
        load_adaptive_policy(bad)


def test_privileged_features_width_matches_the_asymmetric_critic():
    from training import train_asymmetric

    torch = pytest.importorskip("torch")
    from gymnasium import spaces

    F = len(privileged.FEATURES)
    space = spaces.Box(-np.inf, np.inf, (10 + F,), dtype=np.float32)
    cls = train_asymmetric.masked_policy(F)
    pol = cls(space, spaces.Box(-1, 1, (2,), dtype=np.float32), lambda _: 3e-4,
              net_arch=dict(pi=[16], vf=[16]))
    x = torch.randn(5, 10 + F)
    y = x.clone()
    y[:, 10:] = torch.randn(5, F) * 10
    with torch.no_grad():
        a_x = pol.get_distribution(x).distribution.mean
        a_y = pol.get_distribution(y).distribution.mean
        v_x, v_y = pol.predict_values(x), pol.predict_values(y)
    assert torch.equal(a_x, a_y)  # the actor never sees the privileged columns
    assert torch.all(a_x == 0)  # zero-initialised action layer: the residual starts at 0
    assert not torch.allclose(v_x, v_y)  # the critic does


def test_loader_gains_replace_the_configs(sc):
    soft = {k: v for k, v in tuned_parameters(sc)["observer"].items()
            if k in ("k", "K", "repulsion_gain")}
    stiff, other = load_adaptive_policy(MODEL, sc), load_adaptive_policy(MODEL, sc, soft)
    assert stiff.gains == json.loads((MODEL / "config.json").read_text())["gains"]
    assert other.gains == soft
    np.testing.assert_allclose(other.scenario.control.gains.K, soft["K"])
