"""The pretrained weights that ship with ganloc, and their integrity check.

Each named set lives in ``ganloc/weights/<name>/``: a CycleGAN generator G_AB
(``latest_net_G_A.pth``), the fused-map read-out fitted with it (``readout.json``: layers,
channel weights, sizes) and ``manifest.json`` (what it was trained on, the command that
reproduces it, every file's sha256). The sets (:func:`weight_names`):

* ``demo`` (also called ``"bundled"``): trained on ganloc's synthetic demo route; the
  pipeline uses it for ``ganloc demo`` when the configuration is the one it was trained
  with (:mod:`ganloc.pipeline.bundled`).
* ``nordland-64x32``: trained on real 64 x 32 Nordland summer / winter frames, for use on
  Nordland-like frames with no training (``gan.weights = "nordland-64x32"``,
  ``ganloc map build --weights nordland-64x32``, ``ganloc extract --weights ...``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Optional

from ganloc.exceptions import CheckpointError
from ganloc.utils.files import file_sha256

__all__ = ["BUNDLE_DIR", "FILES", "READOUT", "WEIGHTS_ROOT", "record_file", "verify_bundle",
           "weight_names", "weights_dir"]

#: The folder of every shipped weights set.
WEIGHTS_ROOT = Path(__file__).resolve().parent.parent / "weights"
#: The demo bundle inside the installed package.
BUNDLE_DIR = WEIGHTS_ROOT / "demo"
#: Another name of the demo bundle (``gan.weights = "bundled"``).
ALIASES = {"bundled": "demo"}
#: Files of a bundle besides ``manifest.json`` (the generator first).
FILES = ("latest_net_G_A.pth", "loss_curve.png", "translations.png")
#: The read-out fitted with the bundled generator (:mod:`ganloc.localization.features`).
READOUT = "readout.json"


def weight_names() -> list[str]:
    """The names of the shipped weights sets (folders of :data:`WEIGHTS_ROOT` with a manifest)."""
    if not WEIGHTS_ROOT.is_dir():
        return []
    return sorted(p.name for p in WEIGHTS_ROOT.iterdir() if (p / "manifest.json").is_file())


def weights_dir(name: str) -> Path:
    """The folder of the shipped weights ``name`` (``"bundled"`` = ``"demo"``).

    Raises:
        CheckpointError: An unknown name (the message lists the known ones).
    """
    if not isinstance(name, str):
        raise CheckpointError(f"weights: expected a name, got {type(name).__name__}")
    real = ALIASES.get(name, name)
    known = weight_names()
    if real not in known or "/" in real or real.startswith("."):
        raise CheckpointError(f"weights: unknown name {name!r}; ganloc ships "
                              f"{', '.join(repr(k) for k in known) or 'none'}"
                              f" (and 'bundled' = 'demo')")
    return WEIGHTS_ROOT / real


def verify_bundle(bundle: Optional[Path | str] = None) -> dict[str, Any]:
    """The manifest of a weights set, its files checked by sha256.

    Args:
        bundle: A weights name (:func:`weight_names`), a folder, or None (the demo bundle).

    Raises:
        CheckpointError: An unknown name, no bundle there, an unreadable manifest, a
            missing or changed file (naming it).
    """
    d = weights_dir(bundle) if isinstance(bundle, str) else (
        Path(bundle) if bundle is not None else BUNDLE_DIR)
    path = d / "manifest.json"
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read {path}: {e}") from None
    if not isinstance(man, dict) or not isinstance(man.get("files"), dict) \
            or "identity" not in man:
        raise CheckpointError(f"{path} is not a ganloc bundle manifest")
    for name, digest in man["files"].items():
        try:
            ok = file_sha256(d / name) == digest
        except OSError:
            ok = False
        if not ok:
            raise CheckpointError(f"{d / name} is missing or differs from its sha256 in {path}")
    return man


def record_file(bundle: Path, name: str) -> None:
    """Add (or update) ``name``'s sha256 in the manifest of the weights folder ``bundle``.

    Raises:
        CheckpointError: ``bundle`` has no readable manifest.
    """
    from ganloc.utils.files import atomic_file

    path = Path(bundle) / "manifest.json"
    try:
        man = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"cannot read {path}: {e}") from None
    man.setdefault("files", {})[name] = file_sha256(Path(bundle) / name)
    with atomic_file(path) as f:
        f.write((json.dumps(man, indent=2, sort_keys=True) + "\n").encode())
