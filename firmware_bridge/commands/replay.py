"""``polyslam replay``: re-run the filter offline over recorded data.

Two forms, one sub-command each:

* ``polyslam replay log FILE``: a daemon step log (firmware_bridge.daemon.steplog);
  reproduces the daemon's estimates bit for bit and checks them against every snapshot.
* ``polyslam replay carmen FILE``: a CARMEN laser log with corrected poses
  (firmware_bridge.carmen_replay): odometry made from the ground truth plus seeded noise,
  scored against the ground truth.

The options are defined here so that ``polyslam --help`` does not import the replay code.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from firmware_bridge.cli_args import (
    add_json_option,
    add_progress_option,
    add_rerun_option,
    non_negative_float,
    non_negative_int,
    output_dir,
    positive_float,
    positive_int,
    report_stream,
    verbosity_options,
    write_json,
)

LOG_DESCRIPTION = ("Replay a step log written by `polyslam run` (<state dir>/steps.log).  The "
                   "replay is deterministic and is checked against the digest of every "
                   "snapshot the daemon wrote: exit status 0 identical, 1 on a mismatch, 2 "
                   "an unreadable log.")
CARMEN_DESCRIPTION = ("Replay a real laser log (CARMEN format) whose corrected poses are the "
                      "ground truth.  The filter sees only noisy odometry made from them and "
                      "the chosen beams, and is scored for ATE, map error (nu, against the "
                      "cloud of every scan) and NEES.  'map full' counts the new polynomials "
                      "(own or received) that could not enter the map because all "
                      "max_landmarks slots (512 in a replay) were taken.")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay", help="re-run the filter over recorded data: `replay log FILE` (a daemon "
                       "step log), `replay carmen FILE` (a CARMEN laser log)",
        description="Re-run the polynomial EKF SLAM offline over recorded sensor data.  "
                    "`polyslam replay log FILE --help` and `polyslam replay carmen FILE "
                    "--help` describe the two forms.")
    forms = p.add_subparsers(dest="form", metavar="FORM", required=True)
    log_p = forms.add_parser("log", help="a daemon step log (bit-identical re-run)",
                             description=LOG_DESCRIPTION, parents=[verbosity_options()])
    log_p.add_argument("log", metavar="FILE", type=Path, help="daemon step log (steps.log)")
    add_json_option(log_p, "the result (final pose, map export, trajectory)")
    add_rerun_option(log_p)
    log_p.set_defaults(handler=_replay_steplog)
    carmen_p = forms.add_parser("carmen", help="a CARMEN laser log scored against its "
                                               "corrected poses",
                                description=CARMEN_DESCRIPTION,
                                parents=[verbosity_options()])
    add_carmen_arguments(carmen_p)
    carmen_p.set_defaults(handler=_replay_carmen)


def _angles(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected degrees separated by commas, got {text!r}"
                                         ) from None
    if not values or not all(math.isfinite(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected degrees separated by commas, got {text!r}")
    return values


def _odometry(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SLIP or SLIP,WHEELBASE_M, got {text!r}"
                                         ) from None
    if len(values) not in (1, 2):
        raise argparse.ArgumentTypeError(f"expected SLIP or SLIP,WHEELBASE_M, got {text!r}")
    if not (math.isfinite(values[0]) and values[0] >= 0):
        raise argparse.ArgumentTypeError(f"SLIP must be >= 0, got {text!r}")
    if len(values) == 2 and not (math.isfinite(values[1]) and values[1] > 0):
        raise argparse.ArgumentTypeError(f"WHEELBASE_M must be > 0, got {text!r}")
    return values


def add_carmen_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``polyslam replay carmen FILE``; the defaults left at None are those
    of :class:`firmware_bridge.carmen_replay.ReplaySettings`."""
    p = parser.add_argument
    p("log", metavar="FILE", type=Path,
      help="CARMEN laser log (FLASER/ROBOTLASER1 lines, .gz or plain) whose poses are the "
           "ground truth, e.g. ../shared/datasets/carmen/aces-corrected.log.gz")
    beams = parser.add_mutually_exclusive_group()
    beams.add_argument("--beams", type=positive_int, metavar="N",
                       help="use N laser beams evenly spaced over --fov-deg, both ends "
                            "included (37 over 180 deg = every 5 deg); default: the five "
                            "Khepera III ultrasound directions -90,-45,0,45,90 deg")
    beams.add_argument("--angles", type=_angles, metavar="A,B,...",
                       help="use the laser beams nearest these directions (deg, 0 = ahead, "
                            "positive to the left; a list that starts with a negative angle "
                            "takes '=': --angles=-90,0,90)")
    p("--fov-deg", type=positive_float, default=180.0, metavar="DEG",
      help="field of view the --beams are spread over (default 180)")
    p("--max-range", type=positive_float, default=None, metavar="M",
      help="beams longer than this are 'no return'; also the filter's max range (default 8 m)")
    p("--range-noise", type=non_negative_float, default=None, metavar="M",
      help="extra Gaussian noise std added to every range (default 0 m)")
    p("--odometry-noise", type=_odometry, metavar="SLIP[,WHEELBASE_M]", default=None,
      help="odometry model: relative std of each wheel's travel per rotate/translate/rotate "
           "primitive, and the virtual wheelbase; the filter is configured with the same "
           "values (default 0.005,0.5: per metre driven 0.35 cm along the path and 0.81 deg "
           "of heading; per 90 deg turned 0.32 deg)")
    p("--seed", type=non_negative_int, default=0, metavar="S",
      help="first seed of the odometry and range noise (default 0)")
    p("--runs", type=positive_int, default=1, metavar="N",
      help="Monte Carlo runs over seeds S..S+N-1; figures are averaged (default 1)")
    p("--steps", type=positive_int, default=None, metavar="N",
      help="use only the first N scans of the log (N >= 2)")
    p("--robots", type=positive_int, default=1, metavar="K",
      help="cut the log into K consecutive pieces replayed at once as K robots that exchange "
           "maps when they detect each other (default 1)")
    p("--detection-range", type=positive_float, default=None, metavar="M",
      help="robots detect each other within this range with a clear line of sight "
           "(judged from the scan cloud; default 3 m)")
    p("--scan-odometry", action="store_true", default=None,
      help="fuse the odometry with an alignment of the laser beams the filter is NOT given "
           "against a local map of the last scans' (laser odometry, independent of the "
           "filter's ranges; a Khepera has no such scan)")
    p("--scan-odometry-scans", type=positive_int, default=None, metavar="N",
      help="scans in the laser odometry's local map (default 5; 1 = scan to scan)")
    p("--config", type=Path, metavar="FILE",
      help="TOML file whose [slam] table overrides the replay's filter configuration")
    p("--out", type=output_dir, metavar="DIR",
      help="write a PNG per robot (and the team's) and a map export per robot")
    add_json_option(parser)
    add_progress_option(parser)
    add_rerun_option(parser)


