"""End to end: three ``polyslam run`` daemons and ``polyslam mock-world``: four processes.

mock-world emulates r1, r2, r3 (no byte pacing) and publishes their detections; each
daemon (``polyslam run`` with a ``[team]`` table in its config, period one emulated second)
drives and maps, and r1 and r2 meet; r3 is in another room.  Each robot runs on simulated
time, a clock of its own shared with its daemon (``mock-world --sim-clock DIR``, ``run
--sim-clock FILE``; docs/team-link.md, "On simulated time"): what each robot does, what
mock-world detects and when each daemon handles a teammate's message are functions of the
bytes exchanged, not of the machine's load (the same final state, run after run).
Zenoh peers on loopback TCP, multicast scouting off, every wait bounded, every process
killed at the end.  Results are read the way an operator would: the step log's rendezvous
records and the status file.
"""

from __future__ import annotations

import itertools
import json
import os
import queue
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")

from teamlink_fixtures import TEAM, free_port, write_key  # noqa: E402

from firmware_bridge.daemon.steplog import read_log  # noqa: E402

HERE = Path(__file__).parent
SCALE = 20
# r1 and r2 drive 1.8 m straight towards each other (contact from about step 25, 0.4 m apart
# at step 36), then turn on the spot; r3 turns in a room of its own.  (On the wall clock, a
# turn *before* the drive aimed the robots past each other on a loaded machine: a late
# period shifted the switch of command.  On simulated time nothing is late.)
WORLD = """
name = "meet"
period_s = 1.0
detection_range_m = 1.5
[motion_noise]  # the link is under test here, not odometry or the sonar (issue 12)
wheel_scale_std = 0.0
wheel_diameter_ratio_std = 0.0
wheelbase_error_std = 0.0
[range_sensor]
model = "ray"
[[boundaries]]
type = "polyline"
points = [[0.0, 0.0], [6.0, 0.0], [6.0, 3.0], [0.0, 3.0]]
closed = true
[[boundaries]]
type = "polyline"
points = [[7.0, 0.0], [10.0, 0.0], [10.0, 3.0], [7.0, 3.0]]
closed = true
[[robots]]
id = "r1"
start_pose = [1.0, 1.5, 0.0]
schedule = [[0.05, 0.0, 36], [0.0, 10.0, 70]]
[[robots]]
id = "r2"
start_pose = [5.0, 1.5, 180.0]
schedule = [[0.05, 0.0, 36], [0.0, 10.0, 70]]
[[robots]]
id = "r3"
start_pose = [8.5, 1.5, 90.0]
schedule = [[0.0, 10.0, 106]]
"""


def rendezvous_records(state_dir: Path) -> list[dict]:
    return [r for _, r in read_log(state_dir / "steps.log").records
            if r.get("t") == "event" and r.get("event") == "rendezvous"]


def lines_of(proc: subprocess.Popen) -> tuple[queue.Queue, threading.Thread]:
    out: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [out.put(json.loads(x)) for x in proc.stdout],
                              daemon=True)
    reader.start()
    return out, reader


# ``polyslam run`` pairing each detection with its latest step's pose, for
# tests/measure_rendezvous_timing.py (the behaviour before the pose history)
_RUN_LATEST_STEP = (
    "import sys; from firmware_bridge.teamlink import daemon_hook as h; "
    "f = h.TeamHook.from_config.__func__; "
    "h.TeamHook.from_config = classmethod(lambda c, *a, **k: f(c, *a, pairing='latest-step', **k)); "
    "from firmware_bridge.cli import main; sys.exit(main(sys.argv[1:]))")


