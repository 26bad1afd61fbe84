"""The systemd notification protocol (``sd_notify(3)``), without libsystemd.

systemd passes ``NOTIFY_SOCKET``: the path of an ``AF_UNIX`` datagram socket, or an
abstract socket name when it starts with ``@`` (the ``@`` stands for a leading NUL byte).
Each notification is one datagram of newline-separated ``KEY=value`` assignments:
``READY=1``, ``WATCHDOG=1``, ``STOPPING=1``, ``STATUS=free text``.  ``WATCHDOG_USEC``
(and ``WATCHDOG_PID``, when set, naming this process) give the watchdog interval.

Without ``NOTIFY_SOCKET`` (not started by systemd) every call is a no-op returning False.
Sends never block the control loop: the socket is non-blocking, and a notification that
does not fit in the receiver's queue (``net.unix.max_dgram_qlen``, 10 by default on
Linux, when the service manager is busy) is dropped and counted.  A failed send is logged
once at WARNING and never raised: the robot's safety does not depend on the service
manager.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class SystemdNotifier:
    """Sends notifications to the service manager.

    Parameters
    ----------
    environ
        Where to find ``NOTIFY_SOCKET``, ``WATCHDOG_USEC`` and ``WATCHDOG_PID``
        (default :data:`os.environ`).
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        self._sock: socket.socket | None = None
        self._warned = False
        if address:
            if address.startswith("@"):
                address = "\0" + address[1:]
            elif not address.startswith("/"):
                log.warning("NOTIFY_SOCKET=%r is neither a path nor an abstract name: ignored",
                            address)
                address = ""
        if address:
            self.address = address
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                                       | socket.SOCK_NONBLOCK)
        self.dropped = 0
        """Notifications not sent (queue full or socket gone)."""
        self.watchdog_s: float | None = None
        """Watchdog timeout (s) when systemd expects WATCHDOG=1 from this process."""
        usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_s = int(usec) / 1e6

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, **fields: str | int) -> bool:
        """Send ``KEY=value`` lines (keys upper-cased): ``notify(ready=1, status="up")``."""
        if self._sock is None or self.address is None:
            return False
        text = "\n".join(f"{key.upper()}={str(value).replace(chr(10), ' ')}"
                         for key, value in fields.items())
        try:
            self._sock.sendto(text.encode("utf-8", "replace"), self.address)
        except OSError as err:
            self.dropped += 1
            if not self._warned:
                log.warning("sd_notify to %r failed: %s", self.address, err)
                self._warned = True
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify(ready=1, **({"status": status} if status else {}))

    def watchdog(self) -> bool:
        return self.notify(watchdog=1)

    def status(self, text: str) -> bool:
        return self.notify(status=text)

    def stopping(self, status: str = "") -> bool:
        return self.notify(stopping=1, **({"status": status} if status else {}))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
