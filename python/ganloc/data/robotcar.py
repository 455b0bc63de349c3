"""Oxford RobotCar runs: raw Bayer images, INS / VO poses at image times, cross-run alignment.

Per run folder (as the SDK's tar chunks extract)::

    <run>/stereo/centre/<timestamp>.png     raw Bayer, 8-bit single channel (GBRG for stereo,
                                            RGGB for mono_*); timestamps in microseconds
    <run>/stereo.timestamps                 "<timestamp> <chunk>" per line (optional)
    <run>/gps/ins.csv                       NovAtel INS, 50 Hz (northing, easting, down, r, p, y)
    <run>/vo/vo.csv                         relative poses between consecutive stereo frames

Images are demosaiced with OpenCV (bilinear), pattern chosen from the camera path like the SDK.
Poses are interpolated to image times: linear translation, quaternion slerp, true division,
and timestamps outside the pose range are rejected (dropped with a log line, or an error).
INS poses are absolute in UTM (x north, y east, z down, metres), so several runs share a
frame and can be aligned with :func:`align_route` — the paper's February/May protocol pairs
every frame of one run with the nearest frame of the other within ``d`` metres. VO poses are
relative to the start of each run.

Returned poses are camera-to-world with optical axes (x right, y down, z forward): the
source frame's axes (x forward, y right, z down) are rotated accordingly. Without
``extrinsics_dir`` the camera is assumed to sit at the pose source (INS or VO frame); with it,
``extrinsics/<camera>.txt`` (and ``ins.txt`` for INS) are applied as in the SDK.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.data.base import Route
from ganloc.data.images import PathLike, decode_image_file, text_lines
from ganloc.exceptions import DatasetError, DatasetNotFoundError, GanlocValueError, ParameterError
from ganloc.geometry import interpolate_poses, invert_se3, pose_from_matrix, se3_from_xyzrpy

__all__ = ["INS_COLUMNS", "VO_COLUMNS", "BayerReader", "align_route", "demosaic",
           "load_robotcar", "read_ins_csv", "read_vo_csv"]

INS_COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "northing",
               "easting", "down", "utm_zone", "velocity_north", "velocity_east", "velocity_down",
               "roll", "pitch", "yaw")
VO_COLUMNS = ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw")

# OpenCV names Bayer patterns after the 2x2 block starting at pixel (1, 1), not (0, 0):
# a sensor whose first row reads G B / second row R G ("GBRG") is OpenCV's BayerGR.
_CV_BAYER = {"gbrg": cv2.COLOR_BayerGR2RGB, "rggb": cv2.COLOR_BayerBG2RGB,
             "bggr": cv2.COLOR_BayerRG2RGB, "grbg": cv2.COLOR_BayerGB2RGB}

# source frame (x forward, y right, z down) -> optical frame (x right, y down, z forward)
_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],
                     [0.0, 0.0, 0.0, 1.0]])


def demosaic(raw: np.ndarray, pattern: str = "gbrg") -> np.ndarray:
    """Bilinear demosaicing of a raw Bayer image with OpenCV.

    Args:
        raw: ``(H, W)`` uint8 raw image.
        pattern: Colour filter layout named from the top-left 2x2 block, as in
            colour-demosaicing / the RobotCar SDK: ``"gbrg"`` (stereo cameras), ``"rggb"``
            (mono cameras), ``"bggr"``, ``"grbg"``.

    Returns:
        ``(H, W, 3)`` uint8 RGB image.
    """
    if not isinstance(raw, np.ndarray):
        raise TypeError(f"raw: expected a numpy array, got {type(raw).__name__}")
    if raw.dtype != np.uint8:
        raise TypeError(f"raw: expected uint8, got {raw.dtype}")
    if raw.ndim != 2 or raw.shape[0] < 2 or raw.shape[1] < 2:
        raise GanlocValueError(f"raw: expected a (H, W) image with H, W >= 2, got {raw.shape}")
    key = pattern.lower()
    if key not in _CV_BAYER:
        raise GanlocValueError(f"pattern: expected one of {sorted(_CV_BAYER)}, got {pattern!r}")
    return cv2.cvtColor(np.ascontiguousarray(raw), _CV_BAYER[key])


class BayerReader:
    """Picklable image reader: raw Bayer PNG -> demosaiced RGB (used as ``Route.reader``)."""

    def __init__(self, pattern: str) -> None:
        if pattern.lower() not in _CV_BAYER:
            raise GanlocValueError(f"pattern: unknown Bayer pattern {pattern!r}")
        self.pattern = pattern.lower()

    def __call__(self, path: Path) -> np.ndarray:
        """Read and demosaic ``path`` into ``(H, W, 3)`` uint8 RGB (errors name the file)."""
        p = Path(path)
        raw = decode_image_file(p, cv2.IMREAD_UNCHANGED)
        if raw.ndim != 2:
            raise DatasetError(f"{p}: expected a single-channel raw Bayer image, got shape "
                               f"{raw.shape}")
        if raw.dtype != np.uint8:
            raw = ((raw // 256) if raw.dtype == np.uint16 else raw).astype(np.uint8)
        return demosaic(raw, self.pattern)


_Rows = list[tuple[int, list[str]]]


def _read_csv_rows(path: Path, columns: Sequence[str], what: str) -> tuple[list[str], _Rows]:
    if not path.is_file():
        raise DatasetNotFoundError(f"{what} file not found: {path}")
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        try:
            header = [h.strip() for h in next(reader)]
        except StopIteration:
            raise DatasetError(f"{path}: empty {what} file") from None
        missing = [c for c in columns if c not in header]
        if missing:
            raise DatasetError(f"{path}, line 1: header lacks column(s) {missing} "
                               f"(expected {','.join(columns)})")
        rows = []
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue
            if len(row) != len(header):
                raise DatasetError(f"{path}, line {reader.line_num}: {len(row)} columns, header "
                                   f"has {len(header)}")
            rows.append((reader.line_num, row))
    if not rows:
        raise DatasetError(f"{path}: no data rows")
    return header, rows


def read_ins_csv(path: PathLike) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Parse a RobotCar ``gps/ins.csv``.

    Returns:
        ``(timestamps (N,) int64 microseconds, xyzrpy (N, 6) float64 [northing, easting,
        down, roll, pitch, yaw], ins_status (N,) strings)``.

    Raises:
        DatasetError: Missing columns, wrong column counts, non-numeric values or timestamps
            not strictly increasing; names the file and line.
    """
    p = Path(path)
    header, rows = _read_csv_rows(p, INS_COLUMNS, "INS")
    col = {c: header.index(c) for c in INS_COLUMNS}
    ts = np.empty(len(rows), np.int64)
    vals = np.empty((len(rows), 6))
    status = []
    keys = ("northing", "easting", "down", "roll", "pitch", "yaw")
    for k, (ln, row) in enumerate(rows):
        try:
            ts[k] = int(row[col["timestamp"]])
            vals[k] = [float(row[col[c]]) for c in keys]
        except ValueError:
            raise DatasetError(f"{p}, line {ln}: non-numeric timestamp or pose value") from None
        if not np.all(np.isfinite(vals[k])):
            raise DatasetError(f"{p}, line {ln}: NaN or Inf in pose")
        if k and ts[k] <= ts[k - 1]:
            raise DatasetError(f"{p}, line {ln}: timestamp {ts[k]} not after the previous row's")
        status.append(row[col["ins_status"]].strip())
    return ts, vals, status


