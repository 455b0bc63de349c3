"""Stage ``select-layer``: rank G_AB's layers by F1 on a paired set (Fig. 5)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from ganloc.exceptions import ParameterError

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "select-layer"
SUMMARY = "layer"


def applies(ctx: Context) -> bool:
    """Always (a fixed ``features.layer`` is recorded without computing)."""
    return True


def key(ctx: Context) -> dict[str, Any]:
    """The trained generator, the features table and the training images."""
    return {"gan": ctx.token("train-gan"), "features": ctx.cfg["features"],
            "data": ctx.data_key("train")}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Layer selection on the paired ``select_database`` / ``select_query`` images."""
    from ganloc.features import select_layer

    f = ctx.cfg["features"]
    if f["layer"] != "auto":
        if f["fusion"] != "sum":
            raise ParameterError("features.fusion='fitted' needs features.layer='auto' (the "
                                 "weights are fitted during layer selection)")
        return {"best_layer": f["layer"], "selected": False}
    route = ctx.train_route
    sel = select_layer(ctx.generator, route.load_images(f["select_database"]),
                       route.load_images(f["select_query"]), tap=f["tap"],
                       out_size=f["out_size"], image_size=f["image_size"], out_dir=stage,
                       device=ctx.device, labels=(f["select_database"], f["select_query"]),
                       fusion=f["fusion"], n_maps=f["n_maps"], combine=f["combine"])
    res = sel.to_dict()
    if "files" in res:
        res["files"] = {k: ctx.runner.rel(v) for k, v in res["files"].items()}
    return {**res, "selected": True}
