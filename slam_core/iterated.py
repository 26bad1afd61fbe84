"""Iterated EKF update with re-association at each iterate (large motions between scans).

A 1 m / 20° motion between scans leaves the predicted pose far enough off that (a) points
computed from it are compared with the wrong landmarks and (b) the range model linearised
there is poor.  The iterated EKF (Gauss-Newton on the MAP cost, Bell & Cathey 1993)
re-linearises at the posterior until it settles; here each iterate also *re-associates*
the beams at the new pose, so the iteration doubles as a scan-to-map alignment of the beams
against the polynomials whose prior is the prediction — without counting any range twice:
only the final rows enter the filter, once.

At iterate ``x_i`` (pose only; the map part stays at the prior) the rows are
``y_i = z - h(x_i) - H_i (x⁻ - x_i)`` with ``H_i`` the Jacobian at ``x_i``; the next iterate
is ``x⁻ + K_i y_i`` (pose part), the final update the ordinary batched EKF update from
``x⁻, P⁻`` with the last rows.

The caller supplies ``rows_at(pose) -> (Rows, beam)``: every candidate (beam, landmark)
pairing linearised at ``pose``; association statistics are in :mod:`slam_core.association`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from slam_core.association import (
    Rows,
    innovation_covariance,
    jcbb,
    nearest_compatible,
)
from slam_core.geometry import wrap_angle


@dataclass
class IteratedResult:
    rows: Rows | None
    """The chosen rows (innovations relative to the prior), or None when none."""
    beams: np.ndarray
    """(m,) the beam of each chosen row."""
    iterations: int
    candidates: int


def iterate_association(P: np.ndarray, prior_pose: np.ndarray,
                        rows_at: Callable[[np.ndarray], tuple[Rows, np.ndarray]],
                        gate_chi2: float, joint_gates: np.ndarray | None,
                        max_iterations: int = 3, tol_m: float = 1e-3,
                        tol_rad: float = 1e-3, max_nodes: int = 200,
                        start_pose: np.ndarray | None = None) -> IteratedResult:
    """Re-linearise and re-associate until the pose settles; returns the final rows.

    ``joint_gates`` (χ² per number of pairings) turns on JCBB; None keeps the per-beam
    Mahalanobis nearest neighbour.  ``start_pose`` is the first linearisation point (the
    scan-to-map alignment's pose, slam_core.scan_align); None starts at the prior.  Only
    the linearisation point moves: the rows always are innovations relative to the prior.
    """
    pose = (prior_pose if start_pose is None else start_pose).copy()
    chosen_rows, chosen_beams = None, np.zeros(0, np.int64)
    it = 0
    cand = 0
    for it in range(1, max_iterations + 1):  # noqa: B007 (reported)
        rows, beam = rows_at(pose)
        cand = len(rows.y)
        if not cand:
            return IteratedResult(None, chosen_beams, it, 0)
        dx = prior_pose - pose
        dx[2] = wrap_angle(dx[2])
        y = rows.y - rows.H_pose @ dx
        rows = replace(rows, y=y)
        S = innovation_covariance(rows, P)
        d2 = y * y / np.diag(S)
        if joint_gates is None:
            keep = nearest_compatible(beam, d2, gate_chi2)
        else:
            d2m = np.where(d2 <= gate_chi2, d2, np.inf)
            keep = jcbb(beam, d2m, y, S, joint_gates, max_nodes=max_nodes)
        if not len(keep):
            return IteratedResult(None, chosen_beams, it, cand)
        chosen_rows, chosen_beams = rows.take(keep), beam[keep]
        Sk = S[np.ix_(keep, keep)]
        # pose rows of K: P_pose,gathered H^T S^-1
        PHt_pose = _pose_PHt(chosen_rows, P)
        step = PHt_pose @ np.linalg.solve(Sk, chosen_rows.y)
        new_pose = prior_pose + step
        new_pose[2] = wrap_angle(new_pose[2])
        moved = new_pose - pose
        moved[2] = wrap_angle(moved[2])
        pose = new_pose
        if np.hypot(moved[0], moved[1]) < tol_m and abs(moved[2]) < tol_rad:
            break
    return IteratedResult(chosen_rows, chosen_beams, it, cand)


def _pose_PHt(rows: Rows, P: np.ndarray) -> np.ndarray:
    """(3, k) pose rows of P Hᵀ."""
    cols = rows.c0_index()
    PHt = P[:3, :3] @ rows.H_pose.T + P[:3, cols] * rows.H_c0
    if rows.H_slope is not None:
        PHt += P[:3, cols + 1] * rows.H_slope
    return PHt


__all__ = ["IteratedResult", "iterate_association"]
