"""The control loop in-process against ``k3emu://`` on a virtual clock (no sleeps, no pty):
mapping and replay, resume, IR override, link loss, overruns, counter resets, and the stop
command on every way out.  The subprocess tests over a real pty are test_daemon_e2e.py."""

from __future__ import annotations

import dataclasses
import gc
import json
import logging
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
import serial
from daemon_fixtures import make_daemon

from drivers.khepera3 import FirmwareVersion
from drivers.units import units_for_firmware
from firmware_bridge.daemon.config import DaemonConfig, config_from_document
from firmware_bridge.daemon.loop import Daemon
from firmware_bridge.daemon.steplog import (
    StepLogError,
    decode_line,
    encode_record,
    read_log,
    replay_log,
)
from mock_hw.urlhandler import register_url_handler
from mock_hw.world import load_world
from slam_core import metrics, snapshot
from slam_core.geometry import transform_points

STOP = b"D,l0,l0"
BODY_RADIUS_M = 0.065
WORLD = load_world("paper-ideal")  # the filter in the paper's setting (issue 12)


def make_config(tmp_path: Path, robot: str = "r3", **tables: dict) -> DaemonConfig:
    doc = {"robot_id": robot, "serial": {"url": "k3emu://unused", "timeout_s": 0.2},
           "loop": {"period_s": 1.0, "reconnect_interval_s": 1.0},
           "motion": {"plan": "schedule", "schedule_file": "paper"},
           "state": {"dir": str(tmp_path / "state"), "snapshot_every": 10},
           "slam": {"metres_per_count": 3.068e-5}}
    for name, table in tables.items():
        replace = name == "motion" and table.get("plan", "schedule") != "schedule"
        doc[name] = table if replace else {**doc.get(name, {}), **table}
    return config_from_document(doc, base_dir=tmp_path)


def open_port(robot: str = "r3", options: str = "") -> serial.SerialBase:
    register_url_handler()
    url = f"k3emu://paper-ideal?robot={robot}&clock=virtual&pace=0&seed=1{options}"
    return serial.serial_for_url(url, baudrate=115200, timeout=0.2)


def commands(port) -> list[bytes]:
    return [e.command for e in port.emulator.log]


def map_error(slam, robot: str) -> float:
    start = WORLD.robot(robot).start_pose
    nu, _ = metrics.map_error(slam.export_map(), WORLD.distance_to_boundary,
                              lambda pts: transform_points(start, pts))
    return nu


def snapshot_digest(cfg: DaemonConfig) -> str:
    return snapshot.decode((cfg.state.dir / "snapshot.bin").read_bytes())[1]["digest"]


def test_maps_the_arena_and_the_log_replays_bit_identically(tmp_path):
    cfg = make_config(tmp_path)
    port = open_port()
    daemon = make_daemon(cfg, port)
    assert daemon.run() == "plan finished"
    assert daemon.slam.step_count == 201  # 200 schedule rows, measured by steps 2..201
    assert map_error(daemon.slam, "r3") < 0.03  # simulation: ~0.017 m over 100 seeds
    assert daemon.slam.landmarks.count >= 8
    assert commands(port)[-1] == STOP
    result = replay_log(cfg.state.dir / "steps.log")
    assert result.snapshots_checked == 21 and result.mismatches == []
    assert result.digest == snapshot_digest(cfg)
    assert np.array_equal(result.slam.ekf.P, daemon.slam.ekf.P)
    assert result.poses.shape == (202, 3)
    last = [r for _, r in read_log(cfg.state.dir / "steps.log").records if r.get("t") == "step"][-1]
    # what an observer (run --rerun) is shown: the ranges of the last step, as logged
    assert [None if not np.isfinite(v) else v for v in daemon.last_ranges_m] == last["us"]
    assert "us2" not in last  # only with [slam] later_echoes


