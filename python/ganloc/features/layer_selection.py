"""Layer selection: which fused map is the most appearance-invariant (section III-B, Fig. 5).

For two image sets of the same places under two conditions (``images_a[i]`` and
``images_b[i]`` show place ``i``), every layer's fused maps of both sets are compared by
SSIM (the Rust score-matrix core: queries = ``images_b``, database = ``images_a``), and the
score matrix is scored with the max F1 of the metrics core
(:func:`ganloc.evaluation.metrics.evaluate`) under the ``"single"`` protocol (each query's
best match is a positive when it passes the threshold; a true positive when it lies within
``tolerance`` places of the query). The layer with the
highest F1 wins; ties go to the earlier layer.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional, Sequence, Union

import numpy as np

import ganloc.viz as viz
from ganloc._logging import logger
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.features.extractor import FeatureExtractor, SizeLike
from ganloc.features.fusion import DEFAULT_TAP, layer_names
from ganloc.features.images import as_rgb_uint8
from ganloc.models.cyclegan import ResnetGenerator

__all__ = ["LayerSelection", "select_layer"]

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class LayerSelection:
    """Result of :func:`select_layer`.

    Attributes:
        best_layer: Name of the layer with the highest max F1.
        f1: Layer -> max F1, in network order.
        thresholds: Layer -> SSIM threshold at the max F1.
        recall_at_1: Layer -> recall@1 (fraction of queries whose best match is correct).
        tap: The tap point used.
        n_places: Number of image pairs.
        out_dir: Where the figures went (``None``: not written).
        files: Written files by role (``"bar_chart"``, ``"overview"``, ``"grid:<layer>"``,
            ``"json"``).
        fusion: ``"sum"`` (Eq. 4) or ``"fitted"`` (:mod:`ganloc.features.weights`).
        n_maps: Fused maps per image of the best layer (1 for ``"sum"``).
        weights: ``"fitted"``: the best layer's (C, n_maps) weights as nested lists.
        f1_by_maps: ``"fitted"``: K -> layer -> max F1 for every candidate K.
        layers: ``"fitted"``: the ``combine`` best layers (best first) and, per layer,
            ``{"n_maps": K, "weights": (C, K) nested lists, "f1": ...}``.
        raw_ssim_f1: Max F1 of raw-pixel SSIM on the same pairs (grayscale images at the
            fused maps' size), the reference every layer is compared with; None when the
            figures were not written.
    """

    best_layer: str
    f1: dict[str, float]
    thresholds: dict[str, float]
    recall_at_1: dict[str, float]
    tap: str
    n_places: int
    out_dir: Optional[Path] = None
    files: dict[str, Path] = field(default_factory=dict)
    fusion: str = "sum"
    n_maps: int = 1
    weights: Optional[list[list[float]]] = None
    f1_by_maps: dict[str, dict[str, float]] = field(default_factory=dict)
    layers: dict[str, dict[str, Any]] = field(default_factory=dict)
    raw_ssim_f1: Optional[float] = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly dict."""
        return {
            "best_layer": self.best_layer,
            "f1": self.f1,
            "thresholds": self.thresholds,
            "recall_at_1": self.recall_at_1,
            "tap": self.tap,
            "n_places": self.n_places,
            "files": {k: str(v) for k, v in self.files.items()},
            "fusion": self.fusion,
            "n_maps": self.n_maps,
            "weights": self.weights,
            "f1_by_maps": self.f1_by_maps,
            "layers": self.layers,
            "raw_ssim_f1": self.raw_ssim_f1,
        }


def _select_fitted(generator: ResnetGenerator, images_a: Any, images_b: Any,
                   names: Sequence[str], n_maps: Sequence[int], tap: str, out_size: SizeLike,
                   image_size: SizeLike, device: Optional[str], batch_size: int,
                   tolerance: int, combine: int = 1
                   ) -> tuple[LayerSelection, dict[str, np.ndarray],
                                            dict[str, np.ndarray]]:
    """Fitted fusion: per layer, fit weights for max(K), score every K, keep the best."""
    from ganloc.features.weights import fit_fusion_weights, fused_score_matrix

    ks = sorted({int(k) for k in n_maps})
    if not ks or ks[0] < 1:
        raise ParameterError(f"n_maps: expected positive integers, got {list(n_maps)}")
    f1: dict[str, float] = {}
    thr: dict[str, float] = {}
    r1: dict[str, float] = {}
    by_k: dict[str, dict[str, float]] = {str(k): {} for k in ks}
    chosen: dict[str, int] = {}
    weights: dict[str, np.ndarray] = {}
    maps_a: dict[str, np.ndarray] = {}
    maps_b: dict[str, np.ndarray] = {}
    for name in names:
        c = generator.layers()[name].channels
        kmax = min(ks[-1], c)
        w = fit_fusion_weights(generator, images_a, images_b, [name], n_maps=kmax, tap=tap,
                               image_size=image_size, device=device,
                               batch_size=batch_size)[name]
        fx = FeatureExtractor(generator, layers=(name,), tap=tap, out_size=out_size,
                              image_size=image_size, device=device, batch_size=batch_size,
                              weights={name: w})
        ma, mb = fx.extract(images_a)[name], fx.extract(images_b)[name]
        best_k = None
        for k in (k for k in ks if k <= kmax):
            ev = _evaluate(fused_score_matrix(mb[:, :k], ma[:, :k]), tolerance)
            by_k[str(k)][name] = ev[0]
            if best_k is None or ev[0] > f1[name]:
                best_k, (f1[name], thr[name], r1[name]) = k, ev
        assert best_k is not None
        chosen[name], weights[name] = best_k, w[:, :best_k]
        maps_a[name], maps_b[name] = ma[:, 0], mb[:, 0]  # first map, for the figures
        logger.info("layer %-7s fitted, K=%d: max F1 %.4f  recall@1 %.4f", name, best_k,
                    f1[name], r1[name])
    ranked = sorted(names, key=lambda k: (-f1[k], list(names).index(k)))
    best = ranked[0]
    top = {ly: {"n_maps": chosen[ly], "weights": weights[ly].tolist(), "f1": f1[ly]}
           for ly in ranked[:combine]}
    res = LayerSelection(best, f1, thr, r1, tap, len(images_a), fusion="fitted",
                         n_maps=chosen[best], weights=weights[best].tolist(), f1_by_maps=by_k,
                         layers=top)
    return res, maps_a, maps_b


def _evaluate(scores: np.ndarray, tolerance: int) -> tuple[float, float, float]:
    """(max F1, its threshold, recall@1) of a (Q, D) score matrix, diagonal ground truth."""
    from ganloc.evaluation import metrics

    gt = metrics.gt_from_tolerance(scores.shape[0], scores.shape[1], tolerance)
    r = metrics.evaluate(scores, gt, protocol="single", ks=(1,))
    return float(r.max_f1), float(r.f1_threshold), float(r.recall_at_k[1])


def select_layer(
    generator: ResnetGenerator,
    images_a: Any,
    images_b: Any,
    *,
    layers: Optional[Sequence[str]] = None,
    tap: str = DEFAULT_TAP,
    tolerance: int = 0,
    out_size: SizeLike = 64,
    image_size: SizeLike = 256,
    labels: tuple[str, str] = ("A", "B"),
    out_dir: Optional[PathLike] = None,
    n_grid: int = 4,
    device: Optional[str] = None,
    batch_size: int = 8,
    progress: bool = True,
    fusion: str = "sum",
    n_maps: Sequence[int] = (1,),
    combine: int = 1,
) -> LayerSelection:
    """Rank the generator's layers by the max F1 of SSIM place matching (Fig. 5).

    Args:
        generator: G_AB (any ngf / n_blocks).
        images_a: Images of condition A (database), one per place: (N, H, W, 3) uint8 or a
            sequence of arrays / paths.
        images_b: The same N places under condition B (queries), same forms.
        layers: Layers to compare (default all: conv1-3, res1..resB, uconv1-3).
        tap: Tap point (``"conv"`` default, ``"norm"``, ``"relu"``).
        tolerance: A match within this many places of the true one counts as correct.
        out_size: Size the fused maps are compared at (64: the paper's conv3 size for every
            layer; ``None``: native sizes, slow for conv1 at 256 x 256).
        image_size: Network input size (256 as in the paper; ``None`` = as given).
        labels: Names of the two conditions for the figures.
        out_dir: Write ``layer_f1.png`` (Fig. 5 bar chart), ``fused_overview.png``
            (Fig. 3-like: images and every layer's fused map), ``fused_<layer>.png`` per
            layer and ``layer_selection.json`` there. ``None``: no files.
        n_grid: Places shown in the grids.
        device: Torch device (``None`` = auto).
        batch_size: Images per forward pass.
        progress: tqdm bars.
        fusion: ``"sum"``: Eq. 4's channel sum (the paper). ``"fitted"`` (beyond the paper):
            per layer, channel weights fitted on these same pairs
            (:func:`ganloc.features.fit_fusion_weights`), each candidate K of ``n_maps``
            scored, and the (layer, K) with the highest F1 wins.
        n_maps: Candidate numbers of fitted maps per image (``"fitted"`` only).
        combine: ``"fitted"``: also report the ``combine`` best layers (each with its own
            K and weights) in ``layers``, for features that average their scores.

    Returns:
        A :class:`LayerSelection` with ``best_layer`` and the per-layer F1.

    Raises:
        ShapeError: The sets differ in length or are empty.
        ParameterError: Unknown layer / tap, negative tolerance.
    """
    names = tuple(layers) if layers is not None else layer_names(generator)
    if isinstance(tolerance, bool) or not isinstance(tolerance, (int, np.integer)) or tolerance < 0:
        raise ParameterError(f"tolerance: must be an integer >= 0, got {tolerance!r}")
    n_a, n_b = len(images_a), len(images_b)
    if n_a == 0 or n_b == 0:
        raise ShapeError("images_a, images_b: both sets need images")
    if n_a != n_b:
        raise ShapeError(f"images_b: must pair images_a one to one ({n_a} images), got {n_b}")
    if n_a < 2:
        raise ShapeError("images_a: at least 2 places are needed to rank layers")
    fx = FeatureExtractor(
        generator,
        layers=names,
        tap=tap,
        out_size=out_size,
        image_size=image_size,
        device=device,
        batch_size=batch_size,
        progress=progress,
    )
    from ganloc.evaluation.ssim import score_matrix

    f1: dict[str, float] = {}
    thr: dict[str, float] = {}
    r1: dict[str, float] = {}
    if fusion == "sum":
        maps_a = fx.extract(images_a)
        maps_b = fx.extract(images_b)
        for name in names:
            s = score_matrix(maps_b[name], maps_a[name])
            f1[name], thr[name], r1[name] = _evaluate(s, int(tolerance))
            logger.info("layer %-7s max F1 %.4f  recall@1 %.4f", name, f1[name], r1[name])
        best = max(names, key=lambda k: (f1[k], -names.index(k)))
        res = LayerSelection(best, f1, thr, r1, tap, n_a)
    elif fusion == "fitted":
        if isinstance(combine, bool) or not isinstance(combine, int) or combine < 1:
            raise ParameterError(f"combine: must be an integer >= 1, got {combine!r}")
        res, maps_a, maps_b = _select_fitted(generator, images_a, images_b, names, n_maps,
                                             tap, out_size, image_size, device, batch_size,
                                             int(tolerance), combine)
    else:
        raise ParameterError(f"fusion: must be 'sum' or 'fitted', got {fusion!r}")
    best, f1 = res.best_layer, res.f1
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        res.out_dir = out
        res.raw_ssim_f1 = _raw_ssim_f1(images_a, images_b, maps_a[best].shape[-2:],
                                       int(tolerance))
        res.files["bar_chart"] = _bar_chart(res, out / "layer_f1.png", labels)
        k = min(n_grid, n_a)
        idx = np.linspace(0, n_a - 1, k).round().astype(int) if k > 1 else np.array([0])
        img_a = [_show_image(images_a[i]) for i in idx]
        img_b = [_show_image(images_b[i]) for i in idx]
        res.files["overview"] = _overview(
            names, maps_a, maps_b, img_a, img_b, idx, labels, out / "fused_overview.png"
        )
        for name in names:
            res.files[f"grid:{name}"] = _layer_grid(
                name,
                maps_a[name][idx],
                maps_b[name][idx],
                img_a,
                img_b,
                idx,
                labels,
                f1[name],
                out / f"fused_{name}.png",
            )
        jp = out / "layer_selection.json"
        res.files["json"] = jp
        jp.write_text(json.dumps(res.to_dict(), indent=2))
    logger.info("best layer: %s (F1 %.4f)", best, res.f1[best])
    return res


# ---------------------------------------------------------------------- figures
def _show_image(item: Any) -> np.ndarray:
    if hasattr(item, "detach"):  # a (3, H, W) tensor in [-1, 1]
        t = (item.detach().float().cpu().clamp(-1, 1) + 1) * 127.5
        arr: np.ndarray = t.byte().permute(1, 2, 0).numpy()
        return arr
    return as_rgb_uint8(item)


def _raw_ssim_f1(images_a: Any, images_b: Any, hw: tuple[int, ...], tolerance: int) -> float:
    """Max F1 of raw-pixel SSIM on the pairs: grayscale images at the maps' (h, w)."""
    import cv2

    from ganloc.evaluation.ssim import score_matrix

    def gray(items: Any) -> np.ndarray:
        return np.stack([cv2.resize(cv2.cvtColor(_show_image(it), cv2.COLOR_RGB2GRAY),
                                    (int(hw[1]), int(hw[0])), interpolation=cv2.INTER_AREA)
                         for it in items]).astype(np.float32)

    return _evaluate(score_matrix(gray(images_b), gray(images_a)), tolerance)[0]


def _bar_chart(res: LayerSelection, path: Path, labels: tuple[str, str]) -> Path:
    return viz.plot_layer_f1(res.f1, res.best_layer, f"F1 per layer, {labels[0]} vs {labels[1]} "
                             f"({res.n_places} places, tap={res.tap})", path,
                             reference=res.raw_ssim_f1)


def _overview(
    names: Sequence[str],
    maps_a: dict[str, np.ndarray],
    maps_b: dict[str, np.ndarray],
    img_a: list[np.ndarray],
    img_b: list[np.ndarray],
    idx: np.ndarray,
    labels: tuple[str, str],
    path: Path,
) -> Path:
    rows = []
    for j, i in enumerate(idx[:2]):
        rows.append((f"{labels[0]} #{i}", img_a[j], {n: maps_a[n][i] for n in names}))
        rows.append((f"{labels[1]} #{i}", img_b[j], {n: maps_b[n][i] for n in names}))
    return viz.plot_layer_overview(names, rows, path)


def _layer_grid(
    name: str,
    fa: np.ndarray,
    fb: np.ndarray,
    img_a: list[np.ndarray],
    img_b: list[np.ndarray],
    idx: np.ndarray,
    labels: tuple[str, str],
    f1: float,
    path: Path,
) -> Path:
    rows: list[tuple[str, Sequence[np.ndarray], bool]] = [
        (f"{labels[0]}", img_a, False),
        (f"{labels[0]} fused", list(fa), True),
        (f"{labels[1]}", img_b, False),
        (f"{labels[1]} fused", list(fb), True),
    ]
    return viz.plot_layer_grid(f"{name}: max F1 {f1:.3f}", [int(i) for i in idx], rows, path)
