"""Per-image depth and intrinsics: the synthetic renderer's z-depth, depth files, folders.

The renderer's depth is checked against geometry computed here independently: the analytic
ground-plane depth, a single wall placed in front of the camera, and every face plane of a
town frame. How much of each pixel's colour comes from objects is read off the *colour*
image: the objects are drawn once over a black and once over a white background (under a
look with no shadows, noise or global contrast), and ``alpha = 1 - (white - black) / 255``.
A pixel that is mostly object (alpha >= 0.6) must have an object's depth, one that is
mostly background (alpha <= 0.4) the ground's or none; so the checks are not circular.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from ganloc.data import (
    DatasetError,
    DatasetNotFoundError,
    Route,
    SyntheticScene,
    backproject_depth,
    generate_synthetic_route,
    load_folder,
    read_depth,
    save_folder,
    write_depth_png,
)
from ganloc.data.synthetic import depth_canvas, raster
from ganloc.data.synthetic.looks import ALL_CONDITIONS, LOOKS
from ganloc.data.synthetic.raster import render_frame
from ganloc.data.synthetic.world import M_WALL, MAX_GROUND_DIST
from ganloc.geometry import quat_to_matrix

HW = (48, 64)
#: A look whose ground colour does not depend on the objects (no shadows, glow, noise, or
#: contrast about the image mean): a pixel's colour changes with objects iff one covers it.
PLAIN = dataclasses.replace(LOOKS["summer"], shadows=0.0, noise=0.0, contrast=1.0)


def _render(scene: SyntheticScene, pose: np.ndarray, hw: tuple[int, int] = HW,
            look: object = PLAIN) -> tuple[np.ndarray, np.ndarray]:
    img, d = render_frame(scene, pose, look, hw, np.random.default_rng(0), depth=True)  # type: ignore[arg-type]
    assert d is not None
    return img, d


def _without_objects(scene: SyntheticScene) -> SyntheticScene:
    """The same scene (road, ground, sky) with no faces and no trees."""
    s = copy.copy(scene)
    s._f_verts = np.zeros((0, 4, 3))
    s._f_centre = np.zeros((0, 3))
    s._f_normal = np.zeros((0, 3))
    s._f_double = np.zeros(0, bool)
    s._tree_pos = np.zeros((0, 3))
    s._trees = []
    return s


def _with_faces(scene: SyntheticScene, verts: np.ndarray) -> SyntheticScene:
    """The scene with only the given one-sided wall faces ``(F, 4, 3)`` (world)."""
    s = _without_objects(scene)
    f = verts.shape[0]
    s._f_verts = verts
    s._f_centre = verts.mean(1)
    n = np.cross(verts[:, 1] - verts[:, 0], verts[:, 3] - verts[:, 0])
    s._f_normal = n / np.linalg.norm(n, axis=1, keepdims=True)
    s._f_double = np.ones(f, bool)  # drawn whichever side faces the camera
    s._f_mat = np.full(f, M_WALL, np.int32)
    s._f_albedo = np.full((f, 3), 0.9, np.float32)
    s._f_obj = np.arange(f)
    s._f_layer = np.zeros(f, np.int32)
    s._f_lit = np.zeros(f, bool)
    s._obj_centre = s._f_centre.copy()
    return s


def _analytic_ground(pose: np.ndarray, k: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """z-depth of the plane z = 0 along every pixel's ray (inf where it is not hit)."""
    v, u = np.mgrid[0:hw[0], 0:hw[1]].astype(np.float64)
    rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
    dz = rays @ quat_to_matrix(pose[3:])[2]           # world z of each ray (camera z = 1)
    with np.errstate(divide="ignore"):
        t = np.where(dz < -1e-6, pose[2] / -dz, np.inf)
    return np.where(t < MAX_GROUND_DIST, t, np.inf)


