"""The step log: framing, torn records after a kill, corruption, header checks."""

from __future__ import annotations

import pytest

from firmware_bridge.daemon.steplog import (
    StepLogError,
    StepLogWriter,
    decode_line,
    encode_record,
    read_log,
)


def _write(path, records, robot="r1"):
    w = StepLogWriter(path, robot)
    w.open()
    for rec in records:
        w.write(rec)
    w.close()
    return w


def test_records_round_trip_exactly(tmp_path):
    path = tmp_path / "steps.log"
    rec = {"t": "step", "k": 1, "us": [0.1 + 0.2, None, 1e-300, 4.0], "enc": [2**31 - 1, -5]}
    _write(path, [rec])
    log = read_log(path)
    assert log.header["robot_id"] == "r1" and log.header["version"] == 1
    assert log.records == [(2, rec)] and log.torn == []
    assert log.records[0][1]["us"][0] == 0.1 + 0.2  # shortest repr round-trips the bits


def test_line_framing_detects_damage():
    line = encode_record({"t": "step", "k": 3}).rstrip(b"\n")
    assert decode_line(line) == {"t": "step", "k": 3}
    for bad in (line[:-1], line.replace(b"3", b"4"), b"zzzzzzzz " + line[9:], b"{}"):
        with pytest.raises(ValueError):
            decode_line(bad)


def test_torn_last_record_is_tolerated_and_terminated_on_reopen(tmp_path):
    path = tmp_path / "steps.log"
    _write(path, [{"t": "session"}, {"t": "step", "k": 1}])
    whole = encode_record({"t": "step", "k": 2})
    with open(path, "ab") as f:
        f.write(whole[: len(whole) // 2])  # kill -9 in the middle of a record
    log = read_log(path)
    assert [r["t"] for _, r in log.records] == ["session", "step"] and log.torn == [4]
    w = _write(path, [{"t": "session", "n": 2}, {"t": "step", "k": 2}])
    assert w.repaired
    log = read_log(path)
    assert [r.get("k") for _, r in log.records] == [None, 1, None, 2]
    assert log.torn == [4]


def test_corrupt_record_in_the_middle_is_an_error(tmp_path):
    path = tmp_path / "steps.log"
    _write(path, [{"t": "session"}, {"t": "step", "k": 1}, {"t": "step", "k": 2}])
    lines = path.read_bytes().split(b"\n")
    lines[2] = lines[2].replace(b'"k":1', b'"k":7')
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(StepLogError, match=r"steps.log: line 3: corrupt record \(CRC mismatch\)"):
        read_log(path)


def test_header_is_checked(tmp_path):
    path = tmp_path / "steps.log"
    _write(path, [], robot="r2")
    with pytest.raises(StepLogError, match="step log of robot 'r2', this is 'r1'"):
        StepLogWriter(path, "r1").open()
    other = tmp_path / "other.log"
    other.write_text("hello\n")
    with pytest.raises(StepLogError, match="line 1: not a step log header"):
        read_log(other)
    with pytest.raises(StepLogError, match="line 1: not a step log header"):
        StepLogWriter(other, "r1").open()
    newer = tmp_path / "newer.log"
    newer.write_bytes(encode_record({"t": "header", "format": "polyslam-steplog",
                                     "version": 2, "robot_id": "r1"}))
    with pytest.raises(StepLogError, match="format version 2"):
        read_log(newer)


def test_a_replay_after_a_merge_says_why_it_differs(tmp_path, capsys):
    """A robot that merged a teammate's map (an applied rendezvous event) cannot be replayed
    past that step (the received messages are not logged): the replay lists the merge steps
    and `replay log` says why the states differ, beside the mismatch (exit status 1)."""
    from firmware_bridge import cli
    from firmware_bridge.daemon.steplog import replay_log
    from slam_core import snapshot
    from slam_core.config import SlamConfig

    path = tmp_path / "steps.log"
    steps = [{"t": "step", "k": k, "enc": [10 * k, 10 * k], "us": [None] * 5} for k in (1, 2)]
    _write(path, [{"t": "session", "session": 1, "resumed_step": None,
                   "slam": snapshot.config_to_plain(SlamConfig())},
                  {"t": "baseline", "counts": [0, 0], "mpc": 3.068e-5}, *steps,
                  {"t": "event", "k": 2, "event": "rendezvous", "peer": "r3",
                   "outcome": "aborted", "applied": False},
                  {"t": "event", "k": 2, "event": "rendezvous", "peer": "r2",
                   "outcome": "completed", "applied": True},
                  {"t": "snapshot", "k": 2, "digest": "0" * 16}])
    result = replay_log(path)
    assert result.merged_steps == [2] and len(result.mismatches) == 1
    assert cli.main(["replay", "log", str(path)]) == 1
    err = capsys.readouterr().err
    assert "merged a teammate's map at step(s) 2: a replay does not re-apply merges" in err
