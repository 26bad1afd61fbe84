"""Fusion of a teammate's map by covariance (slam_core.team.fusion via integrate_map_delta).

The statistical tests draw the truth, the two robots' estimates and the detection from
their stated covariances, fuse, and check that the receiver's state is consistent: the
average NEES over many seeds lies in its chi^2 band.  Fusing each received polynomial as
if its transform error were its own (independent) would fail them.
"""

import math

import numpy as np
import pytest

from slam_core.config import SlamConfig
from slam_core.geometry import compose, inverse, transform_points
from slam_core.metrics import nees_band
from slam_core.slam import PolySlam
from slam_core.team import wire
from slam_core.team.exchange import PeerLedger, integrate_map_delta, map_delta_entries
from slam_core.team.transform import detection_between, frame_transform

DET_COV = np.diag([0.02**2, math.radians(1) ** 2, math.radians(1) ** 2])
WALL_VAR = 0.01**2
POSE_COV = np.diag([0.02**2, 0.02**2, math.radians(1.0) ** 2])

# world walls (the receiver j's start frame is the world frame)
SHARED = (np.array([-1.0, 2.0]), np.array([3.0, 2.0]))      # both robots mapped it
ONLY_J = (np.array([-1.5, -1.0]), np.array([2.0, -1.0]))    # j only
ONLY_L = (np.array([4.0, -0.5]), np.array([4.0, 1.8]))      # l only: j learns it


def _true_c0(slam: PolySlam, slot: int, wall: tuple[np.ndarray, np.ndarray]) -> float:
    """The c0 of landmark ``slot`` (its axis and xi_ref) on the true straight ``wall``."""
    a, b = wall
    axis = int(slam.landmarks.axis[slot])
    xi = float(slam.landmarks.xi_ref[slot])
    s = (xi - a[axis]) / (b[axis] - a[axis])
    return float(a[1 - axis] + s * (b[1 - axis] - a[1 - axis]))


def _wall_of(slam: PolySlam, slot: int, walls) -> tuple[np.ndarray, np.ndarray]:
    mid = slam.landmarks.curve_points(slot, slam.ekf.c0[slot], 3)[1]
    def dist(w):
        a, b = w
        e = b - a
        t = np.clip((mid - a) @ e / (e @ e), 0, 1)
        return np.hypot(*(mid - a - t * e))
    return min(walls, key=dist)


def _noisy_wall(rng, wall, frame_pose, turned: bool = False):
    """The wall in a robot's frame, shifted along its normal by N(0, WALL_VAR); ``turned``:
    first turned about its middle so that its slope's error has the variance WALL_VAR (as
    ``insert_line`` states it to a filter with slope states)."""
    a, b = transform_points(inverse(frame_pose), np.array(wall))
    if turned:
        d = b - a
        angle = rng.normal(0.0, math.sqrt(WALL_VAR)) / (1.0 + (min(abs(d[0]), abs(d[1]))
                                                             / max(abs(d[0]), abs(d[1]))) ** 2)
        c, s = math.cos(angle), math.sin(angle)
        mid = 0.5 * (a + b)
        a, b = (np.array([[c, s], [-s, c]]).T @ (np.stack([a, b]) - mid).T).T + mid
    e = (b - a) / np.hypot(*(b - a))
    shift = np.array([-e[1], e[0]]) * rng.normal(0.0, math.sqrt(WALL_VAR))
    return a + shift, b + shift


