"""PoseNet from a torchvision GoogLeNet state_dict (``pose.pretrained``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.models import PoseNet
from ganloc.models.posenet_weights import googlenet_key_map, load_googlenet_weights
from ganloc.training.posenet import PoseTrainConfig, train_posenet

tv_models = pytest.importorskip("torchvision.models")


@pytest.fixture(scope="module")
def googlenet() -> torch.nn.Module:
    """An untrained torchvision GoogLeNet with non-trivial batch-norm statistics."""
    torch.manual_seed(0)
    net = tv_models.googlenet(weights=None, aux_logits=True, init_weights=True)
    gen = torch.Generator().manual_seed(1)
    for m in net.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.normal_(0.0, 0.1, generator=gen)
            m.running_var.uniform_(0.5, 2.0, generator=gen)
            m.weight.data.uniform_(0.5, 1.5, generator=gen)
            m.bias.data.normal_(0.0, 0.1, generator=gen)
    return net.eval()


@pytest.fixture(scope="module")
def weights_file(googlenet: torch.nn.Module, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tv") / "googlenet.pth"
    torch.save(googlenet.state_dict(), path)
    return path


def _tv_trunk(net: torch.nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """torchvision's own modules in its forward order: (4a, 4d, 5b) activations."""
    h = net.maxpool2(net.conv3(net.conv2(net.maxpool1(net.conv1(x)))))
    h = net.maxpool3(net.inception3b(net.inception3a(h)))
    h4a = net.inception4a(h)
    h4d = net.inception4d(net.inception4c(net.inception4b(h4a)))
    h5 = net.inception5b(net.inception5a(net.maxpool4(net.inception4e(h4d))))
    return h4a, h4d, h5


def _our_trunk(net: PoseNet, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
    h4a = net.inc4a(net.inc3(net.stem(x)))
    h4d = net.inc4bcd(h4a)
    return h4a, h4d, net.inc5(net.inc4e(h4d))


def _posenet(in_channels: int = 3) -> PoseNet:
    return PoseNet(in_channels=in_channels, width=1.0, norm="batch", layout="torchvision",
                   aux_heads=True).eval()


@torch.no_grad()
def test_loaded_trunk_equals_torchvision(googlenet: torch.nn.Module, weights_file: Path) -> None:
    net = _posenet()
    loaded = load_googlenet_weights(net, weights_file)
    assert len(loaded) == len(googlenet_key_map(net))
    x = torch.randn(2, 3, 96, 112, generator=torch.Generator().manual_seed(2))
    for ours, ref in zip(_our_trunk(net, x), _tv_trunk(googlenet, x)):
        assert ours.shape == ref.shape
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)
    # auxiliary heads: pooled 1x1 conv and the first fully connected layer
    h4a = _tv_trunk(googlenet, x)[0]
    ref = googlenet.aux1.conv(F.adaptive_avg_pool2d(h4a, (4, 4)))
    torch.testing.assert_close(net.aux1.pool(h4a), ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(net.aux1.fc.weight, googlenet.aux1.fc1.weight)


@torch.no_grad()
def test_one_channel_input_responds_like_gray_rgb(googlenet: torch.nn.Module,
                                                  weights_file: Path) -> None:
    net = _posenet(in_channels=1)
    load_googlenet_weights(net, weights_file)
    gray = torch.rand(2, 1, 64, 64, generator=torch.Generator().manual_seed(3))
    ours = _our_trunk(net, gray)[-1]
    ref = _tv_trunk(googlenet, gray.expand(-1, 3, -1, -1))[-1]
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)


def test_wrapped_and_prefixed_state_dicts_load(googlenet: torch.nn.Module) -> None:
    sd = {f"module.{k}": v for k, v in googlenet.state_dict().items()}
    net = _posenet()
    load_googlenet_weights(net, {"state_dict": sd})
    torch.testing.assert_close(net.stem[0][0].weight, googlenet.conv1.conv.weight)


