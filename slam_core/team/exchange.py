"""Rendezvous exchange (seed paper, Section 3.2): what a robot sends, and how the receiver
folds a teammate's polynomials into its own map.

Sender side: :func:`map_delta_entries` lists the polynomials new or changed since the last
rendezvous with that peer (a :class:`PeerLedger` per peer remembers what was sent).

Receiver side: :func:`integrate_map_delta` turns each received polynomial into a chain of
bounded sag, maps the vertices with ``T_l0,j0``, refits polynomials in its own frame and
merges or inserts them.  The covariance of each new ``c0`` is first order in

* l's ``c0`` variance (moves l's curve along its dependent axis),
* l's pose covariance at the rendezvous and the detection noise (through T_l0,j0),
* j's own pose (also through T_l0,j0), which is kept as a *correlation* with j's state
  (``G_pose`` in the Neira-Tardos augmentation), not as extra variance.

Choices: correlations between the received polynomials are not on the wire and are
ignored; removed ids are reported but not applied (the receiver merged their content into
its own landmarks and cannot undo that).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from slam_core.polynomial import PolyFit
from slam_core.slam import PolySlam
from slam_core.team.alignment import AlignmentReport, own_map_points, refine_transform
from slam_core.team.polyline import fit_polyline, polynomial_to_polyline
from slam_core.team.transform import FrameTransform
from slam_core.team.wire import MapDelta, PolyEntry

REVISION_MODULUS = 1 << 16


@dataclass
class PeerLedger:
    """What this robot already sent to one peer: landmark id -> revision (mod 2**16)."""

    sent: dict[int, int] = field(default_factory=dict)


def entry_for_slot(slam: PolySlam, slot: int) -> PolyEntry:
    fit = slam.landmark_fit(slot)
    lm = slam.landmarks
    return PolyEntry(landmark_id=int(lm.ids[slot]), axis=fit.axis, xi_ref=fit.xi_ref,
                     shape=tuple(float(b) for b in fit.shape), c0=fit.c0,
                     domain=fit.domain, c0_var=max(fit.c0_var, 0.0),
                     revision=int(lm.revision[slot]) % REVISION_MODULUS)


def map_delta_entries(slam: PolySlam, ledger: PeerLedger
                      ) -> tuple[tuple[PolyEntry, ...], tuple[int, ...]]:
    """Entries new or changed since the ledger's last update, and ids removed since."""
    lm = slam.landmarks
    entries = []
    current = set()
    for slot in range(lm.count):
        lid = int(lm.ids[slot])
        current.add(lid)
        rev = int(lm.revision[slot]) % REVISION_MODULUS
        if ledger.sent.get(lid) != rev:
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
    merged: int = 0
    created: int = 0
    map_full: int = 0
    alignment: AlignmentReport | None = None


@dataclass(frozen=True)
class _Candidate:
    fit: PolyFit
    G_pose: np.ndarray
    meas_var: float


def _chain(entry: PolyEntry, max_sag_m: float) -> np.ndarray:
    """The sender's polynomial as a bounded-sag chain in the sender's frame, (K, 2)."""
    return polynomial_to_polyline(entry.axis, entry.xi_ref, np.array(entry.shape), entry.c0,
                                  tuple(entry.domain), max_sag_m=max_sag_m)


def uncovered_pieces(chain: np.ndarray, own_points: np.ndarray, cover_m: float = 0.1,
                     overlap_m: float = 0.2, min_length_m: float = 0.15) -> list[np.ndarray]:
    """The parts of ``chain`` (K, 2) farther than ``cover_m`` from our own map.

    Choice (not in the paper): where our own map already covers a boundary, our own
    observations are better than a teammate's seen through the rendezvous transform, so
    only the uncovered parts are taken, each extended by ``overlap_m`` into the covered
    part so that it merges with the landmark it continues.
    """
    pts = _densify_chain(chain, 0.02)
    if not len(own_points):
        return [chain]
    dist, _ = cKDTree(own_points).query(pts)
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


def _densify_chain(chain: np.ndarray, step_m: float) -> np.ndarray:
    out = []
    for a, b in zip(chain[:-1], chain[1:], strict=True):
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step_m)))
        out.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    out.append(chain[-1:])
    return np.vstack(out)


