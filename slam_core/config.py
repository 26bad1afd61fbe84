"""One typed configuration for the polynomial SLAM filter, with the paper's defaults.

Every field can be overridden from a TOML table (``[slam]`` in a robot or experiment
config); :func:`config_from_mapping` validates types and ranges and raises
:class:`~slam_core.errors.ConfigError` naming the file, the key and the problem.

Paper values (seed paper, Section 4): m = 3, rho in [0.08, 0.24] m, sigma in [0.10, 0.30] m,
eps_M = 5, eps_Z = 10, K = 150, R = 0.35 m, gamma_M = 0.35 m, range noise 0.02 m, heading
process noise 0.01 deg, P0 = diag(0.05^2, 0.05^2, ?).  Values the paper lost or never gave
are marked "choice" and documented in docs/algorithm-choices.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from slam_core import khepera3
from slam_core.errors import ConfigError

ASSOCIATIONS = ("euclidean", "mahalanobis", "jcbb")
SCAN_ALIGNMENTS = ("off", "map")
SHORTER_READINGS = ("extract", "drop")
BEAM_WINDOWS = ("rho", "sigma")
MAP_FULL_POLICIES = ("drop", "retire")


@dataclass(frozen=True)
class SlamConfig:
    # --- map storage
    max_landmarks: int = 128
    """L_max: landmark slots preallocated in the state and covariance."""
    map_full: str = "drop"
    """choice (issue 14): a polynomial extracted while every slot is taken is ``drop``ped
    (lost and counted in map_full, as in the paper's fixed state), or ``retire``: the
    shortest landmark no range has supported for ``retire_after_steps`` steps is
    marginalised out of the state and the new one takes its slot (none idle: dropped)."""
    retire_after_steps: int = 50
    degree: int = 3
    """m: polynomial degree."""

    # --- extraction / association (paper)
    rho_min_m: float = 0.08
    rho_max_m: float = 0.24
    sigma_min_m: float = 0.10
    sigma_max_m: float = 0.30
    eps_bad: int = 5
    """eps_M: |Q_bad| above which a landmark is refitted; also |R| (points resampled)."""
    eps_cluster: int = 10
    """eps_Z: cluster size above which a new landmark is fitted."""
    divergence_k: float = 150.0
    """K: thresholds grow until ||P_pose|| = K ||P0||; beyond, the filter is divergent."""
    cluster_radius_m: float = 0.35
    """R: neighbour radius for clustering unmapped points."""
    merge_gamma_m: float = 0.35
    """gamma_M: overlap LMS error below which two polynomials are merged."""
    merge_gate_chi2: float = 0.0
    """choice: 0 = the paper's fixed gamma_M; > 0: two overlapping polynomials are merged
    when gamma^2 <= this x (var c0_a + var c0_b + ||P_pose|| + 2 shape_noise^2), a chi^2
    test (1 dof) of "one boundary" (gamma_M then only bounds the search)."""

    # --- extraction / association (choices)
    merge_min_overlap_m: float = 0.05
    """choice: shortest common region (on the variate axis) that counts as an overlap."""
    merge_gap_m: float = 0.0
    """choice: curves whose nearest endpoints are this close may merge as a continuation;
    0 (default) disables it, as in the paper, which merges only overlapping curves.
    Measured with 0.3 (docs/algorithm-choices.md): half the landmarks, mixed accuracy."""
    merge_continuation_tol_m: float = 0.03
    """choice: a continuation merge must stay this close to both curves."""
    max_fit_rms_m: float = 0.06
    """choice: a new landmark whose fit residual RMS exceeds this is not created."""
    max_clusters: int = 32
    """choice: cluster slots; the stalest cluster is dropped when all are in use."""
    cluster_max_age_steps: int = 40
    """choice: a cluster that got no point for this many steps is dropped."""

    # --- statistical association and iterated update (issue 14)
    association: str = "euclidean"
    """choice: how a beam is paired with a landmark.  ``euclidean`` (the paper): the point's
    approximation error against rho; ``mahalanobis``: among the landmarks within sigma, the
    one of least y^2/S (gated by gate_chi2); ``jcbb``: the same candidates, the set of
    pairings chosen by joint compatibility branch and bound (Neira & Tardos 2001)."""
    update_iterations: int = 1
    """choice: iterated EKF with re-association at each iterate (1 = the plain EKF); only
    with a statistical association.  Doubles as scan-to-map alignment of the beams."""
    candidates_per_beam: int = 3
    """choice: nearest landmarks (by approximation error, within sigma) tried per beam."""
    jcbb_max_nodes: int = 200
    """choice: node budget of the JCBB search (best hypothesis so far when exhausted)."""
    slope_uncertainty_scale: float = 0.0
    """choice: 0 = the paper's exact shapes; s > 0 folds s^2 x each landmark's slope variance
    (its fit's, plus the heading variance of the pose it was made from) into R per row:
    R_i += s^2 var(b_1) (w / g)^2, w the hit's offset from xi_ref."""
    slope_uncertainty_correlated: bool = False
    """choice (issue 14): False = the slope term above on the diagonal of R only; True = as
    the rank-one covariance of the rows on one landmark, R_ij += s^2 var(b_1) J_i J_j with
    J_i = w_i / g_i (one slope error tilts every row on that landmark the same way)."""
    slope_states: bool = False
    """choice (issue 14): False = the paper's state, one c0 per landmark, its shape fixed at
    the fit; True = each landmark's slope b_1 at xi_ref is a state too, made from the pose
    it was extracted at (correlated with its heading: a heading error rotates the curve) and
    updated by every range on it (dh/db_1 = dh/dc0 (u - xi_ref)).  A fixed slope inherits
    the heading error of the pose it was fitted from and then tells the filter that heading
    as if it were known.  Every association: the paper's, the beam-aware one and the
    statistical one (its candidate rows, gating and iterated update carry the slope
    entries; the loop-closure, re-finding and coincidence rows stay c0-only unless
    loop_slope_rows)."""
    shape_correlation_length_m: float = 0.0
    """choice (issue 14): 0 = every range row's shape_noise_std_m is independent (the
    paper's diagonal R); > 0: rows of one step on the same landmark share it, correlated by
    exp(-|u_i - u_j| / this) along the variate axis (the cubic's misfit of the true boundary
    is smooth along it, so k beams on one wall are not k independent looks).  R becomes a
    full k x k matrix; its diagonal is unchanged."""

    loop_closure_gate_chi2: float = 0.0
    """choice: 0 = the paper (a freshly extracted polynomial that overlaps a landmark is
    merged into it by a refit, which moves the map and never the robot); > 0: before the
    merge, the new curve's offset from the landmark is an EKF measurement of the landmark
    and the pose (gated by this chi^2, 1 dof), so re-finding an old wall corrects the pose."""

    refind_gate_chi2: float = 0.0
    """choice (issue 14): 0 = off; > 0: a freshly extracted polynomial that no landmark is
    within the merge's reach of is tested against the landmarks as far off as the pose
    covariance allows (its offset from each, y^2 / (H P H^T + R) below this chi^2, 1 dof);
    the most compatible is re-found: the offset updates the pose and that landmark, then the
    curve merges into it (re-association after a long absence, loop closure)."""
    coincidence_gate_chi2: float = 0.0
    """choice (issue 14): 0 = the paper (two landmarks a refit made overlap merge, the map
    moves, the robot does not); > 0: their offset is first an EKF measurement of both c0s
    (gated by this chi^2, 1 dof), which corrects the pose through their correlations."""
    merge_keeps_axis: bool = False
    """choice (issue 14): False = the paper (a merged polynomial takes the variate axis of
    the points' principal direction); True = it keeps the kept landmark's axis, so that c0
    stays the quantity its row of P describes (a flipped axis turns c0 from a y value into
    an x value while its variance and correlations stay those of the y value)."""
    merge_requires_compatibility: bool = False
    """choice (issue 14): with loop_closure_gate_chi2 (or refind_gate_chi2) > 0, False = a
    new curve whose offset from the landmark it overlaps fails the gate is still merged into
    it (the paper's Euclidean test decides); True = it is dropped: statistically not that
    boundary, and too close to it to be a new one."""
    refind_max_angle_deg: float = 5.0
    """refind: the curves' directions may differ by 3 sigma_theta plus this."""
    loop_merge_extends: bool = False
    """choice (issue 14): False = the paper (a new curve that re-found a landmark is merged
    into it by a weighted LMS refit through points of both, whose shape then moves by what
    the filter did not estimate: the map bends towards the new curve's pose); True = after
    an applied loop-closure or re-finding update the landmark keeps its estimated curve and
    only its domain grows over the new one (the curve re-expressed at the new domain's
    middle: an exact linear change of its c0 and slope entries of x and P)."""
    loop_slope_rows: bool = False
    """choice (issue 14, needs slope_states): False = the loop-closure and re-finding offset
    rows are c0-only (the landmark's slope state left out of them); True = the offset row
    takes its slope entry dv/db_1 = u - xi_ref and a second row compares the directions of
    the two curves at u (y = p'_fit(u) - p'_lm(u), d/d theta = -(+-(1 + p'^2)), 1 on the
    landmark's b_1, R = the fit's slope variance), tested jointly (2 dof, at the
    probability of the 1-dof gate); the coincidence row takes both slopes' entries too."""

    scan_alignment: str = "off"
    """choice (issue 14): ``off`` (the paper); ``map``: before the update, the step's beams
    are aligned against the polynomials (slam_core/scan_align.py, robust point-to-curve
    Gauss-Newton, map held fixed); the aligned pose is the first linearisation and
    association point of the (iterated) update, and when the prediction is inconsistent
    with it (chi^2 test below) the pose covariance is inflated along the discrepancy.
    The beams enter the filter once, in the update.  Needs a statistical association."""
    align_window_m: float = 0.6
    """choice: correspondence window of the alignment's first iterate (halved per iterate
    down to sigma_min_m)."""
    align_max_iterations: int = 8
    """choice: iterate budget of the alignment."""
    align_min_pairs: int = 6
    """choice: the alignment is refused with fewer beam-landmark pairs than this (3 is the
    least that can fix a pose; five ultrasound beams rarely give more than 4)."""
    align_gate_chi2: float = 0.0
    """choice: > 0: the prediction is inconsistent with the alignment when
    d^T (P_pose + C_align)^-1 d exceeds this (11.34: 99 % of chi^2 with 3 dof) and its pose
    covariance is then inflated by d d^T; 0 (default) = no test (measured on the CARMEN
    logs: the inflation let few, wrong pairings pull the heading; docs/algorithm-choices.md)."""

    # --- landmark lifecycle (slam_core/lifecycle.py; choices, measured in
    #     docs/algorithm-choices.md)
    confirm_min_support: int = 5
    """a landmark is confirmed once range updates on it were applied in this many steps."""
    free_space_margin_m: float = 0.10
    """a ray crossing a provisional landmark this much before its reading ended counts
    against the landmark (free-space evidence)."""
    remove_contradicted: bool = False
    """remove a provisional landmark with more free-space contradictions than support (off:
    measured neutral on paper-ideal, a small gain on the honest arena, and it empties the map
    of a robot whose landmarks rarely explain later readings; docs/algorithm-choices.md)."""
    reject_behind_confirmed: bool = True
    """a reading whose axis ray crosses a confirmed landmark (by more than
    free_space_margin_m) before it ends is not a new boundary point, and a landmark
    extracted where it could only be seen through a confirmed one is removed: walls are
    opaque, so they were multipath echoes (docs/algorithm-choices.md)."""
    provisional_max_age_steps: int = 0
    """remove a landmark still provisional this many steps after its creation; 0 keeps it."""
    verify_received: bool = False
    """a teammate's landmark that our own readings have not yet supported is checked against
    our free space like a provisional one, and removed with more contradictions than
    support (docs/algorithm-choices.md)."""
    exchange_confirmed_only: bool = True
    """a rendezvous sends only confirmed landmarks."""
    nis_window_steps: int = 100
    """window of the NIS consistency monitor (slam_core/consistency.py)."""

    # --- measurement model
    range_noise_std_m: float = 0.02
    shape_noise_std_m: float = 0.04
    """choice: std of the cubic's approximation error of the true boundary, added to the
    range noise in R (a cubic only approximates corners, arcs and bumps)."""
    gate_chi2: float = 9.0
    """choice: innovation gate nu^2 / S (1 dof); 9.0 ~ 3 sigma."""
    min_incidence_sin: float = 0.2
    """choice: skip rays meeting the curve at less than asin(0.2) ~ 11.5 deg (grazing)."""
    min_range_m: float = khepera3.US_MIN_RANGE_M
    max_range_m: float = khepera3.US_MAX_RANGE_M
    sensor_poses: tuple[tuple[float, float, float], ...] = khepera3.ULTRASOUND_POSES
    """(x_m, y_m, heading_rad) of each range sensor in the body frame."""
    beam_half_angle_rad: tuple[float, ...] = (khepera3.US_BEAM_HALF_ANGLE_RAD,)
    """per sensor (one value: every sensor): half-angle of its beam (TOML
    ``beam_half_angle_deg``, a list or one number).  > 0: the beam-aware model
    (slam_core/beam_model.py) predicts the first echo inside the cone; 0: the paper's thin
    ray along the axis.  Simulation: the world's sensor unless set otherwise."""
    specular_limit_rad: tuple[float, ...] = (khepera3.US_SPECULAR_LIMIT_RAD,)
    """per sensor (one value: every sensor): largest incidence at which a smooth surface
    still echoes back (TOML ``specular_limit_deg``); beam model only."""
    corner_ends: bool = True
    """beam model: a landmark's end point inside the beam answers at any incidence (a
    landmark most often ends where it meets another wall: a corner reflector)."""
    echo_placement_iterations: int = 0
    """beam model: before a cluster becomes a landmark, its readings are re-placed at their
    range along the direction of the fitted curve's first echo instead of the axis, and
    refitted, this many times (slam_core/echo_placement.py); 0: on the axis (the paper)."""
    point_reflector_extent_m: float = 0.10
    """with echo placement: a cluster whose re-placed readings span less than this is one
    point's echoes (a corner or an edge heard while driving past), not a wall: dropped."""
    beam_window: str = "rho"
    """beam model: a reading within ``rho`` (or ``sigma``) of the first echo predicted from
    the map is that landmark's (an update row, then gated by ``beam_gate_chi2``)."""
    beam_gate_chi2: float = 9.0
    """beam model: update gate y^2 / S (1 dof) on the rows the association kept; a row
    outside it is neither an update nor a new landmark's point."""
    shorter_readings: str = "extract"
    """beam model: a reading shorter than the first echo predicted from the map (by more than
    the window: something in between) goes to landmark extraction (``extract``: how the map
    grows) or is dropped (``drop``).  A longer one (the predicted surface did not answer:
    specular loss, multipath) is always rejected."""
    later_echoes: bool = False
    """beam model: a reading shorter than the predicted first echo whose sensor also heard a
    later echo (the 2nd or 3rd, ``PolySlam.step``'s ``later_echoes_m``) within the window of
    that prediction gives the landmark's update row from that echo: the nearer surface in
    the beam answered first, the mapped one after it.  The first echo still goes to
    extraction (``shorter_readings``)."""

    # --- motion model
    wheelbase_m: float = khepera3.WHEELBASE_M
    metres_per_count: float = khepera3.METRES_PER_COUNT
    wheel_slip_std: float = 0.005
    """choice: relative std of each wheel's travel per step."""
    position_noise_std_m: float = 0.001
    """choice (lost in the paper's text): additive position noise std per step."""
    heading_noise_std_rad: float = math.radians(0.01)
    """paper: 0.01 deg heading process noise per step."""
    odometry_calibration: bool = False
    """choice: estimate the robot's systematic odometry errors in the state: the relative
    difference of its wheel diameters, the relative error of its wheelbase and of both
    wheels' diameter (slam_core/ekf.py).  The paper's model has only per-step noise,
    under which the error of a constant wheel mismatch (growing with the distance driven)
    looks impossible."""
    calibration_consider: bool = False
    """choice (with ``odometry_calibration``): treat the calibration as Schmidt *consider*
    parameters: their uncertainty is carried into the pose covariance through the motion
    model and their correlations are kept, but no range ever updates their estimate (it stays
    at 0, the nominal wheels) or shrinks their variance.  The pose estimate is then the
    uncalibrated one, its covariance honest about the constant wheel errors; a measurement
    model's bias cannot be learnt as a wheel error (slam_core/ekf.py)."""
    wheel_ratio_prior_std: float = 0.002
    """prior std of the relative wheel diameter difference (right minus left)."""
    wheelbase_prior_std: float = 0.01
    """prior std of the relative wheelbase error."""
    wheel_scale_prior_std: float = 0.005
    """prior std of the relative error of both wheels' diameter (the travel's scale)."""

    # --- initial covariance
    threshold_p0_std: tuple[float, float, float] = (0.05, 0.05, math.radians(1.0))
    """sqrt(diag(P0)) of the adaptive-threshold formula: paper 0.05 m, 0.05 m; heading
    lost in the text (choice: 1 deg)."""
    initial_pose_std: tuple[float, float, float] = (0.001, 0.001, math.radians(0.1))
    """choice: sqrt(diag) of the filter's initial covariance.  R_j,0 *is* the start pose,
    so the true initial error in the robot's own frame is zero; the paper's P0 lets the
    pose float against a map anchored nowhere (measured: worse NEES and nu, see README)."""

    def __post_init__(self) -> None:
        validate(self)

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_poses)

    def sensor_beams(self) -> tuple[tuple[float, float], ...]:
        """(half-angle, specular limit) in radians of each sensor."""
        n = self.n_sensors
        half = self.beam_half_angle_rad * (n if len(self.beam_half_angle_rad) == 1 else 1)
        spec = self.specular_limit_rad * (n if len(self.specular_limit_rad) == 1 else 1)
        return tuple(zip(half, spec, strict=True))


def _check(cond: bool, key: str, problem: str, source: str = "") -> None:
    if not cond:
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}{key}: {problem}")


