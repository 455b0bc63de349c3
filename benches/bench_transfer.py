"""Pretrained weights with no training: transfer across data and robustness to how frames differ.

    python benches/bench_transfer.py [--weights nordland-64x32 demo] [--threads 1]

For each shipped weights set (generator + fitted read-out, ``ganloc.models.bundle``), with
nothing trained or fitted on the frames it is evaluated on:

1. **Nordland 64 x 32** (summer database, winter queries, dark frames dropped), the test
   stretch of the three-stretch protocol (``bench_protocol.STRETCHES["test"]``): max F1 of
   the fused maps (fused-map SSIM) beside raw-pixel SSIM on the same frames, for the frames
   as they are and for perturbations of how a user's frames may differ from the ones the
   weights saw (applied to the queries and the database alike unless said otherwise):

   * ``resize_area`` / ``resize_linear``: the frames enlarged 2x (bicubic) and shrunk back by
     the user's own resize, cv2.INTER_AREA or bilinear;
   * ``bright_+25%`` (queries only, clipped), ``gamma_0.7`` / ``gamma_1.5`` (queries only);
   * ``shift_2px``: queries shifted 2 pixels sideways (edge replicated), as Nordland's frames
     shift laterally between seasons.

2. **The demo route** (synthetic, 128 x 128; rain queries vs the summer database, the
   demo's route: seed 0, 200 frames): the same weights, the other way across the
   synthetic-to-real gap.

Results: ``benches/results/transfer.json``; a table in benches/README.md between
``<!-- transfer:begin -->`` / ``<!-- transfer:end -->``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Any, Callable

import bench_invariance as inv
import cv2
import ganloc
import numpy as np
import torch
from _results import write_block
from bench_protocol import STRETCHES
from ganloc.data import generate_synthetic_route, load_route
from ganloc.evaluation import metrics
from ganloc.localization import FusedFeatures

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "transfer.json"


def _resize_back(interp: int) -> Callable[[np.ndarray], np.ndarray]:
    def f(im: np.ndarray) -> np.ndarray:
        h, w = im.shape[:2]
        big = cv2.resize(im, (2 * w, 2 * h), interpolation=cv2.INTER_CUBIC)
        return cv2.resize(big, (w, h), interpolation=interp)
    return f


def _gamma(g: float) -> Callable[[np.ndarray], np.ndarray]:
    lut = np.round(255.0 * (np.arange(256) / 255.0) ** g).astype(np.uint8)
    return lambda im: lut[im]


def _shift(px: int) -> Callable[[np.ndarray], np.ndarray]:
    def f(im: np.ndarray) -> np.ndarray:
        return np.concatenate([np.repeat(im[:, :1], px, axis=1), im[:, :-px]], axis=1)
    return f


#: name -> (function of one (H, W, 3) uint8 image, applied to the database too?)
PERTURBATIONS: dict[str, tuple[Callable[[np.ndarray], np.ndarray], bool]] = {
    "none": (lambda im: im, True),
    "resize_area": (_resize_back(cv2.INTER_AREA), True),
    "resize_linear": (_resize_back(cv2.INTER_LINEAR), True),
    "bright_+25%": (lambda im: np.clip(im.astype(np.int32) * 5 // 4, 0, 255).astype(np.uint8),
                    False),
    "gamma_0.7": (_gamma(0.7), False),
    "gamma_1.5": (_gamma(1.5), False),
    "shift_2px": (_shift(2), False),
}


def scores(feats: FusedFeatures, q: np.ndarray, db: np.ndarray, gt: Any) -> dict[str, float]:
    """Max F1 of the fused maps and of raw-pixel SSIM."""
    s = feats.score(feats.extract(q), feats.extract(db))
    raw = ganloc.score_matrix(inv.gray(q), inv.gray(db))
    return {"ours": float(metrics.evaluate(s, gt).max_f1),
            "ssim": float(metrics.evaluate(raw, gt).max_f1)}


def nordland(feats: FusedFeatures) -> dict[str, Any]:
    route = load_route("nordland", inv.DATA).filter_dark(5.0)
    n = route.n_images("summer")
    a, b = STRETCHES["test"]
    r = route.subset(np.arange(int(round(a * n)), int(round(b * n))))
    q0, db0 = r.load_images("winter"), r.load_images("summer")
    gt = metrics.gt_from_lists(r.ground_truth("winter", "summer", inv.TOLERANCE),
                               r.n_images("summer"))
    out: dict[str, Any] = {"n_places": int(r.n_images("summer"))}
    for name, (f, both) in PERTURBATIONS.items():
        q = np.stack([f(im) for im in q0])
        db = np.stack([f(im) for im in db0]) if both else db0
        out[name] = scores(feats, q, db, gt)
        print(f"  nordland {name}: {out[name]}", flush=True)
    return out


def demo_route(feats: FusedFeatures, work: Path) -> dict[str, Any]:
    route = generate_synthetic_route(work / "demo-route", n_frames=200, size=128, seed=0,
                                     conditions=["summer", "rain"], progress=False,
                                     overwrite=True)
    gt = metrics.gt_from_lists(route.ground_truth("rain", "summer", 2),
                               route.n_images("summer"))
    res = scores(feats, route.load_images("rain"), route.load_images("summer"), gt)
    print(f"  demo route rain: {res}", flush=True)
    return res


def markdown(res: dict[str, Any]) -> str:
    names = list(res)
    lines = ["Max F1 with shipped weights, nothing trained or fitted in the run (ours = "
             "fused-map SSIM of the weights' read-out; raw = raw-pixel SSIM of the same "
             "frames). Nordland: winter vs summer, the test stretch "
             f"({next(iter(res.values()))['nordland']['n_places']} places), tolerance ±1 "
             "frame; demo route: rain vs summer, 200 frames, tolerance 2. `nordland-64x32` "
             "was trained on every Nordland frame here, these included: its Nordland rows "
             "measure robustness to the perturbations, not transfer; `demo` never saw "
             "Nordland, `nordland-64x32` never saw the synthetic route. resize: the frames "
             "enlarged 2x (bicubic) and shrunk back with the user's resize; bright, gamma, "
             "shift: queries only.", "",
             "| frames | " + " | ".join(f"{n}: ours / raw" for n in names) + " |",
             "|---|" + "---|" * len(names)]
    for p in PERTURBATIONS:
        cells = [f"{res[n]['nordland'][p]['ours']:.3f} / {res[n]['nordland'][p]['ssim']:.3f}"
                 for n in names]
        lines.append(f"| Nordland, {p} | " + " | ".join(cells) + " |")
    cells = [f"{res[n]['demo']['ours']:.3f} / {res[n]['demo']['ssim']:.3f}" for n in names]
    lines.append("| demo route, rain | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--weights", nargs="+", default=["nordland-64x32", "demo"])
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--report-only", action="store_true",
                    help="rewrite the table from benches/results/transfer.json")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.report_only:
        res = json.loads(RESULTS.read_text())
        write_block("transfer", "Pretrained weights: transfer and robustness", markdown(res))
        print(markdown(res))
        return
    res: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.weights:
            print(name, flush=True)
            feats = FusedFeatures.named(name, device="cpu")
            res[name] = {"nordland": nordland(feats), "demo": demo_route(feats, Path(tmp))}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(res, indent=1))
    write_block("transfer", "Pretrained weights: transfer and robustness", markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
