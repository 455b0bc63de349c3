"""The paper's protocol end to end, as cached stages of one run.

Data, CycleGAN, layer selection, fused features, place recognition against the baselines,
and pose regression.

Every method's Q x D scores (ours, raw-pixel SSIM) or matches (SeqSLAM, HOG + network
flow) go through the one evaluation path, :mod:`ganloc.evaluation.metrics`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping, Optional

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.exceptions import ParameterError
from ganloc.pipeline.config import gan_config, pose_config
from ganloc.pipeline.stages import StageRunner

__all__ = ["METHOD_LABELS", "run_pipeline"]

#: Display names of the place-recognition methods.
METHOD_LABELS = {
    "ours": "Ours (fused-map SSIM)",
    "ssim": "Raw-pixel SSIM",
    "seqslam": "SeqSLAM",
    "flow": "HOG + network flow",
}


def _load_route(cfg: Mapping[str, Any], runner: StageRunner) -> Any:
    from ganloc import data

    d = cfg["data"]
    kind = d["kind"]
    if kind == "synthetic":
        s = cfg["synth"]
        params = {**s, "seed": cfg["seed"]}

        def synth(stage: Path) -> dict[str, Any]:
            data.generate_synthetic_route(stage / "route", n_frames=s["n_frames"], size=s["size"],
                                          conditions=s["conditions"], seed=cfg["seed"],
                                          jitter=s["jitter"])
            return {"root": str(stage / "route")}

        root = runner.run("synth", params, synth)["root"]
        route = data.load_folder(root)
    else:
        if not d["root"]:
            raise ParameterError(f"data.root: a dataset root is needed for data.kind={kind!r}")
        root = Path(d["root"]).expanduser()
        if not root.exists():
            raise FileNotFoundError(f"data.root: dataset root not found: {root}")
        route = data.load_route(kind, root, **d["options"])
    if d["conditions"]:
        _check_conditions(route, list(d["conditions"]), "data.conditions")
        route = route.select(d["conditions"])
    if d["dark_threshold"] > 0 and route.aligned:
        route = route.filter_dark(d["dark_threshold"])
    n = min(route.n_images(c) for c in route.conditions)
    if d["max_frames"] and n > d["max_frames"] and route.aligned:
        route = route.subset(np.linspace(0, n - 1, d["max_frames"]).round().astype(int))
    return route


def _split(route: Any, rng: list[float], what: str) -> Any:
    """The frames of an aligned route in the fraction range ``rng = [start, stop)``."""
    lo, hi = float(rng[0]), float(rng[1])
    if not 0.0 <= lo < hi <= 1.0:
        raise ParameterError(f"{what}: expected 0 <= start < stop <= 1, got {rng}")
    if (lo, hi) == (0.0, 1.0):
        return route
    if not route.aligned:
        raise ParameterError(f"{what}: only aligned routes (same frame count per condition) "
                             "can be split by frame range")
    n = route.n_images(route.conditions[0])
    idx = np.arange(int(round(lo * n)), int(round(hi * n)))
    if len(idx) < 2:
        raise ParameterError(f"{what}: {rng} keeps fewer than 2 of {n} frames")
    return route.subset(idx)


def _check_conditions(route: Any, names: list[str], what: str) -> None:
    for c in names:
        if c not in route.conditions:
            raise ParameterError(f"{what}: unknown condition {c!r}; the dataset has "
                                 f"{list(route.conditions)}")


def _gray(images: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, h, w) float32 in [0, 1]."""
    out = np.empty((len(images), *hw), np.float32)
    for i, im in enumerate(images):
        g = cv2.cvtColor(im, cv2.COLOR_RGB2GRAY)
        out[i] = cv2.resize(g, (hw[1], hw[0]), interpolation=cv2.INTER_AREA) / 255.0
    return out


