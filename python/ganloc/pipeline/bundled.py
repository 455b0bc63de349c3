"""The CycleGAN generator that ships with ganloc, so ``ganloc demo`` need not train one.

``ganloc demo`` uses it when its configuration is the one the generator was trained for
(``gan.weights = "bundled"``, :func:`choose_demo_weights`); ``ganloc demo --train`` trains
from scratch instead. The
bundle is the output of ganloc's own ``train-gan`` stage, exported by::

    python -m ganloc.pipeline.bundled "$(ganloc train-gan --preset cpu-demo | tail -n 1)"

(``ganloc train-gan`` prints its new run directory last.)

Files of a bundle folder (:data:`FILES`, ``ganloc/weights/demo/`` in the package):
``latest_net_G_A.pth`` (G_AB, a bare state_dict), the training run's ``loss_curve.png`` and
``translations.png``, and ``manifest.json``: the *identity* of the training
(:func:`gan_identity`: the gan table, seed, data and place-term input, everything the
train-gan stage's result depends on), the resolved CycleGAN config, the command, and each
file's sha256. A configuration matches a bundle when its identity equals the manifest's,
so a bundle is never used for a training it did not come from.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.models.bundle import BUNDLE_DIR, FILES, verify_bundle
from ganloc.utils.files import atomic_file, copy_atomic, file_sha256

__all__ = ["BUNDLE_DIR", "FILES", "choose_demo_weights", "export_bundle", "gan_identity",
           "load_manifest", "mismatch"]

_COMMAND = ('python -m ganloc.pipeline.bundled '
            '"$(ganloc train-gan --preset cpu-demo | tail -n 1)"')


def gan_identity(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """What a trained generator depends on: the train-gan stage's key, by content.

    The stage's own key names the synthetic route by its stage token (random per
    rendering); here the synth table stands for it, so the identity is the same on every
    machine and in every run directory. ``gan.weights`` itself is left out.
    """
    from ganloc.pipeline.components import place_input
    from ganloc.pipeline.dataset import data_identity

    d = cfg["data"]
    ident: dict[str, Any] = json.loads(json.dumps({
        "gan": {k: v for k, v in cfg["gan"].items() if k != "weights"},
        "seed": cfg["seed"], "data": data_identity(cfg), "range": list(d["train_range"]),
        "synth": cfg["synth"] if d["kind"] == "synthetic" else None,
        **place_input(cfg)}))  # as stored in a manifest: lists, not tuples
    return ident


def load_manifest(bundle: Optional[Path] = None) -> dict[str, Any]:
    """The manifest of ``bundle`` (default :data:`BUNDLE_DIR`), its files checked by sha256.

    Raises:
        ParameterError: No bundle there, an unreadable manifest, a missing or changed file.
    """
    try:
        return verify_bundle(bundle if bundle is not None else BUNDLE_DIR)
    except CheckpointError as e:
        raise ParameterError(f"gan.weights = 'bundled': {e}") from None


def _first_difference(a: Any, b: Any, where: str = "") -> Optional[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}{k}"
            diff = _first_difference(a[k], b[k], f"{where}{k}.")
            if diff is not None:
                return diff
        return None
    return None if a == b else where.rstrip(".") or "(all)"


def mismatch(cfg: Mapping[str, Any], bundle: Optional[Path] = None) -> Optional[str]:
    """None when ``cfg`` trains what the bundle holds, else the first differing setting."""
    man = load_manifest(bundle)
    return _first_difference(gan_identity(cfg), man["identity"])


def choose_demo_weights(cfg: dict[str, Any], train: bool = False,
                        resume: Optional[Path] = None) -> Optional[str]:
    """``ganloc demo``'s generator: the bundled one when it was trained with ``cfg``.

    Sets ``gan.weights = "bundled"`` unless ``train`` is set, ``gan.weights`` is already
    set, or the configuration differs from the bundle's (then the demo trains). A resumed
    demo (``resume`` without ``train``) keeps the choice its run directory was started
    with, so it never swaps a generator it trained for the bundled one.

    Args:
        cfg: The resolved configuration; its ``gan.weights`` is set in place.
        train: Train the CycleGAN from scratch (``ganloc demo --train``).
        resume: The run directory a resumed demo continues (``--resume RUN_DIR``).

    Returns:
        For the user, which generator the demo uses and why; None when there was nothing
        to choose (``train``, ``gan.weights`` given, or a resumed run's choice kept).
    """
    if train or cfg["gan"]["weights"]:
        return None
    if resume is not None:
        try:
            started = json.loads((Path(resume) / "config.json").read_text())["gan"]
        except (OSError, ValueError, KeyError, TypeError):
            started = None
        if isinstance(started, dict):
            cfg["gan"]["weights"] = str(started.get("weights", ""))
            return None
    try:
        diff = mismatch(cfg)
    except ParameterError as e:
        return f"training the CycleGAN ({e})"
    if diff is None:
        cfg["gan"]["weights"] = "bundled"
        return ("using the CycleGAN generator bundled with ganloc (trained with this "
                "configuration; --train trains it from scratch)")
    return (f"training the CycleGAN (the bundled generator was trained with the default "
            f"demo configuration; this one differs in {diff!r})")


def export_bundle(run_dir: Path, out: Optional[Path] = None, command: str = _COMMAND,
                  description: str = "") -> Path:
    """Write a bundle from a finished run directory whose train-gan stage trained.

    When the run's select-layer stage finished too, its read-out is exported beside the
    generator (``readout.json``, :func:`ganloc.localization.features.export_readout`):
    the pair is then a complete pretrained weights set (``gan.weights = NAME``).

    Args:
        run_dir: A ``ganloc train-gan`` / ``select-layer`` / ``experiment`` / ``demo`` run
            directory.
        out: Bundle folder (default :data:`BUNDLE_DIR`); created, files replaced
            atomically, the manifest last.
        command: The command that reproduces the bundle (recorded in the manifest).
        description: What the weights are for (recorded in the manifest).

    Returns:
        The bundle folder.

    Raises:
        ParameterError: No finished, trained train-gan stage in ``run_dir``.
    """
    run_dir = Path(run_dir)
    try:
        cfg = json.loads((run_dir / "config.json").read_text())
        stage = json.loads((run_dir / "train-gan" / "stage.json").read_text())
    except (OSError, ValueError) as e:
        raise ParameterError(f"run_dir: {run_dir} is not a ganloc run directory ({e})") from None
    res = stage.get("result") or {}
    if stage.get("status") != "done" or res.get("weights"):
        raise ParameterError(f"run_dir: {run_dir}/train-gan did not finish a training")
    gan = run_dir / res["run_dir"]
    dest = Path(out) if out is not None else BUNDLE_DIR
    dest.mkdir(parents=True, exist_ok=True)
    files = {}
    for name in FILES:
        copy_atomic(gan / name, dest / name)
        files[name] = file_sha256(dest / name)
    man = {"identity": gan_identity(cfg), "config": res.get("config") or {},
           "command": command, "files": files}
    if description:
        man["description"] = description
    with atomic_file(dest / "manifest.json") as f:
        f.write((json.dumps(man, indent=2, sort_keys=True) + "\n").encode())
    try:
        sel = json.loads((run_dir / "select-layer" / "stage.json").read_text())
    except (OSError, ValueError):
        sel = {}
    if sel.get("status") == "done":
        from ganloc.localization.features import export_readout
        from ganloc.models.bundle import READOUT

        export_readout(run_dir, dest / READOUT, command)
    return dest


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m ganloc.pipeline.bundled RUN_DIR [--out DIR]``."""
    ap = argparse.ArgumentParser(prog="python -m ganloc.pipeline.bundled",
                                 description="export a train-gan run's generator as the "
                                             "bundle ganloc demo uses")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, default=None,
                    help=f"bundle folder (default: {BUNDLE_DIR})")
    ap.add_argument("--command", default=_COMMAND,
                    help="the command that reproduces the bundle (for its manifest)")
    ap.add_argument("--description", default="", help="what the weights are for")
    args = ap.parse_args(argv)
    try:
        print(export_bundle(args.run_dir, args.out, args.command, args.description))
    except ParameterError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
