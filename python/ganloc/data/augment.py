"""Photometric augmentation of image batches (pose-regression training).

A regressor trained on one route's images learns their appearance along with the
geometry; :func:`photometric_copies` adds copies of every training image whose global
appearance is changed (gamma, brightness, contrast, colour balance, blur, sensor noise)
while the scene geometry, and so the pose label, stays the same. The copies are made in
image space, so fused-feature regressors see them through the frozen encoder exactly as
RGB regressors see them.
"""

from __future__ import annotations

import numpy as np

from ganloc.exceptions import ShapeError, check_int, check_ndim

__all__ = ["photometric_copies"]


def photometric_copies(images: np.ndarray, copies: int, seed: int = 0) -> np.ndarray:
    """``copies`` photometrically jittered versions of every image.

    Per image and copy, independently: gamma ``exp(U(-0.6, 0.6))``, brightness gain
    ``U(0.35, 1.2)``, contrast ``U(0.5, 1.2)`` around the image mean, per-channel colour
    gains ``U(0.8, 1.2)``, a Gaussian blur (sigma ``U(0.5, 1.5)``) with probability 1/2,
    and Gaussian noise (sigma ``U(0, 0.05)`` of the range).

    Args:
        images: (N, H, W, 3) uint8 RGB images.
        copies: Copies per image (>= 0).
        seed: Seed of the random draws (the same seed gives the same copies).

    Returns:
        (copies * N, H, W, 3) uint8: copy ``k`` of image ``i`` at row ``k * N + i``.

    Raises:
        TypeError: ``images`` is not a uint8 array; ``copies`` is not an int.
        DimensionError: ``images`` is not 4-D (a TypeError and a ShapeError).
        ShapeError: ``images`` is not (N, H, W, 3).
        ParameterError: ``copies`` < 0.
    """
    import cv2

    if not isinstance(images, np.ndarray) or images.dtype != np.uint8:
        raise TypeError(f"images: expected a uint8 numpy array, got "
                        f"{getattr(images, 'dtype', type(images).__name__)}")
    check_ndim(images, "images", 4, "(N, H, W, 3)")
    if images.shape[3] != 3:
        raise ShapeError(f"images: expected (N, H, W, 3), got {images.shape}")
    copies = check_int(copies, "copies", 0)
    n = images.shape[0]
    rng = np.random.default_rng(seed)
    x = np.broadcast_to(images.astype(np.float32) / 255.0,
                        (copies, *images.shape)).reshape(copies * n, *images.shape[1:])
    m = copies * n
    shape = (m, 1, 1, 1)
    x = x ** np.exp(rng.uniform(-0.6, 0.6, shape)).astype(np.float32)
    mean = x.mean(axis=(1, 2, 3), keepdims=True)
    x = (x - mean) * rng.uniform(0.5, 1.2, shape).astype(np.float32) + mean
    x = x * rng.uniform(0.35, 1.2, shape).astype(np.float32)
    x = x * rng.uniform(0.8, 1.2, (m, 1, 1, 3)).astype(np.float32)
    blur = rng.random(m) < 0.5
    sigmas = rng.uniform(0.5, 1.5, m)
    for i in np.flatnonzero(blur):
        x[i] = cv2.GaussianBlur(x[i], (0, 0), float(sigmas[i]))
    x = x + rng.normal(0.0, 1.0, x.shape).astype(np.float32) \
        * rng.uniform(0.0, 0.05, shape).astype(np.float32)
    out: np.ndarray = np.clip(np.rint(x * 255.0), 0, 255).astype(np.uint8)
    return out
