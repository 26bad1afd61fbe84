"""Transitive sharing with provenance: origins on the wire, forwarding, no double counting."""

import math

import numpy as np
import pytest

from firmware_bridge.team_simulation import TeamSimulation
from mock_hw.world import load_world
from slam_core.slam import PolySlam
from slam_core.team import wire
from slam_core.team.exchange import PeerLedger, integrate_map_delta, map_delta_entries
from slam_core.team.transform import frame_transform

TINY = np.eye(3) * 1e-8
DET = np.diag([1e-8] * 3)


def _entry(**kw) -> wire.PolyEntry:
    base = dict(landmark_id=7, axis=0, xi_ref=1.0, shape=(0.0, 0.0, 0.1), c0=2.0,
                domain=(0.0, 2.0), c0_var=1e-4, revision=3)
    base.update(kw)
    return wire.PolyEntry(**base)


def test_origins_round_trip_and_a_plain_delta_stays_version_1():
    plain = wire.MapDelta("r2", 5, 9, (_entry(),), ())
    assert wire.encode(plain)[2] == 1
    delta = wire.MapDelta("r2", 5, 9, (
        _entry(landmark_id=1, origin=(("r3", 17), ("r1", 4))),
        _entry(landmark_id=2),
        _entry(landmark_id=3, origin=(("r3", 18),)),
    ), (12,))
    data = wire.encode(delta)
    assert data[2] == wire.VERSION == 2
    back = wire.decode(data)
    assert back.entries[0].origin == (("r3", 17), ("r1", 4))
    assert back.entries[1].origin == () and back.entries[2].origin == (("r3", 18),)
    assert wire.encode(back) == data
    # robot table (1 + 3 + 3) and three 7-byte links over the version-1 layout
    assert len(data) == len(wire.encode(wire.MapDelta(
        "r2", 5, 9, tuple(wire.PolyEntry(**{**e.__dict__, "origin": ()})
                          for e in delta.entries), (12,)))) + 1 + 6 + 2 + 3 * 7


def _reframe(data: bytes, payload: bytes) -> bytes:
    import struct
    import zlib
    head = data[:4] + struct.pack("<H", len(payload))
    frame = head + payload
    return frame + struct.pack("<I", zlib.crc32(frame))


@pytest.mark.parametrize("mutate, problem", [
    (lambda p: p[:-7], "origin links need"),                       # a link missing
    (lambda p: p[:-14] + p[-7:] + p[-14:-7], "out of order"),      # links swapped
    (lambda p: p + b"\0", "origin links need"),                    # trailing byte
])
def test_malformed_provenance_is_rejected(mutate, problem):
    delta = wire.MapDelta("r2", 5, 9, (_entry(landmark_id=1, origin=(("r3", 17),)),
                                       _entry(landmark_id=2, origin=(("r3", 18),))), ())
    data = wire.encode(delta)
    payload = data[6:-4]
    with pytest.raises(wire.WireFormatError, match=problem):
        wire.decode(_reframe(data, mutate(payload)))


def test_a_version_2_frame_must_carry_provenance_and_be_a_map_delta():
    v1 = wire.encode(wire.MapDelta("r2", 5, 9, (_entry(),), ()))
    as_v2 = bytearray(v1)
    as_v2[2] = 2
    # the same bytes plus an empty provenance section
    with pytest.raises(wire.WireFormatError, match="without provenance"):
        wire.decode(_reframe(bytes(as_v2), bytes(as_v2[6:-4]) + b"\0\0\0"))
    ack = bytearray(wire.encode(wire.Ack("r2", 5, 1)))
    ack[2] = 2  # a version 2 Ack must carry deferred ids (docs/wire-format.md)
    with pytest.raises(wire.WireFormatError, match="inside deferred count"):
        wire.decode(_reframe(bytes(ack), bytes(ack[6:-4])))


def test_origin_pairs_are_validated_on_construction():
    with pytest.raises(ValueError, match="repeats"):
        _entry(origin=(("r3", 1), ("r3", 1)))
    with pytest.raises(ValueError, match="max"):
        _entry(origin=tuple(("r3", i) for i in range(wire.MAX_ORIGINS_PER_ENTRY + 1)))
    with pytest.raises(TypeError):
        _entry(origin=(("r3",),))


# --- three robots, walls given directly, frames all equal (identity transforms) -------------

def _identity() -> object:
    # l stands 1 m in front of j, facing it: with l's pose (1, 0, pi) both frames coincide
    return frame_transform(np.zeros(3), np.array([1.0, 0.0, math.pi]), 1.0, 0.0, 0.0,
                           TINY, TINY, DET)


