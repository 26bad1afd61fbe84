"""Full-stack benchmark: the daemon's control loop against the emulated robot on a pty.

``polyslam mock-serial`` runs in its own process with real 115200-baud byte pacing; the
daemon loop (:class:`firmware_bridge.daemon.loop.Daemon`, real clock, step log and
snapshots on, status file rewritten every period) runs in this process and drives the
robot along a world's control schedule for N steps.  Measured per step:

* serial I/O: R + G,1..G,5 + N + D (the reads and the wheel command);
* predict, update, extraction: from :class:`slam_core.slam.StepReport`;
* loop work: wake-up to end of the period's bookkeeping (log, snapshot, status);
* CPU: process CPU time of the daemon over the run, per step.

Time-scaled: the emulator runs ``time_scale`` emulated seconds per second and the period
is ``1 s / time_scale``, so the robot moves as it would at T = 1 s.  The latencies are real
(the wire time does not scale); the CPU per step does not depend on the period, so "CPU at
T = 1 s" is CPU per step / 1 s.  What scaling changes: the robot moves ``time_scale``
times farther during the ~40 ms of reads, which skews ranges against odometry (the map
error reported here is worse than at T = 1 s for that reason).

Not a timed test.  ``run_stack_bench`` returns a dict, ``format_stack_bench`` a table.
"""

from __future__ import annotations

import contextlib
import os
import platform
import resource
import select
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

_START_TIMEOUT_S = 30.0


class MockSerialProcess:
    """``polyslam mock-serial`` in a child process, as a context manager.

    Parameters
    ----------
    args
        Extra command-line arguments (``--robot`` is required by the command).
    link
        ``--link`` path: a stable symlink to the current pty (survives hang-ups).

    Attributes: ``device`` (the first pty path printed), ``proc`` (the Popen).
    """

    def __init__(self, args: list[str], link: str | Path | None = None,
                 env: dict[str, str] | None = None) -> None:
        self.cmd = [sys.executable, "-m", "firmware_bridge.cli", "mock-serial", *args]
        if link is not None:
            self.cmd += ["--link", str(link)]
        self.env = env
        self.proc: subprocess.Popen[str] | None = None
        self.device = ""
        self.stderr = ""

    def __enter__(self) -> MockSerialProcess:
        self.proc = subprocess.Popen(self.cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=self.env)
        ready, _, _ = select.select([self.proc.stdout], [], [], _START_TIMEOUT_S)
        self.device = self.proc.stdout.readline().strip() if ready else ""
        if not self.device:
            self.stop()
            raise RuntimeError(f"polyslam mock-serial did not start: {self.stderr.strip()}")
        return self

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit status."""
        proc = self.proc
        if proc is None:
            return 0
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            _, self.stderr = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, self.stderr = proc.communicate()
        return proc.returncode

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s, float) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def run_stack_bench(steps: int = 200, *, time_scale: float = 10.0, robot: str = "r3",
                    seed: int = 0, world: str | None = None, pace: bool = True,
                    progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the daemon against ``polyslam mock-serial`` over a pty for ``steps`` steps.

    Parameters
    ----------
    steps
        Filter steps measured (the robot follows ``robot``'s schedule; beyond its end the
        wheels stand still).
    time_scale
        Emulated seconds per second; the period is ``world period / time_scale``.
    robot, seed, world
        Robot of the world (default: the paper arena), emulator seed.
    pace
        115200-baud byte pacing in the emulator (default on).

    Returns
    -------
    dict
        ``machine``, ``steps``, ``period_s``, ``time_scale``, ``pace``;
        ``latency`` (``serial_io``, ``predict``, ``update``, ``extraction``, ``loop_work``,
        ``wake_late``: ``median_ms``, ``p99_ms``, ``max_ms``); ``cpu`` (``daemon_cpu_s``,
        ``wall_s``, ``cpu_per_step_ms``, ``cpu_percent_at_T1``, ``cpu_percent_measured``,
        ``emulator_cpu_s``); ``overruns``, ``skipped_periods``, ``link`` counters;
        ``map`` (``landmarks``, ``map_error_m``).
    """
    from firmware_bridge.daemon.config import config_from_document
    from firmware_bridge.daemon.loop import Daemon, StepTiming
    from firmware_bridge.daemon.notify import SystemdNotifier
    from mock_hw.world import load_world
    from slam_core import metrics
    from slam_core.geometry import transform_points

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    w = load_world(world)
    spec = w.robot(robot)
    period = w.period_s / time_scale
    timings: list[StepTiming] = []
    with tempfile.TemporaryDirectory(prefix="polyslam-stack-bench-") as tmp:
        link = Path(tmp) / "k3"
        args = ["--robot", robot, "--seed", str(seed), "--time-scale", str(time_scale),
                "--pace" if pace else "--no-pace"]
        if world is not None:
            args += ["--world", world]
        children_before = resource.getrusage(resource.RUSAGE_CHILDREN)
        with MockSerialProcess(args, link=link) as emulator:
            doc = {"robot_id": robot,
                   "serial": {"url": str(link), "timeout_s": max(0.05, period / 2)},
                   "loop": {"period_s": period, "max_steps": steps,
                            "reconnect_interval_s": period},
                   "motion": {"plan": "schedule", "schedule_file": str(w.source),
                              "schedule_robot": robot, "at_end": "stop"},
                   "state": {"dir": str(Path(tmp) / "state"), "snapshot_every": 10},
                   "slam": {"metres_per_count": 3.068e-5}}
            cfg = config_from_document(doc)
            daemon = Daemon(cfg, notifier=SystemdNotifier({}), on_step=timings.append)
            if progress:
                progress(f"{steps} steps at T = {1e3 * period:.0f} ms, emulator x{time_scale:g}")
            cpu0, wall0 = time.process_time(), time.perf_counter()
            daemon.run()
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            emulator.stop()
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
    emulator_cpu = (children.ru_utime + children.ru_stime
                    - children_before.ru_utime - children_before.ru_stime)
    n = len(timings)
    totals = daemon.counter_totals()
    nu, _ = metrics.map_error(daemon.slam.export_map(), w.distance_to_boundary,
                              lambda pts: transform_points(spec.start_pose, pts))
    return {
        "machine": {"machine": platform.machine(), "cpus": os.cpu_count(),
                    "python": platform.python_version(), "system": platform.system()},
        "steps": n, "period_s": period, "time_scale": time_scale, "pace": pace, "robot": robot,
        "latency": {
            "serial_io": _percentiles_ms([t.io_s for t in timings]),
            "predict": _percentiles_ms([t.predict_s for t in timings]),
            "update": _percentiles_ms([t.update_s for t in timings]),
            "extraction": _percentiles_ms([t.extraction_s for t in timings]),
            "loop_work": _percentiles_ms([t.work_s for t in timings]),
            "wake_late": _percentiles_ms([t.late_s for t in timings]),
        },
        "cpu": {"daemon_cpu_s": cpu, "wall_s": wall, "cpu_per_step_ms": 1e3 * cpu / max(n, 1),
                "cpu_percent_at_T1": 100.0 * cpu / max(n, 1) / w.period_s,
                "cpu_percent_measured": 100.0 * cpu / wall, "emulator_cpu_s": emulator_cpu},
        "overruns": totals.get("overruns", 0), "skipped_periods": totals.get("skipped_periods", 0),
        "link": {k: totals.get(k, 0) for k in ("commands", "retries", "timeouts",
                                               "protocol_errors", "connection_errors")},
        "map": {"landmarks": daemon.slam.landmarks.count, "map_error_m": nu},
    }


