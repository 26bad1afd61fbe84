"""Rendezvous sessions between this robot and its teammates: a state machine, no I/O.

The exchange is the one of :mod:`firmware_bridge.team_simulation`, spread over time and
messages.  Per peer P, one session at a time::

    our detection of P (new contact)         Hello from P, and a fresh detection of P
              │ send Hello(P)                            │ send Hello(P)
              ▼                                          ▼
    ┌────────────────────── session open: own Hello sent ─────────────────────────┐
    │  P's Hello arrives     -> send MapDelta (new/changed since the last Ack of P),│
    │                           taken before our map changes                      │
    │  P's MapDelta answering our Hello -> screened, integrated (over several      │
    │                           periods, see below), applied at once; send Ack     │
    │  P's Ack of our MapDelta -> ledger updated (those polynomials count as sent) │
    └── both done: "completed"      timeout / P's liveliness token gone: aborted ──┘

Atomicity: a received MapDelta is the unit.  Its integration is prepared in bounded
units of work (:class:`slam_core.team.exchange.DeltaIntegration`: per entry its chain,
overlaps and refit; the alignment), about ``integration_slice_s`` of CPU per
:meth:`Rendezvous.work` call (one per control period), reading the live filter; then, in
a call of its own, it is applied to a deep copy of the filter and the copy replaces the
filter's state.  Until then the map is exactly what it was.  A peer that vanishes, stalls
or starts over before its MapDelta is applied therefore leaves the map untouched (the
prepared work is thrown away), and an exception inside the integration (a bug, a
numerical failure) does too.  Our own delta counts as delivered only on P's Ack, sent
after the apply; otherwise it is sent again at the next rendezvous.  Once both deltas are
out, a session waits ``integration_timeout_s`` (not ``timeout_s``) for the two
integrations and the Ack.

The caller feeds events and sends what comes back (:class:`Outgoing`); time is passed in
(``now_s``, monotonic seconds), so tests need no sleeps.

Poses at the detection's time.  Each detection comes with our pose at the instant it was
taken (:class:`slam_core.pose_history.PoseAt`, interpolated between the steps around it
by the caller), and our Hello carries that pose, its covariance (interpolation uncertainty
included) and the detection's time.  The transform pairs the peer's Hello with our own
detection of the peer taken nearest to the Hello's time (a detector that sees both robots
at once, such as ``mock-world``, stamps both directions alike: the pair is exact; two
cameras are at most half a frame apart), each with its own robot's pose at that instant.
Our pose's interpolation uncertainty, which our filter does not hold, goes into the
integration as an equivalent term of the peer's pose covariance
(:func:`slam_core.team.transform.fold_into_peer_cov`).  The map is integrated with the
filter as it is now; its correlation with our current pose is approximated by that of the
pose at the detection (the odometry of the few steps between them is not undone).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import logging
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from firmware_bridge.teamlink.config import Topic
from firmware_bridge.teamlink.detection import PeerDetection
from firmware_bridge.teamlink.plausibility import DeltaScreen
from slam_core.pose_history import PoseAt
from slam_core.slam import PolySlam
from slam_core.team import wire
from slam_core.team.bounds import DeltaBounds
from slam_core.team.exchange import (
    DeltaIntegration,
    IntegrationReport,
    PeerLedger,
    map_delta_entries,
    mark_sent,
)
from slam_core.team.transform import FrameTransform, fold_into_peer_cov, frame_transform

log = logging.getLogger(__name__)

COMPLETED = "completed"
TIMEOUT = "timeout"
PEER_LOST = "peer-lost"
INTEGRATION_FAILED = "integration-failed"
SUPERSEDED = "superseded"


@dataclass(frozen=True)
class RendezvousConfig:
    """Timing and integration options (seconds on the caller's monotonic clock)."""

    timeout_s: float = 5.0
    """A session not completed this long after our Hello is aborted."""
    contact_gap_s: float = 2.0
    """Detections of a peer further apart than this belong to separate contacts; one
    completed exchange per contact (team_simulation: one per run of mutual detection)."""
    retry_after_s: float = 3.0
    """After an aborted session, still in contact, try again after this long."""
    detection_max_age_s: float = 1.0
    """A peer's Hello is answered only with a detection of it at most this old."""
    hello_max_age_s: float = 2.0
    """A peer's Hello waiting for our own detection of it expires after this long."""
    sightings_s: float = 5.0
    """Our detections of a peer are kept this long (detection time) to be paired with the
    time of the peer's Hello."""
    max_sag_m: float = 0.005
    align: bool = True
    trim_covered: bool = True
    """Passed to :class:`slam_core.team.exchange.DeltaIntegration`."""
    integration_slice_s: float | None = 0.003
    """This thread's CPU time spent per :meth:`Rendezvous.work` call preparing received
    MapDeltas (at least one unit of work; the apply gets a call of its own).  ``None``: a
    delta is integrated whole in the call it arrives in."""
    integration_timeout_s: float = 300.0
    """A session whose peer's MapDelta arrived ends this long after it (integration not
    applied or Ack missing: aborted as a timeout)."""

    def __post_init__(self) -> None:
        if self.integration_slice_s is not None and not self.integration_slice_s > 0:
            raise ValueError("integration_slice_s must be > 0 or None")
        if not self.integration_timeout_s > 0:
            raise ValueError("integration_timeout_s must be > 0")


@dataclass(frozen=True)
class Outgoing:
    """A message the caller must send: ``link.send(topic, message, to=to)``."""

    topic: Topic
    to: str
    message: wire.Hello | wire.MapDelta | wire.Ack


@dataclass
class PeerStats:
    """Team-wire traffic and sessions with one peer (frame bytes, without the envelope)."""

    messages_sent: int = 0
    wire_bytes_sent: int = 0
    messages_received: int = 0
    wire_bytes_received: int = 0
    entries_sent: int = 0
    """Polynomials in our MapDeltas that the peer acknowledged (not deferred)."""
    entries_deferred: int = 0
    """Polynomials of ours the peer deferred (over its budget): sent again next time."""
    entries_received: int = 0
    """Polynomials in the peer's MapDeltas that we integrated."""
    completed: int = 0
    aborted: int = 0
    stale: int = 0
    """MapDeltas and Acks that belonged to no open session (late, duplicated)."""


@dataclass(frozen=True)
class SessionEnd:
    """How one session ended."""

    peer: str
    outcome: str
    """``completed``, ``timeout``, ``peer-lost``, ``integration-failed`` or ``superseded``."""
    started_s: float
    ended_s: float
    delta_applied: bool
    """The peer's MapDelta is in our map (whole)."""
    delta_acked: bool
    """The peer acknowledged ours."""
    report: IntegrationReport | None
    copy_s: float
    """Time to deep-copy the filter before applying the delta (s)."""
    integrate_s: float
    """Time spent preparing and applying the delta, summed over its calls (s)."""
    transform: FrameTransform | None = None
    """The rendezvous transform from the detections (before any alignment), when made."""
    pair_dt_s: float | None = None
    """Our detection's time minus the peer's (the two paired in :attr:`transform`)."""
    pose_gap_s: float | None = None
    """Period our pose was interpolated across (0: a step's own pose)."""
    integrate_calls: int = 0
    """:meth:`Rendezvous.work` calls the integration was spread over (the apply's
    included; 0: integrated whole when it arrived, or nothing to integrate)."""


@dataclass(frozen=True)
class Sighting:
    """One of our detections of a peer with our pose at its time."""

    detection: PeerDetection
    at: PoseAt
    received_s: float
    """When it was handed to us (caller's monotonic clock)."""


def current_pose(slam: PolySlam, time_s: float) -> PoseAt:
    """The filter's latest pose as the pose at ``time_s`` (a detector synchronous with the
    step, as in team_simulation; nothing interpolated)."""
    zero = np.zeros((3, 3))
    return PoseAt(time_s, slam.ekf.pose.copy(), slam.ekf.pose_cov.copy(), zero, 0.0)


@dataclass
class _Session:
    peer: str
    started_s: float
    own_hello: wire.Hello
    """As the peer decodes it (float32 fields rounded), like team_simulation's ``hello_dst``."""
    sighting: Sighting
    peer_hello: wire.Hello | None = None
    sent_delta: wire.MapDelta | None = None
    pending_delta: wire.MapDelta | None = None
    acked: bool = False
    applied: bool = False
    report: IntegrationReport | None = None
    copy_s: float = 0.0
    integrate_s: float = 0.0
    transform: FrameTransform | None = None
    pair_dt_s: float | None = None
    pose_gap_s: float | None = None
    job: DeltaIntegration | None = None
    """The peer's accepted MapDelta being integrated (not yet applied)."""
    delta_at_s: float | None = None
    """When the peer's MapDelta was accepted."""
    integrate_calls: int = 0
    deferred: tuple[int, ...] = ()
    """Landmark ids of the peer's delta deferred by the screening (Ack.deferred)."""


def adopt(slam: PolySlam, trial: PolySlam) -> None:
    """Make ``slam`` the filter ``trial`` is, in place (attribute swap, O(1)).

    References to ``slam`` stay valid; references taken earlier to its parts
    (``slam.ekf``, ``slam.landmarks``) point to the old state afterwards.
    """
    vars(slam).update(vars(trial))


def slam_digest(slam: PolySlam) -> str:
    """SHA-256 over every array and scalar of the filter's state (equal digest = same map)."""
    h = hashlib.sha256()

    def feed(name: str, value: object) -> None:
        if isinstance(value, np.ndarray):
            h.update(f"{name}:{value.dtype}:{value.shape}:".encode())
            h.update(np.ascontiguousarray(value).tobytes())
        elif hasattr(value, "__dict__") and not dataclasses.is_dataclass(value):
            for key in sorted(vars(value)):
                feed(f"{name}.{key}", vars(value)[key])
        else:
            h.update(f"{name}={value!r};".encode())

    feed("slam", slam)
    return h.hexdigest()


class Rendezvous:
    """All of one robot's rendezvous sessions (see the module docstring).

    Every ``on_*`` method returns the messages to send, in order.  Not thread-safe: call it
    from the thread that owns the filter (the control loop).
    """

    def __init__(self, robot_id: str, config: RendezvousConfig | None = None,
                 screen: DeltaScreen | None = None,
                 cpu_clock: Callable[[], float] = time.thread_time) -> None:
        self.robot_id = robot_id
        self.config = config or RendezvousConfig()
        self.cpu_clock = cpu_clock
        """What ``integration_slice_s`` is measured on (this thread's CPU time)."""
        self.screen = screen or DeltaScreen(DeltaBounds(sag_m=self.config.max_sag_m))
        """Plausibility bounds applied to every delta before integration; mutes."""
        self.sessions: dict[str, _Session] = {}
        self.ledgers: dict[str, PeerLedger] = {}
        self.stats: dict[str, PeerStats] = {}
        self._seq = 0
        self._last_seen: dict[str, float] = {}
        self._sightings: dict[str, deque[Sighting]] = {}
        self._pending_hello: dict[str, tuple[wire.Hello, float]] = {}
        self._last_end: dict[str, float] = {}
        self._contact_done: set[str] = set()
        self._absent: set[str] = set()
        self._ended: list[SessionEnd] = []

    # ------------------------------------------------------------------ events
    def on_detection(self, slam: PolySlam, det: PeerDetection, now_s: float,
                     at: PoseAt | None = None) -> list[Outgoing]:
        """Our detector sees ``det.peer``; ``at``: our pose at ``det.time_s`` (default: the
        filter's latest pose, for a detector synchronous with the step)."""
        cfg, peer = self.config, det.peer
        if det.robot != self.robot_id:
            return []
        previous = self._last_seen.get(peer)
        new_contact = previous is None or now_s - previous > cfg.contact_gap_s
        if new_contact:
            self._contact_done.discard(peer)
        self._last_seen[peer] = now_s
        sighting = Sighting(det, at if at is not None else current_pose(slam, det.time_s), now_s)
        kept = self._sightings.setdefault(peer, deque(maxlen=1024))
        kept.append(sighting)
        while kept and kept[0].detection.time_s < det.time_s - cfg.sightings_s:
            kept.popleft()
        if peer in self.sessions or peer in self._absent:
            return []
        pending = self._pending_hello.pop(peer, None)
        if pending is not None and now_s - pending[1] <= cfg.hello_max_age_s:
            return self._open(slam, self._nearest(peer, pending[0].time_s) or sighting, now_s,
                              pending[0])
        ended = self._last_end.get(peer)
        if peer in self._contact_done or (ended is not None and not new_contact
                                          and now_s - ended < cfg.retry_after_s):
            return []
        return self._open(slam, sighting, now_s, None)

    def on_message(self, slam: PolySlam, msg: wire.Message, now_s: float,
                   size: int | None = None) -> list[Outgoing]:
        """A verified team message from a peer (``size``: its wire frame bytes)."""
        peer = msg.sender_id
        if self.screen.muted(peer, now_s):
            return []
        stats = self._stats(peer)
        stats.messages_received += 1
        stats.wire_bytes_received += size if size is not None else len(wire.encode(msg))
        if isinstance(msg, wire.Hello):
            return self._on_hello(slam, msg, now_s)
        if isinstance(msg, wire.MapDelta):
            return self._on_delta(slam, msg, now_s)
        return self._on_ack(msg, now_s)

    def on_presence(self, peer: str, alive: bool, now_s: float) -> None:
        """A peer's liveliness token appeared or went away."""
        if alive:
            self._absent.discard(peer)
            return
        self._absent.add(peer)
        self._pending_hello.pop(peer, None)
        session = self.sessions.get(peer)
        if session is not None:
            self._end(session, PEER_LOST, now_s)

    def tick(self, now_s: float) -> None:
        """Abort sessions past their timeout; forget expired Hellos."""
        cfg = self.config
        for session in list(self.sessions.values()):
            if session.delta_at_s is None:
                late = now_s - session.started_s > cfg.timeout_s
            else:
                late = now_s - session.delta_at_s > cfg.integration_timeout_s
            if late:
                self._end(session, TIMEOUT, now_s)
        for peer, (_, at) in list(self._pending_hello.items()):
            if now_s - at > self.config.hello_max_age_s:
                del self._pending_hello[peer]

    def work(self, slam: PolySlam, now_s: float, cpu_start_s: float | None = None
             ) -> list[Outgoing]:
        """Advance the integrations of accepted MapDeltas: units of preparation until
        ``integration_slice_s`` of :attr:`cpu_clock` is spent since ``cpu_start_s``
        (default: now; the caller's period's team work so far counts when given), at
        least one unit; or, when one is prepared, its apply and nothing else.  Returns the
        Acks."""
        busy = [s for s in self.sessions.values() if s.job is not None]
        for session in busy:
            if session.job is not None and session.job.done:
                session.integrate_calls += 1
                return self._finish(slam, session, now_s)
        budget, clock = self.config.integration_slice_s or 0.0, self.cpu_clock
        start = clock() if cpu_start_s is None else cpu_start_s
        for session in busy:
            session.integrate_calls += 1
            if not self._prepare(session, now_s, lambda: clock() - start < budget):
                continue
            if clock() - start >= budget:
                break
        return []

    def take_ended(self) -> list[SessionEnd]:
        """Sessions ended since the last call."""
        ended, self._ended = self._ended, []
        return ended

    # ------------------------------------------------------------------ the protocol
    def _nearest(self, peer: str, time_s: float, fresh_after_s: float | None = None
                 ) -> Sighting | None:
        """Our detection of ``peer`` taken nearest to ``time_s`` (received after
        ``fresh_after_s``, when given)."""
        best = None
        for s in self._sightings.get(peer, ()):
            if fresh_after_s is not None and s.received_s < fresh_after_s:
                continue
            if best is None or abs(s.detection.time_s - time_s) < abs(
                    best.detection.time_s - time_s):
                best = s
        return best

    def _open(self, slam: PolySlam, sighting: Sighting, now_s: float,
              peer_hello: wire.Hello | None) -> list[Outgoing]:
        """Start a session with ``det.peer``: our Hello, and our delta if P's Hello is in."""
        det, pose, cov = sighting.detection, sighting.at.pose, sighting.at.cov
        self._seq = self._seq % 0xFFFF_FFFF + 1
        try:
            hello = wire.Hello(
                sender_id=self.robot_id, peer_id=det.peer, seq=self._seq,
                step=slam.step_count % (1 << 32), time_s=det.time_s,
                pose=tuple(float(v) for v in pose),
                pose_cov=wire.cov_to_upper(0.5 * (cov + cov.T)), range_m=det.range_m,
                bearing_rad=det.bearing_rad, range_std_m=det.range_std_m,
                bearing_std_rad=det.bearing_std_rad, wants_map=True)
        except ValueError as err:
            log.warning("%s: cannot make a Hello for %s: %s", self.robot_id, det.peer, err)
            return []
        session = _Session(peer=det.peer, started_s=now_s,
                           own_hello=wire.decode(wire.encode(hello)), sighting=sighting)
        self.sessions[det.peer] = session
        out = [self._emit(Outgoing(Topic.HELLO, det.peer, hello))]
        if peer_hello is not None:
            out += self._on_peer_hello(slam, session, peer_hello, now_s)
        return out

    def _on_hello(self, slam: PolySlam, hello: wire.Hello, now_s: float) -> list[Outgoing]:
        peer = hello.sender_id
        if hello.peer_id != self.robot_id:
            return []
        session = self.sessions.get(peer)
        if session is not None:
            if session.peer_hello is None:
                return self._on_peer_hello(slam, session, hello, now_s)
            if session.peer_hello.seq == hello.seq:
                return []  # duplicate
            self._end(session, SUPERSEDED, now_s)  # the peer started over
        fresh = self._nearest(peer, hello.time_s, now_s - self.config.detection_max_age_s)
        if fresh is None:
            self._pending_hello[peer] = (hello, now_s)  # answered when we see the peer
            return []
        return self._open(slam, fresh, now_s, hello)

    def _on_peer_hello(self, slam: PolySlam, session: _Session, hello: wire.Hello,
                       now_s: float) -> list[Outgoing]:
        session.peer_hello = hello
        ledger = self.ledgers.setdefault(session.peer, PeerLedger())
        # before our map changes
        entries, removed = map_delta_entries(slam, ledger, peer_id=session.peer)
        self._seq = self._seq % 0xFFFF_FFFF + 1
        delta = wire.MapDelta(sender_id=self.robot_id, seq=self._seq,
                              rendezvous_id=hello.seq, entries=entries, removed=removed)
        session.sent_delta = delta
        out = [self._emit(Outgoing(Topic.DELTA, session.peer, delta))]
        if session.pending_delta is not None:
            out += self._apply(slam, session, session.pending_delta, now_s)
        return out

    def _on_delta(self, slam: PolySlam, delta: wire.MapDelta, now_s: float) -> list[Outgoing]:
        session = self.sessions.get(delta.sender_id)
        if session is None or delta.rendezvous_id != session.own_hello.seq or session.applied:
            self._stats(delta.sender_id).stale += 1
            return []
        if session.peer_hello is None:  # overtook the peer's Hello: wait for it
            session.pending_delta = delta
            return []
        return self._apply(slam, session, delta, now_s)

    def _apply(self, slam: PolySlam, session: _Session, delta: wire.MapDelta,
               now_s: float) -> list[Outgoing]:
        """Screen ``delta`` and start its integration (all or nothing); integrated whole
        now without ``integration_slice_s``, else over the next :meth:`work` calls."""
        cfg, theirs = self.config, session.peer_hello
        assert theirs is not None
        session.pending_delta = None
        screening = self.screen.screen(session.peer, delta, theirs.pose, now_s)
        session.deferred = screening.deferred[:wire.MAX_ENTRIES]
        delta = screening.delta
        # our detection nearest to the peer's: both robots' poses at (nearly) one instant
        own = self._nearest(session.peer, theirs.time_s) or session.sighting
        det = own.detection
        session.pair_dt_s = det.time_s - theirs.time_s
        session.pose_gap_s = own.at.gap_s
        # as the peer reads them in our Hello (float32), like team_simulation's hello_dst
        range_m, bearing_rad = float(np.float32(det.range_m)), float(np.float32(det.bearing_rad))
        # Covariance of (d, alpha_jl, alpha_lj): our range and bearing, the peer's bearing
        detection_cov = np.diag([det.range_std_m**2, det.bearing_std_rad**2,
                                 theirs.bearing_std_rad**2])
        try:
            transform = frame_transform(
                own.at.pose, np.array(theirs.pose), range_m, bearing_rad,
                theirs.bearing_rad, own.at.cov, theirs.pose_cov_matrix(), detection_cov)
            session.transform = transform
            peer_cov = fold_into_peer_cov(transform, theirs.pose_cov_matrix(),
                                          own.at.interp_cov)
        except Exception as err:
            return self._failed(session, err, now_s)
        session.delta_at_s = now_s
        session.job = DeltaIntegration(
            slam, delta, transform, peer_cov, detection_cov, max_sag_m=cfg.max_sag_m,
            align=cfg.align, trim_covered=cfg.trim_covered, receiver_id=self.robot_id)
        if delta.entries and cfg.integration_slice_s is not None:
            return []
        # nothing (left after the screening) to integrate, or no slicing: at once
        if not self._prepare(session, now_s, lambda: True):
            return []
        return self._finish(slam, session, now_s)

    def _prepare(self, session: _Session, now_s: float, more: Callable[[], bool]) -> bool:
        """Units of ``session``'s preparation while ``more()`` (at least one); False when
        the integration failed (session ended)."""
        job = session.job
        assert job is not None
        try:
            while True:
                t0 = time.perf_counter()
                going = job.step()
                session.integrate_s += time.perf_counter() - t0
                if not going or not more():
                    return True
        except Exception as err:  # the map stays as it was: the work is thrown away
            self._failed(session, err, now_s)
            return False

    def _finish(self, slam: PolySlam, session: _Session, now_s: float) -> list[Outgoing]:
        """Apply ``session``'s prepared delta to a copy, swap it in, Ack it."""
        job = session.job
        assert job is not None
        session.job = None
        t0 = time.perf_counter()
        # nothing (left after the screening) to integrate: the map stays as it is, uncopied
        trial = copy.deepcopy(slam) if job.delta.entries else slam
        t1 = time.perf_counter()
        try:
            report = job.apply(trial)
        except Exception as err:  # the map stays as it was: trial is thrown away
            return self._failed(session, err, now_s)
        t2 = time.perf_counter()
        adopt(slam, trial)
        session.applied, session.report = True, report
        session.copy_s, session.integrate_s = t1 - t0, session.integrate_s + t2 - t1
        self._stats(session.peer).entries_received += len(job.delta.entries)
        ack = wire.Ack(sender_id=self.robot_id, acked_seq=job.delta.seq,
                       applied=min(report.received, wire.MAX_APPLIED),
                       deferred=session.deferred)
        out = [self._emit(Outgoing(Topic.ACK, session.peer, ack))]
        self._maybe_done(session, now_s)
        return out

    def _failed(self, session: _Session, err: Exception, now_s: float) -> list[Outgoing]:
        log.warning("%s: integrating the MapDelta of %s failed, map unchanged: %r",
                    self.robot_id, session.peer, err)
        session.job = None
        self._end(session, INTEGRATION_FAILED, now_s)
        return []

    def _on_ack(self, ack: wire.Ack, now_s: float) -> list[Outgoing]:
        session = self.sessions.get(ack.sender_id)
        sent = session.sent_delta if session is not None else None
        if session is None or sent is None or ack.acked_seq != sent.seq or session.acked:
            self._stats(ack.sender_id).stale += 1
            return []
        # what the peer deferred is sent again; the rest (implausible ones too: the same
        # polynomial would be dropped again) counts as delivered
        deferred = set(ack.deferred)
        delivered = tuple(e for e in sent.entries if e.landmark_id not in deferred)
        mark_sent(self.ledgers[session.peer], delivered, sent.removed)
        session.acked = True
        stats = self._stats(session.peer)
        stats.entries_sent += len(delivered)
        stats.entries_deferred += len(sent.entries) - len(delivered)
        self._maybe_done(session, now_s)
        return []

    # ------------------------------------------------------------------ bookkeeping
    def _maybe_done(self, session: _Session, now_s: float) -> None:
        if session.applied and session.acked:
            self._contact_done.add(session.peer)
            self._end(session, COMPLETED, now_s)

    def _end(self, session: _Session, outcome: str, now_s: float) -> None:
        del self.sessions[session.peer]
        self._last_end[session.peer] = now_s
        stats = self._stats(session.peer)
        if outcome == COMPLETED:
            stats.completed += 1
        else:
            stats.aborted += 1
            log.info("%s: rendezvous with %s %s after %.2f s (their delta %s)", self.robot_id,
                     session.peer, outcome, now_s - session.started_s,
                     "applied" if session.applied else "not applied, map unchanged")
        self._ended.append(SessionEnd(
            peer=session.peer, outcome=outcome, started_s=session.started_s, ended_s=now_s,
            delta_applied=session.applied, delta_acked=session.acked, report=session.report,
            copy_s=session.copy_s, integrate_s=session.integrate_s,
            transform=session.transform, pair_dt_s=session.pair_dt_s,
            pose_gap_s=session.pose_gap_s,
            integrate_calls=session.integrate_calls if session.applied else 0))

    def _stats(self, peer: str) -> PeerStats:
        return self.stats.setdefault(peer, PeerStats())

    def _emit(self, out: Outgoing) -> Outgoing:
        stats = self._stats(out.to)
        stats.messages_sent += 1
        stats.wire_bytes_sent += len(wire.encode(out.message))
        return out

