"""CycleGAN networks with the module layout of the official PyTorch implementation.

:class:`ResnetGenerator` and :class:`NLayerDiscriminator` keep every layer in one
``nn.Sequential`` attribute ``model`` with exactly the indices of junyanz/
pytorch-CycleGAN-and-pix2pix (``--netG resnet_9blocks --norm instance --no_dropout`` and
``--netD basic``), so the state_dict keys are identical (``model.1.weight``,
``model.10.conv_block.5.bias``, ...) and a user's ``latest_net_G_A.pth`` loads with
``strict=True`` (see :func:`load_generator`). The width (``ngf``/``ndf``) and the number of
residual blocks / discriminator layers are configurable for small CPU runs.

Generator layout for ``n_blocks = B`` (``B = 9``: 28 modules, indices 0-27)::

    0 ReflectionPad2d(3)  1 Conv2d(3, ngf, 7)            2 IN  3 ReLU     conv1
    4 Conv2d(ngf, 2ngf, 3, s2, p1)                       5 IN  6 ReLU     conv2
    7 Conv2d(2ngf, 4ngf, 3, s2, p1)                      8 IN  9 ReLU     conv3
    10 .. 9+B  ResnetBlock(4ngf)                                          res1 .. resB
    10+B ConvTranspose2d(4ngf, 2ngf, 3, s2, p1, op1)  11+B IN 12+B ReLU    uconv1
    13+B ConvTranspose2d(2ngf, ngf, 3, s2, p1, op1)   14+B IN 15+B ReLU    uconv2
    16+B ReflectionPad2d(3)  17+B Conv2d(ngf, 3, 7)   18+B Tanh            uconv3

The layer names on the right are the paper's 15 layers (Fig. 3, Table 1); the taps over
them live in :mod:`ganloc.features`.
"""

from __future__ import annotations

import os
import re
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Optional, Union

import torch
from torch import nn

from ganloc.exceptions import check_int
from ganloc.utils.checkpoint import (
    CheckpointError,
    check_finite_tensors,
    check_tensor_storage,
    load_checkpoint,
    verify_digest,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "GeneratorLayer",
    "MAX_BLOCKS",
    "MAX_IMAGE_CHANNELS",
    "MAX_NGF",
    "NLayerDiscriminator",
    "ResnetBlock",
    "ResnetGenerator",
    "count_parameters",
    "define_D",
    "define_G",
    "init_weights",
    "load_generator",
]

PathLike = Union[str, "os.PathLike[str]"]


#: ``format`` of the training checkpoints :class:`ganloc.training.CycleGANTrainer` writes
#: (:func:`load_generator` requires their digest).
CHECKPOINT_FORMAT = "ganloc.cyclegan"
#: Their newest ``version``.
CHECKPOINT_VERSION = 1

# The largest generator a weights file may declare (:func:`load_generator`).
#: ``ngf``, the filters of the first convolution: 16 times CycleGAN's 64 (4 ngf = 4096
#: channels in the residual blocks, 151 million parameters each).
MAX_NGF = 1024
#: Residual blocks: 7 times CycleGAN's 9.
MAX_BLOCKS = 64
#: Input / output image channels (3 for RGB).
MAX_IMAGE_CHANNELS = 16


