"""The clock two processes share (mock_hw.clock.SharedClock) and the pty server in lockstep."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading

import pytest
import serial

from mock_hw.clock import ClockFileError, ManualClock, SharedClock
from mock_hw.emulator import EmulatorSettings, Khepera3Emulator
from mock_hw.pty_server import PtyServer
from mock_hw.world import load_world

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")


def test_two_mappings_see_one_time_that_only_moves_forward(tmp_path):
    path = tmp_path / "clock"
    with SharedClock.create(path, start_s=2.0) as writer, SharedClock.open(path) as reader:
        assert reader.monotonic() == 2.0
        writer.advance(0.25)
        assert reader.monotonic() == 2.25
        reader.sleep(0.5)
        assert writer.monotonic() == 2.75
        writer.advance_to(1.0)  # the past: no change
        reader.sleep(-1.0)
        assert writer.monotonic() == reader.monotonic() == 2.75
        for bad in (-0.1, float("nan"), float("inf")):
            with pytest.raises(ValueError):
                writer.advance(bad)
        with pytest.raises(ValueError):
            writer.advance_to(float("nan"))
        assert reader.monotonic() == 2.75


def test_another_process_moves_the_time(tmp_path):
    path = tmp_path / "clock"
    with SharedClock.create(path) as clock:
        code = ("import sys; from mock_hw.clock import SharedClock; "
                "c = SharedClock.open(sys.argv[1]); c.advance(1.5); print(c.monotonic())")
        out = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True,
                             text=True, timeout=60, check=True).stdout
        assert float(out) == 1.5 == clock.monotonic()


def test_create_replaces_a_clock_file_whole(tmp_path):
    path = tmp_path / "clock"
    with SharedClock.create(path) as old:
        old.advance(9.0)
        with SharedClock.create(path) as new:
            assert new.monotonic() == 0.0
        assert old.monotonic() == 9.0  # the old mapping keeps the replaced file
    assert not [p for p in tmp_path.iterdir() if p.name != "clock"]  # no temp file left


@pytest.mark.parametrize("content, problem", [
    (None, "cannot open the clock file: No such file or directory"),
    (b"x\n", "not a polyslam clock file (size 2, expected 48)"),
    (b"not-a-clock-file" + bytes(32), "not a polyslam clock file (bad magic)"),
    (b"polyslam-clock-1" + bytes(32), "not a polyslam clock file (bad magic)"),  # version 1
    (b"polyslam-clock-2" + b"\xff" * 8 + bytes(24), "the clock reads nan, not a finite time"),
    (b"polyslam-clock-2" + bytes(8) + b"\xff" * 8 + bytes(16),
     "the clock's limit or target is nan, not a time"),
])
def test_a_file_that_is_not_a_clock_is_refused_by_name(tmp_path, content, problem):
    path = tmp_path / "clock"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ClockFileError) as err:
        SharedClock.open(path)
    assert str(err.value) == f"{path}: {problem}"
    if content is not None:
        assert path.read_bytes() == content  # left as it was


def test_a_sleep_past_the_limit_waits_for_it_and_writes_its_target_first(tmp_path):
    path = tmp_path / "clock"
    with SharedClock.create(path, limit_s=0.5) as daemon, SharedClock.open(path) as world:
        daemon.sleep(0.25)  # within the limit: at once
        assert world.monotonic() == world.target_s == 0.25
        assert world.released_wall_s == math.inf  # nobody noted a release
        sleeper = threading.Thread(target=daemon.sleep, args=(1.0,))
        sleeper.start()
        for _ in range(30_000):  # the promise comes before the wait (at most ~30 s)
            if world.target_s == 1.25:
                break
            sleeper.join(0.001)
        assert world.target_s == 1.25
        assert world.monotonic() == 0.25 and sleeper.is_alive()
        world.note_released(123.0)
        world.set_limit(2.0)
        sleeper.join(30)
        assert not sleeper.is_alive()
        assert world.monotonic() == 1.25 and daemon.released_wall_s == 123.0
        world.leave()
        assert daemon.target_s == math.inf
        for bad in (float("nan"),):
            with pytest.raises(ValueError):
                world.set_limit(bad)
        with pytest.raises(ValueError):
            world.set_target(math.inf)


def test_wake_ends_a_held_sleep_with_the_time_unmoved(tmp_path):
    with SharedClock.create(tmp_path / "clock", limit_s=0.0) as clock:
        sleeper = threading.Thread(target=clock.sleep, args=(1.0,))
        sleeper.start()
        clock.wake()  # before or during the wait: it ends
        sleeper.join(30)
        assert not sleeper.is_alive() and clock.monotonic() == 0.0
        clock.set_limit(math.inf)
        clock.sleep(1.0)  # the wake was used up
        assert clock.monotonic() == 1.0


def exchange_in_lockstep(path) -> tuple[list[bytes], list[float]]:
    """Three requests to an emulator served in lockstep; the replies and the clock after each."""
    clock = SharedClock.create(path)
    emulator = Khepera3Emulator(load_world("paper-ideal"), "r1", clock=clock, seed=1,
                                settings=EmulatorSettings(processing_s=0.004))
    server = PtyServer(emulator)
    server.open()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    replies, times = [], []
    try:
        with serial.Serial(server.device_path, 115200, timeout=5) as port:
            for request in (b"B\n", b"D,l5000,l5000\n", b"R\n"):
                port.write(request)
                replies.append(port.read_until(b"\n"))
                times.append(clock.monotonic())
                clock.sleep(0.5)  # the client's wait for its next period
    finally:
        server.stop()
        thread.join(timeout=5)
        server.close()
        clock.close()
    return replies, times


def test_the_server_moves_the_shared_time_to_each_replys_last_byte(tmp_path):
    replies, times = exchange_in_lockstep(tmp_path / "a")
    byte_s = 10.0 / 115200
    expected, now = [], 0.0
    for request, reply in zip((b"B\n", b"D,l5000,l5000\n", b"R\n"), replies, strict=True):
        now += (len(request) + len(reply)) * byte_s + 0.004
        expected.append(now)
        now += 0.5
    assert replies[0].startswith(b"b,") and replies[2].startswith(b"r,")
    assert times == pytest.approx(expected, abs=1e-9)
    # the robot drove 0.5 s between the D and the R, whatever the wall clock did meanwhile
    assert exchange_in_lockstep(tmp_path / "b") == (replies, times)


def test_a_manual_clock_is_refused_on_a_pty():
    emulator = Khepera3Emulator(load_world("paper-ideal"), "r1", clock=ManualClock())
    with pytest.raises(ValueError, match="SystemClock or a SharedClock"):
        PtyServer(emulator)
