"""The team link beside a robot's control loop: one call per period.

::

    hook = TeamHook.from_config(team_cfg)       # TeamLinkConfig ([team] table)
    hook.open()                                 # joins the network, starts Zenoh threads
    ...every period, right after slam.step():
    report = hook.service(slam, pose_time_s=t)  # never blocks: polls with timeout 0
                                                # t: when the step's encoders were read
    for record in report.records: steplog.write(record)
    ...
    hook.close()

:meth:`TeamHook.service` drains what the link verified since the last period (detections
of teammates, Hellos, MapDeltas, Acks, presence changes), runs the rendezvous state machine
(:mod:`firmware_bridge.teamlink.rendezvous`) on the caller's thread -- the only thread that
touches the filter -- and sends what it answers.  A received MapDelta is integrated over
the following calls, a bounded slice of CPU each (``RendezvousConfig.integration_slice_s``,
counted from the start of the call: what the call spent receiving counts against it),
and merged in one of them, all or nothing; ``slam`` is updated in place, so the caller's
reference stays valid.

Detections and the pose of their time: every service call records the step's pose with its
time (``pose_time_s``, the caller's monotonic clock, kept on the wall clock detections are
stamped with) in a :class:`~slam_core.pose_history.PoseHistory`.  A detection is paired
with the pose interpolated to its ``time_s``; one taken after the newest step waits for the
next step (:data:`~slam_core.pose_history.NOT_YET`).  Refused, and counted in
:class:`DetectionCounters`: detections older than the history, stamped more than
``max_future_s`` ahead of our wall clock, or falling in a gap of the step sequence.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

import numpy as np

from firmware_bridge.teamlink.config import TeamLinkConfig, Topic
from firmware_bridge.teamlink.detection import PeerDetection
from firmware_bridge.teamlink.errors import TeamLinkError
from firmware_bridge.teamlink.link import Presence, Received, TeamLink
from firmware_bridge.teamlink.rendezvous import (
    Outgoing,
    Rendezvous,
    RendezvousConfig,
    SessionEnd,
)
from slam_core.pose_history import GAP, NOT_YET, TOO_OLD, PoseAt, PoseHistory, PoseLookupError
from slam_core.slam import PolySlam

Pairing = Literal["detection-time", "latest-step"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class HookReport:
    """What one :meth:`TeamHook.service` call did."""

    processed: int
    """Items taken from the link (messages, detections, presence changes)."""
    sent: int
    ended: tuple[SessionEnd, ...]
    """Sessions that ended in this call (merges are those with ``delta_applied``)."""
    records: tuple[dict[str, Any], ...]
    """Step-log event records, one per ended session."""
    service_s: float
    """Time spent in the call (s)."""


@dataclass
class DetectionCounters:
    """What became of our detector's detections (status.json ``team.detections``)."""

    paired: int = 0
    """Handed to the rendezvous with our pose at their time."""
    too_old: int = 0
    """Older than the pose history (or than ``detection_max_age_s`` without one)."""
    future: int = 0
    """Stamped more than ``max_future_s`` after our wall clock."""
    gap: int = 0
    """In a gap between steps longer than the history's ``max_gap_s`` (robot lost)."""
    waiting: int = 0
    """Taken after the newest step: waiting for the next one (a gauge, not a total)."""


