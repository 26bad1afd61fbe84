"""What the onboard daemon imports (issue 16): ``polyslam run`` loads only what it runs.

Each case runs the real command in a child process and records ``sys.modules`` at exit:
``polyslam run --check`` and a daemon start (three steps against the emulated robot on a
pseudo-terminal, with and without ``[team]``).  The third-party top-level modules must be
exactly the expected ones, so a new heavy import (scipy, matplotlib, tqdm, ...) fails here
instead of creeping into the robot's memory and start-up time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from teamlink_fixtures import free_port, write_key

from firmware_bridge.stack_bench import MockSerialProcess

pytestmark = pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")

#: runs ``polyslam ARGS...`` and writes the names in sys.modules at exit to FILE
PROBE = """
import atexit, json, sys
out, args = sys.argv[1], sys.argv[2:]
atexit.register(lambda: open(out, "w").write(json.dumps(sorted(sys.modules))))
from firmware_bridge import cli
sys.exit(cli.main(args))
"""

OURS = {"firmware_bridge", "slam_core", "drivers"}
#: never in the daemon: simulation, emulator, replay, benchmarks, plots
FORBIDDEN_PREFIXES = ("mock_hw", "firmware_bridge.simulation", "firmware_bridge.team_simulation",
                      "firmware_bridge.carmen_replay", "firmware_bridge.plots",
                      "firmware_bridge.core_bench", "firmware_bridge.serial_bench",
                      "firmware_bridge.stack_bench", "firmware_bridge.teamlink.bench")
TEAM_PREFIXES = ("firmware_bridge.teamlink", "slam_core.team")
#: not before the first step of the default configuration: the other commands (the command
#: line registers only the one it runs), the statistical association, scan alignment
NOT_BY_DEFAULT = ("slam_core.iterated", "slam_core.scan_align", *(
    f"firmware_bridge.commands.{name}" for name in
    ("simulate", "replay", "bench", "mock_serial", "mock_world", "status", "stop")))


def imported_by(tmp_path: Path, *args: str) -> list[str]:
    out = tmp_path / f"modules-{len(list(tmp_path.glob('modules-*')))}.json"
    proc = subprocess.run([sys.executable, "-c", PROBE, str(out), *args], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(out.read_text())


def third_party(modules: list[str]) -> set[str]:
    """Top-level names that are neither the standard library, ours, nor the packaging
    machinery's import hooks (``_distutils_hack``, the editable-install finder)."""
    tops = {m.partition(".")[0] for m in modules}
    return {t for t in tops - OURS - set(sys.stdlib_module_names) - {"__main__"}
            if not t.startswith("_") and t != "cython_runtime"}  # Cython's own module


def assert_lean(modules: list[str], team: bool) -> None:
    expected = {"numpy", "serial"} | ({"zenoh"} if team else set())
    assert third_party(modules) == expected
    ours = [m for m in modules if m.partition(".")[0] in OURS | {"mock_hw"}]
    assert not [m for m in ours if m.startswith(FORBIDDEN_PREFIXES)]
    assert not [m for m in ours if m.startswith(NOT_BY_DEFAULT)]
    if not team:
        assert not [m for m in ours if m.startswith(TEAM_PREFIXES)]


def robot_toml(tmp_path: Path, url: str, team: str = "") -> Path:
    path = tmp_path / "r3.toml"
    path.write_text(
        f'robot_id = "r3"\n[serial]\nurl = "{url}"\ntimeout_s = 0.05\n'
        f'[loop]\nperiod_s = 0.05\nreconnect_interval_s = 0.05\n'
        f'[motion]\nplan = "idle"\n[state]\ndir = "state"\n'
        f'[slam]\nmetres_per_count = 3.068e-5\n{team}')
    return path


def test_run_check_imports_only_the_daemon(tmp_path):
    config = robot_toml(tmp_path, "/dev/khepera3-r3")
    assert_lean(imported_by(tmp_path, "run", "--check", "--config", str(config)), team=False)


def test_a_daemon_start_imports_only_the_daemon(tmp_path):
    with MockSerialProcess(["--robot", "r3", "--no-pace", "--time-scale", "20"],
                           link=tmp_path / "k3"):
        config = robot_toml(tmp_path, str(tmp_path / "k3"))
        modules = imported_by(tmp_path, "run", "--config", str(config), "--max-steps", "3")
    assert_lean(modules, team=False)
    assert "slam_core.slam" in modules and "firmware_bridge.daemon.loop" in modules


def test_the_team_link_is_imported_only_with_a_team_table(tmp_path):
    write_key(tmp_path / "team.key")
    team = (f'[team]\nteam = "footprint"\nkey_file = "team.key"\n'
            f'listen = ["tcp/127.0.0.1:{free_port()}"]\nmulticast_scouting = false\n')
    with MockSerialProcess(["--robot", "r3", "--no-pace", "--time-scale", "20"],
                           link=tmp_path / "k3"):
        config = robot_toml(tmp_path, str(tmp_path / "k3"), team)
        modules = imported_by(tmp_path, "run", "--config", str(config), "--max-steps", "3")
    assert_lean(modules, team=True)
    assert "firmware_bridge.teamlink.daemon_hook" in modules
