"""The team link on the in-process loopback backend, and the rendezvous state machine:
same result as firmware_bridge/team_simulation.py, all-or-nothing merges, aborts."""

from __future__ import annotations

import copy
import time

import pytest
from teamlink_fixtures import KEY, config, first_rendezvous, pump, same_map

from firmware_bridge.teamlink.config import Topic
from firmware_bridge.teamlink.daemon_hook import TeamHook
from firmware_bridge.teamlink.detection import PeerDetection
from firmware_bridge.teamlink.envelope import open_envelope
from firmware_bridge.teamlink.errors import TransportError
from firmware_bridge.teamlink.link import Presence, Received, TeamLink
from firmware_bridge.teamlink.loopback import LoopbackNetwork
from firmware_bridge.teamlink.rendezvous import (
    COMPLETED,
    INTEGRATION_FAILED,
    PEER_LOST,
    TIMEOUT,
    Rendezvous,
    RendezvousConfig,
    slam_digest,
)
from firmware_bridge.teamlink.transport import make_transport
from slam_core.team import exchange as exchange_module
from slam_core.team import wire

_OPENED: list[TeamLink] = []


@pytest.fixture(autouse=True)
def _close_links():
    yield
    while _OPENED:
        _OPENED.pop().close()


def link(robot: str, net: LoopbackNetwork, key: bytes = KEY, **kwargs) -> TeamLink:
    opened = TeamLink(config(robot, **kwargs), key=key, network=net).open()
    _OPENED.append(opened)
    return opened


# --- the link ---------------------------------------------------------------------------------


def test_messages_presence_and_counters_on_the_loopback_backend():
    net = LoopbackNetwork()
    r2 = link("r2", net)
    r3 = link("r3", net)
    first = r2.poll()
    assert isinstance(first, Presence) and (first.robot, first.alive) == ("r3", True)
    assert r3.alive_peers() == {"r2"} and r2.alive_peers() == {"r3"}
    ack = wire.Ack(sender_id="r2", acked_seq=4, applied=2)
    size = r2.send(Topic.ACK, ack, to="r3")
    items = [r3.poll(), r3.poll()]
    assert isinstance(items[0], Presence) and items[0].robot == "r2" and items[0].alive
    got = items[1]
    assert isinstance(got, Received) and got.message == ack and got.sender == "r2"
    assert got.topic is Topic.ACK and got.size == size and got.seq == 1
    assert r3.poll() is None
    assert r2.counters().sent == 1 and r2.counters().bytes_sent == size
    assert r3.counters().accepted == 1 and r3.traffic()["r2"].bytes_received == size
    assert [r.key for r in net.puts()] == ["polyslam/test/r2/ack/r3"]
    r3.close()
    r3.close()  # idempotent
    assert r2.alive_peers() == frozenset()
    gone = [i for i in iter(r2.poll, None) if isinstance(i, Presence)]
    assert gone[-1] == Presence("r3", False, gone[-1].at_s)
    with pytest.raises(TransportError):
        r3.send(Topic.ACK, wire.Ack(sender_id="r3", acked_seq=1, applied=0), to="r2")
    assert r3.counters().send_failures == 1
    r2.close()


def test_poll_never_waits_longer_than_its_timeout():
    net = LoopbackNetwork()
    r2 = link("r2", net)
    t0 = time.monotonic()
    assert r2.poll(0.0) is None
    assert time.monotonic() - t0 < 0.01
    t0 = time.monotonic()
    assert r2.poll(0.05) is None
    assert 0.04 <= time.monotonic() - t0 < 0.5
    r2.close()


def test_send_checks_what_goes_on_which_topic():
    net = LoopbackNetwork()
    r2 = link("r2", net)
    ack = wire.Ack(sender_id="r2", acked_seq=1, applied=0)
    with pytest.raises(ValueError):
        r2.send(Topic.HELLO, ack, to="r3")
    with pytest.raises(ValueError):
        r2.send(Topic.ACK, ack)
    with pytest.raises(ValueError):
        r2.send(Topic.ACK, wire.Ack(sender_id="r9", acked_seq=1, applied=0), to="r3")
    hello = plain_hello()
    with pytest.raises(ValueError):
        r2.send(Topic.HELLO, hello, to="r4")  # addressed to r3
    assert r2.counters().sent == 0
    r2.close()


def plain_hello() -> wire.Hello:
    return wire.Hello(sender_id="r2", peer_id="r3", seq=1, step=1, time_s=1.0,
                      pose=(0.0, 0.0, 0.0), pose_cov=(1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-4),
                      range_m=1.0, bearing_rad=0.0, range_std_m=0.02, bearing_std_rad=0.02,
                      wants_map=True)


