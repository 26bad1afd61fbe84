"""Single-robot polynomial SLAM (seed paper, Section 3.1): one step per sampling period.

    encoder increments ──► predict ──► points π_i from the predicted pose and ranges
                                        │ approximation error vs every landmark
                        ε ≤ ρ_k ────────┼──► EKF range update with p_k (batched, gated)
                   ρ_k < ε ≤ σ_k ───────┼──► Q_bad(p_k) ──(> ε_M)──► refit p_k ──► merge?
                        ε > σ_k ────────┴──► cluster ──(> ε_Z)──► new landmark ──► merge
                                                                      └──► augment X, P

Choices the paper leaves open are marked "choice" and collected in
docs/algorithm-choices.md.  No I/O here: the caller supplies encoder increments (m) and
ranges (m, ``nan`` = no return) and gets a :class:`StepReport`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from slam_core import lifecycle
from slam_core.association import (
    Rows,
    chi2_gates,
    innovation_covariance,
    joint_nis,
    two_dof_gate,
)
from slam_core.beam_model import CurveSamples, CurveShape, ShapeCache, first_echo
from slam_core.clusters import ClusterSet
from slam_core.config import SlamConfig
from slam_core.consistency import NisMonitor
from slam_core.echo_placement import BeamSensor, place_at_echo
from slam_core.ekf import PolyEKF
from slam_core.errors import MapFullError
from slam_core.landmarks import LandmarkStore
from slam_core.polynomial import (
    PolyFit,
    fit_polynomial,
    polyder,
    polyval,
    ray_hit,
    sample_curve,
    slope_pose_jacobian,
    taylor_shift,
)

SYMMETRIZE_EVERY = 10
#: floor of a slope row's variance (a fit without a slope estimate)
MIN_SLOPE_VAR = 1e-6
#: steps between the checks for landmarks extracted through a wall (reject_behind_confirmed)
OCCLUSION_CHECK_EVERY = 10


@dataclass
class StepReport:
    """What one step did; times in seconds."""

    step: int
    ranges: int = 0
    updates: int = 0
    gated: int = 0
    bad: int = 0
    unmapped: int = 0
    created: int = 0
    refitted: int = 0
    merged: int = 0
    map_full: int = 0
    removed: int = 0
    """provisional landmarks removed (contradicted or never confirmed)."""
    retired: int = 0
    """landmarks marginalised to free a slot for a new one (map_full = "retire")."""
    aligned: bool = False
    """the scan-to-map alignment gave the update's linearisation point (scan_alignment)."""
    align_inflated: bool = False
    """the prediction failed the alignment's consistency test; its covariance grew."""
    longer: int = 0
    """beam model: readings rejected as longer than the first echo predicted from the map."""
    shorter: int = 0
    """beam model: readings shorter than the first echo predicted (something in between)."""
    later_echo_rows: int = 0
    """beam model, ``later_echoes``: of those, the ones whose sensor's 2nd or 3rd echo gave
    the landmark's row."""
    behind_wall: int = 0
    """readings not mapped: their ray crosses a confirmed landmark (reject_behind_confirmed)."""
    point_reflectors: int = 0
    """clusters dropped as one point's echoes (echo_placement_iterations)."""
    nis: float = 0.0
    """y^T S^-1 y of the applied update rows (0 without an update)."""
    nis_dof: int = 0
    nis_per_dof: float = math.nan
    """NIS per row over the monitor's window (1 when consistent; nan before any row)."""
    diverged: bool = False
    rho_m: float = 0.0
    sigma_m: float = 0.0
    predict_s: float = 0.0
    update_s: float = 0.0
    extraction_s: float = 0.0


@dataclass(frozen=True)
class OffsetRows:
    """A new curve's offset from a landmark and the difference of their directions, as two
    EKF rows on the pose and that landmark's c0 and slope (``loop_slope_rows``)."""

    y: np.ndarray
    """(2,) innovations: value and slope of the fit minus the landmark's, at u."""
    H_pose: np.ndarray
    """(2, 3)."""
    H_c0: np.ndarray
    """(2,)."""
    H_slope: np.ndarray
    """(2,)."""
    R: np.ndarray
    """(2, 2) the rows' noise covariance (the fit's value and slope at u)."""
    G: np.ndarray
    """(3,) d v_fit(u) / d pose."""
    G_b: np.ndarray
    """(3,) d p'_fit(u) / d pose."""


def position_norm(P: np.ndarray) -> float:
    """||P_pose||: largest eigenvalue of the 2x2 position block (m^2) — choice."""
    a, b, c = P[0, 0], P[0, 1], P[1, 1]
    return 0.5 * (a + c) + math.sqrt(0.25 * (a - c) ** 2 + b * b)


