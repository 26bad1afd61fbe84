"""The beam-aware range model (slam_core/beam_model.py): geometry and Jacobians."""

import math

import numpy as np
import pytest

from slam_core.beam_model import EDGE, END, FOOT, first_echo
from slam_core.config import SlamConfig

HALF = math.radians(12.5)
SPEC = math.radians(25.0)


def echo(axis, coeffs, c0, lo, hi, o1, o2, phi, corner_ends=True, xi_ref=0.0):
    return first_echo(axis, xi_ref, list(coeffs), c0, lo, hi, o1, o2, phi, math.cos(HALF),
                      HALF, math.cos(SPEC), corner_ends)


def test_wall_at_ten_degrees_answers_with_its_perpendicular_distance():
    # the wall x2 = 1 (x1-variate), sensor at the origin looking 10 deg off its normal
    r = echo(0, [0.0, 0.0, 0.0], 1.0, -3.0, 3.0, 0.0, 0.0, math.radians(80.0))
    assert r is not None and r[5] == FOOT
    assert r[0] == pytest.approx(1.0, abs=1e-9)
    # the thin ray would say 1 / cos(10 deg)
    assert 1.0 / math.cos(math.radians(10)) - r[0] > 0.015


def test_wall_seen_obliquely_answers_at_the_cone_edge_or_not_at_all():
    # 30 deg off the normal: the foot is outside the beam, the near edge (17.5 deg) faces it
    r = echo(0, [0.0, 0.0, 0.0], 1.0, -3.0, 3.0, 0.0, 0.0, math.radians(60.0))
    assert r is not None and r[5] == EDGE
    assert r[0] == pytest.approx(1.0 / math.cos(math.radians(30.0 - 12.5)), abs=1e-9)
    # 40 deg off: the edge meets it at 27.5 deg > the specular limit: silence
    assert echo(0, [0.0, 0.0, 0.0], 1.0, -3.0, 3.0, 0.0, 0.0, math.radians(50.0)) is None


def test_end_point_inside_the_beam_answers_as_a_corner():
    # the wall x2 = 1 only for x1 in [0.6, 2]: its end (0.6, 1) lies 31 deg off the normal,
    # looked at along the sensor axis
    phi = math.atan2(1.0, 0.6)
    r = echo(0, [0.0, 0.0, 0.0], 1.0, 0.6, 2.0, 0.0, 0.0, phi)
    assert r is not None and r[5] == END and r[0] == pytest.approx(math.hypot(0.6, 1.0))
    assert echo(0, [0.0, 0.0, 0.0], 1.0, 0.6, 2.0, 0.0, 0.0, phi, corner_ends=False) is None


def _numeric(axis, coeffs, c0, lo, hi, o1, o2, phi, h=1e-6):
    f = lambda *a: echo(axis, coeffs, a[3], lo, hi, a[0], a[1], a[2])[0]  # noqa: E731
    x = [o1, o2, phi, c0]
    grads = []
    for i in range(4):
        up, dn = list(x), list(x)
        up[i] += h
        dn[i] -= h
        grads.append((f(*up) - f(*dn)) / (2 * h))
    return grads


def test_jacobian_matches_finite_differences():
    """Random cubics, sensors aimed near them: every kind of answering point is checked."""
    rng = np.random.default_rng(7)
    checked = {FOOT: 0, END: 0, EDGE: 0}
    for _ in range(500):
        axis = int(rng.integers(2))
        coeffs = [rng.normal(0, 0.05), rng.normal(0, 0.2), rng.normal(0, 0.4)]
        lo = rng.uniform(-1.5, 0.0)
        hi = lo + rng.uniform(0.3, 2.5)
        o1, o2 = rng.uniform(-1, 1, 2)
        c0 = rng.uniform(0.4, 1.5) * rng.choice([-1, 1])
        u_mid = rng.uniform(lo, hi)
        v_mid = c0 + sum(b * u_mid ** (3 - j) for j, b in enumerate(coeffs))
        p1, p2 = (u_mid, v_mid) if axis == 0 else (v_mid, u_mid)
        phi = math.atan2(p2 - o2, p1 - o1) + rng.normal(0, 0.3)
        r = echo(axis, coeffs, c0, lo, hi, o1, o2, phi)
        if r is None:
            continue
        # not within a few step sizes of a switch between answering points
        if any((q := echo(axis, coeffs, c0 + d[3], lo, hi, o1 + d[0], o2 + d[1], phi + d[2]))
               is None or q[5] != r[5] for d in np.eye(4) * 1e-4):
            continue
        num = _numeric(axis, coeffs, c0, lo, hi, o1, o2, phi)
        assert np.allclose(r[1:5], num, atol=2e-5, rtol=1e-4), (r, num)
        checked[r[5]] += 1
    assert min(checked.values()) >= 10, checked


def test_predicts_the_emulators_first_echo_in_a_room():
    """A 3 m x 2 m room mapped exactly: the filter's predicted first echo (the nearest over
    the four walls) against the emulator's noise-free sonar returns (beam, specular limit,
    corners; no multipath) from random poses inside it."""
    from mock_hw.sonar import SonarModel, SonarSimulator
    from mock_hw.world import World
    from slam_core.slam import PolySlam

    corners = np.array([[0, 0], [3, 0], [3, 2], [0, 2]], float)
    segs = np.hstack([corners, np.roll(corners, -1, axis=0)])
    world = World(name="room", period_s=1.0, segments=segs, arcs=np.zeros((0, 5)))
    sonar = SonarSimulator(world, SonarModel(multipath=False), 0.2, 4.0, 0.0)
    rates = {}
    for name, config in (("beam", SlamConfig()), ("ray", SlamConfig(beam_half_angle_rad=(0.0,)))):
        rates[name] = _agreement(PolySlam(config), sonar, corners)
    agree, both_silent, total = rates["beam"]
    assert agree + both_silent >= 0.97 * total, rates
    # the thin ray along the axis explains far fewer of the sonar's readings
    assert rates["ray"][0] < 0.7 * agree, rates


def _agreement(slam, sonar, corners):
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        slam.insert_line(a, b, c0_var=1e-8)
    rng = np.random.default_rng(3)
    agree = both_silent = total = 0
    for _ in range(150):
        slam.ekf.pose[:] = (rng.uniform(0.4, 2.6), rng.uniform(0.4, 1.6), rng.uniform(-3, 3))
        for sensor in range(slam.config.n_sensors):
            origin, phi = slam._rays(np.array([sensor]))
            returns = sonar.returns(origin, phi)[0]
            heard = min((r for r, _ in returns), default=None)
            predicted = [out[0] for slot in range(4)
                         if (out := slam.predicted_range(slot, sensor, 1.0)) is not None]
            total += 1
            if heard is None and not predicted:
                both_silent += 1
            elif heard is not None and predicted and abs(min(predicted) - heard) < 0.01:
                agree += 1
    return agree, both_silent, total
