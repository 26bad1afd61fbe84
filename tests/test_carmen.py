"""CARMEN log reader and the laser-log replay (issue 7).

Test data: ``tests/data/aces_excerpt.log.gz`` (first 40 scans of the Radish ACES corrected
log, FLASER 180 beams) and ``tests/data/csail_excerpt.log.gz`` (first 30 scans of the MIT
CSAIL corrected log, FLASER 361 beams), each with the log's header, PARAM, ODOM and NEFF
lines as recorded.
"""

from __future__ import annotations

import argparse
import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge import carmen_replay as cr
from firmware_bridge.cli_args import UsageError
from firmware_bridge.commands.replay import add_carmen_arguments
from mock_hw.carmen import CarmenLog, CarmenLogError, read_carmen
from slam_core.config import ConfigError
from slam_core.errors import InputFileError
from slam_core.geometry import compose, wrap_angle

DATA = Path(__file__).parent / "data"
ACES = DATA / "aces_excerpt.log.gz"
CSAIL = DATA / "csail_excerpt.log.gz"

FLASER_TAIL = "1.0 2.0 0.5 1.0 2.0 0.5 12.5 host 12.5"


def flaser(ranges: list[float], tail: str = FLASER_TAIL) -> str:
    return f"FLASER {len(ranges)} {' '.join(map(str, ranges))} {tail}"


def robotlaser1(ranges: list[float], max_range: float = 8.0) -> str:
    # type start fov res max accuracy remission_mode n ranges m remissions laser_pose
    # robot_pose tv rv forward side turn timestamp host logger_timestamp
    return (f"ROBOTLASER1 0 -1.5 3.0 0.5 {max_range} 0.01 0 {len(ranges)} "
            f"{' '.join(map(str, ranges))} 2 0.1 0.2 1.0 2.0 0.3 0.9 2.0 0.3 0.1 0.0 "
            f"0.5 0.2 0.3 7.5 host 7.5")


@pytest.fixture(scope="module")
def csail() -> CarmenLog:
    return read_carmen(CSAIL)


@pytest.fixture(scope="module")
def csail_reference(csail) -> cr.CloudReference:
    return cr.CloudReference.from_log(csail)


# ---------------------------------------------------------------------------- reader
def test_flaser_180_beams():
    log = read_carmen(ACES)
    assert len(log) == 40
    scan = log.scans[0]
    assert scan.kind == "FLASER" and scan.n_beams == 180
    assert np.degrees(scan.angles_rad[[0, 1, -1]]) == pytest.approx([-90.0, -89.0, 89.0])
    assert scan.pose == pytest.approx([0.89706, -0.180771, -0.454003])
    assert scan.timestamp_s == pytest.approx(21.0199)
    assert scan.max_range_m == 50.0  # no PARAM robot_front_laser_max: CARMEN's default
    assert log.skipped["NEFF"] == 40 and log.skipped["PARAM"] == 4 and log.skipped["#"] == 2
    assert log.skipped["ODOM"] > 0
    assert log.poses.shape == (40, 3)


def test_flaser_361_beams_and_no_return(csail):
    assert len(csail) == 30
    scan = csail.scans[0]
    assert scan.n_beams == 361
    assert np.degrees(scan.angles_rad[[0, 180, -1]]) == pytest.approx([-90.0, 0.0, 90.0])
    assert scan.max_range_m == 50.0  # from PARAM robot_front_laser_max
    all_ranges = np.concatenate([s.ranges_m for s in csail.scans])
    raw = [float(t) for line in gzip.open(CSAIL, "rt") if line.startswith("FLASER")
           for t in line.split()[2:363]]
    assert np.count_nonzero(np.isnan(all_ranges)) == sum(r >= 50.0 for r in raw) > 0
    assert np.nanmax(all_ranges) < 50.0


def test_unknown_lines_are_skipped(tmp_path):
    path = tmp_path / "mixed.log"
    path.write_text("\n".join([
        "# a comment", "", "PARAM robot_front_laser_max 3.0 nohost 0", "NEFF 30",
        "ODOM 0 0 0 0 0 0 1.0 host 1.0", "RAWLASER1 0 -1.57 3.14 0.0175 8 0.01 0 2 1 1 0 1 h 1",
        "RLASER 2 1.0 1.0 0 0 0 0 0 0 1.0 h 1.0", "SOMETHING new 1 2 3",
        flaser([1.0, 2.0, 3.0, 4.0]),
    ]) + "\n")
    log = read_carmen(path)
    assert len(log) == 1
    assert log.skipped == {"#": 1, "": 1, "PARAM": 1, "NEFF": 1, "ODOM": 1, "RAWLASER1": 1,
                           "RLASER": 1, "SOMETHING": 1}
    # PARAM robot_front_laser_max = 3 m: readings of 3 m and more are no return
    assert log.scans[0].ranges_m[:2] == pytest.approx([1.0, 2.0])
    assert np.isnan(log.scans[0].ranges_m[2:]).all()


