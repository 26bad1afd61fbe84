"""Versioned compact binary encoding of the team messages (``docs/wire-format.md``).

Every message travels in one frame, all integers and floats little-endian::

    magic "PS" (2) | version u8 | type u8 | payload length u16 | payload | CRC32 u32

The CRC (zlib / IEEE 802.3 CRC-32) covers every byte before it.  Authentication (an HMAC
around these bytes) is a later layer and not part of this format.

Messages are frozen dataclasses that validate themselves on construction, so an invalid
message cannot be built, and ``decode(encode(m))`` equals ``m`` with every float32 field
rounded to float32.  :func:`decode` applies the same rules to the bytes and reports any
violation — truncation, trailing bytes, wrong magic/version/type, inconsistent lengths, bad
CRC, NaN/inf, counts over the documented maxima, invalid ids, inverted domains, negative
variances, duplicate ids, reserved bits set — as one error::

    PolyslamError                      (slam_core.errors)
     └── WireFormatError (ValueError)  the bytes are not a valid frame: what, at which byte

Construction and :func:`encode` raise ``TypeError`` for a field of the wrong type and
``ValueError`` for a value the format cannot carry.  Decoding is pure: it reads the bytes
and builds new immutable objects, nothing else.
"""

from __future__ import annotations

import math
import numbers
import struct
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from enum import IntEnum
from typing import TypeAlias

import numpy as np

from slam_core.errors import ConfigError, PolyslamError
from slam_core.robot_id import MAX_ID_BYTES, id_problem

MAGIC = b"PS"
#: Format version of a MapDelta that carries provenance (``PolyEntry.origin``); every other
#: frame is written as version 1, which version 2 extends.  :func:`decode` reads both.
VERSION = 2
VERSION_1 = 1
#: Maximum polynomial entries and removed ids in one MapDelta (each).
MAX_ENTRIES = 1024
MAX_REMOVED = 1024
#: Maximum ``Ack.applied``: every entry and every removal of one MapDelta.
MAX_APPLIED = MAX_ENTRIES + MAX_REMOVED
#: Degree m of the polynomials carried by version 1 (lower degrees: zero leading terms).
DEGREE = 3


def check_degree(degree: int, source: str) -> None:
    """A team's filters must fit the wire: ``[slam] degree`` at most :data:`DEGREE`."""
    if degree > DEGREE:
        raise ConfigError(f"{source}: slam.degree: the team exchange carries polynomials of "
                          f"degree <= {DEGREE} (docs/wire-format.md), got {degree}")
#: Provenance (version 2): at most this many (robot id, landmark id) origins per entry,
#: distinct origin robots per MapDelta, and origin links per MapDelta.
MAX_ORIGINS_PER_ENTRY = 32
MAX_ORIGIN_ROBOTS = 64
MAX_ORIGIN_LINKS = 2048

_HEADER = struct.Struct("<2sBBH")
_CRC = struct.Struct("<I")
HEADER_SIZE = _HEADER.size  # 6
CRC_SIZE = _CRC.size  # 4
#: Bytes a frame adds around its payload.
FRAME_OVERHEAD = HEADER_SIZE + CRC_SIZE

_U8 = struct.Struct("<B")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")
# Hello body after the sender id: seq, step, time_s, pose (3), pose_cov (6), range_m,
# bearing_rad, range_std_m, bearing_std_rad, flags; then the peer id.
_HELLO_FIXED = struct.Struct("<IId3f6f4fB")
# MapDelta body after the sender id: seq, rendezvous_id, n_entries, n_removed.
_DELTA_FIXED = struct.Struct("<IIHH")
# One entry: landmark_id, revision, flags, xi_ref, b3, b2, b1, c0, xi_start, xi_end, c0_var.
_ENTRY = struct.Struct("<IHB8f")
# Provenance section of a MapDelta: n_robots u8, robot ids, n_links u16, then per link
# entry index u16, robot index u8, origin landmark id u32.
_LINK = struct.Struct("<HBI")
# Ack body after the sender id: acked_seq, applied.
_ACK_FIXED = struct.Struct("<IH")
#: Encoded size of one MapDelta entry, bytes.
ENTRY_SIZE = _ENTRY.size  # 39

_F32_MAX = float(np.finfo(np.float32).max)
#: π rounded to float32 (slightly above π): the largest accepted |angle|.
_PI32 = _F32.unpack(_F32.pack(math.pi))[0]

_HELLO_FLAG_WANTS_MAP = 0x01
_ENTRY_FLAG_AXIS = 0x01


class MessageType(IntEnum):
    """Value of the frame's type byte."""

    HELLO = 1
    MAP_DELTA = 2
    ACK = 3


class WireFormatError(PolyslamError, ValueError):
    """Bytes that are not a valid frame; says what is wrong and at which byte offset."""

    def __init__(self, problem: str, offset: int) -> None:
        super().__init__(f"{problem} (at byte {offset})")
        self.problem = problem
        self.offset = offset

    def __reduce__(self) -> tuple[type, tuple[str, int]]:
        return type(self), (self.problem, self.offset)


