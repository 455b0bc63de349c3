"""``gan.weights``: a given or bundled generator instead of training (issue 12, point 5)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from ganloc.exceptions import ParameterError
from ganloc.models.cyclegan import load_generator
from ganloc.pipeline import bundled, run_pipeline, validate
from ganloc.pipeline.config import load_config
from ganloc.utils.files import file_sha256


def _tiny(**sets: object) -> dict:
    over = [{"pose": {"enabled": False}}]
    for k, v in sets.items():
        section, key = k.split("__")
        over.append({section: {key: v}})
    return load_config(preset="tiny", overrides=tuple(over))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny run whose train-gan stage trained."""
    run = tmp_path_factory.mktemp("trained")
    cfg = _tiny()
    validate(cfg)
    run_pipeline(cfg, run, stop_after="train-gan")
    return run


def _state(path: Path) -> dict:
    return load_generator(path).state_dict()


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_the_shipped_bundle_is_the_demo_configuration() -> None:
    """The package's bundle was trained with today's demo configuration, and is intact."""
    man = bundled.load_manifest()  # every file's sha256 checked
    assert bundled.mismatch(load_config(preset="cpu-demo")) is None
    assert man["config"]["lambda_place"] > 0  # the demo's CycleGAN: with the place term
    g = load_generator(bundled.BUNDLE_DIR / bundled.FILES[0])
    assert (g.ngf, g.n_blocks) == (man["config"]["ngf"], man["config"]["n_blocks"])
    assert sum(f.stat().st_size for f in bundled.BUNDLE_DIR.iterdir()) < 20 * 2**20


def test_the_longer_pose_config_uses_the_bundle() -> None:
    """configs/demo-pose.toml: the demo's generator, only the pose stage changed."""
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "demo-pose.toml")
    assert cfg["gan"]["weights"] == "bundled" and bundled.mismatch(cfg) is None
    validate(cfg)
    demo = load_config(preset="cpu-demo")
    assert {k: v for k, v in cfg.items() if k != "pose"} == {
        **{k: v for k, v in demo.items() if k != "pose"}, "gan": cfg["gan"]}
    assert cfg["pose"]["overrides"]["iterations"] == 1200 and cfg["pose"]["augment"] == 3


def test_a_changed_configuration_does_not_match_the_bundle() -> None:
    for over in ({"seed": 1}, {"gan": {"overrides": {"n_iters": 10}}},
                 {"synth": {"n_frames": 50}}, {"gan": {"domain_a": ["summer", "fall"]}}):
        cfg = load_config(preset="cpu-demo", overrides=(over,))
        assert bundled.mismatch(cfg) is not None, over
        cfg["gan"]["weights"] = "bundled"
        with pytest.raises(ParameterError, match="gan.weights"):
            validate(cfg)
    # evaluation-only settings do not matter to the generator
    cfg = load_config(preset="cpu-demo", overrides=({"experiment": {"queries": ["fog"]}},))
    assert bundled.mismatch(cfg) is None


def test_export_and_use_a_bundle(trained: Path, tmp_path: Path,
                                 monkeypatch: pytest.MonkeyPatch) -> None:
    bundle = bundled.export_bundle(trained, tmp_path / "bundle")
    man = json.loads((bundle / "manifest.json").read_text())
    assert set(man["files"]) == set(bundled.FILES)
    assert man["identity"] == bundled.gan_identity(_tiny())
    monkeypatch.setattr(bundled, "BUNDLE_DIR", bundle)

    cfg = _tiny(gan__weights="bundled")
    validate(cfg)
    run = tmp_path / "run"
    run.mkdir()
    s = run_pipeline(cfg, run, stop_after="select-layer")
    res = json.loads((run / "train-gan" / "stage.json").read_text())["result"]
    assert res["weights"]["source"] == "bundled"
    assert not (run / "train-gan" / "cyclegan" / "checkpoints").exists()  # nothing trained
    trained_res = json.loads((trained / "train-gan" / "stage.json").read_text())["result"]
    assert _same(_state(run / res["checkpoint"]), _state(trained / trained_res["checkpoint"]))
    assert (run / res["run_dir"] / "loss_curve.png").is_file()
    assert s["networks"]["CycleGAN generator G_AB (bundled)"]["iterations"] == \
        man["config"]["n_iters"]

    # a changed bundle file is refused, naming the file
    (bundle / "translations.png").write_bytes(b"changed")
    with pytest.raises(ParameterError, match="translations.png"):
        validate(cfg)
    # so is a configuration the bundle was not trained with
    shutil.copyfile(trained / trained_res["run_dir"] / "translations.png",
                    bundle / "translations.png")
    with pytest.raises(ParameterError, match="differs in 'seed'"):
        validate(_tiny(gan__weights="bundled") | {"seed": 5})


