"""EKF over the augmented state ``X = [x1, x2, theta, c0_1 ... c0_n, (a, b, s)]``, fixed storage.

With ``slope_states`` every landmark has two states, its ``c0`` and its slope ``b_1`` at
``xi_ref``: ``X = [x1, x2, theta, c0_1, b1_1, ..., c0_n, b1_n, (a, b, s)]`` (slot q's c0 is
``X[3 + 2 q]``, its slope ``X[4 + 2 q]``; :meth:`PolyEKF.index`).

The optional trailing ``(a, b, s)`` is the odometry calibration (off by default, as in the
paper): ``a`` the relative difference of the wheel diameters (right minus left), ``b`` the
relative error of the wheelbase, ``s`` the relative error of both wheels' diameter.  They
are constant for a robot, so the errors they
cause grow with the distance and the turn driven, which no per-step noise can describe;
in the state, every landmark seen again estimates them (see :meth:`PolyEKF.predict`).

Storage is preallocated for ``L_max`` landmarks.  The active covariance ``P`` (N x N,
N = 3 + n, or 3 + 2 n with slope states) is kept *contiguous* in the first N*N entries of
one flat buffer, so every step works on a plain C-contiguous view and BLAS can update it
in place; only inserting or removing a landmark (rare) re-lays the block out, an O(N^2)
copy.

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
                 initial_cov: np.ndarray,
                 calibration_std: tuple[float, float, float] | None = None,
                 calibration_consider: bool = False, slope_states: bool = False) -> None:
        self.max_landmarks = int(max_landmarks)
        #: states per landmark: 1 (c0, the paper) or 2 (c0 and the slope b_1)
        self.per_landmark = 2 if slope_states else 1
        #: 3 with the odometry calibration (a, b, s) at the end of the state, else 0
        self.n_calibration = 0 if calibration_std is None else 3
        if calibration_consider and calibration_std is None:
            raise ValueError("calibration_consider needs the calibration states")
        #: Schmidt-Kalman: the calibration is *considered*, never estimated (see update)
        self.calibration_consider = bool(calibration_consider)
        size = 3 + self.per_landmark * self.max_landmarks + self.n_calibration
        self._x_buf = np.zeros(size)
        self._P_buf = np.zeros(size * size)
        self._PP_buf = np.zeros(size * size)  # scratch for the rank-k covariance update
        self.n_landmarks = 0
        self._x_buf[:3] = initial_pose
        self.P[:3, :3] = initial_cov
        if calibration_std is not None:
            self.P[3:, 3:] = np.diag(np.square(np.asarray(calibration_std, float)))
        self.F = np.eye(3)
        self.Q = np.zeros((3, 3))
        #: NIS y^T S^-1 y and row count of the last update's applied rows (consistency)
        self.last_nis = 0.0
        self.last_dof = 0

    # ------------------------------------------------------------------ views
    @property
    def dim(self) -> int:
        return 3 + self.per_landmark * self.n_landmarks + self.n_calibration

    def index(self, slots: int | np.ndarray) -> int | np.ndarray:
        """State index of the c0 of landmark ``slots`` (its slope, with slope states, is the
        next one)."""
        return 3 + self.per_landmark * slots

    @property
    def x(self) -> np.ndarray:
        """State view (N,): pose, c0 of each landmark slot, then the calibration if any."""
        return self._x_buf[: self.dim]

    @property
    def c0(self) -> np.ndarray:
        """View (n,) of the landmarks' c0 (slot q is ``x[index(q)]``)."""
        return self._x_buf[3: 3 + self.per_landmark * self.n_landmarks: self.per_landmark]

    def c0_var(self, slot: int) -> float:
        """Variance of landmark ``slot``'s c0 (its diagonal entry of P)."""
        i = 3 + self.per_landmark * slot
        return float(self.P[i, i])

    @property
    def slope(self) -> np.ndarray:
        """View (n,) of the landmarks' slopes b_1 (empty without slope states)."""
        if self.per_landmark == 1:
            return self._x_buf[3:3]
        return self._x_buf[4: 3 + 2 * self.n_landmarks: 2]

    @property
    def calibration(self) -> np.ndarray:
        """View (3,) of ``(a, b, s)``: wheel diameter difference, wheelbase error and wheel
        scale error (relative); empty without calibration."""
        i = 3 + self.per_landmark * self.n_landmarks
        return self._x_buf[i: i + self.n_calibration]

    @property
    def considered(self) -> slice | None:
        """Index range of the considered states (Schmidt), None when every state is estimated.

        An update may change their cross-covariances with the other states (the optimal
        gain's terms there are kept) but neither their estimate nor their own covariance
        block: ``x[considered]`` keeps its prior mean and ``P[considered, considered]`` only
        grows by nothing (the calibration has no process noise)."""
        if not self.calibration_consider:
            return None
        n = self.dim
        return slice(n - self.n_calibration, n)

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

        With the calibration in the state, the true travels are taken as
        ``dl (1 + s) (1 - a/2)`` and ``dr (1 + s) (1 + a/2)`` on a wheelbase
        ``B = wheelbase_m (1 + b)``, and F gains the columns d(pose)/d(a, b, s)
        (:meth:`_predict_calibrated`).
        """
        if self.n_calibration:
            self._predict_calibrated(delta_left_m, delta_right_m, wheelbase_m, wheel_std_m,
                                     additive_std)
            return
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

    def _predict_calibrated(self, dl: float, dr: float, wheelbase_m: float,
                            wheel_std_m: tuple[float, float],
                            additive_std: tuple[float, float, float]) -> None:
        """:meth:`predict` with the calibration ``(a, b, s)`` at the end of the state.

        Only the pose rows of F differ from I: ``F`` (the theta column, as without
        calibration) and ``F_cal = d(pose)/d(a, b, s)`` (3, 3), so in O(N)

            R = F P[pose, :] + F_cal P[cal, :]                      (3, N)
            P[pose, :] = R,   P[pose, pose] = R[:, pose] F^T + R[:, cal] F_cal^T + Q
        """
        x = self._x_buf
        i_cal = 3 + self.per_landmark * self.n_landmarks
        a, b, s_ = x[i_cal: i_cal + 3].tolist()
        base = wheelbase_m * (1.0 + b)
        total, diff = dl + dr, dr - dl
        ds = (1.0 + s_) * (0.5 * total + 0.25 * a * diff)
        dth = (1.0 + s_) * (diff + 0.5 * a * total) / base
        x1, x2, th = x[:3].tolist()
        mid = th + 0.5 * dth
        c, s = math.cos(mid), math.sin(mid)
        x[:3] = (x1 + ds * c, x2 + ds * s, wrap_angle(th + dth))
        F = self.F
        F[0, 2], F[1, 2] = -ds * s, ds * c

        def pose_rows(d_ds: tuple[float, ...], d_dth: tuple[float, ...]) -> np.ndarray:
            """d(pose)/d(params) from d(ds)/d(params) and d(dth)/d(params), through
            x1 += ds cos(mid), x2 += ds sin(mid), theta += dth, mid = theta + dth / 2."""
            g, h = np.array(d_ds), np.array(d_dth)
            return np.array([g * c - 0.5 * ds * s * h, g * s + 0.5 * ds * c * h, h])

        F_cal = pose_rows((0.25 * (1.0 + s_) * diff, 0.0, ds / (1.0 + s_)),
                          (0.5 * (1.0 + s_) * total / base, -dth / (1.0 + b), dth / (1.0 + s_)))
        # Q = G_u diag(sigma_l^2, sigma_r^2) G_u^T + W, G_u = d(pose)/d(dl, dr) calibrated
        G = pose_rows(((1.0 + s_) * (0.5 - 0.25 * a), (1.0 + s_) * (0.5 + 0.25 * a)),
                      (-(1.0 + s_) * (1.0 - 0.5 * a) / base, (1.0 + s_) * (1.0 + 0.5 * a) / base))
        Q = self.Q
        np.matmul(G * np.array([wheel_std_m[0] ** 2, wheel_std_m[1] ** 2]), G.T, out=Q)
        Q.ravel()[::4] += np.square(additive_std)
        P = self.P
        cal = slice(i_cal, i_cal + 3)
        R = F @ P[:3]
        R += F_cal @ P[cal]
        pose_block = R[:, :3] @ F.T
        pose_block += R[:, cal] @ F_cal.T
        pose_block += Q
        P[:3] = R
        P[:3, :3] = pose_block
        P[3:, :3] = P[:3, 3:].T

    # ------------------------------------------------------------------ update
    def update(self, innovations: np.ndarray, H_pose: np.ndarray, H_c0: np.ndarray,
               slots: np.ndarray, R: np.ndarray | float,
               gate_chi2: float = math.inf, H_slope: np.ndarray | None = None) -> np.ndarray:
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
        R : scalar or (k,) measurement noise variances, or (k, k) their covariance.
        gate_chi2 : rows with y_i^2 / S_ii above it are dropped before the update.
        H_slope : (k,) with slope states: row i's entry on the slope of landmark
            ``slots[i]`` (None: zero, the row does not depend on it).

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
        cols = np.add(slots, 3) if self.per_landmark == 1 else 3 + 2 * slots
        with_slope = H_slope is not None and self.per_landmark == 2
        HP = H_pose @ P[:3]
        HP += H_c0[:, None] * P[cols]
        if with_slope:
            HP += H_slope[:, None] * P[cols + 1]
        S = HP[:, :3] @ H_pose.T
        S += HP[:, cols] * H_c0
        if with_slope:
            S += HP[:, cols + 1] * H_slope
        if isinstance(R, np.ndarray) and R.ndim == 2:  # correlated rows (shared shape errors)
            S += R
        else:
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
        dx = S_inv_y @ HP
        # P <- P - (H P)^T K^T, the product into preallocated storage
        scratch = self._PP_buf[: n * n].reshape(n, n)
        np.matmul(HP.T, KT, out=scratch)
        cal = self.considered
        if cal is not None:
            # Schmidt: zero gain on the considered states.  The other states' gain and the
            # cross-covariance terms are the optimal ones; only the considered block of the
            # covariance and their estimate stay as they were.
            dx[cal] = 0.0
            scratch[cal, cal] = 0.0
        x += dx
        x[2] = wrap_angle(float(x[2]))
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
            q = int(self.index(int(slots[i])))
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

    def _move_calibration(self, shift: int) -> None:
        """Before a state size change of ``shift`` (+-1, +-2 with slope states): the calibration rows and
        columns (last in the state) move by ``shift`` places, its x entries too."""
        n, m, k = self.dim, self.dim + shift, self.n_calibration
        old = self.P.copy()
        x_cal = self._x_buf[n - k: n].copy()
        self._P_buf[: m * m] = 0.0
        new = self._P_buf[: m * m].reshape(m, m)
        keep = n - k if shift > 0 else n - k + shift  # the rows before the calibration kept
        new[:keep, :keep] = old[:keep, :keep]
        new[m - k:, m - k:] = old[n - k:, n - k:]
        new[m - k:, :keep] = old[n - k:, :keep]
        new[:keep, m - k:] = old[:keep, n - k:]
        self._x_buf[m - k: m] = x_cal

    def add_landmark(self, c0: float, G_pose: np.ndarray, meas_var: float,
                     slope: float = 0.0, G_slope: np.ndarray | None = None,
                     slope_var: float = 0.0) -> int:
        """Augment the state with a new c0 (Neira-Tardos), return its slot.

        The new landmark is modelled as c0 = g(pose, y): ``G_pose`` (3,) = dg/dpose at the
        current estimate, ``meas_var`` = G_y V G_y^T.

            P_new,: = G_x P_x,:             P_new,new = G_x P_xx G_x^T + G_y V G_y^T

        With slope states its slope b_1 = ``slope`` is added the same way (``G_slope`` (3,)
        = db_1/dpose, None: zero; ``slope_var`` its measurement part; choice: the fit's c0
        and slope errors are taken as uncorrelated).  Without, the slope arguments are
        ignored.
        """
        if self.n_landmarks >= self.max_landmarks:
            raise MapFullError(
                f"landmark store full: {self.max_landmarks} landmarks (raise max_landmarks)")
        n, per = self.dim, self.per_landmark
        if self.n_calibration:
            self._move_calibration(+per)
        else:
            self._relayout(n + per)
        q = 3 + per * self.n_landmarks  # the new landmark's first row
        self.n_landmarks += 1
        P = self.P
        others = np.r_[0:q, q + per: n + per] if self.n_calibration else slice(0, n)
        if per == 1:
            cross = G_pose @ P[:3, others]
            P[q, others] = cross
            P[others, q] = cross
            P[q, q] = float(G_pose @ P[:3, :3] @ G_pose) + meas_var
            self._x_buf[q] = c0
            return self.n_landmarks - 1
        G = np.vstack([G_pose, np.zeros(3) if G_slope is None else G_slope])
        new = slice(q, q + 2)
        cross = G @ P[:3, others]
        P[new, others] = cross
        P[others, new] = cross.T
        block = G @ P[:3, :3] @ G.T
        block[0, 0] += meas_var
        block[1, 1] += slope_var
        P[new, new] = block
        self._x_buf[new] = (c0, slope)
        return self.n_landmarks - 1

    def reset_slope(self, slot: int, slope: float, G_slope: np.ndarray, slope_var: float
                    ) -> None:
        """Slope states only: landmark ``slot``'s slope re-initialised as a new one's (its
        correlations with everything but the pose dropped), for a shape whose slope no
        longer means what its row of P describes (a changed variate axis)."""
        i = int(self.index(slot)) + 1
        P = self.P
        G = np.asarray(G_slope, float)
        cross = G @ P[:3]
        P[i, :] = cross
        P[:, i] = cross
        P[i, i] = float(G @ P[:3, :3] @ G) + slope_var
        self._x_buf[i] = slope

    def remove_landmark(self, slot: int) -> int:
        """Remove landmark ``slot``; the last landmark moves into the hole.

        Returns the slot that moved (``slot`` itself when it was the last), so that the
        caller can move its per-landmark metadata the same way.
        """
        last = self.n_landmarks - 1
        if not 0 <= slot <= last:
            raise IndexError(f"no landmark slot {slot}")
        P, per = self.P, self.per_landmark
        i, j = 3 + per * slot, 3 + per * last
        if slot != last:
            self._x_buf[i: i + per] = self._x_buf[j: j + per]
            P[i: i + per, :] = P[j: j + per, :]
            P[:, i: i + per] = P[:, j: j + per]
            P[i: i + per, i: i + per] = P[j: j + per, j: j + per]
        if self.n_calibration:
            self._move_calibration(-per)
        else:
            self._relayout(self.dim - per)
        self.n_landmarks -= 1
        return last
