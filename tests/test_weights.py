"""Pretrained weights that ship with ganloc: names, digests, read-outs that fit."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from ganloc.exceptions import CheckpointError
from ganloc.localization import FusedFeatures, MapError, Readout
from ganloc.models import bundle
from ganloc.models.cyclegan import load_generator


def test_every_shipped_set_is_complete_and_fits():
    names = bundle.weight_names()
    assert "demo" in names
    for name in names:
        d = bundle.weights_dir(name)
        man = bundle.verify_bundle(name)   # every file's sha256
        assert {bundle.FILES[0], bundle.READOUT} <= set(man["files"]), name
        assert man.get("command"), f"{name}: the manifest says how to reproduce it"
        ro = Readout.from_dict(json.loads((d / bundle.READOUT).read_text()), name)
        gen = load_generator(d / bundle.FILES[0])
        feats = FusedFeatures.named(name, device="cpu")
        h, w = (ro.image_size, ro.image_size) if isinstance(ro.image_size, int) \
            else ro.image_size
        maps = feats.extract(np.zeros((2, h, w, 3), np.uint8))
        assert maps.shape[0] == 2 and np.isfinite(maps).all()
        assert feats.generator_sha256 == man["files"][bundle.FILES[0]]
        from ganloc.features.fusion import layer_names

        assert set(ro.layers) <= set(layer_names(gen)), name
        assert sum(f.stat().st_size for f in d.iterdir()) < 20 * 2**20, name


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(CheckpointError, match=r"unknown name 'nope'; ganloc ships .*'demo'"):
        bundle.weights_dir("nope")
    with pytest.raises(MapError, match=r"weights 'nope': .*unknown name"):
        FusedFeatures.named("nope")
    with pytest.raises(CheckpointError, match="unknown name"):
        bundle.weights_dir("../demo")
    assert bundle.weights_dir("bundled") == bundle.weights_dir("demo")


@pytest.fixture()
def fake_root(tmp_path, monkeypatch):
    root = tmp_path / "weights"
    shutil.copytree(bundle.BUNDLE_DIR, root / "mine")
    monkeypatch.setattr(bundle, "WEIGHTS_ROOT", root)
    return root


def test_changed_file_is_refused_naming_it(fake_root):
    assert bundle.weight_names() == ["mine"]
    FusedFeatures.named("mine", device="cpu")
    ro = fake_root / "mine" / bundle.READOUT
    ro.write_text(ro.read_text().replace('"tap": "conv"', '"tap": "norm"'))
    with pytest.raises(MapError, match=r"readout\.json is missing or differs from its sha256"):
        FusedFeatures.named("mine")
    (fake_root / "mine" / bundle.FILES[0]).unlink()
    with pytest.raises(CheckpointError, match=r"latest_net_G_A\.pth is missing"):
        bundle.verify_bundle("mine")


def test_readout_for_other_layers_than_the_generator_is_refused(fake_root):
    d = fake_root / "mine"
    ro = json.loads((d / bundle.READOUT).read_text())
    ro["layers"] = ["res9"]
    ro["weights"] = {"res9": ro["weights"][next(iter(ro["weights"]))]}
    (d / bundle.READOUT).write_text(json.dumps(ro))
    bundle.record_file(d, bundle.READOUT)   # a consistent manifest: the digest is not the issue
    with pytest.raises(MapError, match=r"readout: .*readout\.json does not fit the generator "
                                       r".*unknown layer 'res9'"):
        FusedFeatures.named("mine")
    ro["layers"], ro["weights"] = ["conv1"], {"conv1": np.ones((3, 1)).tolist()}
    (d / bundle.READOUT).write_text(json.dumps(ro))
    bundle.record_file(d, bundle.READOUT)
    with pytest.raises(MapError, match=r"does not fit the generator .*weights\['conv1'\]"):
        FusedFeatures.named("mine")


def test_extract_cli_with_named_weights(tmp_path, capsys):
    import cv2
    from ganloc.cli import main

    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i, (h, w) in enumerate([(96, 128), (128, 128), (60, 80)]):
        cv2.imwrite(str(imgs / f"{i:03d}.png"), rng.integers(0, 255, (h, w, 3), np.uint8))
    out = tmp_path / "maps.npy"
    assert main(["extract", "--weights", "demo", "--images", str(imgs), "--out", str(out)]) == 0
    maps = np.load(out)
    feats = FusedFeatures.named("demo", device="cpu")
    assert maps.shape == (3, sum(feats.readout.groups), 64, 64)
    from ganloc.data.images import read_rgb

    want = feats.extract([read_rgb(imgs / "001.png")])
    np.testing.assert_allclose(maps[1:2], want, rtol=0, atol=1e-5)
    for extra in (["--layer", "conv2"], ["--checkpoint", str(out)], []):
        args = ["extract", "--images", str(imgs), "--out", str(tmp_path / "x.npy")]
        args += ["--weights", "demo"] if extra != [] else []
        capsys.readouterr()
        assert main(args + extra) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("ganloc: error: --"), err
    assert not (tmp_path / "x.npy").exists()


_NAMED = ["--set", 'gan.weights="demo"', "--set", 'features.layer="shipped"', "--set",
          'features.fusion="fitted"', "--set", "features.image_size=128", "--set",
          "features.out_size=64"]


def test_experiment_with_named_weights_trains_nothing(tmp_path, capsys):
    from ganloc.cli import main

    rc = main(["experiment", "--preset", "tiny", "--runs-root", str(tmp_path), *_NAMED,
               "--set", "pose.enabled=false", "--set", 'experiment.methods=["ours", "ssim"]'])
    assert rc == 0, capsys.readouterr().err
    run = next((tmp_path / "experiment").iterdir())
    gan = json.loads((run / "train-gan" / "stage.json").read_text())["result"]
    assert gan["weights"]["named"] == "demo" and "n_iters" in gan["config"]
    sel = json.loads((run / "select-layer" / "stage.json").read_text())["result"]
    ro = FusedFeatures.named("demo").readout
    assert sel["readout"] == "demo" and list(sel["layers"]) == list(ro.layers)
    for ly in ro.layers:
        np.testing.assert_array_equal(np.asarray(sel["layers"][ly]["weights"], np.float32),
                                      ro.weights[ly])
    report = (run / "report.md").read_text()
    assert "Nothing was trained in this run" in report and "`demo`" in report
    assert not (run / "train-gan" / "cyclegan" / "checkpoints").exists()


@pytest.mark.parametrize("change, match", [
    (['gan.weights=""'], "features.layer = 'shipped': takes the read-out shipped with"),
    (["features.image_size=64"], "features.image_size: the read-out of gan.weights = 'demo' "
                                 "takes 128"),
])
def test_shipped_readout_must_fit_the_configuration(tmp_path, capsys, change, match):
    from ganloc.cli import main

    args = ["experiment", "--preset", "tiny", "--runs-root", str(tmp_path), *_NAMED]
    for c in change:
        args += ["--set", c]
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert not (tmp_path / "experiment").exists()


def test_other_image_sizes_are_resized_with_a_note(caplog):
    import logging

    feats = FusedFeatures.named("demo", device="cpu")
    with caplog.at_level(logging.INFO, logger="ganloc"):
        a = feats.extract(np.zeros((1, 64, 96, 3), np.uint8))
        feats.extract(np.zeros((1, 64, 96, 3), np.uint8))
    notes = [r.getMessage() for r in caplog.records if "resized" in r.getMessage()]
    assert notes == ["fused maps: images of 64 x 96 are resized to the read-out's input "
                     "128 x 128 (the size the weights were fitted at)"]
    assert a.shape[0] == 1 and np.isfinite(a).all()
