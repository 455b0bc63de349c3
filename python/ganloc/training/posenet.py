"""Training PoseNet on fused feature maps ("ours") or RGB (PoseNet / PoseNet++).

The loss is the paper's Eq. 5, ``||x_hat - x||_2 + beta * ||q_hat - q / ||q|| ||_2``
(``loss="fixed"``), or Kendall & Cipolla's (2017) learned homoscedastic weighting
``L_x * exp(-s_x) + s_x + L_q * exp(-s_q) + s_q`` with ``s_x = 0``, ``s_q = -3``
initially (``loss="learned"``; this loss can go negative, which is expected).

Positions are regressed in normalised units ``(x - mean) / scale`` (training
statistics, stored in the model). The fixed loss is computed as Eq. 5 divided by
``scale`` (``beta`` stays in metres per unit quaternion distance, as in PoseNet), which
Adam's scale invariance makes equivalent to Eq. 5 in metres. Training quaternions are
normalised and flipped into the hemisphere of their principal direction (``q_ref``,
stored in the model), so ``q`` and ``-q`` never appear as two different targets.

Inputs are arrays ``(N, C, H, W)`` float32 (fused maps: C = 1 at 64x64, resized to the
model's ``input_size`` inside the model; RGB: C = 3 in [0, 1]). :class:`FeatureCache`
runs a frozen feature extractor once per image (in memory and, optionally, on disk) so
maps are never recomputed per epoch.

Training is resumable: ``run_dir/last.pt`` holds the model, optimizer, learned loss
weights, sampler and RNG states; ``run_dir/loss_log.csv`` the loss log.

Example:
    >>> cfg = PoseTrainConfig.from_preset("cpu-demo", iterations=20)          # doctest: +SKIP
    >>> result = train_posenet(x_train, poses_train, cfg, run_dir="runs/p")  # doctest: +SKIP
    >>> pred = predict_poses(result.model, x_test)                       # doctest: +SKIP
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

import ganloc.presets as _presets
from ganloc._logging import logger
from ganloc.evaluation.pose import PoseErrors, check_poses, evaluate_poses
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError
from ganloc.models.posenet import PoseNet, PoseNetSpec
from ganloc.utils import CheckpointError, load_checkpoint, resolve_device, save_checkpoint
from ganloc.utils.budget import POSENET_PAPER_CPU_SECONDS, estimate_seconds, warn_cpu_duration
from ganloc.utils.checkpoint import check_finite_tensors, state_digest, verify_digest

__all__ = [
    "PRESETS",
    "FeatureCache",
    "PoseLoss",
    "PoseTrainConfig",
    "PoseTrainResult",
    "align_quaternions",
    "as_network_input",
    "evaluate_model",
    "fused_feature_fn",
    "load_posenet",
    "pose_statistics",
    "predict_poses",
    "save_posenet",
    "train_posenet",
]

PathLike = Union[str, "os.PathLike[str]"]
_CKPT_KIND = "ganloc.posenet"
_CKPT_VERSION = 1
_LOG_FIELDS = ["iteration", "loss", "loss_x", "loss_q", "s_x", "s_q", "lr", "elapsed_s",
               "val_mean_t", "val_median_t", "val_mean_r", "val_median_r"]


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
        input_norm: ``"dataset"`` (training-set channel statistics, the default) or
            ``"per_image"`` (see :class:`PoseNetSpec`).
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
    input_norm: Literal["dataset", "per_image"] = "dataset"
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
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ParameterError(f"PoseTrainConfig: unknown fields {sorted(unknown)}")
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


# ---------------------------------------------------------------------------- statistics
def align_quaternions(q: Any, q_ref: Optional[Any] = None) -> tuple[np.ndarray, np.ndarray]:
    """Normalise quaternions and flip them into one hemisphere.

    ``q`` and ``-q`` are the same rotation; a regressor must see one of them. Each row is
    flipped so that ``<q, q_ref> >= 0``. Without ``q_ref`` the reference is the principal
    eigenvector of ``sum q q^T`` (the quaternion mean of Markley et al.), with ``qw >= 0``.

    Args:
        q: (N, 4) quaternions ``[qw, qx, qy, qz]``, non-zero.
        q_ref: Optional (4,) reference.

    Returns:
        ``(aligned (N, 4) float64 unit quaternions, q_ref (4,) unit)``.

    Raises:
        ShapeError: Wrong shapes. ParameterError: A zero-norm quaternion.
    """
    q = np.asarray(q, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4 or q.shape[0] == 0:
        raise ShapeError(f"q: expected (N, 4) quaternions, got {q.shape}")
    n = np.linalg.norm(q, axis=1, keepdims=True)
    if (n < 1e-8).any() or not np.isfinite(n).all():
        raise ParameterError("q: zero-norm or non-finite quaternion")
    q = q / n
    if q_ref is None:
        _, vecs = np.linalg.eigh(q.T @ q)
        ref = vecs[:, -1]
        if ref[0] < 0 or (ref[0] == 0 and ref[np.argmax(np.abs(ref))] < 0):
            ref = -ref
    else:
        ref = np.asarray(q_ref, dtype=np.float64).reshape(-1)
        if ref.shape != (4,) or not np.isfinite(ref).all() or np.linalg.norm(ref) < 1e-8:
            raise ParameterError(f"q_ref: expected a non-zero (4,) quaternion, got {ref}")
        ref = ref / np.linalg.norm(ref)
    sign = np.where(q @ ref < 0, -1.0, 1.0)[:, None]
    return q * sign, ref


def pose_statistics(poses: Any) -> dict[str, Any]:
    """Position normalisation and quaternion reference of a training set.

    Args:
        poses: (N, 7) training poses.

    Returns:
        ``{"pos_mean": (3,), "pos_scale": float, "q_ref": (4,)}``; ``pos_scale`` is the
        RMS distance to the mean divided by sqrt(3) (1 for a single pose).
    """
    p = check_poses(poses, "poses")
    mean = p[:, :3].mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((p[:, :3] - mean) ** 2, axis=1)) / 3.0))
    if not scale > 1e-9:
        scale = 1.0
    _, q_ref = align_quaternions(p[:, 3:])
    return {"pos_mean": mean, "pos_scale": scale, "q_ref": q_ref}


def as_network_input(x: Any, name: str = "inputs") -> torch.Tensor:
    """Convert images or feature maps to a float32 (N, C, H, W) CPU tensor.

    Accepted: (N, C, H, W) float arrays/tensors; (N, H, W) float maps (fused features;
    C = 1); (N, H, W, 3) uint8 RGB images (scaled to [0, 1]).

    Raises:
        TypeError: Not an array/tensor, or an unsupported dtype.
        ShapeError: Unsupported shape or N = 0.
        NonFiniteError: NaN/inf values.
    """
    if isinstance(x, torch.Tensor):
        t = x.detach().cpu()
    elif isinstance(x, np.ndarray):
        t = torch.from_numpy(np.ascontiguousarray(x))
    else:
        raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")
    if t.dtype == torch.uint8:
        if t.ndim != 4 or t.shape[-1] != 3:
            raise ShapeError(f"{name}: uint8 input must be (N, H, W, 3) RGB, got {tuple(t.shape)}")
        t = t.permute(0, 3, 1, 2).float().div_(255.0)
    elif t.is_floating_point():
        if t.ndim == 3:
            t = t.unsqueeze(1)
        if t.ndim != 4:
            raise ShapeError(f"{name}: expected (N, C, H, W) or (N, H, W) float maps, "
                             f"got {tuple(t.shape)}")
        t = t.float()
    else:
        raise TypeError(f"{name}: expected float32 maps or uint8 RGB images, got {t.dtype}")
    if t.shape[0] == 0:
        raise ShapeError(f"{name}: no inputs (N = 0)")
    if not torch.isfinite(t).all():
        raise NonFiniteError(f"{name}: contains NaN or infinite values")
    return t.contiguous()


# ---------------------------------------------------------------------------- features
class FeatureCache:
    """Runs a (frozen) feature function once per image set and caches the maps.

    Maps are kept in memory by content hash of the images and, when ``cache_dir`` is
    given, saved as ``<cache_dir>/<key>-<sha1>.npy`` so later runs load them instead of
    recomputing. Training then sees fixed arrays: the extractor never runs per epoch.

    Args:
        fn: ``images (n, ...) -> maps (n, h, w)`` or ``(n, C, h, w)`` float32.
        key: Identifies the extractor (e.g. checkpoint name + layer); part of the
            file name and of the hash, so two extractors never share entries.
        cache_dir: Optional directory for ``.npy`` files.
        batch_size: Images per ``fn`` call.
        progress: Show a tqdm bar while extracting.

    Attributes:
        calls: Number of images passed to ``fn`` so far (for checking the cache works).
    """

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], key: str = "features", *,
                 cache_dir: Optional[PathLike] = None, batch_size: int = 16,
                 progress: bool = True) -> None:
        if not callable(fn):
            raise TypeError(f"fn: expected a callable, got {type(fn).__name__}")
        if not isinstance(batch_size, int) or batch_size < 1:
            raise ParameterError(f"batch_size: expected a positive int, got {batch_size!r}")
        self.fn = fn
        self.key = "".join(c if c.isalnum() or c in "-_." else "_" for c in key) or "features"
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.batch_size = batch_size
        self.progress = progress
        self.calls = 0
        self._memory: dict[str, np.ndarray] = {}

    def _digest(self, images: np.ndarray) -> str:
        h = hashlib.sha1(self.key.encode())
        h.update(str((images.shape, images.dtype.str)).encode())
        h.update(np.ascontiguousarray(images).tobytes())
        return h.hexdigest()[:20]

    def __call__(self, images: Any) -> np.ndarray:
        """Maps of ``images`` (N, ...), computed at most once per distinct image set.

        Returns:
            float32 maps as returned by ``fn`` (N, h, w) or (N, C, h, w).

        Raises:
            TypeError: ``images`` is not an array. ShapeError: empty, or ``fn`` returned
                the wrong number of maps. NonFiniteError: ``fn`` returned NaN/inf.
        """
        if not isinstance(images, np.ndarray):
            raise TypeError(f"images: expected a numpy array, got {type(images).__name__}")
        if images.ndim < 3 or images.shape[0] == 0:
            raise ShapeError(f"images: expected a non-empty (N, H, W[, C]) array, "
                             f"got {images.shape}")
        digest = self._digest(images)
        if digest in self._memory:
            return self._memory[digest]
        path = self.cache_dir / f"{self.key}-{digest}.npy" if self.cache_dir else None
        if path is not None and path.is_file():
            maps: np.ndarray = np.load(path)
            if maps.shape[0] == images.shape[0]:
                logger.info("features: loaded %d cached maps from %s", maps.shape[0], path)
                self._memory[digest] = maps
                return maps
            logger.warning("features: ignoring %s (holds %d maps, expected %d)", path,
                           maps.shape[0], images.shape[0])
        chunks = []
        starts = range(0, images.shape[0], self.batch_size)
        for s in tqdm(starts, desc=f"features[{self.key}]", disable=not self.progress,
                      leave=False):
            batch = images[s:s + self.batch_size]
            out = np.asarray(self.fn(batch), dtype=np.float32)
            self.calls += batch.shape[0]
            if out.shape[0] != batch.shape[0]:
                raise ShapeError(f"fn: returned {out.shape[0]} maps for {batch.shape[0]} images")
            chunks.append(out)
        maps = np.concatenate(chunks, axis=0)
        if not np.isfinite(maps).all():
            raise NonFiniteError(f"fn: feature maps of {self.key!r} contain NaN/inf")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp.npy")
            np.save(tmp, maps)
            os.replace(tmp, path)
        self._memory[digest] = maps
        return maps


def fused_feature_fn(extractor: Any, layer: str = "conv3") -> Callable[[np.ndarray], np.ndarray]:
    """Wrap a ``ganloc.features.FeatureExtractor`` as ``images -> (n, h, w)`` fused maps.

    Args:
        extractor: An object with ``extract(images) -> {layer: (n, h, w) float32}``.
        layer: The tapped layer ("conv3" in the paper).

    Raises:
        TypeError: ``extractor`` has no ``extract`` method.
    """
    if not callable(getattr(extractor, "extract", None)):
        raise TypeError(f"extractor: expected an object with .extract(images), "
                        f"got {type(extractor).__name__}")

    def fn(images: np.ndarray) -> np.ndarray:
        out = extractor.extract(images)
        if layer not in out:
            raise ParameterError(f"layer: {layer!r} not produced by the extractor "
                                 f"(has {sorted(out)})")
        return np.asarray(out[layer], dtype=np.float32)

    return fn


# ---------------------------------------------------------------------------- loss
class PoseLoss(nn.Module):
    """Eq. 5 (fixed beta) or the learned homoscedastic weighting, on normalised poses.

    Args:
        kind: ``"fixed"`` or ``"learned"``.
        beta_normalized: ``beta / pos_scale`` (the fixed loss on normalised positions is
            Eq. 5 divided by ``pos_scale``).
        s_x, s_q: Initial learned log-variances (trainable parameters for "learned").

    Shape:
        ``pred`` (N, 7) raw regression, ``target`` (N, 7) normalised positions and unit,
        hemisphere-aligned quaternions. Returns ``(loss, L_x, L_q)`` scalars, where
        ``L_x``/``L_q`` are the batch means of the per-sample L2 norms.
    """

    def __init__(self, kind: str = "fixed", beta_normalized: float = 1.0,
                 s_x: float = 0.0, s_q: float = -3.0) -> None:
        super().__init__()
        if kind not in ("fixed", "learned"):
            raise ParameterError(f"kind: expected 'fixed' or 'learned', got {kind!r}")
        self.kind = kind
        self.beta = float(beta_normalized)
        self.s_x = nn.Parameter(torch.tensor(float(s_x)), requires_grad=kind == "learned")
        self.s_q = nn.Parameter(torch.tensor(float(s_q)), requires_grad=kind == "learned")

    @staticmethod
    def _norm(d: torch.Tensor) -> torch.Tensor:
        # sqrt with a tiny floor keeps the gradient finite at a perfect prediction.
        return torch.sqrt((d * d).sum(dim=1) + 1e-12)

    def forward(self, pred: torch.Tensor, target: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(loss, L_x, L_q)`` of a batch (see the class docstring)."""
        lx = self._norm(pred[:, :3] - target[:, :3]).mean()
        lq = self._norm(pred[:, 3:] - target[:, 3:]).mean()
        if self.kind == "fixed":
            loss = lx + self.beta * lq
        else:
            loss = lx * torch.exp(-self.s_x) + self.s_x + lq * torch.exp(-self.s_q) + self.s_q
        return loss, lx, lq


