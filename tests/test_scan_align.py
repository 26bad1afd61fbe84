"""Scan alignment (slam_core/scan_align.py): point-to-curve / point-to-line Gauss-Newton."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_association import ROOM, _pose_error_after_one_scan, _ranges

from slam_core.config import ConfigError, SlamConfig
from slam_core.scan_align import (
    AlignSettings,
    CurveTarget,
    PointTarget,
    align,
    body_points,
    check_prior,
    to_world,
)
from slam_core.slam import PolySlam

ANGLES = np.radians(np.linspace(-90, 90, 37))
TRUE = np.array([1.5, 2.5, 0.3])
NOISE_M = 0.01


def _room_target() -> CurveTarget:
    """ROOM's straight walls as degree-3 polynomials with zero curvature."""
    axis, xi, shape, dom, c0 = [], [], [], [], []
    for (ax, ay), (bx, by) in ROOM:
        a = 0 if abs(bx - ax) >= abs(by - ay) else 1
        p, q = np.array([ax, ay]), np.array([bx, by])
        u0, u1 = sorted((p[a], q[a]))
        slope = (q[1 - a] - p[1 - a]) / (q[a] - p[a])
        ref = 0.5 * (u0 + u1)
        axis.append(a)
        xi.append(ref)
        shape.append([0.0, 0.0, slope])
        dom.append([u0, u1])
        c0.append(p[1 - a] + slope * (ref - p[a]))
    return CurveTarget(np.array(axis), np.array(xi), np.array(shape), np.array(dom),
                       np.array(c0))


def _scan(rng: np.random.Generator, pose: np.ndarray = TRUE) -> np.ndarray:
    z = _ranges(pose, ANGLES)
    return body_points(np.zeros((len(ANGLES), 2)), ANGLES,
                       z + NOISE_M * rng.standard_normal(len(z)))


def test_alignment_converges_from_a_large_offset_with_a_consistent_covariance():
    """0.4 m and 12 deg off (a CARMEN scan step): over 40 noise seeds every alignment
    lands within 2 cm / 0.5 deg, and its covariance is honest: the average NEES of the
    3-dof pose error lies in the 99 % band of a 40-sample mean of chi^2(3)."""
    target = _room_target()
    start = TRUE + np.array([0.4, -0.3, math.radians(12.0)])
    nees = []
    for seed in range(40):
        res = align(_scan(np.random.default_rng(seed)), NOISE_M**2, start, target)
        assert res.ok, res.status
        e = res.pose - TRUE
        assert math.hypot(e[0], e[1]) < 0.02 and abs(e[2]) < math.radians(0.5)
        assert res.pairs > res.pairs_at_start
        nees.append(e @ np.linalg.solve(res.covariance(), e))
    # mean of 40 chi^2(3) draws: mean 3, std sqrt(6/40) = 0.39; 99 %: about [2.0, 4.2]
    assert 2.0 < np.mean(nees) < 4.2


def test_single_straight_wall_along_the_motion_is_flagged_and_not_moved_along_it():
    """One long wall x2 = 2 seen from below: the along-wall translation is unconstrained;
    the alignment says so and leaves x1 at the start, while x2 and the heading are fixed."""
    target = CurveTarget(np.array([0]), np.array([0.0]), np.array([[0.0, 0.0, 0.0]]),
                         np.array([[-50.0, 50.0]]), np.array([2.0]))
    angles = np.radians(np.linspace(20, 160, 25))
    pts = body_points(np.zeros((25, 2)), angles, 2.0 / np.sin(angles))  # true pose 0
    start = np.array([0.5, 0.15, math.radians(3.0)])
    res = align(pts, NOISE_M**2, start, target)
    assert res.degenerate and res.constrained.shape[1] == 2
    assert res.pose[0] == pytest.approx(0.5, abs=1e-9)
    assert abs(res.pose[1]) < 1e-3 and abs(res.pose[2]) < 1e-3
    # the prior test sees only the constrained part of the correction
    check = check_prior(res, start, np.diag([1e-4, 1e-4, 1e-6]), 11.34)
    assert check.correction[0] == pytest.approx(0.0, abs=1e-9)
    assert check.inflation is not None


def test_no_target_is_too_few():
    empty = CurveTarget(np.zeros(0, int), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 2)),
                        np.zeros(0))
    res = align(_scan(np.random.default_rng(0)), NOISE_M**2, TRUE, empty)
    assert res.status == "too_few" and res.pairs == 0


def test_scan_to_scan_point_to_line_recovers_the_motion():
    """The same room scanned densely from two poses 0.5 m / 8 deg apart: aligning the
    second scan against the first scan's points recovers the second pose."""
    rng = np.random.default_rng(3)
    dense = np.radians(np.linspace(-90, 90, 181))
    second = TRUE + np.array([0.5, 0.1, math.radians(8.0)])

    def scan(pose):
        z = _ranges(pose, dense)
        ok = np.isfinite(z)
        return body_points(np.zeros((ok.sum(), 2)), dense[ok],
                           z[ok] + NOISE_M * rng.standard_normal(ok.sum()))

    reference = PointTarget(to_world(TRUE, scan(TRUE)))
    res = align(scan(second), NOISE_M**2, TRUE, reference,
                AlignSettings(window_start_m=1.0, window_end_m=0.1, max_iterations=15))
    assert res.ok
    e = res.pose - second
    assert math.hypot(e[0], e[1]) < 0.02 and abs(e[2]) < math.radians(0.5)


