"""Losses of the CycleGAN objective (paper Eq. 2-3) and the two encoder terms beyond it.

:class:`GANLoss` is the adversarial loss of Eq. 2; the cycle and identity terms are plain L1
(in the trainer's step). The two terms beyond the paper act on G_AB's encoder, the one the
fused features are read from: :func:`feature_consistency_loss` (``lambda_feature``) and
:func:`encoder_place_loss` (``lambda_place``, over :func:`place_contrastive_loss`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ganloc.exceptions import ParameterError, ShapeError, check_ndim
from ganloc.models.cyclegan import ResnetGenerator

__all__ = [
    "GANLoss",
    "GanMode",
    "encoder_activations",
    "encoder_place_loss",
    "feature_consistency_loss",
    "feature_indices",
    "place_contrastive_loss",
]

GanMode = Literal["lsgan", "vanilla"]


class GANLoss(nn.Module):
    """Adversarial loss against a constant real/fake target on every patch logit.

    * ``"lsgan"`` (default): least squares, ``mean((D(x) - target)^2)`` (Mao et al.; the
      loss CycleGAN trains with).
    * ``"vanilla"``: the log loss of the paper's Eq. 2, as binary cross-entropy with logits
      (the generator uses the non-saturating form: target "real" for its fakes).

    Args:
        mode: ``"lsgan"`` or ``"vanilla"``.
        real_label: Target for real images.
        fake_label: Target for fake images.

    Shape:
        prediction: any shape (patch logits, e.g. (N, 1, 30, 30)) -> scalar.
    """

    def __init__(
        self, mode: str = "lsgan", real_label: float = 1.0, fake_label: float = 0.0
    ) -> None:
        super().__init__()
        if mode not in ("lsgan", "vanilla"):
            raise ParameterError(f"gan_mode: must be 'lsgan' or 'vanilla', got {mode!r}")
        self.mode = mode
        self.real_label = float(real_label)
        self.fake_label = float(fake_label)

    def forward(self, prediction: torch.Tensor, target_is_real: bool) -> torch.Tensor:
        """The loss of ``prediction`` against the real (True) or fake (False) target."""
        prediction = prediction.float()
        target = torch.full_like(prediction, self.real_label if target_is_real else self.fake_label)
        if self.mode == "lsgan":
            return F.mse_loss(prediction, target)
        return F.binary_cross_entropy_with_logits(prediction, target)


def place_contrastive_loss(
    feats_a: torch.Tensor, feats_b: torch.Tensor, temperature: float = 0.1
) -> torch.Tensor:
    """Symmetric InfoNCE between two views of the same K places (beyond the paper).

    Row ``i`` of ``feats_a`` and of ``feats_b`` are encoder activations of place ``i`` under
    two different conditions. Each activation tensor is instance-normalised (every channel
    standardised over its own spatial positions, so scaling the activations cannot lower
    the loss), flattened and scaled to unit length; with ``s_ij`` the cosine similarity of
    ``a_i`` and ``b_j``, the loss is the mean of the cross-entropies of picking the right
    partner among the K in both directions::

        L = (CE(softmax_j(s_ij / t), i) + CE(softmax_i(s_ij / t), j)) / 2

    The positions stay in the descriptor: SSIM compares maps place by place in the image,
    so the term asks the same spatial layout to survive a change of condition.

    Args:
        feats_a: (K, C, h, w) activations of K places (K >= 2).
        feats_b: (K, C, h, w) activations of the same places under other conditions.
        temperature: Softmax temperature t > 0.

    Returns:
        The scalar loss (float32); ``log K`` for features that tell no place apart.

    Raises:
        ShapeError: ``feats_a`` and ``feats_b`` differ in shape, are not 4-D or K < 2.
        ParameterError: ``temperature`` not finite and > 0.
    """
    check_ndim(feats_a, "feats_a", 4, "(K, C, h, w)")
    if feats_a.shape != feats_b.shape or feats_a.shape[0] < 2:
        raise ShapeError(
            "feats_a, feats_b: expected two (K, C, h, w) tensors of the same shape with "
            f"K >= 2, got {tuple(feats_a.shape)} and {tuple(feats_b.shape)}"
        )
    if not (0 < temperature < float("inf")):
        raise ParameterError(f"temperature: must be finite and > 0, got {temperature}")
    k = feats_a.shape[0]
    z = F.instance_norm(torch.cat([feats_a, feats_b]).float()).flatten(1)
    z = F.normalize(z, dim=1)
    logits = z[:k] @ z[k:].T / temperature
    target = torch.arange(k, device=logits.device)
    return 0.5 * (F.cross_entropy(logits, target) + F.cross_entropy(logits.T, target))


def encoder_activations(gen: ResnetGenerator, x: torch.Tensor,
                        indices: Sequence[int]) -> list[torch.Tensor]:
    """Outputs of ``gen.model[i]`` for each ``i`` in ``indices`` (ascending), one pass."""
    out: list[torch.Tensor] = []
    want = set(indices)
    for i, module in enumerate(gen.model):
        x = module(x)
        if i in want:
            out.append(x)
            if len(out) == len(want):
                break
    return out


def feature_indices(gen: ResnetGenerator, last_layer: str) -> list[int]:
    """Module indices of the encoder convolutions conv1 .. ``last_layer`` in ``gen.model``."""
    layers = gen.layers()
    names = list(layers)
    last = names.index(last_layer)
    return [layers[n].conv for n in names[: last + 1]]


def feature_consistency_loss(gen: ResnetGenerator, real_a: torch.Tensor, fake_b: torch.Tensor,
                             real_b: torch.Tensor, fake_a: torch.Tensor,
                             last_layer: str) -> torch.Tensor:
    """Encoder-feature consistency of G_AB across its own translations (beyond the paper).

    The fused features come from G_AB's encoder for every condition, so the encoder
    should describe a place the same way whatever its appearance. Each image and its
    translation into the other domain (same place, other appearance; the translation
    detached, so the generators are not pushed towards the identity) are encoded by
    ``gen`` (G_AB), and the mean L1 distance between their instance-normalised activations
    (each channel standardised per image, so shrinking the activations cannot lower
    the loss) is averaged over the encoder layers conv1 .. ``last_layer``::

        L_feat = mean_l ( |z_l(a) - z_l(G_AB(a))|_1 + |z_l(b) - z_l(G_BA(b))|_1 )

    Args:
        gen: G_AB.
        real_a: (N, 3, S, S) domain-A images in [-1, 1].
        fake_b: (N, 3, S, S) their translations G_AB(real_a).
        real_b: (N, 3, S, S) domain-B images.
        fake_a: (N, 3, S, S) their translations G_BA(real_b).
        last_layer: The deepest encoder layer of the term (``config.feature_layer``).

    Returns:
        The unweighted loss (a scalar tensor).
    """
    idx = feature_indices(gen, last_layer)
    pairs = ((real_a, fake_b.detach()), (real_b, fake_a.detach()))
    total = torch.zeros((), device=real_a.device)
    for x, y in pairs:
        fx = encoder_activations(gen, torch.cat([x, y]), idx)
        for f in fx:
            z = F.instance_norm(f.float())
            total = total + F.l1_loss(z[: len(x)], z[len(x):])
    return total / len(idx)


def encoder_place_loss(gen: ResnetGenerator, views: torch.Tensor, layers: Sequence[str],
                       temperature: float) -> torch.Tensor:
    """The place-contrastive term on ``gen``'s encoder (beyond the paper; unweighted).

    ``views`` holds two views of K places, place ``i`` at rows ``i`` and ``K + i`` (each
    under a different condition); ``gen`` (G_AB) encodes them, and
    :func:`place_contrastive_loss` asks each view to pick its own place's other view among
    the K, averaged over the encoder ``layers``.

    Args:
        gen: G_AB.
        views: (2K, 3, H, W) network inputs in [-1, 1].
        layers: Names of encoder layers (``config.resolved_place_layers``).
        temperature: The softmax temperature.

    Returns:
        The scalar loss; ``log K`` when the encoder tells no place apart.
    """
    named = gen.layers()
    idx = sorted(named[n].conv for n in layers)
    acts = encoder_activations(gen, views, idx)
    k = views.shape[0] // 2
    total = torch.zeros((), device=views.device)
    for f in acts:
        total = total + place_contrastive_loss(f[:k], f[k:], temperature)
    return total / len(acts)