# ---------------------------------------------------------------------------- results
@dataclass
class PoseTrainResult:
    """What :func:`train_posenet` returns.

    Attributes:
        model: The trained network (eval mode, on the training device).
        run_dir: Where checkpoints and the log were written (None if not saved).
        checkpoint: Path of ``last.pt`` (None if not saved).
        log: Loss-log rows (dicts with :data:`_LOG_FIELDS` keys).
        iterations: Total optimizer steps done.
        seconds: Wall time of this call's training loop.
        new_iterations: Steps done by this call (fewer than ``iterations`` on resume).
    """

    model: PoseNet
    run_dir: Optional[Path]
    checkpoint: Optional[Path]
    log: list[dict[str, float]] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    new_iterations: int = 0

    @property
    def iterations_per_second(self) -> float:
        """Training speed of this call (steps / wall second)."""
        return self.new_iterations / self.seconds if self.seconds > 0 else math.nan


# ---------------------------------------------------------------------------- save/load
def save_posenet(path: PathLike, model: PoseNet, extra: Optional[Mapping[str, Any]] = None
                 ) -> Path:
    """Write a model-only checkpoint (spec + weights + statistics), weights_only-safe."""
    state = {"kind": _CKPT_KIND, "version": _CKPT_VERSION, "spec": model.spec.to_dict(),
             "model": {k: v.detach().cpu() for k, v in model.state_dict().items()}}
    if extra:
        state.update(extra)
    state["digest"] = state_digest(state)
    return save_checkpoint(path, state)


