"""The paper's team experiment in one process: rendezvous, bytes, maps."""

import numpy as np
import pytest

from firmware_bridge.team_simulation import TeamSimulation, run_team_job
from mock_hw.world import load_world


@pytest.fixture(scope="module")
def jobs():
    world = load_world("paper-ideal")
    return [run_team_job((world, seed, None)) for seed in range(6)]


def test_r2_and_r3_meet_once_and_r1_never(jobs):
    for job in jobs:
        c = job.team.counters
        assert (c["r1"].rendezvous, c["r2"].rendezvous, c["r3"].rendezvous) == (0, 1, 1)
        assert c["r1"].bytes_sent == c["r1"].bytes_received == 0


def test_bytes_are_counted_on_both_ends_and_exchanges_are_small(jobs):
    for job in jobs:
        c = job.team.counters
        assert c["r2"].bytes_sent == c["r3"].bytes_received > 0
        assert c["r3"].bytes_sent == c["r2"].bytes_received > 0
        for ex in job.team.exchanges:
            assert ex.delta_bytes <= 2048
            assert ex.raw_points_bytes > 4 * ex.delta_bytes
            assert ex.entries > 0 and ex.fitted > 0


def test_exchange_grows_the_map_without_ruining_it(jobs):
    for rid in ("r2", "r3"):
        team_cov = np.mean([j.team.runs[rid].coverage for j in jobs])
        alone_cov = np.mean([j.single[rid].coverage for j in jobs])
        assert team_cov > alone_cov + 0.05, rid
        # a teammate's curves carry its map error and the rendezvous transform's: the team
        # map is worse than the map alone (100 runs: 0.028 -> 0.039 m for r2), but not
        # ruined.  Over 6 seeds the mean of either has a standard error of ~0.008 m.
        team_nu = np.mean([j.team.runs[rid].map_error_m for j in jobs])
        alone_nu = np.mean([j.single[rid].map_error_m for j in jobs])
        assert team_nu < 2.0 * alone_nu, (rid, team_nu, alone_nu)
    # r1 meets no one: its team run is its single run
    for job in jobs:
        np.testing.assert_array_equal(job.team.runs["r1"].est_poses,
                                      job.single["r1"].est_poses)


def test_team_run_is_deterministic():
    world = load_world("paper-ideal")
    a = TeamSimulation(world, 5).run()
    b = TeamSimulation(world, 5).run()
    assert a.runs["r3"].map == b.runs["r3"].map
    assert a.counters["r3"].bytes_sent == b.counters["r3"].bytes_sent


def test_common_part_split_tells_own_evidence_from_received_curves():
    """A team map = the alone map (exact, on the first half of a wall) + a curve 4 cm off
    over the second half: the own part scores as alone, the rest as the received curve."""
    from types import SimpleNamespace

    from firmware_bridge.team_simulation import common_part_split
    from slam_core.slam import PolySlam

    world = load_world("paper-ideal")
    seg = max(world.segments, key=lambda s: np.hypot(s[2] - s[0], s[3] - s[1]))
    a, b = seg[:2], seg[2:]
    mid = 0.5 * (a + b)
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.hypot(*(b - a))
    alone, team = PolySlam(), PolySlam()
    alone.insert_line(a, mid)
    team.insert_line(a, mid)
    team.insert_line(mid + 0.04 * normal, b + 0.04 * normal)

    def run(slam):
        return SimpleNamespace(map=slam.export_map(), true_start_pose=np.zeros(3))

    hits = np.linspace(a, b, 400)[:, None, :]  # both robots saw the whole wall
    out = common_part_split(run(team), run(alone), world, hits, hits)
    assert out["own_single"] < 0.002 and out["own_team"] < 0.002
    assert abs(out["rest_team"] - 0.04) < 0.005
    assert 0.4 < out["rest_share"] < 0.6
    same = common_part_split(run(alone), run(alone), world, hits, hits)
    assert same["own_team"] == same["own_single"]
