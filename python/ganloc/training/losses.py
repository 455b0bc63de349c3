"""Adversarial losses of the CycleGAN objective (paper Eq. 2-3)."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from ganloc.exceptions import ParameterError

__all__ = ["GANLoss", "GanMode"]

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
