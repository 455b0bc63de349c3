"""Stage ``netvlad``: NetVLAD descriptors of every evaluation condition (the Table 2 baseline).

Runs when ``experiment.methods`` holds ``"netvlad"``. With ``[netvlad] weights = PATH`` the
network is loaded from the user's file (:func:`ganloc.models.netvlad_weights.load_netvlad`:
MATLAB ``*_struct.mat``, pytorch-NetVlad ``.pth[.tar]`` or a ganloc ``model.pt``; report
label ``"NetVLAD (<name> weights)"``); without, it is trained on the training part of the
route (:func:`ganloc.training.netvlad.train_netvlad`, resumable in ``netvlad/train/``;
label ``"NetVLAD (trained on route)"``). The descriptors, one ``<condition>.npy`` of
(N, dim) float32 per evaluation condition, feed the match stage's cosine score matrices.
"""

from __future__ import annotations

import functools
import time
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping, Optional

import numpy as np

from ganloc._logging import logger
from ganloc.exceptions import ParameterError
from ganloc.pipeline import dataset
from ganloc.pipeline.components import build
from ganloc.utils.files import atomic_file, file_sha256

if TYPE_CHECKING:
    from ganloc.models.netvlad import NetVLADModel
    from ganloc.pipeline.stages import Context
    from ganloc.training.netvlad import NetVLADTrainConfig

NAME = "netvlad"
SUMMARY = "netvlad"
#: Reads the images only (its network is loaded or trained here).
REQUIRES: tuple[ModuleType, ...] = ()
#: Its token enters the keys of the stages that read the descriptors as ``"netvlad"``.
TOKEN_KEY = "netvlad"
#: Other stages' tables this one reads: the methods (``experiment.methods``: whether it
#: runs) and pairs, the CycleGAN's domains (the default training conditions), the tolerance.
READS: tuple[str, ...] = ("experiment", "gan", "data")
#: The place-recognition method this stage computes (``experiment.methods``).
METHOD = "netvlad"

#: The ``[netvlad]`` table: the NetVLAD baseline of the ``"netvlad"`` method.
DEFAULTS: dict[str, dict[str, Any]] = {
    "netvlad": {
        # NetVLAD weights: a MATLAB *_struct.mat, a pytorch-NetVlad .pth(.tar) or a ganloc
        # model.pt; "" = train NetVLAD on data.train_range (the preset below)
        "weights": "",
        "format": "auto",         # auto | matlab | pytorch | ganloc
        "name": "",               # label "NetVLAD (<name> weights)"; "" = the file name
        "whiten": True,           # use the file's PCA whitening layer when it has one
        "image_size": 0,          # weights only: network input, int or [h, w] (0 = as loaded)
        "batch_size": 32,         # images per forward pass when describing
        "amp": "none",            # "bf16": bfloat16 autocast of the backbone
        "preset": "cpu-demo",     # ganloc.presets.NETVLAD (route-trained variant)
        "train_conditions": [],   # [] = gan.domain_a + gan.domain_b
        "overrides": {},          # NetVLADTrainConfig fields on top of the preset
    },
}
#: Settings that take an int (square) or [height, width].
SIZE_KEYS = ("netvlad.image_size",)

TRAINED_LABEL = "NetVLAD (trained on route)"


def used(cfg: Mapping[str, Any]) -> bool:
    """Whether ``experiment.methods`` includes :data:`METHOD`."""
    return METHOD in cfg["experiment"]["methods"]


def applies(ctx: Context) -> bool:
    """When ``experiment.methods`` includes ``"netvlad"``."""
    return used(ctx.cfg)


def _weights_path(cfg: Mapping[str, Any]) -> Optional[Path]:
    w = cfg["netvlad"]["weights"]
    return Path(w).expanduser().resolve() if w else None


def train_config(cfg: Mapping[str, Any], device: Optional[str] = None) -> NetVLADTrainConfig:
    """The :class:`~ganloc.training.netvlad.NetVLADTrainConfig` of the route-trained variant.

    ``NetVLADTrainConfig.from_preset(netvlad.preset, seed=seed, device=device,
    **netvlad.overrides)``.

    Raises:
        ParameterError: An unknown preset or field, or a bad value, naming the table.
    """
    from ganloc.training.netvlad import NetVLADTrainConfig

    n = cfg["netvlad"]
    fields = {"seed": cfg["seed"], "device": device, **n["overrides"]}
    return build(NetVLADTrainConfig.from_preset, "netvlad.overrides", n["preset"], fields)  # type: ignore[no-any-return]


