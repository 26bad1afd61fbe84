"""Weighted LMS fitting and the ray-polynomial intersection."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_core.polynomial import fit_polynomial, polyval, principal_axis, ray_intersection

coef = st.floats(-0.3, 0.3)


@settings(max_examples=60, deadline=None)
@given(b3=coef, b2=coef, b1=st.floats(-0.8, 0.8), c0=st.floats(-5, 5), u0=st.floats(-5, 5),
       length=st.floats(0.5, 2.0), axis=st.sampled_from([0, 1]), seed=st.integers(0, 2**16),
       noise=st.sampled_from([0.0, 0.005, 0.02]))
def test_lms_recovers_known_cubic(b3, b2, b1, c0, u0, length, axis, seed, noise):
    rng = np.random.default_rng(seed)
    n = 40
    u = np.sort(rng.uniform(u0, u0 + length, n))
    mid = u0 + length / 2

    def truth(x):
        return b3 * (x - mid) ** 3 + b2 * (x - mid) ** 2 + b1 * (x - mid) + c0

    v = truth(u) + noise * rng.standard_normal(n)
    pts = np.empty((n, 2))
    pts[:, axis], pts[:, 1 - axis] = u, v
    fit = fit_polynomial(pts, np.ones(n), 3, axis=axis, noise_std_m=noise)
    grid = np.linspace(u.min(), u.max(), 50)
    err = polyval(fit.shape, fit.c0, grid - fit.xi_ref) - truth(grid)
    # a least-squares cubic's prediction error is ~ noise * sqrt(4 / n); allow 5x of it
    assert np.sqrt(np.mean(err**2)) <= 5 * noise * math.sqrt(4 / n) + 1e-8
    assert fit.axis == axis
    assert fit.domain == (u.min(), u.max())


@settings(max_examples=60, deadline=None)
@given(angle=st.floats(-math.pi, math.pi), ox=st.floats(-10, 10), oy=st.floats(-10, 10),
       seed=st.integers(0, 2**16))
def test_fit_of_rotated_straight_wall(angle, ox, oy, seed):
    """A wall at any rotation and offset is fitted along its principal axis."""
    rng = np.random.default_rng(seed)
    s = np.linspace(-0.6, 0.6, 25)
    d = np.array([math.cos(angle), math.sin(angle)])
    normal = np.array([-d[1], d[0]])
    noise = 0.01
    pts = np.array([ox, oy]) + s[:, None] * d + (noise * rng.standard_normal(25))[:, None] * normal
    fit = fit_polynomial(pts, np.ones(25), 3, noise_std_m=noise)
    assert fit.axis == principal_axis(pts)
    grid = np.array([ox, oy]) + np.linspace(-0.5, 0.5, 11)[:, None] * d
    u, v = grid[:, fit.axis], grid[:, 1 - fit.axis]
    slope = abs(d[1 - fit.axis] / d[fit.axis])
    perp = np.abs(polyval(fit.shape, fit.c0, u - fit.xi_ref) - v) / math.sqrt(1 + slope**2)
    assert perp.max() < 6 * noise * math.sqrt(4 / 25) + 1e-8


def test_weights_pull_the_fit():
    u = np.linspace(0, 1, 20)
    v = np.where(u < 0.5, 0.0, 0.1)
    pts = np.stack([u, v], 1)
    w = np.where(u < 0.5, 100.0, 1.0)
    fit = fit_polynomial(pts, w, 1, axis=0)
    mean_low = np.mean(polyval(fit.shape, fit.c0, u[u < 0.5] - fit.xi_ref))
    assert abs(mean_low) < 0.01


@settings(max_examples=80, deadline=None)
@given(b3=coef, b2=coef, b1=st.floats(-0.5, 0.5), ox=st.floats(-1, 1), oy=st.floats(-3, -1),
       phi=st.floats(math.radians(50), math.radians(130)))
def test_ray_intersection_is_on_the_curve_and_first(b3, b2, b1, ox, oy, phi):
    shape = np.array([b3, b2, b1])
    hit = ray_intersection(0, 0.0, shape, 0.0, (-2.0, 2.0), (ox, oy), phi, t_guess=2.0)
    ts = np.linspace(1e-4, 8, 80001)
    xs, ys = ox + ts * math.cos(phi), oy + ts * math.sin(phi)
    f = polyval(shape, 0.0, xs) - ys
    inside = np.abs(xs) <= 2.0
    crossing = np.flatnonzero(inside[:-1] & inside[1:] & (np.sign(f[:-1]) != np.sign(f[1:])))
    if hit is None:
        assert len(crossing) == 0
        return
    t, slope = hit
    x, y = ox + t * math.cos(phi), oy + t * math.sin(phi)
    assert abs(polyval(shape, 0.0, x) - y) < 1e-7
    assert abs(x) <= 2.0 + 1e-9
    assert any(abs(ts[i] - t) < 2e-3 for i in crossing)


def _numpy_ray_polynomial(xi_ref, shape, c0, ou, ov, du, dv):
    """F(t) = p(ou + t du) - (ov + t dv) as numpy's polynomial routines build it."""
    poly_t = np.zeros(1)
    for b in shape:
        poly_t = np.polymul(np.polyadd(poly_t, [b]), [du, ou - xi_ref])
    return np.polysub(np.polyadd(poly_t, [c0]), [dv, ov])


def test_the_ray_polynomial_is_numpys_to_the_bit():
    from slam_core.polynomial import _ray_polynomial
    rng = np.random.default_rng(16)
    for _ in range(3000):
        shape = list(rng.uniform(-2, 2, rng.integers(1, 5)) * 10.0 ** rng.uniform(-3, 1))
        if rng.random() < 0.1:
            shape[0] = 0.0  # a leading zero numpy's polymul drops
        angle = rng.choice([0.0, math.pi / 2, math.pi, rng.uniform(-math.pi, math.pi)])
        du, dv = math.cos(angle), math.sin(angle)
        if rng.random() < 0.1:
            du = 0.0
        xi_ref, c0, ou, ov = rng.uniform(-5, 5, 4).tolist()
        ours = np.array(_ray_polynomial(xi_ref, shape, c0, ou, ov, du, dv))
        ref = _numpy_ray_polynomial(xi_ref, shape, c0, ou, ov, du, dv)
        assert ours.shape == ref.shape and np.array_equal(ours, ref)
