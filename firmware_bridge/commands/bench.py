"""``polyslam bench``: benchmarks (never timed tests)."""

from __future__ import annotations

import argparse
import platform
import sys

from firmware_bridge.cli_args import (
    UsageError,
    add_json_option,
    positive_float,
    positive_int,
    report_stream,
    write_json,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="benchmarks: filter step (--core, default), serial link (--serial), onboard "
             "loop (--stack), loop memory (--loop-memory), team link (--team), fleet "
             "(--team-scale N); combinable",
        description="Benchmarks.  --core: one filter step (predict + 5 range updates + "
                    "extraction) at 16, 64 and 128 landmarks, beside filterpy's "
                    "ExtendedKalmanFilter doing the same predict and update, and tracemalloc "
                    "over 10 000 steps.  --serial: command round trips to the emulated "
                    "Khepera III over a pseudo-terminal.  --stack: the onboard loop against "
                    "the emulated robot.  --loop-memory: tracemalloc over 10 000 daemon loop steps "
                    "(in process, virtual clock).  --team: team-traffic latency over Zenoh on loopback.  "
                    "--team-scale N: N daemons and mock-world over Zenoh.  "
                    "The modes combine (--serial --stack runs both); none given means --core.",
    )
    p.add_argument("--core", action="store_true", help="filter-step benchmark (default)")
    p.add_argument("--serial", action="store_true",
                   help="serial-link benchmark: round trips to `polyslam mock-serial` over a pty")
    p.add_argument("--stack", action="store_true",
                   help="full-stack benchmark: daemon loop against the emulated robot")
    p.add_argument("--loop-memory", type=positive_int, nargs="?", const=10_000, metavar="STEPS",
                   help="tracemalloc over STEPS (default 10000) steps of the whole daemon loop, "
                        "in process against the emulator on a virtual clock")
    p.add_argument("--team", action="store_true",
                   help="team-link benchmark: Hello and MapDelta round trips between two "
                        "Zenoh peers on loopback")
    p.add_argument("--team-scale", type=positive_int, metavar="N",
                   help="fleet benchmark: mock-world with N robots in a generated world and "
                        "N `polyslam run` daemons over Zenoh (docs/team-link.md)")
    p.add_argument("--time-scale", type=positive_float, default=2.0, metavar="X",
                   help="emulated seconds per real second (team-scale; default 2)")
    p.add_argument("--steps", type=positive_int, default=2000, metavar="N",
                   help="timed steps per size (core; default 2000)")
    p.add_argument("--memory-steps", type=positive_int, default=10_000, metavar="N",
                   help="steps under tracemalloc (core; default 10000)")
    add_json_option(p, "the figures")
    p.set_defaults(handler=run)


def _has_filterpy() -> bool:
    try:
        import filterpy.kalman  # noqa: F401
    except ImportError:
        return False
    return True


def run(args: argparse.Namespace) -> int:
    result: dict = {"machine": {"platform": platform.platform(),
                                "processor": platform.processor() or platform.machine(),
                                "python": platform.python_version()}}
    out = report_stream(args.json)
    core_mode = args.core or not (args.serial or args.stack or args.team or args.team_scale
                                  or args.loop_memory)
    if core_mode and not _has_filterpy():
        raise UsageError("bench --core compares against filterpy, which is not installed: "
                         "pip install 'polyslam[test]' (or pip install filterpy)")
    if core_mode:
        from firmware_bridge.core_bench import format_core_bench, run_core_bench

        core = run_core_bench(steps=args.steps, memory_steps=args.memory_steps,
                              progress=lambda msg: print(f"bench: {msg} ...", file=sys.stderr))
        result.update(core)
        print(format_core_bench(core), file=out)
    if args.serial:
        from firmware_bridge.serial_bench import format_serial_bench, run_serial_bench

        serial = run_serial_bench()
        result["serial"] = serial
        print(format_serial_bench(serial), file=out)
    if args.stack:
        from firmware_bridge.stack_bench import format_stack_bench, run_stack_bench

        stack = run_stack_bench()
        result["stack"] = stack
        print(format_stack_bench(stack), file=out)
    if args.loop_memory:
        from firmware_bridge.stack_bench import format_loop_memory_bench, run_loop_memory_bench

        memory = run_loop_memory_bench(
            args.loop_memory, warmup_steps=min(1000, args.loop_memory // 10),
            sample_every=max(1, args.loop_memory // 10),
            progress=lambda msg: print(f"bench: {msg}", file=sys.stderr))
        result["loop_memory"] = memory
        print(format_loop_memory_bench(memory), file=out)
    if args.team:
        from firmware_bridge.teamlink.bench import format_team_link_bench, run_team_link_bench

        team = run_team_link_bench()
        result["team"] = team
        print(format_team_link_bench(team), file=out)
    if args.team_scale:
        from firmware_bridge.team_scale_bench import format_team_scale_bench, run_team_scale_bench

        fleet = run_team_scale_bench(args.team_scale, time_scale=args.time_scale,
                                     progress=lambda msg: print(f"bench: {msg}",
                                                                file=sys.stderr))
        result["team_scale"] = fleet
        print(format_team_scale_bench(fleet), file=out)
    if args.json:
        write_json(args.json, result)
    return 0