def _candidates(entry: PolyEntry, chain_l: np.ndarray, transform: FrameTransform,
                rest_cov: np.ndarray, degree: int, max_sag_m: float, noise_std_m: float,
                own_points: np.ndarray | None) -> list[_Candidate]:
    chain_j = transform.apply(chain_l)
    pieces = [chain_j] if own_points is None else uncovered_pieces(chain_j, own_points)
    out = []
    # direction in which l's c0 moves its curve, in l's frame
    e_vl = np.zeros(2)
    e_vl[1 - entry.axis] = 1.0
    fits = [fit for piece in pieces
            for fit in fit_polyline(piece, degree=degree, noise_std_m=noise_std_m,
                                    chain_sag_m=max_sag_m)]
    for fit in fits:
        ref_j = np.empty(2)
        ref_j[fit.axis], ref_j[1 - fit.axis] = fit.xi_ref, fit.c0
        ref_l = transform_inverse_point(transform, ref_j)
        J_T, R = transform.point_jacobians(ref_l)
        # c0 at fixed xi_ref changes by  d[v] - p'(xi_ref) d[u]  for a curve displacement d
        e = np.zeros(2)
        e[1 - fit.axis], e[fit.axis] = 1.0, -fit.shape[-1]
        g_T = e @ J_T                                   # dc0 / dT_l0,j0, (3,)
        g_c0 = float(e @ R @ e_vl)                      # dc0 / dc0_l
        G_pose = g_T @ transform.jac_pose_j             # dc0 / dx_j (kept as correlation)
        var = float(g_T @ rest_cov @ g_T) + g_c0**2 * entry.c0_var + fit.c0_var
        out.append(_Candidate(fit=fit, G_pose=G_pose, meas_var=var))
    return out


def transform_inverse_point(transform: FrameTransform, point_j: np.ndarray) -> np.ndarray:
    """The point of R_l,0 that ``transform`` maps onto ``point_j`` (2,)."""
    th = float(transform.pose[2])
    c, s = np.cos(th), np.sin(th)
    d = np.asarray(point_j, float) - transform.pose[:2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def integrate_map_delta(slam: PolySlam, delta: MapDelta, transform: FrameTransform,
                        cov_l: np.ndarray, detection_cov: np.ndarray,
                        max_sag_m: float = 0.005, align: bool = True,
                        trim_covered: bool = True) -> IntegrationReport:
    """Fold a teammate's MapDelta into ``slam``'s map (in place).

    Every received polynomial is converted and refitted *before* the map is touched, so an
    entry that cannot be converted leaves the map unchanged (the error propagates).

    Parameters
    ----------
    transform : T_l0,j0 from :func:`slam_core.team.transform.frame_transform`, built with
        this robot's current pose as ``x_j``.
    cov_l : (3, 3) l's pose covariance at the rendezvous.
    detection_cov : (3, 3) covariance of (d, alpha_jl, alpha_lj).
    align : refine the transform by matching the received chains against this robot's own
        map first (:mod:`slam_core.team.alignment`; not in the paper).
    trim_covered : take only the parts of the received curves that our own map does not
        cover yet (:func:`uncovered_pieces`; not in the paper).
    """
    cfg = slam.config
    # Sigma of T_l0,j0 without j's own pose, which enters as correlation through G_pose
    rest_cov = (transform.jac_pose_l @ cov_l @ transform.jac_pose_l.T
                + transform.jac_detection @ detection_cov @ transform.jac_detection.T)
    report = IntegrationReport(received=len(delta.entries))
    chains = [_chain(entry, max_sag_m) for entry in delta.entries]
    if align and chains:
        transform, report.alignment = refine_transform(transform, chains, slam)
    own = own_map_points(slam)[0] if trim_covered else None
    prepared = [c for entry, chain in zip(delta.entries, chains, strict=True)
                for c in _candidates(entry, chain, transform, rest_cov, cfg.degree, max_sag_m,
                                     cfg.range_noise_std_m, own)]
    report.fitted = len(prepared)
    for cand in prepared:
        outcome = slam.insert_external(cand.fit, cand.G_pose, cand.meas_var)
        setattr(report, outcome, getattr(report, outcome) + 1)
    return report
