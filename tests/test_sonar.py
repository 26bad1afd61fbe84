"""The sonar model on purpose-built scenes: each physical effect alone, then the emulator's
``G`` reply with several echoes as the driver reads it."""

import math

import numpy as np
import pytest

from drivers.protocol import parse_ultrasound
from mock_hw.clock import ManualClock
from mock_hw.emulator import EmulatorSettings, Khepera3Emulator
from mock_hw.robot import SimulatedRobot
from mock_hw.sonar import SonarModel, SonarSimulator
from mock_hw.world import WorldError, parse_world

EXACT = SonarModel(dropout_prob=0.0, outlier_prob=0.0, multipath=False)


def world_of(*segments) -> str:
    return "".join(f'[[boundaries]]\ntype = "segment"\nstart = [{a}, {b}]\nend = [{c}, {d}]\n'
                   for a, b, c, d in segments)


def ping(world_text: str, origin, heading_deg: float, model: SonarModel = EXACT, seed: int = 0,
         noise_std_m: float = 0.0, max_echoes: int = 3, neighbours=()):
    sim = SonarSimulator(parse_world(world_text), model, 0.2, 4.0, noise_std_m)
    return sim.echoes(np.array(origin, float), math.radians(heading_deg),
                      np.random.default_rng(seed), max_echoes, neighbours)


WALL = world_of((1.0, -5.0, 1.0, 5.0))  # a plane x = 1, normal along -x


def test_wall_at_10_deg_answers_with_its_perpendicular_distance():
    # the axis meets the wall 1.0154 m away; the perpendicular (1.000 m) is inside the beam
    echoes = ping(WALL, (0.0, 0.0), 10.0)
    assert len(echoes) == 1
    assert echoes[0].range_m == pytest.approx(1.00, abs=1e-9)
    axis = parse_world(WALL).first_hit(np.zeros(2), math.radians(10.0))
    assert axis == pytest.approx(1.0 / math.cos(math.radians(10.0)))


def test_wall_at_40_deg_returns_nothing():
    # 40 deg incidence: even the beam's edge ray meets it at 27.5 deg > 25 deg
    assert ping(WALL, (0.0, 0.0), 40.0) == []
    # within half-angle + specular limit it answers (perpendicular just outside the beam)
    near = ping(WALL, (0.0, 0.0), 30.0)
    assert len(near) == 1
    assert near[0].range_m == pytest.approx(1.0 / math.cos(math.radians(30.0 - 12.5)), abs=0.01)


def test_right_angle_corner_is_a_retro_reflector():
    # a V opening towards -x, vertex at (1.5, 0): each wall is at 45 deg to the axis
    corner = world_of((1.5, 0.0, 0.0, 1.5), (1.5, 0.0, 0.0, -1.5))
    echoes = ping(corner, (0.0, 0.0), 0.0)
    assert echoes and echoes[0].range_m == pytest.approx(1.5, abs=1e-9)
    # the same walls, 45 deg to the axis, but not meeting (a 7 cm gap at the vertex): silent
    cut = world_of((1.45, 0.05, 0.0, 1.5), (1.45, -0.05, 0.0, -1.5))
    assert ping(cut, (0.0, 0.0), 0.0) == []
    # a 60 deg wedge (walls at 60 deg incidence) is not a retro-reflector
    s = math.tan(math.radians(30.0))
    wide = world_of((1.5, 0.0, 0.0, 1.5 * s), (1.5, 0.0, 0.0, -1.5 * s))
    assert ping(wide, (0.0, 0.0), 0.0) == []


def corridor_with_panel():
    """Corridor wall y = 0, sensor 0.5 m above it looking down at 50 deg (40 deg
    incidence: no direct echo); the glancing beam reflects to a panel that faces it."""
    heading = -50.0
    d = np.array([math.cos(math.radians(heading)), math.sin(math.radians(heading))])
    t1 = 0.5 / math.sin(math.radians(50.0))
    hit = np.array([0.0, 0.5]) + t1 * d
    refl = np.array([d[0], -d[1]])
    centre = hit + 1.0 * refl
    along = np.array([-refl[1], refl[0]])
    a, b = centre - 0.6 * along, centre + 0.6 * along
    return world_of((-3.0, 0.0, 6.0, 0.0), (*a, *b)), heading, t1


