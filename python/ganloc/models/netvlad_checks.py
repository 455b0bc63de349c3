"""The checks every NetVLAD weights reader applies, and the one place the model is built.

Shared by the readers of :mod:`ganloc.models.netvlad_weights` (PyTorch and ganloc files)
and :mod:`ganloc.models.netvlad_matlab`: the VGG16 layout (:func:`vgg16_conv_indices`,
:func:`vgg16_shapes`), one tensor (:func:`expect_weights`), the sizes a file declares
(:func:`check_clusters`, :func:`check_whiten`, :func:`netvlad_spec`), and
:func:`build_model`, which allocates the model only after every check. Every failure is a
:class:`~ganloc.utils.checkpoint.CheckpointError` naming the file and the tensor.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, Optional, Union

import numpy as np
import torch

from ganloc.exceptions import ParameterError
from ganloc.models.netvlad import (
    MAX_CLUSTERS,
    MAX_WHITEN_DIM,
    MAX_WIDTH,
    VGG16_CFG,
    NetVLADModel,
    NetVLADSpec,
)
from ganloc.utils.checkpoint import CheckpointError, check_finite_tensors

__all__ = [
    "PathLike",
    "build_model",
    "check_clusters",
    "check_whiten",
    "expect_weights",
    "netvlad_spec",
    "vgg16_conv_indices",
    "vgg16_shapes",
]

PathLike = Union[str, "os.PathLike[str]"]


def vgg16_conv_indices() -> list[int]:
    """Indices of VGG16's 13 convolutions in ``torchvision.models.vgg16().features``."""
    out, i = [], 0
    for v in VGG16_CFG:
        if v == "M":
            i += 1
        else:
            out.append(i)
            i += 2  # conv + ReLU
    return out


def vgg16_shapes(out0: int, where: str, tensor: str) -> list[tuple[int, int]]:
    """(in, out) channels of VGG16's 13 convolutions scaled to ``out0`` channels in conv1_1.

    Raises:
        CheckpointError: ``out0`` (read from ``tensor`` of the file ``where``) is 0 or above
            64 * :data:`~ganloc.models.netvlad.MAX_WIDTH`.
    """
    if not 1 <= out0 <= 64 * MAX_WIDTH:
        raise CheckpointError(f"{where}: {tensor}: {out0} output channels in conv1_1; expected "
                              f"1..={int(64 * MAX_WIDTH)} (64 for VGG16)")
    spec = NetVLADSpec(backbone="vgg16", width=out0 / 64.0)
    chans = [max(1, int(round(v * spec.width))) for v in VGG16_CFG if not isinstance(v, str)]
    return list(zip([3, *chans[:-1]], chans))


def expect_weights(arr: Any, shape: Sequence[int], where: str, what: str) -> np.ndarray:
    """``arr`` as a float32 array of exactly ``shape``, else a CheckpointError naming it.

    The dtype and shape are checked before anything is copied; weights must be real
    floating-point numbers (not complex, bool or integer).
    """
    if isinstance(arr, torch.Tensor):
        dtype: Any = arr.dtype
        ok = arr.is_floating_point()
    else:
        try:
            arr = np.asarray(arr)
        except Exception as e:  # pragma: no cover - objects numpy cannot convert
            raise CheckpointError(f"{where}: {what}: not an array ({e})") from e
        dtype, ok = arr.dtype, arr.dtype.kind == "f"
    if not ok:
        raise CheckpointError(f"{where}: {what}: expected floating-point weights of shape "
                              f"{tuple(shape)}, got dtype {dtype}")
    if tuple(arr.shape) != tuple(shape):
        raise CheckpointError(f"{where}: {what}: expected shape {tuple(shape)}, got "
                              f"{tuple(arr.shape)}")
    a = (arr.detach().cpu().float().numpy() if isinstance(arr, torch.Tensor)
         else arr.astype(np.float32))
    if not np.isfinite(a).all():
        raise CheckpointError(f"{where}: {what}: holds NaN/Inf values: corrupted weights")
    return a


def netvlad_spec(where: str, **kw: Any) -> NetVLADSpec:
    """``NetVLADSpec(**kw)`` of the network in the file ``where``; a CheckpointError naming it."""
    try:
        return NetVLADSpec(**kw)
    except (ParameterError, TypeError) as e:
        raise CheckpointError(f"{where}: the network it holds is not a valid NetVLAD: "
                              f"{e}") from e


def check_clusters(k: int, where: str, tensor: str) -> None:
    """K = ``k`` clusters (read from ``tensor`` of ``where``) within :data:`MAX_CLUSTERS`."""
    if not 1 <= k <= MAX_CLUSTERS:
        raise CheckpointError(f"{where}: {tensor}: K = {k} clusters; expected 1..={MAX_CLUSTERS}")


def check_whiten(dim: int, where: str, tensor: str) -> None:
    """A whitening to ``dim`` dimensions within :data:`MAX_WHITEN_DIM`."""
    if not 1 <= dim <= MAX_WHITEN_DIM:
        raise CheckpointError(f"{where}: {tensor}: a whitening to {dim} dimensions; expected "
                              f"1..={MAX_WHITEN_DIM}")


def build_model(spec: NetVLADSpec, state: dict[str, torch.Tensor], where: str,
                clusters: Optional[int], whiten_dim: Optional[int]) -> NetVLADModel:
    """Check the stated K / output dimension and every tensor's shape, then build and load.

    The model is allocated only after every check, and ``state`` is loaded strictly.
    """
    if clusters is not None and clusters != spec.clusters:
        raise CheckpointError(f"{where}: the NetVLAD layer has K = {spec.clusters} clusters, "
                              f"expected {clusters}")
    if whiten_dim is not None and whiten_dim != spec.output_dim:
        raise CheckpointError(f"{where}: the descriptor has {spec.output_dim} dimensions"
                              f"{' (whitened)' if spec.whiten_dim else ' (no whitening layer)'}"
                              f", expected {whiten_dim}")
    check_finite_tensors(state, where)
    want = spec.parameter_shapes()
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    if missing or extra:  # pragma: no cover - the format readers fill every tensor
        raise CheckpointError(f"{where}: tensors missing {missing} / unexpected {extra}")
    for k, shape in want.items():
        if tuple(state[k].shape) != shape:  # pragma: no cover - checked by readers
            raise CheckpointError(f"{where}: {k}: expected shape {shape}, got "
                                  f"{tuple(state[k].shape)}")
    model = NetVLADModel(spec)  # only now: every size is bounded and every shape checked
    model.load_state_dict(state, strict=True)
    return model.eval()
