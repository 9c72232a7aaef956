"""Privileged information: what the simulation knows about each episode and no policy observes.

:func:`privileged` reads a :class:`formation_env.Simulation` (its public arrays only) and returns
the true plant of every robot, its friction and its wheel disturbance, as named arrays over
``(B, N, ...)``.  It is what the privileged oracle (:class:`formation_env.policies.OraclePolicy`)
feeds forward, and what an asymmetric critic or a teacher policy (Pinto et al. 2018; Kumar et
al. 2021, RMA) reads; the envs expose it as ``env.unwrapped.privileged()``
(:meth:`formation_env.envs.parallel.FormationParallelEnv.privileged`, without the ``B`` axis) and
``BatchedFormationEnv.privileged()`` (with it).

Keys, shapes (``B`` environments, ``N`` robots; wheel axes ordered (right, left)) and units:

=====================  ==========  ==============================================================
``mbar_v``             (B, N)      true ``Mbar_11``: mass with payload [kg] (eq 14)
``mbar_w``             (B, N)      true ``Mbar_22``: inertia with payload [kg m^2] (eq 14)
``coriolis``           (B, N)      true reduced Coriolis coefficient ``c`` [kg m] (0: corrected
                                   model)
``payload``            (B, N)      fraction added to mass and inertia (``mbar_v / m - 1``)
``viscous``            (B, N)      viscous friction per wheel [N s/m]
``coulomb``            (B, N)      Coulomb friction per wheel [N]
``torque_bias``        (B, N, 2)   wheel disturbance bias [N m] (signed)
``torque_amplitude``   (B, N, 2)   wheel disturbance sinusoid amplitude [N m]
``torque_frequency``   (B, N, 2)   its frequency [Hz]
``torque_phase``       (B, N, 2)   its phase [rad]
``disturbance_torque`` (B, N, 2)   the wheel disturbance torque the plant adds over the next
                                   step, ``bias + A sin(2 pi f t + phase)`` at the current time
                                   [N m] (:func:`formation_env.core.robot.disturbance`)
``friction_torque``    (B, N, 2)   the wheel torque that friction takes at the current wheel
                                   speeds, ``r (c_v v_wheel + mu sgn(v_wheel))`` [N m]
                                   (:func:`formation_env.core.robot.friction_force`, per wheel)
=====================  ==========  ==============================================================

:data:`FEATURES` lists the columns of :func:`features`, one float32 row per robot: the same
quantities flattened (``(B, N, F)``), for a critic or a teacher network.  Without disturbances
(``scenario.disturbance.active`` false) the plant is the nominal one and every disturbance and
friction array is zero.
"""

from __future__ import annotations

import numpy as np

from formation_env.core import robot

PER_ROBOT = ("mbar_v", "mbar_w", "coriolis", "payload", "viscous", "coulomb")
PER_WHEEL = ("torque_bias", "torque_amplitude", "torque_frequency", "torque_phase",
             "disturbance_torque", "friction_torque")
KEYS = PER_ROBOT + PER_WHEEL
# features(): one column per robot key, two (right, left) per wheel key, in KEYS order
FEATURES = PER_ROBOT + tuple(f"{k}_{w}" for k in PER_WHEEL for w in ("right", "left"))


def privileged(sim, ids=slice(None)) -> dict:
    """The privileged arrays of environments ``ids`` of ``sim`` (the module's table): copies,
    safe to keep."""
    B, N = len(sim.time[ids]), sim.num_robots
    p, nominal = sim.plant, sim.nominal

    def per_robot(a):
        return np.broadcast_to(np.asarray(a, dtype=float), (sim.num_envs, N))[ids].copy()

    out = dict(mbar_v=per_robot(p.mbar_v), mbar_w=per_robot(p.mbar_w),
               coriolis=per_robot(p.coriolis), viscous=per_robot(p.viscous),
               coulomb=per_robot(p.coulomb))
    out["payload"] = out["mbar_v"] / float(nominal.mbar_v) - 1.0
    dist = np.asarray(sim.disturbance, dtype=float)[ids]  # (B, N, 4, 2)
    bias, amp, freq, phase = (dist[:, :, q].copy() for q in range(4))
    out.update(torque_bias=bias, torque_amplitude=amp, torque_frequency=freq, torque_phase=phase)
    if sim.scenario.disturbance.active:
        out["disturbance_torque"] = robot.disturbance(bias, amp, freq, phase,
                                                      np.asarray(sim.time)[ids, None, None])
    else:  # the plant adds nothing (robot.applied_torque)
        out["disturbance_torque"] = np.zeros((B, N, 2))
    state = np.asarray(sim.state)[ids]
    vr, vl = robot.wheel_speeds(state[..., 3], state[..., 4], float(nominal.half_axle))
    r = float(nominal.wheel_radius)
    out["friction_torque"] = np.stack(
        [r * (out["viscous"] * v + out["coulomb"] * robot.smooth_sign(v)) for v in (vr, vl)], -1)
    return {k: out[k] for k in KEYS}


def features(values: dict) -> np.ndarray:
    """The arrays of :func:`privileged` as one float32 row per robot, ``(..., N, F)`` with the
    columns :data:`FEATURES`."""
    cols = [np.asarray(values[k])[..., None] for k in PER_ROBOT]
    cols += [np.asarray(values[k]) for k in PER_WHEEL]
    return np.concatenate(cols, -1).astype(np.float32)
