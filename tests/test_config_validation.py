"""Every setting is validated when the configuration is loaded, by the stage that owns it.

Each bad value goes through ``ganloc config show`` and ``ganloc experiment`` (in process):
exit status 2, one ``ganloc: error:`` line naming the setting, no run directory, no stage
run (the pipeline itself is replaced by a tripwire, so a missed check fails at once instead
of training).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from cli_helpers import run_cli
from ganloc.exceptions import ParameterError

torch.set_num_threads(1)

#: (--set value, a fragment of the one-line error)
BAD = [
    # found only after synth / train-gan / select-layer / netvlad / match / pose before
    ("synth.jitter=inf", "synth.jitter"),
    ("data.max_frames=-1", "data.max_frames"),
    ('gan.overrides.device="quantum"', "gan.overrides.device: 'quantum'"),
    ('features.layer="nope"', "features.layer"),
    ('features.tap="x"', "features.tap"),
    ("features.combine=0", "features.combine"),
    ("features.n_maps=[]", "features.n_maps"),
    ('features.fusion="x"', "features.fusion"),
    ("features.image_size=[3,3]", "features.image_size"),
    ("data.tolerance=nan", "data.tolerance"),
    ("data.tolerance=1e300", "data.tolerance"),
    ("netvlad.image_size=[8,8]", "netvlad.image_size: [8, 8] is smaller than the stride"),
    ("experiment.ks=[0,-1]", "experiment.ks"),
    ('experiment.seqslam_preset="x"', "experiment.seqslam_preset"),
    ("experiment.raw_size=[0,0]", "experiment.raw_size"),
    ("features.out_size=8", "features.out_size"),  # found by the 11 x 11 SSIM window
    ("pose.augment=-1", "pose.augment"),
    ('pose.methods=["x"]', "pose.methods: unknown 'x'"),
    ('pose.baselines=["x"]', "pose.baselines: unknown 'x'"),
    # silently ignored or a Python message before
    ('preset="paper"', "'preset' cannot be overridden"),
    ("data.options.foo=1", "data.options"),
    ("data.eval_range=[0.0]", "data.eval_range"),
    ("experiment.queries=[1,2]", "experiment.queries"),
    ('gan.domain_b="summer"', "gan.domain_b: 'summer' is also in gan.domain_a"),
    ("experiment.ks=[100000000000000000000]", "experiment.ks"),
    # tracebacks after the run directory existed
    ("gan.overrides.ngf=1000000", "ngf: must be <= 1024"),
    ('device="meta"', "device: 'meta' is not a device ganloc runs on"),
]


@pytest.fixture(scope="module")
def vgg_weights(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A ganloc NetVLAD file with a VGG16 backbone (stride 16), tiny width."""
    from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
    from ganloc.models.netvlad_weights import save_netvlad

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("nv") / "vgg.pt"
    save_netvlad(path, NetVLADModel(NetVLADSpec(backbone="vgg16", width=0.0625, clusters=2)))
    return path


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, list[str]]:
    rc, _, err = run_cli(capsys, *args)
    return rc, err


@pytest.fixture
def no_pipeline(monkeypatch: pytest.MonkeyPatch) -> None:
    import ganloc.pipeline as pipeline

    def tripwire(*a: Any, **k: Any) -> None:
        raise AssertionError("the pipeline started: the bad value was not caught up front")

    monkeypatch.setattr(pipeline, "run_pipeline", tripwire)


@pytest.mark.parametrize("command", ["config show", "experiment"])
@pytest.mark.parametrize(("value", "fragment"), BAD, ids=[v for v, _ in BAD])
def test_bad_setting_is_one_line_before_anything(value: str, fragment: str, command: str,
                                                 tmp_path: Path, vgg_weights: Path,
                                                 capsys: pytest.CaptureFixture[str],
                                                 no_pipeline: None) -> None:
    sets = ["--set", value]
    if value.startswith("netvlad.image_size"):
        sets += ["--set", f'netvlad.weights="{vgg_weights}"']
    runs = tmp_path / "runs"
    args = [*command.split(), "--preset", "tiny", *sets]
    if command == "experiment":
        args += ["--runs-root", str(runs)]
    rc, err = _run(capsys, *args)
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("ganloc: error: "), err
    assert fragment in err[0], err[0]
    assert not runs.exists()


def test_good_settings_pass(capsys: pytest.CaptureFixture[str], vgg_weights: Path) -> None:
    """The values next to the bad ones are accepted (the checks are not too strict)."""
    sets = ["synth.jitter=0", "data.max_frames=2", 'gan.overrides.device="cpu"',
            'features.layer="auto"', "features.combine=2", "features.n_maps=[3]",
            "data.tolerance=2.5", "experiment.ks=[1, 3]", "experiment.raw_size=[16, 16]",
            "pose.augment=2", 'pose.methods=["Ours"]', "pose.baselines=[]",
            'data.eval_range=[0.5, 1]', 'gan.domain_b="rain"', 'device="cpu"',
            'netvlad.image_size=[16, 16]', f'netvlad.weights="{vgg_weights}"']
    rc, err = _run(capsys, "config", "show", "--preset", "tiny",
                   *[a for s in sets for a in ("--set", s)])
    assert rc == 0, err


def test_every_stage_checks_its_settings() -> None:
    """One loop validates: every stage module has its ``check``."""
    from ganloc.pipeline.stages import STAGES

    for stage in STAGES:
        assert callable(getattr(stage, "check", None)), stage.NAME


def test_gt_from_tolerance_huge_values() -> None:
    from ganloc.evaluation.metrics import gt_from_tolerance

    with pytest.raises(ParameterError, match="n_q"):
        gt_from_tolerance(10**30, 5, 1)
    with pytest.raises(ParameterError, match="n_db"):
        gt_from_tolerance(3, 10**30, 1)
    # a tolerance beyond the database matches every pair (no overflow)
    gt = gt_from_tolerance(3, 5, 10**30, soft_tolerance=10**40)
    assert gt.positives(0).tolist() == [0, 1, 2, 3, 4]
