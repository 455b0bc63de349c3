"""Invariance study (issue 12): which changes make fused GAN features beat raw pixels?

Real Nordland 64x32 (../shared/data/nordland-64x32, summer database, winter queries) as the
shipped ``configs/nordland-64x32.toml`` does it: dark frames (mean < 5 in either season)
dropped, the CycleGAN and every choice that needs data (layer, channel weights) use the
first half of the route only, and every number reported is on the second half (tolerance
+-1 frame, protocol "single", max F1).

Each *training variant* trains one CycleGAN (cached under ``--work``, keyed by its full
configuration); every trained model is then read out in several *read-out variants*
(what SSIM compares). For each read-out the layer is chosen by F1 on the first half, so the
held-out half never influences a choice. Rows:

* training variants (:data:`VARIANTS`): domain set-up, identity loss, training length and
  capacity, native 32 x 64 input instead of stretched 64 x 64 crops, the encoder-feature
  consistency loss (``lambda_feature``, beyond the paper);
* read-outs: the paper's channel sum at the ``conv`` tap with per-map min-max SSIM (what
  ganloc ships), robust z-score instead of min-max, SeqSLAM-style patch normalisation, the
  sum of per-channel standardised maps, channel weights fitted on the first half, the best
  two layers combined, G_AB's encoder for summer with G_BA's for winter, and "translate
  then match" (raw-pixel SSIM of G_BA(winter) against summer);
* sequence fusion: SeqSLAM's search on 1 - S of ours and of raw-pixel SSIM;
* controls: raw-pixel SSIM, SeqSLAM (patch-normalised pixels), an untrained generator.

Usage::

    python benches/bench_invariance.py                       # every variant, seed 0
    python benches/bench_invariance.py --variants shipped native_feat10 --seeds 0 1 2
    python benches/bench_invariance.py --report-only         # rewrite the tables

Results accumulate in ``benches/results/invariance.json`` (one record per variant and
seed); the Markdown tables are written into benches/README.md between the
``<!-- invariance:begin -->`` / ``<!-- invariance:end -->`` markers.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import ganloc
import numpy as np
import torch
import torch.nn.functional as F
from _results import load_rows, mean_sd, merged_rows, save_rows, write_block
from ganloc.data import load_route
from ganloc.evaluation import metrics
from ganloc.evaluation.seqslam import patch_normalize, seqslam, seqslam_on_difference
from ganloc.features import FeatureExtractor, fit_fusion_weights, fused_score_matrix, select_layer
from ganloc.features.fusion import layer_names, tap_index
from ganloc.features.images import to_network_input
from ganloc.models.cyclegan import ResnetGenerator, define_G, load_generator
from ganloc.training import CycleGANConfig, CycleGANTrainer

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "invariance.json"
DATA = Path(os.environ.get("GANLOC_NORDLAND_64X32",
                           HERE.parent.parent / "shared" / "data" / "nordland-64x32"))
TOLERANCE = 1
SELECT_PLACES = 400  # first-half places used to choose layers / weights (as the paper's 400)

#: The shipped configs/nordland-64x32.toml CycleGAN.
BASE: dict[str, Any] = {"preset": "cpu", "image_size": 64, "load_size": 72, "ngf": 16,
                        "ndf": 16, "n_blocks": 4, "n_iters": 1500, "checkpoint_every": 500,
                        "sample_every": 0, "plot_every": 0}
#: Native-aspect training: the 32 x 64 frames as they are (no stretching to squares).
NATIVE = {"preprocess": "none"}
#: The place-contrastive term (beyond the paper) on the first half's paired summer/winter
#: frames, at the read-out's native 32 x 64 input.
PLACE: dict[str, Any] = {"lambda_place": 1.0, "place_size": [32, 64]}

#: name -> (description, domain A, domain B, CycleGANConfig changes on top of BASE).
VARIANTS: dict[str, tuple[str, list[str], str, dict[str, Any]]] = {
    "untrained": ("control: random generator (no training)", ["summer"], "winter",
                  {"n_iters": 0}),
    "untrained_wide": ("control: random ngf-32, 6-block generator (no training)", ["summer"],
                       "winter", {"n_iters": 0, "ngf": 32, "ndf": 32, "n_blocks": 6}),
    "shipped": ("shipped: A = summer, B = winter, 64 x 64 crops, 1,500 it", ["summer"],
                "winter", {}),
    "shipped_epyc": ("shipped, rerun 2026-12-20 on the AMD EPYC VM of the place rows (the "
                     "rows above ran on a Xeon: bf16 kernels differ, so trainings do)",
                     ["summer"], "winter", {}),
    "a_both": ("domain: A = summer + winter, B = winter", ["summer", "winter"], "winter", {}),
    "a_winter": ("domain: A = winter, B = summer (queries through G_AB)", ["winter"],
                 "summer", {}),
    "identity": ("identity loss 0.5 omega (= 10)", ["summer"], "winter",
                 {"lambda_identity": 10.0}),
    "long": ("training: 4,500 iterations", ["summer"], "winter", {"n_iters": 4500}),
    "wide": ("capacity: ngf 32, 6 blocks", ["summer"], "winter",
             {"ngf": 32, "ndf": 32, "n_blocks": 6}),
    "native": ("input: native 32 x 64 frames (no square stretch)", ["summer"], "winter",
               NATIVE),
    "feat1": ("feature consistency lambda_f = 1", ["summer"], "winter",
              {"lambda_feature": 1.0}),
    "feat10": ("feature consistency lambda_f = 10", ["summer"], "winter",
               {"lambda_feature": 10.0}),
    "native_feat10": ("native 32 x 64 + feature consistency lambda_f = 10", ["summer"],
                      "winter", {**NATIVE, "lambda_feature": 10.0}),
    "place1": ("place-contrastive term lambda_p = 1 (paired first-half places)", ["summer"],
               "winter", PLACE),
    "place10": ("place-contrastive term lambda_p = 10", ["summer"], "winter",
                {**PLACE, "lambda_place": 10.0}),
    "placeonly": ("control: place term alone (no adversarial or cycle loss)", ["summer"],
                  "winter", {**PLACE, "lambda_gan": 0.0, "lambda_cycle": 0.0}),
}

#: Read-out variants: (fusion, normalisation) plus the special ones.
READOUTS = ["sum/minmax", "sum/zscore", "sum/patch", "zsum/minmax", "fitted/minmax",
            "fittedK/minmax", "fittedK3/minmax", "top2/minmax", "swap/minmax", "translate"]


# ----------------------------------------------------------------------------- data
def load_data() -> dict[str, Any]:
    if not (DATA / "summer").is_dir():
        sys.exit(f"Nordland 64x32 frames not found at {DATA} (set GANLOC_NORDLAND_64X32)")
    route = load_route("nordland", DATA).filter_dark(5.0)
    n = route.n_images("summer")
    half = int(round(0.5 * n))
    train, held = route.subset(np.arange(0, half)), route.subset(np.arange(half, n))
    pick = np.linspace(0, half - 1, min(SELECT_PLACES, half)).round().astype(int)
    sel = route.subset(pick)
    out = {"route": train, "n_train": half, "n_eval": n - half}
    for name, r in (("sel", sel), ("eval", held)):
        out[name] = {c: r.load_images(c) for c in ("summer", "winter")}
        lists = r.ground_truth("winter", "summer", TOLERANCE if name == "eval" else 0)
        out[name]["gt"] = metrics.gt_from_lists(lists, r.n_images("summer"))
    return out


def gray(images: np.ndarray) -> np.ndarray:
    """(N, 32, 64, 3) uint8 -> (N, 32, 64) float32 in [0, 1]."""
    return np.stack([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images]).astype(
        np.float32) / 255.0


# ----------------------------------------------------------------------------- training
def train(variant: str, seed: int, data: dict[str, Any], work: Path
          ) -> tuple[ResnetGenerator, ResnetGenerator, dict[str, Any]]:
    desc, dom_a, dom_b, changes = VARIANTS[variant]
    fields = {**BASE, **changes, "seed": seed, "device": "cpu"}
    n_iters = fields["n_iters"]
    # the key names the training frames too: a model trained on other frames is another model
    frames = {c: [p.name for p in data["route"].images[c]] for c in (*dom_a, dom_b)}
    key = hashlib.sha256(json.dumps([dom_a, dom_b, fields, frames], sort_keys=True).encode()
                         ).hexdigest()[:12]
    if n_iters == 0:
        torch.manual_seed(seed)
        g_a = define_G(fields["ngf"], fields["n_blocks"])
        torch.manual_seed(seed + 1)
        g_b = define_G(fields["ngf"], fields["n_blocks"])
        return g_a.eval(), g_b.eval(), {"iterations": 0, "train_seconds": 0.0, "key": key}
    run = work / f"{variant}-s{seed}-{key}"
    done = run / "latest_net_G_A.pth"
    info_path = run / "bench_info.json"
    if not (done.exists() and info_path.exists()):
        conf = CycleGANConfig.from_preset(fields.pop("preset"), **fields)
        route, ckpt = data["route"], run / "checkpoints" / "latest.pt"
        resumed = ckpt.exists()
        if resumed:  # an interrupted study continues where it stopped
            places = (route.paired_images([*dom_a, dom_b])
                      if conf.lambda_place > 0 else None)
            trainer = CycleGANTrainer.resume(
                ckpt, {c: list(route.images[c]) for c in dom_a}, list(route.images[dom_b]),
                run_dir=run, reader=getattr(route, "reader", None), places=places)
        else:
            trainer = CycleGANTrainer.from_route(conf, route, dom_a, dom_b, run_dir=run)
        t0 = time.perf_counter()
        trainer.train(progress=False)
        info_path.write_text(json.dumps({"iterations": n_iters,
                                         "train_seconds": time.perf_counter() - t0,
                                         "resumed": resumed,
                                         "key": key}))
    info = json.loads(info_path.read_text())
    g_a = load_generator(done).eval()
    g_b = load_generator(run / "latest_net_G_B.pth").eval()
    return g_a, g_b, info


# ----------------------------------------------------------------------------- read-out
#: Every read-out of the study: the ``conv`` taps of the frames at their native 32 x 64,
#: fused maps resized to 32 x 64.
READ_OUT: dict[str, Any] = {"image_size": None, "out_size": (32, 64), "device": "cpu",
                            "batch_size": 64}
CPU = torch.device("cpu")


def extractor(gen: ResnetGenerator, layers: list[str],
              weights: dict[str, np.ndarray] | None = None) -> FeatureExtractor:
    """The package's read-out of ``layers`` (channel sums, or ``weights`` per layer)."""
    return FeatureExtractor(gen, layers=tuple(layers), weights=weights, **READ_OUT)