def test_robotlaser1_preferred_over_flaser(tmp_path):
    path = tmp_path / "robotlaser.log"
    path.write_text(flaser([1.0, 2.0]) + "\n" + robotlaser1([1.0, 9.0, 2.5, 0.0]) + "\n")
    log = read_carmen(path)
    assert len(log) == 1 and log.skipped["FLASER"] == 1
    scan = log.scans[0]
    assert scan.kind == "ROBOTLASER1" and scan.line_no == 2
    assert (scan.start_angle_rad, scan.angular_resolution_rad, scan.max_range_m) == (-1.5, 0.5, 8.0)
    assert scan.ranges_m[[0, 2]] == pytest.approx([1.0, 2.5])
    assert np.isnan(scan.ranges_m[[1, 3]]).all()  # beyond the maximum, not positive
    assert scan.pose == pytest.approx([1.0, 2.0, 0.3])  # the laser pose, not the robot's
    assert scan.timestamp_s == 7.5
    assert len(read_carmen(path, laser="FLASER")) == 1


@pytest.mark.parametrize("line, problem", [
    (flaser([1.0, 2.0, 3.0])[:-20], "expected"),               # cut short
    ("FLASER 3 1.0 2.0 x " + FLASER_TAIL, "range 3"),            # not a number
    ("FLASER three 1.0 " + FLASER_TAIL, "beam count"),
    (flaser([1.0], tail="nan 2.0 0.5 1 2 0.5 12.5 h 12.5"), "pose x"),
    (flaser([1.0], tail=FLASER_TAIL + " extra"), "expected"),
    (robotlaser1([1.0, 2.0])[:-40], "expected"),
    ("PARAM robot_front_laser_max -1 nohost 0", "robot_front_laser_max"),
])
def test_malformed_line_names_file_and_line(tmp_path, line, problem):
    path = tmp_path / "bad.log"
    path.write_text(f"# header\n{flaser([1.0, 2.0])}\n{line}\n{flaser([1.0, 2.0])}\n")
    with pytest.raises(CarmenLogError) as info:
        read_carmen(path)
    err = info.value
    assert isinstance(err, InputFileError) and isinstance(err, ValueError)
    assert err.line_no == 3 and f"{path}:3:" in str(err) and problem in str(err)


def test_truncated_gzip_is_an_error(tmp_path):
    data = ACES.read_bytes()
    path = tmp_path / "cut.log.gz"  # the name says nothing: gzip is detected by content
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CarmenLogError, match="truncated or corrupt gzip") as info:
        read_carmen(path)
    assert info.value.line_no is not None and info.value.line_no > 1


def test_plain_text_and_missing_file(tmp_path):
    path = tmp_path / "plain.log"
    path.write_bytes(gzip.decompress(ACES.read_bytes()))
    assert len(read_carmen(path)) == 40
    with pytest.raises(CarmenLogError, match="cannot read"):
        read_carmen(tmp_path / "missing.log")


# ---------------------------------------------------------------------------- odometry
def _integrate(wheels: np.ndarray, wheelbase_m: float, pose: np.ndarray) -> np.ndarray:
    """The filter's midpoint motion model, independently written."""
    for dl, dr in wheels:
        ds, dth = 0.5 * (dl + dr), (dr - dl) / wheelbase_m
        mid = pose[2] + 0.5 * dth
        pose = np.array([pose[0] + ds * math.cos(mid), pose[1] + ds * math.sin(mid),
                         wrap_angle(pose[2] + dth)])
    return pose


def test_primitives_reproduce_the_increment_exactly():
    model = cr.OdometryModel(wheel_slip_std=0.0, wheelbase_m=0.37)
    rng = np.random.default_rng(3)
    start = np.array([1.0, -2.0, 0.4])
    for _ in range(200):
        inc = np.array([*rng.uniform(-1.5, 1.5, 2), rng.uniform(-math.pi, math.pi)])
        end = _integrate(model.primitives(inc), model.wheelbase_m, start)
        expected = compose(start, inc)
        assert end[:2] == pytest.approx(expected[:2], abs=1e-12)
        assert wrap_angle(end[2] - expected[2]) == pytest.approx(0.0, abs=1e-12)


