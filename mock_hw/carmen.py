"""Reader for CARMEN robot logs (text, optionally gzipped): laser scans and their poses.

Recorded logs replace the simulated world for :mod:`firmware_bridge.carmen_replay`.  In the
"corrected" logs of the Radish repository each scan carries the laser pose after offline
correction, which serves as ground truth.

Messages read (CARMEN log format, one message per line, tokens separated by blanks)::

    FLASER n r_1 .. r_n  x y θ  odom_x odom_y odom_θ  timestamp [host logger_timestamp]
    ROBOTLASER1 type start_angle fov resolution max_range accuracy remission_mode
                n r_1 .. r_n  m e_1 .. e_m  laser_x laser_y laser_θ  robot_x robot_y robot_θ
                tv rv forward_safety side_safety turn_axis  timestamp [host logger_timestamp]
    PARAM robot_front_laser_max VALUE ...     (the FLASER sensor maximum, metres)

Everything else — comments (``#``), blank lines, ``NEFF``, other ``PARAM`` keys, ``ODOM``,
``RLASER`` (the rear laser), ``RAWLASER*``, ``TRUEPOS``, ``SYNC`` … — is skipped and counted
in :attr:`CarmenLog.skipped`.  A line of a known message that cannot be parsed raises
:class:`CarmenLogError` naming the file and the line number.

Conventions: metres, radians, counter-clockwise positive; beam ``i`` points at
``start_angle + i * resolution`` in the laser frame.  FLASER carries no angles: it is a
180° field of view from −90° (right) to +90° (left), and the step is the one CARMEN itself
assumes for the common beam counts (1° for 180/181 beams, 0.5° for 360/361), else
``fov / (n − 1)``.  A reading at or beyond the sensor maximum (SICK: no echo), or not
positive, is "no return" and becomes ``nan``.

Errors::

    InputFileError (slam_core.errors)
     └── CarmenLogError   unreadable file, malformed line (file:line), truncated gzip
"""

from __future__ import annotations

import gzip
import io
import math
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np

from slam_core.errors import InputFileError

#: FLASER sensor maximum when the log has no ``PARAM robot_front_laser_max`` (CARMEN's
#: default for its SICK driver), metres.
DEFAULT_FLASER_MAX_RANGE_M = 50.0
GZIP_MAGIC = b"\x1f\x8b"
LASER_KINDS = ("FLASER", "ROBOTLASER1")


class CarmenLogError(InputFileError):
    """A CARMEN log cannot be read or has a malformed line; the message names file:line."""

    def __init__(self, path: str | Path, line_no: int | None, problem: str) -> None:
        self.path = str(path)
        self.line_no = line_no
        self.problem = problem
        where = f"{path}:{line_no}" if line_no is not None else f"{path}"
        super().__init__(f"{where}: {problem}")


@dataclass(frozen=True, eq=False)
class LaserScan:
    """One laser scan with its (corrected) laser pose in the log's world frame."""

    kind: str
    """Message type it came from: ``"FLASER"`` or ``"ROBOTLASER1"``."""
    line_no: int
    """1-based line of the log it was read from."""
    ranges_m: np.ndarray
    """(n,) ranges in metres, ``nan`` = no return."""
    start_angle_rad: float
    """Direction of beam 0 in the laser frame."""
    angular_resolution_rad: float
    """Angle between neighbouring beams."""
    max_range_m: float
    """The sensor's maximum reading (readings at or beyond it are already ``nan``)."""
    pose: np.ndarray
    """(3,) laser pose ``[x, y, θ]`` (m, m, rad) — ground truth in a corrected log."""
    timestamp_s: float
    """The message's timestamp (s); may be coarse when the log printed it with ``%g``."""

    @property
    def n_beams(self) -> int:
        return len(self.ranges_m)

    @property
    def angles_rad(self) -> np.ndarray:
        """(n,) beam directions in the laser frame."""
        return self.start_angle_rad + self.angular_resolution_rad * np.arange(self.n_beams)

    def points(self, max_range_m: float = math.inf) -> np.ndarray:
        """(M, 2) world points of the returns no farther than ``max_range_m``."""
        r = self.ranges_m
        ok = np.isfinite(r) & (r <= max_range_m)
        a = self.pose[2] + self.angles_rad[ok]
        return np.stack([self.pose[0] + r[ok] * np.cos(a), self.pose[1] + r[ok] * np.sin(a)], 1)


