"""Start a :class:`~ganloc.models.posenet.PoseNet` from a torchvision GoogLeNet ``state_dict``.

PoseNet (Kendall et al. 2015) starts from GoogLeNet trained on ImageNet; the paper's
PoseNet baselines do too. ganloc downloads nothing, so a user who has those weights on
disk (``torchvision.models.googlenet(weights="IMAGENET1K_V1").state_dict()`` saved with
``torch.save``) points ganloc at the file: ``--set pose.pretrained=PATH`` or
``PoseTrainConfig(pretrained=PATH, width=1, norm="batch")``.

The network must be built in torchvision's layout (``PoseNetSpec(layout="torchvision",
norm="batch", width=1)``): torchvision's GoogLeNet differs from the original in three
places (3x3 instead of 5x5 convolutions in the third inception branch, a 2x2 max pool
after inception 4e, batch norm with eps 1e-3 after every convolution).

What is loaded: every convolution and batch norm of the trunk (conv1-conv3, inception
3a-5b) and of the auxiliary heads (``aux1/aux2.conv`` and their first fully connected
layer ``fc1``) when the network has them. The ImageNet classifiers (``fc``,
``aux*.fc2``) have no counterpart and are ignored; PoseNet's regressors keep their
Gaussian initialisation. A network with ``in_channels != 3`` (fused feature maps) gets
conv1's RGB filters summed over colour and spread evenly over its channels, so a map
repeated in every channel responds as a gray image would.

Inputs: torchvision's ImageNet weights expect images standardised with ImageNet's channel
statistics; PoseNet standardises with the training set's own (``input_norm="dataset"``) —
the same scale (zero mean, unit variance per channel), not the same numbers, which is
what fine-tuning from an initialisation needs.

The file is read with ``torch.load(..., weights_only=True)``; a missing or mis-shaped
tensor raises :class:`~ganloc.exceptions.CheckpointError` naming the tensor and the shape
expected, before anything in the network is changed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Union

import torch

from ganloc._logging import logger
from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.models.posenet import PoseNet

__all__ = ["googlenet_key_map", "load_googlenet_weights"]

_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_BLOCKS = {"3a": "inc3.0", "3b": "inc3.1", "4a": "inc4a", "4b": "inc4bcd.0",
           "4c": "inc4bcd.1", "4d": "inc4bcd.2", "4e": "inc4e.0", "5a": "inc5.0",
           "5b": "inc5.1"}
# inception branch: ours -> torchvision
_BRANCHES = {"b1": "branch1", "b3.0": "branch2.0", "b3.1": "branch2.1", "b5.0": "branch3.0",
             "b5.1": "branch3.1", "bp.1": "branch4.1"}


def googlenet_key_map(net: PoseNet) -> dict[str, str]:
    """PoseNet parameter/buffer name -> torchvision GoogLeNet ``state_dict`` key.

    Args:
        net: A PoseNet in torchvision's layout (``spec.layout == "torchvision"``).

    Returns:
        One entry per loaded tensor (see the module docstring for what is loaded).

    Raises:
        ParameterError: ``net`` is not in torchvision's layout.
    """
    if net.spec.layout != "torchvision" or net.spec.width != 1.0:
        raise ParameterError(f"net: a torchvision GoogLeNet state_dict needs "
                             f"PoseNetSpec(layout='torchvision', norm='batch', width=1), got "
                             f"layout={net.spec.layout!r}, width={net.spec.width!r}")
    convs = {"stem.0": "conv1", "stem.3": "conv2", "stem.4": "conv3"}
    for block, ours in _BLOCKS.items():
        for b_ours, b_tv in _BRANCHES.items():
            convs[f"{ours}.{b_ours}"] = f"inception{block}.{b_tv}"
    out: dict[str, str] = {}
    for head in ("aux1", "aux2"):
        if getattr(net, head) is not None:
            convs[f"{head}.pool.1"] = f"{head}.conv"
            out[f"{head}.fc.weight"] = f"{head}.fc1.weight"
            out[f"{head}.fc.bias"] = f"{head}.fc1.bias"
    for ours, tv in convs.items():  # _ConvReLU(conv, bn, relu) <-> BasicConv2d(conv, bn)
        out[f"{ours}.0.weight"] = f"{tv}.conv.weight"
        for name in _BN:
            out[f"{ours}.1.{name}"] = f"{tv}.bn.{name}"
    return out


def _state_dict(obj: Any, path: str) -> dict[str, torch.Tensor]:
    if isinstance(obj, Mapping):
        for wrapper in ("state_dict", "model"):
            if wrapper in obj and isinstance(obj[wrapper], Mapping):
                obj = obj[wrapper]
                break
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{path}: not a state_dict (expected a mapping of tensor names "
                              f"to tensors)")
    sd: dict[str, torch.Tensor] = {}
    for k, v in obj.items():
        if isinstance(k, str) and isinstance(v, torch.Tensor):
            sd[k[len("module."):] if k.startswith("module.") else k] = v
    return sd


def load_googlenet_weights(net: PoseNet, source: Union[str, Path, Mapping[str, Any]]
                           ) -> list[str]:
    """Copy a torchvision GoogLeNet's weights into ``net`` (in place).

    Args:
        net: A PoseNet built with ``PoseNetSpec(layout="torchvision", norm="batch",
            width=1)``, any ``in_channels``.
        source: A file saved with ``torch.save(googlenet.state_dict(), path)`` (plain, or
            wrapped as ``{"state_dict": ...}`` / ``{"model": ...}``, ``module.`` prefixes
            allowed), or such a mapping.

    Returns:
        The PoseNet names that were loaded.

    Raises:
        ParameterError: ``net`` is not in torchvision's layout.
        CheckpointError: The file cannot be read, is not a state_dict, or lacks a tensor
            or has one of another shape (the message names it and the shape expected);
            ``net`` is then unchanged.
    """
    keys = googlenet_key_map(net)
    name = str(source) if not isinstance(source, Mapping) else "pretrained state_dict"
    if isinstance(source, Mapping):
        obj: Any = source
    else:
        try:
            obj = torch.load(str(source), map_location="cpu", weights_only=True)
        except FileNotFoundError:
            raise CheckpointError(f"{source}: no such file") from None
        except Exception as e:  # truncated / not a torch file / disallowed objects
            raise CheckpointError(f"{source}: cannot be read as a torch state_dict "
                                  f"({type(e).__name__}: {e})") from None
    sd = _state_dict(obj, name)
    own = dict(net.state_dict())
    staged: dict[str, torch.Tensor] = {}
    for ours, tv in keys.items():
        want = own[ours]
        if tv not in sd:
            raise CheckpointError(f"{name}: missing tensor {tv!r} (expected shape "
                                  f"{tuple(want.shape)}); is this torchvision's GoogLeNet?")
        t = sd[tv]
        if ours == "stem.0.0.weight" and t.ndim == 4 and t.shape[1] == 3 \
                and want.shape[1] != 3:
            c = want.shape[1]  # RGB filters -> c channels, same response to a gray input
            t = t.sum(dim=1, keepdim=True).div(c).expand(-1, c, -1, -1)
        if tuple(t.shape) != tuple(want.shape):
            raise CheckpointError(f"{name}: tensor {tv!r} has shape {tuple(t.shape)}, "
                                  f"expected {tuple(want.shape)} (PoseNet {ours!r})")
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise CheckpointError(f"{name}: tensor {tv!r} contains non-finite values")
        staged[ours] = t.to(want.dtype)
    with torch.no_grad():
        for ours, t in staged.items():
            own[ours].copy_(t)
    ignored = sorted(set(sd) - set(keys.values()))
    logger.info("pretrained GoogLeNet: %d tensors loaded from %s, %d ignored (%s)",
                len(staged), name, len(ignored), ", ".join(ignored[:6])
                + (" ..." if len(ignored) > 6 else ""))
    return list(staged)

