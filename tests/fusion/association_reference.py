"""The lazy-heap greedy selection of the association before it was vectorised (fusion/association.py).

Kept as the reference the current :func:`fusion.association._greedy_accept` must agree with.
"""
from __future__ import annotations

import heapq

import numpy as np

from fusion.association import _Hypotheses


def _flat_used(used: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """All views' ``used`` flags in one array, and each view's offset into it."""
    offsets = np.concatenate([[0], np.cumsum([len(u) for u in used])]).astype(np.int64)
    return np.concatenate(used + [np.zeros(1, bool)]), offsets


def _available(gdet: np.ndarray, cost: np.ndarray, used_flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per hypothesis and view, the first still unused candidate: ``(slot (..., V), cost (..., V))``; slot -1 none."""
    ok = (gdet >= 0) & ~used_flat[np.maximum(gdet, 0)] & np.isfinite(cost)
    first = np.argmax(ok, axis=-1)
    has = np.take_along_axis(ok, first[..., None], axis=-1)[..., 0]
    c = np.where(has, np.take_along_axis(cost, first[..., None], axis=-1)[..., 0], np.inf)
    return np.where(has, first, -1), c


def _priority(ccost: np.ndarray) -> tuple[int, float]:
    finite = np.isfinite(ccost)
    n = int(finite.sum())
    return -n, float(ccost[finite].sum() / n) if n else np.inf


def _greedy_accept(hyp: _Hypotheses, used: list[np.ndarray], min_views: int) -> list[dict[int, int]]:
    """Lazy greedy selection by (support, mean cost); marks the detections it takes in ``used``.

    A hypothesis' priority can only worsen as detections get used, so a popped
    hypothesis whose re-evaluated priority still beats the heap's best is accepted.
    """
    h, v = hyp.det.shape[:2]
    if h == 0:
        return []
    used_flat, offsets = _flat_used(used)
    gdet = np.where(hyp.det >= 0, hyp.det + offsets[:v][None, :, None], -1)
    slot, ccost = _available(gdet, hyp.cost, used_flat)
    support = np.isfinite(ccost).sum(axis=1)
    keep = np.flatnonzero(support >= min_views)
    if len(keep) == 0:
        return []
    best = np.where(slot[keep] >= 0,
                    np.take_along_axis(hyp.det[keep], np.maximum(slot[keep], 0)[..., None], -1)[..., 0], -1)
    mean_cost = np.where(np.isfinite(ccost[keep]), ccost[keep], 0.0).sum(axis=1) / support[keep]
    # identical initial assignments are the same object seen from several seed pairs: keep the cheapest
    order = np.lexsort((mean_cost, -support[keep]))
    keep, best, mean_cost = keep[order], best[order], mean_cost[order]
    _, first = np.unique(best, axis=0, return_index=True)
    first = np.sort(first)
    heap = [(-int(support[keep[f]]), float(mean_cost[f]), int(keep[f])) for f in first]
    heapq.heapify(heap)
    tracks = []
    while heap:
        neg_n, mc, hh = heapq.heappop(heap)
        s_h, c_h = _available(gdet[hh], hyp.cost[hh], used_flat)
        pr = _priority(c_h)
        if -pr[0] < min_views:
            continue
        if pr != (neg_n, mc) and heap and pr > heap[0][:2]:
            heapq.heappush(heap, (*pr, hh))
            continue
        track = {int(view): int(hyp.det[hh, view, s_h[view]]) for view in range(v) if s_h[view] >= 0}
        for view, d in track.items():
            used_flat[offsets[view] + d] = True
        tracks.append(track)
    for view in range(len(used)):
        used[view][:] = used_flat[offsets[view]:offsets[view + 1]]
    return tracks