def _plot_pr(curves: Mapping[str, Any], title: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 4.0), dpi=120)
    for name, res in curves.items():
        c = res.curve
        ax.plot(c.recall, c.precision, label=f"{METHOD_LABELS.get(name, name)} "
                                              f"(F1 {res.max_f1:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def _pairs(cfg: Mapping[str, Any]) -> list[tuple[str, str]]:
    e = cfg["experiment"]
    if e["pairs"]:
        return [(str(p[0]), str(p[1])) for p in e["pairs"]]
    return [(e["database"], q) for q in e["queries"]]


def run_pipeline(cfg: Mapping[str, Any], run_dir: Path, *, stop_after: Optional[str] = None
                 ) -> dict[str, Any]:
    """Run (or resume) every stage of the protocol in ``run_dir``.

    Stages: ``synth`` (synthetic data only), ``train-gan``, ``select-layer``, ``extract``,
    ``match`` (place recognition per condition pair, PR figures), ``pose`` (PoseNet,
    PoseNet++, ours), then the report files are written by :mod:`ganloc.pipeline.report`.

    Args:
        cfg: A resolved configuration (:func:`ganloc.pipeline.config.load_config`).
        run_dir: The run directory (created by the caller, never overwritten).
        stop_after: Stop after this stage (for the per-stage CLI commands).

    Returns:
        A summary dict (also written to ``run_dir/summary.json``).
    """
    from ganloc.evaluation import metrics
    from ganloc.utils import resolve_device

    t_start = time.perf_counter()
    device = str(resolve_device(cfg["device"]))
    runner = StageRunner(run_dir)
    (run_dir / "config.json").write_text(json.dumps(cfg, indent=2))
    summary: dict[str, Any] = {"run_dir": str(run_dir), "preset": cfg["preset"],
                               "device": device}
    full = _load_route(cfg, runner)
    summary["dataset"] = full.describe()
    route = _split(full, cfg["data"]["train_range"], "data.train_range")
    eval_route = _split(full, cfg["data"]["eval_range"], "data.eval_range")
    g = cfg["gan"]
    _check_conditions(route, [*g["domain_a"], g["domain_b"]], "gan.domain_a/domain_b")
    if stop_after == "synth":
        return summary

    # --- CycleGAN --------------------------------------------------------------------
    def train_gan(stage: Path) -> dict[str, Any]:
        from ganloc.training import train_cyclegan

        conf = gan_config(cfg, device)
        domain_a = {c: route.images[c] for c in g["domain_a"]}
        gan_dir = train_cyclegan(conf, domain_a, route.images[g["domain_b"]],
                                 runs_root=stage, name="cyclegan")
        return {"run_dir": str(gan_dir), "checkpoint": str(gan_dir / "checkpoints" / "latest.pt"),
                "config": conf.to_dict()}

    gan = runner.run("train-gan", {"gan": g, "seed": cfg["seed"], "data": cfg["data"],
                                   "synth": cfg["synth"]}, train_gan)
    summary["gan"] = gan
    if stop_after == "train-gan":
        return summary
    from ganloc.features import FeatureExtractor, select_layer
    from ganloc.models.cyclegan import count_parameters, load_generator

    generator = load_generator(gan["checkpoint"])
    gc = gan.get("config") or {}
    summary["networks"] = {"CycleGAN generator G_AB": {
        "parameters": count_parameters(generator), "preset": gc.get("preset"),
        "architecture": f"ngf {generator.ngf}, {generator.n_blocks} residual blocks",
        "input": f"{gc.get('image_size')} x {gc.get('image_size')} crops",
        "iterations": gc.get("n_iters")}}
    f = cfg["features"]
    _check_conditions(route, [f["select_database"], f["select_query"]], "features.select_*")

    # --- layer selection -------------------------------------------------------------
    def choose_layer(stage: Path) -> dict[str, Any]:
        if f["layer"] != "auto":
            return {"best_layer": f["layer"], "selected": False}
        db = route.load_images(f["select_database"])
        qu = route.load_images(f["select_query"])
        sel = select_layer(generator, db, qu, tap=f["tap"], out_size=f["out_size"],
                           image_size=f["image_size"], out_dir=stage, device=device,
                           labels=(f["select_database"], f["select_query"]))
        return {**sel.to_dict(), "selected": True}

    layer_res = runner.run("select-layer", {"gan": gan, "features": f}, choose_layer)
    layer = layer_res["best_layer"]
    summary["layer"] = layer_res
    if stop_after == "select-layer":
        return summary
    extractor = FeatureExtractor(generator, layers=(layer,), tap=f["tap"], out_size=f["out_size"],
                                 image_size=f["image_size"], device=device)

    # --- fused features --------------------------------------------------------------
    e = cfg["experiment"]
    pairs = _pairs(cfg)
    _check_conditions(eval_route, sorted({c for p in pairs for c in p}), "experiment pairs")
    needed = sorted({c for p in pairs for c in p})

    def extract(stage: Path) -> dict[str, Any]:
        files = {}
        for c in needed:
            maps = extractor.extract(eval_route.load_images(c))[layer]
            np.save(stage / f"{c}.npy", maps)
            files[c] = str(stage / f"{c}.npy")
        return {"files": files, "layer": layer}

    feats = runner.run("extract", {"gan": gan, "layer": layer, "features": f, "conds": needed},
                       extract)
    if stop_after == "extract":
        return summary

    # --- place recognition -----------------------------------------------------------
    tol = cfg["data"]["tolerance"]

    def match(stage: Path) -> dict[str, Any]:
        from ganloc import score_matrix
        from ganloc.evaluation.flow import flow_baseline
        from ganloc.evaluation.seqslam import seqslam

        hw = (int(e["raw_size"][0]), int(e["raw_size"][1]))
        ks = tuple(int(k) for k in e["ks"])
        out: dict[str, Any] = {"pairs": [], "tolerance": None}
        raw: dict[str, np.ndarray] = {}

        def gray(c: str) -> np.ndarray:  # raw images for the baselines, loaded once
            if c not in raw:
                raw[c] = _gray(eval_route.load_images(c), hw)
            return raw[c]

        for dbc, qc in pairs:
            lists = eval_route.ground_truth(qc, dbc, None if tol < 0 else tol)
            gt = metrics.gt_from_lists(lists, eval_route.n_images(dbc))
            res: dict[str, Any] = {}
            for m in e["methods"]:
                t0 = time.perf_counter()
                if m == "ours":
                    s = score_matrix(np.load(feats["files"][qc]), np.load(feats["files"][dbc]))
                    r = metrics.evaluate(s, gt, ks=ks)
                elif m == "ssim":
                    r = metrics.evaluate(score_matrix(gray(qc), gray(dbc)), gt, ks=ks)
                elif m == "seqslam":
                    r = seqslam(gray(qc), gray(dbc), e["seqslam_preset"]).evaluate(gt)
                elif m == "flow":
                    r = flow_baseline(gray(qc), gray(dbc), fan_out=e["flow_fan_out"]).evaluate(gt)
                else:
                    raise ParameterError(f"experiment.methods: unknown {m!r}; choose from "
                                         f"{list(METHOD_LABELS)}")
                res[m] = r
                logger.info("%s vs %s, %s: F1 %.3f (%.1f s)", qc, dbc, m, r.max_f1,
                            time.perf_counter() - t0)
            fig = _plot_pr(res, f"query {qc} vs database {dbc}", stage / f"pr_{dbc}_{qc}.png")
            out["pairs"].append({"database": dbc, "query": qc, "figure": str(fig),
                                 "results": {m: _eval_summary(r) for m, r in res.items()}})
        out["tolerance"] = (eval_route.tolerance if tol < 0 else tol, eval_route.tolerance_unit)
        return out

    summary["place_recognition"] = runner.run(
        "match", {"features": feats, "experiment": e, "tol": tol, "data": cfg["data"]}, match)
    if stop_after == "match":
        return summary

    # --- 6-DoF pose ------------------------------------------------------------------
    p = cfg["pose"]
    if p["enabled"] and full.has_poses:
        _check_conditions(full, [*p["train_conditions"], *p["test_conditions"]],
                          "pose conditions")

        def pose(stage: Path) -> dict[str, Any]:
            from ganloc.evaluation.pose import plot_trajectories, pose_table
            from ganloc.training.posenet import compare_on_route, fused_feature_fn

            conf = pose_config(cfg, device)
            cmp = compare_on_route(full, p["train_conditions"], p["test_conditions"],
                                   features=fused_feature_fn(extractor, layer), config=conf,
                                   methods=p["methods"], image_size=p["image_size"],
                                   run_dir=stage)
            table = pose_table(cmp.errors)
            figs = {t: str(plot_trajectories(cmp.gt[t], cmp.predictions[t],
                                             stage / f"trajectories_{t}.png",
                                             title=f"{full.name}: test on {t}"))
                    for t in cmp.gt}
            return {"table": table, "figures": figs,
                    "errors": {t: {m: er.summary() for m, er in per.items()}
                               for t, per in cmp.errors.items()},
                    "train_conditions": cmp.train_conditions,
                    "iterations_per_second": cmp.iterations_per_second,
                    "networks": {m: {"parameters": cmp.parameters[m], "preset": p["preset"],
                                     "input": " x ".join(map(str, cmp.input_shape[m])),
                                     "iterations": conf.iterations}
                                 for m in cmp.parameters}}

        summary["pose"] = runner.run("pose", {"pose": p, "layer": layer, "gan": gan,
                                              "data": cfg["data"]}, pose)
    else:
        summary["pose"] = None
    summary["stage_seconds"] = runner.timings
    summary["reused_stages"] = runner.skipped
    summary["total_seconds"] = time.perf_counter() - t_start
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
    return summary


def _eval_summary(r: Any) -> dict[str, Any]:
    return {"max_f1": r.max_f1, "f1_threshold": r.f1_threshold, "auc_pr": r.auc_pr,
            "average_precision": r.average_precision,
            "recall_at_100_precision": r.recall_at_100_precision,
            "recall_at_k": {str(k): v for k, v in r.recall_at_k.items()},
            "n_queries": r.n_queries, "protocol": r.protocol}