def train_conditions(cfg: Mapping[str, Any]) -> list[str]:
    """The conditions the route-trained variant learns from (default: the CycleGAN's)."""
    n, g = cfg["netvlad"], cfg["gan"]
    conds = list(n["train_conditions"]) or [*g["domain_a"], g["domain_b"]]
    return list(dict.fromkeys(conds))


def _image_size(cfg: Mapping[str, Any]) -> Optional[tuple[int, int]]:
    s = cfg["netvlad"]["image_size"]
    if isinstance(s, list):
        return (int(s[0]), int(s[1]))
    return None if s == 0 else (int(s), int(s))


@functools.lru_cache(maxsize=1)
def _load(path: str, fmt: str, whiten: bool, size: int, mtime_ns: int) -> NetVLADModel:
    from ganloc.models.netvlad_weights import load_netvlad

    return load_netvlad(path, fmt, whiten=whiten)


def load_weights(cfg: Mapping[str, Any]) -> NetVLADModel:
    """The network of ``[netvlad] weights`` (loaded once per process and file version).

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: Not loadable NetVLAD weights (see :func:`load_netvlad`).
    """
    p = _weights_path(cfg)
    if p is None:
        raise ParameterError("netvlad.weights: no weights file configured")
    if not p.is_file():
        raise FileNotFoundError(f"netvlad.weights: file not found: {p}")
    st = p.stat()
    n = cfg["netvlad"]
    return _load(str(p), n["format"], bool(n["whiten"]), st.st_size, st.st_mtime_ns)


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[netvlad]`` table (values only; :func:`check_inputs` reads the weights).

    Without weights, the training configuration is built and its conditions need at least
    two names (when ``experiment.methods`` uses NetVLAD).

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    from ganloc.models.netvlad_weights import FORMATS
    from ganloc.pipeline import checks

    n = cfg["netvlad"]
    checks.choice(n["format"], "netvlad.format", FORMATS)
    checks.integer(n["batch_size"], "netvlad.batch_size", 1, 65_536)
    checks.size(n["image_size"], "netvlad.image_size", zero=True)
    checks.choice(n["amp"], "netvlad.amp", ("none", "bf16"))
    checks.names(n["train_conditions"], "netvlad.train_conditions")
    if not used(cfg) or n["weights"]:
        return
    conf = train_config(cfg)
    checks.device_name(conf.device, "netvlad.overrides.device")
    if len(train_conditions(cfg)) < 2:
        raise ParameterError(f"netvlad.train_conditions: need at least 2 conditions (positives "
                             f"come from another condition), got {train_conditions(cfg)}")


def check_inputs(cfg: Mapping[str, Any]) -> None:
    """Load ``netvlad.weights`` (strictly; nothing is written) when NetVLAD is used.

    ``netvlad.image_size`` must be at least the loaded network's stride.

    Raises:
        FileNotFoundError, CheckpointError: The weights file.
        ParameterError: An image size the network cannot describe.
    """
    if not used(cfg) or not cfg["netvlad"]["weights"]:
        return
    model = load_weights(cfg)
    size = _image_size(cfg)
    stride = model.spec.stride
    if size is not None and min(size) < stride:
        raise ParameterError(f"netvlad.image_size: {list(size)} is smaller than the stride "
                             f"({stride} pixels) of the network in {_weights_path(cfg)}")


def label(cfg: Mapping[str, Any]) -> str:
    """The report label: ``"NetVLAD (<name> weights)"`` or ``"NetVLAD (trained on route)"``."""
    from ganloc.models.netvlad_weights import weights_name

    n = cfg["netvlad"]
    if not n["weights"]:
        return TRAINED_LABEL
    return f"NetVLAD ({n['name'] or weights_name(n['weights'])} weights)"


