"""ganloc.localization: PnP, lifting, maps (save / load / refusal), the localizer, the stream."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from ganloc.geometry import matrix_to_quat, quat_to_matrix, rotation_error_deg
from ganloc.localization import (
    FusedFeatures,
    Localizer,
    Map,
    MapError,
    Readout,
    average_poses,
    lift_keypoints,
    solve_pnp,
)
from ganloc.localization.map import MAP_VERSION
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


def _pose(c: np.ndarray, yaw: float, pitch: float = 0.05) -> np.ndarray:
    """Camera looking along world +x rotated by yaw, OpenCV axes (x right, y down, z fwd)."""
    fwd = np.array([np.cos(yaw), np.sin(yaw), -pitch])
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    r_wc = np.stack([right, down, fwd], 1)
    return np.concatenate([c, matrix_to_quat(r_wc)])


K = np.array([[80.0, 0, 63.5], [0, 80.0, 63.5], [0, 0, 1]])


def _project(x_w: np.ndarray, pose: np.ndarray, k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r_wc = quat_to_matrix(pose[3:])
    xc = (x_w - pose[:3]) @ r_wc
    uv = xc[:, :2] / xc[:, 2:3] * np.diag(k)[:2] + k[:2, 2]
    return uv, xc[:, 2]


def test_pnp_recovers_known_pose_within_1cm_from_exact_depth():
    rng = np.random.default_rng(0)
    truth = _pose(np.array([1012.3, -2503.7, 1.6]), yaw=0.7)
    # a scene of points 4..40 m in front of the camera: lifted from exact depth
    uv = rng.uniform(0, 127, (300, 2))
    depth = rng.uniform(4, 40, 300)
    rays = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1],
                     np.ones(300)], 1)
    xw = (rays * depth[:, None]) @ quat_to_matrix(truth[3:]).T + truth[:3]
    pix = uv + rng.normal(0, 0.3, uv.shape)          # keypoint noise
    pix[:90] = rng.uniform(0, 127, (90, 2))          # 30 % outliers
    r = solve_pnp(xw, pix, K, reprojection_px=2.0)
    assert r is not None
    assert np.linalg.norm(r.pose[:3] - truth[:3]) < 0.01
    assert rotation_error_deg(truth[3:], r.pose[3:]) < 0.1
    assert set(range(90, 300)) - set(r.inliers.tolist()) == set() or r.inliers.size >= 200
    assert r.inliers.size <= 300 - 80


def test_pnp_refuses_too_few_or_inconsistent_correspondences():
    rng = np.random.default_rng(1)
    assert solve_pnp(rng.normal(size=(3, 3)), rng.normal(size=(3, 2)), K) is None
    # pure noise: no pose agrees with 12 points
    assert solve_pnp(rng.uniform(-10, 10, (40, 3)) + [0, 0, 30], rng.uniform(0, 127, (40, 2)),
                     K, min_inliers=12) is None


def test_lift_keypoints_inverts_projection_and_skips_missing_depth():
    truth = _pose(np.array([5.0, 2.0, 1.6]), yaw=-0.3)
    h = w = 128
    # a wall 12 m ahead, perpendicular to the optical axis: z-depth 12 everywhere
    depth = np.full((h, w), 12.0, np.float32)
    depth[:10] = 0.0                                  # no depth (sky)
    uv = np.array([[10.25, 40.5], [100.0, 90.75], [64.0, 3.0]], np.float32)
    xyz = lift_keypoints(uv, depth, K, truth)
    assert np.isnan(xyz[2]).all()
    back, z = _project(xyz[:2], truth, K)
    np.testing.assert_allclose(back, uv[:2], atol=1e-6)
    np.testing.assert_allclose(z, 12.0, atol=1e-6)


def test_average_poses_weights_and_hemisphere():
    a = _pose(np.zeros(3), 0.0)
    b = _pose(np.array([2.0, 0, 0]), 0.2)
    m = average_poses(np.stack([a, b]), np.array([1.0, 1.0]))
    np.testing.assert_allclose(m[:3], [1.0, 0, 0])
    assert rotation_error_deg(_pose(np.zeros(3), 0.1)[3:], m[3:]) < 0.05
    # a flipped quaternion is the same rotation: the mean must not change
    b2 = b.copy()
    b2[3:] *= -1
    m2 = average_poses(np.stack([a, b2]), np.array([1.0, 1.0]))
    assert rotation_error_deg(m[3:], m2[3:]) < 1e-6
    np.testing.assert_allclose(average_poses(np.stack([a, b]), np.array([1.0, 0.0])), a,
                               atol=1e-12)


# ---------------------------------------------------------------------- maps
def _scene_images(n: int, seed: int = 0, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """n textured frames (a random image shifted along a route) and their poses."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.uniform(0, 255, (size, size * 3 + 4 * n, 3)).astype(np.float32),
                           (0, 0), 2)
    big = np.clip((big - big.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    imgs = np.stack([big[:, 4 * i:4 * i + size] for i in range(n)])
    poses = np.stack([_pose(np.array([2.0 * i, 0, 1.6]), 0.0) for i in range(n)])
    return imgs, poses


def _write_folder(root: Path, conds: dict[str, np.ndarray], poses: np.ndarray,
                  depth: np.ndarray | None = None, k: np.ndarray | None = None) -> Path:
    from ganloc.data.folder import write_poses_csv

    root.mkdir(parents=True)
    for c, imgs in conds.items():
        (root / c).mkdir()
        names = [f"{i:06d}.png" for i in range(len(imgs))]
        for nm, im in zip(names, imgs):
            cv2.imwrite(str(root / c / nm), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        write_poses_csv(root / c / "poses.csv", names, poses)
        if depth is not None:
            from ganloc.data import write_depth_png

            (root / c / "depth").mkdir()
            for nm, d in zip(names, depth):
                write_depth_png(root / c / "depth" / nm, d)
    if k is not None:
        (root / "intrinsics.json").write_text(json.dumps(k.tolist()))
    return root


@pytest.fixture(scope="module")
def tiny_route(tmp_path_factory: pytest.TempPathFactory):
    from ganloc.data import load_folder

    imgs, poses = _scene_images(12)
    noisy = np.clip(imgs.astype(np.int16) + 20, 0, 255).astype(np.uint8)
    root = _write_folder(tmp_path_factory.mktemp("route") / "r", {"a": imgs, "b": noisy},
                         poses)
    return load_folder(root)


def test_map_save_load_round_trip(tmp_path, tiny_route, tiny_features):
    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    assert len(m) == 12 and not m.has_keypoints
    m2 = Map.load(tmp_path / "m")
    np.testing.assert_array_equal(m2.poses, tiny_route.poses("a"))
    np.testing.assert_array_equal(np.asarray(m2.fused), tiny_features.extract(
        tiny_route.load_images("a")))
    assert isinstance(m2.fused, np.memmap)          # never read whole
    assert m2.names == [f"{i:06d}.png" for i in range(12)]
    assert m2.identity == tiny_features.identity
    # save elsewhere, reload, same content
    m2.save(tmp_path / "copy")
    m3 = Map.load(tmp_path / "copy")
    np.testing.assert_array_equal(np.asarray(m3.fused), np.asarray(m2.fused))
    with pytest.raises(FileExistsError):
        m2.save(tmp_path / "copy")
    # a map without a destination lives in a temporary folder removed with it
    tmp = Map.build(tiny_route, "a", tiny_features, progress=False)
    where = tmp.path.parent
    assert where.is_dir()
    del tmp
    assert not where.exists()


def test_map_refuses_corruption_truncation_version_and_foreign_features(
        tmp_path, tiny_route, tiny_features):
    Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    for case in ("flip", "truncate", "missing", "version", "manifest", "other_gen"):
        d = tmp_path / case
        shutil.copytree(tmp_path / "m", d)
        if case == "flip":
            f = d / "fused.npy"
            b = bytearray(f.read_bytes())
            b[-5] ^= 0xFF
            f.write_bytes(bytes(b))
            with pytest.raises(MapError, match="fused.npy is corrupted"):
                Map.load(d)
        elif case == "truncate":
            f = d / "poses.npy"
            f.write_bytes(f.read_bytes()[:-8])
            with pytest.raises(MapError, match="poses.npy is truncated"):
                Map.load(d)
        elif case == "missing":
            (d / "coarse.npy").unlink()
            with pytest.raises(MapError, match="missing file .*coarse.npy"):
                Map.load(d)
        elif case == "version":
            man = json.loads((d / "manifest.json").read_text())
            man["version"] = MAP_VERSION + 1
            (d / "manifest.json").write_text(json.dumps(man))
            with pytest.raises(MapError, match="format version"):
                Map.load(d)
        elif case == "manifest":
            (d / "manifest.json").write_text("{not json")
            with pytest.raises(MapError, match="manifest.json"):
                Map.load(d)
        else:
            other = FusedFeatures(tiny_features.generator, tiny_features.readout,
                                  generator_sha256="b" * 64, source="elsewhere", device="cpu")
            with pytest.raises(MapError, match="another generator"):
                Localizer(Map.load(d), other)
            other_readout = FusedFeatures(
                tiny_features.generator,
                Readout(layers=("conv3",), image_size=32, out_size=16),
                generator_sha256="a" * 64, source="elsewhere", device="cpu")
            with pytest.raises(MapError, match="another read-out"):
                Localizer(Map.load(d), other_readout)


def test_map_build_refuses_bad_routes(tmp_path, tiny_features):
    from ganloc.data import Route
    from ganloc.exceptions import DatasetError

    imgs, _ = _scene_images(3)
    root = tmp_path / "np"
    root.mkdir()
    paths = []
    for i, im in enumerate(imgs):
        p = root / f"{i}.png"
        cv2.imwrite(str(p), im)
        paths.append(p)
    with pytest.raises(DatasetError, match="needs camera poses"):
        Map.build(Route("x", {"a": paths}), "a", tiny_features, progress=False)
    assert not any(tmp_path.glob("out*"))


def test_localizer_retrieval_and_interpolation_without_depth(tmp_path, tiny_route,
                                                             tiny_features):
    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    loc = Localizer(m, tiny_features, top_k=3)
    res = loc.localize(tiny_route.load_images("a"), names=[f"q{i}" for i in range(12)])
    assert [r.place for r in res] == list(range(12))      # each frame finds itself
    assert all(r.method in ("interpolated", "retrieval") for r in res)
    assert all(r.inliers == 0 and 0 <= r.confidence <= 0.5 for r in res)
    assert res[3].name == "q3" and res[3].top_k[0] == 3
    # interpolation is a weighted mean of the candidates near the best one
    assert np.linalg.norm(res[5].pose[:3] - tiny_route.poses("a")[5, :3]) < 2.0
    one = Localizer(m, tiny_features, top_k=1).localize(tiny_route.load_images("a")[4])
    assert one[0].method == "retrieval"
    np.testing.assert_array_equal(one[0].pose, tiny_route.poses("a")[4])


def test_localizer_shortlist_agrees_with_exhaustive(tmp_path, tiny_route, tiny_features):
    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    fused = tiny_features.extract(tiny_route.load_images("b"))
    full = Localizer(m, tiny_features, top_k=3, shortlist=0).retrieve(fused)
    short = Localizer(m, tiny_features, top_k=3, shortlist=6).retrieve(fused)
    # the shortlist may only lose candidates the pooled maps rank low; the exact scores
    # of what it keeps are the exhaustive ones
    for qi in range(12):
        for j, s in zip(*[a[qi] for a in short]):
            k = np.flatnonzero(full[0][qi] == j)
            if k.size:
                assert abs(full[1][qi][k[0]] - s) < 1e-6
    assert (short[0][:, 0] == full[0][:, 0]).mean() >= 0.75


def test_localizer_rejects_bad_queries(tmp_path, tiny_route, tiny_features):
    from ganloc.exceptions import ParameterError, ShapeError

    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    loc = Localizer(m, tiny_features)
    with pytest.raises(ShapeError, match="64 x 64"):
        loc.localize(np.zeros((1, 32, 32, 3), np.uint8))
    with pytest.raises(ShapeError, match="RGB"):
        loc.localize(np.zeros((1, 64, 64, 4), np.uint8))
    with pytest.raises(TypeError, match="uint8"):
        loc.localize(np.zeros((1, 64, 64, 3), np.float32))
    with pytest.raises(ShapeError, match="names"):
        loc.localize(np.zeros((2, 64, 64, 3), np.uint8), names=["a"])
    with pytest.raises(ParameterError, match="top_k"):
        Localizer(m, tiny_features, top_k=0)
    with pytest.raises(ParameterError, match="ratio"):
        Localizer(m, tiny_features, ratio=1.5)


# ---------------------------------------------------------------------- the stream
@settings(max_examples=8, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(n_later=st.integers(1, 5), ds=st.integers(0, 4),
       pixel_weight=st.sampled_from([0.0, 0.5, 1.0]))
def test_stream_is_causal(tmp_path_factory, tiny_route, tiny_features, n_later, ds, pixel_weight):
    d = tmp_path_factory.mktemp("m")
    m = Map.build(tiny_route, "a", tiny_features, out=d / "m", progress=False)
    loc = Localizer(m, tiny_features, top_k=2)
    q = tiny_route.load_images("b")
    first = loc.stream(ds=ds, pixel_weight=pixel_weight).run(q[:6])
    more = loc.stream(ds=ds, pixel_weight=pixel_weight).run(
        np.concatenate([q[:6], q[6:6 + n_later]]))
    for a, b in zip(first, more[:6]):       # later frames change no earlier result
        assert a.place == b.place and a.method == b.method
        np.testing.assert_array_equal(a.pose, b.pose)
        assert a.confidence == b.confidence


def test_stream_matches_batch_causal_seqslam(tmp_path, tiny_route, tiny_features):
    """With the pixel term only, the stream's places are the batch causal search's."""
    from ganloc.evaluation.seqslam import enhance_contrast, sad_matrix, seqslam_search
    from ganloc.localization.map import sequence_images

    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False)
    loc = Localizer(m, tiny_features, top_k=1)
    q = tiny_route.load_images("b")
    res = loc.stream(ds=3, pixel_weight=1.0).run(q)
    sad = sad_matrix(sequence_images(q), np.asarray(m.sequence))
    rows = np.stack([enhance_contrast(sad[i:i + 1].astype(np.float32), 10)[0]
                     for i in range(len(q))])
    batch = seqslam_search(rows, ds=3, window="causal", border="truncate", r_window=10)
    assert [r.place for r in res] == batch.best_index.tolist()


def _opencv_matches(q: np.ndarray, db: np.ndarray, norm: int, ratio: float) -> set:
    """Mutual nearest neighbours passing the ratio test, by OpenCV's brute-force matcher."""
    if len(q) < 2 or len(db) < 2:
        return set()
    conv = (lambda x: x.astype(np.float32)) if norm == cv2.NORM_L2 else (lambda x: x)
    bf = cv2.BFMatcher(norm)
    back = {m.queryIdx: m.trainIdx for m in bf.match(conv(db), conv(q))}
    return {(m[0].queryIdx, m[0].trainIdx) for m in bf.knnMatch(conv(q), conv(db), k=2)
            if m[0].distance < ratio * m[1].distance and back[m[0].trainIdx] == m[0].queryIdx}


def test_match_features_equals_opencv_mutual_ratio_matching():
    rng = np.random.default_rng(5)
    base = rng.integers(0, 120, (60, 128))
    q = np.clip(base + rng.integers(-6, 7, base.shape), 0, 255).astype(np.uint8)
    db = np.concatenate([base[:40], rng.integers(0, 120, (50, 128))]).astype(np.uint8)
    from ganloc.localization import match_features

    got = {tuple(p) for p in match_features(q, db, "sift", 0.8).tolist()}
    want = _opencv_matches(q, db, cv2.NORM_L2, 0.8)
    assert got == want and len(got) >= 30
    assert {(i, i) for i in range(40)} >= got


@pytest.mark.parametrize("kind", ["sift", "orb"])
def test_match_features_many_equals_one_call_per_image(kind):
    from ganloc.localization.pnp import LOCAL_FEATURES, match_features_many

    rng = np.random.default_rng(6)
    dim = LOCAL_FEATURES[kind][0]
    base = rng.integers(0, 255, (50, dim))
    q = np.clip(base + rng.integers(-4, 5, base.shape), 0, 255).astype(np.uint8)
    dbs = [np.concatenate([base[i::3], rng.integers(0, 255, (20, dim))]).astype(np.uint8)
           for i in range(3)]
    dbs += [np.zeros((0, dim), np.uint8), base[:1].astype(np.uint8), dbs[0][::-1]]
    many = match_features_many(q, dbs, kind, 0.85)
    assert len(many) == len(dbs)
    norm = cv2.NORM_L2 if kind == "sift" else cv2.NORM_HAMMING
    for d, m in zip(dbs, many):
        assert {tuple(p) for p in m.tolist()} == _opencv_matches(q, d, norm, 0.85)
    assert all(m.shape[0] >= 8 for m in many[:3]) and many[3].shape == many[4].shape == (0, 2)


def test_top_k_larger_than_shortlist_and_lcn_sequence_preset(tmp_path, tiny_route,
                                                            tiny_features):
    m = Map.build(tiny_route, "a", tiny_features, out=tmp_path / "m", progress=False,
                  sequence_preset="openseqslam2")
    assert m.sequence.dtype == np.float32          # local contrast normalisation, kept as is
    loc = Localizer(m, tiny_features, top_k=8, shortlist=4)
    idx, sc = loc.retrieve(tiny_features.extract(tiny_route.load_images("b")))
    assert idx.shape == (12, 8) and np.all(np.diff(sc, axis=1) <= 0)
    res = loc.stream(ds=2, pixel_weight=1.0).run(tiny_route.load_images("b")[:4])
    assert len(res) == 4


def test_failed_build_leaves_no_temporary_folder(tmp_path, tiny_route, tiny_features,
                                                  monkeypatch):
    import tempfile

    from ganloc.exceptions import DatasetError

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    bad = tiny_route.subset(np.arange(12))
    bad.images["a"][5] = tmp_path / "missing.png"
    with pytest.raises(DatasetError):
        Map.build(bad, "a", tiny_features, progress=False, chunk=4)
    assert not list(tmp_path.glob("ganloc-map-*"))


@pytest.mark.parametrize("fitted", [False, True])
def test_prepared_map_scores_equal_the_fused_maps(tmp_path, tiny_route, tiny_features, fitted):
    feats = tiny_features
    if fitted:  # K = 2 + 1 maps per image over two layers: the layer-grouped mean
        rng = np.random.default_rng(0)
        ro = Readout(layers=("conv2", "conv1"), image_size=32, out_size=16,
                     weights={"conv2": rng.normal(size=(8, 2)).astype(np.float32),
                              "conv1": rng.normal(size=(4, 1)).astype(np.float32)})
        feats = FusedFeatures(feats.generator, ro, generator_sha256="a" * 64, source="test",
                              device="cpu")
    fast = Map.build(tiny_route, "a", feats, out=tmp_path / "p", progress=False)
    plain = Map.build(tiny_route, "a", feats, out=tmp_path / "f", progress=False,
                      prepare=False)
    assert plain.prepared is None and "prepared.npy" not in plain.manifest["files"]
    assert fast.prepared.dtype == np.uint32 and fast.prepared.shape[0] == len(fast)
    assert Map.load(tmp_path / "p").prepared.shape == fast.prepared.shape
    fused = feats.extract(tiny_route.load_images("b"))
    lf, lp = Localizer(fast, feats, shortlist=4), Localizer(plain, feats, shortlist=4)
    rows = np.array([11, 0, 5, 5, 3, 7, 1, 2, 4, 6, 8, 9, 10, 11, 0, 3, 2])  # >= Q: no swap
    np.testing.assert_array_equal(lf.score(fused, rows),
                                  feats.score(fused, np.asarray(plain.fused)[rows]))
    for a, b in zip(lf.retrieve(fused), lp.retrieve(fused)):
        np.testing.assert_array_equal(a, b)
