"""Multi-condition CycleGAN training: config, losses, pool, sampling, step, run dir, resume."""

from __future__ import annotations

import copy
import csv
import itertools
import json
import math
import shutil

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ganloc.exceptions import ParameterError
from ganloc.models import load_generator
from ganloc.training import (
    LOSS_COLUMNS,
    CycleGANConfig,
    CycleGANTrainer,
    GANLoss,
    ImagePool,
    UnpairedSampler,
)
from ganloc.training.losses import feature_consistency_loss, feature_indices
from ganloc.utils import CheckpointError

torch.set_num_threads(1)


def images(rng: np.random.Generator, n: int, size: int = 40) -> list[np.ndarray]:
    """Smooth random colour images (blurred noise), uint8 RGB."""
    out = []
    for _ in range(n):
        im = rng.integers(0, 256, (size // 4, size // 4, 3), dtype=np.uint8)
        out.append(cv2.resize(im, (size, size), interpolation=cv2.INTER_LINEAR))
    return out


def image_files(rng: np.random.Generator, root, conditions, size: int) -> dict[str, list]:
    """Two :func:`images` per condition written as ``root/<condition>/<i>.png``."""
    paths: dict[str, list] = {}
    for cond in conditions:
        paths[cond] = []
        for i, im in enumerate(images(rng, 2, size)):
            p = root / cond / f"{i}.png"
            p.parent.mkdir(exist_ok=True)
            cv2.imwrite(str(p), im)
            paths[cond].append(p)
    return paths


@pytest.fixture
def domains(rng: np.random.Generator) -> tuple[dict[str, list[np.ndarray]], list[np.ndarray]]:
    return {"summer": images(rng, 3), "fall": images(rng, 2), "winter": images(rng, 1)}, images(
        rng, 3
    )


def tiny(**kw) -> CycleGANConfig:
    return CycleGANConfig.from_preset("tiny", threads=1, **kw)


# ------------------------------------------------------------------ config
def test_presets() -> None:
    p = CycleGANConfig.from_preset("paper")
    assert (p.lr, p.beta1, p.beta2, p.eps) == (2e-4, 0.9, 0.999, 1e-10)
    assert (p.lambda_cycle, p.lambda_identity, p.pool_size, p.batch_size) == (20.0, 0.0, 50, 1)
    assert (p.image_size, p.ngf, p.n_blocks, p.gan_mode, p.lr_policy) == (
        256,
        64,
        9,
        "lsgan",
        "constant",
    )
    c = CycleGANConfig.from_preset("cyclegan")
    assert (c.beta1, c.beta2, c.lr_policy, c.lambda_cycle, c.lambda_identity) == (
        0.5,
        0.999,
        "linear",
        10.0,
        5.0,
    )
    assert CycleGANConfig() == CycleGANConfig.from_preset("paper").replace(preset="custom")
    t = CycleGANConfig.from_preset("tiny", n_iters=7)
    assert t.n_iters == 7 and t.preset == "tiny"
    assert CycleGANConfig.from_dict(json.loads(t.to_json())) == t
    with pytest.raises(ParameterError, match="preset"):
        CycleGANConfig.from_preset("nope")
    with pytest.raises(ParameterError, match="unknown CycleGAN config keys"):
        CycleGANConfig.from_preset("paper", lamda_cycle=3)


@pytest.mark.parametrize(
    "bad, exc, match",
    [
        ({"image_size": 30}, ParameterError, "multiple of 4"),
        ({"gan_mode": "wgan"}, ParameterError, "gan_mode"),
        ({"lr": -1.0}, ParameterError, "lr"),
        ({"beta1": 1.0}, ParameterError, "beta1"),
        ({"n_blocks": 1.5}, TypeError, "n_blocks"),
        ({"load_size": 20, "image_size": 32}, ParameterError, "load_size"),
        ({"amp": "fp16"}, ParameterError, "amp"),
        ({"flip": 1}, TypeError, "flip"),
    ],
)
def test_config_validation(bad, exc, match) -> None:
    with pytest.raises(exc, match=match):
        CycleGANConfig(**bad)


def test_linear_decay_schedule(domains, tmp_path) -> None:
    cfg = tiny(lr_policy="linear", n_iters=2, n_iters_decay=3, lr=1e-3, checkpoint_every=0)
    t = CycleGANTrainer(cfg, *domains, run_dir=tmp_path)
    t.train(progress=False)
    # CycleGAN's rule 1 - max(0, t - n_iters) / (n_iters_decay + 1), hand-computed
    # at iterations t = 0..4: 1, 1, 1, 1 - 1/4, 1 - 2/4; next (t = 5): 1 - 3/4
    assert [h["lr"] for h in t.history] == pytest.approx([1e-3, 1e-3, 1e-3, 0.75e-3, 0.5e-3])
    assert t.opt_D.param_groups[0]["lr"] == pytest.approx(0.25e-3)


# ------------------------------------------------------------------ losses and pool
def test_gan_losses_by_hand() -> None:
    p = torch.tensor([[0.3, -1.2], [2.0, 0.0]])
    assert GANLoss("lsgan")(p, True).item() == pytest.approx(float(((p - 1) ** 2).mean()))
    assert GANLoss("lsgan")(p, False).item() == pytest.approx(float((p**2).mean()))
    sig = 1 / (1 + np.exp(-p.numpy().astype(np.float64)))
    assert GANLoss("vanilla")(p, True).item() == pytest.approx(float(-np.log(sig).mean()), rel=1e-6)
    assert GANLoss("vanilla")(p, False).item() == pytest.approx(
        float(-np.log(1 - sig).mean()), rel=1e-6
    )
    with pytest.raises(ParameterError):
        GANLoss("hinge")


def test_image_pool_behaviour() -> None:
    pool = ImagePool(3)
    rng = np.random.default_rng(0)
    seen = [torch.full((1, 1, 2, 2), float(i)) for i in range(40)]
    for i in range(3):  # filling: returns its input
        assert torch.equal(pool.query(seen[i], rng), seen[i])
    assert len(pool) == 3
    returned_old = 0
    for i in range(3, 40):
        before = {float(x.flatten()[0]) for x in pool.images}
        out = float(pool.query(seen[i], rng).flatten()[0])
        after = {float(x.flatten()[0]) for x in pool.images}
        if out == i:  # new image passed through, pool unchanged
            assert after == before
        else:  # an old image came out and the new one took its place
            returned_old += 1
            assert out in before and i in after and out not in after and len(pool) == 3
    assert 8 <= returned_old <= 29  # about half of 37 (binomial, p = 0.5)
    state = pool.state_dict()
    q = ImagePool(3)
    q.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(pool.images, q.images))
    with pytest.raises(CheckpointError, match="pool_size"):
        ImagePool(4).load_state_dict(state)
    assert torch.equal(ImagePool(0).query(seen[5], rng), seen[5])


# ------------------------------------------------------------------ sampling
def test_balanced_sampling() -> None:
    dom_a = {
        "big": [np.zeros((4, 4, 3), np.uint8)] * 10,
        "mid": [np.zeros((4, 4, 3), np.uint8)] * 3,
        "one": [np.zeros((4, 4, 3), np.uint8)],
    }
    s = UnpairedSampler(dom_a, [np.zeros((4, 4, 3), np.uint8)] * 5, seed=3)
    picks = [s.pick_a(p) for p in range(3 * 30)]
    for block in range(30):  # every block of M = 3 picks has each condition once
        assert sorted(c for c, _ in picks[3 * block : 3 * block + 3]) == [0, 1, 2]
    for c, n in ((0, 10), (1, 3)):  # within a condition: permutations epoch by epoch
        idx = [i for cc, i in picks if cc == c]
        for e in range(len(idx) // n):
            assert sorted(idx[e * n : (e + 1) * n]) == list(range(n))
    b = [s.pick_b(p) for p in range(10)]
    assert sorted(b[:5]) == list(range(5)) and sorted(b[5:]) == list(range(5))
    # counter-based: a fresh sampler gives the same picks
    s2 = UnpairedSampler(dom_a, [np.zeros((4, 4, 3), np.uint8)] * 5, seed=3)
    assert [s2.pick_a(p) for p in range(20, 40)] == picks[20:40]
    # unbalanced: uniform over the union (big condition dominates)
    u = UnpairedSampler(dom_a, [np.zeros((4, 4, 3), np.uint8)], seed=3, balanced=False)
    counts = np.bincount([u.pick_a(p)[0] for p in range(14 * 5)], minlength=3)
    assert counts.tolist() == [50, 15, 5]


def test_augmentation_crop_and_flip(rng: np.random.Generator) -> None:
    img = rng.integers(0, 256, (36, 36, 3), dtype=np.uint8)
    s = UnpairedSampler({"a": [img]}, [img], seed=0)
    a, b, conds = s.batch(0, 2, "crop", 32, 36, True)
    assert a.shape == (2, 32, 32, 3) and conds == ["a", "a"]
    for crop in a:  # each crop is a (possibly flipped) window of the original
        found = any(
            np.array_equal(crop, w) or np.array_equal(crop[:, ::-1], w)
            for y in range(5)
            for x in range(5)
            for w in [img[y : y + 32, x : x + 32]]
        )
        assert found
    r, _, _ = s.batch(0, 1, "resize", 16, 36, False)
    np.testing.assert_array_equal(r[0], cv2.resize(img, (16, 16), interpolation=cv2.INTER_AREA))


def test_input_validation(rng: np.random.Generator, tmp_path) -> None:
    good = images(rng, 2)
    with pytest.raises(TypeError, match="domain_a"):
        CycleGANTrainer(tiny(), good, good)  # type: ignore[arg-type]
    with pytest.raises(ParameterError, match="no images"):
        CycleGANTrainer(tiny(), {"a": []}, good)
    with pytest.raises(TypeError, match="uint8"):
        CycleGANTrainer(tiny(), {"a": [g.astype(np.float32) for g in good]}, good)
    with pytest.raises(FileNotFoundError, match="missing.png"):
        CycleGANTrainer(tiny(), {"a": good}, [tmp_path / "missing.png"])
    with pytest.raises(TypeError, match="config"):
        CycleGANTrainer({"ngf": 4}, {"a": good}, good)  # type: ignore[arg-type]


# ------------------------------------------------------------------ the training step
def reference_official_step(nets, opts, real_a, real_b, lam, gan_mode) -> list[float]:
    """The official CycleGANModel.optimize_parameters, written out directly (pool off)."""
    G_A, G_B, D_A, D_B = nets
    opt_G, opt_D = opts
    crit = torch.nn.MSELoss() if gan_mode == "lsgan" else torch.nn.BCEWithLogitsLoss()

    def gan(pred, real):
        return crit(pred, torch.ones_like(pred) if real else torch.zeros_like(pred))

    fake_B = G_A(real_a)
    rec_A = G_B(fake_B)
    fake_A = G_B(real_b)
    rec_B = G_A(fake_A)
    for p in itertools.chain(D_A.parameters(), D_B.parameters()):
        p.requires_grad = False
    opt_G.zero_grad()
    l_ga, l_gb = gan(D_A(fake_B), True), gan(D_B(fake_A), True)
    l_ca, l_cb = F.l1_loss(rec_A, real_a) * lam, F.l1_loss(rec_B, real_b) * lam
    loss_G = l_ga + l_gb + l_ca + l_cb
    loss_G.backward()
    opt_G.step()
    for p in itertools.chain(D_A.parameters(), D_B.parameters()):
        p.requires_grad = True
    opt_D.zero_grad()
    l_da = (gan(D_A(real_b), True) + gan(D_A(fake_B.detach()), False)) * 0.5
    l_da.backward()
    l_db = (gan(D_B(real_a), True) + gan(D_B(fake_A.detach()), False)) * 0.5
    l_db.backward()
    opt_D.step()
    return [
        loss_G.item(),
        l_ga.item(),
        l_gb.item(),
        l_ca.item(),
        l_cb.item(),
        l_da.item(),
        l_db.item(),
    ]


@pytest.mark.parametrize("gan_mode", ["lsgan", "vanilla"])
def test_train_step_equals_official_algorithm(domains, gan_mode) -> None:
    cfg = tiny(pool_size=0, gan_mode=gan_mode, amp="none")
    t = CycleGANTrainer(cfg, *domains)
    nets = [copy.deepcopy(n) for n in (t.G_A, t.G_B, t.D_A, t.D_B)]
    opts = (
        torch.optim.Adam(
            itertools.chain(nets[0].parameters(), nets[1].parameters()),
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            eps=cfg.eps,
        ),
        torch.optim.Adam(
            itertools.chain(nets[2].parameters(), nets[3].parameters()),
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            eps=cfg.eps,
        ),
    )
    for _ in range(3):
        a, b, _ = t.next_batch()
        ours = t.train_step(a, b)
        ref = reference_official_step(nets, opts, a, b, cfg.lambda_cycle, gan_mode)
        t.iteration += 1
        got = [ours[k] for k in ("G", "G_A", "G_B", "cycle_A", "cycle_B", "D_A", "D_B")]
        assert got == pytest.approx(ref, rel=1e-5, abs=1e-6)
    for net, ref_net in zip((t.G_A, t.G_B, t.D_A, t.D_B), nets):
        for (k, v), (_, w) in zip(net.state_dict().items(), ref_net.state_dict().items()):
            torch.testing.assert_close(v, w, rtol=1e-4, atol=1e-6, msg=k)


def test_identity_loss(domains) -> None:
    t = CycleGANTrainer(tiny(lambda_identity=2.5, amp="none"), *domains)
    a, b, _ = t.next_batch()
    with torch.no_grad():
        expect_a = F.l1_loss(t.G_A(b), b).item() * 2.5
    losses = t.train_step(a, b)
    assert losses["idt_A"] == pytest.approx(expect_a, rel=1e-5)
    assert losses["G"] == pytest.approx(sum(losses[k] for k in LOSS_COLUMNS[1:8]), rel=1e-5)


def test_feature_consistency_loss(domains) -> None:
    """L_feat (beyond the paper): 0 for identical translations, the logged term otherwise."""
    t = CycleGANTrainer(tiny(lambda_feature=3.0, feature_layer="conv2", amp="none"), *domains)
    a, b, _ = t.next_batch()
    assert feature_indices(t.G_A, "conv2") == [1, 4]  # conv1, conv2 (the conv outputs)
    with torch.no_grad():
        assert feature_consistency_loss(t.G_A, a, a, b, b, "conv2").item() == 0.0
        fake_b, fake_a = t.G_A(a), t.G_B(b)
        expect = feature_consistency_loss(t.G_A, a, fake_b, b, fake_a, "conv2").item()
        # independent computation: instance-normalised conv outputs of G_A, per layer
        def z(x, upto):
            return F.instance_norm(t.G_A.model[: upto + 1](x))
        ref = sum(F.l1_loss(z(x, i), z(y, i)).item()
                  for x, y in ((a, fake_b), (b, fake_a)) for i in (1, 4)) / 2
    assert expect == pytest.approx(ref, rel=1e-5)
    assert expect > 0
    losses = t.train_step(a, b)
    assert losses["feat"] == pytest.approx(3.0 * expect, rel=1e-4)
    assert losses["G"] == pytest.approx(sum(losses[k] for k in LOSS_COLUMNS[1:8]), rel=1e-5)
    off = CycleGANTrainer(tiny(amp="none"), *domains)
    assert off.train_step(*off.next_batch()[:2])["feat"] == 0.0


@pytest.mark.parametrize("layer", ["conv4", "res2", "uconv1", 3])
def test_feature_layer_validated(layer) -> None:
    with pytest.raises(ParameterError, match="feature_layer"):
        tiny(feature_layer=layer)  # the tiny preset has one residual block


# ------------------------------------------------------------------ run dir and resume
def read_losses(path):
    with open(path, newline="") as fh:
        return [
            [r["iteration"], *(r[k] for k in LOSS_COLUMNS), r["lr"]] for r in csv.DictReader(fh)
        ]


def test_run_directory_outputs(domains, tmp_path) -> None:
    cfg = tiny(n_iters=4, sample_every=2, plot_every=2)
    run = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "run").train(progress=False)
    info = json.loads((run / "config.json").read_text())
    assert info["config"] == cfg.to_dict()
    assert info["conditions"] == ["summer", "fall", "winter"]
    rows = read_losses(run / "losses.csv")
    assert [int(r[0]) for r in rows] == [1, 2, 3, 4]
    assert all(math.isfinite(float(x)) for r in rows for x in r)
    for png in ("loss_curve.png", "translations.png", "samples/iter_0000002.png"):
        assert cv2.imread(str(run / png)) is not None, png
    state = torch.load(run / "checkpoints" / "latest.pt", weights_only=True)
    assert state["iteration"] == 4 and set(state) >= {
        "G_A",
        "G_B",
        "D_A",
        "D_B",
        "opt_G",
        "opt_D",
        "sched_G",
        "sched_D",
        "pool_A",
        "pool_B",
        "rng",
    }
    assert state["pool_A"]["images"].shape == (4, 3, 32, 32)  # full pool of 4
    g = load_generator(run / "latest_net_G_A.pth")  # official layout, strict
    assert g.ngf == 4 and g.n_blocks == 1
    g2 = load_generator(run / "checkpoints" / "latest.pt", key="G_B")
    assert torch.equal(g2.state_dict()["model.1.weight"], state["G_B"]["model.1.weight"])


def test_default_run_dir_never_overwrites(domains, tmp_path) -> None:
    t1 = CycleGANTrainer(tiny(n_iters=1), *domains, runs_root=tmp_path)
    t2 = CycleGANTrainer(tiny(n_iters=1), *domains, runs_root=tmp_path)
    assert t1.run_dir != t2.run_dir and t1.run_dir.parent == tmp_path / "cyclegan"


def test_resume_reproduces_uninterrupted_run(domains, tmp_path) -> None:
    # a small pool (fills up, then random swaps), identity loss and linear decay exercise
    # every piece of state
    cfg = tiny(
        n_iters=3,
        n_iters_decay=3,
        lr_policy="linear",
        pool_size=2,
        lambda_identity=1.0,
        checkpoint_every=3,
        seed=7,
    )
    full = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "full")
    full.train(progress=False)
    part = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "part")
    part.train(until=3, progress=False)
    ckpt = tmp_path / "part" / "checkpoints" / "at3.pt"
    shutil.copy(tmp_path / "part" / "checkpoints" / "latest.pt", ckpt)
    # the interrupted process went on for a while after its checkpoint, then died
    part.train(until=5, progress=False)
    resumed = CycleGANTrainer.resume(ckpt, *domains)
    assert resumed.iteration == 3 and resumed.run_dir == tmp_path / "part"
    resumed.train(progress=False)
    a, b = (
        read_losses(tmp_path / "full" / "losses.csv"),
        read_losses(tmp_path / "part" / "losses.csv"),
    )
    assert len(a) == 6 and a == b  # bit for bit (the CSV holds repr() of each float)
    for k, net in resumed.nets.items():
        for (n, v), (_, w) in zip(net.state_dict().items(), full.nets[k].state_dict().items()):
            assert torch.equal(v, w), (k, n)
    assert [h["G"] for h in resumed.history] == [h["G"] for h in full.history]


