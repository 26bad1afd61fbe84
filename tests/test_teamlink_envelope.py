"""The authenticated envelope, the replay guard, the key file, the configuration, and the
link's receive path under random and mutated input (docs/team-link.md)."""

from __future__ import annotations

import math
import os
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from teamlink_fixtures import KEY, OTHER_KEY, TEAM, config, write_key

from firmware_bridge.teamlink import envelope
from firmware_bridge.teamlink.config import (
    KeySpace,
    TeamLinkConfig,
    Topic,
    config_from_mapping,
    load_team_key,
    write_team_key,
)
from firmware_bridge.teamlink.detection import PeerDetection, decode_detection, encode_detection
from firmware_bridge.teamlink.envelope import Kind, ReplayGuard, open_envelope, seal
from firmware_bridge.teamlink.errors import DropReason, EnvelopeError, TeamConfigError, TeamKeyError
from firmware_bridge.teamlink.link import LinkCounters, Received, TeamLink
from firmware_bridge.teamlink.loopback import LoopbackNetwork, key_matches
from slam_core.errors import InputFileError
from slam_core.team import wire

KEYS = KeySpace(TEAM)
HELLO_KEY = KEYS.message("r2", Topic.HELLO, "r3")
HELLO = wire.Hello(
    sender_id="r2", peer_id="r3", seq=7, step=120, time_s=120.0, pose=(1.5, -0.25, 0.5),
    pose_cov=wire.cov_to_upper(np.diag([4e-4, 3e-4, 1e-4])), range_m=0.75, bearing_rad=-1.0,
    range_std_m=0.02, bearing_std_rad=0.035, wants_map=True)
FRAME = wire.encode(HELLO)
EPOCH = 1_765_000_000_000_000


def sealed(seq: int = 1, key: bytes = KEY, key_expr: str = HELLO_KEY, team: str = TEAM,
           sender: str = "r2", payload: bytes = FRAME, epoch: int = EPOCH,
           kind: Kind = Kind.WIRE) -> bytes:
    return seal(key, key_expr, kind, team, sender, epoch, seq, epoch + seq, payload)


def reason_of(data: bytes, key_expr: str = HELLO_KEY, key: bytes = KEY) -> DropReason:
    with pytest.raises(EnvelopeError) as info:
        open_envelope(data, key_expr, key, TEAM)
    return info.value.reason


# --- the envelope -------------------------------------------------------------------------


def test_round_trip_and_documented_layout():
    data = sealed(seq=5)
    env = open_envelope(data, HELLO_KEY, KEY, TEAM)
    assert (env.kind, env.team, env.sender, env.epoch, env.seq, env.time_us) == \
        (Kind.WIRE, TEAM, "r2", EPOCH, 5, EPOCH + 5)
    assert env.payload == FRAME and env.size == len(data)
    t, n = len(TEAM), 2
    assert len(data) == envelope.OVERHEAD + t + n + len(FRAME) == 66 + t + n + len(FRAME)
    assert data[:4] == b"PT\x01\x01" and data[4] == t and data[5:5 + t] == TEAM.encode()
    a = 6 + t + n
    assert struct.unpack_from("<QQQI", data, a) == (EPOCH, 5, EPOCH + 5, len(FRAME))
    assert data[a + 28:a + 28 + len(FRAME)] == FRAME
    import hashlib
    import hmac
    ke = HELLO_KEY.encode()
    tag = hmac.new(KEY, struct.pack("<H", len(ke)) + ke + data[:-32], hashlib.sha256).digest()
    assert data[-32:] == tag


def test_wrong_key_team_or_key_expression_are_rejected_with_their_reason():
    data = sealed()
    assert reason_of(data, key=OTHER_KEY) is DropReason.BAD_TAG
    # the same message moved to another addressee or topic no longer verifies
    assert reason_of(data, key_expr=KEYS.message("r2", Topic.HELLO, "r4")) is DropReason.BAD_TAG
    assert reason_of(data, key_expr=KEYS.message("r2", Topic.ACK, "r3")) is DropReason.BAD_TAG
    other_team = sealed(team="blue")
    assert reason_of(other_team) is DropReason.WRONG_TEAM


def test_every_single_byte_change_and_every_truncation_is_dropped():
    data = sealed()
    for i in range(len(data)):
        for flip in (0x01, 0x80):
            mutated = bytearray(data)
            mutated[i] ^= flip
            assert reason_of(bytes(mutated)) in DropReason
    for cut in range(len(data)):
        assert reason_of(data[:cut]) in (DropReason.MALFORMED, DropReason.BAD_TAG)
    assert reason_of(data + b"\x00") is DropReason.MALFORMED


