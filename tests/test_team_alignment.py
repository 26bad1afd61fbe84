"""Map-to-map alignment of a teammate's polynomials with one's own (slam_core.team.alignment)."""

import math
from dataclasses import replace

import numpy as np

from slam_core.slam import PolySlam
from slam_core.team.alignment import align_maps
from slam_core.team.transform import frame_transform

TINY = np.eye(3) * 1e-8
DET = np.diag([0.02**2, math.radians(1.0) ** 2, math.radians(1.0) ** 2])


def _walls(slam: PolySlam, walls) -> None:
    for a, b in walls:
        slam.insert_line(np.array(a, float), np.array(b, float), 1e-4)
    slam.ekf.P[:3, :3] = TINY


def _transform_off_by(error: np.ndarray):
    """T_l0,j0 of two coinciding frames (the truth is the identity), its pose off by
    ``error``, with the covariance of a 2 cm / 1 deg / 1 deg detection."""
    true = frame_transform(np.zeros(3), np.array([1.0, 0.0, math.pi]), 1.0, 0.0, 0.0,
                           TINY, TINY, DET)
    pose = np.array(true.pose) + error
    pose.flags.writeable = False
    return replace(true, pose=pose)


def _chains(walls) -> list[np.ndarray]:
    out = []
    for a, b in walls:
        t = np.linspace(0.0, 1.0, 30)[:, None]
        out.append(np.array(a, float) + t * (np.array(b, float) - np.array(a, float)))
    return out


ROOM = [((0.0, 2.0), (3.0, 2.0)), ((3.0, -1.0), (3.0, 2.0)), ((0.0, -1.0), (3.0, -1.0))]


def test_a_corner_pins_the_transform_down():
    own, error = PolySlam(), np.array([0.06, -0.04, math.radians(1.5)])
    _walls(own, ROOM)
    T = _transform_off_by(error)
    refined, report = align_maps(T, _chains(ROOM), own, [1e-4] * 3, 1e-8)
    assert report.applied and report.constrained_dof == 3
    before = np.abs(error)
    after = np.abs(np.array(refined.pose) - (np.array(T.pose) - error))
    after[2] = abs(math.remainder(after[2], 2 * math.pi))
    # the heading is what the angle rows know best; the offsets (1 cm walls on both sides)
    # weigh about as much as the detection's 2 cm, so the shift is a compromise
    assert after[2] < 0.1 * before[2] and np.all(after[:2] < 0.5 * before[:2]), (before, after)
    assert refined.cov[2, 2] < 0.25 * T.cov[2, 2]  # the angle rows know the heading


def test_parallel_walls_do_not_slide_the_transform_along_them():
    walls = [ROOM[0], ROOM[2]]  # two walls along x1: the slide along x1 is not observed
    own, error = PolySlam(), np.array([0.08, 0.05, math.radians(1.0)])
    _walls(own, walls)
    T = _transform_off_by(error)
    refined, report = align_maps(T, _chains(walls), own, [1e-4] * 2, 1e-8)
    assert report.applied and report.constrained_dof < 3
    shift = np.array(refined.pose) - np.array(T.pose)
    truth_shift = -error
    assert abs(shift[2] - truth_shift[2]) < 0.3 * abs(truth_shift[2])
    # the slide along the walls stays the detection's (a lever arm moves it a little)
    assert abs(shift[0]) < 0.2 * abs(truth_shift[0])


def test_no_overlap_or_a_contradicting_map_is_refused():
    own = PolySlam()
    _walls(own, ROOM)
    T = _transform_off_by(np.zeros(3))
    far = [((10.0, 10.0), (12.0, 10.0))]
    refined, report = align_maps(T, _chains(far), own, [1e-4], 1e-8)
    assert not report.applied and refined is T
    # a received room 10 cm and 6 deg off everything ours says, with a tight prior: the
    # correction it asks for is implausible under the detection
    tight = replace(T, cov=T.cov * 1e-4)
    moved = [((a[0] + 0.1, a[1]), (b[0] + 0.1, b[1])) for a, b in ROOM]
    refined, report = align_maps(tight, _chains(moved), own, [1e-4] * 3, 1e-8)
    assert not report.applied and refined is tight
