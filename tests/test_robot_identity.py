"""Reconnect identity over a pseudo-terminal (issue 11): the device name is resolved and
the USB serial number behind it compared (sysfs, here a fake tree), and without a serial
number the identity is the firmware alone, which the log says."""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

import pytest

from firmware_bridge.daemon.config import SensorConfig, SerialConfig
from firmware_bridge.daemon.link import RobotIdentity, RobotLink, _usb_serial
from mock_hw.emulator import Khepera3Emulator
from mock_hw.pty_server import PtyServer
from mock_hw.world import load_world


@pytest.fixture
def robots():
    """Two emulated robots (same firmware, 3.0) on pseudo-terminals, real time."""
    servers, threads = [], []
    for robot in ("r1", "r3"):
        server = PtyServer(Khepera3Emulator(load_world("paper"), robot, seed=1), poll_s=0.02)
        server.open()
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        servers.append(server)
        threads.append(thread)
    yield servers
    for server, thread in zip(servers, threads, strict=True):
        server.stop()
        thread.join(timeout=5)
        server.close()


def fake_usb_sysfs(root: Path, device: str, serial: str, port: int) -> None:
    """What sysfs shows for a USB serial adapter: class/tty/<name>/device -> the port under
    the USB interface, the ``serial`` attribute on the USB device above it."""
    name = os.path.basename(device)
    usb_device = root / "devices" / "pci0000:00" / "usb1" / f"1-{port}"
    tty_port = usb_device / f"1-{port}:1.0" / f"ttyUSB{port}"
    tty_port.mkdir(parents=True)
    (usb_device / "serial").write_text(serial + "\n")
    (root / "class" / "tty" / name).mkdir(parents=True)
    (root / "class" / "tty" / name / "device").symlink_to(tty_port)


def point(link: Path, device: str) -> None:
    tmp = link.with_suffix(".new")
    tmp.unlink(missing_ok=True)
    tmp.symlink_to(device)
    os.replace(tmp, link)


def robot_link(link: Path, sys_root: Path) -> RobotLink:
    serial = SerialConfig(url=str(link), timeout_s=1.0, retries=2)  # real time, busy machine
    return RobotLink(serial, SensorConfig(), sys_root=str(sys_root / "class" / "tty"))


def sent(server: PtyServer) -> list[bytes]:
    return [e.command for e in server.emulator.log]


def test_another_usb_adapter_behind_the_same_name_gets_nothing_but_the_version_query(
        robots, tmp_path, caplog):
    ours, other = robots
    sys_root = tmp_path / "sys"
    fake_usb_sysfs(sys_root, ours.device_path, "FT-OURS-1", 1)
    fake_usb_sysfs(sys_root, other.device_path, "FT-OTHER-2", 2)
    name = tmp_path / "khepera3"  # a udev symlink, as /dev/serial/by-id/... would be
    point(name, ours.device_path)
    link = robot_link(name, sys_root)
    with caplog.at_level(logging.INFO, logger="firmware_bridge.daemon.link"):
        assert link.bring_up()
    assert link.identity.usb_serial == "FT-OURS-1"
    assert f"{name} -> {ours.device_path}" in link.identity.basis
    assert "USB serial FT-OURS-1" in caplog.text
    link.close()  # the connection is gone; the name now leads to another adapter
    point(name, other.device_path)
    assert not link.bring_up() and link.identity_mismatches == 1
    assert "FT-OTHER-2" in link.last_error and "no command sent" in link.last_error
    assert sent(other) == [b"B"]  # asked who it is, then left alone (same firmware!)
    point(name, ours.device_path)  # ours is back
    assert link.bring_up() and link.identity_mismatches == 1
    link.close()


def test_without_a_usb_serial_the_identity_is_the_firmware_and_the_log_says_so(
        robots, tmp_path, caplog):
    ours, other = robots
    name = tmp_path / "khepera3"
    point(name, ours.device_path)
    link = robot_link(name, tmp_path / "no-sysfs")
    with caplog.at_level(logging.INFO, logger="firmware_bridge.daemon.link"):
        assert link.bring_up()
    assert link.identity == RobotIdentity("3.0") and link.identity.usb_serial is None
    assert link.identity.basis.startswith("firmware only")
    assert "firmware only" in caplog.text and ours.device_path in caplog.text
    link.close()
    point(name, other.device_path)
    # the documented limit: another robot with the same firmware is not told apart
    assert link.bring_up() and link.identity_mismatches == 0
    link.close()


def test_usb_serial_lookup_stops_at_the_bus_and_ignores_ptys(tmp_path):
    sys_root = tmp_path / "sys"
    fake_usb_sysfs(sys_root, "/dev/ttyUSB7", "A6008isP", 7)
    tty = str(sys_root / "class" / "tty")
    assert _usb_serial("/dev/ttyUSB7", tty) == "A6008isP"
    assert _usb_serial("/dev/pts/3", tty) is None  # no sysfs node at all
    (sys_root / "devices" / "pci0000:00" / "usb1" / "1-7" / "serial").unlink()
    (sys_root / "devices" / "pci0000:00" / "serial").write_text("not the adapter's\n")
    assert _usb_serial("/dev/ttyUSB7", tty) is None  # nothing between the port and the bus
    assert RobotIdentity.of("k3emu://paper?robot=r1", "3.0").basis.startswith("firmware only")