def run_team(tmp_path: Path, world_arg: str, schedule_file: str, timeout_s: float,
             scale: float = SCALE, detect_period_ms: float = 50, seed: int = 0,
             pairing: str = "detection-time", slam_extra: str = "",
             sim_clock: bool = False) -> None:
    """mock-world on ``world_arg`` (noise ``seed``) plus one ``polyslam run`` per robot,
    all to the end, ``scale`` emulated seconds per real second (with ``sim_clock``: each
    robot on simulated time, its own clock, at most ``scale`` times the wall clock)."""
    key = write_key(tmp_path / "team.key")
    ports = {name: free_port() for name in ("world", "r1", "r2", "r3")}
    procs: list[subprocess.Popen] = []
    clocks = tmp_path / "clocks"
    time_args = ["--start-together"]
    if sim_clock:
        clocks.mkdir()
        time_args = ["--sim-clock", str(clocks)]
    try:
        mock = subprocess.Popen(
            [sys.executable, "-m", "firmware_bridge.cli", "mock-world", "--world", world_arg,
             "--team", TEAM, "--key", str(key), "--listen", f"tcp/127.0.0.1:{ports['world']}",
             "--no-multicast-scouting", "--no-pace", "--time-scale", str(scale),
             "--detect-period-ms", str(detect_period_ms), "--seed", str(seed), *time_args],
            stdout=subprocess.PIPE, stderr=open(tmp_path / "world.err", "w"), text=True)
        procs.append(mock)
        announced, _ = lines_of(mock)
        devices, clock_files = {}, {}
        while len(devices) < 3:
            item = announced.get(timeout=20)
            devices[item["robot"]] = item["device"]
            clock_files[item["robot"]] = item.get("clock")
        daemons = {}
        for rid, device in devices.items():
            robot = tmp_path / f"{rid}.toml"
            connect = [f"tcp/127.0.0.1:{p}" for n, p in ports.items() if n != rid]
            # on simulated time: periods of the world's 1 s, and a serial timeout that no
            # loaded machine reaches (a timeout would wait on the wall clock)
            serial_timeout_s, period_s = (10.0, 1.0) if sim_clock else (0.03, 1.0 / scale)
            robot.write_text(
                f'robot_id = "{rid}"\n[serial]\nurl = "{device}"\ntimeout_s = {serial_timeout_s}\n'
                f'[loop]\nperiod_s = {period_s}\nreconnect_interval_s = 0.05\n'
                f'[motion]\nplan = "schedule"\nschedule_file = "{schedule_file}"\n'
                f'[state]\ndir = "state-{rid}"\nsnapshot_every = 50\n'
                f'[slam]\nmetres_per_count = 3.068e-5\n{slam_extra}'
                f'[team]\nteam = "{TEAM}"\nkey_file = "team.key"\n'
                f'listen = ["tcp/127.0.0.1:{ports[rid]}"]\n'
                f'connect = {json.dumps(connect)}\nmulticast_scouting = false\n')
            with open(tmp_path / f"{rid}.err", "w") as err:
                run = ["-m", "firmware_bridge.cli"] if pairing == "detection-time" \
                    else ["-c", _RUN_LATEST_STEP]
                sim_args = ["--sim-clock", clock_files[rid]] if sim_clock else []
                proc = subprocess.Popen(
                    [sys.executable, *run, "run", "--config", str(robot), *sim_args],
                    stdout=subprocess.DEVNULL, stderr=err, text=True)
            procs.append(proc)
            daemons[rid] = proc
        for rid, proc in daemons.items():
            assert proc.wait(timeout=timeout_s) == 0, (tmp_path / f"{rid}.err").read_text()[-2000:]
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    assert mock.returncode == 0


def plan_rows(status: dict) -> int:
    """Rows of the schedule the daemon went through: its steps, and the periods it skipped
    after a step when it overran (the robot drove that step's command through them)."""
    return status["step"] + status["counters"]["plan_skipped_periods"]


def final_map_error(tmp_path: Path, rid: str) -> float:
    from firmware_bridge.daemon.config import load_daemon_config
    from mock_hw.world import load_world
    from slam_core import metrics, snapshot
    from slam_core.geometry import transform_points

    cfg = load_daemon_config(tmp_path / f"{rid}.toml")
    slam, _ = snapshot.restore((cfg.state.dir / "snapshot.bin").read_bytes(), cfg.slam)
    world = load_world("paper-ideal")
    start = world.robot(rid).start_pose
    nu, _ = metrics.map_error(slam.export_map(), world.distance_to_boundary,
                              lambda pts: transform_points(start, pts))
    return nu


