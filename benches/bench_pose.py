"""Pose-learning study (issue 12, point 4): what makes the regressors learn on unseen conditions.

One trained demo pipeline (synthetic route, CycleGAN, layer selection, extraction) is
computed once, or taken from ``--base RUN_DIR`` (a finished ``ganloc demo`` run). Each
variant below changes only pose settings; it runs in a hard-linked copy of that run
directory, so the pipeline's cache reuses every upstream stage and reruns only ``pose``
(the same code path as ``ganloc demo --resume``). Every row is the pose stage's
``summary.json`` errors: mean translation (m) per test set and method, next to the
baselines that need no training ("Mean pose", top-1 retrieval).

Usage::

    python benches/bench_pose.py --base runs/demo/<run> --seeds 0 1 2
    python benches/bench_pose.py --report-only

Results: ``benches/results/pose*.json`` (one file per run, merged newest per
(variant, seed)); the table goes into benches/README.md between the
``<!-- pose:begin -->`` / ``<!-- pose:end -->`` markers.
"""

from __future__ import annotations

import argparse
import copy
import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

from _results import load_rows, mean_sd, merged_rows, put_row, save_rows, study_args, write_block

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results" / "pose.json"

#: name -> (description, changes to the [pose] table; "overrides" merge key by key).
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    "shipped": ("cpu-demo preset: 400 it, lr 1e-3, Ours on summer only", {}),
    "long": ("1,200 iterations", {"overrides": {"iterations": 1200}}),
    "per_image": ("per-image input standardisation", {"overrides": {"input_norm": "per_image"}}),
    "ours_all": ("Ours trained on all training conditions (summer + fall + winter)",
                 {"ours_conditions": ["summer", "fall", "winter"]}),
    "ours_all_per_image": ("Ours on all training conditions + per-image standardisation",
                           {"ours_conditions": ["summer", "fall", "winter"],
                            "overrides": {"input_norm": "per_image"}}),
    "ours_all_long": ("Ours on all training conditions, 1,200 iterations",
                      {"ours_conditions": ["summer", "fall", "winter"],
                       "overrides": {"iterations": 1200}}),
    "augment3": ("3 photometric copies of every training image (all regressors)",
                 {"augment": 3}),
    "ours_all_augment3": ("Ours on all training conditions + 3 photometric copies",
                          {"ours_conditions": ["summer", "fall", "winter"], "augment": 3}),
    "ours_all_per_image_augment3": ("Ours on all conditions + per-image std. + 3 copies",
                                    {"ours_conditions": ["summer", "fall", "winter"],
                                     "augment": 3,
                                     "overrides": {"input_norm": "per_image"}}),
    "beta50": ("orientation weight beta 50 (instead of 500)", {"overrides": {"beta": 50.0}}),
    "lr3e-4": ("lr 3e-4", {"overrides": {"lr": 3e-4}}),
}
#: The rows above ran on the paper CycleGAN's encoder (the demo until 2026-12-20); these on
#: the demo's place-trained encoder (CycleGAN + ``lambda_place``), the base run of today.
_ALL = ["summer", "fall", "winter"]
VARIANTS.update({
    "place": ("place-trained encoder: cpu-demo preset, Ours on summer only", {}),
    "place_ours_all": ("place-trained encoder, Ours on all training conditions",
                       {"ours_conditions": _ALL}),
    "place_ours_all_augment3": ("place-trained encoder, Ours on all conditions + 3 copies",
                                {"ours_conditions": _ALL, "augment": 3}),
    "place_ours_all_per_image": ("place-trained encoder, Ours on all conditions + per-image "
                                 "std.", {"ours_conditions": _ALL,
                                          "overrides": {"input_norm": "per_image"}}),
    "place_local": ("place-trained encoder, SSIM's local normalisation of every input "
                    "(input_norm local, all regressors)", {"overrides": {"input_norm": "local"}}),
    "place_ours_all_local": ("place-trained encoder, Ours on all conditions + local "
                             "normalisation (all regressors)",
                             {"ours_conditions": _ALL, "overrides": {"input_norm": "local"}}),
    "place_ours_all_local_long": ("place-trained encoder, Ours on all conditions + local "
                                  "normalisation, 1,200 iterations (all regressors)",
                                  {"ours_conditions": _ALL,
                                   "overrides": {"input_norm": "local", "iterations": 1200}}),
    "place_ours_all_local_augment3": ("place-trained encoder, Ours on all conditions + local "
                                      "normalisation + 3 copies (all regressors)",
                                      {"ours_conditions": _ALL, "augment": 3,
                                       "overrides": {"input_norm": "local"}}),
    "place_ours_all_nodrop": ("place-trained encoder, Ours on all conditions, no dropout "
                              "(all regressors)",
                              {"ours_conditions": _ALL, "overrides": {"dropout": 0.0}}),
    "place_ours_all_long": ("place-trained encoder, Ours on all conditions, 1,200 iterations",
                            {"ours_conditions": _ALL, "overrides": {"iterations": 1200}}),
    "place_ours_all_long_augment3": ("place-trained encoder, Ours on all conditions, 1,200 "
                                     "iterations + 3 copies (all regressors)",
                                     {"ours_conditions": _ALL, "augment": 3,
                                      "overrides": {"iterations": 1200}}),
    "place_ours_all_augment3_b16_800": ("place-trained encoder, Ours on all conditions, "
                                        "3 copies, batch 16 x 800 iterations (the demo's "
                                        "compute; all regressors)",
                                        {"ours_conditions": _ALL, "augment": 3,
                                         "overrides": {"iterations": 800, "batch_size": 16}}),
    "place_ours_all_b16_800": ("place-trained encoder, Ours on all conditions, batch 16 x 800 "
                               "iterations (the demo's compute; all regressors)",
                               {"ours_conditions": _ALL,
                                "overrides": {"iterations": 800, "batch_size": 16}}),
    "place_ours_all_augment3_b16_1200": ("place-trained encoder, Ours on all conditions, "
                                         "3 copies, batch 16 x 1,200 iterations (all "
                                         "regressors)",
                                         {"ours_conditions": _ALL, "augment": 3,
                                          "overrides": {"iterations": 1200,
                                                        "batch_size": 16}}),
})


