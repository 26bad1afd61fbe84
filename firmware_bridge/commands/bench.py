"""``polyslam bench``: benchmarks (never timed tests)."""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmark the filter step (--core) or the serial link (--serial)",
        description="Benchmarks.  --core: one filter step (predict + 5 range updates + "
                    "extraction) at 16, 64 and 128 landmarks, beside filterpy's "
                    "ExtendedKalmanFilter doing the same predict and update, and tracemalloc "
                    "over 10 000 steps.  --serial: command round trips to the emulated "
                    "Khepera III over a pseudo-terminal.  --stack: the onboard loop against "
                    "the emulated robot.  --team: team-traffic latency over Zenoh on loopback.",
    )
    p.add_argument("--core", action="store_true", help="filter-step benchmark (default)")
    p.add_argument("--serial", action="store_true",
                   help="serial-link benchmark: round trips to `polyslam mock-serial` over a pty")
    p.add_argument("--stack", action="store_true",
                   help="full-stack benchmark: daemon loop against the emulated robot")
    p.add_argument("--team", action="store_true",
                   help="team-link benchmark: Hello and MapDelta round trips between two "
                        "Zenoh peers on loopback")
    p.add_argument("--steps", type=int, default=2000, help="timed steps per size (core)")
    p.add_argument("--memory-steps", type=int, default=10_000,
                   help="steps under tracemalloc (core)")
    p.add_argument("--json", metavar="FILE", type=Path, help="write the figures as JSON")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    result: dict = {"machine": {"platform": platform.platform(),
                                "processor": platform.processor() or platform.machine(),
                                "python": platform.python_version()}}
    if args.core or not (args.serial or args.stack or args.team):
        from firmware_bridge.core_bench import format_core_bench, run_core_bench

        core = run_core_bench(steps=args.steps, memory_steps=args.memory_steps,
                              progress=lambda msg: print(f"bench: {msg} ...", file=sys.stderr))
        result.update(core)
        print(format_core_bench(core))
    if args.serial:
        from firmware_bridge.serial_bench import format_serial_bench, run_serial_bench

        serial = run_serial_bench()
        result["serial"] = serial
        print(format_serial_bench(serial))
    if args.stack:
        from firmware_bridge.stack_bench import format_stack_bench, run_stack_bench

        stack = run_stack_bench()
        result["stack"] = stack
        print(format_stack_bench(stack))
    if args.team:
        from firmware_bridge.teamlink.bench import format_team_link_bench, run_team_link_bench

        team = run_team_link_bench()
        result["team"] = team
        print(format_team_link_bench(team))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
