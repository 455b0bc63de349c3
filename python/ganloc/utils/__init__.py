"""Shared utilities: atomic files, checkpoints, run directories, devices.

The torch-backed parts (:mod:`~ganloc.utils.checkpoint`, :mod:`~ganloc.utils.rundir`) are
imported on first use, so the torch-free leaves (:mod:`~ganloc.utils.files`) stay light.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from ganloc.exceptions import CheckpointError
from ganloc.utils.files import atomic_file, file_sha256

if TYPE_CHECKING:
    from ganloc.utils.checkpoint import load_checkpoint, save_checkpoint
    from ganloc.utils.rundir import new_run_dir, resolve_device

__all__ = ["CheckpointError", "atomic_file", "file_sha256", "load_checkpoint", "new_run_dir",
           "resolve_device", "save_checkpoint"]

_LAZY = {"load_checkpoint": "checkpoint", "save_checkpoint": "checkpoint",
         "new_run_dir": "rundir", "resolve_device": "rundir"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"ganloc.utils.{_LAZY[name]}"), name)
    raise AttributeError(f"module 'ganloc.utils' has no attribute {name!r}")
