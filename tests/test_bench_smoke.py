"""The benchmarks run end to end on a few steps (their figures are timings, so only their
presence and the scene's shape are checked here: speed lives in the benchmarks)."""

import os

import pytest

from firmware_bridge.core_bench import SIZES, format_core_bench, run_core_bench
from firmware_bridge.serial_bench import format_serial_bench, run_serial_bench


def test_core_bench_runs_and_reports_every_size() -> None:
    result = run_core_bench(steps=20, reps=3, memory_steps=1000)
    assert set(result["core"]) == {str(n) for n in SIZES}
    for n in SIZES:
        row = result["core"][str(n)]
        assert row["landmarks"] >= n  # the known map, plus what the robot adds
        assert row["updates_per_step_mean"] > 0.5  # the walls are seen: rows reach the EKF
        assert row["step_cpu_ms_median"] > 0.0 and row["filterpy_ms_median"] > 0.0
    assert len(result["tracemalloc_samples_bytes"]) >= 2
    table = format_core_bench(result)
    assert all(f"{n:>9}" in table for n in SIZES)


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="needs pseudo-terminals")
def test_serial_bench_runs_both_links_without_errors() -> None:
    result = run_serial_bench(steps=5, warmup=1)
    assert set(result["links"]) == {"no pacing", "115200 baud"}
    for link in result["links"].values():
        assert link["errors"] == 0 and link["round_trip"]["median_ms"] > 0.0
    assert "115200 baud" in format_serial_bench(result)
