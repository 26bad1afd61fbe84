"""Robust point-to-curve alignment of one scan: a pose correction and its covariance.

Between two CARMEN scans the robot moves ~1 m and 10–20°; the predicted pose can then be
far enough off that the beams are compared with the wrong landmarks.  This module aligns
the beams of one step, taken as points in the robot's body frame, against a *target*
(the map's polynomials, :class:`CurveTarget`, or the points of another scan,
:class:`PointTarget`) by Gauss–Newton on signed point-to-curve (point-to-line) distances:

* correspondences are re-chosen at every iterate inside a window that shrinks from
  ``window_start_m`` to ``window_end_m`` (a wide basin first, then only close pairs);
* Huber weights (``huber_k`` residual standard deviations) bound the pull of outliers;
* at most ``max_iterations`` iterates (the daemon's step budget);
* directions the scan does not constrain (a single straight wall seen along the motion, a
  long featureless corridor) are *not moved*: the normal equations are solved in the
  eigen-subspace whose information is above ``min_information``, and the result says which
  directions are constrained (``constrained``) and whether the geometry is ``degenerate``.

The result's covariance is the inverse information of the final correspondences
(``(Jᵀ W J)⁻¹`` scaled by the a-posteriori variance factor when it exceeds 1), with an
infinite variance along unconstrained directions.  The prediction is *not* part of the
cost: the alignment is what the beams alone say, so the caller can test the prediction
against it (slam_core.slam) without counting the prediction twice.

Pure computation, numpy only (the daemon imports it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from slam_core.polynomial import horner

#: characteristic length (m) that puts heading on the scale of position when the
#: information matrix is tested for degeneracy (1 rad ~ 1 m of lever arm)
LEVER_M = 1.0


class Target(Protocol):
    """What a scan is aligned against."""

    def correspond(self, points: np.ndarray, window_m: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For world points (N, 2): signed distance r (N,) to the target, its unit normal
        n (N, 2) (r = n · (point − foot)), and valid (N,) — a target within ``window_m``."""
        ...


@dataclass(frozen=True)
class AlignSettings:
    window_start_m: float = 0.6
    """correspondence window of the first iterate (m)."""
    window_end_m: float = 0.1
    """window the schedule shrinks to (halving per iterate), also of the final pairs."""
    max_iterations: int = 8
    huber_k: float = 2.0
    """Huber threshold in residual standard deviations."""
    min_pairs: int = 6
    """fewer final correspondences than this: ``status = "too_few"``."""
    min_information: float = 1e2
    """eigenvalue of Jᵀ W J (1/m², heading scaled by LEVER_M) below which a direction is
    not constrained: 100 m⁻² is a standard deviation of 0.1 m (or 0.1 rad at 1 m)."""
    tol_m: float = 1e-3
    tol_rad: float = 1e-3


