"""NetVLAD weights: self-built MATLAB struct and pytorch-NetVlad files, checked tensor by tensor
through a forward pass against independent NumPy / torch computations from the files' arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
from ganloc.models.netvlad_weights import (
    detect_format,
    load_netvlad,
    save_netvlad,
    vgg16_conv_indices,
    weights_name,
)
from ganloc.utils.checkpoint import CheckpointError

scipy_io = pytest.importorskip("scipy.io")

# VGG16 at width 1/16: conv channels 4, 4 | 8, 8 | 16 x3 | 32 x3 | 32 x3
CH = [4, 4, 8, 8, 16, 16, 16, 32, 32, 32, 32, 32, 32]
POOL_AFTER = {1, 3, 6, 9}  # max-pool after conv1_2, conv2_2, conv3_3, conv4_3 (0-based)
K, D, WOUT = 3, 32, 8


def _cell(*arrays: np.ndarray) -> np.ndarray:
    c = np.empty(len(arrays), dtype=object)
    for i, a in enumerate(arrays):
        c[i] = a
    return c


def _matlab_arrays(rng: np.random.Generator, whiten: bool = True) -> dict:
    convs = []
    cin = 3
    for cout in CH:
        convs.append((rng.normal(0, (2 / (9 * cin)) ** 0.5, (3, 3, cin, cout)),
                      rng.normal(0, 0.1, (cout, 1))))
        cin = cout
    return {"convs": convs, "assign": rng.normal(0, 3.0, (D, K)),
            "neg_centres": -rng.normal(0, 0.2, (D, K)),
            "wpca": rng.normal(0, 1.0, (1, 1, K * D, WOUT)) if whiten else None,
            "wpca_b": rng.normal(0, 0.1, (WOUT, 1)),
            "avg": np.array([[[123.7, 116.8, 103.9]]])}


def _write_mat(path: Path, a: dict, *, avg: np.ndarray | None = None,
               extra_relu: bool = False, drop_conv: bool = False) -> Path:
    layers = []
    names = ["conv1_1", "conv1_2", "conv2_1", "conv2_2", "conv3_1", "conv3_2", "conv3_3",
             "conv4_1", "conv4_2", "conv4_3", "conv5_1", "conv5_2", "conv5_3"]
    for i, (w, b) in enumerate(a["convs"]):
        if drop_conv and i == 5:
            continue
        layers.append({"type": "conv", "name": names[i], "weights": _cell(w, b),
                       "stride": np.array([1, 1]), "pad": np.array([1, 1, 1, 1])})
        if i < 12 or extra_relu:
            layers.append({"type": "relu", "name": f"relu{names[i][4:]}"})
        if i in POOL_AFTER:
            layers.append({"type": "pool", "name": f"pool{i}", "method": "max"})
    layers.append({"type": "normalize", "name": "preL2", "param": np.array([64, 1e-12, 1, .5])})
    layers.append({"type": "custom", "name": "vlad:core",
                   "weights": _cell(a["assign"][None, None], a["neg_centres"][None, None])})
    layers.append({"type": "normalize", "name": "vlad:intranorm"})
    layers.append({"type": "normalize", "name": "vlad:L2"})
    if a["wpca"] is not None:
        layers.append({"type": "conv", "name": "WPCA", "weights": _cell(a["wpca"], a["wpca_b"])})
        layers.append({"type": "normalize", "name": "L2"})
    cells = np.empty(len(layers), dtype=object)
    for i, ly in enumerate(layers):
        cells[i] = ly
    net = {"layers": cells,
           "meta": {"normalization": {"averageImage": a["avg"] if avg is None else avg}}}
    scipy_io.savemat(str(path), {"net": net})
    return path


def _np_conv3(x: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """MatConvNet conv, pad 1: x (H, W, C), w (3, 3, C, O) -> (H, W, O)."""
    xp = np.pad(x, ((1, 1), (1, 1), (0, 0)))
    win = np.lib.stride_tricks.sliding_window_view(xp, (3, 3), axis=(0, 1))  # H, W, C, 3, 3
    return np.einsum("hwcij,ijco->hwo", win, w) + b.reshape(-1)


def _np_matlab_forward(a: dict, img: np.ndarray, whiten: bool = True) -> np.ndarray:
    """The MATLAB network on one (3, H, W) [0, 1] image, from the file's raw arrays."""
    avg = np.asarray(a["avg"], dtype=np.float64).reshape(-1, 3)[0]
    x = img.transpose(1, 2, 0).astype(np.float64) * 255.0 - avg
    for i, (w, b) in enumerate(a["convs"]):
        x = _np_conv3(x, w, b)
        if i < 12:
            x = np.maximum(x, 0)
        if i in POOL_AFTER:
            h, wd = x.shape[0] // 2, x.shape[1] // 2
            x = x[:2 * h, :2 * wd].reshape(h, 2, wd, 2, -1).max(axis=(1, 3))
    x = x.reshape(-1, D)
    x = x / np.linalg.norm(x, axis=1, keepdims=True)
    s = x @ a["assign"]
    s = np.exp(s - s.max(axis=1, keepdims=True))
    s /= s.sum(axis=1, keepdims=True)
    v = np.zeros((K, D))
    for k in range(K):  # x + weights{2} = x - c
        v[k] = (s[:, k:k + 1] * (x + a["neg_centres"][:, k])).sum(axis=0)
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    vec = v.flatten(order="F")  # MATLAB's column-major 1 x K x D -> index k + K * d
    vec /= np.linalg.norm(vec)
    if whiten and a["wpca"] is not None:
        vec = a["wpca"].reshape(K * D, WOUT).T @ vec + a["wpca_b"].reshape(-1)
        vec /= np.linalg.norm(vec)
    return vec


