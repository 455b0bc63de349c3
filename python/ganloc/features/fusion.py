"""The paper's 15 named layers of G_AB, configurable tap points, and Eq. 4 fusion.

Layer names (paper Fig. 3 / Table 1) map onto the official ``ResnetGenerator.model``
indices (for 9 residual blocks; see :meth:`ganloc.models.ResnetGenerator.layers`)::

    name    conv   norm  relu   size at 256 x 256 input, ngf 64 (C x h x w)
    conv1   1      2     3      64  x 256 x 256
    conv2   4      5     6      128 x 128 x 128
    conv3   7      8     9      256 x 64  x 64
    res1-9  10-18  (block output, see below)   256 x 64 x 64
    uconv1  19     20    21     128 x 128 x 128
    uconv2  22     23    24     64  x 256 x 256
    uconv3  26     -     27     3   x 256 x 256

conv1-conv3 and res1-res9 have Table 1's sizes exactly. For the decoder, Table 1 lists
Uconv1 64x64x256, Uconv2 128x128x128, Uconv3 256x256x3; a stride-2 transposed convolution
of a 64 x 64 input cannot output 64 x 64, so the table is taken to be shifted for the first
two decoder rows, and the three decoder layers here are the two transposed convolutions
and the output convolution (Table 1's Uconv3 size matches the last one).

Tap points (``tap``):

* ``"conv"`` (**default**): the convolution output, before instance norm.
* ``"norm"``: after the affine-free instance norm. Every channel then has zero spatial mean
  and unit variance *per image*, so the Eq. 4 sum has exactly zero spatial mean (the
  "≈ 0" map): each channel is rescaled by its own image-dependent 1/std, channels of
  opposite sign cancel, and the map's overall level carries no information.
* ``"relu"``: after the ReLU, the activated layer output ``relu(IN(conv(x)))``.

Why ``"conv"``: measured, not assumed. ``benches/bench_cyclegan.py layers`` trains a small
CycleGAN (``cpu`` preset) on real Nordland summer -> winter frames and ranks the layers per
tap by the max F1 of SSIM place matching on held-out place pairs; pre-norm and post-norm
were close at every layer (pre-norm ahead at conv3, the paper's layer), while the post-ReLU
sums (non-negative, dominated by whichever channels fire strongly, e.g. bright sky) were
far behind at conv1-conv3. The numbers are in benches/README.md. The pre-norm map keeps
each channel's own gain, which instance norm would equalise, and its sum equals one
convolution (the summed kernel) of the previous layer's non-linear activations, so it is a
learned, smooth structure map; SSIM's per-map min-max normalisation removes the global
brightness/contrast offsets it still carries. Rerun :func:`ganloc.features.select_layer`
with ``tap=...`` to check on your own data.

Beyond the paper, :func:`fuse_weighted` replaces the plain sum by channel weights fitted on
the layer-selection pairs (:mod:`ganloc.features.weights`); benches/README.md
("Invariance study") measures what it changes.

Residual blocks have no norm/ReLU after their sum ``x + conv_block(x)``; for them every tap
is the block output. For ``uconv3`` (the output conv, no norm) ``"conv"`` is the pre-Tanh
response and ``"norm"``/``"relu"`` the Tanh output (the translated image).

Fusion (Eq. 4): ``f_fus = sum_i f_i`` over the channel axis, giving an (N, h, w) map.
"""

from __future__ import annotations

from typing import Literal, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F

from ganloc.exceptions import ParameterError
from ganloc.models.cyclegan import ResnetGenerator

__all__ = [
    "DEFAULT_TAP",
    "PAPER_LAYERS",
    "TAPS",
    "Tap",
    "fuse",
    "fuse_weighted",
    "fused_features",
    "layer_names",
    "output_sizes",
    "tap_index",
]

Tap = Literal["conv", "norm", "relu"]
TAPS: tuple[str, ...] = ("conv", "norm", "relu")
DEFAULT_TAP: Tap = "conv"

#: The paper's 15 layer names for the 9-block generator.
PAPER_LAYERS: tuple[str, ...] = (
    ("conv1", "conv2", "conv3")
    + tuple(f"res{i}" for i in range(1, 10))
    + ("uconv1", "uconv2", "uconv3")
)


