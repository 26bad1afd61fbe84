"""Regressions found on real data."""

from pathlib import Path

import numpy as np

from firmware_bridge.carmen_replay import ReplaySettings, replay
from mock_hw.carmen import read_carmen

DATA = Path(__file__).parent / "data"


def test_merge_during_extraction_does_not_leave_stale_slots():
    """181 beams on the first 200 ACES scans: a refit in the middle of a step's extraction
    used to merge two landmarks and move the last slot, and later points of the same step
    then addressed a slot that no longer existed (IndexError, or bad points filed under the
    wrong landmark).  Merges now wait until every point of the step is placed."""
    log = read_carmen(DATA / "aces_first200.log.gz")
    result = replay(log, ReplaySettings(beams_deg=tuple(np.linspace(-90, 90, 181)), seed=0))
    run = next(iter(result.runs.values()))
    assert run.landmarks[-1] > 100
    assert len({e["id"] for e in run.map}) == len(run.map)
