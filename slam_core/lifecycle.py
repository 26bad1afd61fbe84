"""Landmark lifecycle: a landmark fitted from a cluster is *provisional* until ranges from
several poses have been explained by it; only confirmed landmarks are the map that is
exchanged with the team.

* support: the number of distinct steps in which at least one range reading was
  explained by the landmark: an update row on it passed the gate and was applied, or the
  reading lay within rho just beyond an end (it extends the landmark by a refit: a wall
  followed by a robot driving along it gets few update rows), distinct steps = distinct
  poses;
* confirmation: ``support >= confirm_min_support`` (then it stays confirmed);
* free-space evidence: a ray whose reading is longer than where it crosses a provisional
  landmark by more than ``free_space_margin_m`` passed through where the landmark should
  have stopped it; each such step counts once against it;
* walls are opaque: a reading whose axis ray crosses a confirmed landmark before it ends
  is not placed as a new boundary point (``reject_behind_confirmed``);
* removal: a provisional landmark with more contradictions than support
  (``remove_contradicted``), or still provisional ``provisional_max_age_steps`` after its
  creation (0 keeps it), is removed from the state;
* a teammate's landmark arrives confirmed (its sensors confirmed it), but until our own
  readings support it the same free-space test may be applied to it (``verify_received``):
  the caller passes such slots as ``doubted``.

Pure bookkeeping on :class:`~slam_core.landmarks.LandmarkStore` arrays; the filter calls
these and removes the slots.
"""

from __future__ import annotations

import math

import numpy as np

from slam_core.landmarks import LandmarkStore
from slam_core.polynomial import ray_hit


def record_support(store: LandmarkStore, slots: np.ndarray, step: int,
                   min_support: int) -> None:
    """Count ``step`` once for every landmark among ``slots`` (applied update rows)."""
    if not len(slots):
        return
    # a slot may appear twice: fancy-indexed ``+= 1`` adds once per distinct slot, so no
    # np.unique (which also imports numpy.ma into the daemon: 1.5 MiB)
    fresh = slots[store.last_support_step[slots] != step]
    store.support[fresh] += 1
    store.last_support_step[fresh] = step
    store.confirmed[fresh] |= store.support[fresh] >= min_support


def _ray_crossings(store: LandmarkStore, c0: np.ndarray, slots: np.ndarray,
                   origins: np.ndarray, phis: np.ndarray, ranges_m: np.ndarray,
                   margin_m: float, skip: np.ndarray | None = None,
                   boxes: np.ndarray | None = None) -> list[tuple[int, int]]:
    """The (slot, ray) pairs, slots among ``slots`` (and not ``skip[ray]``), where the ray
    crosses the landmark more than ``margin_m`` before its reading ended.  ``boxes``: the
    store's bounding boxes at ``c0`` when the caller has them."""
    if not len(slots) or not len(ranges_m):
        return []
    ends = origins + np.maximum(ranges_m - margin_m, 0.0)[:, None] * np.stack(
        [np.cos(phis), np.sin(phis)], 1)
    seg_lo, seg_hi = np.minimum(origins, ends), np.maximum(origins, ends)  # (k, 2)
    box = (store.bounding_boxes(c0) if boxes is None else boxes)[slots]      # (p, 4)
    # cheap prefilter: only (landmark, ray) pairs whose boxes overlap are solved
    near = ((box[:, None, 0] <= seg_hi[None, :, 0]) & (box[:, None, 2] >= seg_lo[None, :, 0])
            & (box[:, None, 1] <= seg_hi[None, :, 1]) & (box[:, None, 3] >= seg_lo[None, :, 1]))
    near &= (ranges_m > margin_m)[None, :]
    if skip is not None:
        near &= slots[:, None] != skip[None, :]
    crossings = []
    for pi, ri in zip(*near.nonzero(), strict=True):
        q = int(slots[pi])
        o1, o2 = origins[ri].tolist()
        if _crosses_before(store, c0, q, o1, o2, math.cos(phis[ri]), math.sin(phis[ri]),
                           float(ranges_m[ri]) - margin_m):
            crossings.append((q, int(ri)))
    return crossings


def _crosses_before(store: LandmarkStore, c0: np.ndarray, q: int, o1: float, o2: float,
                    c: float, s: float, t_probe: float) -> bool:
    """The ray ``(o1, o2) + t (c, s)`` meets landmark ``q`` at some t < ``t_probe``."""
    coeffs, (lo, hi) = store.shape[q].tolist(), store.domain[q].tolist()
    xi_ref, cq = float(store.xi_ref[q]), float(c0[q])
    if store.axis[q] == 0:
        hit = ray_hit(xi_ref, coeffs, cq, lo, hi, o1, o2, c, s, t_probe)
    else:
        hit = ray_hit(xi_ref, coeffs, cq, lo, hi, o2, o1, s, c, t_probe)
    return hit is not None and hit[0] < t_probe


