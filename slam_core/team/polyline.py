"""Polynomial ↔ bounded-sag polyline, for moving landmarks between robots' frames (§7).

A rotated polynomial is no longer a polynomial.  The receiver of a teammate's landmark
therefore

1. turns it into a piecewise-linear chain whose distance to the curve is at most
   ``max_sag_m`` (:func:`polynomial_to_polyline`),
2. maps the chain's vertices into its own start frame (a rigid transform maps the chain
   exactly: the sag bound survives), e.g. with
   :meth:`slam_core.team.transform.FrameTransform.apply`, and
3. refits one or more polynomials to the transformed chain (:func:`fit_polyline`).

Landmark conventions are those of :mod:`slam_core.polynomial`: variate axis ``a`` (0 = x1,
1 = x2), ``u = x[a]`` in the domain, ``v = x[1 − a] = p(u)``,
``p(u) = b_m w^m + … + b_1 w + c0`` with ``w = u − ξ_ref``.  All lengths are metres.

The sag bound
-------------
Take one piece of the curve between two vertices ``A = (u_a, p(u_a))`` and
``B = (u_b, p(u_b))`` and the chord slope ``s = (p(u_b) − p(u_a)) / (u_b − u_a)``.  The
vertical deviation from the chord is

    e(u) = p(u) − p(u_a) − s (u − u_a),      e(u_a) = e(u_b) = 0,

so a curve point lies ``|e(u)| / √(1 + s²)`` from the chord's line.  Its projection onto
the chord, as a fraction of the chord, has derivative ∝ ``1 + s p'(u)``.  When that is ≥ 0
on the piece, the projection runs monotonically from A to B, hence

* every curve point projects inside the chord: its distance to the chord is the distance
  to the line, ≤ ``h = max|e| / √(1 + s²)``;
* every chord point is the projection of some curve point (intermediate values): its
  distance to the curve is ≤ ``h`` too.

So the Hausdorff distance between piece and chord is ≤ ``h``.  ``max|e|`` is exact: ``e``
is extreme where ``p'(u) = s`` (real roots of a polynomial of degree m − 1, in closed form
for the cubic's quadratic), and ``min(1 + s p')`` sits at the ends or where ``p'' = 0``.
A piece is accepted when ``1 + s p' ≥ 0`` and ``h ≤ max_sag_m``.  The chain is the union of
the pieces, so its Hausdorff distance to the curve is ≤ ``max_sag_m``.

Vertex placement is greedy: from each vertex, the farthest end of an accepted piece is
found by bisection (to 1 % of the piece length), which is the fewest vertices for the
greedy order up to that tolerance.  A straight piece gives two vertices.

Pure computation: no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Generator
from dataclasses import replace

import numpy as np

from slam_core.geometry import run_to_end
from slam_core.polynomial import PolyFit, fit_polynomial

#: Relative length tolerance of the bisection that places each vertex.
_BISECT_REL_TOL = 0.01


class NotAKnotSpline:
    """The interpolating cubic spline with not-a-knot ends through ``y`` (n, d) at strictly
    increasing ``x`` (n,), n >= 3: what ``scipy.interpolate.CubicSpline(x, y, axis=0)``
    gives (a parabola for n = 3), written with numpy alone so that the onboard daemon does
    not load scipy for it.  ``spline(xp)`` evaluates at any shape of ``xp``
    (extrapolating the end pieces), returning ``xp.shape + (d,)``."""

    def __init__(self, x: np.ndarray, y: np.ndarray) -> None:
        x, y = np.asarray(x, float), np.asarray(y, float)
        n = len(x)
        if n < 3 or y.shape[0] != n:
            raise ValueError("a not-a-knot spline needs n >= 3 points, as many x as y")
        dx = np.diff(x)
        dxr = dx.reshape((n - 1,) + (1,) * (y.ndim - 1))
        slope = np.diff(y, axis=0) / dxr
        # the slopes s_i at the points: continuity of the second derivative inside,
        # continuity of the third one at the first and last inner points
        A = np.zeros((n, n))
        b = np.empty_like(y)
        if n == 3:  # one parabola through the three points
            A[0, :2] = 1.0
            A[1] = dx[1], 2.0 * (dx[0] + dx[1]), dx[0]
            A[2, 1:] = 1.0
            b[0], b[2] = 2.0 * slope[0], 2.0 * slope[1]
            b[1] = 3.0 * (dxr[0] * slope[1] + dxr[1] * slope[0])
        else:
            i = np.arange(1, n - 1)
            A[i, i - 1], A[i, i], A[i, i + 1] = dx[1:], 2.0 * (dx[:-1] + dx[1:]), dx[:-1]
            b[1:-1] = 3.0 * (dxr[1:] * slope[:-1] + dxr[:-1] * slope[1:])
            d = x[2] - x[0]
            A[0, 0], A[0, 1] = dx[1], d
            b[0] = ((dxr[0] + 2.0 * d) * dxr[1] * slope[0] + dxr[0] ** 2 * slope[1]) / d
            d = x[-1] - x[-3]
            A[-1, -1], A[-1, -2] = dx[-2], d
            b[-1] = (dxr[-1] ** 2 * slope[-2] + (2.0 * d + dxr[-1]) * dxr[-2] * slope[-1]) / d
        s = np.linalg.solve(A, b.reshape(n, -1)).reshape(y.shape)
        t = (s[:-1] + s[1:] - 2.0 * slope) / dxr
        # piece k on [x_k, x_k+1]: ((c0 h + c1) h + c2) h + c3, h = xp - x_k
        self._x = x
        self._c = (t / dxr, (slope - s[:-1]) / dxr - t, s[:-1], y[:-1])

    def __call__(self, xp: np.ndarray) -> np.ndarray:
        xp = np.asarray(xp, float)
        k = np.clip(np.searchsorted(self._x, xp, side="right") - 1, 0, len(self._x) - 2)
        h = (xp - self._x[k])[..., None]
        c0, c1, c2, c3 = (c[k] for c in self._c)
        return ((c0 * h + c1) * h + c2) * h + c3


def _horner(coef: tuple[float, ...], w: float) -> float:
    """Polynomial with coefficients ``coef`` (highest degree first) at ``w``."""
    acc = 0.0
    for c in coef:
        acc = acc * w + c
    return acc


def _derivative(coef: tuple[float, ...]) -> tuple[float, ...]:
    """Coefficients of the derivative, highest degree first (``()`` for a constant)."""
    n = len(coef) - 1
    return tuple((n - i) * c for i, c in enumerate(coef[:-1]))


def _roots_inside(coef: tuple[float, ...], lo: float, hi: float) -> list[float]:
    """Real roots in the open interval (lo, hi) of the polynomial ``coef``.

    Closed form up to degree 2 (what a cubic's derivatives need), ``numpy.roots`` above.
    """
    # strip leading zeros
    k = 0
    while k < len(coef) and coef[k] == 0.0:
        k += 1
    c = coef[k:]
    if len(c) <= 1:
        return []
    if len(c) == 2:
        roots = [-c[1] / c[0]]
    elif len(c) == 3:
        a, b, q = c
        disc = b * b - 4.0 * a * q
        if disc < 0.0:
            return []
        # numerically stable quadratic roots: t = -(b + sign(b) √disc) / 2
        t = -0.5 * (b + math.copysign(math.sqrt(disc), b))
        roots = [t / a]
        if t != 0.0:
            roots.append(q / t)
    else:
        roots = [r.real for r in np.roots(c) if abs(r.imag) <= 1e-12 * max(1.0, abs(r))]
    return [r for r in roots if lo < r < hi]


def _piece_sag(coef: tuple[float, ...], der: tuple[float, ...], der2: tuple[float, ...],
               wa: float, wb: float) -> float:
    """Bound on the Hausdorff distance between the curve piece over [wa, wb] and its chord.

    ``wa < wb`` are offsets from ``ξ_ref``; ``coef``, ``der``, ``der2`` are p, p', p''.
    Returns ``inf`` when the curve's projection onto the chord is not monotone (the bound of
    the module docstring does not apply; the caller shortens the piece).
    """
    pa, pb = _horner(coef, wa), _horner(coef, wb)
    # s = (p(w_b) − p(w_a)) / (w_b − w_a)
    s = (pb - pa) / (wb - wa)
    # monotone projection: min of 1 + s p'(w) over the ends and the zeros of p''
    for w in (wa, wb, *_roots_inside(der2, wa, wb)):
        if 1.0 + s * _horner(der, w) < 0.0:
            return math.inf
    # max |e| over the zeros of e'(w) = p'(w) − s;  e(w) = p(w) − p(w_a) − s (w − w_a)
    slope_eq = der[:-1] + (der[-1] - s,) if der else (-s,)
    e_max = 0.0
    for w in _roots_inside(slope_eq, wa, wb):
        e_max = max(e_max, abs(_horner(coef, w) - pa - s * (w - wa)))
    # h = max|e| / √(1 + s²)
    return e_max / math.sqrt(1.0 + s * s)


def _on_chords(tau: np.ndarray, t: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points of the chain ``pts`` (K, 2) at chord-length parameters ``tau`` (any shape).

    ``t`` (K,) is the chord-length parameter of the vertices.  Returns shape ``(*tau.shape,
    2)``, metres.
    """
    return np.stack([np.interp(tau, t, pts[:, 0]), np.interp(tau, t, pts[:, 1])], axis=-1)


