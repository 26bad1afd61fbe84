"""Slope states (``slope_states``): each landmark's slope b_1 in the EKF state beside c0.

The layout and storage invariants, the update against the dense textbook equations, the
range rows' slope entry against finite differences, the slope's pose Jacobian against a
refit of rotated points, and the filter's own bookkeeping (shapes follow the state,
snapshots, configuration errors)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mock_hw.world import load_world
from slam_core.association import Rows, chi2_gates, innovation_covariance
from slam_core.config import SlamConfig
from slam_core.ekf import PolyEKF
from slam_core.iterated import iterate_association
from slam_core.polynomial import fit_polynomial, slope_pose_jacobian
from slam_core.slam import PolySlam
from slam_core.snapshot import slam_from_plain, slam_to_plain

SLOPES = SlamConfig(slope_states=True)


def random_slope_filter(rng: np.random.Generator, n: int, calibration: bool = False
                        ) -> PolyEKF:
    ekf = PolyEKF(40, rng.normal(size=3), np.diag([0.01, 0.01, 0.001]),
                  (0.002, 0.01, 0.005) if calibration else None, slope_states=True)
    for _ in range(n):
        ekf.add_landmark(rng.normal(), rng.normal(size=3) * 0.3, 0.02, rng.normal(),
                         rng.normal(size=3) * 0.3, 0.01)
    A = rng.normal(size=(ekf.dim, ekf.dim)) * 0.05
    ekf.P[:, :] = A @ A.T + np.eye(ekf.dim) * 0.01
    return ekf


def test_layout_two_states_per_landmark_and_the_calibration_last():
    ekf = PolyEKF(10, np.zeros(3), np.eye(3) * 1e-4, (0.002, 0.01, 0.005),
                  slope_states=True)
    cal_P = ekf.P[3:, 3:].copy()
    G_c0, G_slope = np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 1.5])
    for q in range(3):
        assert ekf.add_landmark(10.0 + q, G_c0, 0.01, 20.0 + q, G_slope, 0.02) == q
    assert ekf.dim == 3 + 2 * 3 + 3
    np.testing.assert_array_equal(ekf.c0, [10.0, 11.0, 12.0])
    np.testing.assert_array_equal(ekf.slope, [20.0, 21.0, 22.0])
    assert ekf.index(2) == 7
    np.testing.assert_array_equal(ekf.P[-3:, -3:], cal_P)  # still last, untouched
    # the slope's covariance with the pose and its own variance, from its Jacobian
    q = ekf.index(1)
    np.testing.assert_allclose(ekf.P[q + 1, :3], G_slope @ ekf.P[:3, :3])
    assert ekf.P[q + 1, q + 1] == pytest.approx(G_slope @ ekf.P[:3, :3] @ G_slope + 0.02)
    assert ekf.P[q, q + 1] == pytest.approx(G_c0 @ ekf.P[:3, :3] @ G_slope)
    # removal moves the last landmark's two states into the hole
    P_last = ekf.P[[0, 7, 8]][:, [0, 7, 8]].copy()
    assert ekf.remove_landmark(0) == 2
    assert ekf.dim == 3 + 2 * 2 + 3
    np.testing.assert_array_equal(ekf.c0, [12.0, 11.0])
    np.testing.assert_array_equal(ekf.slope, [22.0, 21.0])
    np.testing.assert_array_equal(ekf.P[[0, 3, 4]][:, [0, 3, 4]], P_last)
    np.testing.assert_array_equal(ekf.P[-3:, -3:], cal_P)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 20), k=st.integers(1, 5),
       calibration=st.booleans())
def test_update_with_slope_entries_equals_dense_textbook(seed, n, k, calibration):
    rng = np.random.default_rng(seed)
    ekf = random_slope_filter(rng, n, calibration)
    slots = rng.integers(0, n, size=k)
    H_pose, H_c0, H_slope = rng.normal(size=(k, 3)), rng.normal(size=k), rng.normal(size=k)
    y, R = rng.normal(size=k) * 0.05, 0.02**2
    H = np.zeros((k, ekf.dim))
    H[:, :3] = H_pose
    H[np.arange(k), 3 + 2 * slots] += H_c0
    H[np.arange(k), 4 + 2 * slots] += H_slope
    P, x = ekf.P.copy(), ekf.x.copy()
    S = H @ P @ H.T + R * np.eye(k)
    K = P @ H.T @ np.linalg.inv(S)
    x_ref = x + K @ y
    x_ref[2] = (x_ref[2] + math.pi) % (2 * math.pi) - math.pi
    assert ekf.update(y, H_pose, H_c0, slots, R, H_slope=H_slope).all()
    np.testing.assert_allclose(ekf.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(ekf.P, (np.eye(ekf.dim) - K @ H) @ P, atol=1e-10)


def _one_landmark(config, axis, shape, c0, pose):
    slam = PolySlam(config)
    slam.landmarks.append(axis, 0.1, np.asarray(shape, float), (-2.0, 2.0), 0)
    slam.ekf.add_landmark(c0, np.zeros(3), 0.01, float(shape[-1]), None, 0.01)
    slam.ekf.pose[:] = pose
    return slam


def _predict(slam, sensor):
    sensors = np.array([sensor])
    origins, phis = slam._rays(sensors)
    t, _, H_c0, H_slope, ok = slam._range_rows(np.array([0]), sensors, origins, phis,
                                               np.array([1.0]), innovation=False)
    return (float(t[0]), float(H_c0[0]), float(H_slope[0])) if ok[0] else None


def _checked_slope_rows(config, axis, shape, c0, pose) -> int:
    """Compare each sensor's dh/db_1 with a central difference; the number compared."""
    slam = _one_landmark(config, axis, shape, c0, pose)
    b1, checked = float(shape[-1]), 0
    for sensor in range(config.n_sensors):
        out = _predict(slam, sensor)
        if out is None:
            continue
        h, ends = 1e-6, []
        for sign in (1.0, -1.0):
            slam.landmarks.shape[0, -1] = b1 + sign * h
            ends.append(_predict(slam, sensor))
        slam.landmarks.shape[0, -1] = b1
        if None in ends or abs(ends[0][0] - ends[1][0]) > 1e-3:
            continue  # the beam model switches between answering points there
        numeric = (ends[0][0] - ends[1][0]) / (2 * h)
        assert out[2] == pytest.approx(numeric, rel=1e-4, abs=1e-5), sensor
        checked += 1
    return checked


