"""Dense pose refinement (ganloc.localization.refine) on a ray-cast scene with exact depth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from ganloc.exceptions import ParameterError
from ganloc.geometry import matrix_to_quat, quat_to_matrix, rotation_error_deg
from ganloc.localization.refine import DenseRefiner, normalise_image

K = np.array([[76.0, 0, 63.5], [0, 76.0, 63.5], [0, 0, 1]])
SIZE = 128
_RNG = np.random.default_rng(3)
#: per plane: frequencies (cycles / m) and phases of the texture's sinusoids
_WAVES = [(_RNG.uniform(-1.2, 1.2, (6, 2)), _RNG.uniform(0, 2 * np.pi, 6)) for _ in range(3)]


def _pose(c, yaw: float, pitch: float = 0.02) -> np.ndarray:
    """Camera looking along world +x turned by yaw (OpenCV axes: x right, y down, z fwd)."""
    fwd = np.array([np.cos(yaw), np.sin(yaw), -pitch])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    return np.concatenate([np.asarray(c, float),
                           matrix_to_quat(np.stack([right, np.cross(fwd, right), fwd], 1))])


def _render(pose: np.ndarray, gain: float = 1.0, offset: float = 0.0,
            ss: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast a ground plane, a side wall and a far wall: (gray uint8, z-depth)."""
    r_wc = quat_to_matrix(pose[3:])
    c = pose[:3]
    g = (np.arange(SIZE * ss) + 0.5) / ss - 0.5
    u, v = np.meshgrid(g, g)
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    rays = rays_c @ r_wc.T
    planes = [(2, 0.0, (0, 1)), (1, 6.0, (0, 2)), (0, 40.0, (1, 2))]  # axis, value, coords
    best_t = np.full(u.shape, np.inf)
    tex = np.zeros(u.shape)
    for (axis, value, (a, b)), (freq, phase) in zip(planes, _WAVES):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (value - c[axis]) / rays[..., axis]
        t = np.where(t > 0, t, np.inf)
        hit = t < best_t
        p = c + rays * np.where(np.isfinite(t), t, 0)[..., None]
        val = 128 + sum(18 * np.sin(2 * np.pi * (f[0] * p[..., a] + f[1] * p[..., b]) + ph)
                        for f, ph in zip(freq, phase))
        tex = np.where(hit, val, tex)
        best_t = np.where(hit, t, best_t)
    depth = np.where(np.isfinite(best_t), best_t, 0.0)  # z-depth: ray z in camera = 1
    img = tex.reshape(SIZE, ss, SIZE, ss).mean((1, 3)) * gain + offset
    dep = depth.reshape(SIZE, ss, SIZE, ss)[:, 0, :, 0]
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), dep.astype(np.float32)


MAP_POSE = _pose([0.0, 2.0, 1.6], 0.05)
TRUE_POSE = _pose([0.28, 1.83, 1.65], 0.062, 0.03)   # 0.34 m and ~0.9 degrees away


