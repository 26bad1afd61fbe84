"""Landmark lifecycle: provisional until supported from several steps, free-space evidence
against, removal, only confirmed landmarks exchanged, kept across snapshots."""

import math
from dataclasses import replace

import numpy as np
import pytest

from slam_core import lifecycle, snapshot
from slam_core.config import SlamConfig, config_from_mapping
from slam_core.errors import ConfigError
from slam_core.polynomial import fit_polynomial
from slam_core.slam import PolySlam, StepReport
from slam_core.team.exchange import PeerLedger, map_delta_entries


def provisional_wall(slam: PolySlam, x_m: float = 1.0, half_m: float = 0.5) -> int:
    """A landmark fitted from points of the wall x1 = x_m (|x2| <= half_m), as extraction
    creates it: provisional.  Returns its slot."""
    pts = np.stack([np.full(11, x_m), np.linspace(-half_m, half_m, 11)], 1)
    fit = fit_polynomial(pts, np.ones(11), slam.config.degree)
    rep_before = slam.landmarks.count
    slam._insert(fit, StepReport(step=slam.step_count))
    assert slam.landmarks.count == rep_before + 1
    return slam.landmarks.count - 1


def test_support_counts_each_step_once_and_confirms_at_the_threshold():
    slam = PolySlam(replace(SlamConfig(), confirm_min_support=3))
    q = provisional_wall(slam)
    lm = slam.landmarks
    assert not lm.confirmed[q]
    for step in (1, 1, 1, 2):  # three rows in step 1 are one pose
        lifecycle.record_support(lm, np.array([q, q]), step, 3)
    assert lm.support[q] == 2 and not lm.confirmed[q]
    lifecycle.record_support(lm, np.array([q]), 3, 3)
    assert lm.support[q] == 3 and lm.confirmed[q]


def test_a_ray_through_a_provisional_wall_counts_against_it():
    slam = PolySlam()
    q = provisional_wall(slam)
    lm, c0 = slam.landmarks, slam.ekf.x[3:]
    origin = np.zeros((1, 2))
    ahead = np.array([0.0])
    # the reading ends on the wall: no evidence either way
    lifecycle.record_free_space(lm, c0, origin, ahead, np.array([1.0]), 0.1, step=1)
    assert lm.contradictions[q] == 0
    # the ray went on to 2 m: it crossed the wall's place; counted once per step
    for _ in range(3):
        lifecycle.record_free_space(lm, c0, np.zeros((2, 2)), np.zeros(2),
                                    np.array([2.0, 2.0]), 0.1, step=2)
    assert lm.contradictions[q] == 1
    # a ray passing beside the wall's domain, and a reading shorter than the wall: nothing
    lifecycle.record_free_space(lm, c0, origin, np.array([math.radians(60)]),
                                np.array([3.0]), 0.1, step=3)
    lifecycle.record_free_space(lm, c0, origin, ahead, np.array([0.6]), 0.1, step=4)
    assert lm.contradictions[q] == 1
    # confirmed landmarks are not tested
    lm.confirmed[q] = True
    lifecycle.record_free_space(lm, c0, origin, ahead, np.array([2.0]), 0.1, step=5)
    assert lm.contradictions[q] == 1


def test_contradicted_and_stale_provisional_landmarks_are_chosen_for_removal():
    slam = PolySlam()
    a, b, c = (provisional_wall(slam, x) for x in (1.0, 3.0, 5.0))
    lm = slam.landmarks
    lm.contradictions[a] = 2
    lm.support[a] = 1          # contradicted more than supported
    lm.contradictions[b] = 2
    lm.support[b] = 2          # a tie keeps it
    lm.confirmed[c] = True
    lm.contradictions[c] = 9   # confirmed: kept
    assert lifecycle.slots_to_remove(lm, 10, 0, True) == [a]
    assert lifecycle.slots_to_remove(lm, 10, 0, False) == []
    lm.created_step[: lm.count] = 0
    assert lifecycle.slots_to_remove(lm, 100, 50, False) == [b, a]  # descending


