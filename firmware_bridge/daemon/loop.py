"""The control loop of one robot: sense, estimate, command, record -- once per period T.

One period (deadline ``d``)::

    [bring-up: stop wheels, enable US]   only after a failure, or at (re)connection
    R -> encoder counts ────► odometry increments ──► PolySlam.step (predict, update, map)
    G,1..G,5 -> ranges ──────────────────────────────┘
    N -> IR distances ──► ProximityGuard(plan command) ──► D (wheel speeds)
    step record, snapshot every N steps, status.json (state change, status_interval_s), WATCHDOG=1
    sleep until d + T

Link faults: a call that fails after the driver's retries marks the link for bring-up, so
the next period starts with a stop.  A period without encoder counts is missed: the
filter is frozen (no predict without odometry).  ``lost_after_periods`` missed periods in
a row make the robot *lost*: a stop is attempted, and every ``reconnect_interval_s`` a
bring-up is tried; once the robot answers, the stop is the first command it gets, and the
encoder increment since the last reading is integrated (or, beyond ``odometry_jump_m``,
taken as a counter reset).

Timing: the wake-up lateness and the work time of every period are measured on the
injected clock.  A period whose work runs past its successor's deadline is an *overrun*:
counted, logged (WARNING, then every 100th), written to the step log; the next period
starts at once and deadlines missed entirely are counted as skipped -- never a burst of
catch-up periods.

Shutdown (signal, end of plan, ``max_steps``, or an exception): the stop command first,
then STOPPING=1, the final snapshot (only if the filter is consistent: not after an
exception inside a filter step), the ``end`` record, the final status.
"""

from __future__ import annotations

import bisect
import gc
import logging
import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from firmware_bridge.daemon.clock import CountingCpuClock, WakeableClock
from firmware_bridge.daemon.config import DaemonConfig
from firmware_bridge.daemon.link import Observation, RobotLink
from firmware_bridge.daemon.motion import STOP, WheelCommand, make_plan
from firmware_bridge.daemon.notify import SystemdNotifier
from firmware_bridge.daemon.odometry import Odometry
from firmware_bridge.daemon.safety import ProximityGuard
from firmware_bridge.daemon.state import StateDirBusy, StateStore
from firmware_bridge.daemon.status import FORMAT as STATUS_FORMAT
from firmware_bridge.daemon.status import VERSION as STATUS_VERSION
from firmware_bridge.daemon.status import write_status
from firmware_bridge.daemon.steplog import StepLogWriter, finite_or_none
from slam_core import snapshot
from slam_core.slam import PolySlam, StepReport

if TYPE_CHECKING:  # a Protocol only: the daemon does not import the emulator's modules
    from mock_hw.clock import Clock

log = logging.getLogger(__name__)

TIMING_WINDOW = 200
"""Periods over which status.json reports timing percentiles."""
_OVERRUN_LOG_FIRST = 5
_OVERRUN_LOG_EVERY = 100


@dataclass(frozen=True)
class StepTiming:
    """Where the time of one completed step went (s)."""

    step: int
    late_s: float
    """Wake-up after the period's deadline."""
    io_s: float
    """Serial reads (R, G x n, N) plus the D command."""
    predict_s: float
    update_s: float
    extraction_s: float
    work_s: float
    """Wake-up to end of the period's bookkeeping (log, snapshot, status)."""
    cpu_s: float
    """Process CPU time of the period."""


@dataclass
class DaemonCounters:
    """The daemon's own counters (the link's are in :meth:`RobotLink.counters`)."""

    missed_periods: int = 0
    """Periods without encoder counts after the first contact (filter frozen)."""
    lost_events: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    snapshot_failures: int = 0
    steplog_failures: int = 0
    odometry_resets: int = 0
    ir_overrides: int = 0
    command_failures: int = 0
    plan_skipped_periods: int = 0
    """Periods skipped by overruns after a step: the robot drove that step's command through
    them, so the plan moves on by as many rows (a schedule stays on time, not stretched)."""