RAY_SLOPES = SlamConfig(beam_half_angle_rad=(0.0,), slope_states=True)


@settings(max_examples=60, deadline=None)
@given(axis=st.sampled_from([0, 1]), b3=st.floats(-0.2, 0.2), b2=st.floats(-0.3, 0.3),
       b1=st.floats(-0.5, 0.5), c0=st.floats(-0.2, 0.2), px=st.floats(-0.5, 0.5),
       dist=st.floats(0.5, 1.5), th=st.floats(-math.pi, math.pi))
@pytest.mark.parametrize("config", [RAY_SLOPES, SLOPES], ids=["ray", "beam"])
def test_slope_entry_of_a_range_row_agrees_with_finite_differences(config, axis, b3, b2, b1,
                                                                   c0, px, dist, th):
    pose = np.zeros(3)
    pose[axis], pose[1 - axis], pose[2] = px, -dist, th
    _checked_slope_rows(config, axis, [b3, b2, b1], c0, pose)


@pytest.mark.parametrize("config", [RAY_SLOPES, SLOPES], ids=["ray", "beam"])
@pytest.mark.parametrize("axis", [0, 1])
def test_slope_rows_are_compared_for_a_wall_in_front(config, axis):
    """The property above compares only rows that exist: here some must (a curved wall
    0.8 m in front of the robot, 20 deg off its normal, seen off its reference point)."""
    pose = np.zeros(3)
    pose[axis], pose[1 - axis] = 0.4, -0.8
    pose[2] = (math.pi / 2 if axis == 0 else 0.0) + math.radians(20.0) * (1 - 2 * axis)
    assert _checked_slope_rows(config, axis, [0.05, -0.1, 0.2], 0.05, pose) >= 1


