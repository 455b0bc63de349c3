"""Oxford RobotCar: demosaicing, INS/VO interpolation, range rejection, cross-run alignment."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from ganloc.data import (
    DatasetError,
    align_route,
    demosaic,
    load_robotcar,
    read_ins_csv,
    read_vo_csv,
)
from ganloc.data.robotcar import INS_COLUMNS, VO_COLUMNS
from ganloc.exceptions import GanlocValueError
from ganloc.geometry import invert_se3, matrix_from_pose, se3_from_xyzrpy

T0 = 1_418_381_798_000_000  # microseconds


def _mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    ch = {"r": 0, "g": 1, "b": 2}
    raw = np.zeros(rgb.shape[:2], np.uint8)
    for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
        raw[dy::2, dx::2] = rgb[dy::2, dx::2, ch[pattern[k]]]
    return raw


def _bilinear_reference(raw: np.ndarray, pattern: str) -> np.ndarray:
    """Textbook bilinear demosaicing written independently of OpenCV: every missing sample is
    the mean of the nearest same-colour samples (2 or 4 neighbours)."""
    h, w = raw.shape
    x = raw.astype(np.float64)
    out = np.zeros((h, w, 3))
    for c, name in enumerate("rgb"):
        mask = np.zeros((h, w))
        for k, (dy, dx) in enumerate([(0, 0), (0, 1), (1, 0), (1, 1)]):
            if pattern[k] == name:
                mask[dy::2, dx::2] = 1
        num = np.zeros((h, w))
        den = np.zeros((h, w))
        kern = (np.array([[0, 1, 0], [1, 4, 1], [0, 1, 0]]) / 4.0 if name == "g" else
                np.array([[1, 2, 1], [2, 4, 2], [1, 2, 1]]) / 4.0)
        pad_v = np.pad(x * mask, 1)
        pad_m = np.pad(mask, 1)
        for dy in range(3):
            for dx in range(3):
                num += kern[dy, dx] * pad_v[dy:dy + h, dx:dx + w]
                den += kern[dy, dx] * pad_m[dy:dy + h, dx:dx + w]
        out[..., c] = num / den
    return out


@pytest.mark.parametrize("pattern", ["gbrg", "rggb"])
def test_demosaic_matches_bilinear_reference(pattern: str, rng: np.random.Generator) -> None:
    raw = rng.integers(0, 256, (24, 30)).astype(np.uint8)
    ours = demosaic(raw, pattern).astype(np.float64)
    ref = _bilinear_reference(raw, pattern)
    np.testing.assert_allclose(ours[2:-2, 2:-2], ref[2:-2, 2:-2], atol=1.0)
    # a smooth colour image survives mosaic + demosaic
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (40, 40, 3)).astype(np.float32), (0, 0), 5)
    smooth = cv2.normalize(smooth, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    back = demosaic(_mosaic(smooth, pattern), pattern)
    assert np.abs(back[3:-3, 3:-3].astype(int) - smooth[3:-3, 3:-3]).mean() < 2.0
    # the wrong pattern swaps red and blue
    wrong = demosaic(_mosaic(smooth, pattern), "bggr" if pattern == "rggb" else "grbg")
    assert np.abs(wrong[3:-3, 3:-3].astype(int) - smooth[3:-3, 3:-3]).mean() > 5.0


def test_demosaic_bad_input() -> None:
    with pytest.raises(TypeError):
        demosaic(np.zeros((4, 4), np.float32))
    with pytest.raises(GanlocValueError, match="pattern"):
        demosaic(np.zeros((4, 4), np.uint8), "xyz")


def _xyzrpy_from_matrix(t: np.ndarray) -> np.ndarray:
    r = t[:3, :3]
    return np.array([t[0, 3], t[1, 3], t[2, 3], np.arctan2(r[2, 1], r[2, 2]),
                     -np.arcsin(r[2, 0]), np.arctan2(r[1, 0], r[0, 0])])


def _truth(t_us: np.ndarray, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Vehicle moving north-east at 10 m/s with yaw turning at 0.1 rad/s (NED, metres)."""
    s = (t_us - T0) / 1e6
    v = np.stack([5_735_000 + offset[0] + 7 * s, 620_000 + offset[1] + 7 * s, -100 + 0 * s,
                  0 * s, 0 * s, 0.3 + 0.1 * s], 1)
    return se3_from_xyzrpy(v)