def test_a_contradicted_wall_leaves_the_filter_in_its_step():
    slam = PolySlam(replace(SlamConfig(), remove_contradicted=True))
    provisional_wall(slam, x_m=1.0)
    z = np.full(slam.config.n_sensors, np.nan)
    z[2] = 2.0  # the Khepera III's front sensor looks along x1, through the wall
    rep = slam.step(0.0, 0.0, z)
    assert rep.removed == 1 and slam.landmarks.count == 0 and slam.ekf.n_landmarks == 0
    # with the check off (the default) the same step keeps it
    slam = PolySlam()
    provisional_wall(slam, x_m=1.0)
    assert slam.step(0.0, 0.0, z).removed == 0 and slam.landmarks.count == 1


def test_only_confirmed_landmarks_are_exchanged():
    slam = PolySlam()
    q = provisional_wall(slam)
    slam.insert_line(np.array([0.0, 2.0]), np.array([2.0, 2.0]))  # a prior: confirmed
    entries, _ = map_delta_entries(slam, PeerLedger())
    assert [e.landmark_id for e in entries] == [int(slam.landmarks.ids[1])]
    slam.landmarks.confirmed[q] = True
    assert len(map_delta_entries(slam, PeerLedger())[0]) == 2
    everything = PolySlam(replace(SlamConfig(), exchange_confirmed_only=False))
    provisional_wall(everything)
    assert len(map_delta_entries(everything, PeerLedger())[0]) == 1


def test_lifecycle_survives_a_snapshot_and_old_snapshots_load_as_confirmed():
    slam = PolySlam()
    q = provisional_wall(slam)
    slam.insert_line(np.array([0.0, 2.0]), np.array([2.0, 2.0]))
    slam.landmarks.support[q] = 2
    slam.landmarks.contradictions[q] = 1
    plain = snapshot.slam_to_plain(slam)
    back = snapshot.slam_from_plain(plain, slam.config)
    assert back.landmarks.confirmed[:2].tolist() == [False, True]
    assert back.landmarks.support[q] == 2 and back.landmarks.contradictions[q] == 1
    old = {k: v for k, v in plain.items()
           if k.split(".")[-1] not in snapshot.LIFECYCLE_KEYS}
    assert snapshot.slam_from_plain(old, slam.config).landmarks.confirmed[:2].all()
    bad = {**plain, "lm.confirmed": np.array([2, 1], np.int8)}
    with pytest.raises(snapshot.SnapshotError, match="lm.confirmed"):
        snapshot.slam_from_plain(bad, slam.config)


@pytest.mark.parametrize("table, message", [
    ({"remove_contradicted": 1}, "expected true or false"),
    ({"verify_received": "yes"}, "verify_received: expected true or false"),
    ({"provisional_max_age_steps": -1}, "provisional_max_age_steps"),
    ({"confirm_min_support": 0}, "confirm_min_support"),
    ({"free_space_margin_m": 0.0}, "free_space_margin_m"),
    ({"nis_window_steps": 0}, "nis_window_steps"),
])
def test_lifecycle_options_are_validated(table, message):
    with pytest.raises(ConfigError, match=message):
        config_from_mapping(table, "robot.toml")


def test_lifecycle_options_parse():
    cfg = config_from_mapping({"exchange_confirmed_only": False, "provisional_max_age_steps": 60},
                              "robot.toml")
    assert cfg.exchange_confirmed_only is False and cfg.provisional_max_age_steps == 60


def received_wall(slam: PolySlam, x_m: float) -> int:
    """A wall x1 = x_m as a teammate's landmark arrives: confirmed, in ``received_ids``."""
    q = provisional_wall(slam, x_m)
    slam.landmarks.confirmed[q] = True
    slam.received_ids.add(int(slam.landmarks.ids[q]))
    return q


def test_a_received_wall_our_free_space_contradicts_leaves_unless_we_saw_it_too():
    z = np.full(SlamConfig().n_sensors, np.nan)
    z[2] = 2.0  # the front sensor looks along x1, through a wall at 1 m
    on = replace(SlamConfig(), verify_received=True)
    slam = PolySlam(on)
    received_wall(slam, x_m=1.0)
    rep = slam.step(0.0, 0.0, z)
    assert rep.removed == 1 and slam.landmarks.count == 0 and slam.ekf.n_landmarks == 0
    assert slam.received_ids == set()
    # supported once by our own readings: one of ours now, kept like any confirmed wall
    slam = PolySlam(on)
    q = received_wall(slam, x_m=1.0)
    lifecycle.record_support(slam.landmarks, np.array([q]), 0, on.confirm_min_support)
    assert slam.step(0.0, 0.0, z).removed == 0 and slam.landmarks.count == 1
    # our own confirmed walls are never tested, nor received ones with the option off
    for cfg, make in ((on, provisional_wall), (SlamConfig(), received_wall)):
        slam = PolySlam(cfg)
        q = make(slam, 1.0)
        slam.landmarks.confirmed[q] = True
        assert slam.step(0.0, 0.0, z).removed == 0 and slam.landmarks.count == 1


