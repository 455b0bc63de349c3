"""PoseNet's inputs and targets: pose statistics, quaternions, network inputs, cached features.

:class:`FeatureCache` runs a frozen feature extractor once per image set (in memory and, if
asked, on disk), so training never recomputes maps.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Protocol, Union

import numpy as np
import torch
from tqdm.auto import tqdm

from ganloc._logging import logger
from ganloc.evaluation.pose import check_poses
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_ndim
from ganloc.utils.files import atomic_npy

__all__ = ["FeatureCache", "MapExtractor", "align_quaternions", "as_network_input",
           "fused_feature_fn", "pose_statistics"]

PathLike = Union[str, "os.PathLike[str]"]


# ---------------------------------------------------------------------------- statistics
def align_quaternions(q: Any, q_ref: Optional[Any] = None) -> tuple[np.ndarray, np.ndarray]:
    """Normalise quaternions and flip them into one hemisphere.

    ``q`` and ``-q`` are the same rotation; a regressor must see one of them. Each row is
    flipped so that ``<q, q_ref> >= 0``. Without ``q_ref`` the reference is the principal
    eigenvector of ``sum q q^T`` (the quaternion mean of Markley et al.), with ``qw >= 0``.

    Args:
        q: (N, 4) quaternions ``[qw, qx, qy, qz]``, non-zero.
        q_ref: Optional (4,) reference.

    Returns:
        ``(aligned (N, 4) float64 unit quaternions, q_ref (4,) unit)``.

    Raises:
        ShapeError: Wrong shapes. ParameterError: A zero-norm quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    check_ndim(q, "q", 2, "(N, 4)")
    if q.shape[1] != 4 or q.shape[0] == 0:
        raise ShapeError(f"q: expected (N, 4) quaternions, got {q.shape}")
    n = np.linalg.norm(q, axis=1, keepdims=True)
    if (n < 1e-8).any() or not np.isfinite(n).all():
        raise ParameterError("q: zero-norm or non-finite quaternion")
    q = q / n
    if q_ref is None:
        _, vecs = np.linalg.eigh(q.T @ q)
        ref = vecs[:, -1]
        if ref[0] < 0 or (ref[0] == 0 and ref[np.argmax(np.abs(ref))] < 0):
            ref = -ref
    else:
        ref = np.asarray(q_ref, dtype=np.float64).reshape(-1)
        if ref.shape != (4,) or not np.isfinite(ref).all() or np.linalg.norm(ref) < 1e-8:
            raise ParameterError(f"q_ref: expected a non-zero (4,) quaternion, got {ref}")
        ref = ref / np.linalg.norm(ref)
    sign = np.where(q @ ref < 0, -1.0, 1.0)[:, None]
    return q * sign, ref


def pose_statistics(poses: Any) -> dict[str, Any]:
    """Position normalisation and quaternion reference of a training set.

    Args:
        poses: (N, 7) training poses.

    Returns:
        ``{"pos_mean": (3,), "pos_scale": float, "q_ref": (4,)}``; ``pos_scale`` is the
        RMS distance to the mean divided by sqrt(3) (1 for a single pose).
    """
    p = check_poses(poses, "poses")
    mean = p[:, :3].mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((p[:, :3] - mean) ** 2, axis=1)) / 3.0))
    if not scale > 1e-9:
        scale = 1.0
    _, q_ref = align_quaternions(p[:, 3:])
    return {"pos_mean": mean, "pos_scale": scale, "q_ref": q_ref}


def as_network_input(x: Any, name: str = "inputs") -> torch.Tensor:
    """Convert images or feature maps to a float32 (N, C, H, W) CPU tensor.

    Accepted: (N, C, H, W) float arrays/tensors; (N, H, W) float maps (fused features;
    C = 1); (N, H, W, 3) uint8 RGB images (scaled to [0, 1]).

    Raises:
        TypeError: Not an array/tensor, or an unsupported dtype.
        ShapeError: Unsupported shape or N = 0.
        NonFiniteError: NaN/inf values.
    """
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu()
    elif isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    if t.dtype == torch.uint8:
        check_ndim(t, name, 4, "(N, H, W, 3) uint8")
        if t.shape[-1] != 3:
            raise ShapeError(f"{name}: uint8 input must be (N, H, W, 3) RGB, got {tuple(t.shape)}")
        t = t.permute(0, 3, 1, 2).float().div_(255.0)
    elif t.is_floating_point():
        check_ndim(t, name, (3, 4), "(N, H, W) or (N, C, H, W) float")
        if t.ndim == 3:
            t = t.unsqueeze(1)
        t = t.float()
    else:
        raise TypeError(f"{name}: expected float32 maps or uint8 RGB images, got {t.dtype}")
    if t.shape[0] == 0:
        raise ShapeError(f"{name}: no inputs (N = 0)")
    if not torch.isfinite(t).all():
        raise NonFiniteError(f"{name}: contains NaN or infinite values")
    return t.contiguous()