def read_vo_csv(path: PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Parse a RobotCar ``vo/vo.csv`` and chain the relative poses into absolute ones.

    Row k gives the pose of the frame at ``source_timestamp`` relative to the frame at
    ``destination_timestamp`` (the previous one). The first destination frame is the origin
    (identity); ``T(source_k) = T(destination_k) @ se3(x, y, z, roll, pitch, yaw)``.

    Returns:
        ``(timestamps (N + 1,) int64, transforms (N + 1, 4, 4))`` in the first frame.

    Raises:
        DatasetError: Malformed rows or non-increasing source timestamps (names file, line).
    """
    p = Path(path)
    header, rows = _read_csv_rows(p, VO_COLUMNS, "VO")
    col = {c: header.index(c) for c in VO_COLUMNS}
    src = np.empty(len(rows), np.int64)
    dst = np.empty(len(rows), np.int64)
    rel = np.empty((len(rows), 6))
    for k, (ln, row) in enumerate(rows):
        try:
            src[k] = int(row[col["source_timestamp"]])
            dst[k] = int(row[col["destination_timestamp"]])
            rel[k] = [float(row[col[c]]) for c in VO_COLUMNS[2:]]
        except ValueError:
            raise DatasetError(f"{p}, line {ln}: non-numeric value") from None
        if not np.all(np.isfinite(rel[k])):
            raise DatasetError(f"{p}, line {ln}: NaN or Inf in pose")
        prev = src[k - 1] if k else dst[0]
        if src[k] <= prev:
            raise DatasetError(f"{p}, line {ln}: source timestamp {src[k]} not after {prev}")
    breaks = int(np.sum(dst[1:] != src[:-1]))
    if breaks:
        logger.warning("%s: %d VO rows do not continue from the previous row's frame; chaining "
                       "in file order", p, breaks)
    steps = se3_from_xyzrpy(rel)
    out = np.empty((len(rows) + 1, 4, 4))
    out[0] = np.eye(4)
    for k in range(len(rows)):
        out[k + 1] = out[k] @ steps[k]
    return np.concatenate([dst[:1], src]), out


def _read_extrinsics(path: Path) -> np.ndarray:
    if not path.is_file():
        raise DatasetNotFoundError(f"extrinsics file not found: {path}")
    line = path.read_text(encoding="utf-8").split("\n", 1)[0]
    try:
        vals = [float(v) for v in line.split()]
    except ValueError:
        raise DatasetError(f"{path}, line 1: non-numeric value") from None
    if len(vals) != 6:
        raise DatasetError(f"{path}, line 1: expected 'x y z roll pitch yaw', got {len(vals)} "
                           "values")
    return se3_from_xyzrpy(np.array(vals))


def _image_times(run: Path, camera: str) -> tuple[np.ndarray, list[Path]]:
    img_dir = run / camera
    if not img_dir.is_dir():
        raise DatasetNotFoundError(f"RobotCar image folder not found: {img_dir}")
    sensor = camera.split("/")[0]
    cands = (run / f"{sensor}.timestamps", img_dir.parent / f"{sensor}.timestamps",
             img_dir / f"{sensor}.timestamps")
    ts_file = next((c for c in cands if c.is_file()), None)
    if ts_file is not None:
        times = []
        for ln, line in text_lines(ts_file):
            first = line.split()[0]
            try:
                times.append(int(first))
            except ValueError:
                raise DatasetError(f"{ts_file}, line {ln}: bad timestamp {first!r}") from None
        present = [(t, img_dir / f"{t}.png") for t in times if (img_dir / f"{t}.png").is_file()]
        if len(present) < len(times):
            logger.info("%s: %d of %d listed images absent (chunks not downloaded?)", ts_file,
                        len(times) - len(present), len(times))
    else:
        present = []
        for pth in img_dir.iterdir():
            if pth.suffix.lower() == ".png" and pth.stem.isdigit():
                present.append((int(pth.stem), pth))
    present.sort()
    if not present:
        raise DatasetError(f"RobotCar: no <timestamp>.png images in {img_dir}")
    return np.array([t for t, _ in present], np.int64), [p for _, p in present]


def _spacing_subsample(pos: np.ndarray, min_spacing: float) -> np.ndarray:
    keep = [0]
    last = pos[0]
    for i in range(1, pos.shape[0]):
        if np.linalg.norm(pos[i] - last) >= min_spacing:
            keep.append(i)
            last = pos[i]
    return np.array(keep, np.int64)


def load_robotcar(
    run_dirs: Sequence[PathLike],
    *,
    camera: str = "stereo/centre",
    pose_source: str = "ins",
    names: Sequence[str] | None = None,
    extrinsics_dir: PathLike | None = None,
    out_of_range: str = "drop",
    min_spacing: float | None = None,
    align_distance: float | None = None,
    reference: int = 0,
    tolerance: float = 10.0,
) -> Route:
    """Load Oxford RobotCar runs as conditions of one route, with poses at image times.

    Args:
        run_dirs: Run folders (e.g. ``.../2015-02-20-16-34-06``); each is one condition.
        camera: Image folder inside a run (``stereo/centre``, ``stereo/left``, ``mono_rear``...).
        pose_source: ``"ins"`` (gps/ins.csv, absolute UTM) or ``"vo"`` (vo/vo.csv, relative).
        names: Condition names (default the run folder names).
        extrinsics_dir: The SDK's ``extrinsics/`` folder (optional, see module docstring).
        out_of_range: Images outside the pose time range: ``"drop"`` (logged) or ``"error"``.
        min_spacing: Keep frames at least this many metres apart (per run).
        align_distance: If given, :func:`align_route` with this radius (metres) against run
            ``reference``: every other run keeps only frames within it of a reference frame.
        reference: Index of the reference run for alignment and the database role.
        tolerance: Ground-truth radius in metres (``gt_mode="position"``).

    Returns:
        A route with ``gt_mode="position"``, poses and timestamps.

    Raises:
        DatasetNotFoundError: Missing run/image/pose files.
        DatasetError: Malformed pose files, or (``out_of_range="error"``) image times outside
            the pose range (names the file and the range).
    """
    if isinstance(run_dirs, (str, Path)):
        run_dirs = [run_dirs]
    runs = [Path(r) for r in run_dirs]
    if not runs:
        raise GanlocValueError("run_dirs: at least one run is needed")
    if pose_source not in ("ins", "vo"):
        raise GanlocValueError(f"pose_source: expected 'ins' or 'vo', got {pose_source!r}")
    if out_of_range not in ("drop", "error"):
        raise GanlocValueError(f"out_of_range: expected 'drop' or 'error', got {out_of_range!r}")
    if align_distance is not None and pose_source == "vo" and len(runs) > 1:
        raise GanlocValueError("align_distance: VO poses are relative to each run's start, so "
                               "runs cannot be aligned; use pose_source='ins'")
    names = [r.name for r in runs] if names is None else list(names)
    if len(names) != len(runs) or len(set(names)) != len(names):
        raise GanlocValueError(f"names: need {len(runs)} distinct names, got {names}")
    if not 0 <= reference < len(runs):
        raise GanlocValueError(f"reference: {reference} out of range for {len(runs)} runs")
    pattern = "rggb" if camera.startswith("mono") else "gbrg"
    g_cam_src = np.eye(4)
    if extrinsics_dir is not None:
        ext = Path(extrinsics_dir)
        sensor = "stereo" if camera.startswith("stereo") else camera.split("/")[0]
        g_cam_src = _read_extrinsics(ext / f"{sensor}.txt")
        if pose_source == "ins":
            g_cam_src = g_cam_src @ _read_extrinsics(ext / "ins.txt")
    src_to_cam = invert_se3(g_cam_src) @ _OPTICAL
    images: dict[str, list[Path]] = {}
    poses: dict[str, np.ndarray] = {}
    stamps: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"camera": camera, "pose_source": pose_source, "runs": {},
                            "bayer_pattern": pattern}
    for run, name in zip(runs, names):
        if not run.is_dir():
            raise DatasetNotFoundError(f"RobotCar run folder not found: {run}")
        t_img, files = _image_times(run, camera)
        if pose_source == "ins":
            pfile = next((c for c in (run / "gps" / "ins.csv", run / "ins.csv") if c.is_file()),
                         run / "gps" / "ins.csv")
            t_pose, xyzrpy, _ = read_ins_csv(pfile)
            tr = se3_from_xyzrpy(xyzrpy)
        else:
            pfile = run / "vo" / "vo.csv"
            t_pose, tr = read_vo_csv(pfile)
        inside = (t_img >= t_pose[0]) & (t_img <= t_pose[-1])
        if not inside.all():
            if out_of_range == "error":
                bad = t_img[~inside]
                raise DatasetError(f"{pfile}: {bad.size} image timestamp(s) of {run / camera} "
                                   f"outside the pose range [{t_pose[0]}, {t_pose[-1]}], e.g. "
                                   f"{bad[:3].tolist()}")
            logger.info("%s: dropping %d images outside the pose range of %s", name,
                        int((~inside).sum()), pfile)
        t_img = t_img[inside]
        files = [f for f, k in zip(files, inside) if k]
        if t_img.size == 0:
            raise DatasetError(f"{pfile}: no image of {run / camera} lies inside the pose range")
        try:
            t_src = interpolate_poses(t_img, t_pose, tr)
        except ParameterError as e:  # pragma: no cover - guarded above
            raise DatasetError(f"{pfile}: {e}") from None
        c2w = t_src @ src_to_cam
        pose = pose_from_matrix(c2w)
        keep = np.arange(t_img.size)
        if min_spacing is not None:
            keep = _spacing_subsample(pose[:, :3], float(min_spacing))
        images[name] = [files[i] for i in keep]
        poses[name] = pose[keep]
        stamps[name] = t_img[keep]
        meta["runs"][name] = {"path": str(run), "n_images": len(keep),
                              "dropped_out_of_range": int((~inside).sum())}
    others = [n for i, n in enumerate(names) if i != reference]
    roles = {"database": names[reference]}
    if others:
        roles["query"] = others[0]
    route = Route("robotcar", images, poses=poses, timestamps=stamps, gt_mode="position",
                  tolerance=tolerance, roles=roles, reader=BayerReader(pattern), meta=meta,
                  index_places=False)
    if align_distance is not None and len(runs) > 1:
        route = align_route(route, names[reference], align_distance)
    return route


def align_route(route: Route, reference: str, max_distance: float) -> Route:
    """Pair every frame of the other conditions with the nearest reference frame within a radius.

    Frames of non-reference conditions without a reference frame within ``max_distance``
    metres are dropped (the routes' overlap is kept). Afterwards the place id of every frame
    is the index of its nearest reference frame (reference frames keep their own index), so
    both ``gt_mode="position"`` and ``"place"`` ground truth work; the route keeps position
    mode. Counts are recorded in ``meta["alignment"]``.

    Args:
        route: A route with positions or poses in one common frame.
        reference: The reference condition (e.g. the February run).
        max_distance: Pairing radius in metres.

    Returns:
        The aligned route.
    """
    if not (np.isfinite(max_distance) and max_distance > 0):
        raise GanlocValueError(f"max_distance: must be positive, got {max_distance}")
    route.n_images(reference)
    ref_pos = route.positions(reference)
    keep: dict[str, np.ndarray] = {}
    places: dict[str, np.ndarray] = {}
    info: dict[str, Any] = {"reference": reference, "max_distance_m": float(max_distance)}
    for c in route.conditions:
        if c == reference:
            keep[c] = np.arange(route.n_images(c))
            places[c] = keep[c].copy()
            continue
        pos = route.positions(c)
        nearest = np.empty(pos.shape[0], np.int64)
        dist = np.empty(pos.shape[0])
        chunk = max(1, 4_000_000 // max(1, ref_pos.shape[0]))
        for s in range(0, pos.shape[0], chunk):
            d2 = ((pos[s:s + chunk, None, :] - ref_pos[None]) ** 2).sum(-1)
            j = np.argmin(d2, axis=1)
            nearest[s:s + chunk] = j
            dist[s:s + chunk] = np.sqrt(d2[np.arange(j.size), j])
        ok = dist <= max_distance
        if not ok.any():
            raise DatasetError(f"align_route: no frame of {c!r} lies within {max_distance} m of "
                               f"reference {reference!r}")
        keep[c] = np.flatnonzero(ok)
        places[c] = nearest[ok]
        info[c] = {"matched": int(ok.sum()), "dropped": int((~ok).sum()),
                   "median_distance_m": float(np.median(dist[ok]))}
    sub = route.subset(keep)
    meta = dict(sub.meta)
    meta["alignment"] = info
    return Route(sub.name, sub.images, places=places,
                 poses={c: sub.poses(c) for c in sub.conditions} if sub.has_poses else None,
                 positions=None if sub.has_poses else {c: sub.positions(c)
                                                       for c in sub.conditions},
                 timestamps=sub._timestamps, gt_mode="position", tolerance=sub.tolerance,
                 roles=sub.roles, reader=sub._reader, meta=meta)