@dataclass
class CarmenLog:
    """The laser scans of one log, in file order."""

    path: Path
    scans: list[LaserScan]
    skipped: Counter[str] = field(default_factory=Counter)
    """Lines not used, by message type (``"#"`` for comments, ``""`` for blank lines)."""

    def __len__(self) -> int:
        return len(self.scans)

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) laser poses of all scans."""
        return np.array([s.pose for s in self.scans]).reshape(-1, 3)

    def point_cloud(self, max_range_m: float = math.inf) -> np.ndarray:
        """(M, 2) every return of every scan at its pose: the dataset's map reference."""
        pts = [s.points(max_range_m) for s in self.scans]
        return np.vstack(pts) if pts else np.empty((0, 2))


def flaser_angle_step(n_beams: int, fov_rad: float = math.pi) -> float:
    """Beam spacing CARMEN assumes for a FLASER message of ``n_beams`` (rad)."""
    if n_beams in (180, 181):
        return math.radians(1.0)
    if n_beams in (360, 361):
        return math.radians(0.5)
    return fov_rad / max(n_beams - 1, 1)


def read_carmen(path: str | Path, laser: str | None = None) -> CarmenLog:
    """Read the laser scans of a CARMEN log (plain text or gzip, detected by content).

    Parameters
    ----------
    path : the log file.
    laser : ``"FLASER"`` or ``"ROBOTLASER1"``; ``None`` takes ROBOTLASER1 when the log has
        any (it carries its own angles and maximum range) and FLASER otherwise.  The kind
        not taken is counted as skipped.  Malformed lines of either kind are errors.

    Raises
    ------
    CarmenLogError : the file cannot be read, is truncated, or a line is malformed.
    """
    path = Path(path)
    if laser is not None and laser not in LASER_KINDS:
        raise ValueError(f"laser must be one of {LASER_KINDS} or None, got {laser!r}")
    by_kind: dict[str, list[LaserScan]] = {k: [] for k in LASER_KINDS}
    skipped: Counter[str] = Counter()
    flaser_max = DEFAULT_FLASER_MAX_RANGE_M
    for line_no, tokens in _tokenised_lines(path):
        kind = tokens[0] if tokens else ""
        try:
            if kind == "FLASER":
                by_kind[kind].append(_parse_flaser(tokens, line_no, flaser_max))
            elif kind == "ROBOTLASER1":
                by_kind[kind].append(_parse_robotlaser1(tokens, line_no))
            elif kind == "PARAM" and len(tokens) >= 3 and tokens[1] == "robot_front_laser_max":
                flaser_max = _positive(tokens[2], "robot_front_laser_max")
                skipped[kind] += 1
            else:
                skipped["#" if kind.startswith("#") else kind] += 1
        except ValueError as err:
            raise CarmenLogError(path, line_no, f"{kind}: {err}") from None
    chosen = laser or ("ROBOTLASER1" if by_kind["ROBOTLASER1"] else "FLASER")
    for kind, scans in by_kind.items():
        if kind != chosen and scans:
            skipped[kind] += len(scans)
    return CarmenLog(path=path, scans=by_kind[chosen], skipped=skipped)


# ---------------------------------------------------------------------------- parsing
def _tokenised_lines(path: Path) -> Iterator[tuple[int, list[str]]]:
    """(line number, tokens) of every line; I/O and gzip errors become CarmenLogError."""
    line_no = 0
    try:
        with _open_text(path) as stream:
            for line_no, line in enumerate(stream, start=1):
                yield line_no, line.split()
    except (EOFError, zlib.error, gzip.BadGzipFile) as err:
        raise CarmenLogError(path, line_no + 1, f"truncated or corrupt gzip data ({err})"
                             ) from err
    except UnicodeDecodeError as err:
        raise CarmenLogError(path, line_no + 1, f"not a text log ({err.reason})") from err
    except OSError as err:
        raise CarmenLogError(path, None, f"cannot read: {err.strerror or err}") from err