def validate(cfg: SlamConfig, source: str = "") -> None:
    """Range checks; raises ConfigError on the first problem."""
    _check(cfg.association in ASSOCIATIONS, "association",
           f"expected one of {', '.join(ASSOCIATIONS)}, got {cfg.association!r}", source)
    _check(cfg.scan_alignment in SCAN_ALIGNMENTS, "scan_alignment",
           f"expected one of {', '.join(SCAN_ALIGNMENTS)}, got {cfg.scan_alignment!r}", source)
    _check(cfg.scan_alignment == "off" or cfg.association != "euclidean", "scan_alignment",
           "needs a statistical association (mahalanobis or jcbb)", source)
    for name in ("max_landmarks", "degree", "eps_bad", "eps_cluster", "max_clusters",
                 "cluster_max_age_steps", "update_iterations", "candidates_per_beam",
                 "jcbb_max_nodes", "confirm_min_support", "nis_window_steps",
                 "align_max_iterations", "align_min_pairs", "retire_after_steps"):
        val = getattr(cfg, name)
        _check(isinstance(val, int) and not isinstance(val, bool) and val >= 1, name,
               f"expected a positive integer, got {val!r}", source)
    for name in ("provisional_max_age_steps", "echo_placement_iterations"):
        val = getattr(cfg, name)
        _check(isinstance(val, int) and not isinstance(val, bool) and val >= 0,
               name, f"expected an integer >= 0, got {val!r}", source)
    for name, allowed in (("shorter_readings", SHORTER_READINGS),
                          ("beam_window", BEAM_WINDOWS), ("map_full", MAP_FULL_POLICIES)):
        val = getattr(cfg, name)
        _check(val in allowed, name, f"expected one of {', '.join(allowed)}, got {val!r}",
               source)
    for name in ("remove_contradicted", "verify_received", "exchange_confirmed_only",
                 "corner_ends", "odometry_calibration", "calibration_consider",
                 "reject_behind_confirmed", "slope_uncertainty_correlated",
                 "merge_keeps_axis", "merge_requires_compatibility", "slope_states",
                 "loop_slope_rows", "loop_merge_extends"):
        _check(isinstance(getattr(cfg, name), bool), name,
               f"expected true or false, got {getattr(cfg, name)!r}", source)
    _check(not cfg.calibration_consider or cfg.odometry_calibration, "calibration_consider",
           "needs odometry_calibration = true (the states it considers)", source)
    _check(not cfg.loop_slope_rows or cfg.slope_states, "loop_slope_rows",
           "needs slope_states = true (the slope states its rows are on)", source)
    _check(1 <= cfg.degree <= 5, "degree", f"must be 1..5, got {cfg.degree}", source)
    _check(cfg.eps_cluster > cfg.degree, "eps_cluster", "must exceed the polynomial degree",
           source)
    for name in ("rho_min_m", "rho_max_m", "sigma_min_m", "sigma_max_m", "divergence_k",
                 "cluster_radius_m", "merge_gamma_m", "range_noise_std_m", "gate_chi2",
                 "wheelbase_m", "metres_per_count", "max_range_m", "max_fit_rms_m",
                 "merge_continuation_tol_m", "free_space_margin_m", "align_window_m",
                 "beam_gate_chi2"):
        val = getattr(cfg, name)
        _check(isinstance(val, int | float) and math.isfinite(val) and val > 0, name,
               f"expected a finite number > 0, got {val!r}", source)
    for name in ("merge_min_overlap_m", "merge_gap_m", "wheel_slip_std", "shape_noise_std_m",
                 "slope_uncertainty_scale", "loop_closure_gate_chi2", "align_gate_chi2",
                 "shape_correlation_length_m",
                 "refind_gate_chi2", "refind_max_angle_deg", "coincidence_gate_chi2",
                 "merge_gate_chi2", "point_reflector_extent_m", "wheel_ratio_prior_std",
                 "wheelbase_prior_std",
                 "wheel_scale_prior_std",
                 "position_noise_std_m", "heading_noise_std_rad", "min_range_m",
                 "min_incidence_sin"):
        val = getattr(cfg, name)
        _check(isinstance(val, int | float) and math.isfinite(val) and val >= 0, name,
               f"expected a finite number >= 0, got {val!r}", source)
    _check(cfg.rho_min_m <= cfg.rho_max_m, "rho_max_m", "must be >= rho_min_m", source)
    _check(cfg.sigma_min_m <= cfg.sigma_max_m, "sigma_max_m", "must be >= sigma_min_m", source)
    _check(cfg.rho_min_m < cfg.sigma_min_m, "sigma_min_m", "must exceed rho_min_m", source)
    _check(cfg.rho_max_m < cfg.sigma_max_m, "sigma_max_m", "must exceed rho_max_m", source)
    _check(cfg.min_range_m < cfg.max_range_m, "max_range_m", "must exceed min_range_m", source)
    _check(cfg.min_incidence_sin < 1.0, "min_incidence_sin", "must be < 1", source)
    for name in ("initial_pose_std", "threshold_p0_std"):
        val = getattr(cfg, name)
        _check(len(val) == 3 and all(math.isfinite(v) and v > 0 for v in val), name,
               "expected 3 finite numbers > 0", source)
    _check(len(cfg.sensor_poses) >= 1 and all(
        len(p) == 3 and all(math.isfinite(v) for v in p) for p in cfg.sensor_poses),
        "sensor_poses", "expected a list of [x_m, y_m, heading] rows", source)
    for name, top in (("beam_half_angle_rad", math.pi / 2), ("specular_limit_rad", math.pi / 2)):
        val = getattr(cfg, name)
        _check(isinstance(val, tuple) and len(val) in (1, cfg.n_sensors) and all(
            isinstance(v, int | float) and not isinstance(v, bool) and 0 <= v < top
            for v in val), name.replace("_rad", "_deg"),
            f"expected one angle in [0, 90) deg, or one per sensor ({cfg.n_sensors})", source)


