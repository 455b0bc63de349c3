"""The depth of a synthetic frame: a primitive-id canvas drawn beside the colour canvas.

:class:`DepthCanvas` is drawn, primitive by primitive, with the same vertices as the colour
canvas (the method of :mod:`ganloc.data.synthetic.raster`'s docstring); :func:`face_planes`
gives the camera-frame planes of object faces. Depth never changes the image.
"""

from __future__ import annotations

import cv2
import numpy as np

from ganloc.data.synthetic.world import MAX_GROUND_DIST

__all__ = ["Z_SLACK", "DepthCanvas", "face_planes"]

#: Relative widening of a face's camera-z range that bounds its outline pixels' depth.
Z_SLACK = 0.1
_NEIGHBOURS = np.array([(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)])


class DepthCanvas:
    """The primitive-id canvas drawn alongside the colour canvas, and each id's plane.

    Id 0 is "no depth" (sky); id 1 the ground. ``planes[i]`` is ``n / d`` of primitive
    ``i``'s camera-frame plane ``n . X = d``; ``[zlo[i], zhi[i]]`` bounds the depth of its
    pixels: the primitive's camera-z range widened by :data:`Z_SLACK`. An outline pixel's
    centre may lie a little outside its primitive; there the plane's depth is still that of
    the plane just past the outline, except for a plane seen at a grazing angle, whose depth
    there can be far off (or negative) - the bound keeps it near the primitive.

    Every primitive is drawn twice here: its id with ``LINE_8`` on :attr:`ids`, and 255
    with ``LINE_AA`` on :attr:`cov`, which so accumulates how much of each pixel's colour
    comes from objects (as the colour canvas blends them). OpenCV's anti-aliased fills
    reach about 0.7 px beyond a polygon's outline, ``LINE_8`` about 0.5 px, and thin
    shapes (far poles, trunks, crowns) can lose whole pixels under ``LINE_8``; so
    :meth:`depth` gives an object pixel whose colour is mostly background (coverage
    < 50 %) the ground / sky, and a background pixel whose colour is mostly object the
    plane of the nearest neighbouring object pixel in front.
    """

    def __init__(self, ground: np.ndarray, hw: tuple[int, int], ground_plane: np.ndarray) -> None:
        self._ground = ground.reshape(hw)
        self.ids = self._ground.astype(np.int32)            # 1 = ground, 0 = no depth
        self.cov = np.zeros(hw, np.uint8)
        self._planes: list[np.ndarray] = [np.zeros((1, 3)), ground_plane.reshape(1, 3)]
        self._zlo: list[np.ndarray] = [np.zeros(1), np.zeros(1)]
        self._zhi: list[np.ndarray] = [np.zeros(1), np.array([MAX_GROUND_DIST])]
        self._n = 2

    def add(self, planes: np.ndarray, zlo: np.ndarray, zhi: np.ndarray) -> int:
        """Register ``(P, 3)`` planes with their z ranges; returns the first one's id."""
        first = self._n
        self._planes.append(planes)
        self._zlo.append(zlo)
        self._zhi.append(zhi)
        self._n += planes.shape[0]
        return first

    # drawing: the same primitive, coordinates and shift as on the colour canvas
    def fill_convex(self, pts: np.ndarray, id_: int) -> None:
        """``cv2.fillConvexPoly`` (shift 4)."""
        cv2.fillConvexPoly(self.ids, pts, id_, cv2.LINE_8, 4)
        cv2.fillConvexPoly(self.cov, pts, 255, cv2.LINE_AA, 4)

    def fill_poly(self, polys: list[np.ndarray], ids: list[int]) -> None:
        """``cv2.fillPoly`` of disjoint polygons (shift 4), each with its own id."""
        for p_, id_ in zip(polys, ids):
            cv2.fillPoly(self.ids, [p_], id_, cv2.LINE_8, 4)
        cv2.fillPoly(self.cov, polys, 255, cv2.LINE_AA, 4)

    def circle(self, centre: tuple[int, int], radius: int, id_: int) -> None:
        """A filled ``cv2.circle`` (shift 4)."""
        cv2.circle(self.ids, centre, radius, id_, -1, cv2.LINE_8, 4)
        cv2.circle(self.cov, centre, radius, 255, -1, cv2.LINE_AA, 4)

    def line(self, p0: tuple[int, int], p1: tuple[int, int], id_: int, thickness: int) -> None:
        """``cv2.line`` (no shift)."""
        cv2.line(self.ids, p0, p1, id_, thickness, cv2.LINE_8)
        cv2.line(self.cov, p0, p1, 255, thickness, cv2.LINE_AA)

    def _settle_outlines(self, planes: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
        """Give outline pixels the surface their colour mostly shows (see the class doc)."""
        ids = self.ids
        obj = ids >= 2
        mostly_obj = self.cov >= 128
        lost = obj & ~mostly_obj
        if lost.any():
            ids[lost] = self._ground[lost]
        h, w = ids.shape
        for _ in range(2):  # borrow from a neighbour, up to two pixels away
            v, u = np.nonzero(mostly_obj & (ids < 2))
            if v.size == 0:
                break
            vv = np.clip(v[None] + _NEIGHBOURS[:, :1], 0, h - 1)      # (8, n)
            uu = np.clip(u[None] + _NEIGHBOURS[:, 1:], 0, w - 1)
            cand = ids[vv, uu]
            pl = planes[cand]                                         # (8, n, 3)
            inv = pl[..., 0] * x[u] + pl[..., 1] * y[v] + pl[..., 2]
            inv[cand < 2] = 0.0
            best = inv.argmax(0)                                      # the nearest surface
            pick = np.arange(v.size)
            got = inv[best, pick] > 0
            ids[v[got], u[got]] = cand[best, pick][got]

    def depth(self, k: np.ndarray) -> np.ndarray:
        """``(H, W)`` float32 z-depth in metres (0 = none) at the pixel centres."""
        h, w = self.ids.shape
        planes = np.concatenate(self._planes)
        x = (np.arange(w, dtype=np.float64) - k[0, 2]) / k[0, 0]
        y = (np.arange(h, dtype=np.float64) - k[1, 2]) / k[1, 1]
        self._settle_outlines(planes, x, y)
        ids = self.ids
        pt = np.ascontiguousarray(planes.T)
        inv = pt[0].take(ids)
        inv *= x
        inv += pt[1].take(ids) * y[:, None]
        inv += pt[2].take(ids)
        bad = ~(inv > 0)
        bad |= ids == 0
        inv[bad] = 1.0
        z = np.reciprocal(inv, out=inv)
        np.maximum(z, np.concatenate(self._zlo).take(ids), out=z)
        np.minimum(z, np.concatenate(self._zhi).take(ids), out=z)
        z[bad] = 0.0
        out: np.ndarray = z.astype(np.float32)
        return out


def face_planes(n_c: np.ndarray, centre_c: np.ndarray, z_verts: np.ndarray,
                near: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Planes ``n / d`` (``(F, 3)``) and camera-z ranges of faces, for :class:`DepthCanvas`.

    Args:
        n_c: ``(F, 3)`` camera-frame unit normals.
        centre_c: ``(F, 3)`` camera-frame face centres (on the plane; for the rare slightly
            non-planar roof quad, the plane through its centre).
        z_verts: ``(F, V)`` camera z of the vertices.
        near: The near clipping plane.
    """
    d = np.einsum("ij,ij->i", n_c, centre_c)
    edge_on = np.abs(d) < 1e-9 * np.maximum(np.linalg.norm(centre_c, axis=1), 1.0)
    planes = n_c / np.where(edge_on, 1.0, d)[:, None]
    # a face seen edge-on (its plane through the camera centre) is at most a sliver:
    # give it the depth of its centre
    planes[edge_on] = np.stack([np.zeros(edge_on.sum()), np.zeros(edge_on.sum()),
                                1.0 / np.maximum(centre_c[edge_on, 2], near)], 1)
    zlo = np.maximum(z_verts.min(1), near)
    zhi = np.maximum(z_verts.max(1), zlo)
    return planes, zlo * (1 - Z_SLACK), zhi * (1 + Z_SLACK)
