"""``polyslam status``: what a running robot daemon is doing (from its status.json)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from firmware_bridge.cli_args import STDOUT, add_json_option, positive_float, write_json


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "status", help="show a running robot's pose, map, loop timing and link counters",
        description="Read the status file that `polyslam run` rewrites when its state "
                    "changes and every [state] status_interval_s (<state dir>/status.json) "
                    "and summarise it.  Exit status 0 when the daemon is running and "
                    "updated it within 3 periods or one period and twice the interval "
                    "(at least 5 s), 1 otherwise, 2 when there is no readable status file.")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--state-dir", metavar="DIR", type=Path,
                       help="the daemon's state directory (systemd: /var/lib/polyslam/<id>)")
    where.add_argument("--file", metavar="FILE", type=Path, help="a status.json file")
    add_json_option(p, "the raw status", file_optional=True)
    p.add_argument("--watch", type=positive_float, default=None, metavar="S",
                   help="refresh every S seconds until interrupted")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from firmware_bridge.daemon.state import STATUS_FILE
    from firmware_bridge.daemon.status import StatusError, format_status, is_live, read_status

    path = args.file if args.file is not None else args.state_dir / STATUS_FILE
    while True:
        try:
            status = read_status(path)
        except StatusError as err:
            print(f"polyslam: error: {err}", file=sys.stderr)
            return 2
        if args.json == STDOUT:
            write_json(STDOUT, status, indent=1)
        else:
            if args.json is not None:
                write_json(args.json, status, indent=1)
            print(format_status(status), flush=True)
        if args.watch is None:
            return 0 if is_live(status) else 1
        time.sleep(args.watch)
        print()
