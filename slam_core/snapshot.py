"""PolySlam <-> plain data, and a self-checking byte container for it.  No file I/O.

:func:`slam_to_plain` copies every piece of mutable state of a
:class:`~slam_core.slam.PolySlam` into a flat ``dict[str, numpy.ndarray]`` (scalars are
0-d arrays); :func:`slam_from_plain` builds a new filter from such a dict, after checking
every key, dtype, shape and range against the configuration.  Restoring reproduces the
filter exactly: stepping the restored filter gives bit-identical estimates
(``tests/test_daemon_snapshot.py``).

:func:`encode` packs plain arrays plus JSON metadata into bytes, :func:`decode` unpacks
them; the layout (all integers little-endian)::

    offset   size  field
    0        8     magic b"PSLAMSNP"
    8        4     format version (u32), FORMAT_VERSION (1 is still read)
    12       8     body length B (u64)
    20       B     body: u32 header length H, H bytes of UTF-8 JSON header, array data
    20 + B   32    SHA-256 of bytes 0 .. 20 + B

The JSON header is ``{"meta": {...}, "arrays": [{"name", "dtype", "shape", "offset",
"nbytes"}, ...]}``; offsets count from the start of the array data.  Version 2 added the
provenance group (``prov.*``: what the filter holds from which teammate,
:attr:`PolySlam.provenance` and :attr:`PolySlam.received_ids`), so that a restarted daemon
does not fuse a teammate's polynomial a second time; a version-1 snapshot has none of it
(it is restored with empty provenance; :func:`decode` refuses one that holds part of it),
and :func:`slam_from_plain` takes the group whole or not at all.  What the filter state
*is* is identified by :func:`state_digest` (SHA-256 over names, dtypes, shapes and bytes of
the plain arrays) and which filter parameters it belongs to by :func:`config_fingerprint`.

Errors::

    PolyslamError
     └── SnapshotError (ValueError)     bytes or plain data that cannot be restored
"""

from __future__ import annotations

import dataclasses
import json
import struct
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

import numpy as np

from slam_core.config import SlamConfig
from slam_core.errors import PolyslamError
from slam_core.robot_id import id_problem
from slam_core.slam import PolySlam

try:  # the interpreter's built-in SHA-256: hashlib loads OpenSSL, ~3.6 MiB of the daemon's RSS
    from _sha2 import sha256  # Python >= 3.12
except ImportError:
    try:
        from _sha256 import sha256  # Python 3.11
    except ImportError:  # a build without them
        from hashlib import sha256

MAGIC = b"PSLAMSNP"
FORMAT_VERSION = 2
#: Container versions :func:`decode` reads: 1 (before provenance) and 2.
READABLE_VERSIONS = (1, 2)
_PREFIX = struct.Struct("<8sIQ")
_DIGEST_BYTES = 32
_ALLOWED_DTYPES = ("<f8", "<i8", "|i1", "|u1")


#: Plausibility limits of a restored state: a snapshot that passes its checksum but holds
#: values no robot's filter can reach (``ekf.x[0] = 1e300``) is refused, not resumed.
MAX_COORDINATE_M = 1e5
MAX_SHAPE = 1e9
MAX_VARIANCE_M2 = 1e10
MAX_STEPS = 1 << 40
#: At most this many (robot, landmark) provenance pairs per map slot in a snapshot.
MAX_PROVENANCE_PER_LANDMARK = 256
#: Landmark ids of the wire (u32).
MAX_LANDMARK_ID = 1 << 32


class SnapshotError(PolyslamError, ValueError):
    """A snapshot (bytes or plain data) is corrupt, truncated or does not fit the filter."""


def _states_per_landmark(config: SlamConfig) -> int:
    """EKF states per landmark: c0, and with slope states its slope (PolyEKF.per_landmark)."""
    return 2 if config.slope_states else 1


def max_snapshot_bytes(config: SlamConfig) -> int:
    """An upper bound of the snapshot size under ``config`` (a larger file is refused
    before it is read)."""
    dim = 3 + _states_per_landmark(config) * config.max_landmarks
    arrays = 8 * (dim * dim + dim * (8 + config.degree + 3 * (config.eps_bad + 1))
                  + config.max_clusters * (7 * (config.eps_cluster + 1) + 2)
                  + 3 * config.max_landmarks * MAX_PROVENANCE_PER_LANDMARK)
    return 2 * arrays + (1 << 20)  # the JSON header (meta, slam config) well below 1 MB


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) \
        and np.isfinite(value)