def snapshot_digest(tmp_path: Path, rid: str) -> str:
    from slam_core import snapshot

    state = tmp_path / f"state-{rid}" / "snapshot.bin"
    return snapshot.decode(state.read_bytes())[1]["digest"][:16]


def transform_error(record: dict, rid: str, peer: str, world_name: str = "paper-ideal"
                    ) -> tuple[float, float]:
    """(heading error rad, position error m) of a rendezvous record's transform
    T_peer0,rid0 against the true start poses."""
    from mock_hw.world import load_world
    from slam_core.geometry import compose, inverse, wrap_angle

    world = load_world(world_name)
    truth = compose(inverse(np.array(world.robot(rid).start_pose)),
                    np.array(world.robot(peer).start_pose))
    est = np.array(record["transform"])
    return abs(float(wrap_angle(est[2] - truth[2]))), float(np.hypot(*(est[:2] - truth[:2])))


def test_three_daemons_and_mock_world_exchange_maps_where_robots_meet(tmp_path: Path):
    world = tmp_path / "meet.toml"
    world.write_text(WORLD)
    # the link is under test: in this world a robot's landmarks explain few later readings
    # before the meeting (none is confirmed, slam_core/lifecycle.py), so send them all
    run_team(tmp_path, str(world), "meet.toml", timeout_s=60, scale=10, detect_period_ms=200,
             slam_extra="exchange_confirmed_only = false\n", sim_clock=True)
    status = {rid: json.loads((tmp_path / f"state-{rid}" / "status.json").read_text())
              for rid in ("r1", "r2", "r3")}
    for rid in ("r1", "r2"):
        peer = "r2" if rid == "r1" else "r1"
        ended = rendezvous_records(tmp_path / f"state-{rid}")
        completed = [e for e in ended if e["outcome"] == "completed"]
        assert completed and completed[0]["peer"] == peer, ended
        assert completed[0]["applied"] and completed[0]["received"] > 0
        assert completed[0]["created"] + completed[0]["merged"] > 0
        assert status[rid]["stop_reason"] == "plan finished" and plan_rows(status[rid]) >= 106
        assert status[rid]["counters"]["timeouts"] == 0
        stats = status[rid]["team"]["peers"][peer]["rendezvous"]
        assert stats["entries_sent"] > 0 and stats["entries_received"] > 0
    assert not rendezvous_records(tmp_path / "state-r3")
    for rid, st in status.items():
        c = st["team"]["counters"]
        assert c["dropped_bad_tag"] == c["dropped_malformed"] == c["dropped_replay"] == 0, rid
        # r1, r2: detections and the exchange; r3 sees no one and hears nothing for it
        assert (c["accepted"] > 0) == (rid != "r3"), (rid, c)


def world_contacts(tmp_path: Path) -> dict[str, int]:
    """Detections mock-world published, by ordered pair ``"r1>r2"`` (its last stderr line)."""
    line = (tmp_path / "world.err").read_text().strip().splitlines()[-1]
    return json.loads(line.split("by pair: ", 1)[1][:-1])


# The bound is what one run of the in-process team simulation gives in the paper arena
# with the noise the filter models (paper-ideal, 100 seeds, issue 12's measurement): nu
# 0.036-0.039 m mean, p95 0.076-0.087 m; a daemon run is one more such draw, on simulated
# time the same one in every run (seed 0: 0.048 / 0.020 / 0.055 m for r1 / r2 / r3; kept at
# the p95-based bound, not tightened to that one draw, so that a change of the estimator's
# defaults that stays within the simulation's spread passes).  Measured here:
# docs/team-link.md, "Timing" and "On simulated time".  Before
# detections were paired with the poses of their time, r2 reached 0.077-0.082 m on the
# old, noiseless-odometry arena whose simulation gave 0.021-0.025 m (bound 0.06 then).
MAP_ERROR_BOUND_M = 0.12


