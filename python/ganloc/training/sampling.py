"""Unpaired, balanced multi-condition sampling and CycleGAN's augmentation.

Domain A is the union of M conditions (paper section III-A: e.g. summer, fall, winter),
domain B one condition (spring). Every random choice is drawn from a counter-based stream
``numpy.random.default_rng([seed, stream, counter...])``: the image used at pick ``p`` and
its crop/flip depend only on (seed, p), never on what ran before. A resumed run therefore
sees exactly the images an uninterrupted one would, with no sampler state to save.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from ganloc.exceptions import ParameterError, ShapeError, check_ndim
from ganloc.features.images import ImageLike, as_rgb_uint8

__all__ = ["UnpairedSampler", "augment", "center_view"]

_STREAM_COND, _STREAM_PERM_A, _STREAM_PERM_B, _STREAM_AUG, _STREAM_PERM_UNION = 11, 12, 13, 14, 16


def _resize(img: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    import cv2

    if img.shape[:2] == hw:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > hw[0] and img.shape[1] > hw[1] else cv2.INTER_CUBIC
    return cv2.resize(img, (hw[1], hw[0]), interpolation=interp)


def augment(
    img: np.ndarray,
    rng: np.random.Generator,
    preprocess: str,
    image_size: int,
    load_size: int,
    flip: bool,
) -> np.ndarray:
    """CycleGAN's training transform of one (H, W, 3) uint8 image.

    Args:
        img: The image.
        rng: Draws the crop offsets and the flip.
        preprocess: ``"resize_and_crop"``, ``"resize"``, ``"crop"`` or ``"none"``.
        image_size: Crop side.
        load_size: Resize side before cropping.
        flip: Random horizontal flip with probability 1/2.

    Returns:
        (image_size, image_size, 3) uint8 (``"none"``: the input size).
    """
    if preprocess == "resize_and_crop":
        img = _resize(img, (load_size, load_size))
    elif preprocess == "resize":
        img = _resize(img, (image_size, image_size))
    if preprocess in ("resize_and_crop", "crop"):
        h, w = img.shape[:2]
        if h < image_size or w < image_size:
            raise ShapeError(
                f"image of size {h}x{w} is smaller than the crop {image_size} "
                f"(use preprocess='resize_and_crop')"
            )
        y = int(rng.integers(0, h - image_size + 1))
        x = int(rng.integers(0, w - image_size + 1))
        img = img[y : y + image_size, x : x + image_size]
    if preprocess == "none" and (img.shape[0] % 4 or img.shape[1] % 4):
        raise ShapeError(
            f"preprocess='none' needs sides that are multiples of 4, got {img.shape[:2]}"
        )
    if flip and rng.random() < 0.5:
        img = img[:, ::-1]
    return np.ascontiguousarray(img)


def center_view(img: np.ndarray, image_size: int, preprocess: str) -> np.ndarray:
    """The deterministic (test-time) view of an image: resized to ``image_size`` square."""
    if preprocess == "none":
        return img
    return np.ascontiguousarray(_resize(img, (image_size, image_size)))


def _as_items(x: Any, name: str) -> Any:
    if isinstance(x, np.ndarray):
        check_ndim(x, name, 4, "(N, H, W, 3)")
        if x.shape[-1] not in (1, 3):
            raise ShapeError(
                f"{name}: an array of images must have shape (N, H, W, 3), got {x.shape}"
            )
        if x.dtype != np.uint8:
            raise TypeError(f"{name}: expected dtype uint8, got {x.dtype}")
        items: Any = x
    elif isinstance(x, (str, bytes, os.PathLike)) or not isinstance(x, Sequence):
        raise TypeError(
            f"{name}: expected a sequence of (H, W, 3) uint8 arrays or image paths, "
            f"got {type(x).__name__}"
        )
    else:
        items = x
        for i, it in enumerate(items):
            if isinstance(it, (str, os.PathLike)):
                if not os.path.isfile(it):
                    raise FileNotFoundError(f"{name}[{i}]: image not found: {it}")
            elif isinstance(it, np.ndarray):
                if it.dtype != np.uint8:
                    raise TypeError(f"{name}[{i}]: expected dtype uint8, got {it.dtype}")
            else:
                raise TypeError(
                    f"{name}[{i}]: expected an (H, W, 3) uint8 array or a path, "
                    f"got {type(it).__name__}"
                )
    if len(items) == 0:
        raise ParameterError(f"{name}: no images")
    return items


class UnpairedSampler:
    """Draws training batches: balanced over A's conditions, uniform over B.

    Sampling is "epoch-wise without replacement" inside each condition: the images of a
    condition are visited in a fresh random order each time it has been exhausted. With
    ``balanced=True`` the k-th block of M A-picks contains every condition once (random
    order), so conditions of different sizes are seen equally often.

    Args:
        domain_a: Condition name -> images ((H, W, 3) uint8 arrays or paths, or an
            (N, H, W, 3) array).
        domain_b: Images of domain B.
        seed: Seed of all streams.
        balanced: Balanced per-condition sampling (else uniform over the union).
        cache_mb: Decoded images kept in memory (LRU), for path inputs.
        reader: Function path -> (H, W, 3) uint8 RGB used for path inputs (default: OpenCV
            decoding; e.g. ``route.load_image``-style demosaicing readers for RobotCar).
    """

    def __init__(
        self,
        domain_a: Mapping[str, Any],
        domain_b: Any,
        seed: int = 0,
        balanced: bool = True,
        cache_mb: float = 512.0,
        reader: Optional[Callable[[Any], np.ndarray]] = None,
    ) -> None:
        self._reader = reader
        if not isinstance(domain_a, Mapping):
            raise TypeError(
                f"domain_a: expected a mapping condition -> images, got {type(domain_a).__name__}"
            )
        if len(domain_a) == 0:
            raise ParameterError("domain_a: at least one condition is needed")
        self.conditions: tuple[str, ...] = tuple(domain_a)
        for c in self.conditions:
            if not isinstance(c, str):
                raise TypeError(f"domain_a: condition names must be str, got {c!r}")
        self.a: list[Sequence[ImageLike]] = [
            _as_items(domain_a[c], f"domain_a[{c!r}]") for c in self.conditions
        ]
        self.b: Sequence[ImageLike] = _as_items(domain_b, "domain_b")
        self.seed = int(seed)
        self.balanced = bool(balanced)
        self._union = [(ci, j) for ci, items in enumerate(self.a) for j in range(len(items))]
        self._perms: OrderedDict[tuple[int, ...], np.ndarray] = OrderedDict()
        self._cache: OrderedDict[tuple[str, int, int], np.ndarray] = OrderedDict()
        self._cache_bytes = 0
        self._cache_limit = int(cache_mb * 2**20)

    @property
    def sizes(self) -> dict[str, int]:
        """Images per A condition, plus ``"B"``."""
        return {**{c: len(a) for c, a in zip(self.conditions, self.a)}, "B": len(self.b)}

    def _perm(self, stream: int, key: int, epoch: int, n: int) -> np.ndarray:
        k = (stream, key, epoch)
        p = self._perms.get(k)
        if p is None:
            p = np.random.default_rng([self.seed, stream, key, epoch]).permutation(n)
            self._perms[k] = p
            if len(self._perms) > 4 * (len(self.a) + 2):
                self._perms.popitem(last=False)
        return p

    def pick_a(self, p: int) -> tuple[int, int]:
        """(condition index, image index) of the ``p``-th A pick."""
        m = len(self.a)
        if self.balanced:
            block, pos = divmod(p, m)
            order = (
                np.random.default_rng([self.seed, _STREAM_COND, block]).permutation(m)
                if m > 1
                else [0]
            )
            c = int(order[pos])
            n = len(self.a[c])
            epoch, k = divmod(block, n)
            return c, int(self._perm(_STREAM_PERM_A, c, epoch, n)[k])
        n = len(self._union)
        epoch, k = divmod(p, n)
        return self._union[int(self._perm(_STREAM_PERM_UNION, 0, epoch, n)[k])]

    def pick_b(self, p: int) -> int:
        """Image index of the ``p``-th B pick."""
        n = len(self.b)
        epoch, k = divmod(p, n)
        return int(self._perm(_STREAM_PERM_B, 0, epoch, n)[k])

    def image(self, domain: str, cond: int, idx: int) -> np.ndarray:
        """Decoded (H, W, 3) uint8 image ``idx`` of A condition ``cond`` (or of B)."""
        items = self.b if domain == "B" else self.a[cond]
        item = items[idx]
        if isinstance(item, np.ndarray):
            name = (
                f"domain_b[{idx}]"
                if domain == "B"
                else f"domain_a[{self.conditions[cond]!r}][{idx}]"
            )
            return as_rgb_uint8(item, name)
        key = (domain, cond, idx)
        img = self._cache.get(key)
        if img is None:
            img = as_rgb_uint8(
                self._reader(item) if self._reader is not None else item, f"image {item}"
            )
            self._cache[key] = img
            self._cache_bytes += img.nbytes
            while self._cache_bytes > self._cache_limit and len(self._cache) > 1:
                _, old = self._cache.popitem(last=False)
                self._cache_bytes -= old.nbytes
        else:
            self._cache.move_to_end(key)
        return img

    def batch(
        self,
        iteration: int,
        batch_size: int,
        preprocess: str,
        image_size: int,
        load_size: int,
        flip: bool,
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """The augmented (N, S, S, 3) uint8 A and B batches of ``iteration``, and A's conditions."""
        out_a, out_b, conds = [], [], []
        for i in range(batch_size):
            p = iteration * batch_size + i
            c, ia = self.pick_a(p)
            ib = self.pick_b(p)
            rng_a = np.random.default_rng([self.seed, _STREAM_AUG, p, 0])
            rng_b = np.random.default_rng([self.seed, _STREAM_AUG, p, 1])
            out_a.append(
                augment(self.image("A", c, ia), rng_a, preprocess, image_size, load_size, flip)
            )
            out_b.append(
                augment(self.image("B", 0, ib), rng_b, preprocess, image_size, load_size, flip)
            )
            conds.append(self.conditions[c])
        try:
            return np.stack(out_a), np.stack(out_b), conds
        except ValueError as e:
            raise ShapeError(
                f"images of one batch differ in size ({e}); use a resizing preprocess"
            ) from e
