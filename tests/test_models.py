"""CycleGAN networks: official module layout / state_dict keys, shapes, init, loading."""

from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.models import (
    NLayerDiscriminator,
    ResnetGenerator,
    count_parameters,
    define_D,
    define_G,
    init_weights,
    load_generator,
)
from ganloc.utils import CheckpointError

torch.set_num_threads(1)


def official_generator_keys(ngf: int = 64, n_blocks: int = 9) -> dict[str, tuple[int, ...]]:
    """Keys/shapes of pytorch-CycleGAN-and-pix2pix's resnet_9blocks G, written out by hand
    from its module table (peers.md section a), not derived from ganloc's code."""
    k: dict[str, tuple[int, ...]] = {
        "model.1.weight": (ngf, 3, 7, 7),
        "model.1.bias": (ngf,),
        "model.4.weight": (2 * ngf, ngf, 3, 3),
        "model.4.bias": (2 * ngf,),
        "model.7.weight": (4 * ngf, 2 * ngf, 3, 3),
        "model.7.bias": (4 * ngf,),
    }
    for b in range(n_blocks):
        for c in (1, 5):
            k[f"model.{10 + b}.conv_block.{c}.weight"] = (4 * ngf, 4 * ngf, 3, 3)
            k[f"model.{10 + b}.conv_block.{c}.bias"] = (4 * ngf,)
    u1, u2, out = 10 + n_blocks, 13 + n_blocks, 17 + n_blocks
    k[f"model.{u1}.weight"] = (4 * ngf, 2 * ngf, 3, 3)  # ConvTranspose: [in, out, k, k]
    k[f"model.{u1}.bias"] = (2 * ngf,)
    k[f"model.{u2}.weight"] = (2 * ngf, ngf, 3, 3)
    k[f"model.{u2}.bias"] = (ngf,)
    k[f"model.{out}.weight"] = (3, ngf, 7, 7)
    k[f"model.{out}.bias"] = (3,)
    return k


OFFICIAL_D_KEYS = {
    "model.0.weight": (64, 3, 4, 4),
    "model.0.bias": (64,),
    "model.2.weight": (128, 64, 4, 4),
    "model.2.bias": (128,),
    "model.5.weight": (256, 128, 4, 4),
    "model.5.bias": (256,),
    "model.8.weight": (512, 256, 4, 4),
    "model.8.bias": (512,),
    "model.11.weight": (1, 512, 4, 4),
    "model.11.bias": (1,),
}


def test_generator_state_dict_matches_official_layout() -> None:
    g = ResnetGenerator()
    got = {k: tuple(v.shape) for k, v in g.state_dict().items()}
    assert got == official_generator_keys()
    assert list(got)[0] == "model.1.weight" and list(got)[-1] == "model.26.bias"
    # the numbers the official code prints for these networks
    assert count_parameters(g) == 11_378_179
    assert count_parameters(NLayerDiscriminator()) == 2_764_737


def test_generator_module_indices() -> None:
    m = ResnetGenerator().model
    assert len(m) == 28
    assert isinstance(m[0], torch.nn.ReflectionPad2d) and isinstance(
        m[25], torch.nn.ReflectionPad2d
    )
    for i in (1, 4, 7, 26):
        assert isinstance(m[i], torch.nn.Conv2d)
    for i in (19, 22):
        assert isinstance(m[i], torch.nn.ConvTranspose2d)
        assert m[i].output_padding == (1, 1) and m[i].stride == (2, 2)
    for i in (2, 5, 8, 20, 23):
        assert isinstance(m[i], torch.nn.InstanceNorm2d) and not m[i].affine
        assert not m[i].track_running_stats
    assert isinstance(m[27], torch.nn.Tanh)
    assert [type(x).__name__ for x in m[10].conv_block] == [
        "ReflectionPad2d",
        "Conv2d",
        "InstanceNorm2d",
        "ReLU",
        "ReflectionPad2d",
        "Conv2d",
        "InstanceNorm2d",
    ]


def test_small_generator_keys_follow_block_count() -> None:
    g = ResnetGenerator(ngf=8, n_blocks=3)
    assert {k: tuple(v.shape) for k, v in g.state_dict().items()} == official_generator_keys(8, 3)


def test_discriminator_keys_and_patch_size() -> None:
    d = NLayerDiscriminator()
    assert {k: tuple(v.shape) for k, v in d.state_dict().items()} == OFFICIAL_D_KEYS
    small = NLayerDiscriminator(ndf=2)  # patch grid depends on the input size only
    with torch.no_grad():
        assert small(torch.zeros(1, 3, 256, 256)).shape == (1, 1, 30, 30)
        assert small(torch.zeros(2, 3, 64, 64)).shape == (2, 1, 6, 6)


