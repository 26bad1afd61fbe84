"""``polyslam mock-serial``: an emulated Khepera III on a pseudo-terminal."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from firmware_bridge.cli_args import (
    UsageError,
    clock_file,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    probability,
)

if TYPE_CHECKING:  # the emulator waits for `mock-serial` to run (fast `polyslam` start)
    from drivers.units import FirmwareVersion

DESCRIPTION = """\
Serve an emulated Khepera III on a pseudo-terminal.  The robot answers the K-Team serial
command table (kh3server) from the simulated world: encoders integrate the commanded
wheel speeds with slip noise, ultrasound and IR come from ray casts.

The first line of standard output is the device path (e.g. /dev/pts/7); open it at
115200 8N1 with any serial program, e.g. Khepera3("/dev/pts/7").  After an injected
hang-up a new device is opened and its path printed on a new line (use --link for a
stable path).  Serves until SIGINT or SIGTERM; exit status 0.

With --sim-clock FILE the robot runs on simulated time instead of the wall clock: FILE is
created holding time 0, and `polyslam run --sim-clock FILE` follows it (lockstep: the
daemon's waits and the robot's replies move the time, so a run is the same however loaded
the machine is).  For tests of the whole stack, never on a robot.
"""

EPILOG = """\
fault probabilities are per reply, drawn from --seed; see docs/khepera3-driver.md.
example: polyslam mock-serial --robot r1 --no-pace --drop 0.05 --garbage 0.05
"""


def _link_path(text: str) -> Path:
    """--link PATH: a symbolic link (or nothing yet) in an existing writable directory."""
    path = Path(text)
    if path.is_dir() and not path.is_symlink():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give the path of the link "
                                         "to create, e.g. /tmp/khepera3-r1")
    if path.exists() and not path.is_symlink():
        raise argparse.ArgumentTypeError(f"{text!r} exists and is not a symbolic link "
                                         "(refusing to replace it)")
    parent = path.absolute().parent
    if not parent.is_dir():
        raise argparse.ArgumentTypeError(f"directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"directory {str(parent)!r} is not writable")
    return path


def _firmware(text: str) -> FirmwareVersion:
    from drivers.units import FirmwareVersion

    try:
        return FirmwareVersion.parse(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def register(sub: Any) -> None:
    parser = sub.add_parser(
        "mock-serial", help="serve an emulated Khepera III on a pseudo-terminal",
        description=DESCRIPTION, epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", metavar="FILE", default=None,
                        help="world TOML file or packaged world name (default: paper)")
    parser.add_argument("--robot", metavar="ID", required=True,
                        help="robot of the world whose start pose is used, e.g. r1")
    parser.add_argument("--seed", type=non_negative_int, default=0, metavar="S",
                        help="seed of sensor/motion noise and faults (default: 0)")
    parser.add_argument("--time-scale", type=positive_float, default=1.0, metavar="X",
                        help="emulated seconds per real second (default: 1)")
    parser.add_argument("--pace", action=argparse.BooleanOptionalAction, default=True,
                        help="deliver bytes at the real 115200-baud rate (default: on)")
    parser.add_argument("--firmware", type=_firmware, default="3.0",
                        metavar="V.R",
                        help="firmware version reported by B; <3.0 and >=3.0 use different "
                             "unit factors (default: 3.0)")
    parser.add_argument("--processing-ms", type=non_negative_float, default=0.0, metavar="MS",
                        help="firmware processing time before each reply (default: 0)")
    parser.add_argument("--link", metavar="PATH", default=None, type=_link_path,
                        help="keep a symbolic link at PATH pointing to the current device")
    parser.add_argument("--sim-clock", metavar="FILE", default=None, type=clock_file,
                        help="run on simulated time kept in FILE (created; replaced if it is "
                             "a clock file already) instead of the wall clock")
    faults = parser.add_argument_group("fault injection (probability per reply)")
    faults.add_argument("--drop", type=probability, default=0.0, metavar="P",
                        help="the reply is never sent")
    faults.add_argument("--corrupt", type=probability, default=0.0, metavar="P",
                        help="--corrupt-bytes bytes of the reply become 0x80-0xFF")
    faults.add_argument("--corrupt-bytes", type=positive_int, default=1, metavar="N",
                        help="bytes changed per corrupted reply (default: 1)")
    faults.add_argument("--split", type=probability, default=0.0, metavar="P",
                        help="the reply is sent in 2-4 pieces")
    faults.add_argument("--split-gap-ms", type=non_negative_float, default=2.0, metavar="MS",
                        help="pause between the pieces of a split reply (default: 2)")
    faults.add_argument("--delay", type=probability, default=0.0, metavar="P",
                        help="the reply is sent late; requests meanwhile are dropped")
    faults.add_argument("--delay-ms", type=non_negative_float, default=500.0, metavar="MS",
                        help="lateness of a delayed reply (default: 500)")
    faults.add_argument("--garbage", type=probability, default=0.0, metavar="P",
                        help="a line of noise precedes the reply")
    faults.add_argument("--hangup", type=probability, default=0.0, metavar="P",
                        help="the device hangs up instead of replying; a new pty follows")
    faults.add_argument("--hangup-ms", type=non_negative_float, default=500.0, metavar="MS",
                        help="time until the new pseudo-terminal opens (default: 500)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from mock_hw.clock import SharedClock, SystemClock
    from mock_hw.emulator import EmulatorSettings, FaultSettings, Khepera3Emulator
    from mock_hw.pty_server import PtyServer
    from mock_hw.world import load_world

    world = load_world(args.world)  # WorldError -> exit status 2 (firmware_bridge.cli)
    world.robot(args.robot)
    settings = EmulatorSettings(firmware=args.firmware, pace=args.pace,
                                time_scale=args.time_scale,
                                processing_s=args.processing_ms / 1000.0)
    faults = FaultSettings(drop=args.drop, corrupt=args.corrupt,
                           corrupt_bytes=args.corrupt_bytes, split=args.split,
                           split_gap_s=args.split_gap_ms / 1000.0, delay=args.delay,
                           delay_s=args.delay_ms / 1000.0, garbage=args.garbage,
                           hangup=args.hangup, hangup_s=args.hangup_ms / 1000.0)
    try:
        clock = SharedClock.create(args.sim_clock) if args.sim_clock else SystemClock()
    except OSError as err:
        raise UsageError(f"cannot create the clock file: {err.strerror or err}: "
                         f"{args.sim_clock}") from None
    emulator = Khepera3Emulator(world, args.robot, settings=settings, faults=faults,
                                seed=args.seed, clock=clock)

    def announce(path: str) -> None:
        print(path, flush=True)

    server = PtyServer(emulator, link=args.link, on_device=announce)
    previous = {sig: signal.signal(sig, lambda *_: server.stop())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            server.open()
        except OSError as err:  # e.g. the link's directory went away since the check
            server.close()
            raise UsageError(f"cannot serve: {err.strerror or err}: {err.filename}") from None
        with server:
            server.serve_forever()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print(f"polyslam mock-serial: served {len(emulator.log)} requests, "
          f"{server.hangups} hang-ups", file=sys.stderr)
    return 0
