"""Accuracy metrics, as the seed paper measures them (Section 4)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy import stats

from slam_core.geometry import wrap_angle
from slam_core.polynomial import sample_arclength

MAP_SAMPLE_STEP_M = 0.01


def pose_nees(true_pose: np.ndarray, est_pose: np.ndarray, cov: np.ndarray) -> float:
    """(x - x_hat)^T P^-1 (x - x_hat) with the heading error wrapped."""
    e = np.asarray(true_pose, float) - np.asarray(est_pose, float)
    e[2] = wrap_angle(e[2])
    return float(e @ np.linalg.solve(cov, e))


def nees_band(dof: int, samples: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided chi^2 band for the mean of ``samples`` independent NEES values."""
    lo, hi = stats.chi2.ppf([(1 - confidence) / 2, (1 + confidence) / 2], dof * samples)
    return float(lo / samples), float(hi / samples)


def ate_rmse(true_xy: np.ndarray, est_xy: np.ndarray) -> float:
    """Root mean square of the position errors (no alignment: both in the same frame)."""
    d = np.asarray(true_xy)[:, :2] - np.asarray(est_xy)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def map_error(polynomials: list[dict], distance_to_boundary: Callable[[np.ndarray], np.ndarray],
              to_world: Callable[[np.ndarray], np.ndarray]) -> tuple[float, np.ndarray]:
    """nu: points every 0.01 m of arc length on each mapped polynomial, distance to the
    nearest true boundary, mean per polynomial, then mean over polynomials.

    ``polynomials`` are map-export entries (robot frame); ``to_world`` maps (N, 2) robot-
    frame points into the world frame.  Returns (nu, per-polynomial means).
    """
    per_poly = []
    for entry in polynomials:
        coeffs = np.asarray(entry["coefficients"], float)
        axis = 0 if entry["axis"] == "x1" else 1
        pts = sample_arclength(axis, entry["xi_ref"], coeffs[:-1], coeffs[-1],
                               tuple(entry["domain"]), MAP_SAMPLE_STEP_M)
        per_poly.append(float(np.mean(distance_to_boundary(to_world(pts)))))
    arr = np.array(per_poly)
    return (float(arr.mean()) if len(arr) else float("nan")), arr
