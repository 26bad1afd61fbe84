"""Fusing a teammate's polynomials into one's own filter by covariance (not in the paper).

The rendezvous transform ``t = T_l0,j0`` is one random quantity shared by every polynomial
received in one MapDelta: a heading error of 1 deg moves them all together.  Treating each
received polynomial as an independent measurement would count that error once per
polynomial and make the receiver over-confident.  So, for the duration of one delta, the
filter state ``X`` (pose and c0's) is augmented with ``t``:

    t - t_hat = J_j (x_j - x_j_hat) + r,     r ~ N(0, Sigma_rest)

``J_j = dT/dx_j`` (the transform is computed from the receiver's own pose) and
``Sigma_rest`` the part of the transform covariance from the sender's pose and the mutual
detection, independent of ``X`` before the first exchange between the two.  Then

* **overlap** — a received curve that runs along one of the receiver's own landmarks q is a
  measurement of ``c0_q``: over the overlap, the mean offset ``d`` along q's dependent axis
  between the received points and q's curve.  With the chain mapped by a linearisation
  point ``t_a`` (the refined alignment, or the detection's transform):

      z = c0_q_hat + d(t_a),   h(X, t) = c0_q - g_T (t - t_a),   R = g_c0^2 var(c0_l) + misfit

  ``g_T`` (3,) is the mean of ``d``'s derivative over the overlap points, ``g_c0`` that of
  the sender's c0.  Every such row and ``t`` are updated together (one batched EKF update,
  each row gated by chi^2), so the overlap also *estimates* ``t``: the shared error is
  counted once, and the receiver's pose moves only through its true correlation with t.
* **new** — a received curve over a part of the boundary the receiver has not mapped is
  inserted (Neira-Tardos) as ``c0_new = g(t) + v``: its cross-covariance with ``X`` and
  with the other new landmarks comes from ``t``'s posterior, its variance is the full
  transform uncertainty plus the sender's own.

With ``own_fixed`` the overlap rows update ``t`` alone (Schmidt-Kalman: the gain on ``X``
is zero, ``t``'s covariance and cross-covariance follow that gain exactly), so the
receiver's own estimate is never moved by a received curve and never made more certain;
the received curves then only calibrate the transform for the new ones.

Finally ``t`` is marginalised out (its rows and columns dropped).  What is not modelled:
the sender's c0's are correlated with its pose (not on the wire), and after a first
exchange later ones between the same robots are correlated (the transform's first-order
covariance is then optimistic; :mod:`slam_core.team.transform`).

Pure computation: works on the arrays of a :class:`slam_core.slam.PolySlam`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from slam_core.geometry import wrap_angle
from slam_core.polynomial import PolyFit, polyder, polyval, slope_pose_jacobian
from slam_core.slam import PolySlam
from slam_core.team.transform import FrameTransform

#: chi^2 (1 dof, 99 %) gate of one overlap row.
OVERLAP_GATE_CHI2 = 6.63


@dataclass(frozen=True)
class Overlap:
    """One received curve running along the receiver's landmark ``slot``."""

    slot: int
    offset_m: float
    """Mean of (received v - landmark v) along the landmark's dependent axis, at t_a."""
    g_t: np.ndarray
    """(3,) d offset / d t."""
    var: float
    """Variance of the offset from everything but t (sender's c0, misfit), m^2."""
    tag: object = None
    """The caller's label, handed back in :attr:`FusionResult.fused_tags`."""
    angle_rad: float = 0.0
    """Angle of the received curve relative to the landmark over the overlap, at t_a."""
    angle_var: float = math.inf
    """Its variance from everything but t (rad^2); inf: no angle row."""


@dataclass(frozen=True)
class NewCurve:
    """One received curve over unmapped boundary, refitted in the receiver's frame at t_a."""

    fit: PolyFit
    g_t: np.ndarray
    """(3,) d c0 / d t."""
    var: float
    """Variance of c0 from everything but t, m^2."""
    tag: object = None
    """The caller's label, handed back in :attr:`FusionResult.created_tags`."""


