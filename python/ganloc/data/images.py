"""Image files and sizes: reading RGB images, parsing ``size`` arguments, resizing.

Also :func:`name_list`, the loaders' parsing of condition-name arguments, and
:func:`text_lines`, their reading of line-per-entry text files.

A leaf module (OpenCV and NumPy only), shared by :class:`ganloc.data.Route`, its torch view
(:mod:`ganloc.data.torch_dataset`), the synthetic renderer and the feature extractor's
image inputs.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Union

import cv2
import numpy as np

from ganloc.exceptions import DatasetError, DatasetNotFoundError, GanlocValueError

__all__ = ["PathLike", "Size", "decode_image_file", "gray_images", "name_list", "read_rgb",
           "resize_image", "size_hw", "text_lines"]

PathLike = Union[str, "os.PathLike[str]"]
#: An image size argument: an int (square), ``(height, width)``, or None (keep the size).
Size = Union[int, tuple[int, int], None]


def read_rgb(path: PathLike) -> np.ndarray:
    """Read an image file as RGB uint8.

    Grayscale files are replicated to three channels; 16-bit files are scaled to 8 bits.

    Args:
        path: Image file.

    Returns:
        ``(H, W, 3)`` uint8 RGB array.

    Raises:
        DatasetNotFoundError: If the file does not exist.
        DatasetError: If the file cannot be decoded (unreadable, truncated, not an image).
    """
    return cv2.cvtColor(decode_image_file(path, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def decode_image_file(path: PathLike, flags: int) -> np.ndarray:
    """The image in file ``path`` as OpenCV decodes it with ``flags`` (``cv2.IMREAD_*``).

    Raises:
        DatasetNotFoundError: If the file does not exist.
        DatasetError: If the file cannot be decoded (unreadable, truncated, not an image).
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"image file not found: {p}")
    data = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(data, flags) if data.size else None
    if img is None:
        raise DatasetError(f"cannot decode image (unreadable or truncated): {p}")
    out: np.ndarray = img
    return out


def size_hw(size: Size, name: str = "size") -> tuple[int, int] | None:
    """``(height, width)`` of a :data:`Size` argument (None stays None).

    Raises:
        TypeError: Not an int, a pair of ints or None (bools are not ints here).
        GanlocValueError: A side below 1.
    """
    if size is None:
        return None
    if isinstance(size, (bool, np.bool_)):
        raise TypeError(f"{name}: expected int or (height, width), got bool")
    if isinstance(size, (int, np.integer)):
        hw = (int(size), int(size))
    elif isinstance(size, (tuple, list)) and len(size) == 2 and all(
            isinstance(s, (int, np.integer)) and not isinstance(s, bool) for s in size):
        hw = (int(size[0]), int(size[1]))
    else:
        raise TypeError(f"{name}: expected int or (height, width) of ints, got {size!r}")
    if hw[0] < 1 or hw[1] < 1:
        raise GanlocValueError(f"{name}: must be positive, got {size!r}")
    return hw


def resize_image(img: np.ndarray, size: Size) -> np.ndarray:
    """Resize an image to ``size`` (int = square, or ``(height, width)``).

    Area interpolation when shrinking, bilinear when enlarging.

    Args:
        img: ``(H, W)`` or ``(H, W, C)`` array.
        size: Target size, or None to return ``img`` unchanged.

    Returns:
        The resized array (same dtype).
    """
    hw = size_hw(size)
    if hw is None or img.shape[:2] == hw:
        return img
    shrink = hw[0] * hw[1] < img.shape[0] * img.shape[1]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
    return cv2.resize(img, (hw[1], hw[0]), interpolation=interp)


def gray_images(images: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, h, w) float32 in [0, 1], area-resampled grayscale.

    The input of the pixel baselines (raw-pixel SSIM, SeqSLAM) and of a map's sequence
    images.
    """
    out = np.empty((len(images), *hw), np.float32)
    for i, im in enumerate(images):
        g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
        out[i] = cv2.resize(g, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) / 255.0
    return out


def name_list(names: Union[str, Sequence[str]], arg: str, item: str) -> list[str]:
    """A loader's condition-name argument as a non-empty list (one name may be a str).

    Args:
        names: One name or a sequence of names.
        arg: The argument's name, for the message (e.g. ``"seasons"``).
        item: What one name is, for the message (e.g. ``"season"``).

    Raises:
        GanlocValueError: No name.
    """
    out = [names] if isinstance(names, str) else list(names)
    if not out:
        raise GanlocValueError(f"{arg}: at least one {item} is needed")
    return out


def text_lines(path: PathLike) -> Iterator[tuple[int, str]]:
    """The non-blank lines of a UTF-8 text file, stripped, with their 1-based line numbers."""
    with open(path, encoding="utf-8") as f:
        for ln, line in enumerate(f, 1):
            text = line.strip()
            if text:
                yield ln, text
