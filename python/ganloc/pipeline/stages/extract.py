"""Stage ``extract``: fused feature maps of every evaluation condition."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping, Optional

from ganloc.pipeline import dataset
from ganloc.pipeline.stages import select_layer, train_gan
from ganloc.utils.files import atomic_npy

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "extract"
SUMMARY: Optional[str] = None
#: Fused maps need G_AB and the selected read-out (:meth:`Context.features`).
REQUIRES: tuple[ModuleType, ...] = (train_gan, select_layer)
#: Its token enters the keys of the stages that read the maps as ``"features"``.
TOKEN_KEY = "features"
#: Other stages' tables this one reads: the read-out and the evaluated condition pairs.
READS: tuple[str, ...] = ("features", "experiment", "data")
#: No settings of its own.
DEFAULTS: dict[str, dict[str, Any]] = {}


def applies(ctx: Context) -> bool:
    """Always."""
    return True


def check(cfg: Mapping[str, Any]) -> None:
    """No settings of its own: the read-out (``features``) is checked by select-layer."""


def key(ctx: Context) -> dict[str, Any]:
    """Read-out settings and the evaluation images of the needed conditions.

    (The tokens of the generator and the selected layer: REQUIRES.)
    """
    return {"features": select_layer.readout_settings(ctx.cfg), "data": ctx.data_key("eval"),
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
