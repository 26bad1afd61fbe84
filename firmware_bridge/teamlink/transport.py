"""The transport under the team link: opaque bytes on key expressions, plus presence.

One abstract base, :class:`TeamTransport`, owns the life cycle (open once, idempotent
``close``, context manager, a transport left open is reported); a backend implements three
hooks, ``_open``, ``_put`` and ``_close``, and calls the two callbacks it was opened with
from whatever thread it receives on.  Backends are siblings in :data:`BACKENDS`, imported
lazily by :func:`make_transport`, so the package imports without Zenoh installed:

    zenoh      :class:`firmware_bridge.teamlink.zenoh_backend.ZenohTransport`
    loopback   :class:`firmware_bridge.teamlink.loopback.LoopbackTransport` (in-process)

Security, decoding and counting are not the transport's business: they are the same for
every backend and live in :class:`firmware_bridge.teamlink.link.TeamLink`.
"""

from __future__ import annotations

import importlib
import threading
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any, ClassVar

from firmware_bridge.teamlink.config import TeamLinkConfig
from firmware_bridge.teamlink.errors import TransportError

SampleCallback = Callable[[str, bytes], None]
"""``(key_expr, payload)`` of one received message."""
PresenceCallback = Callable[[str, bool], None]
"""``(token_key_expr, alive)``: a liveliness token appeared (True) or went away (False)."""

#: backend name -> (module, class), imported on first use
BACKENDS: dict[str, tuple[str, str]] = {
    "zenoh": ("firmware_bridge.teamlink.zenoh_backend", "ZenohTransport"),
    "loopback": ("firmware_bridge.teamlink.loopback", "LoopbackTransport"),
}


class TeamTransport(ABC):
    """Publish bytes on key expressions, receive on subscriptions, track liveliness.

    Semantics every backend provides: messages from this transport are never delivered
    back to it; presence reports tokens that existed before :meth:`open` (history) and
    then every change; a token goes away when its owner closes or dies.
    """

    backend: ClassVar[str]

    def __init__(self, config: TeamLinkConfig) -> None:
        self.config = config
        self._state = "new"
        self._state_lock = threading.Lock()

    @property
    def is_open(self) -> bool:
        return self._state == "open"

    def open(self, *, subscriptions: Sequence[str], presence: str, token: str | None,
             on_sample: SampleCallback, on_presence: PresenceCallback) -> None:
        """Start receiving.

        Parameters
        ----------
        subscriptions
            Key expressions (``*`` one chunk, ``**`` any number) to receive on.
        presence
            Key expression of the liveliness tokens to watch.
        token
            Our own liveliness token, or None to stay invisible.
        on_sample, on_presence
            Called from the backend's threads; must not block and must not raise.
        """
        with self._state_lock:
            if self._state != "new":
                raise TransportError(f"{self.backend} transport already {self._state}")
            self._open(list(subscriptions), presence, token, on_sample, on_presence)
            self._state = "open"

    def put(self, key_expr: str, data: bytes) -> None:
        """Publish ``data`` on ``key_expr`` (never blocks on the network)."""
        if self._state != "open":
            raise TransportError(f"{self.backend} transport is {self._state}, cannot send")
        self._put(key_expr, data)

    def close(self) -> None:
        """Withdraw the token and stop receiving.  Idempotent."""
        with self._state_lock:
            if self._state == "open":
                self._close()
            self._state = "closed"

    def __enter__(self) -> TeamTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_state", None) == "open":
            warnings.warn(f"{self!r} was left open", ResourceWarning, stacklevel=2)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.config.team}/{self.config.robot_id} {self._state}>"

    # ------------------------------------------------------------------ backend hooks
    @abstractmethod
    def _open(self, subscriptions: list[str], presence: str, token: str | None,
              on_sample: SampleCallback, on_presence: PresenceCallback) -> None: ...

    @abstractmethod
    def _put(self, key_expr: str, data: bytes) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...


def make_transport(config: TeamLinkConfig, **kwargs: Any) -> TeamTransport:
    """The backend named by ``config.backend``; ``kwargs`` go to its constructor."""
    module_name, class_name = BACKENDS[config.backend]
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise TransportError(f"team link backend {config.backend!r} is not available: {err}") \
            from err
    return getattr(module, class_name)(config, **kwargs)
