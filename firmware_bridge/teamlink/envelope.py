"""The authenticated envelope around every team-link message (docs/team-link.md).

All integers little-endian, no padding::

    0        2   magic "PT"
    2        1   version (1)
    3        1   kind: 1 team-wire frame (docs/wire-format.md), 2 detection (JSON)
    4        1   t = team name length, 1..32
    5        t   team name, ASCII
    5+t      1   n = sender id length, 1..16
    6+t      n   sender id, ASCII
    A=6+t+n  8   epoch u64: the sending link's start time, microseconds since the Unix epoch
    A+8      8   seq u64: 1, 2, 3, ... within the epoch
    A+16     8   time u64: sender's wall clock when sealing, microseconds since the Unix epoch
    A+24     4   L = payload length u32, <= MAX_PAYLOAD
    A+28     L   payload
    A+28+L  32   tag: HMAC-SHA256(team key, u16 len(K) | K | bytes 0 .. A+27+L)

``K`` is the Zenoh key expression the message is published on (UTF-8): it is covered by
the tag but not carried, so a captured message moved to another key expression (another
topic, another addressee) no longer verifies.

Receivers check, in this order: structure (``MALFORMED``), team name (``WRONG_TEAM``),
tag (``BAD_TAG``), then -- in :class:`ReplayGuard` -- that (epoch, seq) is new
(``REPLAY``).  :func:`open_envelope` raises :class:`EnvelopeError` with the reason; it
never raises anything else for any input bytes.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
from dataclasses import dataclass
from enum import IntEnum

from firmware_bridge.teamlink.config import TEAM_RE, valid_robot_id
from firmware_bridge.teamlink.errors import DropReason, EnvelopeError

MAGIC = b"PT"
VERSION = 1
TAG_SIZE = 32
#: Largest payload carried: a team-wire frame is at most 44 081 bytes (docs/wire-format.md).
MAX_PAYLOAD = 65_536
_FIXED = struct.Struct("<QQQI")  # epoch, seq, time_us, payload length
_KEY_LEN = struct.Struct("<H")
#: Envelope bytes around the payload, without the two names.
OVERHEAD = 2 + 1 + 1 + 1 + 1 + _FIXED.size + TAG_SIZE  # 66
_U64_MAX = (1 << 64) - 1


class Kind(IntEnum):
    """The envelope's kind byte: what the payload is."""

    WIRE = 1
    """A team-wire frame (Hello, MapDelta, Ack), docs/wire-format.md."""
    DETECTION = 2
    """A detection, UTF-8 JSON (:mod:`firmware_bridge.teamlink.detection`)."""


@dataclass(frozen=True)
class Envelope:
    """A verified envelope (only :func:`open_envelope` returns one)."""

    kind: Kind
    team: str
    sender: str
    epoch: int
    """Sender link's start, µs since the Unix epoch: a new value means a new process."""
    seq: int
    """1, 2, ... per epoch."""
    time_us: int
    """Sender's wall clock when sealing, µs since the Unix epoch."""
    payload: bytes
    size: int
    """Envelope length in bytes."""


def _tag(key: bytes, key_expr: str, signed: bytes) -> bytes:
    ke = key_expr.encode("utf-8")
    # tag = HMAC-SHA256(key, u16 len(K) | K | header and payload)
    mac = hmac.new(key, _KEY_LEN.pack(len(ke)), hashlib.sha256)
    mac.update(ke)
    mac.update(signed)
    return mac.digest()


def seal(key: bytes, key_expr: str, kind: Kind, team: str, sender: str, epoch: int, seq: int,
         time_us: int, payload: bytes) -> bytes:
    """The envelope bytes of ``payload`` published on ``key_expr``.

    Raises ``ValueError`` for names, counters or a payload the format cannot carry.
    """
    if not TEAM_RE.fullmatch(team) or not valid_robot_id(sender):
        raise ValueError(f"invalid team {team!r} or sender {sender!r}")
    for name, value in (("epoch", epoch), ("seq", seq), ("time_us", time_us)):
        if not 0 <= value <= _U64_MAX:
            raise ValueError(f"{name} must fit in u64, got {value}")
    if seq < 1:
        raise ValueError(f"seq starts at 1, got {seq}")
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    if len(key_expr.encode("utf-8")) > 0xFFFF:
        raise ValueError("key expression too long")
    t, s = team.encode("ascii"), sender.encode("ascii")
    signed = b"".join((MAGIC, bytes((VERSION, int(kind), len(t))), t, bytes((len(s),)), s,
                       _FIXED.pack(epoch, seq, time_us, len(payload)), payload))
    return signed + _tag(key, key_expr, signed)


def _name(data: bytes, pos: int, what: str, max_len: int) -> tuple[str, int]:
    if pos >= len(data):
        raise EnvelopeError(DropReason.MALFORMED, f"envelope ends before the {what}")
    size = data[pos]
    raw = data[pos + 1:pos + 1 + size]
    if not 1 <= size <= max_len or len(raw) != size:
        raise EnvelopeError(DropReason.MALFORMED, f"{what} length {size} invalid at byte {pos}")
    try:
        return raw.decode("ascii"), pos + 1 + size
    except UnicodeDecodeError:
        raise EnvelopeError(DropReason.MALFORMED, f"{what} is not ASCII") from None


