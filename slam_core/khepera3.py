"""Khepera III physical constants, shared by the filter, the simulator and the driver.

Source: ../shared/design/khepera3-protocol.md (K-Team manual v2.2, kh3server, Webots).
Body frame: x forward, y left, origin at the wheel-axle centre, headings positive to the
left.  All values in SI units.
"""

from __future__ import annotations

import math

WHEELBASE_M = 0.08841
WHEEL_RADIUS_M = 0.0205
#: 16 pulses per motor turn x 43.2:1 gear x 4 (quadrature) = 2764.8 counts per wheel turn.
COUNTS_PER_WHEEL_TURN = 2764.8
#: Wheel travel per encoder count for firmware < 3.0 (~0.0466 mm).
METRES_PER_COUNT = 2.0 * math.pi * WHEEL_RADIUS_M / COUNTS_PER_WHEEL_TURN
MAX_WHEEL_SPEED_MPS = 0.298

US_MIN_RANGE_M = 0.20
US_MAX_RANGE_M = 4.0

#: Ultrasound beam: -6 dB two-way half-angle and the specular limit (largest incidence
#: that still echoes back).  No Khepera III figure is published: the emulator's defaults
#: (mock_hw/sonar.py, docs/sonar-model.md), which are values of comparable parts.
US_BEAM_HALF_ANGLE_RAD = math.radians(12.5)
US_SPECULAR_LIMIT_RAD = math.radians(25.0)

#: Ultrasound mounting poses (x_m, y_m, heading_rad), sensors US1..US5.
ULTRASOUND_POSES: tuple[tuple[float, float, float], ...] = (
    (0.005, 0.060, math.radians(90.0)),
    (0.043, 0.044, math.radians(45.0)),
    (0.056, 0.000, math.radians(0.0)),
    (0.043, -0.044, math.radians(-45.0)),
    (0.005, -0.060, math.radians(-90.0)),
)

#: IR mounting poses (x_m, y_m, heading_rad) for IR0..IR8 (ground sensors IR9/IR10 look down).
IR_POSES: tuple[tuple[float, float, float], ...] = (
    (-0.040, 0.050, math.radians(129.0)),
    (0.015, 0.063, math.radians(77.0)),
    (0.049, 0.045, math.radians(43.0)),
    (0.066, 0.016, math.radians(13.0)),
    (0.066, -0.016, math.radians(-13.0)),
    (0.049, -0.045, math.radians(-43.0)),
    (0.015, -0.063, math.radians(-77.0)),
    (-0.040, -0.050, math.radians(-141.0)),
    (-0.055, 0.000, math.radians(180.0)),
)

#: IR raw value versus distance to a white obstacle (distance_m, raw), Webots table.
IR_CALIBRATION: tuple[tuple[float, int], ...] = (
    (0.0, 3983),
    (0.0135, 3561),
    (0.0225, 1945),
    (0.0315, 1093),
    (0.0495, 420),
    (0.0675, 193),
    (0.1035, 60),
    (0.153, 23),
    (0.252, 11),
    (0.445, 7),
)