def format_stack_bench(result: dict[str, Any]) -> str:
    """A small text table of :func:`run_stack_bench`'s result."""
    m, c = result["machine"], result["cpu"]
    lines = [f"full stack: daemon loop <-> emulated Khepera III on a pty "
             f"({'115200-baud pacing' if result['pace'] else 'no pacing'}; {m['machine']}, "
             f"{m['cpus']} CPUs, Python {m['python']})",
             f"{result['steps']} steps of robot {result['robot']} at T = "
             f"{1e3 * result['period_s']:.0f} ms, emulator x{result['time_scale']:g} "
             f"(robot motion as at T = 1 s)",
             f"{'per step':<22} {'median ms':>10} {'p99 ms':>9} {'max ms':>9}"]
    names = {"serial_io": "serial I/O (R,5G,N,D)", "predict": "predict", "update": "update",
             "extraction": "extraction", "loop_work": "loop work (all)",
             "wake_late": "wake-up lateness"}
    for key, label in names.items():
        lat = result["latency"][key]
        lines.append(f"{label:<22} {lat['median_ms']:>10.3f} {lat['p99_ms']:>9.3f} "
                     f"{lat['max_ms']:>9.3f}")
    lines.append(f"CPU: {c['cpu_per_step_ms']:.2f} ms per step -> {c['cpu_percent_at_T1']:.2f} % "
                 f"of one core at T = 1 s ({c['cpu_percent_measured']:.1f} % measured at "
                 f"T = {1e3 * result['period_s']:.0f} ms); emulator process "
                 f"{c['emulator_cpu_s']:.2f} s CPU")
    link = result["link"]
    lines.append(f"overruns {result['overruns']} ({result['skipped_periods']} periods skipped); "
                 f"{link['commands']} commands, {link['retries']} retries, {link['timeouts']} "
                 f"timeouts; map {result['map']['landmarks']} landmarks, error "
                 f"{result['map']['map_error_m']:.3f} m")
    return "\n".join(lines)


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        print(format_stack_bench(run_stack_bench(
            progress=lambda msg: print(f"bench: {msg} ...", file=sys.stderr))))
