"""The simulated world: TOML loading with clear errors, ray casting, distances."""

import math

import numpy as np
import pytest

from mock_hw.world import WorldError, load_world, parse_world

BOX = """
name = "box"
[[boundaries]]
type = "polyline"
points = [[0, 0], [4, 0], [4, 3], [0, 3]]
closed = true
[[boundaries]]
type = "circle"
center = [2.0, 1.5]
radius_m = 0.5
[[robots]]
id = "a"
start_pose = [1.0, 1.0, 0.0]
schedule = [[0.05, 0.0, 10], [0.0, 10.0, 5]]
"""


def test_paper_arena_loads_with_three_robots_of_200_steps():
    world = load_world()
    assert [r.robot_id for r in world.robots] == ["r1", "r2", "r3"]
    assert all(len(r.schedule) == 200 for r in world.robots)
    assert world.period_s == 1.0
    assert len(world.arcs) >= 1 and len(world.segments) >= 4


def test_ray_cast_against_walls_and_circle():
    world = parse_world(BOX)
    assert world.first_hit(np.array([1.0, 1.5]), 0.0) == pytest.approx(0.5)  # circle at x=1.5
    assert world.first_hit(np.array([1.0, 1.5]), math.pi) == pytest.approx(1.0)
    hits = world.ray_hits(np.array([1.0, 1.5]), 0.0)
    np.testing.assert_allclose(hits, [0.5, 1.5, 3.0])
    assert world.first_hit(np.array([1.0, 0.5]), math.pi / 2) == pytest.approx(2.5)


def test_distance_to_boundary():
    world = parse_world(BOX)
    d = world.distance_to_boundary(np.array([[2.0, 2.5], [0.5, 0.5], [2.0, 1.5]]))
    np.testing.assert_allclose(d, [0.5, 0.5, 0.5])


def test_schedule_expands_rows_and_degrees():
    world = parse_world(BOX)
    sched = world.robot("a").schedule
    assert sched.shape == (15, 2)
    assert sched[-1, 1] == pytest.approx(math.radians(10.0))


def test_line_of_sight_blocked_by_obstacle():
    world = parse_world(BOX)
    assert not world.line_of_sight(np.array([1.0, 1.5]), np.array([3.0, 1.5]))
    assert world.line_of_sight(np.array([1.0, 0.5]), np.array([3.0, 0.5]))


@pytest.mark.parametrize("text, key", [
    ("[[boundaries]]\ntype = 'blob'", "boundaries[0].type"),
    ("[[boundaries]]\ntype = 'segment'\nstart = [0, 0]\nend = [0, 'x']", "boundaries[0].end"),
    ("[[boundaries]]\ntype = 'segment'\nstart = [0, 0]\nend = [1, 1]\ncolour = 3",
     "boundaries[0].colour"),
    ("[[boundaries]]\ntype = 'circle'\ncenter = [0, 0]\nradius_m = -1", "boundaries[0].radius_m"),
    ("boundaries = []", "boundaries"),
    ("period_s = 0\n[[boundaries]]\ntype = 'circle'\ncenter = [0, 0]\nradius_m = 1", "period_s"),
    (BOX.replace("[0.05, 0.0, 10]", "[0.05, 0.0, 1.5]"), "robots[0].schedule[0]"),
    (BOX + '[[robots]]\nid = "a"\nstart_pose = [0, 0, 0]\nschedule = [[0, 0, 1]]',
     "robots[1].id"),
    ("name = 'x' oops", "not valid TOML"),
    (BOX + "path = [[0, 0]]", "robots[0].path"),
    (BOX + "path = [[0, 0], [1, 'a']]", "robots[0].path[1]"),
])
def test_bad_world_files_name_the_key(text, key):
    with pytest.raises(WorldError) as info:
        parse_world(text, source="bad.toml")
    message = str(info.value)
    assert message.startswith("bad.toml: ")
    assert key in message
    assert "\n" not in message


def test_missing_world_file(tmp_path):
    with pytest.raises(WorldError, match="cannot read"):
        load_world(tmp_path / "nope.toml")


def test_unknown_robot_lists_known_ones():
    with pytest.raises(WorldError, match="known: r1, r2, r3"):
        load_world().robot("r9")


@pytest.mark.parametrize("name", ["ring", "office", "curves"])
def test_issue14_worlds_path_following_keeps_the_robot_in_its_corridor(name):
    """The long worlds steer by the true pose onto their path: with wheel slip the robot
    stays within a few centimetres of it (open loop it would cross the walls) and ends
    where it started."""
    from pathlib import Path

    from mock_hw.robot import SimulatedRobot

    world = load_world(Path(__file__).parents[1] / "mock_hw" / "worlds" / f"{name}.toml")
    spec = world.robots[0]
    assert spec.path is not None
    # calibrated wheels: a systematic radius error (issue 12, 0.5 % by default) would move
    # the end along the loop by that fraction of the distance driven
    robot = SimulatedRobot(world, spec.start_pose, np.random.default_rng(3),
                           wheel_scale=np.ones(2), wheelbase_scale=1.0)
    worst = 0.0
    a, b = spec.path, np.roll(spec.path, -1, axis=0)
    # the ring is driven once round (1520 steps) back to its start, then 4 m on over its
    # first walls (where its loop can close)
    round_steps = 1520 if name == "ring" else len(spec.schedule)
    for k in range(len(spec.schedule)):
        if k == round_steps:
            back = robot.pose.copy()
        robot.set_velocity(*spec.command(k, robot.pose))
        robot.advance(world.period_s)
        d = b - a
        t = np.clip(np.einsum("ij,ij->i", robot.pose[:2] - a, d) / np.einsum("ij,ij->i", d, d),
                    0, 1)
        worst = max(worst, float(np.min(np.hypot(*(a + t[:, None] * d - robot.pose[:2]).T))))
    assert worst < 0.12
    if name != "ring":
        back = robot.pose
    assert math.hypot(*(back[:2] - spec.start_pose[:2])) < 0.3
    if name == "ring":
        assert len(spec.schedule) >= 1500
        assert abs(robot.pose[0] - spec.start_pose[0] - 4.0) < 0.3
        assert abs(robot.pose[1] - spec.start_pose[1]) < 0.1
