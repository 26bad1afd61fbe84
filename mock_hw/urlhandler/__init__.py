"""pyserial URL handler for the emulated Khepera III: ``k3emu://WORLD?option=value&...``.

pyserial maps a URL scheme to the module ``protocol_<scheme>`` of each package listed in
``serial.protocol_handler_packages``; :func:`register_url_handler` appends this package to
that list (once).  The scheme is ``k3emu`` because it must be a valid module-name suffix:
``polyslam-mock`` would need a module named ``protocol_polyslam-mock``.

:class:`drivers.khepera3.Khepera3` registers the handler by itself when it is given a
``k3emu://`` URL; call :func:`register_url_handler` before ``serial.serial_for_url``
otherwise.  The options are listed in :mod:`mock_hw.urlhandler.protocol_k3emu`.
"""

from __future__ import annotations

import serial

PACKAGE = __name__
SCHEME = "k3emu"


def register_url_handler() -> None:
    """Make ``serial.serial_for_url("k3emu://...")`` work.  Idempotent."""
    if PACKAGE not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append(PACKAGE)