@pytest.fixture
def images() -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    return torch.rand(2, 3, 48, 40, generator=g)


def test_matlab_struct_forward_equals_numpy(tmp_path, rng, images):
    a = _matlab_arrays(rng)
    p = _write_mat(tmp_path / "Tiny_struct.mat", a)
    assert detect_format(p) == "matlab"
    assert weights_name(p) == "Tiny"
    m = load_netvlad(p)
    assert m.spec.clusters == K and m.spec.feature_dim == D and m.spec.whiten_dim == WOUT
    assert m.spec.input_scale == 255.0
    with torch.no_grad():
        got = m(images).numpy()
    assert got.dtype == np.float32 and got.shape == (2, WOUT)
    for i in range(2):
        ref = _np_matlab_forward(a, images[i].numpy().astype(np.float64))
        np.testing.assert_allclose(got[i], ref, atol=2e-5)
    # without whitening: the same vector up to the flattening order (cosines unchanged)
    m2 = load_netvlad(p, whiten=False)
    with torch.no_grad():
        v = m2(images).numpy()
    ref = _np_matlab_forward(a, images[0].numpy().astype(np.float64), whiten=False)
    np.testing.assert_allclose(v[0], ref.reshape(D, K).T.reshape(-1), atol=2e-5)
    assert not np.allclose(v[0], ref, atol=1e-3)  # the layouts really differ


@pytest.mark.parametrize("avg", [np.array([10.0, 20.0, 30.0]),
                                 np.tile(np.array([10.0, 20.0, 30.0]), (4, 5, 1))])
def test_matlab_average_image_shapes(tmp_path, rng, images, avg):
    a = _matlab_arrays(rng, whiten=False)
    a["avg"] = avg
    m = load_netvlad(_write_mat(tmp_path / "n_struct.mat", a))
    assert m.spec.mean == (10.0, 20.0, 30.0) and m.spec.whiten_dim == 0
    with torch.no_grad():
        got = m(images[:1]).numpy()[0]
    ref = _np_matlab_forward(a, images[0].numpy().astype(np.float64))
    np.testing.assert_allclose(got, ref.reshape(D, K).T.reshape(-1), atol=2e-5)


def _pytorch_state(gen: torch.Generator, *, bias: bool, wpca: bool, conv4d: bool = True
                   ) -> dict[str, torch.Tensor]:
    sd: dict[str, torch.Tensor] = {}
    cin = 3
    for i, cout in zip(vgg16_conv_indices(), CH):
        scale = (2 / (9 * cin)) ** 0.5
        sd[f"encoder.{i}.weight"] = torch.randn(cout, cin, 3, 3, generator=gen) * scale
        sd[f"encoder.{i}.bias"] = torch.randn(cout, generator=gen) * 0.1
        cin = cout
    sd["pool.conv.weight"] = torch.randn(K, D, 1, 1, generator=gen) * 3
    if bias:
        sd["pool.conv.bias"] = torch.randn(K, generator=gen)
    sd["pool.centroids"] = torch.rand(K, D, generator=gen)
    if wpca:
        w = torch.randn(WOUT, K * D, generator=gen)
        sd["WPCA.0.weight"] = w[:, :, None, None] if conv4d else w
        sd["WPCA.0.bias"] = torch.randn(WOUT, generator=gen) * 0.1
    return sd


