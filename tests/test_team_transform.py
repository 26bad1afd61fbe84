"""Rendezvous transform: truth recovery, SE(2) laws, Jacobians, covariance (Monte Carlo)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_core.geometry import (
    compose,
    inverse,
    matrix_to_pose,
    pose_to_matrix,
    transform_points,
    wrap_angle,
)
from slam_core.team.transform import (
    FrameTransform,
    detection_between,
    frame_transform,
    relative_pose_from_detection,
    relative_pose_jacobian,
)

# Deterministic (seeded) property tests that write nothing to the repo.
PROPERTY = settings(max_examples=150, deadline=None, derandomize=True, database=None)

coord = st.floats(-20.0, 20.0, allow_nan=False)
angle = st.floats(-math.pi, math.pi, allow_nan=False)
poses = st.tuples(coord, coord, angle).map(np.array)


def pose_close(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Positions within ``tol`` metres and headings within ``tol`` radians (mod 2π)."""
    return bool(
        np.all(np.abs(a[:2] - b[:2]) <= tol) and abs(wrap_angle(a[2] - b[2])) <= tol
    )


def pose_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a − b`` with the heading difference wrapped."""
    out = np.asarray(a, float) - np.asarray(b, float)
    out[2] = wrap_angle(out[2])
    return out


def distinct(pose_a: np.ndarray, pose_b: np.ndarray) -> bool:
    return math.hypot(pose_a[0] - pose_b[0], pose_a[1] - pose_b[1]) > 0.1


# --- the rendezvous geometry -------------------------------------------------------------


@PROPERTY
@given(start_j=poses, start_l=poses, true_j=poses, true_l=poses)
def test_noise_free_detection_recovers_true_transform(start_j, start_l, true_j, true_l):
    """World → start frames R_j,0, R_l,0 (unknown to the robots) → estimated poses."""
    if not distinct(true_j, true_l):
        return
    d, a_jl, a_lj = detection_between(true_j, true_l)
    # Perfect odometry: each robot knows its pose in its own start frame exactly.
    x_j = compose(inverse(start_j), true_j)
    x_l = compose(inverse(start_l), true_l)
    zero = np.zeros((3, 3))
    result = frame_transform(x_j, x_l, d, a_jl, a_lj, zero, zero, zero)
    truth = compose(inverse(start_j), start_l)
    assert pose_close(result.pose, truth, 1e-9)
    # ... and it maps points of l's start frame onto the same world points.
    pts_l0 = np.array([[0.0, 0.0], [1.0, -2.0], [-3.5, 0.25]])
    world_via_l = transform_points(start_l, pts_l0)
    world_via_j = transform_points(start_j, result.apply(pts_l0))
    np.testing.assert_allclose(world_via_j, world_via_l, atol=1e-9)


@PROPERTY
@given(true_j=poses, true_l=poses)
def test_relative_pose_is_pose_of_l_in_j_body_frame(true_j, true_l):
    if not distinct(true_j, true_l):
        return
    rel = relative_pose_from_detection(*detection_between(true_j, true_l))
    assert pose_close(rel, compose(inverse(true_j), true_l), 1e-9)


def test_heading_sign_convention_worked_example():
    """j at the origin facing +x1; l at (2, 0) facing +x2, so ϑ = +π/2.

    j sees l dead ahead (α_jl = 0).  From l, j lies towards −x1, which for a robot facing
    +x2 is to its left: α_lj = +π/2.  Then ϑ = π + α_jl − α_lj = π/2, whereas the swapped
    form π + α_lj − α_jl = 3π/2 ≡ −π/2 points l the wrong way.
    """
    true_l = np.array([2.0, 0.0, math.pi / 2])
    d, a_jl, a_lj = detection_between(np.zeros(3), true_l)
    assert (d, a_jl, a_lj) == pytest.approx((2.0, 0.0, math.pi / 2))
    rel = relative_pose_from_detection(d, a_jl, a_lj)
    np.testing.assert_allclose(rel, true_l, atol=1e-12)
    assert abs(wrap_angle(math.pi + a_lj - a_jl - math.pi / 2)) > 1.0


@pytest.mark.parametrize(
    "args",
    [(0.0, 0.1, 0.2), (-1.0, 0.0, 0.0), (math.nan, 0.0, 0.0), (1.0, math.inf, 0.0)],
)
def test_invalid_detection_rejected(args):
    with pytest.raises(ValueError):
        relative_pose_from_detection(*args)


def test_coincident_robots_rejected():
    with pytest.raises(ValueError):
        detection_between(np.array([1.0, 1.0, 0.0]), np.array([1.0, 1.0, 2.0]))


def test_bad_shapes_rejected():
    eye = np.eye(3)
    with pytest.raises(ValueError):
        frame_transform(np.zeros(2), np.zeros(3), 1.0, 0.0, 0.0, eye, eye, eye)
    with pytest.raises(ValueError):
        frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, 0.0, np.eye(2), eye, eye)
    with pytest.raises(ValueError):
        frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, 0.0, -eye, eye, eye)
    asym = np.eye(3)
    asym[0, 1] = 0.5
    with pytest.raises(ValueError):
        frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, 0.0, eye, asym, eye)
    result = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, 0.0, eye, eye, eye)
    with pytest.raises(ValueError):
        result.apply(np.zeros(3))
    with pytest.raises(ValueError):
        result.point_jacobians(np.zeros(3))


def test_result_arrays_are_read_only():
    eye = np.eye(3)
    result = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, 0.0, eye, eye, eye)
    with pytest.raises(ValueError):
        result.pose[0] = 1.0
    with pytest.raises(ValueError):
        result.cov[0, 0] = 1.0


# --- SE(2) laws of the helpers the transform is built from --------------------------------


@PROPERTY
@given(a=poses, b=poses, c=poses)
def test_compose_is_associative_and_matches_matrices(a, b, c):
    assert pose_close(compose(compose(a, b), c), compose(a, compose(b, c)), 1e-9)
    via_matrix = matrix_to_pose(pose_to_matrix(a) @ pose_to_matrix(b))
    assert pose_close(compose(a, b), via_matrix, 1e-9)


@PROPERTY
@given(a=poses, b=poses)
def test_inverse_laws(a, b):
    identity = np.zeros(3)
    assert pose_close(compose(a, inverse(a)), identity, 1e-9)
    assert pose_close(compose(inverse(a), a), identity, 1e-9)
    assert pose_close(inverse(inverse(a)), a, 1e-9)
    # ⊖(a ⊕ b) = ⊖b ⊕ ⊖a
    assert pose_close(inverse(compose(a, b)), compose(inverse(b), inverse(a)), 1e-9)
    np.testing.assert_allclose(
        pose_to_matrix(inverse(a)), np.linalg.inv(pose_to_matrix(a)), atol=1e-9
    )


# --- Jacobians against central finite differences ----------------------------------------

detections = st.tuples(st.floats(0.2, 5.0), angle, angle)


def numeric_jacobian(fun, x0: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """Central differences of a pose-valued function; heading differences wrapped."""
    cols = []
    for i in range(len(x0)):
        dx = np.zeros(len(x0))
        dx[i] = step
        cols.append(pose_diff(fun(x0 + dx), fun(x0 - dx)) / (2.0 * step))
    return np.column_stack(cols)


@PROPERTY
@given(det=detections)
def test_relative_pose_jacobian_matches_finite_differences(det):
    x0 = np.array(det)
    numeric = numeric_jacobian(lambda z: relative_pose_from_detection(*z), x0)
    np.testing.assert_allclose(relative_pose_jacobian(*det), numeric, atol=1e-6)


@PROPERTY
@given(x_j=poses, x_l=poses, det=detections)
def test_frame_transform_jacobians_match_finite_differences(x_j, x_l, det):
    eye = np.eye(3)
    result = frame_transform(x_j, x_l, *det, eye, eye, eye)
    det0 = np.array(det)

    def pose_of(xj, xl, dd):
        return frame_transform(xj, xl, *dd, eye, eye, eye).pose

    # Poses up to 20 m away: scale the tolerance with the lever arm.
    tol = 1e-7 * (1.0 + np.abs(x_j[:2]).max() + np.abs(x_l[:2]).max())
    num_j = numeric_jacobian(lambda z: pose_of(z, x_l, det0), x_j)
    num_l = numeric_jacobian(lambda z: pose_of(x_j, z, det0), x_l)
    num_d = numeric_jacobian(lambda z: pose_of(x_j, x_l, z), det0)
    np.testing.assert_allclose(result.jac_pose_j, num_j, atol=tol)
    np.testing.assert_allclose(result.jac_pose_l, num_l, atol=tol)
    np.testing.assert_allclose(result.jac_detection, num_d, atol=tol)


@PROPERTY
@given(x_j=poses, x_l=poses, det=detections, point=st.tuples(coord, coord).map(np.array))
def test_point_jacobians_match_finite_differences(x_j, x_l, det, point):
    eye = np.eye(3)
    result = frame_transform(x_j, x_l, *det, eye, eye, eye)
    jac_t, jac_p = result.point_jacobians(point)
    step = 1e-6

    def apply_with(pose, p):
        return FrameTransform(
            pose=pose, cov=eye, jac_pose_j=eye, jac_pose_l=eye, jac_detection=eye
        ).apply(p[None, :])[0]

    base = np.array(result.pose)
    num_t = np.column_stack(
        [
            (apply_with(base + step * e, point) - apply_with(base - step * e, point))
            / (2 * step)
            for e in np.eye(3)
        ]
    )
    num_p = np.column_stack(
        [
            (apply_with(base, point + step * e) - apply_with(base, point - step * e))
            / (2 * step)
            for e in np.eye(2)
        ]
    )
    tol = 1e-7 * (1.0 + np.abs(point).max())
    np.testing.assert_allclose(jac_t, num_t, atol=tol)
    np.testing.assert_allclose(jac_p, num_p, atol=tol)


# --- covariance against Monte Carlo --------------------------------------------------------


def batch_transform(x_j: np.ndarray, x_l: np.ndarray, det: np.ndarray) -> np.ndarray:
    """Independent, vectorised reference of x_j ⊕ x_l,j ⊕ ⊖x_l via 3x3 matrices.

    x_j, x_l, det: (N, 3).  Returns (N, 3).
    """

    def mats(x, y, th):
        c, s = np.cos(th), np.sin(th)
        m = np.zeros((len(x), 3, 3))
        m[:, 0, 0], m[:, 0, 1], m[:, 0, 2] = c, -s, x
        m[:, 1, 0], m[:, 1, 1], m[:, 1, 2] = s, c, y
        m[:, 2, 2] = 1.0
        return m

    d, a_jl, a_lj = det.T
    t_j = mats(*x_j.T)
    t_lj = mats(d * np.cos(a_jl), d * np.sin(a_jl), np.pi + a_jl - a_lj)
    t_l_inv = np.linalg.inv(mats(*x_l.T))
    m = t_j @ t_lj @ t_l_inv
    return np.column_stack([m[:, 0, 2], m[:, 1, 2], np.arctan2(m[:, 1, 0], m[:, 0, 0])])


def random_cov(rng: np.random.Generator, pos_std: float, ang_std: float) -> np.ndarray:
    """A random correlated 3x3 covariance with the given typical standard deviations."""
    scale = np.diag([pos_std, pos_std, ang_std])
    a = rng.normal(size=(3, 3))
    corr = a @ a.T + 0.5 * np.eye(3)
    dinv = np.diag(1.0 / np.sqrt(np.diag(corr)))
    return scale @ (dinv @ corr @ dinv) @ scale


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_covariance_matches_monte_carlo(seed):
    rng = np.random.default_rng(seed)
    n = 20_000
    # Arena-sized lever arms (3 m) and typical rendezvous uncertainties (2 cm, 0.6°).
    x_j = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    x_l = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    det = np.array([rng.uniform(0.3, 2.0), *rng.uniform(-math.pi, math.pi, 2)])
    cov_j = random_cov(rng, 0.02, 0.01)
    cov_l = random_cov(rng, 0.02, 0.01)
    cov_det = np.diag([0.01**2, 0.01**2, 0.01**2])

    result = frame_transform(x_j, x_l, *det, cov_j, cov_l, cov_det)
    np.testing.assert_allclose(batch_transform(x_j[None], x_l[None], det[None])[0, :2],
                               result.pose[:2], atol=1e-12)

    samples = batch_transform(
        rng.multivariate_normal(x_j, cov_j, n),
        rng.multivariate_normal(x_l, cov_l, n),
        rng.multivariate_normal(det, cov_det, n),
    )
    err = samples - result.pose
    err[:, 2] = wrap_angle(err[:, 2])
    # Whiten with the predicted covariance: the result should be ~ N(0, I).
    chol = np.linalg.cholesky(result.cov)
    white = np.linalg.solve(chol, err.T).T
    sample_cov = np.cov(white.T)
    # Standard errors of a whitened sample covariance: diagonal √(2/n), off-diagonal 1/√n.
    # Five sigmas plus 0.01 for the neglected second-order terms (relative size ~σ_θ·r/σ_t).
    assert np.all(np.abs(np.diag(sample_cov) - 1.0) < 5.0 * math.sqrt(2.0 / n) + 0.01)
    off = sample_cov[~np.eye(3, dtype=bool)]
    assert np.all(np.abs(off) < 5.0 / math.sqrt(n) + 0.01)
    # The sample mean is off the transformed mean by the second-order bias (a rotation
    # pulls points inwards by r σ_θ²/2, large against the small radial spread): loose.
    assert np.all(np.abs(white.mean(axis=0)) < 0.1)


def test_point_covariance_matches_monte_carlo():
    rng = np.random.default_rng(7)
    n = 20_000
    x_j, x_l = np.array([1.0, -2.0, 0.7]), np.array([-3.0, 0.5, -2.1])
    det = np.array([1.2, 0.4, -2.5])
    cov_j, cov_l = random_cov(rng, 0.02, 0.01), random_cov(rng, 0.02, 0.01)
    cov_det = np.diag([0.01**2, 0.01**2, 0.01**2])
    point, point_cov = np.array([2.0, 1.5]), np.array([[4e-4, 1e-4], [1e-4, 9e-4]])
    result = frame_transform(x_j, x_l, *det, cov_j, cov_l, cov_det)
    predicted = result.point_covariance(point, point_cov)

    poses_t = batch_transform(
        rng.multivariate_normal(x_j, cov_j, n),
        rng.multivariate_normal(x_l, cov_l, n),
        rng.multivariate_normal(det, cov_det, n),
    )
    pts = rng.multivariate_normal(point, point_cov, n)
    c, s = np.cos(poses_t[:, 2]), np.sin(poses_t[:, 2])
    moved = np.column_stack(
        [
            c * pts[:, 0] - s * pts[:, 1] + poses_t[:, 0],
            s * pts[:, 0] + c * pts[:, 1] + poses_t[:, 1],
        ]
    )
    white = np.linalg.solve(np.linalg.cholesky(predicted), (moved - moved.mean(0)).T).T
    sample_cov = np.cov(white.T)
    assert np.all(np.abs(sample_cov - np.eye(2)) < 5.0 * math.sqrt(2.0 / n) + 0.01)