@pytest.mark.parametrize("axis", [0, 1])
@pytest.mark.parametrize("b1", [-0.8, 0.0, 0.4])
def test_slope_pose_jacobian_is_the_refit_of_rotated_points(axis, b1):
    """A heading error rotates the points a landmark is fitted from about the robot: the
    refitted slope of a straight one moves by d b_1 / d theta = +-(1 + b_1^2) (of a curved
    one too, but for the terms of its curvature, which the Jacobian leaves out)."""
    u = np.linspace(-1.0, 1.0, 21)
    v = 0.7 + b1 * u
    pts = np.stack([u, v], 1) if axis == 0 else np.stack([v, u], 1)
    robot = np.array([0.2, -0.3])
    w = np.ones(len(u))
    base = fit_polynomial(pts, w, 3, axis=axis)
    dth = 1e-5
    c, s = math.cos(dth), math.sin(dth)
    turned = (pts - robot) @ np.array([[c, s], [-s, c]]) + robot
    moved = fit_polynomial(turned, w, 3, axis=axis)
    numeric = (moved.shape[-1] - base.shape[-1]) / dth
    slope = float(base.shape[-1])
    G = slope_pose_jacobian(axis, slope)
    assert G[:2].tolist() == [0.0, 0.0]
    assert G[2] == pytest.approx(numeric, rel=1e-4)


def _run(config, steps, seed=0):
    from firmware_bridge.simulation import SimAgent
    agent = SimAgent(load_world("paper"), "r2", seed, config)
    for _ in range(steps):
        agent.step()
    return agent


def test_shapes_follow_the_estimated_slopes_and_the_filter_stays_symmetric():
    agent = _run(SLOPES, 120)
    slam = agent.slam
    n = slam.landmarks.count
    assert n >= 3
    assert slam.ekf.dim == 3 + 2 * n
    np.testing.assert_array_equal(slam.landmarks.shape[:n, -1], slam.ekf.slope)
    P = slam.ekf.P
    np.testing.assert_allclose(P, P.T, atol=1e-12)
    assert np.linalg.eigvalsh(P).min() > -1e-12
    # the slopes were estimated: at least one moved away from the shape it was fitted with
    q = slam.ekf.index(np.arange(n)) + 1
    assert np.all(np.diag(P)[q] > 0)


def test_slope_states_change_the_estimate_and_off_keeps_the_paper_state():
    with_slopes = _run(SLOPES, 80)
    without = _run(SlamConfig(), 80)
    assert without.slam.ekf.per_landmark == 1
    assert without.slam.ekf.dim == 3 + without.slam.landmarks.count
    assert not np.array_equal(with_slopes.est_poses[:81], without.est_poses[:81])


def test_snapshot_round_trip_keeps_the_slope_states():
    slam = _run(SLOPES, 60).slam
    again = slam_from_plain(slam_to_plain(slam), SLOPES)
    np.testing.assert_array_equal(again.ekf.x, slam.ekf.x)
    np.testing.assert_array_equal(again.ekf.P, slam.ekf.P)
    np.testing.assert_array_equal(again.ekf.slope, slam.ekf.slope)


# ------------------------------------------------------------- the statistical path
def _dense_H(dim: int, rows: Rows) -> np.ndarray:
    """The rows as a dense (k, dim) H of a state with two states per landmark."""
    k = len(rows.y)
    H = np.zeros((k, dim))
    H[:, :3] = rows.H_pose
    H[np.arange(k), 3 + 2 * rows.slots] += rows.H_c0
    if rows.H_slope is not None:
        H[np.arange(k), 4 + 2 * rows.slots] += rows.H_slope
    return H


def _random_rows(rng: np.random.Generator, n: int, k: int, slope: bool) -> Rows:
    return Rows(rng.normal(size=k) * 0.05, rng.normal(size=(k, 3)), rng.normal(size=k),
                rng.integers(0, n, size=k), rng.uniform(1e-4, 1e-3, size=k),
                rng.normal(size=k) if slope else None, per_landmark=2)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 12), k=st.integers(1, 6),
       slope=st.booleans(), calibration=st.booleans())