def test_later_echoes_reach_the_filter_and_the_log_replays_them(tmp_path):
    """With ``[slam] later_echoes`` the 2nd and 3rd echo of every G reply go to the filter
    and into the step log (``us2``), and the replay uses them: bit-identical."""
    cfg = make_config(tmp_path, loop={"max_steps": 40}, slam={"later_echoes": True})
    register_url_handler()
    port = serial.serial_for_url("k3emu://paper?robot=r3&clock=virtual&pace=0&seed=1",
                                 baudrate=115200, timeout=0.2)  # the sonar: several echoes
    daemon = make_daemon(cfg, port)
    daemon.run()
    steps = [r for _, r in read_log(cfg.state.dir / "steps.log").records if r.get("t") == "step"]
    assert all(len(r["us2"]) == 5 and all(len(e) == 2 for e in r["us2"]) for r in steps)
    later = [v for r in steps for row in r["us2"] for v in row if v is not None]
    firsts = [v for r in steps for v in r["us"] if v is not None]
    assert later and min(later) > min(firsts)  # a later echo is farther than some first one
    result = replay_log(cfg.state.dir / "steps.log")
    assert result.mismatches == [] and result.digest == snapshot_digest(cfg)
    # a step record whose us2 is not 5 x 2 echoes: one clear error naming the line
    path = cfg.state.dir / "steps.log"
    lines = path.read_bytes().splitlines(keepends=True)
    n = next(i for i, line in enumerate(lines) if b'"us2"' in line)
    rec = decode_line(lines[n].rstrip(b"\n"))
    rec["us2"] = rec["us2"][:4]
    lines[n] = encode_record(rec)
    path.write_bytes(b"".join(lines))
    with pytest.raises(StepLogError, match=f"line {n + 1}: us2 holds \\(4, 2\\) echoes"):
        replay_log(path)


def recommended_sonar_settings() -> dict:
    """The commented [slam] lines deploy/robot.example.toml recommends for the ultrasound."""
    example = Path(__file__).parents[1] / "deploy" / "robot.example.toml"
    keys = ("echo_placement_iterations", "odometry_calibration", "calibration_consider")
    lines = [line[2:].split("#")[0] for line in example.read_text().splitlines()
             if line.startswith("# ") and line[2:].split(" ")[0] in keys]
    settings = tomllib.loads("\n".join(lines))
    assert sorted(settings) == sorted(keys), lines
    return settings


def _run_resume_replay(tmp_path, slam: dict, url: str, steps: int) -> Daemon:
    """``steps`` daemon steps with ``[slam]`` = ``slam`` on the emulator at ``url``, a restart
    from the snapshot for ``steps`` more, and the step log replayed bit for bit across both
    sessions; returns the second daemon."""
    register_url_handler()
    port = serial.serial_for_url(url, baudrate=115200, timeout=0.2)
    make_daemon(make_config(tmp_path, loop={"max_steps": steps}, slam=slam), port).run()
    cfg = make_config(tmp_path, loop={"max_steps": 2 * steps}, slam=slam)
    second = make_daemon(cfg, port)
    second.run()
    assert second.resumed_from == steps and second.slam.step_count == 2 * steps
    result = replay_log(cfg.state.dir / "steps.log")
    assert result.sessions == 2 and result.mismatches == []
    assert result.digest == snapshot_digest(cfg)
    return second


def test_the_recommended_sonar_configuration_runs_resumes_and_replays(tmp_path):
    """The example config's best-measured sonar settings (echo placement, the odometry
    calibration as consider states) on the honest emulator: a run, a restart from its
    snapshot, and the step log replayed bit for bit across both sessions."""
    second = _run_resume_replay(tmp_path, recommended_sonar_settings(),
                                "k3emu://paper?robot=r3&clock=virtual&pace=0&seed=2", 80)
    ekf = second.slam.ekf
    assert ekf.n_calibration == 3 and ekf.considered is not None
    assert np.all(ekf.calibration == 0.0)  # considered: never estimated
    assert second.slam.landmarks.count >= 3


def test_slope_states_run_resume_and_replay(tmp_path):
    """The daemon with slope states (two states per landmark): the same run, restart and
    replay."""
    second = _run_resume_replay(tmp_path, {"slope_states": True},
                                "k3emu://paper?robot=r2&clock=virtual&pace=0&seed=3", 70)
    lm, ekf = second.slam.landmarks, second.slam.ekf
    assert lm.count >= 3 and ekf.dim == 3 + 2 * lm.count
    np.testing.assert_array_equal(lm.shape[:lm.count, -1], ekf.slope)


