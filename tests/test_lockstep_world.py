"""mock-world on simulated time (mock_hw/lockstep_world.py): each robot on its own clock,
detections at instants both robots have passed, a barrier that releases the clocks.

Pure computation on clock files in a temporary directory: the tests move the clocks by hand
(as the daemons' sleeps and the emulators' replies would) and never wait.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mock_hw.clock import SharedClock
from mock_hw.emulator import EmulatorSettings
from mock_hw.lockstep_world import LockstepWorld, SampledEmulator
from mock_hw.team_world import MultiRobotWorld
from mock_hw.world import parse_world

# two robots 1 m apart, driving towards each other; a third in a room of its own
WORLD = """
name = "pair"
period_s = 1.0
detection_range_m = 1.5
[[boundaries]]
type = "polyline"
points = [[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]
closed = true
[[boundaries]]
type = "polyline"
points = [[5.0, 0.0], [8.0, 0.0], [8.0, 3.0], [5.0, 3.0]]
closed = true
[[robots]]
id = "r1"
start_pose = [1.5, 1.5, 0.0]
schedule = [[0.0, 0.0, 10]]
[[robots]]
id = "r2"
start_pose = [2.5, 1.5, 180.0]
schedule = [[0.0, 0.0, 10]]
[[robots]]
id = "r3"
start_pose = [6.5, 1.5, 90.0]
schedule = [[0.0, 0.0, 10]]
"""

DRIVE = b"D,l3000,l3000\n"


def lockstep(tmp_path, name: str, **kwargs) -> LockstepWorld:
    world = parse_world(WORLD)
    folder = tmp_path / name
    folder.mkdir()
    clocks = {spec.robot_id: SharedClock.create(folder / f"{spec.robot_id}.clock", limit_s=0.0)
              for spec in world.robots}
    kwargs.setdefault("sample_period_s", 0.2)
    return LockstepWorld(world, clocks, seed=4, settings=EmulatorSettings(pace=False),
                         **kwargs)


def drive_and_sleep(sim: LockstepWorld, robot: str, until_s: float) -> None:
    """What a daemon does in one period: a wheel command now, then a sleep to ``until_s``
    (not held: the test lifts the limit)."""
    sim.emulators[robot].receive(DRIVE)
    sim.emulators[robot].take_output()
    clock = sim.clocks[robot]
    clock.set_limit(math.inf)
    clock.sleep(until_s - clock.monotonic())


def test_detections_come_only_for_instants_both_robots_have_passed(tmp_path):
    sim = lockstep(tmp_path, "a")
    drive_and_sleep(sim, "r1", 3.0)
    drive_and_sleep(sim, "r2", 1.0)
    first = sim.new_detections()
    assert first and max(d.time_s for d in first) == pytest.approx(1.0)
    assert {(d.robot, d.peer) for d in first} == {("r1", "r2"), ("r2", "r1")}
    assert [d.time_s for d in first] == sorted(d.time_s for d in first)
    assert sim.new_detections() == []  # nothing twice
    drive_and_sleep(sim, "r2", 3.0)
    later = sim.new_detections()
    assert min(d.time_s for d in later) == pytest.approx(1.2)
    assert max(d.time_s for d in later) == pytest.approx(3.0)
    # r3 is alone in its room: never seen, never seeing
    assert all("r3" not in (d.robot, d.peer) for d in first + later)


def test_the_same_detections_and_poses_however_often_they_are_asked_for(tmp_path):
    """The motion is integrated in pieces that end at the sample instants and the requests
    only: asking at every step or once at the end gives the same poses and detections."""
    runs = []
    for name, asks in (("often", True), ("once", False)):
        sim = lockstep(tmp_path, name)
        got = []
        for k in range(1, 6):
            for robot in ("r1", "r2"):
                until = float(k) - 0.3 * (robot == "r2")
                if asks:  # and once half-way, between two sample instants
                    drive_and_sleep(sim, robot, until - 0.45)
                    got += sim.new_detections()
                    sim.clocks[robot].sleep(0.45)
                else:
                    drive_and_sleep(sim, robot, until)
                if asks:
                    got += sim.new_detections()
        for robot in ("r1", "r2"):
            drive_and_sleep(sim, robot, 6.0)
        got += sim.new_detections()
        poses = {r: e.true_pose() for r, e in sim.emulators.items()}
        runs.append((got, poses))
    (often, poses_often), (once, poses_once) = runs
    assert len(often) == len(once) > 20
    for a, b in zip(often, once, strict=True):
        assert (a.time_s, a.robot, a.peer) == (b.time_s, b.robot, b.peer)
        assert a.detection == b.detection
    for robot, pose in poses_often.items():
        assert np.array_equal(pose, poses_once[robot]), robot


def test_the_robots_drive_as_in_the_wall_clock_world_with_the_same_seed(tmp_path):
    """The physics seeds are those of the wall-clock mock-world (MultiRobotWorld)."""
    sim = lockstep(tmp_path, "a")
    wall = MultiRobotWorld(parse_world(WORLD), seed=4, settings=EmulatorSettings(pace=False))
    for rid, emu in sim.emulators.items():
        assert np.array_equal(emu.robot.wheel_scale, wall.emulators[rid].robot.wheel_scale)


def test_a_sleeping_daemon_decides_its_robot_motion_up_to_its_wake_up(tmp_path):
    sim = lockstep(tmp_path, "a")
    for robot in ("r1", "r2", "r3"):
        sim.emulators[robot].receive(DRIVE)
    # every daemon asleep until 1.0, held at 0 by the limit: nothing moved yet
    for robot, clock in sim.clocks.items():
        clock.set_target(1.0)  # what a held sleep writes first
        assert clock.monotonic() == 0.0 and sim.decided_s(robot) == 1.0
    dets = sim.new_detections()
    assert dets and max(d.time_s for d in dets) == pytest.approx(1.0)
    assert all(e.clock_at == pytest.approx(1.0) for e in sim.emulators.values())


def test_the_barrier_releases_no_clock_past_the_earliest_sleep_target(tmp_path):
    sim = lockstep(tmp_path, "a", time_scale=2.0)
    assert sim.release(10.0, wall_now_s=100.0) == 0.0  # nobody asleep yet: held at 0
    targets = {"r1": 1.0, "r2": 1.0, "r3": 0.5}
    for robot, t in targets.items():
        sim.clocks[robot].set_target(t)
    # paced: 0.1 s of wall time lets 0.2 s of simulated time pass
    assert sim.release(0.1, wall_now_s=100.1) == pytest.approx(0.2)
    assert all(c.limit_s == pytest.approx(0.2) for c in sim.clocks.values())
    assert all(c.released_wall_s == math.inf for c in sim.clocks.values())
    # the barrier: r3 sleeps to 0.5 only, so nobody is released past it
    assert sim.release(10.0, wall_now_s=105.0) == 0.5
    assert sim.clocks["r3"].released_wall_s == 105.0  # its target reached, noted
    assert sim.clocks["r1"].released_wall_s == math.inf
    sim.clocks["r3"].set_target(1.0)  # r3 ran its period, sleeps
    assert sim.release(0.1, wall_now_s=106.0) == pytest.approx(0.7)
    assert sim.release(10.0, wall_now_s=107.0) == 1.0
    assert [sim.clocks[r].released_wall_s for r in ("r1", "r2", "r3")] == [107.0] * 3
    sim.clocks["r1"].leave()  # r1's daemon is gone: the others no longer wait for it
    for robot in ("r2", "r3"):
        sim.clocks[robot].set_target(2.0)
    assert sim.release(10.0, wall_now_s=108.0) == 2.0
    sim.release_all()
    assert all(c.limit_s == math.inf for c in sim.clocks.values())
    with pytest.raises(ValueError):
        sim.release(-1.0, wall_now_s=109.0)


def test_bad_clocks_and_settings_are_refused(tmp_path):
    world = parse_world(WORLD)
    clocks = {"r1": SharedClock.create(tmp_path / "r1.clock")}
    with pytest.raises(ValueError, match="one clock per robot"):
        LockstepWorld(world, clocks)
    clocks = {r: SharedClock.create(tmp_path / f"{r}.clock") for r in ("r1", "r2", "r3")}
    with pytest.raises(ValueError, match="time_scale 1"):
        LockstepWorld(world, clocks, settings=EmulatorSettings(time_scale=2.0))
    with pytest.raises(ValueError, match="sample_period_s"):
        SampledEmulator(world, "r1", sample_period_s=0.0, clock=clocks["r1"])