def check_meta(meta: Mapping[str, Any]) -> None:
    """Types and ranges of the daemon's snapshot meta (:class:`SnapshotError` naming the
    key): ``step`` int >= 0; when present ``counts`` two ints (or null), ``mpc`` > 0,
    ``counters`` {str: int >= 0}, ``session`` int >= 0, ``written_unix`` >= 0 (or null),
    ``robot_id`` / ``digest`` / ``fingerprint`` strings."""
    def fail(key: str, problem: str) -> SnapshotError:
        return SnapshotError(f"meta.{key}: {problem}, got {meta.get(key)!r:.80}")

    step = meta.get("step")
    if not (_is_int(step) and 0 <= step < MAX_STEPS):
        raise fail("step", "must be an integer >= 0")
    counts = meta.get("counts")
    if counts is not None and not (isinstance(counts, list) and len(counts) == 2
                                   and all(_is_int(c) and abs(c) < 1 << 62 for c in counts)):
        raise fail("counts", "must be two integers (encoder counts)")
    if "mpc" in meta and not (_is_number(meta["mpc"]) and 0 < meta["mpc"] < 1):
        raise fail("mpc", "must be metres per count in (0, 1)")
    counters = meta.get("counters", {})
    if not (isinstance(counters, dict) and all(isinstance(k, str) and _is_int(v) and v >= 0
                                               for k, v in counters.items())):
        raise fail("counters", "must map names to integers >= 0")
    session = meta.get("session", 0)
    if not (_is_int(session) and 0 <= session < 1 << 31):
        raise fail("session", "must be an integer >= 0")
    written = meta.get("written_unix")
    if written is not None and not (_is_number(written) and written >= 0):
        raise fail("written_unix", "must be a time >= 0")
    for key in ("robot_id", "digest", "fingerprint"):
        if key in meta and not isinstance(meta[key], str):
            raise fail(key, "must be a string")


# ---------------------------------------------------------------------- PolySlam <-> plain
def slam_to_plain(slam: PolySlam) -> dict[str, np.ndarray]:
    """Copy of the filter's complete mutable state.

    Keys: ``ekf.x`` (N,), ``ekf.P`` (N, N), N = 3 + n landmarks (3 + 2 n with slope
    states; + 3 with the odometry
    calibration); ``lm.*`` the first n rows
    of each :class:`~slam_core.landmarks.LandmarkStore` array and ``lm.next_id``;
    ``cl.*`` the whole :class:`~slam_core.clusters.ClusterSet` (empty clusters included:
    their ``last_step`` decides which slot is reused); ``step_count``, ``map_full_events``.
    """
    lm, cl, ekf = slam.landmarks, slam.clusters, slam.ekf
    n = lm.count
    if ekf.n_landmarks != n:  # pragma: no cover - an invariant of PolySlam
        raise SnapshotError(f"filter has {ekf.n_landmarks} c0 slots but {n} landmarks")
    plain = {
        "ekf.x": ekf.x.copy(),
        "ekf.P": ekf.P.copy(),
        "lm.axis": lm.axis[:n].copy(),
        "lm.xi_ref": lm.xi_ref[:n].copy(),
        "lm.shape": lm.shape[:n].copy(),
        "lm.domain": lm.domain[:n].copy(),
        "lm.ids": lm.ids[:n].copy(),
        "lm.revision": lm.revision[:n].copy(),
        "lm.created_step": lm.created_step[:n].copy(),
        "lm.qbad": lm.qbad[:n].copy(),
        "lm.qbad_count": lm.qbad_count[:n].copy(),
        "lm.confirmed": lm.confirmed[:n].astype(np.int8),
        "lm.seen_from": lm.seen_from[:n].copy(),
        "lm.slope_var": lm.slope_var[:n].copy(),
        "lm.support": lm.support[:n].copy(),
        "lm.last_support_step": lm.last_support_step[:n].copy(),
        "lm.contradictions": lm.contradictions[:n].copy(),
        "lm.last_contradiction_step": lm.last_contradiction_step[:n].copy(),
        "lm.next_id": np.array(lm.next_id, np.int64),
        "cl.points": cl.points.copy(),
        "cl.count": cl.count.copy(),
        "cl.last_step": cl.last_step.copy(),
        "cl.rays": cl.rays.copy(),
        "cl.sensors": cl.sensors.copy(),
        "step_count": np.array(slam.step_count, np.int64),
        "map_full_events": np.array(slam.map_full_events, np.int64),
    }
    plain.update(provenance_to_plain(slam))
    return plain


