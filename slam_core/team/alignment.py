"""Map-to-map alignment: refine the rendezvous transform by lining a teammate's polynomials
up with one's own where they overlap (not in the paper).

The transform from a mutual detection is only as good as two bearings: with 1 deg bearing
noise its heading is uncertain by ~1.4 deg, i.e. 5-7 cm at 2-3 m from the rendezvous.
:func:`align_maps` estimates the correction Delta = (dx, dy, dtheta) of the transform pose
from the overlaps, two rows per overlapping (received curve, own landmark) pair:

* offset: the mean signed distance of the received points from our curve (along its
  normal), variance = our c0's + the sender's c0's + the residual misfit;
* angle: the received curve's angle relative to ours (the slope of that distance along
  the curve), variance = both robots' heading variances (a map's orientation error is the
  heading error of the robot that drew it) + the misfit's slope noise;

each a linear function of Delta at the current estimate; the maximum a posteriori Delta
under the detection's covariance (the prior) by Gauss-Newton, re-associating coarse to
fine.  A robust test refuses it when the maps disagree (chi^2), when it is implausible
under the detection (Mahalanobis), or when the geometry constrains no direction better
than the detection; a direction the overlaps do not constrain (the slide along parallel
walls) keeps the detection's value.

The receiver's filter (:mod:`slam_core.team.fusion`) uses the refined pose as its
linearisation point and fuses the same offset and angle rows once, with the detection's
transform as prior: the alignment's own covariance (``posterior_cov``) is reported, not
used, so our map is not counted twice.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import dataclass, replace

import numpy as np

from slam_core.geometry import nearest_points_stepwise, run_to_end, wrap_angle
from slam_core.polynomial import polyder, sample_curve
from slam_core.slam import PolySlam
from slam_core.team.transform import FrameTransform


@dataclass(frozen=True)
class AlignmentReport:
    matched: int
    iterations: int
    correction: tuple[float, float, float]
    """Delta = (dx_m, dy_m, dtheta_rad) applied to the transform pose."""
    rms_before_m: float
    """chi^2 of the rows at the detection's transform (:func:`align_maps`)."""
    rms_after_m: float
    """chi^2 of the rows at the correction."""
    applied: bool
    constrained_dof: int = 0
    """Directions of the transform the overlaps know at least as well as the detection."""
    posterior_cov: np.ndarray | None = None
    """(3, 3) covariance of the transform after the alignment."""


