"""Configuration of multi-condition CycleGAN training, with named presets."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import ganloc.presets as _presets
from ganloc.exceptions import ParameterError

__all__ = ["PRESETS", "CycleGANConfig"]

_PREPROCESS = ("resize_and_crop", "resize", "crop", "none")


def _is_encoder_layer(name: Any, n_blocks: int) -> bool:
    """Whether ``name`` is conv1, conv2, conv3 or res1 .. res<n_blocks>."""
    return isinstance(name, str) and (
        name in ("conv1", "conv2", "conv3")
        or (name.startswith("res") and name[3:].isdigit() and 1 <= int(name[3:]) <= n_blocks)
    )


@dataclass
class CycleGANConfig:
    """Every setting of a CycleGAN training run (saved as JSON in the run directory).

    Defaults are the paper's (section IV-B): least-squares GAN loss, cycle weight
    omega = 20, no identity loss, pool of 50, Adam (lr 2e-4, betas (0.9, 0.999),
    eps 1e-10) at a fixed learning rate, batch 1, 256 x 256 crops (resize to 286, random
    crop, random flip), ~45k iterations; ``amp="auto"`` uses bfloat16 autocast where the CPU
    has native bf16 (2-3x faster, losses unchanged within seed-to-seed spread). Use
    :meth:`from_preset` for ``"paper"``, ``"cyclegan"`` (the official implementation's
    defaults), ``"cpu-demo"`` (the demo's network), ``"cpu"`` (a small model that trains on
    a laptop CPU in minutes) and ``"tiny"`` (unit tests); :mod:`ganloc.presets` lists them.

    Attributes:
        image_size: Training crop side (multiple of 4).
        load_size: Side images are resized to before cropping (``resize_and_crop``).
        preprocess: ``"resize_and_crop"`` (resize to ``load_size``, random ``image_size``
            crop), ``"resize"`` (straight to ``image_size``), ``"crop"`` (random crop of the
            original), ``"none"`` (as is; sides must be multiples of 4).
        flip: Random horizontal flips.
        balanced: Domain A sampling: each of the M conditions equally often (in every block
            of M picks each condition appears once), whatever their sizes. ``False``:
            uniform over the union of A's images.
        ngf: Generator width (64 in the paper).
        ndf: Discriminator width (64).
        n_blocks: Residual blocks of the generator (9).
        n_layers_D: Stride-2 layers of the PatchGAN discriminator (3 = 70 x 70 PatchGAN).
        init_gain: Std of the N(0, gain) weight init.
        gan_mode: ``"lsgan"`` (least squares) or ``"vanilla"`` (the log loss of Eq. 2).
        lambda_gan: Weight of the generators' adversarial terms in Eq. 3 (1 in the paper;
            0 with ``lambda_cycle = 0`` leaves only the extra terms, e.g. an encoder
            trained by the place term alone: the study's control, not a CycleGAN).
        lambda_cycle: Cycle-consistency weight omega of Eq. 3 (paper: 20; CycleGAN: 10).
        lambda_identity: Absolute weight of the L1 identity loss ``|G_AB(b) - b| +
            |G_BA(a) - a|`` (paper: 0; CycleGAN's default is 0.5 x lambda = 5).
        lambda_feature: Weight of the encoder-feature consistency loss (beyond the paper;
            0 = off, the paper): G_AB's encoder must give the same instance-normalised
            activations, at every layer from conv1 to ``feature_layer``, for an image and
            for its translation into the other domain
            (:func:`ganloc.training.losses.feature_consistency_loss`).
        feature_layer: Deepest encoder layer of that loss (``"conv1"`` .. ``"conv3"`` or
            ``"res<k>"``).
        lambda_place: Weight of the place-contrastive term (beyond the paper; 0 = off, the
            paper): on pairs of real images of the same place under two conditions (the
            trainer's ``places``), G_AB's encoder must tell each place from the other places
            of the batch (:func:`ganloc.training.losses.place_contrastive_loss`, averaged
            over ``place_layers``). The route's place labels are the supervision.
        place_batch: Places per iteration of that term (K >= 2; the other K - 1 are each
            place's negatives).
        place_temperature: Softmax temperature of that term.
        place_layers: Encoder layers of that term (``None``: conv1, conv2, conv3 and the
            last residual block; all at the ``conv`` tap, before instance norm).
        place_size: ``[H, W]`` network input of that term, the size the feature extractor
            feeds (``None``: the images as given; sides must be multiples of 4).
        place_jitter: Probability that a view of that term is replaced by a photometric
            copy of itself (beyond the paper; 0 = off): the term then also asks for
            invariance to gamma, brightness, contrast, colour balance, blur and sensor
            noise, appearance changes the training conditions may not show
            (:meth:`ganloc.training.sampling.PlaceSampler.batch`).
        pool_size: Image-pool capacity (50).
        lr: Adam learning rate.
        beta1: Adam beta1.
        beta2: Adam beta2.
        eps: Adam epsilon.
        lr_policy: ``"constant"`` or ``"linear"`` (constant for ``n_iters``, then linearly
            to 0 over ``n_iters_decay``; the multiplier at iteration t is
            ``1 - max(0, t - n_iters) / (n_iters_decay + 1)``, CycleGAN's rule per iteration
            instead of per epoch).
        n_iters: Iterations at the initial learning rate.
        n_iters_decay: Further iterations of linear decay (``lr_policy="linear"``).
        batch_size: Images per domain per iteration (1).
        seed: Seed of the weights, the sampling, the augmentation and the pool.
        device: ``None``/``"auto"`` = CUDA when present, else CPU.
        threads: torch intra-op threads on CPU (``None``: leave torch's default).
        channels_last: Channels-last memory format (oneDNN convolutions on CPU, tensor
            cores on CUDA).
        amp: ``"none"`` (float32), ``"bf16"`` (bfloat16 autocast of the networks' forward
            passes; losses, weights and optimiser states stay float32) or ``"auto"``
            (bf16 on CPUs with native bf16 arithmetic - AMX or AVX-512 BF16 - where it
            halves the iteration time without measurably changing the losses, see
            benches/README.md; float32 elsewhere, CUDA included).
        checkpoint_every: Write ``checkpoints/latest.pt`` every this many iterations (and at
            the end); 0 = only at the end.
        keep_every: Also keep ``checkpoints/iter_<n>.pt`` every this many iterations
            (0 = never).
        sample_every: Write the G_AB / G_BA translation grid every this many iterations
            (0 = only at the end).
        plot_every: Redraw the loss curve every this many iterations (0 = only at the end).
        n_samples: Images per domain in the translation grid.
        preset: The preset the config came from (informational).
    """

    image_size: int = 256
    load_size: int = 286
    preprocess: str = "resize_and_crop"
    flip: bool = True
    balanced: bool = True
    ngf: int = 64
    ndf: int = 64
    n_blocks: int = 9
    n_layers_D: int = 3
    init_gain: float = 0.02
    gan_mode: str = "lsgan"
    lambda_gan: float = 1.0
    lambda_cycle: float = 20.0
    lambda_identity: float = 0.0
    lambda_feature: float = 0.0
    feature_layer: str = "conv3"
    lambda_place: float = 0.0
    place_batch: int = 16
    place_temperature: float = 0.1
    place_layers: Optional[list[str]] = None
    place_size: Optional[list[int]] = None
    place_jitter: float = 0.0
    pool_size: int = 50
    lr: float = 2e-4
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-10
    lr_policy: str = "constant"
    n_iters: int = 45_000
    n_iters_decay: int = 0
    batch_size: int = 1
    seed: int = 0
    device: Optional[str] = None
    threads: Optional[int] = None
    channels_last: bool = False
    amp: str = "auto"
    checkpoint_every: int = 1000
    keep_every: int = 0
    sample_every: int = 1000
    plot_every: int = 1000
    n_samples: int = 3
    preset: str = "custom"

    def __post_init__(self) -> None:
        self.validate()

    @property
    def resolved_place_layers(self) -> list[str]:
        """``place_layers``, or its default: conv1, conv2, conv3 and the last residual block."""
        if self.place_layers is not None:
            return list(self.place_layers)
        return ["conv1", "conv2", "conv3"] + ([f"res{self.n_blocks}"] if self.n_blocks else [])

    @property
    def total_iters(self) -> int:
        """``n_iters + n_iters_decay`` for the linear policy, else ``n_iters``."""
        return self.n_iters + (self.n_iters_decay if self.lr_policy == "linear" else 0)

    def lr_multiplier(self, iteration: int) -> float:
        """Learning-rate factor used for the update of (0-based) ``iteration``."""
        if self.lr_policy == "constant":
            return 1.0
        return 1.0 - max(0, iteration - self.n_iters) / float(self.n_iters_decay + 1)

    def validate(self) -> None:
        """Check every field; raise TypeError / ParameterError naming the bad one."""
        ints = {
            "image_size": 4,
            "load_size": 1,
            "ngf": 1,
            "ndf": 1,
            "n_blocks": 0,
            "n_layers_D": 1,
            "pool_size": 0,
            "n_iters": 0,
            "n_iters_decay": 0,
            "batch_size": 1,
            "seed": 0,
            "checkpoint_every": 0,
            "keep_every": 0,
            "sample_every": 0,
            "plot_every": 0,
            "n_samples": 1,
            "place_batch": 2,
        }
        # sizes beyond these ask the allocator for terabytes (ngf 64 and 256 px in the paper)
        maxima = {"image_size": 4096, "load_size": 4096, "ngf": 1024, "ndf": 1024,
                  "n_blocks": 64, "n_layers_D": 8}
        for name, lo in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise TypeError(f"{name}: expected an int, got {type(v).__name__}")
            if v < lo:
                raise ParameterError(f"{name}: must be >= {lo}, got {v}")
            if name in maxima and v > maxima[name]:
                raise ParameterError(f"{name}: must be <= {maxima[name]}, got {v}")
        for name in ("init_gain", "lambda_gan", "lambda_cycle", "lambda_identity",
                     "lambda_feature", "lambda_place", "place_temperature", "place_jitter",
                     "lr", "beta1", "beta2", "eps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise TypeError(f"{name}: expected a number, got {type(v).__name__}")
            if not (v == v) or v in (float("inf"), float("-inf")) or v < 0:
                raise ParameterError(f"{name}: must be finite and >= 0, got {v}")
        if self.lr <= 0 or self.eps <= 0 or self.init_gain <= 0:
            raise ParameterError("lr, eps and init_gain must be > 0")
        if self.place_jitter > 1:
            raise ParameterError(f"place_jitter: must lie in [0, 1], got {self.place_jitter}")
        if self.place_temperature <= 0:
            raise ParameterError(
                f"place_temperature: must be > 0, got {self.place_temperature}"
            )
        if not (0 <= self.beta1 < 1 and 0 <= self.beta2 < 1):
            raise ParameterError(
                f"beta1, beta2: must lie in [0, 1), got {self.beta1}, {self.beta2}"
            )
        for name in ("flip", "balanced", "channels_last"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(
                    f"{name}: expected a bool, got {type(getattr(self, name)).__name__}"
                )
        choices = {
            "preprocess": _PREPROCESS,
            "gan_mode": ("lsgan", "vanilla"),
            "lr_policy": ("constant", "linear"),
            "amp": ("none", "bf16", "auto"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ParameterError(
                    f"{name}: must be one of {allowed}, got {getattr(self, name)!r}"
                )
        fl = self.feature_layer
        if not _is_encoder_layer(fl, self.n_blocks):
            raise ParameterError(f"feature_layer: must be conv1, conv2, conv3 or res1..res"
                                 f"{self.n_blocks}, got {fl!r}")
        if self.place_layers is not None:
            if not isinstance(self.place_layers, (list, tuple)) or not self.place_layers:
                raise ParameterError(
                    f"place_layers: expected a non-empty list of layer names or None, got "
                    f"{self.place_layers!r}"
                )
            for ly in self.place_layers:
                if not _is_encoder_layer(ly, self.n_blocks):
                    raise ParameterError(
                        f"place_layers: {ly!r} is not an encoder layer (conv1, conv2, conv3 "
                        f"or res1..res{self.n_blocks})"
                    )
            self.place_layers = list(self.place_layers)
        if self.place_size is not None:
            ps = self.place_size
            if (not isinstance(ps, (list, tuple)) or len(ps) != 2
                    or any(isinstance(v, bool) or not isinstance(v, int) or v < 4 or v % 4
                           for v in ps)):
                raise ParameterError(
                    f"place_size: expected [H, W], positive multiples of 4, or None, got {ps!r}"
                )
            self.place_size = [int(v) for v in ps]
        if self.image_size % 4:
            raise ParameterError(f"image_size: must be a multiple of 4, got {self.image_size}")
        if self.preprocess == "resize_and_crop" and self.load_size < self.image_size:
            raise ParameterError(
                f"load_size: must be >= image_size ({self.image_size}) for "
                f"resize_and_crop, got {self.load_size}"
            )
        if self.threads is not None and (
            isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 1
        ):
            raise ParameterError(f"threads: must be an integer >= 1 or None, got {self.threads!r}")
        if self.device is not None and not isinstance(self.device, str):
            raise TypeError(f"device: expected a str or None, got {type(self.device).__name__}")
        if self.total_iters < 1:
            raise ParameterError("n_iters (+ n_iters_decay): at least one iteration is needed")

    # --------------------------------------------------------------- (de)serialise
    def to_dict(self) -> dict[str, Any]:
        """All fields as a JSON-serialisable dict."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def to_json(self) -> str:
        """Pretty JSON of :meth:`to_dict`."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> CycleGANConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ParameterError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ParameterError(
                f"unknown CycleGAN config keys: {unknown}; valid keys: {sorted(names)}"
            )
        return cls(**dict(d))

    @classmethod
    def from_preset(cls, name: str = "paper", **overrides: Any) -> CycleGANConfig:
        """A preset of :data:`ganloc.presets.CYCLEGAN` with field overrides.

        Presets: ``"paper"``, ``"cyclegan"``, ``"cpu-demo"``, ``"cpu"``, ``"tiny"``.

        Raises:
            ParameterError: Unknown preset or key.
        """
        values = {**_presets.get("cyclegan", name), "preset": name, **overrides}
        return cls.from_dict(values)

    def replace(self, **changes: Any) -> CycleGANConfig:
        """A copy with ``changes`` applied (validated)."""
        return self.from_dict({**self.to_dict(), **changes})


#: Named presets (field values on top of the dataclass defaults): :data:`ganloc.presets.CYCLEGAN`.
PRESETS = _presets.CYCLEGAN