#: The provenance group (format version 2): all of it or, in a version-1 snapshot, none.
PROVENANCE_KEYS = ("prov.landmark_ids", "prov.robots", "prov.origin_ids", "prov.robot_names",
                   "prov.received_ids")


def provenance_to_plain(slam: PolySlam) -> dict[str, np.ndarray]:
    """:attr:`PolySlam.provenance` and :attr:`PolySlam.received_ids` as arrays.

    One row per (landmark id, robot, that robot's landmark id) triple, sorted; ``prov.robots``
    indexes the robot table ``prov.robot_names`` (the sorted robot ids, UTF-8, each ended
    by a NUL byte, which no robot id holds).
    """
    triples = sorted((lid, robot, origin) for lid, pairs in slam.provenance.items()
                     for robot, origin in pairs)
    names = sorted({robot for _, robot, _ in triples})
    index = {name: i for i, name in enumerate(names)}
    table = b"".join(name.encode() + b"\0" for name in names)
    return {
        "prov.landmark_ids": np.array([t[0] for t in triples], np.int64),
        "prov.robots": np.array([index[t[1]] for t in triples], np.int64),
        "prov.origin_ids": np.array([t[2] for t in triples], np.int64),
        "prov.robot_names": np.frombuffer(table, np.uint8).copy(),
        "prov.received_ids": np.array(sorted(slam.received_ids), np.int64),
    }


def _provenance_from_plain(plain: Mapping[str, np.ndarray], ids: np.ndarray, config: SlamConfig
                           ) -> tuple[dict[int, frozenset[tuple[str, int]]], set[int]]:
    """The checked provenance group (:func:`provenance_to_plain`); empty when absent."""
    present = [key for key in PROVENANCE_KEYS if key in plain]
    if not present:
        return {}, set()
    missing = [key for key in PROVENANCE_KEYS if key not in plain]
    _check(not missing, missing[0] if missing else "", "missing (the provenance group is "
           "all or nothing)")
    arrays = {}
    for key in PROVENANCE_KEYS:
        arr = np.asarray(plain[key])
        dtype = np.dtype("u1" if key == "prov.robot_names" else "<i8")
        _check(arr.dtype == dtype, key, f"dtype {arr.dtype}, expected {dtype}")
        _check(arr.ndim == 1, key, f"shape {arr.shape}, expected one dimension")
        arrays[key] = arr
    lids, robots, origins = (arrays[k] for k in PROVENANCE_KEYS[:3])
    k = len(lids)
    _check(len(robots) == k and len(origins) == k, "prov.robots",
           "prov.landmark_ids, prov.robots and prov.origin_ids differ in length")
    _check(k <= MAX_PROVENANCE_PER_LANDMARK * config.max_landmarks, "prov.landmark_ids",
           f"{k} pairs, more than {MAX_PROVENANCE_PER_LANDMARK} per landmark slot")
    raw = arrays["prov.robot_names"].tobytes()
    _check(raw == b"" or raw.endswith(b"\0"), "prov.robot_names", "not NUL-terminated ids")
    try:
        names = raw.decode("utf-8").split("\0")[:-1]
    except UnicodeDecodeError:
        raise SnapshotError("prov.robot_names: not UTF-8") from None
    for i, name in enumerate(names):
        problem = id_problem(name)
        _check(problem is None, "prov.robot_names", f"robot {i} {problem}")
    _check(len(set(names)) == len(names), "prov.robot_names", "a robot id repeats")
    _check(bool(np.all((robots >= 0) & (robots < len(names)))), "prov.robots",
           f"an index outside the {len(names)} robot ids")
    _check(len(set(robots.tolist())) == len(names), "prov.robot_names",
           "a robot id no pair uses")
    _check(bool(np.all((origins >= 0) & (origins < MAX_LANDMARK_ID))), "prov.origin_ids",
           "not unsigned 32-bit landmark ids")
    _check(bool(np.all(np.isin(lids, ids))), "prov.landmark_ids",
           "an id that is not one of the map's landmarks")
    triples = set(zip(lids.tolist(), robots.tolist(), origins.tolist(), strict=True))
    _check(len(triples) == k, "prov.landmark_ids", "a (landmark, robot, origin) triple repeats")
    received = arrays["prov.received_ids"]
    _check(len(set(received.tolist())) == len(received)
           and bool(np.all(np.isin(received, ids))), "prov.received_ids",
           "not distinct ids of the map's landmarks")
    provenance: dict[int, set[tuple[str, int]]] = {}
    for lid, robot, origin in triples:
        provenance.setdefault(lid, set()).add((names[robot], origin))
    return ({lid: frozenset(pairs) for lid, pairs in provenance.items()},
            set(received.tolist()))


