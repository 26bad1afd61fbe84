"""Wire format: round trips, sizes, rejection of malformed frames, fuzzing, the doc's dump."""

from __future__ import annotations

import dataclasses
import math
import pickle
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from slam_core.errors import PolyslamError
from slam_core.team.wire import (
    ENTRY_SIZE,
    FRAME_OVERHEAD,
    MAX_ENTRIES,
    MAX_ID_BYTES,
    MAX_REMOVED,
    Ack,
    Hello,
    MapDelta,
    MessageType,
    PolyEntry,
    WireFormatError,
    cov_from_upper,
    cov_to_upper,
    decode,
    encode,
)

# Deterministic (seeded) property tests that write nothing to the repo.
PROPERTY = settings(max_examples=200, deadline=None, derandomize=True, database=None)
FUZZ = settings(max_examples=400, deadline=None, derandomize=True, database=None)

DOC = Path(__file__).resolve().parents[1] / "docs" / "wire-format.md"


def round32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def frame(kind: int, payload: bytes, version: int = 1, magic: bytes = b"PS") -> bytes:
    """Independent reference framing with a correct CRC (for crafting bad payloads)."""
    head = struct.pack("<2sBBH", magic, version, kind, len(payload)) + payload
    return head + struct.pack("<I", zlib.crc32(head))


def refit_crc(data: bytes) -> bytes:
    """``data`` with its last four bytes replaced by the CRC32 of the rest."""
    return data[:-4] + struct.pack("<I", zlib.crc32(data[:-4]))


def pid(text: str) -> bytes:
    raw = text.encode()
    return bytes([len(raw)]) + raw


# --- example messages ---------------------------------------------------------------------

HELLO = Hello(
    sender_id="r2", peer_id="r3", seq=7, step=120, time_s=120.0, pose=(1.5, -0.25, 0.5),
    pose_cov=cov_to_upper(np.array([[4e-4, 1e-5, 2e-5], [1e-5, 3e-4, -1e-5],
                                    [2e-5, -1e-5, 1e-4]])),
    range_m=0.75, bearing_rad=-1.0, range_std_m=0.02, bearing_std_rad=0.035, wants_map=True,
)  # fmt: skip
ENTRY = PolyEntry(
    landmark_id=4, axis=1, xi_ref=0.625, shape=(0.125, -0.5, 0.25), c0=2.0,
    domain=(0.0, 1.25), c0_var=4e-4, revision=2,
)  # fmt: skip
DELTA = MapDelta(sender_id="r3", seq=11, rendezvous_id=7, entries=(ENTRY,), removed=(9,))
ACK = Ack(sender_id="r2", acked_seq=11, applied=2)


# --- strategies ---------------------------------------------------------------------------

robot_ids = st.text(
    st.characters(codec="utf-8", categories=("L", "M", "N", "P", "S")), min_size=1, max_size=16
).filter(lambda s: s.isprintable() and len(s.encode()) <= MAX_ID_BYTES)
u32 = st.integers(0, 2**32 - 1)
f32_finite = st.floats(-1e6, 1e6, width=32) | st.floats(-3e38, 3e38)
angles = st.floats(-math.pi, math.pi)
nonneg = st.floats(0.0, 1e3)


@st.composite
def covariances(draw) -> tuple[float, ...]:
    a = np.array(draw(st.lists(st.floats(-1.0, 1.0), min_size=9, max_size=9))).reshape(3, 3)
    return cov_to_upper(a @ a.T)


@st.composite
def hellos(draw) -> Hello:
    return Hello(
        sender_id=draw(robot_ids), peer_id=draw(robot_ids), seq=draw(u32), step=draw(u32),
        time_s=draw(st.floats(-1e12, 1e12)),
        pose=(draw(f32_finite), draw(f32_finite), draw(angles)), pose_cov=draw(covariances()),
        range_m=draw(st.floats(1e-3, 1e3)), bearing_rad=draw(angles),
        range_std_m=draw(nonneg), bearing_std_rad=draw(nonneg), wants_map=draw(st.booleans()),
    )  # fmt: skip


