"""Filter consistency monitor: normalised innovation squared (NIS) over a window of steps.

Each step's applied update contributes ``NIS = y^T S^-1 y`` with ``dof`` = its number of
rows.  For a consistent filter the window's sum is chi-square with the window's total dof,
so ``nis_per_dof = sum(NIS) / sum(dof)`` has mean 1 and a two-sided 95 % band
``[chi2_0.025(D), chi2_0.975(D)] / D``.  Above the band the filter is overconfident (its S
is too small for the innovations it sees: the cue ||P|| alone never gives), below it
underconfident.

Choice: the rows counted are the ones the chi-square gate let through, so gross outliers
do not enter; with a 3-sigma gate that truncation lowers E[NIS] of a consistent filter by
~3 % (a chi-square(1) truncated at 9 has mean 0.97), well inside the band for the window
sizes used.  Quantiles use the Wilson-Hilferty approximation (slam_core stays free of
scipy); relative error < 1 % for D >= 10.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: standard normal quantile of 0.975 (two-sided 95 % band)
_Z_975 = 1.959963984540054


def chi2_quantile(dof: int, z: float) -> float:
    """Wilson-Hilferty quantile of chi-square(``dof``) at standard normal quantile ``z``."""
    if dof <= 0:
        return math.nan
    a = 2.0 / (9.0 * dof)
    return dof * max(1.0 - a + z * math.sqrt(a), 0.0) ** 3


def nis_band(dof: int) -> tuple[float, float]:
    """The 95 % band of ``sum(NIS) / dof`` for a consistent filter."""
    if dof <= 0:
        return (math.nan, math.nan)
    return (chi2_quantile(dof, -_Z_975) / dof, chi2_quantile(dof, _Z_975) / dof)


@dataclass(frozen=True)
class ConsistencySummary:
    """The window's verdict; ``state`` is one of ``no-data``, ``consistent``,
    ``overconfident`` (above the band), ``underconfident`` (below it)."""

    nis_per_dof: float
    dof: int
    steps: int
    band_low: float
    band_high: float
    state: str

    def as_dict(self) -> dict:
        d = dict(vars(self))  # the fields are scalars: asdict's recursive copy (8 us) not needed
        for key in ("nis_per_dof", "band_low", "band_high"):
            if not math.isfinite(d[key]):
                d[key] = None  # JSON-safe (status.json is written with allow_nan=False)
        return d


class NisMonitor:
    """NIS over the last ``window_steps`` steps (steps without an update count as steps)."""

    def __init__(self, window_steps: int) -> None:
        if window_steps < 1:
            raise ValueError("window_steps must be >= 1")
        self.window_steps = window_steps
        self._nis = [0.0] * window_steps
        self._dof = [0] * window_steps
        self._next = 0
        self._filled = 0
        self._sum_nis = 0.0
        self._sum_dof = 0

    def add(self, nis: float, dof: int) -> None:
        """Record one step: its update's NIS and number of rows (0, 0 when none)."""
        i = self._next
        self._sum_nis += nis - self._nis[i]
        self._sum_dof += dof - self._dof[i]
        self._nis[i], self._dof[i] = nis, dof
        self._next = (i + 1) % self.window_steps
        self._filled = min(self._filled + 1, self.window_steps)
        if self._next == 0:  # once per window: drop the running sum's round-off
            self._sum_nis = math.fsum(self._nis)

    @property
    def nis_per_dof(self) -> float:
        return self._sum_nis / self._sum_dof if self._sum_dof else math.nan

    def summary(self) -> ConsistencySummary:
        dof = self._sum_dof
        lo, hi = nis_band(dof)
        value = self.nis_per_dof
        if not dof:
            state = "no-data"
        elif value > hi:
            state = "overconfident"
        elif value < lo:
            state = "underconfident"
        else:
            state = "consistent"
        return ConsistencySummary(nis_per_dof=value, dof=dof, steps=self._filled,
                                  band_low=lo, band_high=hi, state=state)


__all__ = ["ConsistencySummary", "NisMonitor", "chi2_quantile", "nis_band"]
