"""TeamHook with a pose history: each detection paired with the pose of its own time.

The paper arena's first rendezvous (tests/teamlink_fixtures.py) on the loopback backend;
the robots' histories are filled by hand so that the latest step is *not* the pose at the
detection, as on a loaded machine or with a slow detector.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from teamlink_fixtures import KEY, first_rendezvous, pump, same_map
from test_teamlink_loopback import _close_links, link  # noqa: F401  (closes the links)

from firmware_bridge.teamlink.daemon_hook import TeamHook
from firmware_bridge.teamlink.detection import PeerDetection
from firmware_bridge.teamlink.envelope import open_envelope
from firmware_bridge.teamlink.loopback import LoopbackNetwork
from firmware_bridge.teamlink.rendezvous import COMPLETED, Rendezvous
from slam_core.geometry import wrap_angle
from slam_core.pose_history import PoseHistory
from slam_core.team import wire
from slam_core.team.transform import frame_transform

T0 = 1_765_650_000.0
"""Wall-clock time of the detections (s since the epoch)."""
TURN = math.radians(10.0)
"""How far each robot turned between the detection and its next step."""

class Wall:
    """A wall clock the test sets."""

    def __init__(self, now_s: float) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def team(pairing: str = "detection-time"):
    fr = first_rendezvous()
    net = LoopbackNetwork()
    wall = Wall(T0 + 1.05)
    hooks = {}
    for r in (fr.j, fr.l):
        hooks[r] = TeamHook(link(r, net), Rendezvous(r), poses=PoseHistory(), pairing=pairing,
                            wall_clock=wall, clock=lambda: 0.0)
    slams = {r: copy.deepcopy(fr.before[r]) for r in hooks}
    return fr, wall, hooks, slams, net


def turned(pose: np.ndarray, angle_rad: float) -> np.ndarray:
    out = pose.copy()
    out[2] = wrap_angle(out[2] + angle_rad)
    return out


def driven(pose: np.ndarray, distance_m: float, angle_rad: float) -> np.ndarray:
    """``pose`` moved ``distance_m`` along its heading and turned by ``angle_rad``."""
    out = turned(pose, angle_rad)
    out[:2] += distance_m * np.array([math.cos(pose[2]), math.sin(pose[2])])
    return out


def fill(fr, hooks, slams, turn_rad: float = TURN) -> None:
    """Step at the detection (T0), then one after it (T0 + 1 s) having turned."""
    for r, hook in hooks.items():
        ekf = slams[r].ekf
        hook.poses.add(T0, ekf.pose, ekf.pose_cov)
        hook.poses.add(T0 + 1.0, turned(ekf.pose, turn_rad), ekf.pose_cov)


def test_the_rendezvous_uses_the_pose_at_the_detection_not_the_latest_step():
    fr, wall, hooks, slams, net = team()
    fill(fr, hooks, slams)
    for r, det in fr.detections(T0).items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams)
    for r in hooks:
        assert [e.outcome for e in ended[r]] == [COMPLETED]
        assert ended[r][0].pair_dt_s == 0.0 and ended[r][0].pose_gap_s == 0.0
        # exactly the team simulation's exchange: its poses are the detection's
        assert same_map(slams[r], fr.after[r]), r
        assert hooks[r].detections.paired == 1


def test_pairing_with_the_latest_step_is_off_by_the_turn():
    fr, wall, hooks, slams, net = team(pairing="latest-step")
    fill(fr, hooks, slams)
    for r, det in fr.detections(T0).items():
        hooks[r].local_detection(det)
    ended = pump(hooks, slams)
    j, l = fr.j, fr.l
    before = fr.before
    truth = frame_transform(before[j].ekf.pose, before[l].ekf.pose, fr.det_jl.range_m,
                            fr.det_jl.bearing_rad, fr.det_lj.bearing_rad, before[j].ekf.pose_cov,
                            before[l].ekf.pose_cov, fr.model.covariance())
    got = ended[j][0].transform
    # theta = theta_j + (pi + a_jl - a_lj) - theta_l: both turned alike, the heading survives,
    # but the translation swings with theta_j
    assert not same_map(slams[j], fr.after[j])
    assert np.hypot(*(got.pose[:2] - truth.pose[:2])) > 0.1


def test_a_detection_between_steps_gets_the_interpolated_pose_and_its_uncertainty():
    fr, wall, hooks, slams, net = team()
    r = fr.j
    hook, ekf = hooks[r], slams[r].ekf
    # 5 cm driven while turning 10 degrees: an arc, whose offset from the chord the
    # interpolation cannot know (a turn on the spot alone would add nothing)
    hook.poses.add(T0 - 0.5, driven(ekf.pose, -0.025, -TURN / 2), ekf.pose_cov)
    hook.poses.add(T0 + 0.5, driven(ekf.pose, 0.025, TURN / 2), ekf.pose_cov)
    interp_cov = hook.poses.at(T0).interp_cov
    assert np.trace(interp_cov) > 1e-7
    hook.local_detection(fr.detections(T0)[r])
    hook.service(slams[r], 0.0)
    hello = next(p for p in net.puts() if "/hello/" in p.key)
    msg = wire.decode(open_envelope(hello.data, hello.key, KEY, "test").payload)
    assert isinstance(msg, wire.Hello) and msg.time_s == T0
    assert np.allclose(msg.pose, ekf.pose, atol=1e-6)  # half-way: the true one
    cov = msg.pose_cov_matrix()
    # the stated uncertainty is the filter's plus the interpolation's
    np.testing.assert_allclose(cov, ekf.pose_cov + interp_cov, rtol=1e-5, atol=1e-12)


def test_detections_too_old_from_the_future_or_in_a_gap_are_refused_and_counted():
    fr, wall, hooks, slams, net = team()
    r = fr.j
    hook, ekf = hooks[r], slams[r].ekf
    for t in (T0, T0 + 0.5, T0 + 1.0, T0 + 4.0):
        hook.poses.add(t, ekf.pose, ekf.pose_cov)
    wall.now_s = T0 + 4.1
    det = fr.detections(T0)[r]

    def at(time_s: float) -> PeerDetection:
        return PeerDetection(**{**det.__dict__, "time_s": time_s})

    for time_s in (T0 - 0.5, T0 + 2.0, T0 + 4.1 + 0.6):  # too old, in the gap, future
        hook.local_detection(at(time_s))
    hook.service(slams[r], 0.0)
    c = hook.detections
    assert (c.too_old, c.gap, c.future, c.paired, c.waiting) == (1, 1, 1, 0, 0)
    assert hook.status()["detections"]["future"] == 1
    assert not hook.rendezvous.sessions  # nothing was opened on a refused detection


def test_a_detection_after_the_newest_step_waits_for_the_next_step():
    fr, wall, hooks, slams, net = team()
    r = fr.j
    hook, ekf = hooks[r], slams[r].ekf
    hook.poses.add(T0 - 1.0, ekf.pose, ekf.pose_cov)
    hook.local_detection(fr.detections(T0)[r])
    report = hook.service(slams[r], 0.0)
    assert report.sent == 0 and hook.detections.waiting == 1 and not hook.rendezvous.sessions
    # the next step: its encoders were read at T0 + 0.05 (monotonic 0.05 = wall T0 + 0.05)
    wall.now_s = T0 + 0.1
    hook.clock = lambda: 0.1
    report = hook.service(slams[r], 0.1, pose_time_s=0.05)
    assert report.sent == 1 and hook.detections.paired == 1 and hook.detections.waiting == 0
    assert hook.poses.newest_s == pytest.approx(T0 + 0.05)
    assert [o for o in hook.rendezvous.sessions] == [fr.l]


def test_our_detection_nearest_the_peer_hello_is_paired_with_it():
    fr, wall, hooks, slams, net = team()
    for r, hook in hooks.items():
        ekf = slams[r].ekf
        hook.poses.add(T0 - 1.0, ekf.pose, ekf.pose_cov)
        hook.poses.add(T0 + 1.0, ekf.pose, ekf.pose_cov)
    # j saw l three times; l only once, at T0
    for dt in (-0.2, 0.0, 0.2):
        hooks[fr.j].local_detection(fr.detections(T0 + dt)[fr.j])
        hooks[fr.j].service(slams[fr.j], 0.0)
    hooks[fr.l].local_detection(fr.detections(T0)[fr.l])
    ended = pump(hooks, slams)
    assert ended[fr.j][0].outcome == COMPLETED and ended[fr.j][0].pair_dt_s == 0.0
    hellos = [p for p in net.puts() if p.key.endswith(f"{fr.j}/hello/{fr.l}")]
    assert len(hellos) == 1  # one session, opened on the first detection