def _torch_reference(sd: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """pytorch-NetVlad's forward (its per-cluster loop), written out from the tensors."""
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    h = (x.double() - mean.double()) / std.double()
    for j, i in enumerate(vgg16_conv_indices()):
        h = F.conv2d(h, sd[f"encoder.{i}.weight"].double(), sd[f"encoder.{i}.bias"].double(),
                     padding=1)
        if j < 12:
            h = F.relu(h)
        if j in POOL_AFTER:
            h = F.max_pool2d(h, 2, 2)
    h = F.normalize(h, p=2, dim=1)
    n, c = h.shape[:2]
    b = sd.get("pool.conv.bias")
    sa = F.conv2d(h, sd["pool.conv.weight"].double(), None if b is None else b.double())
    sa = F.softmax(sa.view(n, K, -1), dim=1)
    xf = h.view(n, c, -1)
    cen = sd["pool.centroids"].double()
    vlad = torch.zeros(n, K, c, dtype=torch.float64)
    for k in range(K):
        residual = xf - cen[k].view(1, c, 1)
        vlad[:, k] = (residual * sa[:, k:k + 1]).sum(-1)
    vlad = F.normalize(vlad, p=2, dim=2).view(n, -1)
    vlad = F.normalize(vlad, p=2, dim=1)
    if "WPCA.0.weight" in sd:
        w = sd["WPCA.0.weight"].double().reshape(WOUT, -1)
        vlad = F.normalize(vlad @ w.T + sd["WPCA.0.bias"].double(), p=2, dim=1)
    return vlad


@pytest.mark.parametrize("wrapped,bias,wpca,parallel", [
    (True, False, True, False), (False, True, False, False), (True, True, True, True)])
def test_pytorch_netvlad_forward_equals_reference(tmp_path, images, wrapped, bias, wpca,
                                                  parallel):
    gen = torch.Generator().manual_seed(1)
    sd = _pytorch_state(gen, bias=bias, wpca=wpca, conv4d=not parallel)
    saved = sd
    if parallel:  # nn.DataParallel around encoder and pool
        saved = {k.replace("encoder.", "encoder.module.").replace("pool.", "pool.module."): v
                 for k, v in sd.items()}
    obj = ({"epoch": 7, "state_dict": saved, "best_score": np.float64(0.8),
            "recalls": {1: np.float64(0.5), 5: np.float64(0.8)}} if wrapped else saved)
    p = tmp_path / "checkpoint.pth.tar"
    torch.save(obj, p)
    assert detect_format(p) == "pytorch" and weights_name(p) == "checkpoint"
    m = load_netvlad(p)
    assert m.spec.clusters == K and m.spec.vlad_bias == bias
    assert m.spec.output_dim == (WOUT if wpca else K * D)
    with torch.no_grad():
        got = m(images)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), _torch_reference(sd, images), atol=2e-5, rtol=0)


def test_full_vgg16_from_torchvision_weights(tmp_path):
    """Width 1: torchvision's vgg16().features[:-2] tensors load and compute the same maps."""
    from torchvision.models import vgg16

    torch.manual_seed(0)
    feats = vgg16().features[:-2].eval()
    sd = {f"encoder.{k}": v for k, v in feats.state_dict().items()}
    sd["pool.conv.weight"] = torch.randn(4, 512, 1, 1)
    sd["pool.centroids"] = torch.randn(4, 512)
    p = tmp_path / "vgg.pth"
    torch.save(sd, p)
    m = load_netvlad(p)
    x = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        ref = feats((x - m._mean) / m._std)
        got = m.local_descriptors(x)
    torch.testing.assert_close(got, F.normalize(ref, dim=1), atol=1e-5, rtol=1e-5)
    assert m.spec.output_dim == 4 * 512


def test_ganloc_format_roundtrip(tmp_path, images):
    m = NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4, whiten_dim=6))
    p = save_netvlad(tmp_path / "model.pt", m)
    m2 = load_netvlad(p)
    assert m2.spec == m.spec
    with torch.no_grad():
        torch.testing.assert_close(m2(images), m.eval()(images))
    raw = torch.load(p, weights_only=True)
    raw["model"]["pool.centroids"] += 1.0
    torch.save(raw, p)
    with pytest.raises(CheckpointError, match="checksum"):
        load_netvlad(p)


