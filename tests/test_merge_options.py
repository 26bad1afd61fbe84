"""The merge options of issue 14: ``merge_keeps_axis``, ``merge_requires_compatibility``."""

import math

import numpy as np

from slam_core.config import SlamConfig
from slam_core.polynomial import fit_polynomial
from slam_core.slam import PolySlam, StepReport


def line_fit(angle_deg: float, through: tuple[float, float], axis: int | None = None):
    """Fit to 30 points of a 2 m straight line through ``through`` at ``angle_deg``."""
    s = np.linspace(-1.0, 1.0, 30)
    a = math.radians(angle_deg)
    pts = np.array(through) + s[:, None] * np.array([math.cos(a), math.sin(a)])
    return fit_polynomial(pts, np.ones(len(pts)), 3, axis=axis, noise_std_m=0.01)


def merged_axis(keeps_axis: bool) -> int:
    """A landmark on a 43 deg line (x1-variate) merged with a 49 deg curve: the points'
    principal direction is then closer to x2."""
    slam = PolySlam(SlamConfig(merge_keeps_axis=keeps_axis))
    a = np.array([math.cos(math.radians(43.0)), math.sin(math.radians(43.0))])
    slot = slam.insert_line(-a, a)
    assert slam.landmarks.axis[slot] == 0
    fit = line_fit(49.0, (0.0, 0.0), axis=1)
    slam._merge_into(slot, fit, 1.0 / 1e-5, StepReport(step=1))
    return int(slam.landmarks.axis[slot])


def test_a_merge_keeps_the_landmarks_variate_axis_when_asked():
    assert merged_axis(keeps_axis=False) == 1  # the paper: the principal direction's axis
    assert merged_axis(keeps_axis=True) == 0


def insert_offset_wall(requires: bool) -> PolySlam:
    """A well-localised robot (1 mm) with a wall y = 1 m known to 1 cm extracts a curve
    0.3 m off it: within the merge's Euclidean reach (0.35 m), far outside the offset's
    chi^2 gate."""
    slam = PolySlam(SlamConfig(loop_closure_gate_chi2=9.0,
                               merge_requires_compatibility=requires))
    slam.insert_line(np.array([-1.0, 1.0]), np.array([1.0, 1.0]), c0_var=1e-4)
    slam._insert(line_fit(0.0, (0.0, 1.3)), StepReport(step=1))
    return slam


def test_an_incompatible_curve_is_not_merged_when_asked():
    merged = insert_offset_wall(requires=False)
    kept = insert_offset_wall(requires=True)
    assert merged.landmarks.count == kept.landmarks.count == 1
    assert merged.ekf.c0[0] > 1.1  # moved towards the incompatible curve
    assert kept.ekf.c0[0] == 1.0
    np.testing.assert_array_equal(kept.ekf.pose, np.zeros(3))


def test_a_compatible_curve_is_still_merged():
    slam = PolySlam(SlamConfig(loop_closure_gate_chi2=9.0, merge_requires_compatibility=True))
    slam.insert_line(np.array([-1.0, 1.0]), np.array([1.0, 1.0]), c0_var=1e-4)
    slam._insert(line_fit(0.0, (0.0, 1.01)), StepReport(step=1))
    assert slam.landmarks.count == 1
    assert 1.0 < slam.ekf.c0[0] < 1.01
