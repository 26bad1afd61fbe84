"""Team-link benchmark: message round trips between two processes over Zenoh on loopback.

``run_team_link_bench()`` starts an echo peer in a child process (``python -m
firmware_bridge.teamlink.bench echo ...``: answers a Hello with a Hello and a MapDelta with
an Ack), connects to it over ``tcp/127.0.0.1`` with multicast scouting off, and times
round trips of a Hello and of a 40-entry MapDelta, each sealed, sent, verified, decoded,
answered, and verified again.  It also times the envelope alone (seal, verify) and the
deep copy of a 64-landmark filter that makes a merge atomic.  ``polyslam bench --team``
prints :func:`format_team_link_bench` of the result.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from firmware_bridge.teamlink import envelope
from firmware_bridge.teamlink.config import TeamLinkConfig, Topic, write_team_key
from firmware_bridge.teamlink.link import Received, TeamLink
from slam_core.team import wire

TEAM = "bench"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _summary(samples_s: list[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(samples_s)
    return {"n": len(ms), "median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "max": float(ms.max())}


def bench_hello(sender: str = "bench", peer: str = "echo", seq: int = 1) -> wire.Hello:
    return wire.Hello(sender_id=sender, peer_id=peer, seq=seq, step=100, time_s=100.0,
                      pose=(1.0, 2.0, 0.5), pose_cov=(1e-4, 0.0, 0.0, 1e-4, 0.0, 1e-5),
                      range_m=0.8, bearing_rad=0.1, range_std_m=0.02, bearing_std_rad=0.0175,
                      wants_map=True)


def bench_delta(n_entries: int = 40, seq: int = 2) -> wire.MapDelta:
    entries = tuple(wire.PolyEntry(landmark_id=i, axis=i % 2, xi_ref=0.1 * i,
                                   shape=(0.01, -0.02, 0.3), c0=1.0 + 0.05 * i,
                                   domain=(0.1 * i - 0.4, 0.1 * i + 0.4), c0_var=1e-4,
                                   revision=3) for i in range(n_entries))
    return wire.MapDelta(sender_id="bench", seq=seq, rendezvous_id=1, entries=entries,
                         removed=())


def _round_trip(link: TeamLink, send: Callable[[int], None], is_answer: Callable[[Any, int], bool],
                n: int, timeout_s: float) -> list[float]:
    out = []
    for i in range(n):
        t0 = time.perf_counter()
        send(i)
        deadline = time.monotonic() + timeout_s
        while True:
            item = link.poll(timeout_s=max(0.0, deadline - time.monotonic()))
            if item is None:
                raise TimeoutError(f"no answer within {timeout_s} s")
            if isinstance(item, Received) and is_answer(item.message, i):
                break
        out.append(time.perf_counter() - t0)
    return out


def run_team_link_bench(rounds: int = 300, timeout_s: float = 5.0) -> dict[str, Any]:
    """Round-trip latencies over Zenoh on loopback, and the envelope and copy costs."""
    from firmware_bridge.core_bench import bench_scene

    result: dict[str, Any] = {"rounds": rounds, "transport": "zenoh peer, tcp/127.0.0.1, "
                                                            "multicast scouting off"}
    hello, delta = bench_hello(), bench_delta(40)
    key_expr = f"polyslam/{TEAM}/bench/delta/echo"
    key = bytes(range(32))
    frame = wire.encode(delta)
    sealed = envelope.seal(key, key_expr, envelope.Kind.WIRE, TEAM, "bench", 1, 1, 0, frame)
    hello_frame = wire.encode(hello)
    hello_sealed = envelope.seal(key, f"polyslam/{TEAM}/bench/hello/echo", envelope.Kind.WIRE,
                                 TEAM, "bench", 1, 1, 0, hello_frame)
    result["hello_bytes"] = {"wire": len(hello_frame), "envelope": len(hello_sealed)}
    result["delta40_bytes"] = {"wire": len(frame), "envelope": len(sealed)}
    result["seal_us"] = _per_call_us(lambda: envelope.seal(
        key, key_expr, envelope.Kind.WIRE, TEAM, "bench", 1, 1, 0, frame))
    result["open_us"] = _per_call_us(lambda: envelope.open_envelope(sealed, key_expr, key, TEAM))
    result["encode_delta40_us"] = _per_call_us(lambda: wire.encode(delta), n=300)
    result["decode_delta40_us"] = _per_call_us(lambda: wire.decode(frame), n=300)
    _, slam = bench_scene(64)
    copies = []
    for _ in range(200):
        t0 = time.perf_counter()
        copy.deepcopy(slam)
        copies.append(time.perf_counter() - t0)
    result["deepcopy_64_landmarks_ms"] = _summary(copies)

    with tempfile.TemporaryDirectory() as tmp:
        key_file = Path(tmp) / "bench.key"
        write_team_key(key_file)
        port = _free_port()
        echo = subprocess.Popen(
            [sys.executable, "-m", "firmware_bridge.teamlink.bench", "echo", "--key",
             str(key_file), "--listen", f"tcp/127.0.0.1:{port}"],
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        link = None
        try:
            if echo.stdout is None or echo.stdout.readline().strip() != "ready":
                raise RuntimeError("the echo peer did not start")
            cfg = TeamLinkConfig(team=TEAM, robot_id="bench", key_file=key_file,
                                 connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False,
                                 detections="none")
            link = TeamLink(cfg).open()
            _warm_up(link, timeout_s)
            seq = [10]

            def send_hello(i: int) -> None:
                link.send(Topic.HELLO, bench_hello(seq=seq[0] + i), to="echo")

            result["hello_rtt_ms"] = _summary(_round_trip(
                link, send_hello, lambda m, i: isinstance(m, wire.Hello) and m.seq == seq[0] + i,
                rounds, timeout_s))

            def send_delta(i: int) -> None:
                link.send(Topic.DELTA, bench_delta(40, seq=1000 + i), to="echo")

            result["delta40_ack_rtt_ms"] = _summary(_round_trip(
                link, send_delta, lambda m, i: isinstance(m, wire.Ack) and m.acked_seq == 1000 + i,
                rounds, timeout_s))
            counters = link.counters()
            result["dropped"] = (counters.dropped_bad_tag + counters.dropped_malformed
                                 + counters.dropped_replay + counters.dropped_wrong_team)
        finally:
            if link is not None:
                link.close()
            echo.terminate()
            try:
                echo.wait(timeout=5)
            except subprocess.TimeoutExpired:
                echo.kill()
                echo.wait()
    return result


def _per_call_us(fn: Callable[[], object], n: int = 2000) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def _warm_up(link: TeamLink, timeout_s: float) -> None:
    """Hellos until the first answer: the peers have met and subscriptions are in place."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        link.send(Topic.HELLO, bench_hello(seq=1), to="echo")
        item = link.poll(timeout_s=0.1)
        if isinstance(item, Received):
            while link.poll(timeout_s=0.05) is not None:
                pass
            return
    raise TimeoutError("the echo peer never answered")


