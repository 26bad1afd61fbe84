"""Hypothesis strategies shared by the beam-model property tests: a landmark's curve
``(axis, coeffs, c0, lo, width, shift)`` and a sensor ``(o1, o2, phi, half-angle, specular
limit, corner_ends)``."""

import math

from hypothesis import strategies as st

coef = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)
coord = st.floats(-4.0, 4.0, allow_nan=False, allow_infinity=False)
curves = st.tuples(st.integers(0, 1), st.lists(coef, min_size=1, max_size=5), coef,
                   st.floats(-3.0, 3.0), st.floats(0.05, 4.0), st.floats(-1.0, 1.0))
sensors = st.tuples(coord, coord, st.floats(-math.pi, math.pi),
                    st.floats(math.radians(1.0), math.radians(40.0)),
                    st.floats(math.radians(5.0), math.radians(80.0)), st.booleans())


def first_echo_args(curve: tuple, sensor: tuple) -> tuple:
    """``first_echo``'s arguments (without the samples) for a drawn curve and sensor."""
    axis, coeffs, c0, lo, width, shift = curve
    o1, o2, phi, half, spec, corner_ends = sensor
    return (axis, lo + shift * width, coeffs, c0, lo, lo + width, o1, o2, phi, math.cos(half),
            half, math.cos(spec), corner_ends)
