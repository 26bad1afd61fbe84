"""What the filter achieves in the honest default world (the paper arena with slip the
encoders do not see, systematic odometry errors and the sonar model), against its own
dead-reckoning baseline and against the paper's idealised setting on the same seeds.

Basis (100 runs each, single robot, README): paper: nu 0.34 / 0.15 / 0.21 m, ATE 0.155 /
0.081 / 0.104 m, dead reckoning 0.173 / 0.110 / 0.142 m, SLAM below DR in 75 / 92 / 79
runs; paper-ideal: nu 0.036 / 0.028 / 0.031 m."""

import numpy as np
import pytest

from firmware_bridge.simulation import run_many
from mock_hw.world import load_world
from slam_core.config import SlamConfig

SEEDS = range(3)


@pytest.fixture(scope="module")
def r2_runs():
    out = {}
    for name in ("paper", "paper-ideal"):
        out[name] = sorted(run_many(load_world(name), ["r2"], SEEDS, workers=1),
                           key=lambda r: r.seed)
    thin_ray = SlamConfig(beam_half_angle_rad=(0.0,))
    out["paper, thin ray"] = sorted(run_many(load_world("paper"), ["r2"], SEEDS, thin_ray,
                                             workers=1), key=lambda r: r.seed)
    return out


def test_the_default_world_is_the_honest_one():
    world = load_world()
    assert world.range_sensor.model == "sonar"
    assert world.motion_noise.wheelbase_error_std > 0
    assert load_world("paper-ideal").range_sensor.model == "ray"


def test_slam_still_beats_dead_reckoning_in_most_runs(r2_runs):
    runs = r2_runs["paper"]
    below = sum(r.ate_rmse_m < r.dead_reckoning_ate_rmse_m for r in runs)
    assert below >= 2, [(r.ate_rmse_m, r.dead_reckoning_ate_rmse_m) for r in runs]
    assert all(r.diverged_steps == 0 for r in runs)


def test_the_sonar_costs_map_accuracy(r2_runs):
    honest = np.array([r.map_error_m for r in r2_runs["paper"]])
    ideal = np.array([r.map_error_m for r in r2_runs["paper-ideal"]])
    # the same seeds: the model the filter assumes is no longer the truth
    assert honest.mean() > 2.0 * ideal.mean(), (honest, ideal)
    assert honest.mean() < 0.5  # a map, not noise (100 runs: 0.146 m, p95 0.40 m)


def test_the_beam_model_beats_the_thin_ray_on_the_sonar(r2_runs):
    """The same seeds with the paper's thin-ray model: every run's map is worse, and the
    pose's NEES on average over the seeds.  Basis (issue 13, r2 alone, docs/algorithm-
    choices.md): thin ray, seeds 0-29: nu 0.162 m, mu 71; beam model: nu 0.100 m, mu 25
    (with the opt-in chi2 merge test the thin ray's seed-2 mu falls below the beam's)."""
    beam, ray = r2_runs["paper"], r2_runs["paper, thin ray"]
    for b, r in zip(beam, ray, strict=True):
        assert b.map_error_m < r.map_error_m, (b.seed, b.map_error_m, r.map_error_m)
    mu_beam = [float(np.mean(b.nees)) for b in beam]
    mu_ray = [float(np.mean(r.nees)) for r in ray]
    assert np.mean(mu_beam) < np.mean(mu_ray), (mu_beam, mu_ray)
