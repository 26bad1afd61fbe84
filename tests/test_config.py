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
])
def test_bad_values_name_file_and_key(table, key):
    with pytest.raises(ConfigError) as info:
        config_from_mapping(table, source="robot.toml")
    assert str(info.value).startswith("robot.toml: slam.")
    assert key in str(info.value)


def test_unreadable_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[slam\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