class ResnetBlock(nn.Module):
    """Residual block ``x + conv_block(x)`` with reflection padding and instance norm.

    ``conv_block`` indices: 0 ReflectionPad2d(1), 1 Conv2d(dim, dim, 3), 2 IN, 3 ReLU,
    [Dropout(0.5) when ``use_dropout``], ReflectionPad2d(1), Conv2d, IN. Without dropout (the
    CycleGAN setting) the second conv is ``conv_block.5``; with it, ``conv_block.6``.

    Args:
        dim: Number of channels (input = output).
        use_dropout: Insert Dropout(0.5) after the first ReLU (never used by CycleGAN).

    Shape:
        (N, dim, H, W) -> (N, dim, H, W).
    """

    def __init__(self, dim: int, use_dropout: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = [
            nn.ReflectionPad2d(1),
            nn.Conv2d(dim, dim, kernel_size=3, padding=0, bias=True),
            nn.InstanceNorm2d(dim),
            nn.ReLU(True),
        ]
        if use_dropout:
            layers.append(nn.Dropout(0.5))
        layers += [
            nn.ReflectionPad2d(1),
            nn.Conv2d(dim, dim, kernel_size=3, padding=0, bias=True),
            nn.InstanceNorm2d(dim),
        ]
        self.conv_block = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block."""
        out: torch.Tensor = x + self.conv_block(x)
        return out


@dataclass(frozen=True)
class GeneratorLayer:
    """Module indices in ``ResnetGenerator.model`` of one of the paper's named layers.

    Attributes:
        name: ``"conv1"`` ... ``"uconv3"``.
        conv: Index of the convolution (for a residual block: the block itself).
        norm: Index of the instance norm after it (``None`` for res blocks and uconv3).
        act: Index of the activation after it (ReLU; Tanh for uconv3; ``None`` for res
            blocks).
        channels: Output channels of the layer.
        stride: Spatial down-sampling factor of the layer's output w.r.t. the input image
            (``1/2`` for ``uconv1`` is written as 0.5).
    """

    name: str
    conv: int
    norm: Optional[int]
    act: Optional[int]
    channels: int
    stride: float

    @property
    def last(self) -> int:
        """The last module index belonging to this layer."""
        return self.act if self.act is not None else self.conv


class ResnetGenerator(nn.Module):
    """The CycleGAN ResNet generator (``resnet_9blocks`` for ``n_blocks=9``).

    Instance norm without affine parameters (so every conv has a bias), reflection padding,
    no dropout, two stride-2 down-samplings and two stride-2 transposed convolutions.

    Args:
        input_nc: Input channels.
        output_nc: Output channels.
        ngf: Filters of the first conv (64 in CycleGAN); later layers use 2 ngf and 4 ngf.
        n_blocks: Number of residual blocks (9 in CycleGAN and the paper).
        use_dropout: Dropout in the residual blocks (off in CycleGAN; shifts key indices).

    Shape:
        (N, input_nc, H, W) in [-1, 1] -> (N, output_nc, H, W) in [-1, 1]; H and W must be
        multiples of 4 for the output to have the input's size.
    """

    def __init__(
        self,
        input_nc: int = 3,
        output_nc: int = 3,
        ngf: int = 64,
        n_blocks: int = 9,
        use_dropout: bool = False,
    ) -> None:
        super().__init__()
        check_int(input_nc, "input_nc", 1)
        check_int(output_nc, "output_nc", 1)
        check_int(ngf, "ngf", 1)
        check_int(n_blocks, "n_blocks", 0)
        self.input_nc, self.output_nc, self.ngf, self.n_blocks = input_nc, output_nc, ngf, n_blocks
        self.use_dropout = bool(use_dropout)
        layers: list[nn.Module] = [
            nn.ReflectionPad2d(3),
            nn.Conv2d(input_nc, ngf, kernel_size=7, padding=0, bias=True),
            nn.InstanceNorm2d(ngf),
            nn.ReLU(True),
        ]
        for i in range(2):  # down-sampling
            mult = 2**i
            layers += [
                nn.Conv2d(
                    ngf * mult, ngf * mult * 2, kernel_size=3, stride=2, padding=1, bias=True
                ),
                nn.InstanceNorm2d(ngf * mult * 2),
                nn.ReLU(True),
            ]
        for _ in range(n_blocks):
            layers.append(ResnetBlock(ngf * 4, use_dropout=use_dropout))
        for i in range(2):  # up-sampling
            mult = 2 ** (2 - i)
            layers += [
                nn.ConvTranspose2d(
                    ngf * mult,
                    ngf * mult // 2,
                    kernel_size=3,
                    stride=2,
                    padding=1,
                    output_padding=1,
                    bias=True,
                ),
                nn.InstanceNorm2d(ngf * mult // 2),
                nn.ReLU(True),
            ]
        layers += [
            nn.ReflectionPad2d(3),
            nn.Conv2d(ngf, output_nc, kernel_size=7, padding=0),
            nn.Tanh(),
        ]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Translate a batch of images in [-1, 1]."""
        out: torch.Tensor = self.model(x)
        return out

    def layers(self) -> OrderedDict[str, GeneratorLayer]:
        """The paper's named layers (conv1-3, res1..resB, uconv1-3) and their module indices.

        Returns:
            Name -> :class:`GeneratorLayer`, in network order (3 + n_blocks + 3 entries).
        """
        ngf, b = self.ngf, self.n_blocks
        out: OrderedDict[str, GeneratorLayer] = OrderedDict()
        out["conv1"] = GeneratorLayer("conv1", 1, 2, 3, ngf, 1)
        out["conv2"] = GeneratorLayer("conv2", 4, 5, 6, 2 * ngf, 2)
        out["conv3"] = GeneratorLayer("conv3", 7, 8, 9, 4 * ngf, 4)
        for k in range(b):
            out[f"res{k + 1}"] = GeneratorLayer(f"res{k + 1}", 10 + k, None, None, 4 * ngf, 4)
        out["uconv1"] = GeneratorLayer("uconv1", 10 + b, 11 + b, 12 + b, 2 * ngf, 2)
        out["uconv2"] = GeneratorLayer("uconv2", 13 + b, 14 + b, 15 + b, ngf, 1)
        out["uconv3"] = GeneratorLayer("uconv3", 17 + b, None, 18 + b, self.output_nc, 1)
        return out


class NLayerDiscriminator(nn.Module):
    """The PatchGAN discriminator (``--netD basic`` = 70x70 PatchGAN for ``n_layers=3``).

    Args:
        input_nc: Input channels.
        ndf: Filters of the first conv (64 in CycleGAN).
        n_layers: Number of stride-2 conv layers after the first (3 in CycleGAN).

    Shape:
        (N, input_nc, H, W) -> (N, 1, H', W') patch logits (30 x 30 for 256 x 256 input and
        ``n_layers=3``); no sigmoid.
    """

    def __init__(self, input_nc: int = 3, ndf: int = 64, n_layers: int = 3) -> None:
        super().__init__()
        check_int(input_nc, "input_nc", 1)
        check_int(ndf, "ndf", 1)
        check_int(n_layers, "n_layers", 1)
        self.input_nc, self.ndf, self.n_layers = input_nc, ndf, n_layers
        kw, padw = 4, 1

        def block(n_in: int, n_out: int, stride: int) -> list[nn.Module]:
            """4x4 conv, instance norm, LeakyReLU(0.2): upstream's ``C{n_out}`` block."""
            return [nn.Conv2d(n_in, n_out, kernel_size=kw, stride=stride, padding=padw, bias=True),
                    nn.InstanceNorm2d(n_out), nn.LeakyReLU(0.2, True)]

        seq: list[nn.Module] = [
            nn.Conv2d(input_nc, ndf, kernel_size=kw, stride=2, padding=padw),
            nn.LeakyReLU(0.2, True),
        ]
        nf_mult = 1
        for n in range(1, n_layers):
            nf_prev, nf_mult = nf_mult, min(2**n, 8)
            seq += block(ndf * nf_prev, ndf * nf_mult, 2)
        nf_prev, nf_mult = nf_mult, min(2**n_layers, 8)
        seq += block(ndf * nf_prev, ndf * nf_mult, 1)
        seq.append(nn.Conv2d(ndf * nf_mult, 1, kernel_size=kw, stride=1, padding=padw))
        self.model = nn.Sequential(*seq)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Patch logits of a batch of images."""
        out: torch.Tensor = self.model(x)
        return out


def init_weights(net: nn.Module, gain: float = 0.02) -> nn.Module:
    """CycleGAN's ``normal`` init: conv/linear weights N(0, gain), biases 0.

    BatchNorm weights (not used by these networks) get N(1, gain). Uses the global torch
    RNG, so seed it first for reproducible weights.

    Args:
        net: The network, initialised in place.
        gain: Standard deviation of the weights.

    Returns:
        ``net``.
    """
    for m in net.modules():
        if isinstance(m, (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)):
            nn.init.normal_(m.weight, 0.0, gain)
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.normal_(m.weight, 1.0, gain)
            nn.init.zeros_(m.bias)
    return net


def define_G(
    ngf: int = 64, n_blocks: int = 9, input_nc: int = 3, output_nc: int = 3, init_gain: float = 0.02
) -> ResnetGenerator:
    """A freshly initialised :class:`ResnetGenerator` (N(0, init_gain) weights)."""
    return init_weights(ResnetGenerator(input_nc, output_nc, ngf, n_blocks), init_gain)  # type: ignore[return-value]


def define_D(
    ndf: int = 64, n_layers: int = 3, input_nc: int = 3, init_gain: float = 0.02
) -> NLayerDiscriminator:
    """A freshly initialised :class:`NLayerDiscriminator` (N(0, init_gain) weights)."""
    return init_weights(NLayerDiscriminator(input_nc, ndf, n_layers), init_gain)  # type: ignore[return-value]


def count_parameters(net: nn.Module) -> int:
    """Number of parameters of ``net`` (11,378,179 for the 9-block G at ngf 64)."""
    return sum(p.numel() for p in net.parameters())


_RES_KEY = re.compile(r"^model\.(\d+)\.conv_block\.")


def _clean_state_dict(sd: Mapping[str, Any]) -> OrderedDict[str, torch.Tensor]:
    """Strip a DataParallel ``module.`` prefix and pre-0.4 InstanceNorm running stats."""
    out: OrderedDict[str, torch.Tensor] = OrderedDict()
    for k, v in sd.items():
        if not isinstance(v, torch.Tensor):
            continue
        if k.startswith("module."):
            k = k[len("module.") :]
        if k.endswith(("running_mean", "running_var", "num_batches_tracked")):
            continue  # InstanceNorm(track_running_stats=True) buffers of old checkpoints
        out[k] = v
    return out


def _infer_generator_shape(sd: Mapping[str, torch.Tensor], where: str) -> tuple[int, int, int, int]:
    """(input_nc, output_nc, ngf, n_blocks) of a generator state_dict, within the limits.

    Raises:
        CheckpointError: No first / output convolution, or a size above :data:`MAX_NGF`,
            :data:`MAX_BLOCKS`, :data:`MAX_IMAGE_CHANNELS` (naming the tensor).
    """
    w1 = sd.get("model.1.weight")
    if w1 is None or w1.ndim != 4:
        raise CheckpointError(
            f"{where}: not a ResnetGenerator state_dict (no 4-D 'model.1.weight'; "
            f"keys start {list(sd)[:4]})"
        )
    ngf, input_nc = int(w1.shape[0]), int(w1.shape[1])
    if not 1 <= ngf <= MAX_NGF:
        raise CheckpointError(
            f"{where}: 'model.1.weight' of shape {tuple(w1.shape)}: ngf = {ngf} filters; "
            f"expected 1..={MAX_NGF} (64 in CycleGAN)"
        )
    blocks = {int(m.group(1)) for k in sd if (m := _RES_KEY.match(k))}
    n_blocks = len(blocks)
    if n_blocks > MAX_BLOCKS:
        raise CheckpointError(
            f"{where}: {n_blocks} residual blocks ('model.N.conv_block.*' tensors); expected "
            f"at most {MAX_BLOCKS} (9 in CycleGAN)"
        )
    last = sd.get(f"model.{17 + n_blocks}.weight")
    if last is None or last.ndim != 4:
        raise CheckpointError(
            f"{where}: cannot find the output conv 'model.{17 + n_blocks}.weight' "
            f"for a {n_blocks}-block generator"
        )
    output_nc = int(last.shape[0])
    for name, t, nc in (("model.1.weight", w1, input_nc),
                        (f"model.{17 + n_blocks}.weight", last, output_nc)):
        if not 1 <= nc <= MAX_IMAGE_CHANNELS:
            raise CheckpointError(
                f"{where}: {name!r} of shape {tuple(t.shape)}: {nc} image channels; expected "
                f"1..={MAX_IMAGE_CHANNELS} (3 for RGB)"
            )
    return input_nc, output_nc, ngf, n_blocks


def _check_generator_tensors(sd: Mapping[str, torch.Tensor], where: str, input_nc: int,
                             output_nc: int, ngf: int, n_blocks: int, dropout: bool) -> None:
    """Every tensor of ``sd`` has the name, shape and a floating dtype of the generator.

    The reference shapes come from a generator built on the ``meta`` device (no memory),
    so nothing is allocated before the file's tensors are known to fit.
    """
    with torch.device("meta"):
        want = ResnetGenerator(input_nc, output_nc, ngf, n_blocks, use_dropout=dropout)
    desc = f"ResnetGenerator(ngf={ngf}, n_blocks={n_blocks})"
    shapes = {k: tuple(v.shape) for k, v in want.state_dict().items()}
    missing = [k for k in shapes if k not in sd]
    extra = [k for k in sd if k not in shapes]
    if missing or extra:
        raise CheckpointError(
            f"{where}: weights do not match a {desc}: missing tensors {missing[:4]}"
            f"{' ...' if len(missing) > 4 else ''}, unexpected {extra[:4]}"
            f"{' ...' if len(extra) > 4 else ''}"
        )
    for k, shape in shapes.items():
        t = sd[k]
        if tuple(t.shape) != shape:
            raise CheckpointError(
                f"{where}: weights do not match a {desc}: tensor {k!r} has shape "
                f"{tuple(t.shape)}, expected {shape}"
            )
        if not t.is_floating_point():
            raise CheckpointError(
                f"{where}: tensor {k!r} has dtype {t.dtype}; expected floating-point weights"
            )


def load_generator(
    source: Union[PathLike, Mapping[str, Any]],
    key: Literal["G_A", "G_B"] = "G_A",
    map_location: Union[str, torch.device] = "cpu",
) -> ResnetGenerator:
    """Build a :class:`ResnetGenerator` from a checkpoint and load it with ``strict=True``.

    Accepted sources: an official ``latest_net_G_A.pth`` / ``*_net_G_B.pth`` (a bare
    state_dict; ``module.`` prefixes and pre-0.4 InstanceNorm running-stat buffers are
    removed first), a ganloc CycleGAN training checkpoint (the generator under ``key``), or
    an in-memory state_dict. Width, block count and channel numbers are read from the
    weights. Files are read with ``torch.load(weights_only=True)``.

    Memory is bounded before anything is built: no tensor may claim more bytes than the
    file holds for it (stride-0 or overlapping views,
    :func:`~ganloc.utils.checkpoint.check_tensor_storage`), the width, block count and
    channels stay within :data:`MAX_NGF`, :data:`MAX_BLOCKS`, :data:`MAX_IMAGE_CHANNELS`,
    and every tensor's name, shape and (floating) dtype is checked against the generator
    they describe before it is allocated.

    Integrity: a ganloc training checkpoint must carry its digest and match it (flipped
    bytes anywhere in its tensors are a :class:`CheckpointError`); files without one
    (official ``*_net_G_A.pth``, the bare ``latest_net_G_A.pth`` ganloc exports next to its
    checkpoints) cannot be verified that way, so any NaN or Inf in the generator's weights
    is rejected, naming the file and the tensor.

    Args:
        source: Path of the file, or a state_dict / checkpoint dict.
        key: Which generator to take from a ganloc training checkpoint (``"G_A"`` = the
            paper's G_AB).
        map_location: Device for the loaded tensors.

    Returns:
        The generator in eval mode.

    Raises:
        FileNotFoundError: The file does not exist.
        CheckpointError: Unreadable file, a ganloc checkpoint whose digest is missing or
            does not match, tensors that claim more memory than the file holds, a generator
            above the size limits, non-finite or non-float weights, or weights that do not
            form a generator.
    """
    where = str(source) if not isinstance(source, Mapping) else "state_dict"
    if isinstance(source, Mapping):
        check_tensor_storage(source, where)  # (a file: load_checkpoint checks it)
        obj: Mapping[str, Any] = source
    else:
        obj = load_checkpoint(source, map_location)
    if obj.get("format") == CHECKPOINT_FORMAT or "digest" in obj:
        # a file the trainer wrote always has its digest; an in-memory trainer.state_dict()
        # has none yet
        verify_digest(obj, where, required=not isinstance(source, Mapping))
    if key in obj and isinstance(obj[key], Mapping):
        obj = obj[key]
    sd = _clean_state_dict(obj)
    input_nc, output_nc, ngf, n_blocks = _infer_generator_shape(sd, where)
    dropout = any(k.endswith("conv_block.6.weight") for k in sd)
    _check_generator_tensors(sd, where, input_nc, output_nc, ngf, n_blocks, dropout)
    check_finite_tensors(sd, where)
    g = ResnetGenerator(input_nc, output_nc, ngf, n_blocks, use_dropout=dropout)
    try:
        g.load_state_dict(sd, strict=True)
    except RuntimeError as e:
        raise CheckpointError(
            f"{where}: weights do not match a ResnetGenerator(ngf={ngf}, n_blocks={n_blocks}): {e}"
        ) from e
    return g.to(map_location).eval()