def _replay_carmen(args: argparse.Namespace) -> int:
    from firmware_bridge.carmen_replay import run_carmen

    return run_carmen(args)


def _replay_steplog(args: argparse.Namespace) -> int:
    from firmware_bridge.daemon.steplog import replay_log

    live = None
    if args.rerun:
        from firmware_bridge.daemon.steplog import read_log
        from firmware_bridge.live_view import LiveView, StepLogView

        robot = str(read_log(args.log).header.get("robot_id"))  # StepLogError -> exit 2
        live = StepLogView(LiveView(args.rerun, recording=f"replay {args.log.name}"), robot)
    result = replay_log(args.log, on_step=None if live is None else live.after_step)
    s = result.summary()
    pose = s["final_pose"]
    out = report_stream(args.json)
    print(f"{args.log}: robot {s['robot_id']}, {s['steps']} steps ({s['steps_replayed']} "
          f"replayed over {s['sessions']} session(s), {s['torn_records']} torn record(s) "
          f"skipped)", file=out)
    print(f"final pose x {pose['x_m']:.4f} m  y {pose['y_m']:.4f} m  theta "
          f"{math.degrees(pose['theta_rad']):.2f} deg; {s['landmarks']} landmarks; "
          f"state digest {s['digest'][:16]}", file=out)
    verdict = "identical" if not result.mismatches else f"{len(result.mismatches)} MISMATCH(ES)"
    print(f"snapshots checked: {result.snapshots_checked}, {verdict}", file=out)
    for line in result.mismatches[:10]:
        print(f"  {line}", file=sys.stderr)
    if result.mismatches and result.merged_steps:
        print(f"  the daemon merged a teammate's map at step(s) "
              f"{', '.join(map(str, result.merged_steps))}: a replay does not re-apply merges "
              f"(the received messages are not logged), so the states differ from there on",
              file=sys.stderr)
    if live is not None:
        live.close(result.slam)
        if args.rerun.endswith(".rrd"):
            print(f"wrote {args.rerun} (view it: rerun {args.rerun})", file=out)
    if args.json:
        write_json(args.json, s, indent=1)
    return 1 if result.mismatches else 0
