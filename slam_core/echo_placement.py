"""Placing a cluster's sonar readings where the beam model says they echoed.

A range is placed on its sensor's axis for extraction (the only single guess one reading
gives).  A wide-beam sonar does not answer from the axis: it answers from the nearest
surface point inside its cone that sends the sound back (slam_core/beam_model.py): the
perpendicular foot of a wall, or an end, edge or corner point.  Readings of a box's convex
edge or a room's corner, taken as the robot drives past, lie on a circle around that
point (Leonard & Durrant-Whyte's regions of constant depth); placed on the axis they draw
an arc that a cubic extends the wall with, past where it ends.

:func:`place_at_echo` re-places each reading of a cluster at its range along the direction
in which the fitted curve's first echo lies (not along the axis), refits, and repeats.  A
wall seen obliquely moves onto its true line in one pass (each reading is the foot's
distance); readings of one point reflector converge onto that point: the fit's extent
shrinks to the face they belong to, and a cluster that collapses entirely (every reading
one corner's or one edge's) is reported as a point reflector rather than a wall.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from slam_core.beam_model import EDGE, END, first_echo
from slam_core.polynomial import PolyFit, fit_polynomial


@dataclass(frozen=True)
class BeamSensor:
    """The cone of one sensor: half-angle and specular limit (rad)."""

    half_angle_rad: float
    specular_limit_rad: float


@dataclass(frozen=True)
class Placement:
    """Outcome of :func:`place_at_echo`: the fit of the re-placed points (or the axis fit
    when re-placing did not give a better one), the points, and whether they collapsed onto
    one point (extent below the limit)."""

    fit: PolyFit
    points: np.ndarray
    point_reflector: bool


def _curve_value(fit: PolyFit, u: float) -> float:
    w = u - fit.xi_ref
    val = 0.0
    for b in fit.shape.tolist():
        val = val * w + b
    return val * w + fit.c0


_DENSE = 41


KEEP = (math.nan, math.nan)
"""echo_direction's answer for a reading best left where it is."""


def _foot_within(fit: PolyFit, origin: np.ndarray, phi: float, half_rad: float,
                 r_end: float) -> tuple[float, float] | None:
    """When the end that answered at ``r_end`` is nearer only because the curve turns
    towards the sensor before it: the direction of the curve's nearest interior
    stationary point of the distance inside the cone, or :data:`KEEP` when there is none.
    None when the end is a true end: the sensor's foot on the curve's tangent there lies
    beyond it.  A fit's ends swing with the noise of its last points; the sound of a wall
    comes back from its perpendicular foot, and only a foot beyond the wall's end makes
    the end the echo."""
    lo, hi = fit.domain
    u = np.linspace(lo, hi, _DENSE)
    v = np.array([_curve_value(fit, float(x)) for x in u])
    pts = np.stack([u, v], 1) if fit.axis == 0 else np.stack([v, u], 1)
    d = np.hypot(pts[:, 0] - origin[0], pts[:, 1] - origin[1])
    end, inner = (0, 1) if abs(d[0] - r_end) <= abs(d[-1] - r_end) else (_DENSE - 1, _DENSE - 2)
    outward = pts[end] - pts[inner]
    if float(np.dot(origin - pts[end], outward)) > 0.0:
        return None
    interior = (d[1:-1] <= d[:-2]) & (d[1:-1] <= d[2:])
    off = np.abs((np.arctan2(pts[:, 1] - origin[1], pts[:, 0] - origin[0]) - phi + math.pi)
                 % (2.0 * math.pi) - math.pi)
    cands = (np.flatnonzero(interior) + 1)
    cands = cands[off[cands] <= half_rad]
    if not len(cands):
        return KEEP
    j = int(cands[np.argmin(d[cands])])
    e = pts[j] - origin
    return float(e[0] / d[j]), float(e[1] / d[j])


def echo_direction(fit: PolyFit, origin: np.ndarray, phi: float, sensor: BeamSensor
                   ) -> tuple[float, float] | None:
    """Unit vector from ``origin`` to the point of ``fit`` that sends the first echo into a
    beam of heading ``phi`` (the nearest of perpendicular foot, end points, cone edges:
    :func:`slam_core.beam_model.first_echo`, except for an end nearer only because the
    curve turns towards the sensor: :func:`_foot_within`); None when the curve sends
    nothing back, :data:`KEEP` (nan) when no direction is better than the current one."""
    half, spec = sensor.half_angle_rad, sensor.specular_limit_rad
    lo, hi = fit.domain
    echo = first_echo(fit.axis, fit.xi_ref, fit.shape.tolist(), fit.c0, lo, hi,
                      float(origin[0]), float(origin[1]), phi, math.cos(half), half,
                      math.cos(spec))
    if echo is None:
        return None
    r, dr_do1, dr_do2, _, _, kind, _ = echo
    if kind == END:
        foot = _foot_within(fit, origin, phi, half, r)
        if foot is not None:
            return foot
    if kind != EDGE:  # dr/do = -(P - o) / r
        return -dr_do1, -dr_do2
    # a cone edge: the one of the two whose point at r lies on the curve
    best, best_err = None, math.inf
    for sign in (1.0, -1.0):
        c, s = math.cos(phi + sign * half), math.sin(phi + sign * half)
        p = (origin[0] + r * c, origin[1] + r * s)
        u, v = (p[0], p[1]) if fit.axis == 0 else (p[1], p[0])
        err = abs(v - _curve_value(fit, u))
        if err < best_err:
            best, best_err = (c, s), err
    return best


POINT_SHARE = 2.0 / 3.0
"""Share of a cluster's re-placed readings within the extent limit of their median that
makes it one point's echoes (the rest: a neighbouring sensor, an outlier)."""


