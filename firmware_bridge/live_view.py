"""A live view in Rerun (``--rerun`` on ``simulate``, ``replay`` and ``run``).

Needs the optional extra ``polyslam[view]`` (the ``rerun-sdk`` package); nothing imports
this module unless ``--rerun`` was given, so the daemon's footprint is unchanged.

What is logged is logged while the filter runs (the logged seed of ``simulate`` runs in the
CLI's process, the others in workers as without ``--rerun``), so a spawned viewer shows the
map growing.  Entities, per robot ``<r>`` (2-D, metres; the world frame in simulation and
replay, the robot's start frame on a real robot):

* ``polyslam/<r>/pose``: the estimated position (a point), ``polyslam/<r>/heading`` an arrow;
* ``polyslam/<r>/covariance``: the 3σ position ellipse;
* ``polyslam/<r>/rays``: the ranges the filter was given this step, drawn from the
  *estimated* sensor poses (where the filter believes they ended; simulation, replay);
* ``polyslam/<r>/map/own``, ``polyslam/<r>/map/received``: the polynomials, every step in
  simulation, about 200 times per robot in a replay, every 10 steps on a robot, and after
  every rendezvous.  *Received* = created from a teammate's polynomial
  (``PolySlam.received_ids``); a received curve fused into an own landmark leaves it own;
* ``polyslam/<r>/path/estimate``, ``polyslam/<r>/path/true`` (true: simulation, replay);
* ``polyslam/<r>/rendezvous``: a point where a rendezvous happened, and a text event;
* ``polyslam/world/boundary`` (simulation) or ``polyslam/world/cloud`` (replay), static.

Timelines: ``step`` (the filter step index k; the scan index in a replay) and ``time`` (k·T
in simulation, the log's clock since the robot's first scan in a replay, seconds since
start on a robot); Rerun adds the wall clock of each log call (``log_time``).
``replay log --rerun`` logs the replayed poses, path and final map (``map/all``: a step log
does not say which landmarks were received).
"""

from __future__ import annotations

import logging
import math
import shutil
import sysconfig
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from firmware_bridge.cli_args import UsageError
from slam_core.geometry import compose

if TYPE_CHECKING:
    from firmware_bridge.carmen_replay import TeamReplay
    from firmware_bridge.simulation import SimAgent
    from firmware_bridge.team_simulation import TeamSimulation
    from mock_hw.world import World
    from slam_core.slam import PolySlam

log = logging.getLogger(__name__)
APP_ID = "polyslam"
#: Colours of the layers, as in firmware_bridge.plots (RGB)
COLOURS = {"own": (44, 160, 44), "received": (255, 127, 14), "estimate": (220, 20, 60),
           "true": (31, 119, 180), "ellipse": (148, 103, 189), "rays": (120, 120, 120),
           "boundary": (90, 90, 90), "rendezvous": (255, 215, 0)}
VIEWER = "spawn"
"""``--rerun`` with no value: start a viewer on this machine."""


def viewer_executable() -> str | None:
    """The ``rerun`` viewer: on PATH (None: let Rerun find it) or else the one the rerun-sdk
    wheel installed beside this Python (a venv used without activating it)."""
    if shutil.which("rerun"):
        return None
    beside = Path(sysconfig.get_path("scripts")) / "rerun"
    return str(beside) if beside.exists() else None


def is_url(target: str) -> bool:
    return target.startswith(("rerun+http://", "rerun+https://", "rerun://"))


