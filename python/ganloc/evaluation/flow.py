"""Naseer-style network-flow place recognition (HOG, cosine similarity, exact min-cost flow).

Pipeline: HOG descriptors (:func:`hog_descriptors`) -> cosine similarity -> data-association
graph -> exact min-cost flow (a dynamic programme in ganloc's Rust core).

Graph (Naseer et al., AAAI 2014 / T-RO 2018): a match node per (query i, database j), a
*hidden* node per (i, j) for "query i matches nothing near j", edges from every node of query
i to the match and hidden nodes of (i + 1, j .. j + K) (fan-out K), edge cost ``1 / z`` into a
match node (z = cosine similarity, clamped to ``[eps, 1]``) and the non-matching cost ``W``
into a hidden node, source before query 0, sink after query Q - 1. One unit of min-cost flow
on this DAG is a shortest path; :func:`flow_match` solves it exactly in O(Q D) (see
``rust/src/flow.rs``; the tests check it against networkx's min-cost flow).

The output (:class:`FlowMatches`) gives per query the database index of the path, whether
the path uses the match node (``matched``) or the hidden node, and a confidence (the
similarity at the path's node; higher = better) for the PR sweep. ``.evaluate(gt)`` sends it
through :func:`ganloc.evaluation.metrics.evaluate_matches`: by default hidden queries are
"no match" (index -1); with ``hidden="sweep"`` they are kept at their (low) similarity, so
the threshold sweep also covers the points below the flow's own decision.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
from ganloc._logging import logger
from ganloc.evaluation.images import image_stack
from ganloc.evaluation.metrics import EvalResult, GroundTruth, evaluate_matches
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_ndim

__all__ = [
    "FlowMatches",
    "cosine_similarity",
    "estimate_hidden_cost",
    "flow_baseline",
    "flow_match",
    "hog_descriptors",
    "similarity_to_cost",
]


@dataclasses.dataclass
class FlowMatches:
    """Result of :func:`flow_match`.

    Attributes:
        position: (Q,) int64 database index of the shortest path at each query.
        matched: (Q,) bool, True where the path uses the match node.
        best_index: (Q,) int64 ``position`` where matched, -1 (hidden) elsewhere.
        confidence: (Q,) float64, higher = better: the similarity at the path's node when the
            flow was built from similarities, else ``-cost``.
        node_cost: (Q,) float64 cost paid at each query (``c[i, position]`` or ``W``).
        total_cost: The min-cost-flow value (sum of ``node_cost``).
        hidden_cost: The W used.
        fan_out: The K used.
    """

    position: npt.NDArray[np.int64]
    matched: npt.NDArray[np.bool_]
    best_index: npt.NDArray[np.int64]
    confidence: npt.NDArray[np.float64]
    node_cost: npt.NDArray[np.float64]
    total_cost: float
    hidden_cost: float
    fan_out: int

    def matches(self, hidden: Literal["no_match", "sweep"] = "no_match"
                ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """(index, confidence) for the metrics module (``higher_is_better=True``).

        Args:
            hidden: ``"no_match"``: hidden queries get index -1; ``"sweep"``: they keep the
                path's position and their similarity.
        """
        if hidden not in ("no_match", "sweep"):
            raise ParameterError(f"hidden: must be 'no_match' or 'sweep', got {hidden!r}")
        idx = self.best_index if hidden == "no_match" else self.position
        return idx.astype(np.int64), self.confidence.astype(np.float64)

    def evaluate(self, gt: Union[GroundTruth, npt.ArrayLike], *,
                 hidden: Literal["no_match", "sweep"] = "no_match",
                 **kwargs: Any) -> EvalResult:
        """Evaluate through :func:`ganloc.evaluation.metrics.evaluate_matches`.

        Args:
            gt: Ground truth (a ``GroundTruth`` or a (Q, D) bool matrix).
            hidden: See :meth:`matches`.
            **kwargs: Passed on (``protocol``, ``soft``).
        """
        idx, conf = self.matches(hidden)
        return evaluate_matches(idx, conf, gt, higher_is_better=True, **kwargs)


def _hog_numpy(a: npt.NDArray[np.float64], cell: int, block: int, nbins: int
               ) -> npt.NDArray[np.float32]:
    """Dalal-Triggs HOG of a (N, H, W) float64 stack, vectorised over N."""
    n, h, w = a.shape
    gr = np.zeros_like(a)
    gc = np.zeros_like(a)
    gr[:, 1:-1, :] = a[:, 2:, :] - a[:, :-2, :]
    gc[:, :, 1:-1] = a[:, :, 2:] - a[:, :, :-2]
    mag = np.hypot(gc, gr)
    ori = np.rad2deg(np.arctan2(gr, gc)) % 180
    edges = np.array([180.0 / nbins * i for i in range(1, nbins)])
    b = np.searchsorted(edges, ori, side="right")
    ncr, ncc = h // cell, w // cell
    hh, ww = ncr * cell, ncc * cell
    rows = (np.arange(hh) // cell)[:, None] * (ncc * nbins)
    cols = (np.arange(ww) // cell)[None, :] * nbins
    idx = (rows + cols)[None] + b[:, :hh, :ww]
    idx = idx + (np.arange(n) * (ncr * ncc * nbins))[:, None, None]
    counts = np.bincount(idx.ravel(), weights=mag[:, :hh, :ww].ravel(),
                         minlength=n * ncr * ncc * nbins)
    hist = counts.astype(np.float64).reshape(n, ncr, ncc, nbins) / (cell * cell)
    nbr, nbc = ncr - block + 1, ncc - block + 1
    blocks = np.empty((n, nbr, nbc, block, block, nbins))
    for r in range(nbr):
        for c in range(nbc):
            blocks[:, r, c] = hist[:, r:r + block, c:c + block]
    eps = 1e-5
    flat = blocks.reshape(n, nbr, nbc, -1)
    out = flat / np.sqrt((flat ** 2).sum(-1, keepdims=True) + eps ** 2)
    out = np.minimum(out, 0.2)
    out = out / np.sqrt((out ** 2).sum(-1, keepdims=True) + eps ** 2)
    result: npt.NDArray[np.float32] = out.reshape(n, -1).astype(np.float32)
    return result


def hog_descriptors(images: npt.ArrayLike, *, cell: int = 8, block: int = 2, nbins: int = 9,
                    backend: Literal["numpy", "opencv"] = "numpy") -> npt.NDArray[np.float32]:
    """Dense HOG of whole images on a regular grid of cells.

    Naseer et al.'s whole-image tessellation: ``cell x cell`` pixel cells, blocks of
    ``block x block`` cells stepping by
    one cell, ``nbins`` unsigned orientation bins, L2-Hys block normalisation.

    Backends:
        ``"numpy"`` (default): Dalal-Triggs HOG exactly as
        ``skimage.feature.hog(img, orientations=nbins, pixels_per_cell=(cell, cell),
        cells_per_block=(block, block), block_norm="L2-Hys")`` (centred differences, hard
        orientation binning, cell means), vectorised over images. Same numbers on every
        OpenCV version.
        ``"opencv"``: ``cv2.HOGDescriptor`` with the whole image as detection window
        (trilinear voting, Gaussian block weights). OpenCV 5 no longer ships
        ``HOGDescriptor`` in the main modules; asking for it there raises ImportError.

    Args:
        images: (N, H, W) grayscale images, uint8 or float in [0, 1]; H and W are cropped
            to multiples of ``cell`` and must hold one block.
        cell: Cell side in pixels.
        block: Block side in cells.
        nbins: Orientation bins over 0..180 degrees.
        backend: ``"numpy"`` or ``"opencv"``.

    Returns:
        (N, F) float32 descriptors, F = blocks x block^2 x nbins (756 for 64 x 32 images
        with the defaults).
    """
    for name, v in (("cell", cell), ("block", block), ("nbins", nbins)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ParameterError(f"{name}: must be an integer >= 1, got {v!r}")
    if backend not in ("numpy", "opencv"):
        raise ParameterError(f"backend: must be 'numpy' or 'opencv', got {backend!r}")
    a = image_stack(images, "images")
    check_ndim(a, "images", 3, "(N, H, W) grayscale")
    if a.dtype.kind == "f":
        if a.size and (not np.isfinite(a).all() or a.min() < 0 or a.max() > 1):
            raise ParameterError("images: float images must be finite and lie in [0, 1]")
        a = np.round(a * 255.0).astype(np.uint8)
    h, w = (a.shape[1] // cell) * cell, (a.shape[2] // cell) * cell
    if h < block * cell or w < block * cell:
        raise ShapeError(f"images: ({a.shape[1]}, {a.shape[2]}) is smaller than one "
                         f"{block * cell} x {block * cell} block")
    if backend == "numpy":
        out = np.empty((len(a), (h // cell - block + 1) * (w // cell - block + 1)
                        * block * block * nbins), dtype=np.float32)
        for i0 in range(0, len(a), 512):
            out[i0:i0 + 512] = _hog_numpy(a[i0:i0 + 512].astype(np.float64), cell, block, nbins)
        return out
    import cv2

    if not hasattr(cv2, "HOGDescriptor"):
        raise ImportError(f"backend='opencv': this OpenCV ({cv2.__version__}) has no "
                          "HOGDescriptor (removed from the main modules in OpenCV 5); use "
                          "backend='numpy'")
    hog = cv2.HOGDescriptor((w, h), (block * cell, block * cell), (cell, cell), (cell, cell),
                            nbins)
    out = np.empty((len(a), int(hog.getDescriptorSize())), dtype=np.float32)
    for i, im in enumerate(a):
        out[i] = hog.compute(np.ascontiguousarray(im[:h, :w])).ravel()
    return out


def cosine_similarity(a: npt.ArrayLike, b: npt.ArrayLike) -> npt.NDArray[np.float32]:
    """(Q, D) cosine similarity between the rows of ``a`` (Q, F) and ``b`` (D, F).

    An all-zero row has similarity 0 with everything (no NaN).
    """
    x = np.asarray(a, dtype=np.float32)
    y = np.asarray(b, dtype=np.float32)
    check_ndim(x, "a", 2, "(Q, F)")
    check_ndim(y, "b", 2, "(D, F)")
    if x.shape[1] != y.shape[1]:
        raise ShapeError(f"b: descriptors must be (Q, F) and (D, F), got {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise NonFiniteError("a/b: descriptors contain non-finite values")

    def unit(m: npt.NDArray[np.float32]) -> npt.NDArray[np.float32]:
        n = np.linalg.norm(m.astype(np.float64), axis=1, keepdims=True)
        u: npt.NDArray[np.float32] = np.divide(m, n, out=np.zeros_like(m), where=n > 0)
        return u.astype(np.float32)

    sim: npt.NDArray[np.float32] = np.clip(unit(x) @ unit(y).T, -1.0, 1.0).astype(np.float32)
    return sim


def similarity_to_cost(similarity: npt.ArrayLike, eps: float = 1e-3) -> npt.NDArray[np.float32]:
    """Naseer's edge cost ``1 / z`` with z clamped to ``[eps, 1]`` (cost in [1, 1/eps]).

    Zero or negative similarities stay finite.
    """
    if not (np.isfinite(eps) and 0 < eps <= 1):
        raise ParameterError(f"eps: must lie in (0, 1], got {eps!r}")
    z = np.asarray(similarity, dtype=np.float32)
    if not np.isfinite(z).all():
        raise NonFiniteError("similarity: contains non-finite values")
    return (1.0 / np.clip(z, eps, 1.0)).astype(np.float32)


def estimate_hidden_cost(cost: npt.ArrayLike,
                         gt: Union[GroundTruth, npt.ArrayLike, None] = None) -> float:
    """Estimate the non-matching cost W from the data (cf. PRBonn's estimate_non_match_cost).

    W is the threshold that best separates costs of likely matches from costs of
    non-matches (fewest misclassified samples, midpoint between neighbouring samples):
    without ground truth, the likely matches are each query's smallest cost and the
    non-matches each query's median cost; with ``gt`` (a ``GroundTruth`` or (Q, D) bool
    matrix), its hard pairs against all other pairs.

    Args:
        cost: (Q, D) cost matrix (e.g. :func:`similarity_to_cost`).
        gt: Optional ground truth.

    Returns:
        The estimated W (finite).
    """
    c = np.asarray(cost, dtype=np.float64)
    check_ndim(c, "cost", 2, "(Q, D)")
    if c.size == 0:
        raise ShapeError(f"cost: expected a non-empty (Q, D) array, got shape {c.shape}")
    if not np.isfinite(c).all():
        raise NonFiniteError("cost: contains non-finite values")
    if gt is None:
        pos = c.min(axis=1)
        neg = np.median(c, axis=1)
    else:
        if isinstance(gt, GroundTruth):
            mask = gt.to_dense("hard")
        else:
            mask = np.asarray(gt, dtype=bool)
        if mask.shape != c.shape:
            raise ShapeError(f"gt: must have the shape of cost {c.shape}, got {mask.shape}")
        pos, neg = c[mask], c[~mask]
        if pos.size == 0 or neg.size == 0:
            raise ParameterError("gt: needs both matching and non-matching pairs")
    vals = np.concatenate([pos, neg])
    lab = np.concatenate([np.ones(pos.size, bool), np.zeros(neg.size, bool)])
    order = np.argsort(vals, kind="stable")
    vals, lab = vals[order], lab[order]
    # Threshold after position i: positives at or below it are right, negatives above it too.
    err = (pos.size - np.cumsum(lab)) + np.cumsum(~lab)
    i = int(np.argmin(err))
    w = float((vals[i] + vals[i + 1]) / 2) if i + 1 < len(vals) else float(vals[i])
    return w


def flow_match(
    cost: npt.ArrayLike,
    *,
    fan_out: int = 5,
    hidden_cost: Union[float, Literal["auto"]] = "auto",
    similarity: Optional[npt.ArrayLike] = None,
) -> FlowMatches:
    """Exact min-cost-flow data association on a (Q, D) cost matrix.

    Args:
        cost: (Q, D) finite costs, lower = better (Naseer: ``1 / cosine similarity``).
        fan_out: K in 0..255: query i at database j may be followed by j .. j + K.
        hidden_cost: W (finite), or ``"auto"`` for :func:`estimate_hidden_cost`.
        similarity: Optional (Q, D) similarity the costs came from; the confidence is then
            the similarity at the path's node (otherwise ``-cost``).

    Returns:
        A :class:`FlowMatches`.
    """
    if isinstance(fan_out, bool) or not isinstance(fan_out, (int, np.integer)):
        raise TypeError(f"fan_out: expected an int, got {type(fan_out).__name__}")
    if not 0 <= fan_out <= 255:
        raise ParameterError(f"fan_out: must lie in 0..255, got {fan_out}")
    c = np.asarray(cost)
    if c.dtype.kind not in "fiu" or c.dtype == np.bool_:
        raise TypeError(f"cost: expected a float array, got dtype {c.dtype}")
    check_ndim(c, "cost", 2, "(Q, D)")
    c = np.ascontiguousarray(c, dtype=np.float32)
    if isinstance(hidden_cost, str):
        if hidden_cost != "auto":
            raise ParameterError(f"hidden_cost: must be a number or 'auto', got {hidden_cost!r}")
        w = estimate_hidden_cost(c)
        logger.info("flow_match: estimated hidden cost W = %.4g", w)
    else:
        w = float(hidden_cost)
    r = _core.flow_match(c, fan_out=int(fan_out), hidden_cost=w)
    pos, matched, node_cost, total = r.index, r.matched, r.node_cost, r.total_cost
    rows = np.arange(len(pos))
    if similarity is not None:
        s = np.asarray(similarity, dtype=np.float64)
        if s.shape != c.shape:
            raise ShapeError(f"similarity: must have the shape of cost {c.shape}, got {s.shape}")
        conf = s[rows, pos] if len(pos) else np.zeros(0)
    else:
        conf = -c[rows, pos].astype(np.float64) if len(pos) else np.zeros(0)
    return FlowMatches(position=pos, matched=matched, best_index=np.where(matched, pos, -1),
                       confidence=np.asarray(conf, dtype=np.float64), node_cost=node_cost,
                       total_cost=float(total), hidden_cost=w, fan_out=int(fan_out))


def flow_baseline(
    query_images: npt.ArrayLike,
    db_images: npt.ArrayLike,
    *,
    fan_out: int = 5,
    hidden_cost: Union[float, Literal["auto"]] = "auto",
    descriptors: Optional[tuple[npt.ArrayLike, npt.ArrayLike]] = None,
    cell: int = 8,
    eps: float = 1e-3,
) -> FlowMatches:
    """The HOG + network-flow baseline (Naseer et al.).

    Args:
        query_images: (Q, H, W) grayscale query images in sequence order (uint8 or float in
            [0, 1]); ignored when ``descriptors`` is given.
        db_images: (D, H, W) database images in sequence order.
        fan_out: K.
        hidden_cost: W or ``"auto"``.
        descriptors: Optional precomputed (Q, F) and (D, F) descriptors (any descriptor,
            e.g. flattened fused GAN maps) instead of HOG.
        cell: HOG cell size in pixels.
        eps: Similarity floor of :func:`similarity_to_cost`.

    Returns:
        A :class:`FlowMatches` whose confidence is the cosine similarity.
    """
    if descriptors is None:
        dq = hog_descriptors(query_images, cell=cell)
        dd = hog_descriptors(db_images, cell=cell)
    else:
        dq = np.asarray(descriptors[0], dtype=np.float32)
        dd = np.asarray(descriptors[1], dtype=np.float32)
    sim = cosine_similarity(dq, dd)
    return flow_match(similarity_to_cost(sim, eps), fan_out=fan_out, hidden_cost=hidden_cost,
                      similarity=sim)