def test_resume_continues_the_map_and_the_schedule(tmp_path):
    port = open_port()
    first = make_daemon(make_config(tmp_path, loop={"max_steps": 60}), port)
    first.run()
    cfg = make_config(tmp_path, loop={"max_steps": 120})
    second = make_daemon(cfg, port)
    second.run()
    assert second.resumed_from == 60 and second.session == 2 and second.slam.step_count == 120
    # step k sends schedule row k - 1: rows 0..59, then after the resume rows 60..119
    units = units_for_firmware(FirmwareVersion(3, 0))  # the emulator's default firmware
    expected = []
    for v, omega in cfg.motion.schedule[:120]:
        half = 0.5 * omega * cfg.slam.wheelbase_m
        expected.append(b"D,l%d,l%d" % (units.speed_to_units(v - half),
                                        units.speed_to_units(v + half)))
    sent = [c for c in commands(port) if c.startswith(b"D") and c != STOP]
    assert sent == expected
    totals = second.counter_totals()
    assert totals["commands"] == len(commands(port))  # counters carry over the restart
    result = replay_log(cfg.state.dir / "steps.log")
    assert result.sessions == 2 and result.mismatches == []
    assert result.digest == snapshot_digest(cfg)


def _straight_at_the_wall(tmp_path, **safety) -> tuple[Daemon, serial.SerialBase, list]:
    (tmp_path / "straight.toml").write_text("schedule = [[0.05, 0.0, 60]]\n")
    cfg = make_config(tmp_path, robot="r1", motion={"schedule_file": "straight.toml"},
                      safety=safety)
    port = open_port("r1")  # r1 starts at (6.8, 0.7) facing the wall x = 8, 1.2 m away
    clearance: list[float] = []

    def watch(_timing):
        clearance.append(float(WORLD.distance_to_boundary(port.emulator.robot.pose[:2])[0]))
    return make_daemon(cfg, port, on_step=watch), port, clearance


def test_ir_override_stops_and_turns_before_the_wall(tmp_path):
    daemon, port, clearance = _straight_at_the_wall(tmp_path)
    daemon.run()
    assert daemon.counters.ir_overrides >= 1
    assert min(clearance) > BODY_RADIUS_M  # the body never touched the wall
    log = read_log(daemon.store.steplog_path)
    sources = {r["src"] for _, r in log.records if r["t"] == "step"}
    assert "ir-override" in sources


def test_without_the_override_the_same_run_hits_the_wall(tmp_path, monkeypatch):
    """Control for the test above: it can fail."""
    daemon, port, clearance = _straight_at_the_wall(tmp_path)
    monkeypatch.setattr(daemon.guard, "apply", lambda cmd, ir: cmd)
    daemon.run()
    assert min(clearance) < BODY_RADIUS_M


def test_explore_plan_wanders_without_touching_walls(tmp_path):
    cfg = make_config(tmp_path, motion={"plan": "explore"}, loop={"max_steps": 150})
    port = open_port("r3")
    clearance: list[float] = []
    xy: list[np.ndarray] = []

    def watch(_timing):
        xy.append(port.emulator.robot.pose[:2].copy())
        clearance.append(float(WORLD.distance_to_boundary(xy[-1])[0]))
    daemon = make_daemon(cfg, port, on_step=watch)
    daemon.run()
    assert daemon.slam.step_count == 150
    assert min(clearance) > BODY_RADIUS_M
    path_m = float(np.sum(np.hypot(*np.diff(np.array(xy), axis=0).T)))
    assert path_m > 4.0  # it kept moving (0.05 m/s x 150 s = 7.5 m at most)
    assert daemon.slam.landmarks.count >= 3
    assert map_error(daemon.slam, "r3") < 0.05


