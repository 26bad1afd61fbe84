"""``polyslam mock-world``: every robot of a world emulated at once, and their detections
of each other published on the team link."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from firmware_bridge.cli_args import non_negative_int

log = logging.getLogger(__name__)

DESCRIPTION = """\
Run one simulated world with all of its robots.  Each robot is an emulated Khepera III on
its own pseudo-terminal (as `polyslam mock-serial`), all on one clock; standard output
gets one JSON line per robot, {"robot": "r1", "device": "/dev/pts/7"}, before anything is
published.  Every --detect-period-ms the robots' true poses are compared and, for every
ordered pair within detection range and line of sight, a detection (range, bearing, with
the world's detector noise) is published on polyslam/<team>/<robot>/detections, in the
authenticated envelope of docs/team-link.md.  Its time_s is the wall-clock instant of the
poses it was computed from (not when it was sent), so a robot can pair it with its own
pose of that instant.  Serves until SIGINT or SIGTERM; exit 0.
"""

EPILOG = """\
example: polyslam mock-world --team lab --key team.key --listen tcp/127.0.0.1:7447
key file: openssl rand -hex 32 > team.key && chmod 600 team.key
"""


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def register(sub: Any) -> None:
    p = sub.add_parser("mock-world", help="emulate every robot of a world and publish their "
                                          "detections on the team link",
                       description=DESCRIPTION, epilog=EPILOG,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--world", metavar="FILE", default=None,
                   help="world TOML file or packaged world name (default: paper)")
    p.add_argument("--time-scale", type=_positive, default=1.0, metavar="X",
                   help="emulated seconds per real second (default: 1)")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="S", help="noise seed (default: 0)")
    p.add_argument("--team", default="polyslam", metavar="NAME",
                   help="team name (default: polyslam)")
    p.add_argument("--key", type=Path, required=True, metavar="FILE",
                   help="team key file (hex, mode 0600; see docs/team-link.md)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to (repeatable)")
    p.add_argument("--multicast-scouting", action=argparse.BooleanOptionalAction,
                   default=True, help="find peers by UDP multicast (default: on)")
    p.add_argument("--id", default="world", metavar="ID",
                   help="sender id of the detections on the team link (default: world)")
    p.add_argument("--detect-period-ms", type=_positive, default=100.0, metavar="MS",
                   help="time between detection checks, wall clock (default: 100)")
    p.add_argument("--pace", action=argparse.BooleanOptionalAction, default=True,
                   help="deliver serial bytes at the real 115200-baud rate (default: on)")
    p.add_argument("--start-together", action="store_true",
                   help="keep every robot switched off (requests unanswered) until each one's "
                        "host has written to it and is on the team link, then switch them all "
                        "on at once: their daemons' plans start within a reconnect interval "
                        "of each other")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    # imported here: every polyslam command (the daemon too) registers this one
    from firmware_bridge.teamlink.config import TeamLinkConfig, Topic
    from firmware_bridge.teamlink.detection import PeerDetection
    from firmware_bridge.teamlink.errors import TeamLinkError
    from firmware_bridge.teamlink.link import TeamLink
    from mock_hw.emulator import EmulatorSettings
    from mock_hw.pty_server import PtyServer
    from mock_hw.team_world import MultiRobotWorld
    from mock_hw.world import load_world

    world = load_world(args.world)  # WorldError -> exit status 2
    cfg = TeamLinkConfig(team=args.team, robot_id=args.id, key_file=args.key,
                         listen=tuple(args.listen), connect=tuple(args.connect),
                         multicast_scouting=args.multicast_scouting, detections="none")
    link = TeamLink(cfg)  # TeamKeyError (exit status 2) before anything is served
    sim = MultiRobotWorld(world, settings=EmulatorSettings(time_scale=args.time_scale,
                                                           pace=args.pace), seed=args.seed)
    stop = threading.Event()
    print_lock = threading.Lock()

    def announcer(robot: str):
        def announce(path: str) -> None:
            with print_lock:
                print(json.dumps({"robot": robot, "device": path}), flush=True)
        return announce

    powered = threading.Event()
    if not args.start_together:
        powered.set()
    servers = {rid: PtyServer(emu, on_device=announcer(rid), powered=powered)
               for rid, emu in sim.emulators.items()}
    threads: list[threading.Thread] = []
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    published = 0
    by_pair: dict[str, int] = {}
    try:
        for server in servers.values():
            server.open()
        link.open()
        for rid, server in servers.items():
            thread = threading.Thread(target=server.serve_forever, name=f"pty-{rid}", daemon=True)
            thread.start()
            threads.append(thread)
        period_s = args.detect_period_ms / 1000.0
        while not powered.is_set() and not stop.is_set():
            if all(server.unpowered_bytes for server in servers.values()) \
                    and set(servers) <= link.alive_peers():
                powered.set()  # every robot's host is trying: all on at this instant
                log.info("mock-world: every robot's host is there; all switched on")
            else:
                stop.wait(0.005)
        next_check = time.monotonic()
        while not stop.is_set():
            snap = sim.snapshot()
            # the emulators' clock is the system's monotonic one (scaled inside each
            # emulator: emulated time = time_scale x elapsed): its instant on the wall clock
            taken_s = time.time() - (sim.clock.monotonic() - snap.clock_s)
            for robot, peer, det in snap.detections:
                msg = PeerDetection(robot=robot, peer=peer, range_m=det.range_m,
                                    bearing_rad=det.bearing_rad,
                                    range_std_m=sim.detector.range_std_m,
                                    bearing_std_rad=sim.detector.bearing_std_rad,
                                    time_s=taken_s)
                try:
                    link.send(Topic.DETECTIONS, msg)
                    published += 1
                    by_pair[f"{robot}>{peer}"] = by_pair.get(f"{robot}>{peer}", 0) + 1
                except TeamLinkError as err:
                    log.warning("mock-world: cannot publish a detection: %s", err)
            next_check += period_s
            stop.wait(max(0.0, next_check - time.monotonic()))
    finally:
        for server in servers.values():
            server.stop()
        for thread in threads:
            thread.join(timeout=2.0)
        for server in servers.values():
            server.close()
        link.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    requests = sum(len(emu.log) for emu in sim.emulators.values())
    counters = link.counters()
    print(f"polyslam mock-world: {len(servers)} robots, {requests} serial requests, "
          f"{published} detections published ({counters.bytes_sent} bytes; by pair: "
          f"{json.dumps(dict(sorted(by_pair.items())))})", file=sys.stderr)
    return 0
