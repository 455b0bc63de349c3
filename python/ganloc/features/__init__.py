"""Fused feature maps (paper Eq. 4) from the 15 named layers of the CycleGAN generator.

Main entry point: :class:`FeatureExtractor`, e.g. the paper's conv3 maps at 64 x 64::

    fx = FeatureExtractor(generator, layers=("conv3",))      # tap="conv" (pre-norm), out_size=64
    maps = fx.extract(images_uint8)["conv3"]                  # (N, 64, 64) float32

:func:`select_layer` (in :mod:`ganloc.features.layer_selection`) ranks the layers by the
max F1 of their SSIM score matrices on paired images (Fig. 5).
"""

from ganloc.features.extractor import FeatureExtractor
from ganloc.features.fusion import (
    DEFAULT_TAP,
    PAPER_LAYERS,
    TAPS,
    fuse,
    fused_features,
    layer_names,
    output_sizes,
    tap_index,
)
from ganloc.features.layer_selection import LayerSelection, select_layer
from ganloc.features.weights import fit_fusion_weights, fused_score_matrix

__all__ = [
    "DEFAULT_TAP",
    "PAPER_LAYERS",
    "TAPS",
    "FeatureExtractor",
    "LayerSelection",
    "fit_fusion_weights",
    "fuse",
    "fused_features",
    "fused_score_matrix",
    "layer_names",
    "output_sizes",
    "select_layer",
    "tap_index",
]
