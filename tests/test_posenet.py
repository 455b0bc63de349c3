"""PoseNet model, loss, training (resume, caching) and the route comparison."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from ganloc.evaluation.pose import evaluate_poses, pose_table, rotation_errors
from ganloc.exceptions import GanlocValueError, NonFiniteError, ParameterError, ShapeError
from ganloc.models.posenet import PoseNet, PoseNetSpec
from ganloc.training.posenet import (
    FeatureCache,
    PoseLoss,
    PoseTrainConfig,
    align_quaternions,
    as_network_input,
    fused_feature_fn,
    load_posenet,
    pose_statistics,
    predict_poses,
    save_posenet,
    train_posenet,
)
from ganloc.training.posenet.compare import compare_on_route
from ganloc.utils import CheckpointError

TINY = dict(width=0.0625, aux_heads=False, norm="lrn", input_size=None, batch_size=8,
            lr=1e-3, beta=50.0, progress=False, log_every=1, checkpoint_every=2, val_every=2)


@pytest.fixture(autouse=True)
def _one_thread():  # noqa: ANN202
    """Tiny networks run fastest single-threaded (and the test machine is shared)."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def _route_poses(n: int) -> np.ndarray:
    t = np.linspace(0, 1, n)
    p = np.zeros((n, 7))
    p[:, 0], p[:, 1], p[:, 2] = 40 * t, 5 * np.sin(4 * t), 0.2 * t
    yaw = 0.8 * np.pi * t
    p[:, 3], p[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    return p


def _maps(n: int, size: int = 32, seed: int = 0) -> np.ndarray:
    """Maps whose bright column moves with the position along the route."""
    rng = np.random.default_rng(seed)
    x = 0.05 * rng.standard_normal((n, 1, size, size)).astype(np.float32)
    for i, c in enumerate(np.linspace(0, size - 1, n).astype(int)):
        x[i, 0, :, c] += 1.0
    return x


# ------------------------------------------------------------------------- model
def test_googlenet_trunk_matches_bvlc_parameter_count() -> None:
    # BVLC GoogLeNet (5x5 branches, no aux heads) has 6,998,552 parameters including its
    # 1024 -> 1000 classifier (1,025,000), so the convolutional trunk has 5,973,552.
    net = PoseNet(in_channels=3, aux_heads=False)
    trunk = sum(p.numel() for k, p in net.named_parameters() if not k.startswith("head."))
    assert trunk == 5_973_552
    # PoseNet head: fc 1024 -> 2048, then 2048 -> 3 and 2048 -> 4.
    head = sum(p.numel() for p in net.head.parameters())
    assert head == 1024 * 2048 + 2048 + 2048 * 3 + 3 + 2048 * 4 + 4


@pytest.mark.parametrize("cin,aux,norm",
                         [(1, True, "lrn"), (3, False, "batch"), (1, False, "none")])
def test_model_shapes(cin: int, aux: bool, norm: str) -> None:
    net = PoseNet(in_channels=cin, width=0.0625, aux_heads=aux, norm=norm)  # type: ignore[arg-type]
    x = torch.randn(2, cin, 32, 32)
    outs = net.forward_all(x)
    assert len(outs) == (3 if aux else 1)
    assert all(o.shape == (2, 7) for o in outs)
    net.eval()
    torch.testing.assert_close(net(x), net.forward_all(x)[-1])
    pred = net.predict(x)
    np.testing.assert_allclose(pred[:, 3:].norm(dim=1).numpy(), 1.0, rtol=1e-5)
    assert (pred[:, 3] >= 0).all()


def test_gaussian_init() -> None:
    net = PoseNet(in_channels=1, width=0.5, aux_heads=False, norm="lrn")
    conv = net.inc5[1].b3[1][0]  # a big 3x3 conv
    w = conv.weight.detach()
    expected = np.sqrt(2.0 / w[0].numel())
    assert float(w.std()) == pytest.approx(expected, rel=0.05)
    assert abs(float(w.mean())) < 0.1 * expected
    assert torch.count_nonzero(conv.bias) == 0
    assert float(net.head.xyz.weight.detach().std()) == pytest.approx(0.01, rel=0.1)
    g1, g2 = torch.Generator().manual_seed(3), torch.Generator().manual_seed(3)
    a, b = PoseNet(width=0.0625), PoseNet(width=0.0625)
    a.reset_parameters(g1)
    b.reset_parameters(g2)
    for pa, pb in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(pa, pb)


def test_input_size_resizes_inside_the_model() -> None:
    net = PoseNet(in_channels=1, width=0.0625, aux_heads=False, input_size=32).eval()
    a = torch.rand(1, 1, 8, 8)
    up = torch.nn.functional.interpolate(a, size=(32, 32), mode="bilinear", align_corners=False)
    torch.testing.assert_close(net(a), net(up))


def test_per_image_input_norm_is_gain_invariant() -> None:
    net = PoseNet(in_channels=1, width=0.0625, aux_heads=False, input_norm="per_image").eval()
    a = torch.rand(2, 1, 32, 32)
    torch.testing.assert_close(net(a), net(3.0 * a + 7.0), atol=1e-4, rtol=1e-4)
    ref = PoseNet(in_channels=1, width=0.0625, aux_heads=False).eval()
    assert not torch.allclose(ref(a), ref(3.0 * a + 7.0), atol=1e-3)
    cfg = PoseTrainConfig(iterations=1, **dict(TINY, input_norm="per_image"))  # type: ignore[arg-type]
    r = train_posenet(_maps(6), _route_poses(6), cfg)
    assert r.model.input_std.tolist() == [1.0] and r.model.spec.input_norm == "per_image"


def test_local_input_norm_matches_a_scipy_reference() -> None:
    """``local_normalize`` against scipy's Gaussian filter (zero padding, renormalised)."""
    from ganloc.models.posenet import local_normalize
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(4)
    x = rng.random((2, 3, 20, 17)) * rng.uniform(0.5, 50, (2, 3, 1, 1))
    got = local_normalize(torch.from_numpy(x)).numpy()
    for i in range(2):
        for c in range(3):
            v = (x[i, c] - x[i, c].min()) / (x[i, c].max() - x[i, c].min())

            def g(a):
                return gaussian_filter(a, 1.5, mode="constant", cval=0.0, truncate=3.5)

            w = g(np.ones_like(v))
            mu = g(v) / w
            var = np.maximum(g(v * v) / w - mu ** 2, 0)
            np.testing.assert_allclose(got[i, c], (v - mu) / np.sqrt(var + 0.03 ** 2),
                                       atol=1e-9, rtol=0)


def test_local_input_norm_is_gain_invariant_and_local() -> None:
    net = PoseNet(in_channels=1, width=0.0625, aux_heads=False, input_norm="local").eval()
    a = torch.rand(2, 1, 32, 32)
    torch.testing.assert_close(net(a), net(3.0 * a + 7.0), atol=1e-4, rtol=1e-4)
    # a smooth brightness ramp across the image: per-image standardisation keeps it, the
    # local view removes nearly all of it
    from ganloc.models.posenet import local_normalize

    ramp = torch.linspace(0, 4, 32).view(1, 1, 1, 32)
    a64 = a.double()
    moved = local_normalize(a64 + ramp.double()) - local_normalize(a64)
    per_image = ((a64 + ramp) - (a64 + ramp).mean()) / (a64 + ramp).std() \
        - (a64 - a64.mean()) / a64.std()
    assert moved.abs().mean() < 0.5 * per_image.abs().mean()
    cfg = PoseTrainConfig(iterations=1, **dict(TINY, input_norm="local"))  # type: ignore[arg-type]
    r = train_posenet(_maps(6), _route_poses(6), cfg)
    assert r.model.input_std.tolist() == [1.0] and r.model.spec.input_norm == "local"
    with pytest.raises(ParameterError, match="input_norm"):
        PoseNet(in_channels=1, input_norm="patch")  # type: ignore[arg-type]


def test_model_bad_input() -> None:
    net = PoseNet(in_channels=1, width=0.0625, aux_heads=False)
    with pytest.raises(ShapeError, match=r"\(N, 1, H, W\)"):
        net(torch.zeros(1, 3, 32, 32))
    with pytest.raises(TypeError, match="floating"):
        net(torch.zeros(1, 1, 32, 32, dtype=torch.uint8))
    with pytest.raises(ShapeError, match="16x16"):
        net(torch.zeros(1, 1, 8, 8))
    with pytest.raises(ParameterError, match="width"):
        PoseNetSpec(width=0)
    with pytest.raises(ParameterError, match="norm"):
        PoseNetSpec(norm="group")  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="unknown"):
        PoseNetSpec.from_dict({"depth": 3})


