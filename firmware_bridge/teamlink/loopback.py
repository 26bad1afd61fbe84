"""An in-process team network for tests: same semantics as Zenoh, plus a record.

A :class:`LoopbackNetwork` object stands for the radio; every :class:`LoopbackTransport`
opened on it is one robot.  It is passed explicitly (no process-global registry)::

    net = LoopbackNetwork()
    a = TeamLink(cfg_a, network=net)      # backend "loopback"
    b = TeamLink(cfg_b, network=net)

What it models: delivery to every other transport whose subscription matches (``*`` one
chunk, ``**`` any number of chunks), never back to the sender; liveliness tokens with
history, withdrawn on close; :meth:`LoopbackNetwork.inject` puts arbitrary bytes on the
network as an unknown process would; :attr:`LoopbackNetwork.records` lists every put and
token change with its time.

What it does not model: latency, loss, reordering, bandwidth, congestion -- delivery is
synchronous, in the sender's thread, before ``put`` returns -- and Zenoh's key-expression
syntax beyond ``*`` and ``**``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from firmware_bridge.teamlink.config import TeamLinkConfig
from firmware_bridge.teamlink.transport import PresenceCallback, SampleCallback, TeamTransport


def key_matches(pattern: str, key: str) -> bool:
    """Does ``key`` match ``pattern`` (``*``: exactly one chunk, ``**``: zero or more)?"""

    def match(p: list[str], k: list[str]) -> bool:
        if not p:
            return not k
        if p[0] == "**":
            return any(match(p[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (p[0] == "*" or p[0] == k[0]) and match(p[1:], k[1:])

    return match(pattern.split("/"), key.split("/"))


@dataclass(frozen=True)
class LoopbackRecord:
    """One thing that happened on the network."""

    time_s: float
    """Network clock (monotonic s)."""
    source: str
    """Robot id of the transport, or ``inject``."""
    event: str
    """``put``, ``token+`` or ``token-``."""
    key: str
    data: bytes
    delivered_to: tuple[str, ...]
    """Robot ids whose subscription matched."""


class LoopbackNetwork:
    """The shared medium of loopback transports."""

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self.clock = clock
        self.records: list[LoopbackRecord] = []
        self._members: list[LoopbackTransport] = []
        self._tokens: dict[str, LoopbackTransport] = {}
        self._lock = threading.RLock()

    def inject(self, key_expr: str, data: bytes, source: str = "inject") -> tuple[str, ...]:
        """Deliver raw ``data`` on ``key_expr`` to every matching transport; who got it."""
        return self._deliver(None, source, key_expr, bytes(data))

    def puts(self, key_prefix: str = "") -> list[LoopbackRecord]:
        """The recorded puts whose key starts with ``key_prefix``."""
        return [r for r in self.records if r.event == "put" and r.key.startswith(key_prefix)]

    # ------------------------------------------------------------------ for transports
    def _deliver(self, sender: LoopbackTransport | None, source: str, key: str,
                 data: bytes) -> tuple[str, ...]:
        with self._lock:
            targets = [m for m in self._members if m is not sender and m.subscribed(key)]
            names = tuple(m.config.robot_id for m in targets)
            self.records.append(LoopbackRecord(self.clock(), source, "put", key, data, names))
        for member in targets:
            member.on_sample(key, data)
        return names

    def _join(self, member: LoopbackTransport, token: str | None) -> None:
        with self._lock:
            existing = list(self._tokens)
            others = [m for m in self._members if key_matches(m.presence, token)] if token else []
            self._members.append(member)
            if token is not None:
                self._tokens[token] = member
                self.records.append(LoopbackRecord(self.clock(), member.config.robot_id,
                                                   "token+", token, b"", ()))
        for key in existing:  # liveliness history
            if key_matches(member.presence, key):
                member.on_presence(key, True)
        for other in others:
            other.on_presence(token, True)

    def _leave(self, member: LoopbackTransport) -> None:
        with self._lock:
            self._members.remove(member)
            gone = [k for k, m in self._tokens.items() if m is member]
            for key in gone:
                del self._tokens[key]
                self.records.append(LoopbackRecord(self.clock(), member.config.robot_id,
                                                   "token-", key, b"", ()))
            watchers = list(self._members)
        for key in gone:
            for other in watchers:
                if key_matches(other.presence, key):
                    other.on_presence(key, False)


class LoopbackTransport(TeamTransport):
    """One robot on a :class:`LoopbackNetwork` (a private one when none is given)."""

    backend = "loopback"

    def __init__(self, config: TeamLinkConfig, network: LoopbackNetwork | None = None) -> None:
        super().__init__(config)
        self.network = network or LoopbackNetwork()
        self.subscriptions: list[str] = []
        self.presence = ""
        self.on_sample: SampleCallback = lambda key, data: None
        self.on_presence: PresenceCallback = lambda key, alive: None

    def subscribed(self, key: str) -> bool:
        return any(key_matches(p, key) for p in self.subscriptions)

    def _open(self, subscriptions: list[str], presence: str, token: str | None,
              on_sample: SampleCallback, on_presence: PresenceCallback) -> None:
        self.subscriptions, self.presence = subscriptions, presence
        self.on_sample, self.on_presence = on_sample, on_presence
        self.network._join(self, token)

    def _put(self, key_expr: str, data: bytes) -> None:
        self.network._deliver(self, self.config.robot_id, key_expr, bytes(data))

    def _close(self) -> None:
        self.network._leave(self)
