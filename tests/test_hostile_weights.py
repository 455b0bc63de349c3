"""Weights files that claim unbounded memory or carry the wrong kind of tensors (issue 26.3,
26.9): stride-0 views, huge declared sizes, non-float weights, K = 0 / width = 0, a string
mean image, ``module.`` inside keys. Each is one CheckpointError naming the file and the
tensor (or spec field), raised before any model is built."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from ganloc.models import define_G, load_generator
from ganloc.models.cyclegan import ResnetGenerator
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
from ganloc.models.netvlad_weights import load_netvlad, save_netvlad, vgg16_conv_indices
from ganloc.utils.checkpoint import CheckpointError, state_digest

torch.set_num_threads(1)

# VGG16 at width 1/16 (D = 32), as in test_netvlad_weights
CH = [4, 4, 8, 8, 16, 16, 16, 32, 32, 32, 32, 32, 32]
K, D = 3, 32


def _state(width_ch: list[int] = CH, k: int = K) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    sd: dict[str, torch.Tensor] = {}
    cin = 3
    for i, cout in zip(vgg16_conv_indices(), width_ch):
        sd[f"encoder.{i}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * 0.3
        sd[f"encoder.{i}.bias"] = torch.zeros(cout)
        cin = cout
    sd["pool.conv.weight"] = torch.randn(k, cin, 1, 1, generator=g)
    sd["pool.centroids"] = torch.rand(k, cin, generator=g)
    return sd


def _save(tmp_path: Path, sd: dict, name: str = "w.pth") -> Path:
    p = tmp_path / name
    torch.save({"state_dict": sd, "epoch": 1}, p)
    return p


def _expanded(shape: tuple[int, ...]) -> torch.Tensor:
    return torch.zeros(1).expand(*shape)


# ---------------------------------------------------------------- 26.3: stride-0 views
def test_stride0_netvlad_file_of_the_issue(tmp_path: Path) -> None:
    """Every tensor a view of one float, K = 2,000,000 at VGG16 width 1: a few KB on disk."""
    sd: dict[str, torch.Tensor] = {}
    cin = 3
    for i, cout in zip(vgg16_conv_indices(), [64, 64, 128, 128, 256, 256, 256, 512, 512, 512,
                                               512, 512, 512]):
        sd[f"encoder.{i}.weight"] = _expanded((cout, cin, 3, 3))
        sd[f"encoder.{i}.bias"] = _expanded((cout,))
        cin = cout
    sd["pool.centroids"] = _expanded((2_000_000, 512))
    sd["pool.conv.weight"] = _expanded((2_000_000, 512, 1, 1))
    p = _save(tmp_path, sd, "hostile.pth")
    assert p.stat().st_size < 100_000
    with pytest.raises(CheckpointError, match=r"hostile\.pth.*'(state_dict/)?encoder\.0\.weight'"
                                              r".*storage") as e:
        load_netvlad(p)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("key", ["pool.centroids", "pool.conv.weight", "encoder.28.weight"])
def test_stride0_tensor_among_real_ones(tmp_path: Path, key: str) -> None:
    sd = _state()
    sd[key] = _expanded(tuple(sd[key].shape))
    p = _save(tmp_path, sd)
    with pytest.raises(CheckpointError, match=rf"w\.pth.*{key.replace('.', r'.')}.*storage"):
        load_netvlad(p)


def test_overlapping_views_of_one_storage(tmp_path: Path) -> None:
    """Two keys whose views share bytes claim more than their common storage."""
    sd = _state()
    base = torch.rand(K * D)
    sd["pool.centroids"] = base.view(K, D)
    sd["pool.conv.weight"] = base.view(K, D, 1, 1)   # the same bytes again
    with pytest.raises(CheckpointError, match=r"w\.pth.*storage"):
        load_netvlad(_save(tmp_path, sd))
    # disjoint slices of one storage are fine (a real file can hold them)
    sd = _state()
    both = torch.rand(2 * K * D)
    sd["pool.centroids"] = both[:K * D].view(K, D)
    sd["pool.conv.weight"] = both[K * D:].view(K, D, 1, 1)
    m = load_netvlad(_save(tmp_path, sd, "ok.pth"))
    torch.testing.assert_close(m.pool.centroids.detach(), both[:K * D].view(K, D))


def test_stride0_generator_file_of_the_issue(tmp_path: Path) -> None:
    p = tmp_path / "latest_net_G_A.pth"
    torch.save({"model.1.weight": _expanded((100000, 3, 7, 7)),
                "model.17.weight": _expanded((3, 100000, 7, 7))}, p)
    assert p.stat().st_size < 4000
    with pytest.raises(CheckpointError, match=r"latest_net_G_A\.pth.*'model\.1\.weight'.*storage"):
        load_generator(p)


def test_stride0_generator_tensor_in_a_real_one(tmp_path: Path) -> None:
    sd = dict(define_G(ngf=4, n_blocks=1).state_dict())
    sd["model.10.conv_block.1.weight"] = _expanded((16, 16, 3, 3))
    p = tmp_path / "g.pth"
    torch.save(sd, p)
    with pytest.raises(CheckpointError, match=r"g\.pth.*model\.10\.conv_block\.1\.weight.*storage"):
        load_generator(p)


def test_honest_huge_generator_refused_before_building(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """Real tensors that declare ngf = 2000 (a 4 x 8000-channel network): refused by the
    width limit, without constructing anything."""
    built: list[int] = []
    real_init = ResnetGenerator.__init__

    def spy(self: ResnetGenerator, *a: object, **kw: object) -> None:
        built.append(1)
        real_init(self, *a, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(ResnetGenerator, "__init__", spy)
    p = tmp_path / "wide.pth"
    torch.save({"model.1.weight": torch.zeros(2000, 3, 7, 7),
                "model.1.bias": torch.zeros(2000),
                "model.17.weight": torch.zeros(3, 2000, 7, 7)}, p)
    with pytest.raises(CheckpointError, match=r"wide\.pth.*model\.1\.weight.*ngf = 2000"):
        load_generator(p)
    assert built == []


def test_generator_shapes_checked_before_building(monkeypatch: pytest.MonkeyPatch) -> None:
    """A mis-shaped tensor is named, and no full-size generator is allocated first."""
    sd = dict(define_G(ngf=4, n_blocks=1).state_dict())
    sd["model.4.weight"] = torch.zeros(8, 5, 3, 3)
    with pytest.raises(CheckpointError, match=r"do not match.*'model\.4\.weight'.*\(8, 5, 3, 3\)"
                                              r".*\(8, 4, 3, 3\)"):
        load_generator(sd)
    del sd["model.4.weight"]
    with pytest.raises(CheckpointError, match=r"missing.*model\.4\.weight"):
        load_generator(sd)
    sd = dict(define_G(ngf=4, n_blocks=1).state_dict())
    sd["model.4.weight"] = sd["model.4.weight"].to(torch.int64)
    with pytest.raises(CheckpointError, match=r"'model\.4\.weight'.*int64"):
        load_generator(sd)


# ---------------------------------------------------------------- 26.3: huge ganloc specs
def _ganloc_file(tmp_path: Path, **spec_changes: object) -> Path:
    m = NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4))
    p = save_netvlad(tmp_path / "model.pt", m)
    raw = torch.load(p, weights_only=True)
    raw["spec"].update(spec_changes)
    del raw["digest"]
    raw["digest"] = state_digest(raw)  # a valid digest is easy to recompute
    torch.save(raw, p)
    return p


@pytest.mark.parametrize(("field", "value"), [("clusters", 50_000_000), ("width", 1e6),
                                              ("whiten_dim", 10**12)])
def test_huge_ganloc_spec_refused_before_building(tmp_path: Path, field: str,
                                                  value: object) -> None:
    p = _ganloc_file(tmp_path, **{field: value})
    with pytest.raises(CheckpointError, match=rf"model\.pt.*{field}"):
        load_netvlad(p)


def test_ganloc_spec_within_limits_but_other_tensors(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """A spec (K = 4096) whose tensors the file does not hold: named, nothing built."""
    import ganloc.models.netvlad_checks as nw  # where every reader builds the model

    p = _ganloc_file(tmp_path, clusters=4096)
    built: list[int] = []
    monkeypatch.setattr(nw, "NetVLADModel", lambda spec: built.append(1))
    with pytest.raises(CheckpointError, match=r"model\.pt.*pool\.(conv\.weight|centroids).*"
                                              r"\(4096, "):
        load_netvlad(p)
    assert built == []


@pytest.mark.parametrize("spec", [
    NetVLADSpec(backbone="small", width=0.25, clusters=4),
    NetVLADSpec(backbone="small", width=0.3, clusters=5, vlad_bias=True, whiten_dim=7),
    NetVLADSpec(backbone="vgg16", width=1 / 16, clusters=3, whiten_dim=2),
])
def test_spec_parameter_shapes_are_the_models(spec: NetVLADSpec) -> None:
    want = {k: tuple(v.shape) for k, v in NetVLADModel(spec).state_dict().items()}
    assert spec.parameter_shapes() == want
    assert spec.n_parameters == sum(p.numel() for p in NetVLADModel(spec).parameters())


def test_spec_limits() -> None:
    from ganloc.exceptions import ParameterError
    from ganloc.models import netvlad as nv

    NetVLADSpec(clusters=nv.MAX_CLUSTERS)  # the limits themselves are fine
    with pytest.raises(ParameterError, match="clusters"):
        NetVLADSpec(clusters=nv.MAX_CLUSTERS + 1)
    with pytest.raises(ParameterError, match="width"):
        NetVLADSpec(width=nv.MAX_WIDTH * 1.01)
    with pytest.raises(ParameterError, match="whiten_dim"):
        NetVLADSpec(whiten_dim=nv.MAX_WHITEN_DIM + 1)
    with pytest.raises(ParameterError, match="parameters"):  # each within, the product not
        NetVLADSpec(clusters=nv.MAX_CLUSTERS, whiten_dim=nv.MAX_WHITEN_DIM)
    with pytest.raises(TypeError, match="vlad_bias"):
        NetVLADSpec(vlad_bias="no")  # type: ignore[arg-type]


# ---------------------------------------------------------------- 26.9: smaller ones
@pytest.mark.parametrize("dtype", [torch.complex64, torch.bool, torch.int64, torch.uint8])
def test_non_float_weights_refused(tmp_path: Path, dtype: torch.dtype) -> None:
    sd = _state()
    sd["pool.centroids"] = (sd["pool.centroids"] > 0.5).to(dtype)
    with pytest.raises(CheckpointError, match=rf"w\.pth.*pool\.centroids.*{str(dtype)[6:]}"):
        load_netvlad(_save(tmp_path, sd))


def test_ganloc_format_non_float_tensor_refused(tmp_path: Path) -> None:
    m = NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4))
    p = save_netvlad(tmp_path / "model.pt", m)
    raw = torch.load(p, weights_only=True)
    raw["model"]["pool.centroids"] = raw["model"]["pool.centroids"].to(torch.complex64)
    del raw["digest"]
    raw["digest"] = state_digest(raw)
    torch.save(raw, p)
    with pytest.raises(CheckpointError, match=r"model\.pt.*pool\.centroids.*complex64"):
        load_netvlad(p)


def test_k_zero_and_width_zero_name_the_file(tmp_path: Path) -> None:
    sd = _state()
    sd["pool.centroids"] = torch.zeros(0, D)
    sd["pool.conv.weight"] = torch.zeros(0, D, 1, 1)
    with pytest.raises(CheckpointError, match=r"k0\.pth.*pool\.centroids.*K = 0"):
        load_netvlad(_save(tmp_path, sd, "k0.pth"))
    sd = _state()
    sd["encoder.0.weight"] = torch.zeros(0, 3, 3, 3)
    with pytest.raises(CheckpointError, match=r"w0\.pth.*encoder\.0\.weight.*0 output channels"):
        load_netvlad(_save(tmp_path, sd, "w0.pth"))


def test_module_stripped_only_where_dataparallel_puts_it(tmp_path: Path) -> None:
    sd = _state()
    # DataParallel around the whole model, or around encoder / pool: loads
    for name, keys in (("whole.pth", {f"module.{k}": v for k, v in sd.items()}),
                       ("parts.pth", {k.replace("encoder.", "encoder.module.")
                                      .replace("pool.", "pool.module."): v
                                      for k, v in sd.items()})):
        m = load_netvlad(_save(tmp_path, keys, name))
        torch.testing.assert_close(m.pool.centroids.detach(), sd["pool.centroids"])
    # "module" deeper inside a key is another network's layer, not a wrapper
    bad = {(k.replace("pool.conv.weight", "pool.conv.module.weight")): v for k, v in sd.items()}
    with pytest.raises(CheckpointError, match=r"inner\.pth.*'pool\.conv\.weight'"):
        load_netvlad(_save(tmp_path, bad, "inner.pth"))


@pytest.mark.parametrize("value", ["no", "False", 0, None])
def test_whiten_must_be_a_bool(tmp_path: Path, value: object) -> None:
    p = _save(tmp_path, _state())
    with pytest.raises(TypeError, match="whiten"):
        load_netvlad(p, whiten=value)  # type: ignore[arg-type]