def test_seal_refuses_what_the_format_cannot_carry():
    with pytest.raises(ValueError):
        sealed(seq=0)
    with pytest.raises(ValueError):
        sealed(sender="a/b")
    with pytest.raises(ValueError):
        sealed(payload=b"x" * (envelope.MAX_PAYLOAD + 1))
    with pytest.raises(ValueError):
        sealed(epoch=1 << 64)


# --- the replay window --------------------------------------------------------------------


def test_replay_window_accepts_each_sequence_number_once_and_forgets_nothing_recent():
    guard = ReplayGuard(window=8)

    def offer(seq: int, epoch: int = 10) -> bool:
        try:
            guard.check("r2", epoch, seq)
        except EnvelopeError as err:
            assert err.reason is DropReason.REPLAY
            return False
        guard.accept("r2", epoch, seq)
        return True

    assert offer(1) and offer(2) and not offer(2) and not offer(1)
    assert offer(10)                           # a gap: 3..9 may still arrive
    assert offer(5) and not offer(5)           # late, inside the window, once
    assert not offer(2)                        # 8 behind 10: outside the window
    assert offer(3) and offer(9) and not offer(10)
    assert offer(100) and not offer(92) and offer(93)
    assert not offer(1000, epoch=9)            # an older process of the sender
    assert offer(1, epoch=11) and not offer(100, epoch=10)  # restarted: new epoch
    assert guard.last("r2") == (11, 1)


# --- the key file ---------------------------------------------------------------------------


def test_key_file_permissions_and_contents(tmp_path: Path):
    good = write_key(tmp_path / "good.key")
    assert load_team_key(good) == KEY
    assert load_team_key(write_key(tmp_path / "group-readable.key", mode=0o640)) == KEY
    cases = {
        "world-readable": write_key(tmp_path / "wr.key", mode=0o644),
        "group-writable": write_key(tmp_path / "gw.key", mode=0o620),
        "world-writable": write_key(tmp_path / "ww.key", mode=0o602),
    }
    for problem, path in cases.items():
        with pytest.raises(TeamKeyError, match=problem):
            load_team_key(path)
    short = write_key(tmp_path / "short.key", key=b"\x01" * 31)
    with pytest.raises(TeamKeyError, match="31 bytes, at least 32"):
        load_team_key(short)
    nothex = tmp_path / "nothex.key"
    nothex.write_text("this is not hex, it is a passphrase\n")
    os.chmod(nothex, 0o600)
    with pytest.raises(TeamKeyError, match="hex"):
        load_team_key(nothex)
    with pytest.raises(TeamKeyError, match="cannot read"):
        load_team_key(tmp_path / "missing.key")
    with pytest.raises(TeamKeyError):
        load_team_key(tmp_path)
    # a key error is a bad input file: polyslam prints one line and exits 2
    assert issubclass(TeamKeyError, InputFileError)
    with pytest.raises(TeamKeyError):  # the link refuses to start
        TeamLink(config("r2", key_file=cases["world-readable"]))


def test_write_team_key_creates_a_private_file(tmp_path: Path):
    path = tmp_path / "new.key"
    key = write_team_key(path)
    assert os.stat(path).st_mode & 0o077 == 0
    assert load_team_key(path) == key and len(key) == 32
    with pytest.raises(FileExistsError):
        write_team_key(path)


# --- configuration and key expressions ----------------------------------------------------


def test_config_validation_names_the_key():
    for kwargs, key in (({"team": "a/b"}, "team.team"), ({"robot_id": "r*"}, "team.robot_id"),
                        ({"backend": "can"}, "team.backend"),
                        ({"listen": "tcp/1.2.3.4:5"}, "team.listen"),
                        ({"replay_window": 0}, "team.replay_window"),
                        ({"max_clock_skew_s": -1.0}, "team.max_clock_skew_s"),
                        ({"detections": "some"}, "team.detections")):
        base = {"team": TEAM, "robot_id": "r1", "key_file": "k"} | kwargs
        with pytest.raises(TeamConfigError, match=key):
            TeamLinkConfig(**base)


def test_config_from_a_toml_table(tmp_path: Path):
    cfg = config_from_mapping({"team": "lab", "key_file": "team.key",
                               "listen": ["tcp/0.0.0.0:7447"], "multicast_scouting": False},
                              source="robot.toml", base_dir=tmp_path, robot_id="r1")
    assert cfg.key_file == tmp_path / "team.key" and cfg.listen == ("tcp/0.0.0.0:7447",)
    with pytest.raises(TeamConfigError, match="robot.toml: team.port: unknown key"):
        config_from_mapping({"team": "lab", "robot_id": "r1", "key_file": "k", "port": 1},
                            source="robot.toml")
    with pytest.raises(TeamConfigError, match="robot.toml: team.key_file: missing"):
        config_from_mapping({"team": "lab", "robot_id": "r1"}, source="robot.toml")


