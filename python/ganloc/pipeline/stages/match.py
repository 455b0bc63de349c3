"""Stage ``match``: place recognition of every condition pair, every method, one metric path.

Every method's Q x D scores (ours, raw-pixel SSIM) or matches (SeqSLAM, HOG + network
flow, and SeqSLAM's search on the differences of ours / raw SSIM) go through
:mod:`ganloc.evaluation.metrics`.
"""

from __future__ import annotations

import time
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Callable, Mapping

import numpy as np

from ganloc._logging import logger
from ganloc.exceptions import ParameterError
from ganloc.pipeline import checks, dataset
from ganloc.pipeline.stages import extract, netvlad

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "match"
SUMMARY = "place_recognition"
#: The fused maps, and the NetVLAD descriptors when that method is used (a stage that does
#: not apply adds no token to the key).
REQUIRES: tuple[ModuleType, ...] = (extract, netvlad)
#: No stage reads its result.
TOKEN_KEY = None
#: Other stages' tables this one reads: the tolerance.
READS: tuple[str, ...] = ("data",)

#: Display names of the place-recognition methods (keys of ``summary.json``).
METHOD_LABELS = {
    "ours": "Ours (fused-map SSIM)",
    "ssim": "Raw-pixel SSIM",
    "seqslam": "SeqSLAM",
    "flow": "HOG + network flow",
    "ours_seqslam": "Ours + SeqSLAM search",
    "ssim_seqslam": "Raw SSIM + SeqSLAM search",
    # cosine scores of NetVLAD descriptors (stage netvlad); the report names the variant:
    # "NetVLAD (trained on route)" or "NetVLAD (<name> weights)" (method_label)
    netvlad.METHOD: "NetVLAD",
}

#: The ``[experiment]`` table: place recognition.
DEFAULTS: dict[str, dict[str, Any]] = {
    "experiment": {
        "database": "summer",
        "queries": ["rain", "fog", "night"],
        # METHOD_LABELS; *_seqslam: SeqSLAM's search on 1 - S
        "methods": ["ours", "ssim", "seqslam", "flow", "ours_seqslam", "ssim_seqslam",
                    netvlad.METHOD],
        "pairs": [],              # explicit [["db", "query"], ...] pairs instead
        "raw_size": [32, 64],     # (h, w) of raw-pixel SSIM, SeqSLAM and HOG inputs
        "seqslam_preset": "openseqslam",
        "flow_fan_out": 5,
        "ks": [1, 5],
    },
}


def applies(ctx: Context) -> bool:
    """Always."""
    return True


def key(ctx: Context) -> dict[str, Any]:
    """Experiment table, tolerance, evaluation images.

    (The tokens of the fused maps and the NetVLAD descriptors: REQUIRES.)
    """
    return {"experiment": ctx.cfg["experiment"], "tolerance": ctx.cfg["data"]["tolerance"],
            "data": ctx.data_key("eval")}