@st.composite
def entries(draw, landmark_id: int | None = None) -> PolyEntry:
    lo, hi = sorted((draw(st.floats(-100, 100)), draw(st.floats(-100, 100))))
    return PolyEntry(
        landmark_id=draw(u32) if landmark_id is None else landmark_id,
        axis=draw(st.sampled_from((0, 1))), xi_ref=0.5 * (lo + hi),
        shape=(draw(f32_finite), draw(f32_finite), draw(f32_finite)), c0=draw(f32_finite),
        domain=(lo, hi), c0_var=draw(nonneg), revision=draw(st.integers(0, 2**16 - 1)),
    )  # fmt: skip


@st.composite
def map_deltas(draw, max_entries: int = 12) -> MapDelta:
    ids = draw(st.lists(u32, unique=True, max_size=max_entries + 6))
    split = draw(st.integers(0, min(len(ids), max_entries)))
    return MapDelta(
        sender_id=draw(robot_ids), seq=draw(u32), rendezvous_id=draw(u32),
        entries=tuple(draw(entries(i)) for i in ids[:split]), removed=tuple(ids[split:]),
    )  # fmt: skip


acks = st.builds(Ack, sender_id=robot_ids, acked_seq=u32, applied=st.integers(0, 2048),
                 deferred=st.lists(u32, max_size=8, unique=True).map(tuple))
messages = hellos() | map_deltas() | acks


def rounded(msg):
    """``msg`` with every float32 field rounded to float32 (what the wire carries)."""
    if isinstance(msg, Hello):
        return dataclasses.replace(
            msg, pose=tuple(map(round32, msg.pose)), pose_cov=tuple(map(round32, msg.pose_cov)),
            range_m=round32(msg.range_m), bearing_rad=round32(msg.bearing_rad),
            range_std_m=round32(msg.range_std_m), bearing_std_rad=round32(msg.bearing_std_rad),
        )  # fmt: skip
    if isinstance(msg, MapDelta):
        return dataclasses.replace(msg, entries=tuple(
            dataclasses.replace(
                e, xi_ref=round32(e.xi_ref), shape=tuple(map(round32, e.shape)),
                c0=round32(e.c0), domain=tuple(map(round32, e.domain)),
                c0_var=round32(e.c0_var),
            ) for e in msg.entries
        ))  # fmt: skip
    return msg


# --- round trips --------------------------------------------------------------------------


def floats_of(value) -> list[float]:
    """Every float field of a message, recursively, in field order."""
    if isinstance(value, float):
        return [value]
    if dataclasses.is_dataclass(value):
        value = [getattr(value, f.name) for f in dataclasses.fields(value)]
    if isinstance(value, list | tuple):
        return [x for v in value for x in floats_of(v)]
    return []


@PROPERTY
@given(msg=messages)
def test_round_trip_equals_float32_rounded_message(msg):
    data = encode(msg)
    back = decode(data)
    assert back == rounded(msg)
    # Within float32 rounding of the original: relative 2⁻²⁴, absolute half a subnormal.
    got, want = np.array(floats_of(back)), np.array(floats_of(msg))
    assert np.all(np.abs(got - want) <= 2.0**-24 * np.abs(want) + 1e-45)
    # The encoding is canonical: a decoded message re-encodes to the same bytes.
    assert encode(back) == data


def test_an_ack_with_deferred_ids_is_version_2_and_one_without_stays_version_1():
    deferred = Ack(sender_id="r2", acked_seq=11, applied=2, deferred=(40, 7))
    data = encode(deferred)
    assert data[2] == 2 and data[6:-4] == pid("r2") + struct.pack("<IHHII", 11, 2, 2, 40, 7)
    assert decode(data) == deferred
    assert encode(ACK)[2] == 1 and decode(encode(ACK)).deferred == ()
    with pytest.raises(ValueError):
        Ack(sender_id="r2", acked_seq=1, applied=0, deferred=(3, 3))
    with pytest.raises(TypeError):
        Ack(sender_id="r2", acked_seq=1, applied=0, deferred="12")