def test_bad_checkpoints(domains, tmp_path) -> None:
    run = CycleGANTrainer(tiny(n_iters=1), *domains, run_dir=tmp_path / "r").train(progress=False)
    ckpt = run / "checkpoints" / "latest.pt"
    data = ckpt.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) * 2 // 3])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        CycleGANTrainer.resume(tmp_path / "trunc.pt", *domains)
    # 4 KiB of garbage mid-file: whatever the layout, it hits tensor payloads (64 bytes can
    # land in a zip entry's header padding, which the reader skips: the content is intact)
    flipped = bytearray(data)
    flipped[len(flipped) // 2 : len(flipped) // 2 + 4096] = b"\xff" * 4096
    (tmp_path / "corrupt.pt").write_bytes(bytes(flipped))
    with pytest.raises(CheckpointError):
        CycleGANTrainer.resume(tmp_path / "corrupt.pt", *domains)
    # one flipped bit inside a weight tensor's payload (the zip container does not notice)
    payload = torch.load(ckpt, weights_only=True)["G_A"]["model.1.weight"].numpy().tobytes()[:32]
    pos = data.index(payload) + 5
    bitflip = bytearray(data)
    bitflip[pos] ^= 0x01
    (tmp_path / "bitflip.pt").write_bytes(bytes(bitflip))
    with pytest.raises(CheckpointError, match="checksum"):
        CycleGANTrainer.resume(tmp_path / "bitflip.pt", *domains)
    with pytest.raises(CheckpointError, match="not a ganloc CycleGAN"):
        CycleGANTrainer.resume(run / "latest_net_G_A.pth", *domains)
    with pytest.raises(FileNotFoundError):
        CycleGANTrainer.resume(tmp_path / "none.pt", *domains)
    with pytest.raises(ParameterError, match="ngf"):
        CycleGANTrainer.resume(ckpt, *domains, ngf=8)


def test_train_from_image_paths(rng: np.random.Generator, tmp_path) -> None:
    paths = image_files(rng, tmp_path, ("day", "night", "spring"), 48)
    b = paths.pop("spring")
    t = CycleGANTrainer(tiny(n_iters=2, checkpoint_every=0), paths, b, run_dir=tmp_path / "run")
    t.train(progress=False)
    assert t.iteration == 2 and len(t.history) == 2
    out = t.translate(np.stack([cv2.imread(str(b[0]))[:, :, ::-1]]))
    assert out.shape == (1, 48, 48, 3) and out.dtype == np.uint8


def test_amp_auto_resolution() -> None:
    from ganloc.training.cyclegan import cpu_has_native_bf16, resolve_amp

    cpu = torch.device("cpu")
    assert resolve_amp("auto", cpu) == ("bf16" if cpu_has_native_bf16() else "none")
    assert resolve_amp("auto", torch.device("cuda")) == "none"
    assert resolve_amp("none", cpu) == "none" and resolve_amp("bf16", cpu) == "bf16"


def test_bf16_autocast_step_runs(domains) -> None:
    t = CycleGANTrainer(tiny(amp="bf16", channels_last=True), *domains)
    a, b, _ = t.next_batch()
    losses = t.train_step(a, b)
    assert all(math.isfinite(v) for v in losses.values())
    assert all(p.dtype == torch.float32 for p in t.G_A.parameters())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_training_step(domains) -> None:
    t = CycleGANTrainer(tiny(device=None), *domains)
    assert t.device.type == "cuda"
    a, b, _ = t.next_batch()
    assert all(math.isfinite(v) for v in t.train_step(a, b).values())


def test_from_route_uses_paths_and_reader(rng: np.random.Generator, tmp_path) -> None:
    data = pytest.importorskip("ganloc.data")
    paths = image_files(rng, tmp_path, ("summer", "fall", "spring"), 40)
    calls = []

    def reader(path):
        calls.append(str(path))
        return cv2.imread(str(path))[:, :, ::-1].copy()

    route = data.Route("toy", paths, reader=reader)
    t = CycleGANTrainer.from_route(
        tiny(n_iters=1), route, ["summer", "fall"], "spring", run_dir=tmp_path / "run"
    )
    assert t.sampler.conditions == ("summer", "fall") and t.sampler.sizes["B"] == 2
    t.train(progress=False)
    assert calls and all(c.endswith(".png") for c in calls)
    with pytest.raises(ParameterError, match="winter"):
        CycleGANTrainer.from_route(tiny(), route, ["winter"], "spring")


def test_keyboard_interrupt_checkpoints_only_whole_iterations(domains, tmp_path) -> None:
    cfg = tiny(n_iters=4, checkpoint_every=0, pool_size=2)
    full = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "full")
    full.train(progress=False)
    # Ctrl-C between iterations (while loading the 3rd batch): state of iteration 2 is saved
    t = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "int")
    real_next = t.next_batch

    def interrupted_next():
        if t.iteration == 2:
            raise KeyboardInterrupt
        return real_next()

    t.next_batch = interrupted_next  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        t.train(progress=False)
    ckpt = tmp_path / "int" / "checkpoints" / "latest.pt"
    assert torch.load(ckpt, weights_only=True)["iteration"] == 2
    resumed = CycleGANTrainer.resume(ckpt, *domains)
    resumed.train(progress=False)
    assert read_losses(tmp_path / "int" / "losses.csv") == read_losses(
        tmp_path / "full" / "losses.csv"
    )
    # Ctrl-C inside an iteration (G stepped, D not): nothing half-done is written
    t2 = CycleGANTrainer(cfg, *domains, run_dir=tmp_path / "mid")

    def boom():
        raise KeyboardInterrupt

    t2.opt_D.step = boom  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        t2.train(progress=False)
    assert not (tmp_path / "mid" / "checkpoints" / "latest.pt").exists()


def test_batch_of_two(domains, tmp_path) -> None:
    t = CycleGANTrainer(tiny(batch_size=2, n_iters=3, pool_size=3), *domains, run_dir=tmp_path)
    a, b, conds = t.next_batch()
    assert a.shape == (2, 3, 32, 32) and b.shape == (2, 3, 32, 32) and len(conds) == 2
    t.train(progress=False)
    assert len(t.pool_A) == 3 and len(t.history) == 3  # 6 fakes offered to a pool of 3
