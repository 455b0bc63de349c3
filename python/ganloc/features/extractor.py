"""Batched, gradient-free extraction of fused feature maps from G_AB."""

from __future__ import annotations

import copy
import os
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ganloc._logging import logger
from ganloc.exceptions import ParameterError, ShapeError, check_ndim
from ganloc.features.fusion import DEFAULT_TAP, _check_tap, fused_features, tap_index
from ganloc.features.images import as_rgb_uint8, resize_input, to_network_input
from ganloc.models.cyclegan import ResnetGenerator, load_generator
from ganloc.utils.rundir import resolve_device

__all__ = ["FeatureExtractor"]

SizeLike = Union[int, tuple[int, int], None]


def _size(value: SizeLike, name: str) -> Optional[tuple[int, int]]:
    if value is None:
        return None
    if isinstance(value, bool):
        raise TypeError(f"{name}: expected an int, (h, w) or None, got bool")
    if isinstance(value, (int, np.integer)):
        value = (int(value), int(value))
    if (
        not isinstance(value, (tuple, list))
        or len(value) != 2
        or not all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value)
    ):
        raise TypeError(f"{name}: expected an int, (h, w) or None, got {value!r}")
    h, w = int(value[0]), int(value[1])
    if h < 1 or w < 1:
        raise ParameterError(f"{name}: sizes must be >= 1, got {(h, w)}")
    return h, w


