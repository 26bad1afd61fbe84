"""The team link beside a robot's control loop: one call per period.

::

    hook = TeamHook.from_config(team_cfg)       # TeamLinkConfig ([team] table)
    hook.open()                                 # joins the network, starts Zenoh threads
    ...every period, right after slam.step():
    report = hook.service(slam)                 # never blocks: polls with timeout 0
    for record in report.records: steplog.write(record)
    ...
    hook.close()

:meth:`TeamHook.service` drains what the link verified since the last period (detections
of teammates, Hellos, MapDeltas, Acks, presence changes), runs the rendezvous state machine
(:mod:`firmware_bridge.teamlink.rendezvous`) on the caller's thread -- the only thread that
touches the filter -- and sends what it answers.  A received MapDelta is merged inside that
call, all or nothing; ``slam`` is updated in place, so the caller's reference stays valid.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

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
from slam_core.slam import PolySlam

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
    detection_max_age_s
        Detections whose timestamp is further than this from our wall clock are ignored
        (a stalled detector, a clock off).
    """

    def __init__(self, link: TeamLink, rendezvous: Rendezvous | None = None, *,
                 max_items: int = 256, detection_max_age_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.link = link
        self.rendezvous = rendezvous or Rendezvous(link.robot_id)
        self.max_items = max_items
        self.detection_max_age_s = detection_max_age_s
        self.clock, self.wall_clock = clock, wall_clock
        self.stale_detections = 0
        self.send_failures = 0
        self.merges = 0
        self._local: deque[PeerDetection] = deque()

    @classmethod
    def from_config(cls, config: TeamLinkConfig, rendezvous: RendezvousConfig | None = None,
                    **link_kwargs: Any) -> TeamHook:
        """A hook with a new link (raises ``TeamKeyError`` for an unusable key file)."""
        link = TeamLink(config, **link_kwargs)
        return cls(link, Rendezvous(config.robot_id, rendezvous))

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

    def service(self, slam: PolySlam, now_s: float | None = None) -> HookReport:
        """Handle everything received since the last call; never waits for the network."""
        t0 = time.perf_counter()
        now = self.clock() if now_s is None else now_s
        rdv = self.rendezvous
        processed = sent = 0
        while self._local:
            sent += self._send(rdv.on_detection(slam, self._local.popleft(), now))
        while processed < self.max_items:
            item = self.link.poll(0.0)
            if item is None:
                break
            processed += 1
            if isinstance(item, Presence):
                rdv.on_presence(item.robot, item.alive, now)
            else:
                sent += self._send(self._handle(slam, item, now))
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
            "stale_detections": self.stale_detections,
            "send_failures": self.send_failures,
            "open_sessions": sorted(self.rendezvous.sessions),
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
            if abs(self.wall_clock() - det.time_s) > self.detection_max_age_s:
                self.stale_detections += 1
                return []
            return self.rendezvous.on_detection(slam, det, now)
        assert not isinstance(item.message, PeerDetection)
        return self.rendezvous.on_message(slam, item.message, now)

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
        return {"t": "event", "k": slam.step_count, "event": "rendezvous", "peer": end.peer,
                "outcome": end.outcome, "applied": end.delta_applied, "acked": end.delta_acked,
                "received": rep.received if rep else 0, "merged": rep.merged if rep else 0,
                "created": rep.created if rep else 0,
                "duration_ms": round(1e3 * (end.ended_s - end.started_s), 3),
                "copy_ms": round(1e3 * end.copy_s, 3),
                "integrate_ms": round(1e3 * end.integrate_s, 3)}