def _collapsed(points: np.ndarray, min_extent_m: float) -> bool:
    """Most of the points within ``min_extent_m`` of their median."""
    d = np.hypot(*(points - _median_point(points)).T)
    return np.count_nonzero(d < min_extent_m) >= POINT_SHARE * len(points)


def _median_point(points: np.ndarray) -> np.ndarray:
    """``np.median(points, axis=0)``, the same floats, without ``np.median``: it imports
    numpy.ma (~1.2 MiB, and a compile of its sources where no bytecode is cached), which
    the daemon otherwise never loads."""
    n = len(points)
    part = np.partition(points, [(n - 1) // 2, n // 2], axis=0)
    return 0.5 * (part[(n - 1) // 2] + part[n // 2])


def _curve_gap(fit: PolyFit, points: np.ndarray, samples: int = 21) -> float:
    """Largest distance from a sample of the fitted curve to the nearest point."""
    u = np.linspace(fit.domain[0], fit.domain[1], samples)
    v = np.array([_curve_value(fit, float(x)) for x in u])
    curve = np.stack([u, v], 1) if fit.axis == 0 else np.stack([v, u], 1)
    d = np.hypot(curve[:, None, 0] - points[None, :, 0], curve[:, None, 1] - points[None, :, 1])
    return float(d.min(axis=1).max())


END_MARGIN_M = 0.05
END_TILT = math.tan(math.radians(2.0))
"""A reading whose sensor's foot on the wall's direction at an end lies more than
END_MARGIN_M + range x END_TILT beyond that end did not come from the wall's perpendicular:
it is the end's echo (END_TILT: a 2 deg error of that direction)."""


def _end_readings(fit: PolyFit, points: np.ndarray, origins: np.ndarray,
                  has_beam: np.ndarray) -> np.ndarray:
    """(n,) True for the readings placed at an end of ``fit`` whose sensor's foot on the
    wall's direction there (the chord over its last quarter: a cubic's end tilts with the
    noise of its last points) lies more than :data:`END_MARGIN_M` plus the range times
    :data:`END_TILT` beyond it: echoes of the end (a corner or an edge) that say where
    the wall stops, not that it goes on."""
    lo, hi = fit.domain
    q = 0.25 * (hi - lo)
    out = np.zeros(len(points), bool)
    for u_end, u_in in ((lo, lo + q), (hi, hi - q)):
        e = np.array([u_end, _curve_value(fit, u_end)])
        t = e - np.array([u_in, _curve_value(fit, u_in)])
        if fit.axis == 1:
            e, t = e[::-1], t[::-1]
        t /= np.hypot(*t)
        at_end = np.hypot(*(points - e).T) < 0.5 * END_MARGIN_M
        beyond = (origins - e) @ t
        reach = np.hypot(*(points - origins).T)
        out |= at_end & has_beam & (beyond > END_MARGIN_M + END_TILT * reach)
    return out


def place_at_echo(points: np.ndarray, weights: np.ndarray, origins: np.ndarray,
                  phis: np.ndarray, sensors: list[BeamSensor | None], fit: PolyFit,
                  degree: int, noise_std_m: float, max_fit_rms_m: float, iterations: int,
                  min_extent_m: float, max_gap_m: float) -> Placement:
    """Re-place the readings (``points`` on their axes, (n, 2); ``origins`` (n, 2) and
    ``phis`` (n,) of their sensors, ``sensors[i]`` None for a reading without a beam or
    without a known origin: it stays where it is) at their range along the direction of
    the current fit's first echo, refit, ``iterations`` times; then leave out the readings
    that are an end's echoes (:func:`_end_readings`) and refit, until none is left out.
    ``fit``: the axis points' fit.  A refit over ``max_fit_rms_m``, or whose curve strays
    farther than ``max_gap_m`` from every point (a cubic through two tight groups swings
    between them), is not taken: the last good fit is kept.  ``point_reflector`` when most
    re-placed points (:data:`POINT_SHARE`) lie within ``min_extent_m`` of their median, or
    fewer than ``degree + 2`` are left that are not an end's echoes."""
    pts = np.array(points, float)
    ranges = np.hypot(pts[:, 0] - origins[:, 0], pts[:, 1] - origins[:, 1])
    has_beam = np.array([s is not None for s in sensors])
    best_fit, best_pts = fit, pts

    def good(refit: PolyFit, on: np.ndarray) -> bool:
        return refit.rms_m <= max_fit_rms_m and _curve_gap(refit, on) <= max_gap_m

    for _ in range(iterations):
        moved = best_pts.copy()
        for i, sensor in enumerate(sensors):
            if sensor is None:
                continue
            d = echo_direction(best_fit, origins[i], float(phis[i]), sensor)
            if d is not None and math.isfinite(d[0]):
                moved[i] = origins[i, 0] + ranges[i] * d[0], origins[i, 1] + ranges[i] * d[1]
        if _collapsed(moved, min_extent_m):
            return Placement(best_fit, moved, True)
        refit = fit_polynomial(moved, weights, degree, noise_std_m=noise_std_m)
        if not good(refit, moved):
            break
        change = float(np.max(np.hypot(*(moved - best_pts).T)))
        best_fit, best_pts = refit, moved
        if change < 1e-4:
            break
    keep = np.ones(len(pts), bool)
    while True:
        ends = _end_readings(best_fit, best_pts, origins, has_beam) & keep
        if not ends.any():
            break
        keep &= ~ends
        if np.count_nonzero(keep) < degree + 2:
            return Placement(best_fit, best_pts[keep], True)
        refit = fit_polynomial(best_pts[keep], weights[keep], degree, noise_std_m=noise_std_m)
        if not good(refit, best_pts[keep]):
            break
        best_fit = refit
    return Placement(best_fit, best_pts[keep], False)
