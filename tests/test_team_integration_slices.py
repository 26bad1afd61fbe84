"""A received MapDelta is integrated in bounded slices (issue 11): the preparation spread
over service calls by a CPU budget, the map changed only by one atomic apply, the same
result as the whole integration, and a filter that moves on between the slices."""

from __future__ import annotations

import copy
import itertools
from dataclasses import replace

import numpy as np
import pytest
from teamlink_fixtures import KEY, config, first_rendezvous, same_map

from firmware_bridge.teamlink.config import Topic
from firmware_bridge.teamlink.daemon_hook import TeamHook
from firmware_bridge.teamlink.link import TeamLink
from firmware_bridge.teamlink.loopback import LoopbackNetwork
from firmware_bridge.teamlink.rendezvous import (
    COMPLETED,
    SUPERSEDED,
    TIMEOUT,
    Rendezvous,
    RendezvousConfig,
    slam_digest,
)
from slam_core.team import exchange, wire
from slam_core.team.exchange import DeltaIntegration, PeerLedger, map_delta_entries
from slam_core.team.transform import frame_transform

SLICE_S = 0.0025


def ticking_clock(step_s: float = 0.001):
    """A CPU clock that advances ``step_s`` per reading: a budget of ``SLICE_S`` is then
    about ``SLICE_S / step_s`` units of work per call, whatever the machine's load."""
    ticks = itertools.count()
    return lambda: next(ticks) * step_s


def sharp_entries(n: int, first_id: int = 50_000) -> tuple[wire.PolyEntry, ...]:
    """Sharply bent entries near the sender (each needs many chain vertices and fits):
    small versions of what a key holder sends to hit the rendezvous budgets."""
    return tuple(wire.PolyEntry(landmark_id=first_id + i, axis=i % 2, xi_ref=0.0,
                                shape=(150.0, 0.0, 0.0), c0=-1.0 + 0.05 * i,
                                domain=(-0.15, 0.15), c0_var=1e-3, revision=0)
                 for i in range(n))


def team(forged=(), *, slice_s: float | None = SLICE_S, **rdv):
    """The first rendezvous on a loopback network; l's deltas carry ``forged`` as well;
    j's integration budgeted on a ticking clock."""
    fr = first_rendezvous()
    net = LoopbackNetwork()
    cfg = RendezvousConfig(integration_slice_s=slice_s, **rdv)
    hooks = {}
    for r in (fr.j, fr.l):
        link = TeamLink(config(r), key=KEY, network=net).open()
        clock = ticking_clock() if r == fr.j else ticking_clock(1.0)
        hooks[r] = TeamHook(link, Rendezvous(r, cfg, cpu_clock=clock))
    send = hooks[fr.l].link.send

    def send_forged(topic, msg, to=None):
        if topic is Topic.DELTA and forged:
            msg = wire.MapDelta(sender_id=msg.sender_id, seq=msg.seq,
                                rendezvous_id=msg.rendezvous_id, entries=msg.entries + forged,
                                removed=msg.removed)
        return send(topic, msg, to=to)

    hooks[fr.l].link.send = send_forged
    slams = {r: copy.deepcopy(fr.before[r]) for r in hooks}
    return fr, net, hooks, slams


@pytest.fixture
def closing():
    opened = []
    yield opened
    for hooks in opened:
        for hook in hooks.values():
            hook.close()


def job_of(hook):
    sessions = list(hook.rendezvous.sessions.values())
    return sessions[0].job if sessions else None


