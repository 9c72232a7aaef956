"""Policies that act from observations alone.

Classical controllers, all batched (``act`` maps ``(..., obs_dim)`` to ``(..., 2)``):

* :class:`ReferencePolicy`, the paper's controller (memoryless);
* :class:`DisturbanceObserverPolicy`, the reference plus a disturbance observer's estimate of
  the unmodelled wheel torque (friction, payload, disturbance torques), fed forward;
* :class:`IntegralPolicy`, the reference plus integral action on the dynamic loop's velocity
  error, with anti-windup (clamped integrator, integration stopped while the torque saturates).

The two robust variants keep state per robot: ``reset(num_envs)`` sizes it for observations
``(num_envs, N, obs_dim)``, ``reset_envs(ids)`` clears the environments that start a new
episode.  ``CLASSICAL`` names them for the evaluation and tuning scripts.

:class:`ReferencePolicy` is the paper's controller (backstepping (21-22) into feedback
linearisation (19), with the repulsive potentials (28-35), as corrected in ``model-notes.md``),
run on each agent's observation with the scenario's gains and *nominal* plant.  Its torques,
normalised by ``torque_limit`` and clipped to [-1, 1], reproduce the simulation's built-in
controller (``Simulation.reference_torques``) up to the float32 rounding of the observations.
With ``control.safety = "cbf"`` the torques then pass the barrier filter
(:mod:`formation_env.core.safety`), which reads every robot's state from the env the policy was
built from: that policy needs the env, not just a scenario.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from formation_env.core import control, spec
from formation_env.core.control import controller_from_observation
from formation_env.scenario import Scenario, load_scenario


def scenario_of(source) -> Scenario:
    """The scenario behind an env (any wrapper with ``.unwrapped``), a ``Simulation``, a
    ``Scenario`` or a scenario name/path."""
    if isinstance(source, Scenario):
        return source
    if isinstance(source, (str, Path)):
        return load_scenario(source)
    base = getattr(source, "unwrapped", source)
    scenario = getattr(base, "scenario", None)
    if scenario is None:
        scenario = getattr(getattr(base, "sim", None), "scenario", None)
    if not isinstance(scenario, Scenario):
        raise ValueError(f"env: expected a formation env, a Simulation, a Scenario or a scenario "
                         f"name, got {type(source).__name__}")
    return scenario


def barrier_filtered(source, torque):
    """``control.safety = "cbf"``: wheel torques ``(..., 2)`` [N m] of every robot of the env
    ``source`` (any wrapper with ``.unwrapped``, a VecEnv with ``.sim``, or a ``Simulation``)
    through the barrier filter (:meth:`formation_env.Simulation.safety_filter`), which reads
    every robot's current state; the same shape back.  ReferencePolicy and the residual
    wrappers filter with this one function, so a zero residual reproduces the policy."""
    base = getattr(source, "unwrapped", source)
    sim = getattr(base, "sim", base)
    state = getattr(sim, "state", None)
    if state is None or np.size(torque) != state[..., :2].size:
        raise ValueError("obs: with control.safety = 'cbf' the policy filters with every "
                         "robot's state; build it from the env (ReferencePolicy(env)) and "
                         "pass the observations of all its robots")
    return sim.safety_filter(torque.reshape(state.shape[:-1] + (2,))).torque.reshape(
        torque.shape)


def act_on_agents(act, observations, batched: bool = False):
    """A policy's ``__call__``: ``act`` on a dict of agent observations (one environment,
    answered as a dict of actions; ``batched``: ``act`` takes a batch axis, the env's state being
    sized ``(1, N)``) or on an array as it is."""
    if not isinstance(observations, Mapping):
        return act(observations)
    names = list(observations)
    if not names:
        return {}
    stacked = np.stack([observations[a] for a in names])
    actions = act(stacked[None])[0] if batched else act(stacked)
    return dict(zip(names, actions, strict=True))


class ReferencePolicy:
    """The paper's controller as a policy: observations -> normalised wheel torques.

    ``policy(obs_dict)`` maps ``{agent: observation}`` to ``{agent: action}`` (float32, shape
    ``(2,)``); ``policy.act(obs)`` maps an array ``(..., obs_dim)`` (e.g. a vector env's
    ``(num_envs, obs_dim)`` or ``(B, N, obs_dim)``) to actions ``(..., 2)``.

    Built from an env it follows that env's current scenario (``reset`` may override it), so one
    policy object serves a whole run.  ``backend="numba"`` (or ``"auto"``) runs the compiled
    twin, ``kernels.reference_actions``: the same actions bit for bit, without numpy's per-call
    overhead (what the batched leader env uses).
    """

    def __init__(self, env, backend="numpy"):
        from formation_env.core.simulation import choose_backend

        self._source = env
        self._cached = None  # (scenario, parameters) of the last scenario seen
        self.parameters()  # fail early on a wrong argument
        # "numba": the compiled twin (kernels.reference_actions), the same numbers bit for bit
        self.backend = choose_backend(backend)

    def parameters(self):
        """``(controller parameters, observation size, torque_limit)`` of the current scenario."""
        scenario = scenario_of(self._source)
        if self._cached is None or self._cached[0] is not scenario:
            num_tasks = len(scenario.tasks)
            params = dict(num_robots=scenario.num_robots, num_tasks=num_tasks,
                          gains=scenario.control.gains, nominal=scenario.model.plant())
            size = spec.ObservationLayout(scenario.num_robots, num_tasks).size
            self._cached = (scenario, params, size, scenario.model.torque_limit)
        return self._cached[1:]

    def act(self, obs) -> np.ndarray:
        """Normalised actions ``(..., 2)`` float32 for observations ``(..., obs_dim)``."""
        params, size, torque_limit = self.parameters()
        obs = np.asarray(obs)
        if obs.ndim == 0 or obs.shape[-1] != size:
            raise ValueError(f"obs: expected observations of length {size} in the last axis, "
                             f"got shape {obs.shape}")
        if self.backend == "numba" and self._cached[0].control.safety != "cbf":
            from formation_env.backends.numba import step as kernels

            p, g = params["nominal"], params["gains"]
            flat = np.ascontiguousarray(obs.reshape(-1, size))
            return kernels.reference_actions(
                flat, params["num_robots"], params["num_tasks"], *map(float, g.k),
                *map(float, g.K), float(g.repulsion_gain), float(g.repulsion_range),
                float(p.mbar_v), float(p.mbar_w), float(p.coriolis), float(p.wheel_radius),
                float(p.half_axle), float(p.d), float(torque_limit)).reshape(obs.shape[:-1] + (2,))
        torque = controller_from_observation(obs, **params)
        if self._cached[0].control.safety == "cbf":
            torque = self._filtered(torque)
        return np.clip(torque / torque_limit, -1.0, 1.0).astype(np.float32)

    def reset(self, num_envs=None):
        """No state (the interface of the robust variants)."""

    def reset_envs(self, ids):
        """No state (the interface of the robust variants)."""

    def _filtered(self, torque):
        """``control.safety = "cbf"``: the torques through the barrier filter, with the env's
        state (:func:`barrier_filtered`)."""
        return barrier_filtered(self._source, torque)

    def __call__(self, observations):
        return act_on_agents(self.act, observations)


class _StatefulPolicy(ReferencePolicy):
    """The reference controller plus a per-robot correction that needs memory (see module)."""

    def __init__(self, env):
        super().__init__(env)
        self._state = None

    def reset(self, num_envs=None):
        self._state = None  # sized on the next observations

    def reset_envs(self, ids):
        if self._state is not None:
            for arr in self._state.values():
                arr[np.asarray(ids)] = 0

    def _ensure(self, shape, **fields):
        if self._state is None or self._state["valid"].shape != shape[:-1]:
            self._state = {"valid": np.zeros(shape[:-1], dtype=bool)}
            self._state.update({k: np.zeros(shape[:-1] + (w,)) for k, w in fields.items()})
        return self._state

    def __call__(self, observations):
        return act_on_agents(self.act, observations, batched=True)


class DisturbanceObserverPolicy(_StatefulPolicy):
    """Reference torque plus a disturbance observer's estimate, fed forward.

    The observer compares the torque applied in the previous step with what the nominal model
    (eq 19) needs for the acceleration observed since, ``d = tau_applied - tau_nominal(dv/dt)``,
    and low-pass filters it, ``d_hat <- (1 - alpha) d_hat + alpha d``: a first-order
    disturbance observer (Ohnishi's DOB in discrete time).  The action is
    ``clip(tau_ref / tau_max + gain * d_hat / tau_max, -1, 1)``.  The estimate is clipped to
    ``+-2 tau_max`` and starts at zero each episode.
    """

    def __init__(self, env, gain: float = 1.0, alpha: float = 0.5):
        super().__init__(env)
        if not np.isfinite(gain) or gain < 0:
            raise ValueError(f"gain: expected a finite number >= 0, got {gain!r}")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha: expected a number in (0, 1], got {alpha!r}")
        self.gain, self.alpha = float(gain), float(alpha)

    def act(self, obs) -> np.ndarray:
        params, size, torque_limit = self.parameters()
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim < 2 or obs.shape[-1] != size:
            raise ValueError(f"obs: expected observations (..., N, {size}), got {obs.shape}")
        st = self._ensure(obs.shape, estimate=2, vel=2, applied=2)
        vel = obs[..., spec.VELOCITY]
        dt = scenario_of(self._source).dt
        acc = (vel - st["vel"]) / dt
        needed = control.feedback_linearizing_torque(acc[..., 0], acc[..., 1], st["vel"][..., 1],
                                                     params["nominal"]) / torque_limit
        raw = np.clip(st["applied"] - needed, -2.0, 2.0)
        new = (1.0 - self.alpha) * st["estimate"] + self.alpha * raw
        st["estimate"] = np.where(st["valid"][..., None], new, 0.0)
        ref = controller_from_observation(obs, **params) / torque_limit
        action = np.clip(ref + self.gain * st["estimate"], -1.0, 1.0)
        st["vel"], st["applied"], st["valid"] = vel.copy(), action, np.ones_like(st["valid"])
        return action.astype(np.float32)


class IntegralPolicy(_StatefulPolicy):
    """Reference torque plus integral action with anti-windup.

    The dynamic loop of the paper's controller is ``u = dv_c/dt + K (v_c - v)`` (eqs 19, 35); a
    constant friction or disturbance force leaves a steady velocity error ``v_c - v`` there.
    This adds ``K_i * z`` to ``u``, ``z = integral of (v_c + Dv_c - v) dt`` per robot and channel
    ``(v, omega)``, mapped to wheel torques by the nominal model (eq 19 without the velocity
    term).  Anti-windup: ``z`` is clamped so the integral torque stays within
    ``limit * tau_max`` per wheel, and it does not integrate in a step whose action saturated
    in the direction of the error (conditional integration).  ``ki = (k_v, k_omega)`` [1/s].
    """

    def __init__(self, env, ki=(2.0, 2.0), limit: float = 0.5):
        super().__init__(env)
        ki = tuple(float(k) for k in np.broadcast_to(np.asarray(ki, dtype=float), (2,)))
        if not all(np.isfinite(k) and k >= 0 for k in ki):
            raise ValueError(f"ki: expected two finite numbers >= 0, got {ki!r}")
        if not 0.0 < limit <= 1.0:
            raise ValueError(f"limit: expected a fraction of the torque limit in (0, 1], "
                             f"got {limit!r}")
        self.ki, self.limit = np.array(ki), float(limit)

    def velocity_error(self, obs, params):
        """``(v_c + Dv_c - v, w_c + Dw_c - w)`` ``(..., 2)`` of the paper's controller."""
        col = spec.OWN_COLUMN
        v, w, e1, e2, s3, c3 = (obs[..., col[k]] for k in ("v", "omega", "e1", "e2", "sin_e3",
                                                              "cos_e3"))
        ref = tuple(np.moveaxis(obs[..., spec.REFERENCE_RATES], -1, 0))
        blocks = spec.ObservationLayout(params["num_robots"], params["num_tasks"]).neighbours_of(
            obs)
        rel_pos, rel_vel = blocks[..., spec.RELATIVE_POSITION], blocks[..., spec.RELATIVE_VELOCITY]
        gains, d = params["gains"], params["nominal"].d
        vc, wc, _, _ = control.backstepping(e1, e2, s3, c3, v, w, ref, d, gains.k)
        mask = np.ones(rel_pos.shape[:-1], dtype=bool)
        force, _ = control.repulsion(-rel_pos, -rel_vel, mask, gains.repulsion_gain,
                                     gains.repulsion_range)
        return np.stack([vc + force[..., 0] - v, wc + force[..., 1] / d - w], -1)

    def act(self, obs) -> np.ndarray:
        params, size, torque_limit = self.parameters()
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim < 2 or obs.shape[-1] != size:
            raise ValueError(f"obs: expected observations (..., N, {size}), got {obs.shape}")
        st = self._ensure(obs.shape, z=2, saturated=2)
        nominal, dt = params["nominal"], scenario_of(self._source).dt
        err = self.velocity_error(obs, params)
        # conditional integration: not while last step's torque saturated along the error
        push = np.sign(err) * st["saturated"] > 0
        z = st["z"] + np.where(push, 0.0, err * dt)
        # clamp so that each channel alone stays within limit * torque_limit per wheel
        z_max = self.limit * torque_limit / np.array(
            [0.5 * nominal.wheel_radius * nominal.mbar_v,
             0.5 * nominal.wheel_radius * nominal.mbar_w / nominal.half_axle]) / np.maximum(
            self.ki, 1e-12)
        z = np.clip(z, -z_max, z_max)
        extra = control.feedback_linearizing_torque(self.ki[0] * z[..., 0], self.ki[1] * z[..., 1],
                                                    np.zeros_like(z[..., 0]), nominal)
        # an action's channels: forward = (right + left), turn = (right - left)
        total = controller_from_observation(obs, **params) + extra
        action = np.clip(total / torque_limit, -1.0, 1.0)
        over = np.abs(total / torque_limit) > 1.0
        fwd_sat = over.any(-1) * np.sign(total[..., 0] + total[..., 1])
        turn_sat = over.any(-1) * np.sign(total[..., 0] - total[..., 1])
        st["z"], st["saturated"] = z, np.stack([fwd_sat, turn_sat], -1)
        st["valid"] = np.ones_like(st["valid"])
        return action.astype(np.float32)


CLASSICAL = {"reference": ReferencePolicy, "observer": DisturbanceObserverPolicy,
             "integral": IntegralPolicy}
GAIN_KEYS = ("k", "K", "repulsion_gain")  # the [control] keys a tuned table may set
EXTRA_KEYS = {"reference": (), "observer": ("alpha",), "integral": ("ki",)}
TUNED_DIR = Path(__file__).parents[1] / "scenario" / "files" / "tuned"


def tuned_parameters(scenario) -> dict:
    """The tuned-gains tables of a scenario (``scenarios/tuned/<name>.toml``, written by
    ``python -m baselines.tune``): ``{policy: {key: value}}``, empty if none ships."""
    name = scenario_of(scenario).name
    path = TUNED_DIR / f"{name}.toml"
    if not path.exists():
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    data = tomllib.loads(path.read_text())
    return {k: {q: v for q, v in t.items() if q != "tuning"} for k, t in data.items()}
