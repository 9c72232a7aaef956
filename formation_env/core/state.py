"""What a :class:`formation_env.Simulation` holds that changes as it runs: one dataclass of
arrays over ``B`` environments of ``N`` robots, which every backend reads and writes.

``Simulation`` exposes each field as an attribute of its own (``sim.state``, ``sim.time``,
``sim.leader``, ...: :class:`OnState`), so envs, wrappers and tests read the simulation as
before; a backend takes the one object.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import NamedTuple

import numpy as np

from formation_env.core import formation, geometry, robot
from formation_env.core.robot import Plant


@dataclass
class SimState:
    """The arrays of ``B`` environments (float64 unless noted).

    ``state (B, N, 5)`` robot rows ``[x, y, theta, v, omega]``; ``time (B,)``; ``steps (B,)``
    int; ``active_zone (B,)`` int, the zone whose formation holds; ``current_zone (B,)`` int,
    the zone of the formation centre (geometric, for infos); ``leader (B,)`` int; ``slots
    (B, N)`` int, each robot's slot; ``offset_start``, ``offset_target (B, N, 2)`` and
    ``switch_time (B,)`` for the re-formation; ``reform_duration (B, N)`` and ``reform_windows
    (B, N, 2, 2)``, the planned transitions (duration 0: none under way); ``prior_plan``, the
    transition a switch interrupted, still completing (start, target, duration, windows,
    switch time; duration 0: none); ``reform_origin (B, N, 2)``, where the current planned
    transition started; ``disturbance_estimate (B, N, 2)``, the barrier filter's disturbance
    observer; ``prior_leader (B,)`` and ``prior_slots (B, N)``, the leader and slots before
    each environment's last switch (-1: no switch); ``plant``, the coefficients drawn at reset,
    ``plant_terms`` which of its terms are on; ``disturbance (B, N, 4, 2)``, the torque
    disturbance's bias, amplitude, frequency [Hz] and phase."""

    state: np.ndarray
    time: np.ndarray
    steps: np.ndarray
    active_zone: np.ndarray
    current_zone: np.ndarray
    leader: np.ndarray
    slots: np.ndarray
    offset_start: np.ndarray
    offset_target: np.ndarray
    switch_time: np.ndarray
    reform_duration: np.ndarray
    reform_windows: np.ndarray
    prior_plan: list
    reform_origin: np.ndarray
    disturbance_estimate: np.ndarray
    prior_leader: np.ndarray
    prior_slots: np.ndarray
    plant: Plant
    disturbance: np.ndarray
    plant_terms: dict = field(default_factory=dict)

    @classmethod
    def zeros(cls, B: int, N: int, nominal: Plant) -> SimState:
        """The state before the first reset: nominal plants, no disturbance, no switch."""
        ones = np.ones((B, N))
        plant = Plant(nominal.mbar_v * ones, nominal.mbar_w * ones, nominal.coriolis * ones,
                      nominal.wheel_radius, nominal.half_axle, nominal.d, 0.0 * ones,
                      0.0 * ones)
        return cls(
            state=np.zeros((B, N, robot.STATE_DIM)), time=np.zeros(B),
            steps=np.zeros(B, dtype=np.int64),
            active_zone=np.full(B, geometry.NO_ZONE, dtype=np.int64),
            current_zone=np.full(B, geometry.NO_ZONE, dtype=np.int64),
            leader=np.zeros(B, dtype=np.int64), slots=np.tile(np.arange(N), (B, 1)),
            offset_start=np.zeros((B, N, 2)), offset_target=np.zeros((B, N, 2)),
            switch_time=np.zeros(B), reform_duration=np.zeros((B, N)),
            reform_windows=np.zeros((B, N, 2, 2)),
            prior_plan=[np.zeros((B, N, 2)), np.zeros((B, N, 2)), np.zeros((B, N)),
                        np.zeros((B, N, 2, 2)), np.zeros(B)],
            reform_origin=np.zeros((B, N, 2)), disturbance_estimate=np.zeros((B, N, 2)),
            prior_leader=np.full(B, -1, dtype=np.int64),
            prior_slots=np.zeros((B, N), dtype=np.int64), plant=plant,
            disturbance=np.zeros((B, N, 4, 2)),
            plant_terms=dict(friction_on=False, coriolis_on=bool(plant.coriolis.any())))


FIELDS = tuple(f.name for f in fields(SimState))


class OnState:
    """A :class:`SimState` field as an attribute of the object holding it (``.s``)."""

    def __init__(self, name: str):
        self.name = name

    def __get__(self, obj, owner=None):
        return self if obj is None else getattr(obj.s, self.name)

    def __set__(self, obj, value):
        setattr(obj.s, self.name, value)


class Snapshot(NamedTuple):
    """What ``observe``, ``measurements`` and ``reference_torques`` derive from the state at one
    instant, computed once by :meth:`Simulation.snapshot` and shared: every robot's reference
    (:class:`formation.References`), its heading's unit vector ``heading (B, N, 2)
    = (cos theta, sin theta)`` and the position and world velocity of its reference point
    ``motion (B, N, 4) = (x, y, dx/dt, dy/dt)``, of the environments ``ids`` (all by default).
    Valid until the state changes (a step, a reset, a leader assignment)."""

    refs: formation.References
    heading: np.ndarray
    motion: np.ndarray
    ids: slice | np.ndarray = slice(None)

    @property
    def cos(self):
        return self.heading[..., 0]

    @property
    def sin(self):
        return self.heading[..., 1]
