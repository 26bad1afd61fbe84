"""Full-stack benchmark: the onboard daemon against the emulated robot on a pty.

``polyslam mock-serial`` runs in its own process with real 115200-baud byte pacing and
drives the robot along a world's control schedule.  Three daemon runs:

* **the daemon as deployed** (``polyslam run`` in its own process, bytecode cached as an
  installed package has it): maximum RSS (``wait4``), start to first step (wall time from
  the process start to the first step record, and the process CPU time spent by then),
  process CPU per step;
* **the same with ``[team]``** (a Zenoh peer listening on loopback, no teammate): maximum
  RSS and start to first step;
* **the loop in this process**, where each period's CPU time (``thread_time``) is split
  into serial I/O (R, G x 5, N, D), filter (:meth:`PolySlam.step`), logging (step-log
  records and status.json) and snapshot, beside the period's whole CPU time; plus the
  latencies (wall) of the serial reads and filter phases.

Time-scaled: the emulator runs ``time_scale`` emulated seconds per second and the period
is ``1 s / time_scale``, so the robot moves as it would at T = 1 s; CPU per step does not
depend on the period, so "CPU at T = 1 s" is CPU per step / 1 s.  The latencies are real
(the wire time does not scale), and the robot moves ``time_scale`` times farther during
the reads, which skews ranges against odometry (the map error here is worse than at
T = 1 s for that reason).

Not a timed test.  ``run_stack_bench`` returns a dict, ``format_stack_bench`` a table.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import resource
import secrets
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge.daemon.config import StateConfig

_START_TIMEOUT_S = 30.0
_STATUS_INTERVAL_S = StateConfig.status_interval_s
"""The daemon's default status.json cadence at T = 1 s (divided by the time scale)."""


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
            "max_ms": float(ms.max()), "mean_ms": float(ms.mean())}


def _toml(doc: dict[str, Any]) -> str:
    """TOML text of a daemon configuration (scalars, strings and flat arrays only)."""
    top = [f"{k} = {json.dumps(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    tables = [f"[{k}]\n" + "".join(f"{kk} = {json.dumps(vv)}\n" for kk, vv in v.items())
              for k, v in doc.items() if isinstance(v, dict)]
    return "\n".join(top) + "\n\n" + "\n".join(tables)


def _process_cpu_s(pid: int) -> float | None:
    """User + system CPU time of a running process (Linux /proc), else None."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _first_step_unix(steplog: Path) -> float | None:
    """``ts`` of the first step record of a step log, if there is one yet."""
    try:
        text = steplog.read_bytes()
    except FileNotFoundError:
        return None
    for line in text.split(b"\n"):
        if b'"t":"step"' in line:
            return float(json.loads(line[9:])["ts"])
    return None


#: Starts a command from a small process and reports its rusage.  Linux carries the memory
#: high-water mark of the image a process had before ``exec`` into its ``ru_maxrss``, so a
#: daemon started straight from this benchmark (tens of MiB of numpy, the emulator's
#: modules) would report at least the benchmark's size.  The launcher (``python -S``, a few
#: MiB) forks and execs the daemon; its ``wait4`` sees the daemon's own maximum.
_LAUNCHER = """
import json, os, sys, time
out, cmd = sys.argv[1], sys.argv[2:]
started = time.time()
pid = os.fork()
if pid == 0:
    os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
    os.execv(cmd[0], cmd)
print(pid, repr(started), flush=True)
_, status, ru = os.wait4(pid, 0)
with open(out, "w") as f:
    json.dump({"exit": os.waitstatus_to_exitcode(status), "maxrss_kib": ru.ru_maxrss,
               "cpu_s": ru.ru_utime + ru.ru_stime}, f)
