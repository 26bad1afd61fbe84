"""Polynomial boundary landmarks: evaluation, weighted LMS fitting, ray intersection.

A landmark of variate axis ``a`` (0 = x1-variate, 1 = x2-variate) is the curve of points
whose coordinate ``u = x[a]`` lies in the domain ``[xi_start, xi_end]`` and whose other
coordinate is ``v = x[1 - a] = p(u)``, with

    p(u) = b_m (u - xi_ref)^m + ... + b_1 (u - xi_ref) + c0.

``shape = [b_m, ..., b_1]`` (highest degree first) is fixed by extraction; ``c0`` lives in
the EKF state.  Centering on ``xi_ref`` (the domain centre) keeps the fit well conditioned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PolyFit:
    """Result of a weighted LMS fit."""

    axis: int
    xi_ref: float
    shape: np.ndarray
    """(m,) coefficients b_m..b_1."""
    c0: float
    domain: tuple[float, float]
    c0_var: float
    """Variance of c0 from the fit (residual-based, floored by the point noise)."""
    rms_m: float
    """Weighted RMS of the perpendicular-ish residuals."""
    slope_var: float = 0.0
    """Variance of the linear coefficient b_1 from the fit (0 when not fitted)."""

    def coefficients(self) -> np.ndarray:
        """All coefficients highest degree first, c0 last (numpy.polyval order)."""
        return np.append(self.shape, self.c0)


def slope_pose_jacobian(axis: int, slope: float) -> np.ndarray:
    """d b_1 / d pose (3,) of a curve seen from a pose it is rigidly attached to: a heading
    error turns it, its direction angle by the same amount, so b_1 = tan(angle) (variate x2,
    ``axis`` 0) or cot(angle) (variate x1) changes by +-(1 + b_1^2); position: none.  The
    curvature terms are left out (exact for a straight curve)."""
    return np.array([0.0, 0.0, (1.0 + slope * slope) * (1.0 if axis == 0 else -1.0)])


def taylor_shift(coefficients: np.ndarray, d: float) -> np.ndarray:
    """Coefficients (highest degree first) of q(w) = p(w + d): the same curve about an
    abscissa d further on."""
    out = np.asarray(coefficients, float).copy()
    n = len(out) - 1
    for i in range(n):  # synthetic division (Horner) by (w - (-d)), repeated
        for j in range(1, n - i + 1):
            out[j] += d * out[j - 1]
    return out


def horner(coef: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rows of polynomials without their constant term at once:
    ``sum_j coef[j] * w ** (m - j)``, j = 0 .. m-1, with ``coef`` (m, n) broadcast against
    ``w`` (..., n) (each column of ``coef`` one polynomial, highest degree first).
    Returns a new array (zeros when m = 0)."""
    if not len(coef):
        return np.zeros(np.shape(w))
    acc = coef[0] * w
    for b in coef[1:]:
        acc += b
        acc *= w
    return acc


def polyval(shape: np.ndarray, c0: float, w: np.ndarray | float) -> np.ndarray | float:
    """p at offsets ``w = u - xi_ref`` (Horner)."""
    acc = 0.0 * w
    for b in shape:
        acc = (acc + b) * w
    return acc + c0


def polyder(shape: np.ndarray, w: np.ndarray | float) -> np.ndarray | float:
    """p' at offsets ``w = u - xi_ref``."""
    m = len(shape)
    acc = 0.0 * w
    for i, b in enumerate(shape[:-1]):
        acc = (acc + (m - i) * b) * w
    return acc + shape[-1] if m else acc


def principal_axis(points: np.ndarray, weights: np.ndarray | None = None) -> int:
    """0 (x1-variate) when the points spread more along x1 than x2, else 1."""
    w = np.ones(len(points)) if weights is None else weights
    mean = np.average(points, axis=0, weights=w)
    d = points - mean
    cov = (d * w[:, None]).T @ d
    evals, evecs = np.linalg.eigh(cov)
    direction = evecs[:, -1]
    return 0 if abs(direction[0]) >= abs(direction[1]) else 1