@torch.inference_mode()
def activations(gen: ResnetGenerator, images: np.ndarray, layers: list[str]
                ) -> dict[str, np.ndarray]:
    """Layer -> (N, C, h, w) float32 at the ``conv`` tap, native resolution (32 x 64 in).

    Raw activations, for ``bench_protocol.py`` (this study reads layers out through
    :func:`extractor`).
    """
    idx = {tap_index(gen, n, "conv"): n for n in layers}
    out: dict[str, list[np.ndarray]] = {n: [] for n in layers}
    x_all = to_network_input(images, CPU)
    for s in range(0, len(x_all), 64):
        x = x_all[s:s + 64]
        for i, module in enumerate(gen.model):
            x = module(x)
            if i in idx:
                out[idx[i]].append(x.float().numpy().copy())
            if i >= max(idx):
                break
    return {n: np.concatenate(v) for n, v in out.items()}


def resize_maps(m: np.ndarray, hw: tuple[int, int] = (32, 64)) -> np.ndarray:
    """(N, h, w) maps resized to ``hw`` as the extractor resizes (for ``bench_protocol.py``)."""
    t = torch.from_numpy(np.ascontiguousarray(m, dtype=np.float32))[:, None]
    if tuple(t.shape[-2:]) != hw:
        shrink = t.shape[-2] > hw[0] or t.shape[-1] > hw[1]
        t = F.interpolate(t, size=hw, mode="bilinear", align_corners=False, antialias=shrink)
    return t[:, 0].numpy()


