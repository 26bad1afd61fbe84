"""Plausibility bounds on received MapDeltas (issue 11): forged entries replayed through the
real receive path (envelope, wire decode, queue, rendezvous) are dropped and counted per
peer, the genuine rest is merged as without them, and a peer that keeps sending them is
muted.  The forged values are those of the attack, scaled down where a missing bound
would cost the test machine seconds or gigabytes."""

from __future__ import annotations

import copy
from collections import Counter

import numpy as np
import pytest
from teamlink_fixtures import KEY, config, first_rendezvous, pump, same_map

from firmware_bridge.daemon.status import format_status
from firmware_bridge.teamlink.config import Topic
from firmware_bridge.teamlink.daemon_hook import TeamHook
from firmware_bridge.teamlink.link import TeamLink
from firmware_bridge.teamlink.loopback import LoopbackNetwork
from firmware_bridge.teamlink.plausibility import DeltaScreen
from firmware_bridge.teamlink.rendezvous import COMPLETED, Rendezvous
from slam_core.team import bounds, wire
from slam_core.team.bounds import DeltaBounds
from slam_core.team.exchange import PeerLedger, map_delta_entries
from slam_core.team.polyline import polynomial_to_polyline


def entry(lid: int, *, c0: float = 0.0, shape=(0.0, 0.0, 0.0), domain=(-0.5, 0.5),
          xi_ref: float = 0.0, axis: int = 0, c0_var: float = 1e-3) -> wire.PolyEntry:
    return wire.PolyEntry(landmark_id=lid, axis=axis, xi_ref=xi_ref, shape=shape, c0=c0,
                          domain=domain, c0_var=c0_var, revision=0)


FORGED = {
    # the attack's entries (a landmark at ~1000 km, a cubic over [-10, 10] m) and a
    # straight line over [-100, 100] m (the attack used +-1e4 .. +-1e6 m)
    "c0 = 1e6": (entry(900_001, c0=1e6), bounds.RADIUS),
    "cubic on [-10, 10]": (entry(900_002, shape=(0.01, 0.0, 0.0), domain=(-10.0, 10.0)),
                           bounds.DOMAIN),
    "line over [-100, 100]": (entry(900_003, domain=(-100.0, 100.0)), bounds.DOMAIN),
    "steep": (entry(900_004, shape=(0.0, 0.0, 50.0), domain=(-0.1, 0.1)), bounds.SLOPE),
    "needle": (entry(900_005, shape=(0.0, 800.0, 0.0), domain=(-0.01, 0.01)),
               bounds.CURVATURE),
    "vague": (entry(900_006, c0_var=100.0), bounds.VARIANCE),
    "float32 extremes": (entry(900_007, shape=(3e38, 3e38, 3e38), domain=(-3e38, 3e38)),
                         bounds.DOMAIN),
}


def genuine_entries() -> list[tuple[wire.PolyEntry, np.ndarray]]:
    fr = first_rendezvous()
    out = []
    for slam in fr.before.values():
        entries, _ = map_delta_entries(slam, PeerLedger())
        out += [(e, slam.ekf.pose) for e in entries]
    return out


# --- the pure bounds ---------------------------------------------------------------------


def test_every_genuine_entry_of_the_paper_arena_is_within_the_bounds():
    for e, pose in genuine_entries():
        result = bounds.screen_entries([e], pose)
        assert result.dropped == () and result.kept == (e,)


@pytest.mark.parametrize("name", sorted(FORGED))
def test_each_forged_entry_is_dropped_with_its_reason(name):
    forged, reason = FORGED[name]
    e, pose = genuine_entries()[0]
    result = bounds.screen_entries([e, forged], pose)
    assert result.kept == (e,)
    assert result.dropped == ((forged.landmark_id, reason),)


def test_the_rendezvous_budget_bounds_entries_length_and_chain_vertices():
    b = bounds.DeltaBounds(max_entries=5, max_total_length_m=2.5, max_total_vertices=10_000)
    many = [entry(i, c0=0.1 * i) for i in range(1, 9)]  # 1 m straight lines
    result = bounds.screen_entries(many, (0.0, 0.0, 0.0), b)
    assert [e.landmark_id for e in result.kept] == [1, 2]
    assert [r for _, r in result.dropped] == [bounds.BUDGET] * 3 + [bounds.TOO_MANY] * 3
    assert result.length_m == pytest.approx(2.0)
    bent = [entry(i, shape=(0.0, 3.0, 0.0), c0=0.1 * i) for i in range(1, 9)]
    tight = bounds.DeltaBounds(max_total_vertices=30)
    result = bounds.screen_entries(bent, (0.0, 0.0, 0.0), tight)
    assert 0 < len(result.kept) < len(bent) and result.vertices <= 30
    assert {r for _, r in result.dropped} == {bounds.BUDGET}


