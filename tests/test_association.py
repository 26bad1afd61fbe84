"""Statistical association (Mahalanobis, JCBB) and the iterated update (issue 14)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_core.association import (
    Rows,
    chi2_gates,
    innovation_covariance,
    jcbb,
    joint_nis,
    nearest_compatible,
)
from slam_core.config import SlamConfig
from slam_core.errors import ConfigError
from slam_core.slam import PolySlam


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    A = rng.standard_normal((n, n))
    return A @ A.T + n * np.eye(n)


@given(st.integers(0, 10_000), st.integers(1, 6), st.integers(1, 5))
@settings(max_examples=40, deadline=None)
def test_innovation_covariance_equals_dense_H_P_Ht(seed, k, n_lm):
    rng = np.random.default_rng(seed)
    P = _random_spd(rng, 3 + n_lm)
    rows = Rows(rng.standard_normal(k), rng.standard_normal((k, 3)), rng.standard_normal(k),
                rng.integers(0, n_lm, k), rng.uniform(0.1, 1.0, k))
    H = np.zeros((k, 3 + n_lm))
    H[:, :3] = rows.H_pose
    H[np.arange(k), 3 + rows.slots] = rows.H_c0
    assert innovation_covariance(rows, P) == pytest.approx(H @ P @ H.T + np.diag(rows.R))


def test_chi2_gates_match_the_quantiles():
    from scipy import stats

    g = chi2_gates(40)
    assert g[0] == 0.0
    for m in (1, 3, 10, 37):
        assert g[m] == pytest.approx(stats.chi2.ppf(0.99, m), rel=0.01)


def test_nearest_compatible_takes_the_least_distance_per_beam_inside_the_gate():
    beam = np.array([0, 0, 1, 1, 2])
    d2 = np.array([4.0, 1.0, 20.0, 12.0, 3.0])
    assert nearest_compatible(beam, d2, gate_chi2=9.0).tolist() == [1, 4]
    assert nearest_compatible(beam, d2, gate_chi2=15.0).tolist() == [1, 3, 4]


def _common_mode_case():
    """Two beams that both see the robot's x1 (large prior variance, small R): each has a
    candidate with innovation +1 and one with about -1.  Nearest-first pairs +1 with -1,
    which no single pose shift can explain."""
    P = np.eye(5)
    R = np.full(4, 0.01)
    y = np.array([1.0, -1.2, -1.0, 1.1])
    H_pose = np.tile([1.0, 0.0, 0.0], (4, 1))
    rows = Rows(y, H_pose, np.full(4, 1e-9), np.array([0, 1, 0, 1]), R)
    beam = np.array([0, 0, 1, 1])
    S = innovation_covariance(rows, P)
    return beam, y * y / np.diag(S), y, S


def test_jcbb_rejects_a_jointly_incompatible_nearest_neighbour_hypothesis():
    beam, d2, y, S = _common_mode_case()
    gates = chi2_gates(2)
    greedy = nearest_compatible(beam, d2, 9.0)
    assert sorted(greedy.tolist()) == [0, 2]
    assert joint_nis(y[greedy], S[np.ix_(greedy, greedy)]) > gates[2]
    chosen = jcbb(beam, d2, y, S, gates)
    assert len(chosen) == 2 and len(set(beam[chosen])) == 2
    assert np.sign(y[chosen[0]]) == np.sign(y[chosen[1]])
    assert joint_nis(y[chosen], S[np.ix_(chosen, chosen)]) <= gates[2]


def test_jcbb_keeps_a_compatible_hypothesis_and_respects_the_node_budget():
    beam, d2, y, S = _common_mode_case()
    agree = np.array([0, 3])
    assert jcbb(beam[agree], d2[agree], y[agree], S[np.ix_(agree, agree)],
                chi2_gates(2)).tolist() == [0, 1]
    # with a budget of one node the search stops at once: no full hypothesis found
    assert len(jcbb(beam, d2, y, S, chi2_gates(2), max_nodes=1)) == 0


def test_bad_association_option_is_a_config_error():
    with pytest.raises(ConfigError, match="association"):
        SlamConfig(association="nearest")
    with pytest.raises(ConfigError, match="update_iterations"):
        SlamConfig(update_iterations=0)


# ---------------------------------------------------------------------------- iterated
ROOM = [((0.0, 0.0), (6.0, 0.0)), ((6.0, 0.0), (6.0, 4.0)), ((6.0, 4.0), (0.0, 4.0)),
        ((0.0, 4.0), (0.0, 0.0)), ((2.5, 1.5), (3.5, 1.5))]


def _ranges(pose: np.ndarray, angles: np.ndarray) -> np.ndarray:
    out = np.full(len(angles), np.nan)
    for i, a in enumerate(angles):
        d = np.array([math.cos(pose[2] + a), math.sin(pose[2] + a)])
        for p, q in ROOM:
            p, q = np.array(p), np.array(q)
            e = q - p
            M = np.array([d, -e]).T
            if abs(np.linalg.det(M)) < 1e-12:
                continue
            t, s = np.linalg.solve(M, p - pose[:2])
            if t > 0 and 0 <= s <= 1 and not t >= out[i]:
                out[i] = t
    return out


def _pose_error_after_one_scan(iterations: int, offset: np.ndarray,
                               scan_alignment: str = "off") -> float:
    angles = np.radians(np.linspace(-90, 90, 37))
    cfg = SlamConfig(association="mahalanobis", update_iterations=iterations,
                     scan_alignment=scan_alignment,
                     sensor_poses=tuple((0.0, 0.0, float(a)) for a in angles),
                     beam_half_angle_rad=(0.0,),  # a laser scan: thin rays
                     min_range_m=0.05, max_range_m=8.0, shape_noise_std_m=0.0,
                     initial_pose_std=(0.3, 0.3, math.radians(8.0)))
    slam = PolySlam(cfg)
    true = np.array([1.5, 2.5, 0.3])
    for a, b in ROOM:
        slam.insert_line(a, b, c0_var=1e-8)
    slam.ekf.pose[:] = true + offset
    slam.step(0.0, 0.0, _ranges(true, angles))
    e = slam.ekf.pose - true
    return float(math.hypot(e[0], e[1]) + abs(e[2]))


def test_iterated_update_recovers_a_large_pose_error_the_single_update_does_not():
    """A prior 0.25 m and 8 deg off a known room: the iterated, re-associated update lands
    on the true pose; one linearisation at the prior stays visibly off."""
    offset = np.array([0.25, -0.2, math.radians(8.0)])
    one, three = _pose_error_after_one_scan(1, offset), _pose_error_after_one_scan(4, offset)
    assert three < 0.02
    assert one > 2 * three


def _refind(gate: float) -> tuple[PolySlam, float]:
    """A known wall x2 = 2; the robot believes it is 0.1 m higher than it is, so the wall
    it extracts again lies at 2.1.  Returns the filter and its x2 error afterwards."""
    from slam_core.polynomial import fit_polynomial
    from slam_core.slam import StepReport

    slam = PolySlam(SlamConfig(loop_closure_gate_chi2=gate,
                               initial_pose_std=(0.1, 0.1, math.radians(0.1))))
    slam.insert_line((0.0, 2.0), (4.0, 2.0), c0_var=1e-6)
    true_x2 = 0.5
    slam.ekf.pose[:] = (1.0, true_x2 + 0.1, 0.0)
    u = np.linspace(0.5, 2.5, 12)
    fit = fit_polynomial(np.stack([u, np.full_like(u, 2.1)], 1), np.ones(12), 3,
                         noise_std_m=0.02)
    slam._insert(fit, StepReport(step=0))
    return slam, float(slam.ekf.pose[1] - true_x2)


def test_loop_closure_update_corrects_the_pose_when_an_old_wall_is_refound():
    off, err_off = _refind(0.0)
    on, err_on = _refind(9.0)
    assert off.landmarks.count == on.landmarks.count == 1  # merged both ways
    assert err_off == pytest.approx(0.1)  # the paper's merge moves the map, not the robot
    assert abs(err_on) < 0.02
    # the merged wall stays where it was known to be
    assert on.ekf.x[3] == pytest.approx(2.0, abs=0.01)
