"""``polyslam replay``: re-run the filter offline over recorded data.

Modes (one per invocation, a mutually exclusive group; each has a ``_replay_<mode>``
function below):

* ``--log FILE``: a daemon step log (firmware_bridge.daemon.steplog); reproduces the
  daemon's estimates bit for bit and checks them against every snapshot record.
* ``--carmen FILE``: a CARMEN laser log with corrected poses (firmware_bridge.carmen_replay):
  odometry made from the ground truth plus seeded noise, scored against the ground truth.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="re-run the filter over recorded data (daemon step log, CARMEN log)",
        description="Re-run the polynomial EKF SLAM offline over recorded sensor data.  "
                    "--log: a step log written by `polyslam run` (<state dir>/steps.log); "
                    "the replay is deterministic and is checked against the digest of every "
                    "snapshot the daemon wrote (exit status 1 on a mismatch).  --carmen: a "
                    "real laser log (CARMEN format) whose corrected poses are the ground "
                    "truth; the filter sees only noisy odometry made from them and the "
                    "chosen beams, and is scored for ATE, map error and NEES.")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--log", metavar="FILE", type=Path, help="daemon step log")
    from firmware_bridge.carmen_replay import add_carmen_arguments

    add_carmen_arguments(p.add_argument_group("CARMEN laser logs (--carmen)"), mode)
    p.add_argument("--json", metavar="FILE", type=Path,
                   help="write the result (final pose, map export, trajectory) as JSON")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    if args.log is not None:
        return _replay_steplog(args)
    if getattr(args, "carmen", None) is not None:
        from firmware_bridge.carmen_replay import run_carmen

        return run_carmen(args)
    raise AssertionError("argparse requires one mode")  # pragma: no cover


def _replay_steplog(args: argparse.Namespace) -> int:
    from firmware_bridge.daemon.steplog import replay_log

    result = replay_log(args.log)  # StepLogError -> exit 2 (cli.main)
    s = result.summary()
    pose = s["final_pose"]
    print(f"{args.log}: robot {s['robot_id']}, {s['steps']} steps ({s['steps_replayed']} "
          f"replayed over {s['sessions']} session(s), {s['torn_records']} torn record(s) "
          f"skipped)")
    print(f"final pose x {pose['x_m']:.4f} m  y {pose['y_m']:.4f} m  theta "
          f"{math.degrees(pose['theta_rad']):.2f} deg; {s['landmarks']} landmarks; "
          f"state digest {s['digest'][:16]}")
    verdict = "identical" if not result.mismatches else f"{len(result.mismatches)} MISMATCH(ES)"
    print(f"snapshots checked: {result.snapshots_checked}, {verdict}")
    for line in result.mismatches[:10]:
        print(f"  {line}", file=sys.stderr)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(s, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 1 if result.mismatches else 0
