"""Simulated experiments: the filter of each robot driven by the simulated world.

A robot's frame R_j,0 is its true start pose (each robot believes it starts at [0, 0, 0],
and it does); the filter still starts with the paper's P0 and never sees the truth.
Metrics are computed in that frame (NEES, ATE) or, for the map, after mapping the robot's
polynomials into the world with the true start pose ("compensating the bias", paper §4).

Every run also has a dead-reckoning baseline: the same seed (the same true motion and
encoder counts; sensing draws from its own generator) through the same filter with no
range reading, i.e. odometry alone.  A SLAM whose ATE is not below it has not helped.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field, replace

import numpy as np

from mock_hw.robot import SimulatedRobot
from mock_hw.world import World
from slam_core import metrics
from slam_core.config import SlamConfig
from slam_core.geometry import compose, inverse, transform_points
from slam_core.slam import PolySlam


@dataclass
class RobotRun:
    """One robot's run: time series and final map, in the robot's start frame."""

    robot_id: str
    seed: int
    true_start_pose: np.ndarray
    true_poses: np.ndarray
    """(K+1, 3) true poses in the robot's start frame, k = 0..K."""
    est_poses: np.ndarray
    """(K+1, 3) estimates."""
    pose_covs: np.ndarray
    """(K+1, 3, 3)."""
    step_s: np.ndarray
    """(K,) compute time of each filter step."""
    landmarks: np.ndarray
    """(K+1,) landmark count."""
    map: list[dict]
    nees: np.ndarray = field(init=False)
    map_error_m: float = field(init=False)
    map_errors_m: np.ndarray = field(init=False)
    ate_rmse_m: float = field(init=False)
    coverage: float = field(init=False)
    """Fraction of the true boundary within 5 cm of the map."""
    phantom_share: float = field(init=False)
    """Share of the mapped length farther than 10 cm from every true boundary (a wall
    mapped 10-30 cm off by drift counts as well as one that is not there)."""
    phantom_far_share: float = field(init=False)
    """The same beyond 30 cm: walls that are not there."""
    final_error_m: float = field(init=False)
    """Position error at the last step (the loop-closure figure where the path is a loop)."""
    duplicated_wall_m: float = field(init=False)
    duplicated_walls: int = field(init=False)
    """True wall mapped twice by distinct landmarks (metrics.duplicated_wall): length, stretches."""
    diverged_steps: int = 0
    map_full_events: int = 0
    updates: int = 0
    hits_world: np.ndarray | None = None
    """(K, n_s, 2) world points the rays hit (nan = no return)."""
    dead_reckoning_ate_rmse_m: float = float("nan")
    """ATE of the same seed with no range reading (odometry alone)."""
    dead_reckoning_nees_mean: float = float("nan")
    dead_reckoning_final_error_m: float = float("nan")
    nis_sum: float = 0.0
    nis_dof: int = 0
    """NIS of every applied update row of the run, summed, and the number of rows."""

    def score(self, distance_to_boundary: Callable[[np.ndarray], np.ndarray],
              boundary_points: np.ndarray | None = None) -> None:
        """NEES per step, ATE RMSE, nu and (given the true boundary's points) coverage; the
        map is taken to the reference frame by the true start pose."""
        self.nees = np.array([metrics.pose_nees(t, e, c) for t, e, c in
                              zip(self.true_poses, self.est_poses, self.pose_covs, strict=True)])
        self.ate_rmse_m = metrics.ate_rmse(self.true_poses, self.est_poses)
        self.final_error_m = metrics.ate_rmse(self.true_poses[-1:], self.est_poses[-1:])
        to_world = lambda pts: transform_points(self.true_start_pose, pts)  # noqa: E731
        self.map_error_m, self.map_errors_m = metrics.map_error(
            self.map, distance_to_boundary, to_world)
        self.phantom_share = metrics.phantom_share(self.map, distance_to_boundary, to_world)
        self.phantom_far_share = metrics.phantom_share(self.map, distance_to_boundary, to_world,
                                                       beyond_m=0.30)
        self.coverage = float("nan")
        self.duplicated_wall_m, self.duplicated_walls = float("nan"), 0
        if boundary_points is not None:
            self.duplicated_wall_m, self.duplicated_walls = metrics.duplicated_wall(
                self.map, boundary_points, to_world)
            pts = metrics.map_points(self.map, to_world)
            self.coverage = metrics.coverage(np.vstack(pts) if pts else np.empty((0, 2)),
                                             boundary_points)

    def summary(self) -> dict:
        return {
            "nees_mean": float(np.mean(self.nees)),
            "map_error_m": self.map_error_m,
            "ate_rmse_m": self.ate_rmse_m,
            "step_ms_median": float(np.median(self.step_s) * 1e3),
            "step_ms_p99": float(np.percentile(self.step_s, 99) * 1e3),
            "landmarks": int(self.landmarks[-1]),
            "coverage": self.coverage,
            "phantom_share": self.phantom_share,
            "phantom_far_share": self.phantom_far_share,
            "map_full_events": self.map_full_events,
            "updates": self.updates,
            "nis_per_dof": self.nis_sum / self.nis_dof if self.nis_dof else float("nan"),
            "confirmed_landmarks": sum(1 for e in self.map if e.get("confirmed", True)),
            "diverged_steps": self.diverged_steps,
            "true_start_pose": [float(v) for v in self.true_start_pose],
            "dead_reckoning_ate_rmse_m": self.dead_reckoning_ate_rmse_m,
            "dead_reckoning_nees_mean": self.dead_reckoning_nees_mean,
            "final_error_m": self.final_error_m,
            "dead_reckoning_final_error_m": self.dead_reckoning_final_error_m,
            "duplicated_wall_m": self.duplicated_wall_m,
            "duplicated_walls": self.duplicated_walls,
        }


