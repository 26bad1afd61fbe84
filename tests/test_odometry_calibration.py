"""The odometry calibration (a, b, s) at the end of the EKF state: its prediction against
the textbook F P F^T + Q with numerical Jacobians, the storage moves of landmark insertion
and removal, snapshots, and what it is for: a dead-reckoning covariance that covers a
robot's constant wheel errors."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from firmware_bridge.simulation import dead_reckoning, run_single
from mock_hw.world import load_world
from slam_core.config import ConfigError, SlamConfig, validate
from slam_core.ekf import PolyEKF
from slam_core.geometry import wrap_angle
from slam_core.slam import PolySlam
from slam_core.snapshot import SnapshotError, slam_from_plain, slam_to_plain

WHEELBASE_M = 0.0884
CAL_STD = (0.002, 0.01, 0.005)


def calibrated_filter(rng: np.random.Generator, n: int, consider: bool = False) -> PolyEKF:
    ekf = PolyEKF(20, rng.normal(size=3), np.diag([0.01, 0.01, 0.001]), CAL_STD,
                  calibration_consider=consider)
    for _ in range(n):
        ekf.add_landmark(rng.normal(), rng.normal(size=3) * 0.3, 0.02)
    A = rng.normal(size=(ekf.dim, ekf.dim)) * 0.05
    ekf.P[:, :] = A @ A.T + np.eye(ekf.dim) * 0.01
    ekf.calibration[:] = rng.normal(size=3) * 0.01
    return ekf


def motion(state: np.ndarray, wheels: np.ndarray) -> np.ndarray:
    """The calibrated motion model written out once more: pose of (pose, a, b, s), (dl, dr)."""
    x1, x2, th, a, b, s = state
    dl, dr = wheels[0] * (1 + s) * (1 - a / 2), wheels[1] * (1 + s) * (1 + a / 2)
    ds, dth = 0.5 * (dl + dr), (dr - dl) / (WHEELBASE_M * (1 + b))
    return np.array([x1 + ds * math.cos(th + dth / 2), x2 + ds * math.sin(th + dth / 2),
                     th + dth])


def numeric_jacobian(f, x: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    cols = [(f(x + e) - f(x - e)) / (2 * eps) for e in np.eye(len(x)) * eps]
    return np.stack(cols, 1)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(0, 8),
       dl=st.floats(-0.06, 0.06), dr=st.floats(-0.06, 0.06))
@example(seed=6, n=0, dl=0.03125, dr=-0.03125)  # heading wraps past -pi
def test_calibrated_predict_is_the_textbook_one(seed, n, dl, dr):
    rng = np.random.default_rng(seed)
    ekf = calibrated_filter(rng, n)
    x, P = ekf.x.copy(), ekf.P.copy()
    i_cal = 3 + n
    ekf.predict(dl, dr, WHEELBASE_M, (1e-3, 2e-3), (1e-3, 1e-3, 1e-4))
    state = np.r_[x[:3], x[i_cal:]]
    wheels = np.array([dl, dr])
    F = np.eye(ekf.dim)
    J = numeric_jacobian(lambda v: motion(v, wheels), state)
    F[:3, :3], F[:3, i_cal:] = J[:, :3], J[:, 3:]
    G = numeric_jacobian(lambda w: motion(state, w), wheels)
    Q = np.zeros((ekf.dim, ekf.dim))
    Q[:3, :3] = G @ np.diag([1e-6, 4e-6]) @ G.T + np.diag([1e-6, 1e-6, 1e-8])
    expected = motion(state, wheels)
    np.testing.assert_allclose(ekf.x[:2], expected[:2], atol=1e-12)
    # the filter keeps the heading in [-pi, pi]; the textbook model does not wrap it
    assert abs(wrap_angle(ekf.x[2] - expected[2])) < 1e-12
    assert -math.pi <= ekf.x[2] <= math.pi
    np.testing.assert_allclose(ekf.P, F @ P @ F.T + Q, atol=1e-9)
    np.testing.assert_allclose(ekf.P[3:, 3:], P[3:, 3:], atol=0)
    np.testing.assert_allclose(ekf.x[3:], x[3:], atol=0)


def test_without_calibration_error_the_prediction_is_the_plain_one():
    rng = np.random.default_rng(5)
    plain = PolyEKF(10, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]))
    cal = PolyEKF(10, np.zeros(3), np.diag([1e-4, 1e-4, 1e-5]), (0.0, 0.0, 0.0))
    for ekf in (plain, cal):
        ekf.add_landmark(1.0, np.array([0.1, 0.2, 0.3]), 0.01)
    for dl, dr in rng.uniform(-0.05, 0.06, size=(50, 2)):
        for ekf in (plain, cal):
            ekf.predict(dl, dr, WHEELBASE_M, (abs(dl) * 0.01, abs(dr) * 0.01), (1e-3,) * 3)
    np.testing.assert_allclose(cal.x[:4], plain.x, atol=1e-12)
    np.testing.assert_allclose(cal.P[:4, :4], plain.P, atol=1e-12)
    np.testing.assert_array_equal(cal.P[4:, :], 0.0)


def test_landmarks_come_and_go_with_the_calibration_kept_last():
    rng = np.random.default_rng(7)
    ekf = calibrated_filter(rng, 5)
    P, x = ekf.P.copy(), ekf.x.copy()
    G = np.array([0.1, -0.2, 0.3])
    slot = ekf.add_landmark(1.5, G, 0.04)
    assert slot == 5 and ekf.dim == 3 + 6 + 3
    old = list(range(8)) + [9, 10, 11]  # new index of each old entry: calibration shifted
    np.testing.assert_array_equal(ekf.P[np.ix_(old, old)], P)
    np.testing.assert_array_equal(ekf.x[old], x)
    np.testing.assert_allclose(ekf.P[8, old], G @ P[:3])
    assert ekf.P[8, 8] == pytest.approx(G @ P[:3, :3] @ G + 0.04)
    # remove slot 1: the last landmark (slot 5, index 8) moves into index 4
    Pn, xn = ekf.P.copy(), ekf.x.copy()
    assert ekf.remove_landmark(1) == 5
    order = [0, 1, 2, 3, 8, 5, 6, 7, 9, 10, 11]
    np.testing.assert_array_equal(ekf.P, Pn[np.ix_(order, order)])
    np.testing.assert_array_equal(ekf.x, xn[order])
    np.testing.assert_array_equal(ekf.calibration, x[-3:])


def test_a_snapshot_keeps_the_calibration_and_refuses_the_other_layout():
    cfg = SlamConfig(odometry_calibration=True)
    slam = PolySlam(cfg)
    slam.insert_line(np.array([0.0, 1.0]), np.array([2.0, 1.0]))
    slam.ekf.calibration[:] = (0.001, -0.004, 0.002)
    for _ in range(20):
        slam.step(0.05, 0.051, np.full(cfg.n_sensors, np.nan))
    back = slam_from_plain(slam_to_plain(slam), cfg)
    np.testing.assert_array_equal(back.ekf.x, slam.ekf.x)
    np.testing.assert_array_equal(back.ekf.P, slam.ekf.P)
    np.testing.assert_array_equal(back.ekf.calibration, (0.001, -0.004, 0.002))
    # the same snapshot under a configuration without calibration has 3 values too many
    # for its landmark arrays: refused, named
    with pytest.raises(SnapshotError, match="lm"):
        slam_from_plain(slam_to_plain(slam), replace(cfg, odometry_calibration=False))


def test_dead_reckoning_covariance_covers_constant_wheel_errors():
    """The honest world draws a wheel mismatch, wheelbase and scale error per robot and
    run; without them in the state the odometry covariance grows like a random walk and
    the time-averaged NEES of dead reckoning is far above 3; with them it is near 3."""
    world = load_world("paper")
    base = SlamConfig()
    cal = replace(base, odometry_calibration=True)
    nees = {False: [], True: []}
    for seed in range(12):
        for with_cal, cfg in ((False, base), (True, cal)):
            run = dead_reckoning(world, "r2", seed, cfg)
            nees[with_cal].append(float(np.mean(run.nees)))
    plain, calibrated = np.mean(nees[False]), np.mean(nees[True])
    # chi^2 (3 dof) band of a 12-run average of time-averaged NEES, generously: [1, 6]
    assert 1.0 < calibrated < 6.0, nees[True]
    assert plain > 2 * calibrated, (plain, calibrated)


def schmidt_reference(x: np.ndarray, P: np.ndarray, H: np.ndarray, y: np.ndarray,
                      R: np.ndarray, considered: slice) -> tuple[np.ndarray, np.ndarray]:
    """The Schmidt-Kalman update written from the textbook: the optimal gain with its
    considered rows zeroed, and the Joseph form (valid for any gain)."""
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    K[considered] = 0.0
    A = np.eye(len(x)) - K @ H
    return x + K @ y, A @ P @ A.T + K @ R @ K.T


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 6), k=st.integers(1, 5))
def test_considered_calibration_is_the_schmidt_update(seed, n, k):
    rng = np.random.default_rng(seed)
    ekf = calibrated_filter(rng, n, consider=True)
    ekf.x[2] = 0.3  # away from the wrap
    x, P = ekf.x.copy(), ekf.P.copy()
    H_pose, H_c0 = rng.normal(size=(k, 3)), rng.normal(size=k)
    slots = rng.integers(0, n, size=k)
    y, R = rng.normal(size=k) * 0.01, np.full(k, 1e-3)
    ekf.update(y, H_pose, H_c0, slots, R)
    H = np.zeros((k, ekf.dim))
    H[:, :3] = H_pose
    H[np.arange(k), 3 + slots] = H_c0
    cal = ekf.considered
    assert cal == slice(3 + n, 6 + n)
    x_ref, P_ref = schmidt_reference(x, P, H, y, np.diag(R), cal)
    np.testing.assert_allclose(ekf.x, x_ref, atol=1e-12)
    np.testing.assert_allclose(ekf.P, P_ref, atol=1e-12)
    np.testing.assert_array_equal(ekf.x[cal], x[cal])
    np.testing.assert_array_equal(ekf.P[cal, cal], P[cal, cal])


def test_considered_calibration_keeps_the_plain_estimate_and_an_honest_covariance():
    """With the calibration considered, a whole run's pose estimate is the uncalibrated
    filter's up to the gains (a larger pose covariance weighs the map more), the calibration
    estimate stays at the nominal wheels, and dead reckoning's covariance is the estimating
    filter's (no update: Schmidt and full estimation are the same)."""
    world = load_world("paper")
    cal = SlamConfig(odometry_calibration=True)
    consider = replace(cal, calibration_consider=True)
    for seed in range(3):
        a = dead_reckoning(world, "r2", seed, cal)
        b = dead_reckoning(world, "r2", seed, consider)
        np.testing.assert_array_equal(a.nees, b.nees)
    seen = []
    run = run_single(world, "r2", 0, consider, on_step=lambda agent: seen.append(
        (agent.slam.ekf.x.copy(), agent.slam.ekf.P[-3:, -3:].copy())))
    assert len({len(x) for x, _ in seen}) > 1, "the run added landmarks"
    assert run.ate_rmse_m < run.dead_reckoning_ate_rmse_m * 1.5
    prior = np.diag(np.square(CAL_STD))
    for x, P_cal in seen:  # no range moved the calibration or shrank its variance
        np.testing.assert_array_equal(x[-3:], 0.0)
        np.testing.assert_allclose(P_cal, prior, rtol=1e-12, atol=1e-18)
    with pytest.raises(ConfigError, match="calibration_consider"):
        validate(SlamConfig(calibration_consider=True))