"""


def _daemon_process(doc: dict[str, Any], workdir: Path, env: dict[str, str], steps: int
                    ) -> dict[str, Any]:
    """``polyslam run`` on ``doc`` for ``steps`` steps in its own process: maximum RSS, start
    to first step (wall, and the process CPU time by then), CPU per step."""
    name = doc["robot_id"] + "-" + Path(doc["state"]["dir"]).name
    config = workdir / f"{name}.toml"
    config.write_text(_toml(doc))
    steplog = Path(doc["state"]["dir"]) / "steps.log"
    usage_file = workdir / f"{name}.rusage.json"
    cmd = [sys.executable, "-S", "-c", _LAUNCHER, str(usage_file), sys.executable, "-m",
           "firmware_bridge.cli", "run", "--config", str(config), "--max-steps", str(steps)]
    err_path = workdir / f"{name}.err"
    with open(err_path, "w") as err:
        launcher = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, env=env, text=True)
    assert launcher.stdout is not None
    pid_text, started_text = launcher.stdout.readline().split()
    pid, started = int(pid_text), float(started_text)
    first_unix = first_cpu = None
    while launcher.poll() is None and first_unix is None:
        first_unix = _first_step_unix(steplog)
        if first_unix is None:
            time.sleep(0.002)
        else:
            first_cpu = _process_cpu_s(pid)
    launcher.wait()
    if first_unix is None:
        first_unix = _first_step_unix(steplog)
    usage = json.loads(usage_file.read_text()) if usage_file.exists() else {"exit": -1}
    if launcher.returncode != 0 or usage["exit"] != 0 or first_unix is None:
        raise RuntimeError(f"polyslam run failed ({usage['exit']}): "
                           f"{err_path.read_text()[-2000:]}")
    cpu_s, rss_kib = usage["cpu_s"], usage["maxrss_kib"]  # Linux: KiB
    return {"max_rss_mib": rss_kib / 1024, "max_rss_mb": rss_kib * 1024 / 1e6,
            "start_to_first_step_s": first_unix - started,
            "cpu_to_first_step_s": first_cpu, "cpu_s": cpu_s, "steps": steps,
            "cpu_per_step_ms_incl_start": 1e3 * cpu_s / steps}


class _PhaseClock:
    """CPU time (``thread_time``) of named phases, added up per period."""

    def __init__(self) -> None:
        self.current: dict[str, float] = {}
        self.samples: dict[str, list[float]] = {}

    def wrap(self, owner: Any, attr: str, phase: str) -> None:
        inner = getattr(owner, attr)
        clock, current = time.thread_time, self.current

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return inner(*args, **kwargs)
            finally:
                current[phase] = current.get(phase, 0.0) + clock() - t0
        setattr(owner, attr, timed)  # instance attribute: shadows the method

    def end_period(self, phases: tuple[str, ...]) -> None:
        for phase in phases:
            self.samples.setdefault(phase, []).append(self.current.get(phase, 0.0))
        self.current.clear()


def run_stack_bench(steps: int = 200, *, time_scale: float = 10.0, robot: str = "r3",
                    seed: int = 0, world: str | None = None, pace: bool = True,
                    team: bool = True, team_steps: int = 30,
                    progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The three daemon runs of the module docstring against ``polyslam mock-serial``.

    Parameters
    ----------
    steps
        Filter steps of the deployed-daemon run and of the in-process run (the robot follows
        ``robot``'s schedule; beyond its end the wheels stand still).
    time_scale
        Emulated seconds per second; the period is ``world period / time_scale``.
    robot, seed, world
        Robot of the world (default: the paper arena), emulator seed.
    pace
        115200-baud byte pacing in the emulator (default on).
    team, team_steps
        Also run the daemon with ``[team]`` for ``team_steps`` steps (RSS, start-up).

    Returns
    -------
    dict
        ``machine``, ``steps``, ``period_s``, ``time_scale``, ``pace``, ``robot``;
        ``daemon`` and ``daemon_team`` (``max_rss_mib``, ``max_rss_mb``,
        ``start_to_first_step_s``, ``cpu_to_first_step_s``, ``cpu_s``, ...);
        ``cpu_per_step`` (``loop``, ``serial``, ``filter``, ``logging`` = ``steplog`` +
        ``status``, ``snapshot``:
        ``median_ms``, ``p99_ms``, ``max_ms``, ``mean_ms``; CPU time per period);
        ``cpu_percent_at_T1``; ``latency`` (wall: ``serial_io``, ``predict``, ``update``,
        ``extraction``, ``loop_work``, ``wake_late``); ``overruns``, ``skipped_periods``,
        ``link`` counters; ``map`` (``landmarks``, ``map_error_m``).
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
    phases = ("serial", "filter", "steplog", "status", "snapshot")
    clock = _PhaseClock()
    result: dict[str, Any] = {
        "machine": {"machine": platform.machine(), "cpus": os.cpu_count(),
                    "python": platform.python_version(), "system": platform.system(),
                    "load_average_1min": os.getloadavg()[0]},
        "steps": steps, "period_s": period, "time_scale": time_scale, "pace": pace,
        "robot": robot}
    with tempfile.TemporaryDirectory(prefix="polyslam-stack-bench-") as tmp:
        tmp_path = Path(tmp)
        link = tmp_path / "k3"
        # children: bytecode cached under tmp, as an installed package has it
        env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
        env["PYTHONPYCACHEPREFIX"] = str(tmp_path / "pycache")
        args = ["--robot", robot, "--seed", str(seed), "--time-scale", str(time_scale),
                "--pace" if pace else "--no-pace"]
        if world is not None:
            args += ["--world", world]

        def document(name: str, **extra: Any) -> dict[str, Any]:
            return {"robot_id": robot,
                    "serial": {"url": str(link), "timeout_s": max(0.05, period / 2)},
                    "loop": {"period_s": period, "reconnect_interval_s": period},
                    "motion": {"plan": "schedule", "schedule_file": str(w.source),
                               "schedule_robot": robot, "at_end": "stop"},
                    # the status cadence scaled like the period: as at T = 1 s
                    "state": {"dir": str(tmp_path / name), "snapshot_every": 10,
                              "status_interval_s": _STATUS_INTERVAL_S / time_scale},
                    "slam": {"metres_per_count": 3.068e-5}, **extra}

        with MockSerialProcess(args, link=link, env=env) as emulator:
            # compile what the daemon imports into that cache first (not timed)
            subprocess.run([sys.executable, "-c", "from firmware_bridge import cli; "
                            "cli.build_parser(); import firmware_bridge.daemon.loop, "
                            "firmware_bridge.commands.run, firmware_bridge.teamlink.daemon_hook"],
                           env=env, check=True)
            if progress:
                progress(f"polyslam run, {steps} steps at T = {1e3 * period:.0f} ms, "
                         f"emulator x{time_scale:g}")
            result["daemon"] = _daemon_process(document("deployed"), tmp_path, env, steps)
            if team:
                if progress:
                    progress(f"polyslam run with [team], {team_steps} steps")
                key = tmp_path / "team.key"
                key.write_text(secrets.token_hex(32) + "\n")
                key.chmod(0o600)
                with contextlib.closing(socket.socket()) as sock:
                    sock.bind(("127.0.0.1", 0))
                    port = sock.getsockname()[1]
                team_doc = document("team", team={
                    "team": "bench", "key_file": str(key),
                    "listen": [f"tcp/127.0.0.1:{port}"], "multicast_scouting": False})
                result["daemon_team"] = _daemon_process(team_doc, tmp_path, env, team_steps)
        # a robot of its own, at the world's start pose: the map error is measured in the
        # frame of that pose (the robot above has driven two runs' worth of the schedule)
        with MockSerialProcess(args, link=link, env=env) as emulator:
            if progress:
                progress(f"daemon loop in this process, {steps} steps")
            cfg = config_from_document(document("in-process", loop={
                "period_s": period, "reconnect_interval_s": period, "max_steps": steps}))

            def on_step(timing: StepTiming) -> None:
                timings.append(timing)
                clock.end_period(phases)

            children_before = resource.getrusage(resource.RUSAGE_CHILDREN)
            daemon = Daemon(cfg, notifier=SystemdNotifier({}), on_step=on_step)
            clock.wrap(daemon.link, "sense", "serial")
            clock.wrap(daemon.link, "command", "serial")
            clock.wrap(daemon.slam, "step", "filter")
            clock.wrap(daemon, "_record", "steplog")
            clock.wrap(daemon, "_write_status", "status")
            clock.wrap(daemon, "_snapshot", "snapshot")
            cpu0, wall0 = time.process_time(), time.perf_counter()
            daemon.run()
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            emulator.stop()
            children = resource.getrusage(resource.RUSAGE_CHILDREN)
    n = len(timings)
    totals = daemon.counter_totals()
    nu, _ = metrics.map_error(daemon.slam.export_map(), w.distance_to_boundary,
                              lambda pts: transform_points(spec.start_pose, pts))
    cpu_per_step = {"loop": _percentiles_ms([t.cpu_s for t in timings])}
    cpu_per_step.update({p: _percentiles_ms(clock.samples.get(p, [0.0])) for p in phases})
    cpu_per_step["logging"] = _percentiles_ms(  # step log + status.json, per period
        [a + b for a, b in zip(clock.samples.get("steplog", [0.0]),
                               clock.samples.get("status", [0.0]), strict=True)])
    result.update({
        "steps_in_process": n,
        "cpu_per_step": cpu_per_step,
        "cpu_percent_at_T1": 100.0 * cpu_per_step["loop"]["median_ms"] / 1e3 / w.period_s,
        "cpu_in_process": {"daemon_cpu_s": cpu, "wall_s": wall,
                           "emulator_cpu_s": children.ru_utime + children.ru_stime
                           - children_before.ru_utime - children_before.ru_stime},
        "latency": {
            "serial_io": _percentiles_ms([t.io_s for t in timings]),
            "predict": _percentiles_ms([t.predict_s for t in timings]),
            "update": _percentiles_ms([t.update_s for t in timings]),
            "extraction": _percentiles_ms([t.extraction_s for t in timings]),
            "loop_work": _percentiles_ms([t.work_s for t in timings]),
            "wake_late": _percentiles_ms([t.late_s for t in timings]),
        },
        "overruns": totals.get("overruns", 0), "skipped_periods": totals.get("skipped_periods", 0),
        "link": {k: totals.get(k, 0) for k in ("commands", "retries", "timeouts",
                                               "protocol_errors", "connection_errors")},
        "map": {"landmarks": daemon.slam.landmarks.count, "map_error_m": nu},
    })
    return result


def format_stack_bench(result: dict[str, Any]) -> str:
    """A small text table of :func:`run_stack_bench`'s result."""
    m = result["machine"]
    lines = [f"full stack: daemon <-> emulated Khepera III on a pty "
             f"({'115200-baud pacing' if result['pace'] else 'no pacing'}; {m['machine']}, "
             f"{m['cpus']} CPUs, Python {m['python']}, load average "
             f"{m['load_average_1min']:.1f} at the start)",
             f"{result['steps']} steps of robot {result['robot']} at T = "
             f"{1e3 * result['period_s']:.0f} ms, emulator x{result['time_scale']:g} "
             f"(robot motion as at T = 1 s)"]
    for key, label in (("daemon", "polyslam run"), ("daemon_team", "with [team]")):
        d = result.get(key)
        if d is None:
            continue
        first_cpu = d["cpu_to_first_step_s"]
        lines.append(f"{label:<13} max RSS {d['max_rss_mib']:.1f} MiB ({d['max_rss_mb']:.1f} MB); "
                     f"start to first step {d['start_to_first_step_s']:.3f} s wall"
                     + (f", {first_cpu:.3f} s CPU" if first_cpu is not None else ""))
    lines.append(f"{'CPU per step':<22} {'median ms':>10} {'p99 ms':>9} {'max ms':>9} "
                 f"{'mean ms':>9}")
    names = {"loop": "whole loop (process)", "serial": "serial I/O (R,5G,N,D)",
             "filter": "filter step", "logging": "step log + status",
             "steplog": "... step log records", "status": "... status.json",
             "snapshot": "snapshot (every 10)"}
    for key, label in names.items():
        c = result["cpu_per_step"][key]
        lines.append(f"{label:<22} {c['median_ms']:>10.3f} {c['p99_ms']:>9.3f} "
                     f"{c['max_ms']:>9.3f} {c['mean_ms']:>9.3f}")
    lines.append(f"-> {result['cpu_percent_at_T1']:.2f} % of one core at T = 1 s (median)")
    lines.append(f"{'wall per step':<22} {'median ms':>10} {'p99 ms':>9} {'max ms':>9}")
    labels = {"serial_io": "serial I/O (R,5G,N,D)", "predict": "predict", "update": "update",
              "extraction": "extraction", "loop_work": "loop work (all)",
              "wake_late": "wake-up lateness"}
    for key, label in labels.items():
        lat = result["latency"][key]
        lines.append(f"{label:<22} {lat['median_ms']:>10.3f} {lat['p99_ms']:>9.3f} "
                     f"{lat['max_ms']:>9.3f}")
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