def robust01(m: np.ndarray) -> np.ndarray:
    """Per-map z-score clipped to +-3 sigma, mapped to [0, 1] (outlier-robust min-max)."""
    mu = m.mean(axis=(1, 2), keepdims=True)
    sd = np.maximum(m.std(axis=(1, 2), keepdims=True), 1e-12)
    return ((np.clip((m - mu) / sd, -3, 3) + 3) / 6).astype(np.float32)


def patch01(m: np.ndarray, patch: int = 8) -> np.ndarray:
    """SeqSLAM's patch normalisation of each map (after a min-max to 0..255)."""
    lo = m.min(axis=(1, 2), keepdims=True)
    hi = m.max(axis=(1, 2), keepdims=True)
    u8 = np.round(255 * (m - lo) / np.maximum(hi - lo, 1e-12)).astype(np.uint8)
    return patch_normalize(u8, patch_size=patch).astype(np.float32) / 255.0


def score(q: np.ndarray, db: np.ndarray, norm: str) -> np.ndarray:
    if norm == "minmax":
        return ganloc.score_matrix(q, db)
    f = {"zscore": robust01, "patch": patch01}[norm]
    return ganloc.score_matrix(f(q), f(db), normalize=False, data_range=1.0)


def f1(s: np.ndarray, gt: Any) -> float:
    return float(metrics.evaluate(s, gt).max_f1)


