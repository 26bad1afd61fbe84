"""The robot's configuration file (TOML) -> :class:`DaemonConfig`.

Every problem is one :class:`DaemonConfigError` (an
:class:`~slam_core.errors.InputFileError`: ``polyslam`` exits with code 2) naming the
file, the key and the problem, e.g.::

    robot.toml: loop.period_s: must be > 0, got 0
    robot.toml: serial.baud: unknown key (allowed: baudrate, firmware, retries, timeout_s, url)

Unknown keys are errors.  Relative paths are relative to the file's directory.  The keys,
their units and defaults are listed in deploy/robot.example.toml and docs/daemon.md.
"""

from __future__ import annotations

import dataclasses
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.units import FirmwareVersion
from slam_core import khepera3
from slam_core.config import SlamConfig, config_from_mapping
from slam_core.errors import ConfigError, InputFileError

if TYPE_CHECKING:  # the team link (and zenoh) load only for robots that have a [team] table
    from firmware_bridge.teamlink.config import TeamLinkConfig

PLANS = ("schedule", "explore", "idle")
AT_END = ("exit", "stop")
ON_BAD_SNAPSHOT = ("refuse", "move-aside")
IR_MAX_RANGE_M = khepera3.IR_CALIBRATION[-1][0]
"""Farthest distance the IR calibration table resolves (0.445 m)."""


class DaemonConfigError(InputFileError):
    """The robot configuration file is malformed: file, key, problem."""


@dataclass(frozen=True)
class SerialConfig:
    """How to reach the robot (:class:`drivers.khepera3.LinkSettings`)."""

    url: str
    """Device path or pyserial URL (``/dev/khepera3-r1``, ``k3emu://paper?robot=r1``)."""
    baudrate: int = 115_200
    timeout_s: float = 0.2
    """Longest wait for one reply (s)."""
    retries: int = 2
    """Retransmissions of a failed command (the driver's)."""
    firmware: FirmwareVersion | None = None
    """Known firmware: skips the ``B`` query; ``None`` asks the robot."""


@dataclass(frozen=True)
class LoopConfig:
    period_s: float = 1.0
    """Sampling period T (s)."""
    max_steps: int = 0
    """Stop (exit 0) once the map has this many steps; 0 = no limit."""
    lost_after_periods: int = 3
    """Consecutive periods without encoder readings after which the robot counts as lost."""
    reconnect_interval_s: float = 1.0
    """Time between reconnection attempts while the robot is lost (s)."""


@dataclass(frozen=True)
class SensorConfig:
    ultrasound: tuple[int, ...] = (1, 2, 3, 4, 5)
    """Ultrasound sensors read each period (1 left ... 3 front ... 5 right)."""
    ultrasound_poses: tuple[tuple[float, float, float], ...] = khepera3.ULTRASOUND_POSES
    """(x_m, y_m, heading_rad) of US1..US5 in the body frame (TOML: heading in degrees)."""
    ir_poses: tuple[tuple[float, float, float], ...] = khepera3.IR_POSES
    """(x_m, y_m, heading_rad) of IR0..IR8 (TOML: heading in degrees)."""

    @property
    def ultrasound_mask(self) -> int:
        """``C,0`` argument: bit i enables US(i+1)."""
        return sum(1 << (s - 1) for s in self.ultrasound)


@dataclass(frozen=True)
class MotionConfig:
    plan: str = "explore"
    """``schedule`` (control schedule file), ``explore`` (wall follow) or ``idle``."""
    schedule: tuple[tuple[float, float], ...] = ()
    """Per step (v_mps, omega_radps), expanded from the schedule file."""
    schedule_source: str = ""
    at_end: str = "exit"
    """After the schedule: ``exit`` (stop wheels, snapshot, exit 0) or ``stop`` (keep mapping)."""
    speed_mps: float = 0.05
    """Forward speed of the explore behaviour (m/s)."""
    turn_rate_radps: float = math.radians(30.0)
    wall_distance_m: float = 0.4
    """Distance kept to the wall on the right (m)."""
    front_clearance_m: float = 0.45
    """Turn left in place when the front ultrasound sees a wall closer than this (m)."""


    @property
    def max_speed_mps(self) -> float:
        """Fastest forward speed the plan asks for (m/s)."""
        if self.plan == "schedule":
            return max((abs(v) for v, _ in self.schedule), default=0.0)
        return self.speed_mps if self.plan == "explore" else 0.0


