"""Ground truth of a :class:`~ganloc.data.base.Route`: the positive database images of queries.

One function per ground-truth mode (:meth:`Route.ground_truth
<ganloc.data.base.Route.ground_truth>` picks it), each returning, per query, the sorted
int64 positions of its positives among the database images it is given; and
:func:`common_places`, the images of the places several conditions share.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

__all__ = [
    "common_places",
    "explicit_positives",
    "place_positives",
    "position_positives",
    "positives_matrix",
]


def explicit_positives(lists: Sequence[np.ndarray], queries: np.ndarray, db: np.ndarray,
                       n_db: int) -> list[np.ndarray]:
    """Explicit lists restricted to a database subset.

    Args:
        lists: Per query of the whole condition, its positive indices among all ``n_db``
            database images.
        queries: The queries kept, in output order.
        db: The database images kept; the output indexes into this subset.
        n_db: The number of database images of the whole condition.
    """
    remap = np.full(n_db, -1, dtype=np.int64)
    remap[db] = np.arange(db.size)
    out = []
    for i in queries:
        m = remap[lists[i]]
        out.append(np.sort(m[m >= 0]))
    return out


def place_positives(place_q: np.ndarray, place_db: np.ndarray,
                    tolerance: float) -> list[np.ndarray]:
    """Database images whose place id is within ``tolerance`` of each query's."""
    order = np.argsort(place_db, kind="stable")
    sd = place_db[order]
    lo = np.searchsorted(sd, place_q - tolerance, side="left")
    hi = np.searchsorted(sd, place_q + tolerance, side="right")
    return [np.sort(order[a:b]).astype(np.int64) for a, b in zip(lo, hi)]


def position_positives(pos_q: np.ndarray, pos_db: np.ndarray,
                       tolerance: float) -> list[np.ndarray]:
    """Database images within ``tolerance`` metres (Euclidean) of each query's position."""
    res = []
    chunk = max(1, 2_000_000 // max(1, pos_db.shape[0]))
    for s in range(0, pos_q.shape[0], chunk):
        d2 = ((pos_q[s:s + chunk, None, :] - pos_db[None, :, :]) ** 2).sum(-1)
        for row in d2:
            res.append(np.flatnonzero(row <= tolerance * tolerance).astype(np.int64))
    return res


def positives_matrix(lists: Sequence[np.ndarray], n_db: int) -> np.ndarray:
    """The dense ``(Q, n_db)`` boolean form of per-query positive lists."""
    m = np.zeros((len(lists), n_db), dtype=bool)
    for i, lst in enumerate(lists):
        m[i, lst] = True
    return m


def common_places(place_ids: Mapping[str, np.ndarray]) -> dict[str, list[int]]:
    """Per condition, the image of each place id that every condition shows, aligned.

    Item ``k`` of every list is the first image (of its condition) of the ``k``-th smallest
    common place id.
    """
    firsts: dict[str, dict[int, int]] = {}
    for c, ids in place_ids.items():
        first: dict[int, int] = {}
        for i, pid in enumerate(ids.tolist()):
            first.setdefault(int(pid), i)
        firsts[c] = first
    common = sorted(set.intersection(*(set(f) for f in firsts.values())))
    return {c: [f[pid] for pid in common] for c, f in firsts.items()}
