"""Accuracy metrics, as the seed paper measures them (Section 4)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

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
    from scipy import stats  # deferred: scipy.stats costs ~0.25 s of start-up

    lo, hi = stats.chi2.ppf([(1 - confidence) / 2, (1 + confidence) / 2], dof * samples)
    return float(lo / samples), float(hi / samples)


def ate_rmse(true_xy: np.ndarray, est_xy: np.ndarray) -> float:
    """Root mean square of the position errors (no alignment: both in the same frame)."""
    d = np.asarray(true_xy)[:, :2] - np.asarray(est_xy)[:, :2]
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def map_points(polynomials: list[dict], to_world: Callable[[np.ndarray], np.ndarray],
               step_m: float = MAP_SAMPLE_STEP_M) -> list[np.ndarray]:
    """Points every ``step_m`` of arc length on each map-export polynomial, world frame."""
    out = []
    for entry in polynomials:
        coeffs = np.asarray(entry["coefficients"], float)
        axis = 0 if entry["axis"] == "x1" else 1
        out.append(to_world(sample_arclength(axis, entry["xi_ref"], coeffs[:-1], coeffs[-1],
                                             tuple(entry["domain"]), step_m)))
    return out


def coverage(map_pts: np.ndarray, boundary_pts: np.ndarray, within_m: float = 0.05) -> float:
    """Fraction of the true boundary points with a map point within ``within_m``."""
    if not len(boundary_pts):
        return float("nan")
    if not len(map_pts):
        return 0.0
    from scipy.spatial import cKDTree

    d, _ = cKDTree(map_pts).query(boundary_pts, distance_upper_bound=within_m)
    return float(np.mean(np.isfinite(d)))


def map_error(polynomials: list[dict], distance_to_boundary: Callable[[np.ndarray], np.ndarray],
              to_world: Callable[[np.ndarray], np.ndarray]) -> tuple[float, np.ndarray]:
    """nu: points every 0.01 m of arc length on each mapped polynomial, distance to the
    nearest true boundary, mean per polynomial, then mean over polynomials.

    ``polynomials`` are map-export entries (robot frame); ``to_world`` maps (N, 2) robot-
    frame points into the world frame.  Returns (nu, per-polynomial means).
    """
    per_poly = [float(np.mean(distance_to_boundary(pts)))
                for pts in map_points(polynomials, to_world)]
    arr = np.array(per_poly)
    return (float(arr.mean()) if len(arr) else float("nan")), arr


def phantom_share(polynomials: list[dict],
                  distance_to_boundary: Callable[[np.ndarray], np.ndarray],
                  to_world: Callable[[np.ndarray], np.ndarray],
                  beyond_m: float = 0.10) -> float:
    """Share of the mapped length (points every 0.01 m of arc) farther than ``beyond_m``
    from every true boundary: walls that are not there.  nan for an empty map."""
    pts = map_points(polynomials, to_world)
    if not pts:
        return float("nan")
    d = distance_to_boundary(np.vstack(pts))
    return float(np.mean(d > beyond_m)) if len(d) else float("nan")


def duplicated_wall(polynomials: list[dict], boundary_pts: np.ndarray,
                    to_world: Callable[[np.ndarray], np.ndarray], near_m: float = 0.30,
                    gap_m: float = 0.05, min_stretch_m: float = 0.25
                    ) -> tuple[float, int]:
    """A true wall mapped twice: ``(length_m, stretches)``.

    Each map point (every 0.01 m of arc) within ``near_m`` of the true boundary is given to
    its nearest boundary sample (``boundary_pts``: consecutive samples, ~0.01 m apart, as
    World.boundary_points gives them); a landmark covers the samples it is given, its gaps
    up to ``gap_m`` filled.  A sample covered by two or more distinct landmarks is mapped
    twice (an old wall and a copy of it, e.g. where a loop was not closed); runs of such
    samples at least ``min_stretch_m`` long are counted (shorter ones are the overlapping
    ends of consecutive pieces) and their length summed."""
    from scipy.spatial import cKDTree

    n_b = len(boundary_pts)
    if not n_b or not polynomials:
        return 0.0, 0
    step = np.hypot(*np.diff(boundary_pts, axis=0).T)
    spacing = float(np.median(step)) if len(step) else MAP_SAMPLE_STEP_M
    fill = max(1, int(round(gap_m / spacing)))
    tree = cKDTree(boundary_pts)
    covered = np.zeros(n_b, np.int64)
    for pts in map_points(polynomials, to_world):
        d, idx = tree.query(pts, distance_upper_bound=near_m)
        idx = np.unique(idx[np.isfinite(d)])
        if not len(idx):
            continue
        mine = np.zeros(n_b, bool)
        mine[idx] = True
        for a, b in zip(idx[:-1], idx[1:], strict=True):
            if 1 < b - a <= fill:
                mine[a:b] = True
        covered += mine
    twice = covered >= 2
    # runs of consecutive samples (a jump between boundary primitives ends a run)
    joined = np.concatenate([[False], step <= 3.0 * spacing])
    length, stretches, run = 0.0, 0, 0.0
    for i in range(n_b + 1):
        if i < n_b and twice[i] and run > 0 and joined[i]:
            run += spacing
            continue
        if run >= min_stretch_m:
            length += run
            stretches += 1
        run = spacing if i < n_b and twice[i] else 0.0
    return length, stretches