def test_link_loss_freezes_the_filter_and_stop_is_the_first_command_back(tmp_path, caplog):
    cfg = make_config(tmp_path, loop={"max_steps": 40, "lost_after_periods": 3})
    port = open_port(options="&hangup_s=6")
    frozen: list[int] = []

    def at_step(timing):
        if timing.step == 20:
            port.emulator.force_faults("hangup")
    daemon = make_daemon(cfg, port, on_step=at_step)
    with caplog.at_level(logging.WARNING, logger="firmware_bridge.daemon"):
        daemon.run()
    log = port.emulator.log
    hang = next(i for i, e in enumerate(log) if e.faults == ("hangup",))
    # once the device is back: who is it (the same robot?), then the stop before anything else
    assert [e.command for e in log[hang + 1:hang + 3]] == [b"B", STOP]
    assert log[-1].command == STOP
    c = daemon.counter_totals()
    assert c["lost_events"] == 1 and c["missed_periods"] >= 3 and c["reconnects"] >= 1
    assert c["connection_errors"] >= 1
    assert daemon.slam.step_count == 40
    records = [r for _, r in read_log(daemon.store.steplog_path).records]
    lost = next(i for i, r in enumerate(records) if r.get("event") == "lost")
    back = next(i for i, r in enumerate(records) if r.get("event") == "reconnected")
    frozen = [r for r in records[lost:back] if r["t"] == "step"]
    assert frozen == []  # no filter step while the robot was gone
    assert any("robot lost" in r.message for r in caplog.records)
    assert any("robot back" in r.message for r in caplog.records)
    assert replay_log(daemon.store.steplog_path).mismatches == []


def test_overruns_are_measured_and_logged(tmp_path, caplog):
    cfg = make_config(tmp_path, loop={"max_steps": 8})
    port = open_port(options="&processing_s=0.15")  # 8 commands x 0.15 s > T = 1 s
    daemon = make_daemon(cfg, port)
    with caplog.at_level(logging.WARNING, logger="firmware_bridge.daemon"):
        daemon.run()
    status = daemon.status()
    assert status["timing"]["overruns"] >= 6
    assert status["timing"]["work_ms"]["median"] > 1000.0
    assert sum("period overrun" in r.message for r in caplog.records) == 5  # then every 100th
    events = [r for _, r in read_log(daemon.store.steplog_path).records
              if r.get("event") == "overrun"]
    assert len(events) == status["timing"]["overruns"]
    step_ts = [e.time_s for e in port.emulator.log if e.command == b"R"]
    assert min(np.diff(step_ts)) > 1.0  # no burst of catch-up periods


def test_counter_reset_rebases_the_odometry(tmp_path):
    cfg = make_config(tmp_path, loop={"max_steps": 30})
    port = open_port()
    poses = {}

    def at_step(timing):
        poses[timing.step] = daemon.slam.ekf.pose.copy()
        if timing.step == 15:
            port.emulator.robot.set_encoder_counts(123_456_789, -987_654)
    daemon = make_daemon(cfg, port, on_step=at_step)
    daemon.run()
    assert daemon.counters.odometry_resets == 1
    assert np.hypot(*(poses[16][:2] - poses[15][:2])) < 0.1  # no jump of the estimate
    assert replay_log(daemon.store.steplog_path).mismatches == []


@pytest.mark.parametrize("where", ["plan", "filter"])
def test_an_exception_stops_the_wheels_first(tmp_path, where):
    cfg = make_config(tmp_path)
    port = open_port()
    daemon = make_daemon(cfg, port)
    target = daemon.plan if where == "plan" else daemon.slam
    name = "command" if where == "plan" else "step"
    original = getattr(target, name)

    def failing(*args):
        if daemon.slam.step_count >= 15:
            raise RuntimeError("boom")
        return original(*args)
    setattr(target, name, failing)
    with pytest.raises(RuntimeError, match="boom"):
        daemon.run()
    assert commands(port)[-1] == STOP
    _, meta = snapshot.decode((cfg.state.dir / "snapshot.bin").read_bytes())
    # after a failed filter step the state may be half updated: the snapshot of step 10
    # stays; after a failed plan the filter is consistent and is saved
    assert meta["step"] == (15 if where == "plan" else 10)


def test_a_refused_snapshot_stops_the_wheels_and_keeps_the_file(tmp_path):
    cfg = make_config(tmp_path, loop={"max_steps": 12})
    port = open_port()
    make_daemon(cfg, port).run()
    path = cfg.state.dir / "snapshot.bin"
    before = path.read_bytes()
    port.emulator.receive(b"D,l5000,l5000\n")  # something left the wheels running
    other = dataclasses.replace(cfg, slam=dataclasses.replace(cfg.slam, max_landmarks=64))
    from firmware_bridge.daemon.state import SnapshotRefused
    with pytest.raises(SnapshotRefused, match="another \\[slam\\] configuration"):
        make_daemon(other, port).run()
    assert path.read_bytes() == before
    assert commands(port)[-1] == STOP


