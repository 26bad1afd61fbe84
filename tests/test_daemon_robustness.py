"""The daemon on a bad day (issue 11): every failed start sends a stop, `polyslam stop`
stops a robot whose daemon was killed, failing disks are visible and stop the robot
safely, checksum-valid snapshots with impossible content are refused with one line,
session numbers stay unique.  In-process against k3emu:// on a virtual clock."""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from daemon_fixtures import make_daemon
from test_daemon_loop import STOP, commands, make_config, open_port

from drivers.khepera3 import Khepera3
from firmware_bridge import cli
from firmware_bridge.daemon import link as link_mod
from firmware_bridge.daemon import state as state_mod
from firmware_bridge.daemon.state import SnapshotRefused, StateDirError, StateStore
from firmware_bridge.daemon.status import format_status, read_status
from firmware_bridge.daemon.steplog import read_log, replay_log
from slam_core import snapshot


def only_stops_sent(port) -> bool:
    """No motion and no sensor set-up: every D command is the stop, no C."""
    sent = commands(port)
    return (STOP in sent and all(c == STOP for c in sent if c.startswith(b"D"))
            and not any(c.startswith(b"C") for c in sent))


@pytest.fixture
def fresh_connections(monkeypatch):
    """`stop_robot` opens its own connection: point it at the test's emulated robot."""
    port = open_port()
    monkeypatch.setattr(link_mod, "Khepera3", lambda url, settings: Khepera3(port, settings))
    return port