def _expected_layout(config: SlamConfig, n: int) -> dict[str, tuple[str, tuple[int, ...]]]:
    """dtype and shape of every plain key for ``n`` landmarks."""
    dim = 3 + _states_per_landmark(config) * n + (3 if config.odometry_calibration else 0)
    f8, i8, i1 = "<f8", "<i8", "|i1"
    capacity = config.eps_cluster + 1
    return {
        "ekf.x": (f8, (dim,)),
        "ekf.P": (f8, (dim, dim)),
        "lm.axis": (i1, (n,)),
        "lm.xi_ref": (f8, (n,)),
        "lm.shape": (f8, (n, config.degree)),
        "lm.domain": (f8, (n, 2)),
        "lm.seen_from": (f8, (n, 2)),
        "lm.slope_var": (f8, (n,)),
        "lm.ids": (i8, (n,)),
        "lm.revision": (i8, (n,)),
        "lm.created_step": (i8, (n,)),
        "lm.qbad": (f8, (n, config.eps_bad + 1, 3)),
        "lm.qbad_count": (i8, (n,)),
        "lm.confirmed": (i1, (n,)),
        "lm.support": (i8, (n,)),
        "lm.last_support_step": (i8, (n,)),
        "lm.contradictions": (i8, (n,)),
        "lm.last_contradiction_step": (i8, (n,)),
        "lm.next_id": (i8, ()),
        "cl.points": (f8, (config.max_clusters, capacity, 3)),
        "cl.count": (i8, (config.max_clusters,)),
        "cl.last_step": (i8, (config.max_clusters,)),
        "cl.rays": (f8, (config.max_clusters, capacity, 3)),
        "cl.sensors": (i8, (config.max_clusters, capacity)),
        "step_count": (i8, ()),
        "map_full_events": (i8, ()),
    }


LIFECYCLE_KEYS = ("confirmed", "support", "last_support_step", "contradictions",
                  "last_contradiction_step")


def _with_lifecycle_defaults(plain: Mapping[str, np.ndarray], n: int, config: SlamConfig
                             ) -> Mapping[str, np.ndarray]:
    """Snapshots written before the landmark lifecycle existed have none of its keys: their
    landmarks were the map, so they load as confirmed."""
    if any(f"lm.{k}" in plain for k in LIFECYCLE_KEYS):
        return plain
    return {**plain, "lm.confirmed": np.ones(n, np.int8),
            "lm.support": np.full(n, config.confirm_min_support, np.int64),
            "lm.last_support_step": np.full(n, -1, np.int64),
            "lm.contradictions": np.zeros(n, np.int64),
            "lm.last_contradiction_step": np.full(n, -1, np.int64)}


def _check(cond: bool, key: str, problem: str) -> None:
    if not cond:
        raise SnapshotError(f"{key}: {problem}")


