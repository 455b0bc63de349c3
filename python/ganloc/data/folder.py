"""Plain-folder routes: ``root/<condition>/<images>`` with optional ``poses.csv`` files.

Layout::

    root/
      route.json            optional: {"name", "conditions", "gt_mode", "tolerance",
                                       "roles", "meta", "places"}
      poses.csv             optional: rows for every condition, name = "<condition>/<file>"
      summer/
        000000.png ...      images, in natural sort order (frame 2 before frame 10)
        poses.csv           optional: name,x,y,z,qw,qx,qy,qz   (name = file name)

``poses.csv`` has the header ``name,x,y,z,qw,qx,qy,qz`` (camera-to-world, metres, unit
quaternion w-first; quaternions are normalised on load). When poses exist every image of a
condition needs a row.

Correspondence: with equal image counts, image ``i`` of every condition is the same place
(place id ``i``, ``gt_mode="place"``). With different counts, poses are required and ground
truth is by position (metres). ``route.json`` overrides the defaults (condition order,
tolerance, roles).
"""

from __future__ import annotations

import csv
import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.data.base import Route, atomic_directory
from ganloc.data.images import PathLike, Size, resize_image
from ganloc.exceptions import DatasetError, DatasetNotFoundError

__all__ = ["IMAGE_EXTENSIONS", "POSES_HEADER", "list_images", "load_folder", "read_poses_csv",
           "save_folder", "write_poses_csv"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp")
POSES_HEADER = ("name", "x", "y", "z", "qw", "qx", "qy", "qz")


def _natural_key(name: str) -> list[Any]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def list_images(folder: PathLike) -> list[Path]:
    """Image files directly inside ``folder`` in natural sort order (hidden files skipped).

    Raises:
        DatasetNotFoundError: If ``folder`` is not a directory.
    """
    d = Path(folder)
    if not d.is_dir():
        raise DatasetNotFoundError(f"image folder not found: {d}")
    files = [p for p in d.iterdir() if p.is_file() and not p.name.startswith(".")
             and p.suffix.lower() in IMAGE_EXTENSIONS]
    return sorted(files, key=lambda p: _natural_key(p.name))


def read_poses_csv(path: PathLike) -> dict[str, np.ndarray]:
    """Parse a ``poses.csv`` file into ``name -> (7,) float64 [x, y, z, qw, qx, qy, qz]``.

    Args:
        path: The CSV file (header ``name,x,y,z,qw,qx,qy,qz``; extra columns after are ignored).

    Returns:
        Mapping from the ``name`` column to the pose row (quaternion normalised, ``w >= 0``).

    Raises:
        DatasetError: Wrong header, wrong column count, non-numeric or non-finite values,
            zero quaternion or duplicated name; the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"pose file not found: {p}")
    out: dict[str, np.ndarray] = {}
    with open(p, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise DatasetError(f"{p}: empty pose file (expected header "
                               f"{','.join(POSES_HEADER)})") from None
        hdr = tuple(h.strip().lower() for h in header)
        if hdr[:len(POSES_HEADER)] != POSES_HEADER:
            raise DatasetError(f"{p}, line 1: header {','.join(header)!r} is not "
                               f"{','.join(POSES_HEADER)!r}")
        for row in reader:
            line = reader.line_num
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) < len(POSES_HEADER):
                raise DatasetError(f"{p}, line {line}: {len(row)} columns, expected "
                                   f"{len(POSES_HEADER)}")
            name = row[0].strip()
            try:
                vals = np.array([float(v) for v in row[1:8]])
            except ValueError:
                raise DatasetError(f"{p}, line {line}: non-numeric pose value in "
                                   f"{row[1:8]}") from None
            if not np.all(np.isfinite(vals)):
                raise DatasetError(f"{p}, line {line}: NaN or Inf in pose")
            qn = np.linalg.norm(vals[3:])
            if qn < 1e-9:
                raise DatasetError(f"{p}, line {line}: zero-norm quaternion")
            if name in out:
                raise DatasetError(f"{p}, line {line}: duplicated name {name!r}")
            q = vals[3:] / qn
            vals[3:] = -q if q[0] < 0 else q
            out[name] = vals
    return out


def write_poses_csv(path: PathLike, names: Sequence[str], poses: np.ndarray) -> None:
    """Write a ``poses.csv`` (header ``name,x,y,z,qw,qx,qy,qz``, full float64 precision).

    Args:
        path: Output file.
        names: One name per row.
        poses: ``(N, 7)`` poses.
    """
    poses = np.asarray(poses, dtype=np.float64)
    if poses.shape != (len(names), 7):
        raise DatasetError(f"poses: shape {poses.shape}, expected ({len(names)}, 7)")
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(POSES_HEADER)
        for n, row in zip(names, poses):
            w.writerow([n] + [repr(float(v)) for v in row])


def load_folder(root: PathLike, conditions: Sequence[str] | None = None, *,
                tolerance: float | None = None, name: str | None = None) -> Route:
    """Load a plain-folder route (see the module docstring for the layout).

    Args:
        root: Dataset root.
        conditions: Condition sub-folders to load, in this order (default: ``route.json``'s
            order, else all sub-folders with images, sorted).
        tolerance: Ground-truth tolerance (frames, or metres when counts differ); default
            from ``route.json``, else 0 frames / 5 m.
        name: Route name (default ``route.json``'s, else the folder name).

    Returns:
        The route.

    Raises:
        DatasetNotFoundError: Missing root or condition folder.
        DatasetError: Empty condition, unreadable ``route.json`` / ``poses.csv``, an image
            without a pose, or different image counts without poses.
    """
    rootp = Path(root)
    if not rootp.is_dir():
        raise DatasetNotFoundError(f"dataset root not found: {rootp}")
    info: dict[str, Any] = {}
    jpath = rootp / "route.json"
    if jpath.is_file():
        try:
            info = json.loads(jpath.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{jpath}: invalid JSON ({e})") from None
        if not isinstance(info, dict):
            raise DatasetError(f"{jpath}: expected a JSON object")
    if conditions is None:
        conditions = info.get("conditions")
    if conditions is None:
        conditions = sorted(d.name for d in rootp.iterdir()
                            if d.is_dir() and not d.name.startswith(".") and list_images(d))
        if not conditions:
            raise DatasetError(f"{rootp}: no condition sub-folders with images "
                               "(expected root/<condition>/<images>)")
    if isinstance(conditions, str):
        conditions = [conditions]
    images: dict[str, list[Path]] = {}
    for c in conditions:
        d = rootp / c
        if not d.is_dir():
            raise DatasetNotFoundError(f"condition folder not found: {d}")
        files = list_images(d)
        if not files:
            raise DatasetError(f"condition folder has no images: {d}")
        images[c] = files
    shared: dict[str, np.ndarray] = {}
    if (rootp / "poses.csv").is_file():
        shared = read_poses_csv(rootp / "poses.csv")
    poses: dict[str, np.ndarray] | None = {}
    for c, files in images.items():
        own_path = rootp / c / "poses.csv"
        own = read_poses_csv(own_path) if own_path.is_file() else {}
        if not own and not shared:
            poses = None
            continue
        rows = []
        for f in files:
            row = own.get(f.name)
            if row is None:
                row = shared.get(f"{c}/{f.name}")
            if row is None:
                src = own_path if own else rootp / "poses.csv"
                raise DatasetError(f"{src}: no pose row for image {f}")
            rows.append(row)
        if poses is not None:
            poses[c] = np.stack(rows)
    if poses is not None and len(poses) != len(images):
        missing = [c for c in images if c not in poses]
        raise DatasetError(f"{rootp}: poses.csv missing for conditions {missing}")
    counts = {c: len(v) for c, v in images.items()}
    equal = len(set(counts.values())) == 1
    if not equal and poses is None:
        raise DatasetError(f"{rootp}: conditions have different image counts {counts} and no "
                           "poses.csv to align them (equal counts mean image i = place i)")
    places = None
    if equal and info.get("places") is not None:
        ids = info["places"]
        n0 = len(next(iter(images.values())))
        if not isinstance(ids, list) or len(ids) != n0 or not all(isinstance(v, int) for v in ids):
            raise DatasetError(f"{jpath}: 'places' must be a list of {n0} integers")
        places = {c: np.array(ids, np.int64) for c in images}
    gt_mode = info.get("gt_mode") or ("place" if equal else "position")
    if tolerance is None:
        tolerance = float(info.get("tolerance", 0.0 if gt_mode == "place" else 5.0))
    roles = {k: v for k, v in (info.get("roles") or {}).items() if v in images}
    meta = dict(info.get("meta") or {})
    meta["source"] = str(rootp)
    logger.debug("loaded folder route %s: %s", rootp, counts)
    return Route(name or info.get("name") or rootp.name, images, poses=poses or None,
                 places=places, gt_mode=gt_mode, tolerance=tolerance, roles=roles, meta=meta)


def save_folder(route: Route, out_dir: PathLike, *, size: Size = None, ext: str = ".png",
                overwrite: bool = False, progress: bool = False) -> Route:
    """Write any route in the plain-folder layout (images, ``poses.csv``, ``route.json``).

    The folder is built in a temporary sibling and renamed into place, so a failure leaves
    nothing at ``out_dir``.

    Args:
        route: Route to export.
        out_dir: Output folder (must not exist unless ``overwrite``).
        size: Optional resize (int or ``(height, width)``).
        ext: Image extension (``.png`` or ``.jpg``).
        overwrite: Replace an existing folder.
        progress: Show progress bars.

    Returns:
        The route loaded back from ``out_dir``.
    """
    if not route.aligned and not route.has_poses:
        raise DatasetError(f"route {route.name!r}: only aligned routes or routes with poses "
                           "can be written as a plain folder")
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        for c in route.conditions:
            (tmp / c).mkdir()
            names = []
            it: Any = range(route.n_images(c))
            if progress:
                from tqdm.auto import tqdm
                it = tqdm(it, desc=f"export {c}", leave=False)
            for i in it:
                img = resize_image(route.load_image(c, i), size)
                fname = f"{i:06d}{ext}"
                if not cv2.imwrite(str(tmp / c / fname), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                    raise DatasetError(f"cannot write image {tmp / c / fname}")
                names.append(fname)
            if route.has_poses:
                write_poses_csv(tmp / c / "poses.csv", names, route.poses(c))
        info = {"name": route.name, "conditions": list(route.conditions),
                "gt_mode": route.gt_mode if route.gt_mode in ("place", "position") else None,
                "tolerance": route.tolerance, "roles": route.roles,
                "meta": route.to_dict()["meta"]}
        if route.aligned:  # keep the original place ids (e.g. after dark-frame filtering)
            info["places"] = route.places(route.conditions[0]).tolist()
        (tmp / "route.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
    return load_folder(out_dir)