def _alpha(scene: SyntheticScene, pose: np.ndarray, hw: tuple[int, int] = HW) -> np.ndarray:
    """``(H, W)`` fraction of each pixel's colour that the objects (faces, trees) give."""
    draw = raster.draw_objects
    out = []
    for bg in (0, 255):
        def on_flat(sc: SyntheticScene, canvas: np.ndarray, *args: object, bg: int = bg) -> None:
            canvas[:] = bg
            draw(sc, canvas, *args)  # type: ignore[arg-type]

        raster.draw_objects = on_flat  # type: ignore[assignment]
        try:
            out.append(_render(scene, pose, hw)[0].astype(np.float64))
        finally:
            raster.draw_objects = draw
    a: np.ndarray = 1.0 - (out[1] - out[0]).mean(-1) / 255.0
    return a


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene(seed=5, length=400.0)


# ---------------------------------------------------------------------------- renderer
def test_ground_depth_is_the_analytic_plane_depth(scene: SyntheticScene) -> None:
    poses = scene.traversal(150, "summer", jitter=1.0)
    k = scene.intrinsics(HW)
    for i in (3, 60, 120):
        ta = _analytic_ground(poses[i], k, HW)
        ground = np.isfinite(ta)
        # no objects: every pixel is ground (exact plane depth) or sky (0)
        _, d0 = _render(_without_objects(scene), poses[i])
        np.testing.assert_allclose(d0[ground], ta[ground], rtol=1e-5)
        assert np.all(d0[~ground] == 0)
        # the full scene: pixels mostly showing the background keep its depth (or none) ...
        alpha = _alpha(scene, poses[i])
        _, d = _render(scene, poses[i])
        bg, obj = alpha <= 0.4, alpha >= 0.6
        assert (bg & ground).sum() > 0.3 * ground.sum() and obj.sum() > 20
        np.testing.assert_allclose(d[bg & ground], ta[bg & ground], rtol=1e-3)
        assert np.all(d[bg & ~ground] == 0)
        # ... and pixels mostly showing an object have a depth (an object's: checked
        # against the face planes below; near the horizon the painter's-order objects may
        # cover ground that is nearer than their base, as the colour image shows)
        assert np.all(d[obj] > 0)


def test_lifted_ground_pixels_lie_on_the_ground(scene: SyntheticScene) -> None:
    pose = scene.traversal(40, "summer")[30]
    k = scene.intrinsics(HW)
    _, d = scene.render(pose, "summer", HW, depth=True)
    pts = backproject_depth(d, k, pose)
    ground = np.isfinite(_analytic_ground(pose, k, HW)) & (_alpha(scene, pose) <= 0.4)
    assert ground.sum() > 500
    assert np.all(np.abs(pts[ground, 2]) < 0.01)
    assert np.all(np.isnan(pts[d == 0]))


