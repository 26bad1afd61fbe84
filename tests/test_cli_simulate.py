"""`polyslam simulate` and `polyslam bench` as a user runs them."""

import json
import math
import warnings

from firmware_bridge import cli


def test_single_robot_writes_plot_map_and_summary(tmp_path, capsys):
    out, summary = tmp_path / "out", tmp_path / "s.json"
    code = cli.main(["simulate", "--single-robot", "--robot", "r3", "--seed", "4",
                     "--world", "paper-ideal", "--out", str(out), "--json", str(summary)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "r3" in printed and "nu [m]" in printed
    data = json.loads(summary.read_text())
    assert data["runs"] == 1 and data["seed"] == 4
    r3 = data["robots"]["r3"]
    for key in ("nees_mean", "map_error_m", "ate_rmse_m", "step_ms_median", "step_ms_p99",
                "landmarks", "true_start_pose", "dead_reckoning_ate_rmse_m",
                "dead_reckoning_nees_mean", "phantom_share", "phantom_far_share"):
        assert key in r3, key
    assert 0.0 <= r3["phantom_far_share"] <= r3["phantom_share"] < 0.5
    # paper-ideal r3: nu 0.031 m mean, p95 0.057 m over 100 seeds (seed 4: 0.055 m); issue 12
    # made the encoders blind to slip (before: bound 0.05)
    assert r3["map_error_m"] < 0.08 and len(r3["true_start_pose"]) == 3
    assert r3["dead_reckoning_ate_rmse_m"] > 0
    assert (out / "r3.png").stat().st_size > 10_000
    export = json.loads((out / "r3_map.json").read_text())
    entry = export["polynomials"][0]
    assert entry["axis"] in ("x1", "x2") and len(entry["coefficients"]) == 4
    assert entry["domain"][0] <= entry["domain"][1] and entry["c0_variance"] > 0


def test_team_mode_reports_bytes_and_rendezvous(tmp_path, capsys):
    summary = tmp_path / "team.json"
    assert cli.main(["simulate", "--json", str(summary)]) == 0
    data = json.loads(summary.read_text())["robots"]
    assert data["r1"]["rendezvous"] == 0 and data["r1"]["bytes_sent"] == 0
    for rid in ("r2", "r3"):
        assert data[rid]["rendezvous"] == 1
        assert 0 < data[rid]["bytes_sent"] <= 2048
    assert "zlib" in capsys.readouterr().out


def test_bad_world_file_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[[boundaries]]\ntype = 'circle'\ncenter = [0, 0]\nradius_m = -2\n")
    assert cli.main(["simulate", "--world", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert str(bad) in err and "boundaries[0].radius_m" in err


def test_bad_slam_config_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "slam.toml"
    bad.write_text("[slam]\nrho_min_m = -1\n")
    assert cli.main(["simulate", "--single-robot", "--config", str(bad)]) == 2
    assert "slam.rho_min_m" in capsys.readouterr().err


def test_unknown_robot_is_exit_2(capsys):
    assert cli.main(["simulate", "--robot", "r9"]) == 2
    assert "r9" in capsys.readouterr().err


def test_a_team_that_maps_nothing_reports_without_numpy_warnings(blind_pair_world, tmp_path,
                                                                  capsys):
    """Two robots that see no wall in 6 steps: no landmark, no phantom share, no shared
    boundary mapped alone. The figures are NaN; stderr carries no "Mean of empty slice"."""
    summary = tmp_path / "team.json"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        assert cli.main(["simulate", "--world", str(blind_pair_world), "--workers", "1",
                         "--json", str(summary)]) == 0
    robots = json.loads(summary.read_text())["robots"]
    assert robots["a"]["landmarks"] == 0 and math.isnan(robots["a"]["phantom_share"])
    assert "Mean of empty slice" not in capsys.readouterr().err


def test_the_serial_bench_says_what_its_unpaced_row_measures():
    """The driver sleeps each reply's wire time at its line rate whatever the far end does,
    so the "no pacing" row sets it to a fast rate: the table says so."""
    from firmware_bridge.serial_bench import format_serial_bench

    figures = {"median_ms": 1.2, "p99_ms": 1.3, "max_ms": 1.4}
    link = {"round_trip": figures, "slam_step": figures, "commands_per_s": 800.0, "errors": 0}
    text = format_serial_bench({"machine": {"machine": "x86_64", "cpus": 2, "python": "3.11",
                                            "system": "Linux"}, "steps": 200,
                                "links": {"no pacing": link, "115200 baud": link}})
    assert "the driver is set to 4 Mbaud" in text.splitlines()[-1]