def test_a_delta_is_integrated_a_slice_per_call_and_applied_at_once(closing):
    forged = sharp_entries(12)
    fr, net, hooks, slams = team(forged)
    closing.append(hooks)
    sync = team(forged, slice_s=None)
    closing.append(sync[2])
    for r, det in fr.detections().items():  # the whole delta at once, for comparison
        sync[2][r].local_detection(det)
    sync_ended = pump_all(sync[2], sync[3])
    for r, det in fr.detections().items():  # (detections older than 1 s are refused)
        hooks[r].local_detection(det)
    before = slam_digest(slams[fr.j])
    j, l_hook = hooks[fr.j], hooks[fr.l]
    units_per_call, applied_at, ended = [], None, []
    for call in range(2000):
        l_hook.service(slams[fr.l], 0.001 * call)
        job = job_of(j)
        done_before = job.units_done if job is not None else None
        report = j.service(slams[fr.j], 0.001 * call)
        ended += report.ended
        job_after = job_of(j)
        if job is not None and job_after is job:
            units_per_call.append(job.units_done - done_before)
        acks = [r for r in net.puts() if f"{fr.j}/ack/" in r.key]
        if applied_at is None:
            if slam_digest(slams[fr.j]) != before:
                applied_at = call
                # the apply is the call's only work, and its Ack goes out with it
                assert job is not None and job.done and job_after is None and acks
            else:
                assert not acks  # nothing acknowledged before the map took the delta
        if ended:
            break
    assert applied_at is not None and [e.outcome for e in ended] == [COMPLETED]
    # bounded work per call: ~SLICE_S of the (ticking) CPU clock, at least one unit
    assert max(units_per_call) <= 3 and len(units_per_call) >= 50
    assert ended[0].integrate_calls == len(units_per_call) + 2  # the first and the apply
    # the same map as the delta integrated whole (the filter did not move meanwhile)
    assert [e.outcome for e in sync_ended[fr.j]] == [COMPLETED]
    assert sync_ended[fr.j][0].integrate_calls == 0
    assert same_map(slams[fr.j], sync[3][fr.j])
    assert ended[0].report.received == sync_ended[fr.j][0].report.received > len(forged)


def pump_all(hooks, slams, rounds: int = 8):
    ended = {r: [] for r in hooks}
    for i in range(rounds):
        for r, hook in hooks.items():
            ended[r] += hook.service(slams[r], 0.001 * i).ended
    return ended


def test_an_integration_outlives_the_handshake_timeout_not_its_own(closing):
    fr, net, hooks, slams = team(sharp_entries(12), timeout_s=0.5, integration_timeout_s=2.0)
    closing.append(hooks)
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    digest = slam_digest(slams[fr.j])
    j = hooks[fr.j]
    for call in range(4):  # both deltas out, j integrating l's
        for r, hook in hooks.items():
            hook.service(slams[r], 0.01 * call)
    assert job_of(j) is not None
    assert j.service(slams[fr.j], 1.0).ended == ()  # past timeout_s: still integrating
    assert job_of(j) is not None
    ended = j.service(slams[fr.j], 2.2).ended  # past integration_timeout_s
    assert [(e.outcome, e.delta_applied) for e in ended] == [(TIMEOUT, False)]
    assert slam_digest(slams[fr.j]) == digest


def test_a_peer_that_starts_over_mid_integration_leaves_the_map_unchanged(closing):
    fr, net, hooks, slams = team(sharp_entries(12))
    closing.append(hooks)
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    digest = slam_digest(slams[fr.j])
    j, l_rdv = hooks[fr.j], hooks[fr.l].rendezvous
    for call in range(4):
        for r, hook in hooks.items():
            hook.service(slams[r], 0.01 * call)
    assert job_of(j) is not None and not job_of(j).done
    # l starts a new session (a new Hello): j's work on the old delta is thrown away
    hello = l_rdv.sessions[fr.j].own_hello
    restart = wire.Hello(**{**{f: getattr(hello, f) for f in hello.__dataclass_fields__},
                            "seq": hello.seq + 100})
    j.rendezvous.on_message(slams[fr.j], restart, 0.1)
    assert [e.outcome for e in j.rendezvous.take_ended()] == [SUPERSEDED]
    assert slam_digest(slams[fr.j]) == digest


# --- the filter moves on between the slices ----------------------------------------------


def _job(slam, delta):
    """Integration of ``delta`` with the identity transform: l stands 1 m in front of j,
    facing it (j's start pose at the origin)."""
    tiny = np.eye(3) * 1e-6
    T = frame_transform(np.zeros(3), np.array([1.0, 0.0, np.pi]), 1.0, 0.0, 0.0, tiny, tiny,
                        tiny)
    return DeltaIntegration(slam, delta, T, tiny, tiny, align=False, receiver_id="j")


def _prepared(shift_m: float = 0.01):
    """j's map, and the preparation of a delta from a third robot holding j's own walls
    ``shift_m`` off: every entry overlaps one of j's landmarks."""
    j_map = copy.deepcopy(first_rendezvous().before[first_rendezvous().j])
    entries, _ = map_delta_entries(j_map, PeerLedger())
    entries = tuple(replace(e, c0=e.c0 + shift_m) for e in entries)
    delta = wire.decode(wire.encode(wire.MapDelta("k", 1, 1, entries, ())))
    job = _job(j_map, delta)
    while job.step():
        pass
    assert job._covered, "every entry overlaps j's map"
    return j_map, job, delta


