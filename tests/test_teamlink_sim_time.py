"""The team hook as `polyslam run --sim-clock` drives it: only what the link received before
the period was released is handled (the rest at the next call), and the integration slices
counted in readings of a counting clock, not in CPU time."""

from __future__ import annotations

import itertools

from teamlink_fixtures import KEY, config

from firmware_bridge.daemon.clock import CountingCpuClock
from firmware_bridge.teamlink.config import Topic
from firmware_bridge.teamlink.daemon_hook import TeamHook
from firmware_bridge.teamlink.link import TeamLink
from firmware_bridge.teamlink.loopback import LoopbackNetwork
from slam_core.config import SlamConfig
from slam_core.slam import PolySlam
from slam_core.team import wire


def test_what_arrives_after_the_release_waits_for_the_next_period():
    ticks = itertools.count(1)
    net = LoopbackNetwork()
    r3 = TeamLink(config("r3"), key=KEY, network=net, clock=lambda: float(next(ticks))).open()
    r2 = TeamLink(config("r2"), key=KEY, network=net).open()
    try:
        hook = TeamHook(r3)
        slam = PolySlam(SlamConfig())
        # r2's presence is stamped 1, its Acks 2 and 3
        for seq in (1, 2):
            r2.send(Topic.ACK, wire.Ack(sender_id="r2", acked_seq=seq, applied=0), to="r3")
        assert hook.service(slam, received_before_s=1.0).processed == 0  # all after it
        assert hook.service(slam, received_before_s=3.0).processed == 2  # presence, Ack 1
        assert hook.service(slam, received_before_s=3.0).processed == 0  # Ack 2 still held
        r2.send(Topic.ACK, wire.Ack(sender_id="r2", acked_seq=3, applied=0), to="r3")  # at 4
        assert hook.service(slam, received_before_s=4.5).processed == 2  # in order
        assert hook.service(slam).processed == 0  # nothing left, nothing lost
    finally:
        r2.close()
        r3.close()


def test_a_counting_cpu_clock_moves_one_step_a_reading():
    clock = CountingCpuClock(0.001)
    assert [clock() for _ in range(4)] == [0.0, 0.001, 0.002, 0.003]
