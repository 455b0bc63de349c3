"""Three-stretch protocol on real Nordland: train, select and test on disjoint parts of the route.

The invariance study (``bench_invariance.py``) trains on the first half of the route and
reports the second half, but chose its variants, layers and read-outs by their scores on
that same second half: selection on the test set. Here the route (64 x 32 Nordland frames,
summer database / winter queries, dark frames dropped) is cut into three stretches with gaps
between them (no place of one is within ~50 frames of another)::

    train  [0.00, 0.40)   the CycleGAN and its place term
    select [0.45, 0.65)   every choice: layer, read-out maps K, sequence length, mixing weight
    test   [0.70, 1.00]   reported once per final configuration, never used to choose

For each trained model (:data:`VARIANTS`, several seeds) and each method, the table reports
the select-stretch score of the chosen setting, its test score, and the test score the
*best* setting would have had ("oracle": what choosing on the test stretch reports). The
oracle minus the honest test number is the optimism of the old protocol.

Methods (max F1, protocol "single", tolerance +-1 frame on select and test):

* ``ours``: channel-sum fused map of one layer, min-max SSIM (layer chosen on select);
* ``ours_fitted3``: ganloc's fitted read-out (``select_layer(fusion="fitted")``, 3 best
  layers, K per layer; fitted and chosen on select);
* ``ssim``: raw-pixel SSIM; ``seqslam``: OpenSeqSLAM (patch-normalised pixel SAD);
* ``*_seq``: SeqSLAM's trajectory search on the method's contrast-enhanced differences, with
  the sequence length ``ds`` chosen on select (the same choice for every method);
* ``ours_mix_sad_seq`` / ``ours_mix_ssim_seq``: fused differences: ``(1 - w) E(1 - S_ours)
  + w E(D)`` with D SeqSLAM's pixel SAD or 1 - raw SSIM, E the contrast enhancement, then the
  search; ``w`` and ``ds`` chosen on select.

Usage::

    python benches/bench_protocol.py --variants place10 placeonly --seeds 0 1 2 --threads 1

Results accumulate in ``benches/results/protocol.json`` (one row per variant and seed); the
tables are written into benches/README.md between ``<!-- protocol:begin -->`` / ``<!--
protocol:end -->``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Callable

import bench_invariance as inv
import numpy as np
import torch
from _results import load_rows, mean_sd, merged_rows, put_row, save_rows, study_args, write_block
from ganloc.data import load_route
from ganloc.evaluation import metrics
from ganloc.evaluation.seqslam import (
    enhance_contrast,
    preprocess,
    sad_matrix,
    seqslam_params,
    seqslam_search,
)
from ganloc.features import FeatureExtractor, fused_score_matrix, select_layer
from ganloc.features.fusion import layer_names

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "protocol.json"
STRETCHES = {"train": (0.0, 0.40), "select": (0.45, 0.65), "test": (0.70, 1.0)}
TOLERANCE = 1
#: Trained models compared (bench_invariance.VARIANTS names): the shipped configuration
#: (CycleGAN + place term lambda_p = 10), the place term alone, and the untrained control.
VARIANTS = ["place10", "placeonly", "untrained"]
DS_CHOICES = (5, 10, 20, 40)
MIX_CHOICES = (0.25, 0.5, 0.75)


def load_data(train_stretch: str = "train") -> dict[str, Any]:
    """Images and ground truth of the three stretches.

    Args:
        train_stretch: The stretch the CycleGAN trains on: ``"train"`` (the protocol), or
            ``"test"`` (the in-domain reference that pretrained weights are compared with).
    """
    route = load_route("nordland", inv.DATA).filter_dark(5.0)
    n = route.n_images("summer")
    out: dict[str, Any] = {"n": n}
    for name, (a, b) in STRETCHES.items():
        idx = np.arange(int(round(a * n)), int(round(b * n)))
        r = route.subset(idx)
        out[f"n_{name}"] = int(idx.size)
        if name == train_stretch:
            out["route"] = r
        if name == "train":
            continue
        out[name] = {c: r.load_images(c) for c in ("summer", "winter")}
        out[name]["gt"] = metrics.gt_from_lists(r.ground_truth("winter", "summer", TOLERANCE),
                                                r.n_images("summer"))
        out[name]["gray"] = {c: inv.gray(out[name][c]) for c in ("summer", "winter")}
    return out


def f1(s: np.ndarray, gt: Any) -> float:
    return float(metrics.evaluate(s, gt).max_f1)


def seq_f1(enhanced: np.ndarray, gt: Any, ds: int) -> float:
    """SeqSLAM's trajectory search on contrast-enhanced differences (OpenSeqSLAM settings)."""
    p = seqslam_params("openseqslam")
    m = seqslam_search(enhanced, ds=ds, vmin=p.vmin, vmax=p.vmax, v_step=p.v_step,
                       window=p.window, r_window=p.r_window, border=p.border)
    return float(m.evaluate(gt).max_f1)


