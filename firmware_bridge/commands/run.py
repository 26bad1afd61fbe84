"""``polyslam run``: the onboard daemon of one robot (docs/daemon.md, docs/deploy.md)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from firmware_bridge.cli_args import add_rerun_option, non_negative_int

if TYPE_CHECKING:
    from firmware_bridge.daemon.config import DaemonConfig

DESCRIPTION = """\
Run one robot: each period read the encoders and the ultrasound sensors, step the
polynomial EKF SLAM, command the wheels from the motion plan (IR proximity overrides it),
log the raw data, snapshot the filter every N steps and at shutdown, and resume from the
snapshot on start.  Under systemd (Type=notify) it sends READY=1 once its state is
loaded (so the watchdog also covers the wait for the robot) and WATCHDOG=1 every
period.  SIGTERM / SIGINT: stop the wheels, snapshot, exit 0.

exit status: 0 stopped (signal, end of the plan, --max-steps); 1 an unexpected error or
a team link that cannot open (after stopping the wheels); 2 a bad configuration file, a
refused snapshot or a state directory in use.  Every failed start after the configuration
was read sends the stop command first (except when another daemon holds the state
directory: its robot); `polyslam stop --config FILE` sends it after a kill (the unit's
ExecStopPost=).
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the onboard SLAM daemon of one robot",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", type=Path, required=True,
                   help="robot TOML file (example: deploy/robot.example.toml)")
    p.add_argument("--max-steps", type=non_negative_int, default=None, metavar="N",
                   help="stop once the map has N steps (overrides [loop] max_steps)")
    add_rerun_option(p)
    p.add_argument("--sim-clock", metavar="FILE", type=Path, default=None,
                   help="follow the simulated time in FILE (made by `polyslam mock-serial "
                        "--sim-clock` or `polyslam mock-world --sim-clock DIR`) instead of "
                        "the wall clock, the team link's detections and rendezvous timing "
                        "too: for tests of the whole stack against the emulator, never on a "
                        "robot")
    p.add_argument("--check", action="store_true",
                   help="only validate the configuration and the team key file, print a "
                        "summary and exit")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from firmware_bridge.daemon.config import load_daemon_config
    from firmware_bridge.daemon.loop import Daemon
    from firmware_bridge.daemon.state import StateDirError

    cfg = load_daemon_config(args.config)  # DaemonConfigError -> exit 2 (cli.main)
    if args.max_steps is not None:
        cfg = dataclasses.replace(cfg, loop=dataclasses.replace(cfg.loop,
                                                                max_steps=args.max_steps))
    if args.check:
        check_files(cfg)  # TeamKeyError (an InputFileError) -> exit 2, as `run` refuses it
        print(describe(cfg))
        return 0
    if args.verbose == 0 and not args.quiet:  # the daemon's state changes are worth a line
        logging.getLogger("firmware_bridge.daemon").setLevel(logging.INFO)
    clock = None
    if args.sim_clock is not None:
        from mock_hw.clock import SharedClock

        clock = SharedClock.open(args.sim_clock)  # ClockFileError -> exit 2 (cli.main)
        logging.getLogger("firmware_bridge.daemon").warning(
            "%s: on simulated time from %s (a test run, not a robot)", cfg.robot_id,
            args.sim_clock)
    try:
        daemon = Daemon(cfg, clock=clock)
    except BaseException:  # e.g. an unusable team key: the robot must not keep moving
        stop_after_failed_start(cfg)
        raise
    live = None
    if args.rerun:  # only when asked: the daemon never imports rerun otherwise
        from firmware_bridge.live_view import DaemonView, LiveView

        live = DaemonView(LiveView(args.rerun, recording=f"run {cfg.robot_id}"), cfg.robot_id)
        daemon.on_step = lambda _timing: live.after_step(daemon.slam, daemon.last_ranges_m)
    team_errors: tuple[type[Exception], ...] = ()
    if cfg.team is not None:  # the daemon has imported the team link then anyway
        from firmware_bridge.teamlink.errors import TransportError

        team_errors = (TransportError,)
    previous = {sig: signal.signal(sig, lambda signum, _frame: daemon.request_stop(
        signal.Signals(signum).name)) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        reason = daemon.run()
    except StateDirError as err:
        print(f"polyslam: error: {err}", file=sys.stderr)
        return 2
    except team_errors as err:  # e.g. a listen endpoint in use; the wheels are stopped
        print(f"polyslam: error: {cfg.robot_id}: team link: {err}", file=sys.stderr)
        return 1  # not 2: the endpoint may be free at systemd's restart
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if live is not None:
            live.close(daemon.slam)
        if clock is not None:
            clock.leave()  # a mock-world barrier stops waiting for this robot
            clock.close()
    print(f"polyslam run: {cfg.robot_id} stopped at step {daemon.slam.step_count} ({reason})",
          file=sys.stderr)
    return 0


def check_files(cfg: DaemonConfig) -> None:
    """What ``run`` reads besides the configuration and refuses: the team key file."""
    if cfg.team is not None:
        from firmware_bridge.teamlink.config import load_team_key

        load_team_key(cfg.team.key_file)


def stop_after_failed_start(cfg: DaemonConfig) -> None:
    """The stop command on a start that failed before the daemon's own shutdown exists."""
    from firmware_bridge.daemon.link import stop_robot

    stopped, error = stop_robot(cfg.serial)
    log = logging.getLogger("firmware_bridge.daemon")
    if stopped:
        log.warning("%s: start failed: wheels stopped", cfg.robot_id)
    else:
        log.error("%s: start failed and the stop command did not go through: %s",
                  cfg.robot_id, error)


def describe(cfg: DaemonConfig) -> str:
    """One paragraph about a validated configuration (``--check``)."""
    m = cfg.motion
    plan = (f"schedule of {len(m.schedule)} steps from {m.schedule_source}, then {m.at_end}"
            if m.plan == "schedule" else m.plan)
    return (f"{cfg.source}: configuration OK\n"
            f"  robot {cfg.robot_id} on {cfg.serial.url} ({cfg.serial.baudrate} baud, timeout "
            f"{cfg.serial.timeout_s} s, {cfg.serial.retries} retries)\n"
            f"  period {cfg.loop.period_s} s, ultrasound {list(cfg.sensors.ultrasound)}, "
            f"plan: {plan}\n"
            f"  IR stop below {cfg.safety.ir_stop_m} m; state in {cfg.state.dir} (snapshot every "
            f"{cfg.state.snapshot_every} steps, step log {'on' if cfg.state.step_log else 'off'})"
            + ("\n  no [team]: the robot works alone" if cfg.team is None else
               f"\n  team {cfg.team.team!r} ({cfg.team.backend}), key {cfg.team.key_file} OK; "
               f"listen {list(cfg.team.listen)}, connect {list(cfg.team.connect)}, multicast "
               f"scouting {'on' if cfg.team.multicast_scouting else 'off'}"))
