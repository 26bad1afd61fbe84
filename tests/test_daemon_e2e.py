"""End to end: ``polyslam run`` as its own process against the emulated robot on a real
pseudo-terminal.  The map test runs on a clock the two processes share (lockstep, at the
robot's own rates) and so gives the same result on any machine; the others run in real
time, time-scaled (emulator x20 or x5, one period one emulated second as in the paper).
Byte pacing is off in those: paced at x20 the reads would span half an emulated second,
skewing ranges against odometry (see firmware_bridge/stack_bench.py, which measures the
paced link).

Every subprocess runs under a timeout and is killed in a finalizer."""

from __future__ import annotations

import dataclasses
import json
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import serial
from daemon_fixtures import make_daemon

from firmware_bridge import cli
from firmware_bridge.daemon.config import load_daemon_config
from firmware_bridge.daemon.state import StateStore
from firmware_bridge.daemon.steplog import replay_log
from firmware_bridge.stack_bench import MockSerialProcess
from mock_hw.clock import SharedClock, SystemClock
from mock_hw.emulator import EmulatorSettings, FaultSettings, Khepera3Emulator
from mock_hw.pty_server import PtyServer
from mock_hw.urlhandler import register_url_handler
from mock_hw.world import load_world
from slam_core import metrics, snapshot
from slam_core.geometry import transform_points

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")

SCALE = 20
PERIOD_S = 1.0 / SCALE
# The real-time test that judges the map runs at x5: whatever the machine's load delays (a
# reply, a wake-up, a command at a schedule's switch) is that many times longer in emulated
# time.  The daemon carries the odometry on to the ranges' time at the step's rate, but a
# command sent late is a true path the plan did not ask for.
MAP_SCALE = 5
MAP_LOOP = {"period_s": str(1.0 / MAP_SCALE)}
STOP = b"D,l0,l0"
WORLD = load_world("paper-ideal")  # the filter's accuracy in the paper's setting


def robot_config(tmp_path: Path, url: str, **tables: dict[str, str]) -> Path:
    """A robot TOML for robot r3 on ``url``; ``tables`` set keys (TOML value text)."""
    sections = {
        "serial": {"url": f'"{url}"', "timeout_s": "0.03", "retries": "2"},
        "loop": {"period_s": str(PERIOD_S), "lost_after_periods": "3",
                 "reconnect_interval_s": "0.05"},
        "motion": {"plan": '"schedule"', "schedule_file": '"paper"'},
        "state": {"dir": '"state"', "snapshot_every": "10"},
        "slam": {"metres_per_count": "3.068e-5"},
    }
    for name, keys in tables.items():
        sections[name].update(keys)
    text = 'robot_id = "r3"\n' + "".join(
        f"\n[{name}]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())
        for name, keys in sections.items())
    path = tmp_path / "r3.toml"
    path.write_text(text)
    return path


class DaemonProcess:
    """``polyslam run --config`` in a child process; output goes to a file."""

    def __init__(self, config: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.log = config.parent / f"daemon-{time.monotonic_ns()}.err"
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "firmware_bridge.cli", "run", "--config", str(config),
                 *args], stdout=subprocess.DEVNULL, stderr=err, env={**os.environ, **(env or {})})

    @property
    def stderr(self) -> str:
        return self.log.read_text()

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError(
                f"polyslam run did not finish in {timeout_s} s:\n{self.stderr}") from None

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture
def spawn():
    """Start daemons and emulators; whatever is still running at the end is killed."""
    started: list = []

    def start_daemon(config: Path, *args: str, env: dict[str, str] | None = None):
        d = DaemonProcess(config, *args, env=env)
        started.append(d)
        return d

    def start_emulator(args: list[str], link: Path) -> MockSerialProcess:
        m = MockSerialProcess(args, link=link).__enter__()
        started.append(m)
        return m
    yield start_daemon, start_emulator
    for item in reversed(started):
        if isinstance(item, DaemonProcess):
            item.kill()
        else:
            item.stop(timeout_s=5)


def read_status(config: Path) -> dict:
    path = config.parent / "state" / "status.json"
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, ValueError):
        return {}