# --- field rules, shared by construction and decoding ------------------------------------
# Each returns None for a valid value or a short problem statement.  Float32 fields are
# judged after rounding to float32, so whatever construction accepts decodes again.


def _round32(value: float) -> float:
    """``value`` rounded to the nearest float32 (|value| must be ≤ the float32 maximum)."""
    return _F32.unpack(_F32.pack(value))[0]


def _ulp32(value: float) -> float:
    """Spacing of float32 numbers at ``value`` (>= the smallest subnormal, 1.4e-45)."""
    return float(np.spacing(np.float32(abs(value))))


def _f32_problem(value: float, kind: str) -> str | None:
    """Rule for a float32 field; ``kind`` is 'finite', 'nonneg', 'positive' or 'angle'."""
    if not math.isfinite(value):
        return f"must be finite, got {value!r}"
    if abs(value) > _F32_MAX:
        return f"{value!r} exceeds the float32 range"
    rounded = _round32(value)
    if kind == "nonneg" and rounded < 0.0:
        return f"must be >= 0, got {rounded!r}"
    if kind == "positive" and not rounded > 0.0:
        return f"must be > 0 as float32, got {rounded!r}"
    if kind == "angle" and abs(rounded) > _PI32:
        return f"must lie in [-pi, pi], got {rounded!r}"
    return None


def _f64_problem(value: float) -> str | None:
    return None if math.isfinite(value) else f"must be finite, got {value!r}"


def _uint_problem(value: int, bits: int) -> str | None:
    if 0 <= value < (1 << bits):
        return None
    return f"must be an unsigned {bits}-bit integer, got {value}"


def _cov_problem(upper: Sequence[float]) -> tuple[int, str] | None:
    """Rule for the 6 unique entries (P11, P12, P13, P22, P23, P33) of a 3x3 covariance.

    Returns (index of the offending entry, problem).  Judged after float32 rounding: the
    diagonal must be >= 0 and every correlation at most 1 (Cauchy–Schwarz), allowing each
    value one float32 ulp, so that any covariance valid before rounding passes.
    """
    for i, value in enumerate(upper):
        problem = _f32_problem(value, "finite")
        if problem is not None:
            return i, problem
    r = [_round32(v) for v in upper]
    diag = {0: r[0], 1: r[3], 2: r[5]}
    for i, var in diag.items():
        if var < 0.0:
            return (0, 3, 5)[i], f"variance P{i + 1}{i + 1} must be >= 0, got {var!r}"
    for index, (a, b) in ((1, (0, 1)), (2, (0, 2)), (4, (1, 2))):
        # |P_ab| <= sqrt(P_aa P_bb), each side widened by one float32 ulp
        bound = math.sqrt((diag[a] + _ulp32(diag[a])) * (diag[b] + _ulp32(diag[b])))
        if abs(r[index]) - _ulp32(r[index]) > bound * (1.0 + 1e-12):
            return index, (
                f"covariance P{a + 1}{b + 1}={r[index]!r} exceeds sqrt(P{a + 1}{a + 1} "
                f"P{b + 1}{b + 1})={math.sqrt(diag[a] * diag[b])!r}"
            )
    return None


# --- coercion for construction -------------------------------------------------------------