def test_doubted_slots_are_removed_with_more_contradictions_than_support():
    slam = PolySlam()
    a, b = provisional_wall(slam, 1.0), provisional_wall(slam, 3.0)
    lm = slam.landmarks
    lm.confirmed[[a, b]] = True
    lm.contradictions[[a, b]] = 1
    assert lifecycle.slots_to_remove(lm, 10, 0, True) == []
    assert lifecycle.slots_to_remove(lm, 10, 0, False, np.array([False, True])) == [b]


# --------------------------------------------------------------- walls are opaque
def test_a_landmark_extracted_through_a_wall_mapped_later_is_removed():
    """Multipath: a far landmark is extracted before the wall in front of it is mapped;
    once that wall is confirmed, the lines of sight from where the far one was extracted
    cross it, so the far one was never seen directly."""
    cfg = replace(SlamConfig(), reject_behind_confirmed=True)
    slam = PolySlam(cfg)
    far = provisional_wall(slam, x_m=2.5)
    beside = provisional_wall(slam, x_m=0.5, half_m=0.3)  # in front of the wall: seen
    far_id, beside_id = (int(slam.landmarks.ids[q]) for q in (far, beside))
    no_ranges = np.full(cfg.n_sensors, np.nan)
    for _ in range(10):
        slam.step(0.0, 0.0, no_ranges)
    assert slam.landmarks.count == 2  # nothing in between yet: both kept
    slam.insert_line(np.array([1.5, -1.0]), np.array([1.5, 1.0]))  # the wall, confirmed
    removed = sum(slam.step(0.0, 0.0, no_ranges).removed for _ in range(10))
    ids = set(slam.landmarks.ids[: slam.landmarks.count].tolist())
    assert removed == 1 and far_id not in ids and beside_id in ids


def test_without_the_option_a_landmark_behind_a_wall_stays():
    slam = PolySlam(replace(SlamConfig(), reject_behind_confirmed=False))
    provisional_wall(slam, x_m=2.5)
    slam.insert_line(np.array([1.5, -1.0]), np.array([1.5, 1.0]))
    no_ranges = np.full(slam.config.n_sensors, np.nan)
    assert sum(slam.step(0.0, 0.0, no_ranges).removed for _ in range(20)) == 0
    assert slam.landmarks.count == 2


def test_readings_from_behind_a_confirmed_wall_are_flagged_but_not_its_own():
    slam = PolySlam(SlamConfig())
    wall = slam.insert_line(np.array([1.0, -1.0]), np.array([1.0, 1.0]))
    lm = slam.landmarks
    origins = np.zeros((3, 2))
    phis = np.array([0.0, 0.0, math.pi])
    ranges = np.array([2.0, 0.95, 2.0])  # through the wall; short of it; away from it
    behind = lifecycle.behind_confirmed(lm, slam.ekf.c0, origins, phis, ranges, 0.1)
    assert behind.tolist() == [True, False, False]
    # the reading matched to the wall itself is not "behind" it
    mine = lifecycle.behind_confirmed(lm, slam.ekf.c0, origins, phis, ranges, 0.1,
                                      explained_by=np.array([wall, -1, -1]))
    assert mine.tolist() == [False, False, False]


