"""Losses of the CycleGAN objective (paper Eq. 2-3) and the place-contrastive term."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ganloc.exceptions import ParameterError, ShapeError, check_ndim

__all__ = ["GANLoss", "GanMode", "place_contrastive_loss"]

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
