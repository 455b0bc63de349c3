"""Plain-folder routes: ``root/<condition>/<images>`` with optional poses, depth, intrinsics.

Layout::

    root/
      route.json            optional: {"name", "conditions", "gt_mode", "tolerance",
                                       "roles", "meta", "places"}
      poses.csv             optional: rows for every condition, name = "<condition>/<file>"
      intrinsics.json       optional: camera matrix of every condition's images
      summer/
        000000.png ...      images, in natural sort order (frame 2 before frame 10)
        poses.csv           optional: name,x,y,z,qw,qx,qy,qz   (name = file name)
        intrinsics.json     optional: this condition's camera matrix (overrides the root's)
        depth/              optional: one depth file per image, same stem as the image:
          000000.png ...      16-bit PNG in centimetres (0 / 65535 = no depth), or
          000000.npy ...      float32/float64 metres (non-finite / negative = no depth)

``poses.csv`` has the header ``name,x,y,z,qw,qx,qy,qz`` (camera-to-world, metres, unit
quaternion w-first; quaternions are normalised on load). When poses exist every image of a
condition needs a row.

Depth is z-depth (camera z, metres; see :mod:`ganloc.data.depth`). When a condition has a
``depth/`` folder every image needs its depth file. ``intrinsics.json`` holds either the 3x3
matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` or ``{"fx": .., "fy": .., "cx": ..,
"cy": ..}`` (pixels, pixel centres at integer coordinates). Without one, the camera matrix
is ``route.json``'s ``meta.intrinsics`` when present (the synthetic route writes it).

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
from ganloc.data.depth import DEPTH_EXTENSIONS, validate_intrinsics, write_depth_png
from ganloc.data.images import PathLike, Size, resize_image, size_hw
from ganloc.exceptions import DatasetError, DatasetNotFoundError
from ganloc.geometry import stable_norm

__all__ = ["IMAGE_EXTENSIONS", "POSES_HEADER", "list_images", "load_folder",
           "read_intrinsics_json", "read_poses_csv", "save_folder", "write_poses_csv"]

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
        path: The CSV file: UTF-8 text (a leading byte-order mark is skipped), header
            ``name,x,y,z,qw,qx,qy,qz``; extra columns after are ignored.

    Returns:
        Mapping from the ``name`` column to the pose row (quaternion normalised, ``w >= 0``;
        any finite non-zero quaternion, ``(1e200, 1e200, 0, 0)`` too). Empty for a file
        with only the header.

    Raises:
        DatasetError: Not UTF-8 text (e.g. UTF-16) or not CSV, wrong header, wrong column
            count, non-numeric or non-finite values, zero quaternion or duplicated name; the
            message names the file (and the line).
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"pose file not found: {p}")
    try:
        return _read_poses(p)
    except UnicodeDecodeError as e:
        raise DatasetError(f"{p}: not UTF-8 text (save the CSV as UTF-8): {e}") from None
    except csv.Error as e:
        raise DatasetError(f"{p}: not a readable CSV file: {e}") from None


def _read_poses(p: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    with open(p, newline="", encoding="utf-8-sig") as f:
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
            qn = stable_norm(vals[3:])
            if qn < 1e-9:
                raise DatasetError(f"{p}, line {line}: zero-norm quaternion")
            if name in out:
                raise DatasetError(f"{p}, line {line}: duplicated name {name!r}")
            q = vals[3:] / qn
            vals[3:] = -q if q[0] < 0 else q
            out[name] = vals
    return out


def read_intrinsics_json(path: PathLike) -> np.ndarray:
    """Parse an ``intrinsics.json``: a 3x3 list or ``{"fx", "fy", "cx", "cy"}`` (pixels).

    The object form may also give ``"skew"`` (default 0).

    Args:
        path: The JSON file.

    Returns:
        ``(3, 3)`` float64 camera matrix.

    Raises:
        DatasetNotFoundError: The file does not exist.
        DatasetError: Invalid JSON, another structure, non-numeric or missing entries, or
            a matrix that fails :func:`ganloc.data.depth.validate_intrinsics`; the message
            names the file.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"intrinsics file not found: {p}")
    try:
        obj = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{p}: invalid JSON ({e})") from None
    if isinstance(obj, dict):
        missing = [k for k in ("fx", "fy", "cx", "cy") if k not in obj]
        if missing:
            raise DatasetError(f"{p}: intrinsics object lacks {missing} (expected fx, fy, cx, "
                               "cy in pixels)")
        vals = [obj["fx"], obj["fy"], obj["cx"], obj["cy"], obj.get("skew", 0.0)]
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals):
            raise DatasetError(f"{p}: fx, fy, cx, cy (and skew) must be numbers")
        fx, fy, cx, cy, sk = (float(v) for v in vals)
        k: Any = [[fx, sk, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]
    elif (isinstance(obj, list) and len(obj) == 3
          and all(isinstance(r, list) and len(r) == 3 for r in obj)):
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                   for r in obj for v in r):
            raise DatasetError(f"{p}: the 3x3 intrinsics matrix must hold numbers")
        k = obj
    else:
        raise DatasetError(f"{p}: expected a 3x3 list [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] or "
                           '{"fx": .., "fy": .., "cx": .., "cy": ..}')
    return validate_intrinsics(k, str(p))


