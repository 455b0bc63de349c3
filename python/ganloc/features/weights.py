"""Channel weights for the fused map, fitted on paired images (beyond the paper).

The paper fuses a layer by summing its channels (Eq. 4). Summing lets whichever channels
respond to appearance (sky brightness, snow cover) dominate the map. Given the paired
layer-selection images (the same N places under two conditions), :func:`fit_fusion_weights`
finds the channel combinations whose maps agree best between the two conditions at the
same place, relative to what all places share:

    maximise  w^T (S - M) w  /  w^T T w

with, over the per-image standardised channel maps ``z`` (C x P pixels),
``S = mean_i z_a,i z_b,i^T / P`` (same-place cross-covariance, symmetrised),
``M = mean(z_a) mean(z_b)^T / P`` (the part any two places share: the route's average
layout) and ``T`` the within-condition covariance (ridge-regularised). The K leading
generalised eigenvectors give K fused maps per image; SSIM scores of the K maps are
averaged (:func:`fused_score_matrix`). The statistics are accumulated batch by batch, so
the fit needs O(C^2 + C P) memory whatever N.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np
import torch

from ganloc.exceptions import ParameterError, ShapeError, check_ndim
from ganloc.features.extractor import FeatureExtractor, SizeLike
from ganloc.features.fusion import DEFAULT_TAP
from ganloc.models.cyclegan import ResnetGenerator

__all__ = ["combine_map_scores", "fit_fusion_weights", "fused_score_matrix", "solve_fusion_weights"]


def solve_fusion_weights(s: np.ndarray, m: np.ndarray, t: np.ndarray, n_maps: int,
                         ridge: float = 1e-4) -> np.ndarray:
    """The ``n_maps`` leading generalised eigenvectors of ``(S - M, T)`` as (C, K) weights.

    Args:
        s: (C, C) same-place cross-covariance.
        m: (C, C) shared-layout term.
        t: (C, C) within-condition covariance.
        n_maps: K.
        ridge: ``T + ridge * trace(T) / C * I`` keeps the problem well posed.

    Returns:
        (C, K) float32 weights, each column of unit norm, the sign fixed so that the
        largest-magnitude weight is positive (deterministic).
    """
    c = s.shape[0]
    if not 1 <= n_maps <= c:
        raise ParameterError(f"n_maps: must be in [1, {c}] for {c} channels, got {n_maps}")
    a = (s + s.T) / 2 - (m + m.T) / 2
    t = (t + t.T) / 2 + ridge * max(float(np.trace(t)), 1e-12) / c * np.eye(c)
    ev, evec = np.linalg.eigh(t)
    t_half = evec @ np.diag(np.maximum(ev, 1e-12) ** -0.5) @ evec.T
    _, vecs = np.linalg.eigh(t_half @ a @ t_half)
    w = t_half @ vecs[:, ::-1][:, :n_maps]
    w /= np.linalg.norm(w, axis=0, keepdims=True)
    sign = np.sign(w[np.abs(w).argmax(axis=0), np.arange(n_maps)])
    out: np.ndarray = (w * sign).astype(np.float32)
    return out


def fit_fusion_weights(generator: ResnetGenerator, images_a: Any, images_b: Any,
                       layers: Sequence[str], *, n_maps: int = 1, tap: str = DEFAULT_TAP,
                       image_size: SizeLike = 256, device: Optional[str] = None,
                       batch_size: int = 16, ridge: float = 1e-4) -> dict[str, np.ndarray]:
    """Fit (C, K) fusion weights per layer on paired images (module docstring).

    Args:
        generator: G_AB.
        images_a: Images of N places under condition A (database), any form
            :meth:`FeatureExtractor.extract` takes.
        images_b: The same N places under condition B, in the same order.
        layers: Layers to fit.
        n_maps: K, the fused maps per image.
        tap: Tap point of the activations.
        image_size: Network input size (as for the extractor that will use the weights).
        device: Torch device.
        batch_size: Pairs per forward pass.
        ridge: Regularisation of the within-condition covariance.

    Returns:
        Layer -> (C, K) float32 weights, for ``FeatureExtractor(weights=...)``.

    Raises:
        ShapeError: The sets differ in length or have fewer than 2 places.
    """
    n = len(images_a)
    if n != len(images_b):
        raise ShapeError(f"images_b: must pair images_a one to one ({n} images), "
                         f"got {len(images_b)}")
    if n < 2:
        raise ShapeError("images_a: at least 2 places are needed to fit fusion weights")
    info = generator.layers()
    eye = {ly: np.eye(info[ly].channels, dtype=np.float32) for ly in layers}
    fx = FeatureExtractor(generator, layers=tuple(layers), tap=tap, out_size=None,
                          image_size=image_size, device=device, batch_size=batch_size,
                          weights=eye)
    stats: dict[str, dict[str, Any]] = {}
    for start in range(0, n, batch_size):
        stop = min(start + batch_size, n)
        za = fx.extract(images_a[start:stop])
        zb = fx.extract(images_b[start:stop])
        for ly in layers:
            a = torch.from_numpy(za[ly]).double().flatten(2)  # (n, C, P)
            b = torch.from_numpy(zb[ly]).double().flatten(2)
            st = stats.setdefault(ly, {"s": 0.0, "t": 0.0, "sa": 0.0, "sb": 0.0})
            st["s"] = st["s"] + torch.einsum("ncp,ndp->cd", a, b)
            st["t"] = st["t"] + torch.einsum("ncp,ndp->cd", a, a) + torch.einsum(
                "ncp,ndp->cd", b, b)
            st["sa"] = st["sa"] + a.sum(0)
            st["sb"] = st["sb"] + b.sum(0)
    out = {}
    for ly in layers:
        st = stats[ly]
        p = st["sa"].shape[1]
        s = (st["s"] / (n * p)).numpy()
        t = (st["t"] / (2 * n * p)).numpy()
        m = ((st["sa"] / n) @ (st["sb"] / n).T / p).numpy()
        out[ly] = solve_fusion_weights(s, m, t, n_maps, ridge)
    return out


def fused_score_matrix(q: np.ndarray, db: np.ndarray, groups: Optional[Sequence[int]] = None,
                       **options: Any) -> np.ndarray:
    """SSIM score matrix of fused maps, one map or K maps per image.

    (N, h, w) maps: :func:`ganloc.score_matrix`; (N, K, h, w): the mean over K of the K
    maps' score matrices. With ``groups`` (map counts per layer, summing to K, e.g. the
    fitted maps of several combined layers), the mean over layers of each layer's mean, so
    every layer weighs the same whatever its number of maps.

    Raises:
        ShapeError: ``q`` and ``db`` differ in K, or ``groups`` does not sum to K.
    """
    from ganloc.evaluation.ssim import score_matrix

    q, db = np.asarray(q), np.asarray(db)
    if q.ndim != 4 and db.ndim != 4:
        return np.asarray(score_matrix(q, db, **options))
    check_ndim(q, "q", 4, "(N, K, h, w)")
    check_ndim(db, "db", 4, "(N, K, h, w)")
    if q.shape[1] != db.shape[1]:
        raise ShapeError(f"q, db: expected (N, K, h, w) maps with the same K, got {q.shape} "
                         f"and {db.shape}")
    return combine_map_scores(lambda k: score_matrix(q[:, k], db[:, k], **options),
                              q.shape[1], groups)


def combine_map_scores(score: Callable[[int], np.ndarray], n_maps: int,
                       groups: Optional[Sequence[int]] = None) -> np.ndarray:
    """The score of K maps per image from the score matrices of each map.

    Args:
        score: ``score(k)`` is the (Q, D) float32 score matrix of map k (0 <= k < K).
        n_maps: K.
        groups: Map counts per layer (summing to K): the mean over layers of each layer's
            mean; None = the mean of the K matrices.

    Returns:
        (Q, D) float32 scores.

    Raises:
        ShapeError: ``groups`` does not sum to K.
    """
    sizes = list(groups) if groups is not None else [n_maps]
    if sum(sizes) != n_maps or min(sizes) < 1:
        raise ShapeError(f"groups: {sizes} must be positive and sum to K = {n_maps}")
    total: Optional[np.ndarray] = None
    start = 0
    for g in sizes:
        part = score(start).astype(np.float32, copy=True)
        for k in range(start + 1, start + g):
            part += score(k)
        part /= np.float32(g)
        total = part if total is None else total + part
        start += g
    assert total is not None
    out: np.ndarray = total / np.float32(len(sizes))
    return out


def as_weights(obj: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Weights stored as nested lists (JSON) back to float32 arrays."""
    return {k: np.asarray(v, dtype=np.float32) for k, v in obj.items()}
