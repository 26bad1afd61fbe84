"""Loop closure and room for long runs (issue 14): the duplicated-wall metric, a map that
keeps mapping when its slots are full, and re-finding old landmarks after a long absence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_core import metrics
from slam_core.config import SlamConfig
from slam_core.polynomial import fit_polynomial
from slam_core.slam import PolySlam, StepReport


def _line(x0: float, x1: float, y: float, slope: float = 0.0) -> dict:
    xi = 0.5 * (x0 + x1)
    return {"axis": "x1", "xi_ref": xi, "coefficients": [0.0, 0.0, slope, y],
            "domain": [x0, x1]}


def _wall(x0: float, x1: float, y: float) -> np.ndarray:
    """True boundary samples every 0.01 m along y = const."""
    xs = np.arange(x0, x1 + 1e-9, 0.01)
    return np.stack([xs, np.full_like(xs, y)], 1)


def _same(pts: np.ndarray) -> np.ndarray:
    return pts


def test_a_wall_mapped_once_in_pieces_is_not_duplicated() -> None:
    wall = _wall(0.0, 6.0, 0.0)
    pieces = [_line(0.0, 2.0, 0.01), _line(1.96, 4.0, -0.01), _line(4.0, 6.0, 0.02)]
    assert metrics.duplicated_wall(pieces, wall, _same) == (0.0, 0)


@pytest.mark.parametrize("offset_m", [0.0, 0.1, 0.25])
def test_a_second_copy_of_a_wall_is_measured(offset_m: float) -> None:
    wall = _wall(0.0, 6.0, 0.0)
    old = _line(0.0, 6.0, 0.0)
    copy = _line(1.0, 3.0, offset_m, slope=0.02)  # a tilted copy from a drifted pose
    length, stretches = metrics.duplicated_wall([old, copy], wall, _same)
    assert stretches == 1
    assert 1.9 <= length <= 2.05


def test_copies_beyond_the_radius_and_the_other_wall_are_not_duplicates() -> None:
    walls = np.vstack([_wall(0.0, 6.0, 0.0), _wall(0.0, 6.0, 1.2)])  # a corridor
    maps = [_line(0.0, 6.0, 0.0), _line(0.0, 6.0, 1.2), _line(2.0, 4.0, 0.45)]
    assert metrics.duplicated_wall(maps, walls, _same) == (0.0, 0)


# ---------------------------------------------------------------------- re-finding
def _return_to_wall(refind_gate: float, seed: int, pose_std_m: float = 0.3,
                    wall_offset_m: float = 0.0, loop_closure: bool = True
                    ) -> tuple[PolySlam, float]:
    """A wall x2 = 2 mapped long ago; the robot comes back with a position error drawn from
    its own covariance (``pose_std_m`` per axis) and extracts the wall again (12 noisy points
    from where it believes it is) — ``wall_offset_m`` moves the wall it truly sees.
    Returns the filter and its x2 error afterwards."""
    rng = np.random.default_rng(seed)
    slam = PolySlam(SlamConfig(refind_gate_chi2=refind_gate, loop_closure_gate_chi2=9.0 * loop_closure,
                               initial_pose_std=(pose_std_m, pose_std_m, math.radians(0.1))))
    slam.insert_line((0.0, 2.0), (6.0, 2.0), c0_var=1e-6)
    true = np.array([2.0, 1.4, 0.0])
    err = rng.normal(0.0, pose_std_m, 2)
    slam.ekf.pose[:] = (true[0] + err[0], true[1] + err[1], 0.0)
    u = np.linspace(1.5, 3.5, 12)
    seen = 2.0 + wall_offset_m + err[1] + rng.normal(0.0, 0.02, 12)
    fit = fit_polynomial(np.stack([u + err[0], seen], 1), np.ones(12), 3, noise_std_m=0.02)
    slam._insert(fit, StepReport(step=0))
    return slam, float(slam.ekf.pose[1] - true[1])


def test_an_old_wall_beyond_the_merge_reach_is_refound_and_corrects_the_pose() -> None:
    """Returns with errors beyond gamma_M = 0.35 m but inside 3 sigma (0.9 m): without the
    search each leaves a second copy of the wall and the error; with it, one wall, and the
    pose corrected (the Euclidean merge's loop-closure update corrects the near ones in
    both cases)."""
    plain = [_return_to_wall(0.0, s) for s in range(20)]
    refound = [_return_to_wall(9.0, s) for s in range(20)]
    far = [0.35 < abs(e) < 0.9 for _, e in
           (_return_to_wall(0.0, s, loop_closure=False) for s in range(20))]
    assert sum(far) >= 4
    for (p, e_p), (r, e_r), f in zip(plain, refound, far, strict=True):
        if f:
            assert p.landmarks.count == 2 and abs(e_p) > 0.35
            assert r.landmarks.count == 1 and abs(e_r) < 0.05
        else:
            assert abs(e_r) < 0.05 or r.landmarks.count == 2


def test_a_confident_robot_does_not_refind_a_wall_that_is_not_there() -> None:
    """A wall 0.6 m from where a well-localised robot (2 cm) sees one is another wall:
    it is mapped as new, the pose untouched."""
    for seed in range(10):
        slam, err = _return_to_wall(9.0, seed, pose_std_m=0.02, wall_offset_m=0.6)
        assert slam.landmarks.count == 2
        assert abs(err) < 0.1


# ---------------------------------------------------------------------- a full map
def _full_map(policy: str) -> PolySlam:
    """Four slots, all taken by walls seen long ago (lengths 0.3, 1, 2 m) and one that
    ranges supported a moment ago (0.2 m)."""
    slam = PolySlam(SlamConfig(max_landmarks=4, map_full=policy, retire_after_steps=50))
    for x0, length in ((0.0, 0.3), (2.0, 1.0), (5.0, 2.0), (9.0, 0.2)):
        slam.insert_line((x0, 1.0), (x0 + length, 1.0))
    slam.step_count = 200
    slam.landmarks.last_support_step[3] = 190
    return slam


def _new_wall(x0: float, length: float) -> object:
    u = np.linspace(x0, x0 + length, 12)
    return fit_polynomial(np.stack([u, np.full_like(u, -1.0)], 1), np.ones(12), 3,
                          noise_std_m=0.02)


def test_a_full_map_drops_new_walls_unless_fragments_retire() -> None:
    drop, retire = _full_map("drop"), _full_map("retire")
    rep_d, rep_r = StepReport(step=200), StepReport(step=200)
    before = retire.ekf.P.copy()
    ids = retire.landmarks.ids[:4].copy()
    drop._insert(_new_wall(0.0, 0.8), rep_d)
    retire._insert(_new_wall(0.0, 0.8), rep_r)
    assert (rep_d.map_full, drop.landmarks.count) == (1, 4)
    assert (rep_r.map_full, rep_r.retired, retire.landmarks.count) == (0, 1, 4)
    kept = retire.landmarks.ids[:4].tolist()
    # the 0.3 m wall seen long ago went; the 0.2 m one supported a moment ago stayed
    assert ids[0] not in kept and ids[3] in kept
    # marginalisation: what stays keeps its covariance exactly
    moved = {int(i): s for s, i in enumerate(retire.landmarks.ids[:4])}
    for s_old in (1, 2, 3):
        s_new = moved[int(ids[s_old])]
        assert retire.ekf.P[3 + s_new, 3 + s_new] == before[3 + s_old, 3 + s_old]
    assert retire.ekf.P[:3, :3].tolist() == before[:3, :3].tolist()
    # the next goes in place of the shortest idle one (the 1 m wall); when every slot is
    # in use (supported or created within retire_after_steps), a new wall finds none
    retire._insert(_new_wall(20.0, 0.25), StepReport(step=200))
    assert ids[1] not in retire.landmarks.ids[:4].tolist()
    retire.landmarks.last_support_step[:4] = 190
    rep = StepReport(step=200)
    retire._insert(_new_wall(30.0, 0.5), rep)
    assert (rep.map_full, rep.retired) == (1, 0)


def _two_copies(gate: float, seed: int) -> tuple[PolySlam, float]:
    """An old wall x2 = 2 (well known, mapped from an earlier pose) and a copy of it just
    mapped from the current pose, whose x2 error (drawn from its covariance, 0.15 m) the
    copy carries; a refit made them overlap.  Returns the filter and its x2 error after
    the merge."""
    rng = np.random.default_rng(seed)
    slam = PolySlam(SlamConfig(coincidence_gate_chi2=gate,
                               initial_pose_std=(0.15, 0.15, math.radians(0.1))))
    slam.insert_line((0.0, 2.0), (6.0, 2.0), c0_var=1e-6)
    err = rng.normal(0.0, 0.15)
    slam.ekf.pose[:] = (2.0, 1.4 + err, 0.0)
    u = np.linspace(1.5, 3.5, 12)
    fit = fit_polynomial(np.stack([u, 2.0 + err + rng.normal(0.0, 0.02, 12)], 1),
                         np.ones(12), 3, noise_std_m=0.02)
    slot = slam.ekf.add_landmark(fit.c0, slam._c0_pose_jacobian(fit), max(fit.c0_var, 4e-4))
    slam.landmarks.append(fit.axis, fit.xi_ref, fit.shape, fit.domain, 0)
    slam._merge_existing(slot, StepReport(step=0))
    return slam, float(slam.ekf.pose[1] - 1.4)


def test_two_landmarks_of_one_boundary_merge_and_correct_the_pose() -> None:
    paper = [_two_copies(0.0, s) for s in range(20)]
    closed = [_two_copies(9.0, s) for s in range(20)]
    assert all(s.landmarks.count == 1 for s, _ in paper + closed)
    err_paper = np.array([abs(e) for _, e in paper])
    err_closed = np.array([abs(e) for _, e in closed])
    assert err_paper.mean() > 0.08  # the paper's merge moves only the map
    assert err_closed.max() < 0.06 and err_closed.mean() < err_paper.mean() / 4
    # the merged wall stays where the old, well-known one was
    assert all(abs(s.ekf.x[3] - 2.0) < 0.03 for s, _ in closed)
