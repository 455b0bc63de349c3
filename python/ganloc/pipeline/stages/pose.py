"""Stage ``pose``: PoseNet, PoseNet++ and ours against baselines that need no training.

The comparison itself (Table 3, the baselines, the held-out frames) is
:func:`ganloc.training.posenet.compare.compare_on_route`; this stage feeds it the route,
the fused features of the run and, for the localizer baselines (``"Ours + PnP"``,
``"Retrieval (ours) + interpolation"``), ganloc's localizer (:mod:`ganloc.localization`)
on a map of the database frames.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping, Optional

import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.pipeline.stages import select_layer, train_gan
from ganloc.training.posenet.compare import BASELINES, LOCALIZER_BASELINES, METHODS
from ganloc.utils.files import file_sha256

if TYPE_CHECKING:
    from ganloc.data.base import Route
    from ganloc.localization import FusedFeatures, Map
    from ganloc.pipeline.stages import Context
    from ganloc.training.posenet import PoseTrainConfig

NAME = "pose"
SUMMARY = "pose"
#: Under DDP every rank trains (:func:`ganloc.training.posenet.train_posenet` uses DDP) and
#: evaluates; rank 0 alone writes the figures.
COLLECTIVE = True
#: The fused features (G_AB and the selected read-out) of "Ours", its retrieval and the
#: localizer's map.
REQUIRES: tuple[ModuleType, ...] = (train_gan, select_layer)
#: No stage reads its result.
TOKEN_KEY = None
#: Other stages' tables this one reads: the read-out, the raw-pixel size
#: (``experiment.raw_size``), the localizer's settings, the route.
READS: tuple[str, ...] = ("features", "experiment", "localize", "data")

#: The ``[pose]`` table: 6-DoF pose regression.
DEFAULTS: dict[str, dict[str, Any]] = {
    "pose": {
        "enabled": True,
        "train_conditions": ["summer", "fall", "winter"],
        "test_conditions": ["rain", "night"],
        # conditions "Ours" is trained on; [] = the first training condition (the paper's
        # "train on one condition, test on another")
        "ours_conditions": [],
        "preset": "cpu-demo",     # ganloc.presets.POSENET
        "image_size": 64,
        "methods": list(METHODS),
        # baselines without training (BASELINES)
        "baselines": list(BASELINES),
        "holdout_every": 5,       # every 5th place of the first training condition: a test row
        "augment": 0,             # photometric copies of each training image (all regressors)
        # a torchvision GoogLeNet state_dict on disk (e.g. ImageNet weights): the regressors
        # start from it (full-width network with batch norm); "" = Gaussian init (the paper)
        "pretrained": "",
        "overrides": {},          # PoseTrainConfig fields on top of the preset
    },
}
#: Settings that take an int (square) or [height, width].
SIZE_KEYS = ("pose.image_size",)


def applies(ctx: Context) -> bool:
    """When ``pose.enabled`` and the dataset has 6-DoF poses."""
    return bool(ctx.cfg["pose"]["enabled"] and ctx.full.has_poses)


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[pose]`` table: conditions, methods, baselines, sizes, hold-out, copies.

    And the :class:`~ganloc.training.posenet.PoseTrainConfig` that ``pose.preset`` +
    ``pose.overrides`` build, its device name included.

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    from ganloc.pipeline import checks

    p = cfg["pose"]
    train = checks.names(p["train_conditions"], "pose.train_conditions", nonempty=True)
    tests = checks.names(p["test_conditions"], "pose.test_conditions", nonempty=True)
    ours = checks.names(p["ours_conditions"], "pose.ours_conditions")
    leak = [t for t in tests if t in train or t in ours]
    if leak:
        raise ParameterError(f"pose.test_conditions: {leak} also used as training "
                             "condition(s) (pose.train_conditions / ours_conditions)")
    checks.size(p["image_size"], "pose.image_size", 16)
    checks.names(p["methods"], "pose.methods", METHODS)
    checks.names(p["baselines"], "pose.baselines", BASELINES)
    every = p["holdout_every"]
    if checks.integer(every, "pose.holdout_every", 0) == 1:
        raise ParameterError("pose.holdout_every: expected 0 (no hold-out) or an int >= 2, "
                             "got 1")
    checks.integer(p["augment"], "pose.augment", 0, 1000)
    conf = pose_config(cfg)
    checks.device_name(conf.device, "pose.overrides.device")


def pose_config(cfg: Mapping[str, Any], device: str | None = None) -> PoseTrainConfig:
    """The :class:`~ganloc.training.posenet.PoseTrainConfig` of the pose stage.

    Raises:
        ParameterError: An unknown preset or field, or a bad value, naming ``pose.overrides``.
    """
    from ganloc.pipeline.components import build
    from ganloc.training.posenet import PoseTrainConfig

    p = cfg["pose"]
    # pretrained weights fix the architecture (full GoogLeNet, batch norm) unless the
    # overrides say otherwise (then PoseTrainConfig names the conflict)
    arch = {"width": 1.0, "norm": "batch", "pretrained": p["pretrained"]} if p["pretrained"] \
        else {}
    fields = {"seed": cfg["seed"], "device": device, **arch, **p["overrides"]}
    return build(PoseTrainConfig.from_preset, "pose.overrides", p["preset"], fields)  # type: ignore[no-any-return]


def condition_uses(cfg: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """The conditions the ``[pose]`` table names (when pose regression is enabled)."""
    p = cfg["pose"]
    if not p["enabled"]:
        return []
    return [("pose.train_conditions / test_conditions / ours_conditions",
             [*p["train_conditions"], *p["test_conditions"], *p["ours_conditions"]])]


def _localizer_used(cfg: Mapping[str, Any]) -> bool:
    return any(b in LOCALIZER_BASELINES for b in cfg["pose"]["baselines"])


def key(ctx: Context) -> dict[str, Any]:
    """Pose settings, seed, read-out, raw size, route, weights' content.

    (The tokens of the generator and the selected layer: REQUIRES.) ``pose.pretrained``
    enters by content: a changed weights file retrains, a moved one does not.
    """
    pose = dict(ctx.cfg["pose"])
    if pose.get("pretrained"):
        pose["pretrained"] = _file_sha256(Path(pose["pretrained"]))
    return {"pose": pose, "seed": ctx.cfg["seed"],
            "features": select_layer.readout_settings(ctx.cfg),
            "raw_size": ctx.cfg["experiment"]["raw_size"], "data": ctx.data_key("full"),
            **({"localize": ctx.cfg["localize"]} if _localizer_used(ctx.cfg) else {})}


def _file_sha256(path: Path) -> str:
    try:
        return file_sha256(path)
    except OSError as e:
        raise ParameterError(f"pose.pretrained: cannot read {path}: {e}") from None


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Train and evaluate every method; Table 3, trajectories (Fig. 8) and network sizes."""
    from ganloc.evaluation.pose import plot_trajectories, pose_table
    from ganloc.training.posenet.compare import compare_on_route
    from ganloc.utils import ddp

    p = ctx.cfg["pose"]
    conf = pose_config(ctx.cfg, ctx.device)
    full = ctx.full
    cmp = compare_on_route(full, p["train_conditions"], p["test_conditions"],
                           features=ctx.features, feature_groups=ctx.feature_groups,
                           config=conf,
                           methods=p["methods"], baselines=p["baselines"],
                           ours_conditions=p["ours_conditions"] or None,
                           image_size=p["image_size"],
                           raw_size=tuple(ctx.cfg["experiment"]["raw_size"]),
                           holdout_every=p["holdout_every"], augment=p["augment"],
                           localizer=(MapLocalizer(ctx.fused_features, ctx.cfg["localize"])
                                      if _localizer_used(ctx.cfg) else None),
                           run_dir=stage, resume=resume)
    figs = {}
    for i, t in enumerate(cmp.gt):
        if not ddp.is_main():  # the other ranks' results are dropped for rank 0's
            continue
        fig = plot_trajectories(cmp.gt[t], cmp.predictions[t], stage / f"trajectories_{i}.png",
                                title=f"{full.name}: test on {t}")
        figs[t] = ctx.runner.rel(fig)
    return {"table": pose_table(cmp.errors),
            "table_median": pose_table(cmp.errors, stat="median"), "figures": figs,
            "localizer_methods": cmp.localizer_methods,
            "errors": {t: {m: er.summary() for m, er in per.items()}
                       for t, per in cmp.errors.items()},
            "train_conditions": cmp.train_conditions,
            "augment": p["augment"],
            "init": (f"torchvision GoogLeNet weights ({Path(p['pretrained']).name})"
                     if p["pretrained"] else "Gaussian (no pretrained weights)"),
            "iterations_per_second": cmp.iterations_per_second,
            "networks": {m: {"parameters": cmp.parameters[m], "preset": p["preset"],
                             "input": " x ".join(map(str, cmp.input_shape[m])),
                             "iterations": conf.iterations} for m in cmp.parameters}}


