"""Run directories that never overwrite earlier runs, and device selection."""

from __future__ import annotations

import datetime as _dt
import os
from pathlib import Path
from typing import Optional, Union

import torch

from ganloc.exceptions import ParameterError

__all__ = ["DEVICE_TYPES", "check_device_name", "new_run_dir", "resolve_device"]

#: The device types ganloc runs on.
DEVICE_TYPES = ("cpu", "cuda")


def new_run_dir(root: Union[str, os.PathLike[str]], name: str) -> Path:
    """Create ``root/name/YYYY-mm-dd_HH-MM-SS[-k]/`` and return it.

    The directory is created with ``exist_ok=False``; when a run of the same second exists,
    a ``-1``, ``-2``, ... suffix is added, so an earlier run is never overwritten.

    Args:
        root: Parent of all runs.
        name: Run family name (e.g. ``"cyclegan"``).

    Returns:
        The new, empty directory.
    """
    base = Path(root) / name
    base.mkdir(parents=True, exist_ok=True)
    stamp = _dt.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    for k in range(10_000):
        d = base / (stamp if k == 0 else f"{stamp}-{k}")
        try:
            d.mkdir(exist_ok=False)
        except FileExistsError:
            continue
        return d
    raise FileExistsError(f"cannot create a new run directory under {base}")


def check_device_name(device: Optional[str], what: str) -> Optional[torch.device]:
    """Check that ``device`` names a device ganloc runs on (not that it is present).

    Args:
        device: ``None``/``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.
        what: The setting's name, for the message.

    Returns:
        The device (None for ``None``/``"auto"``).

    Raises:
        ParameterError: Not a torch device name, or another type (``"meta"``, ``"mps"``).
    """
    if device is None or device == "auto":
        return None
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ParameterError(f"{what}: {device!r} is not a torch device name; expected "
                             "auto, cpu, cuda or cuda:N") from e
    if dev.type not in DEVICE_TYPES:
        raise ParameterError(f"{what}: {device!r} is not a device ganloc runs on; expected "
                             "auto, cpu, cuda or cuda:N")
    return dev


def resolve_device(device: Optional[str] = None) -> torch.device:
    """Pick the torch device: ``None``/``"auto"`` = CUDA when available, else CPU.

    Args:
        device: ``None``, ``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"``.

    Returns:
        The device.

    Raises:
        ParameterError: A CUDA device was asked for but none is available, or the name is
            not a device ganloc runs on (:func:`check_device_name`).
    """
    if device is None or device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = check_device_name(device, "device")
    assert dev is not None  # (None only for None / "auto", handled above)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ParameterError(f"device: {device!r} was asked for but no CUDA GPU is available")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ParameterError(f"device: {device!r} does not exist "
                             f"({torch.cuda.device_count()} CUDA devices)")
    return dev
