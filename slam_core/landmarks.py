"""The map's shape landmarks, stored in fixed arrays aligned with the EKF's c0 slots.

Slot ``q`` holds the variate axis, ``xi_ref``, the shape coefficients ``b_m..b_1`` and the
domain of the polynomial whose ``c0`` is ``X[PolyEKF.index(q)]`` (``X[3 + q]`` in the
paper's state; with slope states ``b_1`` is a state too and the store holds its estimate);
plus a stable id, a revision counter (bumped when the shape changes) and the landmark's
``Q_bad`` set.
"""

from __future__ import annotations

import numpy as np

from slam_core.polynomial import horner, polyval, sample_curve

_QUARTERS = np.array([[1.0], [2.0], [3.0]])
"""Indices 1..3 of a 5-point ``np.linspace`` (y = i step + start), for sight_points."""


class LandmarkStore:
    def __init__(self, max_landmarks: int, degree: int, eps_bad: int) -> None:
        L = max_landmarks
        self.degree = degree
        self.axis = np.zeros(L, np.int8)
        self.xi_ref = np.zeros(L)
        self.shape = np.zeros((L, degree))
        self.domain = np.zeros((L, 2))
        self.ids = np.zeros(L, np.int64)
        self.revision = np.zeros(L, np.int64)
        self.created_step = np.zeros(L, np.int64)
        #: variance of the linear coefficient b_1 (slope), for the shape term of R
        self.slope_var = np.zeros(L)
        #: Q_bad(p_q): rows (x1, x2, weight), at most eps_bad + 1 before a refit
        self.qbad = np.zeros((L, eps_bad + 1, 3))
        self.qbad_count = np.zeros(L, np.int64)
        #: lifecycle (slam_core/lifecycle.py): confirmed landmarks are the map proper
        self.confirmed = np.zeros(L, bool)
        #: steps with an applied range update on this landmark / the last such step
        self.support = np.zeros(L, np.int64)
        self.last_support_step = np.full(L, -1, np.int64)
        #: rays that passed through where this landmark should have stopped them
        self.contradictions = np.zeros(L, np.int64)
        self.last_contradiction_step = np.full(L, -1, np.int64)
        #: where the robot was when it extracted this landmark (nan: not extracted here)
        self.seen_from = np.full((L, 2), np.nan)
        self.count = 0
        self.next_id = 1
        #: m .. 2 as a column: the coefficients of p' from b_m .. b_2
        self._derivative_factors = np.arange(degree, 1, -1.0)[:, None]
        self._box_fractions = np.linspace(0.0, 1.0, 5)[:, None]  # bounding_boxes' default

    def set(self, slot: int, axis: int, xi_ref: float, shape: np.ndarray,
            domain: tuple[float, float]) -> None:
        self.axis[slot] = axis
        self.xi_ref[slot] = xi_ref
        self.shape[slot] = shape
        self.domain[slot] = domain
        self.qbad_count[slot] = 0

    def append(self, axis: int, xi_ref: float, shape: np.ndarray,
               domain: tuple[float, float], step: int, confirmed: bool = False) -> int:
        slot = self.count
        self.count += 1
        self.set(slot, axis, xi_ref, shape, domain)
        self.ids[slot] = self.next_id
        self.next_id += 1
        self.revision[slot] = 0
        self.created_step[slot] = step
        self.confirmed[slot] = confirmed
        self.support[slot] = 0
        self.last_support_step[slot] = -1
        self.contradictions[slot] = 0
        self.last_contradiction_step[slot] = -1
        self.seen_from[slot] = np.nan
        return slot

    def move(self, src: int, dst: int) -> None:
        """Copy slot ``src`` into ``dst`` (after the EKF moved its c0 the same way)."""
        for arr in (self.axis, self.xi_ref, self.shape, self.domain, self.ids, self.revision,
                    self.created_step, self.qbad, self.qbad_count, self.slope_var,
                    self.confirmed, self.support, self.last_support_step,
                    self.contradictions, self.last_contradiction_step, self.seen_from):
            arr[dst] = arr[src]

    def pop(self, slot: int, moved_from: int) -> None:
        if moved_from != slot:
            self.move(moved_from, slot)
        self.count -= 1

    # ------------------------------------------------------------------ geometry
    def approximation_error(self, points: np.ndarray, c0: np.ndarray) -> np.ndarray:
        """Approximation error of each point (k, 2) against every landmark: (k, n).

        Inside a landmark's domain: the residual |p(u) - v| divided by sqrt(1 + p'(u)^2)
        (the first-order perpendicular distance — choice, the paper says "LMS error");
        outside: the distance to the nearer endpoint Q_m / Q_M.
        """
        n = self.count
        k = len(points)
        if n == 0:
            return np.empty((k, 0))
        x2_variate = self.axis[:n] != 0
        U = np.where(x2_variate, points[:, 1:2], points[:, 0:1])   # (k, n)
        V = np.where(x2_variate, points[:, 0:1], points[:, 1:2])
        xi_ref, c0 = self.xi_ref[:n], c0[:n]
        coef = self.shape[:n].T                                    # (m, n) b_m .. b_1
        domain = self.domain[:n].T                                 # (2, n) lo, hi
        # the points and both ends in one Horner pass (few large numpy calls, not many
        # small ones: at a handful of points the per-call cost dominates)
        W = np.empty((k + 2, n))
        np.subtract(U, xi_ref, out=W[:k])
        np.subtract(domain, xi_ref, out=W[k:])
        values = horner(coef, W)                                   # p(u) - c0
        values += c0
        residual = values[:k]
        residual -= V
        slope = horner(coef[:-1] * self._derivative_factors, W[:k])
        slope += coef[-1]                                          # p'(u)
        slope *= slope
        slope += 1.0
        np.sqrt(slope, out=slope)
        np.abs(residual, out=residual)
        residual /= slope                                          # the error inside
        # outside: distance to the nearer end, both ends at once (k, 2, n); squared
        # distances and one sqrt of the nearer (np.hypot costs more than all of this)
        d2 = U[:, None, :] - domain
        d2 *= d2
        dv = V[:, None, :] - values[k:]
        dv *= dv
        d2 += dv
        d_end = np.minimum(d2[:, 0], d2[:, 1])
        np.sqrt(d_end, out=d_end)
        inside = (U >= domain[0]) & (U <= domain[1])
        return np.where(inside, residual, d_end)

    def bounding_boxes(self, c0: np.ndarray, samples: int = 5) -> np.ndarray:
        """Approximate (n, 4) boxes [x1_min, x2_min, x1_max, x2_max] from a few samples."""
        n = self.count
        frac = self._box_fractions if samples == 5 else np.linspace(0.0, 1.0, samples)[:, None]
        lo, hi = self.domain[:n].T
        U = frac * (hi - lo)
        U += lo                                                          # (s, n)
        V = horner(self.shape[:n].T, U - self.xi_ref[:n])  # polyval's values, in place
        V += c0[:n]
        axis = self.axis[:n].astype(bool)
        X1, X2 = np.where(axis, V, U), np.where(axis, U, V)
        box = np.empty((n, 4))
        np.minimum.reduce(X1, axis=0, out=box[:, 0])
        np.minimum.reduce(X2, axis=0, out=box[:, 1])
        np.maximum.reduce(X1, axis=0, out=box[:, 2])
        np.maximum.reduce(X2, axis=0, out=box[:, 3])
        return box

    def sight_points(self, slots: list[int], c0: np.ndarray) -> np.ndarray:
        """(m, 3, 2) the points at 1/4, 1/2 and 3/4 of each landmark's domain: the middle
        three of ``curve_points(slot, c0[slot], 5)``, the same floats, for all at once."""
        dom = self.domain[slots]
        step = (dom[:, 1] - dom[:, 0]) / 4.0
        U = _QUARTERS * step + dom[:, 0]                                    # (3, m)
        V = polyval(self.shape[slots].T, c0[slots], U - self.xi_ref[slots])
        axis = self.axis[slots].astype(bool)
        return np.stack([np.where(axis, V, U), np.where(axis, U, V)], 2).transpose(1, 0, 2)

    def curve_points(self, slot: int, c0: float, n: int) -> np.ndarray:
        return sample_curve(int(self.axis[slot]), float(self.xi_ref[slot]), self.shape[slot],
                            c0, tuple(self.domain[slot]), n)