def format_team_link_bench(result: dict[str, Any]) -> str:
    def row(name: str, s: dict[str, float]) -> str:
        return f"  {name:<34} {s['median']:8.3f} {s['p99']:8.3f} {s['max']:8.3f}   (n={s['n']})"

    return "\n".join([
        f"team link ({result['transport']}), {result['rounds']} round trips each",
        f"  {'':<34} {'median':>8} {'p99':>8} {'max':>8}   [ms]",
        row("Hello -> Hello", result["hello_rtt_ms"]),
        row("MapDelta (40 entries) -> Ack", result["delta40_ack_rtt_ms"]),
        row("deep copy of a 64-landmark filter", result["deepcopy_64_landmarks_ms"]),
        f"  sizes: Hello {result['hello_bytes']['wire']} B wire, "
        f"{result['hello_bytes']['envelope']} B enveloped; MapDelta(40) "
        f"{result['delta40_bytes']['wire']} B wire, {result['delta40_bytes']['envelope']} B "
        f"enveloped",
        f"  envelope: seal {result['seal_us']:.1f} us, verify {result['open_us']:.1f} us "
        f"(40-entry delta); wire encode {result['encode_delta40_us']:.0f} us, decode "
        f"{result['decode_delta40_us']:.0f} us; dropped {result['dropped']}",
    ])


def _echo_main(argv: list[str]) -> int:
    """The echo peer: answers Hello with Hello and MapDelta with Ack until terminated."""
    p = argparse.ArgumentParser(prog="firmware_bridge.teamlink.bench echo")
    p.add_argument("--key", type=Path, required=True)
    p.add_argument("--listen", required=True)
    args = p.parse_args(argv)
    cfg = TeamLinkConfig(team=TEAM, robot_id="echo", key_file=args.key, listen=(args.listen,),
                         multicast_scouting=False, detections="none")
    with TeamLink(cfg) as link:
        print("ready", flush=True)
        while True:
            item = link.poll(timeout_s=1.0)
            if not isinstance(item, Received):
                continue
            msg = item.message
            if isinstance(msg, wire.Hello):
                link.send(Topic.HELLO, bench_hello("echo", msg.sender_id, msg.seq), to=msg.sender_id)
            elif isinstance(msg, wire.MapDelta):
                link.send(Topic.ACK, wire.Ack(sender_id="echo", acked_seq=msg.seq,
                                              applied=len(msg.entries)), to=msg.sender_id)


if __name__ == "__main__":
    if sys.argv[1:2] == ["echo"]:
        sys.exit(_echo_main(sys.argv[2:]))
    out = run_team_link_bench()
    print(format_team_link_bench(out))
    if os.environ.get("POLYSLAM_BENCH_JSON"):
        print(json.dumps(out, indent=2))