def fit_polynomial(points: np.ndarray, weights: np.ndarray, degree: int,
                   axis: int | None = None, noise_std_m: float = 0.0) -> PolyFit:
    """Weighted least-squares fit of a degree-``degree`` polynomial to points (N, 2).

    The variate axis is the points' principal direction unless ``axis`` is given.  The
    degree is reduced when the points cannot support it (fewer than degree + 2 points, or a
    domain too short to resolve higher powers).
    """
    pts = np.asarray(points, float)
    w = np.asarray(weights, float)
    if axis is None:
        axis = principal_axis(pts, w)
    u, v = pts[:, axis], pts[:, 1 - axis]
    lo, hi = float(u.min()), float(u.max())
    xi_ref = 0.5 * (lo + hi)
    half = max(0.5 * (hi - lo), 1e-6)
    deg = min(degree, max(len(pts) - 2, 0))
    s = (u - xi_ref) / half
    # columns s^deg .. s^0, scaled by sqrt(weight)
    vander = np.vander(s, deg + 1)
    sw = np.sqrt(w / w.max())
    coef, *_ = np.linalg.lstsq(vander * sw[:, None], v * sw, rcond=None)
    resid = v - vander @ coef
    dof = max(len(pts) - (deg + 1), 1)
    rms = math.sqrt(float(np.sum(sw**2 * resid**2) / np.sum(sw**2)))
    sigma2 = max(float(np.sum(sw**2 * resid**2)) / dof, noise_std_m**2)
    gram = (vander * sw[:, None] ** 2).T @ vander
    try:
        inv = np.linalg.inv(gram)
        c0_var = float(inv[-1, -1]) * sigma2
        slope_var = float(inv[-2, -2]) * sigma2 / half**2 if deg else 0.0
    except np.linalg.LinAlgError:
        c0_var, slope_var = sigma2, 0.0
    # undo the scaling: coefficient of w^i is coef_i / half^i
    powers = np.arange(deg, -1, -1)
    unscaled = coef / half**powers
    shape = np.zeros(degree)
    if deg:
        shape[degree - deg:] = unscaled[:-1]
    return PolyFit(axis=axis, xi_ref=xi_ref, shape=shape, c0=float(unscaled[-1]),
                   domain=(lo, hi), c0_var=c0_var, rms_m=rms, slope_var=slope_var)


def sample_curve(axis: int, xi_ref: float, shape: np.ndarray, c0: float,
                 domain: tuple[float, float], n: int) -> np.ndarray:
    """``n`` points equally spaced (on the variate axis) along the curve, shape (n, 2)."""
    u = np.linspace(domain[0], domain[1], n)
    v = polyval(shape, c0, u - xi_ref)
    out = np.empty((n, 2))
    out[:, axis], out[:, 1 - axis] = u, v
    return out