def fused_sets(g_a: ResnetGenerator, g_b: ResnetGenerator, data: dict[str, Any],
               layers: list[str]) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """split -> fusion -> layer -> (db maps, query maps) pairs stacked as (2, N, 32, 64).

    Fusions: ``sum`` (Eq. 4), ``zsum`` (the sum of the per-image standardised channels),
    ``fitted`` (one map of channel weights fitted on the first-half pairs,
    :func:`ganloc.features.fit_fusion_weights`) and ``swap`` (the queries through G_BA's
    encoder), all read out by :func:`extractor`.
    """
    fitted = fit_fusion_weights(g_a, data["sel"]["summer"], data["sel"]["winter"], layers,
                                n_maps=1, image_size=None, device="cpu", batch_size=64)
    channels = g_a.layers()
    weights = {"zsum": {ly: np.ones(channels[ly].channels, np.float32) for ly in layers},
               "fitted": {ly: fitted[ly][:, 0] for ly in layers}}
    fx = {"sum": extractor(g_a, layers), **{k: extractor(g_a, layers, w)
                                            for k, w in weights.items()}}
    fx_b = extractor(g_b, layers)
    res: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for split in ("sel", "eval"):
        db, q = data[split]["summer"], data[split]["winter"]
        maps = {k: (f.extract(db), f.extract(q)) for k, f in fx.items()}
        maps["swap"] = (maps["sum"][0], fx_b.extract(q))
        res[split] = {k: {ly: np.stack([m_db[ly], m_q[ly]]) for ly in layers}
                      for k, (m_db, m_q) in maps.items()}
    return res


@torch.inference_mode()
def translate(g_b: ResnetGenerator, images: np.ndarray) -> np.ndarray:
    """G_BA(images) as (N, 32, 64) grayscale in [0, 1]."""
    out = []
    for s in range(0, len(images), 64):
        y = g_b(to_network_input(images[s:s + 64], CPU)).clamp(-1, 1).add(1).mul(127.5)
        rgb = y.round().byte().permute(0, 2, 3, 1).numpy()
        out.append(gray(rgb))
    return np.concatenate(out)