def test_weights_from_a_file_are_keyed_by_content(trained: Path, tmp_path: Path) -> None:
    res = json.loads((trained / "train-gan" / "stage.json").read_text())["result"]
    src = trained / res["checkpoint"]
    first = tmp_path / "first.pt"
    shutil.copyfile(src, first)
    cfg = _tiny(gan__weights=str(first))
    validate(cfg)
    run = tmp_path / "run"
    run.mkdir()
    run_pipeline(cfg, run, stop_after="train-gan")
    got = json.loads((run / "train-gan" / "stage.json").read_text())["result"]
    assert got["weights"]["sha256"] == file_sha256(src)
    assert _same(_state(run / got["checkpoint"]), _state(src))

    moved = tmp_path / "elsewhere" / "first.pt"  # the same file elsewhere: reused
    moved.parent.mkdir()
    shutil.move(first, moved)
    s = run_pipeline(_tiny(gan__weights=str(moved)), run, stop_after="train-gan")
    assert "train-gan" in s["reused_stages"]


@pytest.mark.parametrize("bad", ["missing.pt", "garbage.pt", 7])
def test_bad_weights_are_refused_before_anything_is_created(tmp_path: Path, bad: object
                                                            ) -> None:
    (tmp_path / "garbage.pt").write_bytes(b"not a checkpoint")
    value = str(tmp_path / bad) if isinstance(bad, str) else bad
    with pytest.raises(ParameterError, match="gan.weights"):
        validate(_tiny(gan__weights=value))


def test_demo_uses_the_bundle_only_for_its_own_configuration() -> None:
    from ganloc.pipeline.bundled import choose_demo_weights

    cfg = load_config(preset="cpu-demo")
    note = choose_demo_weights(cfg, train=False)
    assert cfg["gan"]["weights"] == "bundled"
    assert note is not None and note.startswith("using the CycleGAN generator bundled")
    cfg = load_config(preset="cpu-demo")
    assert choose_demo_weights(cfg, train=True) is None  # ganloc demo --train
    assert cfg["gan"]["weights"] == ""
    cfg = load_config(preset="cpu-demo", overrides=({"seed": 3},))
    note = choose_demo_weights(cfg, train=False)  # another training: trained, not the bundle
    assert cfg["gan"]["weights"] == ""
    assert note is not None and note.endswith("this one differs in 'seed')")


def test_a_trained_stage_key_has_no_weights_entry(trained: Path) -> None:
    """Run directories from before ``gan.weights`` existed keep their training on resume."""
    params = json.loads((trained / "train-gan" / "stage.json").read_text())["params"]
    assert "weights" not in params["gan"] and params["gan"]["preset"] == "tiny"


def test_a_resumed_demo_keeps_the_generator_it_started_with(tmp_path: Path) -> None:
    from ganloc.pipeline.bundled import choose_demo_weights

    for started in ("", "bundled"):
        run = tmp_path / f"run-{started or 'trained'}"
        run.mkdir()
        cfg = load_config(preset="cpu-demo")
        cfg["gan"]["weights"] = started
        (run / "config.json").write_text(json.dumps(cfg))
        resumed = load_config(preset="cpu-demo")
        assert choose_demo_weights(resumed, train=False, resume=run) is None
        assert resumed["gan"]["weights"] == started
    old = tmp_path / "before-weights"  # a run from before gan.weights existed: it trained
    old.mkdir()
    cfg = load_config(preset="cpu-demo")
    del cfg["gan"]["weights"]
    (old / "config.json").write_text(json.dumps(cfg))
    resumed = load_config(preset="cpu-demo")
    assert choose_demo_weights(resumed, train=False, resume=old) is None
    assert resumed["gan"]["weights"] == ""
