"""Statistical data association: Mahalanobis nearest neighbour and joint compatibility.

Separate from the measurement model: the caller gives, for each beam, its candidate
landmarks as already-linearised rows (innovation ``y``, the four non-zeros of ``H``: pose
and the landmark's ``c0`` slot, with slope states a fifth on its slope; measurement variance
``R``), and the state covariance ``P``.
Everything here is in terms of these rows, so a different range model (a sonar cone) plugs
in unchanged.

* :func:`innovation_covariance` -- ``S = H P Hᵀ + R`` of any set of sparse rows, from the
  gathered columns of ``P`` only.
* :func:`nearest_compatible` -- per beam, the candidate of least ``y² / S_ii`` inside the
  individual gate (the Mahalanobis replacement of the Euclidean ρ test).
* :func:`jcbb` -- joint compatibility branch and bound (Neira & Tardós 2001): the largest
  set of pairings whose *joint* innovation ``yᵀ S⁻¹ y`` passes the χ² test of its size,
  ties broken by the smaller joint NIS.  A pose error shifts every beam the same way, so
  pairings that are each plausible can be jointly impossible; this is what catches a scan
  matched one corridor door off.  Bounded by a node budget (the onboard CPU): when it runs
  out, the best hypothesis found so far is returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Rows:
    """k linearised range rows: row i touches the pose and ``c0`` of ``slots[i]`` (and, with
    ``H_slope``, that landmark's slope)."""

    y: np.ndarray
    """(k,) innovations."""
    H_pose: np.ndarray
    """(k, 3)."""
    H_c0: np.ndarray
    """(k,)."""
    slots: np.ndarray
    """(k,) landmark slot of each row."""
    R: np.ndarray
    """(k,) measurement variances, or (k, k) their covariance when rows are correlated
    (``SlamConfig.shape_correlation_length_m``)."""
    H_slope: np.ndarray | None = None
    """(k,) entries on the slope b_1 of ``slots[i]`` (slope states), or None: c0-only rows."""
    per_landmark: int = 1
    """States per landmark of the state the rows refer to (``PolyEKF.per_landmark``): the
    c0 of slot q is state ``3 + per_landmark q``, its slope (with 2) the next one."""

    def __post_init__(self) -> None:
        if self.H_slope is not None and self.per_landmark != 2:
            raise ValueError("slope entries need two states per landmark (slope_states)")

    def c0_index(self) -> np.ndarray:
        """(k,) state index of each row's c0 (its slope, with slope states, is the next)."""
        return 3 + self.per_landmark * np.asarray(self.slots)

    def take(self, idx: np.ndarray) -> Rows:
        R = self.R[np.ix_(idx, idx)] if self.R.ndim == 2 else self.R[idx]
        H_slope = None if self.H_slope is None else self.H_slope[idx]
        return Rows(self.y[idx], self.H_pose[idx], self.H_c0[idx], self.slots[idx], R,
                    H_slope, self.per_landmark)


def innovation_covariance(rows: Rows, P: np.ndarray) -> np.ndarray:
    """``S = H P Hᵀ + R`` (k, k) from the 3 pose columns and the rows' c0 columns (and slope
    columns, with slope entries; R the rows' variances, or their full covariance)."""
    k = len(rows.y)
    cols, where = np.unique(rows.slots, return_inverse=True)
    first = 3 + rows.per_landmark * cols
    m = len(cols)
    if rows.H_slope is None:
        gather = np.concatenate([[0, 1, 2], first])
    else:
        gather = np.concatenate([[0, 1, 2], first, first + 1])
    Hs = np.zeros((k, len(gather)))
    Hs[:, :3] = rows.H_pose
    Hs[np.arange(k), 3 + where] = rows.H_c0
    if rows.H_slope is not None:
        Hs[np.arange(k), 3 + m + where] = rows.H_slope
    S = Hs @ P[np.ix_(gather, gather)] @ Hs.T
    if rows.R.ndim == 2:
        S += rows.R
    else:
        S[np.diag_indices(k)] += rows.R
    return S


def chi2_gates(max_dof: int, z: float = 2.326) -> np.ndarray:
    """``gates[m]``: upper χ² quantile with m degrees of freedom (Wilson–Hilferty; z = 2.326
    is the 99 % point), ``gates[0] = 0``.  Within 1 % of the exact quantile for m >= 3,
    without scipy in the daemon."""
    m = np.arange(1, max_dof + 1, dtype=float)
    a = 2.0 / (9.0 * m)
    return np.concatenate([[0.0], m * (1.0 - a + z * np.sqrt(a)) ** 3])


def two_dof_gate(gate_chi2: float) -> float:
    """The 2-dof chi^2 quantile at the probability of the 1-dof gate ``gate_chi2``
    (9 -> 11.83): P(chi^2_1 <= g) = erf(sqrt(g / 2)), and chi^2_2's quantile is -2 ln(1 - p)."""
    return -2.0 * math.log(math.erfc(math.sqrt(gate_chi2 / 2.0)))


def nearest_compatible(beam: np.ndarray, d2: np.ndarray, gate_chi2: float) -> np.ndarray:
    """Indices of the rows kept: per beam the row of least ``d2`` with ``d2 <= gate_chi2``.

    ``beam`` (k,) names the beam of each candidate row, ``d2`` (k,) its individual
    Mahalanobis distance ``y² / S_ii``.
    """
    ok = np.flatnonzero(d2 <= gate_chi2)
    if not len(ok):
        return ok
    order = ok[np.lexsort((d2[ok], beam[ok]))]
    first = np.ones(len(order), bool)
    first[1:] = beam[order][1:] != beam[order][:-1]
    return order[first]


def joint_nis(y: np.ndarray, S: np.ndarray) -> float:
    """``yᵀ S⁻¹ y`` (inf when S is not positive definite)."""
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return float("inf")
    w = np.linalg.solve(L, y)
    return float(w @ w)


def jcbb(beam: np.ndarray, d2: np.ndarray, y: np.ndarray, S: np.ndarray,
         chi2_of: np.ndarray, max_nodes: int = 200) -> np.ndarray:
    """Joint compatibility branch and bound over candidate rows.

    ``beam`` (k,), ``d2`` (k,) individual distances (rows not individually compatible are
    never used), ``y`` (k,) and ``S`` (k, k) the joint innovation and its covariance over
    all candidate rows, ``chi2_of[m]`` the joint gate for m pairings (``chi2_of[0] = 0``).
    Returns the indices of the chosen rows (at most one per beam).

    The search visits beams in order; at each it tries its compatible candidates (nearest
    first) and then "no pairing"; a branch is cut when it cannot beat the best number of
    pairings.  The nearest-neighbour hypothesis is tried first: when it is jointly
    compatible (the usual case) the answer costs one Cholesky factorisation.
    """
    beams = np.unique(beam)
    options = []
    for b in beams:
        rows = np.flatnonzero((beam == b) & np.isfinite(d2))
        rows = rows[np.argsort(d2[rows])]
        options.append([int(r) for r in rows])
    greedy = [opts[0] for opts in options if opts]
    if not greedy:
        return np.zeros(0, np.int64)
    g = np.array(greedy)
    if joint_nis(y[g], S[np.ix_(g, g)]) <= chi2_of[len(g)]:
        return g
    best: list[int] = []
    best_nis = float("inf")
    nodes = 0

    def visit(i: int, chosen: list[int], nis: float) -> None:
        nonlocal best, best_nis, nodes
        if nodes >= max_nodes:
            return
        nodes += 1
        if i == len(options):
            if len(chosen) > len(best) or (len(chosen) == len(best) and nis < best_nis):
                best, best_nis = list(chosen), nis
            return
        remaining = sum(1 for opts in options[i:] if opts)
        if len(chosen) + remaining < len(best):
            return
        for r in options[i]:
            trial = chosen + [r]
            t = np.array(trial)
            value = joint_nis(y[t], S[np.ix_(t, t)])
            if value <= chi2_of[len(trial)]:
                visit(i + 1, trial, value)
        if len(chosen) + remaining - (1 if options[i] else 0) >= len(best):
            visit(i + 1, chosen, nis)

    visit(0, [], 0.0)
    return np.array(best, np.int64)


__all__ = ["Rows", "chi2_gates", "innovation_covariance", "jcbb", "joint_nis", "nearest_compatible"]