# ---------------------------------------------------------------------------- bad input
def test_matlab_other_networks_and_truncation(tmp_path, rng):
    a = _matlab_arrays(rng)
    with pytest.raises(CheckpointError, match="13 convolutions"):
        load_netvlad(_write_mat(tmp_path / "a.mat", a, drop_conv=True))
    with pytest.raises(CheckpointError, match="conv5_3"):
        load_netvlad(_write_mat(tmp_path / "b.mat", a, extra_relu=True))
    a2 = _matlab_arrays(rng)
    a2["convs"][0] = (rng.normal(size=(11, 11, 3, 4)), rng.normal(size=(4, 1)))
    with pytest.raises(CheckpointError, match=r"conv1_1 filters.*\(3, 3, 3, 4\).*\(11, 11, 3, 4\)"):
        load_netvlad(_write_mat(tmp_path / "alex.mat", a2))
    scipy_io.savemat(str(tmp_path / "other.mat"), {"weights": np.zeros(3)})
    with pytest.raises(CheckpointError, match="no 'net' variable"):
        load_netvlad(tmp_path / "other.mat")
    good = _write_mat(tmp_path / "good.mat", a)
    data = good.read_bytes()
    (tmp_path / "trunc.mat").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_netvlad(tmp_path / "trunc.mat")
    with pytest.raises(CheckpointError, match="K = 3 clusters, expected 64"):
        load_netvlad(good, clusters=64)
    with pytest.raises(CheckpointError, match="8 dimensions.*expected 4096"):
        load_netvlad(good, whiten_dim=4096)
    a3 = _matlab_arrays(rng)
    a3["wpca"] = rng.normal(size=(1, 1, K * D // 2, WOUT * 2))  # PCA of another K or D
    with pytest.raises(CheckpointError, match=r"WPCA whitening matrix.*\(96, OUT\).*\(48, 16\)"):
        load_netvlad(_write_mat(tmp_path / "wpca.mat", a3))


def test_pytorch_bad_checkpoints(tmp_path):
    gen = torch.Generator().manual_seed(2)
    base = _pytorch_state(gen, bias=False, wpca=True)

    def save(sd: dict, name: str) -> Path:
        p = tmp_path / name
        torch.save({"state_dict": sd}, p)
        return p

    sd = dict(base)
    del sd["encoder.5.bias"]
    with pytest.raises(CheckpointError, match=r"missing tensor 'encoder.5.bias' \(expected "
                                              r"shape \(8,\)\)"):
        load_netvlad(save(sd, "a.pth"))
    sd = dict(base, **{"pool.conv.weight": torch.randn(K + 1, D, 1, 1)})
    with pytest.raises(CheckpointError, match=r"pool.conv.weight: expected shape \(3, 32, 1, 1\)"
                                              r", got \(4, 32, 1, 1\)"):
        load_netvlad(save(sd, "b.pth"))
    sd = dict(base, **{"WPCA.0.weight": torch.randn(WOUT, K * D * 2, 1, 1)})
    with pytest.raises(CheckpointError, match=r"WPCA.0.weight: expected shape \(8, 96, 1, 1\)"):
        load_netvlad(save(sd, "c.pth"))
    sd = dict(base, **{"encoder.30.weight": torch.zeros(1)})
    with pytest.raises(CheckpointError, match="unexpected tensors.*encoder.30.weight"):
        load_netvlad(save(sd, "d.pth"))
    sd = dict(base, **{"pool.centroids": torch.full((K, D), float("nan"))})
    with pytest.raises(CheckpointError, match="NaN"):
        load_netvlad(save(sd, "e.pth"))
    with pytest.raises(CheckpointError, match="no 'pool"):
        load_netvlad(save({"encoder.0.weight": torch.zeros(4, 3, 3, 3)}, "f.pth"))
    p = save(base, "g.pth")
    data = p.read_bytes()
    (tmp_path / "trunc.pth").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated"):
        load_netvlad(tmp_path / "trunc.pth")
    with pytest.raises(CheckpointError, match="truncated"):  # a stated format that is wrong
        load_netvlad(p, format="matlab")
    (tmp_path / "x.bin").write_bytes(b"\x00\x01garbage")
    with pytest.raises(CheckpointError, match="unknown first bytes"):
        load_netvlad(tmp_path / "x.bin")
    with pytest.raises(FileNotFoundError):
        load_netvlad(tmp_path / "missing.pth")


# ---------------------------------------------------------------------------- issue 26.9
def test_matlab_k_zero_and_string_average_image(tmp_path: Path, rng: np.random.Generator
                                                ) -> None:
    a = _matlab_arrays(rng, whiten=False)
    p = _write_mat(tmp_path / "avg_struct.mat", a, avg=np.array("123 117 104"))
    with pytest.raises(CheckpointError, match=r"avg_struct\.mat.*averageImage"):
        load_netvlad(p)
    a["assign"] = np.zeros((D, 0))
    a["neg_centres"] = np.zeros((D, 0))
    p = _write_mat(tmp_path / "k0_struct.mat", a)
    with pytest.raises(CheckpointError, match=r"k0_struct\.mat"):
        load_netvlad(p)


def test_matlab_int_weights_refused(tmp_path: Path, rng: np.random.Generator) -> None:
    a = _matlab_arrays(rng, whiten=False)
    a["assign"] = np.round(a["assign"]).astype(np.int32)
    with pytest.raises(CheckpointError, match=r"int_struct\.mat.*assignment.*int32"):
        load_netvlad(_write_mat(tmp_path / "int_struct.mat", a))
