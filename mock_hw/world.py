"""Simulated 2-D world: boundaries, robots' true start poses and control schedules.

A world is a TOML file (format in ``docs/world-format.md``).  Boundaries are straight
segments, polylines and circular arcs; they are stored as two flat arrays so that ray casts
and distance queries are vectorised over all primitives:

* ``segments``: shape (M, 4), rows ``[ax, ay, bx, by]`` in metres;
* ``arcs``: shape (A, 5), rows ``[cx, cy, radius, start_rad, span_rad]``, counter-clockwise
  from ``start_rad`` over ``span_rad`` in (0, 2*pi].

Pure geometry: no noise here (see :mod:`mock_hw.robot` for sensors and motion).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mock_hw.sonar import SonarModel
from slam_core.errors import InputFileError

TWO_PI = 2.0 * math.pi


class WorldError(InputFileError):
    """A world file is malformed.  The message names the file, the key and the problem."""


@dataclass(frozen=True)
class MotionNoise:
    """The *true* motion's errors (the filter models its own, from its configuration).

    The encoders count wheel rotation; the ground moves by rotation x effective wheel
    radius x (1 + slip), which the encoders never see.  The systematic terms are drawn once
    per robot and run (from the run's seed) and then stay fixed, like the geometry of one
    uncalibrated robot.  Defaults and their sources: docs/world-format.md.
    """

    wheel_slip_std: float = 0.005
    """Std of the relative wheel-travel error per world period (0.005 = 0.5 %)."""
    position_std_m: float = 0.001
    """Std of the additive position disturbance per second, per axis."""
    heading_std_rad: float = math.radians(0.01)
    """Std of the additive heading disturbance per second (paper: 0.01 deg per step)."""
    wheel_scale_std: float = 0.005
    """Std of the mean effective wheel radius error (true / nominal - 1), both wheels."""
    wheel_diameter_ratio_std: float = 0.002
    """Std of right/left effective wheel diameter ratio - 1 (UMBmark's E_d - 1)."""
    wheelbase_error_std: float = 0.01
    """Std of effective / nominal wheelbase - 1 (UMBmark's E_b - 1)."""


RANGE_MODELS = ("ray", "sonar")


@dataclass(frozen=True)
class RangeSensorModel:
    """Ultrasound range sensor, min/max range (Khepera III: 0.20-4.0 m).

    ``model = "ray"``: the paper's idealisation, one ray along the axis plus Gaussian
    noise (exactly the filter's measurement model); ``"sonar"``: :mod:`mock_hw.sonar`."""

    noise_std_m: float = 0.02
    min_range_m: float = 0.20
    max_range_m: float = 4.0
    model: str = "sonar"
    sonar: SonarModel = field(default_factory=SonarModel)


@dataclass(frozen=True)
class RobotSpec:
    """One robot of the world: its true start pose and its control schedule."""

    robot_id: str
    start_pose: np.ndarray
    """True start pose ``[x1_m, x2_m, theta_rad]`` in the world frame."""
    schedule: np.ndarray
    """Shape (steps, 2): commanded ``[v_mps, omega_radps]`` per step."""
    path: np.ndarray | None = None
    """Optional (W, 2) waypoints ``[x1_m, x2_m]`` (world frame, a closed loop): the robot
    steers onto this path from its *true* pose (a perfect corridor follower) at the
    schedule's speed, and the schedule's turn rates are ignored.  Long runs need it: open
    loop, wheel slip walks a robot through the walls of a 70 m corridor."""

    def command(self, k: int, true_pose: np.ndarray, lookahead_m: float = 0.4,
                max_omega_radps: float = math.radians(30.0)) -> tuple[float, float]:
        """``(v_mps, omega_radps)`` of step ``k``: the schedule's row, or pure pursuit of
        :attr:`path` (a look-ahead point ``lookahead_m`` along it from the nearest point)."""
        v, omega = (float(c) for c in self.schedule[k])
        if self.path is None:
            return v, omega
        pts = self.path
        a, b = pts, np.roll(pts, -1, axis=0)
        d = b - a
        length = np.hypot(d[:, 0], d[:, 1])
        t = np.clip(np.einsum("ij,ij->i", true_pose[:2] - a, d) / np.maximum(length, 1e-12)**2,
                    0.0, 1.0)
        near = a + t[:, None] * d
        i = int(np.argmin(np.hypot(*(near - true_pose[:2]).T)))
        s = t[i] * length[i] + lookahead_m
        while s > length[i]:  # walk the look-ahead distance along the loop
            s -= length[i]
            i = (i + 1) % len(pts)
        target = a[i] + (s / max(length[i], 1e-12)) * d[i]
        alpha = math.atan2(target[1] - true_pose[1], target[0] - true_pose[0]) - true_pose[2]
        alpha = (alpha + math.pi) % (2.0 * math.pi) - math.pi
        omega = 2.0 * v * math.sin(alpha) / lookahead_m
        return v, max(-max_omega_radps, min(max_omega_radps, omega))


@dataclass(frozen=True)
class World:
    name: str
    period_s: float
    segments: np.ndarray
    arcs: np.ndarray
    robots: tuple[RobotSpec, ...] = ()
    range_sensor: RangeSensorModel = field(default_factory=RangeSensorModel)
    motion_noise: MotionNoise = field(default_factory=MotionNoise)
    detection_range_m: float = 1.5
    source: str = "<memory>"

    @property
    def steps(self) -> int:
        return max((len(r.schedule) for r in self.robots), default=0)

    def robot(self, robot_id: str) -> RobotSpec:
        for spec in self.robots:
            if spec.robot_id == robot_id:
                return spec
        known = ", ".join(r.robot_id for r in self.robots) or "none"
        raise WorldError(f"{self.source}: robots: no robot {robot_id!r} (known: {known})")

    # ------------------------------------------------------------------ ray casting
    def ray_hits(self, origin: np.ndarray, angle_rad: float) -> np.ndarray:
        """All distances ``t > 0`` at which the ray from ``origin`` meets a boundary, sorted."""
        ox, oy = float(origin[0]), float(origin[1])
        dx, dy = math.cos(angle_rad), math.sin(angle_rad)
        hits = []
        seg = self.segments
        if len(seg):
            ex, ey = seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]
            px, py = seg[:, 0] - ox, seg[:, 1] - oy
            denom = dx * ey - dy * ex
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (px * ey - py * ex) / denom
                s = (px * dy - py * dx) / denom
            ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
            hits.append(t[ok])
        arcs = self.arcs
        if len(arcs):
            cx, cy, r = arcs[:, 0] - ox, arcs[:, 1] - oy, arcs[:, 2]
            b = dx * cx + dy * cy
            disc = b * b - (cx * cx + cy * cy - r * r)
            ok = disc >= 0.0
            root = np.sqrt(np.where(ok, disc, 0.0))
            for t in (b - root, b + root):
                hx, hy = t * dx - cx, t * dy - cy
                rel = (np.arctan2(hy, hx) - arcs[:, 3]) % TWO_PI
                on_arc = ok & (t > 1e-9) & (rel <= arcs[:, 4] + 1e-12)
                hits.append(t[on_arc])
        if not hits:
            return np.empty(0)
        return np.sort(np.concatenate(hits))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hit of many rays at once: origins and unit directions (R, 2) ->
        distances (R,) (``inf`` = no hit) and unit surface normals (R, 2) at the hits,
        facing the ray (``normal . direction <= 0``; zeros where there is no hit)."""
        o = np.asarray(origins, float).reshape(-1, 2)
        d = np.asarray(directions, float).reshape(-1, 2)
        best = np.full(len(o), np.inf)
        normal = np.zeros((len(o), 2))
        ox, oy, dx, dy = o[:, :1], o[:, 1:], d[:, :1], d[:, 1:]
        seg = self.segments
        if len(seg):
            ex, ey = (seg[:, 2] - seg[:, 0])[None], (seg[:, 3] - seg[:, 1])[None]
            px, py = seg[None, :, 0] - ox, seg[None, :, 1] - oy
            denom = dx * ey - dy * ex
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (px * ey - py * ex) / denom
                s = (px * dy - py * dx) / denom
            ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (s >= 0.0) & (s <= 1.0)
            j, hit, best = _nearer(np.where(ok, t, np.inf), best)
            n = np.stack([-ey[0, j], ex[0, j]], 1)
            n /= np.hypot(n[:, 0], n[:, 1])[:, None]
            normal = np.where(hit[:, None], n, normal)
        arcs = self.arcs
        if len(arcs):
            cx, cy, r = arcs[None, :, 0] - ox, arcs[None, :, 1] - oy, arcs[None, :, 2]
            b = dx * cx + dy * cy
            disc = b * b - (cx * cx + cy * cy - r * r)
            ok = disc >= 0.0
            root = np.sqrt(np.where(ok, disc, 0.0))
            for t in (b - root, b + root):
                hx, hy = t * dx - cx, t * dy - cy
                rel = (np.arctan2(hy, hx) - arcs[None, :, 3]) % TWO_PI
                on_arc = ok & (t > 1e-9) & (rel <= arcs[None, :, 4] + 1e-12)
                j, hit, best = _nearer(np.where(on_arc, t, np.inf), best)
                rows = np.arange(len(o))
                n = np.stack([hx[rows, j], hy[rows, j]], 1) / arcs[j, 2:3]
                normal = np.where(hit[:, None], n, normal)
        flip = np.sum(normal * d, axis=1) > 0.0
        normal[flip] *= -1.0
        return best, normal

    def right_angle_corners(self, tolerance_rad: float) -> np.ndarray:
        """Vertices where two segments meet at 90 deg +- ``tolerance_rad`` (the retro-
        reflectors of a sonar): rows ``[vx, vy, u1x, u1y, u2x, u2y]``, u1 and u2 the unit
        directions of the two walls away from the vertex."""
        seg = self.segments
        ends = [(seg[i, 2 * e: 2 * e + 2], seg[i, 2 - 2 * e: 4 - 2 * e])
                for i in range(len(seg)) for e in (0, 1)]
        out = []
        for a in range(len(ends)):
            for b in range(a + 1, len(ends)):
                (va, fa), (vb, fb) = ends[a], ends[b]
                if a // 2 == b // 2 or np.hypot(*(va - vb)) > 1e-9:
                    continue
                u1 = (fa - va) / np.hypot(*(fa - va))
                u2 = (fb - vb) / np.hypot(*(fb - vb))
                wedge = math.acos(float(np.clip(u1 @ u2, -1.0, 1.0)))
                if abs(wedge - 0.5 * math.pi) <= tolerance_rad:
                    out.append([*va, *u1, *u2])
        return np.array(out, float).reshape(-1, 6)

    def first_hit(self, origin: np.ndarray, angle_rad: float) -> float:
        """Distance to the first boundary along the ray, ``inf`` when there is none."""
        hits = self.ray_hits(origin, angle_rad)
        return float(hits[0]) if len(hits) else math.inf

    def line_of_sight(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when no boundary crosses the open segment from ``a`` to ``b``."""
        delta = np.asarray(b, float)[:2] - np.asarray(a, float)[:2]
        dist = float(np.hypot(*delta))
        if dist == 0.0:
            return True
        return self.first_hit(a, math.atan2(delta[1], delta[0])) >= dist

    # ------------------------------------------------------------------ distances
    def distance_to_boundary(self, points: np.ndarray) -> np.ndarray:
        """Distance from each point (N, 2) to the nearest boundary, shape (N,)."""
        pts = np.asarray(points, float).reshape(-1, 2)
        best = np.full(len(pts), np.inf)
        seg = self.segments
        if len(seg):
            a, e = seg[None, :, :2], (seg[:, 2:] - seg[:, :2])[None]
            rel = pts[:, None, :] - a
            len2 = np.maximum(np.sum(e * e, axis=2), 1e-18)
            s = np.clip(np.sum(rel * e, axis=2) / len2, 0.0, 1.0)
            d = np.hypot(*(rel - s[..., None] * e).transpose(2, 0, 1))
            best = np.minimum(best, d.min(axis=1))
        arcs = self.arcs
        if len(arcs):
            rel = pts[:, None, :] - arcs[None, :, :2]
            rad = np.hypot(rel[..., 0], rel[..., 1])
            ang = (np.arctan2(rel[..., 1], rel[..., 0]) - arcs[None, :, 3]) % TWO_PI
            inside = ang <= arcs[None, :, 4]
            d_arc = np.abs(rad - arcs[None, :, 2])
            ends = []
            for theta in (arcs[:, 3], arcs[:, 3] + arcs[:, 4]):
                end = arcs[:, :2] + arcs[:, 2:3] * np.stack([np.cos(theta), np.sin(theta)], 1)
                ends.append(np.hypot(*(pts[:, None, :] - end[None]).transpose(2, 0, 1)))
            d = np.where(inside, d_arc, np.minimum(ends[0], ends[1]))
            best = np.minimum(best, d.min(axis=1))
        return best

    def boundary_points(self, spacing_m: float = 0.01) -> np.ndarray:
        """Points every ~``spacing_m`` along all boundaries, shape (N, 2)."""
        out = []
        for line in self.sample_boundary(spacing_m):
            for a, b in zip(line[:-1], line[1:], strict=True):
                n = max(1, int(math.ceil(float(np.hypot(*(b - a))) / spacing_m)))
                out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
            out.append(line[-1:])
        return np.vstack(out) if out else np.empty((0, 2))

    def sample_boundary(self, spacing_m: float = 0.01) -> list[np.ndarray]:
        """Polylines (each (K, 2)) tracing every boundary primitive, for plots."""
        lines = [seg.reshape(2, 2) for seg in self.segments]
        for cx, cy, r, start, span in self.arcs:
            n = max(2, int(math.ceil(r * span / spacing_m)) + 1)
            theta = start + np.linspace(0.0, span, n)
            lines.append(np.stack([cx + r * np.cos(theta), cy + r * np.sin(theta)], 1))
        return lines


# ---------------------------------------------------------------------- loading
def default_world_path() -> Path:
    """The packaged paper arena."""
    return Path(str(resources.files("mock_hw") / "worlds" / "paper.toml"))


def resolve_world(name_or_path: str | Path | None) -> Path:
    """``None`` or a packaged world name (``paper``) or a file path."""
    if name_or_path is None:
        return default_world_path()
    text = str(name_or_path)
    packaged = Path(str(resources.files("mock_hw") / "worlds" / f"{text}.toml"))
    if not text.endswith(".toml") and packaged.is_file():
        return packaged
    return Path(text)


def load_world(name_or_path: str | Path | None = None) -> World:
    """Load a world TOML file (or a packaged world by name); raises :class:`WorldError`."""
    path = resolve_world(name_or_path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        hint = ""
        if isinstance(err, FileNotFoundError) and not path.suffix:  # a mistyped name?
            hint = f" (packaged worlds: {', '.join(packaged_worlds())})"
        raise WorldError(f"{path}: cannot read world file: {err.strerror or err}{hint}") from err
    except UnicodeDecodeError:
        raise WorldError(f"{path}: not a TOML text file (not UTF-8)") from None
    return parse_world(text, source=str(path))


def packaged_worlds() -> list[str]:
    """Names of the worlds shipped in mock_hw/worlds (``--world NAME``)."""
    return sorted(p.name.removesuffix(".toml") for p in resources.files("mock_hw")
                  .joinpath("worlds").iterdir() if p.name.endswith(".toml"))


def parse_world(text: str, source: str = "<string>") -> World:
    return _World(_read_doc(text, source, depth=0), source).build()


_MERGED_TABLES = ("range_sensor", "motion_noise")
_MAX_EXTENDS_DEPTH = 4


def _read_doc(text: str, source: str, depth: int) -> dict[str, Any]:
    """The TOML document, with ``extends = "<world>"`` resolved: the base world's keys,
    then this file's (``range_sensor`` and ``motion_noise`` merged key by key)."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise WorldError(f"{source}: not valid TOML: {err}") from err
    base_name = doc.pop("extends", None)
    if base_name is None:
        return doc
    if not isinstance(base_name, str) or not base_name:
        raise WorldError(f"{source}: extends: expected a world name or path")
    if depth >= _MAX_EXTENDS_DEPTH:
        raise WorldError(f"{source}: extends: more than {_MAX_EXTENDS_DEPTH} levels (a cycle?)")
    base_path = resolve_world(base_name)
    if not base_path.is_absolute() and not base_path.is_file() and source != "<string>":
        base_path = Path(source).parent / base_path
    try:
        base_text = base_path.read_text(encoding="utf-8")
    except OSError as err:
        raise WorldError(f"{source}: extends: cannot read {base_path}: "
                         f"{err.strerror or err}") from err
    merged = _read_doc(base_text, str(base_path), depth + 1)
    for key, value in doc.items():
        if key in _MERGED_TABLES and isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


class _World:
    """Validating reader: every problem becomes one WorldError naming file and key."""

    def __init__(self, doc: dict[str, Any], source: str) -> None:
        self.doc, self.source = doc, source

    def fail(self, key: str, problem: str) -> WorldError:
        return WorldError(f"{self.source}: {key}: {problem}")

    def number(self, table: dict, key: str, where: str, default: float | None = None,
               positive: bool = False, nonneg: bool = False) -> float:
        if key not in table:
            if default is None:
                raise self.fail(f"{where}{key}", "missing")
            return default
        val = table[key]
        if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
            raise self.fail(f"{where}{key}", f"expected a finite number, got {val!r}")
        if positive and val <= 0:
            raise self.fail(f"{where}{key}", f"must be > 0, got {val}")
        if nonneg and val < 0:
            raise self.fail(f"{where}{key}", f"must be >= 0, got {val}")
        return float(val)

    def point(self, val: Any, key: str, size: int = 2) -> list[float]:
        if (not isinstance(val, list) or len(val) != size
                or not all(isinstance(v, int | float) and not isinstance(v, bool)
                           and math.isfinite(v) for v in val)):
            raise self.fail(key, f"expected a list of {size} finite numbers, got {val!r}")
        return [float(v) for v in val]

    def check_keys(self, table: dict, allowed: set[str], where: str) -> None:
        extra = sorted(set(table) - allowed)
        if extra:
            raise self.fail(f"{where}{extra[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})")

    def build(self) -> World:
        doc = self.doc
        self.check_keys(doc, {"name", "period_s", "boundaries", "robots", "range_sensor",
                              "motion_noise", "detection_range_m"}, "")
        name = doc.get("name", Path(self.source).stem)
        if not isinstance(name, str):
            raise self.fail("name", "expected a string")
        period = self.number(doc, "period_s", "", default=1.0, positive=True)
        segments, arcs = self.boundaries(doc.get("boundaries"))
        rs = doc.get("range_sensor", {})
        if not isinstance(rs, dict):
            raise self.fail("range_sensor", "expected a table")
        sonar_keys = set(SonarModel.__dataclass_fields__)
        self.check_keys(rs, {"noise_std_m", "min_range_m", "max_range_m", "model", *sonar_keys},
                        "range_sensor.")
        d = RangeSensorModel()
        model = rs.get("model", d.model)
        if model not in RANGE_MODELS:
            raise self.fail("range_sensor.model", f"expected 'ray' or 'sonar', got {model!r}")
        sensor = RangeSensorModel(
            noise_std_m=self.number(rs, "noise_std_m", "range_sensor.", d.noise_std_m, nonneg=True),
            min_range_m=self.number(rs, "min_range_m", "range_sensor.", d.min_range_m, nonneg=True),
            max_range_m=self.number(rs, "max_range_m", "range_sensor.", d.max_range_m, positive=True),
            model=model, sonar=self.sonar_model(rs),
        )
        if sensor.max_range_m <= sensor.min_range_m:
            raise self.fail("range_sensor.max_range_m", "must exceed min_range_m")
        mn = doc.get("motion_noise", {})
        if not isinstance(mn, dict):
            raise self.fail("motion_noise", "expected a table")
        plain = ("wheel_slip_std", "position_std_m", "wheel_scale_std",
                 "wheel_diameter_ratio_std", "wheelbase_error_std")
        self.check_keys(mn, {*plain, "heading_std_deg"}, "motion_noise.")
        m = MotionNoise()
        motion = MotionNoise(
            **{key: self.number(mn, key, "motion_noise.", getattr(m, key), nonneg=True)
               for key in plain},
            heading_std_rad=math.radians(self.number(
                mn, "heading_std_deg", "motion_noise.", math.degrees(m.heading_std_rad),
                nonneg=True)),
        )
        for key in ("wheel_scale_std", "wheel_diameter_ratio_std", "wheelbase_error_std"):
            if getattr(motion, key) >= 0.2:
                raise self.fail(f"motion_noise.{key}", "must be < 0.2 (a relative error)")
        robots = self.robots(doc.get("robots", []))
        return World(name=name, period_s=period, segments=segments, arcs=arcs, robots=robots,
                     range_sensor=sensor, motion_noise=motion,
                     detection_range_m=self.number(doc, "detection_range_m", "", 1.5,
                                                   positive=True),
                     source=self.source)

    def sonar_model(self, rs: dict) -> SonarModel:
        d, where = SonarModel(), "range_sensor."
        multipath = rs.get("multipath", d.multipath)
        if not isinstance(multipath, bool):
            raise self.fail(where + "multipath", "expected true or false")
        kw: dict[str, Any] = {"multipath": multipath}
        for key in ("beam_half_angle_deg", "specular_limit_deg", "rays_per_deg"):
            kw[key] = self.number(rs, key, where, getattr(d, key), positive=True)
        for key in ("corner_tolerance_deg", "echo_separation_m", "quantum_m"):
            kw[key] = self.number(rs, key, where, getattr(d, key), nonneg=True)
        for key in ("multipath_loss", "dropout_prob", "outlier_prob", "crosstalk_prob"):
            kw[key] = self.number(rs, key, where, getattr(d, key), nonneg=True)
            if kw[key] > 1.0:
                raise self.fail(where + key, f"must be in [0, 1], got {kw[key]}")
        if kw["beam_half_angle_deg"] > 60.0:
            raise self.fail(where + "beam_half_angle_deg", "must be <= 60")
        if kw["corner_tolerance_deg"] >= 45.0:
            raise self.fail(where + "corner_tolerance_deg", "must be < 45")
        return SonarModel(**kw)

    def boundaries(self, items: Any) -> tuple[np.ndarray, np.ndarray]:
        if not isinstance(items, list) or not items:
            raise self.fail("boundaries", "expected a non-empty array of tables [[boundaries]]")
        segments: list[list[float]] = []
        arcs: list[list[float]] = []
        for i, item in enumerate(items):
            where = f"boundaries[{i}]."
            if not isinstance(item, dict):
                raise self.fail(f"boundaries[{i}]", "expected a table")
            kind = item.get("type")
            if kind == "segment":
                self.check_keys(item, {"type", "start", "end"}, where)
                a = self.point(item.get("start"), where + "start")
                b = self.point(item.get("end"), where + "end")
                if a == b:
                    raise self.fail(where + "end", "segment has zero length")
                segments.append(a + b)
            elif kind == "polyline":
                self.check_keys(item, {"type", "points", "closed"}, where)
                pts = item.get("points")
                if not isinstance(pts, list) or len(pts) < 2:
                    raise self.fail(where + "points", "expected at least 2 points")
                pts = [self.point(p, f"{where}points[{j}]") for j, p in enumerate(pts)]
                closed = item.get("closed", False)
                if not isinstance(closed, bool):
                    raise self.fail(where + "closed", "expected true or false")
                if closed:
                    pts.append(pts[0])
                for a, b in zip(pts[:-1], pts[1:], strict=True):
                    if a != b:
                        segments.append(a + b)
            elif kind in ("arc", "circle"):
                keys = {"type", "center", "radius_m"} | ({"start_deg", "end_deg"}
                                                          if kind == "arc" else set())
                self.check_keys(item, keys, where)
                c = self.point(item.get("center"), where + "center")
                r = self.number(item, "radius_m", where, positive=True)
                if kind == "circle":
                    start, span = 0.0, TWO_PI
                else:
                    s_deg = self.number(item, "start_deg", where)
                    e_deg = self.number(item, "end_deg", where)
                    if e_deg <= s_deg or e_deg - s_deg > 360.0:
                        raise self.fail(where + "end_deg",
                                        "must be greater than start_deg, by at most 360")
                    start, span = math.radians(s_deg), math.radians(e_deg - s_deg)
                arcs.append([c[0], c[1], r, start, span])
            else:
                raise self.fail(where + "type",
                                f"expected 'segment', 'polyline', 'arc' or 'circle', got {kind!r}")
        return (np.array(segments, float).reshape(-1, 4), np.array(arcs, float).reshape(-1, 5))

    def robots(self, items: Any) -> tuple[RobotSpec, ...]:
        if not isinstance(items, list):
            raise self.fail("robots", "expected an array of tables [[robots]]")
        out: list[RobotSpec] = []
        for i, item in enumerate(items):
            where = f"robots[{i}]."
            if not isinstance(item, dict):
                raise self.fail(f"robots[{i}]", "expected a table")
            self.check_keys(item, {"id", "start_pose", "schedule", "path"}, where)
            rid = item.get("id")
            if not isinstance(rid, str) or not rid:
                raise self.fail(where + "id", "expected a non-empty string")
            if any(r.robot_id == rid for r in out):
                raise self.fail(where + "id", f"duplicate robot id {rid!r}")
            x, y, th = self.point(item.get("start_pose"), where + "start_pose", 3)
            sched = item.get("schedule")
            if not isinstance(sched, list) or not sched:
                raise self.fail(where + "schedule", "expected a non-empty array of "
                                "[v_mps, omega_degps, steps] rows")
            rows: list[tuple[float, float]] = []
            for j, row in enumerate(sched):
                key = f"{where}schedule[{j}]"
                v, w, n = self.point(row, key, 3)
                if n != int(n) or n < 1:
                    raise self.fail(key, f"step count must be a positive integer, got {n}")
                rows.extend([(v, math.radians(w))] * int(n))
            path = None
            if "path" in item:
                raw = item["path"]
                if not isinstance(raw, list) or len(raw) < 2:
                    raise self.fail(where + "path", "expected an array of >= 2 [x1_m, x2_m]")
                path = np.array([self.point(q, f"{where}path[{j}]") for j, q in enumerate(raw)])
            out.append(RobotSpec(robot_id=rid, start_pose=np.array([x, y, math.radians(th)]),
                                 schedule=np.array(rows, float), path=path))
        return tuple(out)


def _nearer(t: np.ndarray, best: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per ray (row of ``t``, hit distances to each boundary, ``inf`` = none): the nearest
    boundary's index, whether it is nearer than ``best``, and the updated ``best``."""
    j = np.argmin(t, axis=1)
    tj = t[np.arange(len(t)), j]
    hit = tj < best
    return j, hit, np.where(hit, tj, best)
