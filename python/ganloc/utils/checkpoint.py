"""Atomic checkpoint writing and safe loading.

Checkpoints are plain ``torch.save`` files of nested dicts/lists of tensors, numbers and
strings, so they load with ``torch.load(..., weights_only=True)``: nothing in them can run
code. RNG states are stored as uint8 tensors, image pools as stacked tensors.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Optional, Union

import torch

from ganloc.exceptions import CheckpointError

__all__ = ["CheckpointError", "check_finite_tensors", "check_tensor_storage", "load_checkpoint",
           "save_checkpoint", "state_digest", "verify_digest"]

PathLike = Union[str, "os.PathLike[str]"]


def save_checkpoint(path: PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically.

    The data goes to a temporary file in the same directory, is flushed to disk, and then
    replaces ``path`` in one rename, so a crash never leaves a half-written checkpoint
    under the final name.

    Args:
        path: Destination file; its directory is created if needed.
        state: A mapping of tensors, numbers, strings and nested lists/dicts of them.

    Returns:
        The destination path.
    """
    from ganloc.utils.files import atomic_file

    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(dest) as f:
        torch.save(dict(state), f)
    return dest


def load_checkpoint(
    path: PathLike, map_location: Union[str, torch.device] = "cpu"
) -> dict[str, Any]:
    """Load a checkpoint written by :func:`save_checkpoint` (or any weights-only file).

    Args:
        path: The checkpoint file.
        map_location: Where to put the tensors.

    Returns:
        The stored dict.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        CheckpointError: The file is truncated, corrupted, not a dict, or holds objects
            other than tensors and plain containers.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        obj = torch.load(p, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises RuntimeError, UnpicklingError, EOFError, ...
        raise CheckpointError(f"{p}: cannot be loaded as a checkpoint "
                              f"(truncated, corrupted or unsafe): {e}") from e
    if not isinstance(obj, dict):
        raise CheckpointError(f"{p}: expected a dict checkpoint, got {type(obj).__name__}")
    check_tensor_storage(obj, str(p))
    return obj


def _tensors(obj: Any, prefix: str = "") -> Iterator[tuple[str, torch.Tensor]]:
    """(path, tensor) of every tensor in a nested state; paths join keys with ``/``."""
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, Mapping):
        for k, v in obj.items():
            yield from _tensors(v, f"{prefix}/{k}" if prefix else str(k))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _tensors(v, f"{prefix}/{i}" if prefix else str(i))


def check_tensor_storage(obj: Any, where: str) -> None:
    """Reject tensors that claim more bytes than the file holds for them.

    A saved tensor is a view (shape, strides, offset) of a storage whose bytes the file
    holds. A stride-0 view (``torch.zeros(1).expand(2_000_000, 512)``) or views of one
    storage that overlap claim more elements than those bytes: a few KB on disk that
    become gigabytes as soon as anything copies them. Per storage, the bytes its distinct
    views claim (``numel * element_size``; a view repeated under several keys counts once)
    must fit in ``untyped_storage().nbytes()``, so everything a loader builds from the
    tensors is bounded by the size of the file. Nothing is copied.

    Args:
        obj: A loaded checkpoint: nested dicts / lists / tuples of tensors and plain values.
        where: How to name the file in errors.

    Raises:
        CheckpointError: Naming the file and the first tensor (``key/subkey`` path) whose
            claim exceeds its storage, or a sparse (not strided) tensor.
    """
    used: dict[Any, int] = {}
    seen: set[Any] = set()
    for name, t in _tensors(obj):
        if t.layout != torch.strided:
            raise CheckpointError(f"{where}: tensor {name!r} has layout {t.layout}; expected "
                                  "dense (strided) tensors")
        n = t.numel()
        if n == 0 or t.device.type == "meta":
            continue
        st = t.untyped_storage()
        sid = (st.device.type, st.data_ptr(), st.nbytes())
        view = (sid, t.storage_offset(), tuple(t.shape), t.stride(), t.dtype)
        if view in seen:
            continue
        seen.add(view)
        need = n * t.element_size()
        used[sid] = used.get(sid, 0) + need
        if used[sid] > st.nbytes():
            what = ("a stride-0 or overlapping view" if need > st.nbytes()
                    else "overlapping the tensors before it in one storage")
            raise CheckpointError(
                f"{where}: tensor {name!r} of shape {tuple(t.shape)} claims {need} bytes but "
                f"the file holds {st.nbytes()} for its storage ({what}): refusing a file "
                "that declares more memory than it contains")


def state_digest(obj: Any, h: Optional[Any] = None) -> str:
    """BLAKE2b digest of a nested state (tensor bytes, dtypes, shapes, keys and scalars).

    The zip container of ``torch.save`` does not verify tensor payloads when loading, so
    flipped bytes inside a tensor would load silently; the digest catches them.
    """
    top = h is None
    if h is None:
        h = hashlib.blake2b(digest_size=16)
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    elif isinstance(obj, Mapping):
        h.update(b"{")
        for k, v in obj.items():
            h.update(repr(k).encode())
            state_digest(v, h)
        h.update(b"}")
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for v in obj:
            state_digest(v, h)
        h.update(b"]")
    else:
        h.update(repr(obj).encode())
    return h.hexdigest() if top else ""


def verify_digest(state: Mapping[str, Any], where: str, *, required: bool = True) -> None:
    """Check the ``"digest"`` entry of a ganloc training checkpoint against its contents.

    ``torch.load`` does not verify tensor payloads, so flipped bytes inside a tensor load
    silently; :meth:`ganloc.training.CycleGANTrainer.save` stores a BLAKE2b digest of the
    whole state (every key but ``"digest"``), which this recomputes.

    Args:
        state: The loaded checkpoint dict.
        where: How to name the checkpoint in errors (its path).
        required: Whether a missing digest is an error (every checkpoint ganloc's trainer
            writes has one); ``False`` skips the check when there is none.

    Raises:
        CheckpointError: The digest is missing (when ``required``) or does not match.
    """
    if "digest" not in state:
        if required:
            raise CheckpointError(f"{where}: no checksum (digest) in a ganloc training "
                                  "checkpoint: incomplete or altered file")
        return
    if state_digest({k: v for k, v in state.items() if k != "digest"}) != state["digest"]:
        raise CheckpointError(f"{where}: checksum mismatch, the checkpoint is corrupted")


def check_finite_tensors(tensors: Mapping[str, Any], where: str) -> None:
    """Reject floating-point tensors holding NaN or Inf (e.g. a corrupted weights file).

    Args:
        tensors: A state_dict (name -> tensor; other values are ignored).
        where: How to name the file in errors.

    Raises:
        CheckpointError: Naming the file and the first non-finite tensor.
    """
    for name, t in tensors.items():
        if isinstance(t, torch.Tensor) and (t.is_floating_point() or t.is_complex()):
            bad = int((~torch.isfinite(t.detach())).sum())
            if bad:
                raise CheckpointError(f"{where}: tensor {name!r} holds {bad} non-finite "
                                      f"value(s) (NaN/Inf) of {t.numel()}: corrupted weights")
