"""CycleGAN benchmarks: training-iteration time vs a plain official step, and conv3 throughput.

Sub-commands (all CPU unless ``--device`` says otherwise; nothing is written to the repo):

``step``
    Seconds per training iteration (batch 1, both generators and discriminators updated)
    for each ``--sizes`` x ``--ngfs`` combination, 9 residual blocks, ndf = ngf:

    * ``plain``    - a direct implementation of the official ``CycleGANModel.optimize_parameters``
      (written here from its description: forward, frozen Ds, backward_G, step, backward_D_A,
      backward_D_B, step; Python-random image pool; target tensors by ``expand_as``),
      on the same networks;
    * ``ours``     - ``CycleGANTrainer.train_step``, float32;
    * ``ours+cl``  - channels-last memory format;
    * ``ours+bf16`` - bfloat16 autocast of the network forward passes;
    * ``ours+bf16+cl``.

    Variants are interleaved (one iteration of each per round, ``--reps`` rounds after
    ``--warmup`` rounds), and the median is reported, since the machine may be shared.

``quality``
    Does bf16 autocast hurt training? The same run (same init, data, pool draws) for
    ``--iters`` iterations in float32 and in bf16; reports the mean losses over the last
    half and the relative gap of the cycle losses, plus the cosine similarity of the first
    step's generator gradients.

``features``
    ``FeatureExtractor`` throughput (images/s) at conv3 for 256 x 256 inputs (ngf 64,
    9-block G; the network runs only up to conv3), float32 and channels-last.

Usage::

    python benches/bench_cyclegan.py step --sizes 128 256 --ngfs 32 64 --reps 3
    python benches/bench_cyclegan.py quality --iters 40
    python benches/bench_cyclegan.py features
"""

from __future__ import annotations

import argparse
import itertools
import json
import platform
import random
import statistics
import time
from typing import Any, Callable

import numpy as np
import torch
from ganloc.features import FeatureExtractor
from ganloc.models import define_G
from ganloc.training import CycleGANConfig, CycleGANTrainer
from torch import nn


# ---------------------------------------------------------------------- the plain step
class PlainGANLoss(nn.Module):
    """Official GANLoss: label buffers expanded to the prediction, MSE or BCE-with-logits."""

    def __init__(self, gan_mode: str = "lsgan") -> None:
        super().__init__()
        self.register_buffer("real_label", torch.tensor(1.0))
        self.register_buffer("fake_label", torch.tensor(0.0))
        self.loss = nn.MSELoss() if gan_mode == "lsgan" else nn.BCEWithLogitsLoss()

    def __call__(self, prediction: torch.Tensor, target_is_real: bool) -> torch.Tensor:
        target = self.real_label if target_is_real else self.fake_label
        return self.loss(prediction, target.expand_as(prediction))


class PlainPool:
    """Official ImagePool (Python ``random``)."""

    def __init__(self, size: int) -> None:
        self.size, self.images = size, []

    def query(self, images: torch.Tensor) -> torch.Tensor:
        if self.size == 0:
            return images
        out = []
        for image in images:
            image = torch.unsqueeze(image.data, 0)
            if len(self.images) < self.size:
                self.images.append(image)
                out.append(image)
            elif random.uniform(0, 1) > 0.5:
                k = random.randint(0, self.size - 1)
                tmp = self.images[k].clone()
                self.images[k] = image
                out.append(tmp)
            else:
                out.append(image)
        return torch.cat(out, 0)