def load_posenet(path: PathLike, device: Optional[str] = "cpu") -> PoseNet:
    """Load a PoseNet from :func:`save_posenet` or a training ``last.pt``.

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: Not a ganloc PoseNet checkpoint, or weights that do not fit.
    """
    ckpt = load_checkpoint(path)
    if ckpt.get("kind") != _CKPT_KIND or "spec" not in ckpt or "model" not in ckpt:
        raise CheckpointError(f"{path}: not a ganloc PoseNet checkpoint")
    verify_digest(ckpt, str(path), required=False)  # files before the digest have none
    check_finite_tensors(ckpt["model"], str(path))
    try:
        model = PoseNet(PoseNetSpec.from_dict(ckpt["spec"]))
        model.load_state_dict(ckpt["model"])
    except (ParameterError, RuntimeError, TypeError) as e:
        raise CheckpointError(f"{path}: PoseNet weights do not match their spec: {e}") from e
    return model.to(resolve_device(device)).eval()


@torch.no_grad()
def predict_poses(model: PoseNet, inputs: Any, *, batch_size: int = 64,
                  device: Optional[str] = None, progress: bool = False) -> np.ndarray:
    """Metric poses of ``inputs`` (see :func:`as_network_input`) in eval mode.

    Returns:
        (N, 7) float64 ``[x, y, z, qw, qx, qy, qz]`` with unit quaternions.
    """
    if not isinstance(model, PoseNet):
        raise TypeError(f"model: expected a PoseNet, got {type(model).__name__}")
    x = as_network_input(inputs)
    dev = resolve_device(device) if device is not None else next(model.parameters()).device
    was_training = model.training
    model.eval().to(dev)
    out = []
    try:
        for s in tqdm(range(0, x.shape[0], batch_size), desc="posenet", disable=not progress,
                      leave=False):
            out.append(model.predict(x[s:s + batch_size].to(dev)).cpu())
    finally:
        model.train(was_training)
    return torch.cat(out).double().numpy()


