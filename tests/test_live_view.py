"""The Rerun live view: a team simulation, a CARMEN team replay and a daemon's map logged
while they run, written to .rrd files and read back with Rerun's own reader (entities, row
counts, timelines, what each row holds), the CLI plumbing, and the daemon's footprint."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import serial
from rerun.chunk import RrdReader  # rerun-sdk: in the test extra (and polyslam[view])

from drivers.khepera3 import Khepera3, LinkSettings
from firmware_bridge import carmen_replay as cr
from firmware_bridge import cli
from firmware_bridge.cli_args import UsageError
from firmware_bridge.daemon.config import config_from_document
from firmware_bridge.daemon.link import RobotLink
from firmware_bridge.daemon.notify import SystemdNotifier
from firmware_bridge.live_view import DaemonView, LiveView, ReplayLog, SimulationLog
from firmware_bridge.simulation import run_single
from firmware_bridge.team_simulation import TeamSimulation
from mock_hw.carmen import CarmenLog, read_carmen
from mock_hw.world import load_world

REPO = Path(__file__).resolve().parents[1]
WORLD = load_world()
CSAIL = REPO / "tests/data/csail_excerpt.log.gz"


class Rrd:
    """Rows per entity, their timelines and, per entity, one column's values by step."""

    def __init__(self, path: Path) -> None:
        self.rows: Counter = Counter()
        self.timelines: dict[str, set[str]] = {}
        self._batches: dict[str, list] = {}
        for chunk in RrdReader(path).stream():
            self.rows[chunk.entity_path] += chunk.num_rows
            self.timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
            self._batches.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())

    def by_step(self, entity: str, column: str) -> list[tuple[int, object]]:
        """(step, the row's values) of every row of ``entity``, in step order (stable)."""
        out = []
        for batch in self._batches[entity]:
            steps = batch.column("step").to_pylist() if "step" in batch.schema.names else None
            values = batch.column(column).to_pylist()
            out += [(steps[i] if steps else -1, values[i]) for i in range(batch.num_rows)]
        return sorted(out, key=lambda sv: sv[0])


def strips(value: object) -> list:
    return value or []


@pytest.fixture(scope="module")
def team_rrd(tmp_path_factory):
    path = tmp_path_factory.mktemp("rerun") / "team.rrd"
    view = LiveView(str(path), recording="test")
    sim = TeamSimulation(WORLD, seed=0)
    team = sim.run(on_step=SimulationLog(view, WORLD).team_step)
    view.close()
    return sim, team, Rrd(path)


def test_every_robot_has_pose_covariance_rays_map_and_paths_per_step(team_rrd):
    _, team, rrd = team_rrd
    rows = rrd.rows
    assert rows["/polyslam/world/boundary"] == 1
    for rid, run in team.runs.items():
        base = f"/polyslam/{rid}"
        steps = len(run.est_poses) - 1  # logged after each step k = 1..K
        for entity in ("pose", "heading", "covariance", "rays", "map/own", "map/received"):
            assert rows[f"{base}/{entity}"] == steps, entity
        assert steps // 10 <= rows[f"{base}/path/estimate"] == rows[f"{base}/path/true"] <= steps
        assert {"step", "time", "log_time"} <= rrd.timelines[f"{base}/pose"]


def test_the_map_grows_step_by_step(team_rrd):
    _, team, rrd = team_rrd
    for rid, run in team.runs.items():
        own = [len(strips(v)) for _, v in rrd.by_step(f"/polyslam/{rid}/map/own", "LineStrips2D:strips")]
        assert own[0] == 0 and own[-1] > 0
        assert len(set(own)) >= 4, own  # it changes while the robot drives, not at the end only
        # and it is the filter's map of that step: the landmark count recorded by the run
        assert max(own) <= max(run.landmarks)


def test_rays_are_the_ranges_the_filter_got_from_the_estimated_sensor_poses(team_rrd):
    sim, team, rrd = team_rrd
    for rid in team.runs:
        rays = rrd.by_step(f"/polyslam/{rid}/rays", "LineStrips2D:strips")
        poses = rrd.by_step(f"/polyslam/{rid}/pose", "Points2D:positions")
        finite = np.isfinite(sim.agents[rid].ranges).sum(axis=1)
        assert [len(strips(v)) for _, v in rays] == finite.tolist()
        assert finite.sum() > 0
        reach = max(np.hypot(x, y) for x, y, _ in sim.agents[rid].slam.config.sensor_poses)
        for (k, segs), (_, (xy,)) in zip(rays, poses, strict=True):
            for start, end in strips(segs):
                assert np.hypot(*np.subtract(start, xy)) <= reach + 1e-6, k
                z = np.hypot(*np.subtract(end, start))
                assert z <= sim.agents[rid].slam.config.max_range_m + 1e-6


