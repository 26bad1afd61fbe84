"""The ``polyslam`` command line: ``polyslam <command> --help`` explains each command."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from slam_core.errors import InputFileError

#: command modules under firmware_bridge.commands, in --help order
COMMAND_MODULES = ("simulate", "bench", "mock_serial", "mock_world", "run", "status", "replay")

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="polyslam",
        description="Decentralized polynomial-based EKF SLAM for a team of Khepera III robots.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"firmware_bridge.commands.{name}")
        except ModuleNotFoundError as err:
            if err.name != f"firmware_bridge.commands.{name}":
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=(logging.WARNING, logging.INFO, logging.DEBUG)[min(args.verbose, 2)],
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.handler(args) or 0)
    except InputFileError as err:
        print(f"polyslam: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
