"""The step log: raw sensor data and commands, append-only; and its deterministic replay.

Format (version 1): UTF-8 text, one record per line::

    <crc32 of the JSON, 8 hex digits> <compact JSON object>\\n

The first line is the header ``{"t": "header", "format": "polyslam-steplog", "version": 1,
"robot_id": ...}``.  Then, per daemon start, a ``session`` record (filter configuration,
and the snapshot step it resumed from, if any), followed by:

``baseline``  ``counts``, ``mpc``: encoder counts the next increment is measured from and
              metres per count (start, resume, counter reset);
``step``      ``k`` (map step), ``enc`` (encoder counts), ``us`` (US1..US5 first echo in m,
              ``null`` = none), ``ir`` (IR0..IR8 in m, ``null`` = nothing in range; or
              ``null`` when the read failed), ``cmd`` (wheel speeds sent, m/s), ``src``
              (who chose them), ``ts`` (Unix time), ``io_ms``, ``late_ms``; with ``[slam]
              later_echoes`` also ``us2`` (per sensor its 2nd and 3rd echo in m, ``null`` =
              none);
``snapshot``  ``k``, ``digest``: a snapshot of the state after step ``k`` is being written
              (logged and synced *before* the file is renamed into place);
``event``     link lost / reconnected, IR override ... (informational);
``end``       clean shutdown.

Floats are written with Python's shortest round-trip repr, so the replay sees the very
numbers the daemon saw.  A record torn by ``kill -9`` (a last line without its newline, or
a line with a bad CRC right before the next ``session``) is skipped and counted; the next
daemon start first terminates the torn line.  Any other bad line is an error.

:func:`replay_log` re-runs the filter over the log and checks every ``snapshot`` record's
digest; at a resumed ``session`` it restores its own state of that step, exactly as the
daemon restored its snapshot, so a log spanning crashes replays bit-identically.
"""

from __future__ import annotations

import json
import math
import os
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge.daemon.odometry import wheel_increments
from slam_core import snapshot
from slam_core.errors import InputFileError
from slam_core.slam import PolySlam

FORMAT = "polyslam-steplog"
VERSION = 1


class StepLogError(InputFileError):
    """A step log that cannot be read or replayed: file, line, problem."""


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
"""What ``json.dumps(..., separators=(",", ":"), allow_nan=False)`` builds on every call."""


def encode_record(record: dict[str, Any]) -> bytes:
    data = _ENCODER.encode(record).encode()
    return b"%08x %s\n" % (zlib.crc32(data), data)


def decode_line(line: bytes) -> dict[str, Any]:
    """One line (without its newline) -> record; raises ValueError saying why not."""
    if len(line) < 10 or line[8:9] != b" ":
        raise ValueError("no CRC prefix")
    data = line[9:]
    try:
        crc = int(line[:8], 16)
    except ValueError:
        raise ValueError("no CRC prefix") from None
    if zlib.crc32(data) != crc:
        raise ValueError("CRC mismatch")
    record = json.loads(data)
    if not isinstance(record, dict) or not isinstance(record.get("t"), str):
        raise ValueError("not a record object")
    return record


def finite_or_none(values: Any) -> list[float | None]:
    """Floats for JSON: ``nan``/``inf`` become ``null``."""
    return [float(v) if math.isfinite(v) else None for v in values]


def _nan_for_none(values: Any) -> list[float]:
    """The inverse of :func:`finite_or_none` (``null`` becomes ``nan``)."""
    return [math.nan if v is None else float(v) for v in values]


# ---------------------------------------------------------------------- writing
class StepLogWriter:
    """Appends records to one step log.  Each record is one ``write(2)`` on an
    ``O_APPEND`` descriptor; :meth:`sync` makes everything written so far durable."""

    def __init__(self, path: Path, robot_id: str) -> None:
        self.path, self.robot_id = Path(path), robot_id
        self._fd: int | None = None
        self.repaired = False
        """The file ended in a torn record, which was terminated on open."""

    def open(self) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o640)
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                os.write(fd, encode_record({"t": "header", "format": FORMAT, "version": VERSION,
                                            "robot_id": self.robot_id}))
            else:
                first = os.pread(fd, 4096, 0).split(b"\n", 1)[0]
                try:
                    header = decode_line(first)
                except ValueError as err:
                    raise StepLogError(f"{self.path}: line 1: not a step log header ({err})") \
                        from None
                _check_header(header, self.path)
                if header.get("robot_id") != self.robot_id:
                    raise StepLogError(f"{self.path}: step log of robot "
                                       f"{header.get('robot_id')!r}, this is {self.robot_id!r}")
                if os.pread(fd, 1, size - 1) != b"\n":
                    os.write(fd, b"\n")  # terminate a record torn by a kill
                    self.repaired = True
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def write(self, record: dict[str, Any]) -> None:
        if self._fd is None:
            raise ValueError("step log is not open")
        os.write(self._fd, encode_record(record))

    def sync(self) -> None:
        if self._fd is not None:
            os.fsync(self._fd)

    def close(self) -> None:
        if self._fd is not None:
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = None


