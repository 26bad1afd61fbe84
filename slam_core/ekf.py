"""EKF over the augmented state ``X = [x1, x2, theta, c0_1 ... c0_n]`` with fixed storage.

Storage is preallocated for ``L_max`` landmarks.  The active covariance ``P`` (N x N,
N = 3 + n) is kept *contiguous* in the first N*N entries of one flat buffer, so every step
works on a plain C-contiguous view and BLAS can update it in place; only inserting or
removing a landmark (rare) re-lays the block out, an O(N^2) copy.

Cost per step: predict is O(n) (only the pose block and the pose-map cross-covariance
change); an update with k associated ranges is O(k N^2) flops in a handful of numpy/BLAS
calls (the rows of H have four non-zeros each: x1, x2, theta, c0_q).

Names follow filterpy / Bar-Shalom: ``x``, ``P``, ``F``, ``Q``, ``H``, ``S``, ``K``, ``y``.
"""

from __future__ import annotations

import math

import numpy as np

from slam_core.errors import MapFullError
from slam_core.geometry import wrap_angle


class PolyEKF:
    """The filter of one robot.  Shapes: ``x`` (N,), ``P`` (N, N), N = 3 + n_landmarks."""

    def __init__(self, max_landmarks: int, initial_pose: np.ndarray,
                 initial_cov: np.ndarray) -> None:
        self.max_landmarks = int(max_landmarks)
        size = 3 + self.max_landmarks
        self._x_buf = np.zeros(size)
        self._P_buf = np.zeros(size * size)
        self._PP_buf = np.zeros(size * size)  # scratch for the rank-k covariance update
        self.n_landmarks = 0
        self._x_buf[:3] = initial_pose
        self.P[:, :] = initial_cov
        self.F = np.eye(3)
        self.Q = np.zeros((3, 3))
        #: NIS y^T S^-1 y and row count of the last update's applied rows (consistency)
        self.last_nis = 0.0
        self.last_dof = 0

    # ------------------------------------------------------------------ views
    @property
    def dim(self) -> int:
        return 3 + self.n_landmarks

    @property
    def x(self) -> np.ndarray:
        """State view (N,): pose then c0 of each landmark slot."""
        return self._x_buf[: self.dim]

    @property
    def P(self) -> np.ndarray:
        """Covariance view (N, N), C-contiguous."""
        n = self.dim
        return self._P_buf[: n * n].reshape(n, n)

    @property
    def pose(self) -> np.ndarray:
        return self._x_buf[:3]

    @property
    def pose_cov(self) -> np.ndarray:
        return self.P[:3, :3]

    # ------------------------------------------------------------------ predict
    def predict(self, delta_left_m: float, delta_right_m: float, wheelbase_m: float,
                wheel_std_m: tuple[float, float], additive_std: tuple[float, float, float]
                ) -> None:
        """Differential-drive prediction from wheel travel increments.

        Parameters
        ----------
        delta_left_m, delta_right_m : wheel travel since the last step (m).
        wheelbase_m : distance between the wheels (m).
        wheel_std_m : std of each increment (m) — odometry noise, mapped through G_u.
        additive_std : (m, m, rad) std of the additive process noise W.
        """
        ds = 0.5 * (delta_left_m + delta_right_m)
        dth = (delta_right_m - delta_left_m) / wheelbase_m
        x = self._x_buf
        x1, x2, th = x[:3].tolist()
        mid = th + 0.5 * dth
        c, s = math.cos(mid), math.sin(mid)
        # x_k|k-1 = f(x_k-1, u)
        x[:3] = (x1 + ds * c, x2 + ds * s, wrap_angle(th + dth))
        # F = df/dx: only the theta column differs from I
        f02, f12 = -ds * s, ds * c
        F = self.F
        F[0, 2], F[1, 2] = f02, f12
        # Q = G_u diag(sigma_l^2, sigma_r^2) G_u^T + W,  G_u = df/d(dl, dr)
        k = ds / (2.0 * wheelbase_m)
        g00, g01 = 0.5 * c + k * s, 0.5 * c - k * s
        g10, g11 = 0.5 * s - k * c, 0.5 * s + k * c
        g2 = 1.0 / wheelbase_m
        vl, vr = wheel_std_m[0] ** 2, wheel_std_m[1] ** 2
        q00 = g00 * vl * g00 + g01 * vr * g01 + additive_std[0] ** 2
        q11 = g10 * vl * g10 + g11 * vr * g11 + additive_std[1] ** 2
        q22 = g2 * vl * g2 + g2 * vr * g2 + additive_std[2] ** 2
        q01 = g00 * vl * g10 + g01 * vr * g11
        q02 = -g00 * vl * g2 + g01 * vr * g2
        q12 = -g10 * vl * g2 + g11 * vr * g2
        self.Q.flat = (q00, q01, q02, q01, q11, q12, q02, q12, q22)
        P = self.P
        # P_xx <- F P_xx F^T + Q, F = I + (f02, f12, 0) as the theta column
        (p00, p01, p02), (_, p11, p12), (_, _, p22) = P[:3, :3].tolist()
        r02, r12 = p02 + f02 * p22, p12 + f12 * p22  # (F P)[0:2, 2]
        a01 = p01 + f02 * p12 + r02 * f12 + q01
        a02, a12 = r02 + q02, r12 + q12
        P[:3, :3] = ((p00 + f02 * p02 + r02 * f02 + q00, a01, a02),
                     (a01, p11 + f12 * p12 + r12 * f12 + q11, a12),
                     (a02, a12, p22 + q22))
        if self.n_landmarks:
            # P_xm <- F P_xm: rows 0 and 1 gain F[i, 2] * row 2;  P_mx = P_xm^T
            P[:2, 3:] += F[:2, 2:3] * P[2, 3:]
            P[3:, :2] = P[:2, 3:].T

    # ------------------------------------------------------------------ update
    def update(self, innovations: np.ndarray, H_pose: np.ndarray, H_c0: np.ndarray,
               slots: np.ndarray, R: np.ndarray | float,
               gate_chi2: float = math.inf) -> np.ndarray:
        """Batched EKF update with k sparse rows.

        Row i of H has ``H_pose[i]`` (3,) on the pose and ``H_c0[i]`` on ``c0`` of landmark
        ``slots[i]``; everything else is zero.  Only the gathered rows of P are used (P is
        symmetric, and rows are contiguous where columns are strided):

            H P = H_pose P[:3] + H_c0 P[c0 rows]      (k, N)
            S = (H P) H^T + R                         (k, k)
            K^T = S^-1 (H P)                          (k, N)
            x <- x + K y
            P <- P - (H P)^T K^T                      (in place, into preallocated scratch)

        S^-1 is formed once (k <= a handful of rows, S positive definite): one small
        inverse instead of two ``solve`` calls, whose per-call cost exceeds the arithmetic.

        Parameters
        ----------
        innovations : (k,) y = z - h(x).
        H_pose : (k, 3).
        H_c0 : (k,).
        slots : (k,) landmark slot of each row.
        R : scalar or (k,) measurement noise variances.
        gate_chi2 : rows with y_i^2 / S_ii above it are dropped before the update.

        Returns
        -------
        (k,) bool: the rows that passed the gate and were applied.
        """
        k = len(innovations)
        self.last_nis, self.last_dof = 0.0, 0
        if k == 0:
            return np.zeros(0, bool)
        n = self.dim
        P = self._P_buf[: n * n].reshape(n, n)
        cols = np.add(slots, 3)
        HP = H_pose @ P[:3]
        HP += H_c0[:, None] * P[cols]
        S = HP[:, :3] @ H_pose.T
        S += HP[:, cols] * H_c0
        S.ravel()[:: k + 1] += R
        # innovation gate: y_i^2 / S_ii <= chi2 (S of a subset of rows is a sub-block)
        accepted = innovations * innovations <= gate_chi2 * S.diagonal()
        n_accepted = np.count_nonzero(accepted)
        if n_accepted < k:
            if not n_accepted:
                return accepted
            HP, S, innovations = HP[accepted], S[np.ix_(accepted, accepted)], \
                innovations[accepted]
        S_inv = np.linalg.inv(S)
        KT = S_inv @ HP
        S_inv_y = S_inv @ innovations
        self.last_nis = float(innovations @ S_inv_y)
        self.last_dof = len(innovations)
        x = self._x_buf[:n]
        x += S_inv_y @ HP
        x[2] = wrap_angle(float(x[2]))
        # P <- P - (H P)^T K^T, the product into preallocated storage
        scratch = self._PP_buf[: n * n].reshape(n, n)
        np.matmul(HP.T, KT, out=scratch)
        P -= scratch
        return accepted

    def update_sequential(self, innovations: np.ndarray, H_pose: np.ndarray,
                          H_c0: np.ndarray, slots: np.ndarray, R: float) -> None:
        """The same update as :meth:`update` as k scalar updates (for checks and bench).

        Each innovation is re-linearised about the running estimate:
        y_i <- y_i - H_i (x - x_before), as a sequential filter would see it.
        """
        x_before = self.x.copy()
        for i in range(len(innovations)):
            q = 3 + int(slots[i])
            moved = self.x[:3] - x_before[:3]
            # the heading is wrapped after each update: the shift uses the turn, not a 2 pi jump
            moved[2] = wrap_angle(moved[2])
            shift = H_pose[i] @ moved + H_c0[i] * (self.x[q] - x_before[q])
            self.update(np.array([innovations[i] - shift]), H_pose[i:i + 1], H_c0[i:i + 1],
                        slots[i:i + 1], R)

    def symmetrize(self) -> None:
        """P <- (P + P^T) / 2, against round-off asymmetry."""
        P = self.P
        P += P.T
        P *= 0.5

    # ------------------------------------------------------------------ map changes
    def _relayout(self, new_dim: int) -> None:
        """Move the active N x N block to the contiguous layout of size ``new_dim``."""
        old = self.P.copy()
        n = min(old.shape[0], new_dim)
        self._P_buf[: new_dim * new_dim] = 0.0
        self._P_buf[: new_dim * new_dim].reshape(new_dim, new_dim)[:n, :n] = old[:n, :n]

    def add_landmark(self, c0: float, G_pose: np.ndarray, meas_var: float) -> int:
        """Augment the state with a new c0 (Neira-Tardos), return its slot.

        The new landmark is modelled as c0 = g(pose, y): ``G_pose`` (3,) = dg/dpose at the
        current estimate, ``meas_var`` = G_y V G_y^T.

            P_new,: = G_x P_x,:             P_new,new = G_x P_xx G_x^T + G_y V G_y^T
        """
        if self.n_landmarks >= self.max_landmarks:
            raise MapFullError(
                f"landmark store full: {self.max_landmarks} landmarks (raise max_landmarks)")
        n = self.dim
        self._relayout(n + 1)
        self.n_landmarks += 1
        P = self.P
        cross = G_pose @ P[:3, :n]
        P[n, :n] = cross
        P[:n, n] = cross
        P[n, n] = float(G_pose @ P[:3, :3] @ G_pose) + meas_var
        self._x_buf[n] = c0
        return self.n_landmarks - 1

    def remove_landmark(self, slot: int) -> int:
        """Remove landmark ``slot``; the last landmark moves into the hole.

        Returns the slot that moved (``slot`` itself when it was the last), so that the
        caller can move its per-landmark metadata the same way.
        """
        last = self.n_landmarks - 1
        if not 0 <= slot <= last:
            raise IndexError(f"no landmark slot {slot}")
        P = self.P
        i, j = 3 + slot, 3 + last
        if slot != last:
            self._x_buf[i] = self._x_buf[j]
            P[i, :] = P[j, :]
            P[:, i] = P[:, j]
            P[i, i] = P[j, j]
        self._relayout(self.dim - 1)
        self.n_landmarks -= 1
        return last