def test_an_overlap_follows_the_landmark_c0_moved_since_the_preparation():
    live, job, delta = _prepared()
    shift_m = 1e-3
    live.ekf.x[3:3 + live.landmarks.count] += shift_m  # the filter moved on meanwhile
    moved = copy.deepcopy(live)
    report = job.apply(live)
    fresh = _job(moved, delta)  # prepared on the moved map from the start
    while fresh.step():
        pass
    again = fresh.apply(moved)
    assert report.stale == 0 and report.merged == again.merged > 0
    assert same_map(live, moved, rtol=1e-9, atol=1e-12)


def test_an_overlapped_landmark_removed_since_the_preparation_loses_its_overlap():
    live, job, _ = _prepared()
    gone = job._covered[0].landmark_id
    slot = int(np.flatnonzero(live.landmarks.ids[:live.landmarks.count] == gone)[0])
    live.landmarks.pop(slot, live.ekf.remove_landmark(slot))
    count = live.landmarks.count
    report = job.apply(live)
    assert report.stale == sum(c.landmark_id == gone for c in job._covered) >= 1
    assert live.landmarks.count == count + report.created
    assert live.ekf.dim == 3 + live.landmarks.count
    assert np.all(np.isfinite(live.ekf.P)) and np.allclose(live.ekf.P, live.ekf.P.T)
    assert gone not in live.landmarks.ids[:live.landmarks.count]


def test_apply_before_the_preparation_is_done_is_refused():
    live = copy.deepcopy(first_rendezvous().before[first_rendezvous().j])
    entries, _ = map_delta_entries(live, PeerLedger())
    job = _job(live, wire.MapDelta("k", 1, 1, entries, ()))
    job.step()
    with pytest.raises(RuntimeError):
        job.apply(live)


def test_what_a_service_call_spends_receiving_counts_against_its_slice(closing):
    fr, net, hooks, slams = team(sharp_entries(12))
    closing.append(hooks)
    for r, det in fr.detections().items():
        hooks[r].local_detection(det)
    j = hooks[fr.j]
    for call in range(4):  # both deltas out, j integrating l's
        for r, hook in hooks.items():
            hook.service(slams[r], 0.01 * call)
    job = job_of(j)
    assert job is not None and not job.done
    ticks = itertools.count()
    spent = [0.0]  # CPU the call spends receiving, on top of 1 ms per clock reading
    j.rendezvous.cpu_clock = lambda: next(ticks) * 0.001 + spent[0]
    real_poll = j.link.poll

    def costly_poll(timeout_s):
        spent[0] += 0.004  # more than the slice: nothing left for the integration
        return real_poll(timeout_s)

    units = []
    for call, poll in enumerate((real_poll, costly_poll, real_poll)):
        j.link.poll = poll
        before = job.units_done
        j.service(slams[fr.j], 0.05 + 0.01 * call)
        units.append(job.units_done - before)
    # a quiet call spends its slice (2-3 units at 1 ms a reading); a call whose receiving
    # took the slice still advances by one unit, no more
    assert units[0] >= 2 and units[2] >= 2 and units[1] == 1, units


def test_overlaps_beyond_the_cap_are_not_fused_the_most_certain_are():
    uncapped, whole_job, _ = _prepared()
    whole = whole_job.apply(uncapped)
    live, job, _ = _prepared()
    eligible = whole.merged + whole.gated + whole.already_held
    assert eligible >= 4 and whole.capped == 0
    job.max_overlaps = 2
    fused = []
    real_fuse = exchange.fuse

    def spy(slam, prior, rest_cov, t_a, overlaps, new, limit, **options):
        fused.extend(overlaps)
        return real_fuse(slam, prior, rest_cov, t_a, overlaps, new, limit, **options)

    exchange.fuse = spy
    try:
        report = job.apply(live)
    finally:
        exchange.fuse = real_fuse
    assert report.capped == eligible - 2 and len(fused) == 2
    assert report.merged + report.gated == 2
    prepared = sorted(c.overlap.var for c in job._covered)
    assert sorted(ov.var for ov in fused) == prepared[:2]
