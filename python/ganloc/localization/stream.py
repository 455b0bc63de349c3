"""Causal sequence localization for a live camera (:meth:`Localizer.stream`).

Each frame's difference row against the map joins the last ``ds`` rows, SeqSLAM's trajectory
search over the frames seen so far (never a later one) picks the place, and the localizer
verifies and refines it (:mod:`ganloc.localization.localizer`).
"""

from __future__ import annotations

import collections
import dataclasses
from typing import TYPE_CHECKING, Any, Iterable, Optional, Sequence

import numpy as np

from ganloc.exceptions import ParameterError, check_int
from ganloc.localization.map import check_images, sequence_images

if TYPE_CHECKING:
    from ganloc.localization.localizer import Localization, Localizer

__all__ = ["LocalizationStream"]


def _check_stream_args(*, ds: Any, vmin: Any, vmax: Any, r_window: Any, contrast_window: Any,
                       pixel_weight: Any) -> None:
    """The :class:`LocalizationStream` arguments' rules, naming the argument."""
    from ganloc.evaluation.seqslam import seqslam_velocities

    check_int(ds, "ds", 0, 10**5)
    check_int(r_window, "r_window", 0)
    check_int(contrast_window, "contrast_window", 1)
    if not (isinstance(pixel_weight, (int, float)) and not isinstance(pixel_weight, bool)
            and 0.0 <= pixel_weight <= 1.0):
        raise ParameterError(f"pixel_weight: must be in [0, 1], got {pixel_weight!r}")
    if int(ds) > 0:
        seqslam_velocities(int(ds), vmin, vmax)



class LocalizationStream:
    """Causal sequence localization: one :meth:`update` per new camera frame.

    Each frame's difference row against the map (``1 - fused-map SSIM``, averaged with the
    SeqSLAM patch-normalised pixel difference by ``pixel_weight``), each term
    contrast-enhanced along the map as SeqSLAM does, is kept for the last ``ds + 1``
    frames; SeqSLAM's trajectory search with a **causal** window (frames ``t - ds .. t``,
    never a later one; shorter at the start) picks the frame's place
    (:func:`ganloc.evaluation.seqslam.seqslam_search_last`, in Rust). The place and the
    frame's single-image candidates are then verified by PnP as in
    :meth:`Localizer.localize`. A frame's result depends on it and the frames before it
    only, and costs O(D) per frame.

    Args:
        localizer: The :class:`Localizer`.
        ds: Sequence length (frames before the current one).
        vmin: Slowest velocity (map frames per query frame).
        vmax: Fastest velocity.
        r_window: Exclusion window of the uniqueness ratio.
        contrast_window: SeqSLAM's contrast-enhancement window R along the map.
        pixel_weight: Weight of the pixel term (0 = fused maps only, 1 = pixels only).
    """

    def __init__(self, localizer: Localizer, *, ds: int = 10, vmin: float = 0.8,
                 vmax: float = 1.2, r_window: int = 10, contrast_window: int = 10,
                 pixel_weight: float = 0.5) -> None:
        from ganloc.evaluation.seqslam import seqslam_velocities

        self.localizer = localizer
        _check_stream_args(ds=ds, vmin=vmin, vmax=vmax, r_window=r_window,
                           contrast_window=contrast_window, pixel_weight=pixel_weight)
        self.ds, self.r_window = int(ds), int(r_window)
        self.contrast_window = int(contrast_window)
        self.pixel_weight = float(pixel_weight)
        self.velocities = seqslam_velocities(self.ds, vmin, vmax) if self.ds > 0 else [1.0]
        self._rows: collections.deque[np.ndarray] = collections.deque(maxlen=self.ds + 1)
        self.frames = 0

    def _row(self, image: np.ndarray, fused: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from ganloc.evaluation.seqslam import enhance_contrast, sad_matrix

        m = self.localizer.map
        s = self.localizer.score(fused, None)[0]
        row = np.zeros(len(m), np.float32)
        if self.pixel_weight < 1.0:
            row += (1.0 - self.pixel_weight) * enhance_contrast(
                (1.0 - s)[None].astype(np.float32), self.contrast_window)[0]
        if self.pixel_weight > 0.0:
            q = sequence_images(image[None], m.manifest.get("sequence_preset", "openseqslam"))
            sad = sad_matrix(q, np.asarray(m.sequence), threads=self.localizer.threads)
            row += self.pixel_weight * enhance_contrast(np.asarray(sad, np.float32),
                                                        self.contrast_window)[0]
        return row, s

    def update(self, image: Any, name: Optional[str] = None) -> Localization:
        """Add the next frame and localize it from it and the frames before it.

        Args:
            image: (H, W, 3) uint8 RGB of the map's size.
            name: Its name.

        Returns:
            The frame's :class:`Localization` (``place`` = the sequence's match, unless
            PnP verified another candidate).
        """
        from ganloc.evaluation.seqslam import seqslam_search_last

        loc = self.localizer
        a = check_images(image, loc.map.image_size, "image")
        fused = loc.features.extract(a)
        row, s = self._row(a[0], fused)
        self._rows.append(row)
        self.frames += 1
        step = seqslam_search_last(np.stack(self._rows), ds=self.ds,
                                   velocities=self.velocities, r_window=self.r_window,
                                   threads=loc.threads)
        place = int(step.best_index)
        order = np.argsort(-s, kind="stable")[:loc.top_k]
        res = loc._resolve(name, a[0], order.astype(np.int64), s[order].astype(np.float32),
                           place=place, place_score=float(s[place]))
        if res.method != "pnp":
            conf = 0.5 * float(np.clip(1.0 - step.ratio, 0.0, 1.0))
            res = dataclasses.replace(res, inliers=0, confidence=conf)
        return res

    def run(self, images: Iterable[Any], names: Optional[Sequence[str]] = None,
            progress: bool = False) -> list[Localization]:
        """:meth:`update` for each image in order."""
        it: Any = images
        if progress:
            from tqdm.auto import tqdm
            it = tqdm(images, desc="stream", unit="img")
        return [self.update(im, None if names is None else str(names[i]))
                for i, im in enumerate(it)]