def _real(owner: object, name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{type(owner).__name__}.{name} must be a real number, got {value!r}")
    return float(value)


def _integer(owner: object, name: str, value: object, bits: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{type(owner).__name__}.{name} must be an integer, got {value!r}")
    out = int(value)
    _raise_if(owner, name, _uint_problem(out, bits))
    return out


def _text(owner: object, name: str, value: object) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{type(owner).__name__}.{name} must be a str, got {value!r}")
    _raise_if(owner, name, id_problem(value))
    return value


def _reals(owner: object, name: str, value: object, size: int) -> tuple[float, ...]:
    try:
        items = tuple(value)  # type: ignore[call-overload]
    except TypeError:
        raise TypeError(f"{type(owner).__name__}.{name} must be a sequence") from None
    if len(items) != size:
        raise ValueError(f"{type(owner).__name__}.{name} must have {size} items, got {len(items)}")
    return tuple(_real(owner, f"{name}[{i}]", v) for i, v in enumerate(items))


def _raise_if(owner: object, name: str, problem: str | None) -> None:
    if problem is not None:
        raise ValueError(f"{type(owner).__name__}.{name} {problem}")


def _set(owner: object, name: str, value: object) -> None:
    object.__setattr__(owner, name, value)


# --- messages --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Hello:
    """Rendezvous hello: "I detect ``peer_id``; here are my pose and my measurement of it".

    Sent by each of the two robots when it detects the other.  ``pose`` and ``pose_cov`` are
    the sender's EKF estimate in its own start frame at step ``step``.
    """

    sender_id: str
    """Sender's robot id: 1..16 bytes of printable UTF-8."""
    peer_id: str
    """Id of the robot the sender detected (e.g. read from its marker)."""
    seq: int
    """Sender's message sequence number, u32."""
    step: int
    """Sender's filter step k at which pose and detection were taken, u32."""
    time_s: float
    """Sender's clock at that step, seconds (float64 on the wire)."""
    pose: tuple[float, float, float]
    """``[x1, x2, θ]`` in the sender's start frame: metres, metres, radians in [−π, π]."""
    pose_cov: tuple[float, float, float, float, float, float]
    """Unique entries ``(P11, P12, P13, P22, P23, P33)`` of the 3x3 pose covariance."""
    range_m: float
    """Measured range to the peer, metres (> 0)."""
    bearing_rad: float
    """Measured bearing of the peer in the sender's body frame, radians in [−π, π]."""
    range_std_m: float
    """Standard deviation of ``range_m``, metres (>= 0)."""
    bearing_std_rad: float
    """Standard deviation of ``bearing_rad``, radians (>= 0)."""
    wants_map: bool
    """The sender asks the peer for a MapDelta."""

    def __post_init__(self) -> None:
        _set(self, "sender_id", _text(self, "sender_id", self.sender_id))
        _set(self, "peer_id", _text(self, "peer_id", self.peer_id))
        _set(self, "seq", _integer(self, "seq", self.seq, 32))
        _set(self, "step", _integer(self, "step", self.step, 32))
        _set(self, "time_s", _real(self, "time_s", self.time_s))
        _raise_if(self, "time_s", _f64_problem(self.time_s))
        pose = _reals(self, "pose", self.pose, 3)
        for i, kind in enumerate(("finite", "finite", "angle")):
            _raise_if(self, f"pose[{i}]", _f32_problem(pose[i], kind))
        _set(self, "pose", pose)
        cov = _reals(self, "pose_cov", self.pose_cov, 6)
        bad = _cov_problem(cov)
        if bad is not None:
            _raise_if(self, f"pose_cov[{bad[0]}]", bad[1])
        _set(self, "pose_cov", cov)
        for name, kind in (
            ("range_m", "positive"),
            ("bearing_rad", "angle"),
            ("range_std_m", "nonneg"),
            ("bearing_std_rad", "nonneg"),
        ):
            value = _real(self, name, getattr(self, name))
            _raise_if(self, name, _f32_problem(value, kind))
            _set(self, name, value)
        if not isinstance(self.wants_map, bool | np.bool_):
            raise TypeError(f"Hello.wants_map must be a bool, got {self.wants_map!r}")
        _set(self, "wants_map", bool(self.wants_map))

    def pose_cov_matrix(self) -> np.ndarray:
        """The pose covariance as a symmetric (3, 3) array."""
        return cov_from_upper(self.pose_cov)


def cov_to_upper(cov: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """Unique entries ``(P11, P12, P13, P22, P23, P33)`` of a symmetric (3, 3) covariance."""
    p = np.asarray(cov, dtype=float)
    if p.shape != (3, 3):
        raise ValueError(f"covariance must have shape (3, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("covariance must be finite")
    if float(np.max(np.abs(p - p.T))) > 1e-9 * float(np.max(np.abs(p))):
        raise ValueError("covariance must be symmetric")
    return (
        float(p[0, 0]), float(p[0, 1]), float(p[0, 2]),
        float(p[1, 1]), float(p[1, 2]), float(p[2, 2]),
    )  # fmt: skip


def cov_from_upper(upper: Sequence[float]) -> np.ndarray:
    """Symmetric (3, 3) array from ``(P11, P12, P13, P22, P23, P33)``."""
    p11, p12, p13, p22, p23, p33 = (float(v) for v in upper)
    return np.array([[p11, p12, p13], [p12, p22, p23], [p13, p23, p33]])


@dataclass(frozen=True)
class PolyEntry:
    """One map polynomial (:mod:`slam_core.polynomial` conventions).

    ``p(ξ) = b3 (ξ−ξ_ref)³ + b2 (ξ−ξ_ref)² + b1 (ξ−ξ_ref) + c0`` on ``ξ ∈ [ξ_start, ξ_end]``,
    where ξ is x1 for an x1-variate (axis 0) landmark and x2 for an x2-variate (axis 1) one,
    all in the sender's start frame, metres.  Lower-degree polynomials carry zero leading
    coefficients.
    """

    landmark_id: int
    """Sender's stable landmark id, u32."""
    axis: int
    """0 = x1-variate, 1 = x2-variate."""
    xi_ref: float
    """Reference abscissa ξ_ref, metres."""
    shape: tuple[float, float, float]
    """Shape coefficients ``(b3, b2, b1)``, highest degree first (m⁻², m⁻¹, 1)."""
    c0: float
    """Position coefficient c0, metres."""
    domain: tuple[float, float]
    """``(ξ_start, ξ_end)`` with ξ_start <= ξ_end, metres."""
    c0_var: float
    """Variance of c0 in the sender's EKF, m² (>= 0)."""
    revision: int
    """Sender's revision counter modulo 2¹⁶ (u16): compare for inequality, not order."""
    origin: tuple[tuple[str, int], ...] = ()
    """Provenance: the (robot id, that robot's landmark id) pairs whose information this
    polynomial holds besides the sender's own landmark ``landmark_id``; distinct, at most
    :data:`MAX_ORIGINS_PER_ENTRY`.  Empty for a polynomial only the sender observed."""

    def __post_init__(self) -> None:
        _set(self, "landmark_id", _integer(self, "landmark_id", self.landmark_id, 32))
        _set(self, "origin", _origins(self, self.origin))
        axis = _integer(self, "axis", self.axis, 8)
        if axis not in (0, 1):
            raise ValueError(f"PolyEntry.axis must be 0 (x1-variate) or 1 (x2-variate), got {axis}")
        _set(self, "axis", axis)
        _set(self, "xi_ref", _real(self, "xi_ref", self.xi_ref))
        _raise_if(self, "xi_ref", _f32_problem(self.xi_ref, "finite"))
        shape = _reals(self, "shape", self.shape, DEGREE)
        for i, b in enumerate(shape):
            _raise_if(self, f"shape[{i}]", _f32_problem(b, "finite"))
        _set(self, "shape", shape)
        _set(self, "c0", _real(self, "c0", self.c0))
        _raise_if(self, "c0", _f32_problem(self.c0, "finite"))
        domain = _reals(self, "domain", self.domain, 2)
        for i, xi in enumerate(domain):
            _raise_if(self, f"domain[{i}]", _f32_problem(xi, "finite"))
        _raise_if(self, "domain", _domain_problem(_round32(domain[0]), _round32(domain[1])))
        _set(self, "domain", domain)
        _set(self, "c0_var", _real(self, "c0_var", self.c0_var))
        _raise_if(self, "c0_var", _f32_problem(self.c0_var, "nonneg"))
        _set(self, "revision", _integer(self, "revision", self.revision, 16))

    def coefficients(self) -> np.ndarray:
        """``[b3, b2, b1, c0]`` (numpy.polyval order, in powers of ξ − ξ_ref)."""
        return np.array([*self.shape, self.c0])


def _origins(owner: object, value: object) -> tuple[tuple[str, int], ...]:
    try:
        items = tuple(value)  # type: ignore[call-overload]
    except TypeError:
        raise TypeError(f"{type(owner).__name__}.origin must be a sequence") from None
    if len(items) > MAX_ORIGINS_PER_ENTRY:
        raise ValueError(f"{type(owner).__name__}.origin holds {len(items)} pairs, "
                         f"max {MAX_ORIGINS_PER_ENTRY}")
    out = []
    for i, pair in enumerate(items):
        if not isinstance(pair, tuple) or len(pair) != 2:
            raise TypeError(f"{type(owner).__name__}.origin[{i}] must be a (robot id, "
                            f"landmark id) pair, got {pair!r}")
        out.append((_text(owner, f"origin[{i}] robot id", pair[0]),
                    _integer(owner, f"origin[{i}] landmark id", pair[1], 32)))
    if len(set(out)) != len(out):
        raise ValueError(f"{type(owner).__name__}.origin repeats a pair")
    return tuple(out)


def _domain_problem(start: float, end: float) -> str | None:
    if start <= end:
        return None
    return f"start {start!r} must not exceed end {end!r}"


@dataclass(frozen=True)
class MapDelta:
    """Polynomials new or changed since the last rendezvous with the receiver, and removals.

    Coordinates are in the sender's start frame; the receiver maps them with the transform
    it derived from the ``Hello`` exchange of rendezvous ``rendezvous_id``.
    """

    sender_id: str
    seq: int
    """Sender's message sequence number, u32."""
    rendezvous_id: int
    """``seq`` of the receiver's ``Hello`` that opened the rendezvous this delta answers."""
    entries: tuple[PolyEntry, ...]
    """At most :data:`MAX_ENTRIES`, distinct ``landmark_id``."""
    removed: tuple[int, ...]
    """Landmark ids (u32) the sender removed; at most :data:`MAX_REMOVED`, distinct, none
    among ``entries``."""

    def __post_init__(self) -> None:
        _set(self, "sender_id", _text(self, "sender_id", self.sender_id))
        _set(self, "seq", _integer(self, "seq", self.seq, 32))
        _set(self, "rendezvous_id", _integer(self, "rendezvous_id", self.rendezvous_id, 32))
        entries = tuple(self.entries)
        if len(entries) > MAX_ENTRIES:
            raise ValueError(f"MapDelta holds {len(entries)} entries, max {MAX_ENTRIES}")
        for i, entry in enumerate(entries):
            if not isinstance(entry, PolyEntry):
                raise TypeError(f"MapDelta.entries[{i}] must be a PolyEntry, got {entry!r}")
        removed = tuple(
            _integer(self, f"removed[{i}]", v, 32) for i, v in enumerate(self.removed)
        )
        if len(removed) > MAX_REMOVED:
            raise ValueError(f"MapDelta removes {len(removed)} ids, max {MAX_REMOVED}")
        ids = [e.landmark_id for e in entries]
        _raise_if(self, "entries", _duplicate_problem(ids, "landmark id"))
        _raise_if(self, "removed", _duplicate_problem(removed, "removed id"))
        _raise_if(self, "removed", _overlap_problem(ids, removed))
        links = sum(len(e.origin) for e in entries)
        if links > MAX_ORIGIN_LINKS:
            raise ValueError(f"MapDelta carries {links} origin pairs, max {MAX_ORIGIN_LINKS}")
        robots = {robot for e in entries for robot, _ in e.origin}
        if len(robots) > MAX_ORIGIN_ROBOTS:
            raise ValueError(f"MapDelta names {len(robots)} origin robots, "
                             f"max {MAX_ORIGIN_ROBOTS}")
        _set(self, "entries", entries)
        _set(self, "removed", removed)


def _duplicate_problem(ids: Sequence[int], what: str) -> str | None:
    seen: set[int] = set()
    for value in ids:
        if value in seen:
            return f"repeat {what} {value}"
        seen.add(value)
    return None


def _overlap_problem(ids: Sequence[int], removed: Sequence[int]) -> str | None:
    both = set(ids).intersection(removed)
    return None if not both else f"id {min(both)} is both updated and removed"


@dataclass(frozen=True)
class Ack:
    """Receipt of a MapDelta."""

    sender_id: str
    acked_seq: int
    """``seq`` of the acknowledged message, u32."""
    applied: int
    """Entries plus removals the receiver applied, 0..:data:`MAX_APPLIED`."""
    deferred: tuple[int, ...] = ()
    """Landmark ids of the MapDelta's entries the receiver did not take this time but
    would take in a later delta (over its per-rendezvous budget): the sender sends them
    again.  Every other entry counts as delivered.  Non-empty: written as version 2."""

    def __post_init__(self) -> None:
        _set(self, "sender_id", _text(self, "sender_id", self.sender_id))
        _set(self, "acked_seq", _integer(self, "acked_seq", self.acked_seq, 32))
        applied = _integer(self, "applied", self.applied, 16)
        if applied > MAX_APPLIED:
            raise ValueError(f"Ack.applied must be <= {MAX_APPLIED}, got {applied}")
        _set(self, "applied", applied)
        if isinstance(self.deferred, str | bytes) or not isinstance(self.deferred, Sequence):
            raise TypeError(f"Ack.deferred must be a sequence of ids, got {self.deferred!r}")
        deferred = tuple(_integer(self, f"deferred[{i}]", v, 32)
                         for i, v in enumerate(self.deferred))
        if len(deferred) > MAX_ENTRIES:
            raise ValueError(f"Ack defers {len(deferred)} ids, max {MAX_ENTRIES}")
        _raise_if(self, "deferred", _duplicate_problem(deferred, "deferred id"))
        _set(self, "deferred", deferred)


Message: TypeAlias = Hello | MapDelta | Ack


# --- encoding ----------------------------------------------------------------------------------


def _pack_id(value: str) -> bytes:
    raw = value.encode("utf-8")
    return _U8.pack(len(raw)) + raw


def _pack_entry(entry: PolyEntry) -> bytes:
    flags = _ENTRY_FLAG_AXIS if entry.axis == 1 else 0
    return _ENTRY.pack(
        entry.landmark_id, entry.revision, flags, entry.xi_ref, *entry.shape, entry.c0,
        *entry.domain, entry.c0_var,
    )  # fmt: skip


def _pack_provenance(entries: Sequence[PolyEntry]) -> bytes:
    """The robot table (in order of first use) and the links, in entry then origin order."""
    robots: dict[str, int] = {}
    links = []
    for index, entry in enumerate(entries):
        for robot, landmark_id in entry.origin:
            links.append(_LINK.pack(index, robots.setdefault(robot, len(robots)), landmark_id))
    return b"".join([_U8.pack(len(robots)), *(_pack_id(r) for r in robots),
                     _U16.pack(len(links)), *links])


def encode(msg: Message) -> bytes:
    """The frame of one message.

    Parameters
    ----------
    msg : Hello | MapDelta | Ack
        Already validated by its constructor.

    Returns
    -------
    bytes
        ``magic | version | type | length | payload | CRC32``.
    """
    version = VERSION_1
    if isinstance(msg, Hello):
        kind = MessageType.HELLO
        flags = _HELLO_FLAG_WANTS_MAP if msg.wants_map else 0
        body = _HELLO_FIXED.pack(
            msg.seq, msg.step, msg.time_s, *msg.pose, *msg.pose_cov, msg.range_m,
            msg.bearing_rad, msg.range_std_m, msg.bearing_std_rad, flags,
        ) + _pack_id(msg.peer_id)  # fmt: skip
    elif isinstance(msg, MapDelta):
        kind = MessageType.MAP_DELTA
        parts = [_DELTA_FIXED.pack(msg.seq, msg.rendezvous_id, len(msg.entries), len(msg.removed))]
        parts.extend(_pack_entry(e) for e in msg.entries)
        parts.extend(_U32.pack(i) for i in msg.removed)
        if any(e.origin for e in msg.entries):
            parts.append(_pack_provenance(msg.entries))
            version = VERSION
        body = b"".join(parts)
    elif isinstance(msg, Ack):
        kind = MessageType.ACK
        body = _ACK_FIXED.pack(msg.acked_seq, msg.applied)
        if msg.deferred:
            body += _U16.pack(len(msg.deferred)) + b"".join(_U32.pack(i) for i in msg.deferred)
            version = VERSION
    else:
        raise TypeError(f"not a team message: {msg!r}")
    payload = _pack_id(msg.sender_id) + body
    # The u16 length cannot overflow: the largest MapDelta payload is ~44 kB.
    frame = _HEADER.pack(MAGIC, version, kind, len(payload)) + payload
    return frame + _CRC.pack(zlib.crc32(frame))


# --- decoding ------------------------------------------------------------------------------------


class _Reader:
    """Cursor over ``data[pos:end]`` that reports problems with absolute byte offsets."""

    def __init__(self, data: bytes, pos: int, end: int, version: int = VERSION_1) -> None:
        self.version = version
        self.data = data
        self.pos = pos
        self.end = end

    def take(self, layout: struct.Struct, what: str) -> tuple:
        start = self.pos
        if self.end - start < layout.size:
            raise WireFormatError(
                f"payload ends inside {what}: needs {layout.size} bytes, "
                f"{self.end - start} left",
                start,
            )
        self.pos = start + layout.size
        return layout.unpack_from(self.data, start)

    def text(self, what: str) -> str:
        start = self.pos
        (size,) = self.take(_U8, f"{what} length")
        if not 1 <= size <= MAX_ID_BYTES:
            raise WireFormatError(f"{what} length {size} outside 1..{MAX_ID_BYTES}", start)
        if self.end - self.pos < size:
            raise WireFormatError(
                f"payload ends inside {what}: needs {size} bytes, {self.end - self.pos} left",
                self.pos,
            )
        raw = self.data[self.pos : self.pos + size]
        try:
            value = raw.decode("utf-8")
        except UnicodeDecodeError as err:
            raise WireFormatError(f"{what} is not valid UTF-8 ({err.reason})",
                                  self.pos + err.start) from None
        problem = id_problem(value)
        if problem is not None:
            raise WireFormatError(f"{what} {problem}", self.pos)
        self.pos += size
        return value


def _check(problem: str | None, what: str, offset: int) -> None:
    if problem is not None:
        raise WireFormatError(f"{what} {problem}", offset)


def _check_f32(values: Sequence[float], names: Sequence[tuple[str, str]], offset: int) -> None:
    """Apply ``_f32_problem`` to consecutive float32 fields starting at ``offset``."""
    for i, (value, (name, kind)) in enumerate(zip(values, names, strict=True)):
        _check(_f32_problem(value, kind), name, offset + 4 * i)


def _decode_hello(reader: _Reader, sender_id: str) -> Hello:
    base = reader.pos
    (seq, step, time_s, *floats, flags) = reader.take(_HELLO_FIXED, "Hello fields")
    # Offsets inside _HELLO_FIXED: seq 0, step 4, time_s 8, floats from 16 (4 bytes each),
    # flags 68.
    _check(_f64_problem(time_s), "time_s", base + 8)
    pose, cov, det = floats[:3], floats[3:9], floats[9:]
    _check_f32(pose, (("pose x1", "finite"), ("pose x2", "finite"), ("pose theta", "angle")),
               base + 16)
    bad = _cov_problem(cov)
    if bad is not None:
        raise WireFormatError(f"pose_cov[{bad[0]}] {bad[1]}", base + 28 + 4 * bad[0])
    _check_f32(det, (("range_m", "positive"), ("bearing_rad", "angle"),
                     ("range_std_m", "nonneg"), ("bearing_std_rad", "nonneg")), base + 52)
    if flags & ~_HELLO_FLAG_WANTS_MAP:
        raise WireFormatError(f"reserved Hello flag bits set: 0x{flags:02x}", base + 68)
    peer_id = reader.text("peer id")
    return Hello(
        sender_id=sender_id, peer_id=peer_id, seq=seq, step=step, time_s=time_s,
        pose=tuple(pose), pose_cov=tuple(cov), range_m=det[0], bearing_rad=det[1],
        range_std_m=det[2], bearing_std_rad=det[3],
        wants_map=bool(flags & _HELLO_FLAG_WANTS_MAP),
    )  # fmt: skip


_ENTRY_FLOATS = (
    ("xi_ref", "finite"), ("b3", "finite"), ("b2", "finite"), ("b1", "finite"),
    ("c0", "finite"), ("xi_start", "finite"), ("xi_end", "finite"), ("c0_var", "nonneg"),
)  # fmt: skip


def _decode_entry(reader: _Reader, index: int) -> PolyEntry:
    base = reader.pos
    landmark_id, revision, flags, *floats = reader.take(_ENTRY, f"entry {index}")
    if flags & ~_ENTRY_FLAG_AXIS:
        raise WireFormatError(f"entry {index}: reserved flag bits set: 0x{flags:02x}", base + 6)
    names = tuple((f"entry {index}: {name}", kind) for name, kind in _ENTRY_FLOATS)
    _check_f32(floats, names, base + 7)
    xi_ref, b3, b2, b1, c0, xi_start, xi_end, c0_var = floats
    _check(_domain_problem(xi_start, xi_end), f"entry {index}: domain", base + 27)
    return PolyEntry(
        landmark_id=landmark_id, axis=flags & _ENTRY_FLAG_AXIS, xi_ref=xi_ref,
        shape=(b3, b2, b1), c0=c0, domain=(xi_start, xi_end), c0_var=c0_var,
        revision=revision,
    )  # fmt: skip


def _decode_map_delta(reader: _Reader, sender_id: str) -> MapDelta:
    base = reader.pos
    seq, rendezvous_id, n_entries, n_removed = reader.take(_DELTA_FIXED, "MapDelta fields")
    if n_entries > MAX_ENTRIES:
        raise WireFormatError(f"{n_entries} entries, max {MAX_ENTRIES}", base + 8)
    if n_removed > MAX_REMOVED:
        raise WireFormatError(f"{n_removed} removed ids, max {MAX_REMOVED}", base + 10)
    needed = n_entries * ENTRY_SIZE + n_removed * _U32.size
    left = reader.end - reader.pos
    # version 2: then the provenance section, at least its two counts
    if needed != left if reader.version == VERSION_1 else needed + 3 > left:
        raise WireFormatError(
            f"{n_entries} entries and {n_removed} removed ids need {needed} bytes"
            f"{' and a provenance section' if reader.version != VERSION_1 else ''}, "
            f"payload has {left}",
            base + 8,
        )
    entries = []
    seen: dict[int, int] = {}
    for index in range(n_entries):
        offset = reader.pos
        entry = _decode_entry(reader, index)
        if entry.landmark_id in seen:
            raise WireFormatError(
                f"entry {index} repeats landmark id {entry.landmark_id} of entry "
                f"{seen[entry.landmark_id]}",
                offset,
            )
        seen[entry.landmark_id] = index
        entries.append(entry)
    removed = _take_distinct_ids(reader, n_removed, "removed id", updated=seen)
    if reader.version != VERSION_1:
        origins = _decode_provenance(reader, n_entries)
        if not any(origins):
            raise WireFormatError("a version 2 MapDelta without provenance (write version 1)",
                                  2)
        entries = [replace(e, origin=tuple(o)) if o else e
                   for e, o in zip(entries, origins, strict=True)]
    return MapDelta(
        sender_id=sender_id, seq=seq, rendezvous_id=rendezvous_id, entries=tuple(entries),
        removed=tuple(removed),
    )


def _take_distinct_ids(reader: _Reader, count: int, what: str,
                       updated: dict[int, int] | None = None) -> list[int]:
    """``count`` u32 landmark ids, none repeated and (with ``updated``: id -> entry index)
    none that an entry of the same message updates."""
    ids: list[int] = []
    taken: set[int] = set()
    for index in range(count):
        offset = reader.pos
        (landmark_id,) = reader.take(_U32, f"{what} {index}")
        if landmark_id in taken:
            raise WireFormatError(f"{what} {index} repeats id {landmark_id}", offset)
        if updated is not None and landmark_id in updated:
            raise WireFormatError(
                f"{what} {index} ({landmark_id}) is also updated by entry "
                f"{updated[landmark_id]}",
                offset,
            )
        taken.add(landmark_id)
        ids.append(landmark_id)
    return ids


def _decode_provenance(reader: _Reader, n_entries: int) -> list[list[tuple[str, int]]]:
    """Per entry its origin pairs; the section must be in the canonical order of
    :func:`_pack_provenance` (so that ``encode(decode(b)) == b``)."""
    start = reader.pos
    (n_robots,) = reader.take(_U8, "origin robot count")
    if n_robots > MAX_ORIGIN_ROBOTS:
        raise WireFormatError(f"{n_robots} origin robots, max {MAX_ORIGIN_ROBOTS}", start)
    robots = []
    for i in range(n_robots):
        offset = reader.pos
        robot = reader.text(f"origin robot {i}")
        if robot in robots:
            raise WireFormatError(f"origin robot {i} repeats {robot!r}", offset)
        robots.append(robot)
    offset = reader.pos
    (n_links,) = reader.take(_U16, "origin link count")
    if n_links > MAX_ORIGIN_LINKS:
        raise WireFormatError(f"{n_links} origin links, max {MAX_ORIGIN_LINKS}", offset)
    if reader.end - reader.pos != n_links * _LINK.size:
        raise WireFormatError(f"{n_links} origin links need {n_links * _LINK.size} bytes, "
                              f"{reader.end - reader.pos} left", offset)
    out: list[list[tuple[str, int]]] = [[] for _ in range(n_entries)]
    used = 0
    last_entry = 0
    for i in range(n_links):
        offset = reader.pos
        entry, robot, landmark_id = reader.take(_LINK, f"origin link {i}")
        if entry >= n_entries or entry < last_entry:
            raise WireFormatError(f"origin link {i}: entry {entry} out of order or range", offset)
        if robot > used or robot >= n_robots:
            raise WireFormatError(f"origin link {i}: robot index {robot} not in first-use "
                                  f"order or range", offset + 2)
        if (robots[robot], landmark_id) in out[entry]:
            raise WireFormatError(f"origin link {i} repeats a pair of entry {entry}", offset)
        if len(out[entry]) >= MAX_ORIGINS_PER_ENTRY:
            raise WireFormatError(f"entry {entry} has more than {MAX_ORIGINS_PER_ENTRY} "
                                  f"origins", offset)
        used = max(used, robot + 1)
        last_entry = entry
        out[entry].append((robots[robot], landmark_id))
    if used != n_robots:
        raise WireFormatError(f"{n_robots - used} origin robots no link uses", start)
    return out


def _decode_ack(reader: _Reader, sender_id: str) -> Ack:
    base = reader.pos
    acked_seq, applied = reader.take(_ACK_FIXED, "Ack fields")
    if applied > MAX_APPLIED:
        raise WireFormatError(f"applied count {applied} exceeds {MAX_APPLIED}", base + 4)
    deferred: list[int] = []
    if reader.version != VERSION_1:
        offset = reader.pos
        (count,) = reader.take(_U16, "deferred count")
        if not 1 <= count <= MAX_ENTRIES:
            raise WireFormatError(f"deferred count {count} outside 1..{MAX_ENTRIES} in a "
                                  f"version 2 Ack (none: write version 1)", offset)
        deferred = _take_distinct_ids(reader, count, "deferred id")
    return Ack(sender_id=sender_id, acked_seq=acked_seq, applied=applied,
               deferred=tuple(deferred))


_DECODERS: dict[int, Callable[[_Reader, str], Message]] = {
    MessageType.HELLO: _decode_hello,
    MessageType.MAP_DELTA: _decode_map_delta,
    MessageType.ACK: _decode_ack,
}


def decode(data: bytes | bytearray | memoryview) -> Message:
    """The message carried by exactly one frame.

    Parameters
    ----------
    data : bytes-like
        One whole frame, nothing before or after it.

    Returns
    -------
    Hello | MapDelta | Ack

    Raises
    ------
    WireFormatError
        For any malformed input; ``.offset`` is the byte where the problem was found.
    TypeError
        When ``data`` is not bytes-like.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise TypeError(f"decode needs bytes, got {type(data).__name__}")
    buf = bytes(data)
    size = len(buf)
    if size < FRAME_OVERHEAD:
        raise WireFormatError(f"frame too short: {size} bytes, minimum {FRAME_OVERHEAD}", size)
    magic, version, kind, length = _HEADER.unpack_from(buf, 0)
    if magic != MAGIC:
        raise WireFormatError(f"bad magic {magic!r}, expected {MAGIC!r}", 0)
    if version not in (VERSION_1, VERSION):
        raise WireFormatError(f"unsupported version {version}, this decoder reads "
                              f"{VERSION_1} and {VERSION}", 2)
    expected = FRAME_OVERHEAD + length
    if size < expected:
        raise WireFormatError(
            f"truncated frame: payload length {length} needs {expected} bytes, got {size}", size
        )
    if size > expected:
        raise WireFormatError(
            f"{size - expected} trailing bytes after the frame (payload length {length})",
            expected,
        )
    crc_at = HEADER_SIZE + length
    (stored,) = _CRC.unpack_from(buf, crc_at)
    computed = zlib.crc32(memoryview(buf)[:crc_at])
    if stored != computed:
        raise WireFormatError(f"bad CRC32 0x{stored:08x}, computed 0x{computed:08x}", crc_at)
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise WireFormatError(f"unknown message type {kind}", 3)
    if version != VERSION_1 and kind not in (MessageType.MAP_DELTA, MessageType.ACK):
        raise WireFormatError(f"version {version} is only for a MapDelta with provenance "
                              f"or an Ack with deferred ids", 2)
    reader = _Reader(buf, HEADER_SIZE, crc_at, version)
    sender_id = reader.text("sender id")
    try:
        msg = decoder(reader, sender_id)
    except (ValueError, TypeError) as err:
        if isinstance(err, WireFormatError):
            raise
        # Unreachable while the decoder checks every constructor rule; kept as a backstop
        # so that a rule added to a constructor alone still surfaces as WireFormatError.
        raise WireFormatError(f"invalid {MessageType(kind).name} message: {err}",
                              HEADER_SIZE) from err
    if reader.pos != crc_at:
        raise WireFormatError(f"{crc_at - reader.pos} unread bytes at the end of the payload",
                              reader.pos)
    return msg
