"""Rigid-body pose maths: quaternions (w, x, y, z), SE(3) matrices, slerp and interpolation.

A leaf module (NumPy only), shared by :mod:`ganloc.data` (loading and aligning poses) and
:mod:`ganloc.evaluation` (pose errors). Conventions used everywhere in ganloc:

* A *pose* is camera-to-world, stored as a ``(7,)`` or ``(N, 7)`` float64 row
  ``[x, y, z, qw, qx, qy, qz]``: the camera centre in world coordinates (metres) and the unit
  quaternion of the rotation ``R_wc`` that maps camera-frame vectors into the world frame.
* Quaternions are scalar-first ``(w, x, y, z)``; :func:`canonical_quat` puts them on the
  ``w >= 0`` hemisphere.
* Camera axes follow OpenCV: x right, y down, z forward.
"""

from __future__ import annotations

import numpy as np

from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_ndim

__all__ = [
    "canonical_quat",
    "interpolate_poses",
    "invert_se3",
    "matrix_from_pose",
    "matrix_to_quat",
    "normalize_quat",
    "pose_from_matrix",
    "quat_multiply",
    "quat_slerp",
    "quat_to_matrix",
    "rotation_error_deg",
    "se3_from_xyzrpy",
    "stable_norm",
]

# Below this, squares may have lost bits to underflow (1e-154 ** 2 is subnormal).
_NORM_TINY = 1e-140


