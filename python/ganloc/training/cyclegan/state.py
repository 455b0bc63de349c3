"""Checkpoint and RNG state of a CycleGAN training run: everything a resume restores.

This module owns the checkpoint: what it holds (:func:`training_state`: tensors, numbers,
strings and containers only, so it loads with ``torch.load(weights_only=True)``), how it
is written (:func:`write_checkpoint`, atomically, with a digest; :func:`export_official`
for the official per-network files) and read back (:func:`read_resume_checkpoint`, then
:func:`load_training_state`, which checks format, digest and version first). The trainer
holds the parts (:class:`Checkpointed`) and calls these. The loss log (``losses.csv``,
:data:`LOSS_COLUMNS`, :class:`LossLog`) is cut back to the checkpoint's iteration on
resume, so a resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import csv
import io
import random
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import nn

from ganloc._logging import logger
from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.models.cyclegan import CHECKPOINT_FORMAT, CHECKPOINT_VERSION
from ganloc.training.config import CycleGANConfig
from ganloc.training.image_pool import ImagePool
from ganloc.training.sampling import UnpairedSampler
from ganloc.utils import ddp
from ganloc.utils.checkpoint import load_checkpoint, save_checkpoint, state_digest
from ganloc.utils.files import atomic_text

__all__ = [
    "FIXED_ON_RESUME",
    "LOSS_COLUMNS",
    "Checkpointed",
    "LossLog",
    "checkpoint_on_interrupt",
    "cpu_state_dict",
    "export_official",
    "load_training_state",
    "read_loss_log",
    "read_resume_checkpoint",
    "rng_state",
    "set_rng_state",
    "training_state",
    "truncate_loss_log",
    "write_checkpoint",
]

#: Config fields a resume may not change (the architecture and the image pools' size).
FIXED_ON_RESUME = ("ngf", "ndf", "n_blocks", "n_layers_D", "pool_size")


class Checkpointed(Protocol):
    """The parts of a training run a checkpoint holds (what :class:`CycleGANTrainer` has).

    :func:`load_training_state` sets ``iteration`` and restores the others in place.
    """

    config: CycleGANConfig
    device: torch.device
    sampler: UnpairedSampler
    iteration: int
    opt_G: torch.optim.Adam
    opt_D: torch.optim.Adam
    sched_G: torch.optim.lr_scheduler.LambdaLR
    sched_D: torch.optim.lr_scheduler.LambdaLR
    pool_A: ImagePool
    pool_B: ImagePool

    @property
    def nets(self) -> dict[str, nn.Module]:
        """The four networks by their official names."""


#: Columns of ``losses.csv`` after ``iteration``: the generator objective of Eq. 3 (``G``),
#: its parts, the discriminator losses, the learning rate and the step time.
LOSS_COLUMNS: tuple[str, ...] = (
    "G",
    "G_A",
    "G_B",
    "cycle_A",
    "cycle_B",
    "idt_A",
    "idt_B",
    "feat",
    "place",
    "D_A",
    "D_B",
)


def rng_state() -> dict[str, Any]:
    """Torch / CUDA / NumPy (legacy) / Python RNG states as tensors, numbers and lists."""
    np_state: tuple[Any, ...] = tuple(np.random.get_state(legacy=True))
    py_state = random.getstate()
    st: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": {
            "version": int(py_state[0]),
            "state": torch.tensor(py_state[1], dtype=torch.int64),
        },
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # type: ignore[no-untyped-call]
        st["cuda"] = [s.cpu() for s in torch.cuda.get_rng_state_all()]
    return st


def set_rng_state(st: Mapping[str, Any]) -> None:
    """Restore the RNG states :func:`rng_state` captured (CUDA only on as many devices)."""
    torch.set_rng_state(st["torch"].cpu())
    n = st["numpy"]
    np.random.set_state(
        (
            "MT19937",
            n["keys"].numpy().astype(np.uint32),
            n["pos"],
            n["has_gauss"],
            n["cached_gaussian"],
        )
    )
    p = st["python"]
    random.setstate((p["version"], tuple(int(v) for v in p["state"].tolist()), None))
    if "cuda" in st and torch.cuda.is_available() and len(st["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(st["cuda"])


def cpu_state_dict(net: nn.Module) -> dict[str, torch.Tensor]:
    """``net``'s state_dict as contiguous CPU tensors (what checkpoints store)."""
    return {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}


