"""Filter-step benchmark: our sparse EKF step at 16 / 64 / 128 landmarks beside filterpy.

The scene is a square room whose walls are known landmarks, plus known landmarks far out
of view, so that every step runs predict, up to five range updates and extraction against
a map of fixed size N.
"""

from __future__ import annotations

import math
import os
import time
import tracemalloc
from collections.abc import Callable

import numpy as np

from mock_hw.robot import SimulatedRobot
from mock_hw.world import MotionNoise, World
from slam_core.config import SlamConfig
from slam_core.slam import PolySlam

SIZES = (16, 64, 128)


def bench_scene(n_landmarks: int, room_m: float = 3.0) -> tuple[World, PolySlam]:
    """A square room whose four walls the filter knows exactly, plus ``n - 4`` more known
    landmarks far outside it (short walls on a grid 20 m away, never in view): the map has
    ``n`` landmarks while the robot sees only a few of them, as in a real building."""
    h = room_m / 2
    corners = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    walls = [(corners[i], corners[(i + 1) % 4]) for i in range(4)]
    far = []
    for i in range(n_landmarks - 4):
        x0, y0 = 20.0 + 2.0 * (i % 12), 2.0 * (i // 12)
        far.append((np.array([x0, y0]), np.array([x0 + 1.0, y0 + 0.2])))
    segs = np.array([np.hstack(w) for w in walls])
    world = World(name=f"room+{n_landmarks - 4}", period_s=1.0, segments=segs,
                  arcs=np.zeros((0, 5)),
                  motion_noise=MotionNoise(0.005, 0.0005, math.radians(0.01)))
    slam = PolySlam(SlamConfig(max_landmarks=max(SIZES)))
    for a, b in walls + far:
        slam.insert_line(a, b, 1e-4)
    return world, slam


def _drive(world: World, slam: PolySlam, steps: int, seed: int,
           on_step: Callable[[object], None] | None = None
           ) -> list[tuple[float, float, object]]:
    """``steps`` steps of the bench scene; (wall s, process CPU s, report) of each step
    (or ``on_step(report)`` instead of the list)."""
    robot = SimulatedRobot(world, np.array([0.3, 0.0, math.pi / 2]), np.random.default_rng(seed))
    robot.set_velocity(0.05, 0.05 / 0.3)
    counts = robot.encoder_counts()
    out = []
    for _ in range(steps):
        robot.advance(1.0)
        new = robot.encoder_counts()
        d = (new - counts) * slam.config.metres_per_count
        counts = new
        ranges = robot.ranges()
        c0, t0 = time.process_time(), time.perf_counter()
        rep = slam.step(float(d[0]), float(d[1]), ranges)
        t1, c1 = time.perf_counter(), time.process_time()
        if on_step:
            on_step(rep)
        else:
            out.append((t1 - t0, c1 - c0, rep))
    return out


def _filterpy_pair(slam: PolySlam, rows: tuple, reps: int) -> tuple[float, float, float]:
    """Median process CPU seconds of (filterpy predict+update, our predict+update, our
    update alone) for the same work."""
    from filterpy.kalman import ExtendedKalmanFilter

    y, Hp, Hc, slots = rows
    N = slam.ekf.dim
    k = len(y)
    H = np.zeros((k, N))
    H[:, :3] = Hp
    H[np.arange(k), 3 + slots] = Hc
    kf = ExtendedKalmanFilter(dim_x=N, dim_z=k)
    kf.x = slam.ekf.x.copy().reshape(N, 1)
    kf.P = slam.ekf.P.copy()
    F = np.eye(N)
    F[:3, :3] = slam.ekf.F
    kf.F = F
    kf.Q = np.zeros((N, N))
    kf.Q[:3, :3] = slam.ekf.Q
    R = slam._R
    kf.R = np.eye(k) * R
    z = (H @ kf.x).ravel() + y
    P_save, x_save = kf.P.copy(), kf.x.copy()
    ekf = slam.ekf
    P0, x0 = ekf.P.copy(), ekf.x.copy()
    # process CPU time (a preempted repetition does not count; filterpy's dense products
    # may run on several BLAS threads, all counted).  Not interleaved: BLAS worker threads
    # spin for a while after filterpy's products and would be charged to ours.
    clock = time.process_time
    t_fp, t_ours, t_update = [], [], []
    for _ in range(reps):
        kf.P[:], kf.x[:] = P_save, x_save
        t0 = clock()
        kf.predict()
        kf.update(z.reshape(k, 1), lambda x: H, lambda x: H @ x)
        t_fp.append(clock() - t0)
    time.sleep(0.05)  # let those threads go idle
    for _ in range(reps):
        ekf.P[:], ekf.x[:] = P0, x0
        t0 = clock()
        ekf.predict(0.02, 0.025, slam.config.wheelbase_m, (1e-4, 1e-4), (1e-3, 1e-3, 1e-4))
        t1 = clock()
        ekf.update(y, Hp, Hc, slots, R)
        t2 = clock()
        t_ours.append(t2 - t0)
        t_update.append(t2 - t1)
    ekf.P[:], ekf.x[:] = P0, x0
    return float(np.median(t_fp)), float(np.median(t_ours)), float(np.median(t_update))


def _capture_rows(slam: PolySlam, world: World) -> tuple:
    """The (y, H_pose, H_c0, slots) of one real step, for the side-by-side comparison."""
    captured: list[tuple] = []
    original = slam.ekf.update

    def spy(y, Hp, Hc, slots, R, gate_chi2=math.inf, **rest):
        captured.append((y.copy(), Hp.copy(), Hc.copy(), slots.copy()))
        return original(y, Hp, Hc, slots, R, gate_chi2, **rest)

    slam.ekf.update = spy  # instance attribute only, removed below
    try:
        for _ in range(50):
            _drive(world, slam, 1, seed=len(captured) + 99)
            if captured and len(captured[-1][0]) >= 4:
                break
    finally:
        del slam.ekf.update
    return captured[-1]


def run_core_bench(steps: int = 2000, reps: int = 300, memory_steps: int = 10_000,
                   progress: Callable[[str], None] | None = None) -> dict:
    result: dict = {"core": {}, "load_average_1min": [os.getloadavg()[0]]}
    for n in SIZES:
        if progress:
            progress(f"{n} landmarks")
        world, slam = bench_scene(n)
        _drive(world, slam, 50, seed=1)  # warm-up
        timed = _drive(world, slam, steps, seed=2)
        step_s = np.array([t for t, _, _ in timed])
        step_cpu_s = np.array([c for _, c, _ in timed])
        update_s = np.array([rep.update_s for _, _, rep in timed])
        predict_s = np.array([rep.predict_s for _, _, rep in timed])
        extraction_s = np.array([rep.extraction_s for _, _, rep in timed])
        updates = np.array([rep.updates for _, _, rep in timed])
        t_fp, t_ours, t_upd = _filterpy_pair(slam, _capture_rows(slam, world), reps)
        result["core"][str(n)] = {
            "landmarks": slam.landmarks.count,
            "step_ms_median": float(np.median(step_s) * 1e3),
            "step_ms_p99": float(np.percentile(step_s, 99) * 1e3),
            "step_cpu_ms_median": float(np.median(step_cpu_s) * 1e3),
            "step_cpu_ms_p99": float(np.percentile(step_cpu_s, 99) * 1e3),
            "predict_ms_median": float(np.median(predict_s) * 1e3),
            "association_update_ms_median": float(np.median(update_s) * 1e3),
            "update_ms_median": t_upd * 1e3,
            "extraction_ms_median": float(np.median(extraction_s) * 1e3),
            "updates_per_step_mean": float(updates.mean()),
            "filter_math_ms_median": t_ours * 1e3,
            "filterpy_ms_median": t_fp * 1e3,
            "filterpy_ratio": t_fp / t_ours,
        }
    if progress:
        progress(f"memory over {memory_steps} steps")
    world, slam = bench_scene(64)
    _drive(world, slam, 100, seed=3)
    tracemalloc.start()
    samples = []

    def sample(rep: object) -> None:
        if len(samples) == 0 or slam.step_count % 1000 == 0:
            samples.append(tracemalloc.get_traced_memory()[0])

    _drive(world, slam, memory_steps, seed=4, on_step=sample)
    tracemalloc.stop()
    result["tracemalloc_growth_bytes"] = int(samples[-1] - samples[1]) if len(samples) > 2 else 0
    result["tracemalloc_samples_bytes"] = [int(s) for s in samples]
    result["memory_steps"] = memory_steps
    result["growth_64_to_128"] = (result["core"]["128"]["step_cpu_ms_median"]
                                  / result["core"]["64"]["step_cpu_ms_median"])
    result["load_average_1min"].append(os.getloadavg()[0])
    return result


def format_core_bench(result: dict) -> str:
    lines = [f"{'landmarks':>9} {'step CPU':>9} {'CPU p99':>8} {'step med':>9} {'step p99':>9} "
             f"{'predict':>8} {'assoc+upd':>9} {'extract':>8} {'upd/step':>8} {'update':>8} "
             f"{'pred+upd':>9} {'filterpy':>9} {'ratio':>6}",
             f"{'':9} {'[ms]':>9} {'[ms]':>8} {'[ms]':>9} {'[ms]':>9} {'[ms]':>8} {'[ms]':>9} "
             f"{'[ms]':>8} {'':>8} {'[ms]':>8} {'[ms]':>9} {'[ms]':>9}"]
    for n, r in result["core"].items():
        lines.append(f"{n:>9} {r['step_cpu_ms_median']:9.3f} {r['step_cpu_ms_p99']:8.3f} "
                     f"{r['step_ms_median']:9.3f} {r['step_ms_p99']:9.3f} "
                     f"{r['predict_ms_median']:8.3f} {r['association_update_ms_median']:9.3f} "
                     f"{r['extraction_ms_median']:8.3f} {r['updates_per_step_mean']:8.2f} "
                     f"{r['update_ms_median']:8.3f} {r['filter_math_ms_median']:9.3f} "
                     f"{r['filterpy_ms_median']:9.3f} {r['filterpy_ratio']:6.1f}")
    lines.append("step = predict + association (ray intersections, H rows) + EKF update + "
                 "extraction; 'step CPU': process CPU time, the other step columns wall time.  "
                 "'update', 'pred+upd': the EKF math alone (CPU); filterpy: its "
                 "ExtendedKalmanFilter doing the same predict + update (same state, Jacobians, "
                 "rows; dense as its docs write it); "
                 "ratio = filterpy / pred+upd.")
    lines.append(f"load average {result['load_average_1min'][0]:.1f} at the start, "
                 f"{result['load_average_1min'][1]:.1f} at the end (1 min)")
    lines.append(f"step time 64 -> 128 landmarks: x{result['growth_64_to_128']:.2f}")
    lines.append(f"tracemalloc: {result['tracemalloc_growth_bytes']:+d} bytes over "
                 f"{result['memory_steps']} filter steps (after the first 1000)")
    return "\n".join(lines)
