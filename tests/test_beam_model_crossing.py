"""The beam model's cone-edge crossings (slam_core/beam_model.py, ``_crossing``: Illinois
to |c| < 1e-12) against a reference root finder, bisection to the last bit: the first echo
is the same within the root finder's tolerance, on random cubics, sensors and beams."""

import math

from beam_strategies import curves, first_echo_args, sensors
from hypothesis import assume, given, settings

from slam_core import beam_model
from slam_core.beam_model import CurveSamples, first_echo


def bisection(coeffs, xi_ref, c0, ou, ov, du, dv, a, b, ca, cb):
    """The crossing by bisection until the bracket cannot shrink any more."""
    def c(u):
        return du * (beam_model._eval(coeffs, u - xi_ref)[0] + c0 - ov) - dv * (u - ou)
    for _ in range(200):
        m = 0.5 * (a + b)
        if m in (a, b):
            break
        cm = c(m)
        if cm == 0.0:
            return m
        if (cm <= 0.0) == (ca <= 0.0):
            a, ca = m, cm
        else:
            b = m
    return 0.5 * (a + b)


def close(x: float, y: float) -> bool:
    return math.isclose(x, y, rel_tol=1e-6, abs_tol=1e-8)


@settings(max_examples=600, deadline=None)
@given(curves, sensors)
def test_first_echo_equals_the_one_with_exact_crossings(curve, sensor):
    args = first_echo_args(curve, sensor)
    axis, xi_ref, coeffs, c0, lo, hi, o1, o2 = args[:8]
    # a sensor on the surface itself (no robot's) has its echo at t ~ 0 and either root
    # finder may round that crossing to either side: not a case the property is about
    u_o, v_o = (o1, o2) if axis == 0 else (o2, o1)
    assume(not lo <= u_o <= hi
           or abs(beam_model._eval(coeffs, u_o - xi_ref)[0] + c0 - v_o) > 1e-6)
    args += (CurveSamples(coeffs, xi_ref, c0, lo, hi),)
    fast = first_echo(*args)
    fast_crossing = beam_model._crossing
    beam_model._crossing = bisection
    try:
        exact = first_echo(*args)
    finally:
        beam_model._crossing = fast_crossing
    if (fast is None) != (exact is None):
        # only for a crossing at the sensor itself, which either root rounds to t <= 0
        assert (fast or exact)[0] < 1e-9, (fast, exact)
    elif fast is not None:
        assert fast[5] == exact[5] and all(
            close(f, e) for f, e in zip(fast[:5], exact[:5], strict=True)), (fast, exact)
