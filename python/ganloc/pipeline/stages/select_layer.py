"""Stage ``select-layer``: rank G_AB's layers by F1 on a paired set (Fig. 5)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from ganloc.exceptions import ParameterError
from ganloc.pipeline import checks
from ganloc.utils.files import atomic_file

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "select-layer"
SUMMARY = "layer"


def applies(ctx: Context) -> bool:
    """Always (a fixed ``features.layer`` is recorded without computing)."""
    return True


#: Fusions of the maps of a layer (``features.fusion``).
FUSIONS = ("sum", "fitted")


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[features]`` table (also the read-out that extract and pose use).

    The layer (``"auto"`` or a layer of the generator the configuration trains), tap,
    sizes, fusion and its candidate map counts and combined layers.

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    from ganloc.features import TAPS
    from ganloc.pipeline.config import gan_config

    f = cfg["features"]
    layer = f["layer"]
    blocks = None if cfg["gan"]["weights"] else gan_config(cfg).n_blocks
    known = re.fullmatch(r"(u?conv[123]|res[1-9][0-9]*)", layer) is not None if isinstance(
        layer, str) else False
    if known and blocks is not None and layer.startswith("res"):
        known = int(layer[3:]) <= blocks
    if layer != "auto" and not known:
        names = "conv1-3, res1-res{}, uconv1-3".format(blocks if blocks is not None else "B")
        raise ParameterError(f"features.layer: expected 'auto' or a generator layer ({names}), "
                             f"got {layer!r}")
    checks.choice(f["tap"], "features.tap", TAPS)
    checks.size(f["out_size"], "features.out_size (maps are scored with an 11 x 11 SSIM "
                "window)", checks.SSIM_WINDOW)
    checks.size(f["image_size"], "features.image_size", 8, multiple=4)
    for k in ("select_database", "select_query"):
        if not isinstance(f[k], str) or not f[k]:
            raise ParameterError(f"features.{k}: expected a condition name, got {f[k]!r}")
    fusion = checks.choice(f["fusion"], "features.fusion", FUSIONS)
    if fusion == "fitted" and layer != "auto":
        raise ParameterError("features.fusion='fitted' needs features.layer='auto' (the "
                             "weights are fitted during layer selection)")
    n_maps = f["n_maps"]
    if (not isinstance(n_maps, list) or not n_maps
            or not all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 4096
                       for v in n_maps)):
        raise ParameterError(f"features.n_maps: expected a non-empty list of map counts in "
                             f"[1, 4096], got {n_maps!r}")
    n_layers = 6 + blocks if blocks is not None else checks.MAX_INT
    checks.integer(f["combine"], "features.combine", 1, n_layers)


def key(ctx: Context) -> dict[str, Any]:
    """The trained generator, the features table and the training images."""
    return {"gan": ctx.token("train-gan"), "features": ctx.cfg["features"],
            "data": ctx.data_key("train")}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Layer selection on the paired ``select_database`` / ``select_query`` images."""
    from ganloc.features import select_layer

    f = ctx.cfg["features"]
    if f["layer"] != "auto":  # (check: a fixed layer goes with fusion "sum")
        return {"best_layer": f["layer"], "selected": False}
    route = ctx.train_route
    sel = select_layer(ctx.generator, route.load_images(f["select_database"]),
                       route.load_images(f["select_query"]), tap=f["tap"],
                       out_size=f["out_size"], image_size=f["image_size"], out_dir=stage,
                       device=ctx.device, labels=(f["select_database"], f["select_query"]),
                       fusion=f["fusion"], n_maps=f["n_maps"], combine=f["combine"])
    res = sel.to_dict()
    if "files" in res:  # relative to the run directory, here and in layer_selection.json
        res["files"] = {k: ctx.runner.rel(v) for k, v in res["files"].items()}
        with atomic_file(stage / "layer_selection.json") as fh:
            fh.write(json.dumps(res, indent=2).encode())
    return {**res, "selected": True}
