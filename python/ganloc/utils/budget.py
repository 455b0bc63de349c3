"""Expected CPU training time, told to the user before a long run starts."""

from __future__ import annotations

import torch

from ganloc._logging import logger

__all__ = ["CYCLEGAN_PAPER_CPU_SECONDS", "POSENET_PAPER_CPU_SECONDS", "estimate_seconds",
           "warn_cpu_duration"]

#: Seconds per iteration of the paper CycleGAN (ngf 64, 9 blocks, 256 x 256, batch 1) on the
#: 2-core development CPU (bf16 autocast; median of 3 steps after a warm-up, 2026-12-15).
CYCLEGAN_PAPER_CPU_SECONDS = 3.6

#: Seconds per iteration of the paper PoseNet (GoogLeNet, 256 x 256, batch 75) on the same
#: CPU (1 thread, benches/README.md "PoseNet speed": 0.029 it/s).
POSENET_PAPER_CPU_SECONDS = 34.0


def estimate_seconds(per_iteration: float, scale: float, iterations: int) -> float:
    """``per_iteration * scale * iterations``: the reference time scaled by a cost ratio.

    ``scale`` is the configuration's cost relative to the reference network (e.g. the
    ratio of (width x input side)^2 x batch, which convolution cost follows).
    """
    return float(per_iteration) * float(scale) * max(int(iterations), 0)


def _duration(seconds: float) -> str:
    if seconds >= 2 * 86400:
        return f"{seconds / 86400:.1f} days"
    if seconds >= 2 * 3600:
        return f"{seconds / 3600:.0f} hours"
    return f"{seconds / 60:.0f} minutes"


def warn_cpu_duration(what: str, device: torch.device, seconds: float, iterations: int,
                      hint: str, threshold: float = 3600.0) -> bool:
    """Log one warning line when a CPU run is expected to take longer than ``threshold``.

    Args:
        what: The run, e.g. ``"CycleGAN preset 'paper'"``.
        device: The device the run will use (only CPU runs warn).
        seconds: Expected duration (:func:`estimate_seconds`).
        iterations: Iterations still to run (for the message).
        hint: What to use instead, e.g. ``"--preset cpu-demo"``.
        threshold: Warn above this many seconds.

    Returns:
        Whether a warning was logged.
    """
    if device.type != "cpu" or seconds <= threshold:
        return False
    logger.warning("%s on the CPU: %d iterations will take about %s (measured on a 2-core "
                   "CPU); use a GPU (--device cuda) or a smaller preset (%s)", what,
                   iterations, _duration(seconds), hint)
    return True
