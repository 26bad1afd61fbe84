"""The paper's team experiment in one process: every robot its own filter and frame, the
rendezvous exchange through an in-process link that encodes, counts and decodes every
message exactly as the radio link would carry it.

Per step: every robot moves and runs its filter step; then every pair checks mutual
detection (range and line of sight, :mod:`mock_hw.detector`).  A rendezvous opens when two
robots see each other and did not in the previous step (one exchange per contact):

    j -> l  Hello(pose_j, P_j, d, alpha_jl)        l -> j  Hello(pose_l, P_l, d, alpha_lj)
    j -> l  MapDelta(new/changed since last time)  l -> j  MapDelta(...)
    each receiver: T = T_j,j0 T_l,j T_l,l0^-1, integrate, then Ack
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from firmware_bridge.simulation import RobotRun, SimAgent, attach_dead_reckoning, dead_reckoning
from mock_hw.detector import DetectorModel, detect
from mock_hw.world import World
from slam_core import metrics
from slam_core.config import SlamConfig
from slam_core.geometry import transform_points
from slam_core.team import wire
from slam_core.team.baselines import occupancy_grid, occupancy_grid_bytes, raw_points_bytes
from slam_core.team.exchange import PeerLedger, integrate_map_delta, map_delta_entries, mark_sent
from slam_core.team.transform import frame_transform


@dataclass
class LinkCounters:
    bytes_sent: int = 0
    bytes_received: int = 0
    messages_sent: int = 0
    messages_received: int = 0
    rendezvous: int = 0


class InProcessLink:
    """Delivers team messages between robots as bytes, counting them."""

    def __init__(self, robot_ids: list[str]) -> None:
        self.counters = {rid: LinkCounters() for rid in robot_ids}

    def send(self, sender: str, receiver: str, msg: wire.Message) -> wire.Message:
        data = wire.encode(msg)
        self.counters[sender].bytes_sent += len(data)
        self.counters[sender].messages_sent += 1
        self.counters[receiver].bytes_received += len(data)
        self.counters[receiver].messages_received += 1
        return wire.decode(data)


@dataclass
class Exchange:
    """One direction of one rendezvous: ``sender``'s map delta to ``receiver``."""

    step: int
    sender: str
    receiver: str
    entries: int
    delta_bytes: int
    raw_points_bytes: int
    grid_bytes: int
    """zlib'ed ternary (unknown/free/occupied) 5 cm grid of the sender's mapped area."""
    grid_probability_bytes: int
    """zlib'ed int8 occupancy-probability 5 cm grid (ROS OccupancyGrid style)."""
    fitted: int
    merged: int
    created: int


@dataclass
class TeamRun:
    seed: int
    runs: dict[str, RobotRun]
    counters: dict[str, LinkCounters]
    exchanges: list[Exchange] = field(default_factory=list)
    received_ids: dict[str, set[int]] = field(default_factory=dict)
    """robot -> ids of the landmarks a teammate's polynomials created in its map (a later
    merge may have removed some of them from the map)."""


def _hello(agent: SimAgent, peer: str, seq: int, det, model: DetectorModel) -> wire.Hello:
    slam = agent.slam
    return wire.Hello(sender_id=agent.robot_id, peer_id=peer, seq=seq, step=agent.k,
                      time_s=agent.k * agent.world.period_s,
                      pose=tuple(float(v) for v in slam.ekf.pose),
                      pose_cov=wire.cov_to_upper(0.5 * (slam.ekf.pose_cov + slam.ekf.pose_cov.T)),
                      range_m=det.range_m, bearing_rad=det.bearing_rad,
                      range_std_m=model.range_std_m, bearing_std_rad=model.bearing_std_rad,
                      wants_map=True)