def sensor_config(world: World, config: SlamConfig | None) -> SlamConfig:
    """The filter's configuration for a robot of ``world``: its range sensors' beam is the
    world's (a thin ray for ``model = "ray"``, the sonar's half-angle and specular limit
    otherwise), unless ``config`` sets a beam other than the default — the robot
    configuration describes the robot's hardware, and here the hardware is the world's."""
    config = config or SlamConfig()
    default = SlamConfig()
    if (config.beam_half_angle_rad != default.beam_half_angle_rad
            or config.specular_limit_rad != default.specular_limit_rad):
        return config
    sensor = world.range_sensor
    if sensor.model == "ray":
        return replace(config, beam_half_angle_rad=(0.0,))
    return replace(config,
                   beam_half_angle_rad=(math.radians(sensor.sonar.beam_half_angle_deg),),
                   specular_limit_rad=(math.radians(sensor.sonar.specular_limit_deg),))


class SimAgent:
    """One simulated robot with its own filter, stepping through its control schedule and
    recording what the metrics need.  ``sense=False`` runs dead reckoning: the robot moves
    exactly as with sensing (motion and sensors draw from separate generators) and the
    filter gets no range reading."""

    def __init__(self, world: World, robot_id: str, seed: int,
                 config: SlamConfig | None = None, sense: bool = True) -> None:
        self.world = world
        self.spec = world.robot(robot_id)
        index = [r.robot_id for r in world.robots].index(robot_id)
        self.seed = seed
        self.sense = sense
        self.robot = SimulatedRobot(world, self.spec.start_pose,
                                    np.random.default_rng([seed, index]),
                                    sensor_rng=np.random.default_rng([seed, index, 1]))
        config = sensor_config(world, config)
        self.slam = PolySlam(config)
        self._start_inv = inverse(self.spec.start_pose)
        k_total = len(self.spec.schedule)
        self.true_poses = np.zeros((k_total + 1, 3))
        self.est_poses = np.zeros((k_total + 1, 3))
        self.pose_covs = np.zeros((k_total + 1, 3, 3))
        self.pose_covs[0] = self.slam.ekf.pose_cov
        self.step_s = np.zeros(k_total)
        self.landmarks = np.zeros(k_total + 1, np.int64)
        n_s = self.slam.config.n_sensors
        self.ranges = np.full((k_total, n_s), np.nan)
        """(K, n_s) every range reading (m, nan = no return)."""
        self.hits_world = np.full((k_total, n_s, 2), np.nan)
        """(K, n_s, 2) true world points the rays hit (for 'who saw what')."""
        self.k = 0
        self._counts = self.robot.encoder_counts()
        self.diverged = 0
        self.updates = 0
        self.nis_sum = 0.0
        self.nis_dof = 0

    @property
    def robot_id(self) -> str:
        return self.spec.robot_id

    @property
    def done(self) -> bool:
        return self.k >= len(self.spec.schedule)

    def step(self) -> None:
        """Move the simulated robot one period, then run one filter step."""
        robot, slam = self.robot, self.slam
        v, omega = self.spec.command(self.k, robot.pose)
        robot.set_velocity(v, omega)
        robot.advance(self.world.period_s)
        new_counts = robot.encoder_counts()
        delta = (new_counts - self._counts) * slam.config.metres_per_count
        self._counts = new_counts
        later = None
        if not self.sense:
            ranges = np.full(slam.config.n_sensors, np.nan)
        elif slam.config.later_echoes:  # the first three echoes, as the filter takes them
            echoes = robot.echo_ranges(3)
            ranges, later = echoes[:, 0].copy(), echoes[:, 1:]
        else:
            ranges = robot.ranges()
        t0 = time.perf_counter()
        rep = slam.step(float(delta[0]), float(delta[1]), ranges, later)
        self.step_s[self.k] = time.perf_counter() - t0
        self.diverged += rep.diverged
        self.updates += rep.updates
        self.nis_sum += rep.nis
        self.nis_dof += rep.nis_dof
        self.ranges[self.k] = ranges
        for i, z in enumerate(ranges):
            if np.isfinite(z):
                origin, angle = robot.sensor_origin(i)
                self.hits_world[self.k, i] = origin + z * np.array([np.cos(angle), np.sin(angle)])
        self.k += 1
        self.true_poses[self.k] = compose(self._start_inv, robot.pose)
        self.record()

    def record(self) -> None:
        """Store the filter's current estimate as the one of step k (also after a merge)."""
        self.est_poses[self.k] = self.slam.ekf.pose
        self.pose_covs[self.k] = self.slam.ekf.pose_cov
        self.landmarks[self.k] = self.slam.landmarks.count

    def finish(self) -> RobotRun:
        run = RobotRun(robot_id=self.robot_id, seed=self.seed,
                       true_start_pose=self.spec.start_pose.copy(),
                       true_poses=self.true_poses, est_poses=self.est_poses,
                       pose_covs=self.pose_covs, step_s=self.step_s, landmarks=self.landmarks,
                       map=self.slam.export_map(), diverged_steps=self.diverged,
                       map_full_events=self.slam.map_full_events, updates=self.updates,
                       nis_sum=self.nis_sum, nis_dof=self.nis_dof)
        run.hits_world = self.hits_world
        run.score(self.world.distance_to_boundary, self.world.boundary_points())
        return run


