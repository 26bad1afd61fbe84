"""Exceptions of the Khepera III serial driver (re-exported by :mod:`drivers.khepera3`).

    PolyslamError                                  (slam_core.errors)
     └── KheperaError                              anything the Khepera III link reports
          ├── KheperaTimeout (TimeoutError)        no complete reply within timeout_s
          ├── KheperaProtocolError                 a reply line that is not what the command table says
          ├── KheperaCommandRejected               the device answered ``$`` (unknown command, bad args)
          ├── KheperaConnectionError (ConnectionError)  the port cannot be opened, read or written
          └── KheperaArgumentError (ValueError)    an argument the device cannot take; nothing was sent

Every message that is about bytes on the wire quotes those bytes (``repr`` of a ``bytes``).
Errors raised by pyserial or the OS are wrapped with ``raise ... from err``.
"""

from __future__ import annotations

from slam_core.errors import PolyslamError


class KheperaError(PolyslamError):
    """Root of the Khepera III driver's exceptions."""


class KheperaTimeout(KheperaError, TimeoutError):
    """No complete, well-formed reply arrived within the timeout (after all retries)."""


class KheperaProtocolError(KheperaError):
    """A reply line that starts with the expected letter but cannot be parsed."""


class KheperaCommandRejected(KheperaError):
    """The device answered ``$``: unknown command or wrong arguments."""


class KheperaConnectionError(KheperaError, ConnectionError):
    """The serial port could not be opened, or failed (hang-up, unplugged adapter)."""


class KheperaArgumentError(KheperaError, ValueError):
    """An argument outside what the device accepts; raised before anything is sent."""