@dataclass(frozen=True)
class SafetyConfig:
    ir_stop_m: float = 0.08
    """IR distance (m) below which the plan is overridden: stop and turn away.  Must exceed
    the distance travelled in one period (0.05 m at 0.05 m/s and T = 1 s)."""
    ir_clear_m: float = 0.12
    """The override ends once every IR sensor facing the travel direction reads beyond this."""
    turn_rate_radps: float = math.radians(45.0)
    """Rotation in place while the override holds (rad/s)."""
    odometry_jump_m: float = 0.5
    """A wheel increment beyond this is a counter reset, not motion (m)."""


@dataclass(frozen=True)
class StateConfig:
    dir: Path = Path(".")
    """Snapshot, step log, status (systemd: ``$STATE_DIRECTORY``; elsewhere by default
    ``$XDG_STATE_HOME/polyslam/<robot>``, i.e. ``~/.local/state/polyslam/<robot>``)."""
    dir_origin: str = "[state] dir"
    """Where ``dir`` came from, for the log line at start."""
    snapshot_every: int = 10
    """Snapshot every N steps (and at shutdown)."""
    step_log: bool = True
    on_bad_snapshot: str = "refuse"
    """``refuse`` (exit 2, file left in place) or ``move-aside`` (renamed, fresh map)."""
    max_snapshot_failures: int = 3
    """Snapshots failing in a row (full disk, unwritable directory) after which the daemon
    stops the robot and exits; 0 = keep running."""
    status_interval_s: float = 3.0
    """status.json is rewritten when the daemon's state changes and otherwise at most this
    often (s; loop clock); 0 = every period.  Its readers allow for it (``is_live``)."""


