"""Team link between real processes: Zenoh peers on loopback TCP, multicast scouting off.

One team for the whole module (start-up is the expensive part):

    r2 (A)  the paper arena's r2 just before its first rendezvous
    r3 (B)  r3 at that moment -- A and B perform the exchange of team_simulation
    r9 (C)  a peer that stalls (never sends its MapDelta) and is then killed (SIGKILL)
    r4 (D)  the right team name with the wrong key
    pytest  a raw Zenoh session that records the traffic and injects bad messages

Every process listens on its own port and connects to all the others.  Every wait is
bounded; the processes are killed at the end whatever happens.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")

from teamlink_fixtures import KEY, OTHER_KEY, TEAM, first_rendezvous, free_port, write_key  # noqa: E402

from firmware_bridge.teamlink import envelope  # noqa: E402
from firmware_bridge.teamlink.config import KeySpace, Topic  # noqa: E402

HERE = Path(__file__).parent
WAIT_S = 20.0


class Peer:
    """One tests/teamlink_peer.py process and its stdout events."""

    def __init__(self, robot: str, port: int, connect: list[int], key_file: Path,
                 slam_file: Path | None = None, stall: bool = False) -> None:
        self.robot = robot
        self.log = key_file.parent / f"{robot}.err"
        cmd = [sys.executable, str(HERE / "teamlink_peer.py"), "--robot", robot, "--team", TEAM,
               "--key-file", str(key_file), "--listen", f"tcp/127.0.0.1:{port}"]
        for other in connect:
            cmd += ["--connect", f"tcp/127.0.0.1:{other}"]
        if slam_file is not None:
            cmd += ["--slam", str(slam_file)]
        if stall:
            cmd.append("--stall")
        with open(self.log, "w") as err:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=err, text=True)
        self.events: queue.Queue[dict] = queue.Queue()
        self._send_lock = threading.Lock()  # commands come from the test and a detector thread
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.events.put(json.loads(line))

    def send(self, **cmd) -> None:
        with self._send_lock:
            self.proc.stdin.write(json.dumps(cmd) + "\n")
            self.proc.stdin.flush()

    def wait(self, event: str, timeout_s: float = WAIT_S, **match) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"{self.robot}: no {event} {match} within {timeout_s} s; "
                                     f"stderr: {self.log.read_text()[-1500:]}")
            try:
                item = self.events.get(timeout=left)
            except queue.Empty:
                continue
            if item["event"] == event and all(item.get(k) == v for k, v in match.items()):
                return item

    def status(self) -> dict:
        self.send(cmd="status")
        return self.wait("status")

    def poll_status(self, predicate, timeout_s: float = WAIT_S) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.status()
            if predicate(st):
                return st
            time.sleep(0.05)
        raise AssertionError(f"{self.robot}: status condition not met within {timeout_s} s")

    def detect(self, det) -> None:
        self.send(cmd="detect", peer=det.peer, range_m=det.range_m, bearing_rad=det.bearing_rad,
                  range_std_m=det.range_std_m, bearing_std_rad=det.bearing_std_rad)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=5)


@contextlib.contextmanager
def detecting(*pairs: tuple[Peer, object], period_s: float = 0.1):
    """Each peer sees its detection every ``period_s`` while the block runs, as a detector
    that sees the other robot does every frame.  One detection each would leave the pairing
    to a single 1-2 s window (``detection_max_age_s``, ``hello_max_age_s``), which a loaded
    machine can miss between the two processes; then nothing happens and the wait times out."""
    done = threading.Event()

    def run() -> None:
        while not done.is_set():
            for peer, det in pairs:
                if peer.proc.poll() is None:
                    try:
                        peer.detect(det)
                    except (BrokenPipeError, ValueError):  # killed meanwhile, pipe closed
                        pass
            done.wait(period_s)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join(timeout=5)


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("team")
    fr = first_rendezvous()
    key, wrong = write_key(tmp / "team.key"), write_key(tmp / "wrong.key", OTHER_KEY)
    slams = {}
    for rid in (fr.j, fr.l):
        slams[rid] = tmp / f"{rid}.pickle"
        slams[rid].write_bytes(pickle.dumps(fr.before[rid]))
    ports = {name: free_port() for name in ("A", "B", "C", "D", "raw")}

    def others(me: str) -> list[int]:
        return [p for n, p in ports.items() if n not in (me, "raw")]

    peers = {
        "A": Peer(fr.j, ports["A"], others("A"), key, slams[fr.j]),
        "B": Peer(fr.l, ports["B"], others("B"), key, slams[fr.l]),
        "C": Peer("r9", ports["C"], others("C"), key, slams[fr.l], stall=True),
        "D": Peer("r4", ports["D"], others("D"), wrong, slams[fr.l]),
    }
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{ports['raw']}"]))
    conf.insert_json5("connect/endpoints",
                      json.dumps([f"tcp/127.0.0.1:{ports[n]}" for n in ("A", "B")]))
    captured: list[tuple[str, bytes]] = []
    session = zenoh.open(conf)
    sub = session.declare_subscriber(
        f"polyslam/{TEAM}/**", lambda s: captured.append((str(s.key_expr), s.payload.to_bytes())))
    alive: set[str] = set()
    tokens = session.liveliness().declare_subscriber(
        f"polyslam/{TEAM}/*/alive", lambda s: alive.add(str(s.key_expr).split("/")[2]),
        history=True)
    try:
        ready = {name: peer.wait("ready") for name, peer in peers.items()}
        peers["A"].poll_status(lambda st: {"r3", "r9", "r4"} <= set(st["status"]["alive"]))
        deadline = time.monotonic() + WAIT_S
        while not {fr.j, fr.l} <= alive:  # the raw session hears A and B directly
            assert time.monotonic() < deadline, f"raw session sees only {alive}"
            time.sleep(0.05)
        yield {"fr": fr, "peers": peers, "ready": ready, "session": session,
               "captured": captured}
    finally:
        tokens.undeclare()
        sub.undeclare()
        session.close()
        for peer in peers.values():
            with_quit = peer.proc.poll() is None
            if with_quit:
                try:
                    peer.send(cmd="quit")
                    peer.proc.wait(timeout=3)
                except (OSError, subprocess.TimeoutExpired):
                    pass
            peer.kill()


def test_a_peer_killed_mid_exchange_leaves_the_map_unchanged(team):
    a, c = team["peers"]["A"], team["peers"]["C"]
    fr = team["fr"]
    before = team["ready"]["A"]["digest"]
    dets = fr.detections()
    # A sent its delta and C acknowledged it: the exchange is half done
    with detecting((c, dets[fr.l].__class__(**{**dets[fr.l].__dict__, "robot": "r9"})),
                   (a, dets[fr.j].__class__(**{**dets[fr.j].__dict__, "peer": "r9"}))):
        st = a.poll_status(lambda st: (st["status"]["peers"].get("r9", {}).get("rendezvous")
                                       or {}).get("entries_sent", 0) > 0)
    assert st["status"]["open_sessions"] == ["r9"]
    assert st["digest"] == before
    c.kill()
    ended = a.wait("ended", peer="r9")
    assert ended["outcome"] == "peer-lost"
    assert not ended["applied"]
    assert ended["digest"] == before
    assert a.status()["digest"] == before


def test_two_processes_exchange_authenticated_maps_like_team_simulation(team):
    a, b = team["peers"]["A"], team["peers"]["B"]
    fr = team["fr"]
    dets = fr.detections()
    with detecting((a, dets[fr.j]), (b, dets[fr.l])):
        ended = {p.robot: p.wait("ended", peer=peer) for p, peer in ((a, fr.l), (b, fr.j))}
    for rid, end in ended.items():
        assert end["outcome"] == "completed" and end["applied"] and end["acked"]
        after = fr.after[rid]
        n = after.landmarks.count
        assert end["landmarks"] == n
        assert end["ids"] == [int(i) for i in after.landmarks.ids[:n]]
        np.testing.assert_allclose(end["x"], after.ekf.x, rtol=1e-6, atol=1e-9)
        assert end["digest"] != team["ready"]["A" if rid == fr.j else "B"]["digest"]
    counters = a.status()["status"]["counters"]
    assert counters["accepted"] >= 3 and counters["dropped_malformed"] == 0


def test_a_process_with_the_wrong_key_is_ignored_and_counted(team):
    a, d = team["peers"]["A"], team["peers"]["D"]
    fr = team["fr"]
    before = a.status()
    dets = fr.detections()
    with detecting((d, dets[fr.l].__class__(**{**dets[fr.l].__dict__, "robot": "r4"}))):
        st = a.poll_status(lambda st: st["status"]["counters"]["dropped_bad_tag"]
                           > before["status"]["counters"]["dropped_bad_tag"])
    assert "r4" not in st["status"]["peers"]
    assert st["status"]["counters"]["accepted"] == before["status"]["counters"]["accepted"]
    assert st["digest"] == before["digest"]
    assert d.status()["status"]["counters"]["accepted"] == 0


def test_injected_malformed_and_replayed_messages_change_nothing(team):
    a = team["peers"]["A"]
    fr = team["fr"]
    session = team["session"]
    keys = KeySpace(TEAM)
    # B's messages to A, as the raw session saw them during the exchange
    seen = dict(team["captured"])
    hello_key = keys.message(fr.l, Topic.HELLO, fr.j)
    delta_key = keys.message(fr.l, Topic.DELTA, fr.j)
    assert hello_key in seen and delta_key in seen, "the exchange test must run first"
    before = a.status()
    c0 = before["status"]["counters"]
    flipped = bytearray(seen[delta_key])
    flipped[-40] ^= 0x01  # a payload byte: the tag no longer verifies
    forged_epoch = int(time.time() * 1e6) + 10**9
    bad_payload = envelope.seal(KEY, hello_key, envelope.Kind.WIRE, TEAM, fr.l, forged_epoch,
                                1, forged_epoch, b"PS\x01\x01garbage")
    injections = [
        (hello_key, seen[hello_key]),            # replay
        (delta_key, seen[delta_key]),            # replay
        (delta_key, bytes(flipped)),             # bad tag
        (hello_key, b"\x00" * 7),                # malformed
        (hello_key, bad_payload),                # authentic envelope, malformed frame
        (hello_key.replace(f"/{TEAM}/", "/other/"), seen[hello_key]),  # not subscribed
    ]
    for key, data in injections:
        session.put(key, data)
    st = a.poll_status(lambda st: st["status"]["counters"]["received"] >= c0["received"] + 5)
    c1 = st["status"]["counters"]
    assert c1["dropped_replay"] == c0["dropped_replay"] + 2
    assert c1["dropped_bad_tag"] == c0["dropped_bad_tag"] + 1
    assert c1["dropped_malformed"] == c0["dropped_malformed"] + 2
    assert c1["accepted"] == c0["accepted"]
    assert st["digest"] == before["digest"]
    assert st["status"]["open_sessions"] == []


def test_a_peer_that_leaves_withdraws_its_token(team):
    a, b = team["peers"]["A"], team["peers"]["B"]
    b.send(cmd="quit")
    assert b.proc.wait(timeout=10) == 0
    st = a.poll_status(lambda st: team["fr"].l not in st["status"]["alive"])
    assert "r9" not in st["status"]["alive"]  # killed earlier


def test_a_daemon_whose_listen_endpoint_is_taken_says_so_in_one_line(tmp_path):
    """`polyslam run` with a [team] listen endpoint another process holds: one line naming
    the robot and the team link, exit status 1 (a restart may find it free), no traceback."""
    import socket

    write_key(tmp_path / "team.key")
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        config = tmp_path / "r3.toml"
        config.write_text(
            'robot_id = "r3"\n[serial]\nurl = "k3emu://paper?robot=r3&pace=0"\n'
            '[motion]\nplan = "idle"\n[state]\ndir = "state"\n'
            f'[team]\nteam = "{TEAM}"\nkey_file = "team.key"\n'
            f'listen = ["tcp/127.0.0.1:{port}"]\nmulticast_scouting = false\n')
        proc = subprocess.run([sys.executable, "-m", "firmware_bridge.cli", "-q", "run",
                               "--config", str(config), "--max-steps", "2"],
                              capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith("polyslam: error: r3: team link: cannot open the Zenoh session")
    assert str(port) in line