def test_statistics_are_stored_and_applied(tmp_path: Path) -> None:
    net = PoseNet(in_channels=1, width=0.0625, aux_heads=False).eval()
    net.set_statistics(input_mean=[0.5], input_std=[2.0], pos_mean=[10, 20, 30], pos_scale=4.0,
                       q_ref=[2, 0, 0, 0])
    assert net.q_ref.tolist() == [1.0, 0.0, 0.0, 0.0]
    out = torch.tensor([[1.0, -1.0, 0.5, -2.0, 0.0, 0.0, 0.0]])
    den = net.denormalize(out)
    torch.testing.assert_close(den, torch.tensor([[14.0, 16.0, 32.0, 1.0, 0.0, 0.0, 0.0]]))
    x = torch.rand(2, 1, 32, 32)
    path = save_posenet(tmp_path / "m.pt", net)
    back = load_posenet(path)
    torch.testing.assert_close(back.predict(x), net.predict(x))
    torch.testing.assert_close(back.pos_mean, torch.tensor([10.0, 20.0, 30.0]))
    with pytest.raises(ParameterError, match="positive"):
        net.set_statistics(input_mean=[0], input_std=[0], pos_mean=[0, 0, 0], pos_scale=1,
                           q_ref=[1, 0, 0, 0])
    with pytest.raises(ShapeError):
        net.set_statistics(input_mean=[0, 0], input_std=[1], pos_mean=[0, 0, 0], pos_scale=1,
                           q_ref=[1, 0, 0, 0])