def _scenario(seed: int, align: bool, angle_rows: bool = False, own_fixed: bool = False,
              keep: list | None = None, config: SlamConfig | None = None):
    rng = np.random.default_rng(seed)
    start_l = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-math.pi, math.pi)])
    now_j = np.array([1.0, 0.5, rng.uniform(-math.pi, math.pi)])
    now_l = now_j + np.array([*rng.uniform(0.6, 1.0, 2) * rng.choice([-1, 1], 2), 0.0])
    now_l[2] = rng.uniform(-math.pi, math.pi)
    slam_j, slam_l = PolySlam(config), PolySlam(config)
    turned = slam_j.ekf.per_landmark == 2
    for wall in (SHARED, ONLY_J):
        slam_j.insert_line(*_noisy_wall(rng, wall, np.zeros(3), turned), WALL_VAR)
    for wall in (SHARED, ONLY_L):
        slam_l.insert_line(*_noisy_wall(rng, wall, start_l, turned), WALL_VAR)
    # estimated poses: truth plus a draw from the stated covariance
    true_j, true_l = now_j, compose(inverse(start_l), now_l)
    for slam, true in ((slam_j, true_j), (slam_l, true_l)):
        slam.ekf.pose[:] = true + rng.multivariate_normal(np.zeros(3), POSE_COV)
        slam.ekf.P[:3, :3] = POSE_COV
    d, a_jl, a_lj = detection_between(now_j, now_l)
    d, a_jl, a_lj = np.array([d, a_jl, a_lj]) + rng.multivariate_normal(np.zeros(3), DET_COV)
    T = frame_transform(slam_j.ekf.pose.copy(), slam_l.ekf.pose.copy(), d, a_jl, a_lj,
                        slam_j.ekf.pose_cov.copy(), POSE_COV, DET_COV)
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    delta = wire.decode(wire.encode(wire.MapDelta("l", 1, 1, entries, ())))
    if keep is not None:  # the receiver's state and the transform before the fusion
        keep += [slam_j.ekf.x.copy(), slam_j.ekf.P.copy(), T]
    report = integrate_map_delta(slam_j, delta, T, POSE_COV, DET_COV, align=align,
                                 angle_rows=angle_rows, own_fixed=own_fixed)
    return slam_j, true_j, report


def _nees(slam: PolySlam, true_pose: np.ndarray) -> tuple[float, int]:
    truth = np.empty(slam.ekf.dim)
    truth[:3] = true_pose
    for slot in range(slam.landmarks.count):
        wall = _wall_of(slam, slot, (SHARED, ONLY_J, ONLY_L))
        q = slam.ekf.index(slot)
        truth[q] = _true_c0(slam, slot, wall)
        if slam.ekf.per_landmark == 2:  # slope states: the wall's slope on the axis
            axis = int(slam.landmarks.axis[slot])
            d = wall[1] - wall[0]
            truth[q + 1] = d[1 - axis] / d[axis]
    e = truth - slam.ekf.x
    e[2] = math.remainder(e[2], 2 * math.pi)
    return float(e @ np.linalg.solve(slam.ekf.P, e)), slam.ekf.dim


@pytest.mark.parametrize("align, angle_rows, own_fixed",
                         [(False, False, False), (True, False, False), (True, True, False),
                          (True, False, True)])
def test_fused_state_is_consistent_over_seeds(align, angle_rows, own_fixed):
    values, dims = [], set()
    fused = created = 0
    for seed in range(100):
        slam, true_pose, report = _scenario(seed, align, angle_rows, own_fixed)
        fused += report.merged
        created += report.created
        value, dim = _nees(slam, true_pose)
        values.append(value / dim)
        dims.add(dim)
    assert fused >= 90 and created >= 90  # the shared wall fused, l's wall inserted
    # mean of NEES/dim over 100 seeds: chi^2 band of its dof (dims differ slightly
    # when the refit splits a curve; the band of the smallest and largest dim is used)
    lo = min(nees_band(d, 100, 0.999)[0] / d for d in dims)
    hi = max(nees_band(d, 100, 0.999)[1] / d for d in dims)
    assert lo <= float(np.mean(values)) <= hi


def test_fused_state_with_slope_states_is_not_over_confident_over_seeds():
    """The same with slope states (slam_core.config.slope_states): a received landmark's
    slope enters with the transform's heading uncertainty and correlations.  One-sided: the
    wire carries no slope variance, so the received slope takes the variance of the
    receiver's refit of the piece instead, which is larger than the sender's here (its
    NEES is ~0.2 of its dof), and the mean NEES/dim lies below the band's lower end."""
    values, dims = [], set()
    created = 0
    for seed in range(100):
        slam, true_pose, report = _scenario(seed, align=True,
                                            config=SlamConfig(slope_states=True))
        created += report.created
        assert slam.ekf.per_landmark == 2
        n = slam.landmarks.count
        np.testing.assert_array_equal(slam.landmarks.shape[:n, -1], slam.ekf.slope)
        value, dim = _nees(slam, true_pose)
        values.append(value / dim)
        dims.add(dim)
    assert created >= 90
    hi = max(nees_band(d, 100, 0.999)[1] / d for d in dims)
    assert float(np.mean(values)) <= hi


