"""``status.json``: what a running daemon is doing, for ``polyslam status``.

The daemon rewrites ``<state dir>/status.json`` (temp file and rename, no fsync: it is
rewritten seconds later anyway, and a reader always sees a whole file) when its ``state``,
``waiting_for``, ``stop_reason`` or snapshot failures change, and otherwise every
``status_interval_s`` (``[state]``, 3 s; 0 = every period): the file's creation and rename
were the largest part of a period's logging CPU.
Chosen over a UNIX socket because it needs no server thread in the control loop, works
for any reader (``cat``, ``jq``, a web page) and still says something after the daemon
died: the last state and the time it was written.

Top-level keys (times in Unix seconds, durations in ms, lengths in m, angles in degrees):
``format`` ("polyslam-status"), ``version`` (1), ``robot_id``, ``pid``, ``updated_unix``,
``state`` (``starting``, ``waiting`` for the robot, ``running``, ``lost``, ``stopping``,
``stopped``), ``waiting_for`` (why, while ``waiting``), ``period_s``,
``status_interval_s``, ``step``,
``session``, ``resumed_from_step``, ``pose``
(``x_m``, ``y_m``, ``theta_deg``, ``std`` [m, m, deg]), ``landmarks``,
``confirmed_landmarks``, ``clusters``, ``consistency`` (NIS over the last
``nis_window_steps`` steps: ``nis_per_dof``, ``dof``, ``steps``, ``band_low``,
``band_high``, ``state``; slam_core/consistency.py),
``timing`` (``work_ms`` / ``io_ms`` / ``predict_ms`` / ``update_ms`` / ``extraction_ms``
each ``{"median", "p99", "max"}`` over the last 200 periods; ``overruns``,
``skipped_periods``, ``late_ms_max``), ``link`` (``state``, ``url``, the driver's
counters, ``failed_calls``, ``missed_periods``, ``lost_events``, ``last_error``),
``safety`` (``ir_override``, ``ir_overrides``, ``nearest_ir_m``), ``command``
(``left_mps``, ``right_mps``, ``source``), ``snapshot`` (``step``, ``written_unix``,
``failures``, ``failures_in_row``, ``last_error``), ``team`` (see
:meth:`firmware_bridge.teamlink.daemon_hook.TeamHook.status`, with ``plausibility`` per
peer).  Counters are totals over every session of this map.  When the file cannot be
written the daemon says so once in the journal and in systemd's STATUS=, and
``polyslam status`` calls a file whose daemon is alive but silent STALE.
"""

from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any

from firmware_bridge.daemon.state import write_atomic
from slam_core.errors import PolyslamError

FORMAT = "polyslam-status"
VERSION = 1


class StatusError(PolyslamError):
    """No readable status file."""


_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
"""What ``json.dumps(..., separators=(",", ":"), allow_nan=False)`` builds on every call."""


def write_status(path: Path, status: dict[str, Any]) -> None:
    write_atomic(path, (_ENCODER.encode(status) + "\n").encode(), durable=False)