def run_loop_memory_bench(steps: int = 10_000, *, world: str = "paper-ideal", robot: str = "r1",
                          seed: int = 1, sample_every: int = 1000, warmup_steps: int = 1000,
                          progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """tracemalloc over ``steps`` steps of the whole daemon loop (issue 16).

    The daemon runs in this process against the in-process emulator (``k3emu://``) on a
    virtual clock: no sleeps, no pty, the period is 1 s of emulated time and a step costs
    only its CPU.  The robot explores (the map keeps changing); snapshots, the step log and
    status.json are written as on the robot.  The emulator's own command log
    is emptied every step (it is the emulator's memory, not the daemon's).

    Returns ``samples`` (step, traced bytes, peak traced bytes) every ``sample_every`` steps,
    ``growth_bytes`` (traced memory at the end minus at ``warmup_steps``, sampled at the
    same point of a period), ``growth_per_1000_steps_bytes``, the largest ``top_growth``
    (file:line, bytes) between those two points, the CPU time, and the map size.
    """
    import tracemalloc

    import serial

    from drivers.khepera3 import Khepera3, LinkSettings
    from firmware_bridge.daemon.config import config_from_document
    from firmware_bridge.daemon.link import RobotLink
    from firmware_bridge.daemon.loop import Daemon, StepTiming
    from firmware_bridge.daemon.notify import SystemdNotifier
    from mock_hw.urlhandler import register_url_handler

    if steps <= warmup_steps:
        raise ValueError(f"steps ({steps}) must exceed warmup_steps ({warmup_steps})")
    register_url_handler()
    samples: list[tuple[int, int, int]] = []
    snapshots: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="polyslam-loop-memory-") as tmp:
        cfg = config_from_document({
            "robot_id": robot, "serial": {"url": "k3emu://unused", "timeout_s": 0.2},
            "loop": {"period_s": 1.0, "reconnect_interval_s": 1.0, "max_steps": steps},
            "motion": {"plan": "explore"},
            "state": {"dir": str(Path(tmp) / "state"), "snapshot_every": 10},
            "slam": {"metres_per_count": 3.068e-5}}, base_dir=Path(tmp))
        port = serial.serial_for_url(
            f"k3emu://{world}?robot={robot}&clock=virtual&pace=0&seed={seed}",
            baudrate=115200, timeout=cfg.serial.timeout_s)
        settings = LinkSettings(timeout_s=cfg.serial.timeout_s, retries=cfg.serial.retries)
        link = RobotLink(cfg.serial, cfg.sensors, clock=port.clock.monotonic,
                         open_driver=lambda: Khepera3(port, settings))
        emulator_log = port.emulator.log

        def on_step(timing: StepTiming) -> None:
            emulator_log.clear()
            if timing.step % sample_every == 0 or timing.step in (1, warmup_steps):
                current, peak = tracemalloc.get_traced_memory()
                samples.append((timing.step, current, peak))
                if progress and timing.step % sample_every == 0:
                    progress(f"step {timing.step}: {current / 1e3:.1f} kB traced")
            if timing.step in (warmup_steps, steps):
                snapshots[str(timing.step)] = tracemalloc.take_snapshot()

        daemon = Daemon(cfg, clock=port.clock, link=link, notifier=SystemdNotifier({}),
                        on_step=on_step)
        tracemalloc.start()
        cpu0 = time.process_time()
        try:
            daemon.run()
        finally:
            cpu_s = time.process_time() - cpu0
            tracemalloc.stop()
    at = {step: current for step, current, _ in samples}
    growth = at[steps] - at[warmup_steps] if steps in at and warmup_steps in at else None
    half = warmup_steps + sample_every * ((steps - warmup_steps) // (2 * sample_every))
    growth_second_half = at[steps] - at[half] if steps in at and half in at else None
    top: list[tuple[str, int]] = []
    if len(snapshots) == 2:
        stats = snapshots[str(steps)].compare_to(snapshots[str(warmup_steps)], "lineno")
        top = [(f"{s.traceback[0].filename}:{s.traceback[0].lineno}", s.size_diff)
               for s in stats[:8] if s.size_diff]
    return {"steps": daemon.slam.step_count, "world": world, "robot": robot, "seed": seed,
            "warmup_steps": warmup_steps, "samples": samples, "growth_bytes": growth,
            "growth_per_1000_steps_bytes": None if growth is None
            else 1000 * growth / (steps - warmup_steps),
            "growth_second_half_bytes": growth_second_half, "second_half_from_step": half,
            "top_growth": top, "cpu_s": cpu_s, "landmarks": daemon.slam.landmarks.count,
            "load_average_1min": os.getloadavg()[0]}


def format_loop_memory_bench(result: dict[str, Any]) -> str:
    lines = [f"tracemalloc over {result['steps']} daemon loop steps (in process, k3emu://"
             f"{result['world']} robot {result['robot']}, virtual clock, explore plan; "
             f"{result['cpu_s']:.1f} s CPU under tracemalloc, load average "
             f"{result['load_average_1min']:.1f}); map {result['landmarks']} landmarks"]
    lines.append("step      traced kB   peak kB")
    for step, current, peak in result["samples"]:
        lines.append(f"{step:>6} {current / 1e3:12.1f} {peak / 1e3:9.1f}")
    g = result["growth_bytes"]
    if g is not None:
        lines.append(f"growth from step {result['warmup_steps']} to {result['steps']}: {g:+d} "
                     f"bytes ({result['growth_per_1000_steps_bytes']:+.0f} bytes per 1000 steps)")
    g2 = result["growth_second_half_bytes"]
    if g2 is not None:
        lines.append(f"growth from step {result['second_half_from_step']} to {result['steps']}: "
                     f"{g2:+d} bytes")
    lines.append("largest growth by allocating line (free lists attribute reused blocks to "
                 "their first allocation):")
    for where, size in result["top_growth"]:
        lines.append(f"  {size:+9d} B  {where}")
    return "\n".join(lines)
