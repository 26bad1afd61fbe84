"""Polynomial → bounded-sag polyline → rigid transform → refitted polynomials."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from slam_core.geometry import transform_points
from slam_core.polynomial import PolyFit, polyval, sample_curve
from slam_core.team.polyline import fit_polyline, polynomial_to_polyline

# Deterministic (seeded) property tests that write nothing to the repo.
PROPERTY = settings(max_examples=60, deadline=None, derandomize=True, database=None)

#: Samples of the dense reference curves: the sag check, and the refit checks (distances
#: are to the segments between samples, so a few thousand suffice there).
DENSE = 20001
REFIT_DENSE = 4001


@st.composite
def cubics(draw: st.DrawFn, max_slope: float = 1.5, max_bend: float = 0.5) -> tuple:
    """A landmark ``(axis, xi_ref, shape, c0, domain)`` with bounded slope and bending.

    In the normalised offset ``s = (u − ξ_ref) / h`` (h the domain half-length) the curve is
    ``h (a3 s³ + a2 s² + a1 s) + c0``, so the shape does not depend on the scale.  The
    domain may sit off-centre with respect to ``ξ_ref``.
    """
    axis = draw(st.sampled_from([0, 1]))
    half = draw(st.floats(0.05, 1.5))
    xi_ref = draw(st.floats(-5.0, 5.0))
    a1 = draw(st.floats(-max_slope, max_slope))
    a2 = draw(st.floats(-max_bend, max_bend))
    a3 = draw(st.floats(-max_bend, max_bend))
    c0 = draw(st.floats(-5.0, 5.0))
    shift = draw(st.floats(-0.5, 0.5)) * half
    shape = np.array([a3 / half**2, a2 / half, a1])
    return axis, xi_ref, shape, c0, (xi_ref - half + shift, xi_ref + half + shift)


se2 = st.tuples(
    st.floats(-10.0, 10.0), st.floats(-10.0, 10.0), st.floats(-math.pi, math.pi)
).map(np.array)


def point_to_chain(points: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """Exact distance from each point (N, 2) to the chain of segments (K, 2), shape (N,)."""
    a = chain[:-1][None]
    e = (chain[1:] - chain[:-1])[None]
    rel = points[:, None, :] - a
    s = np.clip(np.sum(rel * e, axis=2) / np.maximum(np.sum(e * e, axis=2), 1e-300), 0.0, 1.0)
    return np.hypot(*(rel - s[..., None] * e).transpose(2, 0, 1)).min(axis=1)


def point_to_dense_curve(points: np.ndarray, dense: np.ndarray) -> np.ndarray:
    """Upper bound on the distance from each point to a densely sampled curve (M, 2).

    The distance to the segments on either side of the nearest sample: never below the
    distance to the polyline, whose own sag from the curve is ~κΔ²/8 (< 1e-8 m here).
    """
    _, idx = cKDTree(dense).query(points)
    best = np.full(len(points), np.inf)
    for lo in (idx - 1, idx):
        lo = np.clip(lo, 0, len(dense) - 2)
        a, b = dense[lo], dense[lo + 1]
        e = b - a
        rel = points - a
        s = np.clip(np.sum(rel * e, axis=1) / np.maximum(np.sum(e * e, axis=1), 1e-300), 0, 1)
        best = np.minimum(best, np.hypot(*(rel - s[:, None] * e).T))
    return best


def densify(chain: np.ndarray, per_segment: int = 200) -> np.ndarray:
    """Points along every segment of the chain (K, 2), shape ((K − 1) · per_segment, 2)."""
    f = np.linspace(0.0, 1.0, per_segment)[None, :, None]
    return (chain[:-1, None, :] * (1.0 - f) + chain[1:, None, :] * f).reshape(-1, 2)


def fit_samples(fits: list[PolyFit], n: int = 1001) -> list[np.ndarray]:
    """Dense samples (n, 2) of each fitted curve."""
    return [sample_curve(f.axis, f.xi_ref, f.shape, f.c0, f.domain, n) for f in fits]


def refit_errors(fits: list[PolyFit], truth: np.ndarray) -> tuple[float, float]:
    """Largest distance from the refits to the true curve, and from it to the refits.

    ``truth`` (M, 2) densely samples the true curve.  The second number is the coverage:
    how far the worst-covered true point is from every refit.
    """
    curves = fit_samples(fits)
    away = max(float(point_to_dense_curve(c, truth).max()) for c in curves)
    coverage = np.min([point_to_dense_curve(truth, c) for c in curves], axis=0)
    return away, float(coverage.max())


# --- polynomial_to_polyline ---------------------------------------------------------------


@PROPERTY
@given(curve=cubics(), sag=st.sampled_from([0.001, 0.005, 0.02]))
def test_sag_bound_holds_both_ways(curve, sag):
    axis, xi_ref, shape, c0, domain = curve
    chain = polynomial_to_polyline(axis, xi_ref, shape, c0, domain, max_sag_m=sag)
    dense = sample_curve(axis, xi_ref, shape, c0, domain, DENSE)
    # endpoints and vertices on the curve, in increasing variate order
    np.testing.assert_array_equal(chain[[0, -1], axis], domain)
    assert np.all(np.diff(chain[:, axis]) > 0.0)
    np.testing.assert_allclose(
        chain[:, 1 - axis], polyval(shape, c0, chain[:, axis] - xi_ref), atol=1e-12
    )
    # curve → chain (exact distances to the segments)
    assert point_to_chain(dense, chain).max() <= sag * (1 + 1e-9)
    # chain → curve
    assert point_to_dense_curve(densify(chain), dense).max() <= sag * (1 + 1e-6)


@PROPERTY
@given(curve=cubics(), sag=st.sampled_from([0.002, 0.005]))
def test_vertices_are_not_wasted(curve, sag):
    """Greedy placement: no two consecutive pieces could be one (up to the 1 % tolerance).

    Merging two neighbouring pieces into one chord must break the bound, measured on a
    dense sample (a necessary condition for near-minimal vertex counts).
    """
    axis, xi_ref, shape, c0, domain = curve
    chain = polynomial_to_polyline(axis, xi_ref, shape, c0, domain, max_sag_m=sag)
    for k in range(len(chain) - 2):
        lo, hi = chain[k, axis], chain[k + 2, axis]
        piece = sample_curve(axis, xi_ref, shape, c0, (lo, hi), 2001)
        assert point_to_chain(piece, chain[[k, k + 2]]).max() > sag


@pytest.mark.parametrize("axis", [0, 1])
def test_straight_line_gives_two_vertices(axis):
    chain = polynomial_to_polyline(axis, 1.0, np.array([0.0, 0.0, 0.7]), -2.0, (-3.0, 4.0))
    assert chain.shape == (2, 2)
    np.testing.assert_allclose(chain[:, axis], [-3.0, 4.0])
    np.testing.assert_allclose(chain[:, 1 - axis], [-2.0 + 0.7 * -4.0, -2.0 + 0.7 * 3.0])


def test_vertex_count_grows_with_curvature_and_with_tighter_sag():
    counts = [
        len(polynomial_to_polyline(0, 0.0, np.array([0.0, b2, 0.0]), 0.0, (-1.0, 1.0)))
        for b2 in (0.0, 0.05, 0.2, 0.5, 1.0)
    ]
    assert counts[0] == 2
    assert counts == sorted(counts) and counts[-1] > counts[1] + 5
    by_sag = [
        len(polynomial_to_polyline(1, 0.0, np.array([0.3, 0.5, 0.2]), 1.0, (-1.0, 1.0), s))
        for s in (0.02, 0.005, 0.001)
    ]
    assert by_sag == sorted(by_sag) and by_sag[0] < by_sag[-1]
    # near the theoretical count: a piece of a curve of curvature κ spans ≈ √(8 sag / κ)
    # of arc, so a parabola b2 u² over [−1, 1] (arc ≈ 2.96 m, κ = 1 at the apex) needs
    # about 11 pieces at 5 mm
    assert 9 <= counts[3] <= 13


def test_zero_length_domain_and_bad_input():
    chain = polynomial_to_polyline(0, 0.0, np.array([1.0, 1.0, 1.0]), 2.0, (0.5, 0.5))
    np.testing.assert_allclose(chain, [[0.5, 2.875], [0.5, 2.875]])
    with pytest.raises(ValueError):
        polynomial_to_polyline(2, 0.0, np.zeros(3), 0.0, (0.0, 1.0))
    with pytest.raises(ValueError):
        polynomial_to_polyline(0, 0.0, np.zeros(3), 0.0, (1.0, 0.0))
    with pytest.raises(ValueError):
        polynomial_to_polyline(0, 0.0, np.zeros(3), 0.0, (0.0, 1.0), max_sag_m=0.0)
    with pytest.raises(ValueError):
        polynomial_to_polyline(0, 0.0, np.array([np.nan, 0.0, 0.0]), 0.0, (0.0, 1.0))


# --- fit_polyline -------------------------------------------------------------------------


@PROPERTY
@given(curve=cubics(max_slope=1.0, max_bend=0.4), pose=se2)
def test_refit_of_transformed_chain_follows_transformed_curve(curve, pose):
    """Chain (2 mm sag) → random SE(2) → refit (1 mm RMS): within a few mm, covering it."""
    axis, xi_ref, shape, c0, domain = curve
    sag, rms = 0.002, 0.001
    chain = polynomial_to_polyline(axis, xi_ref, shape, c0, domain, max_sag_m=sag)
    fits = fit_polyline(transform_points(pose, chain), max_rms_m=rms, chain_sag_m=sag)
    truth = transform_points(pose, sample_curve(axis, xi_ref, shape, c0, domain, REFIT_DENSE))
    away, coverage = refit_errors(fits, truth)
    tol = 0.006  # sag + a cubic's worst residual at this RMS (measured: ≤ 4.5 mm)
    # the refits lie near the true curve, and together they cover all of it
    assert away <= tol
    assert coverage <= tol
    for fit in fits:
        assert fit.rms_m <= rms or fit.domain[1] - fit.domain[0] <= 0.1
        assert fit.c0_var == pytest.approx(fit.rms_m**2)
        assert fit.shape.shape == (3,)


@PROPERTY
@given(curve=cubics(max_slope=1.0, max_bend=0.4), pose=se2)
def test_refit_with_defaults_and_on_chords(curve, pose):
    """Default settings (5 mm sag, 2 mm RMS), spline and chord sampling: within 1 cm."""
    axis, xi_ref, shape, c0, domain = curve
    chain = transform_points(pose, polynomial_to_polyline(axis, xi_ref, shape, c0, domain))
    truth = transform_points(pose, sample_curve(axis, xi_ref, shape, c0, domain, REFIT_DENSE))
    for fits in (fit_polyline(chain), fit_polyline(chain, chain_sag_m=None)):
        away, coverage = refit_errors(fits, truth)
        assert away <= 0.01
        assert coverage <= 0.01


def test_spline_sampling_removes_the_chords_inward_bias():
    """A circular-ish arc at 5 mm sag: chord samples fit ~3 mm inside, spline samples not."""
    shape, domain = np.array([0.0, 0.4, 0.0]), (-0.8, 0.8)
    chain = polynomial_to_polyline(0, 0.0, shape, 0.0, domain, max_sag_m=0.005)
    u = np.linspace(-0.7, 0.7, 101)
    errors = {}
    for sag in (0.005, None):
        (fit,) = fit_polyline(chain, chain_sag_m=sag)
        assert fit.axis == 0
        err = polyval(fit.shape, fit.c0, u - fit.xi_ref) - polyval(shape, 0.0, u)
        errors[sag] = float(np.sqrt(np.mean(err**2)))
    assert errors[None] > 0.002
    assert errors[0.005] < 0.3 * errors[None]


@PROPERTY
@given(
    tx=st.floats(-5.0, 5.0),
    ty=st.floats(-5.0, 5.0),
    b=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.5, 0.5)),
    c0=st.floats(-3.0, 3.0),
)
def test_quarter_turn_makes_x1_variate_landmark_x2_variate(tx, ty, b, c0):
    """Rotating (u, p(u)) by +90° gives (−p(u) + tx, u + ty): exactly x2-variate."""
    shape, domain = np.array(b), (-1.0, 1.0)
    chain = polynomial_to_polyline(0, 0.0, shape, c0, domain)
    fits = fit_polyline(transform_points(np.array([tx, ty, math.pi / 2]), chain))
    assert len(fits) == 1
    (fit,) = fits
    assert fit.axis == 1
    assert fit.domain == pytest.approx((ty - 1.0, ty + 1.0), abs=1e-9)
    x2 = np.linspace(ty - 1.0, ty + 1.0, 201)
    expected_x1 = tx - polyval(shape, c0, x2 - ty)
    np.testing.assert_allclose(polyval(fit.shape, fit.c0, x2 - fit.xi_ref), expected_x1,
                               atol=0.003)


def test_folded_chain_is_split_into_functions():
    """A U-turn (half circle) is no function of either axis: it is split until each is."""
    theta = np.linspace(0.0, math.pi, 40)
    chain = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # radius 1 m, sag ≈ 0.8 mm
    fits = fit_polyline(chain, chain_sag_m=0.001)
    assert len(fits) >= 2
    dense_theta = np.linspace(0.0, math.pi, 5001)
    circle = np.stack([np.cos(dense_theta), np.sin(dense_theta)], axis=1)
    assert refit_errors(fits, circle)[1] < 0.005
    for fit in fits:
        pts = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, 200)
        assert np.abs(np.hypot(pts[:, 0], pts[:, 1]) - 1.0).max() < 0.005


def test_straight_chain_is_one_exact_line():
    chain = np.array([[0.0, 0.0], [0.3, 0.3], [1.0, 1.0], [1.0, 1.0]])  # repeated vertex
    (fit,) = fit_polyline(chain)
    np.testing.assert_allclose(fit.shape, [0.0, 0.0, 1.0], atol=1e-9)
    assert fit.c0 == pytest.approx(0.5) and fit.rms_m < 1e-9
    assert fit.domain == pytest.approx((0.0, 1.0))
    (vertical,) = fit_polyline(np.array([[2.0, -1.0], [2.0, 1.0]]))
    assert vertical.axis == 1 and vertical.c0 == pytest.approx(2.0)


def test_noise_std_enters_c0_variance():
    chain = np.array([[0.0, 0.0], [1.0, 0.0]])
    (fit,) = fit_polyline(chain, noise_std_m=0.01)
    assert fit.c0_var == pytest.approx(1e-4)


@pytest.mark.parametrize(
    "vertices, kwargs",
    [
        (np.zeros((3, 3)), {}),
        (np.array([[0.0, 0.0]]), {}),
        (np.array([[1.0, 1.0], [1.0, 1.0]]), {}),
        (np.array([[0.0, 0.0], [np.nan, 1.0]]), {}),
        (np.array([[0.0, 0.0], [1.0, 1.0]]), {"max_rms_m": 0.0}),
        (np.array([[0.0, 0.0], [1.0, 1.0]]), {"chain_sag_m": -1.0}),
        (np.array([[0.0, 0.0], [1.0, 1.0]]), {"degree": 0}),
    ],
)
def test_fit_polyline_rejects_bad_input(vertices, kwargs):
    with pytest.raises(ValueError):
        fit_polyline(vertices, **kwargs)
