"""Rendezvous exchange (seed paper, Section 3.2): what a robot sends, and how the receiver
folds a teammate's polynomials into its own map.

Sender side: :func:`map_delta_entries` lists the polynomials new or changed since the last
rendezvous with that peer (a :class:`PeerLedger` per peer remembers what was sent),
including what this robot learned from others (forwarding), each with its provenance.
With ``SlamConfig.exchange_confirmed_only`` (the default) only confirmed landmarks are
sent (slam_core/lifecycle.py), so that a provisional one, a phantom maybe, does not spread.

Receiver side: :func:`integrate_map_delta` turns each received polynomial into a chain of
bounded sag, maps the vertices with ``T_l0,j0`` and fuses it by covariance
(:mod:`slam_core.team.fusion`): where it runs along one of the receiver's landmarks it
updates that landmark's c0 (and, through the transform's correlation, the pose); where it
covers boundary the receiver has not mapped it is refitted and inserted with the full
uncertainty of the transform.

Provenance: every landmark's information is named by (robot id, that robot's landmark id)
pairs: its own id, plus ``PolySlam.provenance`` for what it holds from teammates.  A
received polynomial whose pairs the receiver already holds (from the sender, or from a
third robot that forwarded it) is not counted again: it is never fused into a landmark that
holds one of its pairs, and only the part of it no landmark covers is added.

Choices: correlations between the received polynomials are not on the wire (their common
transform is modelled); removed ids are reported but not applied (the receiver fused their
content into its own landmarks and cannot undo that).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from slam_core.geometry import nearest_points, nearest_points_stepwise
from slam_core.polynomial import PolyFit, sample_curve
from slam_core.slam import PolySlam
from slam_core.team.alignment import (
    AlignmentReport,
    align_maps_stepwise,
    densify_chain,
    own_map_samples_stepwise,
)
from slam_core.team.fusion import NewCurve, Overlap, fuse, overlap_offset
from slam_core.team.polyline import fit_polyline_stepwise, polynomial_to_polyline
from slam_core.team.transform import FrameTransform
from slam_core.team.wire import DEGREE, MAX_ORIGINS_PER_ENTRY, MapDelta, PolyEntry

REVISION_MODULUS = 1 << 16
#: A refitted received piece shorter than this is not inserted (measured, 40 `paper-ideal`
#: runs: the pieces under 0.2 m, a third of them, are corner fragments of the refit, 5-8 cm
#: off against 4-5 cm for the longer ones, and one of them merged a 6 m wall into a cubic
#: 0.6 m off; docs/team-link.md).
NEW_MIN_LENGTH_M = 0.2


@dataclass
class PeerLedger:
    """What this robot already sent to one peer: landmark id -> revision (mod 2**16)."""

    sent: dict[int, int] = field(default_factory=dict)


def entry_for_slot(slam: PolySlam, slot: int) -> PolyEntry:
    fit = slam.landmark_fit(slot)
    lm = slam.landmarks
    lid = int(lm.ids[slot])
    # choice: past the wire's limit the smallest pairs travel (a deterministic subset)
    origin = tuple(sorted(slam.provenance.get(lid, ())))[:MAX_ORIGINS_PER_ENTRY]
    # a lower degree travels with zero leading terms (docs/wire-format.md); a higher one is
    # refused where the team is configured (wire.check_degree)
    shape = (0.0,) * (DEGREE - len(fit.shape)) + tuple(float(b) for b in fit.shape)
    return PolyEntry(landmark_id=lid, axis=fit.axis, xi_ref=fit.xi_ref,
                     shape=shape, c0=fit.c0,
                     domain=fit.domain, c0_var=max(fit.c0_var, 0.0),
                     revision=int(lm.revision[slot]) % REVISION_MODULUS, origin=origin)


def map_delta_entries(slam: PolySlam, ledger: PeerLedger, peer_id: str | None = None,
                      forward: bool = True
                      ) -> tuple[tuple[PolyEntry, ...], tuple[int, ...]]:
    """Entries new or changed since the ledger's last update, and ids removed since.

    ``forward=False`` keeps back the landmarks received from teammates (pairwise sharing
    only, for comparison).  A received landmark that holds only ``peer_id``'s own
    polynomials is not sent back to it.  Provisional landmarks are not sent unless
    ``exchange_confirmed_only`` is off.
    """
    lm = slam.landmarks
    confirmed_only = slam.config.exchange_confirmed_only
    entries = []
    current = set()
    for slot in range(lm.count):
        lid = int(lm.ids[slot])
        current.add(lid)
        if confirmed_only and not lm.confirmed[slot]:
            continue
        rev = int(lm.revision[slot]) % REVISION_MODULUS
        if ledger.sent.get(lid) == rev:
            continue
        if lid in slam.received_ids:
            held = slam.provenance.get(lid, frozenset())
            if not forward or (held and all(robot == peer_id for robot, _ in held)):
                continue
        entries.append(entry_for_slot(slam, slot))
    removed = tuple(sorted(lid for lid in ledger.sent if lid not in current))
    return tuple(entries), removed


def mark_sent(ledger: PeerLedger, entries: tuple[PolyEntry, ...], removed: tuple[int, ...]
              ) -> None:
    """Record a delta as delivered (call when the peer acknowledged it)."""
    for e in entries:
        ledger.sent[e.landmark_id] = e.revision
    for lid in removed:
        ledger.sent.pop(lid, None)


@dataclass
class IntegrationReport:
    received: int = 0
    fitted: int = 0
    """Received curves (pieces over unmapped boundary, and overlaps) made ready to fuse."""
    merged: int = 0
    """Overlaps fused into the receiver's own landmarks by covariance."""
    created: int = 0
    gated: int = 0
    """Overlaps refused by the chi^2 gate (the map did not take them)."""
    already_held: int = 0
    """Overlaps with a landmark that already holds the received polynomial's information
    (directly or forwarded): not fused again."""
    withheld: int = 0
    """New curves not inserted: less certain than ``new_max_std_m``."""
    short: int = 0
    """Refitted new pieces not inserted: shorter than ``new_min_length_m`` (corner
    fragments of the refit, with wild cubics)."""
    map_full: int = 0
    unverified: int = 0
    """New pieces not inserted: their curve does not run along one of ours within
    ``new_verified_m`` (the overlap that would vouch for it)."""
    alignment: AlignmentReport | None = None
    stale: int = 0
    """Overlaps with a landmark that was removed between the preparation and the apply
    (:class:`DeltaIntegration`)."""
    capped: int = 0
    """Overlaps beyond ``max_overlaps`` (the least certain ones), not fused."""
    transform_pose: np.ndarray | None = None
    """(3,) posterior mean of the rendezvous transform after the fused overlaps."""
    transform_cov: np.ndarray | None = None
    """(3, 3) its covariance (what the new curves were inserted with)."""


