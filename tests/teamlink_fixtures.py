"""Shared inputs of the team-link tests (imported by tests/test_teamlink_*.py and by the
helper process tests/teamlink_peer.py)."""

from __future__ import annotations

import copy
import functools
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_bridge.team_simulation import TeamSimulation
from firmware_bridge.teamlink.config import TeamLinkConfig
from firmware_bridge.teamlink.detection import PeerDetection
from mock_hw.detector import Detection, DetectorModel
from mock_hw.world import load_world
from slam_core.slam import PolySlam

KEY = bytes(range(32))
"""The team key of the tests (never a real one)."""
OTHER_KEY = bytes(range(100, 132))
TEAM = "test"


def write_key(path: Path, key: bytes = KEY, mode: int = 0o600) -> Path:
    path.write_text(key.hex() + "\n")
    os.chmod(path, mode)
    return path


def config(robot_id: str, key_file: Path | str = "unused.key", **kwargs) -> TeamLinkConfig:
    kwargs.setdefault("backend", "loopback")
    kwargs.setdefault("multicast_scouting", False)
    return TeamLinkConfig(team=kwargs.pop("team", TEAM), robot_id=robot_id,
                          key_file=Path(key_file), **kwargs)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class FirstRendezvous:
    """The paper arena's first rendezvous (seed 0), as team_simulation performs it."""

    j: str
    l: str
    step: int
    before: dict[str, PolySlam]
    after: dict[str, PolySlam]
    det_jl: Detection
    det_lj: Detection
    model: DetectorModel

    def detections(self, time_s: float | None = None) -> dict[str, PeerDetection]:
        """Each robot's detection of the other, as a detector process would publish it."""
        t = time.time() if time_s is None else time_s
        m = self.model
        return {
            self.j: PeerDetection(robot=self.j, peer=self.l, range_m=self.det_jl.range_m,
                                  bearing_rad=self.det_jl.bearing_rad,
                                  range_std_m=m.range_std_m,
                                  bearing_std_rad=m.bearing_std_rad, time_s=t),
            self.l: PeerDetection(robot=self.l, peer=self.j, range_m=self.det_lj.range_m,
                                  bearing_rad=self.det_lj.bearing_rad,
                                  range_std_m=m.range_std_m,
                                  bearing_std_rad=m.bearing_std_rad, time_s=t),
        }


class _Captured(Exception):
    pass


@functools.lru_cache(maxsize=1)
def first_rendezvous() -> FirstRendezvous:
    """Run the paper team experiment to its first rendezvous (about 1.5 s) and capture it."""
    found: dict = {}

    class Capture(TeamSimulation):
        def rendezvous(self, a_j, a_l, det_jl, det_lj) -> None:
            before = {a.robot_id: copy.deepcopy(a.slam) for a in (a_j, a_l)}
            super().rendezvous(a_j, a_l, det_jl, det_lj)
            found.update(j=a_j.robot_id, l=a_l.robot_id, step=a_j.k, before=before,
                         after={a.robot_id: copy.deepcopy(a.slam) for a in (a_j, a_l)},
                         det_jl=det_jl, det_lj=det_lj, model=self.detector)
            raise _Captured

    try:
        Capture(load_world(), seed=0).run()
    except _Captured:
        return FirstRendezvous(**found)
    raise AssertionError("no rendezvous in the paper arena, seed 0")


def same_map(a: PolySlam, b: PolySlam, rtol: float = 1e-6, atol: float = 1e-9) -> bool:
    la, lb = a.landmarks, b.landmarks
    return (la.count == lb.count and np.array_equal(la.ids[:la.count], lb.ids[:lb.count])
            and np.allclose(a.ekf.x, b.ekf.x, rtol=rtol, atol=atol)
            and np.allclose(a.ekf.P, b.ekf.P, rtol=rtol, atol=atol)
            and np.allclose(la.shape[:la.count], lb.shape[:lb.count], rtol=rtol, atol=atol))


def integrating(hooks) -> bool:
    """A MapDelta is being integrated by one of ``hooks`` (TeamHooks by robot)."""
    return any(s.job is not None for h in hooks.values() for s in h.rendezvous.sessions.values())


def pump(hooks, slams, now: float = 0.0, rounds: int = 4) -> dict[str, list]:
    """``rounds`` service calls per robot, and more while a MapDelta is being integrated
    (a slice per call) and until its Ack is delivered; the sessions ended, by robot."""
    ended: dict[str, list] = {r: [] for r in hooks}
    i = quiet = 0
    while (i < rounds or quiet < 3) and i < 2000:
        for r, hook in hooks.items():
            ended[r] += hook.service(slams[r], now + 0.001 * i).ended
        quiet = 0 if integrating(hooks) else quiet + 1
        i += 1
    return ended