def test_examples_round_trip_and_helpers():
    for msg in (HELLO, DELTA, ACK):
        assert decode(encode(msg)) == rounded(msg)
    np.testing.assert_array_equal(cov_from_upper(HELLO.pose_cov), HELLO.pose_cov_matrix())
    assert HELLO.pose_cov_matrix()[1, 2] == HELLO.pose_cov_matrix()[2, 1] == -1e-5
    np.testing.assert_array_equal(ENTRY.coefficients(), [0.125, -0.5, 0.25, 2.0])


def test_decode_accepts_bytearray_and_memoryview_without_mutating():
    data = bytearray(encode(DELTA))
    before = bytes(data)
    assert decode(data) == decode(memoryview(data)) == rounded(DELTA)
    assert bytes(data) == before
    with pytest.raises(TypeError):
        decode("PS")  # type: ignore[arg-type]


def test_numpy_scalars_are_coerced():
    entry = PolyEntry(
        landmark_id=np.uint32(3), axis=np.int8(0), xi_ref=np.float64(0.5),
        shape=np.zeros(3), c0=np.float32(1.0), domain=np.array([0.0, 1.0]),
        c0_var=np.float64(2.0**-10), revision=np.int64(7),
    )  # fmt: skip
    assert type(entry.landmark_id) is int and type(entry.c0) is float
    assert entry.shape == (0.0, 0.0, 0.0) and entry.domain == (0.0, 1.0)
    assert decode(encode(MapDelta("r1", 1, 1, [entry], []))).entries == (entry,)


# --- sizes --------------------------------------------------------------------------------


def test_sizes():
    assert FRAME_OVERHEAD == 10
    assert ENTRY_SIZE == 39
    # Hello: frame 10 + ids (1 + n each) + 69 fixed bytes.
    assert len(encode(HELLO)) == 10 + 3 + 3 + 69 == 85
    # Ack: frame 10 + id + 6.
    assert len(encode(ACK)) == 10 + 3 + 6 == 19
    # MapDelta: frame 10 + id + 12 + 39 per entry + 4 per removed id.
    assert len(encode(DELTA)) == 10 + 3 + 12 + 39 + 4


def test_forty_landmark_map_is_well_under_two_kilobytes():
    full = MapDelta(
        sender_id="khepera-03", seq=1, rendezvous_id=1,
        entries=tuple(dataclasses.replace(ENTRY, landmark_id=i) for i in range(40)), removed=(),
    )  # fmt: skip
    size = len(encode(full))
    assert size == 10 + 11 + 12 + 40 * 39 == 1593
    assert size < 2048


def test_largest_map_delta_fits_the_length_field():
    biggest = MapDelta(
        sender_id="x" * MAX_ID_BYTES, seq=2**32 - 1, rendezvous_id=2**32 - 1,
        entries=tuple(dataclasses.replace(ENTRY, landmark_id=i) for i in range(MAX_ENTRIES)),
        removed=tuple(range(MAX_ENTRIES, MAX_ENTRIES + MAX_REMOVED)),
    )  # fmt: skip
    data = encode(biggest)
    assert len(data) - FRAME_OVERHEAD < 2**16
    assert decode(data) == rounded(biggest)


# --- construction / encoder validation ---------------------------------------------------


