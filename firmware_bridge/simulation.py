"""Simulated experiments: the filter of each robot driven by the simulated world.

A robot's frame R_j,0 is its true start pose (each robot believes it starts at [0, 0, 0],
and it does); the filter still starts with the paper's P0 and never sees the truth.
Metrics are computed in that frame (NEES, ATE) or, for the map, after mapping the robot's
polynomials into the world with the true start pose ("compensating the bias", paper §4).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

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
    diverged_steps: int = 0
    map_full_events: int = 0
    updates: int = 0

    def score(self, world: World) -> None:
        self.nees = np.array([metrics.pose_nees(t, e, c) for t, e, c in
                              zip(self.true_poses, self.est_poses, self.pose_covs, strict=True)])
        self.ate_rmse_m = metrics.ate_rmse(self.true_poses, self.est_poses)
        self.map_error_m, self.map_errors_m = metrics.map_error(
            self.map, world.distance_to_boundary,
            lambda pts: transform_points(self.true_start_pose, pts))

    def summary(self) -> dict:
        return {
            "nees_mean": float(np.mean(self.nees)),
            "map_error_m": self.map_error_m,
            "ate_rmse_m": self.ate_rmse_m,
            "step_ms_median": float(np.median(self.step_s) * 1e3),
            "step_ms_p99": float(np.percentile(self.step_s, 99) * 1e3),
            "landmarks": int(self.landmarks[-1]),
            "diverged_steps": self.diverged_steps,
            "true_start_pose": [float(v) for v in self.true_start_pose],
        }


def run_single(world: World, robot_id: str, seed: int, config: SlamConfig | None = None
               ) -> RobotRun:
    """One robot alone in ``world`` for its whole schedule."""
    spec = world.robot(robot_id)
    index = [r.robot_id for r in world.robots].index(robot_id)
    rng = np.random.default_rng([seed, index])
    robot = SimulatedRobot(world, spec.start_pose, rng)
    slam = PolySlam(config)
    m_per_count = slam.config.metres_per_count
    start_inv = inverse(spec.start_pose)
    k_total = len(spec.schedule)
    true_poses = np.zeros((k_total + 1, 3))
    est = np.zeros((k_total + 1, 3))
    covs = np.zeros((k_total + 1, 3, 3))
    step_s = np.zeros(k_total)
    lms = np.zeros(k_total + 1, np.int64)
    covs[0] = slam.ekf.pose_cov
    counts = robot.encoder_counts()
    diverged = updates = 0
    for k, (v, omega) in enumerate(spec.schedule):
        robot.set_velocity(v, omega)
        robot.advance(world.period_s)
        new_counts = robot.encoder_counts()
        delta = (new_counts - counts) * m_per_count
        counts = new_counts
        ranges = robot.ranges()
        t0 = time.perf_counter()
        rep = slam.step(float(delta[0]), float(delta[1]), ranges)
        step_s[k] = time.perf_counter() - t0
        diverged += rep.diverged
        updates += rep.updates
        true_poses[k + 1] = compose(start_inv, robot.pose)
        est[k + 1] = slam.ekf.pose
        covs[k + 1] = slam.ekf.pose_cov
        lms[k + 1] = slam.landmarks.count
    run = RobotRun(robot_id=robot_id, seed=seed, true_start_pose=spec.start_pose.copy(),
                   true_poses=true_poses, est_poses=est, pose_covs=covs, step_s=step_s,
                   landmarks=lms, map=slam.export_map(), diverged_steps=diverged,
                   map_full_events=slam.map_full_events, updates=updates)
    run.score(world)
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
