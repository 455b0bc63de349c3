"""Training, saving, loading and running a PoseNet: :func:`train_posenet` and friends."""

from __future__ import annotations

import csv
import io
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from ganloc._logging import logger
from ganloc.evaluation.pose import PoseErrors, check_poses, evaluate_poses
from ganloc.exceptions import CheckpointError, NonFiniteError, ParameterError, ShapeError
from ganloc.models.posenet import PoseNet, PoseNetSpec
from ganloc.training.posenet.config import PoseTrainConfig
from ganloc.training.posenet.data import align_quaternions, as_network_input, pose_statistics
from ganloc.training.run_files import open_run
from ganloc.utils import ddp
from ganloc.utils.budget import POSENET_PAPER_CPU_SECONDS, estimate_seconds, warn_cpu_duration
from ganloc.utils.checkpoint import (
    check_finite_tensors,
    load_checkpoint,
    save_checkpoint,
    state_digest,
    verify_digest,
)
from ganloc.utils.files import atomic_text
from ganloc.utils.rundir import resolve_device

__all__ = ["PoseLoss", "PoseTrainResult", "evaluate_model", "load_posenet", "predict_poses",
           "save_posenet", "train_posenet"]

PathLike = Union[str, "os.PathLike[str]"]
_CKPT_KIND = "ganloc.posenet"
_CKPT_VERSION = 1
_LOG_FIELDS = ["iteration", "loss", "loss_x", "loss_q", "s_x", "s_q", "lr", "elapsed_s",
               "val_mean_t", "val_median_t", "val_mean_r", "val_median_r"]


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
class _AllHeads(nn.Module):
    """``model.forward_all`` as ``forward``, so DistributedDataParallel can wrap it."""

    def __init__(self, model: PoseNet) -> None:
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:  # noqa: D102
        return self.model.forward_all(x)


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
    f = io.StringIO(newline="")
    w = csv.DictWriter(f, fieldnames=_LOG_FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if (isinstance(r.get(k), float) and math.isnan(r[k]))
                        else r.get(k, "")) for k in _LOG_FIELDS})
    atomic_text(path, f.getvalue())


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

        Under ``torchrun`` (a process group, :mod:`ganloc.utils.ddp`) every rank calls this
        with the same data: the model is wrapped in DistributedDataParallel, each step
        draws one global batch of ``world_size * batch_size`` indices from the shared
        permutation stream and rank ``r`` trains on its ``r``-th slice (so the ranks
        together see what one process with ``batch_size * world_size`` sees), the logged
        losses are the ranks' means, dropout draws from a per-rank seed, and rank 0 alone
        writes ``last.pt``, ``loss_log.csv`` and ``model.pt``.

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

    ddp.setup()  # under torchrun: join the process group (no-op otherwise)
    world, rank, main = ddp.world_size(), ddp.rank(), ddp.is_main()
    device = ddp.local_device(resolve_device(cfg.device))
    side = cfg.input_size or int(max(x.shape[2], x.shape[3]))
    scale = cfg.width ** 2 * (side / 256) ** 2 * min(cfg.batch_size, x.shape[0]) / 75
    warn_cpu_duration(f"PoseNet (width {cfg.width}, {side} x {side}, batch {cfg.batch_size})",
                      device, estimate_seconds(POSENET_PAPER_CPU_SECONDS, scale, cfg.iterations),
                      cfg.iterations, "pose.preset = \"cpu-demo\"")
    stats = pose_statistics(p)
    targets = _targets(p, stats)
    n = x.shape[0]
    if n < world:
        raise ParameterError(f"inputs: {n} training images cannot be shared by {world} ranks")
    bs = min(cfg.batch_size, n // world)  # per rank; one step uses world * bs images
    gbs = world * bs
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
    if cfg.input_norm != "dataset":  # the model normalises each image itself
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
    crit_params = [q for q in crit.parameters() if q.requires_grad]
    params = list(model.parameters()) + crit_params
    net: Optional[nn.Module] = None
    if ddp.is_distributed():
        from torch.nn.parallel import DistributedDataParallel

        if world > 1:
            torch.manual_seed(cfg.seed + 7919 * rank)  # each rank its own dropout masks
        # buffers (statistics; batch norm's running statistics) follow rank 0's
        net = DistributedDataParallel(
            _AllHeads(model), device_ids=[device.index] if device.type == "cuda" else None)
    opt = torch.optim.Adam(params, lr=cfg.lr, weight_decay=cfg.weight_decay)

    start_it = 0
    perm = torch.randperm(n, generator=gen)
    cursor = 0
    log: list[dict[str, float]] = []
    rd, ckpt_path, log_path, ck = open_run(run_dir, resume)
    if ck is not None:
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
        by_rank = ck.get("torch_rng_by_rank")
        torch.set_rng_state(by_rank[rank] if by_rank is not None and len(by_rank) == world
                            else ck["torch_rng"])
        if int(ck.get("world_size", 1)) != world:
            logger.warning("posenet: %s was written by %d process(es), resumed by %d: the "
                           "global batch changes", ckpt_path, int(ck.get("world_size", 1)),
                           world)
        perm, cursor, start_it = ck["perm"], int(ck["cursor"]), int(ck["iteration"])
        log = _read_log(log_path, start_it) if log_path is not None else []
        logger.info("posenet: resumed %s at iteration %d", ckpt_path, start_it)

    def checkpoint(it: int) -> None:
        if ckpt_path is None or log_path is None:
            return
        rngs = ddp.gather_objects(torch.get_rng_state())  # a collective under DDP
        if not main:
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
        if world > 1:
            state.update(world_size=world, torch_rng_by_rank=rngs)
        state["digest"] = state_digest(state)
        save_checkpoint(ckpt_path, state)
        _write_log(log_path, log)

    if rd is not None and main:
        rd.mkdir(parents=True, exist_ok=True)
    weights = cfg.aux_weights if cfg.aux_heads else (1.0,)
    model.train()
    t0 = time.perf_counter()
    bar = tqdm(range(start_it, cfg.iterations), initial=start_it, total=cfg.iterations,
               desc="posenet", disable=not cfg.progress or not main, leave=False)
    acc = {"loss": 0.0, "loss_x": 0.0, "loss_q": 0.0, "k": 0}
    for it in bar:
        if cursor + gbs > n:
            perm = torch.randperm(n, generator=gen)
            cursor = 0
        idx = perm[cursor + rank * bs:cursor + (rank + 1) * bs]  # this rank's slice
        cursor += gbs
        xb = x[idx].to(device, non_blocking=True)
        yb = targets[idx].to(device, non_blocking=True)
        outs = net(xb) if net is not None else model.forward_all(xb)
        total = torch.zeros((), device=device)
        for w, o in zip(weights, outs):
            loss_k, lx, lq = crit(o, yb)
            total = total + w * loss_k
        # the ranks' means (the global batch's losses); every rank sees the same values
        v_total, v_x, v_q = ddp.all_reduce_mean(
            torch.stack([total.detach(), lx.detach(), lq.detach()])).tolist()
        if not math.isfinite(v_total):
            raise NonFiniteError(f"posenet: loss became non-finite at iteration {it + 1} "
                                 f"(lr {cfg.lr} too high?)")
        opt.zero_grad(set_to_none=True)
        total.backward()  # type: ignore[no-untyped-call]
        if world > 1:  # DDP averages the network's gradients; the learned s_x, s_q here
            for q in crit_params:
                if q.grad is not None:
                    q.grad.copy_(ddp.all_reduce_mean(q.grad))
        opt.step()
        acc["loss"] += v_total
        acc["loss_x"] += v_x * float(stats["pos_scale"])  # main head, metres
        acc["loss_q"] += v_q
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
            if val_x is not None and val_p is not None and main and (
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
    if rd is not None and main:
        save_posenet(rd / "model.pt", model, {"config": cfg.to_dict()})
    ddp.barrier()  # rank 0's files exist when any rank returns
    new_its = max(0, cfg.iterations - start_it)
    logger.info("posenet: %d iterations (%d new) in %.1f s", max(cfg.iterations, start_it),
                new_its, seconds)
    return PoseTrainResult(model=model, run_dir=rd, checkpoint=ckpt_path, log=log,
                           iterations=max(cfg.iterations, start_it), seconds=seconds,
                           new_iterations=new_its)


def evaluate_model(model: PoseNet, inputs: Any, poses: Any, **kwargs: Any) -> PoseErrors:
    """Predict ``inputs`` and compare with ``poses`` (see :func:`predict_poses`)."""
    return evaluate_poses(predict_poses(model, inputs, **kwargs), poses)