class TeamHook:
    """Team link + rendezvous sessions, serviced from the control loop.

    Parameters
    ----------
    link
        An (unopened or opened) :class:`TeamLink` of this robot.
    rendezvous
        The session state machine; default with :class:`RendezvousConfig` defaults.
    max_items
        Most items handled per call (the rest wait for the next period), bounding the
        call's duration.
    poses
        The history detections are paired from, fed by :meth:`service`'s ``pose_time_s``.
        ``None``: each detection is paired with the filter's latest pose when it is
        handled (a detector synchronous with the step; tests of the protocol).
    detection_max_age_s
        Without ``poses``: detections older than this (by our wall clock) are refused.
    max_future_s
        Detections stamped further than this ahead of our wall clock are refused (a
        detector's clock that is off).
    pairing
        ``detection-time`` (the pose interpolated to the detection's time), or
        ``latest-step``: the pose of the newest step, whatever the detection's time (the
        behaviour before the pose history, kept to measure what it costs).
    """

    def __init__(self, link: TeamLink, rendezvous: Rendezvous | None = None, *,
                 max_items: int = 256, poses: PoseHistory | None = None,
                 detection_max_age_s: float = 1.0, max_future_s: float = 0.5,
                 pairing: Pairing = "detection-time",
                 clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time) -> None:
        if pairing not in ("detection-time", "latest-step"):
            raise ValueError(f"pairing must be detection-time or latest-step, got {pairing!r}")
        self.link = link
        self.rendezvous = rendezvous or Rendezvous(link.robot_id)
        self.max_items = max_items
        self.poses = poses
        self.detection_max_age_s = detection_max_age_s
        self.max_future_s = max_future_s
        self.pairing = pairing
        self.clock, self.wall_clock = clock, wall_clock
        self.detections = DetectionCounters()
        self.send_failures = 0
        self.merges = 0
        self._local: deque[PeerDetection] = deque()
        self._waiting: deque[PeerDetection] = deque()
        self._held: deque[Received | Presence] = deque()  # polled, for a later call
        self._max_waiting = 256

    @classmethod
    def from_config(cls, config: TeamLinkConfig, rendezvous: RendezvousConfig | None = None,
                    *, poses: PoseHistory | None = None, pairing: Pairing = "detection-time",
                    clock: Callable[[], float] = time.monotonic,
                    wall_clock: Callable[[], float] = time.time,
                    cpu_clock: Callable[[], float] = time.thread_time,
                    **link_kwargs: Any) -> TeamHook:
        """A hook with a new link and a pose history (default :class:`PoseHistory`);
        raises ``TeamKeyError`` for an unusable key file.  ``clock`` and ``wall_clock`` are
        the hook's (the rendezvous' timing, the detections' and poses' stamps), not the
        link's (envelope times); ``cpu_clock`` measures the integration slices."""
        link = TeamLink(config, **link_kwargs)
        return cls(link, Rendezvous(config.robot_id, rendezvous, cpu_clock=cpu_clock),
                   poses=poses if poses is not None else PoseHistory(), pairing=pairing,
                   clock=clock, wall_clock=wall_clock)

    def open(self) -> TeamHook:
        self.link.open()
        return self

    def close(self) -> None:
        """Leave the team network.  Idempotent; open sessions end with the process."""
        self.link.close()

    def __enter__(self) -> TeamHook:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def local_detection(self, det: PeerDetection) -> None:
        """A detection from a detector in this process (handled at the next service)."""
        self._local.append(det)

    def service(self, slam: PolySlam, now_s: float | None = None, *,
                pose_time_s: float | None = None, pose_window_s: float = 0.0,
                received_before_s: float | None = None) -> HookReport:
        """Handle everything received since the last call; never waits for the network.

        ``pose_time_s``: when the step whose pose ``slam`` now holds read its encoders
        (this hook's monotonic clock), ``pose_window_s`` how long that reading took (the
        instant is somewhere inside it).  Recorded in :attr:`poses`.
        ``received_before_s``: handle only what the link received before this instant of
        its clock, the rest at a later call (on simulated time: what teammates sent in
        earlier periods, not what they send in this one as we run).
        """
        t0 = time.perf_counter()
        cpu0 = self.rendezvous.cpu_clock()  # the slice budget covers the whole call's work
        now = self.clock() if now_s is None else now_s
        if self.poses is not None and pose_time_s is not None:
            # on the wall clock, as the detections: this step's offset between the two
            wall_s = pose_time_s + (self.wall_clock() - self.clock())
            self.poses.add(wall_s, slam.ekf.pose, slam.ekf.pose_cov,
                           time_std_s=pose_window_s / 12**0.5)  # uniform over the window
        rdv = self.rendezvous
        processed = sent = 0
        for _ in range(len(self._waiting)):
            sent += self._send(self._detected(slam, self._waiting.popleft(), now))
        while self._local:
            sent += self._send(self._detected(slam, self._local.popleft(), now))
        while processed < self.max_items:
            item = self._held.popleft() if self._held else self.link.poll(0.0)
            if item is None:
                break
            if received_before_s is not None and received_before_s <= (
                    item.at_s if isinstance(item, Presence) else item.received_s):
                self._held.appendleft(item)  # and what came after it
                break
            processed += 1
            if isinstance(item, Presence):
                rdv.on_presence(item.robot, item.alive, now)
            else:
                sent += self._send(self._handle(slam, item, now))
        self.detections.waiting = len(self._waiting)
        # received MapDeltas: a slice per period, what this call did so far included
        sent += self._send(rdv.work(slam, now, cpu_start_s=cpu0))
        rdv.tick(now)
        ended = tuple(rdv.take_ended())
        self.merges += sum(e.delta_applied for e in ended)
        records = tuple(self._record(slam, e) for e in ended)
        return HookReport(processed=processed, sent=sent, ended=ended, records=records,
                          service_s=time.perf_counter() - t0)

    def status(self) -> dict[str, Any]:
        """For status.json: link counters, who is there, per-peer traffic and sessions."""
        traffic = self.link.traffic()
        peers = sorted(set(traffic) | set(self.rendezvous.stats))
        return {
            "team": self.link.config.team,
            "robot": self.link.robot_id,
            "alive": sorted(self.link.alive_peers()),
            "counters": asdict(self.link.counters()),
            "merges": self.merges,
            "detections": asdict(self.detections),
            "send_failures": self.send_failures,
            "open_sessions": sorted(self.rendezvous.sessions),
            "plausibility": self.rendezvous.screen.status(self.clock()),
            "peers": {p: {"link": asdict(traffic[p]) if p in traffic else None,
                          "rendezvous": asdict(self.rendezvous.stats[p])
                          if p in self.rendezvous.stats else None} for p in peers},
        }

    # ------------------------------------------------------------------ internals
    def _handle(self, slam: PolySlam, item: Received, now: float) -> list[Outgoing]:
        if item.topic is Topic.DETECTIONS:
            det = item.message
            assert isinstance(det, PeerDetection)
            if det.robot != self.link.robot_id:
                return []
            return self._detected(slam, det, now)
        assert not isinstance(item.message, PeerDetection)
        return self.rendezvous.on_message(slam, item.message, now)

    def _detected(self, slam: PolySlam, det: PeerDetection, now: float) -> list[Outgoing]:
        """One of our detections: refused, kept for the next step, or paired with our pose."""
        counts = self.detections
        wall = self.wall_clock()
        if det.time_s > wall + self.max_future_s:
            counts.future += 1
            return []
        at: PoseAt | None = None
        if self.poses is None:
            if wall - det.time_s > self.detection_max_age_s:
                counts.too_old += 1
                return []
        elif self.pairing == "latest-step":
            newest = self.poses.newest_s
            if newest is None:
                counts.too_old += 1
                return []
            at = replace(self.poses.at(newest), time_s=det.time_s)
        else:
            try:
                at = self.poses.at(det.time_s)
            except PoseLookupError as err:
                if err.reason == NOT_YET:
                    if len(self._waiting) >= self._max_waiting:
                        self._waiting.popleft()
                        counts.too_old += 1
                    self._waiting.append(det)
                    return []
                if err.reason == TOO_OLD:
                    counts.too_old += 1
                else:
                    assert err.reason == GAP
                    counts.gap += 1
                return []
        counts.paired += 1
        return self.rendezvous.on_detection(slam, det, now, at)

    def _send(self, outgoing: list[Outgoing]) -> int:
        sent = 0
        for out in outgoing:
            try:
                self.link.send(out.topic, out.message, to=out.to)
                sent += 1
            except TeamLinkError as err:  # the session times out and the map stays as is
                self.send_failures += 1
                log.warning("team link: sending %s to %s failed: %s", out.topic.value, out.to,
                            err)
        return sent

    @staticmethod
    def _record(slam: PolySlam, end: SessionEnd) -> dict[str, Any]:
        rep = end.report
        timing: dict[str, Any] = {}
        if end.transform is not None:  # T_peer0,own0 from the detections, before alignment
            tf = end.transform
            timing = {"transform": [round(float(v), 6) for v in tf.pose],
                      "transform_std": [round(float(v), 6)
                                        for v in np.sqrt(np.maximum(np.diag(tf.cov), 0.0))]}
        if end.pair_dt_s is not None:
            timing["pair_dt_ms"] = round(1e3 * end.pair_dt_s, 3)
        if end.pose_gap_s is not None:
            timing["pose_gap_ms"] = round(1e3 * end.pose_gap_s, 3)
        return {"t": "event", "k": slam.step_count, "event": "rendezvous", "peer": end.peer,
                "outcome": end.outcome, "applied": end.delta_applied, "acked": end.delta_acked,
                "received": rep.received if rep else 0, "merged": rep.merged if rep else 0,
                "created": rep.created if rep else 0,
                "duration_ms": round(1e3 * (end.ended_s - end.started_s), 3),
                "copy_ms": round(1e3 * end.copy_s, 3),
                "integrate_ms": round(1e3 * end.integrate_s, 3),
                "integrate_calls": end.integrate_calls, **timing}
