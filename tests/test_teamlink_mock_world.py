"""``polyslam mock-world``: one emulated Khepera III per robot on its own pseudo-terminal,
and authenticated detections over Zenoh (loopback TCP, multicast scouting off)."""

from __future__ import annotations

import json
import math
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from teamlink_fixtures import OTHER_KEY, TEAM, config, free_port, write_key  # noqa: E402

from drivers.khepera3 import Khepera3  # noqa: E402
from firmware_bridge.cli import main  # noqa: E402
from firmware_bridge.teamlink.config import Topic  # noqa: E402
from firmware_bridge.teamlink.link import Received, TeamLink  # noqa: E402

# r1 and r2 face each other 0.8 m apart; r3 is behind a wall, 1.4 m from r2
WORLD = """
name = "trio"
period_s = 1.0
detection_range_m = 1.5
[[boundaries]]
type = "polyline"
points = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]
closed = true
[[boundaries]]
type = "segment"
start = [2.5, 0.0]
end = [2.5, 3.0]
[[robots]]
id = "r1"
start_pose = [1.0, 1.0, 0.0]
schedule = [[0.0, 0.0, 10]]
[[robots]]
id = "r2"
start_pose = [1.8, 1.0, 180.0]
schedule = [[0.0, 0.0, 10]]
[[robots]]
id = "r3"
start_pose = [3.2, 1.0, 90.0]
schedule = [[0.0, 0.0, 10]]
"""


def test_mock_world_serves_every_robot_and_publishes_authenticated_detections(tmp_path: Path):
    world = tmp_path / "trio.toml"
    world.write_text(WORLD)
    key = write_key(tmp_path / "team.key")
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "firmware_bridge.cli", "mock-world", "--world", str(world),
         "--team", TEAM, "--key", str(key), "--listen", f"tcp/127.0.0.1:{port}",
         "--no-multicast-scouting", "--no-pace", "--detect-period-ms", "50", "--seed", "3"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    observer = wrong = None
    try:
        devices = {}
        deadline = time.monotonic() + 20
        while len(devices) < 3:
            line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            item = json.loads(line)
            devices[item["robot"]] = item["device"]
        assert sorted(devices) == ["r1", "r2", "r3"]
        assert len(set(devices.values())) == 3
        robot = Khepera3(devices["r2"])  # a real serial client on the pseudo-terminal
        try:
            assert robot.firmware.version == 3
            robot.read_encoders()
        finally:
            robot.close()

        endpoint = (f"tcp/127.0.0.1:{port}",)
        observer = TeamLink(config("obs", key_file=key, backend="zenoh", connect=endpoint,
                                   detections="all")).open()
        wrong = TeamLink(config("obs2", key_file=write_key(tmp_path / "w.key", OTHER_KEY),
                                backend="zenoh", connect=endpoint, detections="all")).open()
        seen: dict[tuple[str, str], list] = {}
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and min((len(v) for v in seen.values()), default=0) < 5:
            item = observer.poll(timeout_s=0.1)
            if isinstance(item, Received) and item.topic is Topic.DETECTIONS:
                det = item.message
                assert item.sender == "world" and item.robot == det.robot
                seen.setdefault((det.robot, det.peer), []).append(det)
        # line of sight and range decide: r3 is behind the wall
        assert set(seen) == {("r1", "r2"), ("r2", "r1")}
        for dets in seen.values():
            assert all(abs(d.range_m - 0.8) < 0.1 for d in dets)
            assert all(abs(d.bearing_rad) < math.radians(5) for d in dets)
            assert abs(time.time() - dets[-1].time_s) < 5.0
        c = observer.counters()
        assert c.accepted > 0 and c.dropped_bad_tag == c.dropped_malformed == 0
        wait_until = time.monotonic() + 10
        while time.monotonic() < wait_until and wrong.counters().received < 5:
            time.sleep(0.05)
        w = wrong.counters()
        assert w.accepted == 0 and w.dropped_bad_tag > 0  # other key: nothing gets through
    finally:
        for link in (observer, wrong):
            if link is not None:
                link.close()
        proc.send_signal(signal.SIGTERM)
        try:
            rc = proc.wait(timeout=10)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert rc == 0
    assert "detections published" in proc.stderr.read()


def test_mock_world_refuses_a_world_readable_key(tmp_path: Path, capsys):
    key = write_key(tmp_path / "team.key", mode=0o644)
    assert main(["mock-world", "--key", str(key), "--no-multicast-scouting"]) == 2
    assert "world-readable" in capsys.readouterr().err


def test_a_world_snapshot_reads_every_robot_at_one_instant(tmp_path: Path):
    """Detections are stamped with the instant of the poses they come from: a paced serial
    request that moved one robot a little ahead of the clock moves the instant with it."""
    from mock_hw.clock import ManualClock
    from mock_hw.emulator import EmulatorSettings
    from mock_hw.team_world import MultiRobotWorld
    from mock_hw.world import load_world

    path = tmp_path / "trio.toml"
    path.write_text(WORLD)
    clock = ManualClock(100.0)
    sim = MultiRobotWorld(load_world(str(path)), clock=clock, seed=3,
                          settings=EmulatorSettings(time_scale=10.0, pace=True))
    r1 = sim.emulators["r1"]
    speed = r1.units.speed_to_units(0.05)
    r1.receive(f"D,l{speed},l{speed}\r\n".encode())
    clock.advance(0.5)
    r1.receive(b"R\r\n")  # paced: answered when its last byte arrives, after the clock
    assert r1.clock_at > clock.monotonic()
    snap = sim.snapshot()
    assert snap.clock_s == r1.clock_at
    assert all(e.clock_at == snap.clock_s for e in sim.emulators.values())
    # r1 drove towards r2 for ~5 emulated seconds at 5 cm/s: the detection says so
    r1_x = snap.poses["r1"][0]
    assert 1.2 < r1_x < 1.3
    seen = {(j, l): det for j, l, det in snap.detections}
    assert set(seen) == {("r1", "r2"), ("r2", "r1")}
    assert abs(seen[("r1", "r2")].range_m - (1.8 - r1_x)) < 0.1


@pytest.mark.parametrize("alive", [{"r2", "r3"}, {"r1", "r2", "r3"}])
def test_a_simulated_start_names_the_robots_without_a_daemon(monkeypatch, caplog, alive):
    """`mock-world --sim-clock` holds every robot at time 0 until each one's daemon is on
    the team link; while one is missing it says which (it used to wait in silence)."""
    from types import SimpleNamespace

    from firmware_bridge.commands import mock_world

    monkeypatch.setattr(mock_world, "_WAIT_NOTICE_S", 0.0)  # a notice at every look

    class Stop(threading.Event):
        def wait(self, timeout: float | None = None) -> bool:
            self.set()  # the first wait ends the serving
            return True

    link = SimpleNamespace(alive_peers=lambda: set(alive), config=SimpleNamespace(team="lab"))
    world = SimpleNamespace(clocks=dict.fromkeys(("r1", "r2", "r3")),
                            new_detections=lambda: [], release=lambda *_: 0.0)
    with caplog.at_level("WARNING", logger=mock_world.__name__):
        mock_world._serve_simulated_time(world, link, publisher=None, stop=Stop())
    notices = [r.getMessage() for r in caplog.records if "waiting" in r.getMessage()]
    if alive == {"r1", "r2", "r3"}:
        assert notices == []
    else:
        (notice,) = notices
        assert "for the daemon of r1:" in notice and "team link (team 'lab')" in notice
        assert "all are held at time 0" in notice
