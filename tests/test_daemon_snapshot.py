"""Snapshots: PolySlam <-> plain data (bit-identical restore), the byte container, and the
state directory (atomic writes, refusal of corrupt/foreign snapshots, never deleted)."""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import struct
from pathlib import Path

import numpy as np
import pytest

from firmware_bridge.daemon import state as state_mod
from firmware_bridge.daemon.state import SnapshotRefused, StateDirError, StateStore
from firmware_bridge.simulation import SimAgent
from mock_hw.world import load_world
from slam_core import snapshot
from slam_core.config import SlamConfig
from slam_core.slam import PolySlam


@pytest.fixture(scope="module")
def mid_run():
    """r3 of the paper arena after 120 steps, and the inputs of 80 more steps."""
    world = load_world("paper-ideal")
    agent = SimAgent(world, "r3", seed=4)
    for _ in range(120):
        agent.step()
    robot, cfg = agent.robot, agent.slam.config
    counts = robot.encoder_counts()
    inputs = []
    for k in range(120, 200):
        v, omega = agent.spec.schedule[k]
        robot.set_velocity(v, omega)
        robot.advance(world.period_s)
        new = robot.encoder_counts()
        d = (new - counts) * cfg.metres_per_count
        counts = new
        inputs.append((float(d[0]), float(d[1]), robot.ranges()))
    return agent.slam, inputs


def _state_equal(a: PolySlam, b: PolySlam) -> None:
    pa, pb = snapshot.slam_to_plain(a), snapshot.slam_to_plain(b)
    assert pa.keys() == pb.keys()
    for key in pa:
        assert pa[key].dtype == pb[key].dtype, key
        # exact, not approximately (nan: a cluster point's unknown ray, in both)
        assert np.array_equal(pa[key], pb[key], equal_nan=pa[key].dtype.kind == "f"), key


def test_restored_filter_steps_bit_identically(mid_run):
    original, inputs = mid_run
    original = snapshot.slam_from_plain(snapshot.slam_to_plain(original), original.config)
    data, digest = snapshot.snapshot_bytes(original, {"robot_id": "r3"})
    restored, meta = snapshot.restore(data, original.config)
    assert meta["digest"] == digest and meta["robot_id"] == "r3"
    assert original.landmarks.count >= 8  # a real map, not a trivial one
    created = 0
    for dl, dr, ranges in inputs:
        ra = original.step(dl, dr, ranges)
        rb = restored.step(dl, dr, ranges)
        created += ra.created + ra.merged + ra.refitted
        assert (ra.updates, ra.created, ra.merged, ra.refitted) == (
            rb.updates, rb.created, rb.merged, rb.refitted)
        assert np.array_equal(original.ekf.x, restored.ekf.x)
        assert np.array_equal(original.ekf.P, restored.ekf.P)
    assert created > 0  # the map changed after the restore: clusters and Q_bad carried over
    _state_equal(original, restored)
    assert original.export_map() == restored.export_map()


def test_a_perturbed_restore_is_detected(mid_run):
    """The bit-identity test can fail: one ulp in one landmark changes what follows."""
    original, inputs = mid_run
    plain = snapshot.slam_to_plain(original)
    plain["ekf.x"][5] = np.nextafter(plain["ekf.x"][5], np.inf)
    a = snapshot.slam_from_plain(snapshot.slam_to_plain(original), original.config)
    b = snapshot.slam_from_plain(plain, original.config)
    for dl, dr, ranges in inputs[:10]:
        a.step(dl, dr, ranges)
        b.step(dl, dr, ranges)
    assert not np.array_equal(a.ekf.P, b.ekf.P)


def test_container_round_trip_and_digest():
    arrays = {"a": np.arange(6.0).reshape(2, 3), "b": np.array(7, np.int64),
              "c": np.array([1, 0, 1], np.int8)}
    data = snapshot.encode(arrays, {"robot_id": "x", "n": 3})
    back, meta = snapshot.decode(data)
    assert meta == {"robot_id": "x", "n": 3}
    for key, arr in arrays.items():
        assert back[key].shape == arr.shape and back[key].dtype == arr.dtype
        assert np.array_equal(back[key], arr)
    assert snapshot.state_digest(back) == snapshot.state_digest(arrays)
    arrays["a"][0, 0] = -0.0  # same value, different bits
    assert snapshot.state_digest(back) != snapshot.state_digest(arrays)