@pytest.mark.parametrize(
    ("changes", "error"),
    [
        ({"sender_id": ""}, ValueError),
        ({"sender_id": "x" * 17}, ValueError),
        ({"sender_id": "é" * 9}, ValueError),  # 18 bytes of UTF-8
        ({"sender_id": "r\n2"}, ValueError),
        ({"sender_id": "\ud800"}, ValueError),
        ({"sender_id": 2}, TypeError),
        ({"seq": -1}, ValueError),
        ({"seq": 2**32}, ValueError),
        ({"seq": 1.0}, TypeError),
        ({"step": True}, TypeError),
        ({"time_s": math.inf}, ValueError),
        ({"pose": (0.0, math.nan, 0.0)}, ValueError),
        ({"pose": (1e39, 0.0, 0.0)}, ValueError),
        ({"pose": (0.0, 0.0, 4.0)}, ValueError),
        ({"pose": (0.0, 0.0)}, ValueError),
        ({"pose_cov": (-1.0, 0, 0, 1, 0, 1)}, ValueError),
        ({"pose_cov": (1.0, 2.0, 0, 1, 0, 1)}, ValueError),
        ({"range_m": 0.0}, ValueError),
        ({"range_m": 1e-50}, ValueError),  # positive, but 0 as float32
        ({"bearing_rad": -3.2}, ValueError),
        ({"range_std_m": -0.1}, ValueError),
        ({"bearing_std_rad": math.nan}, ValueError),
        ({"wants_map": 1}, TypeError),
    ],
)
def test_invalid_hello_cannot_be_built(changes, error):
    with pytest.raises(error):
        dataclasses.replace(HELLO, **changes)


@pytest.mark.parametrize(
    ("changes", "error"),
    [
        ({"landmark_id": 2**32}, ValueError),
        ({"axis": 2}, ValueError),
        ({"xi_ref": math.inf}, ValueError),
        ({"shape": (0.0, 0.0)}, ValueError),
        ({"shape": (0.0, 0.0, 0.0, 0.0)}, ValueError),
        ({"c0": math.nan}, ValueError),
        ({"domain": (1.0, 0.5)}, ValueError),
        ({"c0_var": -1e-9}, ValueError),
        ({"revision": 2**16}, ValueError),
        ({"shape": "abc"}, TypeError),
    ],
)
def test_invalid_entry_cannot_be_built(changes, error):
    with pytest.raises(error):
        dataclasses.replace(ENTRY, **changes)


def test_invalid_map_delta_and_ack_cannot_be_built():
    with pytest.raises(ValueError, match="repeat"):
        MapDelta("r1", 1, 1, (ENTRY, ENTRY), ())
    with pytest.raises(ValueError, match="repeat"):
        MapDelta("r1", 1, 1, (), (3, 3))
    with pytest.raises(ValueError, match="both updated and removed"):
        MapDelta("r1", 1, 1, (ENTRY,), (ENTRY.landmark_id,))
    with pytest.raises(ValueError, match="max"):
        MapDelta("r1", 1, 1, (), tuple(range(MAX_REMOVED + 1)))
    with pytest.raises(TypeError):
        MapDelta("r1", 1, 1, ("entry",), ())
    with pytest.raises(ValueError):
        Ack("r1", 1, 2049)
    with pytest.raises(TypeError):
        encode("hello")  # type: ignore[arg-type]


def test_cov_to_upper_rejects_bad_matrices():
    with pytest.raises(ValueError):
        cov_to_upper(np.eye(2))
    with pytest.raises(ValueError):
        cov_to_upper(np.array([[1.0, 0.5, 0], [0, 1, 0], [0, 0, 1]]))
    with pytest.raises(ValueError):
        cov_to_upper(np.full((3, 3), np.nan))


# --- decoder: each rejection, with its offset ---------------------------------------------


def hello_payload(**overrides) -> bytes:
    """A Hello payload built field by field, independent of the encoder."""
    f = {
        "sender": pid("r2"), "seq": 7, "step": 120, "time": 120.0, "pose": (1.5, -0.25, 0.5),
        "cov": (4e-4, 0.0, 0.0, 3e-4, 0.0, 1e-4), "det": (0.75, -1.0, 0.02, 0.035),
        "flags": 1, "peer": pid("r3"),
    }  # fmt: skip
    f.update(overrides)
    return (
        f["sender"] + struct.pack("<IId", f["seq"], f["step"], f["time"])
        + struct.pack("<3f", *f["pose"]) + struct.pack("<6f", *f["cov"])
        + struct.pack("<4f", *f["det"]) + bytes([f["flags"]]) + f["peer"]
    )  # fmt: skip