def sample_arclength(axis: int, xi_ref: float, shape: np.ndarray, c0: float,
                     domain: tuple[float, float], step_m: float) -> np.ndarray:
    """Points every ``step_m`` of curvilinear abscissa along the curve, shape (K, 2)."""
    fine = sample_curve(axis, xi_ref, shape, c0, domain, 512)
    seg = np.hypot(*np.diff(fine, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    targets = np.arange(0.0, s[-1] + 1e-12, step_m)
    return np.stack([np.interp(targets, s, fine[:, 0]), np.interp(targets, s, fine[:, 1])], 1)


def ray_intersection(axis: int, xi_ref: float, shape: np.ndarray, c0: float,
                     domain: tuple[float, float], origin: tuple[float, float], phi: float,
                     t_guess: float) -> tuple[float, float] | None:
    """Distance ``t`` along the ray (origin, heading ``phi``) to the curve, and p' there
    (:func:`ray_hit` with the ray given in world coordinates)."""
    c, s = math.cos(phi), math.sin(phi)
    ou, ov = (origin[0], origin[1]) if axis == 0 else (origin[1], origin[0])
    du, dv = (c, s) if axis == 0 else (s, c)
    return ray_hit(float(xi_ref), [float(b) for b in shape], float(c0), float(domain[0]),
                   float(domain[1]), float(ou), float(ov), du, dv, float(t_guess))


def ray_hit(xi_ref: float, coeffs: list[float], c0: float, lo: float, hi: float,
            ou: float, ov: float, du: float, dv: float, t_guess: float
            ) -> tuple[float, float] | None:
    """Where the ray ``(ou, ov) + t (du, dv)`` meets the curve ``v = p(u)`` inside
    ``[lo, hi]``: ``(t, p'(u))``, or ``None`` when it meets it nowhere there at t > 0.

    Coordinates are the curve's own: u = its variate axis; ``coeffs`` = b_m .. b_1.
    Solves F(t) = p(ou + t du) - (ov + t dv) = 0 by Newton from ``t_guess`` (the measured
    range), falling back to all real roots of the polynomial in t.  Plain floats: for the
    few rays of a step this is several times faster than the same iteration over numpy
    arrays (docs/algorithm-choices.md).
    """
    t = t_guess
    f = math.inf
    der = 0.0
    for _ in range(8):
        w = ou + t * du - xi_ref
        val, der = 0.0, 0.0
        for b in coeffs:  # Horner for p - c0 and p' together
            der = der * w + val
            val = val * w + b
        der = der * w + val
        val = val * w
        f = val + c0 - (ov + t * dv)
        g = der * du - dv
        if g == 0.0:
            break
        step = f / g
        t -= step
        if abs(step) < 1e-10 or not abs(t) < 1e6:  # converged, or diverging (nan/inf)
            break
    u = ou + t * du
    if 0.0 < t < 1e6 and lo - 1e-9 <= u <= hi + 1e-9 and abs(f) < 1e-7:
        return t, der  # p' at the last iterate; the final step was < 1e-10
    return _first_root(xi_ref, coeffs, c0, lo, hi, ou, ov, du, dv)


def _ray_polynomial(xi_ref: float, shape: list[float], c0: float, ou: float, ov: float,
                    du: float, dv: float) -> list[float]:
    """Coefficients (highest power first) of F(t) = p(ou + t du) - (ov + t dv), by Horner
    in t: acc = (acc + b) (w0 + du t).  Plain floats, the same values as numpy's
    ``polymul``/``polyadd`` (which drop a product's leading zeros and sum products from
    +0.0; ``+ 0.0`` below does the latter) at a tenth of their cost."""
    w0 = ou - xi_ref
    acc = [0.0]
    for b in shape:
        acc[-1] += b
        i = 0
        while i < len(acc) - 1 and acc[i] == 0.0:
            i += 1
        a = acc[i:] if acc[i] != 0.0 else [0.0]
        if du == 0.0:
            acc = [x * w0 + 0.0 for x in a]
        else:
            acc = [a[0] * du + 0.0]
            acc += [a[j] * du + a[j - 1] * w0 + 0.0 for j in range(1, len(a))]
            acc.append(a[-1] * w0 + 0.0)
    acc[-1] += c0
    if len(acc) < 2:
        return [0.0 - dv, acc[0] - ov]
    acc[-2] -= dv
    acc[-1] -= ov
    return acc


def _first_root(xi_ref: float, coeffs: list[float], c0: float, lo: float, hi: float,
                ou: float, ov: float, du: float, dv: float) -> tuple[float, float] | None:
    """The nearest t > 0 where the ray meets the curve inside its domain, from all real
    roots of F(t) as a polynomial in t, with p' there; None when there is none."""
    poly_t = _ray_polynomial(xi_ref, coeffs, c0, ou, ov, du, dv)
    scale = max(abs(a) for a in poly_t)
    lead = next((i for i, a in enumerate(poly_t) if abs(a) > 1e-12 * scale), len(poly_t))
    if scale == 0.0 or len(poly_t) - lead < 2:
        return None
    roots = np.roots(np.array(poly_t[lead:])).tolist()
    best = None
    for r in roots:
        if abs(r.imag) > 1e-9 or r.real <= 0.0:
            continue
        u = ou + r.real * du
        if lo - 1e-9 <= u <= hi + 1e-9 and (best is None or r.real < best):
            best = r.real
    if best is None:
        return None
    return best, float(polyder(np.array(coeffs), ou + best * du - xi_ref))