def _chain(entry: PolyEntry, max_sag_m: float) -> np.ndarray:
    """The sender's polynomial as a bounded-sag chain in the sender's frame, (K, 2)."""
    return polynomial_to_polyline(entry.axis, entry.xi_ref, np.array(entry.shape), entry.c0,
                                  tuple(entry.domain), max_sag_m=max_sag_m)


def uncovered_pieces(chain: np.ndarray, own_points: np.ndarray, cover_m: float = 0.1,
                     overlap_m: float = 0.2, min_length_m: float = 0.15,
                     dist: np.ndarray | None = None) -> list[np.ndarray]:
    """The parts of ``chain`` (K, 2) farther than ``cover_m`` from our own map.

    ``dist``: the distances of ``chain``'s points every 2 cm (``densify_chain``) to
    ``own_points``, when the caller has them.

    Choice (not in the paper): where our own map already covers a boundary, our own
    observations are better than a teammate's seen through the rendezvous transform, so
    only the uncovered parts are taken, each extended by ``overlap_m`` into the covered
    part so that it merges with the landmark it continues.
    """
    pts = densify_chain(chain, 0.02)
    if not len(own_points):
        return [chain]
    if dist is None:
        dist, _ = nearest_points(own_points, pts)
    free = dist > cover_m
    if free.all():
        return [chain]
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    pieces = []
    i = 0
    while i < len(pts):
        if not free[i]:
            i += 1
            continue
        j = i
        while j + 1 < len(pts) and free[j + 1]:
            j += 1
        lo = np.searchsorted(s, s[i] - overlap_m)
        hi = np.searchsorted(s, s[j] + overlap_m, side="right") - 1
        if s[j] - s[i] >= min_length_m:
            pieces.append(pts[lo:hi + 1])
        i = j + 1
    return pieces