def test_tilted_wall_depth_and_lifted_points(scene: SyntheticScene) -> None:
    """A 6 x 4 m wall 12 m ahead, turned 35 degrees: its pixels lift onto its plane."""
    pose = scene.traversal(10, "summer", jitter=0.0)[5]
    r = quat_to_matrix(pose[3:])
    fwd = r[:, 2] * np.array([1, 1, 0])
    fwd /= np.linalg.norm(fwd)
    side = np.cross(fwd, [0, 0, 1])
    a = np.radians(35)
    along = np.cos(a) * side + np.sin(a) * fwd           # the wall's horizontal direction
    base = pose[:3] * np.array([1, 1, 0]) + 12 * fwd
    p0, p1 = base - 3 * along, base + 3 * along
    wall = np.array([[[*p0[:2], 0.0], [*p1[:2], 0.0], [*p1[:2], 4.0], [*p0[:2], 4.0]]])
    sc = _with_faces(scene, wall)
    k = sc.intrinsics(HW)
    alpha = _alpha(sc, pose)
    _, d = _render(sc, pose)
    inner = alpha >= 0.6
    assert inner.sum() > 50
    # analytic: camera-frame plane n.X = c, z = c / (n . ray)
    n_w = np.cross(along, [0, 0, 1])
    n_c, c = r.T @ n_w, n_w @ (base - pose[:3])
    v, u = np.nonzero(inner)
    ray = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones(u.size)], 1)
    z = c / (ray @ n_c)
    # outline pixels whose centre misses the wall keep near the wall's camera-z range
    zc = (wall[0] - pose[:3]) @ r[:, 2]
    slack = depth_canvas.Z_SLACK
    np.testing.assert_allclose(d[inner], np.clip(z, zc.min() * (1 - slack),
                                                 zc.max() * (1 + slack)), rtol=1e-5)
    full = alpha >= 0.99
    assert full.sum() > 0.6 * inner.sum()
    np.testing.assert_allclose(d[full], z[full[inner]], rtol=1e-5)
    pts = backproject_depth(d, k, pose)[full]
    assert np.abs((pts - base) @ n_w).max() < 0.01              # on the wall's plane
    s_along = (pts - base) @ along
    assert s_along.min() > -3.1 and s_along.max() < 3.1          # and inside it
    assert pts[:, 2].min() > -0.1 and pts[:, 2].max() < 4.1
    # outline pixels mostly showing the ground keep the ground's depth
    ta = _analytic_ground(pose, k, HW)
    out = (alpha <= 0.4) & np.isfinite(ta)
    np.testing.assert_allclose(d[out], ta[out], rtol=1e-3)


def test_town_object_pixels_lie_on_face_planes() -> None:
    """Every near object pixel of a town frame lifts onto the plane of a face containing it."""
    sc = SyntheticScene(seed=2, length=900.0)
    starts = [(float(a), float(b)) for a, b, kind in zip(
        sc.zone_start, list(sc.zone_start[1:]) + [np.inf], sc.zone_kind) if kind == "town"]
    s0 = next(a for a, b in starts if a > 10 and b - a > 80 and a < 800)
    poses = sc.traversal(int(s0 / 2.0) + 8, "summer", jitter=0.0, spacing=2.0)
    pose = poses[int(s0 / 2.0) + 4]                       # ~8 m into the town zone
    hw = (64, 80)
    k = sc.intrinsics(hw)
    _, d = _render(sc, pose, hw)
    inner = (_alpha(sc, pose, hw) >= 0.6) & (d < 40)
    assert inner.sum() > 200
    pts = backproject_depth(d, k, pose)[inner]
    near = np.flatnonzero(np.linalg.norm(sc._f_centre - pose[:3], axis=1) < 70)
    n, cen, verts = sc._f_normal[near], sc._f_centre[near], sc._f_verts[near]
    dist = np.abs(np.einsum("fj,pfj->pf", n, pts[:, None, :] - cen[None]))   # (P, F)
    lo, hi = verts.min(1), verts.max(1)
    margin = 3 * d[inner] / k[0, 0] + 0.05                 # three pixels' footprint
    inside = np.all((pts[:, None, :] >= lo[None] - margin[:, None, None])
                    & (pts[:, None, :] <= hi[None] + margin[:, None, None]), axis=2)
    best = np.where(inside, dist, np.inf).min(1)
    assert np.all(best < 0.01), f"{np.sum(best >= 0.01)} of {best.size} pixels off every face"


def test_images_are_byte_identical_with_and_without_depth(scene: SyntheticScene) -> None:
    poses = scene.traversal(80, "summer", jitter=1.0)
    for i, c in zip((2, 40, 70), ("summer", "night", "winter")):
        for cond in (c, "rain", "fog"):
            a = scene.render(poses[i], cond, (24, 32), noise_seed=i)
            b, d = scene.render(poses[i], cond, (24, 32), noise_seed=i, depth=True)
            assert a.tobytes() == b.tobytes()
            assert d.shape == (24, 32) and d.dtype == np.float32
    assert set(ALL_CONDITIONS) >= {"summer", "night", "winter", "rain", "fog"}


