"""Route abstraction, plain-folder layout, ground truth and the torch view."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from ganloc.data import (
    DatasetError,
    DatasetNotFoundError,
    Route,
    load_folder,
    read_poses_csv,
    save_folder,
    write_poses_csv,
)
from ganloc.exceptions import GanlocValueError
from hypothesis import given, settings
from hypothesis import strategies as st


def _write_images(folder: Path, n: int, rng: np.random.Generator, size: tuple[int, int] = (12, 16),
                  value: int | None = None) -> list[np.ndarray]:
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(n):
        img = (rng.integers(0, 256, size + (3,)) if value is None
               else np.full(size + (3,), value)).astype(np.uint8)
        cv2.imwrite(str(folder / f"frame{i}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out.append(img)
    return out


def _poses(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return np.concatenate([np.cumsum(rng.normal(size=(n, 3)), 0), q], 1)


@pytest.fixture
def folder_route(tmp_path: Path,
                 rng: np.random.Generator) -> tuple[Path, dict[str, list[np.ndarray]]]:
    imgs = {}
    for c in ("summer", "winter"):
        imgs[c] = _write_images(tmp_path / "ds" / c, 12, rng)
    return tmp_path / "ds", imgs


def test_load_folder_images_and_natural_order(folder_route: tuple[Path, dict]) -> None:
    root, imgs = folder_route
    r = load_folder(root)
    assert r.conditions == ("summer", "winter")
    # natural order: frame2 before frame10
    assert [p.name for p in r.images["summer"]][:3] == ["frame0.png", "frame1.png", "frame2.png"]
    assert r.images["summer"][10].name == "frame10.png"
    np.testing.assert_array_equal(r.load_image("winter", 10), imgs["winter"][10])
    x = r.load_images("summer", [0, 3])
    assert x.shape == (2, 12, 16, 3) and x.dtype == np.uint8
    np.testing.assert_array_equal(x[1], imgs["summer"][3])
    g = r.load_images("summer", size=(6, 8), gray=True)
    assert g.shape == (12, 6, 8)
    ref = cv2.cvtColor(cv2.resize(imgs["summer"][0], (8, 6), interpolation=cv2.INTER_AREA),
                       cv2.COLOR_RGB2GRAY)
    np.testing.assert_array_equal(g[0], ref)
    assert r.aligned and not r.has_poses and r.gt_mode == "place"


def test_ground_truth_place_mode_matches_bruteforce(folder_route: tuple[Path, dict]) -> None:
    r = load_folder(folder_route[0], tolerance=2)
    qi, di = [0, 5, 11], list(range(2, 12))
    lists = r.ground_truth("winter", "summer", query_indices=qi, db_indices=di)
    for k, q in enumerate(qi):
        expect = [j for j, d in enumerate(di) if abs(d - q) <= 2]
        assert lists[k].tolist() == expect
    m = r.ground_truth_matrix("winter", "summer", 1)
    ref = np.abs(np.arange(12)[:, None] - np.arange(12)[None]) <= 1
    np.testing.assert_array_equal(m, ref)


def test_gt_from_route_agrees_with_gt_from_tolerance(folder_route: tuple[Path, dict]) -> None:
    metrics = pytest.importorskip("ganloc.evaluation.metrics")
    r = load_folder(folder_route[0], tolerance=2)
    g = metrics.gt_from_route(r, "winter", "summer")
    ref = metrics.gt_from_tolerance(12, 12, 2)
    for q in range(12):
        np.testing.assert_array_equal(g.positives(q), ref.positives(q))


def test_position_ground_truth_against_sklearn(rng: np.random.Generator, tmp_path: Path) -> None:
    nn = pytest.importorskip("sklearn.neighbors")
    a = _write_images(tmp_path / "a", 2, rng)
    paths = [tmp_path / "a" / "frame0.png"] * 30
    pos_q, pos_d = rng.uniform(0, 20, (30, 3)), rng.uniform(0, 20, (25, 3))
    r = Route("t", {"q": paths, "d": paths[:25]}, positions={"q": pos_q, "d": pos_d},
              gt_mode="position", tolerance=4.0)
    lists = r.ground_truth("q", "d")
    ref = nn.NearestNeighbors(radius=4.0).fit(pos_d).radius_neighbors(pos_q,
                                                                      return_distance=False)
    for got, exp in zip(lists, ref):
        assert got.tolist() == sorted(exp.tolist())
    assert a  # images exist


def test_poses_csv_roundtrip_and_load(folder_route: tuple[Path, dict],
                                      rng: np.random.Generator) -> None:
    root, _ = folder_route
    poses = {}
    for c in ("summer", "winter"):
        names = [f"frame{i}.png" for i in range(12)]
        poses[c] = _poses(12, rng)
        write_poses_csv(root / c / "poses.csv", names, poses[c])
    r = load_folder(root)
    assert r.has_poses
    np.testing.assert_allclose(r.poses("winter"), poses["winter"], rtol=0, atol=1e-15)
    assert read_poses_csv(root / "summer" / "poses.csv")["frame3.png"][0] == poses["summer"][3, 0]


@pytest.mark.parametrize("body,match", [
    ("name,x,y\nframe0.png,1,2\n", "line 1: header"),
    ("name,x,y,z,qw,qx,qy,qz\nframe0.png,1,2,3,1,0,0\n", "line 2: 7 columns"),
    ("name,x,y,z,qw,qx,qy,qz\nframe0.png,1,2,3,1,0,0,0\nframe1.png,a,2,3,1,0,0,0\n",
     "line 3: non-numeric"),
    ("name,x,y,z,qw,qx,qy,qz\nframe0.png,1,2,3,0,0,0,0\n", "line 2: zero-norm"),
    ("name,x,y,z,qw,qx,qy,qz\nframe0.png,1,nan,3,1,0,0,0\n", "line 2: NaN"),
    ("name,x,y,z,qw,qx,qy,qz\nframe0.png,1,2,3,1,0,0,0\nframe0.png,1,2,3,1,0,0,0\n",
     "line 3: duplicated"),
])
def test_malformed_poses_csv_names_file_and_line(folder_route: tuple[Path, dict], body: str,
                                                 match: str) -> None:
    root, _ = folder_route
    (root / "summer" / "poses.csv").write_text(body)
    with pytest.raises(DatasetError, match=match) as e:
        load_folder(root)
    assert "poses.csv" in str(e.value)


def test_image_without_pose_row(folder_route: tuple[Path, dict], rng: np.random.Generator) -> None:
    root, _ = folder_route
    write_poses_csv(root / "summer" / "poses.csv", ["frame0.png"], _poses(1, rng))
    with pytest.raises(DatasetError, match="no pose row for image .*frame1.png"):
        load_folder(root)


def test_missing_and_mismatched_folders(folder_route: tuple[Path, dict], tmp_path: Path,
                                        rng: np.random.Generator) -> None:
    root, _ = folder_route
    with pytest.raises(DatasetNotFoundError, match="dataset root not found"):
        load_folder(tmp_path / "nope")
    with pytest.raises(DatasetNotFoundError, match="condition folder not found.*autumn"):
        load_folder(root, ["summer", "autumn"])
    assert isinstance(DatasetNotFoundError("x"), FileNotFoundError)
    (root / "summer" / "frame0.png").unlink()
    with pytest.raises(DatasetError, match="different image counts"):
        load_folder(root)


def test_truncated_image_names_file(folder_route: tuple[Path, dict]) -> None:
    root, _ = folder_route
    p = root / "summer" / "frame4.png"
    p.write_bytes(p.read_bytes()[:40])
    r = load_folder(root)
    with pytest.raises(DatasetError, match="frame4.png"):
        r.load_images("summer")


def test_filter_dark_keeps_correspondence(tmp_path: Path, rng: np.random.Generator) -> None:
    for c in ("a", "b"):
        (tmp_path / c).mkdir()
        for i in range(6):
            v = 2 if (c == "a" and i == 1) or (c == "b" and i == 4) else 120
            img = np.full((4, 4, 3), v, np.uint8)
            cv2.imwrite(str(tmp_path / c / f"{i}.png"), img)
    r = load_folder(tmp_path).filter_dark(5)
    assert r.n_images("a") == r.n_images("b") == 4
    assert r.places("a").tolist() == [0, 2, 3, 5] and r.aligned
    assert r.meta["dark_filter"]["removed"] == {"a": 2, "b": 2}
    assert r.ground_truth("b", "a", 0)[1].tolist() == [1]


def test_route_validation_errors(tmp_path: Path) -> None:
    p = [tmp_path / "x.png"]
    with pytest.raises(DatasetError, match="no images"):
        Route("r", {"a": []})
    with pytest.raises(DatasetError, match=r"poses\['a'\] has shape"):
        Route("r", {"a": p}, poses={"a": np.zeros((2, 7))})
    with pytest.raises(DatasetError, match="NaN"):
        Route("r", {"a": p}, poses={"a": np.full((1, 7), np.nan)})
    with pytest.raises(DatasetError, match="zero quaternion"):
        Route("r", {"a": p}, poses={"a": np.zeros((1, 7))})
    r = Route("r", {"a": p, "b": p + p})
    assert r.gt_mode == "none"
    with pytest.raises(DatasetError, match="no ground truth"):
        r.ground_truth("a", "b")
    with pytest.raises(DatasetError, match="no place ids"):
        r.places("a")
    with pytest.raises(DatasetError, match="no 6-DoF poses"):
        r.poses("a")
    with pytest.raises(GanlocValueError, match="not in route"):
        r.n_images("c")
    with pytest.raises(TypeError):
        r.load_images("a", size="big")  # type: ignore[arg-type]


def test_save_folder_roundtrip_and_atomicity(folder_route: tuple[Path, dict], tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    r = load_folder(folder_route[0], tolerance=3)
    out = save_folder(r, tmp_path / "copy", size=8)
    assert out.conditions == r.conditions and out.tolerance == 3
    assert out.load_image("summer", 0).shape == (8, 8, 3)
    assert json.loads((tmp_path / "copy" / "route.json").read_text())["tolerance"] == 3
    with pytest.raises(FileExistsError):
        save_folder(r, tmp_path / "copy")
    # a failure midway leaves nothing behind
    calls = {"n": 0}
    real = cv2.imwrite

    def flaky(path: str, img: np.ndarray, *a: object) -> bool:
        calls["n"] += 1
        if calls["n"] > 5:
            raise OSError("disk full")
        return real(path, img, *a)

    monkeypatch.setattr(cv2, "imwrite", flaky)
    with pytest.raises(OSError, match="disk full"):
        save_folder(r, tmp_path / "broken")
    assert not (tmp_path / "broken").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".broken")]


def test_torch_dataset(folder_route: tuple[Path, dict], rng: np.random.Generator) -> None:
    torch = pytest.importorskip("torch")
    root, imgs = folder_route
    for c in ("summer", "winter"):
        write_poses_csv(root / c / "poses.csv", [f"frame{i}.png" for i in range(12)],
                        _poses(12, rng))
    r = load_folder(root)
    ds = r.torch_dataset(["winter"], value_range=(-1, 1))
    assert len(ds) == 12
    item = ds[3]
    assert item["image"].shape == (3, 12, 16) and item["image"].dtype == torch.float32
    exp = torch.from_numpy(imgs["winter"][3].astype(np.float32) / 127.5 - 1).permute(2, 0, 1)
    torch.testing.assert_close(item["image"], exp)
    assert item["condition"] == 1 and item["index"] == 3
    torch.testing.assert_close(item["pose"], torch.from_numpy(r.poses("winter")[3]).float())
    both = r.torch_dataset(size=8)
    assert len(both) == 24 and list(both.indices_of("winter")) == list(range(12, 24))
    batch = next(iter(torch.utils.data.DataLoader(both, batch_size=5)))
    assert batch["image"].shape == (5, 3, 8, 8) and batch["pose"].shape == (5, 7)


def test_save_folder_keeps_place_ids_after_filtering(tmp_path: Path) -> None:
    for c in ("a", "b"):
        (tmp_path / "src" / c).mkdir(parents=True)
        for i in range(5):
            v = 1 if i == 2 else 100
            cv2.imwrite(str(tmp_path / "src" / c / f"{i}.png"), np.full((4, 4, 3), v, np.uint8))
    r = load_folder(tmp_path / "src", tolerance=1).filter_dark(5)
    out = save_folder(r, tmp_path / "out")
    assert out.places("a").tolist() == [0, 1, 3, 4]
    assert [g.tolist() for g in out.ground_truth("b", "a")] == \
        [g.tolist() for g in r.ground_truth("b", "a")]


def test_reader_is_public_and_picklable(folder_route: tuple[Path, dict]) -> None:
    import pickle

    r = load_folder(folder_route[0])
    reader = pickle.loads(pickle.dumps(r.reader))
    np.testing.assert_array_equal(reader(r.images["summer"][2]), r.load_image("summer", 2))
    ds = pickle.loads(pickle.dumps(r.torch_dataset(["summer"])))  # DataLoader workers
    assert len(ds) == 12


@settings(max_examples=40, deadline=None)
@given(st.lists(st.integers(0, 40), min_size=1, max_size=15),
       st.lists(st.integers(0, 40), min_size=1, max_size=15), st.integers(0, 6))
def test_place_ground_truth_property(pq: list[int], pd: list[int], tol: int) -> None:
    p = [Path("x.png")]
    r = Route("h", {"q": p * len(pq), "d": p * len(pd)},
              places={"q": np.array(pq), "d": np.array(pd)}, tolerance=tol)
    m = r.ground_truth_matrix("q", "d")
    np.testing.assert_array_equal(m, np.abs(np.array(pq)[:, None] - np.array(pd)[None]) <= tol)
