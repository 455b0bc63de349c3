"""The place-contrastive term of CycleGAN training (beyond the paper): loss, pairs, trainer."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from ganloc.data import Route
from ganloc.exceptions import DatasetError, ParameterError, ShapeError
from ganloc.pipeline.config import DEFAULTS, gan_config, place_input
from ganloc.training import CycleGANConfig, CycleGANTrainer
from ganloc.training.losses import place_contrastive_loss
from ganloc.training.sampling import PlaceSampler

torch.set_num_threads(1)


def places_and_views(rng: np.random.Generator, n: int, size: tuple[int, int] = (16, 32)
                     ) -> dict[str, list[np.ndarray]]:
    """n smooth random places; "winter" is each scene inverted, channels reversed, noisy.

    An appearance change a random encoder does not see through (its features of the two
    views are anti-correlated), unlike a brightness change that instance norm undoes.
    """
    summer, winter = [], []
    for _ in range(n):
        im = rng.integers(0, 256, (size[0] // 4, size[1] // 4, 3), dtype=np.uint8)
        im = cv2.resize(im, (size[1], size[0]), interpolation=cv2.INTER_LINEAR)
        summer.append(im)
        w = 255.0 - im[:, :, ::-1].astype(np.float64) + rng.normal(0, 25, im.shape)
        winter.append(np.clip(w, 0, 255).astype(np.uint8))
    return {"summer": summer, "winter": winter}


# ------------------------------------------------------------------ the loss
def test_loss_equals_hand_computed_infonce(rng: np.random.Generator) -> None:
    a = torch.from_numpy(rng.normal(size=(3, 2, 2, 3))).float()
    b = torch.from_numpy(rng.normal(size=(3, 2, 2, 3))).float()
    t = 0.5

    def desc(x: np.ndarray) -> np.ndarray:  # instance norm, flatten, unit length
        mu = x.mean(axis=(2, 3), keepdims=True)
        sd = np.sqrt(x.var(axis=(2, 3), keepdims=True) + 1e-5)
        z = ((x - mu) / sd).reshape(len(x), -1)
        return z / np.linalg.norm(z, axis=1, keepdims=True)

    za, zb = desc(a.double().numpy()), desc(b.double().numpy())
    s = za @ zb.T / t

    def ce(logits: np.ndarray) -> float:  # mean over rows of -log softmax at the diagonal
        m = logits.max(axis=1, keepdims=True)
        lse = (m + np.log(np.exp(logits - m).sum(axis=1, keepdims=True)))[:, 0]
        return float(np.mean(lse - np.diag(logits)))

    want = 0.5 * (ce(s) + ce(s.T))
    got = float(place_contrastive_loss(a, b, temperature=t))
    assert got == pytest.approx(want, rel=1e-5)


def test_loss_limits() -> None:
    x = torch.randn(4, 3, 5, 6)
    same = torch.randn(1, 3, 5, 6).expand(4, -1, -1, -1)
    # features that tell no place apart: log K
    assert float(place_contrastive_loss(same, same)) == pytest.approx(np.log(4), rel=1e-5)
    # a perfectly invariant, discriminative encoder: near 0 at a low temperature; the
    # instance norm makes the loss blind to each view's contrast and brightness
    assert float(place_contrastive_loss(x, 3 * x + 1, temperature=0.01)) < 1e-6
    with pytest.raises(ShapeError, match="feats_a"):
        place_contrastive_loss(x, x[:3])
    with pytest.raises(ShapeError, match="K >= 2"):
        place_contrastive_loss(x[:1], x[:1])
    with pytest.raises(ParameterError, match="temperature"):
        place_contrastive_loss(x, x, temperature=0.0)


# ------------------------------------------------------------------ the pairs
def test_place_sampler_draws(rng: np.random.Generator) -> None:
    views = places_and_views(rng, 5)
    views["fall"] = views["summer"]
    s = PlaceSampler(views, seed=3)
    d = s.draw(7, 4)
    assert d == PlaceSampler(views, seed=3).draw(7, 4)  # a function of (seed, iteration)
    assert d != s.draw(8, 4)
    assert len({i for i, _, _ in d}) == 4  # distinct places
    assert all(c1 != c2 for _, c1, c2 in d)  # two different conditions each
    assert len(s.draw(0, 50)) == 5  # at most every place once
    a, b = s.batch(7, 4)
    for (i, c1, c2), xa, xb in zip(d, a, b):
        assert np.array_equal(xa, views[s.conditions[c1]][i])
        assert np.array_equal(xb, views[s.conditions[c2]][i])


def test_place_sampler_jitter(rng: np.random.Generator) -> None:
    from ganloc.data.augment import photometric_copies

    views = places_and_views(rng, 6)
    s = PlaceSampler(views, seed=3)
    plain = s.batch(5, 6)
    a0, b0 = s.batch(5, 6, jitter=0.0)
    assert np.array_equal(a0, plain[0]) and np.array_equal(b0, plain[1])
    a1, b1 = s.batch(5, 6, jitter=1.0)  # every view a photometric copy of itself
    both = np.concatenate([a1, b1])
    orig = np.concatenate(plain)
    assert all(not np.array_equal(x, y) for x, y in zip(both, orig))
    # one copy per view, a function of (seed, iteration): the same call gives the same views
    again = s.batch(5, 6, jitter=1.0)
    assert np.array_equal(again[0], a1) and np.array_equal(again[1], b1)
    assert not np.array_equal(s.batch(6, 6, jitter=1.0)[0], s.batch(6, 6)[0])
    # the copies are photometric: each view is correlated with its original
    for x, y in zip(both, orig):
        assert np.corrcoef(x.ravel().astype(float), y.ravel().astype(float))[0, 1] > 0.5
    # p = 0.5: some views changed, the rest bit-identical (over several iterations)
    changed = [not np.array_equal(x, y) for it in range(8)
               for x, y in zip(np.concatenate(s.batch(it, 6, jitter=0.5)),
                               np.concatenate(s.batch(it, 6)))]
    assert 0.2 < np.mean(changed) < 0.8
    for bad in (1.5, -0.1, float("nan"), True):
        with pytest.raises(ParameterError, match="jitter"):
            s.batch(0, 2, jitter=bad)
    assert photometric_copies(orig[:1], 1).shape == orig[:1].shape


def test_place_sampler_validation(rng: np.random.Generator) -> None:
    views = places_and_views(rng, 3)
    with pytest.raises(ParameterError, match="at least 2 conditions"):
        PlaceSampler({"summer": views["summer"]})
    with pytest.raises(ParameterError, match="same places"):
        PlaceSampler({"summer": views["summer"], "winter": views["winter"][:2]})
    with pytest.raises(ParameterError, match="at least 2 places"):
        PlaceSampler({"summer": views["summer"][:1], "winter": views["winter"][:1]})
    with pytest.raises(TypeError, match="places"):
        PlaceSampler([views["summer"]])  # type: ignore[arg-type]


def test_route_paired_images(tmp_path) -> None:
    paths = {c: [tmp_path / f"{c}{i}.png" for i in range(4)] for c in ("summer", "winter")}
    route = Route("toy", paths, places={"summer": np.array([5, 1, 3, 3]),
                                        "winter": np.array([3, 9, 5, 7])})
    got = route.paired_images(["summer", "winter", "summer"])
    # common places 3 and 5, in id order; the first image of place 3 in summer
    assert got == {"summer": [paths["summer"][2], paths["summer"][0]],
                   "winter": [paths["winter"][0], paths["winter"][2]]}
    lonely = Route("toy", paths, places={"summer": np.array([0, 1, 2, 3]),
                                         "winter": np.array([3, 4, 5, 6])})
    with pytest.raises(DatasetError, match="share 1 place"):
        lonely.paired_images(["summer", "winter"])


# ------------------------------------------------------------------ the trainer
def tiny(**kw) -> CycleGANConfig:
    fields = {"threads": 1, "amp": "none", "preprocess": "resize", "image_size": 16,
              "lambda_place": 1.0, "place_batch": 4, **kw}
    return CycleGANConfig.from_preset("tiny", **fields)


def test_trainer_needs_places(rng: np.random.Generator, tmp_path) -> None:
    views = places_and_views(rng, 4)
    with pytest.raises(ParameterError, match="places: lambda_place > 0"):
        CycleGANTrainer(tiny(), {"summer": views["summer"]}, views["winter"],
                        run_dir=tmp_path)
    # off by default: no pairs needed, the column stays 0
    t = CycleGANTrainer(CycleGANConfig.from_preset("tiny", threads=1, n_iters=1),
                        {"summer": views["summer"]}, views["winter"], run_dir=tmp_path / "off")
    t.train(progress=False)
    assert t.place_sampler is None and t.history[0]["place"] == 0.0


def test_place_term_teaches_the_encoder_to_tell_places_apart(rng: np.random.Generator,
                                                             tmp_path) -> None:
    views = places_and_views(rng, 8)
    # the place term alone (no adversarial or cycle loss): the control of the study
    cfg = tiny(n_iters=60, lambda_gan=0.0, lambda_cycle=0.0, place_size=[16, 32], lr=2e-3,
               place_temperature=0.2, place_batch=8, checkpoint_every=0, sample_every=0,
               plot_every=0)
    t = CycleGANTrainer(cfg, {"summer": views["summer"]}, views["winter"], run_dir=tmp_path,
                        places=views)
    with torch.no_grad():
        before = float(t.place_term())
    t.train(progress=False)
    t.iteration = 0  # the same places as the measurement before training
    with torch.no_grad():
        after = float(t.place_term())
    assert before > np.log(8) and after < 0.25 * before  # worse than chance -> learned
    # and G_AB's conv2 maps of the winter views now retrieve their summer place best
    enc = t.G_A.eval()
    idx = enc.layers()["conv2"].conv

    def maps(images: list[np.ndarray]) -> torch.Tensor:
        x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 127.5 - 1
        with torch.no_grad():
            for i, m in enumerate(enc.model):
                x = m(x)
                if i == idx:
                    return F.normalize(F.instance_norm(x).flatten(1), dim=1)
        raise AssertionError

    sim = maps(views["winter"]) @ maps(views["summer"]).T
    assert (sim.argmax(1) == torch.arange(8)).float().mean() >= 0.75


def test_resume_with_place_term_reproduces_run(rng: np.random.Generator, tmp_path) -> None:
    views = places_and_views(rng, 5)
    dom = ({"summer": views["summer"]}, views["winter"])
    cfg = tiny(n_iters=4, checkpoint_every=2, place_size=[16, 32])
    full = CycleGANTrainer(cfg, *dom, run_dir=tmp_path / "full", places=views)
    full.train(progress=False)
    part = CycleGANTrainer(cfg, *dom, run_dir=tmp_path / "part", places=views)
    part.train(until=2, progress=False)
    ckpt = tmp_path / "part" / "checkpoints" / "at2.pt"
    shutil.copy(tmp_path / "part" / "checkpoints" / "latest.pt", ckpt)
    resumed = CycleGANTrainer.resume(ckpt, *dom, places=views)
    resumed.train(progress=False)
    assert [h["place"] for h in resumed.history] == [h["place"] for h in full.history]
    assert all(h["place"] > 0 for h in full.history)
    for k, net in resumed.nets.items():
        for v, w in zip(net.state_dict().values(), full.nets[k].state_dict().values()):
            assert torch.equal(v, w), k


def test_resume_with_place_jitter_reproduces_run(rng: np.random.Generator, tmp_path) -> None:
    views = places_and_views(rng, 5)
    dom = ({"summer": views["summer"]}, views["winter"])
    cfg = tiny(n_iters=4, checkpoint_every=2, place_jitter=0.5)
    full = CycleGANTrainer(cfg, *dom, run_dir=tmp_path / "full", places=views)
    full.train(progress=False)
    plain = CycleGANTrainer(tiny(n_iters=4), *dom, run_dir=tmp_path / "plain", places=views)
    plain.train(progress=False)
    assert [h["place"] for h in full.history] != [h["place"] for h in plain.history]
    part = CycleGANTrainer(cfg, *dom, run_dir=tmp_path / "part", places=views)
    part.train(until=2, progress=False)
    resumed = CycleGANTrainer.resume(tmp_path / "part" / "checkpoints" / "latest.pt", *dom,
                                     places=views)
    resumed.train(progress=False)
    assert [h["place"] for h in resumed.history] == [h["place"] for h in full.history]


def test_from_route_pairs_the_route(rng: np.random.Generator, tmp_path) -> None:
    views = places_and_views(rng, 4)
    paths = {}
    for c, ims in views.items():
        paths[c] = []
        for i, im in enumerate(ims):
            p = tmp_path / c / f"{i}.png"
            p.parent.mkdir(exist_ok=True)
            cv2.imwrite(str(p), im[:, :, ::-1])
            paths[c].append(p)
    route = Route("toy", paths)  # equal counts: frame index = place id
    t = CycleGANTrainer.from_route(tiny(n_iters=1), route, ["summer"], "winter",
                                   run_dir=tmp_path / "run")
    assert t.place_sampler is not None
    assert t.place_sampler.conditions == ("summer", "winter")
    a, _ = t.place_sampler.batch(0, 4)
    assert a.shape == (4, 16, 32, 3)
    t.train(progress=False)
    assert t.history[0]["place"] > 0


def test_pipeline_place_size_follows_the_feature_input() -> None:
    import copy

    cfg = copy.deepcopy(DEFAULTS)
    cfg["gan"]["preset"] = "cpu"  # a preset without the term
    assert place_input(cfg) == {}  # off: nothing changes
    cfg["gan"]["overrides"] = {"lambda_place": 2.0}
    cfg["features"]["image_size"] = [32, 64]
    assert place_input(cfg) == {"place_size": [32, 64]}
    assert gan_config(cfg).place_size == [32, 64] and gan_config(cfg).lambda_place == 2.0
    cfg["features"]["image_size"] = 128
    assert gan_config(cfg).place_size == [128, 128]
    cfg["gan"]["overrides"]["place_size"] = [16, 16]  # an explicit size wins
    assert gan_config(cfg).place_size == [16, 16]


@pytest.mark.parametrize("bad, match", [
    ({"place_batch": 1}, "place_batch"),
    ({"place_temperature": 0.0}, "place_temperature"),
    ({"place_layers": ["uconv1"]}, "place_layers"),
    ({"place_layers": []}, "place_layers"),
    ({"place_size": [30, 64]}, "place_size"),
    ({"lambda_place": -1.0}, "lambda_place"),
    ({"lambda_gan": float("nan")}, "lambda_gan"),
    ({"place_jitter": 1.5}, "place_jitter"),
    ({"place_jitter": -0.1}, "place_jitter"),
])
def test_place_config_validation(bad, match) -> None:
    with pytest.raises(ParameterError, match=match):
        CycleGANConfig.from_preset("tiny", **bad)


def test_shipped_configurations_state_the_place_term() -> None:
    from pathlib import Path

    from ganloc.pipeline.config import load_config

    configs = Path(__file__).resolve().parent.parent / "configs"
    nordland = gan_config(load_config(configs / "nordland-64x32.toml",
                                      overrides=({"data": {"root": "frames"}},)))
    # the CPU Nordland config trains with the term at the feature input size (README)
    assert nordland.lambda_place == 10.0 and nordland.place_size == [32, 64]
    demo = gan_config(load_config())  # the demo (cpu-demo): the term at 64 x 64, 8 places
    assert (demo.lambda_place, demo.place_batch, demo.place_size) == (1.0, 8, [64, 64])
    assert place_input(load_config()) == {}  # its own place_size wins over the features'
    for name in ("nordland-paper", "vkitti-paper", "robotcar-paper"):
        assert gan_config(load_config(configs / f"{name}.toml")).lambda_place == 0.0  # the paper


def test_report_names_the_objective_terms() -> None:
    from ganloc.pipeline.report import gan_objective

    paper = gan_objective(CycleGANConfig.from_preset("paper").to_dict())
    assert paper == "Objective: lsgan adversarial; cycle consistency omega = 20."
    ours = gan_objective(CycleGANConfig.from_preset(
        "cpu", lambda_place=10.0, place_size=[32, 64], lambda_gan=0.0).to_dict())
    assert "lsgan adversarial x 0" in ours
    assert "place-contrastive lambda_p = 10, 16 paired places per iteration at 32 x 64 " \
           "(beyond the paper)" in ours