def wait_for(predicate, timeout_s: float, what: str, daemon: DaemonProcess | None = None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        if daemon is not None and daemon.proc.poll() is not None:
            raise AssertionError(f"daemon exited ({daemon.proc.returncode}) while waiting for "
                                 f"{what}:\n{daemon.stderr}")
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def snapshot_digest(state_dir: Path) -> str:
    return snapshot.decode((state_dir / "snapshot.bin").read_bytes())[1]["digest"]


def final_state(config: Path):
    cfg = load_daemon_config(config)
    data = (cfg.state.dir / "snapshot.bin").read_bytes()
    slam, meta = snapshot.restore(data, cfg.slam)
    return cfg, slam, meta


def map_error(slam) -> float:
    start = WORLD.robot("r3").start_pose
    nu, _ = metrics.map_error(slam.export_map(), WORLD.distance_to_boundary,
                              lambda pts: transform_points(start, pts))
    return nu


def emulator_args(*faults: str, scale: float = SCALE) -> list[str]:
    return ["--world", "paper-ideal", "--robot", "r3", "--time-scale", str(scale), "--no-pace",
            "--seed", "3", *faults]


@pytest.fixture
def notify_socket():
    """An abstract AF_UNIX datagram socket, read by a thread as systemd would."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"polyslam-e2e-{os.getpid()}-{time.monotonic_ns()}"
    sock.bind("\0" + name)
    sock.settimeout(0.1)
    messages: list[str] = []
    done = threading.Event()

    def receive():
        while not done.is_set():
            try:
                messages.append(sock.recv(4096).decode())
            except TimeoutError:
                continue
    thread = threading.Thread(target=receive, daemon=True)
    thread.start()
    yield messages, "@" + name
    done.set()
    thread.join(timeout=5)
    sock.close()


def test_maps_the_paper_arena_over_a_pty(tmp_path, spawn, notify_socket, capsys):
    """The whole stack on a clock shared by the two processes (lockstep, mock_hw.clock
    .SharedClock), at the robot's own rates: 1 s periods, 115200-baud byte timing.  What the
    robot does then depends on the bytes alone, not on how loaded the machine is: the run
    ends in exactly the state the same daemon reaches in process on a virtual clock."""
    start_daemon, start_emulator = spawn
    link, clock_file = tmp_path / "k3", tmp_path / "clock"
    emulator = start_emulator(["--world", "paper-ideal", "--robot", "r3", "--seed", "3",
                               "--sim-clock", str(clock_file)], link)
    # the emulator answers at once on the wall clock: 1 s is late for sure
    config = robot_config(tmp_path, str(link), serial={"timeout_s": "1.0"},
                          loop={"period_s": "1.0"})
    messages, address = notify_socket
    daemon = start_daemon(config, "--sim-clock", str(clock_file),
                          env={"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "3000000"})
    assert daemon.wait(timeout_s=120) == 0, daemon.stderr  # ~2 s of wall time when idle
    assert "on simulated time" in daemon.stderr and "(plan finished)" in daemon.stderr

    cfg, slam, meta = final_state(config)
    assert slam.step_count == 201  # 200 schedule rows, measured by steps 2..201
    counters = meta["counters"]
    assert counters["timeouts"] == 0 and counters["missed_periods"] == 0
    assert counters["plan_skipped_periods"] == 0
    assert "stopped at step 201 (plan finished)" in daemon.stderr
    assert slam.landmarks.count >= 8
    # seed 3 maps 0.035 m; paper-ideal's simulation gives r3 nu 0.031 m mean, p95 0.057 m
    # over 100 seeds (tests/test_daemon_loop.py asserts the daemon's accuracy over seeds)
    assert map_error(slam) < 0.07

    # the same daemon in process against the same emulated robot on a virtual clock
    register_url_handler()
    port = serial.serial_for_url("k3emu://paper-ideal?robot=r3&clock=virtual&pace=1&seed=3",
                                 baudrate=115200, timeout=1.0)
    reference = make_daemon(dataclasses.replace(
        cfg, state=dataclasses.replace(cfg.state, dir=tmp_path / "in-process")), port)
    assert reference.run() == "plan finished"
    assert meta["digest"] == snapshot_digest(tmp_path / "in-process")
    assert np.array_equal(slam.ekf.x, reference.slam.ekf.x)

    # the receiver thread takes the last datagrams (it may be slow on a loaded machine)
    wait_for(lambda: any("STOPPING=1" in m for m in messages), 10, "STOPPING=1")
    ready = next(i for i, m in enumerate(messages) if "READY=1" in m)
    # READY=1 once the state is loaded, before the robot answers: systemd's watchdog,
    # armed at READY, covers the wait for the robot too
    assert ready == 0 and messages[0].startswith("READY=1\nSTATUS=waiting for the robot")
    assert sum(m == "WATCHDOG=1" for m in messages[ready:]) >= slam.step_count
    assert "STOPPING=1" in messages[-1]

    result = replay_log(cfg.state.dir / "steps.log")
    assert result.mismatches == [] and result.snapshots_checked >= slam.step_count // 10
    assert result.digest == meta["digest"]  # the replay ends in the daemon's exact state

    assert cli.main(["status", "--state-dir", str(cfg.state.dir)]) == 1  # not running now
    out = capsys.readouterr().out
    assert "not running" in out and f"step {slam.step_count}" in out
    assert f"{slam.landmarks.count} landmarks" in out
    assert emulator.stop() == 0
    assert SharedClock.open(clock_file).monotonic() == port.clock.monotonic()


def test_injected_faults_are_survived_and_counted(tmp_path, spawn):
    start_daemon, start_emulator = spawn
    link = tmp_path / "k3"
    emulator = start_emulator(emulator_args(
        "--drop", "0.02", "--corrupt", "0.02", "--garbage", "0.02", "--split", "0.05",
        "--delay", "0.01", "--delay-ms", "40", "--hangup", "0.005", "--hangup-ms", "100",
        scale=MAP_SCALE), link)
    # only --max-steps ends it (skipped periods move the schedule on: it could end first)
    config = robot_config(tmp_path, str(link), motion={"at_end": '"stop"'}, loop=MAP_LOOP)
    daemon = start_daemon(config, "--max-steps", "100")
    assert daemon.wait(timeout_s=120) == 0, daemon.stderr  # 20 s of periods
    emulator.stop()
    hangups = int(emulator.stderr.rsplit("requests, ", 1)[1].split(" hang-ups")[0])
    cfg, slam, meta = final_state(config)
    c = meta["counters"]
    assert slam.step_count == 100  # it carried on to the end
    assert c["timeouts"] > 0 and c["retries"] > 0  # drops, delays
    assert c["protocol_errors"] + c["discarded_lines"] > 0  # corrupt bytes, garbage lines
    assert c["discarded_lines"] > 0  # garbage lines
    assert hangups >= 1 and c["connection_errors"] >= 1 and c["reconnects"] >= 1
    assert map_error(slam) < 0.06
    assert replay_log(cfg.state.dir / "steps.log").mismatches == []


def test_kill_9_and_restart_resumes_from_a_sound_snapshot(tmp_path, spawn):
    start_daemon, start_emulator = spawn
    link = tmp_path / "k3"
    start_emulator(emulator_args(), link)
    # a busy loop (T = 10 ms, overrunning) writing a snapshot every step, so that kills
    # land in the middle of snapshot writes too; its skipped periods move the schedule on
    # (docs/daemon.md, "Timing"), so at its end the robot stops and the daemon stays up
    config = robot_config(tmp_path, str(link), state={"snapshot_every": "1"},
                          loop={"period_s": "0.01"}, motion={"at_end": '"stop"'})
    cfg = load_daemon_config(config)
    rng = random.Random(7)
    expect_resume: int | None = None
    kills = 10
    interrupted_writes = 0
    for i in range(kills):
        daemon = start_daemon(config)
        status = wait_for(lambda d=daemon: (s := read_status(config)).get("pid") == d.proc.pid
                          and s.get("state") == "running" and s, 20, "the daemon to run", daemon)
        assert status["resumed_from_step"] == expect_resume, i
        assert status["session"] == i + 1
        time.sleep(rng.uniform(0.05, 0.4))
        os.kill(daemon.proc.pid, signal.SIGKILL)
        daemon.proc.wait(timeout=10)
        interrupted_writes += bool(list(cfg.state.dir.glob(".snapshot.bin.tmp-*")))
        with StateStore(cfg.state.dir, "r3", cfg.slam) as store:
            loaded = store.load()  # raises SnapshotRefused if it were corrupt or torn
        assert loaded is not None
        slam, meta = loaded
        assert expect_resume is None or slam.step_count >= expect_resume
        expect_resume = slam.step_count
    daemon = start_daemon(config)
    wait_for(lambda: read_status(config).get("resumed_from_step") == expect_resume, 20,
             "the last resume", daemon)
    daemon.proc.send_signal(signal.SIGINT)
    assert daemon.wait(timeout_s=20) == 0, daemon.stderr
    assert not list(cfg.state.dir.glob(".*.tmp-*"))  # no temp files left behind

    _, slam, meta = final_state(config)
    result = replay_log(cfg.state.dir / "steps.log")
    print(f"kill -9 x {kills}: {interrupted_writes} in a snapshot write, "
          f"{result.steps_replayed - result.steps} steps redone after resumes")
    assert result.sessions == kills + 1
    assert result.mismatches == [] and result.digest == meta["digest"]
    assert result.steps == slam.step_count

    # a damaged copy is refused by a real process: one line, exit status 2, file kept
    path = cfg.state.dir / "snapshot.bin"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    daemon = start_daemon(config)
    assert daemon.wait(timeout_s=30) == 2
    err = daemon.stderr.strip()
    assert err == (f"polyslam: error: {path}: snapshot refused: checksum mismatch (corrupt); left "
                   f"in place (move it away to start a new map, or set [state] on_bad_snapshot "
                   f"= \"move-aside\")"), err
    assert path.read_bytes() == bytes(data)


def test_hang_up_stops_the_wheels_first_and_reconnects(tmp_path, spawn):
    start_daemon, _ = spawn
    emulator = Khepera3Emulator(WORLD, "r3", settings=EmulatorSettings(time_scale=SCALE,
                                                                        pace=False),
                                faults=FaultSettings(hangup_s=0.3), seed=1, clock=SystemClock())
    link = tmp_path / "k3"
    server = PtyServer(emulator, link=link)
    server.open()
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        config = robot_config(tmp_path, str(link))
        daemon = start_daemon(config)
        wait_for(lambda: read_status(config).get("step", 0) >= 10, 20, "10 steps", daemon)
        emulator.force_faults("hangup")
        status = wait_for(
            lambda: (s := read_status(config)).get("link", {}).get("reconnects", 0) >= 1
            and s.get("state") == "running" and s["link"]["lost_events"] >= 1
            and s.get("step", 0) >= 30 and s, 20, "the reconnection", daemon)
        daemon.proc.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout_s=20) == 0, daemon.stderr
    finally:
        server.stop()
        thread.join(timeout=10)
        server.close()
    assert server.hangups == 1
    log = emulator.log
    hang = next(i for i, e in enumerate(log) if e.faults == ("hangup",))
    # once the device is back: who is it (the same robot?) before anything but a stop.  The
    # stop the daemon sends when it declares the robot lost may reach the device right as it
    # comes back (the driver reopens the port inside that call; a stop is safe to send to
    # any robot), so the first commands are [B, STOP] or [STOP, ..., B, STOP] depending on
    # when the hang-up ends: a race with the machine's load, not something to assert.
    after = [e.command for e in log[hang + 1:]]
    first_other = next(i for i, c in enumerate(after) if c != STOP)
    assert after[first_other:first_other + 2] == [b"B", STOP], after[:6]
    assert any(e.command == b"R" for e in log[hang + 2:])  # then it carried on
    assert log[-1].command == STOP  # and SIGTERM stopped the wheels
    assert status["link"]["missed_periods"] >= 3
    assert "robot lost" in daemon.stderr and "robot back" in daemon.stderr