def _apply(pose: dict[str, Any], changes: dict[str, Any], seed: int) -> dict[str, Any]:
    out = copy.deepcopy(pose)
    for k, v in changes.items():
        if k == "overrides":
            out["overrides"] = {**out.get("overrides", {}), **v}
        else:
            out[k] = v
    out["overrides"] = {**out.get("overrides", {}), "seed": seed, "progress": False}
    return out


def base_run(args: argparse.Namespace) -> Path:
    """A finished demo run directory (computed once under ``--work`` when not given)."""
    if args.base:
        return Path(args.base)
    base = args.work / "base"
    if not (base / "extract" / "stage.json").exists():
        base.parent.mkdir(parents=True, exist_ok=True)
        if not base.exists():
            base.mkdir()
        from ganloc.pipeline.config import load_config
        from ganloc.pipeline.experiment import run_pipeline, validate

        cfg = load_config(preset="cpu-demo")
        validate(cfg)
        run_pipeline(cfg, base, stop_after="extract")
    return base


def run_variant(base: Path, work: Path, variant: str, seed: int) -> dict[str, Any]:
    from ganloc.pipeline.experiment import run_pipeline, validate

    cfg = json.loads((base / "config.json").read_text())
    from ganloc.pipeline.config import DEFAULTS

    for table in ("gan", "pose"):  # runs made before a setting existed
        for k, v in DEFAULTS[table].items():
            cfg[table].setdefault(k, v)
    cfg["pose"] = _apply(cfg["pose"], VARIANTS[variant][1], seed)
    cfg["pose"]["enabled"] = True
    validate(cfg)
    run = work / f"{variant}-s{seed}"
    if not run.exists():
        run.mkdir(parents=True)
        for item in base.iterdir():  # hard links: the cached stages are only read
            if item.is_dir() and item.name in ("synth", "train-gan", "select-layer",
                                               "extract", "match"):
                subprocess.run(["cp", "-al", str(item), str(run / item.name)], check=True)
        shutil.copy2(base / "config.json", run / "config.json")
    t0 = time.perf_counter()
    summary = run_pipeline(cfg, run)
    pose = summary["pose"]
    return {"variant": variant, "seed": seed, "seconds": time.perf_counter() - t0,
            "errors": {t: {m: {"t": e["mean_translation_m"], "r": e["mean_rotation_deg"]}
                           for m, e in per.items()} for t, per in pose["errors"].items()},
            "train_conditions": pose["train_conditions"]}


# ----------------------------------------------------------------------------- results
def markdown(rows: list[dict[str, Any]]) -> str:
    if not rows:
        return "(no results yet)"
    tests = list(rows[0]["errors"])
    methods = list(rows[0]["errors"][tests[0]])
    lines = ["Synthetic demo route (200 places, ~400 m), one trained CycleGAN + fitted read-out "
             "per encoder, pose stage rerun per variant: rows without \"place-trained\" use "
             "the paper CycleGAN's encoder (the demo's until 2026-12-20, Xeon with AMX), "
             "\"place-trained encoder\" rows the demo's CycleGAN with the place term (the "
             "bundled generator; float32 on a Xeon without native bf16, 2026-12-20). "
             "Mean translation error in metres "
             "(mean ± standard deviation over the seeds of `pose.overrides.seed`, n = seeds); "
             "PoseNet / PoseNet++ / Ours are trained, the others need no training.", ""]
    for t in tests:
        lines += [f"**{t}**", "",
                  "| variant | n | " + " | ".join(methods) + " |",
                  "|---|---|" + "---|" * len(methods)]
        for v, (desc, _) in VARIANTS.items():
            rs = [r for r in rows if r["variant"] == v and t in r["errors"]]
            if not rs:
                continue
            cells = [mean_sd([r["errors"][t][m]["t"] for r in rs if m in r["errors"][t]], 1)
                     for m in methods]
            lines.append(f"| {desc} | {len(rs)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines).rstrip()


def write_readme(rows: list[dict[str, Any]]) -> None:
    write_block("pose", "Pose-learning study (issue 12)", markdown(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--base", type=Path, default=None, help="a finished demo run directory")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    study_args(ap, "runs/bench_pose", RESULTS)
    args = ap.parse_args()
    if not args.report_only:
        base = base_run(args)
        rows = load_rows(args.results)
        for seed in args.seeds:
            for v in args.variants:
                row = run_variant(base, args.work, v, seed)
                rows = put_row(rows, row)
                save_rows(rows, args.results)
                write_readme(merged_rows("pose"))
                print(v, seed, {t: {m: round(e["t"], 1) for m, e in per.items()}
                                for t, per in row["errors"].items()}, flush=True)
    write_readme(merged_rows("pose"))
    print(markdown(merged_rows("pose")))


if __name__ == "__main__":
    main()