def choose(scores: Callable[[str, Any], float], choices: list[Any]) -> dict[str, Any]:
    """The choice with the best select score; its test score; the best test score (oracle)."""
    sel = {str(c): scores("select", c) for c in choices}
    test = {str(c): scores("test", c) for c in choices}
    best = max(choices, key=lambda c: sel[str(c)])
    return {"choice": str(best), "select": sel[str(best)], "test": test[str(best)],
            "oracle": max(test.values()), "oracle_choice": max(test, key=test.get),
            "all_select": sel, "all_test": test}


def evaluate_model(g_a: Any, data: dict[str, Any]) -> dict[str, Any]:
    """Every method's chosen-on-select and test numbers for one trained generator."""
    layers = [n for n in layer_names(g_a) if n != "uconv3"]
    out: dict[str, Any] = {}
    # single-layer channel sum: the layer is the choice
    sums: dict[str, dict[str, np.ndarray]] = {}
    for st in ("select", "test"):
        acts = {c: inv.activations(g_a, data[st][c], layers) for c in ("summer", "winter")}
        sums[st] = {ly: inv.score(inv.resize_maps(acts["winter"][ly].sum(1)),
                                  inv.resize_maps(acts["summer"][ly].sum(1)), "minmax")
                    for ly in layers}
    out["ours"] = choose(lambda st, ly: f1(sums[st][ly], data[st]["gt"]), layers)
    # ganloc's fitted read-out, fitted and chosen on the select stretch
    sel = select_layer(g_a, data["select"]["summer"], data["select"]["winter"],
                       layers=layers, image_size=None, out_size=(32, 64), progress=False,
                       device="cpu", fusion="fitted", n_maps=(1, 2, 4), combine=3)
    chosen = list(sel.layers)[:3]
    fx = FeatureExtractor(g_a, layers=tuple(chosen), image_size=None, out_size=(32, 64),
                          device="cpu", weights={ly: np.asarray(sel.layers[ly]["weights"])
                                                 for ly in chosen})
    groups = [sel.layers[ly]["n_maps"] for ly in chosen]
    fitted: dict[str, np.ndarray] = {}
    for st in ("select", "test"):
        mq, md = fx.extract(data[st]["winter"]), fx.extract(data[st]["summer"])
        fitted[st] = fused_score_matrix(np.concatenate([mq[ly] for ly in chosen], 1),
                                        np.concatenate([md[ly] for ly in chosen], 1),
                                        groups=groups)
    out["ours_fitted3"] = {"choice": "+".join(f"{ly} K={k}" for ly, k in zip(chosen, groups)),
                           "select": f1(fitted["select"], data["select"]["gt"]),
                           "test": f1(fitted["test"], data["test"]["gt"])}
    out["ours_fitted3"]["oracle"] = out["ours_fitted3"]["test"]  # chosen by select_layer
    # sequences: ds (and the mixing weight) chosen on select
    best_sum = {st: sums[st][out["ours"]["choice"]] for st in ("select", "test")}
    enh = {st: {"ours": enhance_contrast(1.0 - best_sum[st]),
                "ours_fitted3": enhance_contrast(1.0 - fitted[st])} for st in ("select", "test")}
    for name in ("ours", "ours_fitted3"):
        out[f"{name}_seq"] = choose(lambda st, ds, n=name: seq_f1(enh[st][n], data[st]["gt"],
                                                                  ds), list(DS_CHOICES))
    for other in ("sad", "ssim"):
        grid = [(w, ds) for w in MIX_CHOICES for ds in DS_CHOICES]

        def mixed(st: str, c: tuple[float, int], other: str = other) -> float:
            w, ds = c
            mix = (1 - w) * enh[st]["ours_fitted3"] + w * data[st]["enh_" + other]
            return seq_f1(mix.astype(np.float32), data[st]["gt"], ds)

        out[f"ours_mix_{other}_seq"] = choose(mixed, grid)
    return out


def baselines(data: dict[str, Any]) -> dict[str, Any]:
    """Raw-pixel SSIM, SeqSLAM and their sequence searches (ds chosen on select)."""
    raw: dict[str, np.ndarray] = {}
    for st in ("select", "test"):
        g = data[st]["gray"]
        raw[st] = inv.score(g["winter"], g["summer"], "minmax")
        pq, pd = (preprocess(g[c], "openseqslam") for c in ("winter", "summer"))
        data[st]["enh_sad"] = enhance_contrast(np.asarray(sad_matrix(pq, pd), np.float32))
        data[st]["enh_ssim"] = enhance_contrast(1.0 - raw[st])
    return {
        "ssim": {"select": f1(raw["select"], data["select"]["gt"]),
                 "test": f1(raw["test"], data["test"]["gt"])},
        "ssim_seq": choose(lambda st, ds: seq_f1(data[st]["enh_ssim"], data[st]["gt"], ds),
                           list(DS_CHOICES)),
        "seqslam": choose(lambda st, ds: seq_f1(data[st]["enh_sad"], data[st]["gt"], ds),
                          list(DS_CHOICES)),
    }


