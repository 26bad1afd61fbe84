"""Beam-aware range prediction: the first echo a wide-beam sonar hears from a polynomial.

A sonar reports the time of flight of the *nearest* surface point inside its beam cone
that sends the sound back (Leonard & Durrant-Whyte 1992; mock_hw/sonar.py is the
emulator's version).  A smooth surface sends it back only near normal incidence (the
specular limit); a corner of two walls sends it back from any direction.  For one sensor
(origin ``o``, axis heading ``phi``, half-angle ``alpha``, specular limit ``beta``) and one
polynomial landmark, the first echo is the nearest of:

* the **perpendicular foot**: the curve point nearest to ``o``, where the incidence is 0,
  when it lies inside the cone (a wall answers with its perpendicular distance);
* an **end point** of the landmark inside the cone, if its incidence is under ``beta`` or
  ``corner_ends`` is set (a landmark's end is most often where it meets another wall);
* where a **cone edge** ray ``phi +- alpha`` meets the curve, when its incidence there is
  under ``beta`` (the perpendicular foot is outside the beam, but the wall still faces it).

Jacobians: for the foot and the end points r = |P - o| with P at a stationary (foot) or
fixed (end) abscissa, so dr/dc0 = (P_v - o_v) / r, dr/do = -(P - o) / r, dr/dphi = 0
(envelope theorem for the foot).  For a cone edge it is the ray's Jacobian along the edge
(as in slam_core.slam's thin-ray rows).  Plain floats: a step evaluates a handful of these.
"""

from __future__ import annotations

import math

FOOT, END, EDGE = 1, 2, 3
"""Which kind of point answered (for reports and tests)."""

_SAMPLES = 9


def _eval(coeffs: list[float], w: float) -> tuple[float, float, float]:
    """p - c0, p' and p'' at offset ``w`` (Horner)."""
    val = der = der2 = 0.0
    for b in coeffs:
        der2 = der2 * w + 2.0 * der
        der = der * w + val
        val = val * w + b
    der2 = der2 * w + 2.0 * der
    der = der * w + val
    val = val * w
    return val, der, der2


class CurveShape:
    """The part of a landmark's :class:`CurveSamples` that does not depend on ``c0``: the
    sample abscissae, ``p - c0`` there, the discs' centres along ``u`` and radii.  A
    landmark's shape changes only when it is refitted, while ``c0`` moves with every
    update: kept across steps, it makes the samples of a step one addition each
    (:meth:`at`)."""

    __slots__ = ("coeffs", "xi_ref", "lo", "hi", "us", "pv", "cu", "rad")

    def __init__(self, coeffs: list[float], xi_ref: float, lo: float, hi: float) -> None:
        self.coeffs, self.xi_ref, self.lo, self.hi = coeffs, xi_ref, lo, hi
        span = hi - lo
        us, pv = [], []
        for j in range(_SAMPLES):
            u = lo + span * j / (_SAMPLES - 1)
            w = u - xi_ref
            val = 0.0
            for b in coeffs:  # Horner, the value alone (as _eval computes it)
                val = val * w + b
            us.append(u)
            pv.append(val * w)
        self.us, self.pv = us, pv
        # |p''| over the domain: bounded term by term at the largest |w|
        w_max = max(abs(lo - xi_ref), abs(hi - xi_ref))
        m, curv, power = len(coeffs), 0.0, 1.0
        for i in range(m - 2, -1, -1):  # coeffs[i] multiplies w^(m - i)
            e = m - i
            curv += e * (e - 1) * abs(coeffs[i]) * power
            power *= w_max
        h = span / (_SAMPLES - 1)
        sag = 0.125 * h * h * curv
        self.cu = [0.5 * (us[j] + us[j + 1]) for j in range(_SAMPLES - 1)]
        # the chord from the c0-free values: it differs from the one of the values with c0
        # by their rounding, far less than the radii's enlargement
        self.rad = [0.5 * math.hypot(us[j + 1] - us[j], pv[j + 1] - pv[j]) * (1.0 + 1e-9)
                    + sag * (1.0 + 1e-9) + _SLACK_M for j in range(_SAMPLES - 1)]

    def is_of(self, coeffs: list[float], xi_ref: float, lo: float, hi: float) -> bool:
        """Made from exactly these shape coefficients, reference and domain."""
        return (self.coeffs == coeffs and self.xi_ref == xi_ref and self.lo == lo
                and self.hi == hi)

    def at(self, c0: float) -> CurveSamples:
        """The samples of the landmark with this shape at ``c0``."""
        samples = CurveSamples.__new__(CurveSamples)
        vs = samples.vs = [p + c0 for p in self.pv]
        samples.us, samples.cu, samples.rad = self.us, self.cu, self.rad
        samples.cv = [0.5 * (a + b) for a, b in zip(vs, vs[1:], strict=False)]
        return samples


