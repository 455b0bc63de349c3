"""Every named preset of every component, in one place.

A preset is a complete set of field values on top of a component's defaults:

========== ============================================================ ==================
component  what a preset configures                                     loader
========== ============================================================ ==================
pipeline   a whole run (``ganloc experiment --preset NAME``): one table  ``load_config``
           per stage, naming the component presets below
cyclegan   :class:`ganloc.training.CycleGANConfig` fields               ``from_preset``
posenet    :class:`ganloc.training.PoseTrainConfig` fields              ``from_preset``
netvlad    :class:`ganloc.training.netvlad.NetVLADTrainConfig` fields   ``from_preset``
seqslam    :class:`ganloc.evaluation.seqslam.SeqSLAMParams` fields      ``seqslam(..., preset)``
========== ============================================================ ==================

The rule that keeps presets honest (see :mod:`ganloc.pipeline.config`): a pipeline preset
states each component by its preset name, and the component preset alone carries that
component's hyperparameters. Sizes never hide in a pipeline table's ``overrides``, so a
``"paper"`` run trains exactly the ``"paper"`` CycleGAN.

This module is a leaf: plain data, importable without torch.
"""

from __future__ import annotations

import copy
from typing import Any, Mapping

from ganloc.exceptions import ParameterError

__all__ = ["COMPONENTS", "CYCLEGAN", "NETVLAD", "PIPELINE", "POSENET", "SEQSLAM", "get",
           "names"]

#: CycleGAN presets: field values on top of the CycleGANConfig defaults (the paper's).
CYCLEGAN: dict[str, dict[str, Any]] = {
    # Section IV-B: omega 20, no identity loss, Adam(0.9, 0.999, 1e-10), fixed lr 2e-4,
    # batch 1, 256 x 256 crops, ~45k iterations, 9 residual blocks, ngf = ndf = 64. The
    # paper writes Eq. 2 as a log loss but, like CycleGAN (whose paper does the same), the
    # default here is least squares; gan_mode="vanilla" is Eq. 2 literally.
    "paper": {},
    # pytorch-CycleGAN-and-pix2pix defaults: lambda 10, identity 0.5 * 10, Adam(0.5, 0.999),
    # eps 1e-8, lr constant then linear decay (its 100 + 100 epochs, here in iterations).
    "cyclegan": {
        "lambda_cycle": 10.0,
        "lambda_identity": 5.0,
        "beta1": 0.5,
        "eps": 1e-8,
        "lr_policy": "linear",
        "n_iters": 100_000,
        "n_iters_decay": 100_000,
    },
    # The CPU demo's network: ngf 16, 4 blocks, 128 x 128 crops, 1,500 iterations, plus the
    # place-contrastive term (beyond the paper, issue 12): 8 places of the route per
    # iteration at 64 x 64 (a third of its cost at the 128 x 128 feature input; measured in
    # benches/README.md, "Synthetic-route study"). It needs place-aligned training images,
    # which the pipeline takes from the route; lambda_place = 0 is the paper's CycleGAN.
    "cpu-demo": {
        "image_size": 128,
        "load_size": 140,
        "ngf": 16,
        "ndf": 16,
        "n_blocks": 4,
        "n_iters": 1500,
        "lambda_place": 1.0,
        "place_batch": 8,
        "place_size": [64, 64],
        "checkpoint_every": 100,
        "sample_every": 0,
        "plot_every": 0,
    },
    # A small network for CPU training in minutes (64 x 64 crops).
    "cpu": {
        "image_size": 64,
        "load_size": 72,
        "ngf": 16,
        "ndf": 16,
        "n_blocks": 3,
        "n_iters": 2000,
        "checkpoint_every": 500,
        "sample_every": 500,
        "plot_every": 250,
    },
    # Unit tests: a few iterations of a 4-filter network on 32 x 32 crops.
    "tiny": {
        "image_size": 32,
        "load_size": 36,
        "ngf": 4,
        "ndf": 4,
        "n_blocks": 1,
        "n_layers_D": 2,
        "pool_size": 4,
        "n_iters": 4,
        "checkpoint_every": 2,
        "sample_every": 0,
        "plot_every": 0,
        "n_samples": 2,
        "device": "cpu",
    },
}