def open_envelope(data: bytes, key_expr: str, key: bytes, team: str) -> Envelope:
    """Verify and unpack one envelope received on ``key_expr``.

    Raises
    ------
    EnvelopeError
        ``MALFORMED``, ``WRONG_TEAM`` or ``BAD_TAG``; replays are judged by
        :class:`ReplayGuard`, which needs the sender's history.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise EnvelopeError(DropReason.MALFORMED, f"payload of type {type(data).__name__}")
    data = bytes(data)
    if len(data) < OVERHEAD + 2:
        raise EnvelopeError(DropReason.MALFORMED, f"{len(data)} bytes: too short for an envelope")
    if data[:2] != MAGIC:
        raise EnvelopeError(DropReason.MALFORMED, "bad magic")
    if data[2] != VERSION:
        raise EnvelopeError(DropReason.MALFORMED, f"unsupported envelope version {data[2]}")
    try:
        kind = Kind(data[3])
    except ValueError:
        raise EnvelopeError(DropReason.MALFORMED, f"unknown kind {data[3]}") from None
    env_team, pos = _name(data, 4, "team name", 32)
    sender, pos = _name(data, pos, "sender id", 16)
    if not TEAM_RE.fullmatch(env_team) or not valid_robot_id(sender):
        raise EnvelopeError(DropReason.MALFORMED, "team name or sender id has invalid characters")
    if len(data) < pos + _FIXED.size:
        raise EnvelopeError(DropReason.MALFORMED, "envelope ends inside the counters")
    epoch, seq, time_us, length = _FIXED.unpack_from(data, pos)
    pos += _FIXED.size
    if length > MAX_PAYLOAD or len(data) != pos + length + TAG_SIZE:
        raise EnvelopeError(DropReason.MALFORMED, f"payload length {length} disagrees with "
                                                  f"the envelope size {len(data)}")
    if env_team != team:
        raise EnvelopeError(DropReason.WRONG_TEAM, f"envelope of team {env_team!r}")
    signed, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
    if not hmac.compare_digest(tag, _tag(key, key_expr, signed)):
        raise EnvelopeError(DropReason.BAD_TAG, f"tag does not verify (sender {sender!r})")
    if seq < 1:
        raise EnvelopeError(DropReason.MALFORMED, "seq 0")
    return Envelope(kind=kind, team=env_team, sender=sender, epoch=epoch, seq=seq,
                    time_us=time_us, payload=data[pos:pos + length], size=len(data))


@dataclass
class _SenderState:
    epoch: int
    highest: int
    """Highest seq accepted in this epoch."""
    seen: int
    """Bit i set: seq ``highest - i`` accepted."""


class ReplayGuard:
    """Anti-replay state per sender: a sliding window over (epoch, seq), RFC 4303 style.

    A message is new when its epoch is newer than the sender's last accepted epoch (the
    sender restarted), or, in the same epoch, when its seq is above the highest accepted or
    within ``window`` below it and not yet seen.  Older epochs are replays.  The state
    lives in memory only: a restarted receiver accepts the first authentic message of each
    sender again (docs/team-link.md, "Replay protection").  Not thread-safe (the link
    holds its lock).
    """

    def __init__(self, window: int = 64) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.window = window
        self._senders: dict[str, _SenderState] = {}

    def check(self, sender: str, epoch: int, seq: int) -> None:
        """``EnvelopeError(REPLAY)`` unless (epoch, seq) is new for ``sender``."""
        state = self._senders.get(sender)
        if state is None or epoch > state.epoch:
            return
        if epoch < state.epoch:
            raise EnvelopeError(DropReason.REPLAY, f"{sender}: epoch {epoch} older than "
                                                   f"{state.epoch}")
        if seq > state.highest:
            return
        behind = state.highest - seq
        if behind >= self.window:
            raise EnvelopeError(DropReason.REPLAY, f"{sender}: seq {seq} is {behind} behind "
                                                   f"{state.highest}, outside the window")
        if state.seen >> behind & 1:
            raise EnvelopeError(DropReason.REPLAY, f"{sender}: seq {seq} already accepted")

    def accept(self, sender: str, epoch: int, seq: int) -> None:
        """Record (epoch, seq) as accepted; call only after :meth:`check` passed."""
        state = self._senders.get(sender)
        if state is None or epoch > state.epoch:
            self._senders[sender] = _SenderState(epoch=epoch, highest=seq, seen=1)
        elif seq > state.highest:
            shift = seq - state.highest
            state.seen = ((state.seen << shift) | 1) & ((1 << self.window) - 1)
            state.highest = seq
        else:
            state.seen |= 1 << (state.highest - seq)

    def last(self, sender: str) -> tuple[int, int] | None:
        """(epoch, highest seq) accepted from ``sender``, or None."""
        state = self._senders.get(sender)
        return None if state is None else (state.epoch, state.highest)