def polynomial_to_polyline(axis: int, xi_ref: float, shape: np.ndarray, c0: float,
                           domain: tuple[float, float], max_sag_m: float = 0.005) -> np.ndarray:
    """Vertices of a chain on the landmark curve whose distance to it is ≤ ``max_sag_m``.

    Parameters
    ----------
    axis : int
        Variate axis, 0 (x1-variate) or 1 (x2-variate).
    xi_ref : float
        Reference abscissa ``ξ_ref`` of the polynomial, metres.
    shape : array_like, shape (m,)
        ``[b_m, …, b_1]``, highest degree first (units m^(1−i)).
    c0 : float
        Position coefficient, metres.
    domain : tuple of float
        ``(ξ_start, ξ_end)`` on the variate axis, metres, ``ξ_start ≤ ξ_end``.
    max_sag_m : float
        Largest allowed distance between the curve and the chain, metres (> 0).

    Returns
    -------
    np.ndarray, shape (K, 2)
        Vertices ``[x1, x2]`` on the curve in order of increasing variate, the first and
        last at the domain endpoints; K ≥ 2 (two equal rows for a zero-length domain).
        The Hausdorff distance between the curve and the chain is ≤ ``max_sag_m``
        (module docstring).
    """
    if axis not in (0, 1):
        raise ValueError(f"axis must be 0 or 1, got {axis!r}")
    b = np.asarray(shape, dtype=float)
    if b.ndim != 1:
        raise ValueError(f"shape must be one-dimensional, got shape {b.shape}")
    lo, hi = float(domain[0]), float(domain[1])
    if not all(math.isfinite(x) for x in (xi_ref, c0, lo, hi)) or not np.all(np.isfinite(b)):
        raise ValueError("xi_ref, shape, c0 and domain must be finite")
    if lo > hi:
        raise ValueError(f"domain start {lo!r} exceeds its end {hi!r}")
    if not (math.isfinite(max_sag_m) and max_sag_m > 0.0):
        raise ValueError(f"max_sag_m must be positive and finite, got {max_sag_m!r}")

    coef = (*(float(x) for x in b), float(c0))
    der = _derivative(coef)
    der2 = _derivative(der)
    w_lo, w_hi = lo - xi_ref, hi - xi_ref
    knots = [w_lo]
    if w_hi > w_lo:
        start = w_lo
        while start < w_hi:
            if _piece_sag(coef, der, der2, start, w_hi) <= max_sag_m:
                end = w_hi
            else:
                # invariant: [start, good] accepted (or good == start), [start, bad] rejected
                good, bad = start, w_hi
                while good == start or bad - good > _BISECT_REL_TOL * (good - start):
                    mid = 0.5 * (good + bad)
                    if not start < mid < bad:
                        break  # float resolution
                    if _piece_sag(coef, der, der2, start, mid) <= max_sag_m:
                        good = mid
                    else:
                        bad = mid
                if good == start:
                    # a piece short enough is straight to first order: only absurd
                    # coefficients get here
                    raise ValueError(f"no chord within max_sag_m={max_sag_m!r} of the curve "
                                     f"at float precision near u = {start + xi_ref!r}")
                end = good
            knots.append(end)
            start = end
    else:
        knots.append(w_hi)

    w = np.array(knots)
    out = np.empty((len(w), 2))
    out[:, axis] = w + xi_ref
    out[:, 1 - axis] = [_horner(coef, x) for x in knots]
    # the endpoints exactly as given, not re-derived from the offsets
    out[0, axis], out[-1, axis] = lo, hi
    return out


