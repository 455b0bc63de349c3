"""The :class:`Route` abstraction: the same route traversed under several conditions.

A :class:`Route` holds, per condition (season, weather, run, ...), an ordered list of image
files, plus what ground truth needs:

* ``places``: an integer place id per image. For time-synchronised datasets (Nordland,
  Virtual KITTI, the synthetic route, plain folders with equal counts) the place id is the
  frame index, so image ``i`` of every condition is the same place. Ground truth in
  ``gt_mode="place"``: query ``i`` matches database ``j`` when
  ``|place_db[j] - place_q[i]| <= tolerance`` (tolerance in frames).
* ``positions``: ``(N, 3)`` metres per image (from the poses when there are poses). Ground
  truth in ``gt_mode="position"``: match when the Euclidean distance is ``<= tolerance`` metres.
* explicit per-query positive lists (VPR-Bench's ``*_gt.npy``): ``gt_mode="explicit"``.
* optional 6-DoF poses ``(N, 7)`` float64, camera-to-world ``[x, y, z, qw, qx, qy, qz]``
  with unit quaternions (``w >= 0``), camera axes x right, y down, z forward.
* optional per-image depth files (z-depth, see :mod:`ganloc.data.depth`) and a 3x3 camera
  matrix per condition: what a structure-based localizer needs to lift database pixels to
  3-D (with :func:`ganloc.data.backproject_depth` and the pose). Either may exist for only
  some conditions (:meth:`Route.has_depth`, :meth:`Route.has_intrinsics`).

Ground truth is returned as per-query arrays of positive database indices (the sparse form
the metrics core accepts, e.g. ``ganloc.evaluation.metrics.gt_from_lists(lists, n_db)``)
or as a dense ``(Q, D)`` boolean matrix.

Images always come out as RGB ``uint8``: ``load_image`` gives ``(H, W, 3)``, ``load_images``
``(N, H, W, 3)`` or ``(N, H, W)`` with ``gray=True``. ``size`` is an int (square) or
``(height, width)``.

The checks of the constructor's arguments are :mod:`ganloc.data.route_checks`, the ground
truth of each mode :mod:`ganloc.data.route_gt`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.data.depth import read_depth
from ganloc.data.images import PathLike, Size, read_rgb, resize_image, size_hw
from ganloc.data.route_checks import (
    GT_MODES,
    as_index_array,
    bright_frames,
    checked_depth,
    checked_explicit,
    checked_gt_mode,
    checked_intrinsics,
    checked_poses,
    checked_positions,
    image_index,
    per_condition,
    png_hw,
)
from ganloc.data.route_gt import (
    common_places,
    explicit_positives,
    place_positives,
    position_positives,
    positives_matrix,
)
from ganloc.exceptions import DatasetError, GanlocValueError
from ganloc.utils.files import atomic_directory  # re-exported: it lives with the other writers

if TYPE_CHECKING:  # pragma: no cover
    from ganloc.data.torch_dataset import TorchRouteDataset

__all__ = ["GT_MODES", "Route", "atomic_directory"]


class Route:
    """One route under several conditions, with per-image place ids, positions and poses.

    Args:
        name: Dataset name used in logs and reports (e.g. ``"nordland"``).
        images: Condition name -> ordered image paths. The mapping order is the condition order.
        places: Condition name -> ``(N,)`` int place ids. Default: the frame index when every
            condition has the same number of images (time-synchronised routes), else none.
        positions: Condition name -> ``(N, 3)`` positions in metres (taken from ``poses``
            when those are given).
        poses: Condition name -> ``(N, 7)`` camera-to-world ``[x, y, z, qw, qx, qy, qz]``.
            Quaternions are normalised and put on ``w >= 0``.
        timestamps: Condition name -> ``(N,)`` int64 timestamps (e.g. RobotCar microseconds).
        gt_mode: ``"place"`` (|place difference| <= tolerance frames), ``"position"``
            (distance <= tolerance metres), ``"explicit"`` (lists in ``explicit_gt``) or
            ``"none"`` (no ground truth, e.g. unpaired training images). Default:
            ``"explicit"`` if given, else ``"place"`` if place ids exist, else ``"position"``
            if positions exist, else ``"none"``.
        tolerance: Default ground-truth tolerance (frames or metres, see ``gt_mode``).
        roles: Suggested evaluation roles, e.g. ``{"database": "summer", "query": "winter"}``.
        reader: Function path -> ``(H, W, 3)`` uint8 RGB (default :func:`read_rgb`; RobotCar
            passes a demosaicing reader).
        meta: Free-form provenance (source, filtering applied, generator parameters).
        explicit_gt: ``(query_condition, db_condition)`` -> per-query positive db index arrays.
        index_places: With ``places=None`` and equal counts, use the frame index as place id
            (time-synchronised data). Pass False for independent traversals (RobotCar runs).
        depth: Condition name -> one depth file per image (same order and length as
            ``images``): 16-bit ``.png`` in centimetres or float ``.npy`` in metres, read by
            :meth:`load_depth`. Conditions may be left out (no depth for them).
        intrinsics: Condition name -> ``(3, 3)`` camera matrix ``[[fx, s, cx], [0, fy, cy],
            [0, 0, 1]]`` (pixels) of that condition's images. Conditions may be left out.

    Raises:
        DatasetError: If lengths disagree, poses or intrinsics are malformed, or a condition
            is empty.
    """

    def __init__(
        self,
        name: str,
        images: Mapping[str, Sequence[PathLike]],
        *,
        places: Mapping[str, np.ndarray] | None = None,
        positions: Mapping[str, np.ndarray] | None = None,
        poses: Mapping[str, np.ndarray] | None = None,
        timestamps: Mapping[str, np.ndarray] | None = None,
        gt_mode: str | None = None,
        tolerance: float = 0.0,
        roles: Mapping[str, str] | None = None,
        reader: Callable[[Path], np.ndarray] | None = None,
        meta: Mapping[str, Any] | None = None,
        explicit_gt: Mapping[tuple[str, str], Sequence[np.ndarray]] | None = None,
        index_places: bool = True,
        depth: Mapping[str, Sequence[PathLike]] | None = None,
        intrinsics: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(name, str):
            raise TypeError(f"name: expected str, got {type(name).__name__}")
        if not isinstance(images, Mapping) or len(images) == 0:
            raise DatasetError(f"route {name!r}: at least one condition with images is needed")
        self.name = name
        self.conditions: tuple[str, ...] = tuple(str(c) for c in images)
        self.images: dict[str, list[Path]] = {}
        for c in self.conditions:
            paths = [Path(p) for p in images[c]]
            if not paths:
                raise DatasetError(f"route {name!r}: condition {c!r} has no images")
            self.images[c] = paths
        n = {c: len(v) for c, v in self.images.items()}
        self._reader = reader or read_rgb
        self.roles: dict[str, str] = dict(roles or {})
        for role, cond in self.roles.items():
            if cond not in self.images:
                raise DatasetError(f"route {name!r}: role {role!r} names unknown condition "
                                   f"{cond!r}")
        self.meta: dict[str, Any] = dict(meta or {})

        self._poses = checked_poses(name, poses, n)
        self._positions = checked_positions(name, positions, self._poses, n)
        if places is None and index_places and len(set(n.values())) == 1 and explicit_gt is None:
            places = {c: np.arange(n[c]) for c in self.conditions}
        self._places = per_condition(name, places, "places", n, (), np.int64)
        self._timestamps = per_condition(name, timestamps, "timestamps", n, (), np.int64)
        self._explicit = checked_explicit(name, explicit_gt, n)
        self.gt_mode = checked_gt_mode(name, gt_mode, bool(self._explicit),
                                       self._places is not None, self._positions is not None)
        if not np.isfinite(tolerance) or tolerance < 0:
            raise GanlocValueError(f"tolerance: must be finite and >= 0, got {tolerance}")
        self.tolerance = float(tolerance)
        self._depth = checked_depth(name, depth, n)
        self._intrinsics = checked_intrinsics(name, intrinsics, n)
        self._hw: dict[tuple[str, int], tuple[int, int]] = {}

    # ------------------------------------------------------------------ basic queries
    @property
    def tolerance_unit(self) -> str:
        """``"frames"`` (place mode), ``"m"`` (position mode) or ``"n/a"`` (explicit lists)."""
        return {"place": "frames", "position": "m", "explicit": "n/a", "none": "n/a"}[self.gt_mode]

    @property
    def reader(self) -> Callable[[Path], np.ndarray]:
        """The image reader, path -> ``(H, W, 3)`` uint8 RGB (picklable; demosaics RobotCar)."""
        return self._reader

    @property
    def has_poses(self) -> bool:
        """Whether 6-DoF poses exist for every condition."""
        return self._poses is not None

    @property
    def aligned(self) -> bool:
        """Whether image ``i`` is the same place in every condition (equal place-id arrays)."""
        if self._places is None:
            return False
        first = self._places[self.conditions[0]]
        return all(np.array_equal(first, self._places[c]) for c in self.conditions)

    def _check(self, condition: str) -> str:
        if not isinstance(condition, str):
            raise TypeError(f"condition: expected str, got {type(condition).__name__}")
        if condition not in self.images:
            raise GanlocValueError(f"condition: {condition!r} is not in route {self.name!r} "
                                   f"(conditions: {list(self.conditions)})")
        return condition

    def n_images(self, condition: str) -> int:
        """Number of images of ``condition``."""
        return len(self.images[self._check(condition)])

    def indices(self, condition: str, indices: Any = None) -> np.ndarray:
        """The ``(K,)`` int64 image indices of ``condition`` that ``indices`` selects.

        Args:
            condition: Condition name.
            indices: Ints (negative counts from the end), a range or a boolean mask;
                None = all images.
        """
        return as_index_array(indices, self.n_images(condition), "indices")

    def condition_index(self, condition: str) -> int:
        """Position of ``condition`` in :attr:`conditions` (the torch dataset's label)."""
        return self.conditions.index(self._check(condition))

    def places(self, condition: str) -> np.ndarray:
        """``(N,)`` int64 place ids of ``condition``.

        Raises:
            DatasetError: If this route has no place ids.
        """
        return self._table(self._places, condition, "place ids")

    def paired_images(self, conditions: Sequence[str]) -> dict[str, list[Path]]:
        """The images of the places every one of ``conditions`` shows, aligned by place.

        The pairs of the CycleGAN trainer's place term (``lambda_place``): item ``i`` of
        every returned list shows the same place (the ``i``-th smallest common place id;
        the first image of a condition when it has several of one place).

        Args:
            conditions: Two or more condition names.

        Returns:
            Condition -> image paths, all of the same length.

        Raises:
            DatasetError: Unknown condition, a route without place ids, or fewer than 2
                common places.
        """
        conds = list(dict.fromkeys(conditions))
        pairs = common_places({c: self.places(c) for c in conds})
        if len(pairs[conds[0]]) < 2:
            raise DatasetError(f"route {self.name!r}: conditions {conds} share "
                               f"{len(pairs[conds[0]])} place id(s); paired images need at least 2")
        return {c: [self.images[c][i] for i in pairs[c]] for c in conds}

    def positions(self, condition: str) -> np.ndarray:
        """``(N, 3)`` float64 positions (metres) of ``condition``.

        Raises:
            DatasetError: If this route has neither poses nor positions.
        """
        return self._table(self._positions, condition, "positions or poses")

    def poses(self, condition: str) -> np.ndarray:
        """``(N, 7)`` float64 camera-to-world poses ``[x, y, z, qw, qx, qy, qz]``.

        Raises:
            DatasetError: If this route has no poses.
        """
        return self._table(self._poses, condition, "6-DoF poses")

    def timestamps(self, condition: str) -> np.ndarray:
        """``(N,)`` int64 timestamps of ``condition``.

        Raises:
            DatasetError: If this route has no timestamps.
        """
        return self._table(self._timestamps, condition, "timestamps")

    def _table(self, table: dict[str, np.ndarray] | None, condition: str,
               what: str) -> np.ndarray:
        """``table[condition]``; a DatasetError naming ``what`` when the route has none."""
        self._check(condition)
        if table is None:
            raise DatasetError(f"route {self.name!r} has no {what}")
        return table[condition]

    # ------------------------------------------------------------------ depth and cameras
    def has_depth(self, condition: str) -> bool:
        """Whether ``condition`` has one depth file per image."""
        return self._check(condition) in self._depth

    def depth_paths(self, condition: str) -> list[Path]:
        """The depth files of ``condition``, one per image (a copy of the list).

        Raises:
            DatasetError: If ``condition`` has no depth.
        """
        if not self.has_depth(condition):
            raise DatasetError(f"route {self.name!r}: condition {condition!r} has no depth "
                               f"(depth for: {list(self._depth) or 'none'})")
        return list(self._depth[condition])

    def load_depth(self, condition: str, i: int, *,
                   shape: tuple[int, int] | None = None) -> np.ndarray:
        """Depth map of image ``i`` of ``condition`` (z-depth, see :func:`read_depth`).

        Args:
            condition: Condition name.
            i: Image index (negative counts from the end).
            shape: Expected ``(H, W)``. Default: the image's own size (read from a PNG's
                header, else by decoding the image once with the route's reader; then
                remembered). Pass ``img.shape[:2]`` when the image is loaded anyway.

        Returns:
            ``(H, W)`` float32 metres, ``0.0`` where there is no depth.

        Raises:
            DatasetError: No depth for ``condition``, or the file is missing, undecodable,
                of an unsupported kind or of another size than the image (names the file).
        """
        paths = self.depth_paths(condition)
        ii = image_index(i, len(paths), condition)
        path = paths[ii]
        try:
            d = read_depth(path)
        except DatasetError as e:  # DatasetNotFoundError too: name the image it belongs to
            raise type(e)(f"{e} (depth of image {self.images[condition][ii]})") from None
        want = shape
        if want is None:
            key = (condition, ii)
            if key not in self._hw:
                img_path = self.images[condition][ii]
                hw = png_hw(img_path) if self._reader is read_rgb else None
                if hw is None:  # not a PNG, or a custom reader: decode the image
                    hw = self.load_image(condition, ii).shape[:2]
                self._hw[key] = (int(hw[0]), int(hw[1]))
            want = self._hw[key]
        if d.shape != tuple(want):
            raise DatasetError(f"depth file {path}: shape {d.shape}, but image "
                               f"{self.images[condition][ii]} is {tuple(want)}")
        return d

    def has_intrinsics(self, condition: str) -> bool:
        """Whether ``condition`` has a camera matrix."""
        return self._check(condition) in self._intrinsics

    def intrinsics(self, condition: str) -> np.ndarray:
        """``(3, 3)`` float64 camera matrix of ``condition``'s images (a copy).

        Raises:
            DatasetError: If ``condition`` has no intrinsics.
        """
        if not self.has_intrinsics(condition):
            raise DatasetError(f"route {self.name!r}: condition {condition!r} has no "
                               f"intrinsics (intrinsics for: {list(self._intrinsics) or 'none'})")
        return self._intrinsics[condition].copy()

    # ------------------------------------------------------------------ images
    def load_image(self, condition: str, i: int) -> np.ndarray:
        """Image ``i`` of ``condition`` as ``(H, W, 3)`` uint8 RGB.

        Raises:
            DatasetError: If the file is missing or cannot be decoded (names the file).
        """
        paths = self.images[self._check(condition)]
        path = paths[image_index(i, len(paths), condition)]
        img = self._reader(path)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise DatasetError(f"reader returned {img.dtype} {img.shape} for {path}, "
                               "expected (H, W, 3) uint8")
        return img

    def load_images(self, condition: str, indices: Any = None, size: Size = None,
                    gray: bool = False, progress: bool = False) -> np.ndarray:
        """Load several images of one condition into one array.

        Args:
            condition: Condition name.
            indices: Image indices (ints, a range or a boolean mask); None = all.
            size: Resize to this (int = square, or ``(height, width)``); None keeps the size,
                which must then agree across the images.
            gray: Return luminance (OpenCV RGB->gray) instead of RGB.
            progress: Show a tqdm bar.

        Returns:
            ``(N, H, W, 3)`` uint8 RGB, or ``(N, H, W)`` uint8 when ``gray``.

        Raises:
            DatasetError: If an image is missing/unreadable or sizes disagree with ``size=None``.
        """
        self._check(condition)
        idx = as_index_array(indices, self.n_images(condition), "indices")
        hw = size_hw(size)
        it: Any = idx
        if progress:
            from tqdm.auto import tqdm
            it = tqdm(idx, desc=f"{self.name}/{condition}", unit="img", leave=False)
        out: np.ndarray | None = None
        for k, i in enumerate(it):
            img = self.load_image(condition, int(i))
            if hw is not None:
                img = resize_image(img, hw)
            if gray:
                img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
            if out is None:
                out = np.empty((idx.size,) + img.shape, dtype=np.uint8)
            elif img.shape != out.shape[1:]:
                raise DatasetError(f"image {self.images[condition][int(i)]} has shape "
                                   f"{img.shape}, expected {out.shape[1:]} (pass size=)")
            out[k] = img
        if out is None:
            h, w = hw if hw is not None else (0, 0)
            return np.zeros((0, h, w) if gray else (0, h, w, 3), dtype=np.uint8)
        return out

    # ------------------------------------------------------------------ ground truth
    def ground_truth(self, query_condition: str, db_condition: str,
                     tolerance: float | None = None, *, query_indices: Any = None,
                     db_indices: Any = None) -> list[np.ndarray]:
        """Positive database indices of every query, for the metrics core.

        Args:
            query_condition: Condition of the queries.
            db_condition: Condition of the database.
            tolerance: Frames (``gt_mode="place"``) or metres (``"position"``); default the
                route's :attr:`tolerance`. Ignored (must be None) in ``"explicit"`` mode.
            query_indices: Subset of query images (default all); output row k is query
                ``query_indices[k]``.
            db_indices: Subset of database images (default all); returned indices are
                positions within this subset.

        Returns:
            A list of length Q of sorted int64 arrays of positive database indices, e.g. for
            ``ganloc.evaluation.metrics.gt_from_lists(lists, n_db)``.
        """
        self._check(query_condition)
        self._check(db_condition)
        qi = as_index_array(query_indices, self.n_images(query_condition), "query_indices")
        di = as_index_array(db_indices, self.n_images(db_condition), "db_indices")
        tol = self.tolerance if tolerance is None else float(tolerance)
        if not np.isfinite(tol) or tol < 0:
            raise GanlocValueError(f"tolerance: must be finite and >= 0, got {tolerance}")
        if self.gt_mode == "none":
            raise DatasetError(f"route {self.name!r} has no ground truth (no place ids, "
                               "positions or explicit lists)")
        if self.gt_mode == "explicit":
            if tolerance is not None:
                raise GanlocValueError("tolerance: this route's ground truth is an explicit "
                                       "list (gt_mode='explicit'); tolerance does not apply")
            key = (query_condition, db_condition)
            if key not in self._explicit:
                raise DatasetError(f"route {self.name!r}: no ground truth for query "
                                   f"{query_condition!r} vs database {db_condition!r} "
                                   f"(available: {list(self._explicit)})")
            return explicit_positives(self._explicit[key], qi, di, self.n_images(db_condition))
        if self.gt_mode == "place":
            return place_positives(self.places(query_condition)[qi],
                                   self.places(db_condition)[di], tol)
        return position_positives(self.positions(query_condition)[qi],
                                  self.positions(db_condition)[di], tol)

    def ground_truth_matrix(self, query_condition: str, db_condition: str,
                            tolerance: float | None = None, *, query_indices: Any = None,
                            db_indices: Any = None) -> np.ndarray:
        """Dense ``(Q, D)`` boolean version of :meth:`ground_truth` (same arguments)."""
        lists = self.ground_truth(query_condition, db_condition, tolerance,
                                  query_indices=query_indices, db_indices=db_indices)
        nd = as_index_array(db_indices, self.n_images(db_condition), "db_indices").size
        return positives_matrix(lists, nd)

    # ------------------------------------------------------------------ derived routes
    def _derive(self, keep: Mapping[str, np.ndarray], conditions: Sequence[str] | None = None,
                meta_update: Mapping[str, Any] | None = None) -> Route:
        conds = list(conditions or self.conditions)

        def sub(d: dict[str, np.ndarray] | None) -> dict[str, np.ndarray] | None:
            return None if d is None else {c: d[c][keep[c]] for c in conds}

        explicit = {(qc, dc): explicit_positives(lists, keep[qc], keep[dc], self.n_images(dc))
                    for (qc, dc), lists in self._explicit.items() if qc in conds and dc in conds}
        meta = dict(self.meta)
        meta.update(meta_update or {})
        roles = {r: c for r, c in self.roles.items() if c in conds}
        depth = {c: [self._depth[c][i] for i in keep[c]] for c in conds if c in self._depth}
        return Route(self.name, {c: [self.images[c][i] for i in keep[c]] for c in conds},
                     places=sub(self._places), positions=sub(self._positions),
                     poses=sub(self._poses), timestamps=sub(self._timestamps),
                     gt_mode=self.gt_mode if (self.gt_mode != "explicit" or explicit) else None,
                     tolerance=self.tolerance, roles=roles, reader=self._reader, meta=meta,
                     explicit_gt=explicit or None, index_places=False, depth=depth,
                     intrinsics={c: self._intrinsics[c] for c in conds
                                 if c in self._intrinsics})

    def select(self, conditions: Sequence[str]) -> Route:
        """A route restricted to ``conditions`` (in that order)."""
        if isinstance(conditions, str):
            conditions = [conditions]
        for c in conditions:
            self._check(c)
        keep = {c: np.arange(self.n_images(c)) for c in conditions}
        return self._derive(keep, conditions)

    def subset(self, indices: Any) -> Route:
        """A route keeping some images.

        Args:
            indices: Indices applied to every condition (aligned routes), or a mapping
                condition -> indices.
        """
        if isinstance(indices, Mapping):
            keep = {c: as_index_array(indices.get(c), self.n_images(c), f"indices[{c!r}]")
                    for c in self.conditions}
        else:
            keep = {c: as_index_array(indices, self.n_images(c), "indices")
                    for c in self.conditions}
        return self._derive(keep)

    def image_means(self, condition: str, progress: bool = False) -> np.ndarray:
        """``(N,)`` mean grayscale intensity (0-255) of every image of ``condition``."""
        self._check(condition)
        out = np.empty(self.n_images(condition))
        rng: Any = range(self.n_images(condition))
        if progress:
            from tqdm.auto import tqdm
            rng = tqdm(rng, desc=f"brightness {condition}", leave=False)
        for i in rng:
            out[i] = cv2.cvtColor(self.load_image(condition, i), cv2.COLOR_RGB2GRAY).mean()
        return out

    def filter_dark(self, threshold: float = 5.0, progress: bool = False) -> Route:
        """Drop near-black frames (tunnels, night) whose mean gray level is below ``threshold``.

        On aligned routes a frame index is dropped from every condition when it is dark in
        any of them (so correspondence is kept); otherwise each condition is filtered alone.
        The count and threshold are recorded in ``meta["dark_filter"]``.

        Args:
            threshold: Mean intensity threshold on the 0-255 scale.
            progress: Show progress bars.

        Returns:
            The filtered route.
        """
        means = {c: self.image_means(c, progress) for c in self.conditions}
        keep, removed = bright_frames(self.name, means, self.aligned, threshold)
        logger.info("%s: dark-frame filter (mean < %g) removed %s", self.name, threshold, removed)
        return self._derive(keep, meta_update={"dark_filter": {"threshold": threshold,
                                                               "removed": removed}})

    # ------------------------------------------------------------------ views and reports
    def torch_dataset(self, conditions: Sequence[str] | None = None, size: Size = None,
                      transform: Callable[[np.ndarray], Any] | None = None,
                      value_range: tuple[float, float] = (0.0, 1.0),
                      gray: bool = False) -> TorchRouteDataset:
        """A ``torch.utils.data.Dataset`` over some conditions; see :class:`TorchRouteDataset`."""
        from ganloc.data.torch_dataset import TorchRouteDataset

        return TorchRouteDataset(self, conditions, size=size, transform=transform,
                                 value_range=value_range, gray=gray)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary: conditions, counts, ground truth, roles, cameras.

        ``depth`` lists the conditions with depth files and ``intrinsics`` maps the
        conditions with a camera matrix to it (nested lists).
        """
        return {
            "name": self.name,
            "conditions": list(self.conditions),
            "n_images": {c: self.n_images(c) for c in self.conditions},
            "gt_mode": self.gt_mode,
            "tolerance": self.tolerance,
            "tolerance_unit": self.tolerance_unit,
            "roles": dict(self.roles),
            "has_poses": self.has_poses,
            "aligned": self.aligned,
            "depth": [c for c in self.conditions if c in self._depth],
            "intrinsics": {c: self._intrinsics[c].tolist() for c in self.conditions
                           if c in self._intrinsics},
            "meta": {k: v for k, v in self.meta.items()
                     if isinstance(v, (str, int, float, bool, list, dict, type(None)))},
        }

    def describe(self) -> str:
        """One-line human-readable summary (used in logs and reports)."""
        counts = ", ".join(f"{c}: {self.n_images(c)}" for c in self.conditions)
        tol = (f"tolerance {self.tolerance:g} {self.tolerance_unit}"
               if self.gt_mode in ("place", "position") else
               "explicit ground-truth lists" if self.gt_mode == "explicit" else "none")
        roles = ("; roles " + ", ".join(f"{k}={v}" for k, v in self.roles.items())
                 if self.roles else "")
        return (f"{self.name}: {counts}; ground truth by {self.gt_mode}, {tol}"
                f"{'; poses' if self.has_poses else ''}"
                f"{self._which('depth', self._depth)}"
                f"{self._which('intrinsics', self._intrinsics)}{roles}")

    def _which(self, what: str, per_cond: Mapping[str, Any]) -> str:
        """``"; depth"`` (every condition), ``"; depth (a, b)"`` (some) or ``""`` (none)."""
        have = [c for c in self.conditions if c in per_cond]
        if not have:
            return ""
        return f"; {what}" if len(have) == len(self.conditions) else f"; {what} ({', '.join(have)})"

    def __repr__(self) -> str:
        return f"Route({self.describe()})"