def training_state(trainer: Checkpointed) -> dict[str, Any]:
    """The full training state of ``trainer`` (weights-only loadable).

    Under DDP (a collective: every rank calls it) the state also holds ``world_size`` and
    ``pools_by_rank``, every rank's two image pools in rank order (``pool_A`` / ``pool_B``
    are rank 0's), so a resume with as many ranks restores each rank's own history.
    """
    state = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "iteration": trainer.iteration,
        "config": trainer.config.to_dict(),
        "conditions": list(trainer.sampler.conditions),
        **{k: cpu_state_dict(v) for k, v in trainer.nets.items()},
        "opt_G": trainer.opt_G.state_dict(),
        "opt_D": trainer.opt_D.state_dict(),
        "sched_G": trainer.sched_G.state_dict(),
        "sched_D": trainer.sched_D.state_dict(),
        "pool_A": trainer.pool_A.state_dict(),
        "pool_B": trainer.pool_B.state_dict(),
        "rng": rng_state(),
    }
    if ddp.is_distributed():
        mine = {"pool_A": state["pool_A"], "pool_B": state["pool_B"]}
        state["world_size"] = ddp.world_size()
        state["pools_by_rank"] = ddp.gather_objects(mine)
    return state


def load_training_state(trainer: Checkpointed, state: Mapping[str, Any],
                        where: str = "checkpoint") -> None:
    """Restore :func:`training_state` output (networks, optimisers, pools, RNGs, ...).

    Raises:
        CheckpointError: Not a ganloc CycleGAN checkpoint, or it does not fit this
            trainer's networks.
    """
    if state.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(
            f"{where}: not a ganloc CycleGAN training checkpoint "
            f"(format={state.get('format')!r}); for bare generator weights "
            f"use ganloc.models.load_generator"
        )
    if (
        "digest" in state
        and state_digest({k: v for k, v in state.items() if k != "digest"}) != state["digest"]
    ):
        raise CheckpointError(f"{where}: checksum mismatch, the checkpoint is corrupted")
    if int(state.get("version", -1)) > CHECKPOINT_VERSION:
        raise CheckpointError(
            f"{where}: checkpoint version {state.get('version')} is newer "
            f"than this ganloc ({CHECKPOINT_VERSION})"
        )
    try:
        for k, net in trainer.nets.items():
            net.load_state_dict(state[k], strict=True)
        trainer.opt_G.load_state_dict(state["opt_G"])
        trainer.opt_D.load_state_dict(state["opt_D"])
        trainer.sched_G.load_state_dict(state["sched_G"])
        trainer.sched_D.load_state_dict(state["sched_D"])
        pools = _pools_for_rank(state, where)
        trainer.pool_A.load_state_dict(pools["pool_A"], trainer.device)
        trainer.pool_B.load_state_dict(pools["pool_B"], trainer.device)
        trainer.iteration = int(state["iteration"])
        set_rng_state(state["rng"])
    except CheckpointError:
        raise
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise CheckpointError(f"{where}: incomplete or mismatched training state: {e}") from e
    # optimisers restore the lr of the saved param groups; the schedulers own it
    for opt, sched in ((trainer.opt_G, trainer.sched_G), (trainer.opt_D, trainer.sched_D)):
        for group, lr in zip(opt.param_groups, sched.get_last_lr()):
            group["lr"] = lr
    saved = list(state.get("conditions", []))
    if saved != list(trainer.sampler.conditions):
        logger.warning(
            "%s: conditions %s differ from this run's %s; sampling changes",
            where,
            saved,
            list(trainer.sampler.conditions),
        )


def _pools_for_rank(state: Mapping[str, Any], where: str) -> Mapping[str, Any]:
    """This rank's image pools in a checkpoint (rank 0's when the world size changed)."""
    by_rank = state.get("pools_by_rank")
    world, r = ddp.world_size(), ddp.rank()
    if by_rank is not None and len(by_rank) == world:
        return by_rank[r]  # type: ignore[no-any-return]
    saved = int(state.get("world_size", 1))
    if saved != world:
        logger.warning("%s: written by %d process(es), resumed by %d: the global batch and "
                       "the image pools change (every rank starts from rank 0's pools)",
                       where, saved, world)
    return state


