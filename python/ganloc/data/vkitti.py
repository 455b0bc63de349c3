"""Virtual KITTI 1.3.1 and 2 loaders: RGB frames per scene/variation, 6-DoF poses, depth.

Layouts (either ``root`` or a parent holding the archives' top folders):

* 1.3.1: ``vkitti_1.3.1_rgb/<world>/<variation>/%05d.png`` and
  ``vkitti_1.3.1_extrinsicsgt/<world>_<variation>.txt`` (header line, then
  ``frame r11 r12 r13 t1 r21 r22 r23 t2 r31 r32 r33 t3 0 0 0 1`` per row); optional depth
  ``vkitti_1.3.1_depthgt/<world>/<variation>/%05d.png``.
* 2.x: ``[vkitti_2.0.3_rgb/]Scene<NN>/<variation>/frames/rgb/Camera_<k>/rgb_%05d.jpg`` and
  ``[vkitti_2.0.3_textgt/]Scene<NN>/<variation>/extrinsic.txt`` (``frame cameraID`` + 16);
  optional ``intrinsic.txt`` next to it (``frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]``) and
  depth ``[vkitti_2.0.3_depth/]Scene<NN>/<variation>/frames/depth/Camera_<k>/depth_%05d.png``.

Depth maps are 16-bit PNGs in centimetres, 65535 = sky (read as 0 = no depth by
:func:`ganloc.data.read_depth`); VKITTI's depth is read as z-depth (distance along the
optical axis, the renderer's z-buffer), which is how they are commonly used [not checked
against the official README]. A variation without a depth folder has no depth; one with a
depth folder needs every frame's file. The camera matrix is :data:`VKITTI_INTRINSICS`
(1242x375 images) unless a 2.x ``intrinsic.txt`` is found.

The official extrinsic matrix M maps world points into the camera: ``P_cam = M P_world``
(world-to-camera). Poses are returned camera-to-world, ``inv(M)``, as
``[x, y, z, qw, qx, qy, qz]``; camera axes x right, y down, z forward. A sanity check verifies
that consecutive camera centres move forward along the camera's +z axis, which catches files
that are actually camera-to-world (pass ``convention="c2w"`` for those).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ganloc._logging import logger
from ganloc.data.base import Route
from ganloc.data.depth import validate_intrinsics
from ganloc.data.folder import list_images
from ganloc.data.images import PathLike, name_list
from ganloc.exceptions import DatasetError, DatasetNotFoundError, GanlocValueError
from ganloc.geometry import invert_se3, pose_from_matrix

__all__ = ["VKITTI_INTRINSICS", "VKITTI_VARIATIONS", "check_forward_motion", "load_vkitti",
           "read_vkitti_extrinsics", "read_vkitti_intrinsics"]

VKITTI_VARIATIONS = ("clone", "15-deg-left", "15-deg-right", "30-deg-left", "30-deg-right",
                     "fog", "morning", "overcast", "rain", "sunset")
#: Constant camera matrix of both versions (1242x375 images).
VKITTI_INTRINSICS = np.array([[725.0087, 0.0, 620.5], [0.0, 725.0087, 187.0], [0.0, 0.0, 1.0]])


def _scene_ids(scene: str | int) -> tuple[str, str]:
    """('0006', 'Scene06') from 6, '6', '0006', 'Scene06'."""
    m = re.search(r"(\d+)", str(scene))
    if m is None:
        raise GanlocValueError(f"scene: cannot read a scene number from {scene!r}")
    n = int(m.group(1))
    return f"{n:04d}", f"Scene{n:02d}"


def read_vkitti_extrinsics(path: PathLike, camera: int | None = 0) -> dict[int, np.ndarray]:
    """Parse a VKITTI extrinsics file (1.3.1 ``<world>_<var>.txt`` or 2.x ``extrinsic.txt``).

    Args:
        path: The text file (one header line, then space-separated rows).
        camera: For 2.x files (rows with a ``cameraID`` column), the camera to keep.

    Returns:
        Mapping frame -> 4x4 float64 matrix exactly as stored (world-to-camera).

    Raises:
        DatasetError: Wrong column count, non-numeric values, a last row other than
            ``0 0 0 1`` or a non-orthonormal rotation; the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"VKITTI extrinsics file not found: {p}")
    out: dict[int, np.ndarray] = {}
    with open(p, encoding="utf-8") as f:
        header = f.readline()
        if not header.strip():
            raise DatasetError(f"{p}, line 1: empty file (expected a header line)")
        has_cam = "cameraid" in header.lower()
        want = 18 if has_cam else 17
        for ln, line in enumerate(f, 2):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != want:
                raise DatasetError(f"{p}, line {ln}: {len(parts)} columns, expected {want}")
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise DatasetError(f"{p}, line {ln}: non-numeric value") from None
            frame = int(vals[0])
            if has_cam and camera is not None and int(vals[1]) != camera:
                continue
            m = np.array(vals[want - 16:], np.float64).reshape(4, 4)
            if not np.all(np.isfinite(m)):
                raise DatasetError(f"{p}, line {ln}: NaN or Inf")
            if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
                raise DatasetError(f"{p}, line {ln}: last matrix row is {m[3].tolist()}, "
                                   "expected [0, 0, 0, 1]")
            r = m[:3, :3]
            if np.abs(r.T @ r - np.eye(3)).max() > 1e-3 or np.linalg.det(r) < 0:
                raise DatasetError(f"{p}, line {ln}: rotation part is not a rotation matrix")
            if frame in out:
                raise DatasetError(f"{p}, line {ln}: frame {frame} appears twice")
            out[frame] = m
    if not out:
        raise DatasetError(f"{p}: no extrinsics rows"
                           + (f" for camera {camera}" if has_cam else ""))
    return out