class MapLocalizer:
    """ganloc's localizer on a map of database frames (the localizer baselines).

    A :class:`~ganloc.training.posenet.compare.RouteLocalizer`: the map is built on the
    first call and shared by both baselines (every call of one comparison names the same
    database frames).

    Args:
        features: The generator and read-out (:class:`ganloc.localization.FusedFeatures`).
        settings: The ``[localize]`` table (every key).
    """

    def __init__(self, features: FusedFeatures, settings: Mapping[str, Any]) -> None:
        self.features = features
        self.settings = dict(settings)
        self._map: Optional[Map] = None

    def __call__(self, route: Route, database: str, db_indices: np.ndarray, condition: str,
                 indices: np.ndarray, *, verify: bool) -> list[Any]:
        """Localize images ``indices`` of ``condition`` against the map of the database."""
        from ganloc.localization import LocalFeatures, Localizer
        from ganloc.localization import Map as _Map

        s = self.settings
        if self._map is None:
            self._map = _Map.build(route, database, self.features, indices=db_indices,
                                   local_features=LocalFeatures.from_settings(s),
                                   progress=False)
        # the interpolation baseline is retrieval alone: no verification, no refinement
        loc = Localizer.from_settings(self._map, self.features, s, verify=verify,
                                      refine=bool(s["refine"]) and verify)
        return loc.localize(route.load_images(condition, indices))
