"""Presets and configuration files resolve to the networks they document (issue 17).

Every shipped config file and every named preset is resolved through the same path the
pipeline uses (``load_config`` -> ``gan_config`` / ``pose_config``), and the values are
compared with the paper (section IV) and the README, so a merge rule that lets one
component's sizes leak into another preset fails here.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from ganloc import presets
from ganloc.exceptions import ParameterError
from ganloc.pipeline.config import (
    dump_toml,
    gan_config,
    load_config,
    parse_override,
    pose_config,
)
from ganloc.pipeline.experiment import check_config

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

CONFIGS = sorted((Path(__file__).resolve().parents[1] / "configs").glob("*.toml"))
PAPER_CONFIGS = [p for p in CONFIGS if p.stem.endswith("-paper")]
#: A dataset folder for the configs that need one (configs/nordland-64x32.toml names none).
DATA_ROOT = ({"data": {"root": "/data/frames"}},)


def test_shipped_configs_found():
    assert {p.stem for p in PAPER_CONFIGS} == {"nordland-paper", "vkitti-paper",
                                               "robotcar-paper"}
    assert any(p.stem == "nordland-64x32" for p in CONFIGS)


def _assert_paper_gan(c):
    # Section IV-B: 9 blocks, ngf 64, 256 x 256, ~45k iterations, omega 20, no identity loss,
    # Adam 2e-4 / (0.9, 0.999) / 1e-10, batch 1.
    assert (c.ngf, c.ndf, c.n_blocks, c.image_size, c.n_iters) == (64, 64, 9, 256, 45_000)
    assert (c.lambda_cycle, c.lambda_identity) == (20.0, 0.0)
    assert (c.lr, c.beta1, c.beta2, c.eps, c.lr_policy) == (2e-4, 0.9, 0.999, 1e-10, "constant")
    assert c.batch_size == 1 and c.gan_mode == "lsgan" and c.preset == "paper"


def _assert_paper_pose(c):
    # Section IV-A: GoogLeNet, 256 x 256, Adam 1e-4, batch 75, 15,000 iterations.
    assert (c.iterations, c.batch_size, c.lr, c.input_size) == (15_000, 75, 1e-4, 256)
    assert (c.width, c.aux_heads) == (1.0, True)


@pytest.mark.parametrize("path", PAPER_CONFIGS, ids=lambda p: p.stem)
def test_paper_configs_resolve_to_the_paper_networks(path):
    cfg = load_config(path)
    _assert_paper_gan(gan_config(cfg))
    _assert_paper_pose(pose_config(cfg))
    assert cfg["features"]["image_size"] == 256 and cfg["features"]["out_size"] == 64
    assert cfg["features"]["fusion"] == "sum"  # the paper's Eq. 4


def test_paper_preset_resolves_to_the_paper_networks():
    cfg = load_config(preset="paper")
    _assert_paper_gan(gan_config(cfg))
    _assert_paper_pose(pose_config(cfg))
    assert cfg["synth"] == {**cfg["synth"], "n_frames": 400, "size": 256}


def test_cpu_demo_and_tiny_presets_as_documented():
    demo = load_config()  # the default, "cpu-demo" (README: ngf 16, 4 blocks, 128, 1,500 it)
    g = gan_config(demo)
    assert (g.ngf, g.n_blocks, g.image_size, g.load_size, g.n_iters) == (16, 4, 128, 140, 1500)
    assert demo["features"]["image_size"] == 128 and demo["synth"]["size"] == 128
    p = pose_config(demo)
    assert (p.iterations, p.batch_size, p.width, p.input_size) == (400, 32, 0.125, 64)
    tiny = load_config(preset="tiny")
    g = gan_config(tiny)
    assert (g.ngf, g.n_blocks, g.image_size, g.n_iters) == (4, 1, 32, 4)
    p = pose_config(tiny)
    assert (p.iterations, p.batch_size) == (4, 4)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_every_config_file_validates_and_is_consistent(path):
    from ganloc.features.fusion import output_sizes
    from ganloc.models.cyclegan import define_G

    cfg = load_config(path, overrides=DATA_ROOT)
    check_config(cfg)
    g = gan_config(cfg)
    f = cfg["features"]
    hw = f["image_size"] if isinstance(f["image_size"], list) else [f["image_size"]] * 2
    out = f["out_size"] if isinstance(f["out_size"], list) else [f["out_size"]] * 2
    # The features are extracted at the scale the generator was trained at ...
    assert max(hw) == g.image_size, (hw, g.image_size)
    if path in PAPER_CONFIGS:
        # ... and the paper's conv3 fused map is 64 x 64 at 256 x 256 (Table 1), the size
        # SSIM compares.
        sizes = output_sizes(define_G(ngf=g.ngf, n_blocks=g.n_blocks), (256, 256))
        assert sizes["conv3"] == (256, 64, 64)
        assert out == [64, 64]


@pytest.mark.parametrize("name", presets.names("pipeline"))
def test_every_pipeline_preset_validates(name):
    cfg = load_config(preset=name)
    check_config(cfg)
    g = gan_config(cfg)
    hw = cfg["features"]["image_size"]
    assert (max(hw) if isinstance(hw, list) else hw) == g.image_size


def test_component_presets_come_from_one_registry():
    from ganloc.evaluation import seqslam
    from ganloc.pipeline import config
    from ganloc.training import config as cg_config
    from ganloc.training import posenet

    assert cg_config.PRESETS is presets.CYCLEGAN
    assert posenet.PRESETS is presets.POSENET
    assert config.PRESETS is presets.PIPELINE
    assert sorted(seqslam.PRESETS) == sorted(presets.SEQSLAM)
    with pytest.raises(ParameterError, match="choose from"):
        presets.get("cyclegan", "nope")
    with pytest.raises(ParameterError, match="component"):
        presets.names("nope")
    # No pipeline preset hides component sizes in its free tables.
    for name, p in presets.PIPELINE.items():
        for table in ("gan", "pose"):
            assert not p.get(table, {}).get("overrides"), (name, table)


def test_cli_preset_choices_are_the_registry(capsys):
    from ganloc.cli import main

    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = capsys.readouterr().out
    for name in presets.names("pipeline"):
        assert name in text
    with pytest.raises(SystemExit) as e:
        main(["experiment", "--preset", "nope"])
    assert e.value.code == 2


# ----------------------------------------------------------------------- the merge rule
def _resolve(*layers, preset=None, path=None):
    return load_config(path, preset=preset, overrides=tuple(layers))


def test_naming_a_component_preset_drops_earlier_overrides(tmp_path):
    # The bug of issue 17: a preset's overrides leaking into another preset.
    cfg = _resolve({"gan": {"preset": "paper"}}, preset="tiny")
    _assert_paper_gan(gan_config(cfg))
    f = tmp_path / "c.toml"
    f.write_text('preset = "cpu-demo"\n[gan]\npreset = "cpu"\n[gan.overrides]\nn_iters = 7\n')
    g = gan_config(load_config(f))
    assert (g.image_size, g.ngf, g.n_blocks, g.n_iters) == (64, 16, 3, 7)  # cpu + n_iters
    # A later layer that names the preset again states the component whole.
    g = gan_config(_resolve(parse_override("gan.preset=\"cpu-demo\""), path=f))
    assert g.n_iters == 1500
    cfg = _resolve({"pose": {"preset": "paper"}}, preset="tiny")
    _assert_paper_pose(pose_config(cfg))


def test_overrides_merge_key_by_key_when_the_preset_is_not_named(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[gan]\npreset = "cpu"\n[gan.overrides]\nn_iters = 7\nngf = 8\n')
    cfg = _resolve(parse_override("gan.overrides.n_iters=9"), path=f)
    g = gan_config(cfg)
    assert (g.n_iters, g.ngf, g.image_size) == (9, 8, 64)


def test_naming_the_dataset_kind_drops_earlier_loader_options(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('[data]\nkind = "nordland"\nroot = "x"\noptions = { seasons = ["a"] }\n')
    assert load_config(f)["data"]["options"] == {"seasons": ["a"]}
    cfg = _resolve(parse_override('data.kind="folder"'), path=f)
    assert cfg["data"]["options"] == {}
    cfg = _resolve(parse_override("data.options.layout=\"x\""), path=f)
    assert cfg["data"]["options"] == {"seasons": ["a"], "layout": "x"}


def test_bad_component_values_are_one_parameter_error():
    with pytest.raises(ParameterError, match=r"gan\.overrides: n_iters"):
        check_config(_resolve(parse_override("gan.overrides.n_iters=abc")))
    with pytest.raises(ParameterError, match=r"gan\.overrides.*unknown"):
        check_config(_resolve(parse_override("gan.overrides.nope=1")))
    with pytest.raises(ParameterError, match=r"pose\.overrides"):
        check_config(_resolve(parse_override("pose.overrides.iterations=0")))
    with pytest.raises(ParameterError, match="unknown cyclegan preset"):
        check_config(_resolve(parse_override("gan.preset=\"huge\"")))


# ----------------------------------------------------------------------- config show
@pytest.mark.parametrize("source", [*[("file", p) for p in CONFIGS],
                                    *[("preset", n) for n in presets.names("pipeline")]],
                         ids=lambda s: s[1].stem if isinstance(s[1], Path) else s[1])
def test_dump_toml_round_trips(source, tmp_path):
    kind, what = source
    cfg = load_config(what, overrides=DATA_ROOT) if kind == "file" else load_config(preset=what)
    text = dump_toml(cfg)
    assert tomllib.loads(text) == cfg
    f = tmp_path / "resolved.toml"
    f.write_text(text)
    assert load_config(f) == cfg


def test_config_show_prints_the_resolved_configuration():
    path = next(p for p in PAPER_CONFIGS if p.stem == "nordland-paper")
    r = subprocess.run([sys.executable, "-m", "ganloc", "config", "show", "--config", str(path),
                        "--set", "seed=3"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    shown = tomllib.loads(r.stdout)
    assert shown == load_config(path, overrides=({"seed": 3},))
    assert "# n_blocks = 9" in r.stdout and "# image_size = 256" in r.stdout
    assert "# n_iters = 45000" in r.stdout
    r = subprocess.run([sys.executable, "-m", "ganloc", "config", "show", "--set",
                        "gan.overrides.n_iters=abc"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        "ganloc: error: config: gan.overrides: n_iters: expected an int, got str"]


# ----------------------------------------------------------------------- CPU duration
def test_paper_preset_on_cpu_warns_with_the_expected_duration(caplog):
    import numpy as np
    from ganloc.training import CycleGANConfig, CycleGANTrainer

    rng = np.random.default_rng(0)
    imgs = list(rng.integers(0, 255, (2, 40, 40, 3), dtype=np.uint8))
    paper = CycleGANTrainer(CycleGANConfig.from_preset("paper", device="cpu"), {"a": imgs}, imgs,
                            run_dir=None)
    with caplog.at_level("WARNING", logger="ganloc"):
        assert paper.warn_duration(45_000)
    (rec,) = [r for r in caplog.records if "on the CPU" in r.getMessage()]
    msg = rec.getMessage()
    assert "'paper'" in msg and "45000 iterations" in msg and "--preset cpu-demo" in msg
    assert "days" in msg or "hours" in msg
    tiny = CycleGANTrainer(CycleGANConfig.from_preset("tiny"), {"a": imgs}, imgs, run_dir=None)
    assert not tiny.warn_duration(4)


# ----------------------------------------------------------------------- the real thing
def test_train_gan_paper_preset_builds_the_paper_generator(tmp_path):
    """One iteration of ``ganloc train-gan --preset paper``: the official-size G_AB."""
    import torch
    from ganloc.models.cyclegan import count_parameters, load_generator

    r = subprocess.run(
        [sys.executable, "-m", "ganloc", "train-gan", "--preset", "paper", "--device", "cpu",
         "--runs-root", str(tmp_path), "--set", "synth.n_frames=3", "--set", "synth.size=48",
         "--set", "gan.overrides.n_iters=1", "--set", "gan.overrides.n_samples=1"],
        capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (conf_path,) = tmp_path.glob("train-gan/*/train-gan/cyclegan/config.json")
    conf = json.loads(conf_path.read_text())
    conf = conf.get("config", conf)
    assert (conf["ngf"], conf["n_blocks"], conf["image_size"], conf["preset"]) == (
        64, 9, 256, "paper")
    g = load_generator(conf_path.parent / "checkpoints" / "latest.pt")
    assert count_parameters(g) == 11_378_179  # the official 9-block ngf-64 ResnetGenerator
    with torch.no_grad():
        assert g(torch.zeros(1, 3, 256, 256)).shape == (1, 3, 256, 256)
