"""Conversions between Khepera III wire units and SI units.

The firmware version reported by ``B`` selects the factors (K-Team's example code does the
same; see ``shared/design/khepera3-protocol.md``):

============== ========================= ==============================================
firmware       encoder position          speed (``D`` / ``E`` value)
============== ========================= ==============================================
< 3.0          0.0466 mm per count       value = mm/s x 144.01, regulated max 43 000
>= 3.0         0.03068 mm per count      value = mm/s x 218.72, max taken as 0.298 m/s
============== ========================= ==============================================

The < 3.0 position factor is :data:`slam_core.khepera3.METRES_PER_COUNT` (wheel geometry);
the >= 3.0 one is the firmware's own, defined here.  The >= 3.0 maximum speed is not
documented: :data:`slam_core.khepera3.MAX_WHEEL_SPEED_MPS` is used *(inferred)*.

IR proximity: raw value versus distance to a white obstacle is the piecewise-linear
:data:`slam_core.khepera3.IR_CALIBRATION` table, used in both directions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from drivers.errors import KheperaArgumentError
from slam_core import khepera3

#: Encoder position per count for firmware >= 3.0 (0.03068 mm).
METRES_PER_COUNT_V3 = 0.03068e-3
#: Speed value per m/s, firmware < 3.0 (mm/s = value / 144.01).
SPEED_UNITS_PER_MPS_V2 = 144.01e3
#: Speed value per m/s, firmware >= 3.0 (value = mm/s x 218.72).
SPEED_UNITS_PER_MPS_V3 = 218.72e3
#: Regulated maximum speed value, firmware < 3.0 (about 0.2986 m/s).
MAX_SPEED_UNITS_V2 = 43_000

INT32_MIN, INT32_MAX = -(2**31), 2**31 - 1


@dataclass(frozen=True)
class FirmwareVersion:
    """Firmware version and revision as reported by ``B`` (``b,<version>,<revision>``)."""

    version: int
    revision: int

    def __str__(self) -> str:
        return f"{self.version}.{self.revision}"

    @classmethod
    def parse(cls, text: str) -> FirmwareVersion:
        """``"3.0"`` or ``"3"`` -> ``FirmwareVersion(3, 0)``; raises ``ValueError``."""
        major, _, minor = text.strip().partition(".")
        try:
            version, revision = int(major), int(minor or 0)
        except ValueError as err:
            raise ValueError(f"firmware version must look like 3.0, got {text!r}") from err
        if not (0 <= version <= 0xFFFF and 0 <= revision <= 0xFFFF):
            raise ValueError(f"firmware version out of range: {text!r}")
        return cls(version, revision)


@dataclass(frozen=True)
class UnitFactors:
    """Wire-unit factors of one firmware generation."""

    metres_per_count: float
    """Wheel travel per encoder count (m)."""
    speed_units_per_mps: float
    """Speed value (``D``/``E``) per m/s of wheel speed."""
    max_speed_units: int
    """Largest speed value the driver sends (``|value|``)."""

    @property
    def max_speed_mps(self) -> float:
        """Largest wheel speed the driver accepts (m/s)."""
        return self.max_speed_units / self.speed_units_per_mps

    def speed_to_units(self, speed_mps: float) -> int:
        """Wheel speed (m/s) -> nearest speed value; ``KheperaArgumentError`` beyond the max."""
        if not math.isfinite(speed_mps):
            raise KheperaArgumentError(f"wheel speed must be finite, got {speed_mps!r} m/s")
        units = round(speed_mps * self.speed_units_per_mps)
        if abs(units) > self.max_speed_units:
            raise KheperaArgumentError(
                f"wheel speed {speed_mps:.4f} m/s beyond the device maximum "
                f"{self.max_speed_mps:.4f} m/s")
        return units

    def units_to_speed(self, units: int) -> float:
        """Speed value -> wheel speed (m/s)."""
        return units / self.speed_units_per_mps

    def counts_to_metres(self, counts: int) -> float:
        """Encoder counts -> wheel travel (m)."""
        return counts * self.metres_per_count

    def metres_to_counts(self, metres: float) -> int:
        """Wheel travel (m) -> nearest encoder count."""
        return round(metres / self.metres_per_count)


UNITS_V2 = UnitFactors(khepera3.METRES_PER_COUNT, SPEED_UNITS_PER_MPS_V2, MAX_SPEED_UNITS_V2)
UNITS_V3 = UnitFactors(METRES_PER_COUNT_V3, SPEED_UNITS_PER_MPS_V3,
                       round(khepera3.MAX_WHEEL_SPEED_MPS * SPEED_UNITS_PER_MPS_V3))


def units_for_firmware(firmware: FirmwareVersion) -> UnitFactors:
    """The factors K-Team's code picks for ``firmware`` (``version >= 3`` is the new set)."""
    return UNITS_V3 if firmware.version >= 3 else UNITS_V2


# ---------------------------------------------------------------------- IR proximity
_IR_DIST = np.array([d for d, _ in khepera3.IR_CALIBRATION])
_IR_RAW = np.array([float(r) for _, r in khepera3.IR_CALIBRATION])
IR_RAW_MIN = float(_IR_RAW.min())
"""Smallest raw value of the calibration table (obstacle at its far end)."""


def ir_raw_from_distance(distance_m: float) -> float:
    """Raw IR proximity value for a white obstacle at ``distance_m`` (table interpolation).

    Beyond the table's far end (0.445 m) the value stays at its last entry.
    """
    return float(np.interp(distance_m, _IR_DIST, _IR_RAW))


_IR_RAW_UP = np.ascontiguousarray(_IR_RAW[::-1])
_IR_DIST_BY_RAW_UP = np.ascontiguousarray(_IR_DIST[::-1])


def ir_distance_from_raw(raw: float) -> float:
    """Distance (m) to a white obstacle from a raw IR proximity value.

    ``0.0`` at or above the table's largest value, ``math.inf`` below its smallest (nothing
    within 0.445 m).  Only about 0.01-0.20 m is useful on the real sensor.
    """
    if raw < IR_RAW_MIN:
        return math.inf
    return float(np.interp(raw, _IR_RAW_UP, _IR_DIST_BY_RAW_UP))


def ir_distances_from_raw(raws: Sequence[int]) -> tuple[float, ...]:
    """:func:`ir_distance_from_raw` of each of ``raws`` (one interpolation for all)."""
    dists = np.interp(raws, _IR_RAW_UP, _IR_DIST_BY_RAW_UP).tolist()
    return tuple(math.inf if r < IR_RAW_MIN else d for r, d in zip(raws, dists, strict=True))
