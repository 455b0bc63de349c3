"""Local features, 2-D-3-D correspondences and PnP with RANSAC (OpenCV).

Conventions: poses are camera-to-world ``[x, y, z, qw, qx, qy, qz]``, camera axes x right,
y down, z forward (OpenCV's); depth is the **z-depth** in metres (0 = none); ``K`` is the
3 x 3 pinhole matrix of the image the pixels are in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import cv2
import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.geometry import matrix_to_quat, quat_to_matrix

__all__ = ["LOCAL_FEATURES", "LocalFeatures", "PnPResult", "lift_keypoints", "match_features",
           "match_features_many", "solve_pnp"]

#: Local feature types: name -> descriptor length (bytes) and matcher norm.
LOCAL_FEATURES = {"sift": (128, cv2.NORM_L2), "orb": (32, cv2.NORM_HAMMING)}


@dataclass(frozen=True)
class LocalFeatures:
    """A local-feature detector/descriptor (OpenCV SIFT or ORB) with its settings.

    Args:
        kind: ``"sift"`` (default) or ``"orb"``.
        max_keypoints: At most this many keypoints per image (strongest first).
        contrast_threshold: SIFT's contrast threshold (lower = more keypoints on the
            small, low-contrast images of a 128 x 128 route).
        upscale: Detect on the image enlarged by this integer factor (keypoints are
            returned in the original image's pixels); 1 = as is.
    """

    kind: str = "sift"
    max_keypoints: int = 1000
    contrast_threshold: float = 0.01
    upscale: int = 2

    def __post_init__(self) -> None:
        if self.kind not in LOCAL_FEATURES:
            raise ParameterError(f"local_features: unknown {self.kind!r}; choose from "
                                 f"{list(LOCAL_FEATURES)}")
        if not isinstance(self.max_keypoints, int) or self.max_keypoints < 8:
            raise ParameterError(f"max_keypoints: must be an int >= 8, got {self.max_keypoints!r}")
        if not isinstance(self.upscale, int) or not 1 <= self.upscale <= 4:
            raise ParameterError(f"upscale: must be an int in 1..4, got {self.upscale!r}")
        if not 0 < float(self.contrast_threshold) < 1:
            raise ParameterError("contrast_threshold: must be in (0, 1), got "
                                 f"{self.contrast_threshold!r}")

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> LocalFeatures:
        """From a ``[localize]`` table (``local_features``, ``max_keypoints``, ...)."""
        return cls(kind=settings["local_features"], max_keypoints=settings["max_keypoints"],
                   contrast_threshold=settings["contrast_threshold"],
                   upscale=settings["upscale"])

    @property
    def dim(self) -> int:
        """Descriptor length in bytes (uint8 descriptors)."""
        return LOCAL_FEATURES[self.kind][0]

    def to_dict(self) -> dict[str, Any]:
        """JSON form (recorded in a map's manifest)."""
        return {"kind": self.kind, "max_keypoints": self.max_keypoints,
                "contrast_threshold": float(self.contrast_threshold), "upscale": self.upscale}

    def _detector(self) -> Any:
        if self.kind == "sift":
            return cv2.SIFT_create(  # type: ignore[attr-defined,unused-ignore]
                nfeatures=self.max_keypoints, contrastThreshold=float(self.contrast_threshold))
        return cv2.ORB_create(  # type: ignore[attr-defined,unused-ignore]
            nfeatures=self.max_keypoints, edgeThreshold=15, patchSize=15, fastThreshold=5)

    def detect(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints and descriptors of one image.

        Args:
            image: (H, W, 3) uint8 RGB or (H, W) uint8 gray.

        Returns:
            ``uv`` (M, 2) float32 pixel coordinates (x right, y down, in ``image``'s pixels)
            and ``desc`` (M, dim) uint8 descriptors.
        """
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        s = self.upscale
        if s > 1:
            gray = cv2.resize(gray, (gray.shape[1] * s, gray.shape[0] * s),
                              interpolation=cv2.INTER_CUBIC)
        kps, desc = self._detector().detectAndCompute(gray, None)
        if desc is None or not kps:
            return np.zeros((0, 2), np.float32), np.zeros((0, self.dim), np.uint8)
        uv_big = np.array([k.pt for k in kps], np.float64)
        uv = ((uv_big + 0.5) / s - 0.5).astype(np.float32)  # enlarged image's pixels -> original
        d = np.clip(np.round(desc), 0, 255).astype(np.uint8) if desc.dtype != np.uint8 \
            else desc
        return uv, d


def lift_keypoints(uv: np.ndarray, depth: np.ndarray, k: np.ndarray,
                   pose: np.ndarray) -> np.ndarray:
    """World points of pixels with z-depth: ``X_w = R_wc d K^-1 [u, v, 1] + c``.

    Depth is sampled bilinearly where all four neighbours have depth (else nearest, and
    NaN when the nearest pixel has none), so keypoints on a depth edge are not blended.

    Args:
        uv: (M, 2) pixel coordinates.
        depth: (H, W) z-depth in metres, 0 = none.
        k: 3 x 3 intrinsics of the image.
        pose: (7,) camera-to-world pose.

    Returns:
        (M, 3) float64 world points, NaN rows where there is no depth.
    """
    h, w = depth.shape
    u, v = uv[:, 0].astype(np.float64), uv[:, 1].astype(np.float64)
    u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 1)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 1)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
    d00, d01, d10, d11 = depth[v0, u0], depth[v0, u1], depth[v1, u0], depth[v1, u1]
    quad = np.stack([d00, d01, d10, d11])
    ok4 = (quad > 0).all(0)
    # four neighbours within 5 % of each other: a surface, not an edge
    smooth = ok4 & (quad.max(0) <= 1.05 * quad.min(0))
    bil = (d00 * (1 - fu) * (1 - fv) + d01 * fu * (1 - fv) + d10 * (1 - fu) * fv
           + d11 * fu * fv)
    ui = np.clip(np.rint(u).astype(np.int64), 0, w - 1)
    vi = np.clip(np.rint(v).astype(np.int64), 0, h - 1)
    near = depth[vi, ui].astype(np.float64)
    d = np.where(smooth, bil, near)
    d = np.where(d > 0, d, np.nan)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], 1)
    xc = rays * d[:, None]
    r_wc = quat_to_matrix(np.asarray(pose[3:], np.float64))
    out: np.ndarray = xc @ r_wc.T + np.asarray(pose[:3], np.float64)
    return out


def match_features(desc_q: np.ndarray, desc_db: np.ndarray, kind: str,
                   ratio: float = 0.85) -> np.ndarray:
    """Mutual nearest neighbours that pass Lowe's ratio test.

    SIFT descriptors are compared by L2 distance (one matrix product), ORB by Hamming
    distance (OpenCV's brute-force matcher).

    Args:
        desc_q: (m, dim) uint8 query descriptors.
        desc_db: (n, dim) uint8 database descriptors.
        kind: ``"sift"`` or ``"orb"``.
        ratio: A match's distance must be below ``ratio`` times the second nearest's.

    Returns:
        (k, 2) int64 pairs ``(query index, database index)``.
    """
    return match_features_many(desc_q, [desc_db], kind, ratio)[0]


def match_features_many(desc_q: np.ndarray, descs_db: Sequence[np.ndarray], kind: str,
                        ratio: float = 0.85) -> list[np.ndarray]:
    """:func:`match_features` of one query against several database images at once.

    For SIFT, one matrix product against all database images' descriptors (distances of
    uint8 descriptors are exact integers in float32, so the result is that of separate
    calls).

    Args:
        desc_q: (m, dim) uint8 query descriptors.
        descs_db: Each database image's (n_i, dim) uint8 descriptors.
        kind: ``"sift"`` or ``"orb"``.
        ratio: Lowe's ratio.

    Returns:
        One (k_i, 2) int64 array of ``(query index, database index)`` pairs per image.
    """
    empty = np.zeros((0, 2), np.int64)
    if kind != "sift":
        return [_match_orb(desc_q, d, kind, ratio) if desc_q.shape[0] >= 2 and d.shape[0] >= 2
                else empty for d in descs_db]
    sizes = [int(d.shape[0]) for d in descs_db]
    if desc_q.shape[0] < 2 or not any(n >= 2 for n in sizes):
        return [empty for _ in descs_db]
    a = desc_q.astype(np.float32)
    b = np.concatenate([np.asarray(d) for d in descs_db]).astype(np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    np.maximum(d2, 0.0, out=d2)
    rows = np.arange(a.shape[0])
    out = []
    start = 0
    for n in sizes:
        seg = d2[:, start:start + n]
        start += n
        if n < 2:
            out.append(empty)
            continue
        back = np.argmin(seg, axis=0)
        nn = np.argmin(seg, axis=1)
        d1 = seg[rows, nn]
        seg = seg.copy()
        seg[rows, nn] = np.inf
        dsecond = seg.min(axis=1)
        # a tie for the nearest fails the ratio test (d1 < r^2 d1 is false), so which of
        # equal neighbours argmin picks does not matter
        ok = (d1 < (ratio * ratio) * dsecond) & (back[nn] == rows)
        out.append(np.stack([rows[ok], nn[ok]], 1).astype(np.int64))
    return out


def _match_orb(desc_q: np.ndarray, desc_db: np.ndarray, kind: str, ratio: float) -> np.ndarray:
    """:func:`match_features` for binary descriptors (OpenCV's brute-force Hamming matcher)."""
    bf = cv2.BFMatcher(LOCAL_FEATURES[kind][1])
    knn = bf.knnMatch(desc_q, desc_db, k=2)
    back_idx = np.full(desc_db.shape[0], -1, np.int64)
    for mt in bf.match(desc_db, desc_q):
        back_idx[mt.queryIdx] = mt.trainIdx
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in knn
             if len(m) == 2 and m[0].distance < ratio * m[1].distance
             and back_idx[m[0].trainIdx] == m[0].queryIdx]
    return np.asarray(pairs, np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class PnPResult:
    """A camera pose from 2-D-3-D correspondences.

    Attributes:
        pose: (7,) camera-to-world pose.
        inliers: (n,) int64 indices of the inlier correspondences.
    """

    pose: np.ndarray
    inliers: np.ndarray


def solve_pnp(points: np.ndarray, pixels: np.ndarray, k: np.ndarray, *,
              reprojection_px: float = 2.0, iterations: int = 1000,
              confidence: float = 0.999, min_inliers: int = 6,
              seed: int = 0) -> Optional[PnPResult]:
    """``cv2.solvePnPRansac`` (P3P minimal sets), then Levenberg-Marquardt on the inliers.

    The points are centred on their median before solving (world coordinates of a route
    are large; float rounding would cost millimetres).

    Args:
        points: (n, 3) world points.
        pixels: (n, 2) query pixels.
        k: Query intrinsics.
        reprojection_px: RANSAC inlier threshold in pixels.
        iterations: At most this many RANSAC iterations (fewer when the ones that find a
            consensus of ``min_inliers`` with ``confidence`` are fewer).
        confidence: RANSAC confidence.
        min_inliers: Fewer inliers = no pose.
        seed: OpenCV's RNG seed (RANSAC is random; seeded for reproducible results).

    Returns:
        The pose and inliers, or None when fewer than ``min_inliers`` agree.
    """
    n = points.shape[0]
    if n < max(4, min_inliers):
        return None
    # RANSAC needs no more samples than find a consensus of min_inliers (if there is one)
    # with the given confidence: an inlier ratio of at least min_inliers / n, 4 points each
    w4 = (max(min_inliers, 4) / n) ** 4
    if w4 < 1.0:
        needed = math.ceil(math.log(1.0 - confidence) / math.log(1.0 - w4))
        iterations = max(1, min(iterations, needed))
    origin = np.median(points, axis=0)
    obj = np.ascontiguousarray(points - origin, np.float64)
    img = np.ascontiguousarray(pixels, np.float64)
    kk = np.asarray(k, np.float64)
    cv2.setRNGSeed(seed)
    try:
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, kk, None, iterationsCount=iterations, reprojectionError=reprojection_px,
            confidence=confidence, flags=cv2.SOLVEPNP_AP3P)
    except cv2.error:
        return None
    if not ok or inl is None or len(inl) < min_inliers:
        return None
    inl = inl.ravel().astype(np.int64)
    try:
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], kk, None, rvec, tvec)
    except cv2.error:
        pass
    # inliers again under the refined pose
    proj, _ = cv2.projectPoints(obj, rvec, tvec, kk, None)
    err = np.linalg.norm(proj[:, 0, :] - img, axis=1)
    r_cw, _ = cv2.Rodrigues(rvec)
    depth_ok = (obj @ r_cw.T + tvec.ravel())[:, 2] > 0
    inl2 = np.flatnonzero((err <= reprojection_px) & depth_ok).astype(np.int64)
    if inl2.size < min_inliers:
        return None
    r_wc = r_cw.T
    centre = -r_wc @ tvec.ravel() + origin
    pose = np.concatenate([centre, matrix_to_quat(r_wc)])
    return PnPResult(pose=pose, inliers=inl2)