def _write_run(root: Path, img_times: np.ndarray, ins_times: np.ndarray,
               offset: tuple[float, float] = (0.0, 0.0), rng: np.random.Generator | None = None
               ) -> Path:
    rng = rng or np.random.default_rng(0)
    (root / "stereo" / "centre").mkdir(parents=True)
    (root / "gps").mkdir()
    (root / "vo").mkdir()
    for t in img_times:
        cv2.imwrite(str(root / "stereo" / "centre" / f"{t}.png"),
                    rng.integers(0, 256, (8, 10)).astype(np.uint8))
    (root / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in img_times))
    tr = _truth(ins_times, offset)
    lines = [",".join(INS_COLUMNS)]
    for t, m in zip(ins_times, tr):
        x = [float(v) for v in _xyzrpy_from_matrix(m)]
        lines.append(f"{t},INS_SOLUTION_GOOD,51.76,-1.26,114.7,{x[0]!r},{x[1]!r},{x[2]!r},30U,"
                     f"7.0,7.0,0.0,{x[3]!r},{x[4]!r},{x[5]!r}")
    (root / "gps" / "ins.csv").write_text("\n".join(lines) + "\n")
    lines = [",".join(VO_COLUMNS)]
    for k in range(1, len(ins_times)):
        rel = invert_se3(tr[k - 1]) @ tr[k]
        x = [float(v) for v in _xyzrpy_from_matrix(rel)]
        lines.append(",".join([str(ins_times[k]), str(ins_times[k - 1])] + [repr(v) for v in x]))
    (root / "vo" / "vo.csv").write_text("\n".join(lines) + "\n")
    return root


def test_ins_interpolation_at_image_times(tmp_path: Path) -> None:
    ins_t = T0 + np.arange(0, 2_000_001, 20_000, dtype=np.int64)      # 50 Hz, 2 s
    img_t = T0 + 12_345 + np.arange(0, 1_900_000, 62_500, dtype=np.int64)  # 16 Hz
    run = _write_run(tmp_path / "2015-02-20-16-34-06", img_t, ins_t)
    r = load_robotcar([run])
    assert r.conditions == ("2015-02-20-16-34-06",) and r.gt_mode == "position"
    np.testing.assert_array_equal(r.timestamps(r.conditions[0]), img_t)
    got = matrix_from_pose(r.poses(r.conditions[0]))
    optical = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    exp = _truth(img_t) @ optical          # rotation about one axis at constant rate: exact
    np.testing.assert_allclose(got[:, :3, 3], exp[:, :3, 3], atol=1e-6)
    np.testing.assert_allclose(got[:, :3, :3], exp[:, :3, :3], atol=1e-9)
    img = r.load_image(r.conditions[0], 0)
    assert img.shape == (8, 10, 3)   # demosaiced on load


def test_vo_chain_matches_relative_truth(tmp_path: Path) -> None:
    ins_t = T0 + np.arange(0, 1_000_001, 62_500, dtype=np.int64)
    run = _write_run(tmp_path / "run", ins_t[1:-1], ins_t)
    times, tr = read_vo_csv(run / "vo" / "vo.csv")
    np.testing.assert_array_equal(times, ins_t)
    truth = _truth(ins_t)
    np.testing.assert_allclose(tr, invert_se3(truth[0]) @ truth, atol=1e-6)
    r = load_robotcar([run], pose_source="vo")
    np.testing.assert_allclose(r.positions("run")[0], (invert_se3(truth[0]) @ truth[1])[:3, 3],
                               atol=1e-6)


def test_out_of_range_images_rejected(tmp_path: Path) -> None:
    ins_t = T0 + np.arange(0, 1_000_001, 20_000, dtype=np.int64)
    img_t = T0 + np.array([-50_000, 100_000, 500_000, 1_200_000], dtype=np.int64)
    run = _write_run(tmp_path / "run", img_t, ins_t)
    r = load_robotcar([run])
    np.testing.assert_array_equal(r.timestamps("run"), img_t[1:3])
    assert r.meta["runs"]["run"]["dropped_out_of_range"] == 2
    with pytest.raises(DatasetError, match=r"ins.csv: 2 image timestamp\(s\).*outside the pose"):
        load_robotcar([run], out_of_range="error")


