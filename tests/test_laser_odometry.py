"""Laser odometry (slam_core/laser_odometry.py): scan-to-local-map alignment fused with the
wheels, and the heading search in front of the alignment (slam_core/scan_align.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from test_association import _ranges
from test_carmen import CSAIL
from test_scan_align import NOISE_M, TRUE, _room_target, _scan

import firmware_bridge.carmen_replay as cr
from mock_hw.carmen import read_carmen
from slam_core.geometry import compose, inverse, wrap_angle
from slam_core.laser_odometry import LaserOdometry, LaserOdometrySettings
from slam_core.scan_align import PointTarget, align, body_points, search_heading, to_world
from slam_core.slam import PolySlam

LASER = np.radians(np.linspace(-90, 90, 91))


@pytest.mark.parametrize("offset_deg", [25.0, -40.0])
def test_heading_search_puts_a_far_off_start_into_the_basin(offset_deg):
    """25 / 40 deg off in the test room: Gauss-Newton alone misses the heading on every
    one of 10 noise seeds; after the heading search it lands within 0.5 deg on every one."""
    target = _room_target()
    start = TRUE + np.array([0.1, -0.1, math.radians(offset_deg)])
    for seed in range(10):
        pts = _scan(np.random.default_rng(seed))
        alone = align(pts, NOISE_M**2, start, target)
        assert abs(alone.pose[2] - TRUE[2]) > math.radians(0.5)
        searched = search_heading(pts, start, target, math.radians(45.0), math.radians(1.0),
                                  0.15)
        assert searched[:2] == pytest.approx(start[:2])
        res = align(pts, NOISE_M**2, searched, target)
        assert abs(res.pose[2] - TRUE[2]) < math.radians(0.5)


def test_heading_search_of_no_span_keeps_the_start_and_bad_arguments_are_refused():
    target = _room_target()
    pts = _scan(np.random.default_rng(0))
    start = TRUE + np.array([0.0, 0.0, 0.2])
    assert search_heading(pts, start, target, 0.0, 0.01, 0.15) == pytest.approx(start)
    for span, step, window in ((-0.1, 0.01, 0.1), (0.1, 0.0, 0.1), (0.1, 0.01, 0.0)):
        with pytest.raises(ValueError):
            search_heading(pts, start, target, span, step, window)


def test_a_transformed_target_is_the_target_of_the_transformed_scan():
    """Lines found in one frame and moved equal the lines found after moving the points
    (the normals up to their sign); a union holds every line of its parts."""
    pts = _scan(np.random.default_rng(1))
    pose = np.array([0.7, -1.2, 0.4])
    moved = PointTarget(pts).transformed(pose)
    direct = PointTarget(to_world(pose, pts))
    assert moved.line_points == pytest.approx(direct.line_points)
    assert np.abs(np.sum(moved.normals * direct.normals, axis=1)) == pytest.approx(1.0)
    union = PointTarget.union([moved, direct])
    assert len(union) == 2 * len(direct)
    r, _, valid = union.correspond(direct.line_points, 0.05)
    assert valid.all() and np.abs(r) == pytest.approx(0.0, abs=1e-9)


def _room_path() -> np.ndarray:
    """A loop inside the test room, 0.16-0.59 m and up to 38 deg between scans."""
    t = np.linspace(0.0, 2.0 * math.pi, 25)
    x, y = 3.0 + 1.6 * np.cos(t), 2.0 + 1.0 * np.sin(t) * np.where(np.cos(t) > 0, 0.6, 1.0)
    heading = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    return np.stack([x, y, heading], 1)


def test_laser_odometry_tracks_the_room_far_better_than_the_wheels():
    """A loop of 24 scans (91 beams, 1 cm noise) with 3 % wheel slip: over 5 seeds the
    laser odometry's final error is below a fifth of the wheels' alone, and every scan's
    alignment is fused."""
    path = _room_path()
    slam = PolySlam(replace(cr.replay_config(cr.ReplaySettings(), np.zeros(1)),
                            wheel_slip_std=0.03))
    odometry = cr.OdometryModel(wheel_slip_std=0.03)
    laser_err, wheel_err = [], []
    for seed in range(5):
        rng = np.random.default_rng(seed)

        def scan(pose, rng=rng):
            z = _ranges(pose, LASER) + NOISE_M * rng.standard_normal(len(LASER))
            return body_points(np.zeros((len(LASER), 2)), LASER, z)

        lo = LaserOdometry(NOISE_M**2)
        lo.start(scan(path[0]))
        wheels_only = np.zeros(3)
        for k in range(1, len(path)):
            truth = compose(inverse(path[k - 1]), path[k])
            odo, cov = slam.odometry_increment(odometry.measure(truth, rng))
            step = lo.step(odo, cov, scan(path[k]))
            assert step.accepted and step.alignment is not None
            wheels_only = compose(wheels_only, odo)
        true_end = compose(inverse(path[0]), path[-1])
        for pose, out in ((lo.pose, laser_err), (wheels_only, wheel_err)):
            e = pose - true_end
            out.append(math.hypot(e[0], e[1]) + abs(float(wrap_angle(e[2]))))
    assert np.mean(laser_err) < 0.2 * np.mean(wheel_err)


def test_laser_odometry_settings_and_order_are_checked():
    for bad in ({"local_map_scans": 0}, {"gate_chi2": 0.0}, {"floor_std": (0.1, 0.1)},
                {"heading_search_sigmas": -1.0}, {"heading_search_step_rad": 0.0},
                {"max_gap_m": 0.0}):
        with pytest.raises(ValueError):
            LaserOdometrySettings(**bad)
    with pytest.raises(ValueError):
        LaserOdometry(0.0)
    lo = LaserOdometry(1e-4)
    with pytest.raises(RuntimeError):
        lo.step(np.zeros(3), np.eye(3), np.zeros((3, 2)))


def test_the_heading_search_is_what_keeps_a_slipping_replay_on_track():
    """CSAIL excerpt, 2 % wheel slip (a 1 m step then carries 3 deg of heading noise), five
    beams, laser odometry over a local map of 5 scans: over 5 seeds the ATE with the heading
    search is under half of the ATE without (measured 0.045 vs 0.38 m), and the laser
    odometry's own chain (LO ATE in the summary) is under half of dead reckoning."""
    csail = read_carmen(CSAIL)
    csail_reference = cr.CloudReference.from_log(csail)
    ate = {True: [], False: []}
    for search in (True, False):
        for seed in range(5):
            settings = cr.ReplaySettings(seed=seed, scan_odometry=True,
                                         odometry=cr.OdometryModel(wheel_slip_std=0.02))
            settings = replace(settings, laser_odometry=replace(
                settings.laser_odometry, heading_search_sigmas=3.0 if search else 0.0))
            run = cr.replay(csail, settings, reference=csail_reference).runs["r1"]
            ate[search].append(run.ate_rmse_m)
            if search:
                summary = run.summary()
                assert (summary["laser_odometry_ate_rmse_m"]
                        < 0.5 * summary["dead_reckoning_ate_rmse_m"])
    assert np.mean(ate[True]) < 0.5 * np.mean(ate[False])
