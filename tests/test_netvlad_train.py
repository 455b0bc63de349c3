"""The route-trained NetVLAD: ground-truth masks, k-means, learning, exact resume, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from ganloc.data.base import Route
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.models.netvlad_weights import load_netvlad
from ganloc.training.netvlad import (
    NetVLADTrainConfig,
    kmeans,
    route_triplet_masks,
    train_netvlad,
)
from ganloc.utils.checkpoint import CheckpointError


def _route(n: int, places_b: np.ndarray | None = None) -> Route:
    places = {"a": np.arange(n), "b": np.arange(n) if places_b is None else places_b}
    return Route("toy", {c: [f"/nonexistent/{c}/{i:03d}.png" for i in range(n)]
                         for c in ("a", "b")}, places=places, tolerance=1.0)


def test_route_triplet_masks_match_place_distances():
    pb = np.array([0, 1, 3, 4, 6, 7])  # condition b skips places
    r = _route(6, pb)
    pos, neg = route_triplet_masks(r, ["a", "b"], tolerance=1, negative_scale=2.0)
    place = np.concatenate([np.arange(6), pb])
    cond = np.repeat([0, 1], 6)
    dist = np.abs(place[:, None] - place[None, :])
    np.testing.assert_array_equal(pos, (dist <= 1) & (cond[:, None] != cond[None, :]))
    np.testing.assert_array_equal(neg, dist > 2)
    with pytest.raises(ParameterError, match="at least 2"):
        route_triplet_masks(r, ["a"], tolerance=1)


def test_kmeans_finds_separated_clusters():
    g = torch.Generator().manual_seed(0)
    true = torch.tensor([[5.0, 0.0], [0.0, 5.0], [-5.0, -5.0]])
    x = torch.cat([c + 0.1 * torch.randn(50, 2, generator=g) for c in true])
    c = kmeans(x, 3, 10, torch.Generator().manual_seed(1))
    d = torch.cdist(true, c)
    assert float(d.min(1).values.max()) < 0.1  # every true centre found
    with pytest.raises(ShapeError):
        kmeans(x[:2], 3, 1, g)


def _toy_data(n_places: int = 24, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two conditions of ``n_places`` blocky textures (a shared part + a place's own part);
    condition b is a darker, channel-swapped, noisier copy of a."""
    rng = np.random.default_rng(seed)
    base = 0.7 * rng.random((1, 8, 8, 3)) + 0.3 * rng.random((n_places, 8, 8, 3))
    big = np.kron(base, np.ones((1, 4, 4, 1)))  # 32 x 32
    a = np.clip(big + 0.15 * rng.standard_normal(big.shape), 0, 1)
    b = np.clip(0.6 * big[..., ::-1] + 0.2 + 0.15 * rng.standard_normal(big.shape), 0, 1)
    imgs = (np.concatenate([a, b]) * 255).astype(np.uint8)
    pos, neg = route_triplet_masks(_route(n_places), ["a", "b"], tolerance=0,
                                   negative_scale=1.0)
    return imgs, pos, neg


def test_training_learns_and_resumes_exactly(tmp_path):
    imgs, pos, neg = _toy_data()
    cfg = NetVLADTrainConfig.from_preset("tiny", iterations=40, checkpoint_every=20,
                                         refresh_every=10, progress=False, lr=1e-3)
    res = train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path / "full")
    assert res.iterations == 40 and len(res.log) == 40
    first = np.mean([r["loss"] for r in res.log[:5]])
    last = np.mean([r["loss"] for r in res.log[-5:]])
    assert last < 0.5 * first
    # the saved model loads through the common loader and describes the same
    m = load_netvlad(tmp_path / "full" / "model.pt")
    np.testing.assert_array_equal(m.describe(imgs[:4]), res.model.describe(imgs[:4]))

    # interrupted at 20 (checkpoint), then resumed: the same weights as the straight run
    half = NetVLADTrainConfig.from_dict({**cfg.to_dict(), "iterations": 20})
    train_netvlad(imgs, pos, neg, half, run_dir=tmp_path / "split")
    res2 = train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path / "split")
    assert res2.new_iterations == 20 and len(res2.log) == 40
    for k, v in res.model.state_dict().items():
        torch.testing.assert_close(res2.model.state_dict()[k], v, rtol=0, atol=0)
    assert [(r["iteration"], r["loss"], r["active"]) for r in res2.log] == \
        [(r["iteration"], r["loss"], r["active"]) for r in res.log]


def test_resume_between_log_rows_writes_the_same_log(tmp_path, monkeypatch):
    # killed right after the checkpoint at 6, between the log rows at 4 and 8: the resumed
    # run's row at 8 still averages steps 5..8
    import ganloc.training.netvlad as tn

    imgs, pos, neg = _toy_data(12)
    cfg = NetVLADTrainConfig.from_preset("tiny", iterations=12, checkpoint_every=6,
                                         log_every=4, refresh_every=5, progress=False)
    res = train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path / "full")
    write_log = tn._write_log

    def killed(*a, **kw):
        write_log(*a, **kw)
        raise KeyboardInterrupt

    monkeypatch.setattr(tn, "_write_log", killed)
    with pytest.raises(KeyboardInterrupt):
        train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path / "split")
    monkeypatch.setattr(tn, "_write_log", write_log)
    res2 = train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path / "split")
    assert res2.new_iterations == 6
    assert [r["iteration"] for r in res.log] == [4.0, 8.0, 12.0]
    assert [(r["iteration"], r["loss"], r["active"]) for r in res2.log] == \
        [(r["iteration"], r["loss"], r["active"]) for r in res.log]


def test_resume_refuses_other_setups(tmp_path):
    imgs, pos, neg = _toy_data(12)
    cfg = NetVLADTrainConfig.from_preset("tiny", progress=False)
    train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path)
    with pytest.raises(FileExistsError):
        train_netvlad(imgs, pos, neg, cfg, run_dir=tmp_path, resume=False)
    with pytest.raises(CheckpointError, match="margin"):
        train_netvlad(imgs, pos, neg, NetVLADTrainConfig.from_preset(
            "tiny", progress=False, margin=0.2), run_dir=tmp_path)
    imgs2 = imgs.copy()
    imgs2[0] ^= 1
    with pytest.raises(CheckpointError, match="other images"):
        train_netvlad(imgs2, pos, neg, cfg, run_dir=tmp_path)


def test_bad_inputs():
    imgs, pos, neg = _toy_data(12)
    cfg = NetVLADTrainConfig.from_preset("tiny", progress=False)
    with pytest.raises(TypeError, match="positive"):
        train_netvlad(imgs, pos.astype(np.uint8), neg, cfg)
    with pytest.raises(ShapeError, match=r"negative: expected \(24, 24\)"):
        train_netvlad(imgs, pos, neg[:5, :5], cfg)
    with pytest.raises(ShapeError, match="no training image has a positive"):
        train_netvlad(imgs, np.zeros_like(pos), neg, cfg)
    with pytest.raises(TypeError, match="images"):
        train_netvlad(imgs.astype(np.int32), pos, neg, cfg)
    with pytest.raises(ParameterError, match="negative_pool"):
        NetVLADTrainConfig(n_negatives=5, negative_pool=3)
    with pytest.raises(ParameterError, match="image_size"):
        NetVLADTrainConfig(image_size=(4, 64))
    with pytest.raises(ParameterError, match="unknown preset|unknown netvlad preset"):
        NetVLADTrainConfig.from_preset("huge")
