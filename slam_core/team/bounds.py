"""Plausibility bounds on a teammate's MapDelta, judged before any integration work.

A MapDelta that decodes is well formed, not plausible: a key holder, or a teammate whose
filter diverged, can send a landmark 1000 km away, a cubic over a 20 m domain, or a
straight line over 20 km whose conversion to a bounded-sag chain and refit would take
seconds and gigabytes on the control-loop thread.  :func:`screen_entries` keeps only the
entries inside :class:`DeltaBounds` and says why each other one was dropped.

Each entry is sampled at ``samples`` points of its domain (in the sender's frame) and is
dropped when

* its domain is longer than ``max_domain_m``;
* a sample lies farther than ``max_map_radius_m`` from the sender's pose at the Hello
  (c0 relative to the sender's pose: a robot maps what its ~4 m sensors saw along its
  path, so its map lies around it);
* its slope ``|p'|`` exceeds ``max_slope`` or its ``|p''|`` exceeds ``max_second_per_m``
  anywhere (the variate axis is chosen so that slopes stay small);
* ``c0_var`` exceeds ``max_c0_var_m2``;
* its arc length exceeds ``max_entry_length_m`` or the chain it needs at ``sag_m``
  (estimated as ∫ sqrt(κ / (8 sag)) ds + 1 vertices) exceeds ``max_entry_vertices``;
* it comes after ``max_entries`` entries, or would take the delta past
  ``max_total_length_m`` of boundary or ``max_total_vertices`` chain vertices: the
  budget of one rendezvous.

The last two budgets bound the integration's work and memory: the receiver densifies each
chain every 2 cm and refits it, so its cost grows with the total length and vertex count,
which are bounded here whatever the sender claims.

Pure computation: no I/O, no state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from slam_core.team.wire import PolyEntry

#: Drop reasons (the keys of the per-peer counters).
TOO_MANY = "too_many_entries"
DOMAIN = "domain_too_long"
RADIUS = "outside_map_radius"
SLOPE = "slope"
CURVATURE = "curvature"
VARIANCE = "c0_variance"
LENGTH = "entry_too_long"
VERTICES = "entry_too_complex"
BUDGET = "rendezvous_budget"
NON_FINITE = "non_finite"
REASONS = (TOO_MANY, DOMAIN, RADIUS, SLOPE, CURVATURE, VARIANCE, LENGTH, VERTICES, BUDGET,
           NON_FINITE)
#: Reasons that say nothing against the entry itself (the delta was over the rendezvous's
#: budget when it came): the entry is *deferred*, taken in a later, smaller delta.
DEFERRED = (TOO_MANY, BUDGET)


@dataclass(frozen=True)
class DeltaBounds:
    """Limits on a received MapDelta (metres; defaults fit a Khepera III lab team).

    Genuine entries of the paper arena: domains 0.08-0.84 m, slopes below 3, ``|p''|``
    below 50 m⁻¹, within 4.5 m of the sender, c0 variance below 0.02 m².
    """

    max_entries: int = 128
    """Entries integrated from one delta (the wire allows 1024)."""
    max_domain_m: float = 10.0
    max_map_radius_m: float = 20.0
    """Largest distance of a teammate's map from its pose at the rendezvous."""
    max_slope: float = 20.0
    max_second_per_m: float = 1000.0
    max_c0_var_m2: float = 4.0
    max_entry_length_m: float = 20.0
    max_entry_vertices: int = 256
    max_total_length_m: float = 100.0
    """Boundary length integrated per rendezvous."""
    max_total_vertices: int = 1024
    """Chain vertices integrated per rendezvous."""
    sag_m: float = 0.005
    """Chain sag the integration uses (``RendezvousConfig.max_sag_m``)."""
    samples: int = 33

    def __post_init__(self) -> None:
        for name in ("max_domain_m", "max_map_radius_m", "max_slope", "max_second_per_m",
                     "max_c0_var_m2", "max_entry_length_m", "max_total_length_m", "sag_m"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"DeltaBounds.{name} must be a finite number > 0, got {value!r}")
        for name in ("max_entries", "max_entry_vertices", "max_total_vertices"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"DeltaBounds.{name} must be an integer >= 1")
        if not (isinstance(self.samples, int) and self.samples >= 3):
            raise ValueError("DeltaBounds.samples must be an integer >= 3")