class TeamSimulation:
    def __init__(self, world: World, seed: int, config: SlamConfig | None = None,
                 exchange: bool = True, detector: DetectorModel | None = None,
                 max_sag_m: float = 0.005, forward: bool = True) -> None:
        self.world = world
        self.seed = seed
        self.exchange_enabled = exchange
        self.detector = detector or DetectorModel(range_m=world.detection_range_m)
        self.max_sag_m = max_sag_m
        self.forward = forward
        """Forward what a robot learned from others at its next rendezvous."""
        self.agents = {r.robot_id: SimAgent(world, r.robot_id, seed, config)
                       for r in world.robots}
        self.link = InProcessLink(list(self.agents))
        self.ledgers: dict[tuple[str, str], PeerLedger] = {}
        self.last_exchange_step: dict[tuple[str, str], int] = {}
        self.in_contact: set[tuple[str, str]] = set()
        self.exchanges: list[Exchange] = []
        self._rng = np.random.default_rng([seed, 10_000])
        self._seq = dict.fromkeys(self.agents, 0)
        self.received_ids: dict[str, set[int]] = {rid: set() for rid in self.agents}

    def next_seq(self, rid: str) -> int:
        self._seq[rid] += 1
        return self._seq[rid]

    def run(self, on_step: Callable[[TeamSimulation], None] | None = None) -> TeamRun:
        """Every step of the world; ``on_step(self)`` after each (the live view)."""
        for _ in range(self.world.steps):
            for agent in self.agents.values():
                if not agent.done:
                    agent.step()
            if self.exchange_enabled:
                self.check_rendezvous()
            if on_step is not None:
                on_step(self)
        runs = {rid: a.finish() for rid, a in self.agents.items()}
        return TeamRun(seed=self.seed, runs=runs, counters=self.link.counters,
                       exchanges=self.exchanges, received_ids=self.received_ids)

    def check_rendezvous(self) -> None:
        for j, l in itertools.combinations(sorted(self.agents), 2):
            a_j, a_l = self.agents[j], self.agents[l]
            det_jl = detect(self.world, self.detector, a_j.robot.pose, a_l.robot.pose, self._rng)
            det_lj = detect(self.world, self.detector, a_l.robot.pose, a_j.robot.pose, self._rng)
            pair = (j, l)
            if det_jl is None or det_lj is None:
                self.in_contact.discard(pair)
                continue
            if pair not in self.in_contact:
                self.rendezvous(a_j, a_l, det_jl, det_lj)
            self.in_contact.add(pair)

    def rendezvous(self, a_j: SimAgent, a_l: SimAgent, det_jl, det_lj) -> None:
        link, model = self.link, self.detector
        j, l = a_j.robot_id, a_l.robot_id
        hello_j = link.send(j, l, _hello(a_j, l, self.next_seq(j), det_jl, model))
        hello_l = link.send(l, j, _hello(a_l, j, self.next_seq(l), det_lj, model))
        # both deltas are taken before either map changes
        outgoing = []
        for src, dst, hello_dst in ((a_l, a_j, hello_j), (a_j, a_l, hello_l)):
            ledger = self.ledgers.setdefault((src.robot_id, dst.robot_id), PeerLedger())
            entries, removed = map_delta_entries(src.slam, ledger, peer_id=dst.robot_id,
                                                 forward=self.forward)
            delta = wire.MapDelta(sender_id=src.robot_id, seq=self.next_seq(src.robot_id),
                                  rendezvous_id=hello_dst.seq, entries=entries, removed=removed)
            outgoing.append((src, dst, ledger, delta))
        for src, dst, ledger, delta in outgoing:
            self.deliver(src, dst, ledger, delta, hello_src=hello_l if src is a_l else hello_j,
                         hello_dst=hello_j if src is a_l else hello_l)
        for agent in (a_j, a_l):
            self.link.counters[agent.robot_id].rendezvous += 1
            agent.record()

    def deliver(self, src: SimAgent, dst: SimAgent, ledger: PeerLedger, delta: wire.MapDelta,
                hello_src: wire.Hello, hello_dst: wire.Hello) -> None:
        size = len(wire.encode(delta))
        received = self.link.send(src.robot_id, dst.robot_id, delta)
        slam = dst.slam
        transform = frame_transform(
            slam.ekf.pose.copy(), np.array(hello_src.pose), hello_dst.range_m,
            hello_dst.bearing_rad, hello_src.bearing_rad, slam.ekf.pose_cov.copy(),
            hello_src.pose_cov_matrix(), self.detector.covariance())
        before = set(slam.landmarks.ids[:slam.landmarks.count].tolist())
        report = integrate_map_delta(slam, received, transform, hello_src.pose_cov_matrix(),
                                     self.detector.covariance(), max_sag_m=self.max_sag_m,
                                     receiver_id=dst.robot_id)
        self.received_ids[dst.robot_id] |= (
            set(slam.landmarks.ids[:slam.landmarks.count].tolist()) - before)
        ack = wire.Ack(sender_id=dst.robot_id, acked_seq=received.seq,
                       applied=min(report.received, wire.MAX_APPLIED))
        self.link.send(dst.robot_id, src.robot_id, ack)
        mark_sent(ledger, delta.entries, delta.removed)
        key = (src.robot_id, dst.robot_id)
        since = self.last_exchange_step.get(key, 0)
        self.last_exchange_step[key] = src.k
        n_points = int(np.count_nonzero(np.isfinite(src.ranges[since:src.k])))
        grids = [occupancy_grid(src.est_poses[1:src.k + 1], src.ranges[:src.k],
                                np.array(src.slam.config.sensor_poses),
                                max_range_m=src.slam.config.max_range_m, kind=kind)[0]
                 for kind in ("ternary", "probability")]
        self.exchanges.append(Exchange(
            step=src.k, sender=src.robot_id, receiver=dst.robot_id, entries=len(delta.entries),
            delta_bytes=size, raw_points_bytes=raw_points_bytes(n_points),
            grid_bytes=occupancy_grid_bytes(grids[0]),
            grid_probability_bytes=occupancy_grid_bytes(grids[1]), fitted=report.fitted,
            merged=report.merged, created=report.created))


