"""PyTorch DistributedDataParallel plumbing: ``torchrun`` detection and collective helpers.

Under ``torchrun --nproc_per_node=N`` (or ``python -m torch.distributed.run``) every process
gets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``, ``MASTER_ADDR`` and ``MASTER_PORT`` in its
environment. :func:`setup` reads them and initialises the default process group (backend
``nccl`` when CUDA is available, else ``gloo``; ``GANLOC_DDP_BACKEND`` overrides). Without
those variables (or with ``WORLD_SIZE=1``) nothing is initialised and every helper here is
a no-op: rank 0 of a world of 1, so single-process code paths stay exactly as they are.

The trainers (:mod:`ganloc.training.cyclegan`, :mod:`ganloc.training.posenet`) use DDP when a
process group is initialised (:func:`is_distributed`); the pipeline and the command line
make rank 0 the only process that writes files.
"""

from __future__ import annotations

import datetime as _dt
import math
import os
from typing import Any, Optional, TypeVar

import torch
import torch.distributed as dist

from ganloc._logging import logger
from ganloc.exceptions import ParameterError

__all__ = [
    "all_reduce_mean",
    "barrier",
    "broadcast_object",
    "cleanup",
    "env_world_size",
    "gather_objects",
    "is_distributed",
    "is_main",
    "local_device",
    "local_rank",
    "rank",
    "setup",
    "world_size",
]

T = TypeVar("T")

#: Seconds a collective waits for the slowest rank (rank 0 alone runs the stages that are
#: not distributed, e.g. layer selection, while the others wait): ``GANLOC_DDP_TIMEOUT_S``.
DEFAULT_TIMEOUT_S = 4 * 3600


def env_world_size() -> int:
    """``WORLD_SIZE`` of the environment (1 when not launched by torchrun)."""
    try:
        return max(1, int(os.environ.get("WORLD_SIZE", "1")))
    except ValueError:
        return 1


def is_distributed() -> bool:
    """Whether a default process group is initialised (then the trainers use DDP)."""
    return dist.is_available() and dist.is_initialized()


def rank() -> int:
    """This process's global rank (0 without a process group)."""
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    """Number of processes (1 without a process group)."""
    return dist.get_world_size() if is_distributed() else 1


def local_rank() -> int:
    """``LOCAL_RANK`` of this process on its machine (0 without a process group)."""
    if not is_distributed():
        return 0
    return int(os.environ.get("LOCAL_RANK", str(rank())))


def is_main() -> bool:
    """Whether this process is rank 0, the one that writes checkpoints, logs and figures."""
    return rank() == 0


def setup(force: bool = False) -> bool:
    """Initialise the default process group from torchrun's environment (idempotent).

    Args:
        force: Initialise even for ``WORLD_SIZE=1`` (benchmarks of DDP's own overhead);
            still needs the torchrun variables (``MASTER_ADDR`` / ``MASTER_PORT``).

    Returns:
        Whether a process group is initialised now.

    Raises:
        ParameterError: ``GANLOC_DDP_TIMEOUT_S`` is not a positive number.
    """
    if is_distributed():
        return True
    if not dist.is_available() or "RANK" not in os.environ or "MASTER_PORT" not in os.environ:
        return False
    if env_world_size() < 2 and not force:
        return False
    backend = os.environ.get("GANLOC_DDP_BACKEND") or (
        "nccl" if torch.cuda.is_available() else "gloo")
    raw = os.environ.get("GANLOC_DDP_TIMEOUT_S", str(DEFAULT_TIMEOUT_S))
    try:
        seconds = float(raw)
    except ValueError:
        seconds = math.nan
    if not math.isfinite(seconds) or seconds <= 0:
        raise ParameterError(f"GANLOC_DDP_TIMEOUT_S: expected a positive number of seconds, "
                             f"got {raw!r}")
    timeout = _dt.timedelta(seconds=seconds)
    if backend == "nccl":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend, timeout=timeout)
    logger.debug("DDP: rank %d of %d, backend %s", rank(), world_size(), backend)
    return True


def cleanup() -> None:
    """Destroy the default process group (no-op without one)."""
    if is_distributed():
        dist.destroy_process_group()


def local_device(device: torch.device) -> torch.device:
    """The device this rank trains on: ``cuda:LOCAL_RANK`` for any CUDA request under DDP.

    Args:
        device: The resolved device of the configuration.

    Returns:
        ``device`` unchanged without a process group or for the CPU.
    """
    if is_distributed() and device.type == "cuda":
        return torch.device("cuda", local_rank())
    return device


def barrier() -> None:
    """Wait for every rank (no-op without a process group)."""
    if is_distributed():
        dist.barrier()


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Rank ``src``'s ``obj`` on every rank (picklable objects; no-op without a group).

    The other ranks' ``obj`` is ignored (pass None there).
    """
    if not is_distributed():
        return obj
    box: list[Any] = [obj if rank() == src else None]
    dist.broadcast_object_list(box, src=src)
    return box[0]


def gather_objects(obj: T) -> list[T]:
    """Every rank's ``obj``, in rank order, on every rank (``[obj]`` without a group)."""
    if not is_distributed():
        return [obj]
    out: list[Any] = [None] * world_size()
    dist.all_gather_object(out, obj)
    return out


def all_reduce_mean(t: torch.Tensor, group: Optional[Any] = None) -> torch.Tensor:
    """The mean of ``t`` over the ranks (``t`` itself without a process group).

    Args:
        t: A tensor on this rank's device (not modified).
        group: Process group (default: all ranks).

    Returns:
        A new tensor with the mean (or ``t`` for a world of 1 without a group).
    """
    if not is_distributed():
        return t
    out = t.detach().clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM, group=group)
    return out / world_size()