def test_fusion_is_what_makes_it_consistent():
    """Counter-check: the same runs scored with the transform's uncertainty left out of
    the new landmarks' variance are over-confident, so the test above can fail."""
    values = []
    for seed in range(100):
        slam, true_pose, _ = _scenario(seed, align=False)
        lm = slam.landmarks
        for slot in range(lm.count):
            if _wall_of(slam, slot, (SHARED, ONLY_J, ONLY_L)) is ONLY_L:
                q = 3 + slot
                slam.ekf.P[q, :] *= 0.0
                slam.ekf.P[:, q] *= 0.0
                slam.ekf.P[q, q] = WALL_VAR
        value, dim = _nees(slam, true_pose)
        values.append(value / dim)
    assert float(np.mean(values)) > nees_band(5, 100, 0.999)[1] / 5


def test_overlap_moves_c0_by_its_weight_and_never_adds_a_duplicate():
    slam_j, slam_l = PolySlam(), PolySlam()
    slam_j.insert_line(np.array([0.0, 1.0]), np.array([2.0, 1.0]), 1e-4)
    # l stands 1 m ahead of j with the same heading: l's wall (0..2, 1.01) is j's (1..3)
    slam_l.insert_line(np.array([0.0, 1.01]), np.array([2.0, 1.01]), 1e-4)
    T = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, math.pi, np.eye(3) * 1e-8,
                        np.eye(3) * 1e-8, np.diag([1e-8, 1e-8, 1e-8]))
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    var_before = slam_j.ekf.P[3, 3]
    report = integrate_map_delta(slam_j, wire.MapDelta("l", 1, 1, entries, ()), T,
                                 np.eye(3) * 1e-8, np.diag([1e-8] * 3), align=False)
    assert report.merged == 1 and report.gated == 0
    # equal variances (plus a misfit floor on the received side): c0 moves toward 1.01,
    # at most half way, and its variance shrinks
    assert 1.002 < slam_j.ekf.x[3] <= 1.005 + 1e-9
    assert slam_j.ekf.P[3, 3] < var_before
    # the part of l's wall beyond j's (2..3) is a new landmark; over 0..2 only j's stays
    assert report.created >= 1
    for slot in range(1, slam_j.landmarks.count):
        lo, hi = slam_j.landmarks.domain[slot]
        assert lo >= 1.85 and hi > 2.9


def test_a_received_wall_far_off_is_gated_not_fused():
    slam_j, slam_l = PolySlam(), PolySlam()
    slam_j.insert_line(np.array([0.0, 1.0]), np.array([2.0, 1.0]), 1e-6)
    slam_l.insert_line(np.array([-1.0, 1.09]), np.array([1.0, 1.09]), 1e-6)
    T = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, math.pi, np.eye(3) * 1e-8,
                        np.eye(3) * 1e-8, np.diag([1e-8] * 3))
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    c0 = float(slam_j.ekf.x[3])
    report = integrate_map_delta(slam_j, wire.MapDelta("l", 1, 1, entries, ()), T,
                                 np.eye(3) * 1e-8, np.diag([1e-8] * 3), align=False)
    assert report.gated == 1 and report.merged == 0
    assert slam_j.ekf.x[3] == c0


def test_own_fixed_never_moves_our_estimate_and_still_calibrates_the_transform():
    """own_fixed (Schmidt update): over 30 drawn scenarios our pose and landmarks, and
    their covariance, are bit for bit as before, yet the fused overlap shrinks the
    transform's heading variance (what the new curve is inserted with) against the
    detection's; without own_fixed the same overlaps move our estimate."""
    shrink, moved = [], 0
    for seed in range(30):
        keep: list = []
        slam, _, report = _scenario(seed, align=True, own_fixed=True, keep=keep)
        x0, P0, T = keep
        assert report.merged >= 1 and report.created >= 1
        n = len(x0)
        assert np.array_equal(slam.ekf.x[:n], x0)
        assert np.array_equal(slam.ekf.P[:n, :n], P0)
        J = T.jac_pose_j
        prior = J @ P0[:3, :3] @ J.T + T.jac_pose_l @ POSE_COV @ T.jac_pose_l.T \
            + T.jac_detection @ DET_COV @ T.jac_detection.T
        shrink.append(report.transform_cov[2, 2] / prior[2, 2])
        keep = []
        slam, _, _ = _scenario(seed, align=True, own_fixed=False, keep=keep)
        moved += not np.array_equal(slam.ekf.x[:n], keep[0])
    assert max(shrink) < 1.0 and float(np.median(shrink)) < 0.95
    assert moved == 30