def test_detections_reach_only_the_observer_and_a_full_queue_is_counted():
    net = LoopbackNetwork()
    world = link("world", net, detections="none")
    r1 = link("r1", net, queue_size=2)
    r2 = link("r2", net, detections="none")
    for i in range(3):
        det = PeerDetection(robot="r1", peer="r2", range_m=0.8, bearing_rad=0.1 * i,
                            range_std_m=0.02, bearing_std_rad=0.02, time_s=1e9)
        world.send(Topic.DETECTIONS, det)
    # r1's queue holds two presence events already: the detections overflow it
    assert r1.counters().accepted == 3 and r1.counters().dropped_overflow >= 1
    assert r2.counters().received == 0
    for item in (world, r1, r2):
        item.close()


def test_backends_are_chosen_by_name_and_opened_once():
    transport = make_transport(config("r1"))
    assert transport.backend == "loopback"
    zenoh_transport = make_transport(config("r1", backend="zenoh"))
    assert zenoh_transport.backend == "zenoh" and not zenoh_transport.is_open
    transport.open(subscriptions=[], presence="x/*", token=None,
                   on_sample=lambda k, d: None, on_presence=lambda k, a: None)
    with pytest.raises(TransportError):
        transport.open(subscriptions=[], presence="x/*", token=None,
                       on_sample=lambda k, d: None, on_presence=lambda k, a: None)
    transport.close()


# --- rendezvous -----------------------------------------------------------------------------


def team_of_two(stall: set[str] = frozenset(), **rdv):
    """The first rendezvous' robots on a loopback network, each with a TeamHook."""
    fr = first_rendezvous()
    net = LoopbackNetwork()
    cfg = RendezvousConfig(**rdv)
    hooks = {r: TeamHook(link(r, net), Rendezvous(r, cfg)) for r in (fr.j, fr.l)}
    for robot in stall:  # never sends its MapDelta
        send = hooks[robot].link.send
        hooks[robot].link.send = (lambda s: lambda topic, msg, to=None:
                                  0 if topic is Topic.DELTA else s(topic, msg, to=to))(send)
    slams = {r: copy.deepcopy(fr.before[r]) for r in hooks}
    return fr, net, hooks, slams


def confirmed_count(slam) -> int:
    return int(slam.landmarks.confirmed[: slam.landmarks.count].sum())


def test_loopback_rendezvous_gives_the_team_simulation_result():
    fr, net, hooks, slams = team_of_two()
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams, now=0.0)
    for r in hooks:
        assert [e.outcome for e in ended[r]] == [COMPLETED]
        assert ended[r][0].delta_applied and ended[r][0].delta_acked
        assert slam_digest(slams[r]) != slam_digest(fr.before[r])
        assert same_map(slams[r], fr.after[r]), r
    keys = [rec.key.split("/", 2)[2] for rec in net.puts()]
    assert sorted(keys) == sorted(["r2/hello/r3", "r3/hello/r2", "r2/delta/r3", "r3/delta/r2",
                                   "r2/ack/r3", "r3/ack/r2"])
    stats = hooks[fr.j].rendezvous.stats[fr.l]
    # only confirmed landmarks travel (slam_core/lifecycle.py)
    assert stats.entries_received == confirmed_count(fr.before[fr.l])
    assert stats.entries_sent == confirmed_count(fr.before[fr.j])
    assert stats.messages_sent == stats.messages_received == 3
    # a later contact sends only what is new or changed since the acknowledged delta
    sent_first = {rec.key for rec in net.puts()}
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams, now=10.0)
    assert all([e.outcome for e in ended[r]] == [COMPLETED] for r in hooks)
    second = net.puts(f"polyslam/test/{fr.j}/delta/")[-1]
    assert second.key in sent_first  # same key expression, new sequence number
    delta = wire.decode(open_envelope(second.data, second.key, KEY, "test").payload)
    before_ids = set(fr.before[fr.j].landmarks.ids[:fr.before[fr.j].landmarks.count].tolist())
    after = fr.after[fr.j].landmarks
    created = set(after.ids[:after.count].tolist()) - before_ids
    sent_ids = {e.landmark_id for e in delta.entries}
    # the landmarks made from l's map hold only l's information: not sent back to l
    assert created and not created & sent_ids
    assert len(sent_ids) < after.count              # nor the unchanged ones again