def robot_file(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(f'robot_id = "r3"\n[serial]\nurl = "k3emu://unused"\ntimeout_s = 0.2\n'
                    f'[state]\ndir = "state"\n{extra}')
    return path


# --- every failed start sends a stop ---------------------------------------------------------


def test_an_unusable_state_directory_stops_the_wheels(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the state directory should be\n")
    cfg = dataclasses.replace(make_config(tmp_path),
                              state=dataclasses.replace(make_config(tmp_path).state,
                                                        dir=blocker))
    port = open_port()
    port.emulator.receive(b"D,l5000,l5000\n")  # a killed predecessor left the wheels running
    with pytest.raises(StateDirError, match="cannot use the state directory"):
        make_daemon(cfg, port).run()
    assert commands(port)[-1] == STOP


@pytest.mark.parametrize("damage", ["steps.log is a directory", "steps.log of another robot"])
def test_an_unusable_step_log_stops_the_wheels(tmp_path, damage):
    cfg = make_config(tmp_path)
    cfg.state.dir.mkdir(parents=True)
    log_path = cfg.state.dir / "steps.log"
    if damage == "steps.log is a directory":
        log_path.mkdir()
    else:
        other = make_config(tmp_path, robot="r1")
        make_daemon(dataclasses.replace(other, loop=dataclasses.replace(other.loop, max_steps=2)),
                    open_port("r1")).run()
    port = open_port()
    with pytest.raises((OSError, ValueError)):
        make_daemon(cfg, port).run()
    assert only_stops_sent(port)


def test_a_state_directory_in_use_does_not_stop_the_other_daemons_robot(tmp_path):
    cfg = make_config(tmp_path)
    holder = StateStore(cfg.state.dir, "r3", cfg.slam)
    holder.open()
    port = open_port()
    try:
        with pytest.raises(state_mod.StateDirBusy):
            make_daemon(cfg, port).run()
    finally:
        holder.close()
    assert commands(port) == []


def test_a_bad_team_key_stops_the_wheels_and_exits_2(tmp_path, fresh_connections, capsys):
    key = tmp_path / "team.key"
    key.write_text("00" * 32 + "\n")
    os.chmod(key, 0o644)  # world-readable: refused
    path = robot_file(tmp_path, '[team]\nteam = "t"\nkey_file = "team.key"\n'
                                'backend = "loopback"\nmulticast_scouting = false\n')
    fresh_connections.emulator.receive(b"D,l5000,l5000\n")
    assert cli.main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "world-readable" in err[0]
    assert commands(fresh_connections)[-1] == STOP
    # --check reads the key file as run does
    assert cli.main(["run", "--config", str(path), "--check"]) == 2
    assert "world-readable" in capsys.readouterr().err
    os.chmod(key, 0o600)
    assert cli.main(["run", "--config", str(path), "--check"]) == 0
    summary = capsys.readouterr().out  # ... and says what it found in [team]
    assert f"team 't' (loopback), key {key} OK; listen [], connect []" in summary
    assert cli.main(["run", "--config", str(robot_file(tmp_path)), "--check"]) == 0
    assert "no [team]: the robot works alone" in capsys.readouterr().out


def test_polyslam_stop_stops_the_robot_of_a_killed_daemon(tmp_path, fresh_connections, capsys):
    fresh_connections.emulator.receive(b"D,l5000,l5000\n")
    assert cli.main(["stop", "--config", str(robot_file(tmp_path))]) == 0
    assert commands(fresh_connections)[-1] == STOP
    assert "wheels stopped" in capsys.readouterr().err


def test_polyslam_stop_says_when_the_robot_did_not_take_it(tmp_path, capsys):
    path = tmp_path / "robot.toml"
    path.write_text(f'robot_id = "r3"\n[serial]\nurl = "{tmp_path / "no-such-tty"}"\n'
                    f'timeout_s = 0.05\nretries = 0\n[state]\ndir = "state"\n')
    assert cli.main(["stop", "--config", str(path), "--attempts", "2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did not go through" in err[0] and "no-such-tty" in err[0]


# --- snapshots validated semantically ------------------------------------------------------


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A daemon's snapshot after 12 steps (arrays and meta) and its configuration."""
    tmp = tmp_path_factory.mktemp("saved")
    cfg = make_config(tmp, loop={"max_steps": 12})
    make_daemon(cfg, open_port()).run()
    arrays, meta = snapshot.decode((cfg.state.dir / "snapshot.bin").read_bytes())
    return arrays, meta


def _arrays(**changes):
    def damage(arrays, meta):
        for key, fn in changes.items():
            arrays[key] = fn(arrays[key].copy())
    return damage


def _meta(**changes):
    def damage(arrays, meta):
        meta.update(changes)
    return damage


def _set(index, value):
    def fn(a):
        a[index] = value
        return a
    return fn


DAMAGE = {
    "ekf.x[0] = 1e300": (_arrays(**{"ekf.x": _set(0, 1e300)}), "ekf.x: value 1e+300"),
    "heading 10 rad": (_arrays(**{"ekf.x": _set(2, 10.0)}), "heading"),
    "c0 at 1e7 m": (_arrays(**{"ekf.x": _set(-1, 1e7)}), "ekf.x: value"),
    "P not symmetric": (_arrays(**{"ekf.P": _set((0, 1), 1e-3)}), "not symmetric"),
    "P correlation > 1": (_arrays(**{"ekf.P": lambda p: p + 0.5 * (np.ones_like(p)
                                                                    - np.eye(len(p)))}),
                          "correlation beyond 1"),
    "P variance 1e20": (_arrays(**{"ekf.P": _set((0, 0), 1e20)}), "ekf.P: entry"),
    "shape 1e12": (_arrays(**{"lm.shape": _set((0, 0), 1e12)}), "lm.shape"),
    "domain at 1e6 m": (_arrays(**{"lm.domain": _set((0, 1), 1e6)}), "lm.domain"),
    "step_count -1": (_arrays(step_count=lambda a: np.array(-1, np.int64)), "step_count"),
    "landmark from the future": (_arrays(**{"lm.created_step": _set(0, 10**6)}),
                                 "lm.created_step"),
    "cluster point at 1e9 m": (_arrays(**{"cl.points": _set((0, 0, 0), 1e9)}), "cl.points"),
    'counts ["x", "y"]': (_meta(counts=["x", "y"]), "meta.counts"),
    'session "abc"': (_meta(session="abc"), "meta.session"),
    "session -1": (_meta(session=-1), "meta.session"),
    "step 3.5": (_meta(step=3.5), "meta.step"),
    "step not the state's": (_meta(step=999), "meta step 999"),
    "counters not a dict": (_meta(counters=[1, 2]), "meta.counters"),
    "negative counter": (_meta(counters={"commands": -5}), "meta.counters"),
    "mpc 0": (_meta(mpc=0.0), "meta.mpc"),
    "written_unix text": (_meta(written_unix="yesterday"), "meta.written_unix"),
}


def write_damaged(cfg, arrays, meta, damage) -> None:
    arrays = {k: v.copy() for k, v in arrays.items()}
    meta = json.loads(json.dumps(meta))
    damage(arrays, meta)
    meta["digest"] = snapshot.state_digest(arrays)  # checksum-valid, digest-valid
    cfg.state.dir.mkdir(parents=True, exist_ok=True)
    (cfg.state.dir / "snapshot.bin").write_bytes(snapshot.encode(arrays, meta))


@pytest.mark.parametrize("name", sorted(DAMAGE))
def test_checksum_valid_snapshots_with_impossible_content_are_refused(tmp_path, saved, name):
    damage, message = DAMAGE[name]
    cfg = make_config(tmp_path)
    write_damaged(cfg, *saved, damage)
    port = open_port()
    with pytest.raises(SnapshotRefused) as info:
        make_daemon(cfg, port).run()
    assert message in str(info.value) and "\n" not in str(info.value)
    assert only_stops_sent(port)  # validated before anything else was sent
    assert (cfg.state.dir / "snapshot.bin").exists()  # never deleted


def test_refusal_is_one_line_and_exit_2_from_the_command_line(tmp_path, saved, capsys,
                                                              fresh_connections):
    path = robot_file(tmp_path)
    cfg = make_config(tmp_path)
    cfg = dataclasses.replace(cfg, state=dataclasses.replace(cfg.state,
                                                             dir=tmp_path / "state"))
    write_damaged(cfg, *saved, DAMAGE['session "abc"'][0])
    assert cli.main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "meta.session" in err[0], err
    assert only_stops_sent(fresh_connections)


@pytest.mark.parametrize("kind", ["fifo", "directory", "oversized"])
def test_a_snapshot_that_is_not_a_bounded_regular_file_is_refused_without_blocking(tmp_path,
                                                                                  kind):
    cfg = make_config(tmp_path)
    cfg.state.dir.mkdir(parents=True)
    path = cfg.state.dir / "snapshot.bin"
    if kind == "fifo":
        os.mkfifo(path)
    elif kind == "directory":
        path.mkdir()
    else:
        with open(path, "wb") as fh:  # sparse: no disk space used
            fh.truncate(snapshot.max_snapshot_bytes(cfg.slam) + 1)
    outcome: list[BaseException | None] = []

    def start() -> None:
        store = StateStore(cfg.state.dir, "r3", cfg.slam)
        store.open()
        try:
            store.load()
            outcome.append(None)
        except BaseException as err:
            outcome.append(err)
        finally:
            store.close()

    worker = threading.Thread(target=start, daemon=True)
    worker.start()
    worker.join(timeout=20.0)
    assert not worker.is_alive(), "loading the snapshot blocked"
    assert isinstance(outcome[0], SnapshotRefused)
    expected = "bytes, more than" if kind == "oversized" else "not a regular file"
    assert expected in str(outcome[0])


# --- failing disks ---------------------------------------------------------------------------


def no_space(*_args, **_kwargs):
    raise OSError(errno.ENOSPC, "No space left on device")


def test_failing_snapshots_show_in_status_then_stop_the_robot(tmp_path, monkeypatch):
    cfg = make_config(tmp_path, state={"snapshot_every": 5, "max_snapshot_failures": 3,
                                       "status_interval_s": 0.0})
    port = open_port()
    daemon = make_daemon(cfg, port)
    seen: list[dict] = []
    real_write = daemon.store.write

    def failing_after_10(data):
        if daemon.slam.step_count > 10:
            no_space()
        real_write(data)

    monkeypatch.setattr(daemon.store, "write", failing_after_10)
    monkeypatch.setattr(daemon, "on_step", lambda timing: seen.append(
        read_status(daemon.store.status_path)))
    reason = daemon.run()
    assert reason.startswith("3 snapshots in a row failed (No space left on device)")
    assert daemon.slam.step_count == 25  # failures at 15, 20, 25
    assert commands(port)[-1] == STOP
    final = read_status(daemon.store.status_path)
    assert final["snapshot"]["step"] == 10 and final["snapshot"]["failures"] == 4  # + shutdown
    assert "No space left on device" in final["snapshot"]["last_error"]
    assert "SNAPSHOT FAILING" in format_status(final)
    # status.json kept updating every period while the snapshots failed
    assert [s["step"] for s in seen[-10:]] == list(range(16, 26))


def test_a_failed_write_leaves_no_temp_file(tmp_path, monkeypatch):
    monkeypatch.setattr(state_mod.os, "fsync", no_space)
    with pytest.raises(OSError):
        state_mod.write_atomic(tmp_path / "snapshot.bin", b"x" * 1000)
    assert list(tmp_path.iterdir()) == []


def test_an_unwritable_status_is_said_once_and_a_stale_one_is_called_stale(tmp_path,
                                                                           monkeypatch, caplog):
    from firmware_bridge.daemon import loop as loop_mod
    cfg = make_config(tmp_path, loop={"max_steps": 20})
    daemon = make_daemon(cfg, open_port())
    monkeypatch.setattr(loop_mod, "write_status", no_space)
    with caplog.at_level(logging.ERROR, logger="firmware_bridge.daemon"):
        daemon.run()
    said = [r for r in caplog.records if "status.json not updated" in r.getMessage()]
    assert len(said) == 1
    stale = {**daemon.status(), "state": "running", "updated_unix": time.time() - 120.0}
    assert "STALE: pid" in format_status(stale)


def test_replay_starts_from_an_old_snapshot_after_many_failed_ones(tmp_path, monkeypatch):
    cfg = make_config(tmp_path, loop={"max_steps": 40},
                      state={"snapshot_every": 1, "max_snapshot_failures": 0})
    port = open_port()
    first = make_daemon(cfg, port)
    real_write = first.store.write

    def failing_after_4(data):
        if first.slam.step_count > 4:
            no_space()
        real_write(data)

    monkeypatch.setattr(first.store, "write", failing_after_4)
    first.run()
    monkeypatch.undo()
    second = make_daemon(dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop,
                                                                           max_steps=50)),
                         port)
    second.run()
    assert second.resumed_from == 4  # 36 snapshot records of failed writes in between
    result = replay_log(cfg.state.dir / "steps.log")
    assert result.sessions == 2 and result.mismatches == []
    assert result.slam.step_count == 50


def test_session_numbers_stay_unique_after_a_kill_before_the_first_snapshot(tmp_path):
    cfg = make_config(tmp_path, loop={"max_steps": 3})
    port = open_port()
    killed = make_daemon(cfg, port)
    killed._open()  # started, then killed before any snapshot existed
    killed._close_files()
    survivor = make_daemon(cfg, port)
    survivor.run()
    sessions = [rec["session"] for _, rec in read_log(cfg.state.dir / "steps.log").records
                if rec["t"] == "session"]
    assert sessions == [1, 2] and survivor.session == 2
    third = make_daemon(dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop,
                                                                          max_steps=5)), port)
    third.run()
    assert third.session == 3 and third.resumed_from == 3


