"""Re-placing a cluster's sonar readings at the beam model's echo point
(slam_core/echo_placement.py).  The readings are made from the geometry here (a face's
perpendicular distance, or the distance to its end), not with the beam model under test."""

import math
import subprocess
import sys

import numpy as np
import pytest

from slam_core.config import SlamConfig, config_from_mapping
from slam_core.echo_placement import BeamSensor, _median_point, place_at_echo
from slam_core.errors import ConfigError
from slam_core.polynomial import fit_polynomial

SENSOR = BeamSensor(math.radians(12.5), math.radians(25.0))
DEGREE, NOISE, MAX_RMS = 3, 0.02, 0.06


def face_readings(ys: np.ndarray, depth_m: float, face: tuple[float, float],
                  phi: float = 0.0, noise_m: float = 0.0, seed: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sensor driven along x1 = 0 at x2 = ys, heading ``phi``, in front of the face
    x1 = depth_m, x2 in ``face``: the first echo is the perpendicular distance when the
    foot is on the face and inside the beam, else the distance to the nearer end when
    that is inside the beam (a convex edge).  Returns the readings placed on the axis,
    the origins and the headings."""
    rng = np.random.default_rng(seed)
    pts, origins = [], []
    for y in ys:
        candidates = []
        if face[0] <= y <= face[1] and abs(phi) <= SENSOR.half_angle_rad:
            candidates.append(depth_m)
        for end in face:
            if abs(math.atan2(end - y, depth_m) - phi) <= SENSOR.half_angle_rad:
                candidates.append(math.hypot(depth_m, end - y))
        if not candidates:
            continue
        r = min(candidates) + noise_m * rng.standard_normal()
        origins.append((0.0, y))
        pts.append((r * math.cos(phi), y + r * math.sin(phi)))
    return np.array(pts), np.array(origins), np.full(len(pts), phi)


def place(pts, origins, phis, iterations=8, min_extent=0.10):
    w = np.ones(len(pts))
    fit = fit_polynomial(pts, w, DEGREE, noise_std_m=NOISE)
    return fit, place_at_echo(pts, w, origins, phis, [SENSOR] * len(pts), fit, DEGREE, NOISE,
                              MAX_RMS, iterations, min_extent, 0.35)


def on_curve_distance(fit, points: np.ndarray) -> np.ndarray:
    u, v = points[:, fit.axis], points[:, 1 - fit.axis]
    return np.abs(v - np.polyval(np.append(fit.shape, 0.0), u - fit.xi_ref) - fit.c0)


def test_a_wall_seen_ten_degrees_off_moves_onto_its_line():
    # the axis places a perpendicular distance d at d / cos(10 deg): 2.3 cm short of it
    pts, origins, phis = face_readings(np.linspace(-0.5, 0.5, 11), 1.5, (-3.0, 3.0),
                                       phi=math.radians(10.0))
    _, placed = place(pts, origins, phis)
    assert not placed.point_reflector
    assert np.min(1.5 - pts[:, 0]) > 0.02
    # the ends' readings answer from the fit's ends, which move in with each pass
    assert np.median(np.abs(placed.points[:, 0] - 1.5)) < 1e-3
    assert np.median(on_curve_distance(placed.fit, np.array([[1.5, 0.0], [1.5, 0.2]]))) < 2e-3


def test_readings_of_one_edge_are_a_point_reflector():
    # driving past below a face: every reading is the distance to its lower end (3, 0.6)
    pts, origins, phis = face_readings(np.linspace(0.0, 0.55, 11), 3.0, (0.6, 1.2),
                                       noise_m=0.005)
    assert len(pts) == 11
    axis_fit, placed = place(pts, origins, phis)
    assert axis_fit.rms_m < MAX_RMS  # on the axis they make a plausible wall ...
    assert placed.point_reflector  # ... re-placed, they gather on the edge
    # on the fit's end, the last reading's axis point, a few centimetres short of the edge
    assert np.median(np.hypot(placed.points[:, 0] - 3.0, placed.points[:, 1] - 0.6)) < 0.08


def test_a_face_with_edge_echoes_is_trimmed_towards_its_end():
    # the face x2 in [0, 0.6] at 1.5 m, read from x2 = -0.32 .. 0.6 with 1 cm noise: the
    # readings below it are its lower end's; on the axis they bend the fit 0.32 m past
    # the end.  Over 20 noise draws the placed fit starts near the end on average and,
    # in most draws, still covers the face's middle (a short face at 1.5 m with a cubic
    # through 11 noisy readings: some draws erode it, measured, see the module)
    starts, covering = [], 0
    for seed in range(20):
        pts, origins, phis = face_readings(np.linspace(-0.32, 0.6, 11), 1.5, (0.0, 0.6),
                                           noise_m=0.01, seed=seed)
        axis_fit, placed = place(pts, origins, phis, iterations=3)
        assert axis_fit.axis == 1 and axis_fit.domain[0] < -0.3
        if placed.point_reflector:
            continue
        starts.append(placed.fit.domain[0])
        covering += placed.fit.domain[0] < 0.2 and placed.fit.domain[1] > 0.4
    assert len(starts) >= 17
    assert np.mean(starts) > -0.12
    assert covering >= 12


def test_readings_without_a_beam_stay_on_the_axis():
    pts, origins, phis = face_readings(np.linspace(-0.5, 0.5, 11), 1.5, (-3.0, 3.0),
                                       phi=math.radians(10.0))
    w = np.ones(len(pts))
    fit = fit_polynomial(pts, w, DEGREE, noise_std_m=NOISE)
    placed = place_at_echo(pts, w, origins, phis, [None] * len(pts), fit, DEGREE, NOISE,
                           MAX_RMS, 5, 0.1, 0.35)
    np.testing.assert_array_equal(placed.points, pts)


def test_the_options_are_checked():
    assert SlamConfig().echo_placement_iterations == 0
    with pytest.raises(ConfigError, match="echo_placement_iterations"):
        config_from_mapping({"echo_placement_iterations": -1})
    with pytest.raises(ConfigError, match="point_reflector_extent_m"):
        config_from_mapping({"point_reflector_extent_m": -0.1})


def _count_point_reflectors(agent, steps: int) -> int:
    reports = []
    step = agent.slam.step

    def recording(*args):
        reports.append(step(*args))
        return reports[-1]

    agent.slam.step = recording
    for _ in range(steps):
        agent.step()
    return sum(r.point_reflectors for r in reports)


def test_the_filter_drops_point_reflectors_in_the_paper_arena():
    # r3 drives past the box's edges and the room's corners: with placement some
    # clusters are dropped as one point's echoes, none without it
    from dataclasses import replace

    from firmware_bridge.simulation import SimAgent
    from mock_hw.world import load_world

    world = load_world("paper")
    dropped = {}
    for iterations in (0, 3):
        agent = SimAgent(world, "r3", 0, replace(SlamConfig(),
                                                 echo_placement_iterations=iterations))
        dropped[iterations] = _count_point_reflectors(agent, 200)
    assert dropped[0] == 0 and dropped[3] > 0


def test_the_median_point_is_numpys_median():
    rng = np.random.default_rng(7)
    for n in range(1, 40):
        points = rng.normal(size=(n, 2)) * rng.uniform(0.01, 50.0)
        np.testing.assert_array_equal(_median_point(points), np.median(points, axis=0))


#: a run with placement on, in a fresh interpreter: the modules it adds to numpy's own
PLACEMENT_PROBE = """
import sys
from dataclasses import replace
from firmware_bridge.simulation import SimAgent
from mock_hw.world import load_world
agent = SimAgent(load_world("paper"), "r3", 0)
agent.slam.config = replace(agent.slam.config, echo_placement_iterations=3)
before = set(sys.modules)
while not agent.done:
    agent.step()
print(agent.slam.landmarks.count, " ".join(sorted(set(sys.modules) - before)))
"""


def test_placement_loads_no_module_the_daemon_does_not_have():
    # np.median imports numpy.ma (issue 16: ~1.2 MiB, ~10 MiB peak where its bytecode is
    # not cached); the daemon with echo placement on must not grow by it
    out = subprocess.run([sys.executable, "-c", PLACEMENT_PROBE], capture_output=True,
                         text=True, timeout=120, check=True).stdout.split()
    assert int(out[0]) > 0  # landmarks were made, i.e. clusters were placed
    assert out[1:] == []