def test_odometry_noise_matches_its_documented_std():
    """sigma_along = s d / sqrt 2 and sigma_theta = sqrt 2 s d / b per straight metre; a
    turn in place of dtheta: sigma_theta = s |dtheta| / sqrt 2."""
    model = cr.OdometryModel(wheel_slip_std=0.01, wheelbase_m=0.5)
    rng = np.random.default_rng(0)
    s, b, n = model.wheel_slip_std, model.wheelbase_m, 4000
    straight = np.array([_integrate(model.measure(np.array([1.0, 0.0, 0.0]), rng), b,
                                    np.zeros(3)) for _ in range(n)])
    assert np.std(straight[:, 0]) == pytest.approx(s / math.sqrt(2), rel=0.06)
    assert np.std(straight[:, 2]) == pytest.approx(math.sqrt(2) * s / b, rel=0.06)
    turn = np.array([_integrate(model.measure(np.array([0.0, 0.0, 1.2]), rng), b,
                                np.zeros(3)) for _ in range(n)])
    assert np.std(turn[:, 2]) == pytest.approx(s * 1.2 / math.sqrt(2), rel=0.06)
    # the two wheels' errors differ: a turn also drifts s (b / 2) |dtheta| / sqrt 2
    drift = math.hypot(np.std(turn[:, 0]), np.std(turn[:, 1]))
    assert drift == pytest.approx(s * 0.5 * b * 1.2 / math.sqrt(2), rel=0.06)


def test_odometry_noise_reproducible_by_seed(csail, csail_reference):
    def run(seed: int) -> cr.ReplayRun:
        settings = cr.ReplaySettings(beams_deg=cr.beam_directions(9), seed=seed, steps=12,
                                     range_noise_std_m=0.01)
        return cr.replay(csail, settings, reference=csail_reference).runs["r1"]

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a.est_poses, b.est_poses) and a.map == b.map
    assert not np.allclose(a.est_poses[1:], c.est_poses[1:])


def test_dead_reckoning_is_consistent_with_the_filter_model(csail, csail_reference):
    """No returns at all (max range below every reading): the filter only integrates the
    odometry, and its NEES averaged over seeds and scans must be near 3."""
    nees = []
    for seed in range(8):
        settings = cr.ReplaySettings(seed=seed, max_range_m=0.1)
        run = cr.replay(csail, settings, reference=csail_reference).runs["r1"]
        assert run.landmarks[-1] == 0
        nees.append(run.nees[1:])
    assert 1.5 < float(np.mean(nees)) < 6.0


def test_dead_reckoning_baseline(csail, csail_reference):
    """The baseline integrates the filter's own measured wheel travels: exact with perfect
    odometry, drifting (and equal to the filter's estimate with no returns) otherwise."""
    exact = cr.replay(csail, cr.ReplaySettings(odometry=cr.OdometryModel(wheel_slip_std=0.0),
                                               steps=15), reference=csail_reference)
    assert exact.runs["r1"].summary()["dead_reckoning_ate_rmse_m"] < 1e-9
    blind = cr.replay(csail, cr.ReplaySettings(seed=3, max_range_m=0.1),
                      reference=csail_reference).runs["r1"]
    assert blind.summary()["dead_reckoning_ate_rmse_m"] > 0.01
    assert np.allclose(blind.dead_reckoning_poses, blind.est_poses, atol=1e-9)
    summary = cr.summarize([cr.replay(csail, cr.ReplaySettings(seed=s, steps=15),
                                      reference=csail_reference) for s in (0, 1)])
    row = summary["robots"]["r1"]
    per = [p["dead_reckoning_ate_rmse_m"] for p in row["per_seed"]]
    assert row["dead_reckoning_ate_rmse_m"] == pytest.approx(np.mean(per)) and per[0] != per[1]
    assert "DR ATE" in cr.format_table(summary)


# ---------------------------------------------------------------------------- replay
def test_beam_selection():
    assert cr.beam_directions() == cr.KHEPERA_BEAMS_DEG
    assert cr.beam_directions(37)[:3] == pytest.approx((-90.0, -85.0, -80.0))
    assert cr.beam_directions(3, fov_deg=90.0) == (-45.0, 0.0, 45.0)
    assert cr.beam_directions(angles_deg=(10.0, -30.0)) == (10.0, -30.0)
    with pytest.raises(ValueError):
        cr.beam_directions(5, angles_deg=(0.0,))
    with pytest.raises(ValueError):
        cr.beam_directions(angles_deg=(100.0,))
    scan = read_carmen(ACES).scans[0]
    idx = cr.select_beams(scan, cr.KHEPERA_BEAMS_DEG)
    assert np.degrees(scan.angles_rad[idx]) == pytest.approx([-90.0, -45.0, 0.0, 45.0, 89.0])