def _depth_files(cond_dir: Path, files: Sequence[Path]) -> list[Path] | None:
    """The depth file of every image of a condition (None without a ``depth/`` folder)."""
    ddir = cond_dir / "depth"
    if not ddir.is_dir():
        return None
    by_stem: dict[str, list[Path]] = {}
    for p in sorted(ddir.iterdir()):
        if p.suffix.lower() in DEPTH_EXTENSIONS and not p.name.startswith(".") and p.is_file():
            by_stem.setdefault(p.stem, []).append(p)
    out = []
    for f in files:
        found = by_stem.get(f.stem, [])
        if not found:
            raise DatasetError(f"{ddir / (f.stem + DEPTH_EXTENSIONS[0])}: depth file missing "
                               f"(or {f.stem}.npy) for image {f}")
        if len(found) > 1:
            raise DatasetError(f"{ddir}: two depth files for image {f}: "
                               f"{', '.join(p.name for p in found)} (keep one)")
        out.append(found[0])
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
        DatasetError: Empty condition, unreadable ``route.json`` / ``poses.csv`` /
            ``intrinsics.json``, an image without a pose, an image without its depth file
            (when the condition has ``depth/``), or different image counts without poses.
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
    depth: dict[str, list[Path]] = {}
    for c, files in images.items():
        dfiles = _depth_files(rootp / c, files)
        if dfiles is not None:
            depth[c] = dfiles
    k_all: np.ndarray | None = None
    if (rootp / "intrinsics.json").is_file():
        k_all = read_intrinsics_json(rootp / "intrinsics.json")
    elif meta.get("intrinsics") is not None:
        k_all = validate_intrinsics(meta["intrinsics"], f"{jpath}: meta.intrinsics")
    intr: dict[str, np.ndarray] = {}
    for c in images:
        own_k = rootp / c / "intrinsics.json"
        if own_k.is_file():
            intr[c] = read_intrinsics_json(own_k)
        elif k_all is not None:
            intr[c] = k_all
    logger.debug("loaded folder route %s: %s (depth for %s)", rootp, counts, list(depth))
    return Route(name or info.get("name") or rootp.name, images, poses=poses or None,
                 places=places, gt_mode=gt_mode, tolerance=tolerance, roles=roles, meta=meta,
                 depth=depth, intrinsics=intr)