def run_team(world: World, seed: int, config: SlamConfig | None = None,
             exchange: bool = True,
             on_step: Callable[[TeamSimulation], None] | None = None) -> TeamRun:
    return TeamSimulation(world, seed, config, exchange=exchange).run(on_step)


def seen_by_both(world: World, hits_a: np.ndarray, hits_b: np.ndarray,
                 near_m: float = 0.1) -> tuple[np.ndarray, np.ndarray] | None:
    """The boundary sampled every 1 cm and the mask of the samples both robots observed (a
    true ray hit of each within ``near_m``); None when one robot hit nothing."""
    boundary = world.boundary_points(0.01)
    seen = np.ones(len(boundary), bool)
    for hits in (hits_a, hits_b):
        pts = hits.reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if not len(pts):
            return None
        d, _ = cKDTree(pts).query(boundary)
        seen &= d <= near_m
    return boundary, seen


def _world_map_points(run: RobotRun) -> np.ndarray:
    pts = metrics.map_points(run.map, lambda p: transform_points(run.true_start_pose, p))
    return np.vstack(pts) if pts else np.empty((0, 2))


def common_part_scores(run: RobotRun, world: World, hits_a: np.ndarray, hits_b: np.ndarray,
                       near_m: float = 0.1, within_m: float = 0.05) -> tuple[float, float]:
    """(nu, coverage) restricted to the boundary both robots observed.

    The boundary is sampled every 1 cm; a sample counts as *seen by both* when a true ray
    hit of each robot lies within ``near_m`` of it.  nu: mean distance to the boundary of
    the map points whose nearest boundary sample is seen by both (nan when none);
    coverage: fraction of the seen-by-both samples with a map point within ``within_m``.
    """
    seen_mask = seen_by_both(world, hits_a, hits_b, near_m)
    if seen_mask is None:
        return float("nan"), float("nan")
    boundary, seen = seen_mask
    if not seen.any():
        return float("nan"), float("nan")
    pts = _world_map_points(run)
    if not len(pts):
        return float("nan"), 0.0
    d, idx = cKDTree(boundary).query(pts)
    on_common = seen[idx]
    nu = float(d[on_common].mean()) if on_common.any() else float("nan")
    return nu, metrics.coverage(pts, boundary[seen], within_m)


