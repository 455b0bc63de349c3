"""Nordland loaders: generated fixtures in the four documented layouts, plus the real frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import ganloc
import numpy as np
import pytest
from ganloc.data import (
    DatasetError,
    DatasetNotFoundError,
    load_nordland,
    load_nordland_lists,
    load_partitioned_nordland,
    load_vprbench_nordland,
)


def _img(path: Path, value: int, rng: np.random.Generator) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    g = np.clip(value + rng.integers(-3, 4, (32, 64)), 0, 255).astype(np.uint8)
    cv2.imwrite(str(path), np.repeat(g[..., None], 3, 2))  # RGB with R=G=B, like the sample


@pytest.fixture
def seasons_root(tmp_path: Path, rng: np.random.Generator) -> Path:
    for s in ("summer", "winter", "fall"):
        for n in range(10, 130, 10):
            _img(tmp_path / s / f"images-{n:05d}.png", 2 if (s == "winter" and n == 40) else 100,
                 rng)
    return tmp_path


def test_seasons_layout(seasons_root: Path) -> None:
    r = load_nordland(seasons_root, ["summer", "winter"])
    assert r.conditions == ("summer", "winter")
    assert r.places("summer").tolist() == list(range(10, 130, 10))
    assert r.roles == {"database": "summer", "query": "winter"}
    assert "tolerance 10 frames" in r.describe()
    gt = r.ground_truth("winter", "summer")           # +/-10 frames = +/-1 sample here
    assert gt[0].tolist() == [0, 1] and gt[5].tolist() == [4, 5, 6]
    x = r.load_images("winter", gray=True)
    assert x.shape == (12, 32, 64)
    r2 = load_nordland(seasons_root, ["summer", "winter", "fall"], dark_threshold=5,
                       database="winter", query="fall")
    assert 40 not in r2.places("fall").tolist() and r2.n_images("summer") == 11
    assert r2.meta["dark_filter"]["removed"]["summer"] == 1
    assert r2.roles == {"database": "winter", "query": "fall"}
    r3 = load_nordland(seasons_root, ["summer"], frames=[20, 30])
    assert [p.name for p in r3.images["summer"]] == ["images-00020.png", "images-00030.png"]


def test_seasons_mismatch_and_missing(seasons_root: Path) -> None:
    (seasons_root / "winter" / "images-00070.png").unlink()
    with pytest.raises(DatasetError, match="'summer' has 1 frame.*images-00070.png"):
        load_nordland(seasons_root, ["summer", "winter"])
    r = load_nordland(seasons_root, ["summer", "winter"], on_mismatch="intersect")
    assert r.n_images("winter") == 11 and 70 not in r.places("summer").tolist()
    with pytest.raises(DatasetNotFoundError, match="spring"):
        load_nordland(seasons_root, ["summer", "spring"])
    with pytest.raises(DatasetError, match="not present"):
        load_nordland(seasons_root, ["summer", "fall"], frames=[15])
    with pytest.raises(ganloc.GanlocValueError, match="query"):
        load_nordland(seasons_root, ["summer", "fall"], query="winter")


def test_partitioned_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    base = tmp_path / "Partitioned_Nordland_Dataset_lowres" / "Dataset_images" / "test"
    for s in ("summer", "winter"):
        for sec, idx in ((1, range(0, 4)), (2, range(4, 8)), (3, range(8, 12))):
            for i in idx:
                _img(base / f"{s}_images_test" / f"section{sec}" / f"{i}.png", 90, rng)
    r = load_partitioned_nordland(tmp_path)
    assert r.n_images("winter") == 12 and r.places("summer").tolist() == list(range(12))
    assert r.tolerance == 2.0
    assert r.ground_truth("winter", "summer")[5].tolist() == [3, 4, 5, 6, 7]
    r2 = load_partitioned_nordland(tmp_path, sections=[2])
    assert r2.places("winter").tolist() == [4, 5, 6, 7]
    (base / "winter_images_test" / "section3" / "9.png").unlink()
    with pytest.raises(DatasetError, match="different indices"):
        load_partitioned_nordland(tmp_path)
    with pytest.raises(DatasetNotFoundError, match="fall_images_test"):
        load_partitioned_nordland(tmp_path, ["summer", "fall"])


def test_patchnetvlad_lists(tmp_path: Path, rng: np.random.Generator) -> None:
    names = [f"images-{n:05d}.png" for n in range(202, 222)]
    for s in ("summer", "winter"):
        for n in names:
            _img(tmp_path / "nordland" / s / n, 80, rng)
    (tmp_path / "index.txt").write_text("".join(f"./nordland/summer/{n}\n" for n in names))
    (tmp_path / "query.txt").write_text("".join(f"./nordland/winter/{n}\n" for n in names))
    r = load_nordland_lists(tmp_path / "index.txt", tmp_path / "query.txt", tmp_path)
    assert r.roles == {"database": "summer", "query": "winter"} and r.tolerance == 7
    utm = np.stack([np.arange(20), np.arange(20)], 1).astype(np.int64)
    np.savez(tmp_path / "nordland.npz", utmQ=utm, utmDb=utm, posDistThr=10)
    r2 = load_nordland_lists(tmp_path / "index.txt", tmp_path / "query.txt", tmp_path,
                             gt_npz=tmp_path / "nordland.npz")
    # Euclidean radius 10 on [i, i]: |di| <= 7, the same as the default line tolerance
    assert [g.tolist() for g in r2.ground_truth("winter", "summer")] == \
        [g.tolist() for g in r.ground_truth("winter", "summer")]
    (tmp_path / "query.txt").write_text("./nordland/winter/images-09999.png\n")
    with pytest.raises(DatasetNotFoundError, match=r"query.txt, line 1: image not found"):
        load_nordland_lists(tmp_path / "index.txt", tmp_path / "query.txt", tmp_path)


def test_vprbench_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    for i in range(30):
        _img(tmp_path / "ref" / f"{i:07d}.jpg", 60, rng)
    for k in range(3):
        _img(tmp_path / "query" / f"{k:07d}.jpg", 60, rng)
    gt = np.empty(3, dtype=object)
    for k in range(3):
        gt[k] = [j for j in (10 * k - 1, 10 * k, 10 * k + 1) if j >= 0]
    np.save(tmp_path / "Nordland_gt.npy", gt, allow_pickle=True)
    np.save(tmp_path / "Nordland_dbImages.npy", np.array([f"ref/{i:07d}.jpg" for i in range(30)]))
    r = load_vprbench_nordland(tmp_path)
    assert r.gt_mode == "explicit" and r.roles == {"database": "winter", "query": "summer"}
    lists = r.ground_truth("summer", "winter")
    assert [x.tolist() for x in lists] == [[0, 1], [9, 10, 11], [19, 20, 21]]
    sub = r.ground_truth("summer", "winter", query_indices=[1], db_indices=[10, 11, 12])
    assert sub[0].tolist() == [0, 1]
    with pytest.raises(ganloc.GanlocValueError, match="tolerance"):
        r.ground_truth("summer", "winter", 3)
    gt[2] = [40]
    np.save(tmp_path / "Nordland_gt.npy", gt, allow_pickle=True)
    with pytest.raises(DatasetError, match="entry 2: index outside"):
        load_vprbench_nordland(tmp_path)


def test_real_nordland_frames(nordland_root: Path) -> None:
    frames = list(range(10, 4010, 10))  # the first 400 frames of the sample
    r = load_nordland(nordland_root, ["summer", "winter"], frames=frames)
    assert r.n_images("summer") == 400
    img = r.load_image("summer", 0)
    assert img.shape == (32, 64, 3)
    assert np.array_equal(img[..., 0], img[..., 1])      # grayscale stored as RGB
    means = r.image_means("summer")
    assert (means < 5).sum() == 17                         # the documented tunnel frames
    rf = load_nordland(nordland_root, ["summer", "winter"], frames=frames, dark_threshold=5)
    assert rf.n_images("summer") <= 400 - 17 and rf.aligned
    # raw-pixel SSIM finds many true matches summer->winter (sanity of the pairing)
    q = rf.load_images("winter", size=(32, 64), gray=True).astype(np.float32) / 255
    d = rf.load_images("summer", size=(32, 64), gray=True).astype(np.float32) / 255
    s = ganloc.score_matrix(q[:150], d[:150], window="uniform")
    gt = rf.ground_truth("winter", "summer", 10, query_indices=range(150), db_indices=range(150))
    hits = np.mean([np.argmax(s[i]) in gt[i] for i in range(150)])
    assert hits > 5 * 3 / 150      # far above chance (about 3 positives of 150)
