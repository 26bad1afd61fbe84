"""The robot configuration file: the example parses; each mistake gives one line naming
the file, the key and the problem, and exit status 2."""

from __future__ import annotations

import math
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from firmware_bridge import cli
from firmware_bridge.daemon.config import DaemonConfigError, load_daemon_config
from slam_core import khepera3

REPO = Path(__file__).resolve().parents[1]
GOOD = """\
robot_id = "r1"
[serial]
url = "/dev/null-robot"
[state]
dir = "state"
"""


def _write(tmp_path, text: str) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text(textwrap.dedent(text))
    return path


def test_example_config_parses_with_systemd_state_directory():
    cfg = load_daemon_config(REPO / "deploy" / "robot.example.toml",
                             environ={"STATE_DIRECTORY": "/var/lib/polyslam/r1"})
    assert cfg.robot_id == "r1" and str(cfg.state.dir) == "/var/lib/polyslam/r1"
    assert cfg.sensors.ultrasound_mask == 0b11111
    assert cfg.slam.sensor_poses == khepera3.ULTRASOUND_POSES
    assert cfg.slam.metres_per_count == 3.068e-5


def test_defaults_and_relative_paths(tmp_path):
    cfg = load_daemon_config(_write(tmp_path, GOOD), environ={})
    assert cfg.state.dir == tmp_path / "state"
    assert cfg.loop.period_s == 1.0 and cfg.serial.timeout_s == 0.2 and cfg.motion.plan == "explore"
    assert cfg.safety.ir_stop_m < cfg.safety.ir_clear_m


def test_schedule_from_a_world_and_from_a_schedule_file(tmp_path):
    (tmp_path / "sched.toml").write_text("schedule = [[0.05, 0.0, 3], [0.05, 9.0, 2]]\n")
    cfg = load_daemon_config(_write(tmp_path, GOOD + textwrap.dedent("""\
        [motion]
        plan = "schedule"
        schedule_file = "sched.toml"
        """)), environ={})
    assert cfg.motion.schedule == ((0.05, 0.0),) * 3 + ((0.05, math.radians(9.0)),) * 2
    cfg = load_daemon_config(_write(tmp_path, GOOD + textwrap.dedent("""\
        [motion]
        plan = "schedule"
        schedule_file = "paper"
        schedule_robot = "r3"
        """)), environ={})
    assert len(cfg.motion.schedule) == 200 and "robot r3" in cfg.motion.schedule_source


@pytest.mark.parametrize("world", ["paper-ideal", "room.toml"])
def test_schedule_from_a_world_that_extends_another(tmp_path, world):
    """A world whose robots come from the world it extends (paper-ideal, or one of the
    user's) is a world, not a schedule file without a schedule."""
    (tmp_path / "room.toml").write_text('extends = "paper"\n[range_sensor]\nmodel = "ray"\n')
    cfg = load_daemon_config(_write(tmp_path, GOOD + textwrap.dedent(f"""\
        [motion]
        plan = "schedule"
        schedule_file = "{world}"
        schedule_robot = "r2"
        """)), environ={})
    paper = load_daemon_config(_write(tmp_path, GOOD + textwrap.dedent("""\
        [motion]
        plan = "schedule"
        schedule_file = "paper"
        schedule_robot = "r2"
        """)), environ={})
    assert cfg.motion.schedule == paper.motion.schedule and len(cfg.motion.schedule) == 200
    assert "robot r2" in cfg.motion.schedule_source