def test_generated_route_has_depth_and_intrinsics(tmp_path: Path) -> None:
    kw = dict(n_frames=4, size=(24, 32), conditions=["summer", "night"], seed=7, workers=1,
              progress=False)
    r = generate_synthetic_route(tmp_path / "d", **kw)  # type: ignore[arg-type]
    plain = generate_synthetic_route(tmp_path / "n", depth=False, **kw)  # type: ignore[arg-type]
    for c in r.conditions:
        assert r.has_depth(c) and r.has_intrinsics(c)
        assert not plain.has_depth(c) and plain.has_intrinsics(c)
        assert [p.name for p in r.depth_paths(c)] == [p.name for p in r.images[c]]
        for a, b in zip(r.images[c], plain.images[c]):
            assert hashlib.sha256(a.read_bytes()).digest() == hashlib.sha256(
                b.read_bytes()).digest()
    assert not (tmp_path / "n" / "summer" / "depth").exists()
    raw = cv2.imread(str(r.depth_paths("night")[2]), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16 and raw.shape == (24, 32)
    sc = SyntheticScene(seed=7, length=4 * 2.0)
    k = r.intrinsics("night")
    np.testing.assert_allclose(k, sc.intrinsics((24, 32)))
    for i in range(4):
        pose = r.poses("night")[i]
        d = r.load_depth("night", i)
        _, dm = sc.render(pose, "night", (24, 32), depth=True)
        assert np.all((d == 0) == (dm == 0))
        assert np.abs(d - dm).max() <= 0.005 + 1e-4
        ta = _analytic_ground(pose, k, (24, 32))
        g = np.isfinite(ta) & (np.abs(dm - ta) <= 1e-3 * ta)
        assert g.sum() > 100
        assert np.all(np.abs(backproject_depth(d, k, pose)[g, 2]) < 0.01)
    assert "depth" in r.describe() and "intrinsics" in r.describe()
    assert r.to_dict()["depth"] == ["summer", "night"]


def test_cli_synth_no_depth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ganloc.cli import main

    args = ["--frames", "2", "--size", "16", "--conditions", "fog"]
    assert main(["synth", str(tmp_path / "a"), *args]) == 0
    assert main(["synth", str(tmp_path / "b"), "--no-depth", *args]) == 0
    assert len(list((tmp_path / "a" / "fog" / "depth").glob("*.png"))) == 2
    assert not (tmp_path / "b" / "fog" / "depth").exists()
    assert "depth" in capsys.readouterr().out


# ---------------------------------------------------------------------------- depth files
def test_depth_png_roundtrip(tmp_path: Path, rng: np.random.Generator) -> None:
    d = rng.uniform(0.01, 650.0, (9, 13))
    d[0, :5] = [0.0, np.nan, np.inf, -2.0, 0.002]
    d[1, :2] = [700.0, 655.34]
    write_depth_png(tmp_path / "d.png", d)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw is not None and raw.dtype == np.uint16 and raw[0, 0] == 0 and raw[1, 0] == 65534
    back = read_depth(tmp_path / "d.png")
    assert back.dtype == np.float32 and back.shape == d.shape
    assert back[0, :4].tolist() == [0, 0, 0, 0]
    assert back[0, 4] == pytest.approx(0.01)                # tiny but valid: 1 cm
    assert back[1, 0] == pytest.approx(655.34) and back[1, 1] == pytest.approx(655.34)
    ok = np.isfinite(d) & (d > 0.005) & (d <= 655.34)
    assert np.abs(back[ok] - d[ok]).max() <= 0.005 + 1e-4
    # VKITTI's sky value 65535 reads as no depth
    cv2.imwrite(str(tmp_path / "sky.png"), np.array([[65535, 150]], np.uint16))
    assert read_depth(tmp_path / "sky.png").tolist() == [[0.0, pytest.approx(1.5)]]
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_depth_npy(tmp_path: Path) -> None:
    a = np.array([[1.25, np.nan, -1.0], [np.inf, 0.0, 3.5]])
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", a.astype(np.float32))
    for f in ("a.npy", "b.npy"):
        got = read_depth(tmp_path / f)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, [[1.25, 0, 0], [0, 0, 3.5]])


