"""The team transport over Eclipse Zenoh, peer mode (no router).

Each robot's process opens one Zenoh session in ``peer`` mode, listens on
``config.listen``, connects to ``config.connect`` and, unless disabled, finds teammates by
multicast scouting.  Messages are Zenoh puts (reliable, congestion control ``DROP`` so that
a congested network never blocks the control loop: a lost message makes a rendezvous time
out and leaves the map as it was).  Presence is a liveliness token per robot, withdrawn
by Zenoh when the process closes its session or dies (its TCP link drops).

Not modelled here (Zenoh's business): routing, reconnection (peers retry their connect
endpoints in the background), fragmentation of large payloads.
"""

from __future__ import annotations

import json
import logging
from typing import Any

import zenoh

from firmware_bridge.teamlink.config import TeamLinkConfig
from firmware_bridge.teamlink.errors import TransportError
from firmware_bridge.teamlink.transport import PresenceCallback, SampleCallback, TeamTransport

log = logging.getLogger(__name__)


def zenoh_config(config: TeamLinkConfig) -> zenoh.Config:
    """The Zenoh configuration of a team link (peer mode, our endpoints, scouting)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(config.multicast_scouting))
    return conf


class ZenohTransport(TeamTransport):
    """A Zenoh peer session (see the module docstring)."""

    backend = "zenoh"

    def __init__(self, config: TeamLinkConfig) -> None:
        super().__init__(config)
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publishers: dict[str, zenoh.Publisher] = {}

    def _open(self, subscriptions: list[str], presence: str, token: str | None,
              on_sample: SampleCallback, on_presence: PresenceCallback) -> None:
        def sample_cb(sample: zenoh.Sample) -> None:
            try:
                on_sample(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # never let an exception into Zenoh's thread
                log.exception("team link: receive callback failed")

        def presence_cb(sample: zenoh.Sample) -> None:
            try:
                on_presence(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                log.exception("team link: presence callback failed")

        try:
            self._session = zenoh.open(zenoh_config(self.config))
            session = self._session
            for key in subscriptions:
                self._declared.append(session.declare_subscriber(
                    key, sample_cb, allowed_origin=zenoh.Locality.REMOTE))
            liveliness = session.liveliness()
            self._declared.append(liveliness.declare_subscriber(presence, presence_cb,
                                                                history=True))
            if token is not None:
                self._declared.append(liveliness.declare_token(token))
        except zenoh.ZError as err:
            self._close()
            raise TransportError(f"cannot open the Zenoh session (listen "
                                 f"{list(self.config.listen)}, connect "
                                 f"{list(self.config.connect)}): {err}") from err

    def _put(self, key_expr: str, data: bytes) -> None:
        assert self._session is not None
        try:
            pub = self._publishers.get(key_expr)
            if pub is None:
                pub = self._session.declare_publisher(
                    key_expr, congestion_control=zenoh.CongestionControl.DROP)
                self._publishers[key_expr] = pub
            pub.put(data)
        except zenoh.ZError as err:
            raise TransportError(f"Zenoh put on {key_expr} failed: {err}") from err

    def _close(self) -> None:
        for entity in [*self._publishers.values(), *reversed(self._declared)]:
            try:
                entity.undeclare()
            except zenoh.ZError as err:
                log.debug("team link: undeclare failed: %s", err)
        self._publishers.clear()
        self._declared.clear()
        if self._session is not None:
            try:
                self._session.close()
            except zenoh.ZError as err:
                log.debug("team link: session close failed: %s", err)
            self._session = None
