"""Range rows on one landmark that share its shape error (a full R per update).

``shape_correlation_length_m`` and ``slope_uncertainty_correlated`` (issue 14): k beams on
one wall share the wall's shape error, so they are not k independent looks.  Checked: the
batched update with a full R equals the dense textbook update; the R the filter builds is a
covariance (symmetric, positive definite) whose diagonal is the independent rows' R; and
a robot in front of a known wall learns its distance from it no better than the shared
shape error allows, however many beams it has.
"""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_ekf import random_filter, random_rows, textbook_update

from slam_core.association import Rows, innovation_covariance
from slam_core.config import SlamConfig
from slam_core.ekf import PolyEKF
from slam_core.slam import PolySlam


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 20), k=st.integers(1, 8))
def test_update_with_a_full_R_equals_the_dense_textbook(seed, n, k):
    rng = np.random.default_rng(seed)
    ekf = random_filter(rng, n)
    slots, H_pose, H_c0, y = random_rows(rng, n, k)
    A = rng.normal(size=(k, k)) * 0.02
    R = A @ A.T + 1e-4 * np.eye(k)
    x_ref, P_ref, S = textbook_update(ekf, y, H_pose, H_c0, slots, R)
    # the association's S of the same rows is the update's
    rows = Rows(y, H_pose, H_c0, slots, R)
    np.testing.assert_allclose(innovation_covariance(rows, ekf.P), S, atol=1e-12)
    sub = rows.take(np.arange(k)[::2])
    np.testing.assert_array_equal(sub.R, R[::2, ::2])
    assert ekf.update(y, H_pose, H_c0, slots, R).all()
    np.testing.assert_allclose(ekf.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(ekf.P, P_ref, atol=1e-10)


def test_a_diagonal_full_R_is_the_vector_R():
    rng = np.random.default_rng(3)
    a = random_filter(rng, 6)
    b = PolyEKF(a.max_landmarks, a.pose.copy(), np.eye(3))
    for _ in range(6):
        b.add_landmark(0.0, np.zeros(3), 1.0)
    b.x[:], b.P[:, :] = a.x, a.P
    slots = np.array([0, 0, 3, 5])
    Hp, Hc, y = rng.normal(size=(4, 3)), rng.normal(size=4), rng.normal(size=4) * 0.02
    R = np.array([4e-4, 5e-4, 6e-4, 7e-4])
    a.update(y, Hp, Hc, slots, R, gate_chi2=4.0)
    b.update(y, Hp, Hc, slots, np.diag(R), gate_chi2=4.0)
    np.testing.assert_allclose(a.x, b.x, atol=1e-14)
    np.testing.assert_allclose(a.P, b.P, atol=1e-14)


def wall_robot(**options) -> tuple[PolySlam, np.ndarray]:
    """37 thin rays from the origin over 45..135 deg, a known wall y = 1 m, x in [-2, 2]
    and a second one x = 3 m; the ranges to the first wall, noise-free."""
    angles = np.radians(np.linspace(45.0, 135.0, 37))
    cfg = SlamConfig(sensor_poses=tuple((0.0, 0.0, float(a)) for a in angles),
                     beam_half_angle_rad=(0.0,), max_range_m=4.0,
                     initial_pose_std=(0.1, 0.1, math.radians(0.01)), **options)
    slam = PolySlam(cfg)
    slam.insert_line(np.array([-2.0, 1.0]), np.array([2.0, 1.0]), c0_var=1e-6)
    slam.insert_line(np.array([3.0, -2.0]), np.array([3.0, 2.0]), c0_var=1e-6)
    return slam, 1.0 / np.sin(angles)


@pytest.mark.parametrize("options", [
    {"shape_correlation_length_m": 0.5},
    {"shape_correlation_length_m": 0.5, "slope_uncertainty_scale": 3.0},
    {"slope_uncertainty_scale": 3.0, "slope_uncertainty_correlated": True},
    {"shape_correlation_length_m": 2.0, "slope_uncertainty_scale": 3.0,
     "slope_uncertainty_correlated": True},
])
def test_row_noise_is_a_covariance_and_rows_on_other_landmarks_stay_independent(options):
    slam, _ = wall_robot(**options)
    slam.landmarks.slope_var[:2] = (1e-4, 4e-4)
    rng = np.random.default_rng(0)
    k = 12
    slots = rng.integers(0, 2, size=k)
    origins = rng.normal(size=(k, 2)) * 0.2
    phis = rng.uniform(0.5, 2.5, size=k)
    t = rng.uniform(0.5, 2.0, size=k)
    H_c0 = rng.choice([-1.0, 1.0], size=k) * rng.uniform(1.0, 3.0, size=k)
    R = slam._row_noise(slots, origins, phis, t, H_c0)
    assert R.shape == (k, k)
    np.testing.assert_allclose(R, R.T, atol=0.0)
    assert np.linalg.eigvalsh(R).min() > 0.0
    other = slots[:, None] != slots[None, :]
    assert not R[other].any()
    assert R[~other & ~np.eye(k, dtype=bool)].any()
    # the diagonal: the range noise plus the shape's, as a displacement of the curve along
    # its normal when shape_correlation_length_m > 0 (the walls are straight: |dt/dc0| =
    # 1 / sin(incidence) for the x1-variate wall, the normal factor is 1 + 0 slope)
    scale = options.get("slope_uncertainty_scale", 0.0)
    independent, _ = wall_robot(slope_uncertainty_scale=scale)
    independent.landmarks.slope_var[:2] = (1e-4, 4e-4)
    diag = np.broadcast_to(independent._row_noise(slots, origins, phis, t, H_c0), (k,))
    if options.get("shape_correlation_length_m", 0.0) > 0:
        diag = diag + SlamConfig().shape_noise_std_m ** 2 * (H_c0 ** 2 - 1.0)
    np.testing.assert_allclose(np.diag(R), diag, rtol=1e-12)


def test_options_off_keep_the_scalar_R():
    slam, _ = wall_robot()
    R = slam._row_noise(np.array([0, 0]), np.zeros((2, 2)), np.array([1.0, 2.0]),
                        np.array([1.0, 1.2]), np.array([1.0, 1.0]))
    assert np.isscalar(R) or np.ndim(R) == 0


def normal_std_after_one_scan(**options) -> float:
    slam, z = wall_robot(**options)
    slam.step(0.0, 0.0, z)
    return math.sqrt(slam.ekf.P[1, 1])


def test_many_beams_on_one_wall_are_not_independent_looks():
    """The robot's distance from a wall known to 1 mm, after one scan of 37 beams from a
    prior of 10 cm: with independent rows sigma ~ sqrt(R / 37) ~ 7 mm (R = 0.02^2 + 0.04^2);
    with the shape error a displacement of the whole wall (correlation length >> the wall)
    it cannot fall below the shape error's 0.04 m, whatever the number of beams."""
    independent = normal_std_after_one_scan()
    shared = normal_std_after_one_scan(shape_correlation_length_m=1e6)
    local = normal_std_after_one_scan(shape_correlation_length_m=0.2)
    assert independent < 0.01
    # fully shared, a rigid shift of the wall: sigma^2 ~ 1 / (1 / 0.1^2 + 1 / 0.04^2)
    assert shared == pytest.approx(1.0 / math.sqrt(1.0 / 0.1**2 + 1.0 / 0.04**2), rel=0.1)
    assert independent < local < shared