def entry_bytes(landmark_id=4, revision=2, flags=1, floats=(0.625, 0.125, -0.5, 0.25, 2.0,
                                                            0.0, 1.25, 4e-4)) -> bytes:
    return struct.pack("<IHB8f", landmark_id, revision, flags, *floats)


def delta_payload(entries_raw=None, removed=(9,), n_entries=None, n_removed=None) -> bytes:
    entries_raw = (entry_bytes(),) if entries_raw is None else entries_raw
    n_e = len(entries_raw) if n_entries is None else n_entries
    n_r = len(removed) if n_removed is None else n_removed
    return (
        pid("r3") + struct.pack("<IIHH", 11, 7, n_e, n_r) + b"".join(entries_raw)
        + b"".join(struct.pack("<I", i) for i in removed)
    )  # fmt: skip


def test_reference_payloads_match_the_encoder():
    assert (MessageType.HELLO, MessageType.MAP_DELTA, MessageType.ACK) == (1, 2, 3)
    assert frame(1, hello_payload()) == encode(dataclasses.replace(
        HELLO, pose_cov=(4e-4, 0.0, 0.0, 3e-4, 0.0, 1e-4)))  # fmt: skip
    assert frame(2, delta_payload()) == encode(DELTA)
    assert frame(3, pid("r2") + struct.pack("<IH", 11, 2)) == encode(ACK)


