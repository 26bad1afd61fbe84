"""The state directory: snapshots written atomically, read back only when they are ours.

    <state dir>/snapshot.bin     latest snapshot (slam_core.snapshot container)
    <state dir>/steps.log        step log (firmware_bridge.daemon.steplog)
    <state dir>/status.json      status, rewritten every few s (firmware_bridge.daemon.status)
    <state dir>/lock             flock held by the running daemon (its pid inside)
    <state dir>/session          the last session number started here

Writing (:meth:`StateStore.save`): temp file in the same directory, ``fsync`` it, rename
over ``snapshot.bin``, ``fsync`` the directory.  A kill at any point leaves either the old
or the new snapshot, never a mix; a leftover temp file is removed at the next start.

Reading (:meth:`StateStore.load`) refuses -- with one message naming the file and the
reason -- a snapshot that is truncated, corrupt (SHA-256), of another format version,
of another robot, or made under another filter configuration (fingerprint of every
``[slam]`` parameter; a snapshot of an earlier polyslam whose configuration differs only by
the parameters added since, at the behaviour it had, is not "another": see
:func:`slam_core.snapshot.config_changes`), and a state that does not fit the
configuration.  Nothing is restored unless every check passed.  A refused file is never deleted: with
``on_bad_snapshot = "refuse"`` (default) the daemon stops with exit status 2 and leaves it
in place; with ``"move-aside"`` it is renamed ``snapshot.bin.refused-<UTC time>`` and a new
map is started.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import stat
import time
from pathlib import Path
from typing import Any

from slam_core import snapshot
from slam_core.config import SlamConfig
from slam_core.errors import InputFileError, PolyslamError
from slam_core.slam import PolySlam

log = logging.getLogger(__name__)

SNAPSHOT_FILE = "snapshot.bin"
STEPLOG_FILE = "steps.log"
STATUS_FILE = "status.json"
LOCK_FILE = "lock"
SESSION_FILE = "session"


class SnapshotRefused(InputFileError):
    """The snapshot on disk is not one this daemon may resume from (file left in place)."""


class StateDirError(PolyslamError, OSError):
    """The state directory cannot be used (not writable, or in use by another daemon)."""


class StateDirBusy(StateDirError):
    """Another ``polyslam run`` holds the state directory (and drives its robot)."""


def write_atomic(path: Path, data: bytes, *, durable: bool = True) -> None:
    """Replace ``path`` by ``data`` in one rename; ``durable``: fsync file and directory.

    Not durable: the temp file's blocks are allocated before the write (``fallocate``).
    Renamed over an existing file, a file whose blocks are still to be allocated is
    flushed on the spot (ext4's ``auto_da_alloc``, for what a crash would otherwise leave
    empty): measured on ext4 here, create + write + rename over the old file 192 us CPU,
    with the blocks allocated first 157 us; status.json is written so."""
    head, name = os.path.split(path)
    tmp = os.path.join(head, f".{name}.tmp-{os.getpid()}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o640)
    try:
        try:
            if not durable and data and _fallocate is not None:
                _fallocate(fd, 0, len(data))
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            if durable:
                os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError:  # a full disk must not fill up with temp files as well (a kill leaves
        # one: the next start removes it)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    if durable:
        fsync_dir(path.parent)


_fallocate = getattr(os, "posix_fallocate", None)  # absent on macOS


def read_regular(path: Path, max_bytes: int) -> bytes:
    """The bytes of ``path``, which must be a regular file of at most ``max_bytes``.

    Opened without blocking (a FIFO put in its place would otherwise hang the start for
    good) and checked with ``fstat`` before anything is read.  ``FileNotFoundError`` when
    absent, ``ValueError`` for anything but a regular file of bounded size.
    """
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise ValueError("not a regular file")
        if info.st_size > max_bytes:
            raise ValueError(f"{info.st_size} bytes, more than the {max_bytes} a snapshot of "
                             f"this configuration can have")
        chunks = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > max_bytes:
        raise ValueError(f"grew beyond {max_bytes} bytes while read")
    return data


def fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class StateStore:
    """Snapshots of one robot's filter in one directory (see the module docstring)."""

    def __init__(self, directory: Path, robot_id: str, config: SlamConfig,
                 on_bad_snapshot: str = "refuse") -> None:
        self._dir = Path(directory)
        self._snapshot_path = self._dir / SNAPSHOT_FILE
        self._steplog_path = self._dir / STEPLOG_FILE
        self._status_path = self._dir / STATUS_FILE
        self.robot_id, self.config, self.on_bad_snapshot = robot_id, config, on_bad_snapshot
        self.fingerprint = snapshot.config_fingerprint(config)
        self._lock_fd: int | None = None

    @property
    def dir(self) -> Path:
        return self._dir

    @property
    def snapshot_path(self) -> Path:
        return self._snapshot_path

    @property
    def steplog_path(self) -> Path:
        return self._steplog_path

    @property
    def status_path(self) -> Path:
        return self._status_path  # made once: a path join per period is measurable

    # ------------------------------------------------------------------ lifetime
    def open(self) -> None:
        """Create the directory, take its lock, remove temp files of a killed predecessor."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.dir / LOCK_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o640)
        except OSError as err:
            raise StateDirError(f"{self.dir}: cannot use the state directory: "
                                f"{err.strerror or err}") from err
        if not os.access(self.dir, os.W_OK):  # the lock file may exist from earlier
            os.close(fd)
            raise StateDirError(f"{self.dir}: cannot use the state directory: not writable "
                                f"(snapshots and the step log could not be saved)")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise StateDirBusy(f"{self.dir}: in use by another polyslam run (pid {holder})") \
                from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self._lock_fd = fd
        for stale in self.dir.glob(".*.tmp-*"):
            with contextlib.suppress(OSError):
                stale.unlink()
                log.info("removed %s (left by an interrupted write)", stale)

    def close(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

    def __enter__(self) -> StateStore:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def claim_session(self, wanted: int) -> int:
        """A session number never used in this directory: ``wanted`` (the snapshot's
        session + 1), or one more than the last one started here if that is higher (a
        daemon killed before its first snapshot used ``wanted`` already).  Recorded
        durably before it is returned."""
        path = self.dir / SESSION_FILE
        last = 0
        with contextlib.suppress(OSError, ValueError):
            last = int(read_regular(path, 32).decode("ascii").strip())
        session = max(int(wanted), last + 1)
        write_atomic(path, f"{session}\n".encode())
        return session

    # ------------------------------------------------------------------ snapshots
    def encode(self, slam: PolySlam, meta: dict[str, Any]) -> tuple[bytes, str]:
        """Snapshot bytes of ``slam`` with ``meta`` (robot id and the filter configuration
        added), and the state digest."""
        return snapshot.snapshot_bytes(slam, {**meta, "robot_id": self.robot_id,
                                              "slam": snapshot.config_to_plain(slam.config)})

    def write(self, data: bytes) -> None:
        """Put ``data`` (from :meth:`encode`) in place atomically and durably."""
        write_atomic(self.snapshot_path, data)

    def save(self, slam: PolySlam, meta: dict[str, Any]) -> str:
        """:meth:`encode` then :meth:`write`; returns the state digest."""
        data, digest = self.encode(slam, meta)
        self.write(data)
        return digest

    def load(self) -> tuple[PolySlam, dict[str, Any]] | None:
        """The filter and meta of the snapshot, ``None`` when there is none (or it was
        moved aside).  Raises :class:`SnapshotRefused` (see the module docstring)."""
        path = self.snapshot_path
        try:
            data = read_regular(path, snapshot.max_snapshot_bytes(self.config))
        except FileNotFoundError:
            return None
        except OSError as err:
            return self._refuse(f"cannot read: {err.strerror or err}")
        except ValueError as err:
            return self._refuse(str(err))
        try:
            arrays, meta = snapshot.decode(data)
            snapshot.check_meta(meta)
        except snapshot.SnapshotError as err:
            return self._refuse(str(err))
        if meta.get("robot_id") != self.robot_id:
            return self._refuse(f"snapshot of robot {meta.get('robot_id')!r}, this is robot "
                                f"{self.robot_id!r}")
        if meta.get("fingerprint") != self.fingerprint:
            changes = snapshot.config_changes(meta.get("slam"), self.config)
            if changes:
                return self._refuse(f"made with another [slam] configuration (fingerprint "
                                    f"{meta.get('fingerprint')}, now {self.fingerprint}; "
                                    f"{_describe(changes)})")
            added = sorted(set(snapshot.config_to_plain(self.config)) - set(meta["slam"]))
            log.info("%s: written by an earlier polyslam; the parameters added since (%s) "
                     "keep its behaviour, the map continues", path, ", ".join(added))
        if snapshot.state_digest(arrays) != meta.get("digest"):
            return self._refuse("state digest does not match the recorded one")
        try:
            slam = snapshot.slam_from_plain(arrays, self.config)
        except snapshot.SnapshotError as err:
            return self._refuse(f"state does not fit the configuration: {err}")
        if meta["step"] != slam.step_count:
            return self._refuse(f"meta step {meta['step']} but the state is of step "
                                f"{slam.step_count}")
        return slam, meta

    def _refuse(self, reason: str) -> None:
        path = self.snapshot_path
        if self.on_bad_snapshot == "move-aside":
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            target = path.with_name(f"{path.name}.refused-{stamp}")
            n = 1
            while target.exists():
                n += 1
                target = path.with_name(f"{path.name}.refused-{stamp}-{n}")
            os.replace(path, target)
            log.warning("%s: snapshot refused (%s); moved to %s, starting a new map",
                        path, reason, target.name)
            return None
        raise SnapshotRefused(
            f"{path}: snapshot refused: {reason}; left in place (move it away to start a new "
            f"map, or set [state] on_bad_snapshot = \"move-aside\")")


def _describe(changes: list[tuple[str, Any, Any]], limit: int = 4) -> str:
    """``key: old -> new`` for the first ``limit`` changes (a parameter one side lacks shows
    as ``(none)``), then how many more."""
    def shown(value: Any) -> str:
        return "(none)" if value is None else repr(value)
    parts = [f"{key}: {shown(old)} -> {shown(new)}" for key, old, new in changes[:limit]]
    if len(changes) > limit:
        parts.append(f"and {len(changes) - limit} more")
    return ", ".join(parts)
