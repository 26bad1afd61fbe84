"""The team link: robots of one team exchanging rendezvous messages over Eclipse Zenoh.

    config.py        TeamLinkConfig, key expressions (KeySpace), the team key file
    envelope.py      the authenticated envelope (HMAC-SHA256, epoch + seq, replay window)
    detection.py     robot-robot detections published by a detector process (JSON)
    transport.py     TeamTransport: the abstract byte mover, backends by name (lazy import)
    zenoh_backend.py   ... over a Zenoh peer session (liveliness tokens for presence)
    loopback.py        ... in-process, for tests; records what happened
    link.py          TeamLink: seal/send, verify/count/queue, poll(timeout_s=0)
    rendezvous.py    the Hello / MapDelta / Ack sessions, atomic merge (pure state machine)
    daemon_hook.py   TeamHook: link + sessions serviced once per control period
    bench.py         team-traffic latency over loopback (``polyslam bench --team``)

Formats, key expressions and the key file: docs/team-link.md.  Errors:
:mod:`firmware_bridge.teamlink.errors`.
"""

from firmware_bridge.teamlink.config import KeySpace, TeamLinkConfig, Topic, load_team_key
from firmware_bridge.teamlink.detection import PeerDetection
from firmware_bridge.teamlink.errors import (
    DropReason,
    EnvelopeError,
    TeamConfigError,
    TeamKeyError,
    TeamLinkError,
    TransportError,
)
from firmware_bridge.teamlink.link import LinkCounters, Presence, Received, TeamLink

__all__ = [
    "DropReason", "EnvelopeError", "KeySpace", "LinkCounters", "PeerDetection", "Presence",
    "Received", "TeamConfigError", "TeamKeyError", "TeamLink", "TeamLinkConfig",
    "TeamLinkError", "Topic", "TransportError", "load_team_key",
]