class LiveView:
    """One Rerun recording: a spawned viewer, a remote viewer (``rerun+http://host:9876/proxy``)
    or an ``.rrd`` file."""

    def __init__(self, target: str, recording: str = "polyslam") -> None:
        try:
            import rerun as rr
        except ImportError:
            raise UsageError("--rerun needs the optional Rerun SDK: pip install "
                             "'polyslam[view]' (or pip install rerun-sdk)") from None
        self.rr = rr
        self.rec = rr.RecordingStream(APP_ID, recording_id=f"{recording}-{time.time_ns()}")
        self.target = target
        if target == VIEWER:
            try:
                rr.spawn(executable_path=viewer_executable(), recording=self.rec)
            except RuntimeError as err:  # no viewer executable
                raise UsageError(f"--rerun: cannot start the Rerun viewer "
                                 f"({str(err).strip().splitlines()[0]}); record instead with "
                                 "--rerun FILE.rrd and open it with `rerun FILE.rrd`") from None
        elif is_url(target):
            self.rec.connect_grpc(target)
        else:
            try:
                Path(target).parent.mkdir(parents=True, exist_ok=True)
                self.rec.save(target)
            except (OSError, RuntimeError) as err:
                raise UsageError(f"--rerun {target}: cannot write it ({err})") from None
        self.rec.send_recording_name(recording)

    # ---------------------------------------------------------------- time
    def at(self, step: int, time_s: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("time", duration=float(time_s))

    # ---------------------------------------------------------------- static layers
    def boundary(self, lines: Iterable[np.ndarray]) -> None:
        self.rec.log("polyslam/world/boundary",
                     self.rr.LineStrips2D([np.asarray(ln)[:, :2] for ln in lines],
                                          colors=COLOURS["boundary"], radii=0.01), static=True)

    def cloud(self, points: np.ndarray) -> None:
        self.rec.log("polyslam/world/cloud",
                     self.rr.Points2D(np.asarray(points)[:, :2], colors=COLOURS["boundary"],
                                      radii=0.01), static=True)

    # ---------------------------------------------------------------- per step
    def pose(self, robot: str, pose: np.ndarray, cov_xy: np.ndarray | None) -> None:
        """Estimated pose ``[x, y, θ]`` (view frame) and its 2×2 position covariance
        (None: not known, no ellipse)."""
        rr, base = self.rr, f"polyslam/{robot}"
        xy = np.asarray(pose[:2], float)
        self.rec.log(f"{base}/pose", rr.Points2D([xy], colors=COLOURS["estimate"], radii=0.04,
                                                 labels=[robot]))
        self.rec.log(f"{base}/heading", rr.Arrows2D(
            origins=[xy], vectors=[[0.15 * math.cos(pose[2]), 0.15 * math.sin(pose[2])]],
            colors=COLOURS["estimate"]))
        if cov_xy is not None:
            self.rec.log(f"{base}/covariance", rr.LineStrips2D([ellipse(xy, cov_xy)],
                                                               colors=COLOURS["ellipse"]))

    def rays(self, robot: str, origins_xy: np.ndarray, hits_xy: np.ndarray) -> None:
        """One segment per range reading, sensor origin to end point ((n, 2) each; n = 0
        clears the previous step's rays)."""
        self.rec.log(f"polyslam/{robot}/rays", self.rr.LineStrips2D(
            [np.stack([o, h]) for o, h in zip(origins_xy, hits_xy, strict=True)],
            colors=COLOURS["rays"], radii=0.005))

    def map(self, robot: str, own: list[np.ndarray], received: list[np.ndarray] | None) -> None:
        """Polynomials as point strips; ``received=None``: own and received not told apart."""
        rr, base = self.rr, f"polyslam/{robot}/map"
        if received is None:
            self.rec.log(f"{base}/all", rr.LineStrips2D(own, colors=COLOURS["own"], radii=0.02))
            return
        self.rec.log(f"{base}/own", rr.LineStrips2D(own, colors=COLOURS["own"], radii=0.02))
        self.rec.log(f"{base}/received", rr.LineStrips2D(received, colors=COLOURS["received"],
                                                         radii=0.02))

    def path(self, robot: str, estimate_xy: np.ndarray, true_xy: np.ndarray | None) -> None:
        rr, base = self.rr, f"polyslam/{robot}/path"
        self.rec.log(f"{base}/estimate", rr.LineStrips2D([estimate_xy], colors=COLOURS["estimate"],
                                                         radii=0.008))
        if true_xy is not None:
            self.rec.log(f"{base}/true", rr.LineStrips2D([true_xy], colors=COLOURS["true"],
                                                         radii=0.008))

    def rendezvous(self, robot: str, peer: str, xy: np.ndarray, note: str = "") -> None:
        rr, base = self.rr, f"polyslam/{robot}/rendezvous"
        self.rec.log(base, rr.Points2D([xy], colors=COLOURS["rendezvous"], radii=0.08,
                                       labels=[f"{robot}-{peer}"]))
        self.rec.log(f"{base}/events", rr.TextLog(f"{robot} met {peer}{note}", level="INFO"))

    def close(self) -> None:
        """Flush and disconnect; a viewer that never answered (no display for the spawned
        one, nobody listening at the URL) is a warning: the run itself is not affected."""
        try:
            self.rec.flush()
            self.rec.disconnect()
        except RuntimeError as err:
            log.warning("--rerun %s: the live view was not delivered (%s)", self.target,
                        str(err).strip().splitlines()[0])


def ellipse(center: np.ndarray, cov: np.ndarray, n_sigma: float = 3.0) -> np.ndarray:
    evals, evecs = np.linalg.eigh(0.5 * (cov + cov.T))
    t = np.linspace(0, 2 * np.pi, 40)
    circle = np.stack([np.cos(t), np.sin(t)], 1) * np.sqrt(np.maximum(evals, 0)) * n_sigma
    return center + circle @ evecs.T


def _strips(entries: Iterable[dict], start_pose: np.ndarray) -> list[np.ndarray]:
    from firmware_bridge.plots import polynomial_points

    return [polynomial_points(e, start_pose, step_m=0.02) for e in entries]


def _rotate_cov(cov_xy: np.ndarray, heading: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s], [s, c]])
    return rot @ cov_xy @ rot.T