def test_prior_check_passes_a_consistent_prediction_and_inflates_an_overconfident_one():
    target = _room_target()
    res = align(_scan(np.random.default_rng(1)), NOISE_M**2, TRUE, target)
    prior = TRUE + np.array([0.05, 0.0, 0.0])
    loose = check_prior(res, prior, np.diag([0.1**2, 0.1**2, 0.05**2]), 11.34)
    assert loose.inflation is None and loose.mahalanobis2 < 11.34
    tight = check_prior(res, prior, np.diag([0.005**2, 0.005**2, 0.001**2]), 11.34)
    assert tight.inflation is not None and tight.mahalanobis2 > 11.34
    # after the inflation the discrepancy is within one standard deviation
    P = np.diag([0.005**2, 0.005**2, 0.001**2]) + tight.inflation
    assert check_prior(res, prior, P, 11.34).mahalanobis2 < 1.0


def test_map_alignment_in_the_filter_recovers_what_the_iterated_update_alone_does_not():
    """A prior 0.5 m and 15 deg off the known room (the iterated update of issue 14 was
    shown on 0.25 m / 8 deg): with scan_alignment = "map" one scan lands on the pose."""
    offset = np.array([0.5, -0.35, math.radians(15.0)])
    without = _pose_error_after_one_scan(4, offset)
    with_alignment = _pose_error_after_one_scan(4, offset, scan_alignment="map")
    assert with_alignment < 0.02
    assert without > 5 * with_alignment


def test_scan_alignment_needs_a_statistical_association():
    with pytest.raises(ConfigError, match="scan_alignment"):
        SlamConfig(scan_alignment="map")
    with pytest.raises(ConfigError, match="scan_alignment"):
        SlamConfig(association="mahalanobis", scan_alignment="icp")
    PolySlam(SlamConfig(association="mahalanobis", scan_alignment="map"))


def test_prediction_by_the_odometry_increment_equals_the_wheel_steps():
    """odometry_increment + predict_increment (one prediction) gives the pose, pose
    covariance and pose-map cross terms of the same wheel travels predicted step by step."""
    cfg = SlamConfig()
    wheels = np.array([[-0.05, 0.05], [0.8, 0.8], [0.02, -0.02]])
    a, b = PolySlam(cfg), PolySlam(cfg)
    for s in (a, b):
        s.insert_line((0.0, 2.0), (4.0, 2.0), c0_var=1e-4)
        s.ekf.pose[:] = (0.3, -0.2, 0.7)
        s.ekf.P[:3, 3] = s.ekf.P[3, :3] = (1e-6, -2e-6, 1e-7)
    for dl, dr in wheels:
        a.step(float(dl), float(dr), np.full(cfg.n_sensors, np.nan))
    b.predict_increment(*b.odometry_increment(wheels))
    assert b.ekf.pose == pytest.approx(a.ekf.pose, abs=1e-12)
    # the per-step W and quantisation noise enter the same way in both
    assert b.ekf.P == pytest.approx(a.ekf.P, rel=1e-9, abs=1e-15)


def test_fusion_of_odometry_and_a_degenerate_alignment_only_corrects_what_it_constrains():
    from slam_core.scan_align import fuse_increment

    target = CurveTarget(np.array([0]), np.array([0.0]), np.array([[0.0, 0.0, 0.0]]),
                         np.array([[-50.0, 50.0]]), np.array([2.0]))
    angles = np.radians(np.linspace(20, 160, 25))
    pts = body_points(np.zeros((25, 2)), angles, 2.0 / np.sin(angles))  # true pose 0
    odo = np.array([0.05, 0.03, math.radians(1.0)])
    C = np.diag([0.03**2, 0.03**2, math.radians(1.5) ** 2])
    res = align(pts, NOISE_M**2, odo, target)
    fused, cov, used = fuse_increment(odo, C, res, 16.27)
    assert used
    assert fused[0] == pytest.approx(odo[0], abs=1e-3)       # along the wall: the wheels
    assert abs(fused[1]) < 0.005 and abs(fused[2]) < math.radians(0.2)
    assert cov[0, 0] == pytest.approx(C[0, 0], rel=0.05)
    assert cov[1, 1] < 0.1 * C[1, 1] and cov[2, 2] < 0.1 * C[2, 2]
    # an alignment 0.5 m away from a tight odometry is refused, the odometry kept
    far = align(pts, NOISE_M**2, np.array([0.0, 0.5, 0.0]), target)
    kept, kept_cov, used = fuse_increment(np.array([0.0, 0.5, 0.0]), np.diag([1e-4] * 3),
                                          far, 16.27)
    assert not used and kept[1] == 0.5 and kept_cov[1, 1] == 1e-4
