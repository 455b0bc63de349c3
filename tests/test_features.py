"""Named taps, Eq. 4 fusion, the FeatureExtractor and layer selection."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.features import (
    DEFAULT_TAP,
    PAPER_LAYERS,
    FeatureExtractor,
    fused_features,
    layer_names,
    output_sizes,
    tap_index,
)
from ganloc.models import ResnetGenerator, define_G

torch.set_num_threads(1)

# Table 1 of the paper (h x w x C at 256 x 256 input) for the encoder and residual layers,
# and the decoder sizes of the official generator (see ganloc.features.fusion's docstring).
TABLE1 = {
    "conv1": (64, 256, 256),
    "conv2": (128, 128, 128),
    "conv3": (256, 64, 64),
    **{f"res{i}": (256, 64, 64) for i in range(1, 10)},
    "uconv1": (128, 128, 128),
    "uconv2": (64, 256, 256),
    "uconv3": (3, 256, 256),
}


@pytest.fixture(scope="module")
def gen() -> ResnetGenerator:
    torch.manual_seed(0)
    return define_G(ngf=4, n_blocks=2).eval()


def test_fifteen_layers_with_table1_sizes() -> None:
    with torch.device("meta"):  # full-size network, shapes only, no compute
        g = ResnetGenerator()
        x = torch.empty(1, 3, 256, 256)
    assert layer_names(g) == PAPER_LAYERS and len(PAPER_LAYERS) == 15
    assert dict(output_sizes(g, (256, 256))) == TABLE1
    seen = {}
    for i, m in enumerate(g.model):
        m.register_forward_hook(
            lambda mod, inp, out, i=i: seen.__setitem__(i, tuple(out.shape[1:]))
        )
    g(x)
    for name, size in TABLE1.items():
        for tap in ("conv", "norm", "relu"):
            assert seen[tap_index(g, name, tap)] == size, (name, tap)
    f = fused_features(g, x, PAPER_LAYERS)
    assert {k: tuple(v.shape) for k, v in f.items()} == {k: (1,) + s[1:] for k, s in TABLE1.items()}


def test_tap_indices() -> None:
    g = ResnetGenerator(ngf=4)
    assert [tap_index(g, "conv3", t) for t in ("conv", "norm", "relu")] == [7, 8, 9]
    assert [tap_index(g, "conv1", t) for t in ("conv", "norm", "relu")] == [1, 2, 3]
    assert {tap_index(g, "res4", t) for t in ("conv", "norm", "relu")} == {13}
    assert [tap_index(g, "uconv1", t) for t in ("conv", "norm", "relu")] == [19, 20, 21]
    assert [tap_index(g, "uconv3", t) for t in ("conv", "norm", "relu")] == [26, 27, 27]
    assert DEFAULT_TAP == "conv"
    with pytest.raises(ParameterError, match="res10"):
        tap_index(g, "res10")
    with pytest.raises(ParameterError, match="tap"):
        tap_index(g, "conv3", "post")


@pytest.mark.parametrize("tap", ["conv", "norm", "relu"])
def test_fusion_is_channel_sum_of_hooked_activations(gen: ResnetGenerator, tap: str) -> None:
    x = torch.rand(2, 3, 32, 32) * 2 - 1
    names = layer_names(gen)
    captured = {}
    hooks = []
    for i, m in enumerate(gen.model):  # reference: clone each module's output via hooks
        hooks.append(
            m.register_forward_hook(
                lambda mod, inp, out, i=i: captured.__setitem__(i, out.detach().clone())
            )
        )
    with torch.no_grad():
        gen(x)
    for h in hooks:
        h.remove()
    with torch.no_grad():
        fused = fused_features(gen, x, names, tap)
    for name in names:
        ref = captured[tap_index(gen, name, tap)].sum(dim=1)
        torch.testing.assert_close(fused[name], ref, rtol=1e-5, atol=1e-5)


def test_norm_tap_sum_has_zero_mean_relu_tap_is_nonnegative(gen: ResnetGenerator) -> None:
    x = torch.rand(3, 3, 32, 32) * 2 - 1
    with torch.no_grad():
        norm = fused_features(gen, x, ("conv1", "conv2", "conv3"), "norm")
        relu = fused_features(gen, x, ("conv1", "conv2", "conv3"), "relu")
    for k in norm:
        # every post-IN channel is zero-mean per image, hence so is their sum
        assert norm[k].mean(dim=(1, 2)).abs().max() < 1e-4
        assert (relu[k] >= 0).all() and relu[k].mean() > 0.1


def test_only_needed_layers_run(gen: ResnetGenerator) -> None:
    for tap, layers, last in (
        ("relu", ("conv3",), 9),
        ("conv", ("conv3",), 7),
        ("conv", ("conv1", "res1"), 10),
        ("norm", ("conv2",), 5),
    ):
        fx = FeatureExtractor(
            gen, layers=layers, tap=tap, image_size=None, out_size=None, device="cpu"
        )
        calls: list[int] = []
        for i, m in enumerate(fx.generator.model):
            m.register_forward_hook(lambda mod, inp, out, i=i, calls=calls: calls.append(i))
        fx.extract(np.zeros((1, 16, 16, 3), np.uint8))
        assert calls == list(range(last + 1)), (tap, layers)


def test_extractor_matches_manual_pipeline(gen: ResnetGenerator, rng: np.random.Generator) -> None:
    imgs = rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    fx = FeatureExtractor(
        gen,
        layers=("conv1", "conv3", "res2"),
        image_size=None,
        out_size=None,
        device="cpu",
        batch_size=2,
    )
    out = fx.extract(imgs)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.no_grad():
        ref = fused_features(gen, x, ("conv1", "conv3", "res2"))
    for k in out:
        assert out[k].dtype == np.float32
        np.testing.assert_allclose(out[k], ref[k].numpy(), rtol=1e-5, atol=1e-4)
    assert out["conv1"].shape == (5, 32, 32) and out["conv3"].shape == (5, 8, 8)
    # batching does not change results; a tensor input gives the same maps
    one = FeatureExtractor(
        gen, layers=("conv3",), image_size=None, out_size=None, device="cpu", batch_size=1
    ).extract(imgs)
    np.testing.assert_allclose(one["conv3"], out["conv3"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(fx.extract(x)["conv3"], out["conv3"], rtol=1e-6, atol=1e-6)


def test_extractor_resizing(gen: ResnetGenerator, rng: np.random.Generator) -> None:
    imgs = rng.integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    fx = FeatureExtractor(gen, layers=("conv3", "conv1"), image_size=32, out_size=16, device="cpu")
    out = fx.extract(imgs)
    assert out["conv3"].shape == (2, 16, 16) and out["conv1"].shape == (2, 16, 16)
    # up-sizing = bilinear with half-pixel centres, as OpenCV's INTER_LINEAR
    nat = FeatureExtractor(
        gen, layers=("conv3",), image_size=32, out_size=None, device="cpu"
    ).extract(imgs)["conv3"]
    for i in range(2):
        ref = cv2.resize(nat[i], (16, 16), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(out["conv3"][i], ref, rtol=1e-4, atol=1e-4)
    # shrinking is antialiased bilinear, as PIL's BILINEAR resize of a float image
    from PIL import Image

    nat1 = FeatureExtractor(
        gen, layers=("conv1",), image_size=32, out_size=None, device="cpu"
    ).extract(imgs)["conv1"]
    for i in range(2):
        ref = np.asarray(Image.fromarray(nat1[i], mode="F").resize((16, 16), Image.BILINEAR))
        np.testing.assert_allclose(out["conv1"][i], ref, rtol=1e-3, atol=1e-3)


def test_extractor_inputs(gen: ResnetGenerator, rng: np.random.Generator, tmp_path) -> None:
    imgs = rng.integers(0, 256, (3, 24, 28, 3), dtype=np.uint8)
    paths = []
    for i, im in enumerate(imgs):
        p = tmp_path / f"im{i}.png"
        cv2.imwrite(str(p), im[:, :, ::-1])  # stored as BGR, read back as RGB
        paths.append(p)
    fx = FeatureExtractor(gen, image_size=(24, 28), out_size=None, device="cpu")
    a = fx.extract(imgs)["conv3"]
    np.testing.assert_array_equal(fx.extract(paths)["conv3"], a)
    np.testing.assert_array_equal(fx.extract(list(imgs))["conv3"], a)
    np.testing.assert_allclose(fx.extract(imgs[0])["conv3"], a[:1], rtol=1e-5, atol=1e-5)
    with pytest.raises(TypeError, match="uint8"):
        fx.extract(imgs.astype(np.float32))
    with pytest.raises(ShapeError):
        fx.extract(np.zeros((2, 8, 8), np.uint8)[None, ..., None][..., :2])
    with pytest.raises(ShapeError, match="no images"):
        fx.extract([])
    with pytest.raises(FileNotFoundError):
        fx.extract([tmp_path / "nope.png"])
    with pytest.raises(ShapeError, match="multiples of 4"):
        FeatureExtractor(gen, image_size=None, device="cpu").extract(
            np.zeros((1, 10, 10, 3), np.uint8)
        )


def test_extractor_snapshot_and_no_grad(rng: np.random.Generator) -> None:
    torch.manual_seed(1)
    g = define_G(ngf=4, n_blocks=1)
    fx = FeatureExtractor(g, image_size=None, out_size=None, device="cpu")
    x = torch.rand(1, 3, 16, 16) * 2 - 1
    before = fx.extract_tensor(x)["conv3"].clone()
    assert not before.requires_grad
    with torch.no_grad():
        for p in g.parameters():
            p.add_(1.0)  # training the original later does not change the extractor
    assert torch.equal(fx.extract_tensor(x)["conv3"], before)
    assert all(not p.requires_grad for p in fx.generator.parameters())


def test_extractor_validation(gen: ResnetGenerator) -> None:
    with pytest.raises(TypeError, match="generator"):
        FeatureExtractor(torch.nn.Conv2d(3, 3, 1))  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="res5"):
        FeatureExtractor(gen, layers=("res5",), device="cpu")  # only 2 blocks
    with pytest.raises(ParameterError, match="duplicate"):
        FeatureExtractor(gen, layers=("conv3", "conv3"), device="cpu")
    with pytest.raises(ParameterError, match="batch_size"):
        FeatureExtractor(gen, batch_size=0, device="cpu")
    with pytest.raises(ParameterError, match="image_size"):
        FeatureExtractor(gen, image_size=30, device="cpu")
    with pytest.raises(TypeError, match="out_size"):
        FeatureExtractor(gen, out_size="64", device="cpu")  # type: ignore[arg-type]


def test_from_official_checkpoint(gen: ResnetGenerator, tmp_path) -> None:
    p = tmp_path / "latest_net_G_A.pth"
    torch.save(gen.state_dict(), p)
    fx = FeatureExtractor.from_checkpoint(p, image_size=None, out_size=None, device="cpu")
    ref = FeatureExtractor(gen, image_size=None, out_size=None, device="cpu")
    x = torch.rand(1, 3, 16, 16) * 2 - 1
    assert torch.equal(fx.extract_tensor(x)["conv3"], ref.extract_tensor(x)["conv3"])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_extractor_cuda_matches_cpu(gen: ResnetGenerator, rng: np.random.Generator) -> None:
    imgs = rng.integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    cpu = FeatureExtractor(gen, image_size=None, out_size=16, device="cpu").extract(imgs)
    gpu = FeatureExtractor(gen, image_size=None, out_size=16, device="cuda").extract(imgs)
    np.testing.assert_allclose(gpu["conv3"], cpu["conv3"], rtol=1e-3, atol=1e-3)


# ------------------------------------------------------------------ layer selection


def test_select_layer(gen: ResnetGenerator, rng: np.random.Generator, tmp_path) -> None:
    metrics = pytest.importorskip("ganloc.evaluation.metrics")
    from ganloc import score_matrix
    from ganloc.features import select_layer

    base = rng.integers(0, 256, (6, 32, 32, 3), dtype=np.uint8)
    shifted = np.clip(base.astype(np.int16) + rng.integers(-30, 31, base.shape), 0, 255).astype(
        np.uint8
    )
    res = select_layer(
        gen,
        base,
        shifted,
        image_size=None,
        out_size=16,
        out_dir=tmp_path,
        labels=("summer", "fall"),
        progress=False,
        device="cpu",
    )
    names = layer_names(gen)
    assert list(res.f1) == list(names) and res.n_places == 6
    assert res.f1[res.best_layer] == max(res.f1.values())
    first_best = next(n for n in names if res.f1[n] == max(res.f1.values()))
    assert res.best_layer == first_best  # ties go to the earlier layer
    # each F1 is the metrics core's max F1 of the Rust SSIM score matrix
    fx = FeatureExtractor(gen, layers=names, image_size=None, out_size=16, device="cpu")
    ma, mb = fx.extract(base), fx.extract(shifted)
    gt = metrics.gt_from_tolerance(6, 6, 0)
    for n in names:
        r = metrics.evaluate(score_matrix(mb[n], ma[n]), gt, protocol="single", ks=(1,))
        assert res.f1[n] == pytest.approx(r.max_f1, abs=1e-9)
        assert res.recall_at_1[n] == pytest.approx(r.recall_at_k[1], abs=1e-9)
    for key in ("bar_chart", "overview", "json", *(f"grid:{n}" for n in names)):
        assert cv2.imread(str(res.files[key])) is not None or key == "json"
    assert len(list(tmp_path.glob("fused_*.png"))) == len(names) + 1
    # the chart's reference: raw-pixel SSIM of the same pairs, grayscale at the maps' size
    def gray(x: np.ndarray) -> np.ndarray:
        return np.stack([cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (16, 16),
                                    interpolation=cv2.INTER_AREA) for im in x]).astype(np.float32)

    raw = metrics.evaluate(score_matrix(gray(shifted), gray(base)), gt, protocol="single")
    assert res.raw_ssim_f1 == pytest.approx(raw.max_f1, abs=1e-9)
    assert res.to_dict()["raw_ssim_f1"] == res.raw_ssim_f1


def test_select_layer_identical_sets_give_f1_one(
    gen: ResnetGenerator, rng: np.random.Generator
) -> None:
    pytest.importorskip("ganloc.evaluation.metrics")
    from ganloc.features import select_layer

    imgs = rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8)
    res = select_layer(
        gen,
        imgs,
        imgs,
        layers=("conv1", "conv3", "uconv3"),
        image_size=None,
        out_size=16,
        progress=False,
        device="cpu",
    )
    assert all(v == pytest.approx(1.0) for v in res.f1.values())
    assert res.best_layer == "conv1"
    with pytest.raises(ShapeError, match="images_b"):
        select_layer(gen, imgs, imgs[:4], image_size=None, progress=False, device="cpu")


def test_extractor_bf16_close_to_fp32(gen: ResnetGenerator, rng: np.random.Generator) -> None:
    imgs = rng.integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    ref = FeatureExtractor(gen, image_size=None, out_size=None, device="cpu").extract(imgs)["conv3"]
    low = FeatureExtractor(gen, image_size=None, out_size=None, device="cpu", amp="bf16").extract(
        imgs
    )["conv3"]
    assert low.dtype == np.float32
    assert np.linalg.norm(low - ref) / np.linalg.norm(ref) < 0.05
    with pytest.raises(ParameterError, match="amp"):
        FeatureExtractor(gen, device="cpu", amp="fp16")


def test_select_layer_on_nordland_frames(nordland_root, gen: ResnetGenerator) -> None:
    pytest.importorskip("ganloc.evaluation.metrics")
    from ganloc.features import select_layer

    names = [f"images-{i:05d}.png" for i in range(300, 1500, 50)]
    summer = [nordland_root / "summer" / n for n in names]
    winter = [nordland_root / "winter" / n for n in names]
    res = select_layer(
        gen,
        summer,
        winter,
        layers=("conv1", "conv3", "uconv3"),
        image_size=(32, 64),
        out_size=(32, 64),
        tolerance=1,
        progress=False,
        device="cpu",
    )
    assert set(res.f1) == {"conv1", "conv3", "uconv3"} and res.n_places == len(names)
    assert all(0.0 <= v <= 1.0 for v in res.f1.values())
    same = select_layer(
        gen,
        summer,
        summer,
        layers=("conv3",),
        image_size=(32, 64),
        out_size=(32, 64),
        progress=False,
        device="cpu",
    )
    assert same.f1["conv3"] == pytest.approx(1.0)