class PlainCycleGAN:
    """The official training step, written out as upstream structures it."""

    def __init__(self, nets: dict[str, nn.Module], cfg: CycleGANConfig) -> None:
        self.netG_A, self.netG_B, self.netD_A, self.netD_B = (
            nets[k] for k in ("G_A", "G_B", "D_A", "D_B")
        )
        self.criterionGAN = PlainGANLoss(cfg.gan_mode)
        self.criterionCycle = nn.L1Loss()
        self.criterionIdt = nn.L1Loss()
        self.lambda_A = self.lambda_B = cfg.lambda_cycle
        self.lambda_idt = cfg.lambda_identity / cfg.lambda_cycle if cfg.lambda_cycle else 0.0
        self.optimizer_G = torch.optim.Adam(
            itertools.chain(self.netG_A.parameters(), self.netG_B.parameters()),
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            eps=cfg.eps,
        )
        self.optimizer_D = torch.optim.Adam(
            itertools.chain(self.netD_A.parameters(), self.netD_B.parameters()),
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            eps=cfg.eps,
        )
        self.fake_A_pool, self.fake_B_pool = PlainPool(cfg.pool_size), PlainPool(cfg.pool_size)

    def set_input(self, a: torch.Tensor, b: torch.Tensor) -> None:
        self.real_A, self.real_B = a, b

    def forward(self) -> None:
        self.fake_B = self.netG_A(self.real_A)
        self.rec_A = self.netG_B(self.fake_B)
        self.fake_A = self.netG_B(self.real_B)
        self.rec_B = self.netG_A(self.fake_A)

    @staticmethod
    def set_requires_grad(nets: list[nn.Module], flag: bool) -> None:
        for net in nets:
            for p in net.parameters():
                p.requires_grad = flag

    def backward_D_basic(
        self, netD: nn.Module, real: torch.Tensor, fake: torch.Tensor
    ) -> torch.Tensor:
        loss_D = (
            self.criterionGAN(netD(real), True) + self.criterionGAN(netD(fake.detach()), False)
        ) * 0.5
        loss_D.backward()
        return loss_D

    def backward_G(self) -> None:
        if self.lambda_idt > 0:
            self.loss_idt_A = (
                self.criterionIdt(self.netG_A(self.real_B), self.real_B)
                * self.lambda_B
                * self.lambda_idt
            )
            self.loss_idt_B = (
                self.criterionIdt(self.netG_B(self.real_A), self.real_A)
                * self.lambda_A
                * self.lambda_idt
            )
        else:
            self.loss_idt_A = self.loss_idt_B = 0
        self.loss_G_A = self.criterionGAN(self.netD_A(self.fake_B), True)
        self.loss_G_B = self.criterionGAN(self.netD_B(self.fake_A), True)
        self.loss_cycle_A = self.criterionCycle(self.rec_A, self.real_A) * self.lambda_A
        self.loss_cycle_B = self.criterionCycle(self.rec_B, self.real_B) * self.lambda_B
        self.loss_G = (
            self.loss_G_A
            + self.loss_G_B
            + self.loss_cycle_A
            + self.loss_cycle_B
            + self.loss_idt_A
            + self.loss_idt_B
        )
        self.loss_G.backward()

    def optimize_parameters(self) -> None:
        self.forward()
        self.set_requires_grad([self.netD_A, self.netD_B], False)
        self.optimizer_G.zero_grad()
        self.backward_G()
        self.optimizer_G.step()
        self.set_requires_grad([self.netD_A, self.netD_B], True)
        self.optimizer_D.zero_grad()
        self.loss_D_A = self.backward_D_basic(
            self.netD_A, self.real_B, self.fake_B_pool.query(self.fake_B)
        )
        self.loss_D_B = self.backward_D_basic(
            self.netD_B, self.real_A, self.fake_A_pool.query(self.fake_A)
        )
        self.optimizer_D.step()


