"""An adaptation module (RMA, Kumar et al. 2021) and the student policy that uses it.

The privileged oracle (:class:`formation_env.policies.oracle.OraclePolicy`) adds to the paper's
controller what the episode hides: the true payload in the feedback linearisation (19) and the
wheel torque ``L = friction - disturbance`` the plant adds.  A robot cannot read those; it can
read its own speeds and the torques it applied.  Per wheel, the reduced model (eqs 14-16) gives
over the step from ``k - 1`` to ``k``

``(1 + payload) n_k = tau_{k-1} - L``,   ``n_k = tau_nominal((v_k - v_{k-1}) / dt)`` (eq 19),

so ``raw_k = tau_{k-1} - n_k = payload n_k + L`` is what a first-order disturbance observer
feeds forward (:class:`formation_env.policies.DisturbanceObserverPolicy` with ``alpha = 1``).
It lags ``L`` by a step and mixes in the payload's share of the *previous* command.

:class:`History` keeps, per robot, the last ``H`` steps of :data:`STEP_FEATURES` (its own data
only).  :class:`AdaptationModule` maps that window to ``(payload, L_right, L_left)`` at the
current step: a small MLP, trained by supervised regression on rollouts against the env's
privileged information (phase 2 of RMA with the oracle's quantities as the teacher;
``training/train_adaptation.py``).  Its ``L`` output is a correction of the newest ``raw``
(the observer's estimate), so an untrained correction is the observer.  :class:`AdaptivePolicy`
is the oracle's controller fed with those estimates: deployable, it reads no privileged array.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from formation_env.core import control, spec
from formation_env.core.robot import Plant, smooth_sign, wheel_speeds
from formation_env.core.simulation import controller_from_observation
from formation_env.policies.reference import act_on_agents
from formation_env.scenario import load_scenario

# per step, per robot: the observer's raw estimate, the nominal torque for the observed
# acceleration, the wheel ground speeds and their smoothed signs (right, left each), and 1 if
# the step has a previous one in this episode
STEP_FEATURES = ("raw_right", "raw_left", "needed_right", "needed_left", "speed_right",
                 "speed_left", "sign_right", "sign_left", "valid")
OUTPUTS = ("payload", "lumped_right", "lumped_left")  # lumped = friction - disturbance [N m]
FORMAT = 1  # of the model directory (config.json + weights.npz)


class History:
    """The last ``length`` steps of :data:`STEP_FEATURES` per robot, ``(B, N, length, F)``,
    newest last; zeros (``valid`` 0) before an episode's first step.  ``update(obs, applied)``
    takes the observations ``(B, N, obs_dim)`` of a step and the normalised actions applied
    *before* it (None at an episode's start)."""

    def __init__(self, scenario, length: int):
        if int(length) < 1:
            raise ValueError(f"length: expected a window of >= 1 steps, got {length!r}")
        self.scenario = load_scenario(scenario)
        self.length = int(length)
        self.window = self._vel = self._seen = None

    def reset(self):
        """Forget everything (sized again on the next update)."""
        self.window = self._vel = self._seen = None

    def reset_envs(self, ids):
        """Environments ``ids`` start a new episode."""
        if self.window is not None:
            self.window[np.asarray(ids)] = 0.0
            self._seen[np.asarray(ids)] = False

    def update(self, obs, applied):
        """Append the step's features; returns the window ``(B, N, length, F)``."""
        sc = self.scenario
        obs = np.asarray(obs, dtype=np.float64)
        lead = obs.shape[:-1]
        if self.window is None or self.window.shape[:-2] != lead:
            self.window = np.zeros(lead + (self.length, len(STEP_FEATURES)))
            self._vel = np.zeros(lead + (2,))
            self._seen = np.zeros(lead, dtype=bool)
        n = sc.model.plant()
        vel = obs[..., spec.VELOCITY]
        valid = self._seen & (applied is not None)  # a previous step of this episode exists
        acc = (vel - self._vel) / sc.dt
        needed = control.feedback_linearizing_torque(acc[..., 0], acc[..., 1], self._vel[..., 1],
                                                     n)
        tau = (np.zeros(lead + (2,)) if applied is None
               else np.clip(np.asarray(applied, dtype=float), -1, 1) * sc.model.torque_limit)
        raw = np.where(valid[..., None], tau - needed, 0.0)
        needed = np.where(valid[..., None], needed, 0.0)
        speeds = np.stack(wheel_speeds(vel[..., 0], vel[..., 1], float(n.half_axle)), -1)
        row = np.concatenate([raw, needed, speeds, smooth_sign(speeds),
                              valid[..., None].astype(float)], -1)
        self.window = np.concatenate([self.window[..., 1:, :], row[..., None, :]], -2)
        self._vel = vel.copy()
        self._seen[...] = True
        return self.window


class AdaptationModule:
    """The MLP of the module docstring: ``predict(window (..., H, F)) -> (..., 3)`` =
    ``(payload, lumped_right, lumped_left)``, numpy only.

    ``weights``: ``{"x_mean", "x_std"}`` (``(H * F,)``), ``W0, b0, W1, b1, ...`` (tanh hidden
    layers, linear last), ``y_mean``, ``y_std`` (``(3,)``).  The lumped outputs are
    ``raw_newest + y_mean + y_std * out``: a correction of the observer's estimate."""

    def __init__(self, weights: Mapping, length: int):
        self.length = int(length)
        size = self.length * len(STEP_FEATURES)
        w = {k: np.asarray(v, dtype=np.float64) for k, v in weights.items()}
        for k in ("x_mean", "x_std", "y_mean", "y_std"):
            if k not in w:
                raise ValueError(f"weights: missing {k!r}")
        if w["x_mean"].shape != (size,) or w["x_std"].shape != (size,):
            raise ValueError(f"weights: x_mean and x_std must have shape ({size},) for a window "
                             f"of {self.length} steps, got {w['x_mean'].shape}")
        self.layers = []
        fan_in = size
        while f"W{len(self.layers)}" in w:
            k = len(self.layers)
            W, b = w[f"W{k}"], w.get(f"b{k}")
            if b is None or W.ndim != 2 or W.shape[0] != fan_in or b.shape != (W.shape[1],):
                raise ValueError(f"weights: W{k}/b{k} must be ({fan_in}, m) and (m,), got "
                                 f"{W.shape} and {None if b is None else b.shape}")
            self.layers.append((W, b))
            fan_in = W.shape[1]
        if not self.layers or fan_in != len(OUTPUTS):
            raise ValueError(f"weights: expected layers W0, b0, ... ending in {len(OUTPUTS)} "
                             f"outputs, got {fan_in}")
        self.x_mean, self.x_std = w["x_mean"], np.maximum(w["x_std"], 1e-9)
        self.y_mean, self.y_std = w["y_mean"], w["y_std"]
        if not all(np.all(np.isfinite(a)) for a in w.values()):
            raise ValueError("weights: every array must be finite")

    def predict(self, window) -> np.ndarray:
        window = np.asarray(window, dtype=np.float64)
        if window.shape[-2:] != (self.length, len(STEP_FEATURES)):
            raise ValueError(f"window: expected (..., {self.length}, {len(STEP_FEATURES)}), got "
                             f"{window.shape}")
        x = (window.reshape(window.shape[:-2] + (-1,)) - self.x_mean) / self.x_std
        for W, b in self.layers[:-1]:
            x = np.tanh(x @ W + b)
        W, b = self.layers[-1]
        y = self.y_mean + self.y_std * (x @ W + b)
        raw = window[..., -1, 0:2]
        return np.concatenate([y[..., :1], raw + y[..., 1:]], -1)


class AdaptivePolicy:
    """The oracle's controller fed with estimates (module docstring): deployable.

    ``module`` None gives the observer (payload 0, lumped torque = the newest ``raw``), which is
    :class:`formation_env.policies.DisturbanceObserverPolicy` with ``alpha = 1`` on these gains.
    ``gains``: ``k``, ``K``, ``repulsion_gain`` (None: the scenario's tuned reference gains).
    ``act(obs (B, N, obs_dim)) -> (B, N, 2)``; ``reset``/``reset_envs`` as the classical
    policies.  ``last_estimate`` holds the latest ``(B, N, 3)`` estimate."""

    def __init__(self, env, module: AdaptationModule | None = None, gains: Mapping | None = None,
                 length: int | None = None):
        from formation_env.policies.reference import scenario_of, tuned_parameters

        scenario = scenario_of(env)
        if gains is None:
            gains = {k: v for k, v in tuned_parameters(scenario).get("reference", {}).items()
                     if k in ("k", "K", "repulsion_gain")}
        self.gains = dict(gains)
        self.scenario = load_scenario(scenario, control=self.gains) if gains else scenario
        self.module = module
        if length is None:
            length = module.length if module is not None else 1
        if module is not None and module.length != length:
            raise ValueError(f"length: the module reads {module.length} steps, got {length}")
        self.history = History(self.scenario, length)
        self._applied = None
        self.last_estimate = None

    def reset(self, num_envs=None):
        self.history.reset()
        self._applied = None

    def reset_envs(self, ids):
        self.history.reset_envs(ids)
        if self._applied is not None:
            self._applied[np.asarray(ids)] = 0.0

    def estimate(self, window) -> np.ndarray:
        """``(payload, lumped_right, lumped_left)`` ``(..., 3)`` from a window."""
        if self.module is None:
            return np.concatenate([np.zeros(window.shape[:-2] + (1,)), window[..., -1, 0:2]], -1)
        return self.module.predict(window)

    def torques(self, obs, est) -> np.ndarray:
        """Wheel torques [N m]: the controller on the estimated plant plus the lumped torque."""
        sc = self.scenario
        n = sc.model.plant()
        scale = 1.0 + est[..., 0]
        plant = Plant(n.mbar_v * scale, n.mbar_w * scale, n.coriolis, n.wheel_radius,
                      n.half_axle, n.d)
        torque = controller_from_observation(obs, sc.num_robots, len(sc.tasks), sc.control.gains,
                                             plant)
        return torque + est[..., 1:3]

    def act(self, obs) -> np.ndarray:
        sc = self.scenario
        obs = np.asarray(obs, dtype=np.float64)
        size = spec.ObservationLayout(sc.num_robots, len(sc.tasks)).size
        if obs.ndim < 2 or obs.shape[-1] != size:
            raise ValueError(f"obs: expected observations (..., N, {size}), got {obs.shape}")
        if self._applied is not None and self._applied.shape[:-1] != obs.shape[:-1]:
            self.reset()
        window = self.history.update(obs, self._applied)
        est = self.estimate(window)
        self.last_estimate = est
        action = np.clip(self.torques(obs, est) / sc.model.torque_limit, -1.0, 1.0)
        self._applied = action.copy()
        return action.astype(np.float32)

    def __call__(self, observations):
        return act_on_agents(self.act, observations, batched=True)


def load_adaptive_policy(directory, env=None, gains: Mapping | None = None) -> AdaptivePolicy:
    """The :class:`AdaptivePolicy` of a model directory (``config.json`` + ``weights.npz``,
    written by ``training/train_adaptation.py``); ``env`` (or a scenario) defaults to the
    config's scenario; ``gains`` (``k``, ``K``, ``repulsion_gain``) replace the config's (the
    tuned reference gains the module was trained under), e.g. the softer tuned-observer gains,
    which stay stable where those saturate (docs/learning.md).  Reads arrays only
    (``allow_pickle=False``)."""
    directory = Path(directory)
    cfg_path, w_path = directory / "config.json", directory / "weights.npz"
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise ValueError(f"{p}: missing (a model directory holds config.json and "
                             f"weights.npz)")
    try:
        cfg = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{cfg_path}: not valid JSON: {e}") from e
    if cfg.get("kind") != "adaptation" or cfg.get("format") != FORMAT:
        raise ValueError(f"{cfg_path}: expected kind 'adaptation', format {FORMAT}, got "
                         f"{cfg.get('kind')!r}, {cfg.get('format')!r}")
    if list(cfg.get("step_features", [])) != list(STEP_FEATURES):
        raise ValueError(f"{cfg_path}: step_features: expected {list(STEP_FEATURES)}")
    with np.load(w_path, allow_pickle=False) as data:
        weights = {k: data[k] for k in data.files}
    module = AdaptationModule(weights, int(cfg["length"]))
    return AdaptivePolicy(env if env is not None else cfg["scenario"], module,
                          cfg["gains"] if gains is None else gains)