# ---------------------------------------------------------------------------- features
class FeatureCache:
    """Runs a (frozen) feature function once per image set and caches the maps.

    Maps are kept in memory by content hash of the images and, when ``cache_dir`` is
    given, saved as ``<cache_dir>/<key>-<sha1>.npy`` so later runs load them instead of
    recomputing. Training then sees fixed arrays: the extractor never runs per epoch.

    Args:
        fn: ``images (n, ...) -> maps (n, h, w)`` or ``(n, C, h, w)`` float32.
        key: Identifies the extractor (e.g. checkpoint name + layer); part of the
            file name and of the hash, so two extractors never share entries.
        cache_dir: Optional directory for ``.npy`` files.
        batch_size: Images per ``fn`` call.
        progress: Show a tqdm bar while extracting.

    Attributes:
        calls: Number of images passed to ``fn`` so far (for checking the cache works).
    """

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], key: str = "features", *,
                 cache_dir: Optional[PathLike] = None, batch_size: int = 16,
                 progress: bool = True) -> None:
        if not callable(fn):
            raise TypeError(f"fn: expected a callable, got {type(fn).__name__}")
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ParameterError(f"batch_size: expected a positive int, got {batch_size!r}")
        self.fn = fn
        self.key = "".join(c if c.isalnum() or c in "-_." else "_" for c in key) or "features"
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.batch_size = batch_size
        self.progress = progress
        self.calls = 0
        self._memory: dict[str, np.ndarray] = {}

    def _digest(self, images: np.ndarray) -> str:
        h = hashlib.sha1(self.key.encode())
        h.update(str((images.shape, images.dtype.str)).encode())
        h.update(np.ascontiguousarray(images).tobytes())
        return h.hexdigest()[:20]

    def __call__(self, images: Any) -> np.ndarray:
        """Maps of ``images`` (N, ...), computed at most once per distinct image set.

        Returns:
            float32 maps as returned by ``fn`` (N, h, w) or (N, C, h, w).

        Raises:
            TypeError: ``images`` is not an array. ShapeError: empty, or ``fn`` returned
                the wrong number of maps. NonFiniteError: ``fn`` returned NaN/inf.
        """
        if not isinstance(images, np.ndarray):
            raise TypeError(f"images: expected a numpy array, got {type(images).__name__}")
        check_ndim(images, "images", (3, 4), "(N, H, W[, C])")
        if images.shape[0] == 0:
            raise ShapeError(f"images: expected a non-empty (N, H, W[, C]) array, "
                             f"got {images.shape}")
        digest = self._digest(images)
        if digest in self._memory:
            return self._memory[digest]
        path = self.cache_dir / f"{self.key}-{digest}.npy" if self.cache_dir else None
        if path is not None and path.is_file():
            maps: np.ndarray = np.load(path)
            if maps.shape[0] == images.shape[0]:
                logger.info("features: loaded %d cached maps from %s", maps.shape[0], path)
                self._memory[digest] = maps
                return maps
            logger.warning("features: ignoring %s (holds %d maps, expected %d)", path,
                           maps.shape[0], images.shape[0])
        chunks = []
        starts = range(0, images.shape[0], self.batch_size)
        for s in tqdm(starts, desc=f"features[{self.key}]", disable=not self.progress,
                      leave=False):
            batch = images[s:s + self.batch_size]
            out = np.asarray(self.fn(batch), dtype=np.float32)
            self.calls += batch.shape[0]
            if out.shape[0] != batch.shape[0]:
                raise ShapeError(f"fn: returned {out.shape[0]} maps for {batch.shape[0]} images")
            chunks.append(out)
        maps = np.concatenate(chunks, axis=0)
        if not np.isfinite(maps).all():
            raise NonFiniteError(f"fn: feature maps of {self.key!r} contain NaN/inf")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            atomic_npy(path, maps)
        self._memory[digest] = maps
        return maps


class MapExtractor(Protocol):
    """What :func:`fused_feature_fn` needs: a :class:`ganloc.features.FeatureExtractor`."""

    def extract(self, images: np.ndarray) -> Mapping[str, np.ndarray]:
        """Layer name -> (n, h, w) float32 fused maps of ``images``."""


def fused_feature_fn(extractor: MapExtractor, layer: str = "conv3"
                     ) -> Callable[[np.ndarray], np.ndarray]:
    """Wrap a ``ganloc.features.FeatureExtractor`` as ``images -> (n, h, w)`` fused maps.

    Args:
        extractor: An object with ``extract(images) -> {layer: (n, h, w) float32}``.
        layer: The tapped layer ("conv3" in the paper).

    Raises:
        TypeError: ``extractor`` has no ``extract`` method.
    """
    if not callable(getattr(extractor, "extract", None)):
        raise TypeError(f"extractor: expected an object with .extract(images), "
                        f"got {type(extractor).__name__}")

    def fn(images: np.ndarray) -> np.ndarray:
        out = extractor.extract(images)
        if layer not in out:
            raise ParameterError(f"layer: {layer!r} not produced by the extractor "
                                 f"(has {sorted(out)})")
        return np.asarray(out[layer], dtype=np.float32)

    return fn