def test_the_few_reading_occlusion_test_agrees_with_the_array_one():
    """behind_candidates (plain floats, occluders given) flags the readings that
    behind_confirmed flags when each reading's candidates are all opaque landmarks but its
    own: curved and straight landmarks, rays drawn around them (fixed seed)."""
    rng = np.random.default_rng(5)
    flagged = 0
    for _ in range(40):
        slam = PolySlam(SlamConfig())
        for _ in range(6):
            centre, angle = rng.uniform(-2, 2, 2), rng.uniform(0, math.pi)
            t = np.linspace(-0.6, 0.6, 11)
            bend = rng.uniform(-0.4, 0.4) * t ** 2 + rng.uniform(-0.3, 0.3) * t ** 3
            pts = centre + np.outer(t, [math.cos(angle), math.sin(angle)]) \
                + np.outer(bend, [-math.sin(angle), math.cos(angle)])
            slam._insert(fit_polynomial(pts, np.ones(11), slam.config.degree),
                         StepReport(step=0))
        lm, c0 = slam.landmarks, slam.ekf.c0
        n = lm.count
        lm.confirmed[:n] = rng.random(n) < 0.7
        boxes = lm.bounding_boxes(c0)
        k = 12
        origins = rng.uniform(-3, 3, (k, 2))
        phis = rng.uniform(-math.pi, math.pi, k)
        ranges = rng.uniform(0.05, 5.0, k)
        own = rng.integers(-1, n, k)
        expected = lifecycle.behind_confirmed(lm, c0, origins, phis, ranges, 0.05,
                                              explained_by=own, boxes=boxes)
        candidates = [[q for q in range(n) if lm.confirmed[q] and q != own[i]]
                      for i in range(k)]
        got = lifecycle.behind_candidates(lm, c0, candidates, origins.tolist(),
                                          phis.tolist(), ranges.tolist(), 0.05, boxes)
        assert got == expected.tolist()
        flagged += int(expected.sum())
    assert flagged > 20  # the case is exercised, not only "nothing behind"


def test_the_lines_of_sight_end_where_curve_points_puts_them():
    """sight_points (all landmarks at once) gives the middle three of each landmark's
    five curve_points, to the bit: the wall check's decisions do not depend on it."""
    rng = np.random.default_rng(8)
    slam = PolySlam(SlamConfig())
    for _ in range(8):
        angle = rng.uniform(0, math.pi)
        t = np.linspace(-rng.uniform(0.1, 1.0), rng.uniform(0.1, 1.0), 11)
        pts = rng.uniform(-2, 2, 2) + np.outer(t, [math.cos(angle), math.sin(angle)]) \
            + np.outer(rng.uniform(-0.3, 0.3) * t ** 2, [-math.sin(angle), math.cos(angle)])
        slam._insert(fit_polynomial(pts, np.ones(11), slam.config.degree), StepReport(step=0))
    lm, c0 = slam.landmarks, slam.ekf.c0
    slots = list(range(lm.count))[::-1]  # any order
    assert len(slots) >= 4 and {int(lm.axis[q]) for q in slots} == {0, 1}  # both axes
    expected = np.stack([lm.curve_points(q, slam.ekf.x[3 + q], 5)[1:4] for q in slots])
    assert np.array_equal(lm.sight_points(slots, c0), expected)


def test_where_a_landmark_was_seen_from_survives_a_snapshot():
    """A restored filter removes the same phantom as one that never stopped (the daemon
    resumes from snapshots, and its step log's replay must give the same map)."""
    cfg = replace(SlamConfig(), reject_behind_confirmed=True)
    slam = PolySlam(cfg)
    slam.ekf.pose[:2] = (0.2, -0.1)  # where the robot is when it extracts the far one
    far = provisional_wall(slam, x_m=2.5)
    np.testing.assert_array_equal(slam.landmarks.seen_from[far], (0.2, -0.1))
    plain = snapshot.slam_to_plain(slam)
    back = snapshot.slam_from_plain(plain, cfg)
    np.testing.assert_array_equal(back.landmarks.seen_from[far], (0.2, -0.1))
    no_ranges = np.full(cfg.n_sensors, np.nan)
    for filt in (slam, back):
        filt.insert_line(np.array([1.5, -1.0]), np.array([1.5, 1.0]))
        assert sum(filt.step(0.0, 0.0, no_ranges).removed for _ in range(10)) == 1
    # a snapshot from before seen_from existed loads with it unknown (nan): never tested
    old = {k: v for k, v in plain.items() if k != "lm.seen_from"}
    assert np.isnan(snapshot.slam_from_plain(old, cfg).landmarks.seen_from[far]).all()
