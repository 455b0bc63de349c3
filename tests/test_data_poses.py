"""Pose helpers against SciPy's Rotation / Slerp (an independent implementation)."""

from __future__ import annotations

import numpy as np
import pytest
from ganloc import geometry as P
from ganloc.exceptions import GanlocValueError, ParameterError
from hypothesis import example, given, settings
from hypothesis import strategies as st

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
Slerp = pytest.importorskip("scipy.spatial.transform").Slerp


def _wxyz(r: Rotation) -> np.ndarray:  # scipy uses x, y, z, w
    q = r.as_quat()
    return np.concatenate([q[..., 3:], q[..., :3]], -1)


def test_quat_matrix_roundtrip_matches_scipy(rng: np.random.Generator) -> None:
    r = Rotation.random(200, random_state=1)
    q = P.canonical_quat(_wxyz(r))
    np.testing.assert_allclose(P.quat_to_matrix(q), r.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(P.matrix_to_quat(r.as_matrix()), q, atol=1e-12)
    assert np.all(P.matrix_to_quat(r.as_matrix())[:, 0] >= 0)


def test_slerp_matches_scipy() -> None:
    r = Rotation.random(2, random_state=3)
    t = np.linspace(0, 1, 11)
    ref = Slerp([0, 1], r)(t)
    q = P.quat_slerp(_wxyz(r[0])[None].repeat(11, 0), _wxyz(r[1])[None].repeat(11, 0), t)
    np.testing.assert_allclose(P.quat_to_matrix(q), ref.as_matrix(), atol=1e-9)


def test_slerp_takes_shortest_arc() -> None:
    q0 = np.array([1.0, 0, 0, 0])
    q1 = -P.canonical_quat(np.array([np.cos(0.2), np.sin(0.2), 0, 0]))  # same rotation, flipped
    mid = P.quat_slerp(q0, q1, 0.5)
    assert P.rotation_error_deg(mid, np.array([np.cos(0.1), np.sin(0.1), 0, 0])) < 1e-6


def test_se3_from_xyzrpy_is_rz_ry_rx() -> None:
    v = np.array([1.0, -2.0, 3.0, 0.3, -0.2, 1.1])
    t = P.se3_from_xyzrpy(v)
    ref = Rotation.from_euler("ZYX", [1.1, -0.2, 0.3]).as_matrix()  # intrinsic z-y'-x''
    np.testing.assert_allclose(t[:3, :3], ref, atol=1e-12)
    np.testing.assert_allclose(t[:3, 3], v[:3])


def test_invert_se3(rng: np.random.Generator) -> None:
    t = P.se3_from_xyzrpy(rng.normal(size=(20, 6)))
    np.testing.assert_allclose(P.invert_se3(t) @ t, np.broadcast_to(np.eye(4), t.shape), atol=1e-12)


def test_pose_matrix_roundtrip(rng: np.random.Generator) -> None:
    t = P.se3_from_xyzrpy(rng.normal(size=(10, 6)))
    np.testing.assert_allclose(P.matrix_from_pose(P.pose_from_matrix(t)), t, atol=1e-12)


def test_interpolate_poses_linear_and_slerp() -> None:
    times = np.array([1_000_000_000_000_000, 1_000_000_000_100_000], dtype=np.int64)
    a = P.se3_from_xyzrpy(np.array([0.0, 0, 0, 0, 0, 0]))
    b = P.se3_from_xyzrpy(np.array([10.0, 2, 0, 0, 0, 0.8]))
    q = np.array([1_000_000_000_025_000], dtype=np.int64)  # 1/4: integer floor division gives 0
    out = P.interpolate_poses(q, times, np.stack([a, b]))
    np.testing.assert_allclose(out[0, :3, 3], [2.5, 0.5, 0.0], atol=1e-9)
    np.testing.assert_allclose(out[0, :3, :3], Rotation.from_euler("z", 0.2).as_matrix(),
                               atol=1e-9)


def test_interpolate_rejects_out_of_range() -> None:
    tr = np.stack([np.eye(4), np.eye(4)])
    with pytest.raises(ParameterError, match="outside the pose range"):
        P.interpolate_poses(np.array([5]), np.array([0, 4]), tr)
    with pytest.raises(ParameterError, match="strictly increasing"):
        P.interpolate_poses(np.array([1]), np.array([4, 4]), tr)


def test_zero_quaternion_rejected() -> None:
    with pytest.raises(ParameterError, match="zero-norm"):
        P.normalize_quat(np.zeros(4))
    with pytest.raises(GanlocValueError):
        P.quat_to_matrix(np.array([np.nan, 0, 0, 1]))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=4, max_size=4), st.floats(0, 1))
# nearly parallel (|dot| > 0.9995): constant angular speed there too (an nlerp fallback was
# 5e-5 degrees off at 3.6 degrees; CI found it)
@example(qv=[1.0, 0.0, 0.0, 0.03125], t=0.25)
@example(qv=[1.0, 1e-9, 0.0, 0.0], t=0.5)
def test_slerp_stays_unit_and_between(qv: list[float], t: float) -> None:
    q = np.array(qv)
    if np.linalg.norm(q) < 1e-3:
        return
    q0 = np.array([1.0, 0, 0, 0])
    out = P.quat_slerp(q0, q, t)
    assert abs(np.linalg.norm(out) - 1) < 1e-9
    total = P.rotation_error_deg(q0, q)
    assert P.rotation_error_deg(q0, out) <= total + 1e-6
    assert P.rotation_error_deg(q0, out) == pytest.approx(t * total, abs=1e-5)