def _errors(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    return float(np.linalg.norm(a[:3] - b[:3])), float(rotation_error_deg(a[3:], b[3:]))


@pytest.fixture(scope="module")
def scene():
    ref_gray, ref_depth = _render(MAP_POSE)
    # the query under another "condition": contrast halved, brightened (as fog does)
    query, _ = _render(TRUE_POSE, gain=0.5, offset=90.0)
    return ref_gray, ref_depth, query


def test_refinement_recovers_the_pose_under_an_affine_appearance_change(scene):
    ref_gray, ref_depth, query = scene
    t0, r0 = _errors(MAP_POSE, TRUE_POSE)
    assert t0 > 0.25 and r0 > 0.5   # the start: the map image's own pose
    res = DenseRefiner().refine(query, [(ref_gray, ref_depth, MAP_POSE)], K, MAP_POSE)
    assert res is not None and res.accepted
    t, r = _errors(res.pose, TRUE_POSE)
    assert t < 0.02 and r < 0.1, (t, r)
    assert res.cost < res.initial_cost


def test_a_start_outside_the_basin_is_not_accepted_as_a_far_jump(scene):
    ref_gray, ref_depth, query = scene
    ref = DenseRefiner(max_step=0.05)   # the true pose is 0.3 m away: beyond max_step
    res = ref.refine(query, [(ref_gray, ref_depth, MAP_POSE)], K, MAP_POSE)
    assert res is not None and not res.accepted
    np.testing.assert_array_equal(res.pose, MAP_POSE)


def test_extra_starts_rescue_a_start_in_the_wrong_place(scene):
    ref_gray, ref_depth, query = scene
    far = MAP_POSE.copy()
    far[:3] += [1.5, -0.4, 0.0]   # ~1.6 m off: outside the basin from there
    res = DenseRefiner().refine(query, [(ref_gray, ref_depth, MAP_POSE)], K, far,
                                starts=[MAP_POSE])
    assert res is not None and res.accepted
    assert _errors(res.pose, TRUE_POSE)[0] < 0.02


def test_no_depth_no_refinement(scene):
    ref_gray, ref_depth, query = scene
    res = DenseRefiner().refine(query, [(ref_gray, np.zeros_like(ref_depth), MAP_POSE)], K,
                                MAP_POSE)
    assert res is None


def test_points_are_textured_pixels_with_depth_lifted_exactly(scene):
    ref_gray, ref_depth, _ = scene
    xyz, uv = DenseRefiner(max_points=500).points(ref_gray, ref_depth, K, MAP_POSE)
    assert 0 < xyz.shape[0] <= 500
    assert np.all((uv >= 2) & (uv <= SIZE - 3))
    assert np.all(ref_depth[uv[:, 1].astype(int), uv[:, 0].astype(int)] > 0)
    # projecting the points back into the map image gives their pixels
    xc = (xyz - MAP_POSE[:3]) @ quat_to_matrix(MAP_POSE[3:])
    back = xc[:, :2] / xc[:, 2:] * np.diag(K)[:2] + K[:2, 2]
    np.testing.assert_allclose(back, uv, atol=1e-6)


def test_normalisation_is_invariant_to_affine_intensity_changes():
    img = np.random.default_rng(0).uniform(0, 255, (40, 40)).astype(np.float32)
    a = normalise_image(img, 2.0, 1e-6)
    b = normalise_image(0.5 * img + 60, 2.0, 0.25e-6)   # the floor scales with gain^2
    np.testing.assert_allclose(a, b, atol=1e-3)


@pytest.mark.parametrize("kw", [{"sigma": 0}, {"huber": -1.0}, {"max_points": 0},
                                {"iterations": 1.5}, {"max_step": float("nan")},
                                {"floor": True}])
def test_bad_settings_name_the_setting(kw):
    with pytest.raises(ParameterError, match=f"refine.{next(iter(kw))}"):
        DenseRefiner(**kw)


def test_from_settings_refuses_unknown_keys():
    assert DenseRefiner.from_settings({"huber": 0.3}).huber == 0.3
    with pytest.raises(ParameterError, match="unknown settings"):
        DenseRefiner.from_settings({"hubber": 0.3})


def test_localizer_refines_against_a_map_with_depth(tmp_path, tiny_features):
    """Map.build stores gray + depth; the localizer's refined pose beats the unrefined one."""
    import cv2
    from ganloc.data import load_folder, write_depth_png
    from ganloc.data.folder import write_poses_csv
    from ganloc.localization import Localizer, Map
    from ganloc.localization.io import read_localizations, write_localizations

    map_poses = np.stack([_pose([x, 2.0, 1.6], 0.05) for x in (-2.0, 0.0, 2.0, 4.0)])
    root = tmp_path / "route"
    (root / "summer" / "depth").mkdir(parents=True)
    names = [f"{i:06d}.png" for i in range(len(map_poses))]
    for nm, p in zip(names, map_poses):
        g, d = _render(p)
        cv2.imwrite(str(root / "summer" / nm), g)
        write_depth_png(root / "summer" / "depth" / nm, d)
    write_poses_csv(root / "summer" / "poses.csv", names, map_poses)
    (root / "intrinsics.json").write_text(json.dumps(K.tolist()))
    m = Map.build(load_folder(root), "summer", tiny_features, out=tmp_path / "map",
                  progress=False)
    assert m.has_dense and m.dense_gray.shape == (4, SIZE, SIZE)
    # the depth PNG holds centimetres: the map holds what was read
    np.testing.assert_allclose(m.dense_depth[1], _render(map_poses[1])[1], atol=0.006)
    query, _ = _render(TRUE_POSE, gain=0.5, offset=90.0)
    rgb = np.repeat(query[:, :, None], 3, axis=2)
    # from retrieval + interpolation alone (no PnP): the start is the map's poses
    plain = Localizer(m, tiny_features, verify=False, refine=False).localize(rgb)[0]
    refined = Localizer(m, tiny_features, verify=False).localize(rgb)[0]
    assert not plain.refined and refined.refined and refined.method == plain.method
    assert _errors(refined.pose, TRUE_POSE)[0] < 0.02 < 0.2 < _errors(plain.pose, TRUE_POSE)[0]
    assert Localizer(m, tiny_features).localize(rgb)[0].refined   # after PnP too
    csv_path = write_localizations(tmp_path / "poses.csv", [plain, refined])
    assert [r["refined"] for r in read_localizations(csv_path)] == ["0", "1"]
    # a map built without them has nothing to refine with: the pose is the unrefined one
    bare = Map.build(load_folder(root), "summer", tiny_features, dense=False, progress=False)
    assert not bare.has_dense
    again = Localizer(bare, tiny_features, verify=False).localize(rgb)[0]
    assert not again.refined
    np.testing.assert_array_equal(again.pose, plain.pose)