def behind_candidates(store: LandmarkStore, c0: np.ndarray, candidates: list[list[int]],
                      origins: list[list[float]], phis: list[float], ranges_m: list[float],
                      margin_m: float, boxes: np.ndarray) -> list[bool]:
    """:func:`behind_confirmed` for a few readings whose possible occluders are known:
    reading i can only be occluded by the landmarks in ``candidates[i]`` (opaque ones,
    not its own; e.g. those whose bounding circle meets its sensor's cone).  The same
    box test and ray solve per pair as :func:`_ray_crossings`, in plain floats: for the
    two or three readings of a step the array set-up was most of the time."""
    behind = []
    for cands, (o1, o2), phi, z in zip(candidates, origins, phis, ranges_m, strict=True):
        hit = False
        if cands and z > margin_m:
            c, s = math.cos(phi), math.sin(phi)
            reach = max(z - margin_m, 0.0)
            e1, e2 = o1 + reach * c, o2 + reach * s
            lo1, hi1 = min(o1, e1), max(o1, e1)
            lo2, hi2 = min(o2, e2), max(o2, e2)
            for q in cands:
                b = boxes[q].tolist()
                if (b[0] <= hi1 and b[2] >= lo1 and b[1] <= hi2 and b[3] >= lo2
                        and _crosses_before(store, c0, q, o1, o2, c, s, z - margin_m)):
                    hit = True
                    break
        behind.append(hit)
    return behind


def record_free_space(store: LandmarkStore, c0: np.ndarray, origins: np.ndarray,
                      phis: np.ndarray, ranges_m: np.ndarray, margin_m: float,
                      step: int, *, provisional_too: bool = True,
                      doubted: np.ndarray | None = None) -> None:
    """Count against each landmark under test that a ray of this step crossed more than
    ``margin_m`` before its reading ended (once per landmark and step).  Under test: the
    provisional ones (with ``provisional_too``) and the slots marked in ``doubted`` (n,)."""
    n = store.count
    tested = ~store.confirmed[:n] if provisional_too else np.zeros(n, bool)
    if doubted is not None:
        tested |= doubted
    tested &= store.last_contradiction_step[:n] != step  # counted already this step
    crossed = _ray_crossings(store, c0, tested.nonzero()[0], origins, phis, ranges_m,
                             margin_m)
    _count_against(store, [q for q, _ in crossed], step)


def behind_confirmed(store: LandmarkStore, c0: np.ndarray, origins: np.ndarray,
                     phis: np.ndarray, ranges_m: np.ndarray, margin_m: float,
                     explained_by: np.ndarray | None = None,
                     not_opaque: np.ndarray | None = None,
                     boxes: np.ndarray | None = None) -> np.ndarray:
    """(k,) bool: the readings whose axis ray crosses a confirmed landmark (other than
    ``explained_by[i]``, the landmark reading i is matched to, if given, and those marked
    in ``not_opaque`` (n,)) more than ``margin_m`` before the reading ended.  Walls are
    opaque: such a return did not come straight from where the axis puts it (a multipath
    echo, or the map is wrong there), so it is no evidence of a boundary at that point."""
    behind = np.zeros(len(ranges_m), bool)
    opaque = store.confirmed[: store.count].copy()
    if not_opaque is not None:
        opaque &= ~not_opaque
    for _, ri in _ray_crossings(store, c0, opaque.nonzero()[0], origins, phis, ranges_m,
                                margin_m, skip=explained_by, boxes=boxes):
        behind[ri] = True
    return behind


def record_occluded(store: LandmarkStore, slots: np.ndarray, step: int) -> None:
    """Count against each of ``slots`` (once per step) a reading it would explain that
    came from behind a confirmed landmark (:func:`behind_confirmed`)."""
    _count_against(store, slots.tolist(), step)


def _count_against(store: LandmarkStore, slots: list[int], step: int) -> None:
    """One contradiction for each of ``slots``, once per landmark and step."""
    for q in set(slots):
        if store.last_contradiction_step[q] != step:
            store.contradictions[q] += 1
            store.last_contradiction_step[q] = step


def slots_to_remove(store: LandmarkStore, step: int, max_age_steps: int,
                    remove_contradicted: bool, doubted: np.ndarray | None = None,
                    occluded_too: bool = False) -> list[int]:
    """Provisional (and ``doubted``) landmarks to drop now, in descending slot order (safe
    to remove one after the other with swap-with-last removal)."""
    n = store.count
    provisional = ~store.confirmed[:n]
    drop = np.zeros(n, bool)
    contradicted = store.contradictions[:n] > store.support[:n]
    if remove_contradicted:
        drop |= provisional & contradicted
    if doubted is not None:
        drop |= doubted[:n] & contradicted
    if occluded_too:  # only behind_confirmed counts against a confirmed landmark
        drop |= contradicted
    if max_age_steps > 0:
        drop |= provisional & (step - store.created_step[:n] > max_age_steps)
    return sorted(drop.nonzero()[0].tolist(), reverse=True)


__all__ = ["behind_candidates", "behind_confirmed", "record_free_space", "record_occluded", "record_support",
           "slots_to_remove"]
