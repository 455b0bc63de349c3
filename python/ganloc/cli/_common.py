"""What the command modules share: the help format, the configuration flags, ``--out``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Optional

__all__ = ["FMT", "check_out", "config_args", "resolve", "save_npy"]

#: Every parser's help formatter: defaults shown.
FMT = argparse.ArgumentDefaultsHelpFormatter


def config_args(p: argparse.ArgumentParser, default_preset: Optional[str]) -> None:
    """Add ``--config`` / ``--preset`` / ``--set`` (read by :func:`resolve`) to ``p``."""
    from ganloc import presets

    p.add_argument("--config", type=Path, help="TOML configuration file "
                   "(tables: data, synth, gan, features, experiment, pose, localize)")
    p.add_argument("--preset", default=default_preset, choices=presets.names("pipeline"),
                   help="named pipeline preset applied before the file (default: the "
                        "file's, else cpu-demo); its CycleGAN / PoseNet tables name the "
                        "component presets (gan.preset: "
                        f"{', '.join(presets.names('cyclegan'))}; pose.preset: "
                        f"{', '.join(presets.names('posenet'))})")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE",
                   help="override one setting (TOML value syntax), repeatable; e.g. "
                        "--set gan.overrides.n_iters=1000 --set data.root=/data/nordland")


def resolve(args: argparse.Namespace) -> dict[str, Any]:
    """The configuration of :func:`config_args`' flags (and ``--device``), checked."""
    from ganloc.pipeline.config import load_config, parse_override
    from ganloc.pipeline.experiment import check_config

    overrides = tuple(parse_override(o) for o in args.overrides)
    if getattr(args, "device", None):
        overrides += ({"device": args.device},)
    cfg = load_config(args.config, preset=args.preset, overrides=overrides)
    check_config(cfg)
    return cfg


def check_out(path: Path) -> None:
    """Fail before any work when ``--out`` cannot be written."""
    if path.is_dir():
        raise IsADirectoryError(f"--out: {path} is a directory, expected a .npy file name")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"--out: folder not found: {path.parent}")


def save_npy(path: Path, arr: Any) -> Path:
    """Write ``arr`` to exactly ``path`` (no ``.npy`` appended) atomically.

    :func:`ganloc.utils.files.atomic_npy`, after :func:`check_out` once more (the folder
    may have gone during the work).
    """
    from ganloc.utils.files import atomic_npy

    check_out(path)
    return atomic_npy(path, arr)
