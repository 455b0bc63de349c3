"""Stage ``select-layer``: rank G_AB's layers by F1 on a paired set (Fig. 5)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.pipeline import checks
from ganloc.pipeline.stages import train_gan
from ganloc.utils.files import atomic_file

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "select-layer"
SUMMARY = "layer"
#: Ranks the layers of G_AB (:attr:`Context.generator`).
REQUIRES: tuple[ModuleType, ...] = (train_gan,)
#: Its token enters the keys of the stages that read the selection as ``"layer"``.
TOKEN_KEY = "layer"
#: Other stages' tables this one reads: ``gan.weights`` (a shipped read-out) and the
#: generator's block count.
READS: tuple[str, ...] = ("gan",)

#: The ``[features]`` table: the fused-feature read-out (also read by extract and pose).
DEFAULTS: dict[str, dict[str, Any]] = {
    "features": {
        "layer": "auto",          # "auto" = select by F1 on the paired set below
        "tap": "conv",            # ganloc.features.DEFAULT_TAP: before instance norm
        "out_size": 64,
        "image_size": 128,
        "select_database": "summer",
        "select_query": "winter",
        # "sum": the paper's channel sum (Eq. 4); "fitted": channel weights fitted on the
        # select_* pairs, n_maps candidate maps per image (ganloc.features.weights)
        # (cpu-demo default: "fitted", a measured deviation from the paper - README;
        # the "paper" preset keeps "sum")
        "fusion": "fitted",
        "n_maps": [1, 2, 4],
        "combine": 3,             # "fitted": average the scores of this many best layers
    },
}
#: Settings that take an int (square) or [height, width].
SIZE_KEYS = ("features.image_size", "features.out_size")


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
    from ganloc.pipeline.components import gan_config

    f = cfg["features"]
    layer = f["layer"]
    blocks = None if cfg["gan"]["weights"] else gan_config(cfg).n_blocks
    known = re.fullmatch(r"(u?conv[123]|res[1-9][0-9]*)", layer) is not None if isinstance(
        layer, str) else False
    if known and blocks is not None and layer.startswith("res"):
        known = int(layer[3:]) <= blocks
    if layer == SHIPPED:
        known = True
    if layer not in ("auto", SHIPPED) and not known:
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
    if fusion == "fitted" and layer not in ("auto", SHIPPED):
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


#: ``features.layer`` for the read-out shipped with ``gan.weights`` (a pretrained set).
SHIPPED = "shipped"


def _shipped_readout(cfg: Mapping[str, Any]) -> Any:
    """The :class:`~ganloc.localization.Readout` shipped with ``gan.weights``.

    Raises:
        ParameterError: ``gan.weights`` names no shipped set, its read-out is unreadable, or
            ``features.tap`` / ``out_size`` / ``image_size`` differ from it.
    """
    from ganloc.localization import MapError, Readout
    from ganloc.models.bundle import READOUT, weights_dir
    w = cfg["gan"]["weights"]
    if not train_gan.shipped_name(w):
        raise ParameterError(f"features.layer = 'shipped': takes the read-out shipped with "
                             f"gan.weights, which must name a pretrained set that ships with "
                             f"ganloc (e.g. 'nordland-64x32'), got gan.weights = {w!r}")
    path = weights_dir(w) / READOUT
    try:
        ro = Readout.from_dict(json.loads(path.read_text()), str(path))
    except (OSError, ValueError, MapError) as e:
        raise ParameterError(f"features.layer = 'shipped': cannot read {path}: {e}") from None
    f = cfg["features"]
    for k in ("tap", "out_size", "image_size"):
        want = getattr(ro, k)
        have = f[k] if k == "tap" or isinstance(f[k], int) else tuple(f[k])
        if isinstance(want, tuple) and isinstance(have, int):
            have = (have, have)
        if isinstance(have, tuple) and isinstance(want, int):
            want = (want, want)
        if have != want:
            raise ParameterError(f"features.{k}: the read-out of gan.weights = {w!r} takes "
                                 f"{list(want) if isinstance(want, tuple) else want!r}, the "
                                 f"configuration says {f[k]!r}; set features.{k} to match")
    return ro


def shipped_selection(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The select-layer result of a shipped read-out (nothing selected, nothing fitted)."""
    ro = _shipped_readout(cfg)
    res: dict[str, Any] = {"best_layer": ro.layers[0], "selected": False,
                           "readout": cfg["gan"]["weights"]}
    if ro.weights is not None:
        res["fusion"] = "fitted"
        res["layers"] = {ly: {"weights": np.asarray(ro.weights[ly]).tolist(),
                              "n_maps": int(np.asarray(ro.weights[ly]).shape[1])}
                         for ly in ro.layers}
    return res


def check_inputs(cfg: Mapping[str, Any]) -> None:
    """With ``features.layer = "shipped"``: the shipped read-out fits the configuration."""
    if cfg["features"]["layer"] == SHIPPED:
        _shipped_readout(cfg)


def condition_uses(cfg: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """The conditions the ``[features]`` table names (the paired selection set)."""
    f = cfg["features"]
    return [("features.select_database / select_query", [f["select_database"],
                                                          f["select_query"]])]


def readout_settings(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The read-out's ``tap``, ``out_size`` and ``image_size`` (what extract and pose key on)."""
    f = cfg["features"]
    return {"tap": f["tap"], "out_size": f["out_size"], "image_size": f["image_size"]}


def key(ctx: Context) -> dict[str, Any]:
    """The features table and the training images (and the generator's token: REQUIRES)."""
    return {"features": ctx.cfg["features"], "data": ctx.data_key("train")}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Layer selection on the paired ``select_database`` / ``select_query`` images."""
    from ganloc.features import select_layer

    f = ctx.cfg["features"]
    if f["layer"] == SHIPPED:
        return shipped_selection(ctx.cfg)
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
