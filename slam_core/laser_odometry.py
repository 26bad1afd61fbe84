"""Laser odometry: each scan aligned against a local map of the last few scans, fused with
the wheel odometry (issue 14, the ``--scan-odometry`` of the CARMEN replay).

Aligning a scan against the previous scan alone (scan to scan) lets every scan's
alignment error enter the chain: on the CARMEN logs the heading drifts by 15–20° over a
log.  Here the reference is a *local map*: the line points and normals of the last
``local_map_scans`` scans, each placed at its own laser-odometry pose
(:class:`~slam_core.scan_align.PointTarget.union`): the reference covers more of the
scene than one scan, and one scan's placement error is shared with four others.  Before
Gauss–Newton the heading is searched over the wheels' uncertainty
(:func:`~slam_core.scan_align.search_heading`): a 1 m step with a few degrees of wheel
heading error otherwise pairs the far points with the wrong walls.  Measured on the six
CARMEN logs: docs/algorithm-choices.md.

The local map holds only poses of this odometry chain and points of the beams given to it,
never the filter's estimate: when the filter's own beams are disjoint from these (the
replay gives it the others), the fused increment stays independent of the filter's update.

Pure computation (numpy; the point targets query a k-d tree, scipy imported on first use).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from slam_core.geometry import compose, inverse
from slam_core.scan_align import (
    AlignResult,
    AlignSettings,
    PointTarget,
    align,
    fuse_increment,
    search_heading,
)


@dataclass(frozen=True)
class LaserOdometrySettings:
    align: AlignSettings = field(default_factory=lambda: AlignSettings(
        window_start_m=1.0, window_end_m=0.1, max_iterations=12))
    """Alignment schedule: a wide first window (a 1 m step with the wheels' heading
    error), bounded iterations."""
    gate_chi2: float = 16.27
    """χ² (3 dof, 99.9 %) beyond which the alignment contradicts the wheels and is not used."""
    floor_std: tuple[float, float, float] = (0.025, 0.025, math.radians(0.3))
    """Standard deviations (m, m, rad) added to the alignment's covariance: (Jᵀ W J)⁻¹ of
    ~200 point-to-line pairs claims 2 mm / 0.06°, while scan-to-scan increments differ from
    the CARMEN corrected poses' by 2.4 cm / 0.3° (median, CSAIL)."""
    local_map_scans: int = 5
    """Scans in the local map (1: scan to scan)."""
    heading_search_sigmas: float = 3.0
    """Before the alignment, the heading is searched over ± this many standard
    deviations of the wheels' heading increment (:func:`~slam_core.scan_align.search_heading`;
    0: no search), at least ``heading_search_min_rad``."""
    heading_search_min_rad: float = math.radians(2.0)
    heading_search_step_rad: float = math.radians(0.5)
    heading_search_window_m: float = 0.15
    max_gap_m: float = 0.3
    """Depth jump (m) between neighbouring beams beyond which a point gives no line."""

    def __post_init__(self) -> None:
        if self.local_map_scans < 1:
            raise ValueError(f"local_map_scans must be >= 1, got {self.local_map_scans}")
        if not (math.isfinite(self.gate_chi2) and self.gate_chi2 > 0):
            raise ValueError(f"gate_chi2 must be > 0, got {self.gate_chi2}")
        if len(self.floor_std) != 3 or not all(math.isfinite(v) and v >= 0
                                               for v in self.floor_std):
            raise ValueError(f"floor_std must be three values >= 0, got {self.floor_std}")
        if not (math.isfinite(self.heading_search_sigmas) and self.heading_search_sigmas >= 0):
            raise ValueError(f"heading_search_sigmas must be >= 0, got "
                             f"{self.heading_search_sigmas}")
        if not (self.heading_search_step_rad > 0 and self.heading_search_window_m > 0
                and self.heading_search_min_rad >= 0):
            raise ValueError("heading search step and window must be > 0, its minimum "
                             "span >= 0")
        if not (math.isfinite(self.max_gap_m) and self.max_gap_m > 0):
            raise ValueError(f"max_gap_m must be > 0, got {self.max_gap_m}")

    @property
    def floor_cov(self) -> np.ndarray:
        return np.diag(np.square(self.floor_std))


@dataclass(frozen=True)
class OdometryStep:
    """One scan's laser odometry."""

    increment: np.ndarray
    """(3,) pose increment in the previous scan's body frame (wheels fused with the
    alignment, or the wheels alone when refused)."""
    cov: np.ndarray
    """(3, 3) its covariance."""
    accepted: bool
    """The alignment was fused (not too few pairs, not contradicting the wheels)."""
    alignment: AlignResult | None
    """The alignment against the local map (None: the local map gave no line)."""


class LaserOdometry:
    """Scan-to-local-map laser odometry in its own frame (the first scan's pose is 0)."""

    def __init__(self, noise_var_m2: float, settings: LaserOdometrySettings | None = None
                 ) -> None:
        if not (math.isfinite(noise_var_m2) and noise_var_m2 > 0):
            raise ValueError(f"noise_var_m2 must be > 0, got {noise_var_m2}")
        self.settings = settings or LaserOdometrySettings()
        self.noise_var_m2 = float(noise_var_m2)
        self.pose = np.zeros(3)
        """Laser-odometry pose of the latest scan (frame of the first scan)."""
        self._scans: deque[tuple[np.ndarray, PointTarget]] = deque(
            maxlen=self.settings.local_map_scans)

    @property
    def started(self) -> bool:
        return bool(self._scans)

    def start(self, points_body: np.ndarray) -> None:
        """The first scan's points (k, 2) in its body frame: the local map's first scan."""
        self.pose = np.zeros(3)
        self._scans.clear()
        self._add(points_body)

    def step(self, odometry: np.ndarray, odometry_cov: np.ndarray,
             points_body: np.ndarray) -> OdometryStep:
        """The next scan: the wheels' increment (3,) since the previous scan and its
        covariance (3, 3), the scan's points (k, 2) in its body frame.  Returns the fused
        increment; the scan joins the local map at the pose it gives."""
        if not self.started:
            raise RuntimeError("LaserOdometry.start must be given the first scan")
        odometry = np.asarray(odometry, float)
        target = self.local_map()
        result = None
        if len(target):
            points = np.asarray(points_body, float).reshape(-1, 2)
            start = odometry
            cfg = self.settings
            if cfg.heading_search_sigmas > 0:
                span = max(cfg.heading_search_sigmas * math.sqrt(float(odometry_cov[2][2])),
                           cfg.heading_search_min_rad)
                start = search_heading(points, odometry, target, span,
                                       cfg.heading_search_step_rad,
                                       cfg.heading_search_window_m)
            result = align(points, self.noise_var_m2, start, target, cfg.align)
            fused, cov, accepted = fuse_increment(odometry, odometry_cov, result,
                                                  self.settings.gate_chi2,
                                                  self.settings.floor_cov)
        else:
            fused, cov, accepted = odometry, np.asarray(odometry_cov, float), False
        self.pose = compose(self.pose, fused)
        self._add(points_body)
        return OdometryStep(fused, cov, accepted, result)

    def local_map(self) -> PointTarget:
        """The local map's lines in the body frame of the latest scan."""
        to_latest = inverse(self.pose)
        return PointTarget.union([target.transformed(compose(to_latest, pose))
                                  for pose, target in self._scans])

    def _add(self, points_body: np.ndarray) -> None:
        self._scans.append((self.pose.copy(),
                            PointTarget(points_body, max_gap_m=self.settings.max_gap_m)))


__all__ = ["LaserOdometry", "LaserOdometrySettings", "OdometryStep"]