def own_map_samples(slam: PolySlam, spacing_m: float = 0.02
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points along every landmark of ``slam``, the unit normals there and the landmark
    slot of each point: (N, 2), (N, 2), (N,) int."""
    return run_to_end(own_map_samples_stepwise(slam, spacing_m))


def own_map_samples_stepwise(slam: PolySlam, spacing_m: float = 0.02, per_unit: int = 16
                             ) -> Generator[None, None,
                                            tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`own_map_samples` in units of ``per_unit`` landmarks, of the map as it is at
    the first step (copied then: ``slam`` may change between the steps)."""
    pts, normals, slots = [], [], []
    lm = slam.landmarks
    count = lm.count
    axes, xi_refs = lm.axis[:count].copy(), lm.xi_ref[:count].copy()
    shapes, domains = lm.shape[:count].copy(), lm.domain[:count].copy()
    c0s = slam.ekf.c0[:count].copy()
    for slot in range(count):
        if slot and slot % per_unit == 0:
            yield
        lo, hi = domains[slot]
        n = max(2, int(np.ceil((hi - lo) / spacing_m)) + 1)
        axis = int(axes[slot])
        curve = sample_curve(axis, float(xi_refs[slot]), shapes[slot], float(c0s[slot]),
                             (lo, hi), n)
        slope = polyder(shapes[slot], curve[:, axis] - xi_refs[slot])
        tangent = np.empty((n, 2))
        tangent[:, axis], tangent[:, 1 - axis] = 1.0, slope
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        pts.append(curve)
        normals.append(np.stack([-tangent[:, 1], tangent[:, 0]], 1))
        slots.append(np.full(n, slot))
    if not pts:
        return np.empty((0, 2)), np.empty((0, 2)), np.empty(0, np.int64)
    return np.vstack(pts), np.vstack(normals), np.concatenate(slots)


@dataclass(frozen=True)
class OverlapRow:
    """One received chain running along one of the receiver's landmarks, at a transform."""

    slot: int
    chain: int
    length_m: float
    offset_m: float
    """Mean signed distance (along the landmark's normal) of the received points."""
    angle_rad: float
    """Angle of the received curve relative to the landmark over the overlap (its residual
    slope along the landmark's tangent)."""
    jac_offset: np.ndarray
    """(3,) d offset / d Delta of the transform pose."""
    jac_angle: np.ndarray
    """(3,) d angle / d Delta (about (0, 0, 1))."""
    misfit_var: float
    """Variance of the residuals about their line, m^2."""


def overlap_rows(pose: np.ndarray, pts_l: list[np.ndarray], own: np.ndarray,
                 normals: np.ndarray, own_slots: np.ndarray, gate_m: float,
                 min_length_m: float) -> list[OverlapRow]:
    """Every (received chain, own landmark) pair running within ``gate_m`` of each other
    for at least ``min_length_m``, with the transform ``pose`` (x, y, theta) of l's frame.

    ``pts_l``: each received chain densified, in l's frame, (K, 2) each; ``own``, ``normals``,
    ``own_slots``: :func:`own_map_samples`.
    """
    return run_to_end(overlap_rows_stepwise(pose, pts_l, own, normals, own_slots, gate_m,
                                            min_length_m))


def overlap_rows_stepwise(pose: np.ndarray, pts_l: list[np.ndarray], own: np.ndarray,
                          normals: np.ndarray, own_slots: np.ndarray, gate_m: float,
                          min_length_m: float, block_pairs: int = 1 << 15
                          ) -> Generator[None, None, list[OverlapRow]]:
    """:func:`overlap_rows` in units of about ``block_pairs`` (received point, own point)
    pairs of the nearest-point search (a chain longer than that is split), the same rows.
    A chain is searched against our points within ``gate_m`` of its bounding box only."""
    x, y, th = (float(v) for v in pose)
    c, s = np.cos(th), np.sin(th)
    rot = np.array([[c, -s], [s, c]])
    rows = []
    pairs = 0
    margin = gate_m * (1.0 + 1e-6)  # rounding of the box's edges cannot drop a point
    for index, v in enumerate(pts_l):
        if len(v) < 2:
            continue
        rv = v @ rot.T
        q = rv + (x, y)
        # only our points within the gate of the chain's bounding box can be within the
        # gate of one of its points: the nearest one is the same (and the lowest index)
        lo, hi = q.min(axis=0) - margin, q.max(axis=0) + margin
        box = np.flatnonzero((own[:, 0] >= lo[0]) & (own[:, 0] <= hi[0])
                             & (own[:, 1] >= lo[1]) & (own[:, 1] <= hi[1]))
        pairs += len(own) // 16  # the box test
        if not len(box):
            continue
        if pairs and pairs + len(q) * len(box) > block_pairs:
            yield
            pairs = 0
        pairs += len(q) * len(box)
        dist, within = yield from nearest_points_stepwise(own[box], q, block_pairs)
        idx = box[within]
        if len(q) > max(1, block_pairs // len(box)):  # it was split, and yielded after
            pairs = 0
        near = dist < gate_m
        for slot in np.unique(own_slots[idx[near]]):
            mine = near & (own_slots[idx] == slot)
            k = idx[mine]
            n = normals[k]
            tangent = np.stack([n[:, 1], -n[:, 0]], 1)
            along = np.einsum("ij,ij->i", tangent, q[mine])
            length = float(np.ptp(along)) if len(along) else 0.0
            if length < min_length_m:
                continue
            r = np.einsum("ij,ij->i", n, q[mine] - own[k])
            # dr/dDelta = n^T [I | J R v]
            A = np.column_stack([n[:, 0], n[:, 1],
                                 -n[:, 0] * rv[mine, 1] + n[:, 1] * rv[mine, 0]])
            w = along - along.mean()
            ww = float(w @ w)
            slope = float(w @ r) / ww
            resid = r - r.mean() - slope * w
            rows.append(OverlapRow(slot=int(slot), chain=index, length_m=length,
                                   offset_m=float(r.mean()), angle_rad=float(np.arctan(slope)),
                                   jac_offset=A.mean(axis=0), jac_angle=(w @ A) / ww,
                                   misfit_var=float(np.mean(resid**2))))
    return rows


def align_maps(transform: FrameTransform, chains_l: list[np.ndarray], slam: PolySlam,
               c0_vars_l: list[float], heading_var_l: float,
               gates_m: tuple[float, ...] = (0.3, 0.2, 0.1), min_length_m: float = 0.3,
               misfit_floor_m: float = 0.005, angle_floor_rad: float = 0.002,
               independent_spacing_m: float = 0.1, max_mahalanobis: float = 16.27,
               row_gate_chi2: float = 9.0, constrained_ratio: float = 1.0,
               max_iterations: int = 8) -> tuple[FrameTransform, AlignmentReport]:
    """Map-to-map alignment: the transform correction Delta that lines the received
    polynomials up with the receiver's own where they overlap.

    Each overlapping (received chain, own landmark) pair gives two rows: its mean offset
    along the landmark's normal and its relative angle.  Offset variance: the own c0's (the
    filter's), the sender's c0 (the wire's), the residual misfit; angle variance: the two
    robots' heading variances (a map's orientation error is the heading error of the robot
    that drew it), plus the misfit's slope noise over ``independent_spacing_m`` samples.
    The MAP correction under the detection's covariance as prior is found by Gauss-Newton,
    re-associating at the gates ``gates_m`` in turn (coarse to fine), rows beyond
    ``row_gate_chi2`` (normalised) dropped as wrong associations.

    The correction is refused unless (1) its Mahalanobis distance to the detection is
    within ``max_mahalanobis`` (chi^2, 3 dof, 99.9 %), (2) the rows agree with each other
    (their chi^2 within its 99 % bound) and (3) the overlap geometry constrains at least
    one direction at least ``constrained_ratio`` times as well as the prior does (whitened
    information eigenvalue).  Directions it does not constrain keep the detection's value:
    with parallel walls only, the slide along them is not corrected.

    The same work in bounded units: :func:`align_maps_stepwise`.

    Returns the refined transform (its ``pose``; ``cov`` is the posterior of the
    alignment alone, the report's ``posterior_cov``) and the report.
    """
    return run_to_end(align_maps_stepwise(
        transform, chains_l, slam, c0_vars_l, heading_var_l, gates_m=gates_m,
        min_length_m=min_length_m, misfit_floor_m=misfit_floor_m,
        angle_floor_rad=angle_floor_rad, independent_spacing_m=independent_spacing_m,
        max_mahalanobis=max_mahalanobis, row_gate_chi2=row_gate_chi2,
        constrained_ratio=constrained_ratio, max_iterations=max_iterations))


def align_maps_stepwise(transform: FrameTransform, chains_l: list[np.ndarray],
                        slam: PolySlam, c0_vars_l: list[float], heading_var_l: float,
                        gates_m: tuple[float, ...] = (0.3, 0.2, 0.1),
                        min_length_m: float = 0.3, misfit_floor_m: float = 0.005,
                        angle_floor_rad: float = 0.002, independent_spacing_m: float = 0.1,
                        max_mahalanobis: float = 16.27, row_gate_chi2: float = 9.0,
                        constrained_ratio: float = 1.0, max_iterations: int = 8,
                        block_pairs: int = 1 << 15
                        ) -> Generator[None, None, tuple[FrameTransform, AlignmentReport]]:
    """:func:`align_maps` as resumable work: a generator yielding after each unit (16 of
    the own map's landmarks sampled or of the received chains densified, about
    ``block_pairs`` point pairs of a nearest-point search, one Gauss-Newton solve),
    returning what :func:`align_maps` returns, the same values.  ``slam`` is read at the
    first step only (its map's samples, the variances used): it may move on between the
    steps."""
    # what is read of slam, at the first step (its samples are copied then too)
    own_var = np.diag(slam.ekf.P)[slam.ekf.index(np.arange(slam.landmarks.count))].copy()
    heading_var = float(slam.ekf.P[2, 2]) + heading_var_l
    own, normals, own_slots = yield from own_map_samples_stepwise(slam)
    pts_l = []
    for index, chain in enumerate(chains_l):
        if index and index % 16 == 0:
            yield
        pts_l.append(densify_chain(chain, 0.02))
    identity = AlignmentReport(0, 0, (0.0, 0.0, 0.0), float("nan"), float("nan"), False)
    if not len(own) or not any(len(v) for v in pts_l):
        return transform, identity
    prior = np.asarray(transform.cov, float) + np.eye(3) * 1e-12
    prior_inv = np.linalg.inv(prior)
    base = np.array(transform.pose, float)
    delta = np.zeros(3)
    current = prior
    it = 0
    rows: list[OverlapRow] = []
    e = W = J = np.empty(0)
    chi2_before = float("nan")
    for gate in gates_m:
        for _ in range(max_iterations):
            it += 1
            rows = yield from overlap_rows_stepwise(base + delta, pts_l, own, normals,
                                                    own_slots, gate, min_length_m,
                                                    block_pairs)
            if not rows:
                return transform, replace(identity, iterations=it)
            e, var, J = _stack(rows, own_var, c0_vars_l, heading_var, misfit_floor_m,
                               angle_floor_rad, independent_spacing_m)
            # innovation gate: the row's own variance and the transform's current one
            keep = e**2 <= row_gate_chi2 * (var + np.einsum("ij,jk,ik->i", J, current, J))
            if not keep.any():
                return transform, replace(identity, matched=len(rows), iterations=it)
            e, var, J = e[keep], var[keep], J[keep]
            W = 1.0 / var
            if np.isnan(chi2_before):
                chi2_before = float(e @ (W * e))
            H = (J * W[:, None]).T @ J + prior_inv
            g = (J * W[:, None]).T @ e + prior_inv @ delta
            step = -np.linalg.solve(H, g)
            current = np.linalg.inv(H)
            delta += step
            if np.max(np.abs(step)) < 1e-5:
                break
            yield
    info = (J * W[:, None]).T @ J
    posterior = np.linalg.inv(info + prior_inv)
    posterior = 0.5 * (posterior + posterior.T)
    # whitened information: how many times better than the prior each direction is known
    chol = np.linalg.cholesky(prior)
    lam, vec = np.linalg.eigh(chol.T @ info @ chol)
    constrained = lam >= constrained_ratio
    # keep the correction only along the directions the overlaps constrain
    whitened = np.linalg.solve(chol, delta)
    kept = chol @ (vec[:, constrained] @ (vec[:, constrained].T @ whitened))
    chi2 = float(e @ (W * e))
    mahalanobis = float(kept @ prior_inv @ kept)
    dof = max(1, len(e) - int(np.count_nonzero(constrained)))
    accept = bool(constrained.any() and mahalanobis <= max_mahalanobis
                  and chi2 <= _chi2_99(dof))
    report = AlignmentReport(matched=len(e), iterations=it,
                             correction=(float(kept[0]), float(kept[1]), float(kept[2])),
                             rms_before_m=chi2_before, rms_after_m=chi2, applied=accept,
                             constrained_dof=int(np.count_nonzero(constrained)),
                             posterior_cov=posterior)
    if not accept:
        return transform, report
    pose = base + kept
    pose[2] = wrap_angle(float(pose[2]))
    pose.flags.writeable = False
    posterior.flags.writeable = False
    return replace(transform, pose=pose, cov=posterior), report


def _stack(rows: list[OverlapRow], own_var: np.ndarray, c0_vars_l: list[float],
           heading_var: float, misfit_floor_m: float, angle_floor_rad: float, spacing_m: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals, variances and Jacobians (k, 3) of the rows: offset then angle of each."""
    e, var, J = [], [], []
    for row in rows:
        # our c0 moves the curve along its dependent axis, i.e. along the normal by at most
        # that much: its full variance (conservative)
        misfit = max(row.misfit_var, misfit_floor_m**2)
        e.append(row.offset_m)
        var.append(float(own_var[row.slot]) + c0_vars_l[row.chain] + misfit)
        J.append(row.jac_offset)
        n_independent = max(2.0, row.length_m / spacing_m)
        e.append(row.angle_rad)
        var.append(heading_var + 12.0 * misfit / (n_independent * row.length_m**2)
                   + angle_floor_rad**2)
        J.append(row.jac_angle)
    return np.array(e), np.array(var), np.array(J)


def _chi2_99(dof: int) -> float:
    """99 % point of chi^2(dof) (Wilson-Hilferty; within 1 % of the exact value)."""
    z = 2.3263478740408408
    k = float(dof)
    return k * (1.0 - 2.0 / (9.0 * k) + z * math.sqrt(2.0 / (9.0 * k))) ** 3


def densify_chain(chain: np.ndarray, step_m: float) -> np.ndarray:
    """The points of a polyline (K, 2) every ``step_m`` or less along each segment (each
    split into ceil(length / step_m) equal parts), its last vertex included: (M, 2)."""
    chain = np.asarray(chain, float)
    d = chain[1:] - chain[:-1]
    parts = np.maximum(1, np.ceil(np.hypot(d[:, 0], d[:, 1]) / step_m).astype(np.int64))
    segment = np.repeat(np.arange(len(d)), parts)
    index = np.arange(len(segment)) - np.repeat(np.cumsum(parts) - parts, parts)
    # t = index * (1 / parts), as np.linspace(0, 1, parts, endpoint=False) computes it
    t = index * (1.0 / parts)[segment]
    return np.vstack([chain[:-1][segment] + t[:, None] * d[segment], chain[-1:]])