def test_status_document(tmp_path):
    cfg = make_config(tmp_path, loop={"max_steps": 12})
    daemon = make_daemon(cfg, open_port())
    daemon.run()
    from firmware_bridge.daemon.status import format_status, read_status
    status = read_status(cfg.state.dir / "status.json")
    assert status["state"] == "stopped" and status["step"] == 12
    assert status["link"]["commands"] > 12 * 7 and status["snapshot"]["step"] == 12
    assert math.isfinite(status["pose"]["x_m"]) and status["landmarks"] >= 0
    nis = status["consistency"]
    assert nis["steps"] == 12 and nis["state"] in (
        "no-data", "consistent", "overconfident", "underconfident")
    assert 0 <= status["confirmed_landmarks"] <= status["landmarks"]
    text = format_status(status)
    assert "not running" in text and "step 12" in text and "serial" in text
    assert "NIS" in text and nis["state"] in text


def written_statuses(monkeypatch, daemon: Daemon) -> list[tuple[str, int]]:
    """(state, step) of every status.json the daemon writes (still written)."""
    from firmware_bridge.daemon import loop as loop_mod
    written: list[tuple[str, int]] = []
    real = loop_mod.write_status

    def recording(path, status):
        written.append((status["state"], status["step"]))
        real(path, status)

    monkeypatch.setattr(loop_mod, "write_status", recording)
    return written


@pytest.mark.parametrize("interval_s, running_steps", [
    (0.0, list(range(1, 13))),      # every period
    (3.0, [1, 4, 7, 10, 12]),       # a state change, every 3 s, the stop reason at 12
    (2.5, [1, 4, 7, 10, 12]),       # due at the first period 2.5 s after the last write
    (1e6, [1, 12]),
])
def test_status_is_written_on_state_changes_and_every_interval(tmp_path, monkeypatch,
                                                               interval_s, running_steps):
    cfg = make_config(tmp_path, loop={"max_steps": 12},
                      state={"status_interval_s": interval_s})
    daemon = make_daemon(cfg, open_port())
    written = written_statuses(monkeypatch, daemon)
    daemon.run()
    assert written[0] == ("waiting", 0)
    assert [k for state, k in written if state == "running"] == running_steps
    assert written[-1] == ("stopped", 12)  # the final state, whatever the interval
    from firmware_bridge.daemon.status import read_status
    assert read_status(cfg.state.dir / "status.json")["status_interval_s"] == interval_s


def test_a_status_is_stale_after_three_periods_or_twice_its_interval():
    from firmware_bridge.daemon.status import is_live, stale_after_s
    assert stale_after_s({"period_s": 1.0}) == 5.0  # files of before the interval
    assert stale_after_s({"period_s": 1.0, "status_interval_s": 3.0}) == 7.0
    assert stale_after_s({"period_s": 4.0, "status_interval_s": 1.0}) == 12.0
    doc = {"period_s": 1.0, "status_interval_s": 3.0, "state": "running",
           "pid": __import__("os").getpid(), "updated_unix": 100.0}
    assert is_live(doc, now_unix=106.9) and not is_live(doc, now_unix=107.1)


# ---------------------------------------------------------------------- the CLI on a log
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 40-step run in two sessions (resumed at step 20)."""
    tmp = tmp_path_factory.mktemp("recorded")
    port = open_port()
    make_daemon(make_config(tmp, loop={"max_steps": 20}), port).run()
    cfg = make_config(tmp, loop={"max_steps": 40})
    make_daemon(cfg, port).run()
    return cfg


def test_replay_command_writes_json_and_checks_snapshots(recorded, tmp_path, capsys):
    from firmware_bridge import cli
    out = tmp_path / "replay.json"
    assert cli.main(["replay", "log", str(recorded.state.dir / "steps.log"),
                     "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "40 steps (40 replayed over 2 session(s)" in text and "identical" in text
    result = json.loads(out.read_text())
    assert result["digest"] == snapshot_digest(recorded)
    assert len(result["poses"]) == 41 and result["mismatches"] == []
    assert len(result["map"]) == result["landmarks"]


def test_replay_reports_a_log_that_does_not_reproduce(recorded, tmp_path, capsys):
    """A step record changed (with a valid CRC) no longer reproduces the daemon's state."""
    from firmware_bridge import cli
    from firmware_bridge.daemon.steplog import decode_line, encode_record
    lines = (recorded.state.dir / "steps.log").read_bytes().split(b"\n")
    for i, line in enumerate(lines):
        if line and b'"t":"step","k":5,' in line:
            rec = decode_line(line)
            rec["us"] = [None if v is None else v + 0.01 for v in rec["us"]]
            lines[i] = encode_record(rec).rstrip(b"\n")
    tampered = tmp_path / "steps.log"
    tampered.write_bytes(b"\n".join(lines))
    assert cli.main(["replay", "log", str(tampered)]) == 1
    captured = capsys.readouterr()
    assert "MISMATCH" in captured.out and "differs from the daemon's" in captured.err


