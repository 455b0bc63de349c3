"""``ganloc extract --method netvlad``: descriptors of a folder; bad weights write nothing."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
from cli_helpers import tiny_netvlad_weights
from ganloc.data import load_folder
from ganloc.models.netvlad_weights import load_netvlad


def test_extract_netvlad(tmp_path, rng):
    folder = tmp_path / "imgs" / "cond"
    folder.mkdir(parents=True)
    for i in range(5):
        cv2.imwrite(str(folder / f"{i:03d}.png"), rng.integers(0, 255, (40, 48, 3), np.uint8))
    w = tiny_netvlad_weights(tmp_path / "Tiny.pth.tar", epoch=1)
    out = tmp_path / "d.npy"
    r = subprocess.run([sys.executable, "-m", "ganloc", "extract", "--method", "netvlad",
                        "--checkpoint", str(w), "--images", str(folder), "--out", str(out),
                        "--image-size", "32"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "NetVLAD (Tiny weights)" in r.stdout
    d = np.load(out)
    imgs = load_folder(folder.parent, ["cond"]).load_images("cond")
    ref = load_netvlad(w).describe(imgs, image_size=(32, 32))
    assert d.dtype == np.float32 and d.shape == (5, 96)
    np.testing.assert_allclose(d, ref, atol=1e-6)

    bad = tmp_path / "bad.pth"
    bad.write_bytes(w.read_bytes()[:100])
    out2 = tmp_path / "e.npy"
    r = subprocess.run([sys.executable, "-m", "ganloc", "extract", "--method", "netvlad",
                        "--checkpoint", str(bad), "--images", str(folder), "--out", str(out2)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "truncated" in r.stderr
    assert not out2.exists() and not list(tmp_path.glob(".e.npy*"))
