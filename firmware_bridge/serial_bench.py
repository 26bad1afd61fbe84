"""Serial-link benchmark: the driver against the emulated robot on a pseudo-terminal.

The emulator runs in its own process (``polyslam mock-serial``), as a robot would, once
with instant byte delivery and once paced at 115200 baud (10 bits per byte).  The driver
sleeps each reply's expected wire time at its configured line rate before reading it, so
against the instant emulator it is configured at 4 Mbaud (a pty ignores the rate): that row
is the driver's and the pty's own cost.  Measured:

* round-trip latency of ``R`` (read encoders): median and 99th percentile;
* commands per second of back-to-back ``R`` requests;
* one SLAM step's sensor reads: ``R`` plus ``G,1`` .. ``G,5`` (all five ultrasound
  sensors enabled), median and 99th percentile.

Not a timed test: the figures depend on the machine.  ``polyslam bench --serial`` prints
:func:`format_serial_bench` of :func:`run_serial_bench`.
"""

from __future__ import annotations

import os
import platform
import select
import signal
import subprocess
import sys
import time
from typing import Any

import numpy as np

from drivers.khepera3 import Khepera3, LinkSettings

_START_TIMEOUT_S = 30.0
_UNPACED_BAUD = 4_000_000
"""The driver's line rate against the unpaced emulator (a pty ignores it)."""


def _percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    ms = np.asarray(samples_s) * 1e3
    return {"median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def _start_server(pace: bool, robot: str, seed: int, world: str | None) -> tuple[
        subprocess.Popen[str], str]:
    cmd = [sys.executable, "-m", "firmware_bridge.cli", "mock-serial", "--robot", robot,
           "--seed", str(seed), "--pace" if pace else "--no-pace"]
    if world is not None:
        cmd += ["--world", world]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], _START_TIMEOUT_S)
    path = proc.stdout.readline().strip() if ready else ""
    if not path:
        proc.kill()
        _, err = proc.communicate()
        raise RuntimeError(f"polyslam mock-serial did not start: {err.strip()}")
    return proc, path


def _stop_server(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGTERM)
    try:
        proc.communicate(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def _measure(path: str, steps: int, warmup: int, baudrate: int) -> dict[str, Any]:
    with Khepera3(path, LinkSettings(baudrate=baudrate, timeout_s=0.5, retries=0)) as robot:
        robot.configure_ultrasound(0b11111)
        for _ in range(warmup):
            robot.read_encoders()
        rtt = []
        t_start = time.perf_counter()
        for _ in range(steps):
            t0 = time.perf_counter()
            robot.read_encoders()
            rtt.append(time.perf_counter() - t0)
        elapsed = time.perf_counter() - t_start
        step = []
        for _ in range(steps):
            t0 = time.perf_counter()
            robot.read_encoders()
            for sensor in range(1, 6):
                robot.read_ultrasound(sensor)
            step.append(time.perf_counter() - t0)
        stats = robot.stats_snapshot()
    return {"round_trip": _percentiles_ms(rtt), "commands_per_s": steps / elapsed,
            "slam_step": _percentiles_ms(step),
            "errors": stats.timeouts + stats.protocol_errors + stats.connection_errors}


def run_serial_bench(steps: int = 200, *, warmup: int = 20, robot: str = "r1", seed: int = 0,
                     world: str | None = None) -> dict[str, Any]:
    """Measure the driver over a pseudo-terminal, without and with 115200-baud pacing.

    Parameters
    ----------
    steps
        Round trips measured, and SLAM steps (1 x ``R`` + 5 x ``G``) measured, per link.
    warmup
        Unmeasured ``R`` round trips first.
    robot, seed, world
        Passed to ``polyslam mock-serial``.

    Returns
    -------
    dict
        ``{"machine": {...}, "steps": steps, "links": {"no pacing": {...},
        "115200 baud": {...}}}``; each link has ``round_trip`` and ``slam_step``
        (``median_ms``, ``p99_ms``, ``max_ms``), ``commands_per_s`` and ``errors``.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    links: dict[str, Any] = {}
    # unpaced, the driver is told a fast line: it sleeps each reply's expected wire time
    # (drivers/khepera3.py) at its configured rate, which would hide the link's own cost
    for name, pace, baud in (("no pacing", False, _UNPACED_BAUD), ("115200 baud", True, 115_200)):
        proc, path = _start_server(pace, robot, seed, world)
        try:
            links[name] = _measure(path, steps, warmup, baud)
        finally:
            _stop_server(proc)
    machine = {"machine": platform.machine(), "cpus": os.cpu_count(),
               "python": platform.python_version(), "system": platform.system()}
    return {"machine": machine, "steps": steps, "links": links}


def format_serial_bench(result: dict[str, Any]) -> str:
    """A small text table of :func:`run_serial_bench`'s result."""
    m = result["machine"]
    lines = [f"serial link: Khepera3 driver <-> emulated robot on a pty "
             f"({m['machine']}, {m['cpus']} CPUs, Python {m['python']}, "
             f"{result['steps']} samples each)",
             f"{'link':<12} {'R round trip':>22} {'commands/s':>11} "
             f"{'SLAM step (R + 5 G)':>24} {'errors':>7}",
             f"{'':<12} {'median / p99 (ms)':>22} {'':>11} {'median / p99 (ms)':>24}"]
    for name, link in result["links"].items():
        rt, st = link["round_trip"], link["slam_step"]
        lines.append(f"{name:<12} {rt['median_ms']:>12.3f} / {rt['p99_ms']:<7.3f} "
                     f"{link['commands_per_s']:>11.0f} "
                     f"{st['median_ms']:>14.3f} / {st['p99_ms']:<7.3f} {link['errors']:>7d}")
    if "no pacing" in result["links"]:
        lines.append("no pacing: the emulator sends each reply at once and the driver is set to "
                     f"{_UNPACED_BAUD // 1_000_000} Mbaud (it sleeps each reply's nominal wire "
                     "time at its line rate; docs/khepera3-driver.md)")
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_serial_bench(run_serial_bench()))
