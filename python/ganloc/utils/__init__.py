"""Shared utilities: checkpoints, run directories, devices."""

from ganloc.utils.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from ganloc.utils.rundir import new_run_dir, resolve_device

__all__ = ["CheckpointError", "load_checkpoint", "new_run_dir", "resolve_device", "save_checkpoint"]
