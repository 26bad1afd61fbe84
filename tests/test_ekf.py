"""The sparse EKF against dense textbook equations, and its storage invariants."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_core.ekf import PolyEKF
from slam_core.errors import MapFullError


def random_filter(rng: np.random.Generator, n: int, max_landmarks: int = 40) -> PolyEKF:
    ekf = PolyEKF(max_landmarks, rng.normal(size=3), np.diag([0.01, 0.01, 0.001]))
    for _ in range(n):
        ekf.add_landmark(rng.normal(), rng.normal(size=3) * 0.3, 0.02)
    A = rng.normal(size=(ekf.dim, ekf.dim)) * 0.05
    ekf.P[:, :] = A @ A.T + np.eye(ekf.dim) * 0.01
    return ekf


def dense_rows(ekf, H_pose, H_c0, slots):
    H = np.zeros((len(slots), ekf.dim))
    H[:, :3] = H_pose
    H[np.arange(len(slots)), 3 + np.asarray(slots)] = H_c0
    return H


def random_rows(rng: np.random.Generator, n: int, k: int):
    """k random sparse rows on n landmarks: ``(slots, H_pose, H_c0, y)``."""
    slots = rng.integers(0, n, size=k)
    H_pose, H_c0 = rng.normal(size=(k, 3)), rng.normal(size=k)
    return slots, H_pose, H_c0, rng.normal(size=k) * 0.05


def textbook_update(ekf, y, H_pose, H_c0, slots, R_matrix):
    """The dense textbook update of ``ekf``'s state: S = H P H' + R, K = P H' S^-1,
    x += K y, P = (I - K H) P.  Returns ``(x, P, S)``; ``ekf`` is not changed."""
    H = dense_rows(ekf, H_pose, H_c0, slots)
    P, x = ekf.P.copy(), ekf.x.copy()
    S = H @ P @ H.T + R_matrix
    K = P @ H.T @ np.linalg.inv(S)
    x_ref = x + K @ y
    x_ref[2] = (x_ref[2] + math.pi) % (2 * math.pi) - math.pi
    return x_ref, (np.eye(ekf.dim) - K @ H) @ P, S


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 30), k=st.integers(1, 5))
def test_sparse_update_equals_dense_textbook(seed, n, k):
    rng = np.random.default_rng(seed)
    ekf = random_filter(rng, n)
    slots, H_pose, H_c0, y = random_rows(rng, n, k)
    R = 0.02**2
    x_ref, P_ref, _ = textbook_update(ekf, y, H_pose, H_c0, slots, R * np.eye(k))
    accepted = ekf.update(y, H_pose, H_c0, slots, R)
    assert accepted.all()
    np.testing.assert_allclose(ekf.x, x_ref, atol=1e-10)
    np.testing.assert_allclose(ekf.P, P_ref, atol=1e-10)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**20), n=st.integers(1, 20))
def test_sequential_scalar_updates_equal_the_batch(seed, n):
    rng = np.random.default_rng(seed)
    a = random_filter(rng, n)
    b = PolyEKF(a.max_landmarks, a.pose.copy(), np.eye(3))
    for _ in range(n):
        b.add_landmark(0.0, np.zeros(3), 1.0)
    b.x[:], b.P[:, :] = a.x, a.P
    k = 4
    slots = rng.integers(0, n, size=k)
    Hp, Hc, y = rng.normal(size=(k, 3)), rng.normal(size=k), rng.normal(size=k) * 0.02
    a.update(y, Hp, Hc, slots, 4e-4)
    b.update_sequential(y, Hp, Hc, slots, 4e-4)
    np.testing.assert_allclose(a.x, b.x, atol=1e-10)
    np.testing.assert_allclose(a.P, b.P, atol=1e-10)


def test_gate_drops_outliers_and_only_them():
    rng = np.random.default_rng(1)
    ekf = random_filter(rng, 5)
    Hp, Hc = rng.normal(size=(2, 3)), rng.normal(size=2)
    slots = np.array([0, 1])
    H = dense_rows(ekf, Hp, Hc, slots)
    S = H @ ekf.P @ H.T + 1e-4 * np.eye(2)
    y = np.array([0.1 * math.sqrt(S[0, 0]), 50 * math.sqrt(S[1, 1])])
    accepted = ekf.update(y, Hp, Hc, slots, 1e-4, gate_chi2=9.0)
    assert accepted.tolist() == [True, False]


def test_predict_matches_dense_jacobian_and_only_touches_pose_rows():
    rng = np.random.default_rng(2)
    ekf = random_filter(rng, 6)
    P, x = ekf.P.copy(), ekf.x.copy()
    dl, dr, b = 0.05, 0.06, 0.088
    ekf.predict(dl, dr, b, (1e-3, 2e-3), (1e-3, 1e-3, 1e-4))
    ds, dth = (dl + dr) / 2, (dr - dl) / b
    mid = x[2] + dth / 2
    F = np.eye(ekf.dim)
    F[0, 2], F[1, 2] = -ds * math.sin(mid), ds * math.cos(mid)

    def f(u):
        l, r = u
        s_, t_ = (l + r) / 2, (r - l) / b
        m_ = x[2] + t_ / 2
        return np.array([x[0] + s_ * math.cos(m_), x[1] + s_ * math.sin(m_), x[2] + t_])

    G = np.zeros((3, 2))
    for i, e in enumerate(np.eye(2) * 1e-7):
        G[:, i] = (f(np.array([dl, dr]) + e) - f(np.array([dl, dr]) - e)) / 2e-7
    Q = np.zeros((ekf.dim, ekf.dim))
    Q[:3, :3] = G @ np.diag([1e-6, 4e-6]) @ G.T + np.diag([1e-6, 1e-6, 1e-8])
    np.testing.assert_allclose(ekf.P, F @ P @ F.T + Q, atol=1e-12)
    np.testing.assert_allclose(ekf.x[:3], f(np.array([dl, dr])), atol=1e-12)
    np.testing.assert_array_equal(ekf.P[3:, 3:], P[3:, 3:])


def test_insert_and_remove_keep_other_blocks():
    rng = np.random.default_rng(3)
    ekf = random_filter(rng, 8)
    P = ekf.P.copy()
    G = np.array([0.1, -0.2, 0.3])
    slot = ekf.add_landmark(1.5, G, 0.04)
    assert slot == 8
    np.testing.assert_array_equal(ekf.P[:11, :11], P)
    np.testing.assert_allclose(ekf.P[11, :11], G @ P[:3, :11])
    assert ekf.P[11, 11] == pytest.approx(G @ P[:3, :3] @ G + 0.04)
    # remove slot 2: the last landmark (slot 8) moves into it
    Pn, xn = ekf.P.copy(), ekf.x.copy()
    moved = ekf.remove_landmark(2)
    assert moved == 8
    # state index 5 (slot 2) now holds what was at index 11 (slot 8); the rest is unchanged
    order = [0, 1, 2, 3, 4, 11, 6, 7, 8, 9, 10]
    np.testing.assert_array_equal(ekf.P, Pn[np.ix_(order, order)])
    np.testing.assert_array_equal(ekf.x, xn[order])


def test_full_store_raises_map_full_error():
    ekf = PolyEKF(3, np.zeros(3), np.eye(3) * 1e-4)
    for _ in range(3):
        ekf.add_landmark(0.0, np.zeros(3), 1.0)
    with pytest.raises(MapFullError, match="3 landmarks"):
        ekf.add_landmark(0.0, np.zeros(3), 1.0)
    assert ekf.n_landmarks == 3


def test_views_share_the_preallocated_buffers():
    ekf = PolyEKF(10, np.zeros(3), np.eye(3))
    ekf.add_landmark(1.0, np.zeros(3), 1.0)
    assert np.shares_memory(ekf.P, ekf._P_buf)
    assert ekf.P.flags.c_contiguous
    assert np.shares_memory(ekf.x, ekf._x_buf)