# --- reconnection: the same robot, and resets below odometry_jump_m -------------------------


def test_a_reconnection_to_another_robot_sends_it_nothing_but_the_version_query(tmp_path):
    from drivers.khepera3 import LinkSettings
    from firmware_bridge.daemon.link import RobotLink
    from firmware_bridge.daemon.loop import Daemon
    from firmware_bridge.daemon.notify import SystemdNotifier

    cfg = make_config(tmp_path, loop={"max_steps": 30, "reconnect_interval_s": 1.0})
    ours = open_port()
    other = open_port("r1", "&firmware=2.0")  # another robot now has the device name
    settings = LinkSettings(timeout_s=cfg.serial.timeout_s, retries=cfg.serial.retries)
    opened: list[str] = []

    def open_driver() -> Khepera3:
        port = other if 1 <= len(opened) <= 3 else ours  # three reconnections find r1
        opened.append("other" if port is other else "ours")
        return Khepera3(port, settings)

    link = RobotLink(cfg.serial, cfg.sensors, clock=ours.clock.monotonic,
                     open_driver=open_driver)

    def at_step(timing):
        if timing.step == 10:
            daemon.link.close()  # the connection is gone: the next period reconnects
    daemon = Daemon(cfg, clock=ours.clock, link=link, notifier=SystemdNotifier({}),
                    on_step=at_step)
    daemon.run()
    assert opened[:5] == ["ours", "other", "other", "other", "ours"]
    assert commands(other) == [b"B"] * 3  # asked who it is, then left alone
    assert daemon.counter_totals()["identity_mismatches"] == 3
    assert daemon.slam.step_count == 30 and commands(ours)[-1] == STOP


