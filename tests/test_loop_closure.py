"""Loop closure and room for long runs (issue 14): the duplicated-wall metric, a map that
keeps mapping when its slots are full, and re-finding old landmarks after a long absence."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_core import metrics
from slam_core.config import SlamConfig
from slam_core.polynomial import fit_polynomial, polyval, slope_pose_jacobian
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


# ---------------------------------------------------------------------- slope rows
def _rotation(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _return_with_heading_error(slope_rows: bool, seed: int, axis: int,
                               heading_std_deg: float = 5.0) -> tuple[PolySlam, float, float]:
    """Slope states: a wall mapped long ago (x2 = 2, or x1 = 2 for ``axis`` 1) and a robot
    back beside it with a heading error drawn from its own covariance (``heading_std_deg``;
    5 cm per axis in position); it extracts the wall again from 12 noisy ranges placed from
    where it believes it is, so the new curve is turned by its heading error.  Returns the
    filter, its heading error before and after the new curve went in."""
    rng = np.random.default_rng([seed, axis])
    std = (0.05, 0.05, math.radians(heading_std_deg))
    slam = PolySlam(SlamConfig(slope_states=True, loop_slope_rows=slope_rows,
                               refind_gate_chi2=9.0, loop_closure_gate_chi2=9.0,
                               initial_pose_std=std))
    swap = (lambda p: p) if axis == 0 else (lambda p: p[..., ::-1])
    slam.insert_line(swap(np.array([0.0, 2.0])), swap(np.array([6.0, 2.0])), c0_var=1e-6)
    true_xy = swap(np.array([2.5, 1.4]))
    true_theta = math.pi / 2 if axis == 0 else 0.0  # the sensor looks at the wall
    err = rng.normal(0.0, std)
    slam.ekf.pose[:] = (*(true_xy + err[:2]), true_theta + err[2])
    u = np.linspace(1.5, 3.5, 12)
    wall = swap(np.stack([u, np.full(12, 2.0)], 1))
    wall[:, 1 - axis] += rng.normal(0.0, 0.02, 12)
    in_robot = (wall - true_xy) @ _rotation(true_theta)  # rows: R(-theta) (w - t)
    seen = true_xy + err[:2] + in_robot @ _rotation(true_theta + err[2]).T
    fit = fit_polynomial(seen, np.ones(12), 3, axis=axis, noise_std_m=0.02)
    slam._insert(fit, StepReport(step=0))
    after = math.remainder(float(slam.ekf.pose[2]) - true_theta, 2.0 * math.pi)
    return slam, float(err[2]), after


@pytest.mark.parametrize("axis", [0, 1])
def test_refinding_a_wall_with_its_direction_corrects_the_heading(axis: int) -> None:
    """With the direction row the robot's heading error (5 deg std) falls to about the new
    curve's slope error and the stated variance covers what is left; the c0-only row
    leaves it (at u below the robot it has no lever on the heading).  Both merge the new
    curve into the old wall."""
    with_rows = [_return_with_heading_error(True, s, axis) for s in range(20)]
    c0_only = [_return_with_heading_error(False, s, axis) for s in range(20)]
    before = np.array([abs(b) for _, b, _ in with_rows])
    after = np.array([abs(a) for _, _, a in with_rows])
    after_c0 = np.array([abs(a) for _, _, a in c0_only])
    assert all(s.landmarks.count == 1 for s, _, _ in with_rows + c0_only)
    assert before.mean() > math.radians(2.5)
    assert after.mean() < 0.3 * before.mean()
    assert after_c0.mean() > 0.8 * before.mean()
    nees = np.array([a * a / s.ekf.P[2, 2] for s, _, a in with_rows])
    assert nees.mean() < 2.5  # chi^2, 1 dof: mean 1; a wrong sign or scale lands far off
    # the old, well-known wall stays where it was, straight
    assert all(abs(s.ekf.slope[0]) < 0.01 for s, _, _ in with_rows)


def test_the_direction_row_rejects_a_wall_turned_beyond_the_heading_covariance() -> None:
    """A robot sure of its heading (0.2 deg) extracts a wall 15 deg off its old estimate
    (the slope row alone is then 75 sigma off): the rows fail their joint gate and do not
    move the pose."""
    slam = PolySlam(SlamConfig(slope_states=True, loop_slope_rows=True, refind_gate_chi2=9.0,
                               loop_closure_gate_chi2=9.0, merge_requires_compatibility=True,
                               initial_pose_std=(0.05, 0.05, math.radians(0.2))))
    slam.insert_line((0.0, 2.0), (6.0, 2.0), c0_var=1e-6)
    slam.ekf.pose[:] = (2.5, 1.4, math.pi / 2)
    u = np.linspace(1.5, 3.5, 12)
    turned = 2.0 + math.tan(math.radians(15.0)) * (u - 2.5)
    fit = fit_polynomial(np.stack([u, turned], 1), np.ones(12), 3, noise_std_m=0.02)
    before = slam.ekf.pose.copy()
    slam._insert(fit, StepReport(step=0))
    assert slam.ekf.pose.tolist() == before.tolist()


def test_slope_rows_need_slope_states() -> None:
    from slam_core.config import validate
    from slam_core.errors import ConfigError
    with pytest.raises(ConfigError, match="loop_slope_rows"):
        validate(SlamConfig(loop_slope_rows=True))


# ---------------------------------------------------------------------- domain extension
def _wall_seen_from_a_pose(slam: PolySlam, x0: float, x1: float, rng: np.random.Generator
                           ) -> int:
    """Augment the state with the wall x2 = 2 between x0 and x1 fitted from 12 noisy points
    seen from the current pose (c0 and slope correlated with it; never merged); returns its
    slot."""
    u = np.linspace(x0, x1, 12)
    fit = fit_polynomial(np.stack([u, 2.0 + 0.1 * (u - x0) ** 2 + rng.normal(0.0, 0.02, 12)],
                                  1), np.ones(12), 3, noise_std_m=0.02)
    b1 = float(fit.shape[-1])
    slot = slam.ekf.add_landmark(fit.c0, slam._c0_pose_jacobian(fit), max(fit.c0_var, 4e-4),
                                 b1, slope_pose_jacobian(fit.axis, b1), fit.slope_var)
    slam.landmarks.append(fit.axis, fit.xi_ref, fit.shape, fit.domain, 0)
    return slot


@pytest.mark.parametrize("slope_states", [False, True])
def test_extending_a_landmark_keeps_its_curve_and_covariance(slope_states: bool) -> None:
    """The re-expressed landmark is the same estimate: at every abscissa of its old domain
    the curve, the variance of its value and its covariance with the pose are unchanged
    (v(u) = c0 + b_1 (u - xi_ref) + const before and after), and the domain is the union."""
    rng = np.random.default_rng(3)
    slam = PolySlam(SlamConfig(slope_states=slope_states,
                               initial_pose_std=(0.1, 0.1, math.radians(3.0))))
    slam.ekf.pose[:] = (1.0, 1.4, math.pi / 2)
    slot = _wall_seen_from_a_pose(slam, 0.0, 2.0, rng)
    lm, ekf = slam.landmarks, slam.ekf
    q = int(ekf.index(slot))
    u = np.linspace(0.0, 2.0, 7)

    def curve_and_moments() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        w = u - lm.xi_ref[slot]
        v = polyval(lm.shape[slot], ekf.c0[slot], w)
        H = np.zeros((len(u), ekf.dim))
        H[:, q] = 1.0
        if slope_states:
            H[:, q + 1] = w
        return v, np.diag(H @ ekf.P @ H.T), H @ ekf.P[:, :3]

    before = curve_and_moments()
    new = fit_polynomial(np.stack([np.linspace(1.8, 3.1, 12), np.full(12, 2.3)], 1),
                         np.ones(12), 3, noise_std_m=0.02)
    slam._extend_domain(slot, new, StepReport(step=0))
    after = curve_and_moments()
    assert lm.domain[slot].tolist() == [0.0, 3.1]
    assert abs(lm.xi_ref[slot] - 1.55) < 1e-12
    for b, a in zip(before, after, strict=True):
        assert np.allclose(b, a, rtol=1e-9, atol=1e-12)
    assert np.allclose(ekf.P, ekf.P.T) and np.linalg.eigvalsh(ekf.P).min() > -1e-12


def test_a_continued_wall_keeps_its_estimated_direction_with_domain_extension() -> None:
    """A wall seen from a pose with a heading error, then its continuation from a pose
    whose heading drifted 4 deg further: the continuation merge with the paper's refit turns
    the wall towards the drifted piece; extending the domain after the loop-closure update
    keeps the wall one straight estimate and moves the robot instead."""
    def run(extend: bool, seed: int) -> tuple[float, float]:
        rng = np.random.default_rng(seed)
        slam = PolySlam(SlamConfig(slope_states=True, loop_slope_rows=True,
                                   loop_closure_gate_chi2=9.0, merge_gap_m=1.0,
                                   merge_continuation_tol_m=0.06, degree=1,
                                   loop_merge_extends=extend,
                                   initial_pose_std=(0.02, 0.02, math.radians(0.5))))
        slam.ekf.pose[:] = (1.0, 1.4, math.pi / 2)
        u = np.linspace(0.0, 2.0, 12)
        first = fit_polynomial(np.stack([u, 2.0 + rng.normal(0.0, 0.02, 12)], 1),
                               np.ones(12), 1, noise_std_m=0.02)
        slam._insert(first, StepReport(step=0))
        # drive on 1.5 m; the heading drifts by 4 deg that the odometry model thinks is 2 sigma
        drift = math.radians(4.0)
        slam.ekf.P[2, 2] += (0.5 * drift) ** 2
        slam.ekf.pose[:] = (2.5, 1.4, math.pi / 2 + drift)
        u2 = np.linspace(2.2, 2.8, 8)
        seen = 2.0 + math.tan(drift) * (u2 - 2.5) + rng.normal(0.0, 0.02, 8)  # turned piece
        second = fit_polynomial(np.stack([u2, seen], 1), np.ones(8), 1, noise_std_m=0.02)
        slam._insert(second, StepReport(step=1))
        assert slam.landmarks.count == 1
        return float(slam.ekf.slope[0]), float(slam.ekf.pose[2] - math.pi / 2)
    paper = [run(False, s) for s in range(10)]
    extended = [run(True, s) for s in range(10)]
    # the refit bends the wall towards the drifted piece; the extension keeps it straight
    assert np.mean([abs(b) for b, _ in paper]) > 2.0 * np.mean([abs(b) for b, _ in extended])
    # and the update has pulled the heading back towards the wall's direction
    assert np.mean([abs(h) for _, h in extended]) < 0.6 * math.radians(4.0)


def _correlated_two_walls(rng: np.random.Generator) -> PolySlam:
    """Slope states with loop_slope_rows: two overlapping walls near x2 = 2, made from
    poses with errors (their c0s and slopes correlated with the pose and each other)."""
    slam = PolySlam(SlamConfig(slope_states=True, loop_slope_rows=True,
                               coincidence_gate_chi2=1e6,
                               initial_pose_std=(0.1, 0.1, math.radians(3.0))))
    slam.ekf.pose[:] = (1.0, 1.4, math.pi / 2)
    _wall_seen_from_a_pose(slam, 0.0, 2.0, rng)
    slam.ekf.predict(0.3, 0.32, 0.088, (0.01, 0.01), (0.01, 0.01, 0.01))
    _wall_seen_from_a_pose(slam, 0.6, 2.6, rng)
    return slam


def test_the_coincidence_row_with_slopes_is_the_textbook_update() -> None:
    """v_drop(u) - v_keep(u) = 0 with both slopes' entries: the same posterior as the dense
    EKF with H = e_c0d + w_d e_b1d - e_c0k - w_k e_b1k."""
    slam = _correlated_two_walls(np.random.default_rng(5))
    lm, ekf = slam.landmarks, slam.ekf
    x0, P0 = ekf.x.copy(), ekf.P.copy()
    u = 0.5 * (max(lm.domain[0, 0], lm.domain[1, 0]) + min(lm.domain[0, 1], lm.domain[1, 1]))
    v = [float(polyval(lm.shape[s], ekf.c0[s], u - lm.xi_ref[s])) for s in (0, 1)]
    H = np.zeros(ekf.dim)
    for s, sign in ((1, 1.0), (0, -1.0)):  # drop = 1, keep = 0
        q = int(ekf.index(s))
        H[q], H[q + 1] = sign, sign * (u - lm.xi_ref[s])
    S = H @ P0 @ H + 2.0 * slam.config.shape_noise_std_m ** 2
    K = P0 @ H / S
    assert slam._coincidence_update(0, 1, StepReport(step=0))
    assert np.allclose(ekf.x, x0 + K * (v[0] - v[1]), atol=1e-12)
    assert np.allclose(ekf.P, P0 - np.outer(K, H @ P0), atol=1e-14)


def test_the_offset_rows_are_the_derivatives_of_their_prediction() -> None:
    """Finite differences: the fit moved rigidly with the pose (x, y, theta about the robot)
    changes value and slope at u as H_pose says; the landmark's c0 and slope as its entries
    say (a straight new curve: the slope row leaves out the curvature)."""
    slam = _correlated_two_walls(np.random.default_rng(6))
    lm = slam.landmarks
    u_fit = np.linspace(1.2, 2.4, 12)
    fit = fit_polynomial(np.stack([u_fit, 2.05 + 0.03 * (u_fit - 1.8)], 1), np.ones(12), 3,
                         noise_std_m=0.02)
    rows = slam._offset_rows(0, fit)
    u = 0.5 * (max(fit.domain[0], lm.domain[0, 0]) + min(fit.domain[1], lm.domain[0, 1]))
    pts = np.stack([u_fit, polyval(fit.shape, fit.c0, u_fit - fit.xi_ref)], 1)
    robot = slam.ekf.pose[:2].copy()

    def fit_seen(delta: np.ndarray) -> tuple[float, float]:
        moved = robot + delta[:2] + (pts - robot) @ _rotation(delta[2]).T
        f = fit_polynomial(moved, np.ones(12), 3, axis=0, noise_std_m=0.02)
        w = u - f.xi_ref
        return float(polyval(f.shape, f.c0, w)), float(np.polyval(np.polyder(
            np.append(f.shape, f.c0)), w))

    h = 1e-6
    base = np.array(fit_seen(np.zeros(3)))
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        numeric = (np.array(fit_seen(e)) - base) / h
        assert np.allclose(-rows.H_pose[:, i], numeric, atol=1e-4)
    # the landmark's side: v_lm(u) = c0 + b_1 (u - xi_ref) + ..., p'_lm(u) = b_1 + ...
    assert rows.H_c0.tolist() == [1.0, 0.0]
    assert np.allclose(rows.H_slope, [u - lm.xi_ref[0], 1.0])