class _Boom:
    """Unpickling this calls ``os.mkdir(marker)``: proof that something was unpickled."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[object, tuple[str]]:
        return (os.mkdir, (self.marker,))


def test_bad_depth_files_name_the_file(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "u8.png"), np.full((4, 5), 9, np.uint8))
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.full((4, 5, 3), 900, np.uint16))
    (tmp_path / "trunc.png").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    np.save(tmp_path / "int.npy", np.ones((4, 5), np.uint16))
    np.save(tmp_path / "cube.npy", np.ones((2, 4, 5)))
    (tmp_path / "x.jpg").write_bytes(b"")
    for name, msg in [("u8.png", "uint8 PNG with 1 channel"),
                      ("rgb16.png", "uint16 PNG with 3 channel"),
                      ("trunc.png", "cannot decode"), ("int.npy", "dtype uint16"),
                      ("cube.npy", r"shape \(2, 4, 5\)"), ("x.jpg", "unsupported extension")]:
        with pytest.raises(DatasetError, match=msg) as e:
            read_depth(tmp_path / name)
        assert str(tmp_path / name) in str(e.value)
    with pytest.raises(DatasetNotFoundError, match="missing.png"):
        read_depth(tmp_path / "missing.png")
    # an object array is refused from its header: nothing is unpickled
    marker = tmp_path / "unpickled"
    obj = np.empty((2, 2), dtype=object)
    obj[0, 0] = _Boom(str(marker))
    np.save(tmp_path / "obj.npy", obj, allow_pickle=True)
    with pytest.raises(DatasetError, match=r"obj.npy.*dtype object.*never unpickled"):
        read_depth(tmp_path / "obj.npy")
    assert not marker.exists()
    with pytest.raises(DatasetError, match="expected a non-empty"):
        write_depth_png(tmp_path / "bad.png", np.ones((2, 2, 2)))


# ---------------------------------------------------------------------------- Route
def _images(folder: Path, n: int, hw: tuple[int, int] = (6, 8)) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        p = folder / f"f{i}.png"
        cv2.imwrite(str(p), np.full(hw + (3,), 20 * i + 10, np.uint8))
        out.append(p)
    return out


def _depth_map(i: int, hw: tuple[int, int] = (6, 8)) -> np.ndarray:
    d = np.linspace(1.0, 30.0, hw[0] * hw[1]).reshape(hw) + i
    d[0, 0] = 0.0
    return d


K = [[50.0, 0.0, 3.5], [0.0, 50.0, 2.5], [0.0, 0.0, 1.0]]


def test_route_depth_and_intrinsics(tmp_path: Path) -> None:
    ims = {c: _images(tmp_path / c, 6) for c in ("a", "b")}
    (tmp_path / "da").mkdir()
    dpaths = []
    for i in range(6):
        write_depth_png(tmp_path / "da" / f"{i}.png", _depth_map(i))
        dpaths.append(tmp_path / "da" / f"{i}.png")
    k2 = np.array(K) * [[2], [2], [1]]
    r = Route("t", ims, depth={"a": dpaths}, intrinsics={"a": K, "b": k2})
    assert r.has_depth("a") and not r.has_depth("b")
    assert r.has_intrinsics("b") and r.intrinsics("b")[0, 0] == 100
    k = r.intrinsics("a")
    k[0, 0] = -1
    assert r.intrinsics("a")[0, 0] == 50                     # a copy
    np.testing.assert_allclose(r.load_depth("a", 3), _depth_map(3), atol=0.0051)
    assert r.load_depth("a", -1).shape == (6, 8)
    with pytest.raises(DatasetError, match="'b' has no depth"):
        r.load_depth("b", 0)
    with pytest.raises(DatasetError, match=r"shape \(6, 8\), but image .*f2.png is \(5, 8\)"):
        r.load_depth("a", 2, shape=(5, 8))
    with pytest.raises(IndexError):
        r.load_depth("a", 6)
    # derived routes keep depth and intrinsics, re-indexed
    sub = r.subset([4, 1])
    assert sub.depth_paths("a") == [dpaths[4], dpaths[1]]
    np.testing.assert_allclose(sub.load_depth("a", 0), _depth_map(4), atol=0.0051)
    assert sub.intrinsics("b")[0, 0] == 100
    sel = r.select(["b"])
    assert not sel.has_depth("b") and sel.has_intrinsics("b")
    assert r.filter_dark(threshold=25).depth_paths("a") == dpaths[1:]
    d = r.to_dict()
    assert d["depth"] == ["a"] and d["intrinsics"]["a"] == K
    assert "; depth (a); intrinsics" in r.describe()
    # a missing or corrupt depth file names the file and its image
    dpaths[5].unlink()
    with pytest.raises(DatasetNotFoundError, match=r"5.png .*depth of image .*f5.png"):
        r.load_depth("a", 5)


@pytest.mark.parametrize(("kwargs", "msg"), [
    ({"depth": {"a": ["x.png"] * 5}}, r"depth\['a'\] has 5 files for 6 images"),
    ({"depth": {"z": ["x.png"] * 6}}, "depth for unknown condition 'z'"),
    ({"depth": {"a": "x.png"}}, "must be a list of files"),
    ({"intrinsics": {"b": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}}, r"intrinsics\['b'\]: fx and fy"),
    ({"intrinsics": {"b": [[1, 0, 1], [0, 1, 1], [0, 1, 1]]}}, r"intrinsics\['b'\]: last row"),
    ({"intrinsics": {"a": [[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]}}, "NaN or Inf"),
    ({"intrinsics": {"a": np.eye(4)}}, r"shape \(4, 4\)"),
    ({"intrinsics": {"z": K}}, "intrinsics for unknown condition"),
])
def test_route_rejects_bad_depth_and_intrinsics(tmp_path: Path, kwargs: dict[str, Any],
                                                msg: str) -> None:
    ims = {c: _images(tmp_path / c, 6) for c in ("a", "b")}
    with pytest.raises(DatasetError, match=msg):
        Route("t", ims, **kwargs)


# ---------------------------------------------------------------------------- folders
def _folder(root: Path) -> None:
    for c in ("summer", "winter"):
        _images(root / c, 4)
        (root / c / "depth").mkdir()
        for i in range(4):
            if c == "summer":
                write_depth_png(root / c / "depth" / f"f{i}.png", _depth_map(i))
            else:
                np.save(root / c / "depth" / f"f{i}.npy", _depth_map(i).astype(np.float32))


def test_folder_depth_and_intrinsics_roundtrip(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _folder(root)
    (root / "intrinsics.json").write_text(json.dumps(K))
    (root / "winter" / "intrinsics.json").write_text(
        json.dumps({"fx": 60, "fy": 61.5, "cx": 3.5, "cy": 2.5}))
    r = load_folder(root)
    assert r.has_depth("summer") and r.has_depth("winter")
    assert r.depth_paths("winter")[1].name == "f1.npy"
    np.testing.assert_allclose(r.load_depth("summer", 2), _depth_map(2), atol=0.0051)
    np.testing.assert_allclose(r.load_depth("winter", 2), _depth_map(2), rtol=1e-6)
    np.testing.assert_array_equal(r.intrinsics("summer"), K)
    np.testing.assert_array_equal(r.intrinsics("winter"),
                                  [[60, 0, 3.5], [0, 61.5, 2.5], [0, 0, 1]])
    # save_folder writes depth PNGs and intrinsics; loading gives the same route back
    out = save_folder(r, tmp_path / "out")
    assert (tmp_path / "out" / "winter" / "intrinsics.json").is_file()
    assert (tmp_path / "out" / "summer" / "depth" / "000002.png").is_file()
    for c in r.conditions:
        np.testing.assert_allclose(out.load_depth(c, 2), r.load_depth(c, 2), atol=0.0051)
        np.testing.assert_allclose(out.intrinsics(c), r.intrinsics(c))
    # resized: depth nearest-neighbour, intrinsics scaled with pixel centres kept
    small = save_folder(r, tmp_path / "small", size=(3, 4))
    assert small.load_depth("summer", 1).shape == (3, 4)
    ks = small.intrinsics("summer")
    np.testing.assert_allclose(ks, np.array([[25, 0, 1.5], [0, 25, 1.0], [0, 0, 1]]))
    assert "intrinsics" not in json.loads((tmp_path / "small" / "route.json").read_text())["meta"]
    # the same camera for every condition: one root intrinsics.json
    (root / "winter" / "intrinsics.json").unlink()
    save_folder(load_folder(root), tmp_path / "one")
    assert (tmp_path / "one" / "intrinsics.json").is_file()
    assert not (tmp_path / "one" / "winter" / "intrinsics.json").exists()


def test_folder_intrinsics_from_route_json(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _images(root / "a", 3)
    (root / "route.json").write_text(json.dumps({"meta": {"intrinsics": K}}))
    r = load_folder(root)
    np.testing.assert_array_equal(r.intrinsics("a"), K)
    assert not r.has_depth("a")
    (root / "route.json").write_text(json.dumps({"meta": {"intrinsics": [[1, 0], [0, 1]]}}))
    with pytest.raises(DatasetError, match=r"route.json: meta.intrinsics: shape"):
        load_folder(root)


@pytest.mark.parametrize(("body", "msg"), [
    ("[[1, 0, 1], [0, 1, 1]]", "expected a 3x3 list"),
    ('{"fx": 1, "fy": 1, "cx": 1}', r"lacks \['cy'\]"),
    ('{"fx": "a", "fy": 1, "cx": 1, "cy": 1}', "must be numbers"),
    ('{"fx": -5, "fy": 1, "cx": 1, "cy": 1}', "fx and fy must be > 0"),
    ("[[1, 0, 1], [0, 1, 1], [0, 0, 2]]", "last row"),
    ("{nope", "invalid JSON"),
])
def test_bad_intrinsics_json_names_the_file(tmp_path: Path, body: str, msg: str) -> None:
    root = tmp_path / "ds"
    _images(root / "a", 2)
    (root / "a" / "intrinsics.json").write_text(body)
    with pytest.raises(DatasetError, match=msg) as e:
        load_folder(root)
    assert str(root / "a" / "intrinsics.json") in str(e.value)


def test_folder_missing_or_ambiguous_depth(tmp_path: Path) -> None:
    root = tmp_path / "ds"
    _folder(root)
    (root / "summer" / "depth" / "f3.png").unlink()
    with pytest.raises(DatasetError, match=r"depth/f3.png: depth file missing .*image .*f3.png"):
        load_folder(root)
    np.save(root / "summer" / "depth" / "f3.npy", _depth_map(3))
    assert load_folder(root).depth_paths("summer")[3].suffix == ".npy"
    write_depth_png(root / "summer" / "depth" / "f3.png", _depth_map(3))
    with pytest.raises(DatasetError, match="two depth files for image .*f3.png"):
        load_folder(root)
    # an 8-bit PNG as depth is found on load_depth, naming the file
    (root / "summer" / "depth" / "f3.npy").unlink()
    cv2.imwrite(str(root / "summer" / "depth" / "f3.png"), np.zeros((6, 8), np.uint8))
    r = load_folder(root)
    with pytest.raises(DatasetError, match=r"depth/f3.png: uint8 PNG"):
        r.load_depth("summer", 3)
    # a depth map of another size than its image
    write_depth_png(root / "summer" / "depth" / "f3.png", np.ones((5, 8)))
    with pytest.raises(DatasetError, match=r"f3.png: shape \(5, 8\), but image"):
        load_folder(root).load_depth("summer", 3)
