"""Figures like the seed paper's Figs. 5-8: map in green over the true boundary in red."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from firmware_bridge.simulation import RobotRun
from mock_hw.world import World
from slam_core.geometry import transform_points
from slam_core.polynomial import sample_arclength

ELLIPSE_EVERY = 20


def _ellipse(center: np.ndarray, cov: np.ndarray, n_sigma: float = 3.0) -> np.ndarray:
    evals, evecs = np.linalg.eigh(cov)
    t = np.linspace(0, 2 * np.pi, 60)
    circle = np.stack([np.cos(t), np.sin(t)], 1) * np.sqrt(np.maximum(evals, 0)) * n_sigma
    return center + circle @ evecs.T


def plot_run(run: RobotRun, world: World, path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    start = run.true_start_pose
    fig, ax = plt.subplots(figsize=(10, 6.5))
    for i, line in enumerate(world.sample_boundary()):
        ax.plot(line[:, 0], line[:, 1], color="red", lw=1.0,
                label="true boundary" if i == 0 else None)
    for i, entry in enumerate(run.map):
        c = np.asarray(entry["coefficients"])
        axis = 0 if entry["axis"] == "x1" else 1
        pts = transform_points(start, sample_arclength(axis, entry["xi_ref"], c[:-1], c[-1],
                                                       tuple(entry["domain"]), 0.01))
        ax.plot(pts[:, 0], pts[:, 1], color="green", lw=2.5, alpha=0.8,
                label="mapped polynomials" if i == 0 else None)
    true_xy = transform_points(start, run.true_poses[:, :2])
    est_xy = transform_points(start, run.est_poses[:, :2])
    ax.plot(true_xy[:, 0], true_xy[:, 1], color="blue", lw=1.2, label="true path")
    ax.plot(est_xy[:, 0], est_xy[:, 1], "--", color="red", lw=1.2, label="estimated path")
    c, s = np.cos(start[2]), np.sin(start[2])
    rot = np.array([[c, -s], [s, c]])
    for k in range(0, len(est_xy), ELLIPSE_EVERY):
        cov = rot @ run.pose_covs[k, :2, :2] @ rot.T
        e = _ellipse(est_xy[k], cov)
        ax.plot(e[:, 0], e[:, 1], color="purple", lw=0.8,
                label="3-sigma position ellipse" if k == 0 else None)
    ax.set_aspect("equal")
    ax.set_xlabel("x1 [m]")
    ax.set_ylabel("x2 [m]")
    label = f"{run.robot_id} ({title})" if title else run.robot_id
    ax.set_title(f"{label}, seed {run.seed}: nu = {run.map_error_m:.3f} m, "
                 f"ATE = {run.ate_rmse_m:.3f} m, mu = {np.mean(run.nees):.2f}, "
                 f"{len(run.map)} polynomials")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
