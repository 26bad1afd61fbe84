"""Planar rigid-body helpers (SE(2)), angles in radians."""

from __future__ import annotations

import math
from collections.abc import Generator
from typing import TypeVar

import numpy as np

T = TypeVar("T")


def wrap_angle(angle_rad: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (or array of angles) to [-pi, pi] (pi itself may come out as +pi)."""
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


def pose_to_matrix(pose: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Homogeneous 3x3 matrix of pose ``[x1, x2, theta]``."""
    x, y, th = float(pose[0]), float(pose[1]), float(pose[2])
    c, s = math.cos(th), math.sin(th)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def matrix_to_pose(matrix: np.ndarray) -> np.ndarray:
    """Pose ``[x1, x2, theta]`` of a homogeneous 3x3 matrix."""
    return np.array([matrix[0, 2], matrix[1, 2], math.atan2(matrix[1, 0], matrix[0, 0])])


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pose ``a ⊕ b``: ``b`` expressed in the frame of ``a``, returned in a's parent frame."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_angle(a[2] + b[2])]
    )


def inverse(a: np.ndarray) -> np.ndarray:
    """Pose ``⊖a`` such that ``a ⊕ ⊖a`` is the identity."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], wrap_angle(-a[2])])


def transform_points(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points (N, 2) given in the frame of ``pose`` expressed in its parent frame."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    return points @ rot.T + np.asarray(pose[:2])


def drive(pose: np.ndarray, delta_left_m: float, delta_right_m: float,
          wheelbase_m: float) -> np.ndarray:
    """Differential-drive pose after wheel travels ``(Δl, Δr)`` (the filter's motion model,
    midpoint heading): the dead-reckoning step."""
    ds = 0.5 * (delta_left_m + delta_right_m)
    dth = (delta_right_m - delta_left_m) / wheelbase_m
    mid = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(mid), pose[1] + ds * math.sin(mid),
                     wrap_angle(pose[2] + dth)])


def nearest_points(reference: np.ndarray, query: np.ndarray, block_elements: int = 1 << 18
                   ) -> tuple[np.ndarray, np.ndarray]:
    """For each query point (K, 2) the nearest reference point (M, 2), M >= 1: distances
    (K,) and indices (K,) into ``reference``, as ``scipy.spatial.cKDTree(reference).query``
    gives them (brute force in blocks of about ``block_elements`` pairs: the maps of a
    rendezvous hold a few thousand points, and the daemon does not load scipy)."""
    ref = np.asarray(reference, float)
    q = np.asarray(query, float)
    index = np.empty(len(q), np.intp)
    rows = max(1, block_elements // max(len(ref), 1))
    for start in range(0, len(q), rows):
        block = q[start:start + rows]
        d2 = np.square(block[:, None, 0] - ref[None, :, 0])
        d2 += np.square(block[:, None, 1] - ref[None, :, 1])
        index[start:start + rows] = np.argmin(d2, axis=1)
    return np.hypot(*(q - ref[index]).T), index


def nearest_points_stepwise(reference: np.ndarray, query: np.ndarray,
                            block_pairs: int = 1 << 17
                            ) -> Generator[None, None, tuple[np.ndarray, np.ndarray]]:
    """:func:`nearest_points` in units of about ``block_pairs`` point pairs: yields after
    each block of queries, returns what :func:`nearest_points` returns (the same values)."""
    q = np.asarray(query, float)
    rows = max(1, block_pairs // max(len(reference), 1))
    if len(q) <= rows:
        return nearest_points(reference, q)
    dist, index = np.empty(len(q)), np.empty(len(q), np.intp)
    for start in range(0, len(q), rows):
        dist[start:start + rows], index[start:start + rows] = nearest_points(
            reference, q[start:start + rows])
        yield
    return dist, index


def run_to_end(steps: Generator[None, None, T]) -> T:
    """Drive a stepwise computation (a generator yielding ``None``) to its return value."""
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return done.value