def test_the_vertex_estimate_follows_the_chain_the_integration_builds():
    rng = np.random.default_rng(11)
    cases = [e for e, _ in genuine_entries()]
    for i in range(40):
        length = rng.uniform(0.05, 6.0)
        scale = np.array([20.0 / length**2, 10.0 / length, 3.0])
        cases.append(entry(i + 1, shape=tuple(rng.uniform(-1, 1, 3) * scale),
                           domain=(-length / 2, length / 2)))
    est = bounds.entry_measures(cases, (0.0, 0.0, 0.0), bounds.DeltaBounds())["vertices"]
    real = [len(polynomial_to_polyline(e.axis, e.xi_ref, np.array(e.shape), e.c0, e.domain,
                                       0.005)) for e in cases]
    ratio = np.array(real) / est
    assert ratio.max() < 1.6 and ratio.min() > 0.6


# --- through the receive path --------------------------------------------------------------


def forging_team(forged: tuple[wire.PolyEntry, ...], *, screen: DeltaScreen | None = None):
    """The first rendezvous on a loopback network; l's MapDeltas carry ``forged`` too
    (as a key holder sending in l's name, or l with a diverged filter, would)."""
    fr = first_rendezvous()
    net = LoopbackNetwork()
    hooks = {}
    for r in (fr.j, fr.l):
        link = TeamLink(config(r), key=KEY, network=net).open()
        hooks[r] = TeamHook(link, Rendezvous(r, screen=screen if r == fr.j else None))
    send = hooks[fr.l].link.send

    def send_forged(topic, msg, to=None):
        if topic is Topic.DELTA:
            msg = wire.MapDelta(sender_id=msg.sender_id, seq=msg.seq,
                                rendezvous_id=msg.rendezvous_id,
                                entries=msg.entries + forged, removed=msg.removed)
        return send(topic, msg, to=to)

    hooks[fr.l].link.send = send_forged
    slams = {r: copy.deepcopy(fr.before[r]) for r in hooks}
    return fr, hooks, slams


def rendezvous_once(fr, hooks, slams, now: float) -> dict[str, list]:
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    return pump(hooks, slams, now)


def test_forged_entries_are_dropped_counted_and_the_genuine_delta_still_merges():
    forged = tuple(e for e, _ in FORGED.values())
    fr, hooks, slams = forging_team(forged)
    try:
        ended = rendezvous_once(fr, hooks, slams, 0.0)
        assert [e.outcome for e in ended[fr.j]] == [COMPLETED]
        # exactly the map the genuine delta alone gives (team_simulation's result)
        assert same_map(slams[fr.j], fr.after[fr.j])
        status = hooks[fr.j].status()["plausibility"][fr.l]
        assert status["entries_dropped"] == len(forged)
        assert status["dropped"] == Counter(reason for _, reason in FORGED.values())
        assert not status["muted"]
        rec = hooks[fr.j].rendezvous.stats[fr.l]
        # the sender's confirmed landmarks travel (slam_core/lifecycle.py)
        l_map = fr.before[fr.l].landmarks
        assert rec.entries_received == int(l_map.confirmed[: l_map.count].sum())
        shown = format_status({"state": "running", "period_s": 1.0,
                               "team": hooks[fr.j].status()})
        assert f"{fr.l}: {len(forged)} implausible map entries dropped" in shown
    finally:
        for hook in hooks.values():
            hook.close()