def condition_uses(cfg: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """The conditions the ``[experiment]`` table names (every evaluated pair)."""
    return [("experiment pairs", dataset.needed_conditions(cfg))]


def method_label(ctx: Context, method: str) -> str:
    """The display name of ``method`` in this run (NetVLAD: which network)."""
    if method == netvlad.METHOD and ctx.has_result(netvlad.NAME):
        return str(ctx.input(netvlad.NAME)["label"])
    return METHOD_LABELS.get(method, method)


def check_methods(methods: list[str]) -> None:
    """Raise a ParameterError for a method name :data:`METHOD_LABELS` does not know."""
    checks.names(methods, "experiment.methods", METHOD_LABELS, nonempty=True)


#: The smallest raw-pixel side of the "flow" baseline (one HOG block).
FLOW_MIN_SIDE = 16


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[experiment]`` table: conditions, methods, sizes, SeqSLAM preset, K.

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    from ganloc import presets

    e = cfg["experiment"]
    if not isinstance(e["database"], str) or not e["database"]:
        raise ParameterError(f"experiment.database: expected a condition name, got "
                             f"{e['database']!r}")
    checks.names(e["queries"], "experiment.queries")
    pairs = e["pairs"]
    for p in pairs:
        if (not isinstance(p, list) or len(p) != 2
                or not all(isinstance(c, str) and c for c in p)):
            raise ParameterError(f"experiment.pairs: expected [[database, query], ...] "
                                 f"condition names, got {p!r} in {pairs!r}")
    if not pairs and not e["queries"]:
        raise ParameterError("experiment.queries: no query condition (and no "
                             "experiment.pairs): nothing to evaluate")
    check_methods(list(e["methods"]))
    flow = "flow" in e["methods"]
    raw = e["raw_size"]
    if not isinstance(raw, list):  # [h, w] only (what the stages index)
        raise ParameterError(f"experiment.raw_size: expected [height, width], got {raw!r}")
    checks.size(raw, "experiment.raw_size" + (" (with the 'flow' method)" if flow else
                                              " (raw-pixel SSIM: an 11 x 11 window)"),
                FLOW_MIN_SIDE if flow else checks.SSIM_WINDOW)
    checks.choice(e["seqslam_preset"], "experiment.seqslam_preset", presets.names("seqslam"))
    checks.integer(e["flow_fan_out"], "experiment.flow_fan_out", 1, 10_000)
    ks = e["ks"]
    if not isinstance(ks, list) or not ks:
        raise ParameterError(f"experiment.ks: expected a non-empty list of K, got {ks!r}")
    for k in ks:
        checks.integer(k, "experiment.ks", 1)


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Evaluate every method on every (database, query) pair; PR figures per pair."""
    from ganloc.evaluation import metrics
    from ganloc.viz import plot_pr

    e = ctx.cfg["experiment"]
    check_methods(list(e["methods"]))
    tol = ctx.cfg["data"]["tolerance"]
    route = ctx.eval_route
    hw = (int(e["raw_size"][0]), int(e["raw_size"][1]))
    raw: dict[str, np.ndarray] = {}

    def gray(c: str) -> np.ndarray:  # raw images for the baselines, loaded once
        if c not in raw:
            raw[c] = dataset.gray(route.load_images(c), hw)
        return raw[c]

    out: dict[str, Any] = {"pairs": []}
    for dbc, qc in dataset.pairs(ctx.cfg):
        lists = route.ground_truth(qc, dbc, None if tol < 0 else tol)
        gt = metrics.gt_from_lists(lists, route.n_images(dbc))
        res = evaluate_pair(ctx, qc, dbc, gt, gray)
        fig = plot_pr({method_label(ctx, m): r for m, r in res.items()},
                      f"query {qc} vs database {dbc}", stage / f"pr_{dbc}_{qc}.png")
        out["pairs"].append({"database": dbc, "query": qc, "figure": ctx.runner.rel(fig),
                             "results": {m: eval_summary(r) for m, r in res.items()}})
    out["tolerance"] = (route.tolerance if tol < 0 else tol, route.tolerance_unit)
    out["labels"] = {m: method_label(ctx, m) for m in e["methods"]}
    return out


def evaluate_pair(ctx: Context, qc: str, dbc: str, gt: Any,
                  gray: Callable[[str], np.ndarray]) -> dict[str, Any]:
    """Every configured method on queries ``qc`` against database ``dbc``.

    Args:
        ctx: The run context (fused maps of the extract stage, experiment settings).
        qc: Query condition.
        dbc: Database condition.
        gt: Ground truth (:class:`ganloc.evaluation.metrics.GroundTruth`).
        gray: Condition -> (N, h, w) float32 grayscale images for the pixel baselines.

    Returns:
        Method -> :class:`ganloc.evaluation.metrics.Evaluation`.
    """
    from ganloc.evaluation import metrics
    from ganloc.evaluation.flow import flow_baseline
    from ganloc.evaluation.seqslam import seqslam, seqslam_on_difference
    from ganloc.evaluation.ssim import score_matrix
    from ganloc.features import fused_score_matrix

    e = ctx.cfg["experiment"]
    maps = ctx.input(extract.NAME)
    feats = maps["files"]
    ks = tuple(int(k) for k in e["ks"])
    scores: dict[str, np.ndarray] = {}

    def ours() -> np.ndarray:
        if "ours" not in scores:
            scores["ours"] = fused_score_matrix(np.load(ctx.runner.path(feats[qc])),
                                                np.load(ctx.runner.path(feats[dbc])),
                                                groups=maps.get("groups"))
        return scores["ours"]

    def ssim() -> np.ndarray:
        if "ssim" not in scores:
            scores["ssim"] = score_matrix(gray(qc), gray(dbc))
        return scores["ssim"]

    def descriptors() -> np.ndarray:  # cosine similarities of the NetVLAD descriptors
        from ganloc.evaluation.retrieval import cosine_scores

        files = ctx.input(netvlad.NAME)["files"]
        return cosine_scores(np.load(ctx.runner.path(files[qc])),
                             np.load(ctx.runner.path(files[dbc])))

    runs: Mapping[str, Callable[[], Any]] = {
        "ours": lambda: metrics.evaluate(ours(), gt, ks=ks),
        "ssim": lambda: metrics.evaluate(ssim(), gt, ks=ks),
        "seqslam": lambda: seqslam(gray(qc), gray(dbc), e["seqslam_preset"]).evaluate(gt),
        "flow": lambda: flow_baseline(gray(qc), gray(dbc),
                                      fan_out=e["flow_fan_out"]).evaluate(gt),
        "ours_seqslam": lambda: seqslam_on_difference(
            1.0 - ours(), e["seqslam_preset"], overwrite=True).evaluate(gt),
        "ssim_seqslam": lambda: seqslam_on_difference(
            1.0 - ssim(), e["seqslam_preset"], overwrite=True).evaluate(gt),
        netvlad.METHOD: lambda: metrics.evaluate(descriptors(), gt, ks=ks),
    }
    res: dict[str, Any] = {}
    for m in e["methods"]:
        t0 = time.perf_counter()
        res[m] = runs[m]()
        logger.info("%s vs %s, %s: F1 %.3f (%.1f s)", qc, dbc, m, res[m].max_f1,
                    time.perf_counter() - t0)
    return res


def eval_summary(r: Any) -> dict[str, Any]:
    """The JSON form of a :class:`ganloc.evaluation.metrics.Evaluation`."""
    return {"max_f1": r.max_f1, "f1_threshold": r.f1_threshold, "auc_pr": r.auc_pr,
            "average_precision": r.average_precision,
            "recall_at_100_precision": r.recall_at_100_precision,
            "recall_at_k": {str(k): v for k, v in r.recall_at_k.items()},
            "n_queries": r.n_queries, "protocol": r.protocol}