def test_paper_arena_robots_that_meet_exchange_maps(tmp_path: Path):
    """The issue's end-to-end case: the paper arena, 200 steps in four processes.

    In the simulation r2 and r3 meet (steps 148-165, 0.89 m at the closest) and r1 passes
    r2 1.81 m apart, outside the detection range (1.5 m).  Each detection is paired with
    the poses of its own time (docs/team-link.md).  On the wall clock the machine's load
    moved the robots' true paths (a late command is emulated seconds of the previous one;
    r1's map error once 0.1233 m at load ~12); on simulated time (at most x5 the wall
    clock, ~55 s a run) it does not: the robots' paths, the detections and the daemons'
    final states are the same in every run (docs/team-link.md, "On simulated time").  Who
    meets whom is still read from the world: every pair that mock-world saw in mutual
    contact for at least 4 s (20 detections, one per 0.2 s of simulated time) must have
    exchanged both ways, every rendezvous must be with a robot the world showed, and at
    least one exchange must have happened.
    """
    run_team(tmp_path, "paper-ideal", "paper", timeout_s=300, scale=5, detect_period_ms=200,
             sim_clock=True)
    status = {rid: json.loads((tmp_path / f"state-{rid}" / "status.json").read_text())
              for rid in ("r1", "r2", "r3")}
    contacts = world_contacts(tmp_path)
    print(f"contacts (detections published, 5 per simulated second): {contacts}")
    records = {rid: rendezvous_records(tmp_path / f"state-{rid}") for rid in status}
    exchanged = 0
    for rid, peer in itertools.permutations(status, 2):
        completed = [e for e in records[rid] if e["outcome"] == "completed" and e["peer"] == peer]
        met = min(contacts.get(f"{rid}>{peer}", 0), contacts.get(f"{peer}>{rid}", 0)) >= 20
        if not (met or completed):
            continue
        assert completed, (rid, peer, records[rid], status[rid]["team"], contacts,
                           (tmp_path / f"{rid}.err").read_text()[-3000:])
        exchanged += 1
        assert completed[0]["created"] + completed[0]["merged"] > 0
        heading, position = transform_error(completed[0], rid, peer)
        print(f"{rid}<-{peer}: transform error {np.degrees(heading):.2f} deg {position:.3f} m, "
              f"pair dt {completed[0]['pair_dt_ms']} ms")
        traffic = status[rid]["team"]["peers"][peer]["link"]
        assert traffic["bytes_sent"] > 0 and traffic["bytes_received"] > 0
        print(f"{rid}: {traffic}")  # the bytes exchanged, in the test log
    assert exchanged >= 2, (contacts, records)  # one pair met, both ways
    for rid in status:
        for record in records[rid]:
            assert contacts.get(f"{rid}>{record['peer']}", 0) > 0, (rid, record, contacts)
            assert record["outcome"] != "integration-failed", record
    for rid in ("r1", "r2", "r3"):
        assert status[rid]["stop_reason"] == "plan finished" and plan_rows(status[rid]) >= 200
        # on simulated time: no period missed, no serial timeout (it would wait on the wall
        # clock and break the lockstep)
        assert status[rid]["counters"]["timeouts"] == status[rid]["counters"]["overruns"] == 0
        nu = final_map_error(tmp_path, rid)
        io = sorted(r["io_ms"] for _, r in read_log(tmp_path / f"state-{rid}" / "steps.log")
                    .records if r.get("t") == "step")
        digest = snapshot_digest(tmp_path, rid)  # the same in every run on simulated time
        print(f"{rid}: map error {nu:.3f} m, snapshot digest {digest} (serial I/O per period "
              f"median {io[len(io) // 2]:.1f} ms, max {io[-1]:.1f} ms; overruns "
              f"{status[rid]['timing']['overruns']})")
        assert nu < MAP_ERROR_BOUND_M, rid