def _open_text(path: Path) -> TextIO:
    with open(path, "rb") as probe:
        magic = probe.read(2)
    if magic == GZIP_MAGIC:
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="ascii")
    return open(path, encoding="ascii")


def _number(token: str, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise ValueError(f"{what}: expected a number, got {token!r}") from None


def _finite(token: str, what: str) -> float:
    value = _number(token, what)
    if not math.isfinite(value):
        raise ValueError(f"{what}: expected a finite number, got {token!r}")
    return value


def _positive(token: str, what: str) -> float:
    value = _finite(token, what)
    if value <= 0:
        raise ValueError(f"{what}: expected a number > 0, got {token!r}")
    return value


def _count(token: str, what: str) -> int:
    try:
        value = int(token)
    except ValueError:
        raise ValueError(f"{what}: expected a count, got {token!r}") from None
    if value < 1:
        raise ValueError(f"{what}: expected a count >= 1, got {value}")
    return value


def _ranges(tokens: list[str], max_range_m: float) -> np.ndarray:
    r = np.array([_number(t, f"range {i + 1}") for i, t in enumerate(tokens)])
    with np.errstate(invalid="ignore"):
        r[~(np.isfinite(r) & (r > 0.0) & (r < max_range_m))] = np.nan
    return r


def _pose(tokens: list[str], what: str) -> np.ndarray:
    return np.array([_finite(t, f"{what} {axis}") for t, axis in zip(tokens, "xyθ", strict=True)])


def _check_length(tokens: list[str], minimum: int, maximum: int, layout: str) -> None:
    if not minimum <= len(tokens) <= maximum:
        expected = f"{minimum}" if minimum == maximum else f"{minimum}..{maximum}"
        raise ValueError(f"expected {expected} fields ({layout}), got {len(tokens)}")


def _parse_flaser(tokens: list[str], line_no: int, max_range_m: float) -> LaserScan:
    if len(tokens) < 2:
        raise ValueError("missing the beam count")
    n = _count(tokens[1], "beam count")
    # FLASER n ranges(n) x y θ odom(3) timestamp [host logger_timestamp]
    _check_length(tokens, n + 9, n + 11, f"FLASER n, {n} ranges, pose, odometry, timestamp")
    return LaserScan(kind="FLASER", line_no=line_no, ranges_m=_ranges(tokens[2:2 + n], max_range_m),
                     start_angle_rad=-0.5 * math.pi, angular_resolution_rad=flaser_angle_step(n),
                     max_range_m=max_range_m, pose=_pose(tokens[2 + n:5 + n], "pose"),
                     timestamp_s=_finite(tokens[8 + n], "timestamp"))


def _parse_robotlaser1(tokens: list[str], line_no: int) -> LaserScan:
    if len(tokens) < 9:
        raise ValueError("too few fields before the ranges")
    start, _fov, resolution = (_finite(t, w) for t, w in
                               zip(tokens[2:5], ("start_angle", "fov", "resolution"), strict=True))
    max_range = _positive(tokens[5], "maximum_range")
    n = _count(tokens[8], "beam count")
    if len(tokens) < 10 + n:
        raise ValueError(f"expected {n} ranges and a remission count, got {len(tokens) - 9} fields")
    try:
        m = int(tokens[9 + n])
    except ValueError:
        raise ValueError(f"remission count: expected a count, got {tokens[9 + n]!r}") from None
    if m < 0:
        raise ValueError(f"remission count: expected a count >= 0, got {m}")
    base = 10 + n + m  # laser pose, robot pose, tv rv, 3 safety fields, timestamp
    _check_length(tokens, base + 12, base + 14,
                  f"ROBOTLASER1 header, {n} ranges, {m} remissions, poses, velocities, timestamp")
    return LaserScan(kind="ROBOTLASER1", line_no=line_no,
                     ranges_m=_ranges(tokens[9:9 + n], max_range), start_angle_rad=start,
                     angular_resolution_rad=resolution, max_range_m=max_range,
                     pose=_pose(tokens[base:base + 3], "laser pose"),
                     timestamp_s=_finite(tokens[base + 11], "timestamp"))


__all__ = ["CarmenLog", "CarmenLogError", "LaserScan", "flaser_angle_step", "read_carmen"]