def _send(src: PolySlam, src_id: str, dst: PolySlam, dst_id: str, ledger: PeerLedger,
          forward: bool = True) -> object:
    entries, removed = map_delta_entries(src, ledger, peer_id=dst_id, forward=forward)
    delta = wire.decode(wire.encode(wire.MapDelta(src_id, 1, 1, entries, removed)))
    src.ekf.pose[:] = (1.0, 0.0, math.pi)
    report = integrate_map_delta(dst, delta, _identity(), TINY, DET, align=False,
                                 receiver_id=dst_id)
    src.ekf.pose[:] = 0.0
    return report, entries


def _team():
    r1, r2, r3 = PolySlam(), PolySlam(), PolySlam()
    r3.insert_line(np.array([0.0, 2.0]), np.array([3.0, 2.0]), 1e-4)     # r3's wall
    r2.insert_line(np.array([0.0, -2.0]), np.array([3.0, -2.0]), 1e-4)   # r2's wall
    r1.insert_line(np.array([4.0, -1.0]), np.array([4.0, 1.0]), 1e-4)    # r1's wall
    for slam in (r1, r2, r3):
        slam.ekf.P[:3, :3] = TINY
    return r1, r2, r3


def test_forwarded_polynomial_reaches_r1_with_its_origin_and_is_not_counted_twice():
    r1, r2, r3 = _team()
    r3_wall = int(r3.landmarks.ids[0])
    _send(r3, "r3", r2, "r2", PeerLedger())
    # r2 holds r3's wall as a received landmark, naming its origin
    assert any(("r3", r3_wall) in held for held in r2.provenance.values())
    report, entries = _send(r2, "r2", r1, "r1", PeerLedger())
    assert any(e.origin == (("r3", r3_wall),) for e in entries)
    assert report.created >= 2  # r2's own wall and r3's, forwarded
    count, state = r1.landmarks.count, r1.ekf.x.copy()
    # r1 now meets r3 itself: r3's wall is already held (through r2): no new landmark, no
    # second fusion of the same information
    report, _ = _send(r3, "r3", r1, "r1", PeerLedger())
    assert report.already_held >= 1 and report.merged == 0 and report.created == 0
    assert r1.landmarks.count == count
    np.testing.assert_array_equal(r1.ekf.x, state)


def test_without_provenance_the_same_wall_would_be_fused_twice():
    """Counter-check for the test above: strip the origins and r1 fuses r3's wall again."""
    r1, r2, r3 = _team()
    _send(r3, "r3", r2, "r2", PeerLedger())
    r2.provenance.clear()
    r2.received_ids.clear()
    _send(r2, "r2", r1, "r1", PeerLedger())
    report, _ = _send(r3, "r3", r1, "r1", PeerLedger())
    assert report.merged >= 1 and report.already_held == 0


def test_a_robot_updates_rather_than_adds_when_it_hears_the_same_polynomial_again():
    r1, _, r3 = _team()
    ledger = PeerLedger()
    _send(r3, "r3", r1, "r1", ledger)
    count, var = r1.landmarks.count, np.diag(r1.ekf.P).copy()
    r3.landmarks.revision[0] += 1  # r3 refitted its wall: it is sent again
    report, entries = _send(r3, "r3", r1, "r1", PeerLedger())
    assert len(entries) == 1
    assert report.created == 0 and report.merged == 0 and report.already_held >= 1
    assert r1.landmarks.count == count
    np.testing.assert_array_equal(np.diag(r1.ekf.P), var)


def test_received_landmarks_are_not_sent_back_to_their_origin_and_forwarding_can_be_off():
    r1, r2, r3 = _team()
    _send(r3, "r3", r2, "r2", PeerLedger())
    back, _ = map_delta_entries(r2, PeerLedger(), peer_id="r3")
    assert [e.origin for e in back] == [()]  # only r2's own wall
    entries, _ = map_delta_entries(r2, PeerLedger(), peer_id="r1", forward=False)
    assert [e.origin for e in entries] == [()]
    entries, _ = map_delta_entries(r2, PeerLedger(), peer_id="r1")
    assert len(entries) == 2


def test_transitive_world_r1_learns_r3s_room_only_through_r2():
    world = load_world("transitive")
    sim = TeamSimulation(world, seed=0)
    sim.run()
    pairs = {(e.sender, e.receiver) for e in sim.exchanges}
    assert ("r3", "r1") not in pairs and ("r1", "r3") not in pairs
    assert {("r3", "r2"), ("r2", "r1")} <= pairs
    r1 = sim.agents["r1"].slam
    from_r3 = [lid for lid, held in r1.provenance.items() if any(r == "r3" for r, _ in held)]
    assert len(from_r3) >= 3
