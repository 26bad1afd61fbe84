"""Replay a recorded CARMEN laser log through the polynomial SLAM, scored against the log's
corrected poses (issue 7).

What the filter gets, per scan k (it never sees a true pose):

* **Ranges**: a few beams of the scan (default the five Khepera III ultrasound directions
  −90, −45, 0, 45, 90°), as sensors at the laser origin; a beam beyond ``max_range_m`` or at
  the laser's maximum is "no return"; optional extra Gaussian range noise.
* **Odometry** (:class:`OdometryModel`): the true laser-pose increment between scans k−1 and
  k, split into rotate – translate – rotate motion primitives (the odometry motion model of
  Thrun et al., *Probabilistic Robotics* §5.4), each turned into the wheel travels of a
  differential drive of wheelbase ``b`` and corrupted by the filter's own wheel-slip model.
  The filter takes one ``PolySlam.step`` per primitive: the two first without ranges, the
  last with the scan.

Scores (per robot, in the frame of its first pose): ATE RMSE against the corrected poses,
time-averaged pose NEES µ, map error ν (points every 0.01 m along each polynomial, distance
to the nearest point of the *dataset cloud* — every return of every scan at its corrected
pose —, mean per polynomial, then over polynomials), per-scan compute time, landmarks and
map-full events.

``robots = K > 1`` cuts the log into K consecutive pieces replayed at the same time as K
robots, each in its own unknown frame.  Two robots detect each other when their true
positions are within the detector's range and the segment between them passes no cloud
point closer than ``los_clearance_m``; a new contact opens a rendezvous (Hello, MapDelta,
Ack through the wire codec), exactly the team exchange of ``slam_core.team``; as in
``polyslam simulate``, one exchange per contact (the pair must lose sight of each other
before the next).

Entry points: :func:`replay` (API) and :func:`run_carmen` (``polyslam replay carmen FILE``,
whose options are in :mod:`firmware_bridge.commands.replay`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from firmware_bridge.cli_args import format_count
from firmware_bridge.simulation import RobotRun
from mock_hw.carmen import CarmenLog, LaserScan, read_carmen
from mock_hw.detector import DetectorModel
from slam_core import metrics
from slam_core.config import SlamConfig, config_from_mapping, read_slam_table
from slam_core.errors import InputFileError
from slam_core.geometry import compose, drive, inverse, transform_points, wrap_angle
from slam_core.laser_odometry import LaserOdometry, LaserOdometrySettings
from slam_core.slam import PolySlam
from slam_core.team import wire
from slam_core.team.exchange import PeerLedger, integrate_map_delta, map_delta_entries, mark_sent
from slam_core.team.transform import detection_between, frame_transform

#: The Khepera III ultrasound directions (deg), the default beams.
KHEPERA_BEAMS_DEG = (-90.0, -45.0, 0.0, 45.0, 90.0)
#: Estimator options of a replay (issue 14, docs/algorithm-choices.md): on the six logs,
#: 3 seeds, 37 beams, they lowered µ on every log (3-25x), ATE on four and ν on five; the
#: scan-to-map alignment (s2) then lowered ATE on five of six.  Walls are not opaque here
#: (``reject_behind_confirmed``, on by default for the sonar's multipath echoes): a laser
#: has no such echoes, and with it on the 37-beam replay was less accurate on most logs and
#: took 1.3-3x the CPU per scan (session 5, docs/algorithm-choices.md).
REPLAY_ESTIMATOR = {"association": "mahalanobis", "update_iterations": 3,
                    "slope_uncertainty_scale": 3.0, "loop_closure_gate_chi2": 9.0,
                    "scan_alignment": "map", "reject_behind_confirmed": False}
#: Laser range noise (m) the filter assumes before any extra noise (SICK LMS, ~1 cm, plus
#: the residual error of the corrected poses).
LASER_NOISE_STD_M = 0.02


# ---------------------------------------------------------------------------- odometry
@dataclass(frozen=True)
class OdometryModel:
    """Odometry made from a true pose increment: rotate – translate – rotate, each primitive
    driven by a differential drive whose two wheel travels carry independent relative noise.

    A primitive of wheel travels ``(Δl, Δr)`` is measured as ``(Δl (1 + ε_l), Δr (1 + ε_r))``
    with ``ε ~ N(0, wheel_slip_std²)`` — exactly the filter's wheel model
    (``SlamConfig.wheel_slip_std``), so the filter is configured with the same two numbers.
    In pose terms (``s`` = slip, ``b`` = wheelbase), per primitive:

    * rotation in place by δθ:   σ_θ = s |δθ| / √2 (and a drift of s (b/2) |δθ| / √2);
    * straight translation δ:    σ_along = s δ / √2 and σ_θ = √2 s δ / b  (heading drift).

    Noise is proportional to translation and rotation and zero when the robot stands still.
    Defaults: s = 0.5 % (the figure the project's simulator uses for the Khepera's wheels),
    b = 0.5 m (the size of the wheeled platforms the Radish logs were recorded with; a
    Khepera's 8.8 cm would turn every metre of travel into 4.6° of heading noise): per
    metre driven 0.35 cm along the path and 0.81° of heading; per 90° turned 0.32°.
    """

    wheel_slip_std: float = 0.005
    """Relative std of each wheel's travel per motion primitive."""
    wheelbase_m: float = 0.5
    """Distance between the (virtual) wheels, metres."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wheel_slip_std) and self.wheel_slip_std >= 0):
            raise ValueError(f"wheel_slip_std must be >= 0, got {self.wheel_slip_std}")
        if not (math.isfinite(self.wheelbase_m) and self.wheelbase_m > 0):
            raise ValueError(f"wheelbase_m must be > 0, got {self.wheelbase_m}")

    def primitives(self, increment: np.ndarray) -> np.ndarray:
        """Noise-free wheel travels (3, 2) ``[Δl, Δr]`` (m) of rotate, translate, rotate.

        ``increment`` (3,) is the pose change ``[dx, dy, dθ]`` in the start pose's body
        frame.  A backward move is driven backwards (the first turn stays within ±90°).
        """
        dx, dy, dth = (float(v) for v in increment)
        trans = math.hypot(dx, dy)
        rot1 = math.atan2(dy, dx) if trans > 1e-9 else 0.0
        if abs(rot1) > 0.5 * math.pi:
            rot1, trans = float(wrap_angle(rot1 - math.pi)), -trans
        rot2 = float(wrap_angle(dth - rot1))
        half_b = 0.5 * self.wheelbase_m
        return np.array([[-half_b * rot1, half_b * rot1], [trans, trans],
                         [-half_b * rot2, half_b * rot2]])

    def measure(self, increment: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Measured wheel travels (3, 2): :meth:`primitives` times ``1 + ε``."""
        wheels = self.primitives(increment)
        return wheels * (1.0 + self.wheel_slip_std * rng.standard_normal(wheels.shape))


# ---------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ReplaySettings:
    """Everything a replay needs besides the log; defaults run."""

    beams_deg: tuple[float, ...] = KHEPERA_BEAMS_DEG
    """Wanted beam directions in the laser frame (deg); the nearest laser beam is used."""
    max_range_m: float = 8.0
    """Beyond this range a beam is "no return" (the filter's max range as well)."""
    range_noise_std_m: float = 0.0
    """Extra Gaussian noise added to every returned range (m); the filter's range noise
    becomes ``hypot(LASER_NOISE_STD_M, range_noise_std_m)``."""
    odometry: OdometryModel = field(default_factory=OdometryModel)
    seed: int = 0
    steps: int | None = None
    """Use only the first N scans of the log (None: all)."""
    robots: int = 1
    """K: the log is cut into K consecutive pieces replayed at once as K robots."""
    detector: DetectorModel = field(default_factory=lambda: DetectorModel(range_m=3.0))
    """Robot-robot detection for ``robots > 1``: range (m) and noise."""
    los_clearance_m: float = 0.05
    """Line of sight: no cloud point within this distance of the segment between robots."""
    max_landmarks: int = 512
    """L_max: buildings need far more slots than the Khepera arena's 128."""
    scan_odometry: bool = False
    """Fuse the wheel odometry with an alignment of the *other* beams of the laser (every
    beam the filter is not given) against a local map of the last scans' other beams
    (slam_core.laser_odometry): laser odometry, independent of the filter's own ranges.
    A Khepera has no such scan."""
    laser_odometry: LaserOdometrySettings = field(default_factory=LaserOdometrySettings)
    """The laser odometry of ``scan_odometry`` (``local_map_scans = 1``: scan to scan)."""

    def __post_init__(self) -> None:
        if not self.beams_deg:
            raise ValueError("at least one beam is needed")
        if not (math.isfinite(self.max_range_m) and self.max_range_m > 0):
            raise ValueError(f"max_range_m must be > 0, got {self.max_range_m}")
        if not (math.isfinite(self.range_noise_std_m) and self.range_noise_std_m >= 0):
            raise ValueError(f"range_noise_std_m must be >= 0, got {self.range_noise_std_m}")
        if self.steps is not None and self.steps < 2:
            raise ValueError(f"steps must be >= 2, got {self.steps}")
        if self.robots < 1:
            raise ValueError(f"robots must be >= 1, got {self.robots}")


def beam_directions(beams: int | None = None, angles_deg: tuple[float, ...] | None = None,
                    fov_deg: float = 180.0) -> tuple[float, ...]:
    """Beam directions (deg): ``beams`` evenly spaced over ``fov_deg`` centred on the
    heading (ends included), or the explicit ``angles_deg``, or the Khepera five."""
    if beams is not None and angles_deg is not None:
        raise ValueError("give either a beam count or explicit angles, not both")
    if not (0.0 < fov_deg <= 360.0):
        raise ValueError(f"fov_deg must be in (0, 360], got {fov_deg}")
    if angles_deg is not None:
        bad = [a for a in angles_deg if abs(a) > 0.5 * fov_deg + 1e-9]
        if bad:
            raise ValueError(f"angles {bad} lie outside the {fov_deg:g}° field of view")
        return tuple(float(a) for a in angles_deg)
    if beams is None:
        return tuple(a for a in KHEPERA_BEAMS_DEG if abs(a) <= 0.5 * fov_deg + 1e-9)
    if beams < 1:
        raise ValueError(f"beams must be >= 1, got {beams}")
    if beams == 1:
        return (0.0,)
    return tuple(float(a) for a in np.linspace(-0.5 * fov_deg, 0.5 * fov_deg, beams))


def select_beams(scan: LaserScan, beams_deg: tuple[float, ...]) -> np.ndarray:
    """Index of the laser beam nearest each wanted direction; ValueError when a direction
    is more than one beam step outside the laser's field of view (a 180-beam FLASER ends
    at +89°, and +90° then takes that beam)."""
    angles = scan.angles_rad
    wanted = np.radians(beams_deg)
    idx = np.abs(angles[None, :] - wanted[:, None]).argmin(axis=1)
    miss = np.abs(angles[idx] - wanted) > abs(scan.angular_resolution_rad) + 1e-9
    if miss.any():
        lo, hi = np.degrees([angles.min(), angles.max()])
        raise ValueError(f"beams {np.asarray(beams_deg)[miss].tolist()} deg are outside the "
                         f"laser's field of view [{lo:.1f}, {hi:.1f}] deg")
    return idx


def replay_config(settings: ReplaySettings, sensor_angles_rad: np.ndarray,
                  overrides: dict | None = None, source: str = "<config>") -> SlamConfig:
    """The filter configuration of a replay: sensors at the laser origin, the odometry and
    range models of ``settings``, the statistical association of :data:`REPLAY_ESTIMATOR`;
    then ``overrides`` (a ``[slam]`` TOML table) on top."""
    odo = settings.odometry
    base = SlamConfig(
        **REPLAY_ESTIMATOR,
        max_landmarks=settings.max_landmarks,
        sensor_poses=tuple((0.0, 0.0, float(a)) for a in sensor_angles_rad),
        beam_half_angle_rad=(0.0,),  # a laser beam is a thin ray
        min_range_m=0.05,
        max_range_m=settings.max_range_m,
        range_noise_std_m=math.hypot(LASER_NOISE_STD_M, settings.range_noise_std_m),
        wheelbase_m=odo.wheelbase_m,
        wheel_slip_std=odo.wheel_slip_std,
    )
    return config_from_mapping(overrides, source=source, base=base) if overrides else base


# ---------------------------------------------------------------------------- reference
class CloudReference:
    """The dataset's map reference: every return of every scan at its corrected pose.

    Offers the two queries the scoring and the detector need (named as in
    :class:`mock_hw.world.World`).
    """

    def __init__(self, points: np.ndarray) -> None:
        self.points = np.asarray(points, float).reshape(-1, 2)
        if not len(self.points):
            raise ValueError("the log has no laser returns to score against")
        from scipy.spatial import cKDTree  # deferred: keeps `polyslam` start-up fast

        self.tree = cKDTree(self.points)

    @classmethod
    def from_log(cls, log: CarmenLog) -> CloudReference:
        return cls(log.point_cloud())

    def distance_to_boundary(self, points: np.ndarray) -> np.ndarray:
        """Distance (m) from each point (N, 2) to the nearest cloud point, shape (N,)."""
        d, _ = self.tree.query(np.asarray(points, float).reshape(-1, 2))
        return d

    def line_of_sight(self, a: np.ndarray, b: np.ndarray, clearance_m: float = 0.05) -> bool:
        """True when no cloud point lies within ``clearance_m`` of the segment a–b."""
        a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
        n = max(2, int(math.ceil(np.hypot(*(b - a)) / clearance_m)) + 1)
        probes = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        # probes every clearance_m: a point within clearance_m of the segment lies within
        # clearance_m * sqrt(1.25) of a probe; this test is slightly conservative
        d, _ = self.tree.query(probes, distance_upper_bound=clearance_m)
        return bool(np.all(np.isinf(d)))


# ---------------------------------------------------------------------------- one robot
@dataclass
class ReplayRun(RobotRun):
    """One robot's replay: :class:`~firmware_bridge.simulation.RobotRun` per scan, in the
    frame of its first pose, scored against the dataset's cloud (no coverage), beside the
    dead-reckoning baseline (the same measured wheel travels integrated with no range)."""

    dead_reckoning_poses: np.ndarray | None = None
    """(K, 3) the same odometry integrated alone, robot frame."""
    scan_odometry_scans: int = 0
    """Scans whose prediction used the laser odometry's alignment (``scan_odometry``)."""
    laser_odometry_poses: np.ndarray | None = None
    """(K, 3) ``scan_odometry``: the laser odometry's own chain (wheels fused with the
    alignments, no filter update), robot frame; None without."""

    def summary(self) -> dict:
        dr = (None if self.dead_reckoning_poses is None else
              metrics.ate_rmse(self.true_poses, self.dead_reckoning_poses))
        lo = (None if self.laser_odometry_poses is None else
              metrics.ate_rmse(self.true_poses, self.laser_odometry_poses))
        return {**super().summary(), "scans": len(self.step_s),
                "dead_reckoning_ate_rmse_m": dr, "laser_odometry_ate_rmse_m": lo,
                "scan_odometry_scans": self.scan_odometry_scans}


class ReplayAgent:
    """One robot replaying a consecutive piece of the log with its own filter and frame."""

    def __init__(self, robot_id: str, scans: list[LaserScan], beam_index: np.ndarray,
                 config: SlamConfig, settings: ReplaySettings, index: int) -> None:
        if len(scans) < 2:
            raise ValueError(f"{robot_id}: a replay needs at least 2 scans")
        self.robot_id = robot_id
        self.scans = scans
        self.beam_index = beam_index
        self.settings = settings
        self.slam = PolySlam(config)
        self._odometry_rng = np.random.default_rng([settings.seed, index, 0])
        self._range_rng = np.random.default_rng([settings.seed, index, 1])
        self.start_pose = scans[0].pose.copy()
        self._start_inv = inverse(self.start_pose)
        n = len(scans)
        self.true_poses = np.array([compose(self._start_inv, s.pose) for s in scans])
        self.est_poses = np.zeros((n, 3))
        self.dead_reckoning_poses = np.zeros((n, 3))
        self.laser_odometry_poses = np.zeros((n, 3))
        self.pose_covs = np.zeros((n, 3, 3))
        self.step_s = np.zeros(n)
        self.landmarks = np.zeros(n, np.int64)
        self.ranges = np.full((n, len(beam_index)), np.nan)
        self.k = 0
        self.diverged = 0
        self.updates = 0
        self.scan_odometry_used = 0
        self.laser_odometry = LaserOdometry(
            LASER_NOISE_STD_M**2 + settings.range_noise_std_m**2, settings.laser_odometry)

    @property
    def done(self) -> bool:
        return self.k >= len(self.scans)

    @property
    def true_world_pose(self) -> np.ndarray:
        """Corrected pose (world frame) of the latest scan processed."""
        return self.scans[max(self.k - 1, 0)].pose

    def scan_ranges(self, scan: LaserScan) -> np.ndarray:
        """The selected beams of ``scan`` as the filter sees them (m, nan = no return)."""
        z = scan.ranges_m[self.beam_index].copy()
        if self.settings.range_noise_std_m > 0:
            z += self.settings.range_noise_std_m * self._range_rng.standard_normal(len(z))
        z[~(z <= self.settings.max_range_m)] = np.nan
        return z

    def step(self) -> None:
        """Process the next scan: odometry from the previous one, then its ranges."""
        k, slam = self.k, self.slam
        z = self.scan_ranges(self.scans[k])
        no_ranges = np.full(len(z), np.nan)
        if k == 0:
            wheels = np.zeros((1, 2))
        else:
            increment = compose(inverse(self.scans[k - 1].pose), self.scans[k].pose)
            wheels = self.settings.odometry.measure(increment, self._odometry_rng)
        t0 = time.process_time()  # CPU: the machine replays are measured on is shared
        if self.settings.scan_odometry and k:
            # one prediction by the fused increment, then the ranges with no further motion
            slam.predict_increment(*self._scan_odometry(wheels))
            wheels_in_filter = np.zeros((1, 2))
        else:
            if self.settings.scan_odometry:
                self.laser_odometry.start(self._other_beam_points(self.scans[k]))
            wheels_in_filter = wheels
        for i, (dl, dr) in enumerate(wheels_in_filter):
            last = i == len(wheels_in_filter) - 1
            rep = slam.step(float(dl), float(dr), z if last else no_ranges)
            self.diverged += rep.diverged
            self.updates += rep.updates
        self.step_s[k] = time.process_time() - t0
        dr = self.dead_reckoning_poses[k - 1] if k else np.zeros(3)
        for dl, dr_m in wheels:
            dr = drive(dr, float(dl), float(dr_m), slam.config.wheelbase_m)
        self.dead_reckoning_poses[k] = dr
        self.laser_odometry_poses[k] = self.laser_odometry.pose
        self.ranges[k] = z
        self.k += 1
        self.record()

    def _scan_odometry(self, wheels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The wheel odometry of scan k fused with the alignment of the beams the filter
        does not get against the local map (slam_core.laser_odometry): increment and
        covariance."""
        odo, cov = self.slam.odometry_increment(wheels)
        result = self.laser_odometry.step(odo, cov,
                                          self._other_beam_points(self.scans[self.k]))
        self.scan_odometry_used += result.accepted
        return result.increment, result.cov

    def _other_beam_points(self, scan: LaserScan) -> np.ndarray:
        """Laser-frame points of the returns of every beam except the filter's, in beam
        order, within the replay's maximum range."""
        r = scan.ranges_m.copy()
        r[self.beam_index] = np.nan
        ok = np.isfinite(r) & (r <= self.settings.max_range_m)
        a = scan.angles_rad[ok]
        return np.stack([r[ok] * np.cos(a), r[ok] * np.sin(a)], 1)

    def record(self) -> None:
        """Store the filter's estimate as the one of the latest scan (also after a merge)."""
        k = self.k - 1
        self.est_poses[k] = self.slam.ekf.pose
        self.pose_covs[k] = self.slam.ekf.pose_cov
        self.landmarks[k] = self.slam.landmarks.count

    def finish(self, reference: CloudReference) -> ReplayRun:
        k = self.k
        run = ReplayRun(robot_id=self.robot_id, seed=self.settings.seed,
                       true_start_pose=self.start_pose.copy(), true_poses=self.true_poses[:k],
                       est_poses=self.est_poses[:k], pose_covs=self.pose_covs[:k],
                       step_s=self.step_s[:k], landmarks=self.landmarks[:k],
                       map=self.slam.export_map(), diverged_steps=self.diverged,
                       map_full_events=self.slam.map_full_events, updates=self.updates,
                       dead_reckoning_poses=self.dead_reckoning_poses[:k],
                       laser_odometry_poses=(self.laser_odometry_poses[:k]
                                             if self.settings.scan_odometry else None),
                       scan_odometry_scans=self.scan_odometry_used)
        run.score(reference.distance_to_boundary)
        return run


# ---------------------------------------------------------------------------- team
@dataclass
class Rendezvous:
    """One rendezvous of two robots (scan index k of both pieces)."""

    k: int
    robots: tuple[str, str]
    range_m: float
    bytes: int
    """Bytes of all five messages (two Hello, two MapDelta, one Ack per direction)."""
    entries: dict[str, int]
    """Receiver -> polynomial entries it received."""
    outcome: dict[str, dict[str, int]]
    """Receiver -> counts of fitted / merged / created / map_full."""


class TeamReplay:
    """K replay agents stepping together; mutual detection opens the rendezvous exchange."""

    def __init__(self, agents: list[ReplayAgent], reference: CloudReference,
                 settings: ReplaySettings, exchange: bool = True) -> None:
        self.agents = {a.robot_id: a for a in agents}
        self.exchange_enabled = exchange
        self.reference = reference
        self.settings = settings
        self.detector = settings.detector
        self.ledgers: dict[tuple[str, str], PeerLedger] = {}
        self.in_contact: set[tuple[str, str]] = set()
        self.rendezvous: list[Rendezvous] = []
        self._rng = np.random.default_rng([settings.seed, 10_000])
        self._seq = dict.fromkeys(self.agents, 0)

    def step(self) -> None:
        """Every robot still replaying takes its next scan; then every pair of them checks
        mutual detection and a new contact opens a rendezvous (one exchange per contact)."""
        active = [a for a in self.agents.values() if not a.done]
        for agent in active:
            agent.step()
        if not self.exchange_enabled:
            return
        for a_j, a_l in itertools.combinations(active, 2):
            pair = (a_j.robot_id, a_l.robot_id)
            if not self._sees(a_j.true_world_pose, a_l.true_world_pose):
                self.in_contact.discard(pair)
                continue
            if pair not in self.in_contact:
                self._exchange(a_j, a_l)
            self.in_contact.add(pair)

    def _sees(self, pose_j: np.ndarray, pose_l: np.ndarray) -> bool:
        d = math.hypot(*(pose_l[:2] - pose_j[:2]))
        return 0.0 < d <= self.detector.range_m and self.reference.line_of_sight(
            pose_j, pose_l, self.settings.los_clearance_m)

    def _next_seq(self, rid: str) -> int:
        self._seq[rid] += 1
        return self._seq[rid]

    def _hello(self, agent: ReplayAgent, peer: str, range_m: float, bearing_rad: float
               ) -> wire.Hello:
        det = self.detector
        cov = agent.slam.ekf.pose_cov
        return wire.Hello(
            sender_id=agent.robot_id, peer_id=peer, seq=self._next_seq(agent.robot_id),
            step=agent.k, time_s=float(agent.scans[agent.k - 1].timestamp_s),
            pose=tuple(float(v) for v in agent.slam.ekf.pose),
            pose_cov=wire.cov_to_upper(0.5 * (cov + cov.T)),
            range_m=max(range_m + det.range_std_m * float(self._rng.standard_normal()), 1e-3),
            bearing_rad=float(wrap_angle(bearing_rad + det.bearing_std_rad
                                         * float(self._rng.standard_normal()))),
            range_std_m=det.range_std_m, bearing_std_rad=det.bearing_std_rad, wants_map=True)

    def _exchange(self, a_j: ReplayAgent, a_l: ReplayAgent) -> None:
        """Hello both ways, then each robot's map delta to the other, folded in, acked."""
        j, l = a_j.robot_id, a_l.robot_id
        d, alpha_jl, alpha_lj = detection_between(a_j.true_world_pose, a_l.true_world_pose)
        sent = 0
        hellos = {}
        for agent, peer, bearing in ((a_j, l, alpha_jl), (a_l, j, alpha_lj)):
            data = wire.encode(self._hello(agent, peer, d, bearing))
            sent += len(data)
            hellos[agent.robot_id] = wire.decode(data)
        # both deltas are taken before either map changes
        outgoing = []
        for src, dst in ((a_l, a_j), (a_j, a_l)):
            ledger = self.ledgers.setdefault((src.robot_id, dst.robot_id), PeerLedger())
            entries, removed = map_delta_entries(src.slam, ledger)
            delta = wire.MapDelta(sender_id=src.robot_id, seq=self._next_seq(src.robot_id),
                                  rendezvous_id=hellos[dst.robot_id].seq, entries=entries,
                                  removed=removed[:wire.MAX_REMOVED])
            outgoing.append((src, dst, ledger, delta))
        entries_in, outcome = {}, {}
        for src, dst, ledger, delta in outgoing:
            data = wire.encode(delta)
            sent += len(data)
            received = wire.decode(data)
            h_src, h_dst = hellos[src.robot_id], hellos[dst.robot_id]
            transform = frame_transform(
                dst.slam.ekf.pose.copy(), np.array(h_src.pose), h_dst.range_m,
                h_dst.bearing_rad, h_src.bearing_rad, dst.slam.ekf.pose_cov.copy(),
                h_src.pose_cov_matrix(), self.detector.covariance())
            report = integrate_map_delta(dst.slam, received, transform,
                                         h_src.pose_cov_matrix(), self.detector.covariance())
            ack = wire.Ack(sender_id=dst.robot_id, acked_seq=received.seq,
                           applied=min(report.received, wire.MAX_APPLIED))
            sent += len(wire.encode(ack))
            mark_sent(ledger, delta.entries, delta.removed)
            entries_in[dst.robot_id] = len(delta.entries)
            outcome[dst.robot_id] = {"fitted": report.fitted, "merged": report.merged,
                                     "created": report.created, "map_full": report.map_full}
        for agent in (a_j, a_l):
            agent.record()
        self.rendezvous.append(Rendezvous(k=a_j.k - 1, robots=(j, l), range_m=d, bytes=sent,
                                          entries=entries_in, outcome=outcome))


# ---------------------------------------------------------------------------- replay
@dataclass
class ReplayResult:
    """A replay's runs (per robot), the team's rendezvous and the merged figures."""

    dataset: str
    settings: ReplaySettings
    config: SlamConfig
    beam_deg: tuple[float, ...]
    """Directions of the laser beams actually used (deg)."""
    runs: dict[str, ReplayRun]
    rendezvous: list[Rendezvous] = field(default_factory=list)
    merged: dict | None = None
    """robots > 1: ν of all maps together and ATE over all robots' scans."""
    wall_s: float = 0.0


def split_log(scans: list[LaserScan], robots: int) -> list[list[LaserScan]]:
    """K consecutive pieces of equal length (the remainder goes to the last)."""
    n = len(scans) // robots
    if n < 2:
        raise ValueError(f"{len(scans)} scans cannot be cut into {robots} pieces of >= 2")
    return [scans[i * n:(i + 1) * n if i < robots - 1 else len(scans)] for i in range(robots)]


def replay(log: CarmenLog, settings: ReplaySettings | None = None,
           overrides: dict | None = None, reference: CloudReference | None = None,
           progress: bool = False, override_source: str = "<config>",
           exchange: bool = True,
           on_step: Callable[[TeamReplay], None] | None = None) -> ReplayResult:
    """Replay ``log`` as ``settings.robots`` robots and score every run.

    ``overrides`` is a ``[slam]`` table applied on top of :func:`replay_config`;
    ``reference`` can be passed in to reuse one cloud over several replays;
    ``exchange=False`` replays the K robots without rendezvous (each alone);
    ``on_step(team)`` after every scan step (the live view).
    """
    settings = settings or ReplaySettings()
    scans = log.scans[: settings.steps] if settings.steps else log.scans
    if len(scans) < 2:
        raise InputFileError(f"{log.path}: fewer than 2 laser scans")
    beam_index = select_beams(scans[0], settings.beams_deg)
    sensor_angles = scans[0].angles_rad[beam_index]
    config = replay_config(settings, sensor_angles, overrides, override_source)
    if settings.robots > 1:
        wire.check_degree(config.degree, override_source)
    reference = reference or CloudReference.from_log(log)
    pieces = split_log(scans, settings.robots)
    ids = ["r1"] if settings.robots == 1 else [f"r{i + 1}" for i in range(settings.robots)]
    agents = [ReplayAgent(rid, piece, beam_index, config, settings, i)
              for i, (rid, piece) in enumerate(zip(ids, pieces, strict=True))]
    team = TeamReplay(agents, reference, settings, exchange=exchange)
    t0 = time.perf_counter()
    total = max(len(p) for p in pieces)
    with tqdm(total=total, desc=f"replay {log.path.name}", unit="scan", file=sys.stderr,
              disable=not progress, leave=False) as bar:
        for _ in range(total):
            team.step()
            if on_step is not None:
                on_step(team)
            bar.update()
    runs = {a.robot_id: a.finish(reference) for a in agents}
    result = ReplayResult(dataset=log.path.name, settings=settings, config=config,
                          beam_deg=tuple(round(float(v), 4) for v in np.degrees(sensor_angles)),
                          runs=runs, rendezvous=team.rendezvous,
                          wall_s=time.perf_counter() - t0)
    if settings.robots > 1:
        result.merged = merged_scores(runs, reference)
    return result


def merged_scores(runs: dict[str, ReplayRun], reference: CloudReference) -> dict:
    """The team as one: ν of every robot's map (each through its own true start pose)
    against the cloud, and ATE RMSE over all robots' scans."""
    per_poly = []
    for run in runs.values():
        _, errs = metrics.map_error(run.map, reference.distance_to_boundary,
                                    lambda p, r=run: transform_points(r.true_start_pose, p))
        per_poly.append(errs)
    errs = np.concatenate(per_poly)
    sq = np.concatenate([np.sum((r.true_poses[:, :2] - r.est_poses[:, :2]) ** 2, axis=1)
                         for r in runs.values()])
    return {"map_error_m": float(errs.mean()) if len(errs) else float("nan"),
            "ate_rmse_m": float(np.sqrt(sq.mean())),
            "polynomials": int(len(errs))}


# ---------------------------------------------------------------------------- summary
def _mean(values: list[float]) -> float | None:
    """Mean of the finite values, None when there are none (JSON has no NaN)."""
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def summarize(results: list[ReplayResult], alone: list[ReplayResult] | None = None) -> dict:
    """JSON summary with the keys of ``polyslam simulate --json``, averaged over the runs
    (``per_seed`` keeps each run).  ``alone``: the same seeds without the team exchange."""
    first = results[0]
    robots = {}
    for rid in first.runs:
        per = [r.runs[rid].summary() for r in results]
        steps = np.concatenate([r.runs[rid].step_s for r in results])
        row: dict = {key: _mean([p[key] for p in per])
                     for key in ("nees_mean", "map_error_m", "ate_rmse_m", "landmarks",
                                 "map_full_events", "diverged_steps", "updates",
                                 "dead_reckoning_ate_rmse_m", "laser_odometry_ate_rmse_m",
                                 "scan_odometry_scans")}
        row["step_ms_median"] = float(np.median(steps) * 1e3)
        row["step_ms_p99"] = float(np.percentile(steps, 99) * 1e3)
        row["scans"] = per[0]["scans"]
        row["true_start_pose"] = per[0]["true_start_pose"]
        row["per_seed"] = [{k: (p[k] if p[k] is None or math.isfinite(p[k]) else None)
                            for k in ("nees_mean", "map_error_m", "ate_rmse_m", "landmarks",
                                      "map_full_events", "dead_reckoning_ate_rmse_m",
                                      "laser_odometry_ate_rmse_m")}
                           for p in per]
        if first.settings.robots > 1:
            row["rendezvous"] = _mean([sum(rid in rv.robots for rv in r.rendezvous)
                                       for r in results])
        if alone:
            solo = [r.runs[rid].summary() for r in alone]
            row["single_robot"] = {k: _mean([p[k] for p in solo])
                                   for k in ("nees_mean", "map_error_m", "ate_rmse_m",
                                             "landmarks")}
        robots[rid] = row
    settings = asdict(first.settings)
    summary = {"runs": len(results), "seed": first.settings.seed, "dataset": first.dataset,
               "beams_deg": list(first.beam_deg), "settings": settings, "robots": robots}
    if first.merged is not None:
        merged = {key: _mean([r.merged[key] for r in results]) for key in first.merged}
        merged["rendezvous"] = _mean([len(r.rendezvous) for r in results])
        merged["exchange_bytes"] = _mean([sum(rv.bytes for rv in r.rendezvous)
                                          for r in results])
        if alone:
            merged["single_robot"] = {key: _mean([r.merged[key] for r in alone])
                                      for key in ("map_error_m", "ate_rmse_m")}
        summary["merged"] = merged
    return summary


def _fmt(value: float | None, width: int, digits: int) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:{width}.{digits}f}"


def _scan_odometry_share(summary: dict) -> str:
    """Share of the scans (after the first) whose prediction used the scan alignment."""
    used = [r["scan_odometry_scans"] / max(r["scans"] - 1, 1)
            for r in summary["robots"].values() if r.get("scan_odometry_scans") is not None]
    return f"{100 * float(np.mean(used)):.0f} % of the scans" if used else "no scan"


def format_table(summary: dict) -> str:
    """The results table printed by ``run_carmen``."""
    n, s = summary["runs"], summary["settings"]
    odo = s["odometry"]
    lines = [f"{summary['dataset']}: {n} run(s) from seed {summary['seed']}, "
             f"{len(summary['beams_deg'])} beams, max range {s['max_range_m']:g} m, "
             f"wheel slip {odo['wheel_slip_std']:g}, wheelbase {odo['wheelbase_m']:g} m"
             + (", odometry fused with the alignment of the other beams against a local map "
                f"of {s['laser_odometry']['local_map_scans']} scan(s) (used on "
                f"{_scan_odometry_share(summary)})" if s.get("scan_odometry") else ""),
             f"{'robot':6} {'scans':>5} {'ATE [m]':>8} {'DR ATE':>7} "
             + (f"{'LO ATE':>7} " if s.get("scan_odometry") else "")
             + f"{'nu [m]':>7} {'mu (NEES)':>10} {'CPU ms med/p99':>16} {'landmarks':>9} "
             f"{'map full':>8}"]
    for rid, r in summary["robots"].items():
        lines.append(f"{rid:6} {r['scans']:5d} {_fmt(r['ate_rmse_m'], 8, 3)} "
                     f"{_fmt(r['dead_reckoning_ate_rmse_m'], 7, 3)} "
                     + (f"{_fmt(r['laser_odometry_ate_rmse_m'], 7, 3)} "
                        if s.get("scan_odometry") else "")
                     + f"{_fmt(r['map_error_m'], 7, 3)} {_fmt(r['nees_mean'], 10, 1)} "
                     f"{r['step_ms_median']:7.2f}/{r['step_ms_p99']:<8.2f} "
                     f"{r['landmarks']:9.1f} {format_count(r['map_full_events']):>8}")
    merged = summary.get("merged")
    if merged:
        lines.append(f"{'team':6} {'':5} {_fmt(merged['ate_rmse_m'], 8, 3)} {'':7} "
                     + (f"{'':7} " if s.get("scan_odometry") else "")
                     + f"{_fmt(merged['map_error_m'], 7, 3)}   all maps together: "
                     f"{merged['polynomials']:.0f} polynomials, {format_count(merged['rendezvous'])} "
                     f"rendezvous, {merged['exchange_bytes']:.0f} B exchanged")
        if "single_robot" in merged:
            lines.append(f"{'robot':6} {'ATE alone':>9} {'nu alone':>8} {'rendezvous':>10}")
            for rid, r in summary["robots"].items():
                solo = r["single_robot"]
                lines.append(f"{rid:6} {_fmt(solo['ate_rmse_m'], 9, 3)} "
                             f"{_fmt(solo['map_error_m'], 8, 3)} {format_count(r['rendezvous']):>10}")
            solo = merged["single_robot"]
            lines.append(f"{'team':6} {_fmt(solo['ate_rmse_m'], 9, 3)} "
                         f"{_fmt(solo['map_error_m'], 8, 3)}")
    lines.append("ATE and nu against the corrected poses and the cloud of all scans "
                 "(frame of each robot's first pose); DR ATE: dead reckoning, the same "
                 "odometry with no range; "
                 + ("LO ATE: the laser odometry alone (no filter update); "
                    if s.get("scan_odometry") else "")
                 + "mu: time-averaged pose NEES, 3 dof (ideal 3); "
                 "CPU ms: process time of one scan (3 filter steps; with "
                 "--scan-odometry the laser odometry's alignment and 1 step).")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- plots
def plot_replay(result: ReplayResult, reference: CloudReference, path: Path,
                robot_id: str | None = None) -> None:
    """PNG of the map(s) over the dataset cloud with the true and estimated paths, in the
    palette of :mod:`firmware_bridge.plots` (world frame of the log); rendezvous starred."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from firmware_bridge.plots import STYLE, _Legend, _save, draw_polynomials, draw_trajectory

    runs = [result.runs[robot_id]] if robot_id else list(result.runs.values())
    fig, ax = plt.subplots(figsize=(11, 8))
    label = _Legend()
    cloud = reference.points
    ax.scatter(cloud[:, 0], cloud[:, 1], **STYLE["cloud"], rasterized=True,
               label=label("dataset cloud (corrected poses)"))
    for run in runs:
        draw_polynomials(ax, run.map, run.true_start_pose, label=label)
    for run in runs:
        draw_trajectory(ax, run, label)
    shown = {run.robot_id for run in runs}
    for rv in result.rendezvous:
        if shown & set(rv.robots):
            for rid in rv.robots:
                other = result.runs[rid]
                xy = transform_points(other.true_start_pose,
                                      other.true_poses[min(rv.k + 1, len(other.true_poses) - 1),
                                                       None, :2])[0]
                ax.scatter([xy[0]], [xy[1]], **STYLE["rendezvous"],
                           label=label("rendezvous (both robots)"))
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if len(runs) == 1:
        run = runs[0]
        nu = (f"nu = {run.map_error_m:.3f} m" if np.isfinite(run.map_error_m)
              else "nu = - (nothing mapped)")
        ax.set_title(f"{result.dataset} {run.robot_id}, seed {run.seed}, "
                     f"{len(result.beam_deg)} beams: {nu}, ATE = {run.ate_rmse_m:.3f} m, "
                     f"mu = {np.mean(run.nees):.2f}, {len(run.map)} polynomials", fontsize=10)
    elif result.merged:
        ax.set_title(f"{result.dataset}, {len(runs)} robots, {len(result.beam_deg)} beams: "
                     f"nu = {result.merged['map_error_m']:.3f} m, "
                     f"ATE = {result.merged['ate_rmse_m']:.3f} m, "
                     f"{len(result.rendezvous)} rendezvous", fontsize=10)
    ax.grid(alpha=0.3)
    _save(fig, ax, path)
    plt.close(fig)


# ---------------------------------------------------------------------------- CLI
def settings_from_args(args: argparse.Namespace) -> ReplaySettings:
    """The settings of ``polyslam replay carmen`` (options left out keep their defaults)."""
    odometry = OdometryModel(*(args.odometry_noise or ()))
    base = ReplaySettings()
    chosen = {"max_range_m": args.max_range, "range_noise_std_m": args.range_noise,
              "steps": args.steps, "scan_odometry": getattr(args, "scan_odometry", None)}
    scans = getattr(args, "scan_odometry_scans", None)
    if scans is not None:
        chosen["laser_odometry"] = replace(base.laser_odometry, local_map_scans=scans)
    return replace(
        base, beams_deg=beam_directions(args.beams, args.angles, args.fov_deg),
        odometry=odometry, seed=args.seed, robots=args.robots,
        detector=(base.detector if args.detection_range is None
                  else replace(base.detector, range_m=args.detection_range)),
        **{k: v for k, v in chosen.items() if v is not None})


def _read_overrides(path: Path | None) -> dict | None:
    fixed = {"sensor_poses": "the replay's sensors are the laser beams of --beams / --angles"}
    return None if path is None else read_slam_table(path, fixed)


def run_carmen(args: argparse.Namespace) -> int:
    """Run ``polyslam replay carmen``: replay, print the table, write --out / --json.

    A bad log or config file raises :class:`~slam_core.errors.InputFileError`, a bad option
    value :class:`~firmware_bridge.cli_args.UsageError`; the CLI turns both into one line
    and exit code 2.
    """
    from firmware_bridge.cli_args import UsageError, progress_enabled, report_stream, write_json

    overrides = _read_overrides(args.config)
    if not Path(args.log).exists():
        raise UsageError(f"{args.log}: no such file (the Radish CARMEN logs are in "
                         "../shared/datasets/carmen/ beside a checkout of the project, see the "
                         "README; tests/data/csail_excerpt.log.gz is a 30-scan excerpt)")
    log = read_carmen(args.log)
    if len(log) < 2:
        raise InputFileError(f"{log.path}: fewer than 2 laser scans (FLASER/ROBOTLASER1)")
    try:
        settings = settings_from_args(args)
        select_beams(log.scans[0], settings.beams_deg)
        split_log(log.scans[: settings.steps] if settings.steps else log.scans, settings.robots)
    except ValueError as err:
        raise UsageError(str(err)) from None
    reference = CloudReference.from_log(log)
    seeds = range(settings.seed, settings.seed + args.runs)
    source = str(args.config)
    show = progress_enabled(args)
    live = None
    if getattr(args, "rerun", None):  # the first seed, logged as it runs
        from firmware_bridge.live_view import LiveView, ReplayLog

        live = ReplayLog(LiveView(args.rerun, recording=f"replay {log.path.name}"),
                         reference.points,
                         len(log.scans[: settings.steps or None]) // settings.robots)
    results = [replay(log, replace(settings, seed=s), overrides, reference, progress=show,
                      override_source=source,
                      on_step=live.team_step if live and s == seeds[0] else None)
               for s in seeds]
    alone = None
    if settings.robots > 1:
        alone = [replay(log, replace(settings, seed=s), overrides, reference, progress=show,
                        override_source=source, exchange=False) for s in seeds]
    summary = summarize(results, alone)
    out = report_stream(args.json)
    print(format_table(summary), file=out)
    if args.out:
        write_outputs(args.out, results[0], reference)
        print(f"wrote plots and map exports to {args.out}/", file=out)
    if live is not None:
        live.view.close()
        if args.rerun.endswith(".rrd"):
            print(f"wrote {args.rerun} (view it: rerun {args.rerun})", file=out)
    if args.json:
        write_json(args.json, summary)
    return 0


def write_outputs(out: Path, result: ReplayResult, reference: CloudReference) -> None:
    """PNG and map export per robot of one replay; a team PNG when there are several."""
    from firmware_bridge.cli_args import make_output_dir
    from firmware_bridge.map_export import map_export

    make_output_dir(out)
    stem = Path(result.dataset).name.split(".")[0]
    for rid, run in result.runs.items():
        plot_replay(result, reference, out / f"{stem}_{rid}.png", robot_id=rid)
        export = map_export(rid, run.map, result.settings.seed,
                            frame=f"{rid} start frame R_{rid},0: its first pose in {stem}")
        (out / f"{stem}_{rid}_map.json").write_text(json.dumps(export, indent=1) + "\n")
    if len(result.runs) > 1:
        plot_replay(result, reference, out / f"{stem}_team.png")


__all__ = ["CloudReference", "KHEPERA_BEAMS_DEG", "OdometryModel", "ReplayAgent",
           "ReplayResult", "ReplayRun", "ReplaySettings", "TeamReplay",
           "beam_directions", "replay", "replay_config", "run_carmen", "select_beams",
           "summarize"]