def test_corridor_multipath_is_a_phantom_beyond_the_wall_that_repeats():
    world, heading, t1 = corridor_with_panel()
    model = SonarModel(dropout_prob=0.0, outlier_prob=0.0)
    echoes = ping(world, (0.0, 0.5), heading, model)
    assert echoes and echoes[0].range_m == pytest.approx(t1 + 1.0, abs=0.01)
    axis = parse_world(world).first_hit(np.array([0.0, 0.5]), math.radians(heading))
    assert axis == pytest.approx(t1)  # the phantom lies 1 m behind the wall the axis meets
    # geometry, not noise: every ping from there (with range noise) lands on it again
    firsts = [ping(world, (0.0, 0.5), heading, model, seed=s, noise_std_m=0.005)[0].range_m
              for s in range(30)]
    assert max(abs(r - (t1 + 1.0)) for r in firsts) < 0.025
    # and from 1 cm farther along the corridor it moves by about 1 cm, it does not jump
    moved = ping(world, (0.01, 0.5), heading, model)[0].range_m
    assert abs(moved - echoes[0].range_m) <= 0.02
    assert ping(world, (0.0, 0.5), heading, SonarModel(dropout_prob=0.0, outlier_prob=0.0,
                                                        multipath=False)) == []


def test_up_to_three_echoes_nearest_first_with_amplitudes():
    # three plates at 0.5, 1.0 and 1.5 m, each covering part of the beam
    plates = world_of((0.5, 0.05, 0.5, 0.3), (1.0, -0.05, 1.0, -0.3), (1.5, 0.02, 1.5, -0.02),
                      (2.5, -3.0, 2.5, 3.0))
    echoes = ping(plates, (0.0, 0.0), 0.0)
    assert [round(e.range_m, 2) for e in echoes] == [0.5, 1.0, 1.5]
    assert all(e.amplitude > 0 for e in echoes)
    assert echoes[0].amplitude > echoes[2].amplitude  # nearer, fuller in the beam
    assert len(ping(plates, (0.0, 0.0), 0.0, max_echoes=1)) == 1


def test_dropouts_outliers_and_centimetres():
    model = SonarModel(dropout_prob=0.02, outlier_prob=0.01, multipath=False)
    firsts, empty = [], 0
    for s in range(3000):
        e = ping(WALL, (0.0, 0.0), 0.0, model, seed=s, noise_std_m=0.02)
        if not e:
            empty += 1
        else:
            firsts.append(e[0].range_m)
    firsts = np.array(firsts)
    # binomial, n = 3000: 2 % -> 60 +- 8, 1 % -> 30 +- 5.5 (bounds ~4 sigma)
    assert 28 <= empty <= 92
    far = np.sum(np.abs(firsts - 1.0) > 0.1)  # 5 sigma of the range noise
    assert 10 <= far <= 55
    np.testing.assert_allclose(firsts * 100, np.round(firsts * 100), atol=1e-9)


def test_crosstalk_hears_the_neighbours_echo():
    model = SonarModel(dropout_prob=0.0, outlier_prob=0.0, crosstalk_prob=1.0)
    neighbour = ((np.array([0.0, 0.0]), 0.0),)  # the neighbour faces the wall at 1 m
    alone = ping(WALL, (0.0, 0.0), 180.0, model)
    heard = ping(WALL, (0.0, 0.0), 180.0, model, neighbours=neighbour)
    assert alone == [] and heard and heard[0].range_m == pytest.approx(1.0)


