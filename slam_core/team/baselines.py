"""What the alternatives to polynomials would cost on the wire, for a side-by-side comparison.

The paper's claim is that polynomial landmarks are cheap to exchange.  This module sizes
three ways for a robot to hand its map to a teammate at a rendezvous, all framed like
:mod:`slam_core.team.wire` so that only the content differs:

* **polynomials** — a ``MapDelta`` exactly as :func:`slam_core.team.wire.encode` writes it
  (:func:`polynomial_delta_bytes`);
* **raw range points** — every boundary point the sender measured, as float32 ``(x1, x2)``
  pairs in its start frame (:func:`raw_points_bytes`);
* **an occupancy grid** — the ternary grid of the area the sender observed, zlib-compressed
  (:func:`occupancy_grid`, :func:`occupancy_grid_bytes`).

Framing
-------
Every frame is wire.py's ``magic (2) | version u8 | type u8 | payload length u16 | payload |
CRC32 u32``: :data:`~slam_core.team.wire.FRAME_OVERHEAD` = 10 bytes around a payload of at
most 65 535 bytes.  Every payload starts like a ``MapDelta``'s: the sender id (u8 length +
UTF-8 bytes; ``sender_id_bytes`` long, 2 for ``"r1"``), u32 seq, u32 rendezvous id.  What
follows (all little-endian):

* raw points: ``u16 count | count × (f32 x1, f32 x2)``; at most 8 190 points per frame,
  more points take more frames, each with its own header;
* grid: ``u16 rows | u16 cols | f32 origin x1 | f32 origin x2 | f32 cell_m | u32 offset |
  u32 total | chunk``, where the zlib stream (``total`` bytes) is cut into chunks that fill
  frames, ``offset`` locating each chunk in it;
* polynomials: ``u16 n_entries | u16 n_removed | n_entries × 39-byte entries`` (wire.py),
  at most :data:`~slam_core.team.wire.MAX_ENTRIES` per frame.

The grid
--------
:func:`occupancy_grid` is a ternary (no log-odds) grid: :data:`UNKNOWN` where no ray
passed, :data:`FREE` where one did, :data:`OCCUPIED` where a ray ended on a return.
Occupied wins over free, free over unknown, whatever the order of the rays, so a wall
cell grazed by a later ray stays occupied.  Rays are traced by sampled ray marching: each
ray is sampled every ``cell_m / 4`` from the sensor and the cell of every sample is marked
free; a ray with a return is sampled up to (not including) its end point, whose cell is
then marked occupied; a ray without one is free up to ``max_range_m``, end included.  A
ray may thus miss a cell it crosses along a chord shorter than ``cell_m / 4`` (a corner
clip); that changes a baseline's byte count negligibly.  The grid covers exactly the
bounding box of the cells the rays touched, aligned to multiples of ``cell_m`` in the
sender's frame.

Pure computation: no I/O.
"""

from __future__ import annotations

import math
import zlib

import numpy as np

from slam_core.team.wire import ENTRY_SIZE, FRAME_OVERHEAD, MAX_ENTRIES

#: Grid cell values.
UNKNOWN = -1
FREE = 0
OCCUPIED = 1

#: Robot ids in the worlds are like ``"r1"``.
DEFAULT_SENDER_ID_BYTES = 2

#: Largest payload of one frame (the u16 length field), bytes.
_MAX_PAYLOAD = 0xFFFF
#: Bytes of an encoded float32 point ``(x1, x2)``.
_POINT_BYTES = 8
#: ``u16 count`` after the common prefix of a raw-points payload.
_POINTS_FIXED = 2
#: ``u16 n_entries | u16 n_removed`` after the common prefix of a MapDelta payload.
_DELTA_COUNTS = 4
#: ``u16 rows | u16 cols | 3 f32 | u32 offset | u32 total`` after the prefix of a grid chunk.
_GRID_FIXED = 2 + 2 + 3 * 4 + 4 + 4
#: Ray-marching samples per cell length.
_MARCH_PER_CELL = 4
#: Ray samples handled per vectorised batch (bounds the temporaries to a few tens of MB).
_BATCH_SAMPLES = 1 << 20


def _prefix_bytes(sender_id_bytes: int) -> int:
    """Sender id (u8 length + bytes), u32 seq, u32 rendezvous id."""
    if not 1 <= sender_id_bytes <= 16:
        raise ValueError(f"sender_id_bytes must be in 1..16 (wire.py), got {sender_id_bytes!r}")
    return 1 + sender_id_bytes + 4 + 4


def _framed_bytes(n_items: int, item_bytes: int, fixed_bytes: int,
                  max_items_per_frame: int) -> int:
    """Bytes of ``n_items`` items split over as few frames as possible (at least one).

    Each frame carries ``FRAME_OVERHEAD + fixed_bytes`` plus its items.
    """
    frames = max(1, math.ceil(n_items / max_items_per_frame))
    return frames * (FRAME_OVERHEAD + fixed_bytes) + n_items * item_bytes