def test_received_polynomials_and_rendezvous_are_logged_apart(team_rrd):
    sim, team, rrd = team_rrd
    met = {ex.receiver: ex.step for ex in team.exchanges}
    assert set(met) == {"r2", "r3"}
    for rid, run in team.runs.items():
        received = rrd.by_step(f"/polyslam/{rid}/map/received", "LineStrips2D:strips")
        own = rrd.by_step(f"/polyslam/{rid}/map/own", "LineStrips2D:strips")
        # nothing received before the rendezvous; at the end exactly the received landmarks
        # still in the map, the rest own
        assert all(not strips(v) for k, v in received if k < met.get(rid, 10**9))
        still = team.received_ids[rid] & {e["id"] for e in run.map}
        assert still == sim.agents[rid].slam.received_ids
        assert len(strips(received[-1][1])) == len(still)
        assert len(strips(own[-1][1])) == len(run.map) - len(still)
        assert rrd.rows[f"/polyslam/{rid}/rendezvous"] == (1 if rid in met else 0)
    assert team.received_ids["r3"] and team.received_ids["r2"]
    (k, (text,)), = rrd.by_step("/polyslam/r3/rendezvous/events", "TextLog:text")
    assert k == met["r3"] and text.startswith(f"r3 met r2 at step {met['r3']}: ")