def evaluate_model(g_a: ResnetGenerator, g_b: ResnetGenerator, data: dict[str, Any],
                   raw: dict[str, np.ndarray]) -> dict[str, Any]:
    layers = [n for n in layer_names(g_a) if n != "uconv3"]
    fs = fused_sets(g_a, g_b, data, layers)
    gt_sel, gt_eval = data["sel"]["gt"], data["eval"]["gt"]
    out: dict[str, Any] = {}
    sel_f1: dict[str, dict[str, float]] = {}
    for ro in READOUTS:
        if ro.startswith("fittedK"):  # the package's path: select_layer(fusion="fitted")
            combine = 3 if ro.startswith("fittedK3") else 1
            if "fitted_selection" not in out:
                sel = select_layer(g_a, data["sel"]["summer"], data["sel"]["winter"],
                                   layers=layers, image_size=None, out_size=(32, 64),
                                   progress=False, device="cpu", fusion="fitted",
                                   n_maps=(1, 2, 4), combine=3)
                out["fitted_selection"] = {"f1_by_maps": sel.f1_by_maps,
                                           "layers": {k: v["n_maps"]
                                                      for k, v in sel.layers.items()}}
            chosen = list(sel.layers)[:combine]
            fx = FeatureExtractor(g_a, layers=tuple(chosen), image_size=None,
                                  out_size=(32, 64), device="cpu",
                                  weights={ly: np.asarray(sel.layers[ly]["weights"])
                                           for ly in chosen})
            mq, md = fx.extract(data["eval"]["winter"]), fx.extract(data["eval"]["summer"])
            groups = [sel.layers[ly]["n_maps"] for ly in chosen]
            s = fused_score_matrix(np.concatenate([mq[ly] for ly in chosen], 1),
                                   np.concatenate([md[ly] for ly in chosen], 1), groups=groups)
            out[ro] = {"layer": "+".join(f"{ly} K={k}" for ly, k in zip(chosen, groups)),
                       "f1": f1(s, gt_eval)}
            key = "ours_fitted_seqslam" if combine == 1 else "ours_fitted3_seqslam"
            out[key] = float(seqslam_on_difference(1.0 - s).evaluate(gt_eval).max_f1)
            continue
        if ro == "translate":
            tq = translate(g_b, data["eval"]["winter"])
            s = ganloc.score_matrix(tq, raw["eval_summer"])
            out[ro] = {"layer": None, "f1": f1(s, gt_eval)}
            continue
        fusion, norm = ro.split("/")
        if fusion == "top2":
            base = sel_f1["sum/minmax"]
            best2 = sorted(base, key=base.get, reverse=True)[:2]
            s = sum(score(fs["eval"]["sum"][ly][1], fs["eval"]["sum"][ly][0], "minmax")
                    for ly in best2) / 2
            out[ro] = {"layer": "+".join(best2), "f1": f1(s, gt_eval)}
            continue
        sel_f1[ro] = {ly: f1(score(fs["sel"][fusion][ly][1], fs["sel"][fusion][ly][0], norm),
                             gt_sel) for ly in layers}
        best = max(sel_f1[ro], key=sel_f1[ro].get)
        s = score(fs["eval"][fusion][best][1], fs["eval"][fusion][best][0], norm)
        out[ro] = {"layer": best, "f1": f1(s, gt_eval), "select_f1": sel_f1[ro][best]}
        if ro == "sum/minmax":
            out["per_layer_eval"] = {ly: f1(score(fs["eval"]["sum"][ly][1],
                                                  fs["eval"]["sum"][ly][0], "minmax"), gt_eval)
                                     for ly in layers}
            out["per_layer_select"] = sel_f1[ro]
            out["ours_seqslam"] = float(seqslam_on_difference(1.0 - s).evaluate(gt_eval).max_f1)
    return out


def baselines(data: dict[str, Any], raw: dict[str, np.ndarray]) -> dict[str, float]:
    gt = data["eval"]["gt"]
    s = ganloc.score_matrix(raw["eval_winter"], raw["eval_summer"])
    return {"ssim": f1(s, gt),
            "ssim_seqslam": float(seqslam_on_difference(1.0 - s).evaluate(gt).max_f1),
            "seqslam": float(seqslam(raw["eval_winter"], raw["eval_summer"]).evaluate(gt).max_f1)}


# ----------------------------------------------------------------------------- report
def _train_time(rs: list[dict[str, Any]]) -> str:
    """Median training seconds of fresh runs (a resumed run timed only its last part)."""
    fresh = [r["train_seconds"] for r in rs if not r.get("resumed")]
    return f"{np.median(fresh):.0f}" if fresh else "(resumed)"


def _stat(vals: list[float]) -> str:
    return mean_sd(vals) + (f" (n={len(vals)})" if len(vals) > 1 else "")


