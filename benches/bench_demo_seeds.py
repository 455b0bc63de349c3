"""Synthetic-route study (issue 12, 1b): the demo's place recognition over seeds and read-outs.

For each seed the whole demo protocol (``ganloc demo``'s configuration, pose off) runs once:
synthetic route, CycleGAN (A = summer + fall + winter, B = spring), layer selection on the
summer/winter pairs, then place recognition of the held-out conditions (rain, fog, night)
against summer for every method. Read-out variants reuse that seed's route and CycleGAN
(hard-linked copies of the run directory; the pipeline's cache reruns only what the
change touches), so rows differ only in what SSIM compares.

Usage::

    python benches/bench_demo_seeds.py --seeds 0 1 2
    python benches/bench_demo_seeds.py --report-only

Results: ``benches/results/demo_seeds*.json``; the table goes into benches/README.md
between ``<!-- demo-seeds:begin -->`` / ``<!-- demo-seeds:end -->``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from pathlib import Path
from typing import Any, Callable

from _results import load_rows, mean_sd, merged_rows, put_row, save_rows, study_args, write_block

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "demo_seeds.json"


def _paper(cfg: dict[str, Any]) -> None:
    cfg["features"].update(fusion="sum", combine=1)


def _fitted1(cfg: dict[str, Any]) -> None:
    cfg["features"].update(combine=1)


def _gan(cfg: dict[str, Any], **fields: Any) -> None:
    cfg["gan"]["overrides"] = {**cfg["gan"]["overrides"], **fields}


def _untrained(cfg: dict[str, Any]) -> None:
    _gan(cfg, n_iters=1)


def _noplace(cfg: dict[str, Any]) -> None:
    _gan(cfg, lambda_place=0.0)


def _noplace_paper(cfg: dict[str, Any]) -> None:
    _noplace(cfg)
    _paper(cfg)


def _noplace_fitted1(cfg: dict[str, Any]) -> None:
    _noplace(cfg)
    _fitted1(cfg)


def _place128(cfg: dict[str, Any]) -> None:
    _gan(cfg, place_size=[128, 128])


def _jitter(cfg: dict[str, Any]) -> None:
    _gan(cfg, place_jitter=0.5)


#: name -> (description, change to the resolved demo configuration; None = the shipped one).
#: The demo trains with the place term since 2026-12-20; rows up to 2026-12-15 (Xeon VM)
#: are of the CycleGAN without it and carry the ``noplace`` names.
VARIANTS: dict[str, tuple[str, Callable[[dict[str, Any]], None] | None]] = {
    "shipped": ("shipped demo: CycleGAN + place term (lambda_p = 1, 8 places of the 4 "
                "training conditions per iteration at 64 x 64), fitted read-out, 3 best layers",
                None),
    "place128": ("the same place term at the 128 x 128 feature input (3x its training cost)",
                 _place128),
    "noplace": ("CycleGAN without the place term (the paper's; the demo until 2026-12-15), "
                "fitted read-out", _noplace),
    "noplace_epyc": ("the same, rerun 2026-12-20 on the AMD EPYC VM of the place rows (the row "
                     "above ran on a Xeon; bf16 kernels differ, so trainings do)", _noplace),
    "noplace_fitted1": ("without the place term, fitted weights, best layer only",
                        _noplace_fitted1),
    "noplace_paper": ("without the place term, the paper's read-out: channel sum of the best "
                      "layer", _noplace_paper),
    "bundled_xeon": ("the shipped configuration, seed 0, float32 on a Xeon without native "
                     "bf16 (the bundled generator, 2026-12-20)", None),
    "jitter05_xeon": ("+ photometric jitter of the place term's views (place_jitter 0.5), "
                      "seed 0, float32 on the same Xeon, 2026-12-20 session 7", _jitter),
    "untrained": ("control: the shipped read-out of a CycleGAN trained for 1 iteration "
                  "(random generator)", _untrained),
}
METHODS = ["ours", "ssim", "seqslam", "flow", "ours_seqslam", "ssim_seqslam", "netvlad"]
_REUSED = ("synth", "train-gan")


def _pr(summary: dict[str, Any]) -> dict[str, dict[str, float]]:
    return {p["query"]: {m: r["max_f1"] for m, r in p["results"].items()}
            for p in summary["place_recognition"]["pairs"]}


def run_seed(work: Path, seed: int, variants: list[str]) -> list[dict[str, Any]]:
    from ganloc.pipeline.config import load_config
    from ganloc.pipeline.experiment import run_pipeline, validate

    cfg = load_config(preset="cpu-demo")
    cfg["seed"] = seed
    cfg["pose"]["enabled"] = False
    validate(cfg)
    base = work / f"seed{seed}"
    base.mkdir(parents=True, exist_ok=True)
    rows = []
    for v in variants:
        change = VARIANTS[v][1]
        c = json.loads(json.dumps(cfg))
        run = base
        if change is not None:
            change(c)
            validate(c)
            run = work / f"seed{seed}-{v}"
            if not run.exists():
                run.mkdir()
                retrains = ("untrained", "place128", "noplace", "noplace_epyc",
                            "jitter05_xeon")
                reused = ("synth",) if v in retrains else _REUSED
                for stage in reused:  # hard links: the cached stages are only read
                    subprocess.run(["cp", "-al", str(base / stage), str(run / stage)],
                                   check=True)
        t0 = time.perf_counter()
        summary = run_pipeline(c, run)
        rows.append({"variant": v, "seed": seed, "seconds": time.perf_counter() - t0,
                     "layer": summary.get("layer"), "f1": _pr(summary),
                     "reused": summary.get("reused_stages")})
        print(v, seed, rows[-1]["f1"], flush=True)
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no results yet)"
    queries = list(rows[0]["f1"])
    lines = ["`ganloc demo`'s configuration (synthetic route, 200 places, 128 × 128, CycleGAN "
             "cpu-demo preset 1,500 it), pose off; max F1 against the summer database, "
             "tolerance ±1 frame, protocol \"single\"; mean ± standard deviation over the "
             "seeds (`seed` of the configuration: route, CycleGAN and layer selection all "
             "change with it).", ""]
    for q in queries:
        lines += [f"**{q} vs summer**", "", "| read-out | n | " + " | ".join(METHODS) + " |",
                  "|---|---|" + "---|" * len(METHODS)]
        for v, (desc, _) in VARIANTS.items():
            rs = [r for r in rows if r["variant"] == v and q in r["f1"]]
            if rs:
                lines.append(f"| {desc} | {len(rs)} | " + " | ".join(
                    mean_sd([r["f1"][q][m] for r in rs if m in r["f1"][q]]) for m in METHODS)
                    + " |")
        lines.append("")
    return "\n".join(lines).rstrip()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    study_args(ap, "runs/bench_demo_seeds", RESULTS)
    args = ap.parse_args()
    if not args.report_only:
        rows = load_rows(args.results)
        for seed in args.seeds:
            for row in run_seed(args.work, seed, args.variants):
                rows = put_row(rows, row)
            save_rows(rows, args.results)
            write_block("demo-seeds", "Synthetic-route study (issue 12)",
                        markdown(merged_rows("demo_seeds")))
    body = markdown(merged_rows("demo_seeds"))
    write_block("demo-seeds", "Synthetic-route study (issue 12)", body)
    print(body)


if __name__ == "__main__":
    main()
