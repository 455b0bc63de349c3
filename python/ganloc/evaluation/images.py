"""The image side of the pixel baselines: image checks, SeqSLAM's normalisations, SAD.

:func:`check_images` and :func:`image_stack` are the intake of SeqSLAM and of HOG + network
flow (:mod:`ganloc.evaluation.flow`); :func:`patch_normalize` (OpenSeqSLAM) and
:func:`local_contrast_normalize` (in place of OpenSeqSLAM2's ``localcontrast``) normalise
images, and :func:`sad_matrix` turns two stacks into the (Q, D) difference matrix that
:mod:`ganloc.evaluation.seqslam` enhances and searches (which re-exports the three public
functions).
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
from ganloc.exceptions import ParameterError, ShapeError, check_int, check_ndim

__all__ = ["check_images", "image_stack", "local_contrast_normalize", "patch_normalize",
           "sad_matrix"]


def image_stack(x: Any, name: str) -> npt.NDArray[Any]:
    """``x`` as an array of uint8 or float images, one (H, W) image as (1, H, W).

    The intake of every pixel baseline (SeqSLAM, HOG + network flow); the caller checks the
    number of dimensions and the value range.

    Raises:
        TypeError: Any other dtype.
    """
    a = np.asarray(x)
    if a.dtype != np.uint8 and a.dtype.kind != "f":
        raise TypeError(f"{name}: expected dtype uint8 or float, got {a.dtype}")
    if a.ndim == 2:
        a = a[None]
    return a


def check_images(x: Any, name: str) -> npt.NDArray[Any]:
    """(N, H, W) or (N, H, W, 3) array of images, uint8 or float in [0, 1].

    Raises:
        TypeError: Not an array of uint8 or float images, or the wrong number of
            dimensions. ShapeError: Other channels, or empty images. NonFiniteError,
            ParameterError: Float pixels that are not finite, or outside [0, 1].
    """
    if x is None or isinstance(x, (str, bytes)):
        raise TypeError(f"{name}: expected an image array, got {type(x).__name__}")
    a = image_stack(x, name)
    if a.ndim == 4 and a.shape[-1] == 1:
        a = a[..., 0]
    check_ndim(a, name, (3, 4), "(N, H, W[, 3])")
    if a.ndim == 4 and a.shape[-1] not in (3, 4):
        raise ShapeError(f"{name}: expected (N, H, W) or (N, H, W, 3) images, got shape {a.shape}")
    if a.shape[1] == 0 or a.shape[2] == 0:
        raise ShapeError(f"{name}: images must be at least 1 x 1 pixels, got shape {a.shape}")
    if a.dtype.kind == "f":
        if a.size and not np.isfinite(a).all():
            from ganloc.exceptions import NonFiniteError

            raise NonFiniteError(f"{name}: contains non-finite pixels")
        if a.size and (a.min() < 0.0 or a.max() > 1.0):
            raise ParameterError(f"{name}: float images must lie in [0, 1] (got "
                                 f"[{a.min():.3g}, {a.max():.3g}]); pass uint8 for 0..255")
    return a


def _round_half_away(z: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """MATLAB's ``round`` (halves away from zero), unlike NumPy's half-to-even."""
    return np.sign(z) * np.floor(np.abs(z) + 0.5)


def patch_normalize(images: npt.ArrayLike, patch_size: int = 8, mode: int = 1
                    ) -> npt.NDArray[np.uint8]:
    """OpenSeqSLAM's patch normalisation on non-overlapping square patches.

    mode 1 (default): ``127 + round((p - mean(p)) / std(p))`` with MATLAB's ``round`` and
    ``std`` (ddof = 1), saturated to 0..255 as MATLAB's uint8 assignment does. A flat patch
    (std = 0) becomes 127 (MATLAB's ``uint8(NaN)`` would give 0; pySeqSLAM gives NaN).
    mode 0: min-max stretch ``round(255 (p - min) / (max - min))``; a flat patch becomes 0.
    Partial patches at the right/bottom edge (when H or W is not a multiple of
    ``patch_size``) are normalised as patches of their own (OpenSeqSLAM leaves them raw).

    Args:
        images: (N, H, W) grayscale uint8 (0..255) or float (0..255 scale) images.
        patch_size: Patch side >= 1.
        mode: 1 or 0.

    Returns:
        (N, H, W) uint8.
    """
    s = check_int(patch_size, "patch_size", 1)
    if mode not in (0, 1):
        raise ParameterError(f"mode: must be 0 or 1, got {mode!r}")
    x = np.asarray(images, dtype=np.float64)
    if x.ndim == 2:
        x = x[None]
    check_ndim(x, "images", 3, "(N, H, W)")
    out = np.empty(x.shape, dtype=np.float64)
    _, h, w = x.shape
    for r0 in range(0, h, s):
        for c0 in range(0, w, s):
            p = x[:, r0:r0 + s, c0:c0 + s]
            n = p.shape[1] * p.shape[2]
            if mode == 1:
                mu = p.mean(axis=(1, 2), keepdims=True)
                sd = p.std(axis=(1, 2), ddof=1, keepdims=True) if n > 1 else np.zeros_like(mu)
                z = np.divide(p - mu, sd, out=np.zeros_like(p), where=sd > 0)
                out[:, r0:r0 + s, c0:c0 + s] = 127.0 + _round_half_away(z)
            else:
                lo = p.min(axis=(1, 2), keepdims=True)
                span = p.max(axis=(1, 2), keepdims=True) - lo
                f = np.divide(255.0, span, out=np.zeros_like(span), where=span > 0)
                out[:, r0:r0 + s, c0:c0 + s] = _round_half_away(f * (p - lo))
    return np.clip(out, 0, 255).astype(np.uint8)


def local_contrast_normalize(images: npt.ArrayLike, sigma: float = 2.0
                             ) -> npt.NDArray[np.float32]:
    """Gaussian local contrast normalisation ``(x - mu) / max(sd, mean(sd))`` per image.

    mu and sd are the Gaussian-weighted local mean and deviation (sigma in pixels,
    reflected borders). The divisor floor ``mean(sd)`` keeps flat regions (sd = 0) finite:
    a constant image becomes all zeros.

    Args:
        images: (N, H, W) grayscale images (any scale).
        sigma: Gaussian sigma > 0.

    Returns:
        (N, H, W) float32.
    """
    import cv2

    if not (np.isfinite(sigma) and sigma > 0):
        raise ParameterError(f"sigma: must be finite and > 0, got {sigma!r}")
    x = np.asarray(images, dtype=np.float32)
    if x.ndim == 2:
        x = x[None]
    out = np.empty_like(x)
    for i, img in enumerate(x):
        mu = cv2.GaussianBlur(img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
        var = cv2.GaussianBlur(img * img, (0, 0), sigma, borderType=cv2.BORDER_REFLECT) - mu * mu
        sd = np.sqrt(np.maximum(var, 0.0))
        floor = float(sd.mean())
        den = np.maximum(sd, floor)
        out[i] = np.divide(img - mu, den, out=np.zeros_like(img), where=den > 0)
    return out


def sad_matrix(q: npt.ArrayLike, db: npt.ArrayLike, *, threads: Optional[int] = None
               ) -> npt.NDArray[np.float32]:
    """Mean absolute difference between every query and database image, shape (Q, D).

    ``uint8`` images (OpenSeqSLAM's patch-normalised images) are summed exactly in integers;
    float images are converted to float32. Parallel, GIL released, thread-count invariant.

    Args:
        q: (Q, H, W) or one (H, W) image, uint8 or float.
        db: (D, H, W) images with the same (H, W) and dtype kind.
        threads: Worker threads; ``None`` = all cores.

    Returns:
        (Q, D) float32, lower = more similar.

    Raises:
        TypeError: Non-numeric dtype or wrong ndim. ShapeError: different (H, W).
        NonFiniteError: NaN/Inf pixels.
    """
    arrs = []
    for name, x in (("q", q), ("db", db)):
        a = np.asarray(x)
        if a.dtype.kind not in "uif" or a.dtype == np.bool_:
            raise TypeError(f"{name}: expected a uint8 or float array, got dtype {a.dtype}")
        check_ndim(a, name, (2, 3))
        if a.ndim == 2:
            a = a[None]
        arrs.append(a)
    qa, da = arrs
    if not (qa.dtype == np.uint8 and da.dtype == np.uint8):
        qa, da = qa.astype(np.float32, copy=False), da.astype(np.float32, copy=False)
    return _core.sad_matrix(qa, da, threads=threads)