@pytest.mark.parametrize("damage, message", [
    (lambda d: d[: len(d) // 2], "truncated"),
    (lambda d: d[:10], "truncated"),
    (lambda d: d + b"\0", "trailing bytes"),
    (lambda d: d[:100] + bytes([d[100] ^ 0x01]) + d[101:], "checksum"),
    (lambda d: b"NOTASNAP" + d[8:], "not a polyslam snapshot"),
    (lambda d: d[:8] + struct.pack("<I", 99) + d[12:], "format version 99"),
])
def test_damaged_bytes_are_refused(damage, message):
    slam = PolySlam()
    data, _ = snapshot.snapshot_bytes(slam, {"robot_id": "r1"})
    with pytest.raises(snapshot.SnapshotError, match=message):
        snapshot.decode(damage(data))


@contextlib.contextmanager
def _case(name: str):
    """Name the failing case in the assertion message."""
    try:
        yield
    except BaseException as err:
        raise AssertionError(f"case {name!r}: {err!r}") from err


def test_plain_data_is_validated_before_anything_is_built(mid_run):
    slam, _ = mid_run
    cfg = slam.config
    good = snapshot.slam_to_plain(slam)
    cases = {
        "lm.shape": lambda p: p.update({"lm.shape": p["lm.shape"][:, :2].copy()}),
        "ekf.P": lambda p: p.update({"ekf.P": p["ekf.P"][:-1, :-1].copy()}),
        "lm.axis": lambda p: p["lm.axis"].__setitem__(0, 3),
        "cl.count": lambda p: p["cl.count"].__setitem__(0, 999),
        "lm.ids": lambda p: p["lm.ids"].__setitem__(1, p["lm.ids"][0]),
        "missing": lambda p: p.pop("cl.points"),
        "unexpected": lambda p: p.update({"extra": np.zeros(1)}),
        "non-finite": lambda p: p["ekf.x"].__setitem__(4, np.nan),
    }
    for name, damage in cases.items():
        plain = {k: v.copy() for k, v in good.items()}
        damage(plain)
        with _case(name), pytest.raises(snapshot.SnapshotError):
            snapshot.slam_from_plain(plain, cfg)
    with pytest.raises(snapshot.SnapshotError, match="max_landmarks"):
        snapshot.slam_from_plain(good, dataclasses.replace(cfg, max_landmarks=4))


def test_config_fingerprint_and_plain_round_trip():
    cfg = SlamConfig()
    assert snapshot.config_from_plain(snapshot.config_to_plain(cfg)) == cfg
    # a configuration saved before a parameter existed ran with the behaviour from before it
    older = {k: v for k, v in snapshot.config_to_plain(cfg).items()
             if k not in ("reject_behind_confirmed", "echo_placement_iterations")}
    assert snapshot.config_from_plain(older) == dataclasses.replace(
        cfg, reject_behind_confirmed=False)
    assert snapshot.config_fingerprint(cfg) == snapshot.config_fingerprint(SlamConfig())
    for change in ({"max_landmarks": 64}, {"range_noise_std_m": 0.021},
                   {"sensor_poses": cfg.sensor_poses[:4]}):
        assert snapshot.config_fingerprint(dataclasses.replace(cfg, **change)) != \
            snapshot.config_fingerprint(cfg)


# ---------------------------------------------------------------------- state directory
def _store(tmp_path, robot="r1", cfg=None, on_bad="refuse") -> StateStore:
    store = StateStore(tmp_path, robot, cfg or SlamConfig(), on_bad)
    store.open()
    return store


def test_save_and_load(tmp_path, mid_run):
    slam, _ = mid_run
    store = _store(tmp_path, cfg=slam.config)
    digest = store.save(slam, {"step": slam.step_count, "counts": [1, 2]})
    loaded, meta = store.load()
    assert meta["digest"] == digest and meta["counts"] == [1, 2] and meta["robot_id"] == "r1"
    _state_equal(loaded, slam)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lock", "snapshot.bin"]
    store.close()


@pytest.mark.parametrize("on_bad", ["refuse", "move-aside"])
@pytest.mark.parametrize("case", ["other robot", "other config", "corrupt", "truncated"])
def test_foreign_or_damaged_snapshot_is_refused_and_kept(tmp_path, case, on_bad):
    writer = _store(tmp_path, robot="r2" if case == "other robot" else "r1")
    writer.save(PolySlam(), {"step": 0})
    writer.close()
    path = tmp_path / "snapshot.bin"
    data = path.read_bytes()
    if case == "corrupt":
        path.write_bytes(data[:50] + bytes([data[50] ^ 0xFF]) + data[51:])
    elif case == "truncated":
        path.write_bytes(data[:-7])
    before = path.read_bytes()
    cfg = SlamConfig(max_landmarks=64) if case == "other config" else SlamConfig()
    store = _store(tmp_path, cfg=cfg, on_bad=on_bad)
    reason = {"other robot": "snapshot of robot 'r2', this is robot 'r1'",
              "other config": "another \\[slam\\] configuration .*max_landmarks: 128 -> 64",
              "corrupt": "checksum",
              "truncated": "truncated"}[case]
    if on_bad == "refuse":
        with pytest.raises(SnapshotRefused, match=f"snapshot.bin: snapshot refused: .*{reason}"):
            store.load()
        assert path.read_bytes() == before  # left in place, untouched
    else:
        assert store.load() is None
        moved = list(tmp_path.glob("snapshot.bin.refused-*"))
        assert len(moved) == 1 and moved[0].read_bytes() == before
        assert not path.exists()
    store.close()


def _as_written_by_an_earlier_polyslam(path, *, drop=(), add=None) -> None:
    """Rewrite the snapshot at ``path`` as a polyslam that lacked the parameters ``drop``
    (or had the extra ones ``add``) would have written it: its meta's configuration without
    them, the fingerprint of that configuration."""
    arrays, meta = snapshot.decode(path.read_bytes())
    saved = {k: v for k, v in meta["slam"].items() if k not in drop} | (add or {})
    text = json.dumps(saved, sort_keys=True, allow_nan=False)
    meta.update(slam=saved, fingerprint=hashlib.sha256(text.encode()).hexdigest()[:16])
    path.write_bytes(snapshot.encode(arrays, meta))


def test_a_software_update_that_adds_a_parameter_keeps_the_map(tmp_path, mid_run, caplog):
    slam, _ = mid_run
    writer = _store(tmp_path, cfg=slam.config)
    writer.save(slam, {"step": slam.step_count})
    writer.close()
    path = tmp_path / "snapshot.bin"
    # parameters added off (their default is the behaviour from before them)
    _as_written_by_an_earlier_polyslam(path, drop=("echo_placement_iterations",
                                                   "calibration_consider"))
    assert snapshot.decode(path.read_bytes())[1]["fingerprint"] != \
        snapshot.config_fingerprint(slam.config)
    store = _store(tmp_path, cfg=slam.config)
    with caplog.at_level("INFO", logger=state_mod.__name__):
        loaded, _ = store.load()
    _state_equal(loaded, slam)
    assert "calibration_consider, echo_placement_iterations" in caplog.text
    restored, _ = snapshot.restore(path.read_bytes(), slam.config)
    _state_equal(restored, slam)
    store.close()


@pytest.mark.parametrize("case", ["a default changed since", "set away from its default",
                                  "unknown here", "not a configuration"])
def test_a_snapshot_that_ran_under_other_rules_is_still_refused(tmp_path, mid_run, case):
    slam, _ = mid_run
    cfg = slam.config
    writer = _store(tmp_path, cfg=cfg)
    writer.save(slam, {"step": slam.step_count})
    writer.close()
    path = tmp_path / "snapshot.bin"
    if case == "a default changed since":
        # reject_behind_confirmed entered off and became the default later: a snapshot
        # without it ran with the walls transparent
        assert cfg.reject_behind_confirmed
        _as_written_by_an_earlier_polyslam(path, drop=("reject_behind_confirmed",))
        reason = "reject_behind_confirmed: \\(none\\) -> True"
    elif case == "set away from its default":
        cfg = dataclasses.replace(cfg, echo_placement_iterations=3)
        _as_written_by_an_earlier_polyslam(path, drop=("echo_placement_iterations",))
        reason = "echo_placement_iterations: \\(none\\) -> 3"
    elif case == "unknown here":
        _as_written_by_an_earlier_polyslam(path, add={"sonar_magic": 1.0})
        reason = "sonar_magic: 1.0 -> \\(none\\)"
    else:
        arrays, meta = snapshot.decode(path.read_bytes())
        meta.update(slam="paper", fingerprint="0" * 16)
        path.write_bytes(snapshot.encode(arrays, meta))
        reason = "slam: 'paper' -> \\(none\\)"
    store = _store(tmp_path, cfg=cfg)
    with pytest.raises(SnapshotRefused, match=f"another \\[slam\\] configuration .*{reason}"):
        store.load()
    with pytest.raises(snapshot.SnapshotError, match="another filter configuration"):
        snapshot.restore(path.read_bytes(), cfg)
    store.close()
    if case == "a default changed since":  # the operator keeps the map by pinning the old rule
        store = _store(tmp_path, cfg=dataclasses.replace(cfg, reject_behind_confirmed=False))
        assert store.load() is not None
        store.close()


def test_every_parameter_default_is_on_record():
    """A new [slam] parameter or a changed default must be looked at against
    snapshot.VALUE_BEFORE_PARAMETER: a saved map lacking the parameter ran with the behaviour
    from before it.  When this fails: if the new parameter's default is not that behaviour
    (or a default changed), add the older value to VALUE_BEFORE_PARAMETER; then write the
    defaults anew into tests/data/slam_config_defaults.json.  A changed default also
    reaches the CARMEN replay's estimator unless firmware_bridge/carmen_replay.py's
    REPLAY_ESTIMATOR pins it (as it pins reject_behind_confirmed = false): re-measure the
    six logs (README "Results") or pin the old value there."""
    recorded = json.loads((Path(__file__).parent / "data" / "slam_config_defaults.json")
                          .read_text())
    now = snapshot.config_to_plain(SlamConfig())
    changed = sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k))
    assert not changed, f"parameters added or defaults changed: {changed} (see the docstring)"
    assert set(snapshot.VALUE_BEFORE_PARAMETER) <= set(now)
    for key, value in snapshot.VALUE_BEFORE_PARAMETER.items():
        assert value != now[key], key  # an entry equal to the default says nothing


