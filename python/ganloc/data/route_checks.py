"""The checks a :class:`~ganloc.data.base.Route` applies to what it is built from.

Each function takes the route's name (for the messages) and the image count per condition
``n`` (in condition order), checks one constructor argument and returns it in the form the
route keeps; every failure is a :class:`~ganloc.exceptions.DatasetError` naming the route,
the argument and the condition. :func:`as_index_array` reads the index arguments of the
route's methods, :func:`image_index` one image index, and :func:`bright_frames` decides
which images the dark-frame filter keeps.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ganloc.data.depth import validate_intrinsics
from ganloc.data.images import PathLike
from ganloc.exceptions import DatasetError, GanlocValueError
from ganloc.geometry import canonical_quat

#: The ground-truth modes of a route.
GT_MODES = ("place", "position", "explicit", "none")

__all__ = [
    "GT_MODES",
    "as_index_array",
    "bright_frames",
    "checked_depth",
    "checked_explicit",
    "checked_gt_mode",
    "checked_intrinsics",
    "checked_poses",
    "checked_positions",
    "image_index",
    "per_condition",
    "png_hw",
]


def as_index_array(idx: Any, n: int, name: str) -> np.ndarray:
    """``(K,)`` int64 indices into ``n`` images: ints (negative from the end), a range or a mask.

    ``None`` selects all images.

    Raises:
        GanlocValueError: A mask of another length, or an index out of range.
        TypeError: Indices that are not integers.
    """
    if idx is None:
        return np.arange(n, dtype=np.int64)
    if isinstance(idx, range):
        idx = np.arange(idx.start, idx.stop, idx.step, dtype=np.int64)
    a = np.asarray(idx)
    if a.dtype == bool:
        if a.shape != (n,):
            raise GanlocValueError(f"{name}: boolean mask of shape {a.shape}, expected ({n},)")
        return np.flatnonzero(a).astype(np.int64)
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.issubdtype(a.dtype, np.integer):
        raise TypeError(f"{name}: expected integer indices, got dtype {a.dtype}")
    a = a.astype(np.int64).ravel()
    if a.min() < -n or a.max() >= n:
        raise GanlocValueError(f"{name}: index out of range for {n} images")
    return np.where(a < 0, a + n, a)


def image_index(i: Any, n: int, condition: str) -> int:
    """Image index ``i`` of ``n`` images of ``condition`` (negative from the end), in [0, n).

    Raises:
        TypeError: ``i`` is not an int.
        IndexError: ``i`` out of range.
    """
    if not isinstance(i, (int, np.integer)) or isinstance(i, bool):
        raise TypeError(f"i: expected int, got {type(i).__name__}")
    if not -n <= i < n:
        raise IndexError(f"i: {i} out of range for {n} images of {condition!r}")
    return int(i) % n


def png_hw(path: Path) -> tuple[int, int] | None:
    """``(height, width)`` from a PNG's header (None for anything that is not a PNG)."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")


def per_condition(route: str, arg: Mapping[str, Any] | None, what: str, n: Mapping[str, int],
                  tail: tuple[int, ...], dtype: Any) -> dict[str, np.ndarray] | None:
    """``arg`` (condition -> array) as ``(n[c], *tail)`` arrays of ``dtype``, every condition.

    Raises:
        DatasetError: An unknown or missing condition, or an array of another shape.
    """
    if arg is None:
        return None
    out = {}
    for c, a in arg.items():
        if c not in n:
            raise DatasetError(f"route {route!r}: {what} for unknown condition {c!r}")
        arr = np.asarray(a, dtype=dtype)
        if arr.shape != (n[c],) + tail:
            raise DatasetError(f"route {route!r}: {what}[{c!r}] has shape {arr.shape}, "
                               f"expected {(n[c],) + tail}")
        out[c] = arr
    missing = [c for c in n if c not in out]
    if missing:
        raise DatasetError(f"route {route!r}: {what} missing for conditions {missing}")
    return out


def checked_poses(route: str, poses: Mapping[str, Any] | None,
                  n: Mapping[str, int]) -> dict[str, np.ndarray] | None:
    """``(N, 7)`` float64 poses per condition, quaternions normalised with ``w >= 0``.

    Raises:
        DatasetError: Shapes or conditions off (:func:`per_condition`), NaN / Inf, or a
            zero quaternion.
    """
    out = per_condition(route, poses, "poses", n, (7,), np.float64)
    for c, p in (out or {}).items():
        if not np.all(np.isfinite(p)):
            raise DatasetError(f"route {route!r}: poses[{c!r}] contain NaN or Inf")
        if np.any(np.linalg.norm(p[:, 3:], axis=1) < 1e-9):
            raise DatasetError(f"route {route!r}: poses[{c!r}] have a zero quaternion")
        p[:, 3:] = canonical_quat(p[:, 3:])
    return out


def checked_positions(route: str, positions: Mapping[str, Any] | None,
                      poses: Mapping[str, np.ndarray] | None,
                      n: Mapping[str, int]) -> dict[str, np.ndarray] | None:
    """``(N, 3)`` float64 positions per condition: the poses' when there are poses.

    Raises:
        DatasetError: Shapes or conditions off (:func:`per_condition`), or NaN / Inf.
    """
    if poses is not None:
        out: dict[str, np.ndarray] | None = {c: p[:, :3].copy() for c, p in poses.items()}
    else:
        out = per_condition(route, positions, "positions", n, (3,), np.float64)
    for c, p in (out or {}).items():
        if not np.all(np.isfinite(p)):
            raise DatasetError(f"route {route!r}: positions[{c!r}] contain NaN or Inf")
    return out


