"""The files of a resumable training run (NetVLAD, PoseNet): ``last.pt`` and ``loss_log.csv``.

:func:`open_run` names a run directory's checkpoint and loss log and loads the checkpoint
when there is one to continue; what a checkpoint must hold to be resumed is the trainer's
own check.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, NamedTuple, Optional, Union

from ganloc.utils.checkpoint import load_checkpoint

__all__ = ["RunFiles", "open_run"]


class RunFiles(NamedTuple):
    """A run's directory, checkpoint and loss log, and the checkpoint to continue.

    The paths are None without a run directory; ``state`` is None unless a run is continued.
    """

    run_dir: Optional[Path]
    checkpoint: Optional[Path]
    log: Optional[Path]
    state: Optional[dict[str, Any]]


def open_run(run_dir: Union[str, os.PathLike[str], None], resume: bool) -> RunFiles:
    """The files of ``run_dir`` (``last.pt``, ``loss_log.csv``), the checkpoint loaded if any.

    Args:
        run_dir: The run directory, or None (a run that writes nothing).
        resume: Whether an existing checkpoint may be continued.

    Raises:
        FileExistsError: ``run_dir`` holds a checkpoint and ``resume`` is False.
        CheckpointError: The checkpoint cannot be read (:func:`load_checkpoint`).
    """
    rd = Path(run_dir) if run_dir is not None else None
    ckpt_path = rd / "last.pt" if rd is not None else None
    log_path = rd / "loss_log.csv" if rd is not None else None
    state = None
    if ckpt_path is not None and ckpt_path.exists():
        if not resume:
            raise FileExistsError(f"run_dir: {rd} already holds a checkpoint; pass resume=True "
                                  "to continue it or choose a new directory")
        state = load_checkpoint(ckpt_path)
    return RunFiles(rd, ckpt_path, log_path, state)
