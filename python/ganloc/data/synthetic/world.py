"""The synthetic world's fixed dimensions, material ids and pinhole camera model.

World frame: x east, y north, z up (metres). Camera axes follow OpenCV (x right, y down,
z forward), :data:`CAMERA_HEIGHT` above the road in the right lane, :data:`HFOV_DEG`
horizontal field of view.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "CAMERA_HEIGHT",
    "HFOV_DEG",
    "LANE_OFFSET",
    "MAX_GROUND_DIST",
    "M_DOOR",
    "M_FENCE",
    "M_HEDGE",
    "M_LAMP",
    "M_POLE",
    "M_ROOF",
    "M_TRUNK",
    "M_WALL",
    "M_WINDOW",
    "PITCH_DEG",
    "ROAD_HALF_WIDTH",
    "VIEW_AHEAD",
    "camera_rotation",
    "clip_near",
    "intrinsics",
    "rays",
]

CAMERA_HEIGHT = 1.6
ROAD_HALF_WIDTH = 3.5
LANE_OFFSET = -1.75          # right lane (l < 0 is to the right of the driving direction)
HFOV_DEG = 80.0
PITCH_DEG = 3.0              # camera looks slightly down
MAX_GROUND_DIST = 250.0
VIEW_AHEAD = 140.0

# material ids of object faces
M_WALL, M_ROOF, M_WINDOW, M_DOOR, M_TRUNK, M_POLE, M_LAMP, M_FENCE, M_HEDGE = range(9)


def camera_rotation(heading: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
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


def intrinsics(hw: tuple[int, int]) -> np.ndarray:
    """3x3 pinhole camera matrix of an image of ``hw`` (:data:`HFOV_DEG`, square pixels)."""
    h, w = hw
    f = (w / 2.0) / math.tan(math.radians(HFOV_DEG / 2))
    return np.array([[f, 0, (w - 1) / 2.0], [0, f, (h - 1) / 2.0], [0, 0, 1.0]])


_RAY_CACHE: dict[tuple[int, int], np.ndarray] = {}


def rays(hw: tuple[int, int]) -> np.ndarray:
    """``(H W, 3)`` float32 camera-frame ray of every pixel (z = 1), cached per size."""
    if hw not in _RAY_CACHE:
        k = intrinsics(hw)
        v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
        _RAY_CACHE[hw] = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1],
                                   np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
    return _RAY_CACHE[hw]


def clip_near(pc: np.ndarray, near: float) -> np.ndarray | None:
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