def test_key_expressions():
    assert KEYS.alive("r1") == "polyslam/test/r1/alive"
    assert KEYS.message("r1", Topic.DELTA, "r2") == "polyslam/test/r1/delta/r2"
    assert KEYS.message("r1", Topic.DETECTIONS) == "polyslam/test/r1/detections"
    subs = KEYS.subscriptions("r2")
    assert any(key_matches(s, "polyslam/test/r1/delta/r2") for s in subs)
    assert not any(key_matches(s, "polyslam/test/r1/delta/r3") for s in subs)
    assert any(key_matches(s, "polyslam/test/r2/detections") for s in subs)
    assert not any(key_matches(s, "polyslam/test/r1/detections") for s in subs)
    parsed = KEYS.parse("polyslam/test/r1/ack/r2")
    assert (parsed.robot, parsed.topic, parsed.peer) == ("r1", Topic.ACK, "r2")
    for bad in ("polyslam/test/r1/ack", "polyslam/test/r1/nope/r2", "x/test/r1/ack/r2",
                "polyslam/test/r1/detections/r2", "polyslam/test/r*/ack/r2"):
        with pytest.raises(EnvelopeError) as info:
            KEYS.parse(bad)
        assert info.value.reason is DropReason.MALFORMED
    with pytest.raises(EnvelopeError) as info:
        KEYS.parse("polyslam/blue/r1/ack/r2")
    assert info.value.reason is DropReason.WRONG_TEAM
    assert key_matches("a/**", "a") and key_matches("a/**/c", "a/b/b/c")
    assert not key_matches("a/*", "a/b/c")


# --- detections -------------------------------------------------------------------------------


def test_detection_json_round_trip_and_rejections():
    det = PeerDetection(robot="r1", peer="r2", range_m=0.8, bearing_rad=-0.5, range_std_m=0.02,
                        bearing_std_rad=0.0175, time_s=1.765e9)
    data = encode_detection(det)
    assert data.startswith(b'{"v":1,"robot":"r1","peer":"r2","range_m":0.8,')
    assert decode_detection(data) == det
    for bad in (b"[]", b"{", b'{"v":1}', data.replace(b'"v":1', b'"v":2'),
                data.replace(b"0.8", b"NaN"), data.replace(b"0.8", b"-1"),
                data.replace(b"0.8", b"true"), data.replace(b'"r2"', b'"r1"'),
                data[:-1] + b',"extra":0}', b"\xff" * 10, b" " * 2000):
        with pytest.raises(ValueError):
            decode_detection(bad)
    with pytest.raises(ValueError):
        PeerDetection(robot="r1", peer="r2", range_m=1.0, bearing_rad=4.0, range_std_m=0.0,
                      bearing_std_rad=0.0, time_s=0.0)


# --- the receive path under attack ----------------------------------------------------------


def drops(c: LinkCounters) -> int:
    return (c.dropped_bad_tag + c.dropped_wrong_team + c.dropped_replay + c.dropped_malformed)


def receiving_link() -> tuple[LoopbackNetwork, TeamLink]:
    net = LoopbackNetwork()
    return net, TeamLink(config("r3"), key=KEY, network=net).open()