def _as_float(a: object, name: str, last: int | tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    tail = (last,) if isinstance(last, int) else last
    if arr.shape[arr.ndim - len(tail):] != tail:
        raise ShapeError(f"{name}: expected trailing shape {tail}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name}: contains NaN or Inf")
    return arr


def stable_norm(a: object, axis: int | None = None, keepdims: bool = False) -> np.ndarray:
    """The 2-norm of ``np.linalg.norm(a, axis=axis, keepdims=keepdims)``, without overflow.

    ``np.linalg.norm`` squares the values, so ``(1e200, 1e200)`` gives ``inf`` (and
    ``(1e-200, 0)`` gives 0). Where that happens - a result that is not finite or below
    1e-140 - the norm is recomputed as ``m * ||a / m||`` with ``m = max |a|``; everywhere
    else the result is ``np.linalg.norm``'s, bit for bit. Infinite inputs give ``inf``.

    Args:
        a: Values (converted to float64).
        axis: The axis to take the norm over (None: all values).
        keepdims: Keep the reduced axis with size 1.

    Returns:
        The norms as a float64 array (0-d for ``axis=None`` without ``keepdims``).
    """
    x = np.asarray(a, dtype=np.float64)
    with np.errstate(over="ignore", under="ignore"):
        n = np.asarray(np.linalg.norm(x, axis=axis, keepdims=True), dtype=np.float64)
    redo = ~np.isfinite(n) | (n < _NORM_TINY)
    if np.any(redo) and x.size:
        m = np.max(np.abs(x), axis=axis, keepdims=True)
        with np.errstate(over="ignore", under="ignore", invalid="ignore", divide="ignore"):
            scaled = m * np.linalg.norm(x / np.where(m > 0, m, 1.0), axis=axis, keepdims=True)
        scaled = np.where(np.isinf(m), np.inf, scaled)
        n = np.where(redo, scaled, n)
    if keepdims:
        return n
    return n.reshape(()) if axis is None else np.squeeze(n, axis=axis)


def normalize_quat(q: np.ndarray) -> np.ndarray:
    """Scale quaternions to unit norm.

    Args:
        q: ``(..., 4)`` quaternions (w, x, y, z).

    Returns:
        ``(..., 4)`` float64 unit quaternions.

    Raises:
        ParameterError: If a quaternion has (near) zero norm.
    """
    q = _as_float(q, "q", 4)
    n = stable_norm(q, axis=-1, keepdims=True)  # (1e200, 1e200, 0, 0) is a rotation too
    if np.any(n < 1e-12):
        raise ParameterError("q: zero-norm quaternion")
    out: np.ndarray = q / n
    return out


def canonical_quat(q: np.ndarray) -> np.ndarray:
    """Normalise quaternions and flip them onto the ``w >= 0`` hemisphere.

    Args:
        q: ``(..., 4)`` quaternions (w, x, y, z).

    Returns:
        ``(..., 4)`` unit quaternions with non-negative w (q and -q are the same rotation).
    """
    q = normalize_quat(q)
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (w, x, y, z) quaternions (broadcasting).

    Args:
        a: ``(..., 4)`` quaternions.
        b: ``(..., 4)`` quaternions.

    Returns:
        ``(..., 4)`` products; the rotation of ``a * b`` applies ``b`` first, then ``a``.
    """
    a = _as_float(a, "a", 4)
    b = _as_float(b, "b", 4)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of (w, x, y, z) quaternions (normalised first).

    Args:
        q: ``(..., 4)`` quaternions.

    Returns:
        ``(..., 3, 3)`` rotation matrices.
    """
    q = normalize_quat(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0] = 1 - 2 * (y * y + z * z)
    r[..., 0, 1] = 2 * (x * y - z * w)
    r[..., 0, 2] = 2 * (x * z + y * w)
    r[..., 1, 0] = 2 * (x * y + z * w)
    r[..., 1, 1] = 1 - 2 * (x * x + z * z)
    r[..., 1, 2] = 2 * (y * z - x * w)
    r[..., 2, 0] = 2 * (x * z - y * w)
    r[..., 2, 1] = 2 * (y * z + x * w)
    r[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z), ``w >= 0``, of rotation matrices.

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).

    Args:
        r: ``(..., 3, 3)`` rotation matrices.

    Returns:
        ``(..., 4)`` unit quaternions on the ``w >= 0`` hemisphere.
    """
    r = _as_float(r, "r", (3, 3))
    flat = r.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    tr = flat[:, 0, 0] + flat[:, 1, 1] + flat[:, 2, 2]
    diag = np.stack([tr, flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=1)
    case = np.argmax(diag, axis=1)
    for k in range(4):
        m = flat[case == k]
        if m.shape[0] == 0:
            continue
        if k == 0:
            s = np.sqrt(1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]) * 2
            q = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s,
                          (m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 1, 0] - m[:, 0, 1]) / s], 1)
        elif k == 1:
            s = np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2]) * 2
            q = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s,
                          (m[:, 0, 1] + m[:, 1, 0]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s], 1)
        elif k == 2:
            s = np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2]) * 2
            q = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                          0.25 * s, (m[:, 1, 2] + m[:, 2, 1]) / s], 1)
        else:
            s = np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]) * 2
            q = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                          (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], 1)
        out[case == k] = q
    return canonical_quat(out).reshape(r.shape[:-2] + (4,))


def quat_slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation between unit quaternions (shortest arc).

    ``t = 0`` gives ``q0``, ``t = 1`` gives ``q1`` (up to sign), at constant angular speed
    for every angle: the arc angle comes from ``2 atan2(|q0 - q1|, |q0 + q1|)``, which stays
    accurate for nearly parallel quaternions (``arccos`` of the dot product loses half the
    digits there); only below 1e-12 rad, where both agree to rounding, is normalised linear
    interpolation used.

    Args:
        q0: ``(..., 4)`` start quaternions.
        q1: ``(..., 4)`` end quaternions.
        t: fractions, broadcastable to ``(...)``.

    Returns:
        ``(..., 4)`` unit quaternions on the ``w >= 0`` hemisphere.
    """
    q0 = normalize_quat(q0)
    q1 = normalize_quat(q1)
    t = np.asarray(t, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    theta = 2.0 * np.arctan2(np.linalg.norm(q0 - q1, axis=-1, keepdims=True),
                             np.linalg.norm(q0 + q1, axis=-1, keepdims=True))
    sin_t = np.sin(theta)
    near = theta < 1e-12
    safe = np.where(near, 1.0, sin_t)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return normalize_quat(canonical_quat(w0 * q0 + w1 * q1))


def se3_from_xyzrpy(xyzrpy: np.ndarray) -> np.ndarray:
    """4x4 transforms from ``[x, y, z, roll, pitch, yaw]`` rows (RobotCar SDK convention).

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, translation ``(x, y, z)``; angles in radians.

    Args:
        xyzrpy: ``(..., 6)`` array.

    Returns:
        ``(..., 4, 4)`` float64 transforms.
    """
    v = _as_float(xyzrpy, "xyzrpy", 6)
    roll, pitch, yaw = v[..., 3], v[..., 4], v[..., 5]
    cr, sr, cp, sp, cy, sy = (np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch),
                              np.cos(yaw), np.sin(yaw))
    t = np.zeros(v.shape[:-1] + (4, 4))
    t[..., 0, 0] = cy * cp
    t[..., 0, 1] = cy * sp * sr - sy * cr
    t[..., 0, 2] = cy * sp * cr + sy * sr
    t[..., 1, 0] = sy * cp
    t[..., 1, 1] = sy * sp * sr + cy * cr
    t[..., 1, 2] = sy * sp * cr - cy * sr
    t[..., 2, 0] = -sp
    t[..., 2, 1] = cp * sr
    t[..., 2, 2] = cp * cr
    t[..., :3, 3] = v[..., :3]
    t[..., 3, 3] = 1.0
    return t