def test_interrupted_write_keeps_the_old_snapshot(tmp_path, monkeypatch):
    store = _store(tmp_path)
    slam = PolySlam()
    old = store.save(slam, {"step": 0})
    slam.step(0.01, 0.01, np.array([0.5, np.nan, 1.0, np.nan, 0.7]))

    def killed(src, dst):  # the process dies between fsync and rename
        raise KeyboardInterrupt
    monkeypatch.setattr(state_mod.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        store.save(slam, {"step": 1})
    monkeypatch.undo()
    store.close()
    assert any(p.name.startswith(".snapshot.bin.tmp-") for p in tmp_path.iterdir())
    store = _store(tmp_path)  # the next start removes the temp file
    assert not any(p.name.startswith(".snapshot.bin.tmp-") for p in tmp_path.iterdir())
    _, meta = store.load()
    assert meta["digest"] == old
    store.close()


def test_state_dir_is_locked(tmp_path):
    store = _store(tmp_path)
    with pytest.raises(StateDirError, match=f"in use by another polyslam run \\(pid {os.getpid()}"):
        _store(tmp_path)
    store.close()
    _store(tmp_path).close()  # free again


# ---------------------------------------------------------------------- provenance (format 2)
def _with_provenance(slam: PolySlam) -> PolySlam:
    """A copy of ``slam`` holding teammates' information on two of its landmarks."""
    out = snapshot.slam_from_plain(snapshot.slam_to_plain(slam), slam.config)
    a, b = (int(i) for i in out.landmarks.ids[:2])
    out.provenance = {a: frozenset({("r2", 4), ("r1", 17)}), b: frozenset({("ρ-2", 0)})}
    out.received_ids = {b}
    return out


def test_provenance_round_trips_through_the_container(mid_run):
    slam = _with_provenance(mid_run[0])
    data, _ = snapshot.snapshot_bytes(slam, {"robot_id": "r3"})
    restored, _ = snapshot.restore(data, slam.config)
    assert restored.provenance == slam.provenance and restored.received_ids == {
        int(slam.landmarks.ids[1])}
    _state_equal(restored, slam)
    plain = snapshot.slam_to_plain(slam)
    assert plain["prov.robot_names"].tobytes() == "r1\0r2\0ρ-2\0".encode()


def _as_version_1(data: bytes) -> bytes:
    """The same container under format version 1 (re-sealed)."""
    head = data[:8] + struct.pack("<I", 1) + data[12:-32]
    return head + snapshot.sha256(head).digest()


def test_a_version_1_snapshot_restores_with_empty_provenance(mid_run):
    slam, _ = mid_run
    plain = {k: v for k, v in snapshot.slam_to_plain(slam).items()
             if k not in snapshot.PROVENANCE_KEYS}
    meta = {"robot_id": "r3", "digest": snapshot.state_digest(plain),
            "fingerprint": snapshot.config_fingerprint(slam.config)}
    restored, _ = snapshot.restore(_as_version_1(snapshot.encode(plain, meta)), slam.config)
    assert restored.provenance == {} and restored.received_ids == set()
    # a version-1 container never held provenance: one that does is refused
    held = snapshot.slam_to_plain(_with_provenance(slam))
    with pytest.raises(snapshot.SnapshotError, match="version 1"):
        snapshot.decode(_as_version_1(snapshot.encode(held, meta)))


def test_damaged_provenance_is_refused(mid_run):
    slam = _with_provenance(mid_run[0])
    good = snapshot.slam_to_plain(slam)
    absent_id = int(good["lm.next_id"]) + 5
    names = good["prov.robot_names"].tobytes()

    def put(key, value):
        return lambda p: p.update({key: value(p[key])})

    def poke(key, index, value):
        return lambda p: p[key].__setitem__(index, value)

    def names_to(raw: bytes):
        return put("prov.robot_names", lambda _: np.frombuffer(raw, np.uint8).copy())

    cases = [  # (what the error says, damage)
        ("all or nothing", lambda p: p.pop("prov.origin_ids")),
        ("differ in length", put("prov.robots", lambda a: a[:-1].copy())),
        ("dtype int8", put("prov.origin_ids", lambda a: a.astype(np.int8))),
        ("one dimension", put("prov.received_ids", lambda a: a.reshape(1, -1))),
        ("index outside", poke("prov.robots", 0, 7)),
        ("unsigned 32-bit", poke("prov.origin_ids", 0, -1)),
        ("unsigned 32-bit", poke("prov.origin_ids", 0, 1 << 32)),
        ("not one of the map", poke("prov.landmark_ids", 0, absent_id)),
        ("triple repeats", lambda p: p.update({k: np.append(p[k], p[k][0])
                                               for k in snapshot.PROVENANCE_KEYS[:3]})),
        ("received_ids: not distinct", poke("prov.received_ids", 0, absent_id)),
        ("received_ids: not distinct", put("prov.received_ids", lambda a: np.repeat(a, 2))),
        ("NUL-terminated", names_to(names[:-1])),
        ("not UTF-8", names_to(b"\xff\xfe\0" + names[3:])),
        ("printable", names_to(b"r\x071\0" + names[3:])),
        ("1..16 bytes", names_to(b"r" * 17 + b"\0" + names[3:])),
        ("robot id repeats", names_to(b"r2\0r2\0" + names[6:])),
        ("no pair uses", names_to(names + b"r9\0")),
    ]
    for message, damage in cases:
        plain = {k: v.copy() for k, v in good.items()}
        damage(plain)
        with _case(message), pytest.raises(snapshot.SnapshotError, match=f"prov.*{message}"):
            snapshot.slam_from_plain(plain, slam.config)
    assert snapshot.slam_from_plain(good, slam.config).provenance == slam.provenance


def _restart(tmp_path, slam: PolySlam, strip_provenance: bool = False) -> PolySlam:
    """The daemon killed after a snapshot and started again: its state as loaded."""
    store = _store(tmp_path / ("stripped" if strip_provenance else "full"), cfg=slam.config)
    if strip_provenance:  # what a daemon restored before provenance was in the snapshot
        slam = snapshot.slam_from_plain(snapshot.slam_to_plain(slam), slam.config)
        slam.provenance, slam.received_ids = {}, set()
    store.save(slam, {"step": slam.step_count})
    store.close()
    again = _store(tmp_path / ("stripped" if strip_provenance else "full"), cfg=slam.config)
    loaded, _ = again.load()
    again.close()
    return loaded


def test_a_restarted_receiver_does_not_fuse_a_forwarded_polynomial_twice(tmp_path):
    from test_team_provenance import _send, _team

    from slam_core.team.exchange import PeerLedger

    r1, r2, r3 = _team()
    _send(r3, "r3", r2, "r2", PeerLedger())
    _send(r2, "r2", r1, "r1", PeerLedger())  # r1 holds r3's wall through r2
    r1 = _restart(tmp_path, r1)
    assert any(pair[0] == "r3" for held in r1.provenance.values() for pair in held)
    count, state = r1.landmarks.count, r1.ekf.x.copy()
    report, _ = _send(r3, "r3", r1, "r1", PeerLedger())  # then meets r3 itself
    assert report.already_held >= 1 and report.merged == 0 and report.created == 0
    assert r1.landmarks.count == count
    np.testing.assert_array_equal(r1.ekf.x, state)


def test_a_receiver_restarted_without_provenance_would_fuse_it_twice(tmp_path):
    """Counter-check for the test above: the same restart, provenance lost."""
    from test_team_provenance import _send, _team

    from slam_core.team.exchange import PeerLedger

    r1, r2, r3 = _team()
    _send(r3, "r3", r2, "r2", PeerLedger())
    _send(r2, "r2", r1, "r1", PeerLedger())
    r1 = _restart(tmp_path, r1, strip_provenance=True)
    report, _ = _send(r3, "r3", r1, "r1", PeerLedger())
    assert report.merged >= 1 and report.already_held == 0


def test_the_slopes_variance_survives_a_snapshot():
    """With slope_uncertainty_scale > 0 the slopes' variance is in every range row's R:
    a resumed filter must have it (older snapshots, without it, load with 0)."""
    cfg = SlamConfig(slope_uncertainty_scale=3.0)
    slam = PolySlam(cfg)
    slot = slam.insert_line(np.array([0.0, 1.0]), np.array([2.0, 1.2]))
    slam.landmarks.slope_var[slot] = 2.5e-4
    plain = snapshot.slam_to_plain(slam)
    assert snapshot.slam_from_plain(plain, cfg).landmarks.slope_var[slot] == 2.5e-4
    old = {k: v for k, v in plain.items() if k != "lm.slope_var"}
    assert snapshot.slam_from_plain(old, cfg).landmarks.slope_var[slot] == 0.0


def test_the_cluster_points_rays_survive_a_snapshot():
    """With echo_placement_iterations > 0 a cluster's readings are re-placed from their
    rays: a resumed filter must have them (older snapshots, without them, load as unknown:
    nan and sensor -1); a sensor index out of range is refused."""
    cfg = SlamConfig(echo_placement_iterations=3)
    slam = PolySlam(cfg)
    slam.clusters.add(np.array([1.0, 2.0]), 1.0, 0, (0.5, 0.25, 1.2), 3)
    plain = snapshot.slam_to_plain(slam)
    back = snapshot.slam_from_plain(plain, cfg).clusters
    np.testing.assert_array_equal(back.rays, slam.clusters.rays)
    np.testing.assert_array_equal(back.sensors, slam.clusters.sensors)
    assert back.sensors[0, 0] == 3 and back.rays[0, 0, 2] == 1.2
    old = {k: v for k, v in plain.items() if k not in ("cl.rays", "cl.sensors")}
    back = snapshot.slam_from_plain(old, cfg).clusters
    assert np.isnan(back.rays).all() and (back.sensors == -1).all()
    bad = dict(plain)
    bad["cl.sensors"] = plain["cl.sensors"].copy()
    bad["cl.sensors"][0, 0] = cfg.n_sensors
    with pytest.raises(snapshot.SnapshotError, match="cl.sensors"):
        snapshot.slam_from_plain(bad, cfg)
