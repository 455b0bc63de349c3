"""``ganloc extract`` on real-world folders (issue 26.9): images of several sizes, and files
that are not images (an unrelated ``poses.csv``, a ``route.json``) in the folder or its parent.
In-process via ganloc.cli.main."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from cli_helpers import run_cli, tiny_netvlad_weights
from ganloc.data.images import read_rgb
from ganloc.features import FeatureExtractor
from ganloc.models import define_G, load_generator
from ganloc.models.netvlad_weights import load_netvlad

torch.set_num_threads(1)

SIZES = [(32, 32), (40, 48), (32, 32), (24, 36)]  # (H, W) of images 000 .. 003


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, list[str]]:
    return run_cli(capsys, *args, ignore=("features:", "netvlad:", "["))


@pytest.fixture(autouse=True)
def _fresh_log_handler(monkeypatch: pytest.MonkeyPatch) -> None:
    """main() adds its stderr handler once; give each test its own (on its captured stderr)."""
    from ganloc._logging import logger

    monkeypatch.setattr(logger, "handlers", [])


def _make_folder(root: Path, sizes: list[tuple[int, int]], extras: tuple[str, ...]) -> Path:
    """Images of ``sizes``, with files that have nothing to do with them (``extras``):
    ``"poses"`` a poses.csv of another format in the folder, ``"parent"`` a ganloc poses.csv
    of other images and a broken route.json in its parent."""
    rng = np.random.default_rng(0)
    imgs = root / "photos" / "trip"
    imgs.mkdir(parents=True)
    for i, hw in enumerate(sizes):
        cv2.imwrite(str(imgs / f"{i:03d}.png"), rng.integers(0, 256, (*hw, 3), np.uint8))
    if "poses" in extras:
        (imgs / "poses.csv").write_text("timestamp,lat,lon\n1,2,3\n")  # not ganloc's header
    if "parent" in extras:
        (imgs.parent / "poses.csv").write_text("name,x,y,z,qw,qx,qy,qz\n"
                                               "other.png,0,0,0,0,0,0,0\n")
        (imgs.parent / "route.json").write_text("{not json")
    return imgs


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    return _make_folder(tmp_path, SIZES, ("poses", "parent"))


def _files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.png"))


@pytest.mark.parametrize(("sizes", "extras"), [
    (SIZES, ()),                   # was "... has shape (40, 48, 3), expected ... (pass size=)"
    ([(32, 32)] * 4, ("poses",)),  # was "header 'timestamp,lat,lon' is not ..."
    ([(32, 32)] * 4, ("parent",)),  # was "route.json: invalid JSON"
])
def test_extract_fused_folder(tmp_path: Path, capsys: Any, sizes: list[tuple[int, int]],
                              extras: tuple[str, ...]) -> None:
    folder = _make_folder(tmp_path, sizes, extras)
    torch.manual_seed(0)
    ckpt = tmp_path / "latest_net_G_A.pth"
    torch.save(define_G(ngf=4, n_blocks=1).state_dict(), ckpt)
    out = tmp_path / "maps.npy"
    rc, stdout, err = _run(capsys, "extract", "--checkpoint", str(ckpt), "--images", str(folder),
                           "--out", str(out), "--image-size", "32", "--out-size", "8",
                           "--device", "cpu")
    assert rc == 0, err
    assert stdout.startswith(f"{out}: 4 fused conv3 maps of (8, 8)")
    noted = any("3 sizes" in ln and "32 x 32" in ln for ln in err)
    assert noted == (sizes == SIZES), err  # the note on mixed sizes, only then
    got = np.load(out)
    fx = FeatureExtractor(load_generator(ckpt), layers=("conv3",), out_size=8, image_size=32,
                          device="cpu")
    for i, f in enumerate(_files(folder)):  # each image on its own
        np.testing.assert_allclose(got[i], fx.extract(read_rgb(f))["conv3"][0], atol=1e-5)


def test_extract_netvlad_mixed_sizes(folder: Path, tmp_path: Path, capsys: Any) -> None:
    w = tiny_netvlad_weights(tmp_path / "Tiny.pth")
    out = tmp_path / "d.npy"
    rc, stdout, err = _run(capsys, "extract", "--method", "netvlad", "--checkpoint", str(w),
                           "--images", str(folder), "--out", str(out), "--image-size", "32",
                           "--device", "cpu")
    assert rc == 0, err
    d = np.load(out)
    assert d.shape == (4, 96) and d.dtype == np.float32
    m = load_netvlad(w)
    for i, f in enumerate(_files(folder)):
        ref = m.describe(read_rgb(f)[None], image_size=(32, 32))[0]
        np.testing.assert_allclose(d[i], ref, atol=1e-6)


def test_extract_folder_without_images(tmp_path: Path, capsys: Any) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "poses.csv").write_text("name,x,y,z,qw,qx,qy,qz\n")
    w = tiny_netvlad_weights(tmp_path / "Tiny.pth")
    rc, _, err = _run(capsys, "extract", "--method", "netvlad", "--checkpoint", str(w),
                      "--images", str(empty), "--out", str(tmp_path / "d.npy"))
    assert rc == 2 and len(err) == 1 and "no image files" in err[0] and str(empty) in err[0], err
    assert not (tmp_path / "d.npy").exists()


@pytest.mark.parametrize("method", ["fused", "netvlad"])
def test_extract_stride0_weights_one_line(tmp_path: Path, capsys: Any, method: str) -> None:
    """Issue 26.3: the few-KB files that claimed 720 GB / 4 GB, one line through the CLI."""
    folder = _make_folder(tmp_path, [(32, 32)], ())
    w = tmp_path / "hostile.pth"
    if method == "fused":
        torch.save({"model.1.weight": torch.zeros(1).expand(100000, 3, 7, 7),
                    "model.17.weight": torch.zeros(1).expand(3, 100000, 7, 7)}, w)
    else:
        sd = torch.load(tiny_netvlad_weights(tmp_path / "Tiny.pth"))["state_dict"]
        sd["pool.centroids"] = torch.zeros(1).expand(2_000_000, 32)
        sd["pool.conv.weight"] = torch.zeros(1).expand(2_000_000, 32, 1, 1)
        torch.save({"state_dict": sd}, w)
    out = tmp_path / "o.npy"
    rc, _, err = _run(capsys, "extract", "--method", method, "--checkpoint", str(w),
                      "--images", str(folder), "--out", str(out), "--image-size", "32")
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("ganloc: error: ") and "hostile.pth" in err[0], err
    assert "storage" in err[0] and not out.exists()