#: TOML keys that are given in degrees for readability, mapped to the field they set.
_DEGREE_KEYS = {
    "heading_noise_std_deg": "heading_noise_std_rad",
}
#: per-sensor angles given in degrees: a list (one per sensor) or one number for all
_SENSOR_DEGREE_KEYS = {
    "beam_half_angle_deg": "beam_half_angle_rad",
    "specular_limit_deg": "specular_limit_rad",
}


def config_from_mapping(table: dict[str, Any], source: str = "<config>",
                        base: SlamConfig | None = None) -> SlamConfig:
    """Build a SlamConfig from a TOML table; unknown keys and bad values are errors.

    ``initial_pose_std`` is ``[x_m, y_m, heading_deg]``; ``sensor_poses`` rows are
    ``[x_m, y_m, heading_deg]``; ``heading_noise_std_deg`` is in degrees.
    """
    base = base or SlamConfig()
    known = {f.name: f for f in fields(SlamConfig)}
    changes: dict[str, Any] = {}
    for key, val in table.items():
        prefix = f"{source}: slam.{key}"
        if key in _DEGREE_KEYS:
            if isinstance(val, bool) or not isinstance(val, int | float):
                raise ConfigError(f"{prefix}: expected a number, got {val!r}")
            changes[_DEGREE_KEYS[key]] = math.radians(val)
            continue
        if key in _SENSOR_DEGREE_KEYS:
            items = val if isinstance(val, list) else [val]
            if not items or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                    for v in items):
                raise ConfigError(f"{prefix}: expected a number or a list of numbers (deg)")
            changes[_SENSOR_DEGREE_KEYS[key]] = tuple(math.radians(v) for v in items)
            continue
        hidden = set(_DEGREE_KEYS.values()) | set(_SENSOR_DEGREE_KEYS.values())
        if key not in known or key in hidden:
            allowed = sorted((set(known) - hidden) | set(_DEGREE_KEYS) | set(_SENSOR_DEGREE_KEYS))
            raise ConfigError(f"{prefix}: unknown key (known: {', '.join(allowed)})")
        default = getattr(base, key)
        if key in ("initial_pose_std", "threshold_p0_std"):
            if not (isinstance(val, list) and len(val) == 3
                    and all(isinstance(v, int | float) and not isinstance(v, bool) for v in val)):
                raise ConfigError(f"{prefix}: expected [x_m, y_m, heading_deg]")
            changes[key] = (float(val[0]), float(val[1]), math.radians(val[2]))
        elif key == "sensor_poses":
            if not (isinstance(val, list) and val and all(
                    isinstance(r, list) and len(r) == 3
                    and all(isinstance(v, int | float) and not isinstance(v, bool) for v in r)
                    for r in val)):
                raise ConfigError(f"{prefix}: expected a list of [x_m, y_m, heading_deg] rows")
            changes[key] = tuple((float(r[0]), float(r[1]), math.radians(r[2])) for r in val)
        elif isinstance(default, str):
            if not isinstance(val, str):
                raise ConfigError(f"{prefix}: expected a string, got {val!r}")
            changes[key] = val
        elif isinstance(default, bool):
            if not isinstance(val, bool):
                raise ConfigError(f"{prefix}: expected true or false, got {val!r}")
            changes[key] = val
        elif isinstance(val, bool):
            raise ConfigError(f"{prefix}: unexpected boolean {val!r}")
        elif isinstance(default, int):
            if not isinstance(val, int):
                raise ConfigError(f"{prefix}: expected an integer, got {val!r}")
            changes[key] = val
        elif isinstance(default, float):
            if not isinstance(val, int | float):
                raise ConfigError(f"{prefix}: expected a number, got {val!r}")
            changes[key] = float(val)
        else:  # pragma: no cover - every field type is handled above
            raise ConfigError(f"{prefix}: unsupported key")
    try:
        cfg = replace(base, **changes)
    except ConfigError as err:
        raise ConfigError(f"{source}: slam.{err}") from None
    return cfg