@dataclass(frozen=True)
class Screened:
    """What :func:`screen_entries` kept and dropped."""

    kept: tuple[PolyEntry, ...]
    dropped: tuple[tuple[int, str], ...]
    """(landmark id, reason) of every dropped entry, in delta order."""
    length_m: float
    """Arc length of the kept entries."""
    vertices: int
    """Estimated chain vertices of the kept entries."""


def entry_measures(entries: Sequence[PolyEntry], sender_pose: Sequence[float],
                   bounds: DeltaBounds) -> dict[str, np.ndarray]:
    """Per entry (arrays of len(entries)): domain length, largest distance from the
    sender's position, largest |p'| and |p''|, arc length and estimated chain vertices."""
    n, k = len(entries), bounds.samples
    if n == 0:
        empty = np.zeros(0)
        return {key: empty for key in ("domain", "radius", "slope", "second", "length",
                                       "vertices")}
    coef = np.array([[*e.shape, e.c0] for e in entries], float)   # (n, 4), powers of w
    ref = np.array([e.xi_ref for e in entries], float)
    dom = np.array([e.domain for e in entries], float)
    axis = np.array([e.axis for e in entries])
    with np.errstate(all="ignore"):  # float32 extremes overflow: caught as non-finite
        t = np.linspace(0.0, 1.0, k)
        u = dom[:, :1] + (dom[:, 1:] - dom[:, :1]) * t                  # (n, k)
        w = u - ref[:, None]
        b3, b2, b1, c0 = (coef[:, i:i + 1] for i in range(4))
        v = ((b3 * w + b2) * w + b1) * w + c0
        dv = (3.0 * b3 * w + 2.0 * b2) * w + b1
        ddv = 6.0 * b3 * w + 2.0 * b2
        x = np.where(axis[:, None] == 0, u, v)
        y = np.where(axis[:, None] == 0, v, u)
        radius = np.hypot(x - float(sender_pose[0]), y - float(sender_pose[1])).max(axis=1)
        seg = np.hypot(np.diff(x, axis=1), np.diff(y, axis=1))        # (n, k-1)
        length = seg.sum(axis=1)
        kappa = np.abs(ddv) / (1.0 + dv**2) ** 1.5
        kappa_mid = 0.5 * (kappa[:, 1:] + kappa[:, :-1])
        # a chain has its two end points at least (a straight entry: exactly those)
        vertices = 2.0 + (np.sqrt(kappa_mid / (8.0 * bounds.sag_m)) * seg).sum(axis=1)
    return {"domain": dom[:, 1] - dom[:, 0], "radius": radius,
            "slope": np.abs(dv).max(axis=1), "second": np.abs(ddv).max(axis=1),
            "length": length, "vertices": vertices}


def screen_entries(entries: Sequence[PolyEntry], sender_pose: Sequence[float],
                   bounds: DeltaBounds | None = None) -> Screened:
    """The entries of a delta that are within ``bounds`` (see the module docstring).

    ``sender_pose`` is ``[x1, x2, θ]`` of the sender in its own start frame (its Hello), the
    frame the entries are in.  Cost: O(len(entries) × samples), vectorised.
    """
    b = bounds or DeltaBounds()
    m = entry_measures(entries, sender_pose, b)
    kept: list[PolyEntry] = []
    dropped: list[tuple[int, str]] = []
    total_len = 0.0
    total_vertices = 0
    for i, entry in enumerate(entries):
        values = [float(m[key][i]) for key in m]
        if i >= b.max_entries:
            reason = TOO_MANY
        elif not all(math.isfinite(val) for val in values):
            reason = NON_FINITE
        elif m["domain"][i] > b.max_domain_m:
            reason = DOMAIN
        elif m["radius"][i] > b.max_map_radius_m:
            reason = RADIUS
        elif m["slope"][i] > b.max_slope:
            reason = SLOPE
        elif m["second"][i] > b.max_second_per_m:
            reason = CURVATURE
        elif entry.c0_var > b.max_c0_var_m2:
            reason = VARIANCE
        elif m["length"][i] > b.max_entry_length_m:
            reason = LENGTH
        elif m["vertices"][i] > b.max_entry_vertices:
            reason = VERTICES
        elif (total_len + m["length"][i] > b.max_total_length_m
              or total_vertices + math.ceil(m["vertices"][i]) > b.max_total_vertices):
            reason = BUDGET
        else:
            kept.append(entry)
            total_len += float(m["length"][i])
            total_vertices += math.ceil(float(m["vertices"][i]))
            continue
        dropped.append((entry.landmark_id, reason))
    return Screened(kept=tuple(kept), dropped=tuple(dropped), length_m=total_len,
                    vertices=total_vertices)