def _check_header(header: dict[str, Any], path: Path) -> None:
    if header.get("t") != "header" or header.get("format") != FORMAT:
        raise StepLogError(f"{path}: line 1: not a polyslam step log header")
    if header.get("version") != VERSION:
        raise StepLogError(f"{path}: step log format version {header.get('version')!r}, "
                           f"this polyslam reads version {VERSION}")


# ---------------------------------------------------------------------- reading
@dataclass
class LogContents:
    header: dict[str, Any]
    records: list[tuple[int, dict[str, Any]]]
    """(line number, record) after the header."""
    torn: list[int] = field(default_factory=list)
    """Line numbers of torn records that were skipped."""


def read_log(path: str | Path) -> LogContents:
    """All records of a step log; raises :class:`StepLogError` (see the module docstring)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise StepLogError(f"{path}: cannot read: {err.strerror or err}") from err
    lines = data.split(b"\n")
    complete = lines[:-1]  # the element after the last newline is b"" or a torn tail
    tail = lines[-1]
    if not complete:
        raise StepLogError(f"{path}: empty or no complete line: not a step log")
    try:
        header = decode_line(complete[0])
    except ValueError as err:
        raise StepLogError(f"{path}: line 1: not a step log header ({err})") from None
    _check_header(header, path)
    parsed: list[tuple[int, dict[str, Any] | None, str]] = []
    for i, line in enumerate(complete[1:], start=2):
        try:
            parsed.append((i, decode_line(line), ""))
        except ValueError as err:
            parsed.append((i, None, str(err)))
    out = LogContents(header, [])
    for j, (lineno, record, problem) in enumerate(parsed):
        if record is not None:
            out.records.append((lineno, record))
            continue
        following = parsed[j + 1][1] if j + 1 < len(parsed) else None
        if (j + 1 == len(parsed) and not tail) or (following or {}).get("t") == "session":
            out.torn.append(lineno)  # cut by a kill; the next start terminated the line
            continue
        raise StepLogError(f"{path}: line {lineno}: corrupt record ({problem})")
    if tail:
        out.torn.append(len(lines))
    return out


# ---------------------------------------------------------------------- replay
@dataclass
class ReplayResult:
    """What :func:`replay_log` computed."""

    robot_id: str
    slam: PolySlam
    """The filter after the last step of the log."""
    poses: np.ndarray
    """(K + 1, 3) pose estimate after each step k = 0..K of the final trajectory (a
    resumed session rewinds it to its snapshot step)."""
    steps_replayed: int
    """Filter steps run, counting those a resumed session discarded."""
    sessions: int
    torn_records: int
    snapshots_checked: int
    mismatches: list[str]
    """Snapshot records whose digest differs from the replayed state (empty: identical)."""
    merged_steps: list[int]
    """Steps at which the daemon merged a teammate's map (applied rendezvous ``event``
    records): the replay does not re-apply them, so its state differs from there on."""
    digest: str
    """:func:`slam_core.snapshot.state_digest` of the final state."""

    @property
    def steps(self) -> int:
        return self.slam.step_count

    def summary(self) -> dict[str, Any]:
        pose = self.slam.ekf.pose
        return {"robot_id": self.robot_id, "steps": self.steps,
                "steps_replayed": self.steps_replayed, "sessions": self.sessions,
                "torn_records": self.torn_records, "snapshots_checked": self.snapshots_checked,
                "mismatches": self.mismatches, "merged_steps": self.merged_steps,
                "digest": self.digest,
                "final_pose": {"x_m": float(pose[0]), "y_m": float(pose[1]),
                               "theta_rad": float(pose[2])},
                "landmarks": self.slam.landmarks.count, "map": self.slam.export_map(),
                "poses": self.poses.tolist()}


def replay_log(path: str | Path,
               on_step: Callable[[PolySlam, np.ndarray, dict], None] | None = None
               ) -> ReplayResult:
    """Re-run the filter over a step log (see the module docstring).

    The state of every snapshot record that a later session resumes from is kept (a first
    pass over the records lists them), however many snapshots came in between: when
    snapshot writes keep failing, the daemon resumes from an old one.

    Parameters
    ----------
    path
        The step log.
    on_step
        Called after every replayed step with the filter, the ranges it was given and the
        step record (``replay log --rerun``).

    Raises
    ------
    StepLogError
        Unreadable or corrupt log, steps out of order, a session resuming from a step whose
        snapshot record is not in the log.
    """
    path = Path(path)
    contents = read_log(path)
    slam: PolySlam | None = None
    counts: tuple[int, int] | None = None
    mpc = math.nan
    kept: dict[int, dict[str, np.ndarray]] = {}
    resumed_steps = set()
    for _, rec in contents.records:
        if rec["t"] == "session" and isinstance(rec.get("resumed_step"), int):
            resumed_steps.add(rec["resumed_step"])
    poses: list[np.ndarray] = []
    sessions = replayed = checked = 0
    mismatches: list[str] = []
    merged_steps: list[int] = []

    def fail(lineno: int, problem: str) -> StepLogError:
        return StepLogError(f"{path}: line {lineno}: {problem}")

    for lineno, rec in contents.records:
        kind = rec["t"]
        try:
            if kind == "session":
                sessions += 1
                config = snapshot.config_from_plain(rec["slam"])
                resumed = rec.get("resumed_step")
                counts = None
                if resumed is None:
                    slam = PolySlam(config)
                    poses = [slam.ekf.pose.copy()]
                    continue
                plain = kept.get(int(resumed))
                if plain is None:
                    raise fail(lineno, f"the session resumes from the snapshot of step "
                                       f"{resumed}, which this log does not contain")
                if snapshot.state_digest(plain) != rec.get("resumed_digest"):
                    mismatches.append(f"line {lineno}: resumed state of step {resumed} differs "
                                      f"from the daemon's snapshot")
                slam = snapshot.slam_from_plain(plain, config)
                poses = poses[: int(resumed) + 1]
            elif kind == "baseline":
                counts = (int(rec["counts"][0]), int(rec["counts"][1]))
                mpc = float(rec["mpc"])
            elif kind == "step":
                if slam is None or counts is None:
                    raise fail(lineno, "step before any session or baseline record")
                k = int(rec["k"])
                if k != slam.step_count + 1:
                    raise fail(lineno, f"step {k} follows step {slam.step_count}")
                new = (int(rec["enc"][0]), int(rec["enc"][1]))
                dl, dr = wheel_increments(counts, new, mpc)
                fix = rec.get("fix", (0.0, 0.0))
                dl, dr = dl + float(fix[0]), dr + float(fix[1])
                counts = new
                ranges = np.array(_nan_for_none(rec["us"]))
                later = None
                if "us2" in rec:
                    later = np.array([_nan_for_none(row) for row in rec["us2"]])
                    if later.shape != (len(ranges), 2):
                        raise fail(lineno, f"us2 holds {later.shape} echoes, expected "
                                           f"({len(ranges)}, 2)")
                slam.step(dl, dr, ranges, later)
                if on_step is not None:  # an observer (replay log --rerun): filter, ranges, record
                    on_step(slam, ranges, rec)
                replayed += 1
                poses.append(slam.ekf.pose.copy())
            elif kind == "snapshot":
                if slam is None or int(rec["k"]) != slam.step_count:
                    raise fail(lineno, f"snapshot record of step {rec['k']} at replayed step "
                                       f"{None if slam is None else slam.step_count}")
                plain = snapshot.slam_to_plain(slam)
                checked += 1
                digest = snapshot.state_digest(plain)
                if digest != rec["digest"]:
                    mismatches.append(f"line {lineno}: step {rec['k']}: replayed state "
                                      f"{digest[:12]} differs from the daemon's "
                                      f"{str(rec['digest'])[:12]}")
                if int(rec["k"]) in resumed_steps:
                    kept[int(rec["k"])] = plain  # the latest one before the session
            elif kind == "event":
                if rec.get("event") == "rendezvous" and rec.get("applied"):
                    merged_steps.append(int(rec["k"]))
            elif kind != "end":
                raise fail(lineno, f"unknown record type {kind!r}")
        except (KeyError, TypeError, ValueError, IndexError) as err:
            if isinstance(err, StepLogError):
                raise
            raise fail(lineno, f"malformed {kind} record: {err!r}") from None
    if slam is None:
        raise StepLogError(f"{path}: no session record: nothing to replay")
    return ReplayResult(robot_id=str(contents.header.get("robot_id")), slam=slam,
                        poses=np.array(poses), steps_replayed=replayed, sessions=sessions,
                        torn_records=len(contents.torn), snapshots_checked=checked,
                        mismatches=mismatches, merged_steps=merged_steps,
                        digest=snapshot.state_digest(snapshot.slam_to_plain(slam)))
