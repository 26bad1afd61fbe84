"""sd_notify against real AF_UNIX datagram sockets (a path and an abstract name)."""

from __future__ import annotations

import os
import socket

import pytest

from firmware_bridge.daemon.notify import SystemdNotifier


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        address = str(tmp_path / "notify")
        sock.bind(address)
    else:
        name = f"polyslam-test-{os.getpid()}-{id(sock)}"
        sock.bind("\0" + name)
        address = "@" + name
    sock.settimeout(2.0)
    yield sock, address
    sock.close()


def test_messages_arrive_as_datagrams(notify_socket):
    sock, address = notify_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "10000000"})
    assert n.enabled and n.watchdog_s == 10.0
    assert n.ready("running: step 0")
    assert sock.recv(4096) == b"READY=1\nSTATUS=running: step 0"
    assert n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    assert n.status("two\nlines")
    assert sock.recv(4096) == b"STATUS=two lines"  # a newline would start a new assignment
    assert n.stopping()
    assert sock.recv(4096) == b"STOPPING=1"
    n.close()


def test_without_systemd_everything_is_a_no_op():
    n = SystemdNotifier({})
    assert not n.enabled and n.watchdog_s is None
    assert not n.ready() and not n.watchdog() and not n.stopping()


def test_watchdog_for_another_pid_is_ignored(notify_socket):
    _, address = notify_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "5000000",
                         "WATCHDOG_PID": str(os.getpid() + 1)})
    assert n.watchdog_s is None
    n = SystemdNotifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "5000000",
                         "WATCHDOG_PID": str(os.getpid())})
    assert n.watchdog_s == 5.0


def test_a_vanished_socket_is_not_fatal(tmp_path, caplog):
    n = SystemdNotifier({"NOTIFY_SOCKET": str(tmp_path / "gone")})
    assert not n.ready()
    assert not n.watchdog()
    assert sum("sd_notify" in r.message for r in caplog.records) == 1  # warned once


def test_a_full_queue_never_blocks(notify_socket):
    sock, address = notify_socket
    n = SystemdNotifier({"NOTIFY_SOCKET": address})
    sent = sum(n.watchdog() for _ in range(1000))  # nobody reads: the queue fills up
    assert sent < 1000 and n.dropped == 1000 - sent
