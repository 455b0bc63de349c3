"""Where am I? 6-DoF poses of new images against a :class:`~ganloc.localization.Map`.

Per query (:meth:`Localizer.localize`):

1. **Retrieval**: the query's fused maps against the map's: the map is ranked by the dot
   products of the pooled maps (:func:`~ganloc.localization.map.coarse_vectors`), and the
   ``shortlist`` best are rescored by exact fused-map SSIM (the score place recognition
   uses). The ``top_k`` best are the candidates.
2. **Geometric verification** (maps with depth): SIFT (or ORB) keypoints of the query are
   matched to each candidate's keypoints (mutual nearest neighbours + Lowe's ratio test),
   whose pixels the map lifted to world points with depth and pose; ``cv2.solvePnPRansac``
   + Levenberg-Marquardt refinement gives a pose per candidate, and the candidate with the
   most inliers wins. The correspondences of the winner's neighbours in the map (images
   whose PnP pose agrees) are then pooled and the pose solved once more.
   ``method = "pnp"``.
3. Otherwise (no depth, or fewer than ``min_inliers``): a score-weighted interpolation of
   the candidates near the best one (``"interpolated"``), or the best candidate's pose
   (``"retrieval"``, also when ``top_k = 1``).
4. **Dense refinement** (maps with their images and depth, ``refine=True``): whichever pose
   came out is aligned to the ``refine_images`` map images nearest it, every textured pixel
   with depth at once (:mod:`ganloc.localization.refine`); ``refined`` says whether the
   alignment was accepted. ``method`` keeps saying where the starting pose came from.

:meth:`Localizer.stream` is the causal sequence mode for a live camera: each
:meth:`LocalizationStream.update` adds one frame, and the SeqSLAM trajectory search over the
frames seen so far (never a future one) picks the place, which is then verified as above.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Optional, Sequence

import numpy as np

from ganloc.exceptions import ParameterError, ShapeError, check_bool, check_int
from ganloc.localization.features import FusedFeatures
from ganloc.localization.map import Map, check_images, coarse_vectors
from ganloc.localization.pnp import PnPResult, match_features_many, solve_pnp
from ganloc.localization.refine import DenseRefiner

if TYPE_CHECKING:
    from ganloc.localization.stream import LocalizationStream

__all__ = ["METHODS", "Localization", "Localizer", "average_poses", "check_settings",
           "method_counts"]

#: How a pose was obtained.
METHODS = ("pnp", "interpolated", "retrieval")


@dataclass(frozen=True)
class Localization:
    """The answer for one query image.

    Attributes:
        name: The query's name (file name), or None.
        pose: (7,) camera-to-world ``[x, y, z, qw, qx, qy, qz]``.
        method: ``"pnp"``, ``"interpolated"`` or ``"retrieval"``.
        place: Index of the matched database image (the PnP winner, else the best
            retrieved / sequence-matched one).
        place_name: Its name in the map.
        score: Its retrieval score (fused-map SSIM; in stream mode the single-frame score
            of the sequence's place).
        inliers: PnP inliers of the pose (0 unless ``method == "pnp"``).
        confidence: In [0, 1]: ``inliers / (inliers + min_inliers)`` for PnP, else the
            margin of the best score over the best score outside its neighbourhood (in
            stream mode ``1 - `` the sequence's uniqueness ratio), halved: an unverified
            pose is never as sure as a verified one.
        top_k: (K,) int64 candidate database indices, best first.
        top_k_scores: (K,) float32 their scores.
        refined: Whether dense refinement moved the pose (see
            :mod:`ganloc.localization.refine`).
    """

    name: Optional[str]
    pose: np.ndarray
    method: str
    place: int
    place_name: str
    score: float
    inliers: int
    confidence: float
    top_k: np.ndarray = field(repr=False)
    top_k_scores: np.ndarray = field(repr=False)
    refined: bool = False

    def row(self) -> dict[str, Any]:
        """The ``poses.csv`` row (see :func:`ganloc.localization.io.write_localizations`)."""
        x, y, z, qw, qx, qy, qz = (float(v) for v in self.pose)
        return {"name": self.name or "", "x": x, "y": y, "z": z, "qw": qw, "qx": qx, "qy": qy,
                "qz": qz, "place": self.place_name, "score": float(self.score),
                "method": self.method, "inliers": int(self.inliers),
                "confidence": float(self.confidence), "refined": int(self.refined)}


def method_counts(results: Iterable[Localization]) -> dict[str, int]:
    """How many poses each method gave (:data:`METHODS`), and how many were ``refined``."""
    rs = list(results)
    counts = {m: sum(r.method == m for r in rs) for m in METHODS}
    counts["refined"] = sum(bool(r.refined) for r in rs)
    return counts


def average_poses(poses: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Weighted mean pose: weighted mean position, Markley's weighted quaternion mean.

    Args:
        poses: (n, 7) camera-to-world poses.
        weights: (n,) non-negative weights (not all zero).

    Returns:
        (7,) pose with a unit quaternion (``w >= 0``).
    """
    w = np.asarray(weights, np.float64)
    w = w / w.sum()
    pos = (poses[:, :3] * w[:, None]).sum(0)
    q = poses[:, 3:] / np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    m = (q[:, :, None] * q[:, None, :] * w[:, None, None]).sum(0)
    _, vec = np.linalg.eigh(m)
    qm = vec[:, -1]
    if qm[0] < 0:
        qm = -qm
    return np.concatenate([pos, qm])


def _check_localizer_args(*, top_k: Any, shortlist: Any, min_inliers: Any,
                          ransac_iterations: Any, ratio: Any, reprojection_px: Any, pool: Any,
                          interp_radius: Any, max_offset: Any, refine: Any = True,
                          refine_images: Any = 3) -> None:
    """The :class:`Localizer` arguments' rules (types and ranges), naming the argument."""
    check_bool(refine, "refine")
    check_int(refine_images, "refine_images", 1, 64)
    check_int(top_k, "top_k", 1)
    check_int(shortlist, "shortlist", 0)
    check_int(min_inliers, "min_inliers", 4)
    check_int(ransac_iterations, "ransac_iterations", 1, 10**7)
    for nm, v, lo, hi in (("ratio", ratio, 0.0, 1.0),
                          ("reprojection_px", reprojection_px, 0.0, 1e3),
                          ("pool", pool, -1e-12, 1e6),
                          ("interp_radius", interp_radius, 0.0, 1e9),
                          ("max_offset", max_offset, 0.0, 1e9)):
        if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                and math.isfinite(v) and lo < v <= hi):
            raise ParameterError(f"{nm}: must be a number in ({lo:g}, {hi:g}], got {v!r}")


def check_settings(settings: Mapping[str, Any]) -> None:
    """Validate a ``[localize]`` table (when a configuration is loaded; no map needed).

    Raises:
        ParameterError, TypeError: The first bad setting, named ``localize.<key>``.
    """
    from ganloc.localization.pnp import LocalFeatures

    try:
        LocalFeatures.from_settings(settings)
        _check_localizer_args(**{k: settings[k] for k in Localizer.SETTINGS})
    except (ParameterError, TypeError, ValueError) as e:
        raise type(e)(f"localize.{e}") from None
    stream = settings["stream"]
    if not isinstance(stream, Mapping):
        raise ParameterError(f"localize.stream: expected a table, got {stream!r}")
    from ganloc.localization.stream import _check_stream_args

    try:
        _check_stream_args(**stream)
    except (ParameterError, TypeError, ValueError) as e:
        raise type(e)(f"localize.stream.{e}") from None


class Localizer:
    """Localize images against a :class:`Map` (module docstring for the method).

    Args:
        map: The map.
        features: The generator + read-out the map was built with; None = the one its
            manifest names (the bundled generator, or the run directory it came from).
            A different one is a :class:`~ganloc.localization.MapError`.
        top_k: Candidates verified per query (1 = no interpolation).
        shortlist: The database images ranked best by the pooled maps that exact SSIM
            rescores (maps of at most this many images are scored exhaustively; 0 = always
            exhaustive).
        min_inliers: PnP inliers needed for ``method = "pnp"``.
        ratio: Lowe's ratio test threshold.
        reprojection_px: RANSAC inlier threshold (pixels of the query image).
        ransac_iterations: RANSAC iterations per candidate.
        pool: Candidates whose PnP poses lie within this many metres of the winner's (and
            the winner's map neighbours within it) add their correspondences to a final
            solve; 0 = off.
        interp_radius: Candidates farther than this (metres) from the best one are left
            out of the interpolation (they are another place).
        max_offset: A PnP pose farther than this (metres) from the map pose of the image
            it was solved against, or turned by more than 45 degrees, is rejected (a
            degenerate solve on far or repeated structure).
        verify: Geometric verification by PnP (where the map has 3-D keypoints); False =
            interpolation / retrieval only.
        refine: Dense refinement of the pose (where the map has its images and depth).
        refine_images: Map images nearest the pose that refinement aligns to.
        refiner: The refinement's settings (None = :class:`DenseRefiner`'s defaults).
        device: Torch device of the feature extractor.
        threads: SSIM threads (None = all cores).
    """

    def __init__(self, map: Map, features: Optional[FusedFeatures] = None, *,
                 top_k: int = 5, shortlist: int = 16, min_inliers: int = 30,
                 ratio: float = 0.85, reprojection_px: float = 2.0,
                 ransac_iterations: int = 1000, pool: float = 5.0,
                 interp_radius: float = 10.0, max_offset: float = 10.0, verify: bool = True,
                 refine: bool = True, refine_images: int = 3,
                 refiner: Optional[DenseRefiner] = None,
                 device: Optional[str] = None, threads: Optional[int] = None) -> None:
        if not isinstance(map, Map):
            raise TypeError(f"map: expected a ganloc.localization.Map, got {type(map).__name__}")
        self.map = map
        if features is None:
            features = map.features(device)
        else:
            map.check_features(features)
        self.features = features
        _check_localizer_args(top_k=top_k, shortlist=shortlist, min_inliers=min_inliers,
                              ransac_iterations=ransac_iterations, ratio=ratio,
                              reprojection_px=reprojection_px, pool=pool,
                              interp_radius=interp_radius, max_offset=max_offset,
                              refine=refine, refine_images=refine_images)
        if refiner is not None and not isinstance(refiner, DenseRefiner):
            raise TypeError(f"refiner: expected a DenseRefiner, got {type(refiner).__name__}")
        self.refiner = (refiner or DenseRefiner()) if refine else None
        self.refine_images = int(refine_images)
        self.top_k = min(int(top_k), len(map))
        self.shortlist = int(shortlist)
        self.min_inliers = int(min_inliers)
        self.ransac_iterations = int(ransac_iterations)
        self.ratio, self.reprojection_px = float(ratio), float(reprojection_px)
        self.pool, self.interp_radius = float(pool), float(interp_radius)
        self.max_offset = float(max_offset)
        self.threads = threads
        self._positions = np.asarray(map.poses[:, :3], np.float64)
        self._lf = map.local_features if verify else None

    #: The ``[localize]`` settings that are constructor arguments.
    SETTINGS = ("top_k", "shortlist", "min_inliers", "ratio", "reprojection_px",
                "ransac_iterations", "pool", "interp_radius", "max_offset", "refine",
                "refine_images")

    @classmethod
    def from_settings(cls, map: Map, features: Optional[FusedFeatures],
                      settings: Mapping[str, Any], **kwargs: Any) -> Localizer:
        """A localizer with the arguments of a ``[localize]`` table (``kwargs`` win).

        Keys of the table that are not constructor arguments are ignored.
        """
        return cls(map, features, **{**{k: settings[k] for k in cls.SETTINGS if k in settings},
                                     **kwargs})

    # ------------------------------------------------------------------ retrieval
    def retrieve(self, fused: np.ndarray, k: Optional[int] = None) -> tuple[np.ndarray,
                                                                             np.ndarray]:
        """Top-k database indices and scores of each query's fused maps.

        Args:
            fused: (Q, h, w) or (Q, K, h, w) query maps (:meth:`FusedFeatures.extract`).
            k: Candidates (default ``top_k``).

        Returns:
            ``(indices (Q, k) int64, scores (Q, k) float32)``, best first.
        """
        k = self.top_k if k is None else min(k, len(self.map))
        nq = fused.shape[0]
        n_short = max(self.shortlist, k)
        if self.shortlist and len(self.map) > n_short:
            cq = coarse_vectors(fused)
            coarse = np.asarray(self.map.coarse)
            out_i = np.empty((nq, k), np.int64)
            out_s = np.empty((nq, k), np.float32)
            for qi in range(nq):
                c = coarse @ cq[qi]
                short = np.argpartition(-c, n_short - 1)[:n_short]
                short.sort()
                s = self.score(fused[qi:qi + 1], short)[0]
                order = np.argsort(-s, kind="stable")[:k]
                out_i[qi], out_s[qi] = short[order], s[order]
            return out_i, out_s
        s = self.score(fused, None)
        order = np.argsort(-s, axis=1, kind="stable")[:, :k]
        return order.astype(np.int64), np.take_along_axis(s, order, 1).astype(np.float32)

    def score(self, fused: np.ndarray, rows: Optional[np.ndarray] = None) -> np.ndarray:
        """Fused-map SSIM of queries against the map's images.

        Uses the map's prepared rows when it has them (the same scores, without recomputing
        each database map's statistics).

        Args:
            fused: (Q, h, w) or (Q, K, h, w) query maps (:meth:`FusedFeatures.extract`).
            rows: Database indices to score, in that order; None = all.

        Returns:
            (Q, R) float32 scores.
        """
        m = self.map
        if m.prepared is not None:
            return self.features.score_prepared(fused, m.prepared, rows, threads=self.threads)
        db = m.fused if rows is None else np.asarray(m.fused[rows])
        return self.features.score(fused, db, threads=self.threads)

    # ------------------------------------------------------------------ verification
    def _pnp(self, uv: np.ndarray, desc: np.ndarray, k_q: np.ndarray,
             candidates: Sequence[int]) -> tuple[Optional[PnPResult], int, list[Any]]:
        """PnP against each candidate; the best result, its candidate, all correspondences."""
        assert self._lf is not None
        best: Optional[PnPResult] = None
        best_c = -1
        corr: list[Any] = []
        kps = [self.map.keypoints(int(c)) for c in candidates]
        matches = match_features_many(desc, [d for _, d, _ in kps], self._lf.kind, self.ratio)
        for c, (_, _, dxyz), m in zip(candidates, kps, matches):
            if m.shape[0] < self.min_inliers:  # cannot verify: no RANSAC needed
                corr.append((int(c), m, dxyz, None))
                continue
            r = solve_pnp(dxyz[m[:, 1]], uv[m[:, 0]], k_q, reprojection_px=self.reprojection_px,
                          iterations=self.ransac_iterations, min_inliers=self.min_inliers)
            if r is not None and not self._plausible(r.pose, int(c)):
                r = None
            corr.append((int(c), m, dxyz, r))
            if r is not None and (best is None or r.inliers.size > best.inliers.size):
                best, best_c = r, int(c)
        return best, best_c, corr

    def _plausible(self, pose: np.ndarray, c: int) -> bool:
        """A PnP pose near the candidate it was solved against (else a degenerate solve)."""
        from ganloc.geometry import rotation_error_deg

        ref = self.map.poses[c]
        return bool(np.linalg.norm(pose[:3] - ref[:3]) <= self.max_offset
                    and rotation_error_deg(ref[3:], pose[3:]) <= 45.0)

    def _pooled(self, best: PnPResult, best_c: int, uv: np.ndarray, desc: np.ndarray,
                k_q: np.ndarray, corr: list[Any]) -> PnPResult:
        """One more solve with the correspondences of every candidate near the winner."""
        if self.pool <= 0:
            return best
        assert self._lf is not None
        near = np.flatnonzero(np.linalg.norm(self._positions - best.pose[:3], axis=1)
                              <= self.pool)
        seen = {c for c, *_ in corr}
        extra = [int(c) for c in near if int(c) not in seen][:4]
        items = list(corr)
        kps = [self.map.keypoints(c) for c in extra]
        for c, (_, _, dxyz), m in zip(extra, kps, match_features_many(
                desc, [d for _, d, _ in kps], self._lf.kind, self.ratio)):
            items.append((c, m, dxyz, None))
        pts, pix = [], []
        for c, m, dxyz, r in items:
            if m.shape[0] == 0:
                continue
            if r is not None and np.linalg.norm(r.pose[:3] - best.pose[:3]) > self.pool:
                continue
            if r is None and np.linalg.norm(self._positions[c] - best.pose[:3]) > self.pool:
                continue
            pts.append(dxyz[m[:, 1]])
            pix.append(uv[m[:, 0]])
        if len(pts) < 2:
            return best
        pooled = solve_pnp(np.concatenate(pts), np.concatenate(pix), k_q,
                           reprojection_px=self.reprojection_px,
                           iterations=self.ransac_iterations, min_inliers=self.min_inliers)
        if pooled is None or pooled.inliers.size < best.inliers.size \
                or not self._plausible(pooled.pose, best_c):
            return best
        return pooled

    def _fallback(self, idx: np.ndarray, sc: np.ndarray) -> tuple[np.ndarray, str, float]:
        best = int(idx[0])
        far = np.linalg.norm(self._positions[idx] - self._positions[best], axis=1) \
            > self.interp_radius
        margin = float(sc[0] - sc[far].max()) if far.any() else float(sc[0])
        conf = 0.5 * float(np.clip(margin, 0.0, 1.0))
        keep = ~far
        if keep.sum() < 2:
            return np.asarray(self.map.poses[best], np.float64), "retrieval", conf
        w = np.exp((sc[keep].astype(np.float64) - float(sc[0])) / 0.02)
        return average_poses(np.asarray(self.map.poses[idx[keep]], np.float64), w), \
            "interpolated", conf

    def _refine(self, image: np.ndarray, res: Localization) -> Localization:
        """Dense refinement of a result's pose against the map images nearest it."""
        m, k_map = self.map, self.map.intrinsics
        if self.refiner is None or not m.has_dense or k_map is None:
            return res
        assert m.dense_gray is not None and m.dense_depth is not None
        from ganloc.geometry import rotation_error_deg

        near = np.argsort(np.linalg.norm(self._positions - res.pose[:3], axis=1),
                          kind="stable")[:4 * self.refine_images]
        facing = [int(i) for i in near
                  if rotation_error_deg(m.poses[int(i), 3:], res.pose[3:]) <= 30.0]
        refs = [(np.asarray(m.dense_gray[i]), np.asarray(m.dense_depth[i]),
                 np.asarray(m.poses[i], np.float64)) for i in facing[:self.refine_images]]
        if not refs:
            return res
        import cv2

        # the map images' own poses are starts too (an interpolated pose can sit between
        # the right image and its neighbour, farther than the alignment's basin)
        out = self.refiner.refine(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), refs, k_map,
                                  res.pose, starts=[p for _, _, p in refs])
        if out is None or not out.accepted:
            return res
        return dataclasses.replace(res, pose=out.pose, refined=True)

    def _resolve(self, name: Optional[str], image: np.ndarray, idx: np.ndarray,
                 sc: np.ndarray, place: Optional[int] = None,
                 place_score: Optional[float] = None) -> Localization:
        """Verify the candidates ``idx`` of one query, choose its pose, refine it."""
        return self._refine(image, self._choose(name, image, idx, sc, place, place_score))

    def _choose(self, name: Optional[str], image: np.ndarray, idx: np.ndarray,
                sc: np.ndarray, place: Optional[int] = None,
                place_score: Optional[float] = None) -> Localization:
        """Verify the candidates ``idx`` of one query and choose its pose."""
        k_map = self.map.intrinsics
        if self._lf is not None and k_map is not None:
            uv, desc = self._lf.detect(image)
            cands = list(dict.fromkeys(([place] if place is not None else [])
                                       + [int(i) for i in idx]))
            best, best_c, corr = self._pnp(uv, desc, k_map, cands)
            if best is not None:
                best = self._pooled(best, best_c, uv, desc, k_map, corr)
                n = int(best.inliers.size)
                pos = int(np.flatnonzero(idx == best_c)[0]) if best_c in idx else -1
                score = float(sc[pos]) if pos >= 0 else float(place_score or 0.0)
                return Localization(name, best.pose, "pnp", best_c, self.map.names[best_c],
                                    score, n, n / (n + self.min_inliers), idx, sc)
        if place is not None:  # stream: the sequence's place, unverified
            pose = np.asarray(self.map.poses[place], np.float64)
            return Localization(name, pose, "retrieval", place, self.map.names[place],
                                float(place_score or 0.0), 0, 0.0, idx, sc)
        pose, method, conf = self._fallback(idx, sc)
        return Localization(name, pose, method, int(idx[0]), self.map.names[int(idx[0])],
                            float(sc[0]), 0, conf, idx, sc)

    # ------------------------------------------------------------------ public
    def localize(self, images: Any, names: Optional[Sequence[str]] = None, *,
                 batch_size: int = 32, progress: bool = False) -> list[Localization]:
        """Localize each image on its own.

        Args:
            images: (N, H, W, 3) uint8 RGB (the map's image size), or one (H, W, 3) image.
            names: Optional names (for the results and the CSV).
            batch_size: Images per feature-extraction batch.
            progress: Show a progress bar.

        Returns:
            One :class:`Localization` per image, in order.

        Raises:
            ShapeError: Images of another size or channel count than the map's.
        """
        a = check_images(images, self.map.image_size)
        if names is not None and len(names) != a.shape[0]:
            raise ShapeError(f"names: {len(names)} names for {a.shape[0]} images")
        out: list[Localization] = []
        bar: Any = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=a.shape[0], desc="localize", unit="img")
        for s in range(0, a.shape[0], batch_size):
            chunk = a[s:s + batch_size]
            idx, sc = self.retrieve(self.features.extract(chunk))
            for j in range(chunk.shape[0]):
                out.append(self._resolve(None if names is None else str(names[s + j]),
                                         chunk[j], idx[j], sc[j]))
            if bar is not None:
                bar.update(chunk.shape[0])
        if bar is not None:
            bar.close()
        return out

    def stream(self, *, ds: int = 10, vmin: float = 0.8, vmax: float = 1.2,
               r_window: int = 10, contrast_window: int = 10,
               pixel_weight: float = 0.5) -> LocalizationStream:
        """A causal sequence localizer over this map (see :class:`LocalizationStream`)."""
        from ganloc.localization.stream import LocalizationStream

        return LocalizationStream(self, ds=ds, vmin=vmin, vmax=vmax, r_window=r_window,
                                  contrast_window=contrast_window, pixel_weight=pixel_weight)
