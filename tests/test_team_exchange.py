"""Rendezvous exchange: deltas, and teammates' maps folded in from unknown frames."""

import math

import numpy as np
import pytest

from slam_core.geometry import compose, inverse, transform_points
from slam_core.slam import PolySlam
from slam_core.team import wire
from slam_core.team.exchange import (
    PeerLedger,
    integrate_map_delta,
    map_delta_entries,
    mark_sent,
)
from slam_core.team.transform import detection_between, frame_transform

DET_COV = np.diag([0.02**2, math.radians(1) ** 2, math.radians(1) ** 2])


def add_wall(slam: PolySlam, a: np.ndarray, b: np.ndarray, var: float = 1e-4) -> None:
    """Insert the straight wall a-b (in the slam's own frame) as an exact landmark."""
    slam.insert_line(a, b, var)


def map_points_world(slam: PolySlam, frame_pose: np.ndarray) -> list[np.ndarray]:
    out = []
    for slot in range(slam.landmarks.count):
        pts = slam.landmarks.curve_points(slot, slam.ekf.x[3 + slot], 30)
        out.append(transform_points(frame_pose, pts))
    return out


def seg_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    e = b - a
    s = np.clip(((points - a) @ e) / (e @ e), 0, 1)
    return np.hypot(*(points - (a + s[:, None] * e)).T)


def test_second_exchange_sends_only_the_delta():
    slam = PolySlam()
    add_wall(slam, np.array([0.0, 1.0]), np.array([2.0, 1.0]))
    add_wall(slam, np.array([3.0, 0.0]), np.array([3.0, 2.0]))
    ledger = PeerLedger()
    entries, removed = map_delta_entries(slam, ledger)
    assert len(entries) == 2 and removed == ()
    mark_sent(ledger, entries, removed)
    assert map_delta_entries(slam, ledger) == ((), ())
    # one landmark changes shape, one is added, one is removed
    slam.landmarks.revision[0] += 1
    add_wall(slam, np.array([0.0, -1.0]), np.array([2.0, -1.0]))
    entries, removed = map_delta_entries(slam, ledger)
    assert sorted(e.landmark_id for e in entries) == [1, 3]
    mark_sent(ledger, entries, removed)
    moved = slam.ekf.remove_landmark(1)
    slam.landmarks.pop(1, moved)
    entries, removed = map_delta_entries(slam, ledger)
    assert entries == () and removed == (2,)


def test_a_full_map_of_40_polynomials_fits_in_2_kb():
    slam = PolySlam()
    for i in range(40):
        add_wall(slam, np.array([i * 1.0, 0.0]), np.array([i * 1.0 + 0.8, 0.1]))
    entries, removed = map_delta_entries(slam, PeerLedger())
    data = wire.encode(wire.MapDelta(sender_id="r2", seq=1, rendezvous_id=1, entries=entries,
                                     removed=removed))
    assert len(data) <= 2048


@pytest.mark.parametrize("seed", range(8))
def test_random_unknown_frames_give_a_correct_merged_map(seed):
    rng = np.random.default_rng(seed)
    # true start frames of j and l in the world, unknown to both robots
    start_j = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    start_l = np.array([*rng.uniform(-3, 3, 2), rng.uniform(-math.pi, math.pi)])
    # both robots are now near the world origin and see each other
    now_j = np.array([0.0, 0.0, rng.uniform(-math.pi, math.pi)])
    now_l = np.array([*rng.uniform(0.5, 1.2, 2), rng.uniform(-math.pi, math.pi)])
    wall_a, wall_b = np.array([-1.0, 2.0]), np.array([2.0, 2.5])     # seen by l only
    other_a, other_b = np.array([-2.0, -1.0]), np.array([-2.0, 1.5])  # seen by j only
    slam_j, slam_l = PolySlam(), PolySlam()
    to_j, to_l = inverse(start_j), inverse(start_l)
    add_wall(slam_j, *(transform_points(to_j, np.array([other_a, other_b]))))
    add_wall(slam_l, *(transform_points(to_l, np.array([wall_a, wall_b]))))
    slam_j.ekf.pose[:] = compose(to_j, now_j)
    slam_l.ekf.pose[:] = compose(to_l, now_l)
    d, a_jl, a_lj = detection_between(now_j, now_l)
    T = frame_transform(slam_j.ekf.pose.copy(), slam_l.ekf.pose.copy(), d, a_jl, a_lj,
                        slam_j.ekf.pose_cov.copy(), slam_l.ekf.pose_cov.copy(), DET_COV)
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    delta = wire.decode(wire.encode(wire.MapDelta("l", 1, 1, entries, ())))
    report = integrate_map_delta(slam_j, delta, T, slam_l.ekf.pose_cov.copy(), DET_COV)
    assert report.created >= 1
    curves = map_points_world(slam_j, start_j)
    # j's own wall is still where it was; l's wall now appears in the right place
    assert any(seg_distance(c, other_a, other_b).max() < 0.01 for c in curves)
    assert any(seg_distance(c, wall_a, wall_b).max() < 0.01 for c in curves)
    # covariance of the inserted landmarks stays a valid covariance
    assert np.linalg.eigvalsh(slam_j.ekf.P).min() > 0


