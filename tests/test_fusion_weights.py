"""Fitted fusion weights (beyond the paper): the eigenproblem, batching, the extractor."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ganloc.exceptions import ParameterError, ShapeError
from ganloc.features import (
    FeatureExtractor,
    fit_fusion_weights,
    fused_score_matrix,
    select_layer,
)
from ganloc.features.weights import solve_fusion_weights
from ganloc.models.cyclegan import define_G


def test_solve_matches_scipy_generalised_eigh():
    scipy_linalg = pytest.importorskip("scipy.linalg")
    rng = np.random.default_rng(0)
    c = 6
    x = rng.normal(size=(c, 40))
    t = x @ x.T / 40
    y = rng.normal(size=(c, c))
    s, m = y @ y.T / c, 0.1 * np.eye(c)
    w = solve_fusion_weights(s, m, t, n_maps=2, ridge=0.0)
    vals, vecs = scipy_linalg.eigh((s - m), t)
    for k in range(2):
        ref = vecs[:, -1 - k] / np.linalg.norm(vecs[:, -1 - k])
        assert abs(float(np.dot(w[:, k], ref))) == pytest.approx(1.0, abs=1e-5)
    with pytest.raises(ParameterError, match="n_maps"):
        solve_fusion_weights(s, m, t, n_maps=7)


def test_planted_invariant_channel_wins():
    """Channel 0 carries the place, 1 the appearance, 2 the layout every place shares."""
    rng = np.random.default_rng(1)
    n, p = 200, 64
    place = rng.normal(size=(n, p))
    layout = rng.normal(size=p)
    za = np.stack([place, rng.normal(size=(n, p)), np.tile(layout, (n, 1))], 1)
    zb = np.stack([place + 0.3 * rng.normal(size=(n, p)), rng.normal(size=(n, p)),
                   np.tile(layout, (n, 1))], 1)
    s = np.einsum("ncp,ndp->cd", za, zb) / (n * p)
    m = za.mean(0) @ zb.mean(0).T / p
    t = (np.einsum("ncp,ndp->cd", za, za) + np.einsum("ncp,ndp->cd", zb, zb)) / (2 * n * p)
    w = solve_fusion_weights(s, m, t, n_maps=1)[:, 0]
    assert w[0] > 0.99 and abs(w[1]) < 0.1 and abs(w[2]) < 0.1


@pytest.fixture(scope="module")
def gen():
    torch.manual_seed(0)
    return define_G(ngf=4, n_blocks=1).eval()


@pytest.fixture(scope="module")
def pairs():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 255, (10, 32, 32, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-30, 30, a.shape), 0, 255).astype(np.uint8)
    return a, b


def test_batched_fit_equals_one_batch(gen, pairs):
    a, b = pairs
    w3 = fit_fusion_weights(gen, a, b, ["conv2"], n_maps=2, image_size=32, device="cpu",
                            batch_size=3)["conv2"]
    w10 = fit_fusion_weights(gen, a, b, ["conv2"], n_maps=2, image_size=32, device="cpu",
                             batch_size=10)["conv2"]
    assert w3.shape == (8, 2) and w3.dtype == np.float32
    np.testing.assert_allclose(w3, w10, atol=1e-4)
    with pytest.raises(ShapeError):
        fit_fusion_weights(gen, a, b[:5], ["conv2"], image_size=32, device="cpu")


def test_extractor_applies_weights(gen, pairs):
    a, _ = pairs
    rng = np.random.default_rng(3)
    w = rng.normal(size=(8, 3)).astype(np.float32)
    fx = FeatureExtractor(gen, layers=("conv2",), out_size=None, image_size=32, device="cpu",
                          weights={"conv2": w})
    got = fx.extract(a)["conv2"]
    assert got.shape == (10, 3, 16, 16)
    x = torch.from_numpy(a).permute(0, 3, 1, 2).float() / 127.5 - 1.0
    with torch.no_grad():
        act = gen.model[:5](x)  # conv2's convolution output (the "conv" tap)
    ref = torch.einsum("nchw,ck->nkhw", F.instance_norm(act), torch.from_numpy(w)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-4)
    one = FeatureExtractor(gen, layers=("conv2",), out_size=8, image_size=32, device="cpu",
                           weights={"conv2": w[:, 0]}).extract(a)["conv2"]
    assert one.shape == (10, 8, 8)
    with pytest.raises(ShapeError, match="weights"):
        FeatureExtractor(gen, layers=("conv2",), device="cpu", weights={"conv2": w[:5]})
    with pytest.raises(ParameterError, match="weights"):
        FeatureExtractor(gen, layers=("conv2",), device="cpu", weights={"conv3": w})


def test_fused_score_matrix_averages_maps():
    import ganloc

    rng = np.random.default_rng(4)
    q = rng.random((5, 2, 16, 16), dtype=np.float32)
    db = rng.random((7, 2, 16, 16), dtype=np.float32)
    ref = (ganloc.score_matrix(q[:, 0], db[:, 0]) + ganloc.score_matrix(q[:, 1], db[:, 1])) / 2
    np.testing.assert_allclose(fused_score_matrix(q, db), ref, rtol=1e-6)
    np.testing.assert_array_equal(fused_score_matrix(q[:, 0], db[:, 0]),
                                  ganloc.score_matrix(q[:, 0], db[:, 0]))
    with pytest.raises(ShapeError):
        fused_score_matrix(q, db[:, :1])


def test_select_layer_fitted(gen, pairs):
    a, b = pairs
    res = select_layer(gen, a, b, layers=("conv1", "conv2"), image_size=32, out_size=16,
                       device="cpu", progress=False, fusion="fitted", n_maps=(1, 2))
    assert res.fusion == "fitted" and res.n_maps in (1, 2)
    assert np.asarray(res.weights).shape == (gen.layers()[res.best_layer].channels, res.n_maps)
    assert set(res.f1_by_maps) == {"1", "2"}
    assert res.f1[res.best_layer] == max(res.f1_by_maps[str(res.n_maps)].values())
    with pytest.raises(ParameterError, match="fusion"):
        select_layer(gen, a, b, layers=("conv1",), image_size=32, device="cpu",
                     progress=False, fusion="magic")


def test_select_layer_combines_the_best_layers(gen, pairs):
    a, b = pairs
    res = select_layer(gen, a, b, layers=("conv1", "conv2", "conv3"), image_size=32,
                       out_size=16, device="cpu", progress=False, fusion="fitted",
                       n_maps=(1, 2), combine=2)
    assert len(res.layers) == 2 and next(iter(res.layers)) == res.best_layer
    f1s = [v["f1"] for v in res.layers.values()]
    assert f1s == sorted(f1s, reverse=True)
    assert f1s[1] >= min(res.f1.values())
    for ly, v in res.layers.items():
        assert np.asarray(v["weights"]).shape == (gen.layers()[ly].channels, v["n_maps"])
    with pytest.raises(ParameterError, match="combine"):
        select_layer(gen, a, b, layers=("conv1",), image_size=32, device="cpu",
                     progress=False, fusion="fitted", combine=0)


def test_grouped_scores_weigh_layers_equally():
    import ganloc

    rng = np.random.default_rng(5)
    q = rng.random((4, 3, 16, 16), dtype=np.float32)
    db = rng.random((6, 3, 16, 16), dtype=np.float32)
    s = [ganloc.score_matrix(q[:, k], db[:, k]) for k in range(3)]
    got = fused_score_matrix(q, db, groups=[1, 2])
    np.testing.assert_allclose(got, (s[0] + (s[1] + s[2]) / 2) / 2, rtol=1e-6)
    with pytest.raises(ShapeError, match="groups"):
        fused_score_matrix(q, db, groups=[1, 1])
