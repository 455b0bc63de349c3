"""Rendering one frame of a :class:`~.scene.SyntheticScene` under a :class:`~.looks.Look`.

Vectorised NumPy for the ground and sky (ray-plane intersection, a road-aligned texture
lookup, per-pixel fog and lighting), sun shadows rasterised on the ground, and OpenCV
anti-aliased polygon fills in painter's order for the objects; post effects (glow, rain,
snow, contrast, sensor noise) last.

Depth (optional) is the camera z of the surface each pixel shows, exact at pixel centres:
every primitive drawn on the colour canvas is drawn, in the same order and with the same
vertices, on an int32 *primitive-id* canvas (``LINE_8``, no anti-aliasing), and every id
has the plane its primitive lies on, stored as ``(n_x, n_y, n_z) / d`` for the camera-frame
plane ``n . X = d``. At normalised pixel ``(x, y, 1)`` that plane's inverse depth is
``(n_x x + n_y y + n_z) / d``. The ground is one plane (1.6 m below the camera; its depth is
the ray parameter ``t``), object faces their own planes, tree crowns and bare branches
(camera-facing billboards) the constant plane ``(0, 0, 1 / z)``. Sky, distant hills and
ground beyond :data:`~.world.MAX_GROUND_DIST` have no depth (0). Post effects (fog, rain,
snow, glow) change appearance only. On the anti-aliased outlines of objects a pixel takes
the depth of what makes up most of its colour (objects' coverage >= 50 %: an object's
plane, else the ground / sky), and an outline pixel's depth stays within 10 % of its
face's depth range (see :class:`~.depth_canvas.DepthCanvas`). Depth never changes the image.

The objects are drawn by :mod:`.objects`, the depth canvas is :mod:`.depth_canvas`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ganloc.data.synthetic.depth_canvas import DepthCanvas
from ganloc.data.synthetic.looks import Look
from ganloc.data.synthetic.objects import draw_objects
from ganloc.data.synthetic.world import (
    MAX_GROUND_DIST,
    ROAD_HALF_WIDTH,
    clip_near,
    intrinsics,
    rays,
)
from ganloc.geometry import quat_to_matrix

if TYPE_CHECKING:
    from ganloc.data.synthetic.scene import SyntheticScene

__all__ = ["render_frame"]


def render_frame(scene: SyntheticScene, pose: np.ndarray, lk: Look, hw: tuple[int, int],
                 rng: np.random.Generator, depth: bool = False
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """Render ``scene`` at camera-to-world ``pose`` under ``lk`` as ``hw`` uint8 RGB.

    Returns:
        ``(image, depth)``: ``(H, W, 3)`` uint8 RGB and, with ``depth``, the ``(H, W)``
        float32 z-depth in metres (0 = no depth; see the module docstring), else None. The
        image is the same with or without depth.
    """
    h, w = hw
    k = intrinsics(hw)
    r_wc = quat_to_matrix(pose[3:])
    cam = pose[:3]
    rc_ = rays(hw)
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
    dc: DepthCanvas | None = None
    if depth:
        # the ground z = 0 in the camera frame: n = R_wc^T e_z (row 2 of R_wc), d = -height
        gplane = r_wc[2] / -cam[2] if cam[2] > 1e-9 else np.zeros(3)
        dc = DepthCanvas(ground, hw, gplane)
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
        gcol = gcol + gcol / max(light, 1e-3) * (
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
    draw_objects(scene, canvas, r_wc, cam, k, lk, sun, glow, dc)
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
    return final, (dc.depth(k) if dc is not None else None)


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
            c2 = clip_near(pc[j], near)
            if c2 is None:
                continue
            pts = np.round(np.clip(c2[:, :2] / c2[:, 2:3] * fxy + cxy, -3e4, 3e4) * 16).astype(
                np.int32)
        else:
            pts = pts_all[j]
        cv2.fillConvexPoly(mask, pts, 255, cv2.LINE_8, 4)