NAN = math.nan
# Offsets: header 6 bytes, sender id "r2"/"r3" 3 bytes, so the body starts at byte 9.
BAD_FRAMES = {
    "empty": (b"", "too short", 0),
    "short": (b"PS\x01\x03\x00", "too short", 5),
    "magic": (b"PX" + encode(ACK)[2:], "magic", 0),
    "version": (frame(1, hello_payload(), version=2), "version", 2),
    "version 3": (frame(3, pid("r2") + struct.pack("<IH", 1, 1), version=3), "version", 2),
    "truncated": (encode(ACK)[:-1], "truncated", 18),
    "trailing": (encode(ACK) + b"\x00", "trailing", 19),
    "crc": (encode(ACK)[:-1] + bytes([encode(ACK)[-1] ^ 0x80]), "CRC", 15),
    "type 0": (frame(0, pid("r2") + struct.pack("<IH", 1, 1)), "unknown message type", 3),
    "type 9": (frame(9, b""), "unknown message type", 3),
    "empty payload": (frame(3, b""), "sender id length", 6),
    "id length 0": (frame(3, b"\x00" + struct.pack("<IH", 1, 1)), "length 0", 6),
    "id length 17": (frame(3, b"\x11" + b"a" * 17 + struct.pack("<IH", 1, 1)), "length 17", 6),
    "id past end": (frame(3, b"\x05ab"), "inside sender id", 7),
    "id utf-8": (frame(3, b"\x02\xc3\x28" + struct.pack("<IH", 1, 1)), "UTF-8", 7),
    "id control": (frame(3, b"\x02a\x07" + struct.pack("<IH", 1, 1)), "printable", 7),
    "ack short": (frame(3, pid("r2") + b"\x01\x00\x00"), "inside Ack fields", 9),
    "ack extra": (frame(3, pid("r2") + struct.pack("<IH", 1, 1) + b"\x00"), "unread", 15),
    "ack absurd": (frame(3, pid("r2") + struct.pack("<IH", 1, 5000)), "applied", 13),
    "ack v2 none deferred": (frame(3, pid("r2") + struct.pack("<IHH", 1, 1, 0), version=2),
                             "deferred count 0", 15),
    "ack v2 short": (frame(3, pid("r2") + struct.pack("<IHHI", 1, 1, 2, 7), version=2),
                     "inside deferred id 1", 21),
    "ack v2 repeat": (frame(3, pid("r2") + struct.pack("<IHHII", 1, 1, 2, 7, 7), version=2),
                      "repeats id 7", 21),
    "ack v2 absurd": (frame(3, pid("r2") + struct.pack("<IHH", 1, 1, 5000), version=2),
                      "deferred count 5000", 15),
    "hello nan time": (frame(1, hello_payload(time=NAN)), "time_s", 17),
    "hello inf x": (frame(1, hello_payload(pose=(math.inf, 0, 0))), "pose x1", 25),
    "hello nan theta": (frame(1, hello_payload(pose=(0, 0, NAN))), "pose theta", 33),
    "hello theta range": (frame(1, hello_payload(pose=(0, 0, 3.5))), "pose theta", 33),
    "hello neg var": (frame(1, hello_payload(cov=(1, 0, 0, -1, 0, 1))), "P22", 49),
    "hello corr > 1": (frame(1, hello_payload(cov=(1, 0, 2, 1, 0, 1))), "P13", 45),
    "hello zero range": (frame(1, hello_payload(det=(0.0, 0, 0, 0))), "range_m", 61),
    "hello neg std": (frame(1, hello_payload(det=(1.0, 0, -1, 0))), "range_std_m", 69),
    "hello flags": (frame(1, hello_payload(flags=3)), "reserved", 77),
    "hello no peer": (frame(1, hello_payload(peer=b"")), "peer id length", 78),
    "hello peer extra": (frame(1, hello_payload(peer=pid("r3") + b"!")), "unread", 81),
    "delta too many": (frame(2, delta_payload(n_entries=1025)), "max 1024", 17),
    "delta too many removed": (frame(2, delta_payload(n_removed=2000)), "max 1024", 19),
    "delta count vs length": (frame(2, delta_payload(n_entries=2)), "need", 17),
    "delta short": (frame(2, delta_payload()[:-2]), "need", 17),
    "delta axis": (frame(2, delta_payload((entry_bytes(flags=2),))), "reserved", 27),
    "delta nan c0": (frame(2, delta_payload((entry_bytes(floats=(0, 0, 0, 0, NAN, 0, 1, 0)),))),
                     "c0", 44),
    "delta domain": (frame(2, delta_payload((entry_bytes(floats=(0, 0, 0, 0, 0, 2, 1, 0)),))),
                     "domain", 48),
    "delta neg var": (frame(2, delta_payload((entry_bytes(floats=(0, 0, 0, 0, 0, 0, 1, -1)),))),
                      "c0_var", 56),
    "delta dup id": (frame(2, delta_payload((entry_bytes(), entry_bytes()), ())), "repeats", 60),
    "delta dup removed": (frame(2, delta_payload((), (5, 5))), "repeats", 25),
    "delta removed updated": (frame(2, delta_payload(removed=(4,))), "also updated", 60),
}


@pytest.mark.parametrize("name", list(BAD_FRAMES))
def test_malformed_frame_rejected_with_offset(name):
    data, words, offset = BAD_FRAMES[name]
    with pytest.raises(WireFormatError) as info:
        decode(data)
    assert words in str(info.value)
    assert info.value.offset == offset
    assert f"at byte {offset}" in str(info.value)


def test_error_type_tree_and_pickling():
    assert issubclass(WireFormatError, ValueError)
    assert issubclass(WireFormatError, PolyslamError)
    err = WireFormatError("bad magic", 0)
    again = pickle.loads(pickle.dumps(err))
    assert (again.problem, again.offset, str(again)) == ("bad magic", 0, str(err))


# --- fuzzing --------------------------------------------------------------------------------


def decode_or_error(data: bytes):
    """Decode; anything but a message or WireFormatError fails the test."""
    try:
        return decode(data)
    except WireFormatError:
        return None