def read_status(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        status = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StatusError(f"{path}: no status file (has the daemon ever run with this state "
                          f"directory?)") from None
    except (OSError, ValueError) as err:
        raise StatusError(f"{path}: cannot read the status: {err}") from err
    if not isinstance(status, dict) or status.get("format") != FORMAT:
        raise StatusError(f"{path}: not a polyslam status file")
    if status.get("version") != VERSION:
        raise StatusError(f"{path}: status file version {status.get('version')!r}; this "
                          f"polyslam reads version {VERSION}")
    for key, kind in _REQUIRED.items():
        value = status.get(key)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise StatusError(f"{path}: not a polyslam status file: {key!r} "
                              f"{'missing' if value is None else f'is {value!r}'}")
    return status


_REQUIRED: dict[str, type | tuple[type, ...]] = {
    "robot_id": str, "pid": int, "updated_unix": (int, float), "state": str}
"""Keys every status file has (what ``polyslam status`` judges liveness by)."""


def pid_alive(pid: int) -> bool:
    if pid <= 0:  # kill(0 or -N, 0) asks about process groups, not a process
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by another user (the polyslam service user)
        return True
    return True


def stale_after_s(status: dict[str, Any]) -> float:
    """Age (s) beyond which a live daemon's status file is overdue: 3 periods, or one
    period and twice the status interval, at least 5 s."""
    period = float(status.get("period_s", 1.0))
    interval = float(status.get("status_interval_s", 0.0))
    return max(3.0 * period, period + 2.0 * interval, 5.0)


def is_live(status: dict[str, Any], now_unix: float | None = None) -> bool:
    """The daemon is running and wrote the status recently (:func:`stale_after_s`)."""
    now = time.time() if now_unix is None else now_unix
    age = now - float(status.get("updated_unix", 0.0))
    fresh = age <= stale_after_s(status)
    return (fresh and status.get("state") not in ("stopped",)
            and pid_alive(int(status.get("pid", -1))))


def _stat(block: dict[str, Any] | None, key: str = "median") -> str:
    if not block or block.get(key) is None:
        return "-"
    return f"{block[key]:.2f}"


def format_status(status: dict[str, Any], now_unix: float | None = None) -> str:
    """Human-readable summary of a status document."""
    now = time.time() if now_unix is None else now_unix
    age = now - float(status.get("updated_unix", now))
    live = is_live(status, now)
    state = status.get("state", "?") if live else f"not running (last state "\
        f"{status.get('state', '?')!r})"
    if not live and status.get("state") != "stopped" and pid_alive(int(status.get("pid", -1))):
        # the process is there but the file is old: its disk, or a hung loop
        state = (f"STALE: pid {status.get('pid')} is alive but has not updated this file for "
                 f"{age:.0f} s (state directory not writable? loop hung? see its journal); "
                 f"last state {status.get('state', '?')!r}")
    resumed = status.get("resumed_from_step")
    lines = [f"robot {status.get('robot_id')}: {state}, pid {status.get('pid')}, updated "
             f"{age:.1f} s ago",
             f"  step {status.get('step')} (session {status.get('session')}"
             + (f", resumed from step {resumed}" if resumed is not None else ", new map")
             + f"), period {1e3 * float(status.get('period_s', math.nan)):.0f} ms"]
    if status.get("waiting_for"):
        lines.append(f"  waiting  for {(status.get('link') or {}).get('url', 'the robot')}: "
                     f"{status['waiting_for']}")
    pose = status.get("pose") or {}
    if pose:
        std = pose.get("std", [math.nan] * 3)
        lines.append(f"  pose     x {pose['x_m']:.3f} m  y {pose['y_m']:.3f} m  "
                     f"theta {pose['theta_deg']:.1f} deg  (std {std[0]:.3f} m, {std[1]:.3f} m, "
                     f"{std[2]:.2f} deg)")
    lines.append(f"  map      {status.get('landmarks')} landmarks "
                 f"({status.get('confirmed_landmarks', '?')} confirmed), "
                 f"{status.get('clusters')} clusters of unmapped points")
    nis = status.get("consistency")
    if nis:
        value = "-" if nis.get("nis_per_dof") is None else f"{nis['nis_per_dof']:.2f}"
        band = "-" if nis.get("band_low") is None else \
            f"{nis['band_low']:.2f}..{nis['band_high']:.2f}"
        lines.append(f"  NIS      {value} per row over {nis.get('steps')} steps "
                     f"({nis.get('dof')} rows), 95 % band {band}: {nis.get('state')}")
    t = status.get("timing") or {}
    lines.append(f"  loop     work {_stat(t.get('work_ms'))} ms median, "
                 f"{_stat(t.get('work_ms'), 'p99')} p99, {_stat(t.get('work_ms'), 'max')} max; "
                 f"{t.get('overruns', 0)} overruns, {t.get('skipped_periods', 0)} periods "
                 f"skipped, latest wake-up {_stat(t, 'late_ms_max')} ms late at worst")
    lines.append(f"           serial {_stat(t.get('io_ms'))} / predict "
                 f"{_stat(t.get('predict_ms'))} / update {_stat(t.get('update_ms'))} / "
                 f"extraction {_stat(t.get('extraction_ms'))} ms (median)")
    link = status.get("link") or {}
    lines.append(f"  serial   {link.get('state', '?')} {link.get('url', '')}: "
                 f"{link.get('commands', 0)} commands, {link.get('retries', 0)} retries, "
                 f"{link.get('timeouts', 0)} timeouts, {link.get('protocol_errors', 0)} protocol "
                 f"errors, {link.get('discarded_lines', 0)} discarded lines, "
                 f"{link.get('connection_errors', 0)} connection errors, "
                 f"{link.get('reconnects', 0)} reconnects")
    lines.append(f"           {link.get('failed_calls', 0)} failed calls, "
                 f"{link.get('missed_periods', 0)} periods without encoders, "
                 f"{link.get('lost_events', 0)} times lost"
                 + (f"; last error: {link['last_error']}" if link.get("last_error") else ""))
    safety = status.get("safety") or {}
    near = safety.get("nearest_ir_m")
    lines.append(f"  safety   IR override {'ACTIVE' if safety.get('ir_override') else 'off'}"
                 f" ({safety.get('ir_overrides', 0)} so far), nearest IR ahead "
                 + ("-" if near is None else f"{near:.3f} m"))
    cmd = status.get("command") or {}
    if cmd:
        lines.append(f"  wheels   {cmd.get('left_mps', 0):+.3f} / {cmd.get('right_mps', 0):+.3f} "
                     f"m/s ({cmd.get('source')})")
    team = status.get("team")
    if team:
        c = team.get("counters") or {}
        dropped = sum(v for k, v in c.items() if k.startswith("dropped_"))
        lines.append(f"  team     {team.get('team')}: peers alive "
                     f"{', '.join(team.get('alive') or []) or 'none'}; {team.get('merges', 0)} "
                     f"maps merged; sent {c.get('sent', 0)} messages / {c.get('bytes_sent', 0)} B, "
                     f"received {c.get('received', 0)} / {c.get('bytes_received', 0)} B, "
                     f"{dropped} dropped")
        for peer, p in (team.get("peers") or {}).items():
            r = p.get("rendezvous") or {}
            lines.append(f"           {peer}: " + ", ".join(f"{k} {v}" for k, v in r.items()))
        for peer, p in (team.get("plausibility") or {}).items():
            if p.get("entries_dropped") or p.get("muted"):
                lines.append(f"           {peer}: {p['entries_dropped']} implausible map "
                             f"entries dropped {p.get('dropped')}"
                             + (", MUTED" if p.get("muted") else ""))
    snap = status.get("snapshot") or {}
    if snap.get("step") is not None:
        lines.append(f"  snapshot step {snap['step']}, {now - snap.get('written_unix', now):.1f} s "
                     f"ago ({snap.get('failures', 0)} failed writes)")
    if snap.get("failures_in_row"):
        lines.append(f"  SNAPSHOT FAILING: {snap['failures_in_row']} in a row, last error "
                     f"{snap.get('last_error')}")
    return "\n".join(lines)