def _arc_length_m(fit: PolyFit, samples: int = 21) -> float:
    pts = sample_curve(fit.axis, fit.xi_ref, fit.shape, fit.c0, fit.domain, samples)
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def _new_curve(entry: PolyEntry, fit: PolyFit, transform: FrameTransform) -> NewCurve:
    """A refitted piece as a :class:`NewCurve`: dc0/dt and the variance from l's c0."""
    ref_j = np.empty(2)
    ref_j[fit.axis], ref_j[1 - fit.axis] = fit.xi_ref, fit.c0
    ref_l = to_sender_frame(transform, ref_j[None, :])[0]
    J_T, R = transform.point_jacobians(ref_l)
    # c0 at fixed xi_ref changes by  d[v] - p'(xi_ref) d[u]  for a curve displacement d
    e = np.zeros(2)
    e[1 - fit.axis], e[fit.axis] = 1.0, -fit.shape[-1]
    # direction in which l's c0 moves its curve, in l's frame
    e_vl = np.zeros(2)
    e_vl[1 - entry.axis] = 1.0
    g_c0 = float(e @ R @ e_vl)
    return NewCurve(fit=fit, g_t=e @ J_T, var=g_c0**2 * entry.c0_var + fit.c0_var)


def to_sender_frame(transform: FrameTransform, points_j: np.ndarray) -> np.ndarray:
    """The points (K, 2) of R_l,0 that ``transform`` maps onto ``points_j`` (K, 2)."""
    th = float(transform.pose[2])
    c, s = np.cos(th), np.sin(th)
    d = np.asarray(points_j, float) - transform.pose[:2]
    return d @ np.array([[c, -s], [s, c]])


def transform_inverse_point(transform: FrameTransform, point_j: np.ndarray) -> np.ndarray:
    """The point of R_l,0 that ``transform`` maps onto ``point_j`` (2,)."""
    return to_sender_frame(transform, np.asarray(point_j, float)[None, :])[0]


def entry_pairs(sender_id: str, entry: PolyEntry) -> frozenset[tuple[str, int]]:
    """Every (robot id, landmark id) pair whose information ``entry`` carries."""
    return frozenset(((sender_id, entry.landmark_id), *entry.origin))


def _held_pairs(slam: PolySlam, receiver_id: str | None) -> list[frozenset[tuple[str, int]]]:
    """Per slot, the pairs its landmark holds (its own id under ``receiver_id``)."""
    lm = slam.landmarks
    out = []
    for slot in range(lm.count):
        lid = int(lm.ids[slot])
        held = slam.provenance.get(lid, frozenset())
        out.append(held | {(receiver_id, lid)} if receiver_id is not None else held)
    return out


def integrate_map_delta(slam: PolySlam, delta: MapDelta, transform: FrameTransform,
                        cov_l: np.ndarray, detection_cov: np.ndarray,
                        max_sag_m: float = 0.005, align: bool = True,
                        trim_covered: bool = True, cover_m: float = 0.1,
                        overlap_min_m: float = 0.1,
                        new_max_std_m: float = math.inf,
                        receiver_id: str | None = None, angle_rows: bool = False,
                        new_below_own: str | None = None,
                        new_verified_m: float | None = None,
                        own_fixed: bool = False,
                        new_min_length_m: float = NEW_MIN_LENGTH_M) -> IntegrationReport:
    """Fold a teammate's MapDelta into ``slam``'s map (in place), by covariance.

    Every received polynomial is converted and refitted *before* the map is touched, so an
    entry that cannot be converted leaves the map unchanged (the error propagates).  Where
    a received curve runs within ``cover_m`` of one of our landmarks for at least
    ``overlap_min_m``, it is fused into that landmark's c0 (and, through the transform, our
    pose); the rest is inserted as new landmarks (:mod:`slam_core.team.fusion`).

    Parameters
    ----------
    transform : T_l0,j0 from :func:`slam_core.team.transform.frame_transform`, built with
        this robot's current pose as ``x_j``.
    cov_l : (3, 3) l's pose covariance at the rendezvous.
    detection_cov : (3, 3) covariance of (d, alpha_jl, alpha_lj).
    align : linearise at the transform refined by the map-to-map alignment of the received
        chains with this robot's own map (:func:`slam_core.team.alignment.align_maps`; not
        in the paper).  The prior of the transform stays the detection's: the map's
        information enters once, through the fused overlaps.
    angle_rows : each overlap at least 0.3 m long also fuses the relative angle of the two
        curves (a measurement of the transform's heading), not only their offset.  Off by
        default: in the paper arena it made r3 more over-confident (100 runs, µ 8.70 ->
        9.08) and no map more accurate; docs/team-link.md.
    trim_covered : ``False`` inserts every received curve whole as new landmarks (no
        overlap fusion; the paper's "append"), for comparison.
    receiver_id : this robot's id: its own landmarks, forwarded back to it by a teammate,
        are then recognised as already held.
    own_fixed : the overlaps update only the transform (a Schmidt "consider" update,
        :func:`slam_core.team.fusion.fuse`): our pose, our landmarks and their covariance
        stay bit for bit as they were; the new curves still get the transform's posterior.
        Off by default: over 100 `paper-ideal` runs it changed neither the share of runs
        with team nu <= alone nor nu on the part we mapped ourselves (docs/team-link.md).
    new_max_std_m, new_below_own, new_verified_m : which new curves are inserted (default:
        all; the others are counted in the report).  ``new_max_std_m``: only those whose
        c0 standard deviation after the fused overlaps (transform included) is below it;
        ``new_below_own="median"``: below the median of our own landmarks'; ``"pose"``:
        below what a landmark we map now at the sonar's range would be given (pose
        position, heading times the range, range noise); ``new_verified_m``: only pieces
        of a received curve that also runs along one of our landmarks within that offset.
        Measured in docs/team-link.md: none of them makes the map more accurate.

    The same work in bounded units: :class:`DeltaIntegration`.
    """
    job = DeltaIntegration(slam, delta, transform, cov_l, detection_cov, max_sag_m=max_sag_m,
                           align=align, trim_covered=trim_covered, cover_m=cover_m,
                           overlap_min_m=overlap_min_m, new_max_std_m=new_max_std_m,
                           receiver_id=receiver_id, angle_rows=angle_rows,
                           new_below_own=new_below_own, new_verified_m=new_verified_m,
                           own_fixed=own_fixed, new_min_length_m=new_min_length_m)
    while job.step():
        pass
    return job.apply(slam)


