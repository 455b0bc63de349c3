"""Dense pose refinement: align the query to map images with depth, all pixels at once.

PnP from the few keypoints that survive a change of season or weather (10-30 at
128 x 128) is no more precise than the ~1 px their positions are known to, i.e. tens of
centimetres at the route's depths. Refinement instead uses every textured map pixel with
depth: each becomes a world point (its depth and the map image's pose), is projected into
the query under the current pose estimate, and the difference of the two images' **locally
normalised** intensities there is minimised over the query's 6-DoF pose (robust Huber
cost, Levenberg-Marquardt, coarse to fine). Local normalisation (subtract a Gaussian local
mean, divide by the local standard deviation) removes what fog, dusk and exposure change in
an image patch (an affine change of intensity), which is why the residual is comparable
across conditions; it does not remove what is not affine (night lights, rain streaks), and
the robust cost bounds what those pixels can do.

The basin of convergence is a few pixels (about a metre at the route's depths): refinement
starts from the verified (PnP) or interpolated pose and is accepted only when it lowers the
cost and stays within ``max_step`` of where it started.

Conventions as in :mod:`ganloc.localization.pnp`: camera-to-world poses
``[x, y, z, qw, qx, qy, qz]``, OpenCV camera axes, z-depth in metres (0 = none).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Optional, Sequence

import cv2
import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.geometry import matrix_to_quat, quat_to_matrix

__all__ = ["DenseRefiner", "RefineResult", "normalise_image"]


def normalise_image(gray: np.ndarray, sigma: float, floor: float) -> np.ndarray:
    """Locally normalised intensities: ``(I - G*I) / sqrt(G*(I - G*I)^2 + floor)``.

    Args:
        gray: (H, W) image (any real dtype; 0-255 intensities).
        sigma: Standard deviation of the Gaussian window (pixels).
        floor: Added to the local variance (intensity^2): flat patches stay near 0.

    Returns:
        (H, W) float32.
    """
    g = np.asarray(gray, np.float32)
    d = g - cv2.GaussianBlur(g, (0, 0), sigma)
    out: np.ndarray = d / np.sqrt(cv2.GaussianBlur(d * d, (0, 0), sigma) + np.float32(floor))
    return out


def _sample(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at (u, v); NaN outside the image."""
    m = cv2.remap(img, u.astype(np.float32).reshape(-1, 1), v.astype(np.float32).reshape(-1, 1),
                  cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))
    out: np.ndarray = m.ravel()
    return out


def _level(gray: np.ndarray, level: int, blur: float, sigma: float, floor: float) -> np.ndarray:
    x: np.ndarray = np.asarray(gray, np.float32)
    for _ in range(level):
        x = cv2.pyrDown(x)
    if blur > 0:
        x = cv2.GaussianBlur(x, (0, 0), blur)
    return normalise_image(x, sigma, floor)


@dataclass(frozen=True)
class RefineResult:
    """A refined pose.

    Attributes:
        pose: (7,) camera-to-world pose.
        cost: Mean robust cost at the finest level, after refinement.
        initial_cost: The same at the starting pose.
        points: Map points used at the finest level.
        accepted: Whether the refinement lowered the cost and stayed within
            ``max_step`` (else ``pose`` is the starting pose).
    """

    pose: np.ndarray
    cost: float
    initial_cost: float
    points: int
    accepted: bool