def test_malformed_ins_csv(tmp_path: Path) -> None:
    ins_t = T0 + np.arange(0, 200_001, 20_000, dtype=np.int64)
    run = _write_run(tmp_path / "run", ins_t[2:4], ins_t)
    p = run / "gps" / "ins.csv"
    lines = p.read_text().splitlines()
    lines[4] = lines[4].replace(",30U,", ",")
    p.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"ins.csv, line 5: 14 columns"):
        read_ins_csv(p)
    lines[4] = lines[3]
    p.write_text("\n".join(lines))
    with pytest.raises(DatasetError, match=r"ins.csv, line 5: timestamp .* not after"):
        read_ins_csv(p)
    p.write_text("timestamp,northing\n1,2\n")
    with pytest.raises(DatasetError, match="line 1: header lacks"):
        read_ins_csv(p)


def test_cross_run_alignment(tmp_path: Path) -> None:
    nn = pytest.importorskip("sklearn.neighbors")
    ins_t = T0 + np.arange(0, 4_000_001, 20_000, dtype=np.int64)
    feb = _write_run(tmp_path / "feb", T0 + np.arange(0, 3_000_000, 250_000), ins_t)
    # May: 1.5 m to the side, starting 10 m further along, running 10 m past February's end
    may = _write_run(tmp_path / "may", T0 + np.arange(0, 3_000_000, 250_000), ins_t,
                     offset=(7.07 + 1.06, 7.07 - 1.06))
    r = load_robotcar([feb, may], names=["february", "may"], align_distance=3.0, tolerance=5.0)
    ref = r.positions("february")
    raw = load_robotcar([feb, may], names=["february", "may"])
    pos = raw.positions("may")
    # equal frame counts do not make independent runs index-aligned
    assert raw.n_images("may") == raw.n_images("february") and not raw.aligned
    d, j = nn.NearestNeighbors(n_neighbors=1).fit(ref).kneighbors(pos)
    ok = d[:, 0] <= 3.0
    assert 0 < ok.sum() < len(pos)
    assert r.n_images("may") == ok.sum() and r.n_images("february") == len(ref)
    np.testing.assert_array_equal(r.places("may"), j[ok, 0])
    assert r.meta["alignment"]["may"]["dropped"] == int((~ok).sum())
    gt = r.ground_truth("may", "february")
    assert all(p in g for p, g in zip(r.places("may"), gt))
    assert r.roles == {"database": "february", "query": "may"}
    with pytest.raises(GanlocValueError, match="VO poses"):
        load_robotcar([feb, may], pose_source="vo", align_distance=3.0)
    with pytest.raises(DatasetError, match="no frame of 'may'"):
        align_route(raw, "february", 0.01)


def test_load_route_dispatch(tmp_path: Path) -> None:
    from ganloc.data import load_route

    ins_t = T0 + np.arange(0, 1_000_001, 20_000, dtype=np.int64)
    _write_run(tmp_path / "runs" / "a", T0 + np.arange(0, 900_000, 100_000), ins_t)
    _write_run(tmp_path / "runs" / "b", T0 + np.arange(0, 900_000, 100_000), ins_t)
    r = load_route("robotcar", tmp_path / "runs")
    assert r.conditions == ("a", "b")
    r1 = load_route("robotcar", tmp_path / "runs", run_dirs=["b"])
    assert r1.conditions == ("b",)
    with pytest.raises(GanlocValueError, match="unknown dataset kind"):
        load_route("kitti360", tmp_path)


def test_extrinsics_applied_as_in_the_sdk(tmp_path: Path) -> None:
    """camera-to-world = T_world_ins @ inv(G_camera_vehicle @ G_vehicle_ins) @ optical axes."""
    ins_t = T0 + np.arange(0, 1_000_001, 20_000, dtype=np.int64)
    img_t = T0 + np.arange(100_000, 900_000, 200_000, dtype=np.int64)
    run = _write_run(tmp_path / "run", img_t, ins_t)
    ext = tmp_path / "extrinsics"
    ext.mkdir()
    cam = np.array([1.7, 0.1, -1.2, 0.0, 0.05, 0.02])
    ins = np.array([-0.3, 0.0, -0.5, 0.0, 0.0, 3.14159])
    (ext / "stereo.txt").write_text(" ".join(map(str, cam)) + "\n")
    (ext / "ins.txt").write_text(" ".join(map(str, ins)) + "\n")
    r = load_robotcar([run], extrinsics_dir=ext)
    optical = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1.0]])
    g = se3_from_xyzrpy(cam) @ se3_from_xyzrpy(ins)
    exp = _truth(img_t) @ np.linalg.inv(g) @ optical
    np.testing.assert_allclose(matrix_from_pose(r.poses("run")), exp, atol=1e-6)
    (ext / "ins.txt").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match=r"ins.txt, line 1: expected 'x y z roll pitch yaw'"):
        load_robotcar([run], extrinsics_dir=ext)
