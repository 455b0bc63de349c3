"""Stage ``extract``: fused feature maps of every evaluation condition."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from ganloc.pipeline import dataset
from ganloc.utils.files import atomic_npy

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "extract"
SUMMARY = None


def applies(ctx: Context) -> bool:
    """Always."""
    return True


def check(cfg: Mapping[str, Any]) -> None:
    """No settings of its own: the read-out (``features``) is checked by select-layer."""


def _feature_settings(ctx: Context) -> dict[str, Any]:
    f = ctx.cfg["features"]
    return {"tap": f["tap"], "out_size": f["out_size"], "image_size": f["image_size"]}


def key(ctx: Context) -> dict[str, Any]:
    """Generator, layer, read-out settings, and the evaluation images of the needed conditions."""
    return {"gan": ctx.token("train-gan"), "layer": ctx.token("select-layer"),
            "features": _feature_settings(ctx), "data": ctx.data_key("eval"),
            "conditions": dataset.needed_conditions(ctx.cfg)}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """One ``<condition>.npy`` of (N, h, w) float32 maps per condition (written atomically)."""
    files = {}
    for c in dataset.needed_conditions(ctx.cfg):
        maps = ctx.features(ctx.eval_route.load_images(c))
        path = atomic_npy(stage / f"{c}.npy", maps)
        files[c] = ctx.runner.rel(path)
    return {"files": files, "layer": ctx.layer, "layers": ctx.feature_layers,
            "groups": ctx.feature_groups}
