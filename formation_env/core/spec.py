"""Layouts of the vectors the envs exchange: observations, the centralised state and actions.

Every reader (the simulation and its kernels, the reference policy, the wrappers, the training
scripts and the docs' tables) takes columns from here, so no observation column is written as a
literal number anywhere else.

Observation of robot ``i``, in its own body frame (the table in ``env.py`` is tested against
this module)::

    [ own block (12) | task one-hot (T) | neighbour block (4) per other robot j != i ]

The state of ``env.state()`` holds per robot its world state then its reference, then the leader
one-hot, the active-zone one-hot and the elapsed fraction of the path time.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Field(NamedTuple):
    name: str
    bound: float  # symmetric bound of the observation (flags: 1)
    doc: str


# the robot's own block, in column order
OWN = (
    Field("v", 10.0, "forward speed of the axle midpoint [m/s]"),
    Field("omega", 20.0, "turn rate [rad/s]"),
    Field("e1", 100.0, "tracking error to the own reference, along x [m] (eq 22)"),
    Field("e2", 100.0, "tracking error, along y [m]"),
    Field("sin_e3", 1.0, "sine of the heading error ``theta_r - theta``"),
    Field("cos_e3", 1.0, "cosine of the heading error"),
    Field("v_r", 10.0, "reference forward speed [m/s]"),
    Field("omega_r", 20.0, "reference turn rate [rad/s]"),
    Field("dv_r", 100.0, "rate of ``v_r`` [m/s^2] (controller feed-forward)"),
    Field("domega_r", 1000.0, "rate of ``omega_r`` [rad/s^2] (controller feed-forward)"),
    Field("is_leader", 1.0, "1 if this robot leads now"),
    Field("has_skill", 1.0, "1 if this robot has the active zone's task"),
)
# one block per other robot j (in index order, skipping i): R_i^T (P_j - P_i) and its rate
NEIGHBOUR = (
    Field("dx", 1000.0, "``R_i^T (P_j - P_i)``, x [m]"),
    Field("dy", 1000.0, "``R_i^T (P_j - P_i)``, y [m]"),
    Field("dvx", 100.0, "``R_i^T (dP_j/dt - dP_i/dt)``, x [m/s]"),
    Field("dvy", 100.0, "``R_i^T (dP_j/dt - dP_i/dt)``, y [m/s]"),
)

OWN_COLUMN = {f.name: k for k, f in enumerate(OWN)}
NEIGHBOUR_COLUMN = {f.name: k for k, f in enumerate(NEIGHBOUR)}
OWN_SIZE, NEIGHBOUR_SIZE = len(OWN), len(NEIGHBOUR)

# groups of own columns that readers take together
VELOCITY = slice(OWN_COLUMN["v"], OWN_COLUMN["omega"] + 1)  # (v, omega)
TRACKING_ERROR = slice(OWN_COLUMN["e1"], OWN_COLUMN["e2"] + 1)  # (e1, e2)
HEADING_ERROR = slice(OWN_COLUMN["sin_e3"], OWN_COLUMN["cos_e3"] + 1)  # (sin e3, cos e3)
REFERENCE_RATES = slice(OWN_COLUMN["v_r"], OWN_COLUMN["domega_r"] + 1)  # (v_r, w_r, dv_r, dw_r)
IS_LEADER, HAS_SKILL = OWN_COLUMN["is_leader"], OWN_COLUMN["has_skill"]
RELATIVE_POSITION = slice(NEIGHBOUR_COLUMN["dx"], NEIGHBOUR_COLUMN["dy"] + 1)  # in a block
RELATIVE_VELOCITY = slice(NEIGHBOUR_COLUMN["dvx"], NEIGHBOUR_COLUMN["dvy"] + 1)
# a block's body-frame x and y components, each (position, velocity)
NEIGHBOUR_X = slice(NEIGHBOUR_COLUMN["dx"], NEIGHBOUR_SIZE, 2)  # (dx, dvx)
NEIGHBOUR_Y = slice(NEIGHBOUR_COLUMN["dy"], NEIGHBOUR_SIZE, 2)  # (dy, dvy)
assert (NEIGHBOUR_COLUMN["dvx"] - NEIGHBOUR_COLUMN["dx"] == 2
        and NEIGHBOUR_COLUMN["dy"] - NEIGHBOUR_COLUMN["dx"] == 1)

ACTION = (
    Field("a_right", 1.0, "right wheel torque / ``torque_limit``"),
    Field("a_left", 1.0, "left wheel torque / ``torque_limit``"),
)
ACTION_SIZE = len(ACTION)

POSITION_BOUND = 1000.0  # m, world positions in the state
# per robot in env.state(): the robot's world state, then its reference
STATE_ROBOT = ("x", "y", "theta", "v", "omega")
STATE_REFERENCE = ("x_r", "y_r", "theta_r", "v_r", "omega_r", "dv_r", "domega_r")


class ObservationLayout:
    """The observation vector of ``num_robots`` robots and ``num_tasks`` distinct zone tasks.

    ``tasks`` and ``neighbours`` are the slices of the task one-hot and of the neighbour blocks;
    :meth:`neighbours_of` views the latter as ``(..., N - 1, 4)`` rows ``(dx, dy, dvx, dvy)``.
    """

    def __init__(self, num_robots: int, num_tasks: int):
        self.num_robots, self.num_tasks = int(num_robots), int(num_tasks)
        self.tasks = slice(OWN_SIZE, OWN_SIZE + self.num_tasks)
        # the zone flags: has_skill, then the task one-hot (written together by the simulation)
        self.zone_flags = [HAS_SKILL, *range(self.tasks.start, self.tasks.stop)]
        self.neighbours = slice(self.tasks.stop, self.tasks.stop
                                + NEIGHBOUR_SIZE * (self.num_robots - 1))
        self.size = self.neighbours.stop

    @property
    def high(self) -> np.ndarray:
        """Symmetric float64 bounds ``(size,)`` (flags and one-hots are in ``[0, 1]``)."""
        return np.concatenate([[f.bound for f in OWN], np.ones(self.num_tasks),
                               np.tile([f.bound for f in NEIGHBOUR], self.num_robots - 1)])

    def neighbours_of(self, obs):
        """The neighbour blocks of observations ``(..., size)`` as ``(..., N - 1, 4)``."""
        return obs[..., self.neighbours].reshape(obs.shape[:-1] + (self.num_robots - 1,
                                                                   NEIGHBOUR_SIZE))

    def columns(self) -> list[tuple[str, float]]:
        """``(name, bound)`` of every column, in order (the docs' table, expanded)."""
        names = [(f.name, f.bound) for f in OWN]
        names += [(f"task_{k}", 1.0) for k in range(self.num_tasks)]
        names += [(f"{f.name}_{k}", f.bound) for k in range(self.num_robots - 1)
                  for f in NEIGHBOUR]
        return names


def state_bounds(num_robots: int, num_zones: int) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` float32 of ``env.state()``."""
    own = {f.name: f.bound for f in OWN}
    bound = {"x": POSITION_BOUND, "y": POSITION_BOUND, "theta": np.pi,
             "x_r": POSITION_BOUND, "y_r": POSITION_BOUND, "theta_r": np.pi, **own}
    per_robot = np.tile([bound[k] for k in STATE_ROBOT + STATE_REFERENCE], num_robots)
    flags = np.ones(num_robots + num_zones + 1)  # one-hots and the time fraction, in [0, 1]
    low = np.concatenate([-per_robot, 0.0 * flags]).astype(np.float32)
    return low, np.concatenate([per_robot, flags]).astype(np.float32)


# --- the leader-choice env (wrappers/leader.py) --------------------------------------------------
# Per robot i at a decision, in the path frame at the leader slot (x along the path), distances
# over the env's length_scale; then the one-hots of the zone entered and of its task.
LEADER_ROBOT = (
    Field("centre_x", 100.0, "robot ``i`` relative to the formation centre, x"),
    Field("centre_y", 100.0, "robot ``i`` relative to the formation centre, y"),
    Field("slot_x", 100.0, "robot ``i`` relative to the new leader slot (slot 0), x"),
    Field("slot_y", 100.0, "robot ``i`` relative to the new leader slot, y"),
    Field("capable", 1.0, "1 if robot ``i`` has the zone's task (the action mask)"),
    Field("led_before", 1.0, "1 if robot ``i`` led before this switch"),
    Field("total_travel", 100.0, "total distance all robots travel to their new slots if ``i`` "
                                 "leads"),
    Field("max_travel", 100.0, "the largest single robot's distance to its new slot if ``i`` "
                               "leads"),
)
LEADER_COLUMN = {f.name: k for k, f in enumerate(LEADER_ROBOT)}
LEADER_ROBOT_SIZE = len(LEADER_ROBOT)
LEADER_CENTRE = slice(LEADER_COLUMN["centre_x"], LEADER_COLUMN["centre_y"] + 1)
LEADER_SLOT = slice(LEADER_COLUMN["slot_x"], LEADER_COLUMN["slot_y"] + 1)


# The upcoming zones (``lookahead`` > 0, ``formation_env/LeaderSelect-v1``): per upcoming zone
# ``j`` (1 = the next), after the v1 columns, ``N`` capable flags, the task one-hot, then these.
LEADER_UPCOMING = (
    Field("exists", 1.0, "1 if the path enters a ``j``-th zone after this one"),
    Field("time_to_entry", 100.0, "nominal seconds from now until its entry, over ``time_scale``"),
)
LEADER_UPCOMING_COLUMN = {f.name: k for k, f in enumerate(LEADER_UPCOMING)}


class LeaderObservationLayout:
    """The leader env's observation: ``num_robots`` rows of :data:`LEADER_ROBOT`, flattened
    robot-major, then the zone one-hot (``zones``) and the task one-hot (``tasks``); with
    ``lookahead`` > 0, then per upcoming zone ``j`` one block (``upcoming[j]``): ``num_robots``
    capable flags, the task one-hot, then the :data:`LEADER_UPCOMING` fields."""

    def __init__(self, num_robots: int, num_zones: int, num_tasks: int, lookahead: int = 0):
        self.num_robots, self.num_zones, self.num_tasks = num_robots, num_zones, num_tasks
        self.lookahead = lookahead
        self.robots = slice(0, LEADER_ROBOT_SIZE * num_robots)
        self.zones = slice(self.robots.stop, self.robots.stop + num_zones)
        self.tasks = slice(self.zones.stop, self.zones.stop + num_tasks)
        self.upcoming_size = num_robots + num_tasks + len(LEADER_UPCOMING)
        self.upcoming = [slice(self.tasks.stop + j * self.upcoming_size,
                               self.tasks.stop + (j + 1) * self.upcoming_size)
                         for j in range(lookahead)]
        self.size = self.tasks.stop + lookahead * self.upcoming_size

    @property
    def high(self) -> np.ndarray:
        block = np.concatenate([np.ones(self.num_robots + self.num_tasks),
                                [f.bound for f in LEADER_UPCOMING]])
        return np.concatenate([np.tile([f.bound for f in LEADER_ROBOT], self.num_robots),
                               np.ones(self.num_zones + self.num_tasks),
                               np.tile(block, self.lookahead)])

    def robots_of(self, obs):
        """The per-robot rows of observations ``(..., size)`` as ``(..., N, 8)``."""
        return obs[..., self.robots].reshape(obs.shape[:-1] + (self.num_robots,
                                                               LEADER_ROBOT_SIZE))

    def columns(self) -> list[tuple[str, float]]:
        names = [(f"{f.name}_{i}", f.bound) for i in range(self.num_robots) for f in LEADER_ROBOT]
        names += [(f"zone_{k}", 1.0) for k in range(self.num_zones)]
        names += [(f"task_{k}", 1.0) for k in range(self.num_tasks)]
        for j in range(1, self.lookahead + 1):
            names += [(f"next{j}_capable_{i}", 1.0) for i in range(self.num_robots)]
            names += [(f"next{j}_task_{k}", 1.0) for k in range(self.num_tasks)]
            names += [(f"next{j}_{f.name}", f.bound) for f in LEADER_UPCOMING]
        return names