class PolySlam:
    """The filter and map of one robot, in the robot's own start frame."""

    def __init__(self, config: SlamConfig | None = None) -> None:
        cfg = self.config = config or SlamConfig()
        P0 = np.diag(np.square(cfg.initial_pose_std))
        calibration = ((cfg.wheel_ratio_prior_std, cfg.wheelbase_prior_std,
                        cfg.wheel_scale_prior_std) if cfg.odometry_calibration else None)
        self.ekf = PolyEKF(cfg.max_landmarks, np.zeros(3), P0, calibration,
                           cfg.calibration_consider, slope_states=cfg.slope_states)
        self.landmarks = LandmarkStore(cfg.max_landmarks, cfg.degree, cfg.eps_bad)
        self.clusters = ClusterSet(cfg.max_clusters, cfg.eps_cluster + 1, cfg.cluster_radius_m)
        self.p0_norm = position_norm(np.diag(np.square(cfg.threshold_p0_std)))
        self.step_count = 0
        self.map_full_events = 0
        #: landmark id -> the (robot id, landmark id) pairs of teammates' polynomials whose
        #: information it holds (slam_core.team.exchange keeps it; merges unite it)
        self.provenance: dict[int, frozenset[tuple[str, int]]] = {}
        #: ids of landmarks inserted from a teammate's map rather than extracted here
        self.received_ids: set[int] = set()
        self.consistency = NisMonitor(cfg.nis_window_steps)
        self._pending_merges: list[int] = []
        self._sensor_xy = np.array([p[:2] for p in cfg.sensor_poses])
        self._sensor_beta = np.array([p[2] for p in cfg.sensor_poses])
        self._quant_var = cfg.metres_per_count**2 / 6.0
        self._R = cfg.range_noise_std_m**2 + cfg.shape_noise_std_m**2
        #: range rows on one landmark are correlated (a full R per update)
        self._rows_correlated = cfg.shape_correlation_length_m > 0 or (
            cfg.slope_uncertainty_scale > 0 and cfg.slope_uncertainty_correlated)
        self._row_index = np.arange(cfg.n_sensors)
        beams = cfg.sensor_beams()
        self._half = [h for h, _ in beams]
        self._cos_half = [math.cos(h) for h, _ in beams]
        self._cos_spec = [math.cos(b) for _, b in beams]
        self._half_rad = np.array(self._half)
        self._beam_on = any(h > 0 for h in self._half)
        self._beam_sensors = [BeamSensor(h, b) if h > 0 else None for h, b in beams]
        #: slot -> the beam model's samples of its shape, kept while the shape is unchanged
        self._curve_shapes = ShapeCache()
        self._joint_gates = chi2_gates(cfg.n_sensors)

    # ------------------------------------------------------------------ step
    def step(self, delta_left_m: float, delta_right_m: float, ranges_m: np.ndarray,
             later_echoes_m: np.ndarray | None = None) -> StepReport:
        """Predict with the wheel increments, then update and map with the ranges.

        ``ranges_m`` (n_sensors,): each sensor's first echo, ``nan`` for none.
        ``later_echoes_m`` (n_sensors, m), optional: the echoes each sensor heard after the
        first, nearest first, ``nan`` padded; used only with ``config.later_echoes``."""
        cfg, ekf, lm = self.config, self.ekf, self.landmarks
        self.step_count += 1
        rep = StepReport(step=self.step_count)
        t0 = time.perf_counter()
        wheel_std = (math.sqrt((cfg.wheel_slip_std * delta_left_m) ** 2 + self._quant_var),
                     math.sqrt((cfg.wheel_slip_std * delta_right_m) ** 2 + self._quant_var))
        ekf.predict(delta_left_m, delta_right_m, cfg.wheelbase_m, wheel_std,
                    (cfg.position_noise_std_m, cfg.position_noise_std_m,
                     cfg.heading_noise_std_rad))
        t1 = time.perf_counter()
        rep.predict_s = t1 - t0

        # adaptive thresholds (paper, Section 3.1), linear in ||P|| up to K ||P0||
        limit = cfg.divergence_k * self.p0_norm
        pnorm = position_norm(ekf.P)
        rep.diverged = pnorm > limit
        frac = min(pnorm / limit, 1.0)
        rho = rep.rho_m = cfg.rho_min_m + (cfg.rho_max_m - cfg.rho_min_m) * frac
        sigma = rep.sigma_m = cfg.sigma_min_m + (cfg.sigma_max_m - cfg.sigma_min_m) * frac

        z = np.asarray(ranges_m, float)
        sensors = ((z >= cfg.min_range_m) & (z <= cfg.max_range_m)).nonzero()[0]  # nan: False
        rep.ranges = k = len(sensors)
        if not k:
            self._remove_seen_through_walls(rep)
            self._finish(rep, t1)
            return rep
        z = z[sensors]
        origins, phis = self._rays(sensors)
        n = lm.count

        # --- EKF update with the well-approximated ranges, all rows at once
        if cfg.association != "euclidean" and n:
            # statistical association; the beams left over are placed at the posterior
            near, best, eps = self._update_statistical(sensors, z, sigma, rep)
            good = extend = near.nonzero()[0][:0]
        elif self._beam_on and n:
            window = sigma if cfg.beam_window == "sigma" else rho
            later = (np.asarray(later_echoes_m, float)[sensors]
                     if cfg.later_echoes and later_echoes_m is not None else None)
            near, best, eps = self._update_beam(sensors, z, origins, phis, window, rep, later)
            good = extend = near.nonzero()[0][:0]
        else:
            # the paper's association: each axis point's nearest landmark (the two branches
            # above make their own, at the posterior pose)
            best, eps = self._nearest_landmarks(origins, phis, z)
            near = eps <= rho
            good = near.nonzero()[0]
            extend = good[:0]
        if len(good) == k:  # the usual case: no copies
            slots = best
            y, H_pose, H_c0, H_slope, ok = self._range_rows(best, sensors, origins, phis, z)
        elif len(good):
            slots = best[good]
            y, H_pose, H_c0, H_slope, ok = self._range_rows(slots, sensors[good],
                                                            origins[good], phis[good],
                                                            z[good])
        if len(good):
            if np.count_nonzero(ok) < len(ok):
                extend = good[~ok]
                y, H_pose, H_c0, slots = y[ok], H_pose[ok], H_c0[ok], slots[ok]
                H_slope = None if H_slope is None else H_slope[ok]
            if len(y):
                R = (self._row_noise(slots, origins[good][ok], phis[good][ok],
                                     z[good][ok] - y, H_c0)
                     if self._rows_correlated else self._R)
                accepted = ekf.update(y, H_pose, H_c0, slots, R, gate_chi2=cfg.gate_chi2,
                                      H_slope=H_slope)
                rep.updates = int(np.count_nonzero(accepted))
                rep.gated = len(y) - rep.updates
                rep.nis, rep.nis_dof = ekf.last_nis, ekf.last_dof
                lifecycle.record_support(lm, slots[accepted], self.step_count,
                                         cfg.confirm_min_support)
            if len(extend):  # within rho just past an end: explained, it extends the wall
                lifecycle.record_support(lm, best[extend], self.step_count,
                                         cfg.confirm_min_support)
        doubted = self._doubted_received() if cfg.verify_received else None
        if (cfg.remove_contradicted or doubted is not None) and n:
            lifecycle.record_free_space(lm, ekf.c0, origins, phis, z,
                                        cfg.free_space_margin_m, self.step_count,
                                        provisional_too=cfg.remove_contradicted,
                                        doubted=doubted)
        if self.step_count % SYMMETRIZE_EVERY == 0:
            ekf.symmetrize()
        self.sync_slopes()
        t2 = time.perf_counter()
        rep.update_s = t2 - t1

        # --- landmark extraction from the remaining points, taken at the posterior pose
        rest = (~near).nonzero()[0]
        if len(rest) or len(extend):
            idx = np.concatenate([rest, extend]) if len(extend) else rest
            origins, phis = self._rays(sensors[idx])
            pts = origins + z[idx, None] * np.stack([np.cos(phis), np.sin(phis)], 1)
            weight = 1.0 / max(position_norm(ekf.P), 1e-12)
            # landmarks are named by id here: a merge below may move slots around
            best_ids = lm.ids[best] if n else np.zeros(len(best), np.int64)
            behind = (lifecycle.behind_confirmed(lm, ekf.c0, origins, phis, z[idx],
                                                 cfg.free_space_margin_m,
                                                 not_opaque=self._doubted_received())
                      if cfg.reject_behind_confirmed and lm.count else None)
            for j, (p, r) in enumerate(zip(pts, idx, strict=True)):
                if eps[r] <= sigma:
                    rep.bad += 1
                    self._add_bad(int(best_ids[r]), p, weight, rep, int(best[r]))
                elif behind is not None and behind[j]:
                    rep.behind_wall += 1
                else:
                    rep.unmapped += 1
                    self._add_unmapped(p, weight, rep,
                                       (origins[j, 0], origins[j, 1], phis[j]),
                                       int(sensors[r]))
            # merges that refits made possible, once every point of the step is placed
            for lid in self._pending_merges:
                slot = self._slot_of(lid)
                if slot is not None:
                    self._merge_existing(slot, rep)
            self._pending_merges.clear()
        if doubted is not None:  # extraction may have moved slots: by id again
            doubted = self._doubted_received()
        for slot in lifecycle.slots_to_remove(lm, self.step_count, cfg.provisional_max_age_steps,
                                              cfg.remove_contradicted, doubted,
                                              occluded_too=cfg.reject_behind_confirmed):
            self._forget(slot)
            rep.removed += 1
        self._remove_seen_through_walls(rep)
        self.clusters.expire(self.step_count, cfg.cluster_max_age_steps)
        self._finish(rep, t2)
        return rep

    # ------------------------------------------------------------------ odometry
    def odometry_increment(self, wheels_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pose increment (3,) in the body frame at the start, and its covariance (3, 3),
        of the wheel travels ``wheels_m`` (n, 2) ``[Δl, Δr]`` driven one after the other,
        under this filter's motion model (the same noise as n prediction steps)."""
        cfg = self.config
        scratch = PolyEKF(0, np.zeros(3), np.zeros((3, 3)))
        for dl, dr in np.asarray(wheels_m, float).reshape(-1, 2).tolist():
            scratch.predict(dl, dr, cfg.wheelbase_m,
                            (math.sqrt((cfg.wheel_slip_std * dl) ** 2 + self._quant_var),
                             math.sqrt((cfg.wheel_slip_std * dr) ** 2 + self._quant_var)),
                            (cfg.position_noise_std_m, cfg.position_noise_std_m,
                             cfg.heading_noise_std_rad))
        return scratch.pose.copy(), scratch.P.copy()

    def predict_increment(self, delta: np.ndarray, cov: np.ndarray) -> None:
        """Prediction by a measured pose increment ``delta`` (body frame, e.g. the wheel
        odometry fused with a scan-to-scan alignment, slam_core.scan_align.fuse_increment)
        of covariance ``cov``: x ← x ⊕ δ, P_pose ← F P F^T + G cov G^T, P_pose,map ← F P."""
        ekf = self.ekf
        x1, x2, th = ekf.pose.tolist()
        dx, dy, dth = (float(v) for v in delta)
        c, s = math.cos(th), math.sin(th)
        ekf.pose[:] = (x1 + c * dx - s * dy, x2 + s * dx + c * dy,
                       math.remainder(th + dth, 2.0 * math.pi))
        F = np.eye(3)
        F[0, 2], F[1, 2] = -s * dx - c * dy, c * dx - s * dy
        G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        P = ekf.P
        P[:3, :3] = F @ P[:3, :3] @ F.T + G @ np.asarray(cov, float) @ G.T
        if ekf.dim > 3:
            P[:3, 3:] = F @ P[:3, 3:]
            P[3:, :3] = P[:3, 3:].T

    def _update_statistical(self, sensors: np.ndarray, z: np.ndarray, window_m: float,
                            rep: StepReport) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Mahalanobis / JCBB association with an iterated update (slam_core.iterated).

        Returns ``(associated (k,) bool, best (k,), eps (k,))``: the beams that went into the
        update, and for the others their nearest landmark and approximation error at the
        posterior pose (for Q_bad or the clusters)."""
        from slam_core.iterated import iterate_association  # imported for this association only

        cfg, ekf, lm = self.config, self.ekf, self.landmarks
        prior = ekf.pose.copy()

        def rows_at(pose: np.ndarray) -> tuple[Rows, np.ndarray]:
            ekf.pose[:] = pose
            try:
                return self._candidate_rows(sensors, z, window_m)
            finally:
                ekf.pose[:] = prior

        start = self._align_to_map(sensors, z, rep) if cfg.scan_alignment == "map" else None
        gates = self._joint_gates if cfg.association == "jcbb" else None
        res = iterate_association(ekf.P, prior, rows_at, cfg.gate_chi2, gates,
                                  max_iterations=cfg.update_iterations,
                                  max_nodes=cfg.jcbb_max_nodes, start_pose=start)
        associated = np.zeros(len(sensors), bool)
        if res.rows is not None:
            r = res.rows
            accepted = ekf.update(r.y, r.H_pose, r.H_c0, r.slots, r.R, H_slope=r.H_slope)
            rep.updates = int(np.count_nonzero(accepted))
            rep.nis, rep.nis_dof = ekf.last_nis, ekf.last_dof
            lifecycle.record_support(lm, np.asarray(r.slots)[accepted], self.step_count,
                                     cfg.confirm_min_support)
            associated[res.beams] = True
        origins, phis = self._rays(sensors)
        best, eps = self._nearest_landmarks(origins, phis, z)
        return associated, best, eps

    def _align_to_map(self, sensors: np.ndarray, z: np.ndarray, rep: StepReport
                      ) -> np.ndarray | None:
        """Scan-to-map alignment (slam_core.scan_align) of the beams against the landmarks
        near the robot; returns the update's first linearisation point, or None when the
        alignment is refused.  May inflate the pose covariance (see check_prior)."""
        # imported here: only with scan_alignment = "map" (not before a robot's first step)
        from slam_core.scan_align import AlignSettings, CurveTarget, align, body_points, check_prior

        cfg, ekf, lm = self.config, self.ekf, self.landmarks
        pose = ekf.pose
        reach = cfg.max_range_m + cfg.align_window_m
        box = lm.bounding_boxes(ekf.c0)
        near = np.flatnonzero((box[:, 0] <= pose[0] + reach) & (box[:, 2] >= pose[0] - reach)
                              & (box[:, 1] <= pose[1] + reach) & (box[:, 3] >= pose[1] - reach))
        if not len(near):
            return None
        target = CurveTarget.from_store(lm, ekf.c0, near)
        pts = body_points(self._sensor_xy[sensors], self._sensor_beta[sensors], z)
        settings = AlignSettings(window_start_m=cfg.align_window_m,
                                 window_end_m=cfg.sigma_min_m,
                                 max_iterations=cfg.align_max_iterations,
                                 min_pairs=cfg.align_min_pairs)
        res = align(pts, self._R, pose, target, settings)
        # refused: too few pairs, nothing constrained, or fewer close pairs than the
        # prediction itself had (a worse fit, not a correction)
        if res.status == "too_few" or not res.constrained.shape[1] or \
                res.pairs < res.pairs_at_start:
            return None
        check = check_prior(res, pose, ekf.P[:3, :3], cfg.align_gate_chi2 or math.inf)
        if check.inflation is not None:
            ekf.P[:3, :3] += check.inflation
            rep.align_inflated = True
        rep.aligned = True
        start = pose + check.correction
        start[2] = math.remainder(start[2], 2.0 * math.pi)
        return start

    def _update_beam(self, sensors: np.ndarray, z: np.ndarray, origins: np.ndarray,
                     phis: np.ndarray, window_m: float, rep: StepReport,
                     later: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Association and update with the beam-aware model (slam_core/beam_model.py).

        Each reading is compared with the first echo the map predicts: the nearest of the
        landmarks' predicted echoes in that sensor's beam.  Within ``window_m`` of it: an
        update row on that landmark (then gated by ``beam_gate_chi2``); longer by more:
        the predicted surface did not answer (specular loss, multipath), rejected;
        shorter by more, or no landmark answering: something not in the map, for
        extraction (or dropped, ``shorter_readings``), and with ``later`` ((k, m) echoes
        after each reading's first, ``later_echoes``) the first of them within the window
        of the prediction gives the row instead.  Returns ``(consumed (k,) bool,
        best (k,), eps (k,))`` like :meth:`_update_statistical`: the readings that are
        not for extraction, and for the others the nearest landmark and approximation
        error of their axis point at the posterior pose."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        k = len(sensors)
        # candidates: landmarks whose bounding box may reach into the beam (its circumscribed
        # circle seen from the sensor overlaps the cone) within the maximum range
        box = lm.bounding_boxes(ekf.c0)
        centre = 0.5 * (box[:, :2] + box[:, 2:])
        radius = 0.5 * np.hypot(box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]) + 0.01
        d = centre[None, :, :] - origins[:, None, :]
        dist = np.hypot(d[..., 0], d[..., 1])
        # within range first: the angles only of those (a few of the map's landmarks)
        beam, slot = (dist - radius <= cfg.max_range_m).nonzero()
        d, dist, radius = d[beam, slot], dist[beam, slot], radius[slot]
        off = np.abs((np.arctan2(d[:, 1], d[:, 0]) - phis[beam] + math.pi)
                     % (2.0 * math.pi) - math.pi)
        width = np.arcsin(np.minimum(radius / np.maximum(dist, 1e-9), 1.0))
        inside = (off <= self._half_rad[sensors[beam]] + width) | (dist <= radius)
        beam, slot = beam[inside], slot[inside]
        consumed = [False] * k
        if len(beam):
            y, H_pose, H_c0, H_slope, ok = self._range_rows(slot, sensors[beam],
                                                            origins[beam], phis[beam],
                                                            z[beam])
            # per reading, the landmark of the nearest predicted echo (largest y = z - h)
            # (in plain Python: a handful of rows, where numpy scalars cost more than this)
            y_l, beam_l = y.tolist(), beam.tolist()
            pick = [-1] * k
            for i in ok.nonzero()[0].tolist():
                b = beam_l[i]
                if pick[b] < 0 or y_l[i] > y_l[pick[b]]:
                    pick[b] = i
            rows = []
            z_row = z  # the echo each reading's row is made of (a later one: a copy)
            for b, i in enumerate(pick):
                if i < 0:
                    continue
                if y_l[i] > window_m:  # longer than predicted: the surface stayed silent
                    consumed[b] = True
                    rep.longer += 1
                elif y_l[i] < -window_m:  # shorter: something in between
                    rep.shorter += 1
                    consumed[b] = cfg.shorter_readings == "drop"
                    if later is not None:
                        # h = z - y is the predicted echo; a later echo e near it: y = e - h
                        fits = np.abs(later[b] - (z[b] - y_l[i])) <= window_m  # nan: False
                        if fits.any():
                            e = float(later[b][fits.argmax()])
                            if z_row is z:
                                z_row, y = z.copy(), y.copy()
                            y[i] += e - z[b]
                            z_row[b] = e
                            rows.append(i)
                            rep.later_echo_rows += 1
                else:
                    consumed[b] = True
                    rows.append(i)
            if rows and cfg.reject_behind_confirmed:
                rows = self._drop_occluded(rows, beam, slot, origins, phis, z_row, box, rep)
            if rows:
                r = np.array(rows)
                b = beam[r]
                R = self._row_noise(slot[r], origins[b], phis[b], z_row[b] - y[r], H_c0[r])
                accepted = ekf.update(y[r], H_pose[r], H_c0[r], slot[r], R,
                                      gate_chi2=cfg.beam_gate_chi2,
                                      H_slope=None if H_slope is None else H_slope[r])
                rep.updates = int(np.count_nonzero(accepted))
                rep.gated = len(r) - rep.updates
                rep.nis, rep.nis_dof = ekf.last_nis, ekf.last_dof
                lifecycle.record_support(lm, slot[r][accepted], self.step_count,
                                         cfg.confirm_min_support)
        if all(consumed):  # nothing for extraction: best and eps are not looked at
            return np.array(consumed), np.zeros(k, np.int64), np.full(k, np.inf)
        origins, phis = self._rays(sensors)
        best, eps = self._nearest_landmarks(origins, phis, z)
        return np.array(consumed), best, eps

    def _drop_occluded(self, rows: list[int], beam: np.ndarray, slot: np.ndarray,
                       origins: np.ndarray, phis: np.ndarray, z: np.ndarray,
                       box: np.ndarray, rep: StepReport) -> list[int]:
        """The rows (candidate i: reading ``beam[i]`` on landmark ``slot[i]``) whose reading
        does not come from behind another confirmed landmark; the others count against
        their landmark (lifecycle.record_occluded)."""
        lm = self.landmarks
        opaque = lm.confirmed[:lm.count].copy()
        doubted = self._doubted_received()
        if doubted is not None:
            opaque &= ~doubted
        # a landmark the axis ray crosses has its bounding circle in the sensor's cone: it
        # is among that reading's candidates (beam, slot)
        beams, slots, opaque_l = beam.tolist(), slot.tolist(), opaque.tolist()
        in_cone: dict[int, list[int]] = {}
        for bi, q in zip(beams, slots, strict=True):
            if opaque_l[q]:
                in_cone.setdefault(bi, []).append(q)
        b = [beams[i] for i in rows]
        behind = lifecycle.behind_candidates(
            lm, self.ekf.c0, [[q for q in in_cone.get(bi, ()) if q != slots[i]]
                              for bi, i in zip(b, rows, strict=True)],
            origins[b].tolist(), phis[b].tolist(), z[b].tolist(),
            self.config.free_space_margin_m, box)
        if not any(behind):
            return rows
        rep.behind_wall += sum(behind)
        lifecycle.record_occluded(self.landmarks, np.array(
            [slots[i] for i, hit in zip(rows, behind, strict=True) if hit]), self.step_count)
        return [i for i, hit in zip(rows, behind, strict=True) if not hit]

    def _remove_seen_through_walls(self, rep: StepReport) -> None:
        """With ``reject_behind_confirmed``, every OCCLUSION_CHECK_EVERY steps: remove each
        landmark that could only have been seen through a confirmed one: from where it was
        extracted (``seen_from``), the lines of sight to most of its curve cross a confirmed
        landmark (a teammate's counts once our own readings supported it).  Walls are
        opaque, so its readings were multipath echoes (a wall mapped later shows it: the
        phantom was extracted before the wall it hides behind)."""
        if not self.config.reject_behind_confirmed or self.step_count % OCCLUSION_CHECK_EVERY:
            return
        lm, ekf = self.landmarks, self.ekf
        n = lm.count
        tested = lm.ids[:n][np.isfinite(lm.seen_from[:n, 0])].tolist()
        while tested:  # all lines of sight in one test; again after each removal
            slots = [q for q in map(self._slot_of, tested) if q is not None]
            if not slots:
                return
            eyes = lm.seen_from[slots]
            d = lm.sight_points(slots, ekf.c0) - eyes[:, None]            # (m, 3, 2)
            behind = lifecycle.behind_confirmed(
                lm, ekf.c0, np.repeat(eyes, 3, 0), np.arctan2(d[..., 1], d[..., 0]).ravel(),
                np.hypot(d[..., 0], d[..., 1]).ravel(), self.config.free_space_margin_m,
                explained_by=np.repeat(slots, 3), not_opaque=self._doubted_received(),
                boxes=lm.bounding_boxes(ekf.c0))
            hidden = (np.count_nonzero(behind.reshape(-1, 3), axis=1) >= 2).nonzero()[0]
            if not len(hidden):
                return
            first = int(hidden[0])
            # the last landmark moves into the slot: the rest are tested anew
            tested = [int(lm.ids[q]) for q in slots[first + 1:]]
            self._forget(slots[first])
            rep.removed += 1

    def _forget(self, slot: int) -> None:
        """Remove landmark ``slot`` from the state and the store, with what is kept of it
        by id (provenance, received, a pending merge)."""
        lid = int(self.landmarks.ids[slot])
        self.provenance.pop(lid, None)
        self.received_ids.discard(lid)
        if lid in self._pending_merges:
            self._pending_merges.remove(lid)
        self.landmarks.pop(slot, self.ekf.remove_landmark(slot))

    def _nearest_landmarks(self, origins: np.ndarray, phis: np.ndarray, z: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray]:
        """Each ray's axis point (origin + z along the heading): the landmark of least
        approximation error and that error, ``(best (k,), eps (k,))`` (0 and inf when the
        map is empty)."""
        k, lm = len(z), self.landmarks
        if not lm.count:
            return np.zeros(k, np.int64), np.full(k, np.inf)
        points = np.empty((k, 2))
        np.multiply(z, np.cos(phis), out=points[:, 0])
        np.multiply(z, np.sin(phis), out=points[:, 1])
        points += origins
        err = lm.approximation_error(points, self.ekf.c0)
        best = np.argmin(err, axis=1)
        return best, err[self._row_index[:k], best]

    def _candidate_rows(self, sensors: np.ndarray, z: np.ndarray, window_m: float
                        ) -> tuple[Rows, np.ndarray]:
        """Every (beam, landmark) pairing within ``window_m`` (approximation error, the
        ``candidates_per_beam`` nearest per beam) linearised at the current pose; returns
        the rows and the beam (index into ``sensors``) of each."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        origins, phis = self._rays(sensors)
        cos_phi, sin_phi = np.cos(phis), np.sin(phis)
        points = origins + z[:, None] * np.stack([cos_phi, sin_phi], 1)
        err = lm.approximation_error(points, ekf.c0)
        mask = err <= window_m
        # only points inside a landmark's domain: a ray that meets a curve near the measured
        # range does so there (beyond an endpoint the point extends the curve via Q_bad)
        n = lm.count
        U = np.where(lm.axis[:n] != 0, points[:, 1:2], points[:, 0:1])
        mask &= (U >= lm.domain[:n, 0]) & (U <= lm.domain[:n, 1])
        c = cfg.candidates_per_beam
        if c < err.shape[1]:
            mask &= err <= np.partition(err, c - 1, axis=1)[:, c - 1:c]
        beam, slot = mask.nonzero()
        per = ekf.per_landmark
        if not len(beam):
            empty = np.zeros(0)
            return Rows(empty, np.zeros((0, 3)), empty, slot, empty,
                        empty if per == 2 else None, per), beam
        y, H_pose, H_c0, H_slope, ok = self._range_rows(slot, sensors[beam], origins[beam],
                                                        phis[beam], z[beam])
        beam, slot, y, H_pose, H_c0 = beam[ok], slot[ok], y[ok], H_pose[ok], H_c0[ok]
        H_slope = None if H_slope is None else H_slope[ok]
        R = self._row_noise(slot, origins[beam], phis[beam], z[beam] - y, H_c0)
        R = np.full(len(y), R) if np.isscalar(R) else R
        return Rows(y, H_pose.reshape(-1, 3), H_c0, slot, R, H_slope, per), beam

    def _row_noise(self, slots: np.ndarray, origins: np.ndarray, phis: np.ndarray,
                   t: np.ndarray, H_c0: np.ndarray) -> np.ndarray | float:
        """R of range rows on ``slots`` whose predicted echo is ``t`` along the axis: the
        scalar range + shape variance, plus with ``slope_uncertainty_scale = s`` the
        slope's: s^2 var(b_1) (w dt/dc0)^2, w = u_hit - xi_ref.  A scalar or (k,) when the
        rows are independent; (k, k) when rows on one landmark share their shape error
        (``shape_correlation_length_m``, ``slope_uncertainty_correlated``)."""
        cfg = self.config
        scale = cfg.slope_uncertainty_scale
        corr_len = cfg.shape_correlation_length_m
        slope_shared = scale > 0 and cfg.slope_uncertainty_correlated
        if (scale <= 0 and corr_len <= 0) or not len(t):
            return self._R
        lm = self.landmarks
        u = np.where(lm.axis[slots] == 0, origins[:, 0] + t * np.cos(phis),
                     origins[:, 1] + t * np.sin(phis))
        if scale > 0:  # the slope error seen by each row, in metres of range
            slope_row = scale * np.sqrt(lm.slope_var[slots]) * (u - lm.xi_ref[slots]) * H_c0
        if corr_len <= 0 and not slope_shared:
            return self._R + slope_row * slope_row
        same = slots[:, None] == slots[None, :]
        if corr_len > 0:
            # the shape misfit as a displacement of the curve along its normal, std
            # shape_noise_std_m, shared along the curve; a displacement d moves a row's
            # range by d sqrt(1 + p'^2) dt/dc0 (= d / sin(incidence))
            w = u - lm.xi_ref[slots]
            normal = np.sqrt(1.0 + polyder(lm.shape[slots].T, w) ** 2) * H_c0
            R = (cfg.shape_noise_std_m ** 2 * np.exp(-np.abs(u[:, None] - u[None, :]) / corr_len)
                 * np.outer(normal, normal) * same)
            R.flat[:: len(t) + 1] += cfg.range_noise_std_m ** 2
        else:
            R = np.diag(np.full(len(t), self._R))
        if scale > 0:
            if slope_shared:
                R += np.outer(slope_row, slope_row) * same
            else:
                R.flat[:: len(t) + 1] += slope_row * slope_row
        return R

    def _slope_variance(self, fit: PolyFit) -> float:
        """var(b_1) of a new or refitted shape: the fit's plus the heading variance of the
        pose its points were taken from (a heading error rotates the whole curve)."""
        b1 = fit.shape[-1] if len(fit.shape) else 0.0
        return fit.slope_var + (1.0 + b1 * b1) ** 2 * float(self.ekf.P[2, 2])

    def _finish(self, rep: StepReport, t_start: float) -> None:
        self.consistency.add(rep.nis, rep.nis_dof)
        rep.nis_per_dof = self.consistency.nis_per_dof
        rep.extraction_s = time.perf_counter() - t_start

    def _rays(self, sensors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame origins (k, 2) and headings (k,) of the given sensors."""
        pose = self.ekf.pose
        th = pose[2]
        c, s = math.cos(th), math.sin(th)
        # o = [x1, x2] + R(theta) s_i
        origins = self._sensor_xy[sensors] @ np.array([[c, s], [-s, c]]) + pose[:2]
        return origins, th + self._sensor_beta[sensors]

    # ------------------------------------------------------------------ measurement model
    def predicted_range(self, slot: int, sensor: int, t_guess: float
                        ) -> tuple[float, np.ndarray, float] | None:
        """h(X) for sensor ``sensor`` against landmark ``slot``: (t, H_pose (3,), H_c0)."""
        sensors = np.array([sensor])
        origins, phis = self._rays(sensors)
        t, H_pose, H_c0, _, ok = self._range_rows(np.array([slot]), sensors, origins, phis,
                                               np.array([t_guess], float), innovation=False)
        return (float(t[0]), H_pose[0], float(H_c0[0])) if ok[0] else None

    def _range_rows(self, slots: np.ndarray, sensors: np.ndarray, origins: np.ndarray,
                    phis: np.ndarray, z: np.ndarray, innovation: bool = True
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None,
                               np.ndarray]:
        """Innovations (or predictions) and the four non-zeros of H for the k ranges of a
        step: row i is sensor ``sensors[i]`` (ray ``origins[i]``, heading ``phis[i]``)
        measuring ``z[i]`` against landmark ``slots[i]``.

        With g = p'(xi) d_u - d_v:  dt/dc0 = -1/g, dt/do_u = -p'/g, dt/do_v = 1/g,
        dt/dphi = -t (p' d_u' - d_v') / g, chained through o(theta) and phi = theta + beta.
        Returns ``(y (k,), H_pose (k, 3), H_c0 (k,), H_slope, ok (k,) bool)``; ``ok`` is False
        where the ray misses the landmark's domain or grazes it (that row's values are zero).
        ``H_slope`` (k,) = dh/db_1 = H_c0 (u - xi_ref) at the echo's abscissa u with slope
        states (``config.slope_states``), else None.
        A sensor with a beam half-angle > 0 gets the first echo of the beam-aware model
        (slam_core/beam_model.py) instead; ``ok`` is then False where the landmark sends
        nothing back into the beam.

        The rows are gathered as arrays once and solved in plain floats: with a handful of
        rays per step, numpy's per-call cost exceeds the arithmetic (measured in
        docs/algorithm-choices.md).
        """
        lm, min_sin = self.landmarks, self.config.min_incidence_sin
        k = len(slots)
        th = float(self.ekf.pose[2])
        sin_th, cos_th = math.sin(th), math.cos(th)
        y, H_pose, H_c0, ok = [0.0] * k, [(0.0, 0.0, 0.0)] * k, [0.0] * k, [False] * k
        u_hit = [0.0] * k
        rows = zip(lm.axis[slots].tolist(), lm.xi_ref[slots].tolist(),
                   lm.shape[slots].tolist(), self.ekf.c0[slots].tolist(),
                   lm.domain[slots].tolist(), origins.tolist(), phis.tolist(), z.tolist(),
                   self._sensor_xy[sensors].tolist(), sensors.tolist(), strict=True)
        half, cos_half, cos_spec = self._half, self._cos_half, self._cos_spec
        corner_ends = self.config.corner_ends
        curves: dict[int, CurveSamples] = {}  # a landmark's samples, shared by the beams
        slot_list = slots.tolist()
        for i, (axis, xi_ref, coeffs, c0, (lo, hi), (o1, o2), phi, zi, (sx, sy), sensor) in \
                enumerate(rows):
            if half[sensor] > 0.0:
                slot = slot_list[i]
                samples = curves.get(slot)
                if samples is None:
                    shape = self._curve_shapes.get(slot)
                    if shape is None or not shape.is_of(coeffs, xi_ref, lo, hi):
                        shape = self._curve_shapes[slot] = CurveShape(coeffs, xi_ref, lo, hi)
                    samples = curves[slot] = shape.at(c0)
                echo = first_echo(axis, xi_ref, coeffs, c0, lo, hi, o1, o2, phi,
                                  cos_half[sensor], half[sensor], cos_spec[sensor],
                                  corner_ends, samples)
                if echo is None:
                    continue
                t, dt_d1, dt_d2, dt_dphi, H_c0[i], _, u_hit[i] = echo
                do1_dth = -sx * sin_th - sy * cos_th
                do2_dth = sx * cos_th - sy * sin_th
                H_pose[i] = (dt_d1, dt_d2, dt_d1 * do1_dth + dt_d2 * do2_dth + dt_dphi)
                y[i] = zi - t if innovation else t
                ok[i] = True
                continue
            c, s = math.cos(phi), math.sin(phi)
            if axis == 0:
                hit = ray_hit(xi_ref, coeffs, c0, lo, hi, o1, o2, c, s, zi)
                du, dv, du_dphi, dv_dphi = c, s, -s, c
            else:
                hit = ray_hit(xi_ref, coeffs, c0, lo, hi, o2, o1, s, c, zi)
                du, dv, du_dphi, dv_dphi = s, c, c, -s
            if hit is None:
                continue
            t, slope = hit
            g = slope * du - dv
            if abs(g) < min_sin * math.sqrt(1.0 + slope * slope):
                continue
            do1_dth = -sx * sin_th - sy * cos_th
            do2_dth = sx * cos_th - sy * sin_th
            dt_dou, dt_dov = -slope / g, 1.0 / g
            dt_d1, dt_d2 = (dt_dou, dt_dov) if axis == 0 else (dt_dov, dt_dou)
            dt_dphi = -t * (slope * du_dphi - dv_dphi) / g
            H_pose[i] = (dt_d1, dt_d2, dt_d1 * do1_dth + dt_d2 * do2_dth + dt_dphi)
            y[i] = zi - t if innovation else t
            H_c0[i] = -1.0 / g
            u_hit[i] = (o1 if axis == 0 else o2) + t * du
            ok[i] = True
        H_c0_arr = np.array(H_c0)
        H_slope = (H_c0_arr * (np.array(u_hit) - lm.xi_ref[slots])
                   if self.ekf.per_landmark == 2 else None)
        return np.array(y), np.array(H_pose), H_c0_arr, H_slope, np.array(ok)

    # ------------------------------------------------------------------ extraction
    def _doubted_received(self) -> np.ndarray | None:
        """(n,) True for a teammate's landmark our own readings have not supported yet;
        None when there is none."""
        lm = self.landmarks
        n = lm.count
        if not self.received_ids or not n:
            return None
        received = self.received_ids
        doubted = np.fromiter((int(i) in received for i in lm.ids[:n]), bool, n)
        doubted &= lm.support[:n] == 0
        return doubted if doubted.any() else None

    def _slot_of(self, landmark_id: int, guess: int = -1) -> int | None:
        """The slot of a landmark id (None when it is gone); ``guess``: a likely slot."""
        if 0 <= guess < self.landmarks.count and self.landmarks.ids[guess] == landmark_id:
            return guess
        hits = (self.landmarks.ids[: self.landmarks.count] == landmark_id).nonzero()[0]
        return int(hits[0]) if len(hits) else None

    def _add_bad(self, landmark_id: int, point: np.ndarray, weight: float,
                 rep: StepReport, slot_guess: int = -1) -> None:
        lm = self.landmarks
        slot = self._slot_of(landmark_id, slot_guess)
        if slot is None:  # merged away earlier in this step: the point is unmapped
            self._add_unmapped(point, weight, rep)
            return
        k = lm.qbad_count[slot]
        lm.qbad[slot, k] = (point[0], point[1], weight)
        lm.qbad_count[slot] = k + 1
        if k + 1 > self.config.eps_bad:
            self._refit(slot, rep)

    def _add_unmapped(self, point: np.ndarray, weight: float, rep: StepReport,
                      ray: tuple[float, float, float] | None = None, sensor: int = -1
                      ) -> None:
        """Put a point into a cluster (read along ``ray`` = origin x1, x2, heading of
        ``sensor``, when known); a full cluster becomes a landmark."""
        cfg, clusters = self.config, self.clusters
        index = clusters.add(point, weight, self.step_count, ray, sensor)
        count = clusters.count[index]
        if count > cfg.eps_cluster:
            pts = clusters.points[index, :count]
            fit = fit_polynomial(pts[:, :2], pts[:, 2], cfg.degree,
                                 noise_std_m=cfg.range_noise_std_m)
            if fit.rms_m > cfg.max_fit_rms_m:
                # choice: points of two surfaces (a corner): forget the older half
                clusters.drop_oldest(index, len(pts) // 2)
                return
            if cfg.echo_placement_iterations and self._beam_on:
                rays = clusters.rays[index, :count]
                beams = [self._beam_sensors[i] if i >= 0 and np.isfinite(rays[j, 0]) else None
                         for j, i in enumerate(clusters.sensors[index, :count].tolist())]
                placed = place_at_echo(pts[:, :2], pts[:, 2], rays[:, :2], rays[:, 2], beams,
                                       fit, cfg.degree, cfg.range_noise_std_m,
                                       cfg.max_fit_rms_m, cfg.echo_placement_iterations,
                                       cfg.point_reflector_extent_m, cfg.cluster_radius_m)
                if placed.point_reflector:
                    clusters.take(index)
                    rep.point_reflectors += 1
                    return
                fit = placed.fit
            clusters.take(index)
            self._insert(fit, rep)

    def _refit(self, slot: int, rep: StepReport) -> None:
        """Refit p_k on Q_bad(p_k) ∪ R, R = eps_M equally spaced points of p_k."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        bad = lm.qbad[slot, : lm.qbad_count[slot]].copy()
        lm.qbad_count[slot] = 0
        ref = lm.curve_points(slot, ekf.c0[slot], cfg.eps_bad)
        w_ref = 1.0 / max(ekf.c0_var(slot), 1e-12)
        pts = np.vstack([bad[:, :2], ref])
        w = np.concatenate([bad[:, 2], np.full(len(ref), w_ref)])
        fit = fit_polynomial(pts, w, cfg.degree, axis=int(lm.axis[slot]),
                             noise_std_m=cfg.range_noise_std_m)
        if fit.rms_m > cfg.max_fit_rms_m:
            # choice: the bad points belong to another surface; treat them as unmapped
            for p in bad:
                self._add_unmapped(p[:2], p[2], rep)
            return
        self._set_shape(slot, fit)
        rep.refitted += 1
        self._pending_merges.append(int(lm.ids[slot]))

    def _set_shape(self, slot: int, fit: PolyFit) -> None:
        """New shape for an existing slot.  Choice: its covariance row is kept and the
        fit's own c0 variance is added to its diagonal (the re-fitted curve is no better
        known than before, and it moved by an amount the filter did not estimate).  With
        slope states the slope is treated the same way, unless the variate axis changed:
        then the old slope's row describes another quantity, and it starts as a new one's."""
        lm, ekf = self.landmarks, self.ekf
        axis_changed = int(lm.axis[slot]) != fit.axis
        lm.set(slot, fit.axis, fit.xi_ref, fit.shape, fit.domain)
        lm.slope_var[slot] = self._slope_variance(fit)
        lm.revision[slot] += 1
        q = ekf.index(slot)
        ekf.x[q] = fit.c0
        ekf.P[q, q] += fit.c0_var
        if ekf.per_landmark == 2:
            b1 = float(fit.shape[-1])
            if axis_changed:
                ekf.reset_slope(slot, b1, slope_pose_jacobian(fit.axis, b1),
                                fit.slope_var)
            else:
                ekf.x[q + 1] = b1
                ekf.P[q + 1, q + 1] += fit.slope_var

    def sync_slopes(self) -> None:
        """With slope states: the landmarks' shapes take the slopes the filter estimated
        (everything that reads a shape reads the store)."""
        if self.ekf.per_landmark == 2:
            n = self.landmarks.count
            self.landmarks.shape[:n, -1] = self.ekf.slope

    def _insert(self, fit: PolyFit, rep: StepReport) -> None:
        """Merge a freshly extracted polynomial into the map, or augment the state."""
        cfg = self.config
        target = self._merge_candidate(fit, exclude=-1)
        gate = cfg.loop_closure_gate_chi2
        if target is None and cfg.refind_gate_chi2 > 0:
            target = self._refind_candidate(fit)
            gate = cfg.refind_gate_chi2
        if target is not None:
            if gate > 0:
                moved = self._refind_update(target, fit, rep, gate)
                if moved is None and cfg.merge_requires_compatibility:
                    return  # the offset failed its gate: not one boundary, and not new
                if cfg.loop_merge_extends and moved is not None and moved is not fit:
                    self._extend_domain(target, moved, rep)  # the update took its information
                    return
                fit = fit if moved is None else moved
            self._merge_into(target, fit, 1.0 / fit.c0_var, rep)
            return
        if self.landmarks.count >= self.ekf.max_landmarks and \
                not self._retire_for(fit, rep):
            rep.map_full += 1
            self.map_full_events += 1
            return
        try:
            G = self._c0_pose_jacobian(fit)
            b1 = float(fit.shape[-1])
            # choice: the points come from several poses whose errors are not in the
            # state; their c0 is no better known than one range reading
            slot = self.ekf.add_landmark(fit.c0, G, max(fit.c0_var, self._R), b1,
                                         slope_pose_jacobian(fit.axis, b1),
                                         fit.slope_var)
        except MapFullError:
            rep.map_full += 1
            self.map_full_events += 1
            return
        self.landmarks.append(fit.axis, fit.xi_ref, fit.shape, fit.domain, self.step_count)
        self.landmarks.slope_var[slot] = self._slope_variance(fit)
        assert slot == self.landmarks.count - 1
        self.landmarks.seen_from[slot] = self.ekf.pose[:2]
        rep.created += 1

    def _retire_for(self, fit: PolyFit, rep: StepReport) -> bool:
        """``map_full = "retire"``: free a slot for ``fit`` by marginalising the shortest
        landmark that no range has supported (nor created) for ``retire_after_steps`` steps:
        the map keeps mapping where the robot is, and loses its shortest old fragments
        first.  Removing a c0 from the state is exact marginalisation: the rest of x and P
        are unchanged."""
        cfg, lm = self.config, self.landmarks
        if cfg.map_full != "retire":
            return False
        n = lm.count
        idle = lm.last_support_step[:n] < self.step_count - cfg.retire_after_steps
        idle &= lm.created_step[:n] < self.step_count - cfg.retire_after_steps
        if not idle.any():
            return False
        length = lm.domain[:n, 1] - lm.domain[:n, 0]
        length = np.where(idle, length, np.inf)
        self._forget(int(np.argmin(length)))
        rep.retired += 1
        return True

    def _offset_row(self, slot: int, fit: PolyFit
                    ) -> tuple[float, np.ndarray, float, float] | None:
        """The new curve ``fit``'s offset from landmark ``slot`` at the middle u of their
        common domain, as a measurement of c0_slot and the pose: ``(y, G, R, u)`` with
        y = v_fit(u) - v_slot(u), H = [-G, 1], G = d v_fit(u) / d pose, R the fit's c0
        variance (at least one range reading's); None on another variate axis."""
        lm, ekf = self.landmarks, self.ekf
        a = fit.axis
        if int(lm.axis[slot]) != a:
            return None
        lo, hi = max(fit.domain[0], lm.domain[slot, 0]), min(fit.domain[1], lm.domain[slot, 1])
        u = 0.5 * (lo + hi) if hi > lo else min(max(0.5 * sum(fit.domain), lm.domain[slot, 0]),
                                                  lm.domain[slot, 1])
        v_fit = float(polyval(fit.shape, fit.c0, u - fit.xi_ref))
        v_lm = float(polyval(lm.shape[slot], ekf.c0[slot], u - lm.xi_ref[slot]))
        G = self._value_pose_jacobian(a, u, v_fit, float(polyder(fit.shape, u - fit.xi_ref)))
        return v_fit - v_lm, G, max(fit.c0_var, self._R), u

    def _offset_rows(self, slot: int, fit: PolyFit) -> OffsetRows | None:
        """``loop_slope_rows``: the offset row of :meth:`_offset_row` with its entry on the
        landmark's slope state (v_slot(u) moves by (u - xi_ref) per unit of b_1) and a
        second row on the curves' directions at u: y = p'_fit(u) - p'_slot(u), H = [-G_b,
        0, 1] with G_b = d p'_fit(u) / d pose = (0, 0, +-(1 + p'^2)) (a heading error turns
        the curve; curvature left out, as in :func:`slope_pose_jacobian`), 1 on b_1.
        R: the fit's value and slope at u are c0_fit + b_1 w_f + ... and b_1 + ..., w_f =
        u - xi_ref of the fit: with s² its slope variance, var = (the offset row's R + w_f² s²,
        s²), covariance w_f s² (its c0 and slope errors taken as uncorrelated, as in
        PolyEKF.add_landmark).  None on another variate axis."""
        row = self._offset_row(slot, fit)
        if row is None:
            return None
        y, G, R, u = row
        lm = self.landmarks
        w = u - float(lm.xi_ref[slot])
        p_fit = float(polyder(fit.shape, u - fit.xi_ref))
        p_lm = float(polyder(lm.shape[slot], w))
        G_b = slope_pose_jacobian(fit.axis, p_fit)
        w_fit, s2 = u - fit.xi_ref, max(fit.slope_var, MIN_SLOPE_VAR)
        noise = np.array([[R + w_fit * w_fit * s2, w_fit * s2], [w_fit * s2, s2]])
        return OffsetRows(y=np.array([y, p_fit - p_lm]), H_pose=-np.vstack([G, G_b]),
                          H_c0=np.array([1.0, 0.0]), H_slope=np.array([w, 1.0]), R=noise,
                          G=G, G_b=G_b)

    def _offset_d2(self, slot: int, rows: OffsetRows) -> float:
        """y^T S^-1 y of :meth:`_offset_rows` on landmark ``slot`` (S = H P H^T + R over
        the pose, c0 and slope entries of the rows, as for the statistical association)."""
        both = Rows(rows.y, rows.H_pose, rows.H_c0, np.full(2, slot), rows.R, rows.H_slope,
                    self.ekf.per_landmark)
        return joint_nis(rows.y, innovation_covariance(both, self.ekf.P))

    def _refind_candidate(self, fit: PolyFit) -> int | None:
        """Re-association after a long absence (``refind_gate_chi2 > 0``): the landmark a
        freshly extracted curve is statistically compatible with, searched as far as the
        pose covariance says the curve may be off, when none is within the merge's
        Euclidean reach.

        Candidates: landmarks of the same variate axis whose box is within
        3 sqrt(||P_xy|| + σ_θ² l²) + γ_M of the curve (l: the curve's distance from the
        robot), which share at least ``merge_min_overlap_m`` of domain with it and whose
        direction differs by less than 3 σ_θ + ``refind_max_angle_deg``; the one of least
        y² / S (the offset row of :meth:`_offset_row`, S = H P Hᵀ + R) inside the gate."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        if not lm.count:
            return None
        P = ekf.P
        pts = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, 5)
        lever = float(np.max(np.hypot(*(pts - ekf.pose[:2]).T)))
        var_theta = float(P[2, 2])
        reach = 3.0 * math.sqrt(position_norm(P) + var_theta * lever * lever) \
            + cfg.merge_gamma_m
        box = lm.bounding_boxes(ekf.c0)
        near = np.flatnonzero(
            (lm.axis[: lm.count] == fit.axis)
            & (box[:, 0] <= pts[:, 0].max() + reach) & (box[:, 2] >= pts[:, 0].min() - reach)
            & (box[:, 1] <= pts[:, 1].max() + reach) & (box[:, 3] >= pts[:, 1].min() - reach))
        max_angle = 3.0 * math.sqrt(var_theta) + math.radians(cfg.refind_max_angle_deg)
        best, best_d2 = None, (two_dof_gate(cfg.refind_gate_chi2) if cfg.loop_slope_rows
                               else cfg.refind_gate_chi2)
        for slot in near.tolist():
            lo = max(fit.domain[0], lm.domain[slot, 0])
            hi = min(fit.domain[1], lm.domain[slot, 1])
            if hi - lo < cfg.merge_min_overlap_m:
                continue
            row = self._offset_row(slot, fit)
            if row is None:
                continue
            y, G, R, u = row
            turn = math.atan(float(polyder(fit.shape, u - fit.xi_ref))) - math.atan(
                float(polyder(lm.shape[slot], u - lm.xi_ref[slot])))
            if abs(turn) > max_angle:
                continue
            if cfg.loop_slope_rows:
                rows = self._offset_rows(slot, fit)
                assert rows is not None  # same axis, checked above
                d2 = self._offset_d2(slot, rows)
            else:
                q = self.ekf.index(slot)
                S = float(G @ P[:3, :3] @ G) - 2.0 * float(G @ P[:3, q]) + float(P[q, q]) + R
                d2 = y * y / S
            if d2 < best_d2:
                best, best_d2 = slot, d2
        return best

    def _refind_update(self, slot: int, fit: PolyFit, rep: StepReport,
                       gate_chi2: float) -> PolyFit | None:
        """Loop closure: the new curve ``fit`` (points taken from the current pose) re-finds
        landmark ``slot``.  Its offset from the landmark at the middle u of their common
        domain is a measurement of c0_slot and the pose: v_fit(u) = v_slot(u) + G (x_est - x),
        G = d v_fit(u) / d pose; y = v_fit(u) - v_slot(u), H = [-G, 1].  Returns the fit moved
        with the pose correction (its points were taken from the corrected pose), the fit
        itself when the curves have different variate axes (no offset row), or None when
        the row failed the gate."""
        ekf = self.ekf
        if self.config.loop_slope_rows:
            return self._refind_update_with_slope(slot, fit, rep, gate_chi2)
        row = self._offset_row(slot, fit)
        if row is None:
            return fit
        y, G, R, _ = row
        before = ekf.pose.copy()
        accepted = ekf.update(np.array([y]), -G[None, :], np.ones(1), np.array([slot]), R,
                              gate_chi2=gate_chi2)
        if not accepted[0]:
            return None
        self.sync_slopes()
        rep.updates += 1
        moved = ekf.pose - before
        return replace(fit, c0=fit.c0 + float(G @ moved))

    def _refind_update_with_slope(self, slot: int, fit: PolyFit, rep: StepReport,
                                  gate_chi2: float) -> PolyFit | None:
        """:meth:`_refind_update` with the rows of :meth:`_offset_rows`: both rows pass the
        2-dof gate of ``gate_chi2``'s probability together or neither is applied; the fit
        returned is moved and turned with the pose correction."""
        ekf = self.ekf
        rows = self._offset_rows(slot, fit)
        if rows is None:
            return fit
        if self._offset_d2(slot, rows) > two_dof_gate(gate_chi2):
            return None
        before = ekf.pose.copy()
        ekf.update(rows.y, rows.H_pose, rows.H_c0, np.full(2, slot), rows.R,
                   H_slope=rows.H_slope)
        self.sync_slopes()
        rep.updates += 2
        moved = ekf.pose - before
        shape = fit.shape.copy()
        shape[-1] += float(rows.G_b @ moved)
        return replace(fit, c0=fit.c0 + float(rows.G @ moved), shape=shape)

    def _extend_domain(self, slot: int, fit: PolyFit, rep: StepReport) -> None:
        """``loop_merge_extends``: landmark ``slot``'s domain grows over ``fit``'s (which an
        applied loop-closure update has just used); its curve stays the estimated one,
        re-expressed at the middle of the new domain: with d the shift of xi_ref,
        c0' = p(d) and b_1' = p'(d) are c0 + b_1 d + const and b_1 + const, so x and P take
        the linear map [[1, d], [0, 1]] on (c0, b_1) (c0 alone: a constant shift)."""
        lm, ekf = self.landmarks, self.ekf
        lo = min(float(lm.domain[slot, 0]), fit.domain[0])
        hi = max(float(lm.domain[slot, 1]), fit.domain[1])
        d = 0.5 * (lo + hi) - float(lm.xi_ref[slot])
        q = int(ekf.index(slot))
        shifted = taylor_shift(np.append(lm.shape[slot], ekf.c0[slot]), d)
        ekf.x[q] = shifted[-1]
        if ekf.per_landmark == 2:
            T = np.array([[1.0, d], [0.0, 1.0]])
            P = ekf.P
            P[q: q + 2, :] = T @ P[q: q + 2, :]
            P[:, q: q + 2] = P[:, q: q + 2] @ T.T
            ekf.x[q + 1] = shifted[-2]
        lm.set(slot, int(lm.axis[slot]), 0.5 * (lo + hi), shifted[:-1], (lo, hi))
        lm.revision[slot] += 1
        self._pending_merges.append(int(lm.ids[slot]))  # it may now overlap a neighbour
        rep.merged += 1

    def _value_pose_jacobian(self, axis: int, u: float, v: float, slope: float) -> np.ndarray:
        """d v / d pose of the curve point (u, v) seen from the current pose (rigidly
        attached to it): a pose perturbation e_i moves the point by e_i; v at fixed u then
        changes by e_i[v] - p'(u) e_i[u]."""
        x1, x2, _ = self.ekf.pose
        ref = np.empty(2)
        ref[axis], ref[1 - axis] = u, v
        e = np.array([[1.0, 0.0], [0.0, 1.0], [-(ref[1] - x2), ref[0] - x1]])
        return e[:, 1 - axis] - slope * e[:, axis]

    def _c0_pose_jacobian(self, fit: PolyFit) -> np.ndarray:
        """G_x = dc0/dpose, treating the landmark's points as rigidly attached to the
        current pose (choice: the points come from several past poses that are no longer in
        the state; the current one stands for them all).

        A pose perturbation moves the curve point P_ref = (xi_ref, c0) by e_i; c0 at fixed
        xi_ref then changes by e_i[v] - p'(xi_ref) e_i[u].
        """
        return self._value_pose_jacobian(fit.axis, fit.xi_ref, fit.c0, float(fit.shape[-1]))

    # ------------------------------------------------------------------ merging
    def _overlap_error(self, axis: int, xi_ref: float, shape: np.ndarray, c0: float,
                       domain: tuple[float, float], slot: int) -> float | None:
        """gamma: LMS error of landmark ``slot`` on m + 1 points of the curve in their
        common region, or None when the common region is shorter than the minimum."""
        cfg, lm = self.config, self.landmarks
        dense = sample_curve(axis, xi_ref, np.asarray(shape), c0, domain, 41)
        u2 = dense[:, lm.axis[slot]]
        lo, hi = lm.domain[slot]
        inside = (u2 >= lo) & (u2 <= hi)
        if np.count_nonzero(inside) < 2:
            return None
        u_a = dense[inside, axis]
        if u_a.max() - u_a.min() < cfg.merge_min_overlap_m:
            return None
        probe = sample_curve(axis, xi_ref, np.asarray(shape), c0,
                             (float(u_a.min()), float(u_a.max())), cfg.degree + 1)
        err = self._error_to(slot, probe)
        return float(np.sqrt(np.mean(err**2)))

    def _error_to(self, slot: int, points: np.ndarray) -> np.ndarray:
        lm = self.landmarks
        a = int(lm.axis[slot])
        u, v = points[:, a], points[:, 1 - a]
        w = u - lm.xi_ref[slot]
        res = polyval(lm.shape[slot], self.ekf.c0[slot], w) - v
        return np.abs(res) / np.sqrt(1.0 + polyder(lm.shape[slot], w) ** 2)

    def _merge_candidate(self, fit: PolyFit, exclude: int) -> int | None:
        best, best_gamma = None, self.config.merge_gamma_m
        if self.landmarks.count == 0:
            return None
        # cheap prefilter: only landmarks whose box comes within gamma_M of the new curve's
        pts = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, 5)
        box = self.landmarks.bounding_boxes(self.ekf.c0)
        g = self.config.merge_gamma_m
        near = ((box[:, 0] <= pts[:, 0].max() + g) & (box[:, 2] >= pts[:, 0].min() - g)
                & (box[:, 1] <= pts[:, 1].max() + g) & (box[:, 3] >= pts[:, 1].min() - g))
        pose_var = position_norm(self.ekf.P)
        if self.config.merge_gate_chi2 > 0:
            best_gamma = math.inf
        for slot in np.flatnonzero(near):
            slot = int(slot)
            if slot == exclude:
                continue
            gamma = self._overlap_error(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain,
                                        slot)
            if gamma is None:
                # "p2 included into p" seen from the other side
                gamma = self._overlap_error_of_slot_on(slot, fit)
            if gamma is None:
                continue
            if self.config.merge_gate_chi2 > 0:
                # statistical test: gamma against the spread two estimates of one boundary
                # would show (both c0s, the pose, the cubics' approximation error)
                var = (fit.c0_var + self.ekf.c0_var(slot) + pose_var
                       + 2.0 * self.config.shape_noise_std_m ** 2)
                if gamma * gamma > self.config.merge_gate_chi2 * var:
                    continue
                gamma = gamma / math.sqrt(var)  # rank candidates by the normalised error
            if gamma < best_gamma:
                best, best_gamma = slot, gamma
        if best is None and self.config.merge_gap_m > 0:
            best = self._continuation_candidate(fit, np.flatnonzero(near), exclude)
        return best

    def _continuation_candidate(self, fit: PolyFit, slots: np.ndarray, exclude: int
                                ) -> int | None:
        """A landmark that ``fit`` continues across a short gap (choice, not in the paper).

        The paper merges only overlapping polynomials, so a wall seen in pieces stays in
        pieces.  Here two curves whose nearest endpoints are within ``merge_gap_m`` are
        merged when one polynomial through eps_M points of each stays within
        ``merge_continuation_tol_m`` of both curves.
        """
        cfg, lm = self.config, self.landmarks
        ends_a = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, 2)
        dense_a = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, 21)
        best, best_err = None, cfg.merge_continuation_tol_m
        for slot in slots:
            slot = int(slot)
            if slot == exclude:
                continue
            c0 = self.ekf.c0[slot]
            ends_b = lm.curve_points(slot, c0, 2)
            gap = np.min(np.hypot(*(ends_a[:, None, :] - ends_b[None, :, :]).transpose(2, 0, 1)))
            if gap > cfg.merge_gap_m:
                continue
            dense_b = lm.curve_points(slot, c0, 21)
            pts = np.vstack([dense_a[:: 20 // (cfg.eps_bad - 1) or 1], lm.curve_points(
                slot, c0, cfg.eps_bad)])
            merged = fit_polynomial(pts, np.ones(len(pts)), cfg.degree)
            both = np.vstack([dense_a, dense_b])
            w = both[:, merged.axis] - merged.xi_ref
            err = np.abs(polyval(merged.shape, merged.c0, w) - both[:, 1 - merged.axis]) / \
                np.sqrt(1.0 + polyder(merged.shape, w) ** 2)
            worst = float(err.max())
            if worst < best_err:
                best, best_err = slot, worst
        return best

    def _overlap_error_of_slot_on(self, slot: int, fit: PolyFit) -> float | None:
        """gamma with the roles swapped: points of landmark ``slot`` against ``fit``."""
        lm = self.landmarks
        pts = lm.curve_points(slot, self.ekf.c0[slot], 41)
        u = pts[:, fit.axis]
        inside = (u >= fit.domain[0]) & (u <= fit.domain[1])
        if np.count_nonzero(inside) < 2:
            return None
        ua = pts[inside, lm.axis[slot]]
        if ua.max() - ua.min() < self.config.merge_min_overlap_m:
            return None
        probe = lm.curve_points(slot, self.ekf.c0[slot], 41)[inside]
        idx = np.linspace(0, len(probe) - 1, self.config.degree + 1).round().astype(int)
        probe = probe[idx]
        w = probe[:, fit.axis] - fit.xi_ref
        res = polyval(fit.shape, fit.c0, w) - probe[:, 1 - fit.axis]
        err = np.abs(res) / np.sqrt(1.0 + polyder(fit.shape, w) ** 2)
        return float(np.sqrt(np.mean(err**2)))

    def _merge_into(self, slot: int, fit: PolyFit, weight: float, rep: StepReport) -> None:
        """Replace landmark ``slot`` by one weighted LMS polynomial through eps_M points of
        each curve (paper, Section 3.3)."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        a = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, cfg.eps_bad)
        b = lm.curve_points(slot, ekf.c0[slot], cfg.eps_bad)
        w_b = 1.0 / max(ekf.c0_var(slot), 1e-12)
        pts = np.vstack([a, b])
        w = np.concatenate([np.full(len(a), weight), np.full(len(b), w_b)])
        # c0's row of P describes the landmark on its own variate axis
        axis = int(lm.axis[slot]) if cfg.merge_keeps_axis else None
        merged = fit_polynomial(pts, w, cfg.degree, axis=axis, noise_std_m=cfg.range_noise_std_m)
        self._set_shape(slot, merged)
        rep.merged += 1

    def _coincidence_update(self, keep: int, drop: int, rep: StepReport) -> bool:
        """Loop closure between two landmarks found to be one boundary (a refit made them
        overlap): ``v_drop(u) - v_keep(u) = 0`` at the middle u of their common domain is a
        measurement of the two c0s (variance: both cubics' approximation error,
        2 shape_noise_std_m^2), gated by ``coincidence_gate_chi2``.  Through the two c0s'
        correlations with the pose (an old landmark with the pose that mapped it, a new one
        with the current pose) it corrects the pose, as re-observing an old landmark does
        in EKF SLAM; the paper's merge alone moves only the map."""
        cfg, lm, ekf = self.config, self.landmarks, self.ekf
        if lm.axis[keep] != lm.axis[drop]:
            return False
        lo = max(lm.domain[keep, 0], lm.domain[drop, 0])
        hi = min(lm.domain[keep, 1], lm.domain[drop, 1])
        u = 0.5 * (lo + hi)
        v_keep = float(polyval(lm.shape[keep], ekf.c0[keep], u - lm.xi_ref[keep]))
        v_drop = float(polyval(lm.shape[drop], ekf.c0[drop], u - lm.xi_ref[drop]))
        P = ekf.P
        k, d = self.ekf.index(keep), self.ekf.index(drop)
        PHt = P[:, d] - P[:, k]
        if cfg.loop_slope_rows:  # v(u) moves by (u - xi_ref) per unit of each one's b_1
            w_k, w_d = u - float(lm.xi_ref[keep]), u - float(lm.xi_ref[drop])
            PHt += w_d * P[:, d + 1] - w_k * P[:, k + 1]
            S = (float(PHt[d] - PHt[k] + w_d * PHt[d + 1] - w_k * PHt[k + 1])
                 + 2.0 * cfg.shape_noise_std_m ** 2)
        else:
            S = float(PHt[d] - PHt[k]) + 2.0 * cfg.shape_noise_std_m ** 2
        innovation = v_keep - v_drop
        if innovation * innovation > cfg.coincidence_gate_chi2 * S:
            return False
        gain = PHt / S
        correction = np.outer(gain, PHt)
        cal = ekf.considered
        if cal is not None:  # Schmidt, as in PolyEKF.update
            gain[cal] = 0.0
            correction[cal, cal] = 0.0
        ekf.x[:] += gain * innovation
        ekf.x[2] = math.remainder(float(ekf.x[2]), 2.0 * math.pi)
        P -= correction
        self.sync_slopes()
        rep.updates += 1
        return True

    def _merge_existing(self, slot: int, rep: StepReport) -> None:
        """After ``slot`` changed shape, merge it with an overlapping landmark if any."""
        lm, ekf = self.landmarks, self.ekf
        for _ in range(4):
            fit = self.landmark_fit(slot)
            other = self._merge_candidate(fit, exclude=slot)
            if other is None:
                return
            # keep the better-known landmark's slot, drop the other
            keep, drop = (slot, other) if ekf.c0_var(slot) <= ekf.c0_var(other) \
                else (other, slot)
            if self.config.coincidence_gate_chi2 > 0:
                self._coincidence_update(keep, drop, rep)
            lm.confirmed[keep] |= lm.confirmed[drop]
            lm.support[keep] += lm.support[drop]
            self._merge_into(keep, self.landmark_fit(drop),
                             1.0 / max(ekf.c0_var(drop), 1e-12), rep)
            keep_id, drop_id = int(lm.ids[keep]), int(lm.ids[drop])
            held = self.provenance.pop(drop_id, frozenset())
            if held:
                self.provenance[keep_id] = self.provenance.get(keep_id, frozenset()) | held
            self.received_ids.discard(drop_id)
            moved = ekf.remove_landmark(drop)
            lm.pop(drop, moved)
            slot = drop if moved == keep else keep

    # ------------------------------------------------------------------ external maps
    def insert_line(self, a: np.ndarray, b: np.ndarray, c0_var: float = 1e-4) -> int:
        """Insert the straight boundary ``a``-``b`` (this robot's frame, metres) as a known
        landmark, uncorrelated with the pose (a prior map; benchmarks and tests).
        Returns its slot; raises MapFullError when the store is full."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        d = b - a
        axis = 0 if abs(d[0]) >= abs(d[1]) else 1
        u0, u1 = sorted((float(a[axis]), float(b[axis])))
        slope = d[1 - axis] / d[axis]
        xi_ref = 0.5 * (u0 + u1)
        slot = self.ekf.add_landmark(a[1 - axis] + slope * (xi_ref - a[axis]), np.zeros(3),
                                     c0_var, slope, None, c0_var)
        shape = np.zeros(self.config.degree)
        shape[-1] = slope
        self.landmarks.append(axis, xi_ref, shape, (u0, u1), self.step_count, confirmed=True)
        return slot

    # ------------------------------------------------------------------ read-out
    def landmark_fit(self, slot: int) -> PolyFit:
        lm = self.landmarks
        return PolyFit(axis=int(lm.axis[slot]), xi_ref=float(lm.xi_ref[slot]),
                       shape=lm.shape[slot].copy(), c0=float(self.ekf.c0[slot]),
                       domain=(float(lm.domain[slot, 0]), float(lm.domain[slot, 1])),
                       c0_var=self.ekf.c0_var(slot), rms_m=0.0)

    def export_map(self) -> list[dict]:
        """The map as documented in docs/map-export.md (robot's own start frame)."""
        out = []
        for slot in range(self.landmarks.count):
            fit = self.landmark_fit(slot)
            out.append({
                "id": int(self.landmarks.ids[slot]),
                "axis": "x1" if fit.axis == 0 else "x2",
                "xi_ref": fit.xi_ref,
                "coefficients": [float(c) for c in fit.coefficients()],
                "domain": list(fit.domain),
                "c0_variance": fit.c0_var,
                "revision": int(self.landmarks.revision[slot]),
                "confirmed": bool(self.landmarks.confirmed[slot]),
            })
        return out