@dataclass
class FusionResult:
    fused: int = 0
    gated: int = 0
    created: int = 0
    withheld: int = 0
    map_full: int = 0
    pose_shift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """How far the overlaps moved the receiver's pose (m, m, rad)."""
    transform_pose: np.ndarray | None = None
    """(3,) posterior mean of t = T_l0,j0."""
    transform_cov: np.ndarray | None = None
    """(3, 3) its posterior covariance."""
    fused_tags: list = field(default_factory=list)
    """(slot, tag) of every overlap that passed the gate."""
    created_tags: list = field(default_factory=list)
    """(slot, tag) of every new landmark."""


def overlap_offset(slam: PolySlam, slot: int, points_j: np.ndarray, points_l: np.ndarray,
                   transform: FrameTransform, axis_l: int, c0_var_l: float,
                   misfit_floor_m: float, heading_var: float = math.inf,
                   min_angle_length_m: float = 0.3, spacing_m: float = 0.1,
                   angle_floor_rad: float = 0.002) -> Overlap | None:
    """The :class:`Overlap` of received points (K, 2) — in j's frame at t_a and in l's
    frame — with landmark ``slot``; None when fewer than 4 points lie in its domain.

    With a finite ``heading_var`` (the two robots' heading variances: a map's orientation
    error is the heading error of the robot that drew it) and an overlap at least
    ``min_angle_length_m`` long, the overlap also gives an angle row: the relative angle
    of the two curves, variance ``heading_var`` + the misfit's slope noise over samples
    ``spacing_m`` apart + ``angle_floor_rad``^2 (:func:`slam_core.team.alignment.align_maps`
    uses the same rows).
    """
    lm = slam.landmarks
    a = int(lm.axis[slot])
    u, v = points_j[:, a], points_j[:, 1 - a]
    inside = (u >= lm.domain[slot, 0]) & (u <= lm.domain[slot, 1])
    if np.count_nonzero(inside) < 4:
        return None
    u, v, p_l = u[inside], v[inside], points_l[inside]
    w = u - lm.xi_ref[slot]
    resid = v - polyval(lm.shape[slot], float(slam.ekf.c0[slot]), w)
    slope = polyder(lm.shape[slot], w)
    # the offset at fixed u moves by  dp[v] - p'(u) dp[u]  for a point displacement dp
    e = np.zeros((len(u), 2))
    e[:, 1 - a], e[:, a] = 1.0, -slope
    th = float(transform.pose[2])
    c, s = np.cos(th), np.sin(th)
    # dp_j/dt = [I | J R p_l]
    rp = p_l @ np.array([[c, -s], [s, c]]).T
    g_t = np.array([e[:, 0].mean(), e[:, 1].mean(),
                    float(np.mean(-e[:, 0] * rp[:, 1] + e[:, 1] * rp[:, 0]))])
    # dp_j/dc0_l = R e_v(l)
    e_vl = np.zeros(2)
    e_vl[1 - axis_l] = 1.0
    g_c0 = float(np.mean(e @ (np.array([[c, -s], [s, c]]) @ e_vl)))
    misfit = max(float(np.var(resid)), misfit_floor_m**2)
    angle, angle_var = 0.0, math.inf
    length = float(np.ptp(u) * math.sqrt(1.0 + float(np.mean(slope)) ** 2))
    if math.isfinite(heading_var) and length >= min_angle_length_m:
        wc = w - w.mean()
        rate = float(wc @ (resid - resid.mean())) / float(wc @ wc)
        # relative angle: atan(p' + d resid/du) - atan(p'), averaged over the overlap; with
        # x2 as the variate the curve's direction angle is pi/2 - atan(p')
        angle = float(np.mean(np.arctan(slope + rate) - np.arctan(slope))) * (1 - 2 * a)
        lin = np.polyval(np.polyfit(wc, resid, 1), wc)
        scatter = max(float(np.mean((resid - lin) ** 2)), misfit_floor_m**2)
        n_independent = max(2.0, length / spacing_m)
        angle_var = (heading_var + 12.0 * scatter / (n_independent * length**2)
                     + angle_floor_rad**2)
    return Overlap(slot=slot, offset_m=float(resid.mean()), g_t=g_t,
                   var=g_c0**2 * c0_var_l + misfit, angle_rad=angle, angle_var=angle_var)