def slam_from_plain(plain: Mapping[str, np.ndarray], config: SlamConfig) -> PolySlam:
    """A new filter holding ``plain`` (from :func:`slam_to_plain`) under ``config``.

    Everything is checked before anything is built, so a bad snapshot never gives a half
    restored filter.  Raises :class:`SnapshotError` naming the offending key.
    """
    x = plain.get("ekf.x")
    _check(isinstance(x, np.ndarray) and x.ndim == 1 and len(x) >= 3, "ekf.x",
           "missing or not a 1-d array of at least 3 values")
    per = _states_per_landmark(config)
    landmark_states = len(x) - 3 - (3 if config.odometry_calibration else 0)
    n = landmark_states // per
    _check(landmark_states >= 0, "ekf.x", f"{len(x)} values: too few for the pose and the "
           "odometry calibration of this configuration")
    _check(landmark_states % per == 0, "ekf.x", f"{len(x)} values: not two states per "
           "landmark (slope_states)")
    _check(n <= config.max_landmarks, "ekf.x",
           f"{n} landmarks exceed max_landmarks = {config.max_landmarks}")
    layout = _expected_layout(config, n)
    plain = _with_lifecycle_defaults(plain, n, config)
    if "lm.seen_from" not in plain:  # written before landmarks kept where they were seen
        plain = {**plain, "lm.seen_from": np.full((n, 2), np.nan)}
    if "lm.slope_var" not in plain:  # written before snapshots kept the slopes' variance
        plain = {**plain, "lm.slope_var": np.zeros(n)}
    if "cl.rays" not in plain and "cl.sensors" not in plain:
        # written before cluster points kept their rays: unknown (they stay on their axes)
        capacity = config.eps_cluster + 1
        plain = {**plain, "cl.rays": np.full((config.max_clusters, capacity, 3), np.nan),
                 "cl.sensors": np.full((config.max_clusters, capacity), -1, np.int64)}
    missing = sorted(set(layout) - set(plain))
    extra = sorted(set(plain) - set(layout) - set(PROVENANCE_KEYS))
    _check(not missing, missing[0] if missing else "", "missing")
    _check(not extra, extra[0] if extra else "", "unexpected key")
    arrays: dict[str, np.ndarray] = {}
    for key, (dtype, shape) in layout.items():
        arr = np.asarray(plain[key])
        _check(arr.dtype == np.dtype(dtype), key, f"dtype {arr.dtype}, expected {np.dtype(dtype)}")
        _check(arr.shape == shape, key, f"shape {arr.shape}, expected {shape}")
        arrays[key] = arr
    for key in ("ekf.x", "ekf.P", "lm.xi_ref", "lm.shape", "lm.domain", "lm.qbad", "cl.points"):
        _check(bool(np.all(np.isfinite(arrays[key]))), key, "non-finite values")
    _check(not bool(np.any(np.isinf(arrays["lm.seen_from"]))), "lm.seen_from",
           "infinite values (nan marks a landmark not extracted here)")
    _check(not bool(np.any(np.isinf(arrays["cl.rays"]))), "cl.rays",
           "infinite values (nan marks a point whose ray is unknown)")
    cs = arrays["cl.sensors"]
    _check(bool(np.all((cs >= -1) & (cs < config.n_sensors))), "cl.sensors",
           f"outside -1..{config.n_sensors - 1}")
    for key in ("ekf.x", "lm.xi_ref", "lm.domain", "lm.qbad", "cl.points", "lm.seen_from",
                "cl.rays"):
        coords = arrays[key][..., :2] if key in ("lm.qbad", "cl.points", "cl.rays") \
            else arrays[key]
        worst = float(np.nanmax(np.abs(coords), initial=0.0))  # (x1, x2, weight) points
        _check(worst <= MAX_COORDINATE_M, key,
               f"value {worst:.6g} beyond {MAX_COORDINATE_M:g} m (not a robot's map)")
    _check(abs(float(arrays["ekf.x"][2])) <= np.pi + 1e-9, "ekf.x",
           f"heading {float(arrays['ekf.x'][2])!r} rad outside [-pi, pi]")
    worst = float(np.max(np.abs(arrays["lm.shape"]), initial=0.0))
    _check(worst <= MAX_SHAPE, "lm.shape", f"coefficient {worst:.6g} beyond {MAX_SHAPE:g}")
    P = arrays["ekf.P"]
    _check(bool(np.all(np.diag(P) >= 0.0)), "ekf.P", "negative variance on the diagonal")
    worst = float(np.max(np.abs(P), initial=0.0))
    _check(worst <= MAX_VARIANCE_M2, "ekf.P", f"entry {worst:.6g} beyond {MAX_VARIANCE_M2:g}")
    sd = np.sqrt(np.diag(P))
    scale = np.outer(sd, sd)  # rounding leaves a filter's P asymmetric by ~1e-16 of it
    _check(bool(np.all(np.abs(P - P.T) <= 1e-6 * scale + 1e-300)), "ekf.P", "not symmetric")
    _check(bool(np.all(np.abs(P) <= scale * (1.0 + 1e-6) + 1e-300)), "ekf.P",
           "a correlation beyond 1 (not a covariance)")
    for key in ("lm.axis", "lm.confirmed"):
        _check(bool(np.all(np.isin(arrays[key], (0, 1)))), key, "values other than 0, 1")
    _check(bool(np.all(arrays["lm.domain"][:, 0] <= arrays["lm.domain"][:, 1])), "lm.domain",
           "start after end")
    sv = arrays["lm.slope_var"]
    _check(bool(np.all(np.isfinite(sv) & (sv >= 0.0))), "lm.slope_var",
           "negative or non-finite variances")
    qc = arrays["lm.qbad_count"]
    _check(bool(np.all((qc >= 0) & (qc <= config.eps_bad + 1))), "lm.qbad_count", "out of range")
    cc = arrays["cl.count"]
    _check(bool(np.all((cc >= 0) & (cc <= config.eps_cluster + 1))), "cl.count", "out of range")
    ids = arrays["lm.ids"]
    next_id = int(arrays["lm.next_id"])
    _check(len(set(ids.tolist())) == n and bool(np.all((ids >= 1) & (ids < next_id))),
           "lm.ids", "not unique positive ids below lm.next_id")
    step = int(arrays["step_count"])
    _check(0 <= step < MAX_STEPS, "step_count", f"{step} outside 0..{MAX_STEPS - 1}")
    _check(int(arrays["map_full_events"]) >= 0, "map_full_events", "negative")
    for key in ("lm.revision", "lm.created_step", "lm.next_id"):
        arr = arrays[key]
        _check(bool(np.all((arr >= 0) & (arr < MAX_STEPS))), key, "out of range")
    _check(bool(np.all(arrays["lm.created_step"] <= step)), "lm.created_step",
           "a landmark created after the snapshot's step")
    ls = arrays["cl.last_step"]
    _check(bool(np.all((ls >= -1) & (ls <= step))), "cl.last_step", "out of range")
    provenance, received = _provenance_from_plain(plain, ids, config)

    slam = PolySlam(config)
    ekf, lm, cl = slam.ekf, slam.landmarks, slam.clusters
    ekf.n_landmarks = n
    ekf.x[:] = arrays["ekf.x"]
    ekf.P[:, :] = P
    lm.count = n
    lm.next_id = next_id
    for name in ("axis", "xi_ref", "shape", "domain", "ids", "revision", "created_step", "qbad",
                 "qbad_count", "seen_from", "slope_var") + LIFECYCLE_KEYS:
        getattr(lm, name)[:n] = arrays[f"lm.{name}"]
    cl.points[:] = arrays["cl.points"]
    cl.count[:] = cc
    cl.last_step[:] = arrays["cl.last_step"]
    cl.rays[:] = arrays["cl.rays"]
    cl.sensors[:] = cs
    slam.step_count = step
    slam.map_full_events = int(arrays["map_full_events"])
    slam.provenance, slam.received_ids = provenance, received
    return slam