#: PoseNet training presets: field values on top of the PoseTrainConfig defaults (the paper's).
POSENET: dict[str, dict[str, Any]] = {
    # Section IV-A: GoogLeNet, 256x256 inputs, Adam lr 1e-4 fixed, batch 75, <= 15,000
    # iterations, Gaussian init. (beta is not given in the paper; 500 is PoseNet's
    # outdoor value.)
    "paper": {},
    # A tiny network for CPU demos and the synthetic-route benchmark: width 1/8, 64x64
    # inputs, no aux heads, lr 1e-3 (10x the paper's, to converge within the short
    # budget). (Batch norm trained markedly slower than LRN at this size.)
    "cpu-demo": {"iterations": 400, "batch_size": 32, "lr": 1e-3, "width": 0.125,
                 "aux_heads": False, "norm": "lrn", "input_size": 64,
                 "checkpoint_every": 100, "log_every": 10, "val_every": 100},
    # Unit tests: the cpu-demo network for four steps of four images.
    "tiny": {"iterations": 4, "batch_size": 4, "lr": 1e-3, "width": 0.125,
             "aux_heads": False, "norm": "lrn", "input_size": 64,
             "checkpoint_every": 100, "log_every": 10, "val_every": 100},
}

#: Route-trained NetVLAD presets: NetVLADTrainConfig field values on top of its defaults.
NETVLAD: dict[str, dict[str, Any]] = {
    # The CPU demo's baseline: small backbone at width 0.5 (D = 64), K = 16 (1,024-D
    # descriptors), 64 x 64 inputs, 200 steps of 8 triplets with 4 hard negatives.
    "cpu-demo": {},
    # Unit tests: a few steps of a tiny network.
    "tiny": {"width": 0.25, "clusters": 4, "image_size": [32, 32], "iterations": 4,
             "batch_size": 4, "n_negatives": 2, "negative_pool": 8, "refresh_every": 2,
             "kmeans_images": 8, "kmeans_iters": 3, "checkpoint_every": 2, "log_every": 1,
             "device": "cpu"},
}

#: SeqSLAM presets: SeqSLAMParams field values on top of its defaults (OpenSeqSLAM's).
SEQSLAM: dict[str, dict[str, Any]] = {
    "openseqslam": {},
    "openseqslam2": {"normalization": "lcn", "ds": 15, "v_step": 0.1},
}

#: Pipeline presets: differences from :data:`ganloc.pipeline.config.DEFAULTS` (which is the
#: ``"cpu-demo"`` run). Each names its component presets; none carries sizes in overrides.
PIPELINE: dict[str, dict[str, Any]] = {
    "cpu-demo": {},
    "paper": {
        "synth": {"n_frames": 400, "size": 256},
        "gan": {"preset": "paper"},
        "features": {"image_size": 256, "out_size": 64, "fusion": "sum", "combine": 1},
        "pose": {"preset": "paper", "image_size": 256},
    },
    "tiny": {  # for tests: seconds, not minutes
        "synth": {"n_frames": 24, "size": 64, "conditions": ["summer", "fall", "winter",
                                                              "spring", "rain"]},
        "gan": {"preset": "tiny"},
        "features": {"image_size": 32, "out_size": 16},
        "experiment": {"queries": ["rain"], "raw_size": [16, 32]},
        "netvlad": {"preset": "tiny"},
        "pose": {"preset": "tiny", "image_size": 32, "test_conditions": ["rain"]},
    },
}

#: Component name -> its presets.
COMPONENTS: dict[str, Mapping[str, Mapping[str, Any]]] = {
    "pipeline": PIPELINE,
    "cyclegan": CYCLEGAN,
    "posenet": POSENET,
    "seqslam": SEQSLAM,
    "netvlad": NETVLAD,
}


def names(component: str) -> list[str]:
    """The preset names of ``component`` (``"pipeline"``, ``"cyclegan"``, ...), in order."""
    if component not in COMPONENTS:
        raise ParameterError(f"component: unknown {component!r}; choose from {list(COMPONENTS)}")
    return list(COMPONENTS[component])


def get(component: str, name: str) -> dict[str, Any]:
    """A copy of preset ``name`` of ``component``.

    Raises:
        ParameterError: Unknown component or preset (the message lists the choices).
    """
    table = COMPONENTS.get(component)
    if table is None:
        raise ParameterError(f"component: unknown {component!r}; choose from {list(COMPONENTS)}")
    if not isinstance(name, str) or name not in table:
        raise ParameterError(f"preset: unknown {component} preset {name!r}; choose from "
                             f"{list(table)}")
    return copy.deepcopy(dict(table[name]))