def invert_se3(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms ``[R t; 0 1]`` (exact: ``[R^T, -R^T t]``).

    Args:
        t: ``(..., 4, 4)`` rigid transforms.

    Returns:
        ``(..., 4, 4)`` inverses.
    """
    t = _as_float(t, "t", (4, 4))
    r = t[..., :3, :3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros_like(t)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rt, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def pose_from_matrix(t: np.ndarray) -> np.ndarray:
    """``[x, y, z, qw, qx, qy, qz]`` rows from 4x4 camera-to-world transforms.

    Args:
        t: ``(..., 4, 4)`` transforms.

    Returns:
        ``(..., 7)`` float64 poses with unit quaternions (``w >= 0``).
    """
    t = _as_float(t, "t", (4, 4))
    return np.concatenate([t[..., :3, 3], matrix_to_quat(t[..., :3, :3])], axis=-1)


def matrix_from_pose(pose: np.ndarray) -> np.ndarray:
    """4x4 camera-to-world transforms from ``[x, y, z, qw, qx, qy, qz]`` rows.

    Args:
        pose: ``(..., 7)`` poses.

    Returns:
        ``(..., 4, 4)`` float64 transforms.
    """
    p = _as_float(pose, "pose", 7)
    out = np.zeros(p.shape[:-1] + (4, 4))
    out[..., :3, :3] = quat_to_matrix(p[..., 3:])
    out[..., :3, 3] = p[..., :3]
    out[..., 3, 3] = 1.0
    return out


def rotation_error_deg(q_true: np.ndarray, q_est: np.ndarray) -> np.ndarray:
    """Angle between rotations in degrees: ``2 * acos(|<q, q_hat>|)`` with both normalised.

    Args:
        q_true: ``(..., 4)`` quaternions.
        q_est: ``(..., 4)`` quaternions.

    Returns:
        ``(...)`` angles in [0, 180] degrees.
    """
    a = normalize_quat(q_true)
    b = normalize_quat(q_est)
    d = np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0)
    out: np.ndarray = np.degrees(2.0 * np.arccos(d))
    return out


def interpolate_poses(query_times: np.ndarray, pose_times: np.ndarray,
                      transforms: np.ndarray) -> np.ndarray:
    """Interpolate rigid transforms at query times: linear translation, slerp rotation.

    The fraction is ``(t - t_lo) / (t_hi - t_lo)`` computed in float64 (true division; the
    RobotCar SDK's floor-division bug is not reproduced). Times may be int64 microseconds;
    differences are taken in integers before conversion so 16-digit timestamps lose no precision.

    Args:
        query_times: ``(Q,)`` times.
        pose_times: ``(P,)`` strictly increasing times of the known poses, ``P >= 2``
            (``P == 1`` is allowed when every query equals that time).
        transforms: ``(P, 4, 4)`` transforms at ``pose_times``.

    Returns:
        ``(Q, 4, 4)`` interpolated transforms.

    Raises:
        ParameterError: If a query time lies outside ``[pose_times[0], pose_times[-1]]`` (the
            offending times are named) or pose times are not strictly increasing.
    """
    qt = np.asarray(query_times)
    pt = np.asarray(pose_times)
    check_ndim(qt, "query_times", 1)
    check_ndim(pt, "pose_times", 1)
    tr = _as_float(transforms, "transforms", (4, 4))
    if tr.shape[0] != pt.shape[0]:
        raise ShapeError(f"transforms: {tr.shape[0]} transforms for {pt.shape[0]} pose times")
    if pt.shape[0] == 0:
        raise ParameterError("pose_times: no poses to interpolate from")
    if pt.shape[0] > 1 and np.any(np.diff(pt) <= 0):
        raise ParameterError("pose_times: must be strictly increasing")
    bad = (qt < pt[0]) | (qt > pt[-1])
    if np.any(bad):
        ex = qt[bad][:3].tolist()
        raise ParameterError(
            f"query_times: {int(bad.sum())} time(s) outside the pose range [{pt[0]}, {pt[-1]}], "
            f"e.g. {ex}")
    if qt.shape[0] == 0:
        return np.zeros((0, 4, 4))
    if pt.shape[0] == 1:
        return np.repeat(tr[:1], qt.shape[0], axis=0)
    hi = np.searchsorted(pt, qt, side="left")
    hi = np.clip(hi, 1, pt.shape[0] - 1)
    lo = hi - 1
    num = (qt - pt[lo]).astype(np.float64)
    den = (pt[hi] - pt[lo]).astype(np.float64)
    frac = num / den
    q_lo = matrix_to_quat(tr[lo, :3, :3])
    q_hi = matrix_to_quat(tr[hi, :3, :3])
    q = quat_slerp(q_lo, q_hi, frac)
    out = np.zeros((qt.shape[0], 4, 4))
    out[:, :3, :3] = quat_to_matrix(q)
    out[:, :3, 3] = tr[lo, :3, 3] + frac[:, None] * (tr[hi, :3, 3] - tr[lo, :3, 3])
    out[:, 3, 3] = 1.0
    return out
