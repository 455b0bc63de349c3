"""Drawing the objects of a synthetic frame: building faces, lamps, fences and trees.

:func:`draw_objects` culls the scene's faces and trees to the view, sorts them far to near
(painter's order) and fills them with OpenCV's anti-aliased polygons, batching the details
of one facade; with a :class:`~ganloc.data.synthetic.depth_canvas.DepthCanvas` every
primitive is drawn on it too. The colours follow the :class:`~ganloc.data.synthetic.looks.Look`
(light, fog, snow, foliage, lit windows at night).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from ganloc.data.synthetic.depth_canvas import DepthCanvas, face_planes
from ganloc.data.synthetic.looks import Look
from ganloc.data.synthetic.world import (
    M_FENCE,
    M_LAMP,
    M_ROOF,
    M_WINDOW,
    VIEW_AHEAD,
    clip_near,
)

if TYPE_CHECKING:
    from ganloc.data.synthetic.scene import SyntheticScene

__all__ = ["draw_objects"]


_MAT_WINDOW_NIGHT = np.array([0.95, 0.80, 0.45], np.float32)


def _crown_colors(tr: dict[str, Any], lk: Look) -> tuple[np.ndarray, np.ndarray] | None:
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


def draw_objects(scene: SyntheticScene, canvas: np.ndarray, r_wc: np.ndarray, cam: np.ndarray,
                 k: np.ndarray, lk: Look, sun: np.ndarray,
                 glow: list[tuple[float, float, float]], dc: DepthCanvas | None = None) -> None:
    """Draw the faces and trees in view onto ``canvas`` (uint8 RGB), far to near.

    Args:
        scene: The scene.
        canvas: ``(H, W, 3)`` uint8 image, drawn on in place.
        r_wc: Camera-to-world rotation.
        cam: Camera centre (world).
        k: The camera matrix.
        lk: The look.
        sun: Unit sun direction (world).
        glow: Appended to: ``(u, v, radius)`` of each lit lamp head (the night glow).
        dc: The depth canvas, drawn on too (None: no depth).
    """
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
        face_id0 = 0
        if dc is not None:
            face_id0 = dc.add(*face_planes(nrm @ r_wc, (scene._f_centre[idx] - cam) @ r_wc,
                                           vc[:, :, 2], near))
        for j in range(idx.size):
            if clipped[j]:
                pc = clip_near(vc[j], near)
                if pc is None:
                    continue
                uvj = np.clip(pc[:, :2] / pc[:, 2:3] * fxy + cxy, -3e4, 3e4)
                pts = np.round(uvj * 16).astype(np.int32)
            else:
                pts = pts_all[j]
            items.append((odepth[j], layer[j], j, (0, pts, tuple(col8[j]), face_id0 + j)))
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
    batch_ids: list[int] = []
    batch_key: Any = None

    def flush() -> None:
        cv2.fillPoly(canvas, batch, batch_key[2], cv2.LINE_AA, 4)
        if dc is not None:  # the batch's polygons are disjoint; each has its own plane
            dc.fill_poly(batch, batch_ids)

    for depth, lay, _, spec in items:
        if spec[0] == 0:
            key = (depth, lay, spec[2])
            if lay == 1 and key == batch_key:
                batch.append(spec[1])      # non-overlapping details of one object, one colour
                batch_ids.append(spec[3])
                continue
            if batch:
                flush()
                batch, batch_ids, batch_key = [], [], None
            if lay == 1:
                batch, batch_ids, batch_key = [spec[1]], [spec[3]], key
            else:
                cv2.fillConvexPoly(canvas, spec[1], spec[2], cv2.LINE_AA, 4)
                if dc is not None:
                    dc.fill_convex(spec[1], spec[3])
            continue
        if batch:
            flush()
            batch, batch_ids, batch_key = [], [], None
        _draw_tree(canvas, spec[1], spec[2], _crown_colors(spec[1], lk), lk, fx, fy, cx, cy,
                   depth, light, dc)
    if batch:
        flush()


def _fogged(col: Any, lk: Look, depth: float, light: float) -> tuple[float, float, float]:
    fa = 1 - math.exp(-depth / lk.fog_dist)
    t, f = lk.tint, lk.fog_color
    a, b = light * (1 - fa) * 255, fa * 255
    return (min(255.0, max(0.0, col[0] * t[0] * a + f[0] * b)),
            min(255.0, max(0.0, col[1] * t[1] * a + f[1] * b)),
            min(255.0, max(0.0, col[2] * t[2] * a + f[2] * b)))


def _draw_tree(canvas: np.ndarray, tr: dict[str, Any], cc: np.ndarray, cols: Any, lk: Look,
               fx: float, fy: float, cx: float, cy: float, depth: float,
               light: float, dc: DepthCanvas | None = None) -> None:
    z = cc[2]
    u0, v0 = fx * cc[0] / z + cx, fy * cc[1] / z + cy
    rpx = fx * tr["r"] / z
    if rpx < 0.3:
        return
    tid = 0
    if dc is not None:  # a camera-facing billboard: every primitive at the crown's camera z
        tid = dc.add(np.array([[0.0, 0.0, 1.0 / z]]), np.array([z]), np.array([z]))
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
            if dc is not None:
                dc.fill_convex(tri16[k], tid)
            if rpx >= 1.5:   # highlights are invisible on far trees
                cv2.fillConvexPoly(canvas, hil16[k], c_bright, cv2.LINE_AA, 4)
                if dc is not None:
                    dc.fill_convex(hil16[k], tid)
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
            if dc is not None:
                dc.line((int(trunk_top[0]), int(trunk_top[1])), (int(end[0]), int(end[1])),
                        tid, th)
                dc.line((int(mid[0]), int(mid[1])), (int(end2[0]), int(end2[1])), tid,
                        max(1, th - 1))
        return
    dark, bright = cols
    ang = np.linspace(0, 2 * np.pi, len(tr["profile"]), endpoint=False)
    pts = np.stack([u0 + rpx * tr["profile"] * np.cos(ang),
                    v0 - rpx * 0.9 * tr["profile"] * np.sin(ang)], 1)
    crown = [np.round(pts * 16).astype(np.int32)]
    cv2.fillPoly(canvas, crown, _fogged(dark, lk, depth, light), cv2.LINE_AA, 4)
    if dc is not None:
        dc.fill_poly(crown, [tid])
    if rpx < 1.5:    # far away: the crown silhouette is all that shows
        return
    c_bright = _fogged(bright, lk, depth, light)
    for sx, sy in tr["spots"][:4]:
        cpt = (int((u0 + sx * rpx * 0.6) * 16), int((v0 + (sy - 0.3) * rpx * 0.6) * 16))
        cv2.circle(canvas, cpt, int(rpx * 0.45 * 16), c_bright, -1, cv2.LINE_AA, 4)
        if dc is not None:
            dc.circle(cpt, int(rpx * 0.45 * 16), tid)
    if lk.leaves == "spring" and tr["blossom"]:
        for sx, sy in tr["spots"]:
            cpt = (int((u0 + sx * rpx) * 16), int((v0 + sy * rpx * 0.8) * 16))
            cv2.circle(canvas, cpt, max(16, int(rpx * 0.18 * 16)),
                       _fogged(np.array([0.98, 0.75, 0.85]), lk, depth, light), -1,
                       cv2.LINE_AA, 4)
            if dc is not None:
                dc.circle(cpt, max(16, int(rpx * 0.18 * 16)), tid)