def _count(value: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return int(value)


def raw_points_bytes(n_points: int, *, sender_id_bytes: int = DEFAULT_SENDER_ID_BYTES) -> int:
    """Bytes on the wire to send ``n_points`` range points as float32 ``(x1, x2)`` pairs.

    Layout in the module docstring: per frame 10 + ``sender_id_bytes`` + 11 bytes of
    header, then 8 bytes a point, at most 8 190 points a frame; zero points is one empty
    frame.  Linear in ``n_points`` within one frame: ``23 + 8 n`` for a 2-byte id.
    """
    n = _count(n_points, "n_points")
    fixed = _prefix_bytes(sender_id_bytes) + _POINTS_FIXED
    per_frame = (_MAX_PAYLOAD - fixed) // _POINT_BYTES
    return _framed_bytes(n, _POINT_BYTES, fixed, per_frame)


def polynomial_delta_bytes(n_entries: int, *,
                           sender_id_bytes: int = DEFAULT_SENDER_ID_BYTES) -> int:
    """Bytes on the wire of ``MapDelta`` frames carrying ``n_entries`` polynomials.

    Equals ``len(wire.encode(delta))`` for a delta with no removals (checked by the tests):
    ``10 + (1 + sender_id_bytes) + 12 + 39 n`` per frame of at most
    :data:`~slam_core.team.wire.MAX_ENTRIES` entries.
    """
    n = _count(n_entries, "n_entries")
    fixed = _prefix_bytes(sender_id_bytes) + _DELTA_COUNTS
    return _framed_bytes(n, ENTRY_SIZE, fixed, MAX_ENTRIES)


def occupancy_grid_bytes(grid: np.ndarray, *,
                         sender_id_bytes: int = DEFAULT_SENDER_ID_BYTES) -> int:
    """Bytes on the wire of an occupancy grid: zlib level 9 of its cells, plus the headers.

    Parameters
    ----------
    grid : np.ndarray, shape (rows, cols), int8
        As returned by :func:`occupancy_grid` (rows and cols at most 65 535).
    sender_id_bytes : int
        Length of the sender id, bytes.

    Returns
    -------
    int
        ``len(zlib.compress(grid.tobytes(), 9))`` plus 10 + ``sender_id_bytes`` + 33
        header bytes for every frame the compressed stream needs (module docstring).
    """
    cells = np.asarray(grid)
    if cells.ndim != 2 or cells.dtype != np.int8:
        raise ValueError(f"grid must be a 2-D int8 array, got {cells.ndim}-D {cells.dtype}")
    if max(cells.shape) > 0xFFFF:
        raise ValueError(f"grid shape {cells.shape} exceeds the u16 header fields")
    compressed = len(zlib.compress(np.ascontiguousarray(cells).tobytes(), 9))
    fixed = _prefix_bytes(sender_id_bytes) + _GRID_FIXED
    return _framed_bytes(compressed, 1, fixed, _MAX_PAYLOAD - fixed)


def _as_rows(value: np.ndarray, name: str, width: int) -> np.ndarray:
    """``value`` as a finite float array (N, width), else ValueError."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite")
    return arr


def occupancy_grid(poses: np.ndarray, ranges: np.ndarray, sensor_poses: np.ndarray,
                   cell_m: float = 0.05, max_range_m: float = 4.0,
                   kind: str = "ternary") -> tuple[np.ndarray, np.ndarray]:
    """Occupancy grid of what a robot's range sensors saw (module docstring).

    ``kind="ternary"``: cells unknown / free / occupied (the cheapest grid to send).
    ``kind="probability"``: what a mapping robot actually keeps and a ROS
    ``nav_msgs/OccupancyGrid`` carries: log-odds accumulated per cell from every ray sample
    (+0.85 per hit, -0.4 per pass; inverse sensor model of a sonar, a common textbook
    choice) and sent as int8 occupancy 0..100, -1 unknown.

    Parameters
    ----------
    poses : array_like, shape (K, 3)
        Robot poses ``[x1, x2, θ]`` (m, m, rad) at the K scans, in the sender's frame.
    ranges : array_like, shape (K, S)
        Range of sensor s at scan k, metres, measured from the sensor; ``nan`` for no
        return.  A range above ``max_range_m`` counts as no return.
    sensor_poses : array_like, shape (S, 3)
        Sensor mounting poses ``[x, y, heading]`` in the body frame (m, m, rad), e.g.
        :data:`slam_core.khepera3.ULTRASOUND_POSES`.
    cell_m : float
        Cell side, metres (> 0).
    max_range_m : float
        How far a ray without a return is traced as free, metres (> 0).

    Returns
    -------
    grid : np.ndarray, shape (rows, cols), int8
        :data:`UNKNOWN` / :data:`FREE` / :data:`OCCUPIED`.  Cell ``[i, j]`` covers
        ``x1 ∈ [origin[0] + j cell_m, origin[0] + (j + 1) cell_m)`` and
        ``x2 ∈ [origin[1] + i cell_m, origin[1] + (i + 1) cell_m)``: rows along x2.
    origin : np.ndarray, shape (2,)
        ``[x1, x2]`` of the grid's lower-left corner, metres, a multiple of ``cell_m``.
    """
    pose = _as_rows(poses, "poses", 3)
    mount = _as_rows(sensor_poses, "sensor_poses", 3)
    z = np.asarray(ranges, dtype=float)
    if z.shape != (len(pose), len(mount)):
        raise ValueError(f"ranges must have shape {(len(pose), len(mount))}, got {z.shape}")
    if np.any(np.isinf(z)) or np.any(z <= 0.0):
        raise ValueError("ranges must be positive and finite, or nan for no return")
    for name, value in (("cell_m", cell_m), ("max_range_m", max_range_m)):
        if not (math.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be positive and finite, got {value!r}")
    if z.size == 0:
        raise ValueError("no rays: poses and sensor_poses must both be non-empty")
    if kind not in ("ternary", "probability"):
        raise ValueError(f"kind must be 'ternary' or 'probability', got {kind!r}")

    # sensor origin o = t + R(θ) s and ray heading φ = θ + β, shapes (K, S, 2) and (K, S)
    c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
    origin_x1 = pose[:, 0:1] + c * mount[:, 0] - s * mount[:, 1]
    origin_x2 = pose[:, 1:2] + s * mount[:, 0] + c * mount[:, 1]
    phi = pose[:, 2:3] + mount[:, 2]
    ox, oy = origin_x1.ravel(), origin_x2.ravel()
    dx, dy = np.cos(phi).ravel(), np.sin(phi).ravel()
    zr = z.ravel()
    hit = zr <= max_range_m  # False for nan
    length = np.where(hit, zr, max_range_m)

    # cell indices on the global lattice: i = floor(x / cell_m)
    def cell(x: np.ndarray) -> np.ndarray:
        return np.floor(x / cell_m).astype(np.int64)

    # every sample lies on the segment o → o + L d, so its endpoints bound the grid
    end_x, end_y = ox + length * dx, oy + length * dy
    cols = np.concatenate([cell(ox), cell(end_x)])
    rows = np.concatenate([cell(oy), cell(end_y)])
    j0, j1 = int(cols.min()), int(cols.max())
    i0, i1 = int(rows.min()), int(rows.max())
    grid = np.full((i1 - i0 + 1, j1 - j0 + 1), UNKNOWN, dtype=np.int8)
    passes = np.zeros(grid.shape, np.int64)

    # free: samples t_k = k · step for t_k < L (hit) or t_k ≤ L (no return, end included)
    step = cell_m / _MARCH_PER_CELL
    n_free = np.where(hit, np.ceil(length / step), np.floor(length / step) + 1).astype(np.int64)
    n_free = np.maximum(n_free, 1)
    free_end = ~hit  # no-return rays also get their exact end point
    n_rays = len(zr)
    first = 0
    while first < n_rays:
        # a batch of whole rays of about _BATCH_SAMPLES samples
        cum = np.cumsum(n_free[first:])
        last = first + max(1, int(np.searchsorted(cum, _BATCH_SAMPLES, side="right")))
        counts = n_free[first:last]
        ray = np.repeat(np.arange(first, last), counts)
        k = np.arange(len(ray)) - np.repeat(np.cumsum(counts) - counts, counts)
        # k · step ≤ L in exact arithmetic; clip the rounding so no sample passes the end
        t = np.minimum(k * step, length[ray])
        extra = np.flatnonzero(free_end[first:last]) + first
        ray = np.concatenate([ray, extra])
        t = np.concatenate([t, length[extra]])
        rr, cc = cell(oy[ray] + t * dy[ray]) - i0, cell(ox[ray] + t * dx[ray]) - j0
        grid[rr, cc] = FREE
        # a pass counts against a cell only a cell short of the return (sonar model)
        counted = ~hit[ray] | (t < length[ray] - cell_m)
        np.add.at(passes, (rr[counted], cc[counted]), 1)
        first = last

    # occupied: the end point of every ray with a return (after the free marks: it wins)
    hr, hc = cell(end_y[hit]) - i0, cell(end_x[hit]) - j0
    grid[hr, hc] = OCCUPIED
    if kind == "probability":
        hits = np.zeros(grid.shape, np.int64)
        np.add.at(hits, (hr, hc), 1)
        log_odds = 0.85 * hits - 0.4 * passes
        prob = np.rint(100.0 / (1.0 + np.exp(-np.clip(log_odds, -50, 50)))).astype(np.int8)
        grid = np.where(grid == UNKNOWN, UNKNOWN, prob).astype(np.int8)
    return grid, np.array([j0 * cell_m, i0 * cell_m])