# ---------------------------------------------------------------------- filters as they run
class FilterLog:
    """Logs robots' filters step by step as they run (simulation, replay, daemon), in the
    view frame: each robot's estimate is taken there through its start pose in that frame.

    Per step: pose, heading, 3σ ellipse, the rays the filter was given (from the estimated
    sensor poses), the path every ``path_every`` steps, the map every ``map_every`` steps
    (and when asked: after a rendezvous, at the end).  Own and received polynomials are told
    apart by :attr:`slam_core.slam.PolySlam.received_ids`: a landmark created from a
    teammate's polynomial is *received* while it stands; a received curve fused into one of
    our landmarks leaves it *own*; when two landmarks merge, the survivor keeps its kind."""

    def __init__(self, view: LiveView, map_every: int = 1, path_every: int = 10) -> None:
        self.view, self.map_every, self.path_every = view, map_every, path_every
        self.paths: dict[str, list[np.ndarray]] = {}
        self.true_paths: dict[str, list[np.ndarray]] = {}

    def step(self, robot: str, k: int, time_s: float, slam: PolySlam, start_pose: np.ndarray,
             ranges_m: np.ndarray | None = None, true_pose: np.ndarray | None = None,
             map_now: bool = False) -> None:
        view = self.view
        view.at(k, time_s)
        est = compose(start_pose, slam.ekf.pose)
        view.pose(robot, est, _rotate_cov(np.asarray(slam.ekf.pose_cov)[:2, :2], start_pose[2]))
        if ranges_m is not None:
            origins, hits = filter_rays(est, slam.config.sensor_poses, ranges_m)
            view.rays(robot, origins, hits)
        self.paths.setdefault(robot, []).append(est[:2])
        if true_pose is not None:
            self.true_paths.setdefault(robot, []).append(np.asarray(true_pose[:2], float))
        if k % self.path_every == 0 or map_now:
            self.log_path(robot)
        if k % self.map_every == 0 or map_now:
            self.log_map(robot, slam, start_pose)

    def finish(self, robot: str, slam: PolySlam, start_pose: np.ndarray) -> None:
        """The whole path and the final map (at the end of a run)."""
        if robot in self.paths:
            self.log_path(robot)
        self.log_map(robot, slam, start_pose)

    def log_path(self, robot: str) -> None:
        true = self.true_paths.get(robot)
        self.view.path(robot, np.array(self.paths[robot]), np.array(true) if true else None)

    def log_map(self, robot: str, slam: PolySlam, start_pose: np.ndarray) -> None:
        entries = slam.export_map()
        received = slam.received_ids
        self.view.map(robot, _strips([e for e in entries if e["id"] not in received], start_pose),
                      _strips([e for e in entries if e["id"] in received], start_pose))