def test_range_sensor_table_selects_and_validates_the_model():
    w = parse_world(WALL + '[range_sensor]\nmodel = "ray"\n')
    assert w.range_sensor.model == "ray"
    w = parse_world(WALL + '[range_sensor]\nbeam_half_angle_deg = 20.0\nmultipath = false\n')
    assert w.range_sensor.model == "sonar" and w.range_sensor.sonar.beam_half_angle_deg == 20.0
    for bad, key in (('model = "laser"', "range_sensor.model"),
                     ("dropout_prob = 1.5", "range_sensor.dropout_prob"),
                     ("multipath = 1", "range_sensor.multipath"),
                     ("beam_half_angle_deg = 0", "range_sensor.beam_half_angle_deg"),
                     ("beam_spread = 3", "range_sensor.beam_spread")):
        with pytest.raises(WorldError, match=key):
            parse_world(WALL + f"[range_sensor]\n{bad}\n")


def test_robot_ranges_are_the_first_echo_of_each_sensor():
    world = parse_world(WALL + world_of((-1.0, -5.0, -1.0, 5.0)) + "[range_sensor]\n"
                        "noise_std_m = 0.0\ndropout_prob = 0.0\noutlier_prob = 0.0\n")
    robot = SimulatedRobot(world, np.array([0.0, 0.0, math.radians(10.0)]),
                           np.random.default_rng(0))
    ranges = robot.ranges()
    front = 2  # US3 looks ahead
    sx = robot.sensor_origin(front)[0][0]
    assert ranges[front] == pytest.approx(round(1.0 - sx, 2), abs=0.011)
    assert robot.echoes(front, 3)[0].range_m == ranges[front]


@pytest.mark.parametrize("model", ["sonar", "ray"])
def test_robot_echo_ranges_are_every_sensors_echoes_nearest_first(model):
    # three walls ahead of US3 (a short one at 0.5 m, one at 1 m, a long one at 2 m)
    text = (world_of((0.5, 0.05, 0.5, 0.3), (1.0, -0.05, 1.0, -0.3), (2.0, -3.0, 2.0, 3.0))
            + f'[range_sensor]\nmodel = "{model}"\nnoise_std_m = 0.0\n'
            + ("dropout_prob = 0.0\noutlier_prob = 0.0\n" if model == "sonar" else ""))
    robot = SimulatedRobot(parse_world(text), np.zeros(3), np.random.default_rng(0))
    echoes = robot.echo_ranges(3)
    assert echoes.shape == (5, 3)
    front = 2
    sx = robot.sensor_origin(front)[0][0]
    expected = [0.5 - sx, 1.0 - sx, 2.0 - sx] if model == "sonar" else [2.0 - sx]  # the ray:
    row = echoes[front][np.isfinite(echoes[front])]  # only what crosses the axis (x2 = 0)
    assert row == pytest.approx(expected, abs=0.011)
    for r in echoes:  # nearest first, nan after the last echo
        finite = np.isfinite(r)
        assert not (~finite[:-1] & finite[1:]).any() and np.all(np.diff(r[finite]) > 0)


def test_emulator_g_reply_carries_several_echoes_to_the_driver():
    text = (world_of((0.5, 0.05, 0.5, 0.3), (1.0, -0.05, 1.0, -0.3), (2.0, -3.0, 2.0, 3.0))
            + "[range_sensor]\nnoise_std_m = 0.0\ndropout_prob = 0.0\noutlier_prob = 0.0\n"
            + '[[robots]]\nid = "a"\nstart_pose = [0.0, 0.0, 0.0]\nschedule = [[0.0, 0.0, 1]]\n')
    emulator = Khepera3Emulator(parse_world(text), "a", clock=ManualClock(),
                                settings=EmulatorSettings(pace=False))
    emulator.receive(b"G,3\n")
    emulator.clock.advance(0.05)
    reply = emulator.take_output().strip()
    reading = parse_ultrasound(reply, 3)  # the driver's parser
    sx = emulator.robot.sensor_origin(2)[0][0]
    assert [e.distance_m for e in reading.echoes] == pytest.approx(
        [round(0.5 - sx, 2), round(1.0 - sx, 2), round(2.0 - sx, 2)], abs=0.011)
    assert reading.echoes[0].amplitude > reading.echoes[2].amplitude > 0
