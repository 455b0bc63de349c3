"""NetVLAD (Arandjelović et al., CVPR 2016): a CNN backbone, a NetVLAD layer, PCA whitening.

The network of the paper's Table 2 baseline ("VGG-16, NetVLAD with whitening"):

1. **Backbone** (:attr:`NetVLADModel.encoder`): torchvision's ``vgg16`` convolutional
   layers up to ``conv5_3`` - its ``features`` without the last ReLU and max-pool, exactly
   the crop of the original NetVLAD and of pytorch-NetVlad (module indices 0..28, so a
   pytorch-NetVlad ``encoder.N.*`` tensor has the same ``N`` here). ``width`` scales every
   channel count (1.0 = VGG16; small widths give test-sized networks). The ``"small"``
   backbone (:data:`SMALL_CFG`: four 3x3 convolutions, three max-pools) is the one the
   route-trained variant uses on a CPU.
2. **Local descriptors**: the backbone's (N, D, h, w) output, L2-normalised over D at
   every position.
3. **NetVLAD layer** (:class:`NetVLAD`): soft assignment of every local descriptor to K
   clusters by a 1x1 convolution and a softmax over K, aggregation of the residuals
   ``sum_i a_k(x_i) (x_i - c_k)`` into a (N, K, D) array, intra-normalisation (L2 over D
   of each cluster's row), flattening **cluster-major** (``index = k * D + d``, the layout
   of pytorch-NetVlad) and a final L2 normalisation: (N, K * D).
4. **Whitening** (optional, :attr:`NetVLADModel.whiten`): an affine map to ``whiten_dim``
   (4096 in the paper) dimensions, then L2 again.

Inputs are float RGB (N, 3, H, W) in [0, 1]; the model scales them by ``input_scale``
(255 for the MATLAB networks, which expect 0..255) and normalises with the spec's
per-channel ``mean`` / ``std``. Descriptors are float32 and unit-norm, so the cosine
similarity of two images is the dot product of their descriptors.

Loading the weights users have (the MATLAB ``*_struct.mat`` exports and pytorch-NetVlad
checkpoints) is :mod:`ganloc.models.netvlad_weights`; training on a route is
:mod:`ganloc.training.netvlad`.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import asdict, dataclass
from typing import Any, Literal, Mapping, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ganloc.exceptions import ParameterError, ShapeError, check_fields, check_ndim

__all__ = [
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "MAX_CLUSTERS",
    "MAX_PARAMETERS",
    "MAX_WHITEN_DIM",
    "MAX_WIDTH",
    "SMALL_CFG",
    "VGG16_CFG",
    "as_image_tensor",
    "NetVLAD",
    "NetVLADModel",
    "NetVLADSpec",
    "backbone_layers",
]

#: torchvision's ImageNet input statistics (pytorch-NetVlad normalises with them).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: VGG16's configuration "D" up to conv5_3 (channels, "M" = 2x2 max-pool), as torchvision.
VGG16_CFG: tuple[Union[int, str], ...] = (64, 64, "M", 128, 128, "M", 256, 256, 256, "M",
                                          512, 512, 512, "M", 512, 512, 512)
#: The small backbone of the route-trained variant (same conventions, 1/8 of VGG16's cost
#: at the same input size per pixel of output).
SMALL_CFG: tuple[Union[int, str], ...] = (32, "M", 64, "M", 128, "M", 128)

Backbone = Literal["vgg16", "small"]

# The largest sizes a spec - and so a weights file - may declare. The paper's network is
# K = 64, width 1 (D = 512), 4096-D whitening: 149 million parameters.
#: K: 64 times the paper's.
MAX_CLUSTERS = 4096
#: Backbone channel multiplier: D = 2048 for VGG16.
MAX_WIDTH = 4.0
#: Output dimension of the whitening: 16 times the paper's.
MAX_WHITEN_DIM = 65536
#: Parameters of the whole network (4 GiB of float32), 7 times the paper's.
MAX_PARAMETERS = 1 << 30


def _scaled_cfg(backbone: str, width: float) -> list[Union[int, str]]:
    cfg = VGG16_CFG if backbone == "vgg16" else SMALL_CFG
    return [v if isinstance(v, str) else max(1, int(round(v * width))) for v in cfg]


def backbone_layers(backbone: Backbone = "vgg16", width: float = 1.0) -> nn.Sequential:
    """The convolutional trunk up to its last convolution (no final ReLU / pool).

    For ``"vgg16"`` this is ``torchvision.models.vgg16().features[:-2]`` (built with
    torchvision's own ``make_layers`` on a channel-scaled configuration "D"), so module
    ``i`` is VGG16's ``features[i]``: 13 3x3 convolutions (padding 1) with ReLUs, 4 max-pools.

    Args:
        backbone: ``"vgg16"`` or ``"small"`` (:data:`SMALL_CFG`).
        width: Channel multiplier (every conv keeps at least one channel).

    Returns:
        An ``nn.Sequential`` mapping (N, 3, H, W) to (N, D, H / 16, W / 16) for VGG16
        (H / 8 for ``"small"``).
    """
    from torchvision.models.vgg import make_layers

    if backbone not in ("vgg16", "small"):
        raise ParameterError(f"backbone: expected 'vgg16' or 'small', got {backbone!r}")
    cfg = _scaled_cfg(backbone, width)
    cfg.append("M")  # make_layers appends a ReLU after each conv; drop the last ReLU + pool
    layers = list(make_layers(cfg, batch_norm=False).children())
    return nn.Sequential(*layers[:-2])


@dataclass(frozen=True)
class NetVLADSpec:
    """Everything that defines a :class:`NetVLADModel` (checkpoint-safe via :meth:`to_dict`).

    Attributes:
        backbone: ``"vgg16"`` (the paper's) or ``"small"`` (the route-trained variant's).
        width: Channel multiplier of the backbone (1.0: D = 512 for VGG16, 128 for small).
        clusters: K, the number of NetVLAD clusters (64 in the paper).
        vlad_bias: Whether the soft-assignment convolution has a bias (pytorch-NetVlad's
            ``vladv2``; the MATLAB networks have none).
        whiten_dim: Output dimension of the PCA whitening, 0 for none (4096 in the paper).
        input_scale: Inputs in [0, 1] are multiplied by this before normalisation (255
            for the MATLAB networks).
        mean: Per-channel (R, G, B) mean subtracted after scaling.
        std: Per-channel standard deviation divided by after that.
    """

    backbone: Backbone = "vgg16"
    width: float = 1.0
    clusters: int = 64
    vlad_bias: bool = False
    whiten_dim: int = 0
    input_scale: float = 1.0
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __post_init__(self) -> None:
        if self.backbone not in ("vgg16", "small"):
            raise ParameterError(f"backbone: expected 'vgg16' or 'small', got {self.backbone!r}")
        if isinstance(self.width, bool) or not (isinstance(self.width, (int, float))
                                                and math.isfinite(self.width) and self.width > 0):
            raise ParameterError(f"width: expected a positive finite number, got {self.width!r}")
        if self.width > MAX_WIDTH:
            raise ParameterError(f"width: at most {MAX_WIDTH} (D = {int(512 * MAX_WIDTH)} for "
                                 f"VGG16), got {self.width!r}")
        for name, low, high in (("clusters", 1, MAX_CLUSTERS), ("whiten_dim", 0, MAX_WHITEN_DIM)):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or not low <= v <= high:
                raise ParameterError(f"{name}: expected an int in {low}..={high}, got {v!r}")
        if not isinstance(self.vlad_bias, bool):
            raise TypeError(f"vlad_bias: expected a bool, got {type(self.vlad_bias).__name__} "
                            f"{self.vlad_bias!r}")
        if not (isinstance(self.input_scale, (int, float)) and math.isfinite(self.input_scale)
                and self.input_scale > 0):
            raise ParameterError(f"input_scale: expected a positive number, "
                                 f"got {self.input_scale!r}")
        for name in ("mean", "std"):
            v = tuple(float(x) for x in getattr(self, name))
            if len(v) != 3 or not all(math.isfinite(x) for x in v):
                raise ParameterError(f"{name}: expected three finite numbers (R, G, B), got {v}")
            if name == "std" and min(v) <= 0:
                raise ParameterError(f"std: expected positive values, got {v}")
            object.__setattr__(self, name, v)
        if self.n_parameters > MAX_PARAMETERS:
            raise ParameterError(f"clusters, width, whiten_dim: a network of {self.n_parameters:,} "
                                 f"parameters (K = {self.clusters}, D = {self.feature_dim}, "
                                 f"whitening to {self.whiten_dim}); at most {MAX_PARAMETERS:,}")

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every tensor of :class:`NetVLADModel`'s ``state_dict``.

        Computed from the spec alone, so that a loader can check a file's tensors before
        it builds (allocates) anything.
        """
        out: dict[str, tuple[int, ...]] = {}
        i, cin = 0, 3
        for v in _scaled_cfg(self.backbone, self.width):
            if isinstance(v, str):
                i += 1  # max-pool
                continue
            out[f"encoder.{i}.weight"] = (v, cin, 3, 3)
            out[f"encoder.{i}.bias"] = (v,)
            cin, i = v, i + 2  # conv + ReLU
        k, d = self.clusters, self.feature_dim
        out["pool.centroids"] = (k, d)
        out["pool.conv.weight"] = (k, d, 1, 1)
        if self.vlad_bias:
            out["pool.conv.bias"] = (k,)
        if self.whiten_dim:
            out["whiten.weight"] = (self.whiten_dim, k * d)
            out["whiten.bias"] = (self.whiten_dim,)
        return out

    @property
    def n_parameters(self) -> int:
        """Number of parameters of the network this spec defines."""
        return sum(math.prod(s) for s in self.parameter_shapes().values())

    @property
    def feature_dim(self) -> int:
        """D: channels of the local descriptors (the backbone's last convolution)."""
        return int(str(_scaled_cfg(self.backbone, self.width)[-1]))

    @property
    def vlad_dim(self) -> int:
        """K * D: the NetVLAD descriptor's dimension before whitening."""
        return self.clusters * self.feature_dim

    @property
    def output_dim(self) -> int:
        """The descriptor dimension: ``whiten_dim`` if whitening, else K * D."""
        return self.whiten_dim or self.vlad_dim

    @property
    def stride(self) -> int:
        """Input pixels per local descriptor (16 for VGG16, 8 for small)."""
        pools = sum(1 for v in _scaled_cfg(self.backbone, self.width) if v == "M")
        return 1 << pools

    def to_dict(self) -> dict[str, Any]:
        """The spec as a plain dict (checkpoint-safe)."""
        d = asdict(self)
        d["mean"], d["std"] = list(self.mean), list(self.std)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NetVLADSpec:
        """Rebuild a spec from :meth:`to_dict`; unknown keys are an error.

        Raises:
            ParameterError: An unknown field or a bad value.
        """
        check_fields(cls, d)
        kw = dict(d)
        for k in ("mean", "std"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


class NetVLAD(nn.Module):
    """The NetVLAD pooling layer: (N, D, h, w) L2-normalised local descriptors -> (N, K * D).

    Parameters (named as in pytorch-NetVlad's ``NetVLAD``, so its ``pool.*`` tensors load
    unchanged): ``conv`` - the 1x1 soft-assignment convolution, weight (K, D, 1, 1) and an
    optional bias (K,); ``centroids`` - the cluster centres (K, D).

    Args:
        clusters: K.
        dim: D.
        bias: Whether the assignment convolution has a bias.
    """

    def __init__(self, clusters: int, dim: int, bias: bool = False) -> None:
        super().__init__()
        self.clusters = clusters
        self.dim = dim
        self.conv = nn.Conv2d(dim, clusters, kernel_size=1, bias=bias)
        self.centroids = nn.Parameter(torch.rand(clusters, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Aggregate local descriptors.

        Args:
            x: (N, D, h, w) local descriptors, L2-normalised over D.

        Returns:
            (N, K * D) float32 descriptors, cluster-major, intra-normalised and L2-normalised.
        """
        n, d = x.shape[:2]
        x = x.float()
        assign = F.softmax(self.conv(x).flatten(2), dim=1)          # (N, K, hw)
        xf = x.flatten(2)                                            # (N, D, hw)
        vlad = torch.bmm(assign, xf.transpose(1, 2))                 # (N, K, D)
        vlad = vlad - assign.sum(dim=2, keepdim=True) * self.centroids.unsqueeze(0)
        vlad = F.normalize(vlad, p=2, dim=2)                         # intra-normalisation
        return F.normalize(vlad.reshape(n, -1), p=2, dim=1)

    @torch.no_grad()
    def init_from_centres(self, centres: torch.Tensor, descriptors: torch.Tensor) -> None:
        """NetVLAD's initialisation from k-means centres (pytorch-NetVlad's ``vladv1``).

        ``centroids = c``; ``conv.weight = alpha * c / ||c||`` with ``alpha`` chosen so the
        nearest centre of a typical descriptor gets about 100 times the weight of the
        second nearest; bias 0.

        Args:
            centres: (K, D) k-means centres.
            descriptors: (M, D) L2-normalised local descriptors the centres came from.
        """
        c = centres.float()
        cn = F.normalize(c, dim=1)
        dots = torch.topk(descriptors.float() @ cn.T, k=min(2, self.clusters), dim=1).values
        gap = float((dots[:, 0] - dots[:, -1]).mean()) if self.clusters > 1 else 1.0
        alpha = -math.log(0.01) / max(gap, 1e-3)
        self.centroids.copy_(c)
        self.conv.weight.copy_((alpha * cn)[:, :, None, None])
        if self.conv.bias is not None:
            self.conv.bias.zero_()


class NetVLADModel(nn.Module):
    """Backbone + L2-normalised local descriptors + NetVLAD + optional whitening.

    Args:
        spec: The architecture.

    Attributes:
        encoder: The backbone (:func:`backbone_layers`).
        pool: The :class:`NetVLAD` layer.
        whiten: ``nn.Linear(K * D, whiten_dim)`` or None; its input is the cluster-major
            NetVLAD vector.

    Example:
        >>> m = NetVLADModel(NetVLADSpec(backbone="small", width=0.25, clusters=4))
        >>> m(torch.rand(2, 3, 32, 32)).shape
        torch.Size([2, 128])
    """

    _mean: torch.Tensor
    _std: torch.Tensor

    def __init__(self, spec: NetVLADSpec) -> None:
        super().__init__()
        if not isinstance(spec, NetVLADSpec):
            raise TypeError(f"spec: expected a NetVLADSpec, got {type(spec).__name__}")
        self.spec = spec
        self.encoder = backbone_layers(spec.backbone, spec.width)
        self.pool = NetVLAD(spec.clusters, spec.feature_dim, bias=spec.vlad_bias)
        self.whiten: Optional[nn.Linear] = (nn.Linear(spec.vlad_dim, spec.whiten_dim)
                                            if spec.whiten_dim else None)
        mean = torch.tensor(spec.mean, dtype=torch.float32).view(1, 3, 1, 1)
        std = torch.tensor(spec.std, dtype=torch.float32).view(1, 3, 1, 1)
        self.register_buffer("_mean", mean, persistent=False)
        self.register_buffer("_std", std, persistent=False)

    @torch.no_grad()
    def reset_backbone(self, generator: Optional[torch.Generator] = None) -> None:
        """Re-initialise the backbone as torchvision's VGG does (seeded by ``generator``).

        Convolutions: He-normal weights ``N(0, 2 / fan_out)``, zero biases (PyTorch's
        default uniform init shrinks the signal layer by layer, so a random backbone's
        local descriptors would all point the same way, dominated by the biases).
        """
        for m in self.encoder.modules():
            if isinstance(m, nn.Conv2d):
                fan_out = m.out_channels * m.kernel_size[0] * m.kernel_size[1]
                m.weight.normal_(0.0, math.sqrt(2.0 / fan_out), generator=generator)
                if m.bias is not None:
                    m.bias.zero_()

    def _check(self, x: torch.Tensor) -> None:
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"x: expected a torch tensor, got {type(x).__name__}")
        if not x.is_floating_point():
            raise TypeError(f"x: expected float images in [0, 1], got {x.dtype}")
        check_ndim(x, "x", 4, "(N, 3, H, W)")
        if x.shape[1] != 3:
            raise ShapeError(f"x: expected (N, 3, H, W) RGB images, got shape {tuple(x.shape)}")
        s = self.spec.stride
        if x.shape[2] < s or x.shape[3] < s:
            raise ShapeError(f"x: images of {x.shape[2]} x {x.shape[3]} pixels are smaller "
                             f"than the backbone's stride {s}")

    def local_descriptors(self, x: torch.Tensor, *, amp: bool = False) -> torch.Tensor:
        """L2-normalised local descriptors.

        Args:
            x: (N, 3, H, W) float RGB in [0, 1].
            amp: Run the backbone under bfloat16 autocast (the result is float32).

        Returns:
            (N, D, H / s, W / s) float32, unit-norm over D (``s`` = :attr:`NetVLADSpec.stride`).
        """
        self._check(x)
        x = (x.float() * self.spec.input_scale - self._mean) / self._std
        ctx = (torch.autocast(device_type=x.device.type, dtype=torch.bfloat16) if amp
               else contextlib.nullcontext())
        with ctx:
            f = self.encoder(x)
        return F.normalize(f.float(), p=2, dim=1)

    def forward(self, x: torch.Tensor, *, amp: bool = False) -> torch.Tensor:
        """Global descriptors.

        Args:
            x: (N, 3, H, W) float RGB in [0, 1].
            amp: bfloat16 autocast of the backbone (NetVLAD and whitening stay float32).

        Returns:
            (N, :attr:`NetVLADSpec.output_dim`) float32 unit-norm descriptors.
        """
        v: torch.Tensor = self.pool(self.local_descriptors(x, amp=amp))
        if self.whiten is not None:
            v = F.normalize(self.whiten(v), p=2, dim=1)
        return v

    @torch.no_grad()
    def describe(self, images: Any, *, image_size: Optional[tuple[int, int]] = None,
                 batch_size: int = 32, amp: bool = False, device: Optional[str] = None,
                 progress: bool = False) -> np.ndarray:
        """Global descriptors of a stack of images, in eval mode, batch by batch.

        Args:
            images: (N, H, W, 3) uint8 RGB, (N, H, W) uint8 / float grayscale (replicated to
                RGB) or (N, 3, H, W) float RGB in [0, 1]; a numpy array or torch tensor.
            image_size: (h, w) the images are resized to (bilinear, antialiased) before
                the network; None keeps their size.
            batch_size: Images per forward pass.
            amp: bfloat16 autocast of the backbone.
            device: Where to run (None: where the model is).
            progress: Show a tqdm bar over batches.

        Returns:
            (N, :attr:`NetVLADSpec.output_dim`) float32 unit-norm descriptors.

        Raises:
            TypeError: Not an array, or an unsupported dtype / ndim.
            ParameterError: ``batch_size`` < 1 or a bad ``image_size``.
            ShapeError: No images, or images smaller than the backbone's stride.
        """
        from tqdm.auto import tqdm

        from ganloc.utils import resolve_device

        x = as_image_tensor(images)
        if not isinstance(batch_size, int) or isinstance(batch_size, bool) or batch_size < 1:
            raise ParameterError(f"batch_size: expected a positive int, got {batch_size!r}")
        if image_size is not None:
            ok = (isinstance(image_size, (tuple, list)) and len(image_size) == 2
                  and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool)
                          and v >= 1 for v in image_size))
            if not ok:
                raise ParameterError(f"image_size: expected (h, w) ints > 0, got "
                                     f"{image_size!r}")
            hw = (int(image_size[0]), int(image_size[1]))
        dev = resolve_device(device) if device is not None else next(self.parameters()).device
        was = self.training
        self.eval().to(dev)
        out = np.empty((x.shape[0], self.spec.output_dim), np.float32)
        try:
            for s in tqdm(range(0, x.shape[0], batch_size), desc="netvlad", leave=False,
                          disable=not progress):
                xb = x[s:s + batch_size].to(dev).float()
                if image_size is not None and tuple(xb.shape[2:]) != hw:
                    xb = F.interpolate(xb, size=hw, mode="bilinear", align_corners=False,
                                       antialias=True).clamp_(0.0, 1.0)
                out[s:s + xb.shape[0]] = self(xb, amp=amp).cpu().numpy()
        finally:
            self.train(was)
        return out


def as_image_tensor(images: Any) -> torch.Tensor:
    """Images as a float32 (N, 3, H, W) CPU tensor in [0, 1].

    Args:
        images: (N, H, W, 3) uint8 RGB, (N, H, W) uint8 or float grayscale, or
            (N, 3, H, W) float RGB in [0, 1]; numpy or torch.

    Raises:
        TypeError: Not an array / tensor or an unsupported dtype.
        DimensionError: Not 3-D or 4-D (a TypeError and a ShapeError).
        ShapeError: No images, or not 3 colour channels.
    """
    if isinstance(images, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(images))
    elif isinstance(images, torch.Tensor):
        t = images.detach().cpu()
    else:
        raise TypeError(f"images: expected a numpy array or torch tensor, got "
                        f"{type(images).__name__}")
    if t.dtype == torch.uint8:
        check_ndim(t, "images", (3, 4), "uint8 (N, H, W, 3) RGB or (N, H, W) grayscale")
        if t.ndim == 3:
            t = t.unsqueeze(-1).expand(*t.shape, 3)
        if t.shape[-1] != 3:
            raise ShapeError(f"images: uint8 images must be (N, H, W, 3) RGB or (N, H, W) "
                             f"grayscale, got shape {tuple(t.shape)}")
        t = t.permute(0, 3, 1, 2).float().div_(255.0)
    elif t.is_floating_point():
        check_ndim(t, "images", (3, 4), "float (N, 3, H, W) RGB or (N, H, W) grayscale")
        if t.ndim == 3:
            t = t.unsqueeze(1).expand(-1, 3, -1, -1)
        if t.shape[1] != 3:
            raise ShapeError(f"images: float images must be (N, 3, H, W) RGB or (N, H, W) "
                             f"grayscale in [0, 1], got shape {tuple(t.shape)}")
        t = t.float()
    else:
        raise TypeError(f"images: expected uint8 or float images, got {t.dtype}")
    if t.shape[0] == 0:
        raise ShapeError("images: no images (N = 0)")
    return t.contiguous()