@dataclass(frozen=True)
class DaemonConfig:
    robot_id: str
    serial: SerialConfig
    loop: LoopConfig = field(default_factory=LoopConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    state: StateConfig = field(default_factory=StateConfig)
    slam: SlamConfig = field(default_factory=SlamConfig)
    team: TeamLinkConfig | None = None
    """The [team] table: Zenoh team link (docs/team-link.md); None = this robot works alone."""
    source: str = "<memory>"


# ---------------------------------------------------------------------- reading
class _Reader:
    """Typed access to one table; every failure names ``source: table.key``."""

    def __init__(self, source: str, table: dict[str, Any], prefix: str) -> None:
        self.source, self.table, self.prefix = source, table, prefix

    def fail(self, key: str, problem: str) -> DaemonConfigError:
        return DaemonConfigError(f"{self.source}: {self.prefix}{key}: {problem}")

    def check_keys(self, allowed: set[str]) -> None:
        extra = sorted(set(self.table) - allowed)
        if extra:
            raise self.fail(extra[0], f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def number(self, key: str, default: float, *, lo: float | None = None,
               lo_open: bool = False, hi: float | None = None) -> float:
        if key not in self.table:
            return default
        val = self.table[key]
        if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
            raise self.fail(key, f"expected a finite number, got {val!r}")
        if lo is not None and (val <= lo if lo_open else val < lo):
            raise self.fail(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {val!r}")
        if hi is not None and val > hi:
            raise self.fail(key, f"must be <= {hi:g}, got {val!r}")
        return float(val)

    def integer(self, key: str, default: int, *, lo: int = 0) -> int:
        if key not in self.table:
            return default
        val = self.table[key]
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.fail(key, f"expected an integer, got {val!r}")
        if val < lo:
            raise self.fail(key, f"must be >= {lo}, got {val}")
        return val

    def string(self, key: str, default: str | None = None) -> str:
        if key not in self.table:
            if default is None:
                raise self.fail(key, "missing")
            return default
        val = self.table[key]
        if not isinstance(val, str) or not val:
            raise self.fail(key, f"expected a non-empty string, got {val!r}")
        return val

    def choice(self, key: str, default: str, options: tuple[str, ...]) -> str:
        val = self.string(key, default)
        if val not in options:
            raise self.fail(key, f"expected one of {', '.join(options)}, got {val!r}")
        return val

    def boolean(self, key: str, default: bool) -> bool:
        val = self.table.get(key, default)
        if not isinstance(val, bool):
            raise self.fail(key, f"expected true or false, got {val!r}")
        return val

    def poses(self, key: str, default: tuple[tuple[float, float, float], ...]
              ) -> tuple[tuple[float, float, float], ...]:
        if key not in self.table:
            return default
        val = self.table[key]
        if not (isinstance(val, list) and len(val) == len(default) and all(
                isinstance(r, list) and len(r) == 3 and all(
                    isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                    for v in r) for r in val)):
            raise self.fail(key, f"expected {len(default)} rows [x_m, y_m, heading_deg]")
        return tuple((float(r[0]), float(r[1]), math.radians(r[2])) for r in val)


def _table(doc: dict[str, Any], name: str, source: str) -> _Reader:
    table = doc.get(name, {})
    if not isinstance(table, dict):
        raise DaemonConfigError(f"{source}: {name}: expected a table [{name}]")
    return _Reader(source, table, f"{name}.")


def load_daemon_config(path: str | Path, environ: dict[str, str] | None = None) -> DaemonConfig:
    """Read and validate a robot configuration file.

    ``environ`` (default :data:`os.environ`) supplies ``STATE_DIRECTORY`` when
    ``[state] dir`` is not given (systemd sets it from ``StateDirectory=``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise DaemonConfigError(f"{path}: cannot read: {err.strerror or err}") from err
    except UnicodeDecodeError:
        raise DaemonConfigError(f"{path}: not a TOML text file (not UTF-8)") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise DaemonConfigError(f"{path}: not valid TOML: {err}") from err
    return config_from_document(doc, source=str(path), base_dir=path.parent,
                                environ=os.environ if environ is None else environ)


def config_from_document(doc: dict[str, Any], source: str = "<config>",
                         base_dir: Path = Path("."),
                         environ: dict[str, str] | None = None) -> DaemonConfig:
    """Validate a parsed TOML document (see :func:`load_daemon_config`)."""
    environ = {} if environ is None else environ
    top = _Reader(source, doc, "")
    top.check_keys({"robot_id", "serial", "loop", "sensors", "motion", "safety", "state", "slam",
                    "team"})
    robot_id = top.string("robot_id")
    if not all(c.isalnum() or c in "-_." for c in robot_id):
        raise top.fail("robot_id", f"use letters, digits, '-', '_' or '.', got {robot_id!r}")

    s = _table(doc, "serial", source)
    s.check_keys({"url", "baudrate", "timeout_s", "retries", "firmware"})
    firmware = None
    if "firmware" in s.table:
        try:
            firmware = FirmwareVersion.parse(s.string("firmware"))
        except ValueError as err:
            raise s.fail("firmware", str(err)) from None
    serial_cfg = SerialConfig(
        url=s.string("url"), baudrate=s.integer("baudrate", 115_200, lo=1),
        timeout_s=s.number("timeout_s", 0.2, lo=0.0, lo_open=True, hi=10.0),
        retries=s.integer("retries", 2, lo=0), firmware=firmware)

    lp = _table(doc, "loop", source)
    lp.check_keys({"period_s", "max_steps", "lost_after_periods", "reconnect_interval_s"})
    loop_cfg = LoopConfig(
        period_s=lp.number("period_s", 1.0, lo=0.0, lo_open=True, hi=60.0),
        max_steps=lp.integer("max_steps", 0),
        lost_after_periods=lp.integer("lost_after_periods", 3, lo=1),
        reconnect_interval_s=lp.number("reconnect_interval_s", 1.0, lo=0.0, lo_open=True))

    se = _table(doc, "sensors", source)
    se.check_keys({"ultrasound", "ultrasound_poses", "ir_poses"})
    us = se.table.get("ultrasound", [1, 2, 3, 4, 5])
    if not (isinstance(us, list) and us and all(
            isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 5 for v in us)
            and len(set(us)) == len(us)):
        raise se.fail("ultrasound", f"expected distinct sensor numbers 1..5, got {us!r}")
    sensors_cfg = SensorConfig(
        ultrasound=tuple(sorted(us)),
        ultrasound_poses=se.poses("ultrasound_poses", khepera3.ULTRASOUND_POSES),
        ir_poses=se.poses("ir_poses", khepera3.IR_POSES))

    motion_cfg = _motion(_table(doc, "motion", source), base_dir, robot_id)

    sa = _table(doc, "safety", source)
    sa.check_keys({"ir_stop_m", "ir_clear_m", "turn_rate_degps", "odometry_jump_m"})
    ir_stop = sa.number("ir_stop_m", 0.08, lo=0.0, lo_open=True, hi=IR_MAX_RANGE_M)
    ir_clear = sa.number("ir_clear_m", min(ir_stop * 1.5, IR_MAX_RANGE_M), lo=ir_stop,
                         lo_open=True, hi=IR_MAX_RANGE_M)
    safety_cfg = SafetyConfig(
        ir_stop_m=ir_stop, ir_clear_m=ir_clear,
        turn_rate_radps=math.radians(sa.number("turn_rate_degps", 45.0, lo=0.0, lo_open=True,
                                               hi=360.0)),
        odometry_jump_m=sa.number("odometry_jump_m", 0.5, lo=0.0, lo_open=True))

    st = _table(doc, "state", source)
    st.check_keys({"dir", "snapshot_every", "step_log", "on_bad_snapshot",
                   "max_snapshot_failures", "status_interval_s"})
    dir_origin = "[state] dir"
    if "dir" in st.table:
        state_dir = base_dir / st.string("dir")
    elif environ.get("STATE_DIRECTORY"):
        state_dir = Path(environ["STATE_DIRECTORY"].split(":")[0])
        dir_origin = "$STATE_DIRECTORY (systemd)"
    elif environ.get("XDG_STATE_HOME") or environ.get("HOME"):
        # outside systemd: the XDG base-directory place for state, per robot
        xdg = environ.get("XDG_STATE_HOME") or str(Path(environ["HOME"]) / ".local" / "state")
        state_dir = Path(xdg) / "polyslam" / robot_id
        dir_origin = "default outside systemd; set [state] dir to choose"
    else:
        raise st.fail("dir", "missing (and none of $STATE_DIRECTORY, $XDG_STATE_HOME, $HOME "
                             "is set)")
    state_cfg = StateConfig(dir=state_dir, dir_origin=dir_origin,
                            snapshot_every=st.integer("snapshot_every", 10, lo=1),
                            step_log=st.boolean("step_log", True),
                            on_bad_snapshot=st.choice("on_bad_snapshot", "refuse",
                                                      ON_BAD_SNAPSHOT),
                            max_snapshot_failures=st.integer("max_snapshot_failures", 3, lo=0),
                            status_interval_s=st.number("status_interval_s", 3.0, lo=0.0))

    slam_table = doc.get("slam", {})
    if not isinstance(slam_table, dict):
        raise DaemonConfigError(f"{source}: slam: expected a table [slam]")
    if "sensor_poses" in slam_table:
        raise DaemonConfigError(f"{source}: slam.sensor_poses: set the mounting poses in "
                                f"[sensors] ultrasound_poses")
    try:
        slam_cfg = config_from_mapping(slam_table, source=source)
        slam_cfg = dataclasses.replace(slam_cfg, sensor_poses=sensors_cfg.ultrasound_poses)
    except ConfigError as err:
        raise DaemonConfigError(str(err)) from None

    team_cfg = None
    if "team" in doc:
        from firmware_bridge.teamlink.config import config_from_mapping as team_from_mapping

        if not isinstance(doc["team"], dict):
            raise DaemonConfigError(f"{source}: team: expected a table [team]")
        team_cfg = team_from_mapping(doc["team"], source, base_dir, robot_id=robot_id)
        from slam_core.team.wire import check_degree

        try:
            check_degree(slam_cfg.degree, source)
        except ConfigError as err:
            raise DaemonConfigError(str(err)) from None

    return DaemonConfig(robot_id=robot_id, serial=serial_cfg, loop=loop_cfg, sensors=sensors_cfg,
                        motion=motion_cfg, safety=safety_cfg, state=state_cfg, slam=slam_cfg,
                        team=team_cfg, source=source)


def _motion(m: _Reader, base_dir: Path, robot_id: str) -> MotionConfig:
    m.check_keys({"plan", "schedule_file", "schedule_robot", "at_end", "speed_mps",
                  "turn_rate_degps", "wall_distance_m", "front_clearance_m"})
    plan = m.choice("plan", "explore", PLANS)
    schedule: tuple[tuple[float, float], ...] = ()
    source = ""
    if plan == "schedule":
        ref = m.string("schedule_file")
        schedule, source = _load_schedule(m, ref, base_dir, m.string("schedule_robot", robot_id))
    elif "schedule_file" in m.table or "schedule_robot" in m.table:
        raise m.fail("schedule_file", f"only used with plan = \"schedule\" (plan is {plan!r})")
    max_speed = khepera3.MAX_WHEEL_SPEED_MPS
    for v, w in schedule:
        if abs(v) + abs(w) * khepera3.WHEELBASE_M / 2 > max_speed:
            raise m.fail("schedule_file", f"{source}: a row needs a wheel faster than "
                                          f"{max_speed} m/s (v = {v}, omega = "
                                          f"{math.degrees(w):g} deg/s)")
    return MotionConfig(
        plan=plan, schedule=schedule, schedule_source=source,
        at_end=m.choice("at_end", "exit", AT_END),
        speed_mps=m.number("speed_mps", 0.05, lo=0.0, lo_open=True, hi=0.2),
        turn_rate_radps=math.radians(m.number("turn_rate_degps", 30.0, lo=0.0, lo_open=True,
                                              hi=360.0)),
        wall_distance_m=m.number("wall_distance_m", 0.4, lo=khepera3.US_MIN_RANGE_M, hi=2.0),
        front_clearance_m=m.number("front_clearance_m", 0.45, lo=khepera3.US_MIN_RANGE_M,
                                   hi=khepera3.US_MAX_RANGE_M))


def _load_schedule(m: _Reader, ref: str, base_dir: Path, robot: str
                   ) -> tuple[tuple[tuple[float, float], ...], str]:
    """A schedule file (``schedule = [[v_mps, omega_degps, steps], ...]``), a world file
    (the schedule of ``robot``) or a packaged world name (``paper``)."""
    from mock_hw.world import WorldError, load_world, resolve_world  # only for this plan

    packaged = resolve_world(ref)
    path = packaged if packaged.is_file() and not Path(ref).suffix else base_dir / ref
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as err:
        raise m.fail("schedule_file", f"{path}: cannot read: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise m.fail("schedule_file", f"{path}: not a TOML text file (not UTF-8)") from None
    except tomllib.TOMLDecodeError as err:
        raise m.fail("schedule_file", f"{path}: not valid TOML: {err}") from None
    if "robots" in doc or "extends" in doc:  # a world file (its robots may be its base's)
        try:
            spec = load_world(path).robot(robot)
        except WorldError as err:
            raise m.fail("schedule_file", str(err)) from None
        rows = tuple((float(v), float(w)) for v, w in spec.schedule)
        return rows, f"{path} (robot {robot})"
    sched = _Reader(str(path), doc, "")
    sched.check_keys({"schedule"})
    items = doc.get("schedule")
    if not isinstance(items, list) or not items:
        raise sched.fail("schedule", "expected a non-empty array of [v_mps, omega_degps, steps]")
    rows: list[tuple[float, float]] = []
    for j, row in enumerate(items):
        if not (isinstance(row, list) and len(row) == 3 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in row)):
            raise sched.fail(f"schedule[{j}]", "expected [v_mps, omega_degps, steps]")
        v, w, n = row
        if n != int(n) or n < 1:
            raise sched.fail(f"schedule[{j}]", f"step count must be a positive integer, got {n}")
        rows.extend([(float(v), math.radians(w))] * int(n))
    return tuple(rows), str(path)
