"""Shared pieces of the daemon tests (imported by tests/test_daemon_*.py)."""

from __future__ import annotations

import serial

from drivers.khepera3 import Khepera3, LinkSettings
from firmware_bridge.daemon.config import DaemonConfig
from firmware_bridge.daemon.link import RobotLink
from firmware_bridge.daemon.loop import Daemon
from firmware_bridge.daemon.notify import SystemdNotifier


def make_daemon(cfg: DaemonConfig, port: serial.SerialBase, **kwargs) -> Daemon:
    """A daemon in process on a ``k3emu://`` port, following the port's clock."""
    settings = LinkSettings(timeout_s=cfg.serial.timeout_s, retries=cfg.serial.retries)
    link = RobotLink(cfg.serial, cfg.sensors, clock=port.clock.monotonic,
                     open_driver=lambda: Khepera3(port, settings))
    return Daemon(cfg, clock=port.clock, link=link, notifier=SystemdNotifier({}), **kwargs)
