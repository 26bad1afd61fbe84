"""The beam model's shortcuts (slam_core/beam_model.py) change nothing: a landmark's curve
samples shared between beams, no first echo at all when none of its discs meets the beam
cone, and crossings of a cone edge not refined when their interval's disc shows they cannot
be the answer, give exactly the first echo of the full computation.  Property tests
against the unpruned path (discs of infinite radius prune nothing) on random cubics,
sensors and beams."""

import math

from beam_strategies import curves, first_echo_args, sensors
from hypothesis import given, settings

from slam_core.beam_model import (
    _SAMPLES,
    CurveSamples,
    CurveShape,
    _eval,
    _reaches_cone,
    first_echo,
)


def unpruned(samples: CurveSamples) -> CurveSamples:
    full = CurveSamples.__new__(CurveSamples)
    full.us, full.vs, full.cu, full.cv = samples.us, samples.vs, samples.cu, samples.cv
    full.rad = [math.inf] * len(samples.rad)
    return full


@settings(max_examples=400, deadline=None)
@given(curves, sensors)
def test_pruned_first_echo_equals_the_full_computation(curve, sensor):
    args = first_echo_args(curve, sensor)
    _, xi_ref, coeffs, c0, lo, hi = args[:6]
    samples = CurveSamples(coeffs, xi_ref, c0, lo, hi)
    # bit for bit, whether the samples are shared or made inside, pruned or not
    assert first_echo(*args, samples) == first_echo(*args) == \
        first_echo(*args, unpruned(samples))


@settings(max_examples=300, deadline=None)
@given(curves)
def test_every_curve_point_lies_in_its_intervals_disc(curve):
    _, coeffs, c0, lo, width, shift = curve
    hi = lo + width
    xi_ref = lo + shift * width
    s = CurveSamples(coeffs, xi_ref, c0, lo, hi)
    assert s.us[0] == lo and s.us[-1] == hi
    for j in range(_SAMPLES - 1):
        for f in (0.0, 0.1, 0.25, 0.5, 0.7, 0.9, 1.0):
            u = s.us[j] + f * (s.us[j + 1] - s.us[j])
            v = _eval(coeffs, u - xi_ref)[0] + c0
            assert math.hypot(u - s.cu[j], v - s.cv[j]) <= s.rad[j]


def test_samples_kept_across_steps_follow_a_refitted_shape():
    """PolySlam keeps each landmark's CurveShape across steps: after a landmark's shape
    (or domain) changes its prediction is the one made from the new shape, not the old."""
    import numpy as np

    from slam_core.slam import PolySlam

    slam = PolySlam()
    slot = slam.insert_line(np.array([-1.0, 0.6]), np.array([1.5, 0.6]))
    slam.ekf.pose[:] = (0.0, 0.0, math.pi / 2)
    sensor = int(np.argmin(np.abs(slam._sensor_beta)))  # the one looking ahead
    before = slam.predicted_range(slot, sensor, 0.6)
    assert before is not None and before[0] == first_echo(*_args(slam, slot, sensor))[0]
    lm = slam.landmarks
    lm.shape[slot] = [0.0, 0.3, 0.0]  # a refit bends it ...
    lm.domain[slot] = (-0.8, 1.2)  # ... and shortens it
    after = slam.predicted_range(slot, sensor, 0.6)
    fresh = first_echo(*_args(slam, slot, sensor))
    assert after is not None and after[0] == fresh[0] != before[0]
    # the samples it used are the new shape's (a stale shape can give the same answer: its
    # samples only start the Newton iterations and bracket the crossings)
    kept = slam._curve_shapes[slot]
    made = CurveShape(lm.shape[slot].tolist(), float(lm.xi_ref[slot]), -0.8, 1.2)
    assert (kept.us, kept.pv, kept.rad) == (made.us, made.pv, made.rad)


def _args(slam, slot: int, sensor: int) -> tuple:
    import numpy as np

    lm = slam.landmarks
    (o1, o2), = slam._rays(np.array([sensor]))[0].tolist()
    phi = float(slam._rays(np.array([sensor]))[1][0])
    half, spec = slam.config.sensor_beams()[sensor]
    lo, hi = lm.domain[slot].tolist()
    return (int(lm.axis[slot]), float(lm.xi_ref[slot]), lm.shape[slot].tolist(),
            float(slam.ekf.x[3 + slot]), lo, hi, o1, o2, phi, math.cos(half), half,
            math.cos(spec), slam.config.corner_ends)


def test_a_disc_wider_than_its_angle_off_the_axis_meets_the_cone():
    """A disc seen under a larger angle than the cone's (radius 1 at 1.2 m, 40 deg off the
    axis, beam +-5 deg) holds part of the axis: it meets the cone; 70 deg off it does not."""
    from types import SimpleNamespace

    def disc_at(deg: float) -> SimpleNamespace:
        a = math.radians(deg)
        return SimpleNamespace(cu=[1.2 * math.cos(a)], cv=[1.2 * math.sin(a)], rad=[1.0])

    cos_half = math.cos(math.radians(5.0))
    assert _reaches_cone(disc_at(40.0), 0.0, 0.0, 1.0, 0.0, cos_half)
    assert not _reaches_cone(disc_at(70.0), 0.0, 0.0, 1.0, 0.0, cos_half)


def test_the_quick_disc_rejection_refuses_only_discs_the_exact_test_refuses():
    """_reaches_cone's first test (no square root: the disc's offset across the cone's edge)
    passes over a disc only when the exact test would refuse it too: the same answer with
    and without it, over discs drawn just inside and just outside the cone's edge (where
    a wrong margin or sign would show), far outside it, behind the apex and around it."""
    from types import SimpleNamespace

    import numpy as np

    rng = np.random.default_rng(16)
    disagree = rejected = 0
    for _ in range(20000):
        half = rng.uniform(math.radians(1.0), math.radians(80.0))
        phi = rng.uniform(-math.pi, math.pi)
        dist = 10.0 ** rng.uniform(-3.0, 1.0)
        rad = dist * rng.uniform(0.0, 1.2)
        rho = math.asin(min(rad / dist, 1.0))
        # the disc's angle off the axis: at the edge (alpha + rho) give or take a little,
        # or anywhere
        edge = half + rho + rng.choice([-1.0, 1.0]) * 10.0 ** rng.uniform(-12.0, -1.0)
        theta = edge if rng.random() < 0.7 else rng.uniform(0.0, math.pi)
        a = phi + rng.choice([-1.0, 1.0]) * theta
        o = rng.uniform(-3.0, 3.0, 2)
        disc = SimpleNamespace(cu=[o[0] + dist * math.cos(a)], cv=[o[1] + dist * math.sin(a)],
                               rad=[rad])
        args = (disc, o[0], o[1], math.cos(phi), math.sin(phi), math.cos(half))
        exact = _reaches_cone(*args)
        disagree += exact != _reaches_cone(*args, math.sin(half))
        rejected += not exact
    assert disagree == 0
    assert rejected > 5000  # both answers were drawn often
