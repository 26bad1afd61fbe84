"""Map-to-map alignment of a teammate's polynomials with one's own (slam_core.team.alignment)."""

import copy
import math
from dataclasses import replace

import numpy as np

from slam_core import geometry
from slam_core.slam import PolySlam
from slam_core.team import alignment
from slam_core.team.alignment import align_maps, align_maps_stepwise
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


# --- the same alignment in bounded units (issue 11: the control loop's period) ----------


def _random_room(rng: np.random.Generator):
    """Our map of 1-3 walls of ROOM (ends jittered), the received walls, and a transform
    off by a few cm and about a degree."""
    walls = [ROOM[i] for i in sorted(rng.choice(3, size=int(rng.integers(1, 4)),
                                                replace=False))]
    own = PolySlam()
    _walls(own, [(np.array(a) + rng.normal(0.0, 0.01, 2), b) for a, b in walls])
    error = rng.normal(0.0, [0.05, 0.05, math.radians(1.0)])
    return own, _chains(walls), _transform_off_by(error)


def _same_alignment(a, b) -> bool:
    (ta, ra), (tb, rb) = a, b
    nan_equal = all(x == y or (math.isnan(x) and math.isnan(y))
                    for x, y in ((ra.rms_before_m, rb.rms_before_m),
                                 (ra.rms_after_m, rb.rms_after_m)))
    return (np.array_equal(ta.pose, tb.pose) and np.array_equal(ta.cov, tb.cov) and nan_equal
            and (ra.matched, ra.iterations, ra.correction, ra.applied, ra.constrained_dof)
            == (rb.matched, rb.iterations, rb.correction, rb.applied, rb.constrained_dof)
            and np.array_equal(ra.posterior_cov, rb.posterior_cov))


def _drive(steps) -> tuple[int, object]:
    """Run a stepwise computation to its end: (yields, its value)."""
    n = 0
    while True:
        try:
            next(steps)
        except StopIteration as done:
            return n, done.value
        n += 1


def test_the_stepwise_alignment_is_the_one_shot_one_bit_for_bit_at_any_unit_size():
    rng = np.random.default_rng(7)
    applied = 0
    for _ in range(8):
        own, chains, T = _random_room(rng)
        whole = align_maps(T, chains, own, [1e-4] * len(chains), 1e-8)
        for block_pairs in (1 << 17, 700, 1):
            units, sliced = _drive(align_maps_stepwise(T, chains, own, [1e-4] * len(chains),
                                                       1e-8, block_pairs=block_pairs))
            assert _same_alignment(whole, sliced), block_pairs
            assert units >= 1
        applied += whole[1].applied
    assert applied >= 4  # the comparison covers refined transforms, not only refusals


def test_the_stepwise_alignment_reads_the_filter_at_its_first_step_only():
    rng = np.random.default_rng(3)
    for _ in range(4):
        own, chains, T = _random_room(rng)
        frozen = copy.deepcopy(own)
        steps = align_maps_stepwise(T, chains, own, [1e-4] * len(chains), 1e-8,
                                    block_pairs=500)
        next(steps)
        # the filter moves on meanwhile (a control loop's steps): the alignment does not see it
        own.ekf.x[:] += 0.05
        own.ekf.P[:] *= 3.0
        own.landmarks.pop(0, own.ekf.remove_landmark(0))
        _, moved = _drive(steps)
        assert _same_alignment(moved, align_maps(T, chains, frozen, [1e-4] * len(chains),
                                                 1e-8))


def test_no_unit_of_the_stepwise_alignment_searches_more_than_its_block_of_pairs(monkeypatch):
    own = PolySlam()
    _walls(own, ROOM)
    chains = _chains(ROOM) + _chains([((0.5, 1.9), (2.5, 1.9))])
    T = _transform_off_by(np.array([0.04, -0.03, math.radians(1.0)]))
    searched = []
    real = geometry.nearest_points

    def counting(reference, query, *args, **kwargs):
        searched[-1] += len(reference) * len(query)
        return real(reference, query, *args, **kwargs)

    monkeypatch.setattr(geometry, "nearest_points", counting)
    block = 20_000
    steps = align_maps_stepwise(T, chains, own, [1e-4] * len(chains), 1e-8,
                                block_pairs=block)
    per_unit = []
    while True:
        searched.append(0)
        try:
            next(steps)
        except StopIteration:
            break
        per_unit.append(searched[-1])
    own_points = len(alignment.own_map_samples(own)[0])
    # a query block holds at least one point: up to one point's pairs over the block
    assert max(per_unit) <= max(block, own_points)
    assert sum(per_unit) > 20 * block  # the whole search is many blocks


def test_a_densified_chain_is_the_segments_split_as_linspace_splits_them():
    rng = np.random.default_rng(5)
    for k in (1, 2, 7):
        chain = np.cumsum(rng.normal(0.0, 0.1, (k, 2)), axis=0)
        chain[min(1, k - 1)] = chain[0]  # a zero-length segment too
        pieces = []
        for a, b in zip(chain[:-1], chain[1:], strict=True):
            n = max(1, int(np.ceil(np.hypot(*(b - a)) / 0.02)))
            pieces.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
        assert np.array_equal(alignment.densify_chain(chain, 0.02),
                              np.vstack([*pieces, chain[-1:]]))
