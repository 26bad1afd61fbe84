"""Every bad input through the real ``polyslam`` command line, in a subprocess: exit status 2,
one line on standard error naming the input and the problem, no traceback, no file left
behind.  Broken pipes end quietly.  (Issue 17; each row is a case a user ran into.)"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
CSAIL = DATA / "csail_excerpt.log.gz"
REPO = Path(__file__).resolve().parents[1]

GOOD_ROBOT = """robot_id = "r1"
[serial]
url = "k3emu://paper?robot=r1"
[state]
dir = "state"
"""

INPUTS = {
    "binary.dat": bytes(range(256)) * 4,
    "no_robots.toml": b'[[boundaries]]\ntype = "segment"\nstart = [0, 0]\nend = [1, 0]\n',
    "slma.toml": b"[slma]\nrho_min_m = 0.1\n",
    "stray_key.toml": b"alpha = 1\n[slam]\n",
    "robot_bad_table.toml": (GOOD_ROBOT + "[slma]\nx = 1\n").encode(),
    "robot_bad_key.toml": GOOD_ROBOT.replace("[state]", "[state]\ndirectory = 'x'").encode(),
    "a_file": b"x\n",
    "sensor_poses.toml": b"[slam]\nsensor_poses = [[0.0, 0.0, 0.0]]\n",
    "degree5.toml": b"[slam]\ndegree = 5\neps_cluster = 12\n",
    "robot.toml": GOOD_ROBOT.encode(),
    "bad.clock": b"polyslam-clock-2" + b"\xff" * 8 + bytes(24),  # the magic, then a NaN
    "clocks/r1.clock": b"x\n",  # mock-world --sim-clock clocks: r1's is not a clock
    "status.json": json.dumps({"format": "polyslam-status", "version": 1, "robot_id": "r1",
                               "pid": 1, "updated_unix": 0.0, "state": "stopped"}).encode(),
    "status_v2.json": json.dumps({"format": "polyslam-status", "version": 2}).encode(),
    "status_no_pid.json": json.dumps({"format": "polyslam-status", "version": 1,
                                      "robot_id": "r1", "updated_unix": 0.0,
                                      "state": "running"}).encode(),
    "empty.log": b"",
    "team.key": b"%064x\n" % 7,
    "bad.key": b"zz\n",
    "dir.rrd/keep": b"",
}

#: (case id, argv after `polyslam`, what the one line must contain)
CASES = [
    # files that are not what they claim
    ("world-binary", ["simulate", "--world", "binary.dat"], "binary.dat: not a TOML text file"),
    ("config-binary", ["simulate", "--config", "binary.dat"], "binary.dat: not a TOML text"),
    ("run-config-binary", ["run", "--config", "binary.dat"], "binary.dat: not a TOML text"),
    ("world-missing", ["simulate", "--world", "nowhere.toml"], "nowhere.toml: cannot read"),
    ("world-name-mistyped", ["simulate", "--world", "ofice"],
     "ofice: cannot read world file: No such file or directory (packaged worlds: curves, "
     "office, paper, paper-ideal, ring, transitive)"),
    ("world-no-robots", ["simulate", "--world", "no_robots.toml"], "no [[robots]]"),
    ("config-misspelled-table", ["simulate", "--config", "slma.toml"], "slma: unknown table"),
    ("config-stray-key", ["simulate", "--config", "stray_key.toml"], "alpha: unknown"),
    # the sensors are the simulated robot's or the replay's beams (it was an IndexError)
    ("config-sensor-poses", ["simulate", "--config", "sensor_poses.toml"],
     "sensor_poses.toml: slam.sensor_poses: not settable here: the simulated robots carry"),
    # the team's wire carries degree <= 3 (a ValueError at the first rendezvous before)
    ("config-degree-team", ["simulate", "--config", "degree5.toml"],
     "degree5.toml: slam.degree: the team exchange carries polynomials of degree <= 3"),
    ("carmen-config-sensor-poses", ["replay", "carmen", str(CSAIL), "--config",
                                    "sensor_poses.toml"],
     "slam.sensor_poses: not settable here: the replay's sensors are the laser beams"),
    ("run-config-missing", ["run", "--config", "nowhere.toml"], "nowhere.toml: cannot read"),
    ("run-config-unknown-table", ["run", "--config", "robot_bad_table.toml", "--check"],
     "slma"),
    ("run-config-unknown-key", ["run", "--config", "robot_bad_key.toml", "--check"],
     "state.directory: unknown key"),
    ("replay-carmen-missing", ["replay", "carmen", "nowhere.log"], "nowhere.log"),
    ("replay-carmen-binary", ["replay", "carmen", "binary.dat"], "binary.dat"),
    ("replay-carmen-config", ["replay", "carmen", str(CSAIL), "--config", "slma.toml"],
     "slma: unknown table"),
    ("replay-log-missing", ["replay", "log", "nowhere.log"], "nowhere.log"),
    ("replay-log-binary", ["replay", "log", "binary.dat"], "binary.dat"),
    ("status-missing", ["status", "--state-dir", "nowhere"], "no status file"),
    ("status-binary", ["status", "--file", "binary.dat"], "binary.dat"),
    ("mock-world-no-key", ["mock-world", "--key", "nowhere.key"], "nowhere.key"),
    # option values
    ("seed-negative", ["simulate", "--seed", "-1"], "--seed: must be an integer >= 0"),
    ("seed-text", ["simulate", "--seed", "one"], "--seed: expected an integer"),
    ("runs-zero", ["simulate", "--runs", "0"], "--runs: must be an integer >= 1"),
    ("workers-negative", ["simulate", "--workers", "-1"], "--workers: must be an integer >= 1"),
    ("workers-zero", ["simulate", "--workers", "0"], "--workers: must be an integer >= 1"),
    ("robot-unknown", ["simulate", "--robot", "r9"], "no robot 'r9'"),
    ("bench-steps-zero", ["bench", "--steps", "0"], "--steps: must be an integer >= 1"),
    ("bench-memory-steps-negative", ["bench", "--memory-steps", "-1"], "--memory-steps"),
    ("carmen-seed-negative", ["replay", "carmen", str(CSAIL), "--seed", "-1"],
     "--seed: must be an integer >= 0"),
    ("carmen-runs-zero", ["replay", "carmen", str(CSAIL), "--runs", "0"], "--runs"),
    ("carmen-beams-zero", ["replay", "carmen", str(CSAIL), "--beams", "0"], "--beams"),
    ("carmen-beams-and-angles", ["replay", "carmen", str(CSAIL), "--beams", "5", "--angles",
                                 "0"], "not allowed with"),
    ("carmen-angles-outside", ["replay", "carmen", str(CSAIL), "--angles", "0,120"],
     "outside"),
    ("carmen-steps-one", ["replay", "carmen", str(CSAIL), "--steps", "1"], "steps must be >= 2"),
    ("carmen-robots-too-many", ["replay", "carmen", str(CSAIL), "--robots", "500"],
     "cannot be cut"),
    ("carmen-odometry-negative", ["replay", "carmen", str(CSAIL), "--odometry-noise", "-0.1"],
     "SLIP must be >= 0"),
    ("carmen-max-range-nan", ["replay", "carmen", str(CSAIL), "--max-range", "nan"],
     "--max-range"),
    ("carmen-old-option", ["replay", "--carmen", str(CSAIL)], "invalid choice"),
    ("replay-no-form", ["replay"], "FORM"),
    ("status-watch-zero", ["status", "--file", "status.json", "--watch", "0"],
     "--watch: must be a finite number > 0"),
    ("run-max-steps-negative", ["run", "--config", "nowhere.toml", "--max-steps", "-1"],
     "--max-steps"),
    ("mock-world-seed-negative", ["mock-world", "--key", "nowhere.key", "--seed", "-1"],
     "--seed: must be an integer >= 0"),
    ("mock-serial-probability", ["mock-serial", "--robot", "r1", "--drop", "2"],
     "probability must be in [0, 1]"),
    ("mock-serial-unknown-robot", ["mock-serial", "--robot", "r9"], "no robot 'r9'"),
    ("unknown-command", ["frobnicate"], "invalid choice: 'frobnicate'"),
    ("unknown-option", ["simulate", "--frobnicate"], "unrecognized arguments"),
    # outputs that cannot be written (checked before any work starts)
    ("out-under-a-file", ["simulate", "--out", "a_file/plots"], "a_file is not a directory"),
    ("out-is-a-file", ["simulate", "--out", "a_file"], "not a directory"),
    ("json-is-a-directory", ["simulate", "--json", "."], "is a directory"),
    ("json-under-a-file", ["simulate", "--json", "a_file/s.json"], "a_file is not a directory"),
    ("carmen-out-under-a-file", ["replay", "carmen", str(CSAIL), "--out", "a_file/x"],
     "not a directory"),
    ("carmen-json-is-a-directory", ["replay", "carmen", str(CSAIL), "--json", "."],
     "is a directory"),
    ("bench-json-is-a-directory", ["bench", "--json", "."], "is a directory"),
    ("status-json-is-a-directory", ["status", "--file", "status.json", "--json", "."],
     "is a directory"),
    ("link-missing-directory", ["mock-serial", "--robot", "r1", "--link", "nowhere/k3"],
     "does not exist"),
    ("link-is-a-directory", ["mock-serial", "--robot", "r1", "--link", "."], "is a directory"),
    ("link-is-a-file", ["mock-serial", "--robot", "r1", "--link", "a_file"],
     "not a symbolic link"),
    ("rerun-not-rrd", ["simulate", "--rerun", "view.txt"], "--rerun: expected FILE.rrd"),
    ("rerun-is-a-directory", ["simulate", "--rerun", "dir.rrd"], "is a directory"),
    ("rerun-under-a-file", ["replay", "carmen", str(CSAIL), "--rerun", "a_file/x.rrd"],
     "a_file is not a directory"),
    ("run-rerun-not-rrd", ["run", "--config", "nowhere.toml", "--rerun", "x.txt"], "--rerun"),
    # options added after the first table
    ("bench-team-scale-zero", ["bench", "--team-scale", "0"], "--team-scale: must be"),
    ("bench-time-scale-zero", ["bench", "--time-scale", "0"], "--time-scale: must be"),
    ("stop-attempts-zero", ["stop", "--config", "nowhere.toml", "--attempts", "0"],
     "--attempts: must be an integer >= 1"),
    ("stop-config-missing", ["stop", "--config", "nowhere.toml"], "nowhere.toml: cannot read"),
    ("stop-config-binary", ["stop", "--config", "binary.dat"], "binary.dat: not a TOML text"),
    ("mock-world-detect-period-zero", ["mock-world", "--key", "team.key",
                                       "--detect-period-ms", "0"], "--detect-period-ms"),
    ("mock-world-listen-garbage", ["mock-world", "--key", "team.key", "--listen", "garbage"],
     "listen: must be a list of endpoints"),
    ("mock-world-key-not-hex", ["mock-world", "--key", "bad.key"], "must be hex digits"),
    ("mock-serial-firmware-text", ["mock-serial", "--robot", "r1", "--firmware", "abc"],
     "--firmware"),
    ("carmen-detection-range-negative", ["replay", "carmen", str(CSAIL), "--detection-range",
                                         "-1"], "--detection-range: must be"),
    ("carmen-angles-text", ["replay", "carmen", str(CSAIL), "--angles", "abc"],
     "expected degrees separated by commas"),
    ("carmen-wheelbase-zero", ["replay", "carmen", str(CSAIL), "--odometry-noise", "0.1,0"],
     "WHEELBASE_M must be > 0"),
    ("replay-log-empty", ["replay", "log", "empty.log"], "empty.log: empty"),
    ("status-not-json", ["status", "--file", "a_file"], "a_file: cannot read the status"),
    ("status-other-version", ["status", "--file", "status_v2.json"],
     "status_v2.json: status file version 2; this polyslam reads version 1"),
    ("status-without-pid", ["status", "--file", "status_no_pid.json"],
     "status_no_pid.json: not a polyslam status file: 'pid' missing"),
    ("mock-serial-sim-clock-a-file", ["mock-serial", "--robot", "r1", "--sim-clock", "a_file"],
     "--sim-clock: 'a_file' exists and is not a clock file"),
    ("mock-world-sim-clock-a-file", ["mock-world", "--key", "team.key", "--sim-clock",
                                     "a_file"], "--sim-clock: 'a_file' is not a directory"),
    ("mock-world-sim-clock-not-a-clock", ["mock-world", "--key", "team.key", "--sim-clock",
                                          "clocks"],
     "--sim-clock: 'clocks/r1.clock' exists and is not a clock file"),
    ("run-sim-clock-missing", ["run", "--config", "robot.toml", "--sim-clock", "no.clock"],
     "no.clock: cannot open the clock file"),
    ("run-sim-clock-a-file", ["run", "--config", "robot.toml", "--sim-clock", "a_file"],
     "a_file: not a polyslam clock file (size 2, expected 48)"),
    ("run-sim-clock-nan", ["run", "--config", "robot.toml", "--sim-clock", "bad.clock"],
     "bad.clock: the clock reads nan, not a finite time"),
]


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): (p.read_bytes() if p.is_file() else b"")
            for p in sorted(root.rglob("*"))}


def _polyslam(argv: list[str], cwd: Path, **kwargs) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "firmware_bridge.cli", *argv], cwd=cwd,
                          env=env, capture_output=True, text=True, timeout=120, **kwargs)


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict[str, tuple[subprocess.CompletedProcess, bool]]:
    """Every case run once, two at a time, each in its own copy of the inputs."""
    base = tmp_path_factory.mktemp("bad_inputs")

    def run_case(case: tuple[str, list[str], str]) -> tuple[subprocess.CompletedProcess, bool]:
        cwd = base / case[0]
        cwd.mkdir()
        for name, content in INPUTS.items():
            (cwd / name).parent.mkdir(exist_ok=True)
            (cwd / name).write_bytes(content)
            if name.endswith(".key"):
                (cwd / name).chmod(0o600)
        before = _tree(cwd)
        proc = _polyslam(case[1], cwd)
        return proc, _tree(cwd) == before

    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip((c[0] for c in CASES), pool.map(run_case, CASES), strict=True))


@pytest.mark.parametrize("case_id, argv, expected", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_exit_2(results, case_id, argv, expected):
    proc, untouched = results[case_id]
    err = proc.stderr
    assert "Traceback" not in err, err
    assert proc.returncode == 2, (proc.returncode, err)
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert err.startswith("polyslam: error: "), err
    assert expected in err, err
    assert proc.stdout == "", proc.stdout
    assert untouched, "the command left a file behind or changed one"


def test_the_table_covers_every_command():
    covered = {argv[0] for _, argv, _ in CASES}
    assert {"simulate", "replay", "bench", "mock-serial", "mock-world", "run", "stop",
            "status"} <= covered


def test_broken_pipe_ends_quietly(tmp_path):
    """`polyslam status --json | head -c0` and `polyslam --help | head -c0`: no traceback."""
    (tmp_path / "status.json").write_bytes(INPUTS["status.json"])
    for argv, codes in ((["status", "--file", "status.json", "--json", "-"], {141}),
                        (["--help"], {0, 141})):
        env = {**os.environ, "PYTHONPATH": str(REPO)}
        proc = subprocess.Popen([sys.executable, "-m", "firmware_bridge.cli", *argv],
                                cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE)
        proc.stdout.close()  # the reader is gone before the first byte is written
        err = proc.stderr.read().decode()
        code = proc.wait(timeout=60)
        assert err == "", err
        assert code in codes, (argv, code)


def test_json_dash_writes_json_to_stdout_and_the_table_to_stderr(tmp_path):
    (tmp_path / "status.json").write_bytes(INPUTS["status.json"])
    proc = _polyslam(["status", "--file", "status.json", "--json", "-"], tmp_path)
    assert json.loads(proc.stdout)["format"] == "polyslam-status"
    assert not (tmp_path / "-").exists()


def test_version_and_verbosity_after_the_command(tmp_path):
    proc = _polyslam(["--version"], tmp_path)
    assert proc.returncode == 0 and proc.stdout.startswith("polyslam ")
    for flags in (["-v"], ["-q"], ["-vv"]):
        proc = _polyslam(["status", "--file", "nowhere.json", *flags], tmp_path)
        assert proc.returncode == 2 and "no status file" in proc.stderr, (flags, proc.stderr)


def test_a_named_command_gets_its_own_parser_and_the_rest_the_whole_line():
    """`polyslam run ...` registers only `run` (a robot's start-up does not import the
    other commands); no command, help before it, or an unknown word: every command."""
    from firmware_bridge import cli

    assert cli.named_command(["-v", "run", "--config", "x.toml"]) == "run"
    assert cli.named_command(["mock-serial", "--robot", "r1"]) == "mock_serial"
    for argv in ([], ["-h", "run"], ["--version"], ["frobnicate"], ["-q", "--help"]):
        assert cli.named_command(argv) is None
    sub = next(a for a in cli.build_parser("run")._actions
               if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == ["run"]
    every = next(a for a in cli.build_parser()._actions
                 if isinstance(a, argparse._SubParsersAction))
    assert {"run", "simulate", "mock-serial", "status"} <= set(every.choices)