class RollingStats:
    """Median, 99th percentile and maximum of the last ``size`` values.

    The window is also kept sorted (one bisect per value in and out), so the summary that
    status.json asks for needs no sort of the whole window."""

    def __init__(self, size: int = TIMING_WINDOW) -> None:
        self.values: deque[float] = deque(maxlen=size)
        self._ordered: list[float] = []

    def add(self, value: float) -> None:
        if len(self.values) == self.values.maxlen:
            del self._ordered[bisect.bisect_left(self._ordered, self.values[0])]
        self.values.append(value)
        bisect.insort(self._ordered, value)

    def summary(self, scale: float = 1e3) -> dict[str, float] | None:
        """``{"median", "p99", "max"}`` times ``scale`` (percentiles interpolated linearly,
        as numpy's default); ``None`` before the first value."""
        if not self.values:
            return None
        ordered = self._ordered

        def quantile(q: float) -> float:
            pos = q * (len(ordered) - 1)
            lo = math.floor(pos)
            hi = min(lo + 1, len(ordered) - 1)
            return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)

        return {"median": scale * quantile(0.5), "p99": scale * quantile(0.99),
                "max": scale * ordered[-1]}


class Daemon:
    """The robot's control loop (see the module docstring).

    Parameters
    ----------
    cfg
        The validated configuration.
    clock
        ``monotonic()`` / ``sleep()``; default :class:`~.clock.WakeableClock` (real time,
        signals cut sleeps short).  Tests pass a ManualClock shared with the emulator.
    link
        The robot link; default: a :class:`~.link.RobotLink` on ``cfg.serial``.
    notifier
        sd_notify; default from the environment.
    on_step
        Called with the :class:`StepTiming` of each completed step (benchmarks).
    """

    def __init__(self, cfg: DaemonConfig, *, clock: Clock | None = None,
                 link: RobotLink | None = None, notifier: SystemdNotifier | None = None,
                 on_step: Callable[[StepTiming], None] | None = None) -> None:
        self.cfg = cfg
        self._own_clock = clock is None
        self.clock: Clock = clock or WakeableClock()
        self.link = link or RobotLink(cfg.serial, cfg.sensors, clock=self.clock.monotonic)
        self.notifier = notifier or SystemdNotifier()
        self.on_step = on_step
        self.store = StateStore(cfg.state.dir, cfg.robot_id, cfg.slam, cfg.state.on_bad_snapshot)
        self.steplog = StepLogWriter(self.store.steplog_path, cfg.robot_id) \
            if cfg.state.step_log else None
        self.plan = make_plan(cfg.motion, cfg.slam.wheelbase_m, cfg.sensors.ultrasound_poses)
        self.guard = ProximityGuard(cfg.safety, cfg.sensors.ir_poses, cfg.slam.wheelbase_m)
        self.slam = PolySlam(cfg.slam)
        self.odometry: Odometry | None = None
        self.team = None
        if cfg.team is not None:  # a bad key file is refused here, before anything moves
            from firmware_bridge.teamlink.daemon_hook import TeamHook

            # on a simulated clock (tests) the detections are stamped with its time and the
            # rendezvous' timeouts run on it, and a teammate's map is integrated one unit a
            # period (CPU time would make the period it ends in the machine's)
            simulated = {} if self._own_clock else {
                "clock": self.clock.monotonic, "wall_clock": self.clock.monotonic,
                "cpu_clock": CountingCpuClock()}
            self.team = TeamHook.from_config(cfg.team, **simulated)
        self.counters = DaemonCounters()
        self.state = "starting"
        self.session = 1
        self.resumed_from: int | None = None
        self.stop_reason: str | None = None
        self.last_command: WheelCommand = STOP
        self._base_counters: dict[str, int] = {}
        self._resume_counts: tuple[int, int] | None = None
        self._consistent = True
        self._failed_in_row = 0
        self._next_attempt = -math.inf
        self._lost_since = 0.0
        self.waiting_reason: str | None = None
        """Why the robot has not answered yet (state ``waiting``), as logged and in status."""
        self._last_snapshot_step: int | None = None
        self._last_snapshot_unix: float | None = None
        self._last_status_note = -math.inf
        self._snapshot_failures_in_row = 0
        self._steplog_failures_in_row = 0
        self._after_outage = False
        self._counts_at_s: float | None = None  # loop clock of the previous step's encoders
        self._lag_motion_m = (0.0, 0.0)  # wheel motion extrapolated into the previous step
        self._pose_at_s: float | None = None  # loop clock the step's pose is for
        self.last_ranges_m: np.ndarray = np.full(5, np.nan)
        """(5,) the ranges the last filter step was given (for an observer: the live view)."""
        self._snapshot_error: str | None = None
        self._status_error: str | None = None
        self._status_said: tuple[Any, ...] | None = None  # what the last status.json said
        self._status_at_s = -math.inf  # loop clock of that write
        self._timing = {key: RollingStats() for key in
                        ("work", "io", "predict", "update", "extraction")}
        self._late_max_s = 0.0
        self._opened = False

    # ------------------------------------------------------------------ public
    def request_stop(self, reason: str) -> None:
        """Finish the current period, then shut down.  Safe from a signal handler."""
        if self.stop_reason is None:
            self.stop_reason = reason
        wake = getattr(self.clock, "wake", None)
        if wake is not None:
            wake()

    def run(self) -> str:
        """Run until stopped; returns the stop reason.  Exceptions propagate after the
        shutdown sequence (wheels stopped first)."""
        try:
            self._open()
        except BaseException as err:
            # a failed start stops the wheels too (a killed predecessor may have left them
            # turning), except when another daemon holds the state dir: its robot
            if not isinstance(err, StateDirBusy):
                self._emergency_stop()
            self._close_files()
            raise
        # what start-up made (modules, configuration, the map) lives as long as the loop:
        # out of the collector's full passes, which scanned it all in one period (20-30 ms
        # CPU with a teammate's integration under way)
        gc.freeze()
        try:
            self._loop()
        finally:
            gc.unfreeze()
            self._shutdown()
        return self.stop_reason or "stopped"

    # ------------------------------------------------------------------ start
    def _open(self) -> None:
        """Everything that can fail without the robot: state dir, snapshot, step log."""
        cfg = self.cfg
        self.store.open()
        self._opened = True
        if self.team is not None:
            self.team.open()
        meta: dict[str, Any] = {}
        loaded = self.store.load()
        if loaded is not None:
            self.slam, meta = loaded
            self.resumed_from = self.slam.step_count
            self._resume_counts = tuple(meta["counts"]) if meta.get("counts") else None
            self._base_counters = {k: int(v) for k, v in meta.get("counters", {}).items()}
            self.session = int(meta.get("session", 0)) + 1
            self._last_snapshot_step = self.slam.step_count
            self._last_snapshot_unix = meta.get("written_unix")
            log.info("%s: resumed from the snapshot of step %d (%d landmarks), session %d",
                     cfg.robot_id, self.slam.step_count, self.slam.landmarks.count, self.session)
        else:
            log.info("%s: no snapshot in %s (%s): new map", cfg.robot_id, self.store.dir,
                     cfg.state.dir_origin)
        self.session = self.store.claim_session(self.session)  # unique after a kill too
        if self.steplog is not None:
            self.steplog.open()
            if self.steplog.repaired:
                log.warning("%s: the step log ended in a torn record (killed?); terminated it",
                            self.store.steplog_path)
            resumed_digest = meta.get("digest")
            self.steplog.write({
                "t": "session", "session": self.session, "started_unix": time.time(),
                "pid": os.getpid(), "resumed_step": self.resumed_from,
                "resumed_digest": resumed_digest, "fingerprint": self.store.fingerprint,
                "slam": snapshot.config_to_plain(cfg.slam), "period_s": cfg.loop.period_s,
                "plan": cfg.motion.plan, "url": cfg.serial.url})
        travel = cfg.motion.max_speed_mps * cfg.loop.period_s
        if travel >= cfg.safety.ir_stop_m:
            log.warning("[safety] ir_stop_m = %.3f m but the plan travels up to %.3f m per "
                        "period: the IR override may react too late", cfg.safety.ir_stop_m,
                        travel)
        self.state = "waiting"
        # READY=1 now, not at the robot's first answer: systemd arms the watchdog at READY,
        # so a loop that hangs while waiting for the robot is seen too
        self.notifier.ready(f"waiting for the robot at {cfg.serial.url}")
        self._write_status()

    # ------------------------------------------------------------------ loop
    def _loop(self) -> None:
        period = self.cfg.loop.period_s
        clock = self.clock
        deadline = clock.monotonic()
        self._check_limits()
        while self.stop_reason is None:
            now = clock.monotonic()
            if now < deadline:
                clock.sleep(deadline - now)
                continue  # woken early (signal) or on time: re-check both
            late = now - deadline
            self._late_max_s = max(self._late_max_s, late)
            cpu0 = time.process_time()
            stepped = self._period(late)
            done = clock.monotonic()
            work = done - now
            self._timing["work"].add(work)
            next_deadline = deadline + period
            if done > next_deadline:
                passed = math.floor((done - deadline) / period)  # deadlines at or before done
                self._overrun(late, work, done - next_deadline, passed - 1)
                if stepped is not None:
                    self.counters.plan_skipped_periods += passed - 1
                next_deadline = deadline + passed * period
            deadline = next_deadline
            if stepped is not None and self.on_step is not None:
                rep, io_s = stepped
                self.on_step(StepTiming(step=rep.step, late_s=late, io_s=io_s,
                                        predict_s=rep.predict_s, update_s=rep.update_s,
                                        extraction_s=rep.extraction_s, work_s=work,
                                        cpu_s=time.process_time() - cpu0))

    def _overrun(self, late_s: float, work_s: float, over_s: float, skipped: int) -> None:
        """The period ended ``over_s`` after the next deadline."""
        c = self.counters
        c.overruns += 1
        c.skipped_periods += skipped
        if c.overruns <= _OVERRUN_LOG_FIRST or c.overruns % _OVERRUN_LOG_EVERY == 0:
            log.warning("period overrun at step %d: ended %.1f ms after the next deadline "
                        "(woke %.1f ms late, worked %.1f ms, T = %.1f ms), %d period(s) "
                        "skipped; %d overruns so far", self.slam.step_count, 1e3 * over_s,
                        1e3 * late_s, 1e3 * work_s, 1e3 * self.cfg.loop.period_s, skipped,
                        c.overruns)
        self._record({"t": "event", "k": self.slam.step_count, "event": "overrun",
                      "late_ms": 1e3 * late_s, "work_ms": 1e3 * work_s,
                      "over_ms": 1e3 * over_s, "skipped": skipped})

    def _period(self, late_s: float) -> tuple[StepReport, float] | None:
        """One period; (step report, serial I/O time) when a filter step was made."""
        cfg, link = self.cfg, self.link
        now = self.clock.monotonic()
        try:
            if link.needs_bring_up:
                if self.state in ("waiting", "lost") and now < self._next_attempt:
                    if self.state == "lost":
                        self.counters.missed_periods += 1  # frozen until the next attempt
                    return None
                self._next_attempt = now + cfg.loop.reconnect_interval_s
                if not link.bring_up():
                    self._missed("bring-up failed")
                    return None
            obs = link.sense()
            if obs.counts is None:
                self._missed("no encoder reading")
                return None
            self._link_up(obs)
            return self._step(obs, late_s)
        finally:
            self._notify_alive()

    def _link_up(self, obs: Observation) -> None:
        """State transitions on a period with encoder counts."""
        assert obs.counts is not None
        self._failed_in_row = 0
        if self.state == "waiting":
            self._first_contact(obs.counts)
        elif self.state == "lost":
            self.state = "running"
            self._after_outage = True
            log.warning("%s: robot back after %.1f s", self.cfg.robot_id,
                        self.clock.monotonic() - self._lost_since)
            self._record({"t": "event", "k": self.slam.step_count, "event": "reconnected"})
            self.notifier.status(f"running: reconnected at step {self.slam.step_count}")

    def _first_contact(self, counts: tuple[int, int]) -> None:
        cfg, link = self.cfg, self.link
        mpc = link.metres_per_count
        if not math.isclose(mpc, cfg.slam.metres_per_count, rel_tol=1e-6):
            log.warning("[slam] metres_per_count = %.6g m but firmware %s counts %.6g m: set "
                        "it in [slam] for the right quantisation noise", cfg.slam.metres_per_count,
                        link.driver.firmware if link.driver else "?", mpc)
        self.odometry = Odometry(mpc, cfg.safety.odometry_jump_m)
        reason = "start"
        if self._resume_counts is not None:
            self.odometry.rebase(self._resume_counts)
            reason = "resume"
            if self.odometry.is_jump(counts):
                log.warning("%s: encoder counts moved more than %.2f m since the snapshot: "
                            "taken as a counter reset", cfg.robot_id, cfg.safety.odometry_jump_m)
                self.counters.odometry_resets += 1
                self.odometry.rebase(counts)
                reason = "reset at resume"
        else:
            self.odometry.rebase(counts)
        self._record_baseline(reason)
        self.state = "running"
        log.info("%s: robot up on %s (firmware %s)", cfg.robot_id, cfg.serial.url,
                 link.driver.firmware if link.driver else "?")
        self.notifier.status(f"running: step {self.slam.step_count}")

    def _missed(self, why: str) -> None:
        if self.state == "waiting":
            self._still_waiting(why)
            return
        self.counters.missed_periods += 1
        self._failed_in_row += 1
        if self.state == "running" and self._failed_in_row >= self.cfg.loop.lost_after_periods:
            self.state = "lost"
            self.counters.lost_events += 1
            self._lost_since = self.clock.monotonic()
            log.warning("%s: robot lost after %d periods without encoder readings (%s; %s); "
                        "filter frozen at step %d", self.cfg.robot_id, self._failed_in_row, why,
                        self.link.last_error, self.slam.step_count)
            self._record({"t": "event", "k": self.slam.step_count, "event": "lost",
                          "error": self.link.last_error})
            self.notifier.status(f"lost: {self.link.last_error}")
            self.link.stop()  # if the robot still listens at all

    def _still_waiting(self, why: str) -> None:
        """Say why the daemon waits: at INFO, once per change of reason (not every retry)."""
        url = self.cfg.serial.url
        reason = self.link.last_reason or why
        if reason == self.waiting_reason:
            return
        self.waiting_reason = reason
        log.info("%s: waiting for %s: %s (retrying every %g s)", self.cfg.robot_id, url, reason,
                 self.cfg.loop.reconnect_interval_s)
        self.notifier.status(f"waiting for {url}: {reason}")

    def _step(self, obs: Observation, late_s: float) -> tuple[StepReport, float]:
        cfg, slam, odo = self.cfg, self.slam, self.odometry
        assert obs.counts is not None and odo is not None
        after_outage, self._after_outage = self._after_outage, False
        if odo.is_jump(obs.counts) or (after_outage and odo.looks_reset(obs.counts)):
            log.warning("%s: encoder counter reset at step %d (a jump beyond %.2f m, or back "
                        "to zero after an outage): re-based", cfg.robot_id,
                        slam.step_count + 1, cfg.safety.odometry_jump_m)
            self.counters.odometry_resets += 1
            odo.rebase(obs.counts)
            self._record_baseline("counter reset")
        dl, dr = odo.advance(obs.counts)
        fix = self._to_range_time(obs, dl, dr)
        self._consistent = False
        later = obs.later_echoes_m if slam.config.later_echoes else None
        rep: StepReport = slam.step(dl + fix[0], dr + fix[1], obs.ranges_m, later)
        self.last_ranges_m = obs.ranges_m
        self._consistent = True
        cmd = self.plan.command(self._plan_row(), obs.ranges_m)
        was_active = self.guard.active
        cmd = self.guard.apply(cmd, obs.ir_m)
        if self.guard.active and not was_active:
            self.counters.ir_overrides += 1
            self._record({"t": "event", "k": slam.step_count, "event": "ir-override",
                          "nearest_m": self.guard.nearest_m})
        t0 = self.clock.monotonic()
        sent = self.link.command(cmd.left_mps, cmd.right_mps)
        io_s = obs.io_s + self.clock.monotonic() - t0
        if not sent:
            self.counters.command_failures += 1
        self.last_command = cmd
        # "enc", "us" (and "us2") are what the replay uses (exact); the rest is for people
        ir = None if obs.ir_m is None else [
            None if v is None else round(v, 4) for v in finite_or_none(obs.ir_m)]
        record = {"t": "step", "k": slam.step_count, "ts": round(time.time(), 3),
                  "enc": list(obs.counts), "us": finite_or_none(obs.ranges_m), "ir": ir,
                  "cmd": [cmd.left_mps, cmd.right_mps], "src": cmd.source, "sent": sent,
                  "io_ms": round(1e3 * io_s, 3), "late_ms": round(1e3 * late_s, 3)}
        if fix != (0.0, 0.0):
            record["fix"] = list(fix)  # added to the encoder increments (m); the replay does too
        if later is not None:
            record["us2"] = [finite_or_none(row) for row in later]
        self._record(record)
        for key, value in (("io", io_s), ("predict", rep.predict_s), ("update", rep.update_s),
                           ("extraction", rep.extraction_s)):
            self._timing[key].add(value)
        if self.team is not None:  # rendezvous traffic, never blocking (poll with timeout 0)
            # the step's pose is stamped with its time (the ranges'), for detections' times
            # on a coordinated simulated clock: only what teammates sent in earlier periods
            # (received before this period was released), so the same in every run
            released = getattr(self.clock, "released_wall_s", math.inf)
            for record in self.team.service(
                    self.slam, pose_time_s=self._pose_at_s, pose_window_s=obs.counts_window_s,
                    received_before_s=released if math.isfinite(released) else None).records:
                self._record(record)
        if slam.step_count % cfg.state.snapshot_every == 0:
            self._snapshot()
        self._check_limits()
        return rep, io_s

    def _to_range_time(self, obs: Observation, dl_m: float, dr_m: float
                       ) -> tuple[float, float]:
        """Correction (m, per wheel) that moves the step's odometry from the time of the
        encoder reading to the mean time of the range readings.

        The ranges are read after the encoders (retries and a loaded CPU make that tens of
        ms, and a time-scaled emulator multiplies it); the filter places every echo from the
        step's pose.  So each step drives on, by the step's own wheel rate, to the mean
        range time, and the next step takes that extrapolation back: the corrections sum to
        zero and the odometry keeps every count."""
        previous, self._counts_at_s = self._counts_at_s, obs.counts_at_s
        carried, ahead = self._lag_motion_m, (0.0, 0.0)
        read = obs.ranges_at_s[np.isfinite(obs.ranges_at_s)]
        if (previous is not None and obs.counts_at_s is not None and read.size
                and obs.counts_at_s > previous):
            self._pose_at_s = float(read.mean())
            share = max(0.0, self._pose_at_s - obs.counts_at_s) / (obs.counts_at_s - previous)
            ahead = (dl_m * share, dr_m * share)
        else:
            self._pose_at_s = obs.counts_at_s
        self._lag_motion_m = ahead
        return (ahead[0] - carried[0], ahead[1] - carried[1])

    def _plan_row(self) -> int:
        """The plan's row for the step just taken: one per period since the start."""
        skipped = self._base_counters.get("plan_skipped_periods", 0) \
            + self.counters.plan_skipped_periods
        return self.slam.step_count - 1 + skipped

    def _check_limits(self) -> None:
        cfg, step = self.cfg, self.slam.step_count
        if cfg.loop.max_steps and step >= cfg.loop.max_steps:
            self.request_stop(f"max_steps ({cfg.loop.max_steps}) reached")
        elif cfg.motion.at_end == "exit" and step and self.plan.finished(max(self._plan_row(), 0)):
            self.request_stop("plan finished")

    # ------------------------------------------------------------------ records and state
    def _record(self, record: dict[str, Any]) -> None:
        if self.steplog is None:
            return
        try:
            self.steplog.write(record)
        except OSError as err:  # a full disk: the loop goes on, the robot stops (below)
            self.counters.steplog_failures += 1
            self._steplog_failures_in_row += 1
            if self._steplog_failures_in_row == 1:
                log.error("%s: step log write failed: %s", self.store.steplog_path, err)
            limit = self.cfg.state.max_snapshot_failures
            if limit and self._steplog_failures_in_row >= limit and self.stop_reason is None:
                self.request_stop(f"{self._steplog_failures_in_row} step log writes in a row "
                                  f"failed ({err.strerror or err})")
            return
        self._steplog_failures_in_row = 0

    def _record_baseline(self, reason: str) -> None:
        self._lag_motion_m = (0.0, 0.0)  # counts re-based: nothing to take back
        assert self.odometry is not None and self.odometry.counts is not None
        self._record({"t": "baseline", "k": self.slam.step_count,
                      "counts": list(self.odometry.counts),
                      "mpc": self.odometry.metres_per_count, "reason": reason})

    def counter_totals(self) -> dict[str, int]:
        """Counters over every session of this map (as of its last snapshot) plus this one."""
        # vars(), not asdict(): the counters are plain ints, and asdict's deep copy was a
        # noticeable part of writing status.json every period
        current = {**self.link.counters(), **vars(self.counters)}
        keys = set(current) | set(self._base_counters)
        return {k: self._base_counters.get(k, 0) + current.get(k, 0) for k in sorted(keys)}

    def _snapshot(self) -> None:
        """Snapshot of the current step: log record and fsync first, then the file."""
        if self.odometry is None or self.odometry.counts is None:
            return  # never connected this session: the snapshot on disk is still current
        slam = self.slam
        meta = {"step": slam.step_count, "counts": list(self.odometry.counts),
                "mpc": self.odometry.metres_per_count, "counters": self.counter_totals(),
                "session": self.session, "written_unix": time.time()}
        try:
            data, digest = self.store.encode(slam, meta)
            if self.steplog is not None:  # not through _record: no record, no snapshot
                self.steplog.write({"t": "snapshot", "k": slam.step_count, "digest": digest})
                self.steplog.sync()
            self.store.write(data)
        except OSError as err:
            self._snapshot_failed(err)
            return
        self._snapshot_failures_in_row = 0
        self._last_snapshot_step = slam.step_count
        self._last_snapshot_unix = meta["written_unix"]

    def _snapshot_failed(self, err: OSError) -> None:
        """Count a failed snapshot; after ``max_snapshot_failures`` in a row, stop: the map
        could no longer be resumed from anything recent."""
        self.counters.snapshot_failures += 1
        self._snapshot_failures_in_row += 1
        self._snapshot_error = f"step {self.slam.step_count}: {err.strerror or err}"
        limit = self.cfg.state.max_snapshot_failures
        log.error("%s: snapshot of step %d failed (%d in a row%s): %s", self.cfg.robot_id,
                  self.slam.step_count, self._snapshot_failures_in_row,
                  f", stopping at {limit}" if limit else "", err)
        if limit and self._snapshot_failures_in_row >= limit and self.stop_reason is None:
            self.request_stop(f"{self._snapshot_failures_in_row} snapshots in a row failed "
                              f"({err.strerror or err})")

    def _notify_alive(self) -> None:
        if self.notifier.watchdog_s is not None:
            self.notifier.watchdog()
        now = self.clock.monotonic()
        if now - self._last_status_note >= 10.0 and self.state == "running":
            self._last_status_note = now
            self.notifier.status(f"running: step {self.slam.step_count}, "
                                 f"{self.slam.landmarks.count} landmarks, "
                                 f"{self.counters.overruns} overruns")
        if self._status_due(now):
            self._write_status()

    def _status_key(self) -> tuple[Any, ...]:
        """What a reader of status.json must see at once when it changes."""
        return (self.state, self.waiting_reason, self.stop_reason,
                self._snapshot_failures_in_row, self._status_error)

    def _status_due(self, now_s: float) -> bool:
        """status.json is rewritten when its state changes, else every ``status_interval_s``
        of the loop clock (its temp file and rename were the largest part of a period's
        logging; ``is_live`` allows for the interval, which the file states)."""
        return (now_s - self._status_at_s >= self.cfg.state.status_interval_s
                or self._status_key() != self._status_said)

    def status(self) -> dict[str, Any]:
        """The status document (see :mod:`firmware_bridge.daemon.status`)."""
        slam, cfg = self.slam, self.cfg
        pose, cov = slam.ekf.pose, slam.ekf.pose_cov
        std = [math.sqrt(max(v, 0.0)) for v in cov.diagonal().tolist()]
        totals = self.counter_totals()
        link = {k: totals.get(k, 0) for k in (
            "commands", "retries", "timeouts", "protocol_errors", "discarded_lines",
            "stale_bytes", "rejected", "connection_errors", "reconnects", "failed_calls",
            "missed_periods", "lost_events", "open_failures", "bring_ups", "command_failures")}
        link.update(state="up" if self.state == "running" else self.state, url=cfg.serial.url,
                    last_error=self.link.last_error)
        timing: dict[str, Any] = {f"{k}_ms": v.summary() for k, v in self._timing.items()}
        timing.update(overruns=totals.get("overruns", 0),
                      skipped_periods=totals.get("skipped_periods", 0),
                      late_ms_max=1e3 * self._late_max_s)
        near = self.guard.nearest_m
        return {
            "format": STATUS_FORMAT, "version": STATUS_VERSION, "robot_id": cfg.robot_id,
            "pid": os.getpid(), "updated_unix": time.time(), "state": self.state,
            "stop_reason": self.stop_reason, "period_s": cfg.loop.period_s,
            "status_interval_s": cfg.state.status_interval_s,
            "waiting_for": self.waiting_reason if self.state == "waiting" else None,
            "step": slam.step_count, "session": self.session,
            "resumed_from_step": self.resumed_from,
            "pose": {"x_m": float(pose[0]), "y_m": float(pose[1]),
                     "theta_deg": math.degrees(float(pose[2])),
                     "std": [std[0], std[1], math.degrees(std[2])]},
            "landmarks": slam.landmarks.count, "clusters": slam.clusters.n_active,
            "confirmed_landmarks": int(np.count_nonzero(
                slam.landmarks.confirmed[:slam.landmarks.count])),
            "consistency": slam.consistency.summary().as_dict(),
            "timing": timing, "link": link,
            "safety": {"ir_override": self.guard.active,
                       "ir_overrides": totals.get("ir_overrides", 0),
                       "nearest_ir_m": near if math.isfinite(near) else None},
            "command": {"left_mps": self.last_command.left_mps,
                        "right_mps": self.last_command.right_mps,
                        "source": self.last_command.source},
            "snapshot": {"step": self._last_snapshot_step,
                         "written_unix": self._last_snapshot_unix,
                         "failures": totals.get("snapshot_failures", 0),
                         "failures_in_row": self._snapshot_failures_in_row,
                         "last_error": self._snapshot_error},
            "counters": totals,
            "team": self.team.status() if self.team is not None else None,
        }

    def _write_status(self) -> None:
        self._status_at_s = self.clock.monotonic()
        try:
            write_status(self.store.status_path, self.status())
        except OSError as err:  # said once (journal and STATUS=), not every period
            problem = f"{self.store.status_path} not updated: {err.strerror or err}"
            if problem != self._status_error:
                log.error("%s", problem)
                self.notifier.status(f"{self.state}: {problem}")
            self._status_error = problem
        else:
            if self._status_error is not None:
                log.warning("%s written again", self.store.status_path)
                self._status_error = None
        self._status_said = self._status_key()

    # ------------------------------------------------------------------ shutdown
    def _emergency_stop(self) -> bool:
        """Stop the wheels whatever state the link is in (one attempt to open it)."""
        return self.link.open() and self.link.stop()

    def _shutdown(self) -> None:
        reason = self.stop_reason or "error"
        self.stop_reason = reason
        self.state = "stopping"
        stopped = self._emergency_stop()
        self.last_command = STOP
        log.info("%s: stopping (%s); wheels %s", self.cfg.robot_id, reason,
                 "stopped" if stopped else "NOT confirmed stopped (link down)")
        self.notifier.stopping(f"stopping: {reason}")
        if not self._consistent:
            log.error("%s: the last filter step did not complete: no final snapshot (the one "
                      "of step %s stays)", self.cfg.robot_id, self._last_snapshot_step)
        elif self._opened:
            self._snapshot()  # also when no step was made since: the counters changed
        try:
            self._record({"t": "end", "k": self.slam.step_count, "reason": reason,
                          "wheels_stopped": stopped})
        except OSError as err:
            log.error("step log: %s", err)
        self.state = "stopped"
        if self._opened:
            self._write_status()
        self._close_files()

    def _close_files(self) -> None:
        self.link.close()
        if self.team is not None:
            self.team.close()
        if self.steplog is not None:
            try:
                self.steplog.close()
            except OSError as err:
                log.error("step log: %s", err)
        self.store.close()
        self.notifier.close()
        if isinstance(self.clock, WakeableClock) and self._own_clock:
            self.clock.close()