def fit_polyline(vertices: np.ndarray, degree: int = 3, max_rms_m: float = 0.002,
                 noise_std_m: float = 0.0, *, chain_sag_m: float | None = 0.005,
                 step_m: float = 0.01, min_length_m: float = 0.1) -> list[PolyFit]:
    """Polynomials (``fit_polynomial``, principal variate axis) covering a chain
    (:func:`fit_polyline_stepwise` run to its end).

    The chain is resampled every ``step_m`` of arc length and fitted; a fit is split at the
    chain's middle vertex, and both halves refitted, when the samples fold back along the
    fit's variate axis (then it is not a function of that axis), or when its RMS residual
    exceeds ``max_rms_m`` and the piece is longer than ``min_length_m``.  Neighbouring
    pieces share the split vertex, so the domains of the returned fits cover the chain.

    Where the samples are taken: the vertices of a chain from
    :func:`polynomial_to_polyline` lie on a smooth curve, but its chords all sit on the
    concave side of it, by up to the sag; fitting the chords shifts the refit inwards by
    about two thirds of the sag.  With ``chain_sag_m`` given (the default), the samples are
    instead taken on the chord-length-parametrised cubic spline through the vertices, which
    follows the curve between them.  Where the vertices are sparse (an S-bend spanned by
    three or four of them) the spline can bulge further from a chord than the curve can;
    the curve lies within ``chain_sag_m`` of the chain, so the spline's offset from each
    chord is scaled down, span by span, to at most ``chain_sag_m``.  Both the spline and
    the chain are equivariant under rigid transforms: the frame of the vertices does not
    matter.  ``chain_sag_m=None`` samples the chords (a chain with real corners).

    Accuracy, measured on 1 000 random cubics (slope ≤ 1, domains 0.1–3 m) under random
    rigid transforms (``tests/test_team_polyline.py``): with the defaults (5 mm chain, 2 mm
    RMS) every refit lies within 8.8 mm of the true curve and covers it to 8.8 mm (99 % of
    cases within 7.6 mm), 1.7 fits per landmark on average; with a 2 mm chain and 1 mm RMS,
    within 4.4 mm, 2.0 fits.  The worst points are at the fits' ends.  With a 1 cm RMS
    bound the worst refit is 4 cm off (99 %: 3.4 cm), above the 2 cm range noise.

    Parameters
    ----------
    vertices : array_like, shape (K, 2)
        Chain vertices ``[x1, x2]`` in order, metres; K ≥ 2, at least two distinct.
        Consecutive repeated vertices are dropped.
    degree : int
        Polynomial degree m of the fits (``PolyFit.shape`` has m entries).
    max_rms_m : float
        Largest accepted RMS residual (along the dependent axis) of one fit, metres.
    noise_std_m : float
        Standard deviation of the vertices' own position noise, metres; see ``c0_var``.
    chain_sag_m : float or None
        The sag bound the chain was built with, metres: sample the interpolating spline,
        its offset from each chord limited to this; ``None``: sample the chords.
    step_m : float
        Arc-length spacing of the samples, metres (at least ``2 degree + 2`` samples per
        fit).
    min_length_m : float
        Pieces of at most this arc length are not split for a poor RMS (they still are
        when they fold back), metres.

    Returns
    -------
    list of PolyFit
        In chain order.  ``c0_var = rms_m² + noise_std_m²`` (m²): the misfit of a chain is
        systematic, not independent noise, so it does not shrink with the number of
        samples; the caller adds the transform's and the sender's uncertainty.
    """
    return run_to_end(fit_polyline_stepwise(
        vertices, degree, max_rms_m, noise_std_m, chain_sag_m=chain_sag_m, step_m=step_m,
        min_length_m=min_length_m))