def test_a_peer_that_keeps_sending_implausible_entries_is_muted_then_heard_again():
    screen = DeltaScreen(mute_after=2, mute_s=100.0)
    fr, hooks, slams = forging_team((FORGED["c0 = 1e6"][0],), screen=screen)
    try:
        assert [e.outcome for e in rendezvous_once(fr, hooks, slams, 0.0)[fr.j]] \
            == [COMPLETED]
        rendezvous_once(fr, hooks, slams, 10.0)  # a new contact, a second offending delta
        peer = screen.peers[fr.l]
        assert peer.deltas_screened == 2 and peer.mutes == 1 and screen.status(10.0)[fr.l]["muted"]
        before = copy.deepcopy(slams[fr.j])
        rendezvous_once(fr, hooks, slams, 20.0)  # muted: nothing of it is even screened
        assert peer.deltas_screened == 2 and peer.muted_messages > 0
        assert same_map(slams[fr.j], before)
        # the mute ends after mute_s
        assert screen.muted(fr.l, 109.0) and not screen.muted(fr.l, 111.0)
    finally:
        for hook in hooks.values():
            hook.close()


# --- what the Ack says: deferred entries are sent again, implausible ones are not ----------


def _l_entries(fr) -> list[int]:
    entries, _ = map_delta_entries(fr.before[fr.l], PeerLedger(), peer_id=fr.j)
    return [e.landmark_id for e in entries]


def test_entries_over_the_budget_are_deferred_by_the_ack_and_sent_again_until_all_went():
    wanted = _l_entries(first_rendezvous())
    assert len(wanted) >= 3
    per_contact = (len(wanted) - 1) // 2  # three contacts at least
    screen = DeltaScreen(DeltaBounds(max_entries=per_contact), mute_after=1)
    fr, hooks, slams = forging_team((), screen=screen)
    try:
        l_rdv = hooks[fr.l].rendezvous
        taken: list[int] = []
        for contact in range(5):
            sent_before = dict(l_rdv.ledgers.get(fr.j, PeerLedger()).sent)
            ended = rendezvous_once(fr, hooks, slams, 10.0 * contact)
            assert [e.outcome for e in ended[fr.j]] == [COMPLETED]
            ledger = l_rdv.ledgers[fr.j].sent
            new = [lid for lid in wanted if lid in ledger and lid not in sent_before]
            # each contact delivers the next per_contact of l's landmarks, in l's order
            assert new == [lid for lid in wanted if lid not in taken][:per_contact]
            taken += new
            if len(taken) == len(wanted):
                break
        assert taken == wanted
        stats = l_rdv.stats[fr.j]
        assert stats.entries_sent == len(wanted)
        # deferred: all beyond the first per_contact, then beyond the next ones, ...
        n = len(wanted)
        assert stats.entries_deferred == sum(n - k for k in range(per_contact, n, per_contact))
        peer = screen.peers[fr.l]
        assert peer.entries_deferred == stats.entries_deferred and peer.entries_dropped == 0
        assert peer.mutes == 0 and not screen.status(50.0)[fr.l]["muted"]  # not implausible
        assert hooks[fr.j].rendezvous.stats[fr.l].entries_received == len(wanted)
    finally:
        for hook in hooks.values():
            hook.close()


def test_an_implausible_entry_counts_as_delivered_and_is_not_sent_again():
    genuine = map_delta_entries(first_rendezvous().before[first_rendezvous().l], PeerLedger(),
                                peer_id=first_rendezvous().j)[0]
    longest = max(genuine, key=lambda e: e.domain[1] - e.domain[0])
    span = longest.domain[1] - longest.domain[0]
    screen = DeltaScreen(DeltaBounds(max_domain_m=0.99 * span), mute_after=3)
    fr, hooks, slams = forging_team((), screen=screen)
    try:
        assert [e.outcome for e in rendezvous_once(fr, hooks, slams, 0.0)[fr.j]] == [COMPLETED]
        ledger = hooks[fr.l].rendezvous.ledgers[fr.j].sent
        assert longest.landmark_id in ledger  # the Ack did not ask for it again
        assert hooks[fr.l].rendezvous.stats[fr.j].entries_deferred == 0
        peer = screen.peers[fr.l]
        assert peer.entries_dropped == peer.dropped[bounds.DOMAIN] >= 1
        assert peer.entries_deferred == 0 and peer.offending_in_row == 1
        # unchanged since, so the next contact does not send it again
        sent, send = [], hooks[fr.l].link.send

        def recording(topic, msg, to=None):
            if topic is Topic.DELTA:
                sent.append(msg)
            return send(topic, msg, to=to)

        hooks[fr.l].link.send = recording
        rendezvous_once(fr, hooks, slams, 10.0)
        assert sent and longest.landmark_id not in {e.landmark_id for e in sent[-1].entries}
    finally:
        for hook in hooks.values():
            hook.close()