def read_slam_table(path: str | Path, fixed: dict[str, str] | None = None) -> dict[str, Any]:
    """The raw ``[slam]`` table of a TOML file ({} when absent); ConfigError otherwise.
    ``fixed``: keys the caller sets itself, each with where from (a ConfigError names it)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise ConfigError(f"{path}: cannot read: {err.strerror or err}") from err
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a TOML text file (not UTF-8)") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from err
    extra = sorted(set(doc) - {"slam"})
    if extra:  # a misspelled [slma] must not run with the defaults
        raise ConfigError(f"{path}: {extra[0]}: unknown table or key (a SLAM configuration "
                          "file holds only a [slam] table)")
    table = doc.get("slam", {})
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: slam: expected a table")
    for key, where in (fixed or {}).items():
        if key in table:
            raise ConfigError(f"{path}: slam.{key}: not settable here: {where}")
    return table


def load_config(path: str | Path, fixed: dict[str, str] | None = None) -> SlamConfig:
    """Read the ``[slam]`` table of a TOML file (a missing table means all defaults);
    ``fixed`` as in :func:`read_slam_table`."""
    return config_from_mapping(read_slam_table(path, fixed), source=str(path))


__all__ = ["SlamConfig", "config_from_mapping", "load_config", "read_slam_table", "validate"]