def read_vkitti_intrinsics(path: PathLike, camera: int = 0) -> np.ndarray:
    """Parse a Virtual KITTI 2 ``intrinsic.txt`` into one camera matrix.

    Args:
        path: The text file (header ``frame cameraID K[0,0] K[1,1] K[0,2] K[1,2]``, then
            one space-separated row per frame and camera).
        camera: The camera whose rows are read.

    Returns:
        ``(3, 3)`` float64 ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``.

    Raises:
        DatasetError: Wrong column count, non-numeric values, no row for ``camera``, or
            values that change between frames (one matrix per condition is supported);
            the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise DatasetNotFoundError(f"VKITTI intrinsics file not found: {p}")
    first: np.ndarray | None = None
    with open(p, encoding="utf-8") as f:
        header = f.readline()
        if not header.strip():
            raise DatasetError(f"{p}, line 1: empty file (expected a header line)")
        for ln, line in enumerate(f, 2):
            parts = line.split()
            if not parts:
                continue
            if len(parts) != 6:
                raise DatasetError(f"{p}, line {ln}: {len(parts)} columns, expected 6 "
                                   "(frame cameraID fx fy cx cy)")
            try:
                vals = np.array([float(v) for v in parts])
            except ValueError:
                raise DatasetError(f"{p}, line {ln}: non-numeric value") from None
            if int(vals[1]) != camera:
                continue
            if first is None:
                first = vals[2:]
            elif not np.allclose(vals[2:], first, rtol=1e-6, atol=1e-6):
                raise DatasetError(f"{p}, line {ln}: intrinsics {vals[2:].tolist()} differ from "
                                   f"the first frame's {first.tolist()} (per-frame camera "
                                   "matrices are not supported)")
    if first is None:
        raise DatasetError(f"{p}: no intrinsics rows for camera {camera}")
    fx, fy, cx, cy = first.tolist()
    return validate_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], str(p))


def check_forward_motion(c2w: np.ndarray, min_step: float = 0.05,
                         min_fraction: float = 0.8) -> tuple[bool, float, float]:
    """Check that camera centres move along the camera's +z (forward) axis.

    Args:
        c2w: ``(N, 4, 4)`` camera-to-world transforms.
        min_step: Steps shorter than this (metres) are ignored (standing still).
        min_fraction: Fraction of moving steps that must point forward.

    Returns:
        ``(ok, forward_fraction, median_step_m)``. A sequence that never moves passes.
    """
    c = c2w[:, :3, 3]
    steps = np.diff(c, axis=0)
    length = np.linalg.norm(steps, axis=1)
    moving = length > min_step
    if not moving.any():
        return True, 1.0, 0.0
    fwd = c2w[:-1, :3, 2]
    cosang = np.einsum("ij,ij->i", steps[moving], fwd[moving]) / length[moving]
    frac = float(np.mean(cosang > 0.3))
    return frac >= min_fraction, frac, float(np.median(length[moving]))


def _find_v1(root: Path, world: str, var: str) -> tuple[Path | None, list[Path]]:
    rgb = [root / "vkitti_1.3.1_rgb" / world / var, root / world / var, root / "rgb" / world / var]
    ext = [root / "vkitti_1.3.1_extrinsicsgt" / f"{world}_{var}.txt",
           root / f"{world}_{var}.txt", root.parent / "vkitti_1.3.1_extrinsicsgt" /
           f"{world}_{var}.txt"]
    return next((d for d in rgb if d.is_dir()), None), ext


def _find_depth(root: Path, rel: Path, archives: tuple[str, ...], bare: bool) -> Path | None:
    """The depth folder ``rel`` under ``root/<archive>``, ``root/../<archive>`` or ``root``.

    ``root`` itself only with ``bare`` (not for 1.3.1, whose bare ``<world>/<variation>``
    is the RGB folder).
    """
    cands = [root / rel] if bare else []
    cands += [b / a / rel for a in archives for b in (root, root.parent)]
    return next((d for d in cands if d.is_dir()), None)


def _depth_for(files: list[Path], frames: list[int], ddir: Path | None,
               name: str) -> list[Path] | None:
    """The depth file of every frame (``name % frame`` in ``ddir``), None without ``ddir``."""
    if ddir is None:
        return None
    out = [ddir / (name % fr) for fr in frames]
    for fp, dp in zip(files, out):
        if not dp.is_file():
            raise DatasetError(f"Virtual KITTI depth file missing: {dp} (for image {fp})")
    return out


def _find_v2(root: Path, scene: str, var: str, camera: int) -> tuple[Path | None, list[Path]]:
    rel = Path(scene) / var / "frames" / "rgb" / f"Camera_{camera}"
    rgb = [root / rel, root / "vkitti_2.0.3_rgb" / rel]
    ext = [root / scene / var / "extrinsic.txt",
           root / "vkitti_2.0.3_textgt" / scene / var / "extrinsic.txt",
           root.parent / "vkitti_2.0.3_textgt" / scene / var / "extrinsic.txt"]
    return next((d for d in rgb if d.is_dir()), None), ext


def load_vkitti(
    root: PathLike,
    scene: str | int = "0006",
    variations: Sequence[str] = ("morning", "overcast", "rain", "sunset", "fog", "clone"),
    *,
    version: str | int = "auto",
    camera: int = 0,
    extrinsics_dir: PathLike | None = None,
    convention: str = "w2c",
    check_motion: bool = True,
    tolerance: float = 2.0,
) -> Route:
    """Load one Virtual KITTI scene under several variations, with camera-to-world poses.

    Args:
        root: Dataset root (see the module docstring for the layouts searched).
        scene: World/scene id: ``"0006"``, ``6`` or ``"Scene06"`` (the paper's scene).
        variations: Variations (conditions) to load, in order.
        version: ``1`` (1.3.1), ``2`` (2.x) or ``"auto"`` (whichever layout exists).
        camera: 2.x stereo camera (0 = left, 1 = right).
        extrinsics_dir: Folder holding the extrinsics files if not found next to the RGB.
        convention: How to read the stored matrix: ``"w2c"`` (official) or ``"c2w"``.
        check_motion: Verify that the camera moves forward (see module docstring).
        tolerance: Ground-truth tolerance in frames (frame index = place).

    Returns:
        An aligned route (frame index = place) with poses and intrinsics, and depth for the
        variations whose depth folder exists.

    Raises:
        DatasetNotFoundError: Missing RGB folder or extrinsics file.
        DatasetError: Frame-count mismatch between variations, frames without extrinsics or
            (when the variation has a depth folder) without a depth file, a malformed
            ``intrinsic.txt``, or a failed motion check.
    """
    if convention not in ("w2c", "c2w"):
        raise GanlocValueError(f"convention: expected 'w2c' or 'c2w', got {convention!r}")
    variations = name_list(variations, "variations", "variation")
    rootp = Path(root)
    if not rootp.is_dir():
        raise DatasetNotFoundError(f"Virtual KITTI root not found: {rootp}")
    world, scene2 = _scene_ids(scene)
    ver = str(version)
    if ver not in ("auto", "1", "2"):
        raise GanlocValueError(f"version: expected 1, 2 or 'auto', got {version!r}")
    if ver == "auto":
        if _find_v1(rootp, world, variations[0])[0] is not None:
            ver = "1"
        elif _find_v2(rootp, scene2, variations[0], camera)[0] is not None:
            ver = "2"
        else:
            raise DatasetNotFoundError(
                f"Virtual KITTI: no RGB folder for scene {scene!r} / {variations[0]!r} under "
                f"{rootp} (tried vkitti_1.3.1_rgb/{world}/{variations[0]} and "
                f"{scene2}/{variations[0]}/frames/rgb/Camera_{camera})")
    images: dict[str, list[Path]] = {}
    poses: dict[str, np.ndarray] = {}
    depth: dict[str, list[Path]] = {}
    intr: dict[str, np.ndarray] = {}
    for var in variations:
        if ver == "1":
            rgb, ext = _find_v1(rootp, world, var)
            ext_name = f"{world}_{var}.txt"
            ddir = _find_depth(rootp, Path(world) / var, ("vkitti_1.3.1_depthgt", "depth"),
                               bare=False)
            dname = "%05d.png"
        else:
            rgb, ext = _find_v2(rootp, scene2, var, camera)
            ext_name = f"{scene2}/{var}/extrinsic.txt"
            ddir = _find_depth(rootp, Path(scene2) / var / "frames" / "depth" / f"Camera_{camera}",
                               ("vkitti_2.0.3_depth",), bare=True)
            dname = "depth_%05d.png"
        if rgb is None:
            sid = scene2 if ver == "2" else world
            raise DatasetNotFoundError(f"Virtual KITTI {ver}.x: RGB folder for {sid}/{var} not "
                                       f"found under {rootp}")
        if extrinsics_dir is not None:
            ext = [Path(extrinsics_dir) / ext_name, Path(extrinsics_dir) / Path(ext_name).name]
        ext_path = next((e for e in ext if e.is_file()), None)
        if ext_path is None:
            raise DatasetNotFoundError(f"Virtual KITTI extrinsics not found for {var}: tried "
                                       f"{[str(e) for e in ext]}")
        files = list_images(rgb)
        if not files:
            raise DatasetError(f"Virtual KITTI: no images in {rgb}")
        frames = []
        for fp in files:
            m = re.search(r"(\d+)(?!.*\d)", fp.stem)
            if m is None:
                raise DatasetError(f"cannot read a frame number from {fp}")
            frames.append(int(m.group(1)))
        mats = read_vkitti_extrinsics(ext_path, camera if ver == "2" else None)
        missing = [fr for fr in frames if fr not in mats]
        if missing:
            raise DatasetError(f"{ext_path}: no extrinsics for frame(s) {missing[:5]} of {rgb}")
        stored = np.stack([mats[fr] for fr in frames])
        c2w = invert_se3(stored) if convention == "w2c" else stored
        if check_motion:
            ok, frac, med = check_forward_motion(c2w)
            if not ok:
                alt = stored if convention == "w2c" else invert_se3(stored)
                ok_alt = check_forward_motion(alt)[0]
                hint = (f"; the file reads correctly as convention="
                        f"{'c2w' if convention == 'w2c' else 'w2c'!r}") if ok_alt else ""
                raise DatasetError(f"{ext_path}: camera centres do not move forward along the "
                                   f"camera z axis ({frac:.0%} of moving steps forward, median "
                                   f"step {med:.2f} m) with convention={convention!r}{hint}")
            if med and not 0.05 <= med <= 5.0:
                logger.warning("%s: median step between frames is %.2f m (expected about "
                               "0.5-1.5 m for VKITTI); check the units/convention", ext_path, med)
        images[var] = files
        poses[var] = pose_from_matrix(c2w)
        dfiles = _depth_for(files, frames, ddir, dname)
        if dfiles is not None:
            depth[var] = dfiles
        intr[var] = VKITTI_INTRINSICS.copy()
        if ver == "2" and (ext_path.parent / "intrinsic.txt").is_file():
            intr[var] = read_vkitti_intrinsics(ext_path.parent / "intrinsic.txt", camera)
    counts = {v: len(f) for v, f in images.items()}
    if len(set(counts.values())) != 1:
        raise DatasetError(f"Virtual KITTI scene {scene!r}: variations have different frame "
                           f"counts {counts}")
    return Route("vkitti", images, poses=poses, gt_mode="place", tolerance=tolerance,
                 roles={"database": variations[0], "query": variations[-1]},
                 meta={"source": str(rootp), "version": ver, "scene": world, "camera": camera,
                       "intrinsics": intr[variations[0]].tolist(),
                       "pose_convention": "camera-to-world = inv(extrinsic)"},
                 depth=depth, intrinsics=intr)
