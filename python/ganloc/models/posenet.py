"""PoseNet: a GoogLeNet (Inception-v1) backbone regressing a 6-DoF camera pose.

The network follows Kendall et al. (ICCV 2015) and the paper's section III-B: the
GoogLeNet convolutional trunk (conv1, conv2, inception 3a-5b), global average pooling,
a 2048-wide fully connected layer and two affine regressors, one for the position
``x`` (3) and one for the orientation quaternion ``q`` (4, ``[qw, qx, qy, qz]``).
The two optional auxiliary regressors branch off after inception 4a and 4d, as in the
original GoogLeNet/PoseNet.

Everything is randomly initialised from Gaussians (the paper's choice; nothing is
downloaded): convolutions and hidden fully connected layers with He-normal weights
``N(0, 2 / fan_in)``, the final regressors with ``N(0, 0.01^2)``, biases zero.

The model carries the statistics it was trained with as buffers, so a checkpoint is
self-contained:

* ``input_mean``/``input_std`` (C,): per-channel input normalisation;
* ``pos_mean`` (3,) and ``pos_scale`` (1,): positions are regressed as
  ``(x - pos_mean) / pos_scale`` (one isotropic scale, so Euclidean errors keep their
  geometry);
* ``q_ref`` (4,): the reference hemisphere the training quaternions were flipped into.

:meth:`PoseNet.forward` returns the raw (normalised) regression ``(N, 7)``;
:meth:`PoseNet.predict` returns metric positions and unit quaternions.

Channel widths are multiplied by ``width`` (``width=1`` is the paper's network;
``width=0.125`` gives a tiny CPU model), and ``in_channels`` is 1 for fused feature
maps or 3 for RGB.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Literal, Mapping, Optional

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ganloc.exceptions import ParameterError, ShapeError, check_fields, check_ndim

__all__ = ["INPUT_NORMS", "Inception", "PoseNet", "PoseNetSpec", "local_normalize"]

Norm = Literal["lrn", "batch", "none"]
Layout = Literal["inception-v1", "torchvision"]
InputNorm = Literal["dataset", "per_image", "local"]
#: Values of ``PoseNetSpec.input_norm``.
INPUT_NORMS = ("dataset", "per_image", "local")


def local_normalize(x: torch.Tensor, sigma: float = 1.5, c2: float = 0.03 ** 2
                    ) -> torch.Tensor:
    """SSIM's view of an image: local means and contrasts divided out, per channel.

    Each (image, channel) is min-max scaled to [0, 1] (as ganloc's SSIM does with
    ``normalize=True``); then ``(x - mu) / sqrt(var + c2)`` with ``mu`` and ``var`` the
    Gaussian-weighted (``sigma``, 11 taps at 1.5 as in SSIM, zero padding renormalised at
    the borders) mean and variance around each pixel.

    Args:
        x: (N, C, H, W) float images.
        sigma: Gaussian window's standard deviation in pixels.
        c2: Added to the local variance (SSIM's C2 for a data range of 1).

    Returns:
        (N, C, H, W), the same dtype.
    """
    lo = x.amin(dim=(2, 3), keepdim=True)
    hi = x.amax(dim=(2, 3), keepdim=True)
    x = (x - lo) / (hi - lo).clamp_min(1e-12)
    r = max(1, int(round(3.5 * sigma)))
    t = torch.arange(-r, r + 1, dtype=x.dtype, device=x.device)
    g = torch.exp(-0.5 * (t / sigma) ** 2)
    g = g / g.sum()
    c = x.shape[1]

    def blur(v: torch.Tensor) -> torch.Tensor:
        v = F.conv2d(v, g.view(1, 1, 1, -1).expand(c, 1, 1, -1), padding=(0, r), groups=c)
        return F.conv2d(v, g.view(1, 1, -1, 1).expand(c, 1, -1, 1), padding=(r, 0), groups=c)

    w = blur(torch.ones_like(x[:1]))  # border weight: a mean over the pixels inside
    mu = blur(x) / w
    var = (blur(x * x) / w - mu * mu).clamp_min(0.0)
    return (x - mu) / torch.sqrt(var + c2)

# GoogLeNet inception blocks: (1x1, 3x3 reduce, 3x3, 5x5 reduce, 5x5, pool proj).
_INCEPTION = {
    "3a": (64, 96, 128, 16, 32, 32),
    "3b": (128, 128, 192, 32, 96, 64),
    "4a": (192, 96, 208, 16, 48, 64),
    "4b": (160, 112, 224, 24, 64, 64),
    "4c": (128, 128, 256, 24, 64, 64),
    "4d": (112, 144, 288, 32, 64, 64),
    "4e": (256, 160, 320, 32, 128, 128),
    "5a": (256, 160, 320, 32, 128, 128),
    "5b": (384, 192, 384, 48, 128, 128),
}


@dataclass(frozen=True)
class PoseNetSpec:
    """The architecture of a :class:`PoseNet` (everything needed to rebuild it).

    Attributes:
        in_channels: Input channels: 1 for fused feature maps, 3 for RGB.
        width: Channel width multiplier (1.0 = GoogLeNet); every layer keeps at least
            one channel.
        aux_heads: Build the two auxiliary regressors (after inception 4a and 4d).
        norm: ``"lrn"`` (local response normalisation after conv1 and conv2, as in
            GoogLeNet), ``"batch"`` (batch norm after every convolution) or ``"none"``.
        dropout: Dropout before the final regressors (0.5 in PoseNet).
        aux_dropout: Dropout in the auxiliary heads (0.7 in GoogLeNet).
        fc_dim: Width of the fully connected layer before the regressors (2048 in
            PoseNet), multiplied by ``width``.
        input_size: Inputs are resized (bilinear) to ``input_size x input_size`` inside
            the model (the paper: 64x64 fused maps → 256x256); None keeps their size.
        input_norm: ``"dataset"`` (subtract/divide the training set's per-channel mean and
            std, stored in the model) or ``"per_image"`` (standardise every image and
            channel on its own: invariant to a global gain/offset change of the input,
            e.g. a condition-dependent activation scale of fused maps) or ``"local"``
            (what SSIM compares: every image and channel min-max scaled to [0, 1], then
            each pixel centred and scaled by the mean and standard deviation of its
            Gaussian window, sigma 1.5 as in SSIM, with SSIM's C2 = 0.03 ** 2 added to the
            variance: invariant to a gain/offset change and blind to slow variations of
            brightness and contrast across the image, see :func:`local_normalize`).
        layout: ``"inception-v1"`` (the original GoogLeNet / PoseNet: 5x5 convolutions in
            the third inception branch, a 3x3/2 max pool after inception 4e) or
            ``"torchvision"`` (torchvision's ``googlenet``, whose ImageNet weights users
            have: 3x3 convolutions in that branch, a 2x2/2 pool, batch norm with
            eps 1e-3; needs ``norm="batch"``). See
            :func:`ganloc.models.posenet_weights.load_googlenet_weights`.
    """

    in_channels: int = 1
    width: float = 1.0
    aux_heads: bool = True
    norm: Norm = "lrn"
    dropout: float = 0.5
    aux_dropout: float = 0.7
    fc_dim: int = 2048
    input_size: Optional[int] = None
    input_norm: InputNorm = "dataset"
    layout: Layout = "inception-v1"

    def __post_init__(self) -> None:
        if not isinstance(self.in_channels, int) or self.in_channels < 1:
            raise ParameterError(f"in_channels: expected a positive int, got {self.in_channels!r}")
        if not (isinstance(self.width, (int, float)) and math.isfinite(self.width)
                and self.width > 0):
            raise ParameterError(f"width: expected a positive finite number, got {self.width!r}")
        if self.norm not in ("lrn", "batch", "none"):
            raise ParameterError(f"norm: expected 'lrn', 'batch' or 'none', got {self.norm!r}")
        for name in ("dropout", "aux_dropout"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v < 1.0):
                raise ParameterError(f"{name}: expected a probability in [0, 1), got {v!r}")
        if not isinstance(self.fc_dim, int) or self.fc_dim < 1:
            raise ParameterError(f"fc_dim: expected a positive int, got {self.fc_dim!r}")
        if self.input_size is not None and (not isinstance(self.input_size, int)
                                            or self.input_size < 16):
            raise ParameterError(f"input_size: expected None or an int >= 16, "
                                 f"got {self.input_size!r}")
        if self.input_norm not in INPUT_NORMS:
            raise ParameterError(f"input_norm: expected one of {list(INPUT_NORMS)}, "
                                 f"got {self.input_norm!r}")
        if self.layout not in ("inception-v1", "torchvision"):
            raise ParameterError(f"layout: expected 'inception-v1' or 'torchvision', "
                                 f"got {self.layout!r}")
        if self.layout == "torchvision" and self.norm != "batch":
            raise ParameterError(f"layout: 'torchvision' (torchvision's GoogLeNet) has batch "
                                 f"norm; set norm='batch', got norm={self.norm!r}")

    def to_dict(self) -> dict[str, Any]:
        """The spec as a plain dict (checkpoint-safe)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PoseNetSpec:
        """Rebuild a spec from :meth:`to_dict` output; unknown keys are an error.

        Raises:
            ParameterError: A key is not a spec field.
        """
        check_fields(cls, d)
        return cls(**dict(d))


def _ch(c: int, width: float) -> int:
    return max(1, int(round(c * width)))


class _ConvReLU(nn.Sequential):
    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, padding: int = 0,
                 batch_norm: bool = False, bn_eps: float = 1e-5) -> None:
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, k, stride, padding, bias=not batch_norm)]
        if batch_norm:
            layers.append(nn.BatchNorm2d(cout, eps=bn_eps))
        layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class Inception(nn.Module):
    """One Inception-v1 block: 1x1, 1x1→3x3, 1x1→5x5 and 3x3-pool→1x1 branches.

    ``k5`` is the kernel of the third branch (5; torchvision's GoogLeNet has 3).

    Shape:
        ``(N, cin, H, W) -> (N, c1 + c3 + c5 + cp, H, W)``.
    """

    def __init__(self, cin: int, c1: int, c3r: int, c3: int, c5r: int, c5: int, cp: int,
                 batch_norm: bool = False, bn_eps: float = 1e-5, k5: int = 5) -> None:
        super().__init__()
        bn, eps = batch_norm, bn_eps
        self.b1 = _ConvReLU(cin, c1, 1, batch_norm=bn, bn_eps=eps)
        self.b3 = nn.Sequential(_ConvReLU(cin, c3r, 1, batch_norm=bn, bn_eps=eps),
                                _ConvReLU(c3r, c3, 3, padding=1, batch_norm=bn, bn_eps=eps))
        self.b5 = nn.Sequential(_ConvReLU(cin, c5r, 1, batch_norm=bn, bn_eps=eps),
                                _ConvReLU(c5r, c5, k5, padding=k5 // 2, batch_norm=bn,
                                          bn_eps=eps))
        self.bp = nn.Sequential(nn.MaxPool2d(3, 1, 1),
                                _ConvReLU(cin, cp, 1, batch_norm=bn, bn_eps=eps))
        self.out_channels = c1 + c3 + c5 + cp

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        return torch.cat([self.b1(x), self.b3(x), self.b5(x), self.bp(x)], dim=1)


