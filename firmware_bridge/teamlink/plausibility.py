"""Per-peer plausibility screening of received MapDeltas, and muting of a peer that keeps
sending implausible ones (docs/team-link.md, "Plausibility bounds").

:class:`DeltaScreen` is called by the rendezvous state machine right before a delta is
integrated (:meth:`DeltaScreen.screen`): the entries outside
:class:`~slam_core.team.bounds.DeltaBounds` are dropped and counted per peer and per
reason, the rest is integrated as usual.  Entries over the per-rendezvous budget
(:data:`~slam_core.team.bounds.DEFERRED`) are *deferred*, not implausible: the Ack asks
for them again.  A peer whose deltas held implausible entries ``mute_after`` times in a
row is *muted* for ``mute_s``: every message from it is ignored (counted) until then, and
a WARNING says so.  The envelope's sender is authenticated by
the team key only, so a key holder can get a genuine teammate muted; it cannot get a
landmark past the bounds.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from slam_core.team import wire
from slam_core.team.bounds import DEFERRED, DeltaBounds, screen_entries

log = logging.getLogger(__name__)


@dataclass
class PeerPlausibility:
    """Screening counters of one peer."""

    deltas_screened: int = 0
    entries_screened: int = 0
    entries_dropped: int = 0
    """Implausible entries dropped (the deferred ones not included)."""
    entries_deferred: int = 0
    """Entries over the per-rendezvous budget, asked for again in the Ack."""
    dropped: dict[str, int] = field(default_factory=dict)
    """Dropped and deferred entries by reason (:data:`slam_core.team.bounds.REASONS`)."""
    offending_in_row: int = 0
    """Consecutive deltas with implausible entries."""
    mutes: int = 0
    muted_until_s: float | None = None
    """Monotonic time the current mute ends (None: not muted)."""
    muted_messages: int = 0


@dataclass(frozen=True)
class Screening:
    """One delta after :meth:`DeltaScreen.screen`."""

    delta: wire.MapDelta
    """With only the kept entries (the received object itself when all are kept)."""
    dropped: tuple[tuple[int, str], ...] = ()
    """(landmark id, reason) of every entry not kept, in delta order."""

    @property
    def deferred(self) -> tuple[int, ...]:
        """Ids of the entries not kept for a budget reason: to be sent again."""
        return tuple(lid for lid, reason in self.dropped if reason in DEFERRED)


class DeltaScreen:
    """Bounds, counters and mutes for every peer (see the module docstring).  Not
    thread-safe: called from the thread that owns the filter."""

    def __init__(self, bounds: DeltaBounds | None = None, *, mute_after: int = 3,
                 mute_s: float = 600.0) -> None:
        if mute_after < 1 or not mute_s > 0:
            raise ValueError("mute_after must be >= 1 and mute_s > 0")
        self.bounds = bounds or DeltaBounds()
        self.mute_after, self.mute_s = mute_after, mute_s
        self.peers: dict[str, PeerPlausibility] = {}

    def _peer(self, peer: str) -> PeerPlausibility:
        return self.peers.setdefault(peer, PeerPlausibility())

    def muted(self, peer: str, now_s: float) -> bool:
        """True (and the message counted) while ``peer`` is muted."""
        p = self.peers.get(peer)
        if p is None or p.muted_until_s is None:
            return False
        if now_s >= p.muted_until_s:
            p.muted_until_s = None
            p.offending_in_row = 0
            log.warning("team: %s is no longer muted", peer)
            return False
        p.muted_messages += 1
        return True

    def screen(self, peer: str, delta: wire.MapDelta, sender_pose: Sequence[float],
               now_s: float) -> Screening:
        """``delta`` with only the entries within the bounds, and what was not kept."""
        p = self._peer(peer)
        result = screen_entries(delta.entries, sender_pose, self.bounds)
        p.deltas_screened += 1
        p.entries_screened += len(delta.entries)
        for _, reason in result.dropped:
            p.dropped[reason] = p.dropped.get(reason, 0) + 1
        implausible = [(lid, r) for lid, r in result.dropped if r not in DEFERRED]
        deferred = len(result.dropped) - len(implausible)
        p.entries_deferred += deferred
        if deferred:
            log.info("team: %d of %d entries of %s's MapDelta %d over the rendezvous budget: "
                     "deferred (asked for again)", deferred, len(delta.entries), peer,
                     delta.seq)
        if not implausible:
            p.offending_in_row = 0
        else:
            p.entries_dropped += len(implausible)
            p.offending_in_row += 1
            first_id, first_reason = implausible[0]
            log.warning("team: %d of %d entries of %s's MapDelta %d are implausible and "
                        "dropped (first: landmark %d, %s)", len(implausible),
                        len(delta.entries), peer, delta.seq, first_id, first_reason)
            if p.offending_in_row >= self.mute_after:
                p.mutes += 1
                p.muted_until_s = now_s + self.mute_s
                log.warning("team: %s muted for %.0f s: %d MapDeltas in a row held "
                            "implausible entries", peer, self.mute_s, p.offending_in_row)
        if not result.dropped:
            return Screening(delta)
        return Screening(dataclasses.replace(delta, entries=result.kept), result.dropped)

    def status(self, now_s: float | None = None) -> dict[str, Any]:
        """Per peer: the counters, and ``muted`` when a mute holds at ``now_s``."""
        out = {}
        for peer, p in self.peers.items():
            entry = asdict(p)
            entry["muted"] = p.muted_until_s is not None and (now_s is None
                                                              or now_s < p.muted_until_s)
            out[peer] = entry
        return out