def checked_explicit(route: str, explicit_gt: Mapping[tuple[str, str], Sequence[Any]] | None,
                     n: Mapping[str, int]) -> dict[tuple[str, str], list[np.ndarray]]:
    """Explicit ground truth: per query, the sorted unique int64 positive database indices.

    Raises:
        DatasetError: An unknown condition, a list count other than the queries', or an
            index outside the database.
    """
    out: dict[tuple[str, str], list[np.ndarray]] = {}
    for key, lists in (explicit_gt or {}).items():
        qc, dc = key
        if qc not in n or dc not in n:
            raise DatasetError(f"route {route!r}: explicit ground truth for unknown {key}")
        if len(lists) != n[qc]:
            raise DatasetError(f"route {route!r}: explicit ground truth {key} has {len(lists)} "
                               f"lists for {n[qc]} query images")
        conv = []
        for i, lst in enumerate(lists):
            a = np.unique(np.asarray(lst, dtype=np.int64).ravel())
            if a.size and (a.min() < 0 or a.max() >= n[dc]):
                raise DatasetError(f"route {route!r}: explicit ground truth {key} query {i} "
                                   f"has a database index outside [0, {n[dc]})")
            conv.append(a)
        out[(qc, dc)] = conv
    return out


def checked_depth(route: str, depth: Mapping[str, Sequence[PathLike]] | None,
                  n: Mapping[str, int]) -> dict[str, list[Path]]:
    """One depth file per image for the conditions that have depth.

    Raises:
        DatasetError: An unknown condition, a single path instead of a list, or a file
            count other than the images'.
    """
    out: dict[str, list[Path]] = {}
    for c, files in (depth or {}).items():
        if c not in n:
            raise DatasetError(f"route {route!r}: depth for unknown condition {c!r}")
        if isinstance(files, (str, os.PathLike)):
            raise DatasetError(f"route {route!r}: depth[{c!r}] must be a list of files, "
                               f"got the single path {files!r}")
        paths = [Path(p) for p in files]
        if len(paths) != n[c]:
            raise DatasetError(f"route {route!r}: depth[{c!r}] has {len(paths)} files for "
                               f"{n[c]} images")
        out[c] = paths
    return out


def checked_intrinsics(route: str, intrinsics: Mapping[str, Any] | None,
                       n: Mapping[str, int]) -> dict[str, np.ndarray]:
    """A checked ``(3, 3)`` camera matrix for the conditions that have one.

    Raises:
        DatasetError: An unknown condition or a malformed matrix.
    """
    out: dict[str, np.ndarray] = {}
    for c, k in (intrinsics or {}).items():
        if c not in n:
            raise DatasetError(f"route {route!r}: intrinsics for unknown condition {c!r}")
        out[c] = validate_intrinsics(k, f"route {route!r}: intrinsics[{c!r}]")
    return out


def checked_gt_mode(route: str, gt_mode: str | None, explicit: bool, places: bool,
                    positions: bool) -> str:
    """The ground-truth mode: ``gt_mode``, or by default the first of what the route has.

    The default is ``"explicit"`` (explicit lists), ``"place"`` (place ids), ``"position"``
    (positions) or ``"none"``.

    Raises:
        GanlocValueError: Not one of :data:`GT_MODES`.
        DatasetError: ``"place"`` without place ids, ``"position"`` without positions.
    """
    if gt_mode is None:
        gt_mode = ("explicit" if explicit else "place" if places else
                   "position" if positions else "none")
    if gt_mode not in GT_MODES:
        raise GanlocValueError(f"gt_mode: expected one of {GT_MODES}, got {gt_mode!r}")
    if gt_mode == "place" and not places:
        raise DatasetError(f"route {route!r}: gt_mode='place' but no place ids "
                           "(conditions have different lengths; pass places=)")
    if gt_mode == "position" and not positions:
        raise DatasetError(f"route {route!r}: gt_mode='position' but no positions or poses")
    return gt_mode


def bright_frames(route: str, means: Mapping[str, np.ndarray], aligned: bool,
                  threshold: float) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The images the dark-frame filter keeps (mean gray level >= ``threshold``).

    On an ``aligned`` route a frame index is dropped from every condition when it is dark in
    any of them (so correspondence is kept); otherwise each condition is filtered alone.

    Args:
        route: The route's name.
        means: Condition -> ``(N,)`` mean gray level of each image.
        aligned: Whether image ``i`` is the same place in every condition.
        threshold: Mean intensity threshold on the 0-255 scale.

    Returns:
        ``(keep, removed)``: condition -> kept indices, condition -> number dropped.

    Raises:
        DatasetError: Every image of a condition is dark.
    """
    if aligned:
        dark = np.zeros(next(iter(means.values())).shape[0], dtype=bool)
        for m in means.values():
            dark |= m < threshold
        keep = {c: np.flatnonzero(~dark) for c in means}
        removed: dict[str, int] = {c: int(dark.sum()) for c in means}
    else:
        keep = {c: np.flatnonzero(m >= threshold) for c, m in means.items()}
        removed = {c: int((m < threshold).sum()) for c, m in means.items()}
    for c in means:
        if keep[c].size == 0:
            raise DatasetError(f"route {route!r}: every image of {c!r} is darker than "
                               f"{threshold}")
    return keep, removed