@FUZZ
@given(data=st.binary(max_size=300))
def test_random_bytes_only_raise_wire_format_error(data):
    msg = decode_or_error(data)
    if msg is not None:
        assert encode(msg) == data


@FUZZ
@given(kind=st.integers(0, 4), payload=st.binary(max_size=200))
def test_random_payloads_with_valid_framing(kind, payload):
    """Past the CRC, the payload parser alone must catch everything."""
    data = frame(kind, payload)
    msg = decode_or_error(data)
    if msg is not None:
        assert encode(msg) == data


@st.composite
def mutations(draw, original: bytes) -> bytes:
    """One of: bit flips, truncation, extension, length-field corruption, byte overwrite."""
    n = len(original)
    how = draw(st.sampled_from(("flip", "truncate", "extend", "length", "overwrite", "splice")))
    data = bytearray(original)
    if how == "flip":
        for _ in range(draw(st.integers(1, 4))):
            data[draw(st.integers(0, n - 1))] ^= 1 << draw(st.integers(0, 7))
    elif how == "truncate":
        del data[draw(st.integers(0, n - 1)):]
    elif how == "extend":
        data += draw(st.binary(min_size=1, max_size=40))
    elif how == "length":
        data[4:6] = struct.pack("<H", draw(st.integers(0, 2**16 - 1)))
    elif how == "overwrite":
        at = draw(st.integers(0, n - 1))
        chunk = draw(st.binary(min_size=1, max_size=8))
        data[at : at + len(chunk)] = chunk
    else:
        at = draw(st.integers(0, n))
        data[at:at] = draw(st.binary(min_size=1, max_size=8))
    return bytes(data)


@FUZZ
@given(st.data())
def test_mutated_frames_are_rejected(data):
    msg = data.draw(messages)
    original = encode(msg)
    mutated = data.draw(mutations(original))
    result = decode_or_error(mutated)
    if mutated == original:
        assert result == rounded(msg)
    else:
        # With the CRC32, no mutation drawn here may pass (a collision is 2⁻³² per try).
        assert result is None


@FUZZ
@given(st.data())
def test_mutated_frames_with_recomputed_crc_never_decode_silently_wrong(data):
    """A corrupt frame with a correct CRC (and often a correct length: a buggy sender) is
    rejected, or it decodes to what those bytes say exactly: re-encoding reproduces them."""
    msg = data.draw(messages)
    original = encode(msg)
    mutated = data.draw(mutations(original))
    assume(FRAME_OVERHEAD <= len(mutated) < FRAME_OVERHEAD + 2**16)
    if data.draw(st.booleans()):
        # Also make the length field agree, so the payload parser sees the change.
        mutated = mutated[:4] + struct.pack("<H", len(mutated) - FRAME_OVERHEAD) + mutated[6:]
    fixed = refit_crc(mutated)
    result = decode_or_error(fixed)
    if result is not None:
        # Accepted bytes mean exactly one message (no two encodings of one message, except
        # that +0.0 and -0.0 compare equal as floats while their bytes differ).
        assert encode(result) == fixed
        if fixed == original:
            assert result == rounded(msg)


# --- the documentation --------------------------------------------------------------------


def hexdump(data: bytes) -> str:
    """``offset: 16 hex bytes`` lines, as in docs/wire-format.md."""
    return "\n".join(
        f"{i:04x}: " + " ".join(f"{b:02x}" for b in data[i : i + 16])
        for i in range(0, len(data), 16)
    )


@pytest.mark.parametrize(("name", "msg"), [("hello", HELLO), ("map-delta", DELTA), ("ack", ACK)])
def test_documented_hex_dumps_are_what_the_encoder_writes(name, msg):
    text = DOC.read_text(encoding="utf-8")
    found = re.search(rf"<!-- dump:{name} -->\n```text\n(.*?)\n```", text, re.DOTALL)
    assert found, f"no dump:{name} block in {DOC.name}"
    assert found.group(1) == hexdump(encode(msg))