def test_a_counter_reset_below_the_jump_threshold_after_an_outage_is_not_motion(tmp_path):
    cfg = make_config(tmp_path, loop={"max_steps": 20, "lost_after_periods": 2})
    assert cfg.safety.odometry_jump_m == 0.5
    port = open_port(options="&hangup_s=4")
    poses = {}

    def at_step(timing):
        poses[timing.step] = daemon.slam.ekf.pose.copy()
        if timing.step == 8:  # ~0.3 m travelled: a reset back to 0 is below 0.5 m
            port.emulator.force_faults("hangup")
            port.emulator.robot.set_wheel_speeds(0.0, 0.0)  # power-cycled: stopped, zeroed
            port.emulator.robot.set_encoder_counts(0, 0)
    daemon = make_daemon(cfg, port, on_step=at_step)
    daemon.run()
    assert daemon.counter_totals()["lost_events"] == 1
    assert daemon.counters.odometry_resets == 1
    assert np.hypot(*(poses[9][:2] - poses[8][:2])) < 0.02  # no 0.3 m jump backwards
    assert replay_log(daemon.store.steplog_path).mismatches == []


def test_a_status_without_a_real_pid_is_not_alive():
    """kill(0) and kill(-1) ask about process groups (kill(-1, 0) succeeds whenever any
    process may be signalled): neither is a daemon's pid."""
    from firmware_bridge.daemon.status import pid_alive

    assert pid_alive(os.getpid())
    assert not pid_alive(0) and not pid_alive(-1)
