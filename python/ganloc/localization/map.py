"""A localization map: one traversal of a route, built once, queried many times.

On disk a map is a folder (written to a temporary sibling and renamed, so it appears
complete or not at all)::

    MAP/manifest.json     format + version, ganloc version, source, camera, settings, and
                          every file's size, shape, dtype and SHA-256
    MAP/names.json        the database images' names (relative to the condition folder)
    MAP/poses.npy         (N, 7) float64 camera-to-world poses [x, y, z, qw, qx, qy, qz]
    MAP/fused.npy         (N, h, w) or (N, K, h, w) float32 fused maps (retrieval)
    MAP/coarse.npy        (N, P) float32 unit vectors of the pooled fused maps (shortlist)
    MAP/prepared.npy      (N, W) or (N, K, W) uint32 fused maps prepared for SSIM
                          (:func:`ganloc.prepare_database`: scoring skips their statistics;
                          3.5 x the size of fused.npy; optional)
    MAP/sequence.npy      (N, h, w) uint8 SeqSLAM-preprocessed images (the stream's pixel term)
    MAP/kp_offsets.npy    (N + 1,) int64: image i's keypoints are rows offsets[i]:offsets[i+1]
    MAP/kp_uv.npy         (M, 2) float32 keypoint pixels        } only keypoints with depth,
    MAP/kp_desc.npy       (M, dim) uint8 descriptors            } and only for a map whose
    MAP/kp_xyz.npy        (M, 3) float64 world points           } data has depth
    MAP/dense_gray.npy    (N, H, W) uint8 gray images    } dense pose refinement
    MAP/dense_depth.npy   (N, H, W) float32 z-depth (m)  } (:mod:`ganloc.localization.refine`;
                                                           data with depth; optional)

Arrays are opened memory-mapped (``np.load(mmap_mode="r")``), so a map larger than RAM is
never read whole; :meth:`Map.load` checks every file's size (truncation) and, unless
``verify=False``, its SHA-256 (corruption), naming the file.

The fused maps are named by the generator's and the read-out's digests
(:attr:`ganloc.localization.FusedFeatures.identity`): a :class:`~ganloc.localization.Localizer`
refuses features of another network.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Mapping, Optional, Union

import numpy as np

from ganloc._logging import logger
from ganloc.exceptions import DatasetError, ParameterError, ShapeError, check_ndim
from ganloc.localization.features import FusedFeatures, MapError, Readout
from ganloc.localization.pnp import LocalFeatures, lift_keypoints

__all__ = ["MAP_FORMAT", "MAP_VERSION", "Map", "coarse_vectors"]

MAP_FORMAT = "ganloc-map"
#: The map format this ganloc reads and writes (bumped whenever a file's meaning changes).
MAP_VERSION = 1
#: Pooled size of each fused map in the coarse shortlist vectors.
COARSE_SIDE = 8
#: The local features of a map built without arguments.
DEFAULT_LOCAL_FEATURES = LocalFeatures()

PathLike = Union[str, "os.PathLike[str]"]


def coarse_vectors(fused: np.ndarray) -> np.ndarray:
    """(N, P) float32 unit vectors: each fused map area-pooled to 8 x 8, standardised.

    Their dot products rank the database for the shortlist that exact SSIM then rescores.
    """
    import cv2

    f = np.asarray(fused, np.float32)
    if f.ndim == 3:
        f = f[:, None]
    n, k = f.shape[:2]
    out = np.empty((n, k, COARSE_SIDE * COARSE_SIDE), np.float32)
    for i in range(n):
        for j in range(k):
            p = cv2.resize(f[i, j], (COARSE_SIDE, COARSE_SIDE), interpolation=cv2.INTER_AREA)
            p = p.ravel() - p.mean()
            out[i, j] = p / max(float(np.linalg.norm(p)), 1e-12)
    flat = out.reshape(n, -1) / np.float32(np.sqrt(k))
    return flat


def sequence_images(images: np.ndarray, preset: str = "openseqslam") -> np.ndarray:
    """SeqSLAM's view of RGB images, as the place-recognition table's ``seqslam`` sees them.

    Area-resampled grayscale at the preset's size, then its normalisation (OpenSeqSLAM:
    64 x 32, patch-normalised).

    Returns:
        (N, h, w) uint8 (or float32 for a local-contrast preset).
    """
    from ganloc.data.images import gray_images
    from ganloc.evaluation.seqslam import preprocess, seqslam_params

    p = seqslam_params(preset)
    w, h = p.image_size
    return np.asarray(preprocess(gray_images(images, (h, w)), p))


class _Writer:
    """Growable .npy files written chunk by chunk (so a build never holds the whole map)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.parts: dict[str, list[Path]] = {}

    def add(self, name: str, arr: np.ndarray) -> None:
        files = self.parts.setdefault(name, [])
        p = self.folder / f".{name}.part{len(files):05d}.npy"
        np.save(p, np.ascontiguousarray(arr), allow_pickle=False)
        files.append(p)

    def finish(self, name: str, tail: tuple[int, ...], dtype: Any) -> Path:
        files = self.parts.pop(name, [])
        parts = [np.load(p, mmap_mode="r", allow_pickle=False) for p in files]
        n = sum(p.shape[0] for p in parts)
        out = self.folder / f"{name}.npy"
        arr = np.lib.format.open_memmap(out, mode="w+", dtype=dtype, shape=(n, *tail))
        row = 0
        for p in parts:
            arr[row:row + p.shape[0]] = p
            row += p.shape[0]
        arr.flush()
        del arr, parts
        for p in files:
            p.unlink()
        return out