def test_missing_or_misshaped_tensor_is_named_and_changes_nothing(
        googlenet: torch.nn.Module, tmp_path: Path) -> None:
    sd = dict(googlenet.state_dict())
    net = _posenet()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    missing = {k: v for k, v in sd.items() if k != "inception4c.branch3.1.conv.weight"}
    with pytest.raises(CheckpointError, match=r"inception4c\.branch3\.1\.conv\.weight.*"
                                              r"\(64, 24, 3, 3\)"):
        load_googlenet_weights(net, missing)
    bad = {**sd, "conv2.bn.running_var": torch.ones(7)}
    with pytest.raises(CheckpointError, match=r"conv2\.bn\.running_var.*\(7,\).*\(64,\)"):
        load_googlenet_weights(net, bad)
    for k, v in net.state_dict().items():
        assert torch.equal(v, before[k]), k
    trunc = tmp_path / "trunc.pth"
    buf = tmp_path / "full.pth"
    torch.save(sd, buf)
    trunc.write_bytes(buf.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="trunc.pth"):
        load_googlenet_weights(net, trunc)
    with pytest.raises(CheckpointError, match="no such file"):
        load_googlenet_weights(net, tmp_path / "absent.pth")


def test_wrong_layout_is_a_parameter_error(weights_file: Path) -> None:
    with pytest.raises(ParameterError, match="layout"):
        load_googlenet_weights(PoseNet(in_channels=3, width=1.0, norm="batch"), weights_file)
    with pytest.raises(ParameterError, match="norm='batch'"):
        PoseNet(in_channels=3, width=1.0, norm="lrn", layout="torchvision")


def test_config_validates_pretrained(weights_file: Path, tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match="width=1"):
        PoseTrainConfig.from_preset("tiny", pretrained=str(weights_file))
    with pytest.raises(ParameterError, match="no such file"):
        PoseTrainConfig.from_preset("tiny", width=1.0, norm="batch",
                                    pretrained=str(tmp_path / "nope.pth"))


def test_training_starts_from_the_pretrained_trunk(googlenet: torch.nn.Module,
                                                   weights_file: Path) -> None:
    cfg = PoseTrainConfig.from_preset("tiny", width=1.0, norm="batch", iterations=1,
                                      lr=1e-12, input_size=32, progress=False,
                                      pretrained=str(weights_file))
    rng = np.random.default_rng(0)
    x = rng.random((4, 3, 32, 32)).astype(np.float32)
    poses = np.concatenate([rng.normal(size=(4, 3)), np.tile([1.0, 0, 0, 0], (4, 1))], 1)
    res = train_posenet(x, poses, cfg)
    model = res.model
    assert model.spec.layout == "torchvision"
    # one step at lr 1e-12 leaves the convolution weights at the file's values
    torch.testing.assert_close(model.inc5[1].b1[0].weight,
                               googlenet.inception5b.branch1.conv.weight)


def test_pipeline_setting_resolves_and_keys_on_content(weights_file: Path,
                                                       tmp_path: Path) -> None:
    from ganloc.pipeline.config import load_config, parse_override, pose_config
    from ganloc.pipeline.experiment import check_config
    from ganloc.pipeline.stages import pose as pose_stage

    cfg = load_config(overrides=(parse_override(f"pose.pretrained='{weights_file}'"),))
    pc = pose_config(cfg)
    assert (pc.pretrained, pc.width, pc.norm) == (str(weights_file), 1.0, "batch")
    assert pc.spec(in_channels=1).layout == "torchvision"
    # an explicit conflicting override is named, before anything is created
    bad = load_config(overrides=(parse_override(f"pose.pretrained='{weights_file}'"),
                                 parse_override("pose.overrides.width=0.5")))
    with pytest.raises(ParameterError, match=r"pose\.overrides.*width=1"):
        check_config(bad)
    missing = load_config(overrides=(parse_override(
        f"pose.pretrained='{tmp_path / 'nope.pth'}'"),))
    with pytest.raises(ParameterError, match="no such file"):
        check_config(missing)
    # the stage key holds the file's content, not its path
    copy = tmp_path / "copy.pth"
    copy.write_bytes(weights_file.read_bytes())
    a = pose_stage._file_sha256(weights_file)
    assert a == pose_stage._file_sha256(copy)
    copy.write_bytes(weights_file.read_bytes()[:-8] + b"\0" * 8)
    assert pose_stage._file_sha256(copy) != a