# ---------------------------------------------------------------------- identities
def _canonical(arr: np.ndarray) -> np.ndarray:
    """C-contiguous, little-endian."""
    return np.asarray(arr).astype(arr.dtype.newbyteorder("<"), order="C", copy=False)


def state_digest(plain: Mapping[str, np.ndarray]) -> str:
    """SHA-256 (hex) of the plain state: names, dtypes, shapes and bytes, in name order.

    Two filters with the same digest produce the same estimates from the same inputs.
    """
    h = sha256()
    for key in sorted(plain):
        arr = _canonical(np.asarray(plain[key]))
        h.update(f"{key}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    return h.hexdigest()


#: Filter parameters whose value before they existed is not their default now.  A snapshot
#: written by an earlier polyslam lacks the parameters added since; it ran with the behaviour
#: they replaced, which is their default (new behaviour enters as an option that is off)
#: unless a default was changed later: then that older value is listed here.
#: ``tests/data/slam_config_defaults.json`` holds every default, so that a test fails when a
#: parameter is added or a default changes without a look at this table.
VALUE_BEFORE_PARAMETER: Mapping[str, Any] = MappingProxyType({
    "reject_behind_confirmed": False,  # added off (d8502c1), the default since fd424ee
})


def config_to_plain(config: SlamConfig) -> dict[str, Any]:
    """The configuration as JSON-ready values (SI units, radians; tuples become lists)."""
    def plain(value: Any) -> Any:
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value
    return {f.name: plain(getattr(config, f.name)) for f in dataclasses.fields(SlamConfig)}


def config_from_plain(values: Mapping[str, Any]) -> SlamConfig:
    """Inverse of :func:`config_to_plain`; raises :class:`SnapshotError`.  A parameter
    ``values`` lacks (saved by an earlier polyslam) takes its value from before it existed
    (:data:`VALUE_BEFORE_PARAMETER`, else its default)."""
    def frozen(value: Any) -> Any:
        if isinstance(value, list):
            return tuple(frozen(v) for v in value)
        return value
    known = {f.name for f in dataclasses.fields(SlamConfig)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise SnapshotError(f"slam configuration: unknown field {unknown[0]!r}")
    try:
        return SlamConfig(**{**VALUE_BEFORE_PARAMETER,
                             **{k: frozen(v) for k, v in values.items()}})
    except (TypeError, ValueError) as err:  # ConfigError is a ValueError
        raise SnapshotError(f"slam configuration: {err}") from err


def config_changes(saved: Any, config: SlamConfig) -> list[tuple[str, Any, Any]]:
    """``(parameter, saved value, value now)`` wherever a state saved under the configuration
    ``saved`` (:func:`config_to_plain` of it, as a snapshot's meta holds it) would continue
    under other rules with ``config``; empty when it can continue as it was.

    A parameter ``saved`` lacks was added by a later polyslam: it counts as its value before
    it existed (:data:`VALUE_BEFORE_PARAMETER`, else its default), so a software update that
    adds an option keeps the robot's map.  A parameter this polyslam does not know (saved
    by another version) is a change; the "value" of a parameter one side lacks is ``None``.
    A ``saved`` that is not a dict of parameters gives the single change ``("slam", saved,
    None)``."""
    if not isinstance(saved, Mapping):
        return [("slam", saved, None)]
    now = config_to_plain(config)
    before = config_to_plain(SlamConfig(**VALUE_BEFORE_PARAMETER))  # what a lacking key meant
    changes = [(key, saved[key], None) for key in sorted(set(saved) - set(now))]
    for key in sorted(now):
        if (saved[key] if key in saved else before[key]) != now[key]:
            changes.append((key, saved.get(key), now[key]))
    return changes


def config_fingerprint(config: SlamConfig) -> str:
    """SHA-256 (hex, first 16 digits) of every filter parameter: equal fingerprints mean
    a state saved under one configuration means the same under the other."""
    text = json.dumps(config_to_plain(config), sort_keys=True, allow_nan=False)
    return sha256(text.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------- bytes
def encode(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> bytes:
    """Plain arrays and JSON-serialisable ``meta`` -> snapshot bytes (layout above)."""
    directory = []
    blobs = []
    offset = 0
    for name in sorted(arrays):
        arr = _canonical(np.asarray(arrays[name]))
        if arr.dtype.str not in _ALLOWED_DTYPES:
            raise SnapshotError(f"{name}: dtype {arr.dtype} cannot be stored")
        data = arr.tobytes()
        directory.append({"name": name, "dtype": arr.dtype.str, "shape": list(arr.shape),
                          "offset": offset, "nbytes": len(data)})
        blobs.append(data)
        offset += len(data)
    header = json.dumps({"meta": dict(meta), "arrays": directory}, sort_keys=True,
                        allow_nan=False).encode()
    body = struct.pack("<I", len(header)) + header + b"".join(blobs)
    head = _PREFIX.pack(MAGIC, FORMAT_VERSION, len(body)) + body
    return head + sha256(head).digest()


def decode(data: bytes) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Snapshot bytes -> (plain arrays, meta).

    Checks, in this order: magic, format version, length (truncation), SHA-256, header.
    Raises :class:`SnapshotError` with a message saying which check failed.
    """
    if len(data) < _PREFIX.size:
        raise SnapshotError(f"truncated: {len(data)} bytes, shorter than the {_PREFIX.size}-byte "
                            f"prefix")
    magic, version, body_len = _PREFIX.unpack_from(data)
    if magic != MAGIC:
        raise SnapshotError(f"not a polyslam snapshot (magic {magic!r})")
    if version not in READABLE_VERSIONS:
        raise SnapshotError(f"format version {version}, this polyslam reads versions "
                            f"{', '.join(map(str, READABLE_VERSIONS))}")
    expected = _PREFIX.size + body_len + _DIGEST_BYTES
    if len(data) != expected:
        kind = "truncated" if len(data) < expected else "trailing bytes"
        raise SnapshotError(f"{kind}: {len(data)} bytes, the prefix announces {expected}")
    head = data[:-_DIGEST_BYTES]
    if sha256(head).digest() != data[-_DIGEST_BYTES:]:
        raise SnapshotError("checksum mismatch (corrupt)")
    body = memoryview(head)[_PREFIX.size:]
    try:
        (header_len,) = struct.unpack_from("<I", body)
        header = json.loads(bytes(body[4:4 + header_len]).decode())
        meta, directory = header["meta"], header["arrays"]
        start = 4 + header_len
        arrays: dict[str, np.ndarray] = {}
        for entry in directory:
            dtype = entry["dtype"]
            if dtype not in _ALLOWED_DTYPES:
                raise SnapshotError(f"{entry['name']}: dtype {dtype} not allowed")
            shape = tuple(int(s) for s in entry["shape"])
            lo = start + int(entry["offset"])
            hi = lo + int(entry["nbytes"])
            if hi > len(body) or int(np.prod(shape)) * np.dtype(dtype).itemsize != hi - lo:
                raise SnapshotError(f"{entry['name']}: size does not match its shape")
            arrays[entry["name"]] = np.frombuffer(body[lo:hi], dtype).reshape(shape).copy()
    except SnapshotError:
        raise
    except (KeyError, TypeError, ValueError, struct.error, UnicodeDecodeError) as err:
        # only reachable when the checksum matched a malformed body written by a bug
        raise SnapshotError(f"malformed header: {err}") from err
    if not isinstance(meta, dict):
        raise SnapshotError("malformed header: meta is not an object")
    held = [key for key in PROVENANCE_KEYS if key in arrays]
    if version == 1 and held:
        raise SnapshotError(f"{held[0]}: in a version 1 snapshot (provenance is version 2)")
    return arrays, meta


def snapshot_bytes(slam: PolySlam, meta: Mapping[str, Any]) -> tuple[bytes, str]:
    """:func:`encode` of the filter, with ``digest`` and ``fingerprint`` added to the meta.

    Returns (bytes, state digest).
    """
    plain = slam_to_plain(slam)
    digest = state_digest(plain)
    full = dict(meta)
    full.update(digest=digest, fingerprint=config_fingerprint(slam.config),
                format_version=FORMAT_VERSION)
    return encode(plain, full), digest


def restore(data: bytes, config: SlamConfig) -> tuple[PolySlam, dict[str, Any]]:
    """Inverse of :func:`snapshot_bytes`: the filter and its meta.

    Besides :func:`decode`'s checks: the configuration fingerprint must match ``config``
    (or the meta's ``slam`` configuration differ from it only by parameters added since, at
    their earlier behaviour: :func:`config_changes`) and the restored state must have the
    digest recorded in the meta.
    """
    arrays, meta = decode(data)
    fingerprint = config_fingerprint(config)
    if meta.get("fingerprint") != fingerprint and config_changes(meta.get("slam"), config):
        raise SnapshotError(f"made with another filter configuration (fingerprint "
                            f"{meta.get('fingerprint')}, this configuration {fingerprint})")
    if state_digest(arrays) != meta.get("digest"):
        raise SnapshotError("state digest does not match the recorded one")
    return slam_from_plain(arrays, config), meta


__all__ = ["FORMAT_VERSION", "MAGIC", "PROVENANCE_KEYS", "READABLE_VERSIONS", "SnapshotError",
           "VALUE_BEFORE_PARAMETER", "check_meta", "config_changes", "config_fingerprint",
           "config_from_plain", "config_to_plain", "decode", "encode", "max_snapshot_bytes",
           "provenance_to_plain", "restore", "slam_from_plain", "slam_to_plain", "snapshot_bytes",
           "state_digest"]