def save_folder(route: Route, out_dir: PathLike, *, size: Size = None, ext: str = ".png",
                overwrite: bool = False, progress: bool = False) -> Route:
    """Write any route in the plain-folder layout (images, poses, depth, intrinsics, route.json).

    The folder is built in a temporary sibling and renamed into place, so a failure leaves
    nothing at ``out_dir``. Depth maps are written as ``<condition>/depth/<stem>.png``
    (16-bit centimetres) and camera matrices as ``intrinsics.json`` (one at the root when
    every condition has the same, else one per condition). With ``size`` the depth maps
    are resized with nearest-neighbour sampling and the camera matrices scaled to match.

    Args:
        route: Route to export.
        out_dir: Output folder (must not exist unless ``overwrite``).
        size: Optional resize (int or ``(height, width)``).
        ext: Image extension (``.png`` or ``.jpg``).
        overwrite: Replace an existing folder.
        progress: Show progress bars.

    Returns:
        The route loaded back from ``out_dir``.

    Raises:
        DatasetError: A route neither aligned nor posed, an unwritable image, a depth file
            that cannot be read, or (with ``size``) images of one condition with intrinsics
            but different sizes.
    """
    if not route.aligned and not route.has_poses:
        raise DatasetError(f"route {route.name!r}: only aligned routes or routes with poses "
                           "can be written as a plain folder")
    hw = size_hw(size)
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        intr: dict[str, np.ndarray] = {}
        for c in route.conditions:
            (tmp / c).mkdir()
            with_depth = route.has_depth(c)
            if with_depth:
                (tmp / c / "depth").mkdir()
            k = route.intrinsics(c) if route.has_intrinsics(c) else None
            names = []
            it: Any = range(route.n_images(c))
            if progress:
                from tqdm.auto import tqdm
                it = tqdm(it, desc=f"export {c}", leave=False)
            for i in it:
                img0 = route.load_image(c, i)
                img = resize_image(img0, size)
                fname = f"{i:06d}{ext}"
                if not cv2.imwrite(str(tmp / c / fname), cv2.cvtColor(img, cv2.COLOR_RGB2BGR)):
                    raise DatasetError(f"cannot write image {tmp / c / fname}")
                names.append(fname)
                if with_depth:
                    d = route.load_depth(c, i, shape=img0.shape[:2])
                    if img.shape[:2] != d.shape:
                        d = cv2.resize(d, (img.shape[1], img.shape[0]),
                                       interpolation=cv2.INTER_NEAREST_EXACT)
                    write_depth_png(tmp / c / "depth" / f"{i:06d}.png", d, atomic=False)
                if k is not None:
                    ki = _scaled_intrinsics(k, img0.shape[:2], img.shape[:2])
                    if c in intr and not np.allclose(intr[c], ki, rtol=1e-12, atol=1e-9):
                        raise DatasetError(f"route {route.name!r}: images of {c!r} have "
                                           f"different sizes ({route.images[c][i]}); one "
                                           "camera matrix cannot describe them resized")
                    intr[c] = ki
            if route.has_poses:
                write_poses_csv(tmp / c / "poses.csv", names, route.poses(c))
        mats = list(intr.values())
        shared = (len(intr) == len(route.conditions)
                  and all(np.array_equal(mats[0], m) for m in mats[1:]))
        if shared:
            (tmp / "intrinsics.json").write_text(json.dumps(mats[0].tolist()), encoding="utf-8")
        else:
            for c, kc in intr.items():
                (tmp / c / "intrinsics.json").write_text(json.dumps(kc.tolist()),
                                                         encoding="utf-8")
        meta = dict(route.to_dict()["meta"])
        if hw is not None or intr:  # intrinsics.json holds them (scaled to the new size)
            meta.pop("intrinsics", None)
        info = {"name": route.name, "conditions": list(route.conditions),
                "gt_mode": route.gt_mode if route.gt_mode in ("place", "position") else None,
                "tolerance": route.tolerance, "roles": route.roles, "meta": meta}
        if route.aligned:  # keep the original place ids (e.g. after dark-frame filtering)
            info["places"] = route.places(route.conditions[0]).tolist()
        (tmp / "route.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
    return load_folder(out_dir)


def _scaled_intrinsics(k: np.ndarray, hw0: tuple[int, ...], hw1: tuple[int, ...]) -> np.ndarray:
    """The camera matrix ``k`` of an ``hw0`` image, for the image resized to ``hw1``.

    Pixel centres stay at integer coordinates: ``u1 + 0.5 = (u0 + 0.5) * W1 / W0``.
    """
    if tuple(hw0) == tuple(hw1):
        return k.copy()
    sx, sy = hw1[1] / hw0[1], hw1[0] / hw0[0]
    out = k.copy()
    out[0] *= sx
    out[1] *= sy
    out[0, 2] += 0.5 * sx - 0.5
    out[1, 2] += 0.5 * sy - 0.5
    return out
