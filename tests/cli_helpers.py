"""What the command-line tests share: ``ganloc`` in process, and tiny NetVLAD weights."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch
from ganloc.cli import main
from ganloc.models.netvlad_weights import vgg16_conv_indices

#: Output channels of the 13 VGG16 convolutions of :func:`tiny_netvlad_weights`.
NETVLAD_CH = [4, 4, 8, 8, 16, 16, 16, 32, 32, 32, 32, 32, 32]


def run_cli(capsys: pytest.CaptureFixture[str], *args: str,
            ignore: tuple[str, ...] = ()) -> tuple[int, str, list[str]]:
    """``ganloc ARGS`` in process: (exit status, stdout, the non-blank stderr lines).

    Args:
        capsys: The test's capture.
        args: The command line, without ``ganloc``.
        ignore: Prefixes of stderr lines that are not messages (progress bars, log records).
    """
    try:
        rc = main(list(args))
    except SystemExit as e:  # argparse
        rc = int(e.code or 0)
    cap = capsys.readouterr()
    return rc, cap.out, [ln for ln in cap.err.splitlines()
                         if ln.strip() and not (ignore and ln.startswith(ignore))]


def tiny_netvlad_weights(path: Path, **extra: Any) -> Path:
    """pytorch-NetVlad weights (``{"state_dict": ...}`` plus ``extra``) of a tiny VGG16:
    :data:`NETVLAD_CH` channels, 3 clusters, seeded; 96-dimensional descriptors."""
    g = torch.Generator().manual_seed(0)
    sd, cin = {}, 3
    for i, cout in zip(vgg16_conv_indices(), NETVLAD_CH):
        sd[f"encoder.{i}.weight"] = torch.randn(cout, cin, 3, 3, generator=g) * 0.3
        sd[f"encoder.{i}.bias"] = torch.zeros(cout)
        cin = cout
    sd["pool.conv.weight"] = torch.randn(3, 32, 1, 1, generator=g)
    sd["pool.centroids"] = torch.rand(3, 32, generator=g)
    torch.save({"state_dict": sd, **extra}, path)
    return path