def test_replay_refuses_a_resume_it_cannot_follow(recorded, tmp_path, capsys):
    from firmware_bridge import cli
    lines = (recorded.state.dir / "steps.log").read_bytes().split(b"\n")
    kept = [line for line in lines if b'"t":"snapshot"' not in line]
    bad = tmp_path / "steps.log"
    bad.write_bytes(b"\n".join(kept))
    assert cli.main(["replay", "log", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "resumes from the snapshot of step 20" in err


def test_status_command(recorded, tmp_path, capsys):
    from firmware_bridge import cli
    assert cli.main(["status", "--state-dir", str(recorded.state.dir), "--json"]) == 1
    status = json.loads(capsys.readouterr().out)
    assert status["session"] == 2 and status["resumed_from_step"] == 20
    assert cli.main(["status", "--state-dir", str(tmp_path)]) == 2
    assert "no status file" in capsys.readouterr().err


def test_ranges_read_after_the_encoders_are_mapped_from_the_pose_of_their_time(
        tmp_path, monkeypatch):
    """Every command takes 80 ms here (a slow link, retries, a loaded CPU), so the five
    ranges are read 0.1-0.4 s after the encoders: the daemon carries each step's odometry
    on to the mean range time and takes it back at the next step.  Over six seeds that
    maps better than the pose of the encoder reading does, the step log replays it
    exactly, and no count is lost (the corrections sum to the last step's extrapolation)."""
    def run(seed: int, compensate: bool) -> tuple[float, Daemon]:
        if not compensate:
            monkeypatch.setattr(Daemon, "_to_range_time", lambda self, obs, dl, dr: (0.0, 0.0))
        cfg = make_config(tmp_path / f"{seed}-{compensate}")
        register_url_handler()
        port = serial.serial_for_url(
            f"k3emu://paper-ideal?robot=r3&clock=virtual&pace=0&seed={seed}&processing_s=0.08",
            baudrate=115200, timeout=0.2)
        daemon = make_daemon(cfg, port)
        assert daemon.run() == "plan finished"
        monkeypatch.undo()
        return map_error(daemon.slam, "r3"), daemon

    seeds = range(1, 7)
    plain = [run(seed, False)[0] for seed in seeds]
    compensated = []
    for seed in seeds:
        nu, daemon = run(seed, True)
        compensated.append(nu)
        steps = [r for _, r in read_log(daemon.store.steplog_path).records if r.get("t") == "step"]
        fixes = np.array([r.get("fix", (0.0, 0.0)) for r in steps])
        assert np.count_nonzero(fixes.any(axis=1)) > 150  # the robot moved on most steps
        assert np.allclose(fixes.sum(axis=0), daemon._lag_motion_m, atol=1e-12)
        result = replay_log(daemon.store.steplog_path)
        assert result.mismatches == [] and np.array_equal(result.slam.ekf.x, daemon.slam.ekf.x)
    assert np.mean(compensated) < np.mean(plain), (compensated, plain)


def test_the_loop_runs_with_what_start_up_made_frozen_out_of_the_collector(tmp_path):
    # a full collection scanning every object of the process took 20-30 ms CPU in one period
    cfg = make_config(tmp_path, loop={"max_steps": 3})
    frozen = []
    daemon = make_daemon(cfg, open_port(), on_step=lambda _: frozen.append(gc.get_freeze_count()))
    before = gc.get_freeze_count()
    daemon.run()
    assert len(frozen) == 3 and min(frozen) > before
    assert gc.get_freeze_count() == before  # given back at the end (tests run many daemons)
