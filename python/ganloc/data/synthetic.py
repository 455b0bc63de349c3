"""The embedded default dataset: a seeded procedural 3-D route rendered under many conditions.

:class:`SyntheticScene` builds, from a seed, a curved two-lane road through a sequence of
zones (town, suburb, forest, field, industrial) with buildings (windows, doors, gabled
roofs), deciduous and conifer trees, street lamps, fences and distant hills. The geometry is
fixed; only appearance depends on the condition:

========  ==================================================================================
summer    high sun, blue sky with clouds, saturated green, sharp shadows
fall      low warm sun, orange/red/yellow foliage, brown grass, fallen leaves, long shadows
winter    snow cover on ground, roofs and conifers, bare deciduous trees, overcast, snowfall
spring    pale sky, fresh light green, blossoms, mud patches
rain      dark overcast, wet dark road reflecting the sky, rain streaks, blur, low contrast
fog       dense distance fog (visibility ~25 m), grey sky
night     dark sky, street-lamp light pools, headlights, lit windows, sensor noise
dusk      orange low sun near the horizon, long shadows, dim ambient light
========  ==================================================================================

Frames are rendered with a pinhole camera (OpenCV axes: x right, y down, z forward; 80 deg
horizontal field of view, 1.6 m above the road, in the right lane) at known 6-DoF
camera-to-world poses. The world frame is x east, y north, z up (metres). Each condition is a
separate traversal: with ``jitter > 0`` its lateral offset (about +/-0.4 m), along-track
offset, yaw (about +/-1.5 deg), pitch and roll vary smoothly and differently, so matching
between traversals is never pixel-exact; the poses written are the exact rendering poses.

Rendering is vectorised NumPy for the ground and sky (ray-plane intersection, a road-aligned
texture lookup, per-pixel fog and lighting) and OpenCV anti-aliased polygon fills, painter's
order, for objects.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.data.base import Route, atomic_directory
from ganloc.data.folder import load_folder, write_poses_csv
from ganloc.data.images import PathLike, Size, size_hw
from ganloc.exceptions import DatasetError, GanlocValueError
from ganloc.geometry import matrix_to_quat, quat_to_matrix

__all__ = ["ALL_CONDITIONS", "SYNTHETIC_CONDITIONS", "SyntheticScene", "generate_synthetic_route"]

#: The default conditions written by :func:`generate_synthetic_route`.
SYNTHETIC_CONDITIONS: tuple[str, ...] = ("summer", "fall", "winter", "spring", "rain", "fog",
                                         "night")
#: Every condition the renderer knows.
ALL_CONDITIONS: tuple[str, ...] = SYNTHETIC_CONDITIONS + ("dusk",)

CAMERA_HEIGHT = 1.6
ROAD_HALF_WIDTH = 3.5
LANE_OFFSET = -1.75          # right lane (l < 0 is to the right of the driving direction)
HFOV_DEG = 80.0
PITCH_DEG = 3.0              # camera looks slightly down
MAX_GROUND_DIST = 250.0
VIEW_AHEAD = 140.0

# material ids of object faces
M_WALL, M_ROOF, M_WINDOW, M_DOOR, M_TRUNK, M_POLE, M_LAMP, M_FENCE, M_HEDGE = range(9)


# ----------------------------------------------------------------------------- conditions
@dataclass(frozen=True)
class _Look:
    sky_top: tuple[float, float, float]
    sky_horizon: tuple[float, float, float]
    sun_dir: tuple[float, float, float]       # towards the sun (world), unnormalised
    sun: float                                # direct light intensity
    ambient: float
    tint: tuple[float, float, float]
    fog_color: tuple[float, float, float]
    fog_dist: float                           # e-folding distance (m)
    clouds: float                             # cloud opacity 0..1
    cloud_color: tuple[float, float, float]
    grass: tuple[float, float, float]
    grass2: tuple[float, float, float]        # second grass tone (patches)
    road: tuple[float, float, float]
    marking: tuple[float, float, float]
    sidewalk: tuple[float, float, float]
    gravel: tuple[float, float, float]
    hills: tuple[float, float, float]
    roof_snow: bool
    leaves: str                               # summer|fall|winter|spring
    shadows: float
    noise: float                              # sensor noise sigma (0..1 scale)
    contrast: float
    night: bool = False
    rain: bool = False
    snowfall: bool = False
    wet: float = 0.0


_LOOKS: dict[str, _Look] = {
    "summer": _Look((0.25, 0.45, 0.85), (0.70, 0.82, 0.95), (0.4, -0.5, 0.75), 0.75, 0.45,
                    (1.0, 0.98, 0.93), (0.75, 0.85, 0.95), 900.0, 0.35, (1.0, 1.0, 1.0),
                    (0.22, 0.45, 0.12), (0.30, 0.52, 0.15), (0.30, 0.30, 0.32),
                    (0.92, 0.92, 0.88), (0.62, 0.60, 0.58), (0.50, 0.45, 0.38),
                    (0.30, 0.45, 0.30), False, "summer", 0.55, 0.008, 1.0),
    "fall": _Look((0.35, 0.45, 0.70), (0.90, 0.75, 0.60), (-0.6, -0.4, 0.35), 0.65, 0.40,
                  (1.08, 0.92, 0.75), (0.85, 0.75, 0.65), 500.0, 0.5, (0.95, 0.85, 0.78),
                  (0.45, 0.38, 0.15), (0.55, 0.30, 0.10), (0.33, 0.31, 0.30),
                  (0.85, 0.82, 0.72), (0.58, 0.55, 0.50), (0.48, 0.40, 0.30),
                  (0.50, 0.40, 0.25), False, "fall", 0.5, 0.01, 1.0),
    "winter": _Look((0.62, 0.66, 0.72), (0.85, 0.87, 0.90), (0.2, 0.8, 0.3), 0.25, 0.80,
                    (0.92, 0.96, 1.06), (0.85, 0.87, 0.90), 300.0, 0.9, (0.82, 0.84, 0.88),
                    (0.93, 0.94, 0.97), (0.86, 0.88, 0.93), (0.42, 0.42, 0.44),
                    (0.80, 0.80, 0.82), (0.90, 0.91, 0.94), (0.88, 0.89, 0.92),
                    (0.88, 0.90, 0.94), True, "winter", 0.1, 0.012, 0.9, snowfall=True),
    "spring": _Look((0.45, 0.60, 0.85), (0.82, 0.88, 0.92), (0.7, 0.3, 0.6), 0.6, 0.55,
                    (1.0, 1.0, 0.98), (0.80, 0.86, 0.90), 600.0, 0.55, (1.0, 1.0, 1.0),
                    (0.40, 0.65, 0.22), (0.45, 0.38, 0.25), (0.36, 0.36, 0.37),
                    (0.90, 0.90, 0.86), (0.66, 0.64, 0.62), (0.52, 0.47, 0.40),
                    (0.42, 0.58, 0.38), False, "spring", 0.35, 0.01, 1.0, wet=0.2),
    "rain": _Look((0.30, 0.32, 0.36), (0.50, 0.52, 0.55), (0.0, 0.0, 1.0), 0.05, 0.60,
                  (0.88, 0.92, 1.00), (0.48, 0.50, 0.53), 160.0, 1.0, (0.36, 0.37, 0.40),
                  (0.14, 0.28, 0.10), (0.18, 0.30, 0.12), (0.16, 0.16, 0.18),
                  (0.60, 0.60, 0.58), (0.38, 0.38, 0.38), (0.30, 0.27, 0.24),
                  (0.25, 0.30, 0.27), False, "summer", 0.0, 0.015, 0.75, rain=True, wet=0.9),
    "fog": _Look((0.74, 0.75, 0.76), (0.80, 0.80, 0.80), (0.0, 0.0, 1.0), 0.05, 0.85,
                 (1.0, 1.0, 1.0), (0.80, 0.80, 0.80), 28.0, 0.0, (0.8, 0.8, 0.8),
                 (0.25, 0.38, 0.18), (0.30, 0.40, 0.20), (0.35, 0.35, 0.36),
                 (0.85, 0.85, 0.83), (0.60, 0.60, 0.58), (0.48, 0.45, 0.40),
                 (0.70, 0.72, 0.72), False, "summer", 0.0, 0.01, 0.85, wet=0.3),
    "night": _Look((0.01, 0.015, 0.04), (0.04, 0.05, 0.09), (0.0, 0.0, 1.0), 0.0, 0.06,
                   (0.85, 0.9, 1.1), (0.05, 0.05, 0.08), 400.0, 0.2, (0.06, 0.06, 0.09),
                   (0.20, 0.40, 0.12), (0.26, 0.46, 0.14), (0.30, 0.30, 0.32),
                   (0.92, 0.92, 0.88), (0.60, 0.58, 0.56), (0.50, 0.45, 0.38),
                   (0.03, 0.04, 0.06), False, "summer", 0.0, 0.03, 1.0, night=True),
    "dusk": _Look((0.20, 0.22, 0.45), (0.98, 0.55, 0.30), (0.9, 0.3, 0.08), 0.5, 0.22,
                  (1.15, 0.80, 0.62), (0.80, 0.50, 0.40), 500.0, 0.45, (0.90, 0.55, 0.45),
                  (0.22, 0.40, 0.12), (0.28, 0.45, 0.14), (0.30, 0.30, 0.32),
                  (0.92, 0.92, 0.88), (0.62, 0.60, 0.58), (0.50, 0.45, 0.38),
                  (0.25, 0.20, 0.25), False, "summer", 0.6, 0.015, 1.0),
}


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cells: Sequence[int],
                 weights: Sequence[float]) -> np.ndarray:
    """Multi-octave value noise in [0, 1], float32, built by cubic upsampling."""
    out = np.zeros(shape, np.float32)
    for c, w in zip(cells, weights):
        small = rng.random((max(2, shape[0] // c + 2), max(2, shape[1] // c + 2))).astype(
            np.float32)
        big = cv2.resize(small, (small.shape[1] * c, small.shape[0] * c),
                         interpolation=cv2.INTER_CUBIC)
        out += w * big[:shape[0], :shape[1]]
    out -= out.min()
    m = out.max()
    return out / m if m > 0 else out


# ----------------------------------------------------------------------------- the scene
class SyntheticScene:
    """A seeded procedural route with fixed geometry, renderable under any condition.

    Args:
        seed: Seed of the geometry (and, combined with the condition, of the traversals).
        length: Route length covered by frames, metres.
        spacing: Default frame spacing, metres (used by :meth:`traversal`).

    Attributes:
        centre_s, centre_xy, centre_psi: The road centreline sampled every 0.5 m (arclength,
            position, heading).
    """

    def __init__(self, seed: int = 0, length: float = 800.0, spacing: float = 2.0) -> None:
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool):
            raise TypeError(f"seed: expected int, got {type(seed).__name__}")
        if not (np.isfinite(length) and length > 0):
            raise GanlocValueError(f"length: must be positive, got {length}")
        if not (np.isfinite(spacing) and spacing > 0):
            raise GanlocValueError(f"spacing: must be positive, got {spacing}")
        self.seed = int(seed)
        self.length = float(length)
        self.spacing = float(spacing)
        rng = np.random.default_rng([self.seed, 7])
        s_end = self.length + VIEW_AHEAD + 60.0
        self.s0 = -40.0
        s = np.arange(self.s0, s_end, 0.5)
        # curvature: a few random sinusoids, radius >= ~120 m
        kappa = np.zeros_like(s)
        for _ in range(3):
            wl = rng.uniform(150, 500)
            kappa += rng.uniform(-1, 1) / 400.0 * np.sin(2 * np.pi * s / wl + rng.uniform(0, 6.3))
        kappa = np.clip(kappa, -1 / 120, 1 / 120)
        psi = np.cumsum(kappa) * 0.5 + rng.uniform(0, 2 * np.pi)
        xy = np.cumsum(np.stack([np.cos(psi), np.sin(psi)], 1) * 0.5, axis=0)
        self.centre_s, self.centre_xy, self.centre_psi = s, xy, psi
        self._cos, self._sin = np.cos(psi), np.sin(psi)
        self._centre_tab = [np.ascontiguousarray(a) for a in (xy[:, 0], xy[:, 1], self._cos,
                                                                self._sin)]
        self._centre_dtab = [np.append(np.diff(a), 0.0) for a in self._centre_tab]
        # zones
        kinds = ["town", "suburb", "forest", "field", "industrial"]
        zs, zk = [], []
        pos, prev = self.s0, ""
        while pos < s_end:
            k = str(rng.choice([x for x in kinds if x != prev]))
            zs.append(pos)
            zk.append(k)
            pos += rng.uniform(70, 170)
            prev = k
        self.zone_start = np.array(zs)
        self.zone_kind = zk
        # ground textures (road-aligned strip: along s every 0.5 m, across l every 0.25 m)
        self._l_max = 60.0
        n_s = int((s_end - self.s0) / 0.5) + 4
        n_l = int(2 * self._l_max / 0.25) + 4
        self._tex_coarse = _value_noise(rng, (n_s, n_l), (24, 6, 2), (0.5, 0.35, 0.15))
        self._tex_fine = _value_noise(rng, (256, 256), (16, 4, 1), (0.3, 0.4, 0.3))
        self._tex_fine = np.tile(self._tex_fine, (1, 1))
        self._sky_tex = _value_noise(rng, (128, 1024), (32, 8, 2), (0.6, 0.3, 0.1))
        hills = _value_noise(rng, (1, 2048), (256, 64, 8), (0.6, 0.3, 0.1))[0]
        self._hills = (0.6 + 4.5 * hills).astype(np.float32)        # degrees above horizon
        self._build_objects(rng, s_end)

    # -- centreline helpers
    def centre(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centreline position and unit tangent at arclength ``s``: (x, y, cos psi, sin psi).

        Linear interpolation of the 0.5 m samples (the tangent stays unit to ~1e-6).
        """
        f = np.atleast_1d((np.asarray(s, np.float64) - self.s0) * 2.0)
        shape = np.shape(s)
        np.clip(f, 0.0, self.centre_s.shape[0] - 1.000001, out=f)
        i0 = f.astype(np.int64)
        fr = f - i0
        tab = self._centre_tab
        d = self._centre_dtab
        out = tuple((tab[k][i0] + d[k][i0] * fr).reshape(shape) for k in range(4))
        return out[0], out[1], out[2], out[3]

    def to_world(self, s: np.ndarray, lat: np.ndarray, z: np.ndarray | float = 0.0) -> np.ndarray:
        """World points ``(..., 3)`` of road coordinates (arclength, left offset, height)."""
        s = np.asarray(s, np.float64)
        x, y, c, sn = self.centre(s)
        lat = np.asarray(lat, np.float64)
        return np.stack([x - sn * lat, y + c * lat,
                         np.broadcast_to(z, np.broadcast(s, lat).shape)], axis=-1)

    def to_road(self, px: np.ndarray, py: np.ndarray, s_guess: np.ndarray | float
                ) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates (s, l) of world ground points by Newton projection on the centreline."""
        s = np.asarray(s_guess, np.float64) + np.zeros_like(px)
        for _ in range(2):
            x, y, c, sn = self.centre(s)
            s = s + (px - x) * c + (py - y) * sn
        x, y, c, sn = self.centre(s)
        return s, -(px - x) * sn + (py - y) * c

    # -- geometry
    def _build_objects(self, rng: np.random.Generator, s_end: float) -> None:
        faces: list[tuple[np.ndarray, int, tuple[float, float, float], int, int, bool]] = []
        # (verts (4,3), material, albedo, object id, layer, lit-at-night)
        obj_centre: list[np.ndarray] = []
        trees: list[dict[str, Any]] = []
        lamps: list[tuple[float, float]] = []
        shadows: list[np.ndarray] = []            # footprint polygons (world xy), heights

        def new_obj(centre: np.ndarray) -> int:
            obj_centre.append(centre)
            return len(obj_centre) - 1

        def box(s_c: float, l_near: float, side: int, width: float, depth: float,
                height: float, albedo: tuple[float, float, float], mat: int = M_WALL,
                roof: str = "flat", windows: bool = True, roof_albedo: Any = None,
                lit_p: float = 0.4, win_h: float = 3.0) -> None:
            # footprint corners in road coords: along s [s_c-w/2, s_c+w/2], l from l_near
            l_far = l_near + depth
            ss = np.array([s_c - width / 2, s_c + width / 2])
            ls = side * np.array([l_near, l_far])
            corners = self.to_world(np.array([ss[0], ss[1], ss[1], ss[0]]),
                                    np.array([ls[0], ls[0], ls[1], ls[1]]))[:, :2]
            cen = np.array([corners[:, 0].mean(), corners[:, 1].mean(), height / 2])
            oid = new_obj(cen)
            shadows.append(np.concatenate([corners, np.full((4, 1), height)], 1))
            # walls: edges of the footprint quad, split into <= 8 m chunks
            for a in range(4):
                p, q = corners[a], corners[(a + 1) % 4]
                n_split = max(1, int(np.ceil(np.linalg.norm(q - p) / 8.0)))
                for k in range(n_split):
                    u0, u1 = k / n_split, (k + 1) / n_split
                    a0, a1 = p + (q - p) * u0, p + (q - p) * u1
                    v = np.array([[a0[0], a0[1], 0], [a1[0], a1[1], 0],
                                  [a1[0], a1[1], height], [a0[0], a0[1], height]])
                    faces.append((v, mat, albedo, oid, 0, False))
                    facing_road = a == 0
                    if windows and (facing_road or rng.random() < 0.5):
                        seg = np.linalg.norm(a1 - a0)
                        d = (a1 - a0) / max(seg, 1e-9)
                        nvec = np.array([d[1], -d[0]]) * side
                        # outward normal: away from footprint centre
                        mid = (a0 + a1) / 2
                        outward = mid - cen[:2]
                        nvec = np.array([d[1], -d[0]])
                        if np.dot(nvec, outward) < 0:
                            nvec = -nvec
                        off = nvec * 0.03
                        n_floors = max(1, int((height - 0.8) // win_h))
                        n_cols = int(seg // 2.6)
                        for fl in range(n_floors):
                            z0 = 0.9 + fl * win_h
                            for cc in range(n_cols):
                                if rng.random() < 0.12:
                                    continue
                                t0 = (cc + 0.5) * seg / max(n_cols, 1) - 0.6
                                b0 = a0 + d * t0 + off
                                b1 = b0 + d * 1.2
                                z1 = z0 + 1.4
                                vw = np.array([[b0[0], b0[1], z0], [b1[0], b1[1], z0],
                                               [b1[0], b1[1], z1], [b0[0], b0[1], z1]])
                                faces.append((vw, M_WINDOW, (0.22, 0.26, 0.32), oid, 1,
                                              bool(rng.random() < lit_p)))
                        if facing_road and k == n_split // 2 and height < 20:
                            b0 = a0 + d * (seg / 2 - 0.5) + off
                            b1 = b0 + d * 1.0
                            vd = np.array([[b0[0], b0[1], 0], [b1[0], b1[1], 0],
                                           [b1[0], b1[1], 2.1], [b0[0], b0[1], 2.1]])
                            faces.append((vd, M_DOOR, (0.35, 0.22, 0.12), oid, 1, False))
            ra = roof_albedo or (0.35, 0.33, 0.32)
            if roof == "flat":
                v = np.concatenate([corners, np.full((4, 1), height)], 1)
                faces.append((v, M_ROOF, ra, oid, 0, False))
            else:  # gabled, ridge along the road direction
                ridge_h = height + min(width, depth) * 0.35
                mid_l = (ls[0] + ls[1]) / 2
                r = self.to_world(ss, np.array([mid_l, mid_l]), ridge_h)
                c3 = np.concatenate([corners, np.full((4, 1), height)], 1)
                faces.append((np.array([c3[0], c3[1], r[1], r[0]]), M_ROOF, ra, oid, 0, False))
                faces.append((np.array([c3[2], c3[3], r[0], r[1]]), M_ROOF, ra, oid, 0, False))
                faces.append((np.array([c3[1], c3[2], r[1], r[1]]), mat, albedo, oid, 0, False))
                faces.append((np.array([c3[3], c3[0], r[0], r[0]]), mat, albedo, oid, 0, False))

        def tree(s_c: float, l_c: float, conifer: bool, scale: float = 1.0) -> None:
            base = self.to_world(np.array(s_c), np.array(l_c))
            h = (rng.uniform(6, 12) if conifer else rng.uniform(5, 9)) * scale
            r = (rng.uniform(1.4, 2.4) if conifer else rng.uniform(1.8, 3.2)) * scale
            oid = new_obj(base + np.array([0, 0, h / 2]))
            tw = 0.18 * scale + 0.05
            th = h * (0.35 if conifer else 0.55)
            d = np.array([1.0, 0.0])
            for dd in (d, np.array([0.0, 1.0])):
                a0 = base[:2] - dd * tw
                a1 = base[:2] + dd * tw
                v = np.array([[a0[0], a0[1], 0], [a1[0], a1[1], 0], [a1[0], a1[1], th],
                              [a0[0], a0[1], th]])
                faces.append((v, M_TRUNK, (0.30, 0.22, 0.15), oid, 0, False))
            k = 12
            trees.append({
                "pos": base, "h": h, "r": r, "conifer": conifer, "oid": oid,
                "profile": rng.uniform(0.8, 1.15, k), "hue": rng.uniform(0, 1),
                "blossom": rng.random() < 0.35, "branches": rng.uniform(-1.0, 1.0, 5),
                "spots": rng.uniform(-0.7, 0.7, (6, 2)), "trunk_h": th,
            })

        def lamp(s_c: float, side: int) -> None:
            l_c = side * (ROAD_HALF_WIDTH + 0.9)
            base = self.to_world(np.array(s_c), np.array(l_c))
            oid = new_obj(base + np.array([0, 0, 3.5]))
            lamps.append((s_c, l_c))
            w = 0.08
            for dd in (np.array([1.0, 0.0]), np.array([0.0, 1.0])):
                a0, a1 = base[:2] - dd * w, base[:2] + dd * w
                v = np.array([[a0[0], a0[1], 0], [a1[0], a1[1], 0], [a1[0], a1[1], 6.5],
                              [a0[0], a0[1], 6.5]])
                faces.append((v, M_POLE, (0.35, 0.36, 0.38), oid, 0, False))
            head = self.to_world(np.array([s_c - 0.4, s_c + 0.4, s_c + 0.4, s_c - 0.4]),
                                 np.array([l_c - side * 1.4, l_c - side * 1.4, l_c - side * 0.2,
                                           l_c - side * 0.2]), 6.5)
            faces.append((head, M_LAMP, (0.5, 0.5, 0.5), oid, 1, True))

        def fence(s_a: float, s_b: float, side: int, l_c: float) -> None:
            n_post = int((s_b - s_a) / 3.0)
            for i in range(n_post + 1):
                sc = s_a + 3.0 * i
                p = self.to_world(np.array(sc), np.array(side * l_c))
                oid = new_obj(p + np.array([0, 0, 0.6]))
                a0, a1 = p[:2] - 0.06, p[:2] + 0.06
                v = np.array([[a0[0], a0[1], 0], [a1[0], a1[1], 0], [a1[0], a1[1], 1.2],
                              [a0[0], a0[1], 1.2]])
                faces.append((v, M_FENCE, (0.45, 0.33, 0.20), oid, 0, False))
                if i < n_post:
                    q = self.to_world(np.array(sc + 3.0), np.array(side * l_c))
                    for zr in (0.5, 1.0):
                        v = np.array([[p[0], p[1], zr], [q[0], q[1], zr],
                                      [q[0], q[1], zr + 0.1], [p[0], p[1], zr + 0.1]])
                        faces.append((v, M_FENCE, (0.50, 0.38, 0.24), oid, 1, False))

        facade = [(0.75, 0.68, 0.58), (0.62, 0.35, 0.28), (0.85, 0.82, 0.74), (0.55, 0.55, 0.58),
                  (0.80, 0.70, 0.45), (0.45, 0.50, 0.58), (0.70, 0.45, 0.35), (0.90, 0.88, 0.85)]
        roofs = [(0.45, 0.20, 0.15), (0.25, 0.25, 0.28), (0.35, 0.30, 0.25)]
        for zi, z0 in enumerate(self.zone_start):
            z1 = self.zone_start[zi + 1] if zi + 1 < len(self.zone_start) else s_end
            kind = self.zone_kind[zi]
            for side in (1, -1):
                s = z0 + rng.uniform(0, 4)
                if kind == "town":
                    while s < z1 - 6:
                        w = rng.uniform(8, 16)
                        if s + w > z1:
                            break
                        box(s + w / 2, ROAD_HALF_WIDTH + 3.2 + rng.uniform(0, 1.2), side, w,
                            rng.uniform(8, 14), rng.uniform(6, 16),
                            facade[rng.integers(len(facade))], lit_p=0.45)
                        s += w + rng.uniform(0.3, 4)
                    for sl in np.arange(z0 + 10, z1, 24.0):
                        lamp(sl + (0 if side > 0 else 12), side)
                elif kind == "suburb":
                    while s < z1 - 8:
                        w = rng.uniform(7, 11)
                        if s + w > z1:
                            break
                        box(s + w / 2, ROAD_HALF_WIDTH + rng.uniform(7, 12), side, w,
                            rng.uniform(7, 10), rng.uniform(3, 6),
                            facade[rng.integers(len(facade))], roof="gable",
                            roof_albedo=roofs[rng.integers(len(roofs))], lit_p=0.35)
                        gap = rng.uniform(6, 14)
                        if rng.random() < 0.8:
                            tree(s + w + gap / 2, side * (ROAD_HALF_WIDTH + rng.uniform(4, 9)),
                                 rng.random() < 0.3)
                        s += w + gap
                    fence(z0 + 2, z1 - 2, side, ROAD_HALF_WIDTH + 3.0)
                    if side > 0:
                        for sl in np.arange(z0 + 15, z1, 35.0):
                            lamp(sl, side)
                elif kind == "forest":
                    while s < z1:
                        tree(s, side * (ROAD_HALF_WIDTH + rng.uniform(3, 25)), rng.random() < 0.7,
                             rng.uniform(0.8, 1.3))
                        s += rng.uniform(1.5, 4.5)
                elif kind == "field":
                    while s < z1:
                        if rng.random() < 0.5:
                            tree(s, side * (ROAD_HALF_WIDTH + rng.uniform(5, 35)),
                                 rng.random() < 0.3, rng.uniform(0.9, 1.4))
                        s += rng.uniform(10, 30)
                    if side < 0:
                        fence(z0 + 2, z1 - 2, side, ROAD_HALF_WIDTH + 4.0)
                    else:
                        for sl in np.arange(z0 + 5, z1, 40.0):
                            lamp(sl, side)
                else:  # industrial
                    while s < z1 - 15:
                        w = rng.uniform(18, 35)
                        if s + w > z1:
                            break
                        box(s + w / 2, ROAD_HALF_WIDTH + rng.uniform(8, 16), side, w,
                            rng.uniform(15, 25), rng.uniform(6, 10),
                            [(0.55, 0.58, 0.60), (0.65, 0.55, 0.40), (0.40, 0.48, 0.55)][
                                rng.integers(3)], win_h=4.0, lit_p=0.2)
                        s += w + rng.uniform(4, 12)
                    if side > 0:
                        for sl in np.arange(z0 + 8, z1, 30.0):
                            lamp(sl, side)
        self._obj_centre = np.array(obj_centre) if obj_centre else np.zeros((0, 3))
        f_verts = np.array([f[0] for f in faces], np.float64)
        self._f_verts = f_verts
        self._f_mat = np.array([f[1] for f in faces], np.int32)
        self._f_albedo = np.array([f[2] for f in faces], np.float32)
        self._f_obj = np.array([f[3] for f in faces], np.int64)
        self._f_layer = np.array([f[4] for f in faces], np.int32)
        self._f_lit = np.array([f[5] for f in faces], bool)
        self._f_double = np.isin(self._f_mat, [M_TRUNK, M_POLE, M_FENCE, M_LAMP])
        e1 = f_verts[:, 1] - f_verts[:, 0]
        e2 = f_verts[:, 3] - f_verts[:, 0]
        nrm = np.cross(e1, e2)
        nn = np.linalg.norm(nrm, axis=1, keepdims=True)
        self._f_normal = nrm / np.maximum(nn, 1e-12)
        # orient normals outward from the object centre
        cen = self._obj_centre[self._f_obj]
        fc = f_verts.mean(1)
        flip = np.einsum("ij,ij->i", self._f_normal, fc - cen) < 0
        roof_like = self._f_mat == M_ROOF
        self._f_normal[flip & ~roof_like] *= -1
        self._f_normal[roof_like & (self._f_normal[:, 2] < 0)] *= -1
        self._f_centre = fc
        self._trees = trees
        self._tree_pos = np.array([t["pos"] for t in trees]) if trees else np.zeros((0, 3))
        self._lamps = np.array(lamps) if lamps else np.zeros((0, 2))
        self._lamp_s_sorted = np.sort(self._lamps[:, 0]) if lamps else np.zeros(0)
        self._shadow_boxes = shadows

    # -- traversals
    def traversal(self, n_frames: int, condition: str, jitter: float = 1.0,
                  spacing: float | None = None, run: int = 0) -> np.ndarray:
        """Camera-to-world poses ``(n_frames, 7)`` of one traversal of the route.

        Frame ``i`` is at arclength ``i * spacing`` (plus a smooth along-track jitter) in the
        right lane. The jitter pattern depends on (seed, condition); ``jitter=0`` gives the
        same poses for every condition.

        Args:
            n_frames: Number of frames.
            condition: Condition name (seeds the jitter).
            jitter: Scale of the lateral/along-track/rotational jitter (1 = defaults).
            spacing: Frame spacing in metres (default the scene's).
            run: Traversal number; another run of the same condition gets another jitter.
        """
        sp = self.spacing if spacing is None else float(spacing)
        i = np.arange(n_frames, dtype=np.float64)
        s = i * sp
        key = int.from_bytes(condition.encode()[:8].ljust(8, b"\0"), "little") % (2**31)
        rng = np.random.default_rng([self.seed, 11, key, int(run)])

        def smooth(amp: float) -> np.ndarray:
            out = np.zeros(n_frames)
            for _ in range(3):
                wl = rng.uniform(20, 120)  # frames
                out += np.sin(2 * np.pi * i / wl + rng.uniform(0, 6.3)) * rng.uniform(0.3, 1.0)
            return out / 2.0 * amp * jitter

        s = s + smooth(0.3)
        lat = LANE_OFFSET + smooth(0.4)
        yaw = np.radians(smooth(1.5))
        pitch = np.radians(PITCH_DEG + smooth(0.8))
        roll = np.radians(smooth(0.6))
        pos = self.to_world(s, lat, CAMERA_HEIGHT + smooth(0.03))
        _, _, c, sn = self.centre(s)
        heading = np.arctan2(sn, c) + yaw
        r = _camera_rotation(heading, pitch, roll)
        return np.concatenate([pos, matrix_to_quat(r)], axis=1)

    # -- rendering
    def render(self, pose: np.ndarray, condition: str, size: Size = 256,
               noise_seed: int = 0) -> np.ndarray:
        """Render one frame.

        Args:
            pose: ``(7,)`` camera-to-world ``[x, y, z, qw, qx, qy, qz]``.
            condition: One of :data:`ALL_CONDITIONS`.
            size: Output size (int or ``(height, width)``).
            noise_seed: Seed of the per-frame random effects (sensor noise, rain, snow).

        Returns:
            ``(H, W, 3)`` uint8 RGB image.
        """
        if condition not in _LOOKS:
            raise GanlocValueError(f"condition: unknown {condition!r}; choose from "
                                   f"{list(ALL_CONDITIONS)}")
        hw = size_hw(size)
        assert hw is not None
        return _render(self, np.asarray(pose, np.float64), _LOOKS[condition], hw,
                       np.random.default_rng([self.seed, 13, noise_seed]))

    def intrinsics(self, size: Size = 256) -> np.ndarray:
        """3x3 camera matrix for ``size`` (80 deg horizontal field of view, square pixels)."""
        hw = size_hw(size)
        assert hw is not None
        return _intrinsics(hw)


def _camera_rotation(heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """R_wc for heading (world yaw of the forward axis), pitch down (+) and roll, vectorised."""
    heading, pitch, roll = np.broadcast_arrays(np.asarray(heading, float),
                                               np.asarray(pitch, float),
                                               np.asarray(roll, float))
    ch, sh = np.cos(heading), np.sin(heading)
    f = np.stack([ch, sh, np.zeros_like(ch)], -1)
    right = np.stack([sh, -ch, np.zeros_like(ch)], -1)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), f.shape)
    base = np.stack([right, down, f], -1)         # columns: camera x, y, z in world
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(cp), np.zeros_like(cp)
    # pitch about camera x (positive = look down: forward gains a -world-z component)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cp, sp], -1),
                   np.stack([zero, -sp, cp], -1)], -2)
    rz = np.stack([np.stack([cr, -sr, zero], -1), np.stack([sr, cr, zero], -1),
                   np.stack([zero, zero, one], -1)], -2)
    out: np.ndarray = base @ rx @ rz
    return out


def _intrinsics(hw: tuple[int, int]) -> np.ndarray:
    h, w = hw
    f = (w / 2.0) / math.tan(math.radians(HFOV_DEG / 2))
    return np.array([[f, 0, (w - 1) / 2.0], [0, f, (h - 1) / 2.0], [0, 0, 1.0]])


_RAY_CACHE: dict[tuple[int, int], np.ndarray] = {}


def _rays(hw: tuple[int, int]) -> np.ndarray:
    if hw not in _RAY_CACHE:
        k = _intrinsics(hw)
        v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
        _RAY_CACHE[hw] = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1],
                                   np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
    return _RAY_CACHE[hw]


def _clip_near(pc: np.ndarray, near: float) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a camera-frame polygon against z >= near."""
    out = []
    n = len(pc)
    for i in range(n):
        a, b = pc[i], pc[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if len(out) >= 3 else None


def _render(scene: SyntheticScene, pose: np.ndarray, lk: _Look, hw: tuple[int, int],
            rng: np.random.Generator) -> np.ndarray:
    h, w = hw
    k = _intrinsics(hw)
    r_wc = quat_to_matrix(pose[3:])
    cam = pose[:3]
    rc_ = _rays(hw)
    rays_w = np.empty_like(rc_)                      # (HW, 3); camera z-depth = ray param
    r32 = r_wc.astype(np.float32)
    for a_ in range(3):
        rays_w[:, a_] = rc_[:, 0] * r32[a_, 0] + rc_[:, 1] * r32[a_, 1] + r32[a_, 2]
    sun = np.array(lk.sun_dir, np.float64)
    sun /= np.linalg.norm(sun)
    tint = np.array(lk.tint, np.float32)
    fog_c = np.array(lk.fog_color, np.float32)
    img = np.empty((h * w, 3), np.float32)
    dz = rays_w[:, 2]
    ground = dz < -1e-6
    t = np.full(h * w, np.inf, np.float32)
    t[ground] = np.float32(cam[2]) / -dz[ground]
    ground &= t < MAX_GROUND_DIST
    sky = ~ground
    # ---------------- sky (+ distant hills)
    ds = rays_w[sky]
    nrm = np.linalg.norm(ds, axis=1)
    el = np.clip(ds[:, 2] / nrm, -1, 1) * np.float32(57.29578)   # ~degrees (small angles)
    az = (np.arctan2(ds[:, 1], ds[:, 0]) + np.pi) / (2 * np.pi)
    e = np.clip(el / 40.0, 0, 1)[:, None].astype(np.float32)
    col = (np.array(lk.sky_horizon, np.float32) * (1 - e) + np.array(lk.sky_top, np.float32) * e)
    if lk.clouds > 0:
        ty = np.clip((el / 60.0) * 127, 0, 127).astype(np.int64)
        tx = (az * 1023).astype(np.int64) % 1024
        cl = scene._sky_tex[ty, tx]
        a = (np.clip((cl - 0.45) * 3.0, 0, 1) * lk.clouds * np.clip(el / 3.0, 0, 1))[:, None]
        col = col * (1 - a) + np.array(lk.cloud_color, np.float32) * a
    hill_h = scene._hills[(az * 2047).astype(np.int64) % 2048]
    hm = (el < hill_h) & (el > -5)
    hc = np.array(lk.hills, np.float32) * (0.85 + 0.15 * lk.ambient)
    haze = 0.45 if lk.fog_dist > 100 else 1.0
    col[hm] = hc * (1 - haze) + fog_c * haze if lk.fog_dist > 100 else fog_c
    if lk.night:
        stars = rng.random(col.shape[0]) > 0.997
        col[stars & ~hm] += 0.5
    img[sky] = col
    # ---------------- ground
    gi = np.flatnonzero(ground)
    tg = t[gi]
    px = cam[0] + tg * rays_w[gi, 0]
    py = cam[1] + tg * rays_w[gi, 1]
    s_cam, _ = scene.to_road(np.array([cam[0]]), np.array([cam[1]]),
                             np.array([_guess_s(scene, cam)]))
    fwd = r_wc[:2, 2] / max(np.linalg.norm(r_wc[:2, 2]), 1e-9)
    guess = s_cam[0] + (px - cam[0]) * fwd[0] + (py - cam[1]) * fwd[1]
    gs, gl = scene.to_road(px, py, guess)
    al = np.abs(gl)
    coarse_i = np.clip(((gs - scene.s0) / 0.5).astype(np.int64), 0, scene._tex_coarse.shape[0] - 1)
    coarse_j = np.clip(((gl + scene._l_max) / 0.25).astype(np.int64), 0,
                       scene._tex_coarse.shape[1] - 1)
    nc = scene._tex_coarse[coarse_i, coarse_j]
    nf = scene._tex_fine[(gs / 0.06).astype(np.int64) % 256, (gl / 0.06).astype(np.int64) % 256]
    # fine detail fades with distance (no shimmering far away)
    fade = np.clip(1.0 - tg / 40.0, 0, 1).astype(np.float32)
    zone_idx = np.clip(np.searchsorted(scene.zone_start, gs, side="right") - 1, 0, None)
    is_town = np.isin(zone_idx, [i for i, kz in enumerate(scene.zone_kind) if kz == "town"])
    grass = np.array(lk.grass, np.float32)
    grass2 = np.array(lk.grass2, np.float32)
    mix = np.clip((nc - 0.35) * 2.5, 0, 1)[:, None]
    gcol = grass * (1 - mix) + grass2 * mix
    gcol *= (0.8 + 0.4 * (nf * fade + 0.5 * (1 - fade)))[:, None]
    road = al < ROAD_HALF_WIDTH
    side = (al >= ROAD_HALF_WIDTH) & (al < ROAD_HALF_WIDTH + np.where(is_town, 3.0, 0.8))
    gcol[side] = np.where(is_town[side, None], np.array(lk.sidewalk, np.float32),
                          np.array(lk.gravel, np.float32)) * (0.9 + 0.2 * nf[side, None])
    rc = np.array(lk.road, np.float32) * (0.85 + 0.3 * nc[road, None]
                                          * (0.6 + 0.4 * nf[road, None]))
    if lk.wet > 0:
        # wet road: darker, reflecting the sky more at grazing angles
        graze = np.clip(tg[road] / 60.0, 0, 1)[:, None]
        rc = rc * (1 - 0.3 * lk.wet) + np.array(lk.sky_horizon, np.float32) * (
            0.55 * lk.wet * graze)
    gcol[road] = rc
    sl = gs % 9.0
    mark = ((al < 0.08) & (sl < 3.0)) | (np.abs(al - (ROAD_HALF_WIDTH - 0.3)) < 0.07)
    gcol[mark] = np.array(lk.marking, np.float32)
    if lk.leaves == "winter":
        # snow on the road edges and in the wheel-free middle
        snowy = road & ((al > ROAD_HALF_WIDTH - 0.9 + 0.3 * nc) | (al < 0.35 + 0.2 * nc))
        gcol[snowy] = np.array(lk.grass, np.float32) * (0.95 + 0.05 * nf[snowy, None])
    elif lk.leaves == "fall":
        leaves = (~road) & (nf > 0.72)
        gcol[leaves] = np.array([0.70, 0.35, 0.08], np.float32)
    elif lk.leaves == "spring":
        mud = (~road) & (~side) & (nc > 0.78)
        gcol[mud] = np.array([0.35, 0.27, 0.18], np.float32)
    # lighting on the ground (normal = +z)
    light = lk.ambient + lk.sun * max(0.0, sun[2])
    gcol = gcol * light
    if lk.night:
        lamp_light = _lamp_light(scene, gs, gl)
        head = np.exp(-(((px - cam[0]) * fwd[1] - (py - cam[1]) * fwd[0]) ** 2) / 8.0) \
            * np.clip(1.0 - tg / 45.0, 0, 1) * np.clip(tg - 1.0, 0, 1)
        gcol = gcol + (np.array(lk.grass, np.float32) * 0 + 1) * 0 + gcol / max(light, 1e-3) * (
            (1.6 * lamp_light + 0.9 * head)[:, None] * np.array([1.0, 0.85, 0.6], np.float32))
    fa = (1 - np.exp(-tg / lk.fog_dist)).astype(np.float32)[:, None]
    img[gi] = gcol * tint * (1 - fa) + fog_c * fa
    # ---------------- sun shadows on the ground
    out = img.reshape(h, w, 3)
    if lk.shadows > 0 and lk.sun > 0.05:
        mask = np.zeros((h, w), np.uint8)
        _draw_shadows(scene, mask, r_wc, cam, k, sun)
        if mask.any():
            m = cv2.GaussianBlur(mask, (3, 3), 0).astype(np.float32) / 255.0
            out *= (1 - lk.shadows * 0.6 * m)[..., None]
    canvas = np.clip(out * 255.0, 0, 255).astype(np.uint8)
    # ---------------- objects
    glow: list[tuple[float, float, float]] = []
    _draw_objects(scene, canvas, r_wc, cam, k, lk, sun, glow)
    img = canvas.astype(np.float32) / 255.0
    # ---------------- post effects
    if lk.night and glow:
        gl_img = np.zeros((h, w), np.float32)
        for u, v, rad in glow:
            cv2.circle(gl_img, (int(u), int(v)), max(1, int(rad)), 1.0, -1, cv2.LINE_AA)
        blur = cv2.GaussianBlur(gl_img, (0, 0), max(1.0, w / 120))
        img += blur[..., None] * np.array([1.0, 0.85, 0.55], np.float32)
    if lk.rain:
        streaks = np.zeros((h, w), np.float32)
        n = int(h * w / 180)
        x0 = rng.uniform(0, w, n)
        y0 = rng.uniform(0, h, n)
        ln = rng.uniform(0.03, 0.08, n) * h
        segs = np.stack([np.stack([x0, y0], 1), np.stack([x0 - 0.15 * ln, y0 + ln], 1)], 1)
        cv2.polylines(streaks, list(np.round(segs).astype(np.int32)), False, 1.0, 1)
        img = cv2.GaussianBlur(img, (0, 0), 0.6 * w / 256)
        img = img * (1 - 0.25 * streaks[..., None]) + 0.25 * streaks[..., None] * 0.8
    if lk.snowfall:
        n = int(h * w / 400)
        flakes = np.zeros((h, w), np.float32)
        pts = np.stack([rng.uniform(0, w, n), rng.uniform(0, h, n)], 1)
        big = rng.random(n) < 0.4
        th_small = max(1, int(round(w / 256)))
        for sel_, th_ in ((~big, th_small), (big, 2 * th_small + 1)):
            if sel_.any():
                p_ = np.round(pts[sel_]).astype(np.int32)[:, None, :]
                cv2.polylines(flakes, list(np.concatenate([p_, p_], 1)), False, 1.0, th_)
        img = img * (1 - 0.8 * flakes[..., None]) + 0.8 * flakes[..., None]
    if lk.contrast != 1.0:
        mean = img.mean(axis=(0, 1), keepdims=True)
        img = (img - mean) * lk.contrast + mean
    img += _noise_crop(rng, img.shape) * np.float32(lk.noise)
    final: np.ndarray = np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return final


_NOISE_BANK: dict[int, np.ndarray] = {}


def _noise_crop(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Gaussian sensor noise: a random crop (and flip) of a fixed per-process noise field."""
    h, w = shape[0], shape[1]
    side = max(h, w) + 64
    bank = _NOISE_BANK.get(side)
    if bank is None:
        bank = np.random.default_rng(side).standard_normal((side, side, 3), dtype=np.float32)
        _NOISE_BANK.clear()
        _NOISE_BANK[side] = bank
    y0, x0 = rng.integers(0, side - h + 1), rng.integers(0, side - w + 1)
    crop = bank[y0:y0 + h, x0:x0 + w]
    return crop[::-1] if rng.random() < 0.5 else crop


def _guess_s(scene: SyntheticScene, cam: np.ndarray) -> float:
    d = (scene.centre_xy[:, 0] - cam[0]) ** 2 + (scene.centre_xy[:, 1] - cam[1]) ** 2
    return float(scene.centre_s[int(np.argmin(d))])


def _lamp_light(scene: SyntheticScene, gs: np.ndarray, gl: np.ndarray) -> np.ndarray:
    if scene._lamps.shape[0] == 0:
        return np.zeros_like(gs)
    out = np.zeros_like(gs)
    lo, hi = gs.min() - 15, gs.max() + 15
    sel = scene._lamps[(scene._lamps[:, 0] > lo) & (scene._lamps[:, 0] < hi)]
    for s_l, l_l in sel:
        l_head = l_l - np.sign(l_l) * 1.0
        d2 = (gs - s_l) ** 2 + (gl - l_head) ** 2
        near = d2 < 200
        out[near] += np.exp(-d2[near] / 30.0)
    return out


_SHADOW_CACHE: dict[tuple[Any, ...], tuple[np.ndarray, np.ndarray]] = {}


def _shadow_polygons(scene: SyntheticScene, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World ground polygons ``(P, 10, 3)`` (+ centres) of building and tree shadows.

    A box's shadow on flat ground is the convex hull of its footprint and of the footprint
    displaced along the sun direction by its height; computed once per (scene, sun).
    """
    key = (id(scene), scene.seed, tuple(float(v) for v in sun))
    if key in _SHADOW_CACHE:
        return _SHADOW_CACHE[key]
    off = -sun[:2] / max(sun[2], 0.15)          # ground displacement per metre of height
    polys = []
    for fp in scene._shadow_boxes:
        pts = np.concatenate([fp[:, :2], fp[:, :2] + off * fp[0, 2]])
        polys.append(cv2.convexHull(pts.astype(np.float32))[:, 0, :].astype(np.float64))
    ang = np.linspace(0, 2 * np.pi, 10, endpoint=False)
    for tr in scene._trees:
        cen = tr["pos"][:2] + off * (tr["h"] * 0.65)
        rr = tr["r"] * (0.7 if tr["conifer"] else 1.0)
        polys.append(np.stack([cen[0] + rr * np.cos(ang) * (1 + 0.3 * abs(off[0])),
                               cen[1] + rr * np.sin(ang) * (1 + 0.3 * abs(off[1]))], 1))
    kmax = max([len(p) for p in polys] + [3])
    arr = np.zeros((len(polys), kmax, 3))
    for i, p in enumerate(polys):
        arr[i, :len(p), :2] = p
        arr[i, len(p):, :2] = p[-1]            # pad by repeating the last vertex
    cen = arr[:, :, :2].mean(1) if len(polys) else np.zeros((0, 2))
    if len(_SHADOW_CACHE) > 16:
        _SHADOW_CACHE.clear()
    _SHADOW_CACHE[key] = (arr, cen)
    return arr, cen


def _draw_shadows(scene: SyntheticScene, mask: np.ndarray, r_wc: np.ndarray, cam: np.ndarray,
                  k: np.ndarray, sun: np.ndarray) -> None:
    """Rasterise ground shadows of buildings and trees into ``mask`` (255 = shadow)."""
    polys, cen = _shadow_polygons(scene, sun)
    if polys.shape[0] == 0:
        return
    fwd = r_wc[:, 2]
    near = 0.3
    d = cen - cam[:2]
    sel = np.flatnonzero((np.einsum("ij,ij->i", d, d) < 100.0 ** 2) & (d @ fwd[:2] > -25))
    if sel.size == 0:
        return
    pc = (polys[sel] - cam) @ r_wc
    fxy = np.array([k[0, 0], k[1, 1]])
    cxy = k[:2, 2]
    zmin, zmax = pc[:, :, 2].min(1), pc[:, :, 2].max(1)
    zs = np.where(pc[:, :, 2:3] < near, near, pc[:, :, 2:3])
    pts_all = np.round(np.clip(pc[:, :, :2] / zs * fxy + cxy, -3e4, 3e4) * 16).astype(np.int32)
    for j in range(sel.size):
        if zmax[j] < near:
            continue
        if zmin[j] < near:
            c2 = _clip_near(pc[j], near)
            if c2 is None:
                continue
            pts = np.round(np.clip(c2[:, :2] / c2[:, 2:3] * fxy + cxy, -3e4, 3e4) * 16).astype(
                np.int32)
        else:
            pts = pts_all[j]
        cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_8, 4)


_MAT_WINDOW_NIGHT = np.array([0.95, 0.80, 0.45], np.float32)


def _crown_colors(tr: dict[str, Any], lk: _Look) -> tuple[np.ndarray, np.ndarray] | None:
    hue = tr["hue"]
    if tr["conifer"]:
        base = np.array([0.10, 0.25, 0.12]) * (0.85 + 0.3 * hue)
        if lk.leaves == "winter":
            return base * 0.8, np.array([0.92, 0.93, 0.96])
        if lk.leaves == "spring":
            return base, base * 1.4 + np.array([0.05, 0.1, 0.0])
        return base, base * 1.3
    if lk.leaves == "winter":
        return None
    if lk.leaves == "fall":
        opts = np.array([[0.85, 0.40, 0.08], [0.75, 0.18, 0.08], [0.90, 0.70, 0.15],
                         [0.55, 0.45, 0.12]])
        base = opts[int(hue * 3.999)]
        return base * 0.8, base * 1.1
    if lk.leaves == "spring":
        base = np.array([0.45, 0.72, 0.25])
        return base * 0.85, base * 1.1
    base = np.array([0.16, 0.38, 0.10]) * (0.85 + 0.3 * hue)
    return base, base * 1.35


def _draw_objects(scene: SyntheticScene, canvas: np.ndarray, r_wc: np.ndarray, cam: np.ndarray,
                  k: np.ndarray, lk: _Look, sun: np.ndarray,
                  glow: list[tuple[float, float, float]]) -> None:
    near = 0.25
    fwd = r_wc[:, 2]
    fog_c = np.array(lk.fog_color)
    tint = np.array(lk.tint)
    fx, fy, cx, cy = k[0, 0], k[1, 1], k[0, 2], k[1, 2]
    fxy = np.array([fx, fy])
    cxy = np.array([cx, cy])
    items: list[tuple[float, int, int, Any]] = []   # (depth, layer, tie-break, draw-spec)
    # ----- faces: cull by distance / direction, back faces
    rel = scene._f_centre - cam
    sel = (np.einsum("ij,ij->i", rel, rel) < (VIEW_AHEAD + 20) ** 2) & (rel @ fwd > -12)
    facing = np.einsum("ij,ij->i", scene._f_normal, cam - scene._f_verts[:, 0]) > 0
    sel &= facing | scene._f_double                   # thin parts (trunks, poles) are 2-sided
    idx = np.flatnonzero(sel)
    if idx.size:
        vc = (scene._f_verts[idx] - cam) @ r_wc                     # (F, 4, 3) camera frame
        keep = vc[:, :, 2].max(1) > near
        idx, vc = idx[keep], vc[keep]
        mat = scene._f_mat[idx]
        alb = scene._f_albedo[idx].astype(np.float64)
        if lk.roof_snow:
            alb[mat == M_ROOF] = (0.92, 0.93, 0.96)
            fen = mat == M_FENCE
            alb[fen] = alb[fen] * 0.7 + 0.25
        win = mat == M_WINDOW
        alb[win] = alb[win] * 0.55 + np.array(lk.sky_horizon) * 0.12
        nrm = scene._f_normal[idx]
        shade = lk.ambient * (0.75 + 0.25 * np.abs(nrm[:, 2])) + lk.sun * np.clip(nrm @ sun, 0,
                                                                                   None)
        col = alb * shade[:, None] * tint
        if lk.night:
            col[scene._f_lit[idx] & win] = _MAT_WINDOW_NIGHT
            col[mat == M_LAMP] = (1.0, 0.95, 0.8)
        depth = np.linalg.norm(scene._f_centre[idx] - cam, axis=1)
        odepth_a = np.linalg.norm(scene._obj_centre[scene._f_obj[idx]] - cam, axis=1)
        # details (windows, doors) share their object's fog so a facade's windows batch
        depth = np.where(scene._f_layer[idx] == 1, odepth_a, depth)
        fa = 1 - np.exp(-depth / lk.fog_dist)
        col = col * (1 - fa[:, None]) + fog_c * fa[:, None]
        col8 = np.round(np.clip(col * 255, 0, 255)).tolist()
        odepth = odepth_a.tolist()
        layer = scene._f_layer[idx].tolist()
        clipped = vc[:, :, 2].min(1) < near
        zsafe = np.where(vc[:, :, 2:3] < near, near, vc[:, :, 2:3])
        uv = np.clip(vc[:, :, :2] / zsafe * fxy + cxy, -3e4, 3e4)
        pts_all = np.round(uv * 16).astype(np.int32)
        lamp_rows = np.flatnonzero(mat == M_LAMP) if lk.night else np.zeros(0, np.int64)
        for j in range(idx.size):
            if clipped[j]:
                pc = _clip_near(vc[j], near)
                if pc is None:
                    continue
                uvj = np.clip(pc[:, :2] / pc[:, 2:3] * fxy + cxy, -3e4, 3e4)
                pts = np.round(uvj * 16).astype(np.int32)
            else:
                pts = pts_all[j]
            items.append((odepth[j], layer[j], j, (0, pts, tuple(col8[j]))))
        for jl in lamp_rows.tolist():
            cpt = vc[jl].mean(0)
            if cpt[2] > near:
                glow.append((fx * cpt[0] / cpt[2] + cx, fy * cpt[1] / cpt[2] + cy,
                             max(1.5, 0.9 * fx / cpt[2])))
    # ----- tree crowns (camera-facing billboards)
    if scene._tree_pos.shape[0]:
        rel = scene._tree_pos - cam
        d = np.linalg.norm(rel, axis=1)
        tsel = np.flatnonzero((d < VIEW_AHEAD + 20) & (rel @ fwd > -8))
        for i in tsel:
            tr = scene._trees[i]
            if tr["conifer"]:
                cen = tr["pos"] + np.array([0, 0, tr["trunk_h"] * 0.6])
            else:
                cen = tr["pos"] + np.array([0, 0, tr["trunk_h"] + tr["r"] * 0.7])
            cc = (cen - cam) @ r_wc
            if cc[2] < near + tr["r"]:
                continue
            items.append((float(d[i]) - 0.01, 2, -1, (1, tr, cc)))
    items.sort(key=lambda it: (-it[0], it[1], it[2]))
    light = lk.ambient + lk.sun * max(0.0, sun[2]) * 0.8
    batch: list[np.ndarray] = []
    batch_key: Any = None
    for depth, lay, _, spec in items:
        if spec[0] == 0:
            key = (depth, lay, spec[2])
            if lay == 1 and key == batch_key:
                batch.append(spec[1])      # non-overlapping details of one object, one colour
                continue
            if batch:
                cv2.fillPoly(canvas, batch, batch_key[2], cv2.LINE_AA, 4)
                batch, batch_key = [], None
            if lay == 1:
                batch, batch_key = [spec[1]], key
            else:
                cv2.fillConvexPoly(canvas, spec[1], spec[2], cv2.LINE_AA, 4)
            continue
        if batch:
            cv2.fillPoly(canvas, batch, batch_key[2], cv2.LINE_AA, 4)
            batch, batch_key = [], None
        _draw_tree(canvas, spec[1], spec[2], _crown_colors(spec[1], lk), lk, fx, fy, cx, cy,
                   depth, light)
    if batch:
        cv2.fillPoly(canvas, batch, batch_key[2], cv2.LINE_AA, 4)


def _fogged(col: Any, lk: _Look, depth: float, light: float) -> tuple[float, float, float]:
    fa = 1 - math.exp(-depth / lk.fog_dist)
    t, f = lk.tint, lk.fog_color
    a, b = light * (1 - fa) * 255, fa * 255
    return (min(255.0, max(0.0, col[0] * t[0] * a + f[0] * b)),
            min(255.0, max(0.0, col[1] * t[1] * a + f[1] * b)),
            min(255.0, max(0.0, col[2] * t[2] * a + f[2] * b)))


def _draw_tree(canvas: np.ndarray, tr: dict[str, Any], cc: np.ndarray, cols: Any, lk: _Look,
               fx: float, fy: float, cx: float, cy: float, depth: float,
               light: float) -> None:
    z = cc[2]
    u0, v0 = fx * cc[0] / z + cx, fy * cc[1] / z + cy
    rpx = fx * tr["r"] / z
    if rpx < 0.3:
        return
    if tr["conifer"]:
        hpx = fy * tr["h"] * 0.85 / z
        base_v = v0 + fy * tr["trunk_h"] * 0.4 / z
        dark, bright = cols
        c_dark = _fogged(dark, lk, depth, light)
        c_bright = _fogged(bright, lk, depth, light)
        tier = np.arange(3.0)[:, None]
        tw = rpx * (1.2 - 0.3 * tier)
        vb = base_v - hpx * 0.28 * tier
        vt = vb - hpx * 0.5
        tri = np.stack([np.hstack([u0 - tw, vb]), np.hstack([u0 + tw, vb]),
                        np.hstack([u0 + 0 * tw, vt])], 1)
        hil = np.stack([np.hstack([u0 - tw * 0.55, vb - hpx * 0.12]),
                        np.hstack([u0 + tw * 0.1, vb - hpx * 0.1]),
                        np.hstack([u0 + 0 * tw, vt + hpx * 0.05])], 1)
        tri16 = np.round(tri * 16).astype(np.int32)
        hil16 = np.round(hil * 16).astype(np.int32)
        for k in range(3):   # bottom tier first; each tier's highlight before the next tier
            cv2.fillConvexPoly(canvas, tri16[k], c_dark, cv2.LINE_AA, 4)
            if rpx >= 1.5:   # highlights are invisible on far trees
                cv2.fillConvexPoly(canvas, hil16[k], c_bright, cv2.LINE_AA, 4)
        return
    if cols is None:  # bare deciduous tree (winter): branches
        trunk_top = np.array([u0, v0 + rpx * 0.7])
        c = _fogged(np.array([0.25, 0.20, 0.16]), lk, depth, light)
        th = max(1, int(round(fx * 0.08 / z)))
        for a in tr["branches"]:
            end = trunk_top + np.array([a * rpx * 0.9, -rpx * (1.2 - 0.3 * abs(a))])
            cv2.line(canvas, tuple(int(x) for x in trunk_top), tuple(int(x) for x in end), c, th,
                     cv2.LINE_AA)
            mid = (trunk_top + end) / 2
            end2 = mid + np.array([-a * rpx * 0.4, -rpx * 0.45])
            cv2.line(canvas, tuple(int(x) for x in mid), tuple(int(x) for x in end2), c,
                     max(1, th - 1), cv2.LINE_AA)
        return
    dark, bright = cols
    ang = np.linspace(0, 2 * np.pi, len(tr["profile"]), endpoint=False)
    pts = np.stack([u0 + rpx * tr["profile"] * np.cos(ang),
                    v0 - rpx * 0.9 * tr["profile"] * np.sin(ang)], 1)
    cv2.fillPoly(canvas, [np.round(pts * 16).astype(np.int32)], _fogged(dark, lk, depth, light),
                 cv2.LINE_AA, 4)
    if rpx < 1.5:    # far away: the crown silhouette is all that shows
        return
    c_bright = _fogged(bright, lk, depth, light)
    for sx, sy in tr["spots"][:4]:
        cpt = (int((u0 + sx * rpx * 0.6) * 16), int((v0 + (sy - 0.3) * rpx * 0.6) * 16))
        cv2.circle(canvas, cpt, int(rpx * 0.45 * 16), c_bright, -1, cv2.LINE_AA, 4)
    if lk.leaves == "spring" and tr["blossom"]:
        for sx, sy in tr["spots"]:
            cpt = (int((u0 + sx * rpx) * 16), int((v0 + sy * rpx * 0.8) * 16))
            cv2.circle(canvas, cpt, max(16, int(rpx * 0.18 * 16)),
                       _fogged(np.array([0.98, 0.75, 0.85]), lk, depth, light), -1,
                       cv2.LINE_AA, 4)


# ----------------------------------------------------------------------------- generation
_WORKER_SCENE: dict[tuple[int, float, float], SyntheticScene] = {}


def _worker_init() -> None:
    cv2.setNumThreads(1)


def _worker_render(args: tuple[int, float, float, str, np.ndarray, tuple[int, int], int, str,
                               list[str]]) -> int:
    seed, length, spacing, cond, poses, hw, start, out_dir, names = args
    key = (seed, length, spacing)
    if key not in _WORKER_SCENE:
        _WORKER_SCENE.clear()
        _WORKER_SCENE[key] = SyntheticScene(seed, length, spacing)
    scene = _WORKER_SCENE[key]
    ci = ALL_CONDITIONS.index(cond)
    for j, (pose, name) in enumerate(zip(poses, names)):
        img = scene.render(pose, cond, hw, noise_seed=(start + j) * 16 + ci)
        path = os.path.join(out_dir, name)
        ok = cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                         [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise DatasetError(f"cannot write image {path}")
    return len(names)


def _render_parallel(tasks: list[Any], n_workers: int, bar: Any) -> list[Any]:
    """Render ``tasks`` in worker processes; returns the tasks left for in-process rendering.

    Workers are *spawned*, not forked: forking a process whose OpenCV/BLAS thread pools are
    running can deadlock the children. If the pool cannot start (e.g. a script without an
    ``if __name__ == "__main__":`` guard under spawn), the remaining tasks are returned and
    rendered in-process, with a warning; rendering errors (DatasetError) propagate.
    """
    import multiprocessing as mp
    from concurrent.futures.process import BrokenProcessPool

    done_idx: set[int] = set()
    try:
        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as ex:
            for k, done in enumerate(ex.map(_worker_render, tasks)):
                done_idx.add(k)
                if bar is not None:
                    bar.update(done)
    except (BrokenProcessPool, RuntimeError, OSError) as e:
        if isinstance(e, OSError) and not isinstance(e, BrokenProcessPool):
            raise
        logger.warning("synthetic route: worker processes unavailable (%s); rendering in this "
                       "process", e)
        return [t for k, t in enumerate(tasks) if k not in done_idx]
    return []


def generate_synthetic_route(
    out_dir: PathLike,
    n_frames: int = 400,
    size: Size = 256,
    conditions: Sequence[str] = SYNTHETIC_CONDITIONS,
    seed: int = 0,
    jitter: float = 1.0,
    *,
    spacing: float = 2.0,
    tolerance: float = 2.0,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Route:
    """Render the synthetic multi-condition route and write it as a plain folder.

    Output layout (see :mod:`ganloc.data.folder`)::

        out_dir/route.json                 name, conditions, gt_mode "place", tolerance, generator
        out_dir/<condition>/000000.png ... n_frames RGB PNGs per condition
        out_dir/<condition>/poses.csv      name,x,y,z,qw,qx,qy,qz (exact rendering poses)

    Frame ``i`` of every condition is the same place (arclength ``i * spacing``, up to the
    traversal jitter). The folder is written to a temporary sibling and renamed at the end,
    so an interrupted or failed run leaves nothing at ``out_dir``.

    Args:
        out_dir: Output folder; must not exist unless ``overwrite``.
        n_frames: Frames per condition.
        size: Image size (int = square, or ``(height, width)``).
        conditions: Conditions to render (any of :data:`ALL_CONDITIONS`), in output order.
        seed: Scene seed; the same arguments give byte-identical images.
        jitter: Scale of the per-traversal pose jitter (0 = identical poses).
        spacing: Metres between consecutive frames.
        tolerance: Ground-truth tolerance in frames recorded in ``route.json``.
        workers: Processes (default: CPU count, at most 4, or 1 for jobs under ~120 frames
            of 256x256; 1 = in-process). Workers are
            spawned, so a script calling this at import time needs the usual
            ``if __name__ == "__main__":`` guard (otherwise it falls back to one process).
        overwrite: Replace an existing ``out_dir``.
        progress: Show a tqdm bar.

    Returns:
        The :class:`Route` loaded from ``out_dir``.

    Raises:
        GanlocValueError: Unknown condition, non-positive sizes or counts.
        FileExistsError: ``out_dir`` exists and ``overwrite`` is False.
    """
    if not isinstance(n_frames, (int, np.integer)) or isinstance(n_frames, bool):
        raise TypeError(f"n_frames: expected int, got {type(n_frames).__name__}")
    if n_frames < 1:
        raise GanlocValueError(f"n_frames: must be >= 1, got {n_frames}")
    hw = size_hw(size)
    assert hw is not None
    if hw[0] < 8 or hw[1] < 8:
        raise GanlocValueError(f"size: at least 8x8 pixels, got {size!r}")
    if isinstance(conditions, str):
        conditions = [conditions]
    conditions = list(conditions)
    if not conditions:
        raise GanlocValueError("conditions: at least one condition is needed")
    for c in conditions:
        if c not in _LOOKS:
            raise GanlocValueError(f"conditions: unknown {c!r}; choose from {list(ALL_CONDITIONS)}")
    if len(set(conditions)) != len(conditions):
        raise GanlocValueError(f"conditions: duplicated names in {conditions}")
    if not (np.isfinite(jitter) and jitter >= 0):
        raise GanlocValueError(f"jitter: must be >= 0, got {jitter}")
    length = n_frames * float(spacing)
    t0 = time.perf_counter()
    scene = SyntheticScene(seed, length, spacing)
    if workers is None:  # small jobs are not worth the worker start-up (~1 s each)
        small = n_frames * len(conditions) * hw[0] * hw[1] < 120 * 256 * 256
        n_workers = 1 if small else min(4, os.cpu_count() or 1)
    else:
        n_workers = workers
    if n_workers < 1:
        raise GanlocValueError(f"workers: must be >= 1, got {workers}")
    names = [f"{i:06d}.png" for i in range(n_frames)]
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        tasks = []
        chunk = max(8, int(math.ceil(n_frames / max(1, n_workers * 2))))
        for c in conditions:
            (tmp / c).mkdir()
            poses = scene.traversal(n_frames, c, jitter)
            write_poses_csv(tmp / c / "poses.csv", names, poses)
            for a in range(0, n_frames, chunk):
                tasks.append((scene.seed, length, float(spacing), c, poses[a:a + chunk], hw, a,
                              str(tmp / c), names[a:a + chunk]))
        bar: Any = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=n_frames * len(conditions), desc="synthetic route", unit="img")
        try:
            pending = tasks
            if n_workers > 1:
                pending = _render_parallel(tasks, n_workers, bar)
            if pending:
                _WORKER_SCENE[(scene.seed, length, float(spacing))] = scene
                for tk in pending:
                    done = _worker_render(tk)
                    if bar is not None:
                        bar.update(done)
        finally:
            if bar is not None:
                bar.close()
            _WORKER_SCENE.clear()
        info = {
            "name": "synthetic",
            "conditions": conditions,
            "gt_mode": "place",
            "tolerance": float(tolerance),
            "roles": {},
            "meta": {"generator": "ganloc.data.synthetic", "seed": int(seed),
                     "n_frames": int(n_frames), "size": list(hw), "jitter": float(jitter),
                     "spacing_m": float(spacing), "camera_height_m": CAMERA_HEIGHT,
                     "hfov_deg": HFOV_DEG,
                     "intrinsics": _intrinsics(hw).tolist(),
                     "zones": [[float(a), b] for a, b in zip(scene.zone_start, scene.zone_kind)]},
        }
        (tmp / "route.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
    logger.info("synthetic route: %d frames x %d conditions at %dx%d in %.1f s -> %s",
                n_frames, len(conditions), hw[1], hw[0], time.perf_counter() - t0, out_dir)
    return load_folder(out_dir)