def common_part_split(team: RobotRun, single: RobotRun, world: World, hits_a: np.ndarray,
                      hits_b: np.ndarray, near_m: float = 0.1, within_m: float = 0.05
                      ) -> dict[str, float]:
    """The common part (:func:`common_part_scores`) split by what the robot mapped alone:
    ``own_team``/``own_single``: nu of each map's points over the samples the robot's map
    *alone* covers (within ``within_m``): there the team map holds the robot's own
    evidence, and the exchange should not make it worse; ``rest_team``: nu of the team
    map's points over the other common samples (mostly received curves), and
    ``rest_share`` the fraction of the team map's common points that lie there."""
    nan = float("nan")
    out = {"own_team": nan, "own_single": nan, "rest_team": nan, "rest_share": nan}
    seen_mask = seen_by_both(world, hits_a, hits_b, near_m)
    if seen_mask is None:
        return out
    boundary, seen = seen_mask
    alone, with_team = _world_map_points(single), _world_map_points(team)
    if not len(alone) or not len(with_team):
        return out
    tree = cKDTree(boundary)
    covered = cKDTree(alone).query(boundary)[0] <= within_m
    for key, pts in (("own_single", alone), ("own_team", with_team)):
        d, idx = tree.query(pts)
        on = seen[idx] & covered[idx]
        out[key] = float(d[on].mean()) if on.any() else nan
    d, idx = tree.query(with_team)
    rest = seen[idx] & ~covered[idx]
    if rest.any():
        out["rest_team"] = float(d[rest].mean())
    if seen[idx].any():
        out["rest_share"] = float(np.count_nonzero(rest) / np.count_nonzero(seen[idx]))
    return out


@dataclass
class TeamJob:
    """A team run and, for comparison, every robot alone, from the same seed."""

    team: TeamRun
    single: dict[str, RobotRun]
    common_error: dict[str, dict[str, float]]
    """robot -> {"team", "single"}: nu on the boundary part it and its rendezvous peer saw;
    its coverage; and that part split by what the robot mapped alone
    (:func:`common_part_split`: ``own_team``, ``own_single``, ``rest_team``,
    ``rest_share``)."""


def run_team_job(job: tuple[World, int, SlamConfig | None],
                 on_step: Callable[[TeamSimulation], None] | None = None) -> TeamJob:
    """``on_step`` watches the team run (not the robots alone, nor dead reckoning)."""
    world, seed, config = job
    team = run_team(world, seed, config, exchange=True, on_step=on_step)
    single = {rid: a_run for rid, a_run in run_team(world, seed, config, exchange=False)
              .runs.items()}
    for rid in team.runs:
        baseline = dead_reckoning(world, rid, seed, config)
        attach_dead_reckoning(team.runs[rid], baseline)
        attach_dead_reckoning(single[rid], baseline)
    common: dict[str, dict[str, float]] = {}
    peers: dict[str, set[str]] = {}
    for ex in team.exchanges:
        peers.setdefault(ex.receiver, set()).add(ex.sender)
    for rid, others in peers.items():
        for other in sorted(others)[:1]:
            hits_a, hits_b = single[rid].hits_world, single[other].hits_world
            nu_team, cov_team = common_part_scores(team.runs[rid], world, hits_a, hits_b)
            nu_single, cov_single = common_part_scores(single[rid], world, hits_a, hits_b)
            common[rid] = {"peer": other, "team": nu_team, "single": nu_single,
                           "coverage_team": cov_team, "coverage_single": cov_single,
                           **common_part_split(team.runs[rid], single[rid], world, hits_a,
                                               hits_b)}
    return TeamJob(team=team, single=single, common_error=common)


def run_team_jobs(world: World, seeds: range, config: SlamConfig | None = None,
                  workers: int | None = None):
    """Team jobs over all cores; yields :class:`TeamJob` in seed order."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    jobs = [(world, s, config) for s in seeds]
    workers = workers or os.cpu_count() or 1
    if workers == 1 or len(jobs) == 1:
        yield from map(run_team_job, jobs)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(run_team_job, jobs)
