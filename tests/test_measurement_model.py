"""The ray-polynomial measurement model: against the world's ray caster and finite
differences."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mock_hw.world import World
from slam_core.config import SlamConfig
from slam_core.slam import PolySlam

RAY = SlamConfig(beam_half_angle_rad=(0.0,))
"""The thin ray along the axis (the paper's model); the default is the sonar's beam."""


def slam_with(axis, xi_ref, shape, c0, domain, pose, config=RAY):
    slam = PolySlam(config)
    slam.landmarks.append(axis, xi_ref, np.asarray(shape, float), domain, 0)
    slam.ekf.add_landmark(c0, np.zeros(3), 0.01)
    slam.ekf.pose[:] = pose
    return slam


def polyline_world(axis, xi_ref, shape, c0, domain, spacing=0.002):
    u = np.arange(domain[0], domain[1] + 1e-12, spacing)
    w = u - xi_ref
    v = sum(b * w ** (len(shape) - i) for i, b in enumerate(shape)) + c0
    pts = np.stack([u, v], 1) if axis == 0 else np.stack([v, u], 1)
    segs = np.hstack([pts[:-1], pts[1:]])
    return World(name="curve", period_s=1.0, segments=segs, arcs=np.zeros((0, 5)))


@settings(max_examples=60, deadline=None)
@given(axis=st.sampled_from([0, 1]), b3=st.floats(-0.2, 0.2), b2=st.floats(-0.3, 0.3),
       b1=st.floats(-0.5, 0.5), px=st.floats(-0.8, 0.8), dist=st.floats(0.4, 1.5),
       th=st.floats(-math.pi, math.pi))
def test_predicted_range_agrees_with_world_ray_caster(axis, b3, b2, b1, px, dist, th):
    shape, c0, domain = [b3, b2, b1], 0.0, (-1.5, 1.5)
    pose = np.zeros(3)
    pose[axis], pose[1 - axis], pose[2] = px, -dist, th  # robot on one side of the curve
    slam = slam_with(axis, 0.0, shape, c0, domain, pose)
    world = polyline_world(axis, 0.0, shape, c0, domain)
    for sensor in range(slam.config.n_sensors):
        origins, phis = slam._rays(np.array([sensor]))
        truth = world.first_hit(origins[0], phis[0])
        if not math.isfinite(truth) or truth < 0.05:
            continue
        out = slam.predicted_range(0, sensor, truth)
        if out is None:  # grazing incidence is skipped on purpose
            continue
        assert abs(out[0] - truth) < 2e-3, (sensor, out[0], truth)


@settings(max_examples=80, deadline=None)
@given(axis=st.sampled_from([0, 1]), b3=st.floats(-0.2, 0.2), b2=st.floats(-0.3, 0.3),
       b1=st.floats(-0.5, 0.5), c0=st.floats(-0.2, 0.2), px=st.floats(-0.5, 0.5),
       dist=st.floats(0.5, 1.5), th=st.floats(-math.pi, math.pi))
@pytest.mark.parametrize("config", [RAY, SlamConfig()], ids=["ray", "beam"])
def test_jacobian_agrees_with_finite_differences(config, axis, b3, b2, b1, c0, px, dist, th):
    pose = np.zeros(3)
    pose[axis], pose[1 - axis], pose[2] = px, -dist, th
    slam = slam_with(axis, 0.1, [b3, b2, b1], c0, (-2.0, 2.0), pose, config)
    for sensor in range(slam.config.n_sensors):
        out = slam.predicted_range(0, sensor, dist)
        if out is None:
            continue
        t, H_pose, H_c0 = out
        analytic = np.append(H_pose, H_c0)
        numeric = np.zeros(4)
        ok = True
        for i in range(4):
            h = 1e-6
            x0 = slam.ekf.x.copy()
            slam.ekf.x[i] += h
            plus = slam.predicted_range(0, sensor, t)
            slam.ekf.x[:] = x0
            slam.ekf.x[i] -= h
            minus = slam.predicted_range(0, sensor, t)
            slam.ekf.x[:] = x0
            if plus is None or minus is None or abs(plus[0] - minus[0]) > 1e-3:
                # the beam model switches between answering points: not differentiable
                ok = False
                break
            numeric[i] = (plus[0] - minus[0]) / (2 * h)
        if ok:
            np.testing.assert_allclose(analytic, numeric, rtol=1e-4, atol=1e-5)
