"""Image inputs of the networks, shared by the feature extractor and the CycleGAN trainer."""

from __future__ import annotations

import os
from typing import Any, Union

import numpy as np
import torch
import torch.nn.functional as F

from ganloc.data.images import read_rgb
from ganloc.exceptions import ShapeError, check_ndim

__all__ = ["ImageLike", "as_rgb_uint8", "resize_input", "to_network_input"]

ImageLike = Union[np.ndarray, str, "os.PathLike[str]"]


def as_rgb_uint8(img: Any, name: str = "image") -> np.ndarray:
    """Return ``img`` (path, or (H, W, 3) / (H, W) uint8 array) as (H, W, 3) uint8 RGB.

    Raises:
        TypeError: Not a path or uint8 array.
        ShapeError: Not (H, W), (H, W, 1) or (H, W, 3).
    """
    if isinstance(img, (str, os.PathLike)):
        return read_rgb(img)
    if not isinstance(img, np.ndarray):
        raise TypeError(
            f"{name}: expected an (H, W, 3) uint8 array or an image path, got {type(img).__name__}"
        )
    if img.dtype != np.uint8:
        raise TypeError(f"{name}: expected dtype uint8, got {img.dtype}")
    check_ndim(img, name, (2, 3), "(H, W[, 3])")
    if img.ndim == 2:
        img = img[:, :, None]
    if img.shape[2] not in (1, 3) or img.shape[0] < 1 or img.shape[1] < 1:
        raise ShapeError(f"{name}: expected shape (H, W, 3), got {img.shape}")
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    out: np.ndarray = img
    return out


def to_network_input(batch: np.ndarray, device: torch.device) -> torch.Tensor:
    """(N, H, W, 3) uint8 -> (N, 3, H, W) float32 in [-1, 1] on ``device`` (CycleGAN's range)."""
    t = torch.from_numpy(np.ascontiguousarray(batch)).to(device, non_blocking=True)
    return t.permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)


def resize_input(x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(N, 3, H, W) network input in [-1, 1] resized to ``size`` (bicubic, antialiased).

    The resize of :class:`ganloc.features.FeatureExtractor`; the input is returned as it is
    when it already has that size.
    """
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(
        x, size=size, mode="bicubic", align_corners=False, antialias=True
    ).clamp_(-1.0, 1.0)