@dataclass(frozen=True)
class _Covered:
    """One received chain's overlap with one landmark, as measured in the preparation."""

    landmark_id: int
    overlap: Overlap
    curve: tuple[int, float, np.ndarray, np.ndarray]
    """The landmark's axis, xi_ref, shape and domain then."""
    c0: float
    """Its c0 then."""
    points_j: np.ndarray
    """The chain's points near it (j's frame at t_a), and in l's frame: to measure again."""
    points_l: np.ndarray
    entry: PolyEntry
    pairs: frozenset[tuple[str, int]]


def _curve_of(slam: PolySlam, slot: int) -> tuple[int, float, np.ndarray, np.ndarray]:
    lm = slam.landmarks
    return (int(lm.axis[slot]), float(lm.xi_ref[slot]), lm.shape[slot].copy(),
            lm.domain[slot].copy())


def _same_curve(a: tuple[int, float, np.ndarray, np.ndarray],
                b: tuple[int, float, np.ndarray, np.ndarray]) -> bool:
    return (a[0] == b[0] and a[1] == b[1] and np.array_equal(a[2], b[2])
            and np.array_equal(a[3], b[3]))


class DeltaIntegration:
    """:func:`integrate_map_delta` as resumable work, for a caller that must bound the
    time it spends per call (a control loop).

    :meth:`step` does one unit of the preparation and returns whether more remain: the
    chain of one entry, a block of the alignment's nearest-point searches or one of its
    Gauss-Newton solves (:func:`slam_core.team.alignment.align_maps_stepwise`), a block of
    an entry's overlap search, or one refitted piece.  It reads
    ``view`` and never writes it.  :meth:`apply` then folds the prepared curves into a
    filter in one call, costing the fusion plus O(points of the overlaps).

    ``view`` may be the live filter, moving on between steps: each unit reads it as it is
    then and keeps copies of what later units use.  :meth:`apply` finds each overlapped
    landmark by id in the filter it is given (one removed meanwhile loses its overlap,
    counted as ``stale``); the overlap's offset follows the landmark's c0 since (exact
    while its curve is unchanged), and is measured again where the curve changed.
    Curves prepared as new are inserted as prepared (boundary the filter mapped meanwhile
    is not re-checked).  At most ``max_overlaps`` overlaps are fused (the apply's batch
    update costs O(n^2 k + k^3) for k of them; a delta built to overlap our map everywhere
    made 724, 29 ms); the least certain beyond are counted in ``capped``.  Pure
    computation.
    """

    def __init__(self, view: PolySlam, delta: MapDelta, transform: FrameTransform,
                 cov_l: np.ndarray, detection_cov: np.ndarray, *, max_sag_m: float = 0.005,
                 align: bool = True, trim_covered: bool = True, cover_m: float = 0.1,
                 overlap_min_m: float = 0.1, new_max_std_m: float = math.inf,
                 receiver_id: str | None = None, angle_rows: bool = False,
                 new_below_own: str | None = None,
                 new_verified_m: float | None = None, max_overlaps: int = 128,
                 own_fixed: bool = False, new_min_length_m: float = NEW_MIN_LENGTH_M
                 ) -> None:
        if new_below_own not in (None, "median", "pose"):
            raise ValueError(f"new_below_own must be None, 'median' or 'pose', "
                             f"got {new_below_own!r}")
        self.view, self.delta, self.transform = view, delta, transform
        self.cov_l = np.asarray(cov_l, float)
        self.new_below_own, self.new_verified_m = new_below_own, new_verified_m
        self.heading_var = (float(view.ekf.P[2, 2] + self.cov_l[2, 2]) if angle_rows
                            else math.inf)
        self.max_sag_m, self.align, self.trim_covered = max_sag_m, align, trim_covered
        self.cover_m, self.overlap_min_m = cover_m, overlap_min_m
        self.new_max_std_m, self.receiver_id = new_max_std_m, receiver_id
        self.max_overlaps = max_overlaps
        self.own_fixed = own_fixed
        self.new_min_length_m = new_min_length_m
        # Sigma of T_l0,j0 without j's own pose, which enters as correlation via jac_pose_j
        self.rest_cov = (transform.jac_pose_l @ cov_l @ transform.jac_pose_l.T
                         + transform.jac_detection @ detection_cov @ transform.jac_detection.T)
        self.report = IntegrationReport(received=len(delta.entries))
        self.linearised = transform
        self.units_done = 0
        self._covered: list[_Covered] = []
        self._new: list[NewCurve] = []
        self._work = self._units()
        self._done = False

    @property
    def done(self) -> bool:
        """The preparation is complete: :meth:`apply` may be called."""
        return self._done

    def step(self) -> bool:
        """One unit of the preparation; ``True`` while more remain."""
        if not self._done and next(self._work, _DONE) is _DONE:
            self._done = True
        self.units_done += not self._done
        return not self._done

    def _units(self):  # generator: one yield per unit of work
        view, cfg, delta = self.view, self.view.config, self.delta
        chains = []
        for entry in delta.entries:
            chains.append(_chain(entry, self.max_sag_m))
            yield
        # the map as it is now (later units see the same map through these copies)
        held = _held_pairs(view, self.receiver_id)
        ids = view.landmarks.ids[:view.landmarks.count].copy()
        own, _, own_slots = yield from own_map_samples_stepwise(view)
        if self.align and chains:
            self.linearised, self.report.alignment = yield from align_maps_stepwise(
                self.transform, chains, view, [e.c0_var for e in delta.entries],
                float(self.cov_l[2, 2]))
            yield
        linearised, cover_m = self.linearised, self.cover_m
        match_own = bool(self.trim_covered and len(own))
        min_points = max(4, int(round(self.overlap_min_m / 0.02)))
        yield
        for entry, chain_l in zip(delta.entries, chains, strict=True):
            pairs = entry_pairs(delta.sender_id, entry)
            chain_j = linearised.apply(chain_l)
            found: list[Overlap] = []
            if match_own:
                pts = densify_chain(chain_j, 0.02)
                dist, idx = yield from nearest_points_stepwise(own, pts, 1 << 15)
                covered = dist <= cover_m
                for slot in np.unique(own_slots[idx[covered]]):
                    mine = covered & (own_slots[idx] == slot)
                    if np.count_nonzero(mine) < min_points:
                        continue
                    slot = int(slot)
                    if slot >= view.landmarks.count or view.landmarks.ids[slot] != ids[slot]:
                        continue  # gone since the samples
                    pts_l = to_sender_frame(linearised, pts[mine])
                    ov = overlap_offset(view, slot, pts[mine], pts_l, linearised, entry.axis,
                                        entry.c0_var, self.max_sag_m, self.heading_var)
                    if ov is not None:
                        found.append(ov)
                        self._covered.append(_Covered(
                            int(ids[slot]), ov, _curve_of(view, slot),
                            float(view.ekf.c0[slot]), pts[mine], pts_l, entry, pairs))
                # a curve we hold (through another robot's transform) may lie farther off
                known = any(bool(h & pairs) for h in held)
                reach = cover_m * (3.0 if known else 1.0)
                pieces = uncovered_pieces(chain_j, own, cover_m=reach, overlap_m=cover_m,
                                          dist=dist)
                if self.new_verified_m is not None and not any(
                        abs(ov.offset_m) <= self.new_verified_m for ov in found):
                    self.report.unverified += len(pieces)
                    pieces = []
            else:
                pieces = [chain_j]
            yield
            for piece in pieces:
                fits = yield from fit_polyline_stepwise(piece, degree=cfg.degree,
                                                        noise_std_m=cfg.range_noise_std_m,
                                                        chain_sag_m=self.max_sag_m)
                for fit in fits:
                    if _arc_length_m(fit) < self.new_min_length_m:
                        self.report.short += 1
                        continue
                    self._new.append(replace(_new_curve(entry, fit, linearised), tag=pairs))

    def apply(self, slam: PolySlam) -> IntegrationReport:
        """Fold the prepared delta into ``slam`` (in place) and return the report."""
        if not self._done:
            raise RuntimeError("DeltaIntegration.apply before the preparation is done")
        report, lm = self.report, slam.landmarks
        held = _held_pairs(slam, self.receiver_id)
        slots = {int(lid): slot for slot, lid in enumerate(lm.ids[:lm.count])}
        # the most certain first, up to max_overlaps: the apply is one batch update,
        # O(n^2 k + k^3) in k overlaps (genuine deltas of the team runs: at most 4)
        picked: list[tuple[int, Overlap]] = []
        for index in sorted(range(len(self._covered)), key=lambda i: self._covered[i].overlap.var):
            c = self._covered[index]
            slot = slots.get(c.landmark_id)
            if slot is None:
                report.stale += 1
                continue
            if held[slot] & c.pairs:  # information already held is not fused again
                report.already_held += 1
                continue
            if len(picked) >= self.max_overlaps:
                report.capped += 1
                continue
            if _same_curve(c.curve, _curve_of(slam, slot)):
                # offset = mean(received v - curve(u) - c0): follows c0 exactly
                ov = replace(c.overlap, slot=slot,
                             offset_m=c.overlap.offset_m - (float(slam.ekf.c0[slot]) - c.c0))
            else:
                ov = overlap_offset(slam, slot, c.points_j, c.points_l, self.linearised,
                                    c.entry.axis, c.entry.c0_var, self.max_sag_m,
                                    self.heading_var)
                if ov is None:
                    continue
            picked.append((index, replace(ov, tag=c.pairs)))
        overlaps = [ov for _, ov in sorted(picked, key=lambda p: p[0])]  # prepared order
        new = self._new
        report.fitted = len(overlaps) + len(new)
        t_a = np.array(self.linearised.pose, float)
        result = fuse(slam, self.transform, self.rest_cov, t_a, overlaps, new,
                      self._new_limit_m(slam), own_fixed=self.own_fixed)
        report.merged, report.gated = result.fused, result.gated
        report.created, report.map_full = result.created, result.map_full
        report.withheld = result.withheld
        report.transform_pose, report.transform_cov = result.transform_pose, result.transform_cov
        for slot, pairs in result.fused_tags:
            lid = int(lm.ids[slot])
            before = slam.provenance.get(lid, frozenset())
            if not pairs <= before:
                slam.provenance[lid] = before | pairs
                lm.revision[slot] += 1  # forwarded at the next rendezvous
        for slot, pairs in result.created_tags:
            lid = int(lm.ids[slot])
            slam.provenance[lid] = pairs
            slam.received_ids.add(lid)
        return report


    def _new_limit_m(self, slam: PolySlam) -> float:
        """The c0 standard deviation below which a new curve is inserted, on ``slam`` now."""
        cfg, limit_m = slam.config, self.new_max_std_m
        if self.new_below_own == "pose":
            # what a landmark this robot maps now at the sonar's range would be given
            P = slam.ekf.P
            pose_var = (float(np.linalg.eigvalsh(P[:2, :2])[-1])
                        + cfg.max_range_m**2 * float(P[2, 2]) + cfg.range_noise_std_m**2)
            limit_m = min(limit_m, math.sqrt(pose_var))
        elif self.new_below_own == "median":
            lm = slam.landmarks
            own_var = [slam.ekf.c0_var(slot) for slot in range(lm.count)
                       if int(lm.ids[slot]) not in slam.received_ids]
            if own_var:
                limit_m = min(limit_m, math.sqrt(float(np.median(own_var))))
        return limit_m


_DONE = object()