# ---------------------------------------------------------------------------- training
def _targets(poses: np.ndarray, stats: Mapping[str, Any]) -> torch.Tensor:
    pos = (poses[:, :3] - stats["pos_mean"]) / stats["pos_scale"]
    q, _ = align_quaternions(poses[:, 3:], stats["q_ref"])
    return torch.from_numpy(np.concatenate([pos, q], axis=1)).float()


def _read_log(path: Path, upto: int) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = [{k: float(v) if v not in ("", None) else math.nan for k, v in r.items()}
                for r in csv.DictReader(f)]
    return [r for r in rows if r.get("iteration", math.inf) <= upto]


def _write_log(path: Path, rows: Sequence[Mapping[str, float]]) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=_LOG_FIELDS)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if (isinstance(r.get(k), float) and math.isnan(r[k]))
                            else r.get(k, "")) for k in _LOG_FIELDS})
    os.replace(tmp, path)


def train_posenet(inputs: Any, poses: Any, config: Optional[PoseTrainConfig] = None, *,
                  run_dir: Optional[PathLike] = None, resume: bool = True,
                  val: Optional[tuple[Any, Any]] = None) -> PoseTrainResult:
    """Train a PoseNet on ``inputs`` → ``poses``.

    Args:
        inputs: Training inputs, (N, C, H, W) float32 (or (N, H, W) fused maps, or
            (N, H, W, 3) uint8 RGB); see :func:`as_network_input`.
        poses: (N, 7) camera-to-world poses ``[x, y, z, qw, qx, qy, qz]``.
        config: Training config (default: the "paper" preset).
        run_dir: Directory for ``last.pt``, ``model.pt`` and ``loss_log.csv``; None keeps
            everything in memory.
        resume: When ``run_dir/last.pt`` exists, continue from it (the architecture,
            loss and data statistics must match; ``iterations`` may be raised to train
            longer). With ``resume=False`` an existing checkpoint is an error.
        val: Optional ``(inputs, poses)`` evaluated every ``config.val_every`` steps.

    Note:
        ``torch.manual_seed(config.seed)`` is called (dropout uses torch's global RNG);
        batch sampling uses a private generator. Both states are checkpointed, so a
        resumed run continues exactly as an uninterrupted one would (on the same device).

    Returns:
        The trained model and its log.

    Raises:
        TypeError, ShapeError, NonFiniteError, ParameterError: Bad inputs or poses
            (missing, NaN, zero-norm quaternions, mismatched counts).
        FileExistsError: ``run_dir`` has a checkpoint and ``resume`` is False.
        CheckpointError: The checkpoint is unreadable or from a different setup.
    """
    cfg = config if config is not None else PoseTrainConfig()
    if not isinstance(cfg, PoseTrainConfig):
        raise TypeError(f"config: expected a PoseTrainConfig, got {type(cfg).__name__}")
    if poses is None:
        raise TypeError("poses: poses are missing (got None); PoseNet needs ground-truth poses")
    x = as_network_input(inputs)
    p = check_poses(poses, "poses")
    if p.shape[0] != x.shape[0]:
        raise ShapeError(f"inputs and poses: {x.shape[0]} inputs but {p.shape[0]} poses")
    val_x: Optional[torch.Tensor] = None
    val_p: Optional[np.ndarray] = None
    if val is not None:
        val_x = as_network_input(val[0], "val inputs")
        val_p = check_poses(val[1], "val poses")
        if val_p.shape[0] != val_x.shape[0]:
            raise ShapeError(f"val: {val_x.shape[0]} inputs but {val_p.shape[0]} poses")
        if val_x.shape[1] != x.shape[1]:
            raise ShapeError(f"val: {val_x.shape[1]} channels, training has {x.shape[1]}")

    device = resolve_device(cfg.device)
    side = cfg.input_size or int(max(x.shape[2], x.shape[3]))
    scale = cfg.width ** 2 * (side / 256) ** 2 * min(cfg.batch_size, x.shape[0]) / 75
    warn_cpu_duration(f"PoseNet (width {cfg.width}, {side} x {side}, batch {cfg.batch_size})",
                      device, estimate_seconds(POSENET_PAPER_CPU_SECONDS, scale, cfg.iterations),
                      cfg.iterations, "pose.preset = \"cpu-demo\"")
    stats = pose_statistics(p)
    targets = _targets(p, stats)
    n = x.shape[0]
    bs = min(cfg.batch_size, n)
    if cfg.norm == "batch" and bs < 2:
        raise ParameterError(f"batch_size: norm='batch' needs at least 2 images per batch "
                             f"(training set has {n})")

    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = PoseNet(cfg.spec(in_channels=int(x.shape[1])))
    model.reset_parameters(generator=gen)
    if cfg.pretrained is not None:
        from ganloc.models.posenet_weights import load_googlenet_weights

        load_googlenet_weights(model, cfg.pretrained)
    if cfg.input_norm == "per_image":  # the model standardises each image itself
        ch_mean, ch_std = np.zeros(x.shape[1]), np.ones(x.shape[1])
    else:
        ch_mean = x.mean(dim=(0, 2, 3)).double().numpy()
        ch_std = x.std(dim=(0, 2, 3)).double().clamp_min(1e-6).numpy()
    model.set_statistics(input_mean=ch_mean, input_std=ch_std, pos_mean=stats["pos_mean"],
                         pos_scale=stats["pos_scale"], q_ref=stats["q_ref"])
    with torch.no_grad():  # start every quaternion regressor at the mean rotation
        for head in (model.head, model.aux1, model.aux2):
            if head is not None:
                head.wpqr.bias.copy_(torch.from_numpy(stats["q_ref"]).float())
    model.to(device)
    crit = PoseLoss(cfg.loss, cfg.beta / stats["pos_scale"], cfg.s_x, cfg.s_q).to(device)
    params = list(model.parameters()) + [q for q in crit.parameters() if q.requires_grad]
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    start_it = 0
    perm = torch.randperm(n, generator=gen)
    cursor = 0
    log: list[dict[str, float]] = []
    rd = Path(run_dir) if run_dir is not None else None
    ckpt_path = rd / "last.pt" if rd is not None else None
    log_path = rd / "loss_log.csv" if rd is not None else None
    if ckpt_path is not None and ckpt_path.exists():
        if not resume:
            raise FileExistsError(f"run_dir: {rd} already holds a checkpoint; pass resume=True "
                                  f"to continue it or choose a new directory")
        ck = load_checkpoint(ckpt_path)
        if ck.get("kind") != _CKPT_KIND or "optimizer" not in ck:
            raise CheckpointError(f"{ckpt_path}: not a PoseNet training checkpoint")
        verify_digest(ck, str(ckpt_path), required=False)
        check_finite_tensors(ck["model"], str(ckpt_path))
        if ck["spec"] != model.spec.to_dict():
            raise CheckpointError(f"{ckpt_path}: architecture differs from the config "
                                  f"({ck['spec']} vs {model.spec.to_dict()})")
        old = ck["config"]
        for k in ("loss", "beta", "batch_size", "seed", "s_x", "s_q"):
            if old.get(k) != getattr(cfg, k):
                raise CheckpointError(f"{ckpt_path}: config {k}={old.get(k)!r} differs from "
                                      f"{getattr(cfg, k)!r}; cannot resume")
        if int(ck["n_train"]) != n or not torch.allclose(
                ck["model"]["pos_mean"].double(), torch.from_numpy(stats["pos_mean"]), atol=1e-6):
            raise CheckpointError(f"{ckpt_path}: trained on different data "
                                  f"({int(ck['n_train'])} poses); cannot resume")
        model.load_state_dict(ck["model"])
        crit.load_state_dict(ck["loss"])
        opt.load_state_dict(ck["optimizer"])
        for g in opt.param_groups:
            g["lr"] = cfg.lr
        gen.set_state(ck["sampler_rng"])
        torch.set_rng_state(ck["torch_rng"])
        perm, cursor, start_it = ck["perm"], int(ck["cursor"]), int(ck["iteration"])
        log = _read_log(log_path, start_it) if log_path is not None else []
        logger.info("posenet: resumed %s at iteration %d", ckpt_path, start_it)

    def checkpoint(it: int) -> None:
        if ckpt_path is None or log_path is None:
            return
        state = {
            "kind": _CKPT_KIND, "version": _CKPT_VERSION, "spec": model.spec.to_dict(),
            "config": cfg.to_dict(), "model": {k: v.detach().cpu()
                                               for k, v in model.state_dict().items()},
            "loss": {k: v.detach().cpu() for k, v in crit.state_dict().items()},
            "optimizer": opt.state_dict(), "iteration": it, "n_train": n,
            "perm": perm, "cursor": cursor, "sampler_rng": gen.get_state(),
            "torch_rng": torch.get_rng_state(),
        }
        state["digest"] = state_digest(state)
        save_checkpoint(ckpt_path, state)
        _write_log(log_path, log)

    if rd is not None:
        rd.mkdir(parents=True, exist_ok=True)
    weights = cfg.aux_weights if cfg.aux_heads else (1.0,)
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start_it, cfg.iterations), initial=start_it, total=cfg.iterations,
               desc="posenet", disable=not cfg.progress, leave=False)
    acc = {"loss": 0.0, "loss_x": 0.0, "loss_q": 0.0, "k": 0}
    for it in bar:
        if cursor + bs > n:
            perm = torch.randperm(n, generator=gen)
            cursor = 0
        idx = perm[cursor:cursor + bs]
        cursor += bs
        xb = x[idx].to(device, non_blocking=True)
        yb = targets[idx].to(device, non_blocking=True)
        outs = model.forward_all(xb)
        total = torch.zeros((), device=device)
        for w, o in zip(weights, outs):
            loss_k, lx, lq = crit(o, yb)
            total = total + w * loss_k
        if not torch.isfinite(total):
            raise NonFiniteError(f"posenet: loss became non-finite at iteration {it + 1} "
                                 f"(lr {cfg.lr} too high?)")
        opt.zero_grad(set_to_none=True)
        total.backward()  # type: ignore[no-untyped-call]
        opt.step()
        acc["loss"] += total.detach().item()
        acc["loss_x"] += lx.detach().item() * float(stats["pos_scale"])  # main head, metres
        acc["loss_q"] += lq.detach().item()
        acc["k"] += 1
        done = it + 1
        if done % cfg.log_every == 0 or done == cfg.iterations:
            cnt = acc["k"]
            row = {"iteration": float(done), "loss": acc["loss"] / cnt,
                   "loss_x": acc["loss_x"] / cnt, "loss_q": acc["loss_q"] / cnt,
                   "s_x": crit.s_x.detach().item(), "s_q": crit.s_q.detach().item(), "lr": cfg.lr,
                   "elapsed_s": time.perf_counter() - t0,
                   "val_mean_t": math.nan, "val_median_t": math.nan,
                   "val_mean_r": math.nan, "val_median_r": math.nan}
            if val_x is not None and val_p is not None and (
                    done % cfg.val_every == 0 or done == cfg.iterations):
                e = evaluate_poses(predict_poses(model, val_x, batch_size=bs), val_p)
                model.train()
                row.update(val_mean_t=e.mean_translation, val_median_t=e.median_translation,
                           val_mean_r=e.mean_rotation, val_median_r=e.median_rotation)
            log.append(row)
            bar.set_postfix(loss=f"{row['loss']:.3f}", x_m=f"{row['loss_x']:.2f}",
                            q=f"{row['loss_q']:.3f}")
            acc = {"loss": 0.0, "loss_x": 0.0, "loss_q": 0.0, "k": 0}
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations:
            checkpoint(done)
    bar.close()
    seconds = time.perf_counter() - t0
    model.eval()
    if rd is not None:
        save_posenet(rd / "model.pt", model, {"config": cfg.to_dict()})
    new_its = max(0, cfg.iterations - start_it)
    logger.info("posenet: %d iterations (%d new) in %.1f s", max(cfg.iterations, start_it),
                new_its, seconds)
    return PoseTrainResult(model=model, run_dir=rd, checkpoint=ckpt_path, log=log,
                           iterations=max(cfg.iterations, start_it), seconds=seconds,
                           new_iterations=new_its)


def evaluate_model(model: PoseNet, inputs: Any, poses: Any, **kwargs: Any) -> PoseErrors:
    """Predict ``inputs`` and compare with ``poses`` (see :func:`predict_poses`)."""
    return evaluate_poses(predict_poses(model, inputs, **kwargs), poses)