@dataclass(frozen=True)
class AlignResult:
    pose: np.ndarray
    """(3,) aligned pose (the start pose along unconstrained directions)."""
    information: np.ndarray
    """(3, 3) Jᵀ W J of the final pairs at ``pose`` (pose units: m, m, rad)."""
    constrained: np.ndarray
    """(3, r) orthonormal basis (scaled coordinates x, y, LEVER_M θ) of the constrained
    directions, r = 0..3."""
    pairs: int
    """final correspondences (within ``window_end_m``)."""
    pairs_at_start: int
    """correspondences within ``window_end_m`` at the start pose."""
    rms_m: float
    """RMS of the final residuals."""
    variance_factor: float
    """Σ w r² / (pairs − dims) over the final pairs, floored at 1."""
    iterations: int
    status: str
    """``ok`` | ``degenerate`` (fewer than 3 constrained directions) | ``too_few``."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def degenerate(self) -> bool:
        return self.status == "degenerate"

    def covariance(self) -> np.ndarray:
        """(3, 3) covariance of ``pose`` along the constrained directions (pseudo-inverse
        of the information, times the variance factor); unconstrained: not represented."""
        S = np.diag([1.0, 1.0, LEVER_M])
        A = np.linalg.inv(S) @ self.information @ np.linalg.inv(S)
        U = self.constrained
        if not U.shape[1]:
            return np.zeros((3, 3))
        lam = np.einsum("ij,jk,ki->i", U.T, A, U)
        Cs = (U / lam) @ U.T * self.variance_factor
        return np.linalg.inv(S) @ Cs @ np.linalg.inv(S)


def body_points(sensor_xy: np.ndarray, sensor_beta: np.ndarray, ranges_m: np.ndarray
                ) -> np.ndarray:
    """(k, 2) beam end points in the body frame: mounting position + range along the beam."""
    return sensor_xy + ranges_m[:, None] * np.stack([np.cos(sensor_beta),
                                                     np.sin(sensor_beta)], 1)


def to_world(pose: np.ndarray, points_body: np.ndarray) -> np.ndarray:
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return points_body @ np.array([[c, s], [-s, c]]) + pose[:2]


def align(points_body: np.ndarray, var_m2: np.ndarray | float, start_pose: np.ndarray,
          target: Target, settings: AlignSettings | None = None) -> AlignResult:
    """Align the body-frame points (k, 2), each of range variance ``var_m2``, against
    ``target`` starting from ``start_pose``; see the module docstring."""
    cfg = settings or AlignSettings()
    var = np.broadcast_to(np.asarray(var_m2, float), (len(points_body),))
    sigma = np.sqrt(var)
    scale = np.array([1.0, 1.0, 1.0 / LEVER_M])  # pose step = scale * scaled step
    pose = np.array(start_pose, float)
    window = cfg.window_start_m
    it = 0
    pairs_at_start = _pairs(points_body, pose, target, cfg.window_end_m)
    for it in range(1, cfg.max_iterations + 1):  # noqa: B007 (reported)
        A, g, _, m, _ = _normal_equations(points_body, pose, target, window, sigma, cfg.huber_k)
        if m < cfg.min_pairs:
            if window >= cfg.window_start_m:
                break
            window = min(2.0 * window, cfg.window_start_m)  # lost the pairs: widen again
            continue
        As = A * np.outer(scale, scale)  # information in scaled coordinates
        lam, U = np.linalg.eigh(As)
        keep = lam > cfg.min_information
        step_s = -(U[:, keep] / lam[keep]) @ (U[:, keep].T @ (g * scale))
        step = step_s * scale
        pose = pose + step
        small = math.hypot(step[0], step[1]) < cfg.tol_m and abs(step[2]) < cfg.tol_rad
        if small and window <= cfg.window_end_m:
            break
        window = max(cfg.window_end_m, 0.5 * window)
    A, _, wr2, m, rss = _normal_equations(points_body, pose, target, cfg.window_end_m, sigma,
                                          cfg.huber_k)
    As = A * np.outer(scale, scale)
    lam, U = np.linalg.eigh(As)
    keep = lam > cfg.min_information
    dims = int(np.count_nonzero(keep))
    factor = max(1.0, wr2 / (m - dims)) if m > dims else 1.0
    if m < cfg.min_pairs:
        status = "too_few"
    elif dims < 3:
        status = "degenerate"
    else:
        status = "ok"
    return AlignResult(pose=pose, information=A, constrained=U[:, keep], pairs=m,
                       pairs_at_start=pairs_at_start,
                       rms_m=math.sqrt(rss / m) if m else math.nan, variance_factor=factor,
                       iterations=it, status=status)


def search_heading(points_body: np.ndarray, start_pose: np.ndarray, target: Target,
                   span_rad: float, step_rad: float, window_m: float) -> np.ndarray:
    """Start pose for :func:`align` when the heading may be far off: the heading in
    ``start_pose[2] ± span_rad`` (steps of ``step_rad``, position kept) under which most of
    the points lie on the target, scored by ``Σ (1 − (r / window_m)²)`` over the pairs
    within ``window_m``; ties go to the candidate nearest the start.

    Gauss–Newton from a heading 10° off pairs the far points with the wrong walls and
    settles in a local minimum (measured on CSAIL, 2 % wheel slip: 12 iterates from −9.9°
    end at −1.7° scan to scan, at −12.0° against a local map of 5 scans; −0.2° after the
    search); a coarse search over the heading first puts the start inside the basin.
    """
    if not (span_rad >= 0 and step_rad > 0 and window_m > 0):
        raise ValueError(f"need span_rad >= 0, step_rad > 0, window_m > 0, got "
                         f"{span_rad}, {step_rad}, {window_m}")
    start = np.asarray(start_pose, float)
    n = int(span_rad // step_rad)
    offsets = step_rad * np.concatenate([[0.0], np.repeat(np.arange(1, n + 1), 2)
                                         * np.tile([1.0, -1.0], n)])
    best, best_score = start, -1.0
    for offset in offsets:
        pose = np.array([start[0], start[1], start[2] + offset])
        r, _, valid = target.correspond(to_world(pose, points_body), window_m)
        score = float(np.sum(1.0 - np.square(r[valid] / window_m)))
        if score > best_score + 1e-9:
            best, best_score = pose, score
    return best


def _pairs(points_body: np.ndarray, pose: np.ndarray, target: Target, window_m: float) -> int:
    _, _, valid = target.correspond(to_world(pose, points_body), window_m)
    return int(np.count_nonzero(valid))


def _normal_equations(points_body: np.ndarray, pose: np.ndarray, target: Target,
                      window_m: float, sigma: np.ndarray, huber_k: float
                      ) -> tuple[np.ndarray, np.ndarray, float, int, float]:
    """Jᵀ W J (3, 3), Jᵀ W r (3,), Σ w r², pairs and Σ r² at ``pose``."""
    world = to_world(pose, points_body)
    r, n, valid = target.correspond(world, window_m)
    m = int(np.count_nonzero(valid))
    if not m:
        return np.zeros((3, 3)), np.zeros(3), 0.0, 0, 0.0
    r, n, lever = r[valid], n[valid], world[valid] - pose[:2]
    # a range error moves the point along the beam: its share normal to the target is
    # |cos incidence| (the beam taken from the robot centre; floored for grazing beams)
    cos_inc = np.abs(np.sum(n * lever, axis=1)) / np.maximum(np.hypot(*lever.T), 1e-9)
    s = sigma[valid] * np.maximum(cos_inc, 0.2)
    J = np.empty((m, 3))
    J[:, :2] = n
    # d(world)/d theta = (-lever_y, lever_x)
    J[:, 2] = n[:, 1] * lever[:, 0] - n[:, 0] * lever[:, 1]
    u = np.abs(r) / s
    w = np.where(u <= huber_k, 1.0, huber_k / np.maximum(u, 1e-12)) / (s * s)
    Jw = J * w[:, None]
    return Jw.T @ J, Jw.T @ r, float(np.sum(w * r * r)), m, float(np.sum(r * r))


@dataclass(frozen=True)
class PriorCheck:
    """The prediction tested against an alignment (:func:`check_prior`)."""

    correction: np.ndarray
    """(3,) aligned − predicted pose, along the constrained directions only."""
    mahalanobis2: float
    """correctionᵀ (P_pose + C_align)⁻¹ correction over the constrained directions."""
    inflation: np.ndarray | None
    """(3, 3) covariance to add to the predicted pose block (rank one, along the
    correction) when the test fails, else None."""


def _constrained_cov(result: AlignResult, extra_cov: np.ndarray | None) -> np.ndarray:
    """(r, r) covariance of the alignment along its constrained directions (scaled
    coordinates), plus ``extra_cov`` (3, 3, pose units) projected on them."""
    S = np.array([1.0, 1.0, LEVER_M])
    U = result.constrained
    lam = np.einsum("ij,jk,ki->i", U.T, result.information / np.outer(S, S), U)
    C = np.diag(result.variance_factor / lam)
    if extra_cov is not None:
        C = C + U.T @ (np.asarray(extra_cov, float) * np.outer(S, S)) @ U
    return C


def check_prior(result: AlignResult, prior_pose: np.ndarray, P_pose: np.ndarray,
                gate_chi2: float, floor_cov: np.ndarray | None = None) -> PriorCheck:
    """Is the predicted pose (covariance ``P_pose``) consistent with the alignment?

    Over the r constrained directions, ``d² = dᵀ (P + C)⁻¹ d``.  Above ``gate_chi2`` the
    prediction was over-confident (odometry beyond its model, an earlier bad update): the
    caller adds ``d dᵀ`` to the pose block, after which ``d`` is within one standard
    deviation — uncertainty, not evidence; the beams still enter the filter only once.
    ``floor_cov`` (3, 3) is added to the alignment's own covariance (errors it does not
    model: correlated residuals, the reference's own error).
    """
    S = np.array([1.0, 1.0, LEVER_M])
    d = np.asarray(result.pose, float) - prior_pose
    d[2] = (d[2] + math.pi) % (2.0 * math.pi) - math.pi
    U = result.constrained
    if not U.shape[1]:
        return PriorCheck(np.zeros(3), 0.0, None)
    dc = U.T @ (S * d)
    d = (U @ dc) / S                                     # only what the scan constrains
    M = U.T @ (P_pose * np.outer(S, S)) @ U + _constrained_cov(result, floor_cov)
    m2 = float(dc @ np.linalg.solve(M, dc))
    inflation = np.outer(d, d) if m2 > gate_chi2 else None
    return PriorCheck(d, m2, inflation)


def fuse_increment(odometry: np.ndarray, odometry_cov: np.ndarray, result: AlignResult,
                   gate_chi2: float, floor_cov: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, bool]:
    """Fuse a wheel-odometry pose increment with a scan-to-scan alignment of the same
    motion (``result``, started at ``odometry``), in information form over the directions
    the alignment constrains: ``Λ = C_odo⁻¹ + A``, ``δ = odo + Λ⁻¹ A (δ_align − odo)``,
    ``A`` the inverse of the alignment's covariance plus ``floor_cov``.

    The two are independent when the alignment used beams the filter never sees.  Refused
    (the odometry returned unchanged, False) when the alignment is ``too_few`` or its
    correction fails the χ² test of :func:`check_prior` with ``gate_chi2``.
    """
    odometry = np.asarray(odometry, float)
    C = np.asarray(odometry_cov, float)
    if result.status == "too_few" or not result.constrained.shape[1]:
        return odometry, C, False
    check = check_prior(result, odometry, C, gate_chi2, floor_cov)
    if check.inflation is not None:
        return odometry, C, False
    S = np.array([1.0, 1.0, LEVER_M])
    U = result.constrained
    Cc = _constrained_cov(result, floor_cov)
    A = (U @ np.linalg.solve(Cc, U.T)) * np.outer(S, S)  # information, constrained part
    info = np.linalg.inv(C) + A
    cov = np.linalg.inv(info)
    cov = 0.5 * (cov + cov.T)
    fused = odometry + cov @ (A @ check.correction)
    fused[2] = math.remainder(fused[2], 2.0 * math.pi)
    return fused, cov, True


# ---------------------------------------------------------------------------- targets
class CurveTarget:
    """The map's polynomials (a subset of slots of a LandmarkStore), c0 from the state.

    A point corresponds to the polynomial of least first-order perpendicular distance
    ``|p(u) − v| / sqrt(1 + p'(u)²)`` among those whose domain holds its variate coordinate
    ``u`` (extended by ``domain_margin_m`` at both ends: a wall seen again a little past its
    mapped end still pulls).
    """

    def __init__(self, axis: np.ndarray, xi_ref: np.ndarray, shape: np.ndarray,
                 domain: np.ndarray, c0: np.ndarray, domain_margin_m: float = 0.1) -> None:
        self.x2_variate = np.asarray(axis) != 0
        self.xi_ref = np.asarray(xi_ref, float)
        self.coef = np.asarray(shape, float).T.copy()  # (m, n) b_m .. b_1
        m = self.coef.shape[0]
        self.dcoef = self.coef[:-1] * np.arange(m, 1, -1.0)[:, None]
        self.lo = np.asarray(domain, float)[:, 0] - domain_margin_m
        self.hi = np.asarray(domain, float)[:, 1] + domain_margin_m
        self.c0 = np.asarray(c0, float)

    @classmethod
    def from_store(cls, store, c0: np.ndarray, slots: np.ndarray,
                   domain_margin_m: float = 0.1) -> CurveTarget:
        """The given slots of a :class:`~slam_core.landmarks.LandmarkStore`; ``c0`` (n,) the
        landmarks' c0 from the state (``PolyEKF.c0``).  With slope states the store's shapes
        already hold the estimated slopes (``PolySlam.sync_slopes``), so the target is the
        current map either way; the alignment keeps it fixed."""
        return cls(store.axis[slots], store.xi_ref[slots], store.shape[slots],
                   store.domain[slots], c0[slots], domain_margin_m)

    def __len__(self) -> int:
        return len(self.c0)

    def correspond(self, points: np.ndarray, window_m: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = len(points)
        if not len(self.c0):
            return np.zeros(k), np.zeros((k, 2)), np.zeros(k, bool)
        U = np.where(self.x2_variate, points[:, 1:2], points[:, 0:1])  # (k, n)
        V = np.where(self.x2_variate, points[:, 0:1], points[:, 1:2])
        W = U - self.xi_ref
        res = V - horner(self.coef, W) - self.c0       # v - p(u)
        slope = horner(self.dcoef, W)                   # p'(u)
        if len(self.coef):
            slope += self.coef[-1]
        norm = np.sqrt(1.0 + slope * slope)
        dist = np.abs(res) / norm
        inside = (U >= self.lo) & (U <= self.hi)
        dist = np.where(inside, dist, np.inf)
        best = np.argmin(dist, axis=1)
        rows = np.arange(k)
        d = dist[rows, best]
        valid = d <= window_m
        r = res[rows, best] / norm[rows, best]
        sl, nn = slope[rows, best], norm[rows, best]
        # normal of v - p(u) = 0 in (u, v): (-p', 1) / norm; in world coordinates
        n_u, n_v = -sl / nn, 1.0 / nn
        x2v = self.x2_variate[best]
        n = np.stack([np.where(x2v, n_v, n_u), np.where(x2v, n_u, n_v)], 1)
        return np.where(valid, r, 0.0), n, valid


class PointTarget:
    """The points of a reference scan (world frame), in beam order: a point corresponds to
    the line through its nearest reference point and that point's neighbours in the scan
    (point-to-line ICP).  Reference points whose neighbours are farther than
    ``max_gap_m`` (a depth jump) or not collinear enough give no line."""

    def __init__(self, points: np.ndarray, max_gap_m: float = 0.3) -> None:
        pts = np.asarray(points, float).reshape(-1, 2)
        self.points = pts
        n = np.full((len(pts), 2), np.nan)
        if len(pts) >= 3:
            prev, nxt = pts[:-2], pts[2:]
            d = nxt - prev
            length = np.hypot(d[:, 0], d[:, 1])
            gap = np.maximum(np.hypot(*(pts[1:-1] - prev).T), np.hypot(*(nxt - pts[1:-1]).T))
            ok = (gap <= max_gap_m) & (length > 1e-6)
            # collinearity: the middle point within 5 cm of the chord
            off = np.abs(d[:, 0] * (pts[1:-1, 1] - prev[:, 1])
                         - d[:, 1] * (pts[1:-1, 0] - prev[:, 0])) / np.maximum(length, 1e-12)
            ok &= off <= 0.05
            n[1:-1][ok] = np.stack([-d[ok, 1], d[ok, 0]], 1) / length[ok, None]
        good = np.isfinite(n[:, 0])
        self.line_points = pts[good]
        self.normals = n[good]
        self._tree = None

    @classmethod
    def from_lines(cls, line_points: np.ndarray, normals: np.ndarray) -> PointTarget:
        """A target of given line points (m, 2) and their unit normals (m, 2)."""
        target = cls(np.zeros((0, 2)))
        target.line_points = np.asarray(line_points, float).reshape(-1, 2)
        target.normals = np.asarray(normals, float).reshape(-1, 2)
        return target

    @classmethod
    def union(cls, targets: list[PointTarget]) -> PointTarget:
        """One target of the lines of several (each scan's lines were found in its own
        beam order, so no line joins two scans)."""
        if not targets:
            return cls(np.zeros((0, 2)))
        return cls.from_lines(np.concatenate([t.line_points for t in targets]),
                              np.concatenate([t.normals for t in targets]))

    def transformed(self, pose: np.ndarray) -> PointTarget:
        """The same lines seen from a frame in which this target's frame is at ``pose``."""
        c, s = math.cos(pose[2]), math.sin(pose[2])
        rot = np.array([[c, s], [-s, c]])
        return PointTarget.from_lines(self.line_points @ rot + pose[:2], self.normals @ rot)

    def __len__(self) -> int:
        return len(self.line_points)

    def correspond(self, points: np.ndarray, window_m: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        k = len(points)
        if not len(self.line_points):
            return np.zeros(k), np.zeros((k, 2)), np.zeros(k, bool)
        if self._tree is None:
            # deferred: the daemon aligns against curves only and never loads scipy
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.line_points)
        dist, idx = self._tree.query(points)
        n = self.normals[idx]
        r = np.sum(n * (points - self.line_points[idx]), axis=1)
        # the foot of the perpendicular must lie near the reference point (within the
        # window along the line too), else the pair is a different surface
        valid = (dist <= 2.0 * window_m) & (np.abs(r) <= window_m)
        return np.where(valid, r, 0.0), n, valid


__all__ = ["AlignResult", "AlignSettings", "CurveTarget", "PointTarget", "PriorCheck",
           "Target", "align", "body_points", "check_prior", "fuse_increment", "search_heading",
           "to_world"]