class _Regressor(nn.Module):
    """Pool → (1x1 conv) → fc → ReLU → dropout → xyz (3) and wpqr (4) affine heads."""

    def __init__(self, cin: int, hidden: int, dropout: float, aux: bool, width: float,
                 batch_norm: bool, bn_eps: float = 1e-5) -> None:
        super().__init__()
        if aux:
            # GoogLeNet's aux head: 5x5/3 average pool (4x4 from a 14x14 or 16x16 map),
            # 1x1 conv 128, fc 1024. Adaptive pooling keeps small inputs working.
            red = _ch(128, width)
            self.pool: nn.Module = nn.Sequential(
                nn.AdaptiveAvgPool2d(4), _ConvReLU(cin, red, 1, batch_norm=batch_norm,
                                                   bn_eps=bn_eps))
            feat = red * 16
        else:
            self.pool = nn.AdaptiveAvgPool2d(1)
            feat = cin
        self.fc = nn.Linear(feat, hidden)
        self.drop = nn.Dropout(dropout)
        self.xyz = nn.Linear(hidden, 3)
        self.wpqr = nn.Linear(hidden, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # noqa: D102
        h = torch.flatten(self.pool(x), 1)
        h = self.drop(F.relu(self.fc(h), inplace=True))
        return torch.cat([self.xyz(h), self.wpqr(h)], dim=1)


class PoseNet(nn.Module):
    """GoogLeNet PoseNet regressing position and orientation.

    Args:
        spec: The architecture; keyword arguments override its fields (or build one when
            ``spec`` is None), e.g. ``PoseNet(in_channels=3, width=0.25)``.

    Shape:
        Input ``(N, C, H, W)`` float32 with ``C = spec.in_channels`` and ``H, W >= 16``
        (the paper uses 256x256; with ``spec.input_size`` set, any size is resized to
        it). :meth:`forward` returns ``(N, 7)`` normalised regressions
        ``[x_n, y_n, z_n, qw, qx, qy, qz]`` (quaternion not unit-normalised).

    Example:
        >>> net = PoseNet(in_channels=1, width=0.125, aux_heads=False)
        >>> net.eval().predict(torch.zeros(2, 1, 32, 32)).shape
        torch.Size([2, 7])
    """

    input_mean: torch.Tensor
    input_std: torch.Tensor
    pos_mean: torch.Tensor
    pos_scale: torch.Tensor
    q_ref: torch.Tensor

    def __init__(self, spec: Optional[PoseNetSpec] = None, **overrides: Any) -> None:
        super().__init__()
        if spec is None:
            spec = PoseNetSpec(**overrides)
        elif overrides:
            spec = PoseNetSpec.from_dict({**spec.to_dict(), **overrides})
        self.spec = spec
        w, bn = spec.width, spec.norm == "batch"
        lrn = spec.norm == "lrn"
        tv = spec.layout == "torchvision"
        eps, k5 = (1e-3, 3) if tv else (1e-5, 5)

        def norm() -> nn.Module:
            return nn.LocalResponseNorm(5, alpha=1e-4, beta=0.75, k=1.0) if lrn else nn.Identity()

        c64, c192 = _ch(64, w), _ch(192, w)
        self.stem = nn.Sequential(
            _ConvReLU(spec.in_channels, c64, 7, stride=2, padding=3, batch_norm=bn, bn_eps=eps),
            nn.MaxPool2d(3, 2, ceil_mode=True),
            norm(),
            _ConvReLU(c64, c64, 1, batch_norm=bn, bn_eps=eps),
            _ConvReLU(c64, c192, 3, padding=1, batch_norm=bn, bn_eps=eps),
            norm(),
            nn.MaxPool2d(3, 2, ceil_mode=True),
        )
        blocks: dict[str, Inception] = {}
        cin = c192
        for name, chans in _INCEPTION.items():
            c1, c3r, c3, c5r, c5, cp = (_ch(c, w) for c in chans)
            blocks[name] = Inception(cin, c1, c3r, c3, c5r, c5, cp, batch_norm=bn, bn_eps=eps,
                                     k5=k5)
            cin = blocks[name].out_channels
        self.inc3 = nn.Sequential(blocks["3a"], blocks["3b"], nn.MaxPool2d(3, 2, ceil_mode=True))
        self.inc4a = blocks["4a"]
        self.inc4bcd = nn.Sequential(blocks["4b"], blocks["4c"], blocks["4d"])
        self.inc4e = nn.Sequential(blocks["4e"], nn.MaxPool2d(2 if tv else 3, 2, ceil_mode=True))
        self.inc5 = nn.Sequential(blocks["5a"], blocks["5b"])
        hidden = _ch(spec.fc_dim, w)
        self.head = _Regressor(blocks["5b"].out_channels, hidden, spec.dropout, False, w, bn, eps)
        self.aux1: Optional[_Regressor] = None
        self.aux2: Optional[_Regressor] = None
        if spec.aux_heads:
            aux_hidden = _ch(1024, w)
            self.aux1 = _Regressor(blocks["4a"].out_channels, aux_hidden, spec.aux_dropout,
                                   True, w, bn, eps)
            self.aux2 = _Regressor(blocks["4d"].out_channels, aux_hidden, spec.aux_dropout,
                                   True, w, bn, eps)
        c = spec.in_channels
        self.register_buffer("input_mean", torch.zeros(c))
        self.register_buffer("input_std", torch.ones(c))
        self.register_buffer("pos_mean", torch.zeros(3))
        self.register_buffer("pos_scale", torch.ones(1))
        self.register_buffer("q_ref", torch.tensor([1.0, 0.0, 0.0, 0.0]))
        self.reset_parameters()

    # ------------------------------------------------------------------ init / stats
    def reset_parameters(self, generator: Optional[torch.Generator] = None) -> None:
        """Gaussian re-initialisation of every weight (biases zero, BN weight one).

        Args:
            generator: Optional torch generator for reproducible initialisation.
        """
        regressors = set()
        for head in (self.head, self.aux1, self.aux2):
            if head is not None:
                regressors.update({id(head.xyz), id(head.wpqr)})
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                if id(m) in regressors:
                    std = 0.01
                else:
                    fan_in = m.weight[0].numel()
                    std = math.sqrt(2.0 / fan_in)
                with torch.no_grad():
                    m.weight.normal_(0.0, std, generator=generator)
                    if m.bias is not None:
                        m.bias.zero_()
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def set_statistics(self, *, input_mean: Any, input_std: Any, pos_mean: Any,
                       pos_scale: float, q_ref: Any) -> None:
        """Store the training statistics in the model's buffers.

        Args:
            input_mean: (C,) per-channel input mean.
            input_std: (C,) per-channel input std (> 0).
            pos_mean: (3,) mean training position.
            pos_scale: Positive isotropic position scale.
            q_ref: (4,) unit reference quaternion ``[qw, qx, qy, qz]``.

        Raises:
            ShapeError: A statistic has the wrong length.
            ParameterError: A scale/std is not positive and finite.
        """
        c = self.spec.in_channels
        vals = {
            "input_mean": (input_mean, (c,)), "input_std": (input_std, (c,)),
            "pos_mean": (pos_mean, (3,)), "pos_scale": ([pos_scale], (1,)),
            "q_ref": (q_ref, (4,)),
        }
        for name, (v, shape) in vals.items():
            t = torch.as_tensor(np.asarray(v, dtype=np.float32))
            if tuple(t.shape) != shape:
                raise ShapeError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
            if not torch.isfinite(t).all():
                raise ParameterError(f"{name}: contains non-finite values")
            if name in ("input_std", "pos_scale") and not (t > 0).all():
                raise ParameterError(f"{name}: must be positive, got {t.tolist()}")
            getattr(self, name).copy_(t)
        self.q_ref.div_(self.q_ref.norm().clamp_min(1e-12))

    # ------------------------------------------------------------------ forward
    def _check_input(self, x: torch.Tensor) -> None:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"x: expected a torch.Tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"x: expected a floating-point tensor, got {x.dtype}")
        check_ndim(x, "x", 4, f"(N, {self.spec.in_channels}, H, W)")
        if x.shape[1] != self.spec.in_channels:
            raise ShapeError(f"x: expected (N, {self.spec.in_channels}, H, W), "
                             f"got {tuple(x.shape)}")
        if self.spec.input_size is None and (x.shape[2] < 16 or x.shape[3] < 16):
            raise ShapeError(f"x: spatial size must be at least 16x16, got {tuple(x.shape[2:])}")

    def _prepare(self, x: torch.Tensor) -> torch.Tensor:
        self._check_input(x)
        s = self.spec.input_size
        if s is not None and tuple(x.shape[2:]) != (s, s):
            x = F.interpolate(x, size=(s, s), mode="bilinear", align_corners=False)
        if self.spec.input_norm == "per_image":
            mu = x.mean(dim=(2, 3), keepdim=True)
            x = (x - mu) / x.std(dim=(2, 3), keepdim=True).clamp_min(1e-6)
        elif self.spec.input_norm == "local":
            x = local_normalize(x)
        return (x - self.input_mean.view(1, -1, 1, 1)) / self.input_std.view(1, -1, 1, 1)

    def forward_all(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Run the network and return every regressor's output.

        Args:
            x: (N, C, H, W) raw (un-normalised) input.

        Returns:
            ``[aux1, aux2, main]`` when the auxiliary heads exist, else ``[main]``; each
            (N, 7) in normalised pose units.
        """
        h = self.inc3(self.stem(self._prepare(x)))
        h4a = self.inc4a(h)
        h4d = self.inc4bcd(h4a)
        out = self.head(self.inc5(self.inc4e(h4d)))
        if self.aux1 is not None and self.aux2 is not None:
            return [self.aux1(h4a), self.aux2(h4d), out]
        return [out]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The main regressor's (N, 7) normalised output; see :meth:`forward_all`."""
        h = self.inc4a(self.inc3(self.stem(self._prepare(x))))
        h = self.inc4e(self.inc4bcd(h))
        return self.head(self.inc5(h))  # type: ignore[no-any-return]

    def denormalize(self, out: torch.Tensor) -> torch.Tensor:
        """Map a normalised (N, 7) regression to metric positions and unit quaternions.

        The quaternion is normalised and put in the ``qw >= 0`` hemisphere (a rotation
        has two quaternions; errors use ``|<q, q_hat>|`` so the sign is immaterial).
        """
        pos = out[:, :3] * self.pos_scale + self.pos_mean
        q = out[:, 3:]
        q = q / q.norm(dim=1, keepdim=True).clamp_min(1e-12)
        q = torch.where(q[:, :1] < 0, -q, q)
        return torch.cat([pos, q], dim=1)

    @torch.no_grad()
    def predict(self, x: torch.Tensor) -> torch.Tensor:
        """Metric pose ``[x, y, z, qw, qx, qy, qz]`` (N, 7) of a batch (no gradients)."""
        return self.denormalize(self.forward(x))

    def num_parameters(self) -> int:
        """Number of trainable parameters."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