# ----------------------------------------------------------------------------- report
def markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no rows yet)"
    base = rows[-1]["baselines"]
    r0 = rows[-1]
    lines = [
        f"Nordland 64×32, winter queries vs summer database, {r0['n']} places after the dark "
        f"filter: train {r0['n_train']}, select {r0['n_select']}, test {r0['n_test']} places "
        f"(stretches {STRETCHES['train']}, {STRETCHES['select']}, {STRETCHES['test']} of the "
        "route). Max F1, tolerance ±1 frame. Each cell: select score of the setting chosen "
        "on select → its **test** score (oracle: the best test score over the settings, what "
        "choosing on the test stretch reports). Mean ± sd over seeds.",
        "",
        "Baselines (no training): raw-pixel SSIM select "
        f"{base['ssim']['select']:.3f} → **{base['ssim']['test']:.3f}**; SeqSLAM "
        f"{base['seqslam']['select']:.3f} → **{base['seqslam']['test']:.3f}** (ds "
        f"{base['seqslam']['choice']}, oracle {base['seqslam']['oracle']:.3f}); raw SSIM + "
        f"sequence {base['ssim_seq']['select']:.3f} → **{base['ssim_seq']['test']:.3f}** (ds "
        f"{base['ssim_seq']['choice']}, oracle {base['ssim_seq']['oracle']:.3f}).",
        "",
        "| model | seeds | ours, 1 layer | ours fitted-3 | ours + seq | ours fitted-3 + seq "
        "| fitted-3 ⊕ pixel SAD + seq | fitted-3 ⊕ raw SSIM + seq | oracle − test (ours) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    by: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["variant"], []).append(r)
    for v, rs in by.items():
        base_v, _, where = v.partition("@")
        label = inv.VARIANTS[base_v][0] + (f" — trained on the {where} stretch" if where else "")

        def cell(m: str, rs: list[dict[str, Any]] = rs) -> str:
            return (f"{mean_sd([r['methods'][m]['select'] for r in rs])} → "
                    f"**{mean_sd([r['methods'][m]['test'] for r in rs])}**")

        gap = [r["methods"]["ours"]["oracle"] - r["methods"]["ours"]["test"] for r in rs]
        lines.append(
            f"| {label} | {len(rs)} | {cell('ours')} | {cell('ours_fitted3')} | "
            f"{cell('ours_seq')} | {cell('ours_fitted3_seq')} | {cell('ours_mix_sad_seq')} | "
            f"{cell('ours_mix_ssim_seq')} | {mean_sd(gap)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", nargs="+", default=VARIANTS, choices=list(inv.VARIANTS))
    study_args(ap, "runs/bench_protocol", RESULTS,
                   "results file of this run (results/protocol*.json are merged for the "
                   "table; give parallel runs their own)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--train-stretch", default="train", choices=["train", "test"],
                    help="test: train on the test stretch itself (the in-domain reference; "
                         "rows are named VARIANT@test)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = load_rows(args.results)
    if not args.report_only:
        data = load_data(args.train_stretch)
        base = baselines(data)
        print("baselines:", {k: (v["select"], v["test"]) for k, v in base.items()}, flush=True)
        for seed in args.seeds:
            for v in args.variants:
                t0 = time.perf_counter()
                g_a, _, info = inv.train(v, seed, data, args.work)
                methods = evaluate_model(g_a, data)
                name = v if args.train_stretch == "train" else f"{v}@{args.train_stretch}"
                row = {"variant": name, "seed": seed, "iterations": info["iterations"],
                       "train_seconds": info["train_seconds"], "key": info["key"],
                       **{k: data[k] for k in ("n", "n_train", "n_select", "n_test")},
                       "baselines": base, "methods": methods,
                       "seconds": time.perf_counter() - t0}
                rows = put_row(rows, row)
                save_rows(rows, args.results)
                write_block("protocol", "Three-stretch protocol (Nordland)",
                            markdown(merged_rows("protocol")))
                print(f"{name} seed {seed}: " + ", ".join(
                    f"{k} {m['select']:.3f}->{m['test']:.3f}" for k, m in methods.items()),
                    flush=True)
    write_block("protocol", "Three-stretch protocol (Nordland)", markdown(merged_rows("protocol")))
    print(markdown(merged_rows("protocol")))


if __name__ == "__main__":
    main()