def fit_polyline_stepwise(vertices: np.ndarray, degree: int = 3, max_rms_m: float = 0.002,
                          noise_std_m: float = 0.0, *, chain_sag_m: float | None = 0.005,
                          step_m: float = 0.01, min_length_m: float = 0.1
                          ) -> Generator[None, None, list[PolyFit]]:
    """:func:`fit_polyline` in units of work: yields after the spline and after each
    polynomial fitted; returns the same fits.  Invalid arguments raise at the first step."""
    pts = np.asarray(vertices, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"vertices must have shape (K, 2), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise ValueError("vertices must be finite")
    if degree < 1:
        raise ValueError(f"degree must be >= 1, got {degree!r}")
    for name, value in (("max_rms_m", max_rms_m), ("step_m", step_m)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    if not (math.isfinite(noise_std_m) and noise_std_m >= 0.0):
        raise ValueError(f"noise_std_m must be >= 0 and finite, got {noise_std_m!r}")
    if chain_sag_m is not None and not (math.isfinite(chain_sag_m) and chain_sag_m > 0.0):
        raise ValueError(f"chain_sag_m must be positive and finite or None, got {chain_sag_m!r}")
    if not min_length_m >= 0.0:
        raise ValueError(f"min_length_m must be >= 0, got {min_length_m!r}")
    if len(pts) >= 2:
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 0.0])
        pts = pts[keep]
    if len(pts) < 2:
        raise ValueError("the chain needs at least two distinct vertices")

    # chord-length parameter t_k of vertex k, metres
    t = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    n_span = len(pts) - 1
    spline = NotAKnotSpline(t, pts) if chain_sag_m is not None and n_span >= 2 else None
    if spline is not None:
        # per span k, the factor f_k that keeps |f_k (S(τ) − C(τ))| ≤ chain_sag_m, with S the
        # spline and C the chord, checked on 17 points per span
        frac = np.linspace(0.0, 1.0, 17)
        tau = t[:-1, None] + np.diff(t)[:, None] * frac
        bulge = np.hypot(*(spline(tau) - _on_chords(tau, t, pts)).transpose(2, 0, 1)).max(axis=1)
        factor = np.minimum(1.0, chain_sag_m / np.maximum(bulge, np.finfo(float).tiny))
    min_samples = 2 * degree + 2
    yield

    def samples_between(t_a: float, t_b: float, n: int, chords: bool) -> np.ndarray:
        tt = np.linspace(t_a, t_b, n)
        on_chain = _on_chords(tt, t, pts)
        if spline is None or chords:
            return on_chain
        span = np.clip(np.searchsorted(t, tt, side="right") - 1, 0, n_span - 1)
        # p = C(τ) + f_k (S(τ) − C(τ))
        return on_chain + factor[span, None] * (spline(tt) - on_chain)

    def fit_piece(i: int, j: int) -> Generator[None, None, list[PolyFit]]:
        length = float(t[j] - t[i])
        n = max(math.ceil(length / step_m) + 1, min_samples)
        samples = samples_between(t[i], t[j], n, chords=False)
        fit = fit_polynomial(samples, np.ones(n), degree, axis=None, noise_std_m=noise_std_m)
        yield
        du = np.diff(samples[:, fit.axis])
        folded = not (np.all(du > 0.0) or np.all(du < 0.0))
        if j - i >= 2 and (folded or (fit.rms_m > max_rms_m and length > min_length_m)):
            mid = (i + j) // 2
            return (yield from fit_piece(i, mid)) + (yield from fit_piece(mid, j))
        if folded:
            # one segment whose spline piece folds: its chord never does
            samples = samples_between(t[i], t[j], n, chords=True)
            fit = fit_polynomial(samples, np.ones(n), degree, axis=None,
                                 noise_std_m=noise_std_m)
            yield
        return [replace(fit, c0_var=fit.rms_m**2 + noise_std_m**2)]

    return (yield from fit_piece(0, len(pts) - 1))