def test_replay_config_matches_settings():
    settings = cr.ReplaySettings(range_noise_std_m=0.03,
                                 odometry=cr.OdometryModel(wheel_slip_std=0.01, wheelbase_m=0.4))
    cfg = cr.replay_config(settings, np.radians([-45.0, 0.0, 45.0]), {"eps_cluster": 12})
    assert np.array(cfg.sensor_poses) == pytest.approx(
        np.array([[0, 0, -math.pi / 4], [0, 0, 0], [0, 0, math.pi / 4]]))
    assert (cfg.wheel_slip_std, cfg.wheelbase_m, cfg.max_landmarks) == (0.01, 0.4, 512)
    assert cfg.range_noise_std_m == pytest.approx(math.hypot(cr.LASER_NOISE_STD_M, 0.03))
    assert cfg.max_range_m == settings.max_range_m and cfg.eps_cluster == 12
    assert (cfg.association, cfg.update_iterations) == ("mahalanobis", 3)  # REPLAY_ESTIMATOR
    assert not cfg.reject_behind_confirmed  # a laser hears no multipath echo
    assert cfg.scan_alignment == "map"
    paper = cr.replay_config(settings, np.radians([0.0]), {"association": "euclidean",
                                                           "scan_alignment": "off"})
    assert paper.association == "euclidean" and paper.loop_closure_gate_chi2 > 0
    with pytest.raises(ConfigError, match="scan_alignment"):  # the alignment needs it
        cr.replay_config(settings, np.radians([0.0]), {"association": "euclidean"})


def test_replay_accuracy_on_the_excerpt(csail, csail_reference):
    """37 beams, default odometry noise, 5 seeds: the excerpt (18 m of corridor) is mapped
    to within a few centimetres on average and the path stays within a few decimetres."""
    ate, nu = [], []
    for seed in range(5):
        result = cr.replay(csail, cr.ReplaySettings(beams_deg=cr.beam_directions(37), seed=seed),
                           reference=csail_reference)
        run = result.runs["r1"]
        assert run.landmarks[-1] >= 10 and run.map_full_events == 0
        assert run.diverged_steps == 0
        ate.append(run.ate_rmse_m)
        nu.append(run.map_error_m)
    assert float(np.mean(ate)) < 0.4
    assert float(np.mean(nu)) < 0.15


def test_scan_odometry_halves_the_dead_reckoning_error_on_the_excerpt(csail, csail_reference):
    """Wheel slip 2 %, the five Khepera beams (too few to map the corridor): fusing the
    odometry with the alignment of the other laser beams (local map), 5 seeds, at least
    halves the dead-reckoning ATE and is used on nearly every scan."""
    ate, dead, used = [], [], []
    for seed in range(5):
        settings = cr.ReplaySettings(seed=seed, scan_odometry=True,
                                     odometry=cr.OdometryModel(wheel_slip_std=0.02))
        result = cr.replay(csail, settings, reference=csail_reference)
        run = result.runs["r1"]
        ate.append(run.ate_rmse_m)
        dead.append(run.summary()["dead_reckoning_ate_rmse_m"])
        used.append(run.scan_odometry_scans / (len(run.step_s) - 1))
    assert np.mean(ate) < 0.5 * np.mean(dead)
    assert min(used) > 0.9
    share = round(100 * used[-1])
    assert (f"against a local map of 5 scan(s) (used on {share} % of the scans)"
            in cr.format_table(cr.summarize([result])))


def test_replay_with_perfect_odometry_is_accurate():
    """Zero odometry noise and 2 cm of range noise: what is left is the filter's own error."""
    log = read_carmen(ACES)
    reference = cr.CloudReference.from_log(log)
    for seed in range(3):
        settings = cr.ReplaySettings(beams_deg=cr.beam_directions(37), seed=seed,
                                     range_noise_std_m=0.02,
                                     odometry=cr.OdometryModel(wheel_slip_std=0.0))
        run = cr.replay(log, settings, reference=reference).runs["r1"]
        assert run.ate_rmse_m < 0.1 and run.map_error_m < 0.06


def test_cloud_line_of_sight(csail_reference):
    pose = read_carmen(CSAIL).scans[0].pose
    assert csail_reference.line_of_sight(pose, pose + [0.3, 0.0, 0.0])
    wall_point = csail_reference.points[0]
    beyond = pose[:2] + 1.5 * (wall_point - pose[:2])
    assert not csail_reference.line_of_sight(pose, beyond)