BAD = [
    ("", 'robot_id = "r1"\n[state]\ndir = "s"\n', "robot.toml: serial.url: missing"),
    ("robot_id = 7\n", None, "robot.toml: robot_id: expected a non-empty string, got 7"),
    ('robot_id = "r 1"\n', None, "robot.toml: robot_id: use letters, digits"),
    ("[serial]\nbaud = 9600\n", None, "robot.toml: serial.baud: unknown key \\(allowed: baudrate,"),
    ("[serial]\ntimeout_s = 0\n", None, "robot.toml: serial.timeout_s: must be > 0, got 0"),
    ('[serial]\nfirmware = "three"\n', None, "robot.toml: serial.firmware: firmware version"),
    ("[loop]\nperiod_s = -1.0\n", None, "robot.toml: loop.period_s: must be > 0, got -1.0"),
    ('[loop]\nperiod_s = "1s"\n', None, "robot.toml: loop.period_s: expected a finite number"),
    ("[loop]\nlost_after_periods = 0\n", None, "robot.toml: loop.lost_after_periods: must be >= 1"),
    ("[sensors]\nultrasound = [1, 6]\n", None, "robot.toml: sensors.ultrasound: expected distinct"),
    ("[sensors]\nultrasound_poses = [[0, 0, 0]]\n", None,
     "robot.toml: sensors.ultrasound_poses: expected 5 rows"),
    ('[motion]\nplan = "wander"\n', None, "robot.toml: motion.plan: expected one of schedule,"),
    ('[motion]\nplan = "schedule"\n', None, "robot.toml: motion.schedule_file: missing"),
    ('[motion]\nplan = "schedule"\nschedule_file = "nope.toml"\n', None,
     "robot.toml: motion.schedule_file: .*nope.toml: cannot read"),
    ('[motion]\nplan = "schedule"\nschedule_file = "paper"\nschedule_robot = "r9"\n', None,
     "robot.toml: motion.schedule_file: .*no robot 'r9'"),
    ('[slam]\ndegree = 5\neps_cluster = 12\n[team]\nteam = "t"\nkey_file = "k"\n', None,
     "robot.toml: slam.degree: the team exchange carries polynomials of degree <= 3"),
    ('[motion]\nschedule_file = "paper"\n', None,
     'robot.toml: motion.schedule_file: only used with plan = "schedule"'),
    ("[safety]\nir_stop_m = 0.6\n", None, "robot.toml: safety.ir_stop_m: must be <= 0.445"),
    ("[safety]\nir_stop_m = 0.05\nir_clear_m = 0.04\n", None,
     "robot.toml: safety.ir_clear_m: must be > 0.05"),
    ("[state]\nsnapshot_every = 0\n", None, "robot.toml: state.snapshot_every: must be >= 1"),
    ('[state]\non_bad_snapshot = "delete"\n', None,
     "robot.toml: state.on_bad_snapshot: expected one of refuse, move-aside"),
    ("[slam]\nmax_landmarks = 0\n", None, "robot.toml: slam.max_landmarks: expected a positive"),
    ("[slam]\nrho_min = 1\n", None, "robot.toml: slam.rho_min: unknown key"),
    ("[slam]\nsensor_poses = []\n", None,
     "robot.toml: slam.sensor_poses: set the mounting poses in \\[sensors\\]"),
    ("[colour]\n", None, "robot.toml: colour: unknown key"),
    ("serial = 3\n", None, "robot.toml: serial: expected a table"),
    ("[loop\n", None, "robot.toml: not valid TOML"),
]


def _merge(extra: str) -> str:
    """GOOD with ``extra`` merged in: keys of tables GOOD already has replace its ones."""
    if extra.startswith("robot_id"):
        return extra + GOOD.split("\n", 1)[1]
    if extra.startswith("[serial]"):
        return 'robot_id = "r1"\n' + extra + 'url = "/dev/x"\n[state]\ndir = "s"\n'
    if extra.startswith("[state]"):
        return 'robot_id = "r1"\n[serial]\nurl = "/dev/x"\n' + extra + 'dir = "s"\n'
    if extra.startswith("serial ="):
        return 'robot_id = "r1"\n' + extra
    return GOOD + extra


@pytest.mark.parametrize("extra, whole, message", BAD, ids=[m.split(": ")[1] for _, _, m in BAD])
def test_bad_config_one_line_exit_2(tmp_path, capsys, extra, whole, message):
    path = _write(tmp_path, whole if whole is not None else _merge(extra))
    assert cli.main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert err.startswith(f"polyslam: error: {path}: "), err  # names the file
    assert re.search(message, err), err


def test_state_dir_without_systemd(tmp_path):
    path = _write(tmp_path, 'robot_id = "r1"\n[serial]\nurl = "/dev/x"\n')
    cfg = load_daemon_config(path, environ={"HOME": str(tmp_path)})
    assert cfg.state.dir == tmp_path / ".local" / "state" / "polyslam" / "r1"
    assert "default outside systemd" in cfg.state.dir_origin
    cfg = load_daemon_config(path, environ={"HOME": "/h", "XDG_STATE_HOME": str(tmp_path)})
    assert cfg.state.dir == tmp_path / "polyslam" / "r1"
    with pytest.raises(DaemonConfigError, match="state.dir: missing \\(and none of"):
        load_daemon_config(path, environ={})


def test_missing_file_exit_2_from_a_real_process(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "firmware_bridge.cli", "run", "--config",
                           str(tmp_path / "absent.toml")], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (f"polyslam: error: {tmp_path / 'absent.toml'}: cannot read: "
                                   f"No such file or directory")