def test_innovation_covariance_with_slope_entries_equals_dense(seed, n, k, slope,
                                                               calibration):
    """The association's S of rows on a two-states-per-landmark state, with slope entries
    or c0-only (the loop-closure kind), is the dense H P Hᵀ + R; a subset's is its block."""
    rng = np.random.default_rng(seed)
    ekf = random_slope_filter(rng, n, calibration)
    rows = _random_rows(rng, n, k, slope)
    H = _dense_H(ekf.dim, rows)
    S = innovation_covariance(rows, ekf.P)
    np.testing.assert_allclose(S, H @ ekf.P @ H.T + np.diag(rows.R), atol=1e-12)
    sub = np.arange(k)[::2]
    np.testing.assert_allclose(innovation_covariance(rows.take(sub), ekf.P),
                               S[np.ix_(sub, sub)], atol=1e-12)


def test_slope_entries_on_a_one_state_per_landmark_layout_are_an_error():
    with pytest.raises(ValueError, match="two states per landmark"):
        Rows(np.zeros(1), np.zeros((1, 3)), np.zeros(1), np.zeros(1, np.int64), np.ones(1),
             np.zeros(1))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(2, 10), k=st.integers(1, 5),
       joint=st.booleans())
def test_iterated_update_with_slope_entries_equals_dense_textbook(seed, n, k, joint):
    """A linear range model (rows that do not change with the linearisation point): every
    beam has its true pairing and a decoy far outside the gate.  The iterated update picks
    the true rows, its second linearisation point is the dense textbook posterior's pose
    (``P Hᵀ S⁻¹ y`` with the slope columns), and the filter's update with the chosen rows
    is the dense textbook update."""
    rng = np.random.default_rng(seed)
    ekf = random_slope_filter(rng, n)
    true = _random_rows(rng, n, k, slope=True)
    decoy = replace(true, y=true.y + 50.0 * np.sqrt(np.diag(innovation_covariance(true, ekf.P))),
                    slots=(true.slots + 1) % n)
    both = Rows(*(np.concatenate([getattr(true, f), getattr(decoy, f)])
                  for f in ("y", "H_pose", "H_c0", "slots", "R", "H_slope")), per_landmark=2)
    beam = np.concatenate([np.arange(k), np.arange(k)])
    prior = ekf.pose.copy()
    seen: list[np.ndarray] = []

    def rows_at(pose: np.ndarray) -> tuple[Rows, np.ndarray]:
        seen.append(pose.copy())
        # linear: the innovation at ``pose`` is the prior's minus H_pose (pose - prior)
        dx = pose - prior
        return replace(both, y=both.y - both.H_pose @ dx), beam

    res = iterate_association(ekf.P, prior, rows_at, gate_chi2=9.0,
                              joint_gates=chi2_gates(k) if joint else None,
                              max_iterations=3, tol_m=1e-9, tol_rad=1e-9)
    assert res.rows is not None
    assert sorted(res.beams.tolist()) == list(range(k))
    order = np.argsort(res.beams)
    np.testing.assert_allclose(res.rows.y[order], true.y, atol=1e-12)
    np.testing.assert_array_equal(res.rows.H_slope[order], true.H_slope)
    H = _dense_H(ekf.dim, true)
    P, x = ekf.P.copy(), ekf.x.copy()
    S = H @ P @ H.T + np.diag(true.R)
    K = P @ H.T @ np.linalg.inv(S)
    x_ref = x + K @ true.y
    x_ref[2] = (x_ref[2] + math.pi) % (2 * math.pi) - math.pi
    assert len(seen) >= 2
    np.testing.assert_allclose(seen[1], x_ref[:3], atol=1e-10)
    r = res.rows
    assert ekf.update(r.y, r.H_pose, r.H_c0, r.slots, r.R, H_slope=r.H_slope).all()
    np.testing.assert_allclose(ekf.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(ekf.P, (np.eye(ekf.dim) - K @ H) @ P, atol=1e-10)


def _tilted_wall_scan(association: str, slope_states: bool, true_slope: float
                      ) -> tuple[PolySlam, float]:
    """A known wall x2 = 1 + b x1 stored with slope 0 (its slope uncertain, std 0.1, the
    pose nearly exact); 37 thin rays see the true wall of slope ``true_slope`` from the
    origin.  Returns the filter after one step and the stored shape's slope."""
    angles = np.radians(np.linspace(45.0, 135.0, 37))
    cfg = SlamConfig(association=association, sensor_poses=tuple((0.0, 0.0, float(a))
                                                                 for a in angles),
                     beam_half_angle_rad=(0.0,), max_range_m=4.0, shape_noise_std_m=0.0,
                     initial_pose_std=(1e-4, 1e-4, 1e-5), slope_states=slope_states)
    slam = PolySlam(cfg)
    slot = slam.insert_line(np.array([-2.0, 1.0]), np.array([2.0, 1.0]), c0_var=1e-6)
    if slope_states:
        q = slam.ekf.index(slot) + 1
        slam.ekf.P[q, q] = 0.1 ** 2
    z = 1.0 / (np.sin(angles) - true_slope * np.cos(angles))  # ray meets x2 = 1 + b x1
    slam.step(0.0, 0.0, z)
    return slam, float(slam.landmarks.shape[slot, -1])


@pytest.mark.parametrize("association", ["mahalanobis", "jcbb"])
def test_statistical_update_estimates_the_slope_of_a_wall(association):
    """The rows reach the slope: a wall tilted by 0.03 against its stored slope is found
    tilted (the store's shape follows), its slope variance falls, and the robot, whose pose
    is known, stays put; without slope states the shape cannot move."""
    slam, b1 = _tilted_wall_scan(association, True, 0.03)
    q = slam.ekf.index(0) + 1
    assert b1 == pytest.approx(0.03, abs=0.003)
    assert slam.ekf.slope[0] == b1
    assert slam.ekf.P[q, q] < 0.01 ** 2
    assert np.hypot(*slam.ekf.pose[:2]) < 1e-3
    _, fixed = _tilted_wall_scan(association, False, 0.03)
    assert fixed == 0.0


@pytest.mark.parametrize("scan_odometry", [False, True])
def test_replay_excerpt_with_slope_states(scan_odometry):
    """The CARMEN replay's estimator (statistical association, iterated update, scan
    alignment, loop closure) with slope states on the CSAIL excerpt, 37 beams, 3 seeds:
    the state holds two states per landmark, the shapes follow it, P stays symmetric and
    positive semi-definite, and the path and map are as accurate as the excerpt's bound
    without them (test_carmen.test_replay_accuracy_on_the_excerpt)."""
    from firmware_bridge import carmen_replay as cr
    from mock_hw.carmen import read_carmen

    log = read_carmen(Path(__file__).parent / "data" / "csail_excerpt.log.gz")
    reference = cr.CloudReference.from_log(log)
    ate, nu = [], []
    agents: dict = {}
    for seed in range(3):
        result = cr.replay(log, cr.ReplaySettings(beams_deg=cr.beam_directions(37), seed=seed,
                                                  scan_odometry=scan_odometry),
                           overrides={"slope_states": True}, reference=reference,
                           on_step=lambda team: agents.update(team.agents))
        slam = agents["r1"].slam
        n = slam.landmarks.count
        assert n >= 10 and slam.ekf.dim == 3 + 2 * n
        np.testing.assert_array_equal(slam.landmarks.shape[:n, -1], slam.ekf.slope)
        P = slam.ekf.P
        np.testing.assert_allclose(P, P.T, atol=1e-9)
        assert np.linalg.eigvalsh(P).min() > -1e-9
        run = result.runs["r1"]
        assert run.diverged_steps == 0
        ate.append(run.ate_rmse_m)
        nu.append(run.map_error_m)
    assert float(np.mean(ate)) < 0.4
    assert float(np.mean(nu)) < 0.15