def markdown(rows: list[dict[str, Any]]) -> str:
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    base = next((r["baselines"] for r in rows if "baselines" in r), {})
    nan = float("nan")
    lines = [
        "Nordland 64×32, winter queries vs summer database, held-out second half "
        f"({rows[0]['n_eval'] if rows else '?'} places, dark frames dropped), tolerance "
        "±1 frame, protocol \"single\", max F1. Layers, channel weights and every other "
        "choice use first-half places only; mean ± sample standard deviation over seeds "
        "(n = seeds; the seed sets the CycleGAN's initialisation and sampling). train s: "
        "median training seconds on this shared 2-core machine (load varied from 1 to 7 "
        "busy processes, so times compare only roughly). Controls on the same frames: "
        "raw-pixel SSIM "
        f"**{base.get('ssim', nan):.3f}**, SeqSLAM {base.get('seqslam', nan):.3f}, "
        f"SeqSLAM search on raw-SSIM differences {base.get('ssim_seqslam', nan):.3f}.",
        "",
        "| training variant | train it | train s | shipped read-out (layer) | z-score | "
        "patch norm | Σ std. channels | fitted weights, 1 map | fitted, K maps (layer, K) | "
        "**fitted, 3 best layers** | best 2 layers | G_AB / G_BA encoders | "
        "translate, then match | ours + SeqSLAM | ours fitted-3 + SeqSLAM |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in VARIANTS:
        rs = by.get(v)
        if not rs:
            continue
        def col(ro: str, rs: list[dict[str, Any]] = rs) -> str:
            return _stat([r["readouts"][ro]["f1"] for r in rs])

        layers = sorted({r["readouts"]["sum/minmax"]["layer"] for r in rs})
        kl = sorted({r["readouts"].get("fittedK/minmax", {}).get("layer", "?") for r in rs})
        fk = [r["readouts"]["fittedK/minmax"]["f1"] for r in rs if "fittedK/minmax"
              in r["readouts"]]
        fk3 = [r["readouts"]["fittedK3/minmax"]["f1"] for r in rs
               if "fittedK3/minmax" in r["readouts"]]
        fks = [r["readouts"]["ours_fitted3_seqslam"] for r in rs
               if "ours_fitted3_seqslam" in r["readouts"]]
        lines.append(
            f"| {VARIANTS[v][0]} | {rs[0]['iterations']} | "
            f"{_train_time(rs)} | "
            f"{col('sum/minmax')} ({', '.join(layers)}) | {col('sum/zscore')} | "
            f"{col('sum/patch')} | {col('zsum/minmax')} | {col('fitted/minmax')} | "
            f"{_stat(fk)} ({', '.join(kl)}) | **{_stat(fk3)}** | "
            f"{col('top2/minmax')} | {col('swap/minmax')} | {col('translate')} | "
            f"{_stat([r['readouts']['ours_seqslam'] for r in rs])} | {_stat(fks)} |")
    return "\n".join(lines)


def write_readme(rows: list[dict[str, Any]]) -> None:
    write_block("invariance", "Invariance study (issue 12)", markdown(rows))


def study_parser(doc: str, variants: list[str], work: str, results: Path,
                 results_help: str) -> argparse.ArgumentParser:
    """The command line of a study over training variants and seeds (``--variants``,
    ``--seeds``, ``--work``, ``--threads``, ``--report-only``, ``--results``)."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--variants", nargs="+", default=variants, choices=list(VARIANTS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--work", type=Path, default=Path(work))
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--results", type=Path, default=results, help=results_help)
    return ap


def main() -> None:
    args = study_parser(__doc__, list(VARIANTS), "runs/bench_invariance", RESULTS,
                        "results file of this run (benches/results/invariance*.json are "
                        "merged for the tables)").parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = load_rows(args.results)
    if not args.report_only:
        data = load_data()
        raw = {f"{s}_{c}": gray(data[s][c]) for s in ("sel", "eval") for c in ("summer", "winter")}
        base = baselines(data, raw)
        print("baselines:", base, flush=True)
        for seed in args.seeds:
            for v in args.variants:
                t0 = time.perf_counter()
                g_a, g_b, info = train(v, seed, data, args.work)
                ro = evaluate_model(g_a, g_b, data, raw)
                row = {"variant": v, "seed": seed, "iterations": info["iterations"],
                       "train_seconds": info["train_seconds"], "key": info["key"],
                       "resumed": info.get("resumed", False),
                       "n_eval": data["n_eval"], "n_train": data["n_train"],
                       "baselines": base, "readouts": ro,
                       "eval_seconds": time.perf_counter() - t0 - 0.0}
                rows = [r for r in rows if not (r["variant"] == v and r["seed"] == seed)]
                rows.append(row)
                save_rows(rows, args.results)
                write_readme(merged_rows("invariance"))
                print(f"{v} seed {seed}: " + ", ".join(
                    f"{k} {x['f1']:.3f}" for k, x in ro.items() if isinstance(x, dict)
                    and "f1" in x) + f", ours+seq {ro['ours_seqslam']:.3f}", flush=True)
    write_readme(merged_rows("invariance"))
    print(markdown(merged_rows("invariance")))


if __name__ == "__main__":
    main()
