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
from typing import TYPE_CHECKING, Any

from firmware_bridge.cli_args import UsageError, clock_file, non_negative_int

if TYPE_CHECKING:
    from firmware_bridge.teamlink.link import TeamLink
    from mock_hw.clock import SharedClock
    from mock_hw.detector import Detection, DetectorModel
    from mock_hw.lockstep_world import LockstepWorld
    from mock_hw.pty_server import PtyServer
    from mock_hw.team_world import MultiRobotWorld
    from mock_hw.world import World

log = logging.getLogger(__name__)

#: Wall-clock period of the simulated-time loop (detections, clock limits), s.
_SIM_TICK_S = 0.002
#: Wall time between two reminders of the robots a start still waits for, s.
_WAIT_NOTICE_S = 10.0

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

With --sim-clock DIR every robot runs on simulated time instead of the wall clock, on a
clock of its own: DIR/<robot>.clock (created; its path in the robot's JSON line, "clock"),
followed by that robot's `polyslam run --sim-clock FILE` in lockstep (as `polyslam
mock-serial --sim-clock`), so each robot's path is a function of the bytes its daemon sent,
however loaded the machine.  Detections are then computed every --detect-period-ms of
simulated time, at the instants both robots' motions have been decided past (a sleeping
daemon sends nothing before its wake-up), and stamped with that simulated instant.  No
robot's daemon starts a period before every daemon has ended its previous one and all are
on the team link, and the clocks move at most --time-scale simulated seconds per wall-clock
second: the team link's messages have that much wall time to arrive before the next
period.  For tests of the whole stack, never on a robot.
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
                   help="emulated seconds per real second; with --sim-clock the most "
                        "(default: 1)")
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
                   help="time between detection checks, wall clock; with --sim-clock "
                        "simulated time (default: 100)")
    p.add_argument("--pace", action=argparse.BooleanOptionalAction, default=True,
                   help="deliver serial bytes at the real 115200-baud rate (default: on)")
    p.add_argument("--start-together", action="store_true",
                   help="keep every robot switched off (requests unanswered) until each one's "
                        "host has written to it and is on the team link, then switch them all "
                        "on at once: their daemons' plans start within a reconnect interval "
                        "of each other")
    p.add_argument("--sim-clock", type=_clock_dir, default=None, metavar="DIR",
                   help="run every robot on simulated time, its clock in DIR/<robot>.clock "
                        "(see above; the robots start together, as with --start-together)")
    p.set_defaults(handler=run)


def _clock_dir(text: str) -> Path:
    """--sim-clock DIR: an existing directory."""
    path = Path(text)
    if not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is not a directory")
    return path


def run(args: argparse.Namespace) -> int:
    # imported here: every polyslam command (the daemon too) registers this one
    from firmware_bridge.teamlink.config import TeamLinkConfig
    from firmware_bridge.teamlink.link import TeamLink
    from mock_hw.emulator import EmulatorSettings
    from mock_hw.pty_server import PtyServer
    from mock_hw.team_world import MultiRobotWorld
    from mock_hw.world import load_world

    world = load_world(args.world)  # WorldError -> exit status 2
    cfg = TeamLinkConfig(team=args.team, robot_id=args.id, key_file=args.key,
                         listen=tuple(args.listen), connect=tuple(args.connect),
                         multicast_scouting=args.multicast_scouting, detections="none")
    clocks = _create_clocks(args.sim_clock, world) if args.sim_clock is not None else None
    link = TeamLink(cfg)  # TeamKeyError (exit status 2) before anything is served
    sim: MultiRobotWorld | LockstepWorld
    if clocks is None:
        sim = MultiRobotWorld(world, settings=EmulatorSettings(time_scale=args.time_scale,
                                                               pace=args.pace), seed=args.seed)
    else:
        from mock_hw.lockstep_world import LockstepWorld

        sim = LockstepWorld(world, clocks, settings=EmulatorSettings(pace=args.pace),
                            seed=args.seed, sample_period_s=args.detect_period_ms / 1000.0,
                            time_scale=args.time_scale)
    stop = threading.Event()
    print_lock = threading.Lock()

    def announcer(robot: str):
        def announce(path: str) -> None:
            line = {"robot": robot, "device": path}
            if clocks is not None:
                line["clock"] = str(clocks[robot].path)
            with print_lock:
                print(json.dumps(line), flush=True)
        return announce

    powered = threading.Event()
    if not args.start_together or clocks is not None:
        powered.set()  # on simulated clocks the robots start together anyway (held at 0)
    servers = {rid: PtyServer(emu, on_device=announcer(rid), powered=powered)
               for rid, emu in sim.emulators.items()}
    threads: list[threading.Thread] = []
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    publisher = _Publisher(link, sim.detector)
    try:
        for server in servers.values():
            server.open()
        link.open()
        for rid, server in servers.items():
            thread = threading.Thread(target=server.serve_forever, name=f"pty-{rid}", daemon=True)
            thread.start()
            threads.append(thread)
        if clocks is None:
            _serve_wall_clock(sim, servers, powered, link, publisher, stop,
                              args.detect_period_ms / 1000.0)
        else:
            _serve_simulated_time(sim, link, publisher, stop)
    finally:
        if clocks is not None:
            sim.release_all()  # no daemon stays held by a world that is gone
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
          f"{publisher.published} detections published ({counters.bytes_sent} bytes; by pair: "
          f"{json.dumps(dict(sorted(publisher.by_pair.items())))})", file=sys.stderr)
    return 0


def _create_clocks(directory: Path, world: World) -> dict[str, SharedClock]:
    """DIR/<robot>.clock for every robot, held at time 0 (limit 0)."""
    from mock_hw.clock import SharedClock

    paths = {spec.robot_id: directory / f"{spec.robot_id}.clock" for spec in world.robots}
    for path in paths.values():
        try:
            clock_file(str(path))
        except argparse.ArgumentTypeError as err:
            raise UsageError(f"--sim-clock: {err}") from None
    try:
        return {rid: SharedClock.create(path, limit_s=0.0) for rid, path in paths.items()}
    except OSError as err:
        raise UsageError(f"--sim-clock: cannot create the clock file: "
                         f"{err.strerror or err}: {err.filename}") from None


class _Publisher:
    """Detections onto the team link, counted per ordered pair."""

    def __init__(self, link: TeamLink, detector: DetectorModel) -> None:
        self.link, self.detector = link, detector
        self.published = 0
        self.by_pair: dict[str, int] = {}

    def publish(self, robot: str, peer: str, det: Detection, time_s: float) -> None:
        from firmware_bridge.teamlink.config import Topic
        from firmware_bridge.teamlink.detection import PeerDetection
        from firmware_bridge.teamlink.errors import TeamLinkError

        msg = PeerDetection(robot=robot, peer=peer, range_m=det.range_m,
                            bearing_rad=det.bearing_rad, range_std_m=self.detector.range_std_m,
                            bearing_std_rad=self.detector.bearing_std_rad, time_s=time_s)
        try:
            self.link.send(Topic.DETECTIONS, msg)
        except TeamLinkError as err:
            log.warning("mock-world: cannot publish a detection: %s", err)
            return
        self.published += 1
        self.by_pair[f"{robot}>{peer}"] = self.by_pair.get(f"{robot}>{peer}", 0) + 1


class _WaitNotice:
    """A warning every ``_WAIT_NOTICE_S`` of wall time naming the robots a start still
    waits for (a robot without a daemon would otherwise hold the others silently)."""

    def __init__(self, what: str, why: str) -> None:
        self.what, self.why = what, why
        self._start_s = time.monotonic()
        self._due_s = self._start_s + _WAIT_NOTICE_S

    def check(self, missing: set[str]) -> None:
        now = time.monotonic()
        if now >= self._due_s:
            log.warning("mock-world: waiting %.0f s for the %s%s of %s: %s", now - self._start_s,
                        self.what, "s" if len(missing) > 1 else "", ", ".join(sorted(missing)),
                        self.why)
            self._due_s = now + _WAIT_NOTICE_S


def _serve_wall_clock(sim: MultiRobotWorld, servers: dict[str, PtyServer],
                      powered: threading.Event, link: TeamLink, publisher: _Publisher,
                      stop: threading.Event, period_s: float) -> None:
    """The robots on the wall clock: detections of the poses every ``period_s``."""
    notice = _WaitNotice("host", "all stay switched off until each one has written to "
                                 f"its robot and is on the team link (team {link.config.team!r})")
    while not powered.is_set() and not stop.is_set():
        missing = {rid for rid, server in servers.items() if not server.unpowered_bytes}
        missing |= set(servers) - link.alive_peers()
        if not missing:
            powered.set()  # every robot's host is trying: all on at this instant
            log.info("mock-world: every robot's host is there; all switched on")
        else:
            notice.check(missing)
            stop.wait(0.005)
    next_check = time.monotonic()
    while not stop.is_set():
        snap = sim.snapshot()
        # the emulators' clock is the system's monotonic one (scaled inside each
        # emulator: emulated time = time_scale x elapsed): its instant on the wall clock
        taken_s = time.time() - (sim.clock.monotonic() - snap.clock_s)
        for robot, peer, det in snap.detections:
            publisher.publish(robot, peer, det, taken_s)
        next_check += period_s
        stop.wait(max(0.0, next_check - time.monotonic()))


def _serve_simulated_time(sim: LockstepWorld, link: TeamLink, publisher: _Publisher,
                          stop: threading.Event) -> None:
    """The robots on their own clocks: held at 0 until every robot's daemon is on the team
    link, then released period by period (:meth:`LockstepWorld.release`), each detection
    published before any clock may pass its instant."""
    notice = _WaitNotice("daemon", "every robot of the world needs its `polyslam run "
                                   "--sim-clock` on the team link (team "
                                   f"{link.config.team!r}); all are held at time 0")
    while (missing := set(sim.clocks) - link.alive_peers()) and not stop.is_set():
        notice.check(missing)
        stop.wait(0.005)
    log.info("mock-world: every robot's daemon is on the team link; simulated time runs")
    last = time.monotonic()
    while not stop.is_set():
        for d in sim.new_detections():
            publisher.publish(d.robot, d.peer, d.detection, d.time_s)
        now = time.monotonic()
        sim.release(now - last, now)
        last = now
        stop.wait(_SIM_TICK_S)