def test_team_replay_exchanges_maps(csail, csail_reference):
    """Robot r2 drives the excerpt's second half backwards, so the two meet at the end."""
    scans = csail.scans[:15] + csail.scans[29:14:-1]
    log = CarmenLog(path=csail.path, scans=scans)
    settings = cr.ReplaySettings(beams_deg=cr.beam_directions(37), robots=2, seed=1)
    # 15 scans a robot are too few for its landmarks to be confirmed (range updates in 5
    # steps, slam_core/lifecycle.py); this test is about the exchange, so send them all
    every = {"exchange_confirmed_only": False}
    team = cr.replay(log, settings, overrides=every, reference=csail_reference)
    alone = cr.replay(log, settings, overrides=every, reference=csail_reference,
                      exchange=False)
    assert len(team.rendezvous) == 1 and not alone.rendezvous
    rv = team.rendezvous[0]
    assert rv.robots == ("r1", "r2") and rv.range_m <= settings.detector.range_m
    assert min(rv.entries.values()) > 0 and rv.bytes > 0
    for rid in ("r1", "r2"):
        received = rv.outcome[rid]["created"] + rv.outcome[rid]["merged"]
        assert received > 0
        assert team.runs[rid].landmarks[-1] > alone.runs[rid].landmarks[-1]
        assert team.runs[rid].map_error_m < 0.3
    assert team.merged["polynomials"] > alone.merged["polynomials"]


@pytest.mark.parametrize("scan_odometry", [False, True])
def test_team_row_puts_each_figure_under_its_column(csail, csail_reference, scan_odometry):
    """The team line's ATE under "ATE [m]", its map error under "nu [m]" (it was printed
    under "DR ATE"), nothing under the dead-reckoning and laser-odometry columns."""
    settings = cr.ReplaySettings(beams_deg=cr.beam_directions(37), robots=2, steps=20,
                                 scan_odometry=scan_odometry)
    summary = cr.summarize([cr.replay(csail, settings, reference=csail_reference)])
    head, *rows = cr.format_table(summary).splitlines()[1:]
    team = next(r for r in rows if r.startswith("team "))

    def under(column: str) -> str:
        end = head.index(column) + len(column)
        return team[end - 8:end].strip()

    merged = summary["merged"]
    assert under("ATE [m]") == f"{merged['ate_rmse_m']:.3f}"
    assert under("nu [m]") == f"{merged['map_error_m']:.3f}"
    assert under("DR ATE") == ""
    if scan_odometry:
        assert under("LO ATE") == ""


# ---------------------------------------------------------------------------- CLI
def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_carmen_arguments(parser)
    return parser.parse_args(list(argv))


def test_run_carmen_writes_json_and_png(tmp_path, capsys):
    out, js = tmp_path / "out", tmp_path / "summary.json"
    code = cr.run_carmen(_args(str(CSAIL), "--beams", "37", "--steps", "20",
                               "--out", str(out), "--json", str(js)))
    assert code == 0
    assert "ATE [m]" in capsys.readouterr().out
    summary = json.loads(js.read_text())
    assert summary["runs"] == 1 and summary["seed"] == 0
    robot = summary["robots"]["r1"]
    for key in ("nees_mean", "map_error_m", "ate_rmse_m", "step_ms_median", "step_ms_p99",
                "landmarks", "map_full_events", "dead_reckoning_ate_rmse_m"):
        assert robot[key] is not None
    assert robot["scans"] == 20
    assert (out / "csail_excerpt_r1.png").stat().st_size > 10_000
    export = json.loads((out / "csail_excerpt_r1_map.json").read_text())
    # the map export of docs/map-export.md, as simulate writes it (it was a bare list)
    assert export["robot"] == "r1" and export["seed"] == 0 and export["degree"] == 3
    assert export["frame"].startswith("r1 start frame R_r1,0")
    entry = export["polynomials"][0]
    assert {"id", "axis", "xi_ref", "coefficients", "domain", "c0_variance"} <= set(entry)


def test_run_carmen_bad_input(tmp_path, capsys):
    with pytest.raises(UsageError, match="outside"):
        cr.run_carmen(_args(str(CSAIL), "--angles", "0,120"))
    bad = tmp_path / "bad.log"
    bad.write_text(flaser([1.0, 2.0]) + "\nFLASER 2 1.0\n")
    with pytest.raises(InputFileError, match=r"bad.log:2:"):
        cr.run_carmen(_args(str(bad)))
    with pytest.raises(SystemExit):
        _args(str(CSAIL), "--beams", "5", "--angles", "0")
