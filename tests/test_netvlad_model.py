"""The NetVLAD model: architecture, the NetVLAD layer against its definition, input checks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.models import NetVLADModel, NetVLADSpec
from ganloc.models.netvlad import NetVLAD, backbone_layers


def test_vgg16_matches_torchvision_layout():
    from torchvision.models import vgg16

    ours = backbone_layers("vgg16", 1.0)
    ref = vgg16().features[:-2]
    assert [type(m) for m in ours] == [type(m) for m in ref]
    assert {k: v.shape for k, v in ours.state_dict().items()} == \
        {k: v.shape for k, v in ref.state_dict().items()}
    spec = NetVLADSpec()
    assert (spec.feature_dim, spec.vlad_dim, spec.stride) == (512, 64 * 512, 16)
    assert NetVLADSpec(whiten_dim=4096).output_dim == 4096


def test_netvlad_layer_equals_definition():
    g = torch.Generator().manual_seed(0)
    layer = NetVLAD(5, 7, bias=True)
    with torch.no_grad():
        layer.conv.weight.normal_(generator=g)
        layer.conv.bias.normal_(generator=g)
    x = torch.nn.functional.normalize(torch.randn(2, 7, 3, 4, generator=g), dim=1)
    with torch.no_grad():
        got = layer(x).numpy()
    w = layer.conv.weight.detach().numpy()[:, :, 0, 0]
    b = layer.conv.bias.detach().numpy()
    c = layer.centroids.detach().numpy()
    for n in range(2):
        xs = x[n].numpy().reshape(7, -1).T            # (hw, D)
        s = xs @ w.T + b
        a = np.exp(s - s.max(1, keepdims=True))
        a /= a.sum(1, keepdims=True)
        v = np.stack([(a[:, k:k + 1] * (xs - c[k])).sum(0) for k in range(5)])
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        v = v.reshape(-1) / np.linalg.norm(v)
        np.testing.assert_allclose(got[n], v, atol=1e-5)


def test_small_model_descriptors_unit_float32_and_amp_close():
    torch.manual_seed(0)
    m = NetVLADModel(NetVLADSpec(backbone="small", width=0.5, clusters=8, whiten_dim=32)).eval()
    assert m.spec.stride == 8 and m.spec.feature_dim == 64
    x = torch.rand(3, 3, 64, 48)
    with torch.no_grad():
        d = m(x)
        d16 = m(x, amp=True)
        loc = m.local_descriptors(x)
    assert d.dtype == torch.float32 and d.shape == (3, 32) and d16.dtype == torch.float32
    assert loc.shape == (3, 64, 8, 6)
    torch.testing.assert_close(d.norm(dim=1), torch.ones(3))
    torch.testing.assert_close(loc.norm(dim=1), torch.ones(3, 8, 6))
    assert float((d * d16).sum(1).min()) > 0.98  # bf16 backbone: nearly the same direction


def test_spec_and_input_errors():
    with pytest.raises(ParameterError, match="backbone"):
        NetVLADSpec(backbone="resnet")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="clusters"):
        NetVLADSpec(clusters=0)
    with pytest.raises(ParameterError, match="std"):
        NetVLADSpec(std=(1.0, 0.0, 1.0))
    with pytest.raises(ParameterError, match="unknown fields"):
        NetVLADSpec.from_dict({"K": 3})
    spec = NetVLADSpec(backbone="small", width=0.25, clusters=2, whiten_dim=3)
    assert NetVLADSpec.from_dict(spec.to_dict()) == spec
    m = NetVLADModel(spec)
    with pytest.raises(TypeError, match="float"):
        m(torch.zeros(1, 3, 16, 16, dtype=torch.uint8))
    with pytest.raises(TypeError, match=r"\(N, 3, H, W\)"):
        m(torch.zeros(3, 16, 16))
    with pytest.raises(TypeError, match="torch tensor"):
        m(np.zeros((1, 3, 16, 16), np.float32))  # type: ignore[arg-type]
    with pytest.raises(ShapeError, match="stride 8"):
        m(torch.zeros(1, 3, 4, 16))
    with pytest.raises(TypeError, match="NetVLADSpec"):
        NetVLADModel({"backbone": "small"})  # type: ignore[arg-type]