def test_generator_forward_shape_and_range() -> None:
    torch.manual_seed(0)
    g = define_G(ngf=4, n_blocks=2)
    x = torch.rand(2, 3, 32, 48) * 2 - 1
    with torch.no_grad():
        y = g(x)
    assert y.shape == x.shape
    assert y.abs().max() <= 1.0
    # the residual block adds its input back
    blk = g.model[10]
    h = torch.randn(1, 16, 8, 8)
    with torch.no_grad():
        assert torch.allclose(blk(h) - h, blk.conv_block(h), atol=1e-6)


def test_init_is_normal_002() -> None:
    torch.manual_seed(1)
    g = define_G()
    w = torch.cat(
        [
            m.weight.flatten()
            for m in g.modules()
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))
        ]
    )
    assert abs(w.mean().item()) < 1e-4
    assert w.std().item() == pytest.approx(0.02, rel=0.01)
    for m in g.modules():
        if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)):
            assert torch.count_nonzero(m.bias) == 0
    d = init_weights(NLayerDiscriminator(ndf=8), gain=0.05)
    wd = torch.cat([p.flatten() for n, p in d.named_parameters() if n.endswith("weight")])
    assert wd.std().item() == pytest.approx(0.05, rel=0.05)


def test_seeded_init_is_reproducible() -> None:
    torch.manual_seed(3)
    a = define_D(ndf=4)
    torch.manual_seed(3)
    b = define_D(ndf=4)
    for (ka, va), (kb, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert ka == kb and torch.equal(va, vb)


def _official_style_file(tmp_path, sd, name="latest_net_G_A.pth"):
    p = tmp_path / name
    torch.save(OrderedDict(sd), p)  # what the official save_networks writes
    return p


def test_load_official_checkpoint_strict(tmp_path) -> None:
    torch.manual_seed(0)
    g = define_G(ngf=8, n_blocks=2)
    p = _official_style_file(tmp_path, g.state_dict())
    h = load_generator(p)
    assert (h.ngf, h.n_blocks) == (8, 2)
    for k, v in g.state_dict().items():
        assert torch.equal(v, h.state_dict()[k])
    x = torch.rand(1, 3, 16, 16) * 2 - 1
    with torch.no_grad():
        assert torch.equal(g.eval()(x), h(x))
    # a full-size official G loads strict=True into the default ResnetGenerator
    full = ResnetGenerator()
    full.load_state_dict(ResnetGenerator().state_dict(), strict=True)


def test_load_legacy_variants(tmp_path) -> None:
    g = define_G(ngf=4, n_blocks=1)
    sd = OrderedDict(("module." + k, v) for k, v in g.state_dict().items())
    # pre-0.4 InstanceNorm buffers (issue #296 / #115 of the official repo)
    sd["module.model.2.running_mean"] = torch.zeros(4)
    sd["module.model.2.running_var"] = torch.ones(4)
    h = load_generator(_official_style_file(tmp_path, sd))
    assert torch.equal(h.state_dict()["model.1.weight"], g.state_dict()["model.1.weight"])
    # dropout variant: second conv at conv_block.6
    gd = ResnetGenerator(ngf=4, n_blocks=2, use_dropout=True)
    assert "model.10.conv_block.6.weight" in gd.state_dict()
    hd = load_generator(gd.state_dict())
    assert hd.use_dropout and hd.n_blocks == 2


def test_load_generator_errors(tmp_path) -> None:
    g = define_G(ngf=4, n_blocks=1)
    p = _official_style_file(tmp_path, g.state_dict())
    data = p.read_bytes()
    (tmp_path / "trunc.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc.pth"):
        load_generator(tmp_path / "trunc.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        load_generator(tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError):
        load_generator(tmp_path / "missing.pth")
    with pytest.raises(CheckpointError, match="model.1.weight"):
        load_generator(NLayerDiscriminator(ndf=4).state_dict())
    sd = dict(g.state_dict())
    sd["model.1.bias"] = torch.zeros(5)  # wrong shape
    with pytest.raises(CheckpointError, match="do not match"):
        load_generator(sd)


def test_constructor_validation() -> None:
    with pytest.raises(ParameterError, match="ngf"):
        ResnetGenerator(ngf=0)
    with pytest.raises(TypeError, match="n_blocks"):
        ResnetGenerator(n_blocks=2.5)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="n_layers"):
        NLayerDiscriminator(n_layers=0)
    assert issubclass(ShapeError, ValueError)