def test_simulate_rerun_logs_the_first_seed_and_reports_the_same_figures(tmp_path, capsys):
    """The logged seed runs in the CLI's process; its figures are those of the same seed
    run without a view (step times aside)."""
    path, js = tmp_path / "sim.rrd", tmp_path / "sim.json"
    assert cli.main(["simulate", "--single-robot", "--robot", "r3", "--robot", "r3", "--seed",
                     "4", "--rerun", str(path), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert f"rerun {path}" in out
    assert "r3 1/1 runs" in out or "r3 0/1 runs" in out  # a repeated --robot runs once
    rrd = Rrd(path)
    assert rrd.rows["/polyslam/r3/pose"] == WORLD.steps and "/polyslam/r1/pose" not in rrd.rows
    logged = json.loads(js.read_text())["robots"]["r3"]
    alone = run_single(WORLD, "r3", 4).summary()
    for key in ("nees_mean", "map_error_m", "ate_rmse_m", "landmarks", "coverage",
                "dead_reckoning_ate_rmse_m"):
        assert logged[key] == alone[key], key


def test_carmen_team_replay_logs_rays_map_and_rendezvous(tmp_path):
    """The excerpt's second half driven backwards: the two robots meet at the end
    (tests/test_carmen.py), logged while they replay."""
    csail = read_carmen(CSAIL)
    log = CarmenLog(path=csail.path, scans=csail.scans[:15] + csail.scans[29:14:-1])
    settings = cr.ReplaySettings(beams_deg=cr.beam_directions(37), robots=2, seed=1)
    path = tmp_path / "replay.rrd"
    view = LiveView(str(path))
    reference = cr.CloudReference.from_log(csail)
    result = cr.replay(log, settings, overrides={"exchange_confirmed_only": False},
                       reference=reference,
                       on_step=ReplayLog(view, reference.points, 15).team_step)
    view.close()
    rrd = Rrd(path)
    assert rrd.rows["/polyslam/world/cloud"] == 1
    (rv,) = result.rendezvous
    for rid, run in result.runs.items():
        n = len(run.est_poses)
        assert rrd.rows[f"/polyslam/{rid}/pose"] == n == 15
        rays = rrd.by_step(f"/polyslam/{rid}/rays", "LineStrips2D:strips")
        assert [k for k, _ in rays] == list(range(n))
        # every beam the filter was given (37 minus the no-returns beyond max range)
        counts = [len(strips(v)) for _, v in rays]
        assert 0 < max(counts) <= 37 and sum(counts) > 20 * n
        assert rrd.rows[f"/polyslam/{rid}/rendezvous"] == 1
        received = rrd.by_step(f"/polyslam/{rid}/map/received", "LineStrips2D:strips")
        assert strips(received[-1][1]) and all(not strips(v) for k, v in received if k < rv.k)


def test_daemon_view_tells_own_from_received(team_rrd, tmp_path):
    """A robot's map as `run --rerun` logs it: received = PolySlam.received_ids."""
    sim, _, _ = team_rrd
    slam = sim.agents["r3"].slam
    path = tmp_path / "daemon.rrd"
    live = DaemonView(LiveView(str(path)), "r3", map_every=10)
    live.after_step(slam, np.array([0.5, np.nan, 1.0, np.nan, 0.3]))
    live.close(slam)
    rrd = Rrd(path)
    assert "/polyslam/r3/map/all" not in rrd.rows and rrd.rows["/polyslam/r3/pose"] == 1
    rays = rrd.by_step("/polyslam/r3/rays", "LineStrips2D:strips")
    assert [len(strips(v)) for _, v in rays] == [3]  # the three finite ranges
    received = rrd.by_step("/polyslam/r3/map/received", "LineStrips2D:strips")
    own = rrd.by_step("/polyslam/r3/map/own", "LineStrips2D:strips")
    assert len(strips(received[-1][1])) == len(slam.received_ids) > 0
    assert len(strips(own[-1][1])) == slam.landmarks.count - len(slam.received_ids) > 0


def test_rerun_missing_is_one_clear_error(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(UsageError, match=r"pip install 'polyslam\[view\]'"):
        LiveView(str(tmp_path / "x.rrd"))


def test_no_viewer_to_spawn_is_one_clear_error(monkeypatch):
    from firmware_bridge import live_view

    monkeypatch.setattr(live_view, "viewer_executable", lambda: "/nonexistent/rerun")
    with pytest.raises(UsageError, match=r"cannot start the Rerun viewer .*--rerun FILE\.rrd"):
        LiveView(live_view.VIEWER)


def test_the_daemon_does_not_import_rerun_unless_asked(tmp_path):
    code = ("import sys\nfrom firmware_bridge import cli\n"
            f"assert cli.main(['run', '--config', {str(REPO / 'deploy/robot.example.toml')!r}, "
            "'--check']) == 0\nprint('rerun' in sys.modules)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={"HOME": str(tmp_path), "PATH": "/usr/bin:/bin",
                               "PYTHONPATH": str(REPO)}, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "False"


def test_step_log_replay_is_logged_like_the_daemon(tmp_path):
    """replay log --rerun: the replayed filter step by step, in the robot's start frame."""
    from firmware_bridge.daemon.loop import Daemon
    from mock_hw.urlhandler import register_url_handler

    register_url_handler()
    port = serial.serial_for_url("k3emu://paper-ideal?robot=r3&clock=virtual&pace=0&seed=1",
                                 baudrate=115200, timeout=0.2)
    cfg = config_from_document({
        "robot_id": "r3", "serial": {"url": "k3emu://unused", "timeout_s": 0.2},
        "loop": {"period_s": 1.0, "max_steps": 25},
        "motion": {"plan": "schedule", "schedule_file": "paper", "at_end": "stop"},
        "state": {"dir": str(tmp_path / "state")}, "slam": {"metres_per_count": 3.068e-5}},
        base_dir=tmp_path)
    link = RobotLink(cfg.serial, cfg.sensors, clock=port.clock.monotonic,
                     open_driver=lambda: Khepera3(port, LinkSettings(timeout_s=0.2)))
    daemon = Daemon(cfg, clock=port.clock, link=link, notifier=SystemdNotifier({}))
    daemon.run()
    path = tmp_path / "log.rrd"
    assert cli.main(["replay", "log", str(cfg.state.dir / "steps.log"), "--rerun",
                     str(path)]) == 0
    rrd = Rrd(path)
    steps = daemon.slam.step_count
    for entity in ("pose", "covariance", "rays"):
        assert rrd.rows[f"/polyslam/r3/{entity}"] == steps, entity
    assert "/polyslam/r3/map/all" not in rrd.rows
    own = rrd.by_step("/polyslam/r3/map/own", "LineStrips2D:strips")
    assert len(strips(own[-1][1])) == daemon.slam.landmarks.count > 0
    (_, (xy,)), = [p for p in rrd.by_step("/polyslam/r3/pose", "Points2D:positions")
                   if p[0] == steps]
    assert np.allclose(xy, daemon.slam.ekf.pose[:2], atol=1e-6)  # the replay is exact


def test_simulate_rerun_in_team_mode_counts_every_run(blind_pair_world, tmp_path, capsys):
    """The seed logged to the view is one of the --runs: the table and the JSON count it
    (they said 0 runs for --runs 1, N - 1 for N)."""
    path, js = tmp_path / "team.rrd", tmp_path / "team.json"
    assert cli.main(["simulate", "--world", str(blind_pair_world), "--runs", "2",
                     "--workers", "1", "--rerun", str(path), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "2 run(s) from seed 0, team exchange on" in out
    summary = json.loads(js.read_text())
    assert summary["runs"] == 2
