"""Episode metrics on hand-made trajectories with known answers."""

import json
import math

import numpy as np
import pytest

from formation_env.analysis import metrics
from formation_env.analysis.metrics import Trajectory


def test_settling_index_is_the_first_sample_that_stays_below():
    err = [1.0, 0.5, 0.01, 0.2, 0.01, 0.01]
    assert metrics.settling_index(err, 0.05) == 4
    assert metrics.settling_index([0.0, 0.01], 0.05) == 0
    assert metrics.settling_index([0.01, 0.2], 0.05) is None
    assert metrics.settling_index([0.01, np.nan, 0.01], 0.05) == 2  # NaN is not settled


def test_rms():
    assert metrics.rms([3.0, 4.0]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(metrics.rms([]))


def test_runs():
    assert metrics.runs([2, 2, 0, 0, 0, 1]) == [(2, 0, 2), (0, 2, 5), (1, 5, 6)]
    assert metrics.runs([]) == []


def test_zone_visits_entry_settling_and_rms_after_settling():
    time = np.arange(10.0)
    zone = [0, 0, 0, 0, 1, 1, 1, 1, 1, 1]  # the active zone: 0 until the switch at t = 4
    leader = [0, 0, 0, 0, 1, 1, 1, 1, 1, 1]
    error = [0, 0, 0, 0, 3.0, 1.0, 0.04, 0.02, 0.03, 0.01]
    first, second = metrics.zone_visits(time, zone, leader, error, threshold=0.05)
    assert (first["zone"], first["leader"], first["entry_time"], first["settling_time"]) == (
        0, 0, 0.0, 0.0)
    assert first["exit_time"] == 3.0
    assert (second["zone"], second["leader"], second["entry_time"]) == (1, 1, 4.0)
    assert second["settling_time"] == 2.0 and second["settled_at"] == 6.0
    assert second["rms_after_settling"] == pytest.approx(0.01 * math.sqrt(7.5))
    assert second["peak_formation_error"] == 3.0


def test_zone_visit_that_never_settles_and_time_outside_every_zone():
    (visit,) = metrics.zone_visits([0.0, 1.0, 2.0, 3.0], [-1, 0, 0, 0], [1, 1, 1, 1],
                                   [0.0, 1.0, 0.5, 0.2])
    assert visit["entry_time"] == 1.0  # before any zone (-1) is no visit
    assert visit["settling_time"] is None and visit["rms_after_settling"] is None


def test_pairwise_distances_and_separation_summary_per_pair():
    points = np.array([[[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]],
                       [[0.0, 0.0], [1.0, 0.0], [0.0, 4.0]]])
    sep = metrics.pairwise_distances(points)
    np.testing.assert_allclose(sep, [[3.0, 4.0, 5.0], [1.0, 4.0, math.sqrt(17.0)]])
    s = metrics.separation_summary([0.0, 0.5], sep, ["a", "b", "c"])
    assert s["min"] == 1.0 and s["pair"] == "a-b" and s["time"] == 0.5
    assert s["per_pair"]["a-c"] == {"min": 4.0, "time": 0.0}
    assert s["per_pair"]["b-c"]["min"] == pytest.approx(math.sqrt(17.0))
    assert metrics.separation_summary([0.0], np.zeros((1, 0)), ["solo"])["min"] is None


def test_axle_midpoint_is_d_behind_the_reference_point():
    pose = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, np.pi / 2]])
    np.testing.assert_allclose(metrics.axle_midpoints(pose, 0.8), [[0.2, 0.0], [0.0, 0.2]],
                               atol=1e-12)


def test_collisions_and_path_completion():
    c = metrics.collision_summary([0.0, 1.0, 2.0, 3.0], [False, False, True, True])
    assert c == {"any": True, "steps": 2, "first_time": 2.0}
    assert metrics.collision_summary([0.0], [False])["first_time"] is None
    assert metrics.path_completion([0.0, 5.0], 10.0) == 0.5
    assert metrics.path_completion([0.0, 5.0], 4.0) == 1.0


def test_polyline_crossing_point_and_fractional_indices():
    a = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    b = np.array([[0.0, 2.0], [2.0, 0.0]])
    point, ia, ib = metrics.polyline_crossing(a, b)
    np.testing.assert_allclose(point, [1.0, 1.0])
    assert ia == pytest.approx(1.0) and ib == pytest.approx(0.5)
    assert metrics.polyline_crossing(a, a + [0.0, 1.0]) is None  # parallel


def swap_trajectory():
    """Two robots on the x axis swap places at 1 m/s after a switch at t = 1 s: robot 1 (new
    leader) moves straight along y = 0 while robot 0 dips below and back, crossing its path."""
    time = np.arange(6.0)
    x0 = np.array([2.0, 2.0, 1.5, 1.0, 0.5, 0.0])
    y0 = np.array([0.0, 0.0, -1.0, -1.0, 1.0, 1.0])
    x1 = np.array([0.0, 0.0, 0.5, 1.0, 1.5, 2.0])
    pose = np.zeros((6, 2, 3))
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0] = x0, y0, x1
    leader = np.array([0, 1, 1, 1, 1, 1])
    zone = np.array([0, 1, 1, 1, 1, 1])
    sep = metrics.pairwise_distances(pose[..., :2])
    return Trajectory(
        time=time, pose=pose, velocity=np.zeros((6, 2, 2)), reference=pose.copy(),
        torque=np.zeros((6, 2, 2)), leader=leader, zone=zone, active_zone=zone,
        separation=sep,
        tracking_error=np.zeros((6, 2)), formation_error=np.array([0, 2.0, 1.0, 0.5, 0.01, 0]),
        collision=np.array([False, False, False, True, False, False]),
        events=[dict(time=1.0, step=1, from_zone="A", to_zone="B", old_leader=0, new_leader=1)],
        agents=["red", "green"], zone_names=["A", "B"])


def test_switch_crossings_tell_who_passed_first():
    (c,) = metrics.switch_crossings(swap_trajectory())
    # robot 0 crosses y = 0 between x = 1.0 (t = 3) and 0.5 (t = 4), at x = 0.75, t = 3.5;
    # robot 1 is at x = 0.75 at t = 2.5: the new leader passed first.
    np.testing.assert_allclose(c["point"], [0.75, 0.0])
    assert c["old_leader_time"] == pytest.approx(3.5)
    assert c["new_leader_time"] == pytest.approx(2.5)
    assert c["first"] == 1
    assert c["min_distance"] == pytest.approx(1.0) and c["min_distance_time"] == 3.0


def test_episode_metrics_is_json_ready_and_names_things():
    m = metrics.episode_metrics(swap_trajectory(), episode_time=10.0, d=0.0, body_radius=0.1)
    json.dumps(m, allow_nan=False)
    assert m["leader_sequence"] == ["red", "green"]
    assert [v["zone"] for v in m["zones"]] == ["A", "B"]
    assert m["zones"][1]["settling_time"] == 3.0  # error 0.01 < 0.05 from t = 4
    assert m["min_separation"] == {"min": 1.0, "time": 3.0, "pair": "red-green",
                                   "per_pair": {"red-green": {"min": 1.0, "time": 3.0}}}
    assert m["collisions"]["steps"] == 1
    assert m["path_completion"] == 0.5
    assert m["switches"][0]["poses"]["red"] == [2.0, 0.0, 0.0]
    assert m["crossings"][0]["first"] == "green"
    table = metrics.format_table(m)
    assert "red -> green" in table and "green first" in table
