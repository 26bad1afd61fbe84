"""SlamConfig: paper defaults, TOML overrides, clear errors."""

import math

import pytest

from slam_core.config import SlamConfig, config_from_mapping, load_config
from slam_core.errors import ConfigError


def test_paper_defaults():
    cfg = SlamConfig()
    assert (cfg.degree, cfg.eps_bad, cfg.eps_cluster) == (3, 5, 10)
    assert (cfg.rho_min_m, cfg.rho_max_m, cfg.sigma_min_m, cfg.sigma_max_m) == (
        0.08, 0.24, 0.10, 0.30)
    assert (cfg.divergence_k, cfg.cluster_radius_m, cfg.merge_gamma_m) == (150.0, 0.35, 0.35)
    assert cfg.range_noise_std_m == 0.02
    assert cfg.heading_noise_std_rad == pytest.approx(math.radians(0.01))
    assert cfg.threshold_p0_std[:2] == (0.05, 0.05)
    assert cfg.max_landmarks == 128


def test_toml_overrides(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("[slam]\nmax_landmarks = 64\nrho_min_m = 0.05\nheading_noise_std_deg = 0.1\n"
                    "initial_pose_std = [0.01, 0.01, 2.0]\n")
    cfg = load_config(path)
    assert cfg.max_landmarks == 64 and cfg.rho_min_m == 0.05
    assert cfg.heading_noise_std_rad == pytest.approx(math.radians(0.1))
    assert cfg.initial_pose_std[2] == pytest.approx(math.radians(2.0))


@pytest.mark.parametrize("table, key", [
    ({"max_landmarks": 0}, "max_landmarks"),
    ({"max_landmarks": 2.5}, "max_landmarks"),
    ({"rho_min_m": "big"}, "rho_min_m"),
    ({"rho_min_m": 0.5}, "rho_max_m"),
    ({"gate_chi2": -1.0}, "gate_chi2"),
    ({"no_such_key": 1}, "no_such_key"),
    ({"sensor_poses": [[0, 0]]}, "sensor_poses"),
    ({"degree": True}, "degree"),
    ({"beam_half_angle_deg": [10, 10]}, "beam_half_angle_deg"),
    ({"beam_half_angle_deg": 95}, "beam_half_angle_deg"),
    ({"specular_limit_deg": "wide"}, "specular_limit_deg"),
    ({"specular_limit_rad": [0.3]}, "specular_limit_rad"),
    ({"shorter_readings": "keep"}, "shorter_readings"),
    ({"beam_window": "tau"}, "beam_window"),
    ({"corner_ends": 1}, "corner_ends"),
])
def test_bad_values_name_file_and_key(table, key):
    with pytest.raises(ConfigError) as info:
        config_from_mapping(table, source="robot.toml")
    assert str(info.value).startswith("robot.toml: slam.")
    assert key in str(info.value)


def test_sensor_beams_per_sensor_or_for_all(tmp_path):
    path = tmp_path / "robot.toml"
    path.write_text("[slam]\nbeam_half_angle_deg = 7.5\n"
                    "specular_limit_deg = [20, 21, 22, 23, 24]\n")
    beams = load_config(path).sensor_beams()
    assert [h for h, _ in beams] == pytest.approx([math.radians(7.5)] * 5)
    assert [b for _, b in beams] == pytest.approx([math.radians(a) for a in (20, 21, 22, 23, 24)])
    # the default is the emulator's sonar (mock_hw/sonar.py)
    from mock_hw.sonar import SonarModel
    h, b = SlamConfig().sensor_beams()[0]
    assert math.degrees(h) == pytest.approx(SonarModel().beam_half_angle_deg)
    assert math.degrees(b) == pytest.approx(SonarModel().specular_limit_deg)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[slam\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