def key(ctx: Context) -> dict[str, Any]:
    """The table, the weights file's content or the training data, the evaluation images.

    ``netvlad.weights`` enters by content (SHA-256), as ``pose.pretrained`` does: a changed
    file recomputes the descriptors, a moved, copied or touched one does not.

    Raises:
        ParameterError: The weights file cannot be read.
    """
    cfg = ctx.cfg
    n = dict(cfg["netvlad"])
    k: dict[str, Any] = {"eval": ctx.data_key("eval"),
                         "conditions": dataset.needed_conditions(cfg)}
    p = _weights_path(cfg)
    if p is not None:
        try:
            digest = file_sha256(p)
        except OSError as e:
            raise ParameterError(f"netvlad.weights: cannot read {p}: {e}") from None
        k["weights"] = {"sha256": digest, "format": n["format"], "whiten": n["whiten"],
                        "image_size": n["image_size"], "name": n["name"]}
    else:
        k["train"] = {"config": train_config(cfg).to_dict(), "data": ctx.data_key("train"),
                      "conditions": train_conditions(cfg),
                      "tolerance": cfg["data"]["tolerance"]}
        k["train"]["config"].pop("progress", None)
        k["train"]["config"].pop("device", None)
    k["batch_size"], k["amp"] = n["batch_size"], n["amp"]
    return k


def _train(ctx: Context, stage: Path, resume: bool) -> tuple[NetVLADModel, dict[str, Any]]:
    from ganloc.models.cyclegan import count_parameters
    from ganloc.training.netvlad import route_triplet_masks, train_netvlad

    cfg = ctx.cfg
    conds = train_conditions(cfg)
    route = ctx.train_route
    dataset.check_conditions(route.conditions, conds, "netvlad.train_conditions")
    tc = train_config(cfg, ctx.device)
    tol = cfg["data"]["tolerance"]
    pos, neg = route_triplet_masks(route, conds, None if tol < 0 else tol, tc.negative_scale)
    images = np.concatenate([route.load_images(c) for c in conds])
    res = train_netvlad(images, pos, neg, tc, run_dir=stage / "train", resume=resume)
    info = {"trained": True, "conditions": conds, "n_train": int(images.shape[0]),
            "iterations": res.iterations, "train_seconds": res.seconds,
            "final_loss": res.log[-1]["loss"] if res.log else None,
            "checkpoint": ctx.runner.rel(stage / "train" / "model.pt"),
            "image_size": list(tc.image_size),  # type: ignore[arg-type]
            "network": {"parameters": count_parameters(res.model), "preset":
                        cfg["netvlad"]["preset"],
                        "input": "{} x {}".format(*tc.image_size),  # type: ignore[misc]
                        "iterations": res.iterations}}
    return res.model, info


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Load or train the network, then one ``<condition>.npy`` (N, dim) float32 each."""
    from ganloc.utils import resolve_device

    cfg = ctx.cfg
    n = cfg["netvlad"]
    if n["weights"]:
        model = load_weights(cfg)
        size = _image_size(cfg)
        info: dict[str, Any] = {"trained": False, "weights": str(_weights_path(cfg)),
                                "image_size": list(size) if size else None}
    else:
        model, info = _train(ctx, stage, resume)
        size = (int(info["image_size"][0]), int(info["image_size"][1]))
    dev = resolve_device(ctx.device)
    amp = n["amp"] == "bf16"
    files: dict[str, str] = {}
    t0 = time.perf_counter()
    for c in dataset.needed_conditions(cfg):
        d = model.describe(ctx.eval_route.load_images(c), image_size=size,
                           batch_size=n["batch_size"], amp=amp, device=str(dev),
                           progress=True)
        path = stage / f"{c}.npy"
        with atomic_file(path) as f:
            np.save(f, d, allow_pickle=False)
        files[c] = ctx.runner.rel(path)
    secs = time.perf_counter() - t0
    logger.info("netvlad: %s descriptors (%d-D) of %d conditions in %.1f s", label(cfg),
                model.spec.output_dim, len(files), secs)
    return {"files": files, "label": label(cfg), "dim": model.spec.output_dim,
            "spec": model.spec.to_dict(), "amp": amp, "describe_seconds": secs, **info}