def test_the_link_drops_and_counts_every_kind_of_bad_message():
    net, link = receiving_link()
    insider = seal  # a teammate's key, misused
    ack = wire.encode(wire.Ack(sender_id="r2", acked_seq=1, applied=0))
    spoofed_hello = wire.encode(wire.Hello(**{**HELLO.__dict__, "sender_id": "r5"}))
    cases = [
        (HELLO_KEY, sealed(seq=1), None),                               # accepted
        (HELLO_KEY, sealed(seq=1), DropReason.REPLAY),                  # the same again
        (HELLO_KEY, sealed(seq=2, key=OTHER_KEY), DropReason.BAD_TAG),
        (HELLO_KEY, sealed(seq=3, team="blue"), DropReason.WRONG_TEAM),
        (HELLO_KEY, b"PS\x01\x01", DropReason.MALFORMED),
        (HELLO_KEY, sealed(seq=4, payload=b"not a frame"), DropReason.MALFORMED),
        (HELLO_KEY, sealed(seq=5, payload=ack), DropReason.MALFORMED),  # Ack on hello
        (HELLO_KEY, sealed(seq=6, payload=spoofed_hello), DropReason.MALFORMED),
        (HELLO_KEY, sealed(seq=7, sender="r4"), DropReason.MALFORMED),  # r4 posing as r2
        (HELLO_KEY, sealed(seq=8, kind=Kind.DETECTION), DropReason.MALFORMED),
        (KEYS.message("r3", Topic.HELLO, "r3"),
         insider(KEY, KEYS.message("r3", Topic.HELLO, "r3"), Kind.WIRE, TEAM, "r3", EPOCH, 1,
                 EPOCH, wire.encode(wire.Hello(**{**HELLO.__dict__, "sender_id": "r3"}))),
         DropReason.REPLAY),                                            # our own, reflected
        (HELLO_KEY, sealed(seq=9, epoch=EPOCH - 1), DropReason.REPLAY),  # an old process
    ]
    for key, data, reason in cases:
        before = link.counters()
        assert net.inject(key, data) == ("r3",)
        after = link.counters()
        assert after.received == before.received + 1
        if reason is None:
            assert after.accepted == before.accepted + 1
        else:
            assert getattr(after, reason.value) == getattr(before, reason.value) + 1, (key, reason)
            assert after.accepted == before.accepted
    item = link.poll()
    assert isinstance(item, Received) and item.message == wire.decode(FRAME)
    assert link.poll() is None  # nothing else got through
    c = link.counters()
    assert c.received == c.accepted + drops(c) == len(cases)
    link.close()


def test_timestamps_too_far_off_are_replays_when_a_skew_limit_is_set():
    net = LoopbackNetwork()
    link = TeamLink(config("r3", max_clock_skew_s=30.0), key=KEY, network=net,
                    wall_clock=lambda: EPOCH / 1e6 + 100.0).open()
    net.inject(HELLO_KEY, sealed(seq=1))
    assert link.counters().dropped_replay == 1
    link.close()


MUTATIONS = st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), min_size=1,
                     max_size=4)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=st.binary(max_size=300), flips=MUTATIONS, cut=st.integers(0, 400),
       topic=st.sampled_from(list(Topic)))
def test_fuzz_random_and_mutated_envelopes_only_ever_give_a_typed_drop(raw, flips, cut, topic):
    net, link = receiving_link()
    key = KEYS.message("r2", topic, None if topic is Topic.DETECTIONS else "r3")
    if topic is Topic.DETECTIONS:
        key = KEYS.message("r3", topic)
    good = sealed(seq=1, key_expr=key)
    mutated = bytearray(good)
    for pos, flip in flips:
        mutated[pos % len(mutated)] ^= flip
    inputs = [raw, bytes(mutated), good[:cut], good + raw, envelope.MAGIC + raw,
              good[:40] + raw]
    inputs = [data for data in inputs if data != good]
    for data in inputs:
        net.inject(key, data)  # must not raise
    c = link.counters()
    assert c.received == len(inputs) == c.accepted + drops(c)
    # the pristine envelope is never injected, so nothing can be authentic
    assert c.accepted == 0 and link.poll() is None
    link.close()


@settings(max_examples=100, deadline=None)
@given(seq=st.integers(1, 2**64 - 1), epoch=st.integers(0, 2**64 - 1),
       payload=st.binary(max_size=200), sender=st.from_regex(r"[A-Za-z0-9_.-]{1,16}",
                                                              fullmatch=True))
def test_fuzz_envelope_round_trip(seq, epoch, payload, sender):
    data = seal(KEY, HELLO_KEY, Kind.WIRE, TEAM, sender, epoch, seq, 0, payload)
    env = open_envelope(data, HELLO_KEY, KEY, TEAM)
    assert (env.sender, env.epoch, env.seq, env.payload) == (sender, epoch, seq, payload)
    assert not math.isnan(env.time_us)


def test_the_hex_dump_in_the_docs_is_what_seal_writes():
    doc = (Path(__file__).parent.parent / "docs" / "team-link.md").read_text()
    block = doc.split("<!-- dump:envelope-ack -->", 1)[1].split("```text\n", 1)[1]
    dumped = bytes.fromhex("".join(line.split(":", 1)[1] for line in
                                   block.split("```", 1)[0].strip().splitlines()))
    ack = wire.encode(wire.Ack(sender_id="r2", acked_seq=11, applied=2))
    key_expr = KeySpace("lab").message("r2", Topic.ACK, "r3")
    assert dumped == seal(bytes(range(32)), key_expr, Kind.WIRE, "lab", "r2",
                          1_765_650_000_000_000, 3, 1_765_650_000_125_000, ack)
    assert open_envelope(dumped, key_expr, bytes(range(32)), "lab").payload == ack