def test_load_posenet_rejects_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError):
        load_posenet(bad)
    with pytest.raises(FileNotFoundError):
        load_posenet(tmp_path / "none.pt")
    torch.save({"kind": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a ganloc PoseNet"):
        load_posenet(tmp_path / "other.pt")


# ------------------------------------------------------------------------- loss & stats
def test_fixed_loss_is_eq5() -> None:
    pred = torch.tensor([[1.0, 2.0, 2.0, 0.5, 0.0, 0.0, 0.0],
                         [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    tgt = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                        [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    loss, lx, lq = PoseLoss("fixed", beta_normalized=10.0)(pred, tgt)
    assert float(lx.detach()) == pytest.approx((3.0 + 0.0) / 2, abs=1e-5)
    assert float(lq.detach()) == pytest.approx((0.5 + 0.0) / 2, abs=1e-5)
    assert float(loss.detach()) == pytest.approx(1.5 + 10 * 0.25, abs=1e-4)
    # Finite gradients at a perfect prediction.
    p = tgt.clone().requires_grad_(True)
    PoseLoss("fixed")(p, tgt)[0].backward()
    assert torch.isfinite(p.grad).all()


def test_learned_loss_formula_and_gradients() -> None:
    crit = PoseLoss("learned", s_x=0.0, s_q=-3.0)
    assert crit.s_x.requires_grad and crit.s_q.requires_grad
    pred = torch.tensor([[1.0, 0.0, 0.0, 1.0, 0.1, 0.0, 0.0]])
    tgt = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    loss, lx, lq = crit(pred, tgt)
    expected = 1.0 * np.exp(0) + 0 + 0.1 * np.exp(3.0) - 3.0
    assert float(loss.detach()) == pytest.approx(expected, rel=1e-4)
    loss.backward()
    # d/ds_q = 1 - L_q exp(-s_q)
    assert float(crit.s_q.grad) == pytest.approx(1 - 0.1 * np.exp(3.0), rel=1e-4)
    assert not PoseLoss("fixed").s_q.requires_grad
    with pytest.raises(ParameterError):
        PoseLoss("huber")


def test_align_quaternions_hemisphere(rng: np.random.Generator) -> None:
    q0 = np.array([0.3, 0.5, -0.2, 0.79])
    q0 /= np.linalg.norm(q0)
    q = q0 + 0.05 * rng.standard_normal((50, 4))
    signs = rng.choice([-1.0, 1.0], size=(50, 1))
    aligned, ref = align_quaternions(q * signs * 3.0)
    np.testing.assert_allclose(np.linalg.norm(aligned, axis=1), 1.0)
    assert np.all(aligned @ ref > 0)
    assert abs(ref @ q0) > 0.99 and ref[0] >= 0
    # Same rotations as the input: zero rotation error to the originals.
    p = np.concatenate([np.zeros((50, 3)), aligned], 1)
    g = np.concatenate([np.zeros((50, 3)), q], 1)
    np.testing.assert_allclose(rotation_errors(p, g), 0.0, atol=1e-4)
    with pytest.raises(ParameterError, match="zero-norm"):
        align_quaternions(np.zeros((2, 4)))


def test_pose_statistics() -> None:
    p = _route_poses(20)
    st = pose_statistics(p)
    np.testing.assert_allclose(st["pos_mean"], p[:, :3].mean(0))
    rms = np.sqrt(np.mean(np.sum((p[:, :3] - p[:, :3].mean(0)) ** 2, 1)) / 3)
    assert st["pos_scale"] == pytest.approx(rms)
    assert pose_statistics(p[:1])["pos_scale"] == 1.0


def test_as_network_input() -> None:
    rgb = np.zeros((2, 8, 9, 3), np.uint8)
    rgb[..., 1] = 255
    t = as_network_input(rgb)
    assert t.shape == (2, 3, 8, 9) and float(t[:, 1].min()) == 1.0 and float(t[:, 0].max()) == 0
    assert as_network_input(np.zeros((2, 4, 4), np.float32)).shape == (2, 1, 4, 4)
    with pytest.raises(TypeError):
        as_network_input([1, 2])
    with pytest.raises(TypeError, match="int64"):
        as_network_input(np.zeros((2, 4, 4), np.int64))
    with pytest.raises(NonFiniteError):
        as_network_input(np.full((1, 4, 4), np.nan, np.float32))
    with pytest.raises(ShapeError, match="N = 0"):
        as_network_input(np.zeros((0, 1, 4, 4), np.float32))


# ------------------------------------------------------------------------- training
def test_training_learns_and_is_deterministic(tmp_path: Path) -> None:
    n = 24
    x, p = _maps(n), _route_poses(n)
    cfg = PoseTrainConfig(iterations=60, **dict(TINY, dropout=0.0))  # type: ignore[arg-type]
    r1 = train_posenet(x, p, cfg, val=(x[:8], p[:8]), run_dir=tmp_path / "a")
    first = np.mean([r["loss"] for r in r1.log[:3]])
    last = np.mean([r["loss"] for r in r1.log[-3:]])
    assert last < 0.6 * first
    # Better than always answering the mean training pose.
    mean_pose = np.tile(np.r_[p[:, :3].mean(0), pose_statistics(p)["q_ref"]], (n, 1))
    e_mean, e_net = evaluate_poses(mean_pose, p), evaluate_poses(predict_poses(r1.model, x), p)
    assert e_net.mean_translation < 0.7 * e_mean.mean_translation
    assert e_net.mean_rotation < 0.7 * e_mean.mean_rotation
    assert np.isfinite(r1.log[-1]["val_mean_t"])
    log = (tmp_path / "a" / "loss_log.csv").read_text().splitlines()
    assert log[0].startswith("iteration,loss,loss_x,loss_q,s_x,s_q")
    assert len(log) == 61
    r2 = train_posenet(x, p, dataclasses.replace(cfg, iterations=5))
    r3 = train_posenet(x, p, dataclasses.replace(cfg, iterations=5))
    for a, b in zip(r2.model.state_dict().values(), r3.model.state_dict().values()):
        torch.testing.assert_close(a, b)
    assert (tmp_path / "a" / "model.pt").is_file()
    pred = predict_poses(load_posenet(tmp_path / "a" / "model.pt"), x)
    np.testing.assert_allclose(pred, predict_poses(r1.model, x), atol=1e-5)
    assert r1.iterations_per_second > 0


def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    n = 20
    x, p = _maps(n), _route_poses(n)
    base = dict(TINY, dropout=0.5, loss="learned")
    full = train_posenet(x, p, PoseTrainConfig(iterations=6, **base),  # type: ignore[arg-type]
                         run_dir=tmp_path / "full")
    train_posenet(x, p, PoseTrainConfig(iterations=4, **base),  # type: ignore[arg-type]
                  run_dir=tmp_path / "part")
    resumed = train_posenet(x, p, PoseTrainConfig(iterations=6, **base),  # type: ignore[arg-type]
                            run_dir=tmp_path / "part")
    assert resumed.new_iterations == 2 and resumed.iterations == 6
    for (k, a), b in zip(full.model.state_dict().items(), resumed.model.state_dict().values()):
        torch.testing.assert_close(a, b, msg=k)
    assert [r["loss"] for r in full.log] == pytest.approx([r["loss"] for r in resumed.log])
    assert resumed.log[-1]["s_q"] != -3.0  # learned weights moved and were restored
    with pytest.raises(FileExistsError, match="resume"):
        train_posenet(x, p, PoseTrainConfig(iterations=6, **base),  # type: ignore[arg-type]
                      run_dir=tmp_path / "part", resume=False)
    with pytest.raises(CheckpointError, match="beta"):
        train_posenet(x, p, PoseTrainConfig(iterations=8, **dict(base, beta=1.0)),  # type: ignore[arg-type]
                      run_dir=tmp_path / "part")
    with pytest.raises(CheckpointError, match="different data"):
        train_posenet(x[:10], p[:10], PoseTrainConfig(iterations=8, **base),  # type: ignore[arg-type]
                      run_dir=tmp_path / "part")


def test_aux_heads_train(tmp_path: Path) -> None:
    x, p = _maps(10), _route_poses(10)
    cfg = PoseTrainConfig(iterations=2, **dict(TINY, aux_heads=True, norm="lrn"))  # type: ignore[arg-type]
    r = train_posenet(x, p, cfg)
    assert r.model.aux1 is not None and len(r.log) == 2


def test_training_bad_input() -> None:
    x, p = _maps(6), _route_poses(6)
    cfg = PoseTrainConfig(iterations=1, **TINY)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="missing"):
        train_posenet(x, None, cfg)
    nan = p.copy()
    nan[2, 0] = np.nan
    with pytest.raises(NonFiniteError, match="row 2"):
        train_posenet(x, nan, cfg)
    zero = p.copy()
    zero[3, 3:] = 0
    with pytest.raises(ParameterError, match="zero norm"):
        train_posenet(x, zero, cfg)
    with pytest.raises(ShapeError, match="6 inputs but 5 poses"):
        train_posenet(x, p[:5], cfg)
    with pytest.raises(ParameterError, match="iterations"):
        PoseTrainConfig(iterations=0)
    with pytest.raises(ParameterError, match="preset"):
        PoseTrainConfig.from_preset("fast")
    paper = PoseTrainConfig.from_preset("paper")
    assert (paper.lr, paper.batch_size, paper.iterations) == (1e-4, 75, 15000)
    assert paper.input_size == 256
    assert PoseTrainConfig.from_dict(paper.to_dict()) == paper


# ------------------------------------------------------------------------- features
def test_feature_cache_runs_extractor_once_per_image(tmp_path: Path) -> None:
    calls: list[int] = []

    def fn(images: np.ndarray) -> np.ndarray:
        calls.append(images.shape[0])
        return images.mean(axis=-1).astype(np.float32) / 255.0

    imgs = np.random.default_rng(0).integers(0, 255, (10, 32, 32, 3), dtype=np.uint8)
    cache = FeatureCache(fn, key="toy", cache_dir=tmp_path, batch_size=4, progress=False)
    m1 = cache(imgs)
    m2 = cache(imgs)
    assert sum(calls) == 10 and cache.calls == 10 and m1 is m2
    # A new cache object on the same directory loads from disk.
    cache2 = FeatureCache(fn, key="toy", cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(cache2(imgs), m1)
    assert sum(calls) == 10 and cache2.calls == 0
    # Different images are computed.
    cache(imgs[:3] // 2)
    assert sum(calls) == 13
    # Many epochs of training see the cached maps: no further extractor calls.
    cfg = PoseTrainConfig(iterations=6, **dict(TINY, batch_size=4))  # type: ignore[arg-type]
    train_posenet(cache(imgs), _route_poses(10), cfg)
    assert sum(calls) == 13
    with pytest.raises(ShapeError, match="returned"):
        FeatureCache(lambda im: im[:1].mean(-1), progress=False)(imgs)
    with pytest.raises(TypeError):
        FeatureCache(3)  # type: ignore[arg-type]


def test_fused_features_from_the_cyclegan_extractor() -> None:
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G

    torch.manual_seed(0)
    fx = FeatureExtractor(define_G(ngf=4, n_blocks=1), layers=("conv3",), image_size=32,
                          out_size=16, device="cpu")
    fn = fused_feature_fn(fx, "conv3")
    imgs = np.random.default_rng(1).integers(0, 255, (6, 24, 24, 3), dtype=np.uint8)
    maps = FeatureCache(fn, progress=False)(imgs)
    assert maps.shape == (6, 16, 16) and maps.dtype == np.float32
    np.testing.assert_allclose(maps, fx.extract(imgs)["conv3"], rtol=1e-5, atol=1e-6)
    cfg = PoseTrainConfig(iterations=2, **dict(TINY, input_size=32))  # type: ignore[arg-type]
    r = train_posenet(maps, _route_poses(6), cfg)
    assert predict_poses(r.model, maps).shape == (6, 7)
    with pytest.raises(ParameterError, match="conv9"):
        fused_feature_fn(fx, "conv9")(imgs)
    with pytest.raises(TypeError):
        fused_feature_fn(object())


# ------------------------------------------------------------------------- comparison
def _tiny_route(tmp_path: Path, poses: bool = True):  # noqa: ANN202
    from ganloc.data.base import Route

    n = 12
    p = _route_poses(n)
    images = {}
    for k, cond in enumerate(["sunny", "overcast", "night"]):
        d = tmp_path / cond
        d.mkdir()
        paths = []
        for i in range(n):
            img = np.full((32, 32, 3), 30 + 60 * k, np.uint8)
            img[:, int(i * 31 / (n - 1))] = 255 - 40 * k
            f = d / f"{i:03d}.png"
            cv2.imwrite(str(f), img)
            paths.append(f)
        images[cond] = paths
    return Route("tiny", images, poses={c: p for c in images} if poses else None)


def test_compare_on_route(tmp_path: Path) -> None:
    route = _tiny_route(tmp_path)
    cfg = PoseTrainConfig(iterations=3, **dict(TINY, input_size=32))  # type: ignore[arg-type]
    feats = FeatureCache(lambda im: im.mean(-1).astype(np.float32) / 255.0, progress=False)
    res = compare_on_route(route, ["sunny", "overcast"], "night", features=feats, config=cfg,
                           run_dir=tmp_path / "runs")
    assert set(res.errors["night"]) == {"PoseNet", "PoseNet++", "Ours"}
    assert res.train_conditions["PoseNet++"] == ["sunny", "overcast"]
    assert res.train_conditions["PoseNet"] == ["sunny"] == res.train_conditions["Ours"]
    assert res.predictions["night"]["Ours"].shape == (12, 7)
    np.testing.assert_allclose(res.errors["night"]["Ours"].translation,
                               np.linalg.norm(res.predictions["night"]["Ours"][:, :3]
                                              - res.gt["night"][:, :3], axis=1))
    assert feats.calls == 24  # sunny (train) and night (test), once each
    assert "| night |" in pose_table(res.errors)
    two = compare_on_route(route, ["sunny"], ["overcast", "night"], features=feats, config=cfg,
                           methods=["Ours"])
    assert set(two.errors) == {"overcast", "night"} and feats.calls == 36
    assert (tmp_path / "runs" / "PoseNetpp" / "last.pt").is_file()
    with pytest.raises(GanlocValueError, match="winter"):
        compare_on_route(route, ["sunny"], "winter", features=feats, config=cfg)
    with pytest.raises(ParameterError, match="also used as training"):
        compare_on_route(route, ["sunny"], "sunny", features=feats, config=cfg)
    with pytest.raises(ParameterError, match="features"):
        compare_on_route(route, ["sunny"], "night", config=cfg)
    with pytest.raises(ParameterError, match="methods"):
        compare_on_route(route, ["sunny"], "night", config=cfg, methods=["NetVLAD"])


def test_compare_on_route_without_poses(tmp_path: Path) -> None:
    from ganloc.data.base import DatasetError

    route = _tiny_route(tmp_path, poses=False)
    cfg = PoseTrainConfig(iterations=1, **TINY)  # type: ignore[arg-type]
    with pytest.raises(DatasetError, match="no 6-DoF poses"):
        compare_on_route(route, ["sunny"], "night", config=cfg, methods=["PoseNet"])


def test_compare_on_route_photometric_copies(tmp_path: Path) -> None:
    route = _tiny_route(tmp_path)
    cfg = PoseTrainConfig(iterations=2, **dict(TINY, input_size=32))  # type: ignore[arg-type]
    feats = FeatureCache(lambda im: im.mean(-1).astype(np.float32) / 255.0, progress=False)
    res = compare_on_route(route, ["sunny"], "night", features=feats, config=cfg,
                           methods=["Ours", "PoseNet"], augment=2)
    # sunny's 12 training images, their 2 x 12 copies, night's 12 test images
    assert feats.calls == 48
    assert set(res.errors["night"]) == {"Ours", "PoseNet"}
    with pytest.raises(ParameterError, match="augment"):
        compare_on_route(route, ["sunny"], "night", features=feats, config=cfg, augment=-1)


def test_regressor_beats_mean_pose_on_held_out_frames(tmp_path: Path) -> None:
    """On held-out places of the training condition a trained regressor interpolates."""
    from ganloc.data.base import Route

    n = 40
    p = _route_poses(n)
    d = tmp_path / "day"
    d.mkdir()
    paths = []
    for i in range(n):  # a bright bar that moves with the position along the route
        img = np.full((32, 32, 3), 40, np.uint8)
        img[:, int(i * 31 / (n - 1))] = 230
        cv2.imwrite(str(d / f"{i:03d}.png"), img)
        paths.append(d / f"{i:03d}.png")
    route = Route("bar", {"day": paths, "dusk": paths}, poses={"day": p, "dusk": p})
    cfg = PoseTrainConfig(iterations=150, **dict(TINY, input_size=32, dropout=0.0))  # type: ignore[arg-type]
    res = compare_on_route(route, ["day"], "dusk", config=cfg, methods=["PoseNet"],
                           baselines=["Mean pose"], holdout_every=4)
    held = res.errors["day (held-out frames)"]
    assert held["PoseNet"].mean_translation < held["Mean pose"].mean_translation / 2