class ShapeCache(dict[int, CurveShape]):
    """Slot -> the :class:`CurveShape` last made for it (a filter's cache, not its state:
    the repr names it without its content, so that a digest of a filter's attributes, e.g.
    ``teamlink.rendezvous.slam_digest``, is the same whatever has been cached)."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "ShapeCache()"


class CurveSamples:
    """What :func:`first_echo` needs of one landmark whatever the sensor: its curve at
    ``_SAMPLES`` equally spaced abscissae over the domain, and for each interval between two
    samples a disc holding every curve point over it (centre ``cu, cv``, radius ``rad``:
    half the chord plus the chord's sag bound ``h^2 max|p''| / 8``, a little enlarged for
    rounding).  Computed once per landmark and step, shared by the beams that look at it
    (:meth:`CurveShape.at`; the constructor makes the shape too)."""

    __slots__ = ("us", "vs", "cu", "cv", "rad")

    def __init__(self, coeffs: list[float], xi_ref: float, c0: float, lo: float, hi: float
                 ) -> None:
        made = CurveShape(coeffs, xi_ref, lo, hi).at(c0)
        self.us, self.vs, self.cu, self.cv, self.rad = made.us, made.vs, made.cu, made.cv, \
            made.rad


_SLACK_M = 1e-9
"""Added to the discs' radii: far more than the rounding of the curve's values."""


def first_echo(axis: int, xi_ref: float, coeffs: list[float], c0: float, lo: float,
               hi: float, o1: float, o2: float, phi: float, cos_half: float, half_rad: float,
               cos_spec: float, corner_ends: bool = True, samples: CurveSamples | None = None
               ) -> tuple[float, float, float, float, float, int, float] | None:
    """Predicted first echo of the sensor at world ``(o1, o2)`` with axis heading ``phi``
    (rad) from the landmark ``v = c0 + sum b (u - xi_ref)^j`` on ``u in [lo, hi]`` of
    variate ``axis``.

    ``cos_half`` = cos(alpha), ``half_rad`` = alpha, ``cos_spec`` = cos(beta);
    ``samples``: the landmark's :class:`CurveSamples` when the caller has them (the same
    values are computed otherwise).  Returns ``(r, dr/do1, dr/do2, dr/dphi, dr/dc0,
    kind)`` or ``None`` when the landmark sends nothing back into this beam.
    """
    if axis == 0:
        ou, ov = o1, o2
        du, dv = math.cos(phi), math.sin(phi)
    else:
        ou, ov = o2, o1
        du, dv = math.sin(phi), math.cos(phi)
    best: tuple[float, float, float, float, float, int, float] | None = None
    if samples is None:
        samples = CurveSamples(coeffs, xi_ref, c0, lo, hi)
    us, vs = samples.us, samples.vs
    if not _reaches_cone(samples, ou, ov, du, dv, cos_half, math.sin(half_rad)):
        return None

    # --- nearest curve point over the domain: samples, then Newton on the stationarity
    # condition f(u) = (u - ou) + (p(u) - ov) p'(u) = 0 inside the bracketing samples
    j_best, d_best, j = 0, math.inf, 0
    for us_j, vs_j in zip(us, vs, strict=True):
        eu, ev = us_j - ou, vs_j - ov
        d = eu * eu + ev * ev
        if d < d_best:
            j_best, d_best = j, d
        j += 1
    # the bracketing samples (us[j] is lo + span * j / (_SAMPLES - 1))
    a = us[j_best - 1] if j_best > 0 else us[0]
    b = us[j_best + 1] if j_best < _SAMPLES - 1 else us[-1]
    u = us[j_best]
    kind = FOOT
    for _ in range(12):
        w = u - xi_ref
        val = der = der2 = 0.0
        for coef in coeffs:  # _eval, inline
            der2 = der2 * w + 2.0 * der
            der = der * w + val
            val = val * w + coef
        der2 = der2 * w + 2.0 * der
        der = der * w + val
        pv = val * w + c0 - ov
        f = (u - ou) + pv * der
        g = 1.0 + der * der + pv * der2
        step = f / g if g > 0.0 else (b - a) * (-0.5 if f < 0 else 0.5)
        nu = u - step
        if nu <= a:
            nu = a
        elif nu >= b:
            nu = b
        if abs(nu - u) < 1e-10:
            u = nu
            break
        u = nu
    if u <= lo + 1e-9 or u >= hi - 1e-9:
        u = lo if u <= lo + 1e-9 else hi
        kind = END
    val, der, _ = _eval(coeffs, u - xi_ref)
    eu, ev = u - ou, val + c0 - ov
    r = math.hypot(eu, ev)
    if r > 1e-9 and eu * du + ev * dv >= r * cos_half:
        if kind == FOOT or corner_ends or abs(ev - der * eu) >= r * cos_spec * math.sqrt(
                1.0 + der * der):
            return _point_rows(axis, eu, ev, r, kind, u)
        # an end seen too obliquely: look at the other candidates

    # --- the nearest point is outside the beam: the ends inside it, the cone's edges
    for ue in (lo, hi):
        val, der, _ = _eval(coeffs, ue - xi_ref)
        eu, ev = ue - ou, val + c0 - ov
        r = math.hypot(eu, ev)
        if r <= 1e-9 or eu * du + ev * dv < r * cos_half:
            continue
        if not corner_ends and abs(ev - der * eu) < r * cos_spec * math.sqrt(1.0 + der * der):
            continue
        if best is None or r < best[0]:
            best = _point_rows(axis, eu, ev, r, END, ue)
    for sign in (1.0, -1.0):
        psi = phi + sign * half_rad
        if axis == 0:
            eu_d, ev_d = math.cos(psi), math.sin(psi)
            deu, dev = -ev_d, eu_d
        else:
            eu_d, ev_d = math.sin(psi), math.cos(psi)
            deu, dev = ev_d, -eu_d
        hit = _ray_cross(coeffs, xi_ref, c0, samples, ou, ov, eu_d, ev_d,
                         math.inf if best is None else best[0])
        if hit is None:
            continue
        t, slope = hit
        g = slope * eu_d - ev_d
        norm = math.sqrt(1.0 + slope * slope)
        # |cos incidence| = |d . n| with n = (-p', 1) / norm
        if abs(g) < cos_spec * norm or (best is not None and t >= best[0]):
            continue
        dt_dou, dt_dov = -slope / g, 1.0 / g
        dt_dphi = -t * (slope * deu - dev) / g
        if axis == 0:
            best = (t, dt_dou, dt_dov, dt_dphi, -1.0 / g, EDGE, ou + t * eu_d)
        else:
            best = (t, dt_dov, dt_dou, dt_dphi, -1.0 / g, EDGE, ou + t * eu_d)
    return best


def _reaches_cone(samples: CurveSamples, ou: float, ov: float, du: float, dv: float,
                  cos_half: float, sin_half: float | None = None) -> bool:
    """Whether one of the samples' discs meets the closed beam cone (apex ``o``, axis ``d``,
    half-angle with cosine ``cos_half``).  Every point :func:`first_echo` can answer with
    lies on the curve inside the cone (or, a refined cone-edge crossing, on its boundary),
    and every curve point lies in a disc: when none meets the cone there is no echo.  A disc
    seen at distance ``dist`` covers the directions within ``rho = asin(rad / dist)`` of its
    centre's, at ``theta`` from the axis: it meets the cone when the centre is within its
    radius of the apex, ``theta <= rho``, or ``cos(theta - rho) >= cos_half`` (with slack
    for rounding).

    With ``sin_half`` (the half-angle's sine, the half-angle under 90 deg) a disc far
    outside the cone is passed over first without a square root: ``dist sin(theta -
    alpha)`` (= its across-axis offset times cos(alpha) less its along-axis one times
    sin(alpha)) bounds its centre's distance to the cone from below, so a disc with that
    above its radius does not meet it.  The margin (1e-8 rad / sin(alpha) of the distance)
    is far wider than the slack of the exact test, which then refuses that disc too: the
    answer is the same, for less work."""
    cos_lim = cos_half - 1e-9
    quick = sin_half is not None and cos_half > 0.0
    if quick:
        margin = 1e-8 / sin_half
    for cu, cv, rad in zip(samples.cu, samples.cv, samples.rad, strict=True):
        eu, ev = cu - ou, cv - ov
        if quick:
            along, across = eu * du + ev * dv, abs(eu * dv - ev * du)
            if across * cos_half - along * sin_half > rad + margin * (across + abs(along)) \
                    + 1e-11:
                continue
        dist = math.hypot(eu, ev)
        if dist <= rad * (1.0 + 1e-9) + 1e-12:
            return True
        cos_t = (eu * du + ev * dv) / dist
        sin_r = rad / dist
        cos_r = math.sqrt(1.0 - sin_r * sin_r)
        if cos_t >= cos_r - 1e-12 or \
                cos_t * cos_r + abs(eu * dv - ev * du) / dist * sin_r >= cos_lim:
            return True
    return False


def _ray_cross(coeffs: list[float], xi_ref: float, c0: float, samples: CurveSamples,
               ou: float, ov: float, du: float, dv: float, t_max: float = math.inf
               ) -> tuple[float, float] | None:
    """Nearest t > 0 where the ray o + t d crosses the curve between two of its samples,
    and p' there; None when it crosses none.  The crossing is where
    c(u) = d_u (p(u) - o_v) - d_v (u - o_u) changes sign, refined by :func:`_crossing`
    (a double crossing between two samples is missed).

    A sign change is not refined when the interval's disc (:class:`CurveSamples`) lies
    wholly behind the origin along d (its t would be <= 0) or beyond ``t_max`` and the
    nearest crossing so far (it could not be the answer, nor a first echo nearer than
    ``t_max``): whatever the refinement's outcome the answer is the same, for less work.
    """
    us, vs, cus, cvs, rads = samples.us, samples.vs, samples.cu, samples.cv, samples.rad
    best = None
    c_prev = du * (vs[0] - ov) - dv * (us[0] - ou)
    for j in range(1, len(us)):
        c_next = du * (vs[j] - ov) - dv * (us[j] - ou)
        if (c_prev <= 0.0) != (c_next <= 0.0):
            t_mid = du * (cus[j - 1] - ou) + dv * (cvs[j - 1] - ov)
            rad = rads[j - 1]
            if t_mid + rad <= 0.0 or t_mid - rad > (t_max if best is None
                                                     else min(t_max, best[0])):
                c_prev = c_next
                continue
            u = _crossing(coeffs, xi_ref, c0, ou, ov, du, dv, us[j - 1], us[j], c_prev,
                          c_next)
            val, der, _ = _eval(coeffs, u - xi_ref)
            t = du * (u - ou) + dv * (val + c0 - ov)
            if t > 0.0 and (best is None or t < best[0]):
                best = (t, der)
        c_prev = c_next
    return best


def _crossing(coeffs: list[float], xi_ref: float, c0: float, ou: float, ov: float,
              du: float, dv: float, a: float, b: float, ca: float, cb: float) -> float:
    """The root of c(u) = d_u (p(u) - o_v) - d_v (u - o_u) between ``a`` and ``b``, where
    c is ``ca`` and ``cb`` of opposite signs: Illinois (regula falsi whose end kept twice
    in a row has its value halved; without that rule its convergence is about
    bisection's), to |c| < 1e-12 or a bracket under 1e-12."""
    u = a
    kept = 0  # which end the last step kept: +1 a, -1 b
    for _ in range(30):
        u = b - cb * (b - a) / (cb - ca) if cb != ca else 0.5 * (a + b)
        w = u - xi_ref
        val = 0.0
        for coef in coeffs:  # Horner, the value alone (as _eval computes it)
            val = val * w + coef
        cu = du * (val * w + c0 - ov) - dv * (u - ou)
        if abs(cu) < 1e-12:
            break
        if (cu <= 0.0) == (cb <= 0.0):
            b, cb = u, cu
            if kept == 1:
                ca *= 0.5
            kept = 1
        else:
            a, ca = u, cu
            if kept == -1:
                cb *= 0.5
            kept = -1
        if abs(b - a) < 1e-12:
            break
    return u


def _point_rows(axis: int, eu: float, ev: float, r: float, kind: int, u: float
                ) -> tuple[float, float, float, float, float, int, float]:
    """r = |P - o| for a point P fixed on the curve (or stationary on it) at abscissa u."""
    dr_dou, dr_dov = -eu / r, -ev / r
    if axis == 0:
        return r, dr_dou, dr_dov, 0.0, ev / r, kind, u
    return r, dr_dov, dr_dou, 0.0, ev / r, kind, u