def filter_rays(pose: np.ndarray, sensor_poses: Iterable[tuple[float, float, float]],
                ranges_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sensor origins (n, 2) and range end points (n, 2) of the finite ranges, from ``pose``
    (the filter's estimate, view frame)."""
    sensors = np.asarray(tuple(sensor_poses), float).reshape(-1, 3)
    z = np.asarray(ranges_m, float)
    ok = np.isfinite(z)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    sx, sy, beta = sensors[ok, 0], sensors[ok, 1], sensors[ok, 2] + pose[2]
    origins = np.stack([pose[0] + c * sx - s * sy, pose[1] + s * sx + c * sy], 1)
    return origins, origins + z[ok, None] * np.stack([np.cos(beta), np.sin(beta)], 1)


class SimulationLog:
    """``simulate --rerun``: the observer of one seed's run (``run_single(on_step=...)`` per
    robot alone, or ``TeamSimulation.run(on_step=...)``), in the world frame."""

    def __init__(self, view: LiveView, world: World, map_every: int = 1) -> None:
        self.view, self.period_s = view, world.period_s
        self.log = FilterLog(view, map_every)
        self._exchanges = 0
        self._logged_k: dict[str, int] = {}
        view.boundary(world.sample_boundary())

    def agent_step(self, agent: SimAgent, map_now: bool = False) -> None:
        k = agent.k
        self._logged_k[agent.robot_id] = k
        self.log.step(agent.robot_id, k, k * self.period_s, agent.slam, agent.spec.start_pose,
                      ranges_m=agent.ranges[k - 1] if k else None, true_pose=agent.robot.pose,
                      map_now=map_now or agent.done)

    def team_step(self, sim: TeamSimulation) -> None:
        new = sim.exchanges[self._exchanges:]
        self._exchanges = len(sim.exchanges)
        for ex in new:
            agent = sim.agents[ex.receiver]
            self.view.at(agent.k, agent.k * self.period_s)
            self.view.rendezvous(ex.receiver, ex.sender, agent.robot.pose[:2],
                                 f" at step {ex.step}: {ex.entries} polynomials in, "
                                 f"{ex.merged} fused, {ex.created} new")
        met = {ex.receiver for ex in new}
        for rid, agent in sim.agents.items():
            if agent.k != self._logged_k.get(rid) or rid in met:
                self.agent_step(agent, map_now=rid in met)


class ReplayLog:
    """``replay carmen --rerun``: the observer of one replay (``replay(on_step=...)``), in
    the log's world frame; time is the scan's log time since the robot's first scan.  The
    map is logged about 200 times per robot, whatever the log's length."""

    def __init__(self, view: LiveView, cloud_points: np.ndarray, scans: int) -> None:
        self.view = view
        self.log = FilterLog(view, map_every=max(1, scans // 200),
                             path_every=max(10, scans // 200))
        self._rendezvous = 0
        self._logged_k: dict[str, int] = {}
        view.cloud(cloud_points[:: max(1, len(cloud_points) // 20_000)])

    def team_step(self, team: TeamReplay) -> None:
        new = team.rendezvous[self._rendezvous:]
        self._rendezvous = len(team.rendezvous)
        met = {rid for rv in new for rid in rv.robots}
        for rid, agent in team.agents.items():
            k = agent.k - 1  # the scan just processed
            if k == self._logged_k.get(rid) and rid not in met:
                continue  # finished earlier: nothing new
            self._logged_k[rid] = k
            self.log.step(rid, k, agent.scans[k].timestamp_s - agent.scans[0].timestamp_s,
                          agent.slam, agent.start_pose, ranges_m=agent.ranges[k],
                          true_pose=agent.true_world_pose, map_now=rid in met or agent.done)
        for rv in new:
            for robot, peer in (rv.robots, rv.robots[::-1]):
                self.view.rendezvous(robot, peer, team.agents[robot].true_world_pose[:2],
                                     f" at scan {rv.k}: {rv.entries.get(robot, 0)} polynomials "
                                     "in")


# ---------------------------------------------------------------------- the daemon
class DaemonView:
    """``polyslam run --rerun``: after each filter step, the pose, ellipse and rays; the path and
    the map (own / received) every ``map_every`` steps (export_map costs more than a step),
    all in the robot's start frame; time is seconds since the daemon started."""

    def __init__(self, view: LiveView, robot: str, map_every: int = 10) -> None:
        self.view, self.robot = view, robot
        self.log = FilterLog(view, map_every=map_every, path_every=map_every)
        self.t0 = time.monotonic()

    def after_step(self, slam: PolySlam, ranges_m: np.ndarray | None = None) -> None:
        """``ranges_m``: what the step was given (5,), drawn as rays from the estimate."""
        self.log.step(self.robot, slam.step_count, time.monotonic() - self.t0, slam, _ORIGIN,
                      ranges_m=ranges_m)

    def close(self, slam: PolySlam) -> None:
        self.log.finish(self.robot, slam, _ORIGIN)
        self.view.close()


_ORIGIN = np.zeros(3)


class StepLogView:
    """``replay log --rerun``: the replayed filter after each step, as ``run --rerun`` logs
    it on the robot (pose, ellipse, rays; path and map every ``map_every`` steps), in the
    robot's start frame; time is the step record's wall-clock stamp since the first step.
    A step log holds the robot's own data only, so every replayed polynomial is own."""

    def __init__(self, view: LiveView, robot: str, map_every: int = 10) -> None:
        self.view, self.robot = view, robot
        self.log = FilterLog(view, map_every=map_every, path_every=map_every)
        self.t0: float | None = None

    def after_step(self, slam: PolySlam, ranges_m: np.ndarray, record: dict) -> None:
        ts = float(record.get("ts", 0.0))
        self.t0 = ts if self.t0 is None else self.t0
        self.log.step(self.robot, slam.step_count, ts - self.t0, slam, _ORIGIN,
                      ranges_m=ranges_m)

    def close(self, slam: PolySlam) -> None:
        self.log.finish(self.robot, slam, _ORIGIN)
        self.view.close()