def layer_names(generator: ResnetGenerator) -> tuple[str, ...]:
    """All named layers of ``generator``: conv1-3, res1..resB, uconv1-3 (15 for B = 9)."""
    return tuple(generator.layers())


def _check_tap(tap: str) -> None:
    if tap not in TAPS:
        raise ParameterError(f"tap: must be one of {TAPS}, got {tap!r}")


def tap_index(generator: ResnetGenerator, layer: str, tap: str = DEFAULT_TAP) -> int:
    """Index in ``generator.model`` after which ``layer`` is read at ``tap``.

    Args:
        generator: The generator.
        layer: A name from :func:`layer_names`.
        tap: ``"conv"``, ``"norm"`` or ``"relu"``.

    Returns:
        The module index.

    Raises:
        ParameterError: Unknown layer or tap.
    """
    _check_tap(tap)
    layers = generator.layers()
    if layer not in layers:
        raise ParameterError(f"layers: unknown layer {layer!r}; this generator has {tuple(layers)}")
    info = layers[layer]
    if info.norm is None and info.act is None:  # residual block: its output
        return info.conv
    if tap == "conv":
        return info.conv
    if tap == "norm":
        return info.norm if info.norm is not None else info.last
    return info.last


def fuse(x: torch.Tensor) -> torch.Tensor:
    """Eq. 4: the sum over channels of an (N, C, h, w) tensor -> (N, h, w), in float32."""
    return x.sum(dim=1, dtype=torch.float32)


def fuse_weighted(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Fitted fusion: ``sum_c W[c, k] z_c`` of the per-image standardised channels ``z``.

    Args:
        x: (N, C, h, w) activations.
        weights: (C, K) channel weights (:func:`ganloc.features.fit_fusion_weights`).

    Returns:
        (N, K, h, w) float32 maps (each channel standardised over (h, w) per image first,
        i.e. an affine-free instance norm, so the weights act on shapes, not gains).
    """
    z = F.instance_norm(x.float(), eps=1e-5)
    return torch.einsum("nchw,ck->nkhw", z, weights.to(z.device, torch.float32))


def fused_features(
    generator: ResnetGenerator,
    x: torch.Tensor,
    layers: Sequence[str],
    tap: str = DEFAULT_TAP,
    weights: Optional[Mapping[str, torch.Tensor]] = None,
) -> dict[str, torch.Tensor]:
    """Run ``generator`` up to the deepest requested layer and fuse the tapped outputs.

    Only the modules up to the last needed index run; each tapped activation is reduced to
    its channel sum immediately (so in-place ReLUs cannot alter it and the full C x h x w
    activations are not kept). Gradients flow when enabled by the caller.

    Args:
        generator: The generator (any ngf / n_blocks).
        x: Images, (N, 3, H, W) in [-1, 1], on the generator's device.
        layers: Layer names.
        tap: Tap point, see the module docstring.
        weights: Optional layer -> (C, K) channel weights: those layers are fused by
            :func:`fuse_weighted` (K maps) instead of Eq. 4's plain sum.

    Returns:
        Layer name -> (N, h, w) float32 fused map, or (N, K, h, w) for weighted layers.

    Raises:
        ParameterError: Unknown layer/tap or empty ``layers``.
    """
    if isinstance(layers, str):
        layers = (layers,)
    if len(layers) == 0:
        raise ParameterError("layers: at least one layer is needed")
    wanted: dict[int, list[str]] = {}
    for name in layers:
        wanted.setdefault(tap_index(generator, name, tap), []).append(name)
    last = max(wanted)
    out: dict[str, torch.Tensor] = {}
    h = x
    weights = weights or {}
    for i, module in enumerate(generator.model):
        h = module(h)
        if i in wanted:
            f = fuse(h)
            for name in wanted[i]:
                out[name] = fuse_weighted(h, weights[name]) if name in weights else f
        if i == last:
            break
    return {name: out[name] for name in layers}


def output_sizes(
    generator: ResnetGenerator, image_hw: tuple[int, int]
) -> Mapping[str, tuple[int, int, int]]:
    """(C, h, w) of every named layer for an input of ``image_hw`` = (H, W) (multiples of 4)."""
    hgt, wid = image_hw
    res: dict[str, tuple[int, int, int]] = {}
    for name, info in generator.layers().items():
        s = info.stride
        res[name] = (info.channels, int(hgt / s), int(wid / s))
    return res
