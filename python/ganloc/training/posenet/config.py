"""The configuration of a PoseNet training run: :class:`PoseTrainConfig` and its presets."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Optional

import ganloc.presets as _presets
from ganloc.exceptions import ParameterError, check_fields
from ganloc.models.posenet import PoseNetSpec

__all__ = ["PRESETS", "PoseTrainConfig"]


# ---------------------------------------------------------------------------- config
@dataclass
class PoseTrainConfig:
    """Everything that defines a PoseNet training run.

    Attributes:
        iterations: Total optimizer steps (the paper: at most 15,000).
        batch_size: Images per step (the paper: 75); capped at the training-set size.
        lr: Adam learning rate (the paper: 1e-4, fixed).
        weight_decay: Adam weight decay.
        beta: Eq. 5's orientation weight, in metres per unit quaternion distance.
        loss: ``"fixed"`` (Eq. 5) or ``"learned"`` (homoscedastic s_x, s_q).
        s_x: Initial learned position log-variance (0).
        s_q: Initial learned orientation log-variance (-3).
        aux_weights: Loss weights of (aux1, aux2, main) regressors when ``aux_heads``.
        width: Network width multiplier.
        aux_heads: Use GoogLeNet's two auxiliary regressors during training.
        norm: ``"lrn"``, ``"batch"`` or ``"none"`` (see :class:`PoseNetSpec`).
        dropout: Dropout before the final regressors.
        input_size: Model input size (inputs resized inside the model; paper: 256).
        input_norm: ``"dataset"`` (training-set channel statistics, the default),
            ``"per_image"`` or ``"local"`` (see :class:`PoseNetSpec`).
        checkpoint_every: Write ``last.pt`` every this many steps (and at the end).
        log_every: Loss-log row every this many steps.
        val_every: Validation every this many steps when validation data is given
            (logged only; no model selection).
        seed: Seed of initialisation, sampling and dropout.
        pretrained: Optional path of a torchvision GoogLeNet ``state_dict`` (e.g. the
            ImageNet weights a user has on disk): the network is built in torchvision's
            layout and starts from those convolution weights
            (:func:`ganloc.models.posenet_weights.load_googlenet_weights`); needs
            ``width=1`` and ``norm="batch"``. None: Gaussian initialisation (the paper).
        device: ``None``/``"auto"``, ``"cpu"`` or ``"cuda[:N]"``.
        progress: Show a tqdm progress bar.
    """

    iterations: int = 15_000
    batch_size: int = 75
    lr: float = 1e-4
    weight_decay: float = 0.0
    beta: float = 500.0
    loss: Literal["fixed", "learned"] = "fixed"
    s_x: float = 0.0
    s_q: float = -3.0
    aux_weights: tuple[float, float, float] = (0.3, 0.3, 1.0)
    width: float = 1.0
    aux_heads: bool = True
    norm: Literal["lrn", "batch", "none"] = "lrn"
    dropout: float = 0.5
    input_size: Optional[int] = 256
    input_norm: Literal["dataset", "per_image", "local"] = "dataset"
    checkpoint_every: int = 1000
    log_every: int = 10
    val_every: int = 500
    seed: int = 0
    pretrained: Optional[str] = None
    device: Optional[str] = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.aux_weights = tuple(float(w) for w in self.aux_weights)  # type: ignore[assignment]
        for name in ("iterations", "batch_size", "checkpoint_every", "log_every", "val_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ParameterError(f"{name}: expected a positive int, got {v!r}")
        for name in ("lr", "beta"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ParameterError(f"{name}: expected a positive finite number, got {v!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ParameterError(f"weight_decay: expected >= 0, got {self.weight_decay!r}")
        if self.loss not in ("fixed", "learned"):
            raise ParameterError(f"loss: expected 'fixed' or 'learned', got {self.loss!r}")
        if not (math.isfinite(self.s_x) and math.isfinite(self.s_q)):
            raise ParameterError("s_x, s_q: must be finite")
        if len(self.aux_weights) != 3 or not all(w >= 0 for w in self.aux_weights):
            raise ParameterError(f"aux_weights: expected three non-negative weights, "
                                 f"got {self.aux_weights!r}")
        if self.pretrained is not None:
            if not isinstance(self.pretrained, str) or not self.pretrained:
                raise ParameterError(f"pretrained: expected a file path or None, "
                                     f"got {self.pretrained!r}")
            if self.width != 1.0 or self.norm != "batch":
                raise ParameterError(
                    f"pretrained: a torchvision GoogLeNet state_dict needs the full network "
                    f"with batch norm (width=1, norm='batch'), got width={self.width!r}, "
                    f"norm={self.norm!r}")
            if not Path(self.pretrained).is_file():
                raise ParameterError(f"pretrained: no such file: {self.pretrained}")
        self.spec(in_channels=1)  # validates width/norm/dropout/input_size

    def spec(self, in_channels: int) -> PoseNetSpec:
        """The network architecture this config trains for ``in_channels`` inputs."""
        return PoseNetSpec(in_channels=in_channels, width=self.width, aux_heads=self.aux_heads,
                           norm=self.norm, dropout=self.dropout, input_size=self.input_size,
                           input_norm=self.input_norm,
                           layout="torchvision" if self.pretrained else "inception-v1")

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (checkpoint-safe)."""
        d = dataclasses.asdict(self)
        d["aux_weights"] = list(self.aux_weights)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PoseTrainConfig:
        """Rebuild a config from :meth:`to_dict`; unknown keys are an error."""
        check_fields(cls, d)
        return cls(**dict(d))

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> PoseTrainConfig:
        """A preset of :data:`ganloc.presets.POSENET` with field overrides.

        Presets: ``"paper"``, ``"cpu-demo"``, ``"tiny"``.

        Raises:
            ParameterError: Unknown preset or field.
        """
        return cls.from_dict({**_presets.get("posenet", name), **overrides})


#: Named presets (field values on top of the dataclass defaults): :data:`ganloc.presets.POSENET`.
PRESETS = _presets.POSENET