def write_checkpoint(trainer: Checkpointed, dest: Path) -> Path:
    """Write ``trainer``'s full state atomically to ``dest``, with its digest.

    Under DDP every rank calls it (the state gathers the ranks' image pools) and rank 0
    alone writes; the networks are the unwrapped modules, so the file loads into a
    single-process trainer or :func:`ganloc.models.load_generator`.
    """
    state = training_state(trainer)
    if not ddp.is_main():
        return dest
    state["digest"] = state_digest(state)
    save_checkpoint(dest, state)
    logger.debug("checkpoint %s (iteration %d)", dest, trainer.iteration)
    return dest


def export_official(nets: Mapping[str, nn.Module], directory: Path,
                    prefix: str = "latest") -> list[Path]:
    """Write ``<prefix>_net_<name>.pth`` bare state_dicts (the official layout)."""
    return [save_checkpoint(directory / f"{prefix}_net_{k}.pth", cpu_state_dict(net))
            for k, net in nets.items()]


def checkpoint_on_interrupt(trainer: Checkpointed, consistent: bool,
                            save: Callable[[], Path]) -> None:
    """What a KeyboardInterrupt of the training loop leaves (one warning says which).

    A single process whose state is ``consistent`` (between two iterations) is saved with
    ``save``; inside an iteration (G stepped, D not: a state that would not resume exactly)
    and under DDP (a collective save could wait forever for a dead rank) the last periodic
    checkpoint stays.
    """
    if ddp.world_size() > 1:
        logger.warning("interrupted at iteration %d under DDP; keeping the last periodic "
                       "checkpoint", trainer.iteration)
    elif consistent:
        logger.warning("interrupted at iteration %d; saving a checkpoint", trainer.iteration)
        save()
    else:
        logger.warning("interrupted inside iteration %d; keeping the last periodic checkpoint",
                       trainer.iteration + 1)


def read_resume_checkpoint(path: Path, overrides: Mapping[str, Any]
                           ) -> tuple[CycleGANConfig, dict[str, Any]]:
    """The configuration to resume ``path`` with (its own + ``overrides``) and its state.

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: Truncated/corrupted/foreign file.
        ParameterError: ``overrides`` change a field of :data:`FIXED_ON_RESUME`.
    """
    state = load_checkpoint(path)
    if state.get("format") != CHECKPOINT_FORMAT or not isinstance(state.get("config"), Mapping):
        raise CheckpointError(f"{path}: not a ganloc CycleGAN training checkpoint")
    bad = [k for k in overrides
           if k in FIXED_ON_RESUME and overrides[k] != state["config"].get(k)]
    if bad:
        raise ParameterError(f"cannot change {bad} when resuming (architecture / pool size)")
    return CycleGANConfig.from_dict({**state["config"], **overrides}), state


class LossLog:
    """``losses.csv`` opened for appending: one row per iteration (header when new).

    Columns: ``iteration``, :data:`LOSS_COLUMNS`, ``lr``, ``seconds`` and ``condition``
    (the A conditions of the batch, ``|``-separated). Each row is flushed.
    """

    def __init__(self, path: Path) -> None:
        new_file = not path.exists()
        self._fh = open(path, "a", newline="")
        self._writer = csv.writer(self._fh)
        if new_file:
            self._writer.writerow(("iteration", *LOSS_COLUMNS, "lr", "seconds", "condition"))

    def write(self, iteration: int, losses: Mapping[str, float], lr: float, seconds: float,
              conditions: Sequence[str]) -> None:
        """Append the row of ``iteration``."""
        self._writer.writerow((iteration, *(repr(losses[k]) for k in LOSS_COLUMNS), repr(lr),
                               f"{seconds:.4f}", "|".join(conditions)))
        self._fh.flush()

    def close(self) -> None:
        """Close the file."""
        self._fh.close()

    def __enter__(self) -> LossLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def truncate_loss_log(path: Path, iteration: int) -> None:
    """Drop rows past ``iteration`` (left by a run that died after its checkpoint)."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        path.unlink()
        return
    keep = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= iteration]
    if len(keep) != len(rows):
        buf = io.StringIO(newline="")
        csv.writer(buf).writerows(keep)
        atomic_text(path, buf.getvalue())


def read_loss_log(path: Path, iteration: int) -> list[dict[str, float]]:
    """The rows of a loss log up to ``iteration`` (empty when there is no log)."""
    history: list[dict[str, float]] = []
    if not path.exists():
        return history
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            if int(r["iteration"]) <= iteration:
                history.append(
                    # (a log written before a column existed reads it as 0)
                    {k: float(r.get(k) or 0.0)
                     for k in ("iteration", *LOSS_COLUMNS, "lr", "seconds")}
                )
    return history