class Map:
    """A localization map (see the module docstring for the files).

    Use :meth:`build` (from a :class:`~ganloc.data.Route` condition) or :meth:`load`
    (from a map folder); :meth:`save` writes it elsewhere.

    Attributes:
        path: The map folder.
        manifest: The parsed ``manifest.json``.
        names: Database image names, (N,).
        poses: (N, 7) float64 camera-to-world poses.
        fused: (N, h, w) or (N, K, h, w) float32 fused maps (memory-mapped).
        coarse: (N, P) float32 shortlist vectors (memory-mapped).
        prepared: (N, W) or (N, K, W) uint32 prepared fused maps (memory-mapped), or None.
        sequence: (N, h, w) uint8 SeqSLAM-preprocessed images (memory-mapped).
        intrinsics: 3 x 3 camera matrix of the database images, or None.
        image_size: (H, W) of the database images.
    """

    def __init__(self, path: Path, manifest: dict[str, Any], *, owned: bool = False) -> None:
        self.path = Path(path)
        self.manifest = manifest
        self._owned = owned   # a build without a destination: a temporary folder
        self.names: list[str] = json.loads((self.path / "names.json").read_text())
        arr = self._array
        self.poses = np.asarray(arr("poses"), np.float64)
        self.fused = arr("fused")
        self.coarse = arr("coarse")
        self.prepared: Optional[np.ndarray] = (
            arr("prepared") if "prepared.npy" in manifest.get("files", {}) else None)
        self.sequence = arr("sequence")
        k = manifest.get("intrinsics")
        self.intrinsics = None if k is None else np.asarray(k, np.float64)
        self.image_size: tuple[int, int] = (int(manifest["image_size"][0]),
                                            int(manifest["image_size"][1]))
        lf = manifest.get("local_features")
        self.local_features = None if lf is None else LocalFeatures(**lf)
        self.dense_gray: Optional[np.ndarray] = None
        self.dense_depth: Optional[np.ndarray] = None
        if "dense_gray.npy" in manifest.get("files", {}):
            self.dense_gray, self.dense_depth = arr("dense_gray"), arr("dense_depth")
        if self.has_keypoints:
            self.kp_offsets = np.asarray(arr("kp_offsets"), np.int64)
            self.kp_uv = arr("kp_uv")
            self.kp_desc = arr("kp_desc")
            self.kp_xyz = arr("kp_xyz")

    def __del__(self) -> None:
        if getattr(self, "_owned", False):  # a build without ``out``: its temporary parent
            shutil.rmtree(self.path.parent, ignore_errors=True)

    def _array(self, name: str) -> np.ndarray:
        a: np.ndarray = np.load(self.path / f"{name}.npy", mmap_mode="r", allow_pickle=False)
        return a

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return len(self.names)

    @property
    def has_depth(self) -> bool:
        """Whether the map's images had depth (then PnP is possible)."""
        return bool(self.manifest.get("has_depth"))

    @property
    def has_keypoints(self) -> bool:
        """Whether the map holds local features with 3-D points."""
        return self.manifest.get("local_features") is not None

    @property
    def identity(self) -> dict[str, str]:
        """The generator's and the read-out's digests the fused maps were made with."""
        f = self.manifest["features"]
        return {"generator_sha256": f["generator_sha256"],
                "readout_sha256": f["readout_sha256"]}

    @property
    def readout(self) -> Readout:
        """The read-out the fused maps were made with."""
        return Readout.from_dict(self.manifest["features"]["readout"], "map readout")

    @property
    def has_dense(self) -> bool:
        """Whether the map holds its gray images and depth (dense pose refinement)."""
        return self.dense_gray is not None

    def keypoints(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(uv (m, 2), desc (m, dim), xyz (m, 3))`` of database image ``i``."""
        a, b = int(self.kp_offsets[i]), int(self.kp_offsets[i + 1])
        return (np.asarray(self.kp_uv[a:b]), np.asarray(self.kp_desc[a:b]),
                np.asarray(self.kp_xyz[a:b]))

    def features(self, device: Optional[str] = None) -> FusedFeatures:
        """The generator and read-out this map was built with (from the recorded source).

        Raises:
            MapError: The source is gone or now holds another generator.
        """
        src = str(self.manifest["features"]["source"])
        if src != "bundled" and Path(src).is_file():  # FusedFeatures.from_files
            feats = FusedFeatures.from_files(src, self.readout, device=device)
        else:
            feats = FusedFeatures.resolve(src, device)
        self.check_features(feats)
        return feats

    def check_features(self, feats: FusedFeatures) -> None:
        """Raise :class:`MapError` unless ``feats`` is the network the map was built with."""
        mine, theirs = self.identity, feats.identity
        for k, what in (("generator_sha256", "generator"), ("readout_sha256", "read-out")):
            if mine[k] != theirs[k]:
                raise MapError(
                    f"map {self.path}: built with another {what} than the one given "
                    f"({mine[k][:12]} in the map's manifest, {theirs[k][:12]} from "
                    f"{feats.source}); localize with the features the map was built with, or "
                    "rebuild the map")

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, route: Any, condition: str, features: FusedFeatures, *,
              out: Optional[PathLike] = None,
              local_features: Optional[LocalFeatures] = DEFAULT_LOCAL_FEATURES,
              indices: Any = None, sequence_preset: str = "openseqslam",
              chunk: int = 64, overwrite: bool = False, progress: bool = True,
              source: Optional[Mapping[str, Any]] = None, prepare: bool = True,
              dense: bool = True) -> Map:
        """Build a map of one condition of a route.

        Args:
            route: A :class:`ganloc.data.Route` with poses for ``condition``.
            condition: The traversal to map.
            features: The generator + read-out of the fused maps.
            out: Map folder to write (must not exist unless ``overwrite``); None = a
                temporary folder removed with the object (:meth:`save` keeps it).
            local_features: Keypoints for PnP (only when the condition has depth and
                intrinsics); None = retrieval and interpolation only.
            indices: Subset of the condition's images (e.g. leave places out); None = all.
            sequence_preset: SeqSLAM preset whose preprocessing makes ``sequence.npy``.
            chunk: Images read and processed at a time (bounds memory).
            overwrite: Replace an existing ``out``.
            progress: Show a progress bar.
            source: Free-form provenance recorded in the manifest (dataset root, loader).
            prepare: Also store the fused maps prepared for SSIM (``prepared.npy``, 3.5 x
                ``fused.npy``): retrieval then skips each candidate's per-map statistics
                (same scores, ~7 x faster for a shortlist of 16). False = smaller map.
            dense: Also store the gray images and their depth (``dense_gray.npy``,
                ``dense_depth.npy``; 5 bytes a pixel) for dense pose refinement (only when
                the condition has depth and intrinsics).

        Returns:
            The map, opened from its folder.

        Raises:
            DatasetError: No poses, non-finite poses, or depth files missing.
            ParameterError: An empty selection.
        """
        if not route.has_poses:
            raise DatasetError(f"route {route.name!r}: a map needs camera poses "
                               f"({condition!r} has none; a folder needs poses.csv)")
        idx = route.indices(condition, indices)
        if idx.size == 0:
            raise ParameterError("indices: the map would hold no images")
        poses = np.asarray(route.poses(condition), np.float64)[idx]
        if not np.all(np.isfinite(poses)):
            raise DatasetError(f"route {route.name!r}: poses of {condition!r} are not finite")
        has_depth = bool(route.has_depth(condition)) if hasattr(route, "has_depth") else False
        k = None
        if hasattr(route, "has_intrinsics") and route.has_intrinsics(condition):
            k = np.asarray(route.intrinsics(condition), np.float64)
        use_kp = local_features is not None and has_depth and k is not None
        use_dense = bool(dense) and has_depth and k is not None
        if has_depth and k is None:
            logger.warning("map: %s has depth but no intrinsics; PnP is off", condition)
        names = [str(route.images[condition][int(i)].name) for i in idx]
        if len(set(names)) != len(names):
            names = [str(Path(route.images[condition][int(i)]).relative_to(
                Path(route.images[condition][0]).parent.parent)) for i in idx]
        t0 = time.perf_counter()
        owned = out is None
        target = (Path(tempfile.mkdtemp(prefix="ganloc-map-")) / "map" if out is None
                  else Path(out))
        try:
            m = cls._build_into(target, route, condition, features, idx, poses, has_depth, k,
                                use_kp, local_features, names, sequence_preset, chunk,
                                overwrite, progress, source, prepare, use_dense)
        except BaseException:
            if owned:  # a failed build without ``out`` leaves no temporary folder behind
                shutil.rmtree(target.parent, ignore_errors=True)
            raise
        m._owned = owned
        logger.info("map: %d images of %s (%d keypoints with depth) in %.1f s%s", idx.size,
                    condition, int(m.kp_offsets[-1]) if m.has_keypoints else 0,
                    time.perf_counter() - t0, f" -> {out}" if out is not None else "")
        return m

    @classmethod
    def _build_into(cls, target: Path, route: Any, condition: str, features: FusedFeatures,
                    idx: np.ndarray, poses: np.ndarray, has_depth: bool,
                    k: Optional[np.ndarray], use_kp: bool,
                    local_features: Optional[LocalFeatures], names: list[str],
                    sequence_preset: str, chunk: int, overwrite: bool, progress: bool,
                    source: Optional[Mapping[str, Any]], prepare: bool,
                    use_dense: bool = False) -> Map:
        """The body of :meth:`build`: write the map folder ``target`` and open it."""
        from ganloc._core import __version__
        from ganloc.data.base import atomic_directory

        with atomic_directory(target, overwrite=overwrite) as d:
            d = Path(d)
            w = _Writer(d)
            image_size: Optional[tuple[int, int]] = None
            n_kp = [0]
            bar: Any = None
            if progress:
                from tqdm.auto import tqdm
                bar = tqdm(total=idx.size, desc=f"map {condition}", unit="img")
            fused_shape: tuple[int, ...] = ()
            seq_shape: tuple[int, ...] = ()
            seq_dtype: Any = np.uint8
            coarse_dim = 0
            prep_shape: tuple[int, ...] = ()
            for a in range(0, idx.size, chunk):
                sel = idx[a:a + chunk]
                imgs = route.load_images(condition, sel)
                if image_size is None:
                    image_size = (int(imgs.shape[1]), int(imgs.shape[2]))
                elif imgs.shape[1:3] != image_size:
                    raise DatasetError(
                        f"route {route.name!r}: images of {condition!r} differ in size "
                        f"({image_size} and {imgs.shape[1:3]} from "
                        f"{route.images[condition][int(sel[0])]}); a map needs one camera")
                fused = features.extract(imgs)
                w.add("fused", fused)
                fused_shape = fused.shape[1:]
                cv = coarse_vectors(fused)
                coarse_dim = cv.shape[1]
                w.add("coarse", cv)
                if prepare:
                    prep = features.prepare(fused)
                    prep_shape = prep.shape[1:]
                    w.add("prepared", prep)
                seq = sequence_images(imgs, sequence_preset)
                seq_shape, seq_dtype = seq.shape[1:], seq.dtype
                w.add("sequence", seq)
                depths = [_depth(route, condition, int(i), imgs.shape[1:3])
                          for i in sel] if use_kp or use_dense else []
                if use_dense:
                    import cv2

                    w.add("dense_gray", np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
                                                  for im in imgs]))
                    w.add("dense_depth", np.stack(depths).astype(np.float32))
                if use_kp:
                    assert local_features is not None and k is not None
                    uvs, descs, xyzs, counts = [], [], [], []
                    for j, depth in enumerate(depths):
                        uv, desc = local_features.detect(imgs[j])
                        xyz = lift_keypoints(uv, depth, k, poses[a + j])
                        ok = np.all(np.isfinite(xyz), axis=1)
                        uvs.append(uv[ok])
                        descs.append(desc[ok])
                        xyzs.append(xyz[ok])
                        counts.append(int(ok.sum()))
                    w.add("kp_uv", np.concatenate(uvs).astype(np.float32))
                    w.add("kp_desc", np.concatenate(descs).astype(np.uint8))
                    w.add("kp_xyz", np.concatenate(xyzs).astype(np.float64))
                    w.add("kp_count", np.asarray(counts, np.int64))
                    n_kp[0] += sum(counts)
                if bar is not None:
                    bar.update(sel.size)
            if bar is not None:
                bar.close()
            assert image_size is not None
            w.finish("fused", fused_shape, np.float32)
            w.finish("coarse", (coarse_dim,), np.float32)
            if prepare:
                w.finish("prepared", prep_shape, np.uint32)
            w.finish("sequence", seq_shape, seq_dtype)
            if use_dense:
                w.finish("dense_gray", image_size, np.uint8)
                w.finish("dense_depth", image_size, np.float32)
            np.save(d / "poses.npy", poses, allow_pickle=False)
            if use_kp:
                assert local_features is not None
                w.finish("kp_uv", (2,), np.float32)
                w.finish("kp_desc", (local_features.dim,), np.uint8)
                w.finish("kp_xyz", (3,), np.float64)
                counts_path = w.finish("kp_count", (), np.int64)
                counts_arr = np.load(counts_path)
                np.save(d / "kp_offsets.npy",
                        np.concatenate([[0], np.cumsum(counts_arr)]).astype(np.int64))
                counts_path.unlink()
            (d / "names.json").write_text(json.dumps(names), encoding="utf-8")
            manifest: dict[str, Any] = {
                "format": MAP_FORMAT, "version": MAP_VERSION, "ganloc_version": __version__,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "source": {"route": route.name, "condition": condition,
                           **dict(source or {})},
                "n_images": int(idx.size), "image_size": list(image_size),
                "intrinsics": None if k is None else k.tolist(),
                "has_depth": has_depth,
                "features": {"source": features.source, **features.identity,
                             "readout": features.readout.to_dict()},
                "local_features": local_features.to_dict() if use_kp and local_features
                else None,
                "sequence_preset": sequence_preset,
            }
            manifest["files"] = _describe_files(d)
            (d / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        return cls.load(target, verify=False)

    def save(self, out: PathLike, *, overwrite: bool = False) -> Path:
        """Copy the map to the folder ``out`` (atomically; new unless ``overwrite``).

        Returns:
            The folder.
        """
        from ganloc.data.base import atomic_directory

        with atomic_directory(out, overwrite=overwrite) as d:
            for name in [*self.manifest["files"], "manifest.json"]:
                shutil.copy2(self.path / name, Path(d) / name)
        return Path(out)

    # ------------------------------------------------------------------ load
    @classmethod
    def load(cls, path: PathLike, *, verify: bool = True) -> Map:
        """Open a map folder (arrays memory-mapped).

        Args:
            path: The map folder.
            verify: Check every file's SHA-256 (reads each file once, streamed); sizes
                are always checked.

        Raises:
            MapError: Not a map, another format version, a missing, truncated or
                corrupted file (naming it).
        """
        from ganloc.utils.files import file_sha256

        p = Path(path)
        man_path = p / "manifest.json"
        if not p.is_dir():
            raise MapError(f"map: no such folder: {p}")
        try:
            man = json.loads(man_path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise MapError(f"map: cannot read {man_path}: {e}") from None
        if not isinstance(man, dict) or man.get("format") != MAP_FORMAT:
            raise MapError(f"map: {man_path} is not a ganloc map manifest")
        if man.get("version") != MAP_VERSION:
            raise MapError(f"map: {p} is a ganloc map of format version {man.get('version')} "
                           f"(made by ganloc {man.get('ganloc_version')}); this ganloc reads "
                           f"version {MAP_VERSION}: rebuild it with ganloc map build")
        files = man.get("files")
        if not isinstance(files, dict):
            raise MapError(f"map: {man_path} lists no files")
        for name, info in files.items():
            f = p / name
            if not f.is_file():
                raise MapError(f"map: missing file {f}")
            size = f.stat().st_size
            if size != info.get("bytes"):
                raise MapError(f"map: {f} is truncated or changed ({size} bytes, the manifest "
                               f"says {info.get('bytes')})")
            if verify and file_sha256(f) != info.get("sha256"):
                raise MapError(f"map: {f} is corrupted (its SHA-256 differs from the "
                               "manifest's)")
        try:
            m = cls(p, man)
            n = int(man["n_images"])
        except (ValueError, OSError, KeyError, TypeError) as e:
            raise MapError(f"map: {p} cannot be opened ({man_path} or its files are not "
                           f"what a ganloc map holds: {e})") from None
        for name in ("poses", "fused", "coarse", "sequence", "prepared", "dense_gray",
                     "dense_depth"):
            if getattr(m, name) is not None and getattr(m, name).shape[0] != n:
                raise MapError(f"map: {p / (name + '.npy')} has "
                               f"{getattr(m, name).shape[0]} rows, the map {n} images")
        if len(m.names) != n:
            raise MapError(f"map: {p / 'names.json'} has {len(m.names)} names for {n} images")
        if not np.all(np.isfinite(m.poses)):
            raise MapError(f"map: {p / 'poses.npy'} holds non-finite poses")
        return m

    def __repr__(self) -> str:
        src = self.manifest["source"]
        return (f"Map({len(self)} images of {src.get('route')}/{src.get('condition')}, "
                f"{'with' if self.has_keypoints else 'without'} 3-D keypoints, {self.path})")


def check_images(images: Any, size: tuple[int, int], name: str = "images") -> np.ndarray:
    """``images`` as (N, H, W, 3) uint8 RGB of the map's ``size`` (a clear error if not)."""
    a = np.asarray(images)
    if a.dtype != np.uint8:
        raise TypeError(f"{name}: expected uint8 RGB images, got dtype {a.dtype}")
    if a.ndim == 3:
        a = a[None]
    check_ndim(a, name, 4, "(N, H, W, 3)")
    if a.shape[-1] != 3:
        raise ShapeError(f"{name}: expected (N, H, W, 3) RGB images, got shape {a.shape}")
    if a.shape[1:3] != size:
        raise ShapeError(f"{name}: images of {a.shape[1]} x {a.shape[2]} pixels; the map's "
                         f"are {size[0]} x {size[1]} (the same camera is needed: resize "
                         "them, or build the map at this size)")
    return a


def _depth(route: Any, condition: str, i: int, shape: tuple[int, int]) -> np.ndarray:
    """Image ``i``'s z-depth at the image's size (a clear error when it is not)."""
    depth: np.ndarray = route.load_depth(condition, i, shape=shape)
    if depth.shape != tuple(shape):
        raise DatasetError(f"depth of {route.images[condition][i]} is {depth.shape}, the "
                           f"image {tuple(shape)}")
    return depth


def _describe_files(d: Path) -> dict[str, Any]:
    from ganloc.utils.files import file_sha256

    out = {}
    for f in sorted(d.iterdir()):
        if f.name == "manifest.json" or f.name.startswith("."):
            continue
        info: dict[str, Any] = {"bytes": f.stat().st_size, "sha256": file_sha256(f)}
        if f.suffix == ".npy":
            a = np.load(f, mmap_mode="r", allow_pickle=False)
            info.update(shape=list(a.shape), dtype=str(a.dtype))
            del a
        out[f.name] = info
    return out
