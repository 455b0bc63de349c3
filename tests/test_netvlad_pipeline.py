"""NetVLAD in the experiment: its stage, its cache key, its column, its label, bad weights."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import ganloc, last_dir
from ganloc.evaluation import metrics
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
from ganloc.models.netvlad_weights import load_netvlad, save_netvlad

BASE = ("--preset", "tiny", "--set", "pose.enabled=false",
        "--set", 'experiment.methods=["ssim", "netvlad"]')


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    return last_dir(ganloc("experiment", "--runs-root", str(root), *BASE))


def _summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


def test_route_trained_column_is_the_cosine_evaluation_of_the_saved_model(run):
    s = _summary(run)
    nv = s["netvlad"]
    assert nv["label"] == "NetVLAD (trained on route)" and nv["trained"]
    assert nv["conditions"] == ["summer", "fall", "winter", "spring"]  # the GAN's domains
    pr = s["place_recognition"]
    assert pr["labels"]["netvlad"] == "NetVLAD (trained on route)"
    pair = pr["pairs"][0]
    got = pair["results"]["netvlad"]
    # independently: the trained model.pt re-describes the evaluation images, numpy cosines
    from ganloc.data import load_folder

    model = load_netvlad(run / nv["checkpoint"])
    route = load_folder(run / "synth" / "route")
    q = model.describe(route.load_images(pair["query"]), image_size=tuple(nv["image_size"]))
    db = model.describe(route.load_images(pair["database"]),
                        image_size=tuple(nv["image_size"]))
    np.testing.assert_allclose(q, np.load(run / nv["files"][pair["query"]]), atol=1e-6)
    gt = metrics.gt_from_lists(route.ground_truth(pair["query"], pair["database"]),
                               route.n_images(pair["database"]))
    ref = metrics.evaluate(q.astype(np.float64) @ db.astype(np.float64).T, gt, ks=(1, 5))
    assert got["max_f1"] == pytest.approx(ref.max_f1, abs=1e-6)
    assert got["recall_at_k"]["1"] == pytest.approx(ref.recall_at_k[1], abs=1e-6)
    report = (run / "report.md").read_text()
    assert "NetVLAD (trained on route)" in report
    assert s["networks"]["NetVLAD (trained on route)"]["parameters"] > 0


def test_weights_file_label_and_cache_key(run, tmp_path):
    import shutil

    r2 = tmp_path / "run"
    shutil.copytree(run, r2)
    torch.manual_seed(0)
    m = NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4, whiten_dim=8))
    w = save_netvlad(tmp_path / "Mine.pt", m)
    r = ganloc("experiment", "--resume", str(r2), *BASE, "--set", f'netvlad.weights="{w}"',
               "--set", "netvlad.image_size=32")
    assert r.returncode == 0, r.stderr[-3000:]
    s = _summary(r2)
    assert "netvlad" not in s["reused_stages"] and "train-gan" in s["reused_stages"]
    assert s["netvlad"]["label"] == "NetVLAD (Mine weights)" and not s["netvlad"]["trained"]
    assert s["place_recognition"]["labels"]["netvlad"] == "NetVLAD (Mine weights)"
    d = np.load(r2 / s["netvlad"]["files"]["rain"])
    assert d.shape[1] == 8 and d.dtype == np.float32
    assert "NetVLAD (Mine weights)" in (r2 / "report.md").read_text()
    # the same weights again: reused; the file replaced: recomputed
    r = ganloc("experiment", "--resume", str(r2), *BASE, "--set", f'netvlad.weights="{w}"',
               "--set", "netvlad.image_size=32")
    assert "netvlad" in _summary(r2)["reused_stages"]
    save_netvlad(w, NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4)))
    r = ganloc("experiment", "--resume", str(r2), *BASE, "--set", f'netvlad.weights="{w}"',
               "--set", "netvlad.image_size=32")
    assert r.returncode == 0, r.stderr[-3000:]
    s = _summary(r2)
    assert "netvlad" not in s["reused_stages"] and s["netvlad"]["dim"] == 4 * 32


def test_bad_weights_fail_before_anything_is_written(tmp_path):
    gen = torch.Generator().manual_seed(0)
    good = tmp_path / "net.pth"
    torch.save({"state_dict": {"pool.centroids": torch.rand(3, 8, generator=gen)}}, good)
    data = good.read_bytes()
    bad = tmp_path / "trunc.pth"
    bad.write_bytes(data[: len(data) // 2])
    for path, msg in ((bad, "truncated"), (good, "missing tensor 'encoder.0.weight'")):
        runs = tmp_path / f"runs-{path.stem}"
        r = ganloc("experiment", "--runs-root", str(runs), *BASE,
                   "--set", f'netvlad.weights="{path}"')
        assert r.returncode == 2, r.stderr[-2000:]
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and msg in lines[0], r.stderr[-2000:]
        assert not runs.exists()


def test_weights_key_is_the_file_content(tmp_path):
    import os
    from types import SimpleNamespace

    from ganloc.exceptions import ParameterError
    from ganloc.pipeline.config import load_config, parse_override
    from ganloc.pipeline.stages import netvlad as stage

    def key(path: Path) -> dict:
        cfg = load_config(overrides=(parse_override(f'netvlad.weights="{path}"'),))
        return stage.key(SimpleNamespace(cfg=cfg, data_key=lambda part: {"part": part}))

    torch.manual_seed(0)
    w = save_netvlad(tmp_path / "a.pt", NetVLADModel(NetVLADSpec(backbone="small", width=0.25,
                                                                 clusters=4)))
    k = key(w)
    # a copy elsewhere, then touched: the same content, the same key (nothing is redone)
    copy = tmp_path / "sub" / "b.pt"
    copy.parent.mkdir()
    copy.write_bytes(w.read_bytes())
    os.utime(copy, ns=(1, 1))
    assert key(copy) == k
    # one byte changed, same size and modification time: another key (never stale)
    st = copy.stat()
    data = bytearray(copy.read_bytes())
    data[-1] ^= 1
    copy.write_bytes(bytes(data))
    os.utime(copy, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert copy.stat().st_size == st.st_size and key(copy) != k
    with pytest.raises(ParameterError, match="netvlad.weights: cannot read"):
        key(tmp_path / "absent.pt")