def _drive(agent: SimAgent, on_step: Callable[[SimAgent], None] | None = None) -> RobotRun:
    while not agent.done:
        agent.step()
        if on_step is not None:
            on_step(agent)
    return agent.finish()


def dead_reckoning(world: World, robot_id: str, seed: int, config: SlamConfig | None = None
                   ) -> RobotRun:
    """The same seed as :func:`run_single` with no range reading: odometry alone."""
    return _drive(SimAgent(world, robot_id, seed, config, sense=False))


def attach_dead_reckoning(run: RobotRun, baseline: RobotRun) -> None:
    run.dead_reckoning_ate_rmse_m = baseline.ate_rmse_m
    run.dead_reckoning_nees_mean = float(np.mean(baseline.nees))
    run.dead_reckoning_final_error_m = baseline.final_error_m


def run_single(world: World, robot_id: str, seed: int, config: SlamConfig | None = None,
               on_step: Callable[[SimAgent], None] | None = None) -> RobotRun:
    """One robot alone in ``world`` for its whole schedule, with its dead-reckoning
    baseline; ``on_step(agent)`` after every step (the live view)."""
    run = _drive(SimAgent(world, robot_id, seed, config), on_step)
    attach_dead_reckoning(run, dead_reckoning(world, robot_id, seed, config))
    return run


def _run_job(job: tuple[World, str, int, SlamConfig | None]) -> RobotRun:
    return run_single(*job)


def run_many(world: World, robot_ids: Iterable[str], seeds: Iterable[int],
             config: SlamConfig | None = None, workers: int | None = None
             ) -> Iterator[RobotRun]:
    """Every (robot, seed) pair, over all cores; yields runs as they finish."""
    jobs = [(world, rid, s, config) for s in seeds for rid in robot_ids]
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(jobs) == 1:
        yield from map(_run_job, jobs)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(_run_job, jobs, chunksize=max(1, len(jobs) // (8 * workers)))