# ---------------------------------------------------------------------- helpers
def _images(n: int, size: int, seed: int = 0) -> list[np.ndarray]:
    import cv2

    rng = np.random.default_rng(seed)
    return [
        cv2.resize(rng.integers(0, 256, (size // 8, size // 8, 3), dtype=np.uint8), (size, size))
        for _ in range(n)
    ]


def _trainer(size: int, ngf: int, device: str, **kw: Any) -> CycleGANTrainer:
    kw.setdefault("amp", "none")  # float32 unless a variant asks for bf16
    cfg = CycleGANConfig.from_preset(
        "paper", image_size=size, load_size=size + size // 8, ngf=ngf, ndf=ngf, device=device, **kw
    )
    return CycleGANTrainer(
        cfg,
        {"A1": _images(4, size + size // 8, 1), "A2": _images(4, size + size // 8, 2)},
        _images(4, size + size // 8, 3),
    )


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def cmd_step(args: argparse.Namespace) -> dict[str, Any]:
    results: dict[str, Any] = {}
    for size, ngf in itertools.product(args.sizes, args.ngfs):
        variants: dict[str, Callable[[], None]] = {}
        base = _trainer(size, ngf, args.device)
        a, b, _ = base.next_batch()
        plain = PlainCycleGAN(
            {k: v for k, v in _trainer(size, ngf, args.device).nets.items()}, base.config
        )
        plain.set_input(a, b)
        variants["plain"] = plain.optimize_parameters
        variants["ours"] = lambda t=base, a=a, b=b: t.train_step(a, b) and None
        for name, kw in (
            ("ours+cl", {"channels_last": True}),
            ("ours+bf16", {"amp": "bf16"}),
            ("ours+bf16+cl", {"amp": "bf16", "channels_last": True}),
        ):
            if name in args.skip:
                continue
            t = _trainer(size, ngf, args.device, **kw)
            aa, bb, _ = t.next_batch()
            variants[name] = lambda t=t, aa=aa, bb=bb: t.train_step(aa, bb) and None
        times: dict[str, list[float]] = {k: [] for k in variants}
        for rnd in range(args.warmup + args.reps):
            for name, fn in variants.items():
                _sync(args.device)
                t0 = time.perf_counter()
                fn()
                _sync(args.device)
                dt = time.perf_counter() - t0
                if rnd >= args.warmup:
                    times[name].append(dt)
            print(
                f"  {size}px ngf {ngf} round {rnd}: "
                + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items() if v),
                flush=True,
            )
        med = {k: statistics.median(v) for k, v in times.items()}
        results[f"{size}px_ngf{ngf}"] = {
            "median_s": med,
            "all_s": times,
            "speedup_vs_plain": {k: med["plain"] / v for k, v in med.items()},
        }
        print(
            f"{size}x{size} ngf {ngf}: "
            + ", ".join(f"{k} {v:.3f}s ({med['plain'] / v:.2f}x)" for k, v in med.items()),
            flush=True,
        )
    return results


def _nordland(root: str, n: int) -> tuple[dict[str, list[np.ndarray]], list[np.ndarray]] | None:
    from pathlib import Path

    import cv2

    r = Path(root)
    if not (r / "summer").is_dir():
        return None
    names = sorted(p.name for p in (r / "summer").glob("images-*.png"))
    out = {"summer": [], "winter": []}
    for name in names:
        ims = {c: cv2.imread(str(r / c / name))[:, :, ::-1] for c in out}
        if min(im.mean() for im in ims.values()) < 5:  # tunnel frames
            continue
        for c in out:
            out[c].append(np.ascontiguousarray(ims[c]))
        if len(out["summer"]) == n:
            break
    return {"summer": out["summer"]}, out["winter"]


def cmd_quality(args: argparse.Namespace) -> dict[str, Any]:
    data = _nordland(args.nordland, 200)
    if data is None:
        data = ({"A1": _images(50, 72, 1), "A2": _images(50, 72, 2)}, _images(50, 72, 3))
    runs: dict[str, list[dict[str, float]]] = {}
    grads: dict[str, torch.Tensor] = {}
    for name, amp, seed in (("fp32", "none", 0), ("bf16", "bf16", 0), ("fp32_seed1", "none", 1)):
        cfg = CycleGANConfig.from_preset(
            "cpu",
            amp=amp,
            seed=seed,
            ngf=args.ngf,
            ndf=args.ngf,
            n_blocks=args.blocks,
            image_size=args.size,
            load_size=args.size + args.size // 8,
            device=args.device,
        )
        t = CycleGANTrainer(cfg, *data)
        hist = []
        for it in range(args.iters):
            a, b, _ = t.next_batch()
            hist.append(t.train_step(a, b))
            if it == 0:  # generator gradients of the very first step (same weights and data)
                grads[name] = torch.cat([p.grad.flatten().float() for p in t.G_A.parameters()])
            t.iteration += 1
            t.sched_G.step()
            t.sched_D.step()
        runs[name] = hist
        print(f"  {name}: done", flush=True)
    half = args.iters // 2
    keys = ("G", "cycle_A", "cycle_B", "D_A", "D_B")
    out: dict[str, Any] = {
        "data": "nordland summer->winter" if "summer" in data[0] else "synthetic",
        "iters": args.iters,
    }
    for name, hist in runs.items():
        out[name] = {k: float(np.mean([h[k] for h in hist[half:]])) for k in keys}
    for name in ("bf16", "fp32_seed1"):
        out[f"gap_{name}_vs_fp32"] = {
            k: abs(out[name][k] - out["fp32"][k]) / abs(out["fp32"][k]) for k in keys
        }
    out["first_step_grad_cosine_bf16_vs_fp32"] = torch.nn.functional.cosine_similarity(
        grads["fp32"], grads["bf16"], dim=0
    ).item()
    print(json.dumps(out, indent=2))
    return out


def cmd_features(args: argparse.Namespace) -> dict[str, Any]:
    torch.manual_seed(0)
    g = define_G(ngf=64, n_blocks=9).eval()
    imgs = np.stack(_images(args.n, 256, 5))
    x_all = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 127.5 - 1

    def hooked_full_forward() -> np.ndarray:
        """What users of the official code do: whole G forward + a hook on model.9."""
        out: list[torch.Tensor] = []
        h = g.model[9].register_forward_hook(lambda m, i, o: out.append(o.sum(1)))
        with torch.no_grad():
            for k in range(0, args.n, args.batch):
                g(x_all[k : k + args.batch])
        h.remove()
        return torch.cat(out).numpy()

    res: dict[str, Any] = {}
    ts = []
    for _ in range(args.reps + 1):
        t0 = time.perf_counter()
        ref = hooked_full_forward()
        ts.append(time.perf_counter() - t0)
    res["full_forward_hook"] = {"images_per_s": args.n / statistics.median(ts[1:]), "all_s": ts}
    print(f"conv3 full G forward + hook: {res['full_forward_hook']['images_per_s']:.1f} images/s")
    for name, kw in (
        ("extractor_fp32", {}),
        ("extractor_channels_last", {"channels_last": True}),
        ("extractor_bf16", {"amp": "bf16"}),
    ):
        fx = FeatureExtractor(
            g, layers=("conv3",), device=args.device, batch_size=args.batch, out_size=None, **kw
        )
        fx.extract(imgs[: args.batch])  # warm-up
        ts = []
        for _ in range(args.reps):
            t0 = time.perf_counter()
            maps = fx.extract(imgs)["conv3"]
            ts.append(time.perf_counter() - t0)
        rel = float(np.linalg.norm(maps - ref) / np.linalg.norm(ref))
        res[name] = {
            "images_per_s": args.n / statistics.median(ts),
            "all_s": ts,
            "rel_error_vs_fp32": rel,
        }
        print(
            f"conv3 {name}: {res[name]['images_per_s']:.1f} images/s "
            f"(relative difference to float32 maps {rel:.2e})",
            flush=True,
        )
    return res


def cmd_layers(args: argparse.Namespace) -> dict[str, Any]:
    """Train a small CycleGAN on Nordland summer -> winter, then rank layers for every tap."""
    from pathlib import Path

    import cv2
    from ganloc import score_matrix
    from ganloc.evaluation import metrics
    from ganloc.features import select_layer
    from ganloc.training.cyclegan import CycleGANTrainer

    root = Path(args.nordland)
    names = sorted(p.name for p in (root / "summer").glob("images-*.png"))
    keep = []
    for name in names:
        ims = [cv2.imread(str(root / c / name)) for c in ("summer", "winter")]
        if min(im.mean() for im in ims) >= 5:  # drop the near-black tunnel frames
            keep.append(name)
    train, test = (
        keep[: args.train_frames],
        keep[args.train_frames :][:: args.stride][: args.places],
    )
    cfg = CycleGANConfig.from_preset(
        "cpu",
        n_iters=args.iters,
        image_size=64,
        load_size=72,
        seed=args.seed,
        device=args.device,
        checkpoint_every=0,
        sample_every=0,
        plot_every=0,
    )
    t = CycleGANTrainer(
        cfg,
        {"summer": [root / "summer" / n for n in train]},
        [root / "winter" / n for n in train],
        run_dir=Path(args.out) / "cyclegan",
    )
    t0 = time.perf_counter()
    t.train(progress=False)
    train_s = time.perf_counter() - t0

    def load(c: str) -> np.ndarray:
        return np.stack([cv2.imread(str(root / c / n))[:, :, ::-1] for n in test])

    summer, winter = load("summer"), load("winter")
    res: dict[str, Any] = {
        "seed": args.seed,
        "iters": args.iters,
        "train_seconds": train_s,
        "places": len(test),
        "tolerance": args.tolerance,
        "amp": t.amp,
    }
    gt = metrics.gt_from_tolerance(len(test), len(test), args.tolerance)

    def gray(a):
        return (
            np.stack(
                [
                    cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (64, 64))  # noqa: E731
                    for im in a
                ]
            ).astype(np.float32)
            / 255
        )

    raw = metrics.evaluate(score_matrix(gray(winter), gray(summer)), gt, ks=(1,))
    res["raw_pixel_ssim_f1"] = raw.max_f1
    for tap in ("relu", "norm", "conv"):
        sel = select_layer(
            t.G_A,
            summer,
            winter,
            tap=tap,
            tolerance=args.tolerance,
            image_size=(64, 64),
            out_size=(64, 64),
            labels=("summer", "winter"),
            out_dir=Path(args.out) / f"tap_{tap}",
            progress=False,
            device=args.device,
        )
        res[f"tap_{tap}"] = {"best": sel.best_layer, "f1": sel.f1}
        print(
            f"tap {tap}: best {sel.best_layer} "
            + " ".join(f"{k}={v:.3f}" for k, v in sel.f1.items()),
            flush=True,
        )
    print(f"raw-pixel SSIM F1 {raw.max_f1:.3f}; training {train_s:.0f} s", flush=True)
    return res


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", default=None, help="write the results here")
    sub = ap.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("step")
    s.add_argument("--sizes", type=int, nargs="+", default=[128, 256])
    s.add_argument("--ngfs", type=int, nargs="+", default=[32, 64])
    s.add_argument("--reps", type=int, default=3)
    s.add_argument("--warmup", type=int, default=1)
    s.add_argument("--skip", nargs="*", default=[])
    q = sub.add_parser("quality")
    q.add_argument("--iters", type=int, default=40)
    q.add_argument("--size", type=int, default=64)
    q.add_argument("--ngf", type=int, default=16)
    q.add_argument("--blocks", type=int, default=3)
    q.add_argument(
        "--nordland",
        default="../shared/data/nordland-64x32",
        help="use these Nordland summer/winter frames when present",
    )
    f = sub.add_parser("features")
    f.add_argument("--n", type=int, default=32)
    f.add_argument("--batch", type=int, default=8)
    f.add_argument("--reps", type=int, default=3)
    la = sub.add_parser("layers")
    la.add_argument("--nordland", default="../shared/data/nordland-64x32")
    la.add_argument("--iters", type=int, default=1500)
    la.add_argument("--train-frames", type=int, default=1000)
    la.add_argument("--stride", type=int, default=2)
    la.add_argument("--places", type=int, default=400)
    la.add_argument("--tolerance", type=int, default=1)
    la.add_argument("--seed", type=int, default=0)
    la.add_argument("--out", default="/tmp/ganloc-bench-cyclegan")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(
        f"torch {torch.__version__}, {platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} threads, device {args.device}",
        flush=True,
    )
    res = {
        "step": cmd_step,
        "quality": cmd_quality,
        "features": cmd_features,
        "layers": cmd_layers,
    }[args.cmd](args)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
