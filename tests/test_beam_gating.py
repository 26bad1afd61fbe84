"""The filter with the beam-aware model: which readings update a landmark, which are
rejected (longer than the predicted first echo, or behind a wall) and which go to
extraction (shorter: something in between)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from firmware_bridge.simulation import sensor_config
from mock_hw.world import load_world
from slam_core.config import SlamConfig
from slam_core.slam import PolySlam

FRONT = 2


def slam_facing_a_wall(**changes) -> PolySlam:
    """The robot at the origin facing the confirmed wall x1 = 1 m (|x2| <= 3 m)."""
    slam = PolySlam(replace(SlamConfig(), **changes))
    slam.insert_line(np.array([1.0, -3.0]), np.array([1.0, 3.0]), c0_var=1e-6)
    return slam


def one_reading(slam: PolySlam, sensor: int, range_m: float):
    z = np.full(slam.config.n_sensors, np.nan)
    z[sensor] = range_m
    return slam.step(0.0, 0.0, z)


def cluster_points(slam: PolySlam) -> int:
    return int(slam.clusters.count.sum())


def test_a_reading_at_the_predicted_first_echo_updates_the_wall():
    slam = slam_facing_a_wall()
    rep = one_reading(slam, FRONT, 1.0 - 0.056 + 0.01)
    assert rep.updates == 1 and rep.longer == rep.shorter == 0


def test_the_wall_answers_with_its_perpendicular_distance_inside_the_beam():
    # turned by 10 deg: the thin ray would expect 0.944 / cos(10 deg) = 0.959 m
    slam = slam_facing_a_wall()
    slam.ekf.pose[2] = math.radians(10.0)
    t, _, _ = slam.predicted_range(0, FRONT, 1.0)
    assert t == pytest.approx(1.0 - 0.056 * math.cos(math.radians(10.0)), abs=1e-9)


def test_a_longer_reading_is_rejected_not_mapped():
    slam = slam_facing_a_wall()
    rep = one_reading(slam, FRONT, 1.6)  # a multipath echo beyond the wall
    assert rep.updates == 0 and rep.longer == 1
    assert cluster_points(slam) == 0


@pytest.mark.parametrize("policy, extracted", [("drop", 0), ("extract", 1)])
def test_a_shorter_reading_is_not_an_update_of_the_wall(policy, extracted):
    slam = slam_facing_a_wall(shorter_readings=policy)
    rep = one_reading(slam, FRONT, 0.5)  # something between the robot and the wall
    assert rep.updates == 0 and rep.shorter == 1
    assert cluster_points(slam) == extracted


def later_reading(slam: PolySlam, first_m: float, later_m: list[float]):
    z = np.full(slam.config.n_sensors, np.nan)
    z[FRONT] = first_m
    later = np.full((slam.config.n_sensors, 2), np.nan)
    later[FRONT, :len(later_m)] = later_m
    return slam.step(0.0, 0.0, z, later)


@pytest.mark.parametrize("on", [False, True])
def test_the_wall_heard_after_something_nearer_updates_it(on):
    """First echo 0.5 m (something in between), second 0.95 m: the wall's predicted echo
    (0.944 m).  With ``later_echoes`` the second echo is the wall's row; the first still
    goes to extraction either way."""
    slam = slam_facing_a_wall(later_echoes=on)
    c0_var = slam.ekf.P[3, 3]
    rep = later_reading(slam, 0.5, [0.95, 1.7])
    assert rep.shorter == 1 and cluster_points(slam) == 1
    assert (rep.updates, rep.later_echo_rows) == ((1, 1) if on else (0, 0))
    assert (slam.ekf.P[3, 3] < c0_var) == on


def test_a_later_echo_far_from_the_wall_is_no_row():
    slam = slam_facing_a_wall(later_echoes=True)
    rep = later_reading(slam, 0.5, [0.7, 1.6])  # neither is within the window of 0.944 m
    assert rep.updates == rep.later_echo_rows == 0 and rep.shorter == 1


def test_later_echoes_leave_a_reading_at_the_wall_alone():
    """A first echo at the wall is its row as always: the later echoes are not looked at."""
    a, b = slam_facing_a_wall(later_echoes=True), slam_facing_a_wall()
    rep_a = later_reading(a, 0.954, [1.6])
    rep_b = one_reading(b, FRONT, 0.954)
    assert rep_a.updates == rep_b.updates == 1 and rep_a.later_echo_rows == 0
    assert np.array_equal(a.ekf.x, b.ekf.x) and np.array_equal(a.ekf.P, b.ekf.P)


def test_the_simulated_robot_is_configured_with_its_worlds_sensor():
    ray = sensor_config(load_world("paper-ideal"), None)
    assert ray.beam_half_angle_rad == (0.0,)
    sonar = load_world("paper")
    cfg = sensor_config(sonar, None)
    assert cfg.beam_half_angle_rad == (math.radians(sonar.range_sensor.sonar.beam_half_angle_deg),)
    # a configuration that sets the beam keeps it
    mine = replace(SlamConfig(), beam_half_angle_rad=(math.radians(20.0),))
    assert sensor_config(sonar, mine) is mine