@dataclass(frozen=True)
class DenseRefiner:
    """Settings of the dense alignment (defaults chosen on the demo route's select stretch).

    Args:
        sigma: Gaussian window of the local normalisation at full resolution (pixels).
        floor: Variance floor of the normalisation (intensity^2).
        huber: Huber threshold of the residual (normalised units).
        max_points: At most this many pixels per map image (a fixed-seed sample of the
            textured pixels with depth).
        grad_threshold: A map pixel is textured when its normalised gradient exceeds this.
        iterations: Levenberg-Marquardt iterations per level at most.
        max_step: A refined pose farther than this (metres) or turned by more than
            ``max_turn`` degrees from the start is rejected.
        max_turn: See ``max_step``.
    """

    sigma: float = 2.0
    floor: float = 0.25
    huber: float = 0.5
    max_points: int = 3000
    grad_threshold: float = 0.3
    iterations: int = 30
    max_step: float = 2.0
    max_turn: float = 10.0
    #: (pyramid level, extra blur in pixels) from coarse to fine.
    schedule: tuple[tuple[int, float], ...] = ((1, 1.5), (1, 0.0), (0, 1.0), (0, 0.0))

    def __post_init__(self) -> None:
        for nm in ("sigma", "floor", "huber", "grad_threshold", "max_step", "max_turn"):
            v = getattr(self, nm)
            if not (isinstance(v, (int, float)) and not isinstance(v, bool)
                    and math.isfinite(v) and v > 0):
                raise ParameterError(f"refine.{nm}: must be a positive number, got {v!r}")
        for nm in ("max_points", "iterations"):
            v = getattr(self, nm)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ParameterError(f"refine.{nm}: must be an int >= 1, got {v!r}")

    @classmethod
    def from_settings(cls, settings: Mapping[str, Any]) -> DenseRefiner:
        """From a ``[localize.refine]`` table (keys as the arguments; missing = default)."""
        known = {f.name for f in dataclasses.fields(cls)} - {"schedule"}
        unknown = sorted(set(settings) - known)
        if unknown:
            raise ParameterError(f"refine: unknown settings {unknown}")
        return cls(**dict(settings))

    # ------------------------------------------------------------------ map side
    def points(self, gray: np.ndarray, depth: np.ndarray, k: np.ndarray,
               pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The textured pixels of one map image with depth, lifted to world points.

        Pixels within 2 pixels of the border are left out.

        Args:
            gray: (H, W) uint8 map image.
            depth: (H, W) z-depth in metres (0 = none).
            k: 3 x 3 intrinsics.
            pose: (7,) camera-to-world pose of the map image.

        Returns:
            ``(xyz (n, 3) float64 world points, uv (n, 2) float64 pixels)``.
        """
        n0 = normalise_image(gray, self.sigma, self.floor)
        gy, gx = np.gradient(n0)
        dep = np.asarray(depth, np.float32)
        # occluding contours (a house against the sky) are kept: they carry most of the
        # signal (leaving out pixels on depth edges doubled the error on the demo route)
        mask = (dep > 0) & (np.hypot(gx, gy) > self.grad_threshold)
        mask[:2] = False
        mask[-2:] = False
        mask[:, :2] = False
        mask[:, -2:] = False
        v, u = np.nonzero(mask)
        if u.size > self.max_points:
            keep = np.sort(np.random.default_rng(0).choice(u.size, self.max_points,
                                                           replace=False))
            u, v = u[keep], v[keep]
        d = dep[v, u].astype(np.float64)
        xc = np.stack([(u - k[0, 2]) / k[0, 0] * d, (v - k[1, 2]) / k[1, 1] * d, d], 1)
        r_wc = quat_to_matrix(np.asarray(pose[3:], np.float64))
        return xc @ r_wc.T + np.asarray(pose[:3], np.float64), np.stack([u, v], 1).astype(
            np.float64)

    # ------------------------------------------------------------------ query side
    def refine(self, query: np.ndarray, refs: Sequence[tuple[np.ndarray, np.ndarray,
                                                             np.ndarray]],
               k: np.ndarray, pose0: np.ndarray,
               starts: Sequence[np.ndarray] = ()) -> Optional[RefineResult]:
        """Refine a query pose against map images with depth.

        Every start (``pose0`` and ``starts``) is aligned at the coarse levels of the
        schedule; the one with the lowest cost there goes on to the fine levels.

        Args:
            query: (H, W) uint8 gray query image (the map's camera).
            refs: ``(gray (H, W) uint8, depth (H, W), pose (7,))`` of each map image.
            k: 3 x 3 intrinsics (query and map images share the camera).
            pose0: (7,) the pose to refine (acceptance is judged against it).
            starts: Other (7,) starting poses (e.g. the map images' own poses).

        Returns:
            The result (``accepted`` False keeps ``pose0``), or None when no map pixel with
            texture and depth is in view.
        """
        data = []
        for gray, depth, pose in refs:
            xyz, uv = self.points(gray, depth, k, pose)
            if xyz.shape[0]:
                data.append((xyz, uv, gray))
        if not data:
            return None
        xyz = np.concatenate([x for x, _, _ in data])
        problems = [self._problem(query, data, xyz, k, level, blur)
                    for level, blur in self.schedule]
        coarse = [i for i, (level, _) in enumerate(self.schedule) if level > 0] or [0]
        fine = [i for i in range(len(problems)) if i > coarse[-1]]
        r0 = quat_to_matrix(np.asarray(pose0[3:], np.float64))
        c0 = np.asarray(pose0[:3], np.float64).copy()
        best: Optional[tuple[float, np.ndarray, np.ndarray]] = None
        for p in [pose0, *starts]:
            r = quat_to_matrix(np.asarray(p[3:], np.float64))
            c = np.asarray(p[:3], np.float64).copy()
            cost = math.nan
            for i in coarse:
                r, c, cost = problems[i].solve(r, c, self.iterations)
            if best is None or cost < best[0]:
                best = (cost, r, c)
        assert best is not None
        cost, r, c = best
        for i in fine:
            r, c, cost = problems[i].solve(r, c, self.iterations)
        first_cost = problems[-1].cost(r0, c0)
        moved = float(np.linalg.norm(c - c0))
        turn = float(np.degrees(np.arccos(np.clip((np.trace(r0.T @ r) - 1) / 2, -1, 1))))
        ok = bool(np.isfinite(cost) and cost < first_cost and moved <= self.max_step
                  and turn <= self.max_turn)
        pose = np.concatenate([c, matrix_to_quat(r)]) if ok else np.asarray(pose0, np.float64)
        return RefineResult(pose=pose, cost=float(cost) if ok else float(first_cost),
                            initial_cost=float(first_cost), points=int(xyz.shape[0]),
                            accepted=ok)

    def _problem(self, query: np.ndarray, data: list[Any], xyz: np.ndarray, k: np.ndarray,
                 level: int, blur: float) -> _Problem:
        """The least-squares problem of one schedule step (images at ``level``, blurred)."""
        s = 0.5 ** level
        kl = np.asarray(k, np.float64).copy()
        kl[:2] *= s
        kl[0, 2] = (k[0, 2] + 0.5) * s - 0.5
        kl[1, 2] = (k[1, 2] + 0.5) * s - 0.5
        sig = max(self.sigma * s, 1.0)
        nq = _level(query, level, blur, sig, self.floor)
        gqy, gqx = np.gradient(nq)
        vr = np.concatenate([_sample(_level(g, level, blur, sig, self.floor),
                                     (uv[:, 0] + 0.5) * s - 0.5, (uv[:, 1] + 0.5) * s - 0.5)
                             for _, uv, g in data])
        return _Problem(xyz, vr, nq, gqx, gqy, kl, self.huber)


class _Problem:
    """One level's robust photometric least squares in the query's pose."""

    def __init__(self, xyz: np.ndarray, ref: np.ndarray, nq: np.ndarray, gx: np.ndarray,
                 gy: np.ndarray, k: np.ndarray, huber: float) -> None:
        self.xyz, self.ref, self.nq, self.gx, self.gy, self.k = xyz, ref, nq, gx, gy, k
        self.huber = huber
        self.n = xyz.shape[0]

    def _project(self, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
        xc = (self.xyz - c) @ r
        z = xc[:, 2]
        front = z > 0.1
        zs = np.where(front, z, 1.0)
        u = self.k[0, 0] * xc[:, 0] / zs + self.k[0, 2]
        v = self.k[1, 1] * xc[:, 1] / zs + self.k[1, 2]
        return xc, zs, u, v, front

    def _residuals(self, r: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, ...]:
        xc, zs, u, v, front = self._project(r, c)
        vq = _sample(self.nq, u, v)
        ok = front & np.isfinite(vq) & np.isfinite(self.ref)
        return xc, zs, u, v, ok, (vq - self.ref)[ok]

    def _rho(self, res: np.ndarray, n_out: int) -> float:
        a = np.abs(res)
        h = self.huber
        # the mean over the points in view: a pose is not better or worse for seeing fewer
        # of the map's points (a constant for the others biases the alignment towards
        # poses that see fewer or more of them); half of them must be in view
        if res.size < max(6, (self.n + 1) // 2):
            return math.inf
        return float(np.where(a <= h, 0.5 * a * a, h * (a - 0.5 * h)).mean())

    def cost(self, r: np.ndarray, c: np.ndarray) -> float:
        """Mean robust cost at the pose (r = R_wc, c = camera centre)."""
        *_, ok, res = self._residuals(r, c)
        return self._rho(res, int(self.n - ok.sum()))

    def solve(self, r: np.ndarray, c: np.ndarray,
              iterations: int) -> tuple[np.ndarray, np.ndarray, float]:
        """Levenberg-Marquardt on ``T_wc <- T_wc exp(xi)`` (xi = translation, rotation)."""
        lam = 1e-3
        cost, h, b = self._linearise(r, c)
        for _ in range(iterations):
            if h is None:
                break
            damp = np.diag(np.diag(h)) + 1e-9 * np.eye(6)
            try:
                dx = -np.linalg.solve(h + lam * damp, b)
            except np.linalg.LinAlgError:
                break
            rot, _ = cv2.Rodrigues(dx[3:].reshape(3, 1))
            r2, c2 = r @ rot, c + r @ dx[:3]
            cost2 = self.cost(r2, c2)
            if cost2 < cost:
                r, c = r2, c2
                lam = max(lam / 3.0, 1e-6)
                gain = cost - cost2
                cost, h, b = self._linearise(r, c)
                if gain < 1e-5 * cost or float(np.linalg.norm(dx)) < 1e-5:
                    break
            else:
                lam *= 4.0
                if lam > 1e4:
                    break
        return r, c, cost

    def _linearise(self, r: np.ndarray,
                   c: np.ndarray) -> tuple[float, Optional[np.ndarray], np.ndarray]:
        xc, zs, u, v, ok, res = self._residuals(r, c)
        cost = self._rho(res, int(self.n - ok.sum()))
        if res.size < 6:
            return cost, None, np.zeros(6)
        gx = _sample(self.gx, u[ok], v[ok]) * self.k[0, 0]
        gy = _sample(self.gy, u[ok], v[ok]) * self.k[1, 1]
        x, y, z = xc[ok, 0], xc[ok, 1], zs[ok]
        # d residual / d camera point (the image gradient through the projection)
        gd = np.stack([gx / z, gy / z, -(gx * x + gy * y) / (z * z)], 1)
        good = np.all(np.isfinite(gd), axis=1)
        gd, res, pts = gd[good], res[good], xc[ok][good]
        # camera point under T exp(xi): X - v - w x X, so d/dv = -gd, d/dw = gd x X
        jac = np.concatenate([-gd, np.cross(gd, pts)], 1)
        a = np.abs(res)
        w = np.where(a <= self.huber, 1.0, self.huber / np.maximum(a, 1e-12))
        jw = jac * w[:, None]
        return cost, jw.T @ jac, jw.T @ res
