"""A simulated Khepera III: differential-drive kinematics, quantised encoders, range sensors.

The robot lives in a :class:`mock_hw.world.World`.  Wheel speeds are commanded; each call
to :meth:`SimulatedRobot.advance` turns the wheels by the commanded amount, which the
encoders count (integer counts of the nominal wheel travel).  The ground moves by that
rotation times each wheel's true effective radius, times (1 + slip), over the true
effective wheelbase, plus an additive pose disturbance: the encoders see neither the slip
nor the systematic errors (unequal wheel diameters, wheelbase error), as on a robot.
Range readings follow the world's range-sensor model: ``"sonar"`` (:mod:`mock_hw.sonar`:
beam, specular surfaces, corners, multipath, dropouts, outliers, centimetres) or ``"ray"``
(the paper's idealisation: a ray cast along the axis plus Gaussian noise); ``nan`` when
nothing is within [min_range, max_range].

Not modelled: wheel acceleration limits, motor PID dynamics.  All randomness comes from the
``numpy.random.Generator`` passed in (``sensor_rng`` for the sensors when given, so that
a run without sensing moves exactly as the same seed with it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mock_hw.sonar import SonarEcho, SonarSimulator
from mock_hw.world import MotionNoise, RangeSensorModel, World
from slam_core import khepera3
from slam_core.geometry import wrap_angle


@dataclass
class SimulatedRobot:
    world: World
    pose: np.ndarray
    """True pose ``[x1_m, x2_m, theta_rad]`` in the world frame."""
    rng: np.random.Generator
    wheelbase_m: float = khepera3.WHEELBASE_M
    metres_per_count: float = khepera3.METRES_PER_COUNT
    sensor_poses: tuple[tuple[float, float, float], ...] = khepera3.ULTRASOUND_POSES
    motion_noise: MotionNoise | None = None
    range_sensor: RangeSensorModel | None = None
    sensor_rng: np.random.Generator | None = None
    """Noise of the range sensors (default: ``rng``)."""
    wheel_scale: np.ndarray | None = None
    """True / nominal effective radius of the [left, right] wheels (default: drawn from
    ``motion_noise``)."""
    wheelbase_scale: float | None = None
    """True / nominal effective wheelbase (default: drawn from ``motion_noise``)."""
    wheel_travel_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Cumulative rotation of the [left, right] wheels times the *nominal* radius: what
    the encoders count."""
    ground_travel_m: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Cumulative distance the [left, right] wheels really moved over the ground."""
    wheel_speed_mps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    """Commanded [left, right] wheel speeds."""
    encoder_offset_counts: np.ndarray = field(default_factory=lambda: np.zeros(2, np.int64))
    _sonar_sim: SonarSimulator | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        self.pose = np.asarray(self.pose, float).copy()
        if self.motion_noise is None:
            self.motion_noise = self.world.motion_noise
        if self.range_sensor is None:
            self.range_sensor = self.world.range_sensor
        if self.sensor_rng is None:
            self.sensor_rng = self.rng
        noise = self.motion_noise
        if self.wheel_scale is None:
            scale, ratio = 1.0, 0.0
            if noise.wheel_scale_std > 0 or noise.wheel_diameter_ratio_std > 0:
                scale += noise.wheel_scale_std * self.rng.standard_normal()
                ratio = noise.wheel_diameter_ratio_std * self.rng.standard_normal()
            self.wheel_scale = scale * np.array([1.0 - 0.5 * ratio, 1.0 + 0.5 * ratio])
        self.wheel_scale = np.asarray(self.wheel_scale, float).copy()
        if self.wheelbase_scale is None:
            self.wheelbase_scale = 1.0
            if noise.wheelbase_error_std > 0:
                self.wheelbase_scale += noise.wheelbase_error_std * self.rng.standard_normal()

    # ------------------------------------------------------------------ motion
    def set_wheel_speeds(self, left_mps: float, right_mps: float) -> None:
        self.wheel_speed_mps[:] = (left_mps, right_mps)

    def set_velocity(self, v_mps: float, omega_radps: float) -> None:
        half = 0.5 * omega_radps * self.wheelbase_m
        self.set_wheel_speeds(v_mps - half, v_mps + half)

    def advance(self, dt_s: float) -> None:
        """Turn the wheels as commanded for ``dt_s``; the ground moves with the true errors."""
        noise = self.motion_noise
        rotation = self.wheel_speed_mps * dt_s
        self.wheel_travel_m += rotation
        # slip std is per world period; substeps of dt_s add up to the same variance
        slip_std = noise.wheel_slip_std * math.sqrt(self.world.period_s / dt_s) if dt_s > 0 else 0.0
        travel = rotation * self.wheel_scale * (1.0 + slip_std * self.rng.standard_normal(2))
        self.ground_travel_m += travel
        ds = 0.5 * (travel[0] + travel[1])
        dth = (travel[1] - travel[0]) / (self.wheelbase_m * self.wheelbase_scale)
        mid = self.pose[2] + 0.5 * dth
        scale = math.sqrt(max(dt_s, 0.0))
        self.pose[0] += ds * math.cos(mid) + noise.position_std_m * scale * self.rng.standard_normal()
        self.pose[1] += ds * math.sin(mid) + noise.position_std_m * scale * self.rng.standard_normal()
        self.pose[2] = wrap_angle(
            self.pose[2] + dth + noise.heading_std_rad * scale * self.rng.standard_normal()
        )

    def encoder_counts(self) -> np.ndarray:
        """Signed encoder counters [left, right] (quantised true wheel travel)."""
        counts = np.floor(self.wheel_travel_m / self.metres_per_count).astype(np.int64)
        return counts - self.encoder_offset_counts

    def set_encoder_counts(self, left: int, right: int) -> None:
        raw = np.floor(self.wheel_travel_m / self.metres_per_count).astype(np.int64)
        self.encoder_offset_counts = raw - np.array([left, right], np.int64)

    # ------------------------------------------------------------------ sensing
    def sensor_origin(self, index: int) -> tuple[np.ndarray, float]:
        """World position and heading of range sensor ``index`` (0-based)."""
        sx, sy, beta = self.sensor_poses[index]
        c, s = math.cos(self.pose[2]), math.sin(self.pose[2])
        origin = np.array([self.pose[0] + c * sx - s * sy, self.pose[1] + s * sx + c * sy])
        return origin, self.pose[2] + beta

    def _sonar(self) -> SonarSimulator:
        if self._sonar_sim is None:
            m = self.range_sensor
            self._sonar_sim = SonarSimulator(self.world, m.sonar, m.min_range_m, m.max_range_m,
                                             m.noise_std_m)
        return self._sonar_sim

    def echoes(self, index: int, max_echoes: int = 3) -> list[SonarEcho]:
        """One ping of range sensor ``index``: up to ``max_echoes`` echoes, nearest first
        (``"ray"``: every surface along the axis; ``"sonar"``: :mod:`mock_hw.sonar`)."""
        model = self.range_sensor
        origin, angle = self.sensor_origin(index)
        if model.model == "sonar":
            near = tuple(self.sensor_origin(j) for j in (index - 1, index + 1)
                         if 0 <= j < len(self.sensor_poses))
            return self._sonar().echoes(origin, angle, self.sensor_rng, max_echoes, near)
        hits = self.world.ray_hits(origin, angle)
        noisy = hits + model.noise_std_m * self.sensor_rng.standard_normal(len(hits))
        noisy = np.sort(noisy[(noisy >= model.min_range_m) & (noisy <= model.max_range_m)])
        # amplitude: 1 at 0.27 m, falling as 1/d, each farther echo weaker
        return [SonarEcho(float(d), 0.27 / max(float(d), 0.01) * 0.6 ** k)
                for k, d in enumerate(noisy[:max_echoes])]

    def echo_ranges(self, max_echoes: int = 3) -> np.ndarray:
        """One ping of every range sensor: up to ``max_echoes`` echo ranges each, nearest
        first, ``nan`` padded; shape (n_s, max_echoes).  The sonar's with ``max_echoes = 1``
        is what :meth:`ranges` reads; it draws one noise value per echo, so with more echoes
        the first column comes from other draws."""
        out = np.full((len(self.sensor_poses), max_echoes), np.nan)
        if self.range_sensor.model == "sonar":
            mounts = [self.sensor_origin(i) for i in range(len(self.sensor_poses))]
            pings = self._sonar().ping_all(np.array([o for o, _ in mounts]),
                                           np.array([h for _, h in mounts]), self.sensor_rng,
                                           max_echoes)
        else:
            pings = [self.echoes(i, max_echoes) for i in range(len(self.sensor_poses))]
        for i, echoes in enumerate(pings):
            out[i, :len(echoes)] = [e.range_m for e in echoes]
        return out

    def ranges(self) -> np.ndarray:
        """One reading per range sensor (first echo), ``nan`` for no return; shape (n_s,)."""
        model = self.range_sensor
        if model.model == "sonar":
            return self.echo_ranges(1)[:, 0]
        out = np.full(len(self.sensor_poses), np.nan)
        for i in range(len(self.sensor_poses)):
            origin, angle = self.sensor_origin(i)
            t = self.world.first_hit(origin, angle)
            if math.isfinite(t):
                z = t + model.noise_std_m * self.sensor_rng.standard_normal()
                if model.min_range_m <= z <= model.max_range_m:
                    out[i] = z
        return out