def test_a_delta_that_overtakes_the_peer_hello_waits_for_it():
    fr = first_rendezvous()
    slams = {r: copy.deepcopy(fr.before[r]) for r in (fr.j, fr.l)}
    rdv = {r: Rendezvous(r) for r in slams}
    dets = fr.detections()
    hello_j = rdv[fr.j].on_detection(slams[fr.j], dets[fr.j], 0.0)[0].message
    out_l = rdv[fr.l].on_detection(slams[fr.l], dets[fr.l], 0.0)
    hello_l = out_l[0].message
    # l gets j's Hello, sends its delta; j receives that delta *before* l's Hello
    delta_l = rdv[fr.l].on_message(slams[fr.l], wire.decode(wire.encode(hello_j)), 0.1)[0].message
    assert rdv[fr.j].on_message(slams[fr.j], wire.decode(wire.encode(delta_l)), 0.2) == []
    assert slam_digest(slams[fr.j]) == slam_digest(fr.before[fr.j])
    out = rdv[fr.j].on_message(slams[fr.j], wire.decode(wire.encode(hello_l)), 0.3)
    assert [o.topic for o in out] == [Topic.DELTA]  # l's delta: integrated a slice a call
    calls = 0
    while not out[1:]:
        assert slam_digest(slams[fr.j]) == slam_digest(fr.before[fr.j])  # until the apply
        out += rdv[fr.j].work(slams[fr.j], 0.3)
        calls += 1
    assert [o.topic for o in out] == [Topic.DELTA, Topic.ACK] and calls > 1
    assert same_map(slams[fr.j], fr.after[fr.j])


def test_a_peer_that_vanishes_before_its_delta_leaves_the_map_unchanged():
    fr_l = first_rendezvous().l
    fr, net, hooks, slams = team_of_two(stall={fr_l})
    digest = slam_digest(slams[fr.j])
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams, now=0.0)
    assert ended[fr.j] == [] and list(hooks[fr.j].rendezvous.sessions) == [fr_l]
    assert hooks[fr.j].rendezvous.stats[fr_l].entries_sent > 0  # our delta was acked
    hooks[fr_l].close()  # its liveliness token goes away
    report = hooks[fr.j].service(slams[fr.j], 0.5)
    assert [(e.outcome, e.delta_applied) for e in report.ended] == [(PEER_LOST, False)]
    assert report.records[0]["outcome"] == PEER_LOST
    assert slam_digest(slams[fr.j]) == digest


def test_a_peer_that_stalls_times_out_and_leaves_the_map_unchanged():
    fr, net, hooks, slams = team_of_two(stall={first_rendezvous().l}, timeout_s=2.0)
    digest = slam_digest(slams[fr.j])
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    pump(hooks, slams, now=0.0)
    hook = hooks[fr.j]

    def seen_at(now: float):
        hook.local_detection(fr.detections()[fr.j])  # the contact goes on
        return hook.service(slams[fr.j], now)

    assert seen_at(1.0).ended == () and seen_at(1.9).ended == ()
    ended = seen_at(2.1).ended
    assert [(e.outcome, e.delta_applied) for e in ended] == [(TIMEOUT, False)]
    assert slam_digest(slams[fr.j]) == digest
    # still in contact: a new attempt after retry_after_s (3 s), not before
    assert seen_at(2.2).sent == 0 and seen_at(4.0).sent == 0
    assert seen_at(5.2).sent == 1


@pytest.mark.parametrize("stage", ["apply", "preparation"])
def test_an_integration_that_fails_halfway_leaves_no_half_merged_map(monkeypatch, stage):
    fr, net, hooks, slams = team_of_two()
    digest = slam_digest(slams[fr.j])
    calls = []

    def fuse_then_fail(slam, *args, **kwargs):
        exchange_module.fuse.__wrapped__(slam, *args, **kwargs)  # the copy is merged now
        raise FloatingPointError("simulated failure in the middle of the merge")

    def fit_then_fail(*args, **kwargs):
        calls.append(1)
        if len(calls) >= 3:  # some entries prepared, a slice or more in (both robots)
            raise FloatingPointError("simulated failure in the middle of the preparation")
        return (yield from exchange_module.fit_polyline_stepwise.__wrapped__(*args, **kwargs))

    name, fake = ("fuse", fuse_then_fail) if stage == "apply" else ("fit_polyline_stepwise",
                                                                     fit_then_fail)
    fake.__wrapped__ = getattr(exchange_module, name)
    monkeypatch.setattr(exchange_module, name, fake)
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams, now=0.0)
    assert [e.outcome for e in ended[fr.j]] == [INTEGRATION_FAILED]
    assert slam_digest(slams[fr.j]) == digest
    acks = [r for r in net.puts() if f"{fr.j}/ack/" in r.key]
    assert acks == []  # nothing acknowledged: l's ledger resends everything next time


def test_a_wrong_team_key_on_the_loopback_network_is_ignored():
    fr = first_rendezvous()
    net = LoopbackNetwork()
    good = TeamHook(link(fr.j, net))
    bad = TeamHook(link(fr.l, net, key=bytes(32)))
    slams = {r: copy.deepcopy(fr.before[r]) for r in (fr.j, fr.l)}
    hooks = {fr.j: good, fr.l: bad}
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    pump(hooks, slams, now=0.0)
    assert good.link.counters().dropped_bad_tag >= 1 and good.link.counters().accepted == 0
    assert slam_digest(slams[fr.j]) == slam_digest(fr.before[fr.j])
