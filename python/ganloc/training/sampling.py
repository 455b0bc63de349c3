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

__all__ = ["DistributedUnpairedSampler", "UnpairedSampler", "augment", "center_view"]

_STREAM_COND, _STREAM_PERM_A, _STREAM_PERM_B, _STREAM_AUG, _STREAM_PERM_UNION = 11, 12, 13, 14, 16
_STREAM_PLACE = 17
_STREAM_PLACE_JITTER = 18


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


class _DecodedCache:
    """Least-recently-used store of decoded images read from paths (bounded in bytes)."""

    def __init__(self, cache_mb: float, reader: Optional[Callable[[Any], np.ndarray]]) -> None:
        self._reader = reader
        self._items: OrderedDict[tuple[Any, ...], np.ndarray] = OrderedDict()
        self._bytes = 0
        self._limit = int(cache_mb * 2**20)

    def get(self, key: tuple[Any, ...], item: Any) -> np.ndarray:
        """The decoded (H, W, 3) uint8 image of path ``item``, cached under ``key``."""
        img = self._items.get(key)
        if img is None:
            img = as_rgb_uint8(
                self._reader(item) if self._reader is not None else item, f"image {item}"
            )
            self._items[key] = img
            self._bytes += img.nbytes
            while self._bytes > self._limit and len(self._items) > 1:
                _, old = self._items.popitem(last=False)
                self._bytes -= old.nbytes
        else:
            self._items.move_to_end(key)
        return img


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
        self._cache = _DecodedCache(cache_mb, reader)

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
        return self._cache.get((domain, cond, idx), item)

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
        return self.batch_of_picks(range(iteration * batch_size, (iteration + 1) * batch_size),
                                   preprocess, image_size, load_size, flip)

    def batch_of_picks(
        self,
        picks: Sequence[int],
        preprocess: str,
        image_size: int,
        load_size: int,
        flip: bool,
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """The augmented A and B images of the global picks ``picks``, and A's conditions."""
        out_a, out_b, conds = [], [], []
        for p in picks:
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


class DistributedUnpairedSampler:
    """The DistributedSampler of the counter-based :class:`UnpairedSampler`: one rank's share.

    With ``world_size`` W ranks of ``batch_size`` b images each, global iteration ``t``
    consumes the global picks ``[t W b, (t + 1) W b)`` and rank ``r`` takes
    ``[t W b + r b, t W b + (r + 1) b)``. Since the image and the augmentation of a pick
    depend only on (seed, pick), the W ranks together see exactly the batch of W b images
    that one process with ``batch_size = W b`` sees at iteration ``t``; a resume at any
    iteration continues the same stream.

    Args:
        sampler: The sampler every rank builds identically (same images, same seed).
        rank: This process's rank, ``0 <= rank < world_size``.
        world_size: Number of ranks.

    Example:
        >>> shard = DistributedUnpairedSampler(sampler, rank=1, world_size=2)  # doctest: +SKIP
        >>> a, b, conds = shard.batch(0, 1, "resize_and_crop", 32, 36, True)   # doctest: +SKIP
    """

    def __init__(self, sampler: UnpairedSampler, rank: int, world_size: int) -> None:
        if world_size < 1 or not 0 <= rank < world_size:
            raise ParameterError(f"rank {rank} / world_size {world_size}: need "
                                 f"0 <= rank < world_size")
        self.sampler = sampler
        self.rank = int(rank)
        self.world_size = int(world_size)

    def picks(self, iteration: int, batch_size: int) -> range:
        """This rank's global pick numbers at ``iteration`` for a per-rank ``batch_size``."""
        first = (iteration * self.world_size + self.rank) * batch_size
        return range(first, first + batch_size)

    def global_conditions(self, iteration: int, batch_size: int) -> list[str]:
        """The A conditions of the whole global batch of ``iteration`` (no image decoded)."""
        s = self.sampler
        n = self.world_size * batch_size
        return [s.conditions[s.pick_a(p)[0]] for p in range(iteration * n, (iteration + 1) * n)]

    def batch(
        self,
        iteration: int,
        batch_size: int,
        preprocess: str,
        image_size: int,
        load_size: int,
        flip: bool,
    ) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """This rank's (b, S, S, 3) uint8 A and B images of ``iteration``, and A's conditions."""
        return self.sampler.batch_of_picks(self.picks(iteration, batch_size), preprocess,
                                           image_size, load_size, flip)


class PlaceSampler:
    """Batches of places seen under two conditions: the pairs of the place-contrastive term.

    The CycleGAN itself is unpaired; the place term (``lambda_place``, beyond the paper)
    uses what a multi-condition route also has: the same places under every condition.
    At iteration ``t`` the sampler draws ``k`` distinct places and, for each, two distinct
    conditions in random order, from ``numpy.random.default_rng([seed, 17, t])`` only, so a
    resumed run draws exactly what an uninterrupted one does.

    Args:
        places: Condition -> images aligned by place: item ``i`` of every condition shows
            place ``i`` ((H, W, 3) uint8 arrays or paths, or an (N, H, W, 3) array).
            At least 2 conditions of the same length, at least 2 places.
        seed: Seed of the draws.
        cache_mb: Bytes of decoded path images kept in memory.
        reader: Optional function path -> (H, W, 3) uint8 RGB.

    Raises:
        ParameterError: Fewer than 2 conditions or places, or conditions of different
            lengths (named).
    """

    def __init__(
        self,
        places: Mapping[str, Any],
        seed: int = 0,
        cache_mb: float = 256.0,
        reader: Optional[Callable[[Any], np.ndarray]] = None,
    ) -> None:
        if not isinstance(places, Mapping):
            raise TypeError(
                f"places: expected a mapping condition -> images, got {type(places).__name__}"
            )
        if len(places) < 2:
            raise ParameterError(
                f"places: the place term needs at least 2 conditions, got {list(places)}"
            )
        self.conditions: tuple[str, ...] = tuple(places)
        self.items = [_as_items(places[c], f"places[{c!r}]") for c in self.conditions]
        sizes = {c: len(it) for c, it in zip(self.conditions, self.items)}
        if len(set(sizes.values())) != 1:
            raise ParameterError(
                f"places: every condition must list the same places in the same order, got "
                f"{sizes} images"
            )
        self.n_places = len(self.items[0])
        if self.n_places < 2:
            raise ParameterError("places: at least 2 places are needed")
        self.seed = int(seed)
        self._cache = _DecodedCache(cache_mb, reader)

    def image(self, cond: int, idx: int) -> np.ndarray:
        """Decoded (H, W, 3) uint8 image of place ``idx`` under condition ``cond``."""
        item = self.items[cond][idx]
        if isinstance(item, np.ndarray):
            return as_rgb_uint8(item, f"places[{self.conditions[cond]!r}][{idx}]")
        return self._cache.get((cond, idx), item)

    def draw(self, iteration: int, k: int) -> list[tuple[int, int, int]]:
        """The ``(place, condition 1, condition 2)`` triples of ``iteration``.

        ``min(k, n_places)`` distinct places, each with two distinct conditions.
        """
        rng = np.random.default_rng([self.seed, _STREAM_PLACE, iteration])
        idx = rng.choice(self.n_places, size=min(k, self.n_places), replace=False)
        out = []
        for i in idx:
            c1, c2 = rng.choice(len(self.conditions), size=2, replace=False)
            out.append((int(i), int(c1), int(c2)))
        return out

    def batch(self, iteration: int, k: int, jitter: float = 0.0
              ) -> tuple[np.ndarray, np.ndarray]:
        """(K, H, W, 3) uint8 images of the places of ``iteration``: two views each.

        Args:
            iteration: The stream of the draw (the same iteration gives the same batch).
            k: Places (capped at the places there are).
            jitter: Probability in [0, 1] that a view is replaced by a photometric copy of
                itself (:func:`ganloc.data.augment.photometric_copies`: gamma, brightness,
                contrast, colour balance, blur, noise), drawn independently per view from
                the iteration's stream.

        Raises:
            ShapeError: The images of one batch differ in size.
            ParameterError: ``jitter`` is not a number in [0, 1].
        """
        if isinstance(jitter, bool) or not isinstance(jitter, (int, float)) \
                or not 0 <= jitter <= 1:
            raise ParameterError(f"jitter: expected a probability in [0, 1], got {jitter!r}")
        picks = self.draw(iteration, k)
        a = [self.image(c1, i) for i, c1, _ in picks]
        b = [self.image(c2, i) for i, _, c2 in picks]
        try:
            va, vb = np.stack(a), np.stack(b)
        except ValueError as e:
            raise ShapeError(
                f"places: images of one batch differ in size ({e}); give images of one size"
            ) from e
        if jitter > 0:
            from ganloc.data.augment import photometric_copies

            views = np.concatenate([va, vb])
            rng = np.random.default_rng([self.seed, _STREAM_PLACE_JITTER, iteration])
            pick = np.flatnonzero(rng.random(len(views)) < jitter)
            if len(pick):
                views[pick] = photometric_copies(views[pick], 1,
                                                 seed=int(rng.integers(2 ** 31)))
            va, vb = views[:len(va)], views[len(va):]
        return va, vb