class FeatureExtractor:
    """Fused feature maps (Eq. 4) of chosen layers of a generator, batched and without grad.

    The extractor keeps its own frozen copy of the generator (in eval mode, on ``device``),
    so later training of the original does not change it. It runs the network only up to
    the deepest requested layer, fuses each tap by a channel sum as soon as it is computed,
    and optionally resizes the fused maps (bilinear, antialiased when shrinking).

    Input images are RGB uint8 (as loaded from disk) and are mapped to CycleGAN's [-1, 1]
    range, then resized to ``image_size`` (bicubic, antialiased; the paper feeds 256 x 256).

    Args:
        generator: A :class:`~ganloc.models.ResnetGenerator` (normally G_AB = ``G_A``).
        layers: Layer names (``"conv1"`` ... ``"uconv3"``, see
            :data:`ganloc.features.PAPER_LAYERS`); the paper's choice is ``("conv3",)``.
        tap: Where each layer is read: ``"conv"`` (default: before instance norm),
            ``"norm"`` (after it) or ``"relu"`` (after the ReLU); see
            :mod:`ganloc.features.fusion` for the measurements behind the default.
        out_size: Size of the returned maps, an int (square), (h, w), or ``None`` for each
            layer's native size. Default 64: the paper's 64 x 64 conv3 map, and the same
            size for every layer so their SSIM scores compare.
        image_size: Network input size, int, (H, W) (multiples of 4) or ``None`` to feed the
            images as they are. Default 256 as in the paper.
        device: ``None``/``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"``...
        batch_size: Images per forward pass.
        channels_last: Run the network in channels-last memory format (results equal up
            to float rounding).
        amp: ``"none"`` (float32, default) or ``"bf16"``: bfloat16 autocast of the
            convolutions (faster on CPUs with AMX / AVX-512 BF16 and on GPUs; fused maps
            then differ from float32 by about 1 %, see benches/README.md). The fused sums
            and the resizing are always float32.
        progress: Show a tqdm bar over batches.
        weights: Optional layer -> (C,) or (C, K) channel weights
            (:func:`ganloc.features.fit_fusion_weights`, beyond the paper): those layers are
            fused as ``sum_c W[c, k] z_c`` of the per-image standardised channels, giving
            (N, h, w) maps for (C,) weights and (N, K, h, w) for (C, K).

    The default call ``FeatureExtractor(G_AB)`` gives the paper's feature: conv3, fused,
    64 x 64, from 256 x 256 inputs.

    Example:
        >>> from ganloc.models import define_G
        >>> from ganloc.features import FeatureExtractor
        >>> import numpy as np
        >>> fx = FeatureExtractor(define_G(ngf=4, n_blocks=1), layers=("conv3",),
        ...                       image_size=32, out_size=None, device="cpu")
        >>> maps = fx.extract(np.zeros((2, 40, 40, 3), np.uint8))
        >>> maps["conv3"].shape, maps["conv3"].dtype
        ((2, 8, 8), dtype('float32'))
    """

    def __init__(
        self,
        generator: ResnetGenerator,
        layers: Sequence[str] = ("conv3",),
        tap: str = DEFAULT_TAP,
        out_size: SizeLike = 64,
        image_size: SizeLike = 256,
        device: Optional[Union[str, torch.device]] = None,
        batch_size: int = 8,
        channels_last: bool = False,
        amp: str = "none",
        progress: bool = False,
        weights: Optional[Mapping[str, Any]] = None,
    ) -> None:
        if not isinstance(generator, ResnetGenerator):
            raise TypeError(
                f"generator: expected a ResnetGenerator, got {type(generator).__name__}"
            )
        if isinstance(layers, str):
            layers = (layers,)
        layers = tuple(layers)
        if not layers:
            raise ParameterError("layers: at least one layer is needed")
        if len(set(layers)) != len(layers):
            raise ParameterError(f"layers: duplicate names in {layers}")
        _check_tap(tap)
        for name in layers:
            tap_index(generator, name, tap)  # validates the name
        if (
            isinstance(batch_size, bool)
            or not isinstance(batch_size, (int, np.integer))
            or batch_size < 1
        ):
            raise ParameterError(f"batch_size: must be an integer >= 1, got {batch_size!r}")
        self.layers: tuple[str, ...] = layers
        self.tap = tap
        self.out_size = _size(out_size, "out_size")
        self.image_size = _size(image_size, "image_size")
        if self.image_size is not None and (self.image_size[0] % 4 or self.image_size[1] % 4):
            raise ParameterError(f"image_size: must be multiples of 4, got {self.image_size}")
        self.device = resolve_device(
            device if not isinstance(device, torch.device) else str(device)
        )
        self.batch_size = int(batch_size)
        self.channels_last = bool(channels_last)
        if amp not in ("none", "bf16"):
            raise ParameterError(f"amp: must be 'none' or 'bf16', got {amp!r}")
        self.amp = amp
        self.progress = bool(progress)
        self.weights: dict[str, torch.Tensor] = {}
        self._squeeze: set[str] = set()
        layer_info = generator.layers()
        for name, w in (weights or {}).items():
            if name not in layers:
                raise ParameterError(f"weights: layer {name!r} is not among layers {layers}")
            t = torch.as_tensor(np.asarray(w, dtype=np.float32))
            if t.ndim == 1:
                self._squeeze.add(name)
                t = t[:, None]
            c = layer_info[name].channels
            check_ndim(t, f"weights[{name!r}]", 2, f"({c}, K)")
            if t.shape[0] != c or t.shape[1] < 1 or not torch.isfinite(t).all():
                raise ShapeError(f"weights[{name!r}]: expected finite ({c},) or ({c}, K) "
                                 f"weights, got shape {tuple(t.shape)}")
            self.weights[name] = t.to(self.device)
        g = copy.deepcopy(generator).to(self.device).eval()
        g.requires_grad_(False)
        if self.channels_last:
            g = g.to(memory_format=torch.channels_last)
        self.generator = g

    @classmethod
    def from_checkpoint(
        cls, path: Union[str, os.PathLike[str]], key: str = "G_A", **kwargs: Any
    ) -> FeatureExtractor:
        """Build from an official ``*_net_G_A.pth`` or a ganloc training checkpoint.

        Args:
            path: The checkpoint file (read with ``weights_only=True``).
            key: Generator inside a training checkpoint (``"G_A"`` = G_AB).
            **kwargs: Passed to the constructor (``layers``, ``tap``, ``device``, ...).
        """
        return cls(load_generator(path, key=key), **kwargs)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ tensors
    def extract_tensor(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """Fused maps of a batch already in network form.

        Args:
            x: (N, 3, H, W) float tensor in [-1, 1] (any device; moved to ``self.device``).
                It is resized to ``image_size`` when that is set.

        Returns:
            Layer -> (N, h, w) float32 tensor on ``self.device`` (``out_size`` when set).
        """
        if not isinstance(x, torch.Tensor) or not x.is_floating_point():
            raise TypeError(
                f"x: expected a floating torch.Tensor, got {type(x).__name__}"
                + (f" of {x.dtype}" if isinstance(x, torch.Tensor) else "")
            )
        check_ndim(x, "x", 4, "(N, 3, H, W)")
        if x.shape[1] != 3:
            raise ShapeError(f"x: expected shape (N, 3, H, W), got {tuple(x.shape)}")
        x = x.to(self.device, torch.float32)
        if self.image_size is not None:
            x = resize_input(x, self.image_size)
        if self.image_size is None and (x.shape[-2] % 4 or x.shape[-1] % 4):
            raise ShapeError(
                f"x: image height and width must be multiples of 4 when "
                f"image_size=None, got {tuple(x.shape[-2:])}"
            )
        if self.channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            if self.amp == "bf16":
                with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16):
                    maps = fused_features(self.generator, x, self.layers, self.tap,
                                          self.weights)
            else:
                maps = fused_features(self.generator, x, self.layers, self.tap, self.weights)
            for k, m in maps.items():
                m = m.float()
                m4 = m if m.ndim == 4 else m[:, None]
                if self.out_size is not None and tuple(m.shape[-2:]) != self.out_size:
                    shrink = m.shape[-2] > self.out_size[0] or m.shape[-1] > self.out_size[1]
                    m4 = F.interpolate(m4, size=self.out_size, mode="bilinear",
                                       align_corners=False, antialias=shrink)
                maps[k] = m4[:, 0] if (m.ndim == 3 or k in self._squeeze) else m4
        return maps

    # ------------------------------------------------------------------ arrays
    def _batch_tensor(self, imgs: list[np.ndarray]) -> torch.Tensor:
        shapes = {im.shape for im in imgs}
        if len(shapes) == 1:
            return to_network_input(np.stack(imgs), self.device)
        if self.image_size is None:
            raise ShapeError(
                f"images: differently sized images {sorted(shapes)[:3]} need an "
                f"image_size to be resized to"
            )
        parts = [
            F.interpolate(
                to_network_input(im[None], self.device),
                size=self.image_size,
                mode="bicubic",
                align_corners=False,
                antialias=True,
            )
            for im in imgs
        ]
        return torch.cat(parts).clamp_(-1.0, 1.0)

    def extract(
        self, images: Union[np.ndarray, Sequence[Any], torch.Tensor]
    ) -> dict[str, np.ndarray]:
        """Fused maps of a set of images.

        Args:
            images: RGB uint8 images as an (N, H, W, 3) array, one (H, W, 3) array, or a
                sequence of (H, W, 3) arrays / image paths (read batch by batch); or an
                (N, 3, H, W) float tensor in [-1, 1].

        Returns:
            Layer -> (N, h, w) float32 array, (h, w) = ``out_size`` when set.

        Raises:
            TypeError: Wrong type or dtype (e.g. float arrays: pass uint8).
            ShapeError: Wrong shape, empty input.
            FileNotFoundError: A path that does not exist.
        """
        if isinstance(images, torch.Tensor):
            check_ndim(images, "images", 4, "(N, 3, H, W)")
            if images.shape[0] == 0:
                raise ShapeError(
                    f"images: expected a non-empty (N, 3, H, W) tensor, got {tuple(images.shape)}"
                )
            chunks: list[Any] = [
                images[i : i + self.batch_size] for i in range(0, images.shape[0], self.batch_size)
            ]
            n = images.shape[0]
            get = None
        else:
            if isinstance(images, np.ndarray):
                check_ndim(images, "images", (3, 4), "(N, H, W, 3)")
                if images.ndim == 3:
                    images = images[None]
            elif isinstance(images, (str, os.PathLike)) or not isinstance(images, Sequence):
                raise TypeError(
                    f"images: expected an array, a sequence of arrays/paths or a "
                    f"tensor, got {type(images).__name__}"
                )
            n = len(images)
            chunks = [images[i : i + self.batch_size] for i in range(0, n, self.batch_size)]
            get = True
        if n == 0:
            raise ShapeError("images: no images given")
        outs: dict[str, list[np.ndarray]] = {k: [] for k in self.layers}
        for ci, chunk in enumerate(
            tqdm(chunks, desc="features", unit="batch", disable=not self.progress)
        ):
            if get is None:
                x = chunk
            else:
                imgs = [
                    as_rgb_uint8(im, f"images[{ci * self.batch_size + j}]")
                    for j, im in enumerate(chunk)
                ]
                x = self._batch_tensor(imgs)
            for k, m in self.extract_tensor(x).items():
                outs[k].append(m.float().cpu().numpy())
        res = {
            k: np.ascontiguousarray(np.concatenate(v), dtype=np.float32) for k, v in outs.items()
        }
        logger.debug("extracted %s for %d images", {k: v.shape for k, v in res.items()}, n)
        return res

    def __repr__(self) -> str:
        g = self.generator
        return (
            f"FeatureExtractor(layers={self.layers}, tap={self.tap!r}, out_size={self.out_size}, "
            f"image_size={self.image_size}, device={self.device}, ngf={g.ngf}, "
            f"n_blocks={g.n_blocks})"
        )