def fuse(slam: PolySlam, transform_prior: FrameTransform, rest_cov: np.ndarray,
         t_a: np.ndarray, overlaps: list[Overlap], new: list[NewCurve],
         new_max_std_m: float = math.inf, own_fixed: bool = False) -> FusionResult:
    """Update ``slam`` with ``overlaps`` and insert ``new`` (module docstring), in place.

    ``transform_prior`` is the detection's transform (its pose is the prior mean of t, its
    ``jac_pose_j`` ties t to the receiver's pose); ``t_a`` the linearisation point the
    overlaps and new curves were computed at.  ``own_fixed``: the overlaps update t only
    (a Schmidt "consider" update: the receiver's pose and landmarks are not moved and
    their covariance is unchanged; t's posterior and its cross-covariance with them are
    the exact ones for that gain), so a received curve never moves our own estimate.
    """
    ekf = slam.ekf
    n = ekf.dim
    J_j = transform_prior.jac_pose_j
    P = ekf.P
    # joint [X; t]
    Z = np.empty(n + 3)
    Z[:n] = ekf.x
    Z[n:] = transform_prior.pose
    PZ = np.empty((n + 3, n + 3))
    PZ[:n, :n] = P
    P_tX = J_j @ P[:3, :]
    PZ[n:, :n] = P_tX
    PZ[:n, n:] = P_tX.T
    PZ[n:, n:] = J_j @ P[:3, :3] @ J_j.T + rest_cov
    result = FusionResult()
    t_cols = slice(n, n + 3)

    def t_offset() -> np.ndarray:
        d = Z[n:] - t_a
        d[2] = wrap_angle(float(d[2]))
        return d

    if overlaps:
        k = len(overlaps)
        angled = [i for i, ov in enumerate(overlaps) if math.isfinite(ov.angle_var)]
        H = np.zeros((k + len(angled), n + 3))
        y = np.empty(k + len(angled))
        R = np.empty(k + len(angled))
        dt = t_offset()
        for i, ov in enumerate(overlaps):
            q = ekf.index(ov.slot)
            H[i, q] = 1.0
            H[i, t_cols] = -ov.g_t
            # y = z - h(Z_hat) = (c0_q_hat + d) - (c0_q_hat - g_T (t_hat - t_a))
            y[i] = ov.offset_m + float(ov.g_t @ dt)
            R[i] = ov.var
        for row, i in enumerate(angled, start=k):
            # the received curve turns with t's heading: z = angle(t_a), h = -(t_th - t_a,th)
            H[row, n + 2] = -1.0
            y[row] = overlaps[i].angle_rad + float(dt[2])
            R[row] = overlaps[i].angle_var
        S = H @ PZ @ H.T + np.diag(R)
        ok = y**2 <= OVERLAP_GATE_CHI2 * np.diag(S)
        # an overlap whose offset is refused gives no angle row either
        for row, i in enumerate(angled, start=k):
            ok[row] &= ok[i]
        result.gated = int(k - np.count_nonzero(ok[:k]))
        if ok.any():
            H, y, S = H[ok], y[ok], S[np.ix_(ok, ok)]
            PHt = PZ @ H.T
            K = np.linalg.solve(S, PHt.T).T
            pose_before = Z[:3].copy()
            if own_fixed:
                # gain zero on X: P_tt -= K_t S K_t^T, P_tX -= K_t (H P)_X, P_XX unchanged
                K_t = K[n:]
                Z[n:] += K_t @ y
                PZ[n:, :n] -= K_t @ PHt[:n].T
                PZ[:n, n:] = PZ[n:, :n].T
                PZ[n:, n:] -= K_t @ S @ K_t.T
            else:
                correction = K @ PHt.T
                cal = ekf.considered
                if cal is not None:  # Schmidt on the odometry calibration (PolyEKF.update)
                    correction[cal, cal] = 0.0
                    K[cal] = 0.0
                Z += K @ y
                PZ -= correction
            PZ = 0.5 * (PZ + PZ.T)
            result.fused = int(np.count_nonzero(ok[:k]))
            result.fused_tags = [(ov.slot, ov.tag) for ov, kept in zip(overlaps, ok[:k],
                                                                         strict=True) if kept]
            shift = Z[:3] - pose_before
            result.pose_shift = (float(shift[0]), float(shift[1]),
                                 float(wrap_angle(float(shift[2]))))
    Z[2] = wrap_angle(float(Z[2]))
    Z[n + 2] = wrap_angle(float(Z[n + 2]))
    result.transform_pose = Z[n:].copy()
    result.transform_cov = PZ[n:, n:].copy()
    if not own_fixed:  # (own_fixed: X and P_XX bit for bit as they were)
        ekf.x[:] = Z[:n]
        P[:, :] = PZ[:n, :n]

    dt = t_offset()
    # where the old state's entries are as landmarks are added: the odometry calibration,
    # if any, stays last in the state and moves by one place per landmark
    per = ekf.per_landmark  # states per landmark: c0 (and with slope states b_1)
    n_before = 3 + per * ekf.n_landmarks
    old_rows = np.arange(n) if ekf.n_calibration else slice(0, n)
    # state rows of the landmarks added and their Jacobians d(state)/dt
    added_rows = np.empty(per * len(new), np.intp)
    added_g = np.empty((per * len(new), 3))
    n_added = 0
    for cand in new:
        if ekf.n_landmarks >= ekf.max_landmarks:
            result.map_full += 1
            slam.map_full_events += 1
            continue
        g = cand.g_t
        c0 = cand.fit.c0 + float(g @ dt)
        var = float(g @ PZ[t_cols, t_cols] @ g) + cand.var
        if var > new_max_std_m**2:
            result.withheld += 1
            continue
        if per == 1:
            slot = ekf.add_landmark(c0, np.zeros(3), var)
            G_t = g[None, :]
        else:
            # the received curve turns with t's heading
            b1 = float(cand.fit.shape[-1])
            g_slope = slope_pose_jacobian(cand.fit.axis, b1)
            slope_var = float(g_slope @ PZ[t_cols, t_cols] @ g_slope) + cand.fit.slope_var
            slot = ekf.add_landmark(c0, np.zeros(3), var, b1, None, slope_var)
            G_t = np.vstack([g, g_slope])  # c0 and slope correlated through t (below)
        m = ekf.index(slot)
        Pn = ekf.P
        if ekf.n_calibration:
            old_rows[n_before:] = np.arange(n_before, n) + per * (n_added // per + 1)
        for j in range(per):
            gj = G_t[j]
            Pn[m + j, old_rows] = Pn[old_rows, m + j] = gj @ PZ[t_cols, :n]
            if n_added:  # with the other new landmarks, through t (vectorised: up to ~100)
                rows = added_rows[:n_added]
                Pn[m + j, rows] = Pn[rows, m + j] = \
                    added_g[:n_added] @ (gj @ PZ[t_cols, t_cols])
            added_rows[n_added], added_g[n_added] = m + j, gj
            n_added += 1
        # a teammate's landmark: its sensors confirmed it (slam_core/lifecycle.py)
        slam.landmarks.append(cand.fit.axis, cand.fit.xi_ref, cand.fit.shape,
                              cand.fit.domain, slam.step_count, confirmed=True)
        result.created += 1
        result.created_tags.append((slot, cand.tag))
    slam.sync_slopes()
    return result