def test_overlapping_received_polynomial_is_fused_not_duplicated():
    slam_j, slam_l = PolySlam(), PolySlam()
    add_wall(slam_j, np.array([0.0, 1.0]), np.array([2.0, 1.0]))
    # l stands 1 m ahead of j with the same heading (it sees j right behind it), so l's
    # frame is j's shifted by 1 m: l's wall (0..2, 1.01) is j's (1..3, 1.01), overlapping
    add_wall(slam_l, np.array([0.0, 1.01]), np.array([2.0, 1.01]))
    T = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, math.pi, np.eye(3) * 1e-6,
                        np.eye(3) * 1e-6, DET_COV)
    np.testing.assert_allclose(T.pose, [1.0, 0.0, 0.0], atol=1e-12)
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    report = integrate_map_delta(slam_j, wire.MapDelta("l", 1, 1, entries, ()), T,
                                 np.eye(3) * 1e-6, DET_COV)
    assert report.merged == 1 and report.created >= 1
    # j's landmark keeps its domain; the rest of l's wall continues it, not overlapping
    np.testing.assert_allclose(slam_j.landmarks.domain[0], [0.0, 2.0])
    covered = np.zeros(301, bool)
    for slot in range(slam_j.landmarks.count):
        lo, hi = slam_j.landmarks.domain[slot]
        if slot:
            assert lo > 1.85
        covered |= (np.linspace(0, 3, 301) >= lo - 0.02) & (np.linspace(0, 3, 301) <= hi + 0.02)
        pts = slam_j.landmarks.curve_points(slot, slam_j.ekf.x[3 + slot], 20)
        assert np.abs(pts[:, 1] - 1.005).max() < 0.02
    assert covered.all()


@pytest.mark.parametrize("length_m, inserted", [(0.18, False), (0.3, True)])
def test_a_received_piece_shorter_than_the_minimum_is_not_inserted(length_m, inserted):
    """A teammate's wall over boundary we have not mapped is inserted only when at least
    new_min_length_m (0.2 m) long; new_min_length_m=0 inserts the short one too."""
    slam_l = PolySlam()
    slam_l.insert_line(np.array([0.0, 1.0]), np.array([length_m, 1.0]), 1e-4)
    entries, _ = map_delta_entries(slam_l, PeerLedger())
    T = frame_transform(np.zeros(3), np.zeros(3), 1.0, 0.0, math.pi, np.eye(3) * 1e-8,
                        np.eye(3) * 1e-8, np.diag([1e-8] * 3))
    for min_length_m, expect in ((0.2, inserted), (0.0, True)):
        slam_j = PolySlam()
        report = integrate_map_delta(slam_j, wire.MapDelta("l", 1, 1, entries, ()), T,
                                     np.eye(3) * 1e-8, np.diag([1e-8] * 3), align=False,
                                     new_min_length_m=min_length_m)
        assert (report.created, report.short) == ((1, 0) if expect else (0, 1))
        assert slam_j.landmarks.count == report.created


def test_a_team_of_linear_filters_exchanges_maps():
    """[slam] degree = 1 (measured in session 7): the wire carries cubics, and a lower
    degree travels with zero leading terms (it was a ValueError at the first rendezvous);
    the paper arena's r2 and r3 meet, exchange and fuse."""
    from firmware_bridge.team_simulation import TeamSimulation
    from mock_hw.world import load_world
    from slam_core.config import SlamConfig
    from slam_core.team.exchange import PeerLedger, map_delta_entries

    sim = TeamSimulation(load_world("paper-ideal"), 0, SlamConfig(degree=1))
    team = sim.run()
    assert team.counters["r2"].rendezvous == team.counters["r3"].rendezvous == 1
    assert team.received_ids["r2"] and team.received_ids["r3"]
    entries, _ = map_delta_entries(sim.agents["r3"].slam, PeerLedger())
    assert entries and all(len(e.shape) == 3 and e.shape[:2] == (0.0, 0.0) for e in entries)


def test_a_team_refuses_a_degree_the_wire_cannot_carry():
    from slam_core.errors import ConfigError

    wire.check_degree(3, "cfg.toml")
    with pytest.raises(ConfigError, match=r"cfg.toml: slam.degree: .* degree <= 3 .*got 4"):
        wire.check_degree(4, "cfg.toml")
