"""Trivial policies: the bottom of the zoo, for checking that a reward ranks as the score does.

Each is a batched policy like those of :mod:`formation_env.policies` (``reset``,
``reset_envs``, ``act(obs) -> actions``, callable on one env's observation dict), acting from
observations alone, with normalised wheel torques ``(right, left)``:

* ``zero``: no torque (the robots stand, or coast, where they are);
* ``brake``: each wheel's torque against its own speed, ``-clip(5 (v +- R omega))``;
* ``spin``: ``(+1, -1)``, turning on the spot at full torque;
* ``drive_away``: ``(+1, +1)``, straight ahead at full torque;
* ``ramming``: at full speed towards the nearest other robot (steering on the bearing of its
  reference point), which ends the episode in a collision.

:data:`TRIVIAL` names them (``make_trivial(name, scenario)``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from formation_env.core import spec
from formation_env.policies import scenario_of

TRIVIAL = ("zero", "brake", "spin", "drive_away", "ramming")


class TrivialPolicy:
    """One of :data:`TRIVIAL` (module docstring) on ``source``'s scenario."""

    def __init__(self, name: str, source):
        if name not in TRIVIAL:
            raise ValueError(f"name: expected one of {list(TRIVIAL)}, got {name!r}")
        sc = scenario_of(source)
        self.name, self.half_axle = name, sc.model.half_axle
        self.layout = spec.ObservationLayout(sc.num_robots, len(sc.tasks))

    def reset(self, num_envs=None):
        """No state."""

    def reset_envs(self, ids):
        """No state."""

    def act(self, obs) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64)
        out = np.zeros(obs.shape[:-1] + (2,))
        if self.name == "spin":
            out[..., 0], out[..., 1] = 1.0, -1.0
        elif self.name == "drive_away":
            out[:] = 1.0
        elif self.name == "brake":
            v, w = obs[..., spec.OWN_COLUMN["v"]], obs[..., spec.OWN_COLUMN["omega"]]
            out[..., 0] = -5.0 * (v + self.half_axle * w)
            out[..., 1] = -5.0 * (v - self.half_axle * w)
        elif self.name == "ramming" and obs.ndim >= 2 and obs.shape[-2] > 1:
            rel = self.layout.neighbours_of(obs)[..., spec.RELATIVE_POSITION]  # (..., N-1, 2)
            nearest = np.argmin(np.linalg.norm(rel, axis=-1), axis=-1)
            target = np.take_along_axis(rel, nearest[..., None, None], -2)[..., 0, :]
            bearing = np.arctan2(target[..., 1], target[..., 0])
            out[..., 0] = 1.0 + 2.0 * bearing
            out[..., 1] = 1.0 - 2.0 * bearing
        return np.clip(out, -1.0, 1.0).astype(np.float32)

    def __call__(self, observations):
        if isinstance(observations, Mapping):
            names = list(observations)
            actions = self.act(np.stack([observations[a] for a in names]))
            return dict(zip(names, actions, strict=True))
        return self.act(observations)


def make_trivial(name: str, source) -> TrivialPolicy:
    return TrivialPolicy(name, source)
