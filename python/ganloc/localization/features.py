"""The fused-map read-out a map is built with, and the generator it reads, named by digest.

A :class:`Readout` says how fused maps come out of a CycleGAN generator: which layers, at
which tap, at which input and output size, and (fitted fusion, beyond the paper) with
which channel weights. :class:`FusedFeatures` pairs a read-out with a generator and
extracts maps; its :attr:`~FusedFeatures.identity` (the generator file's SHA-256 and the
read-out's) is what a :class:`~ganloc.localization.Map` records, so a map is never
queried with features of another network.

Sources of a :class:`FusedFeatures`:

* :meth:`FusedFeatures.bundled`: the generator that ships with ganloc
  (``ganloc/weights/demo/``) and the read-out fitted with it (``readout.json`` beside it);
* :meth:`FusedFeatures.from_run`: a finished ``ganloc experiment`` / ``demo`` /
  ``select-layer`` run directory (its train-gan generator and select-layer result);
* :meth:`FusedFeatures.from_files`: a generator file and a read-out JSON file.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union

import numpy as np

from ganloc.exceptions import CheckpointError, MapError, ParameterError, ShapeError
from ganloc.models.bundle import BUNDLE_DIR, FILES, READOUT, verify_bundle, weights_dir

__all__ = ["BUNDLED_READOUT", "FusedFeatures", "MapError", "Readout"]

#: The read-out fitted with the bundled generator (written by ``python -m
#: ganloc.localization.features RUN_DIR`` from the demo's select-layer stage).
BUNDLED_READOUT = BUNDLE_DIR / READOUT

PathLike = Union[str, Path]


def _size(v: Any, name: str) -> Union[int, tuple[int, int]]:
    if isinstance(v, (list, tuple)) and len(v) == 2:
        return (int(v[0]), int(v[1]))
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return int(v)
    raise ParameterError(f"{name}: expected an int or [h, w], got {v!r}")


@dataclass(frozen=True)
class Readout:
    """How fused maps are read out of a generator (see :class:`ganloc.features.FeatureExtractor`).

    Args:
        layers: Layer names, best first (several = scores averaged over layers).
        tap: ``"conv"``, ``"norm"`` or ``"relu"``.
        out_size: Fused map size (int or (h, w)).
        image_size: Network input size (int or (H, W)).
        weights: Layer -> (C, K) fitted channel weights (fitted fusion), or None for the
            paper's channel sum (then exactly one layer).
    """

    layers: tuple[str, ...]
    tap: str = "conv"
    out_size: Union[int, tuple[int, int]] = 64
    image_size: Union[int, tuple[int, int]] = 128
    weights: Optional[Mapping[str, np.ndarray]] = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not self.layers:
            raise ParameterError("readout.layers: at least one layer is needed")
        if self.weights is None and len(self.layers) != 1:
            raise ParameterError("readout.layers: the channel sum reads exactly one layer; "
                                 "several layers need fitted weights")
        if self.weights is not None:
            missing = [ly for ly in self.layers if ly not in self.weights]
            if missing:
                raise ParameterError(f"readout.weights: no weights for layers {missing}")
            for ly in self.layers:
                w = np.asarray(self.weights[ly])
                if w.ndim != 2 or not np.all(np.isfinite(w)):
                    raise ParameterError(f"readout.weights[{ly!r}]: expected finite (C, K) "
                                         f"weights, got shape {w.shape}")

    @property
    def groups(self) -> Optional[list[int]]:
        """Maps per layer (fitted fusion), None for one (N, h, w) map per image."""
        if self.weights is None:
            return None
        return [int(np.asarray(self.weights[ly]).shape[1]) for ly in self.layers]

    def to_dict(self) -> dict[str, Any]:
        """JSON form (weights as nested lists)."""
        return {"layers": list(self.layers), "tap": self.tap,
                "out_size": list(self.out_size) if isinstance(self.out_size, tuple)
                else self.out_size,
                "image_size": list(self.image_size) if isinstance(self.image_size, tuple)
                else self.image_size,
                "weights": None if self.weights is None else
                {ly: np.asarray(self.weights[ly], np.float32).tolist() for ly in self.layers}}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "readout") -> Readout:
        """Inverse of :meth:`to_dict`.

        Raises:
            ParameterError: A missing or malformed field (naming ``where``).
        """
        try:
            w = d.get("weights")
            return cls(layers=tuple(str(x) for x in d["layers"]), tap=str(d.get("tap", "conv")),
                       out_size=_size(d.get("out_size", 64), f"{where}.out_size"),
                       image_size=_size(d.get("image_size", 128), f"{where}.image_size"),
                       weights=None if w is None else
                       {str(k): np.asarray(v, np.float32) for k, v in w.items()})
        except (KeyError, TypeError, AttributeError, ValueError) as e:
            if isinstance(e, ParameterError):
                raise
            raise ParameterError(f"{where}: not a ganloc read-out ({e})") from None

    @classmethod
    def from_selection(cls, selection: Mapping[str, Any],
                       features: Mapping[str, Any]) -> Readout:
        """The read-out of a run: its select-layer result and its ``features`` table."""
        if selection.get("fusion") == "fitted":
            layers = tuple(selection["layers"])
            weights = {ly: np.asarray(selection["layers"][ly]["weights"], np.float32)
                       for ly in layers}
        else:
            layers, weights = (str(selection["best_layer"]),), None
        return cls(layers=layers, tap=str(features["tap"]),
                   out_size=_size(features["out_size"], "features.out_size"),
                   image_size=_size(features["image_size"], "features.image_size"),
                   weights=weights)

    @property
    def sha256(self) -> str:
        """Digest of the canonical JSON form (weights rounded to float32)."""
        text = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


class FusedFeatures:
    """A generator and a :class:`Readout`: fused maps of images, and their score matrices.

    Args:
        generator: G_AB (:class:`ganloc.models.cyclegan.ResnetGenerator`).
        readout: The read-out.
        generator_sha256: SHA-256 of the file the generator was loaded from.
        source: Where it came from (``"bundled"``, a path or a run directory), for messages
            and for :meth:`resolve`.
        device: Torch device (None = CUDA when available).
        batch_size: Images per forward pass.
    """

    def __init__(self, generator: Any, readout: Readout, *, generator_sha256: str,
                 source: str, device: Optional[str] = None, batch_size: int = 16) -> None:
        from ganloc.features import FeatureExtractor

        self.generator = generator
        self.readout = readout
        self._noted: set[tuple[int, ...]] = set()
        self.generator_sha256 = generator_sha256
        self.source = source
        self._fx = FeatureExtractor(generator, layers=readout.layers, tap=readout.tap,
                                    out_size=readout.out_size, image_size=readout.image_size,
                                    device=device, batch_size=batch_size,
                                    weights=None if readout.weights is None else
                                    dict(readout.weights))

    @property
    def identity(self) -> dict[str, str]:
        """``{"generator_sha256", "readout_sha256"}``: what a map built with these records."""
        return {"generator_sha256": self.generator_sha256,
                "readout_sha256": self.readout.sha256}

    def extract(self, images: Any, progress: bool = False) -> np.ndarray:
        """Fused maps of ``images`` ((N, H, W, 3) uint8 RGB or a list of such images).

        Returns:
            (N, h, w) float32, or (N, K, h, w) for a fitted read-out (all layers stacked).
        """
        self._note_size(images)
        self._fx.progress = progress
        maps = self._fx.extract(images)
        if self.readout.weights is None:
            return np.asarray(maps[self.readout.layers[0]], np.float32)
        return np.concatenate([np.asarray(maps[ly], np.float32) for ly in self.readout.layers],
                              axis=1)

    def _note_size(self, images: Any) -> None:
        """Say once when images are resized to another input size than the read-out's."""
        from ganloc._logging import logger

        size = self.readout.image_size
        want = (size, size) if isinstance(size, int) else tuple(size)
        shapes = {tuple(np.shape(im)[:2]) for im in images} if isinstance(images, list) \
            else {tuple(np.shape(images)[1:3])}
        other = sorted(s for s in shapes if s != want)
        if other and other[0] not in self._noted:
            self._noted.add(other[0])
            logger.info("fused maps: images of %d x %d are resized to the read-out's input "
                        "%d x %d (the size the weights were fitted at)", *other[0], *want)

    def score(self, q: np.ndarray, db: np.ndarray, **options: Any) -> np.ndarray:
        """(Q, D) SSIM scores of fused maps (:func:`ganloc.features.fused_score_matrix`)."""
        from ganloc.features import fused_score_matrix

        return fused_score_matrix(q, db, groups=self.readout.groups, **options)

    @staticmethod
    def prepare(fused: np.ndarray, **options: Any) -> np.ndarray:
        """Database fused maps prepared for :meth:`score_prepared` (`ganloc.prepare_database`).

        Args:
            fused: (N, h, w) or (N, K, h, w) fused maps.
            options: ``threads`` (the SSIM options are :meth:`score`'s defaults).

        Returns:
            (N, P) or (N, K, P) uint32 prepared rows.
        """
        from ganloc.evaluation.ssim import prepare_database

        f = np.asarray(fused)
        if f.ndim == 3:
            return prepare_database(f, **options)
        return np.stack([prepare_database(f[:, k], **options) for k in range(f.shape[1])],
                        axis=1)

    def score_prepared(self, q: np.ndarray, prepared: np.ndarray,
                       rows: Optional[np.ndarray] = None, **options: Any) -> np.ndarray:
        """:meth:`score` of query maps against prepared database rows (the same scores).

        Args:
            q: (Q, h, w) or (Q, K, h, w) query fused maps.
            prepared: (D, P) or (D, K, P) rows from :meth:`prepare` (memory-mapped is fine).
            rows: Optional database indices to score (in that order); None = all.
            options: ``threads``.

        Returns:
            (Q, R) float32 scores.
        """
        from ganloc.evaluation.ssim import score_prepared
        from ganloc.features.weights import combine_map_scores

        qa = np.asarray(q)
        if qa.ndim == 3:
            return score_prepared(qa, prepared, rows=rows, **options)
        return combine_map_scores(
            lambda k: score_prepared(qa[:, k], prepared[:, k], rows=rows, **options),
            qa.shape[1], self.readout.groups)

    # ------------------------------------------------------------------ sources
    @classmethod
    def from_files(cls, generator: PathLike, readout: Union[PathLike, Readout], *,
                   source: Optional[str] = None, device: Optional[str] = None) -> FusedFeatures:
        """A generator file (ganloc checkpoint or ``latest_net_G_A.pth``) and a read-out.

        Raises:
            MapError: A missing or unreadable file (naming it).
        """
        from ganloc.models.cyclegan import load_generator
        from ganloc.utils.files import file_sha256

        gpath = Path(generator)
        if not gpath.is_file():
            raise MapError(f"generator: no such file: {gpath}")
        try:
            gen = load_generator(gpath)
            digest = file_sha256(gpath)
        except (CheckpointError, OSError, KeyError, RuntimeError) as e:
            raise MapError(f"generator: {gpath} holds no loadable CycleGAN generator: "
                           f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        rname = "the read-out"
        if not isinstance(readout, Readout):
            rpath = Path(readout)
            rname = str(rpath)
            try:
                readout = Readout.from_dict(json.loads(rpath.read_text()), str(rpath))
            except (OSError, ValueError) as e:
                raise MapError(f"readout: cannot read {rpath}: {e}") from None
        try:
            return cls(gen, readout, generator_sha256=digest, source=source or str(gpath),
                       device=device)
        except (ParameterError, ShapeError) as e:
            raise MapError(f"readout: {rname} does not fit the generator {gpath}: "
                           f"{e}") from None

    @classmethod
    def bundled(cls, device: Optional[str] = None) -> FusedFeatures:
        """The demo generator that ships with ganloc and the read-out fitted with it."""
        return cls.named("bundled", device)

    @classmethod
    def named(cls, name: str, device: Optional[str] = None) -> FusedFeatures:
        """Pretrained weights that ship with ganloc (:func:`ganloc.models.bundle.weight_names`).

        Args:
            name: ``"demo"`` (= ``"bundled"``), ``"nordland-64x32"``, ...
            device: Torch device.

        Raises:
            MapError: An unknown name (listing the known ones), or a missing or changed
                file of the set (its sha256 differs from the set's manifest).
        """
        try:
            d = weights_dir(name)
            man = verify_bundle(d)
        except CheckpointError as e:
            raise MapError(f"weights {name!r}: {e}") from None
        readout = d / READOUT
        if READOUT not in man["files"] or not readout.is_file():
            raise MapError(f"weights {name!r}: {d} has no verified read-out ({READOUT})")
        return cls.from_files(d / FILES[0], readout, source=name, device=device)

    @classmethod
    def from_run(cls, run_dir: PathLike, device: Optional[str] = None) -> FusedFeatures:
        """The generator and read-out of a finished run directory (its select-layer stage).

        Raises:
            MapError: Not a run directory, or its train-gan / select-layer stage unfinished.
        """
        run = Path(run_dir)
        stages = {}
        try:
            cfg = json.loads((run / "config.json").read_text())
            for name in ("train-gan", "select-layer"):
                st = json.loads((run / name / "stage.json").read_text())
                if st.get("status") != "done":
                    raise MapError(f"--run: {run}/{name} has not finished")
                stages[name] = st["result"]
            readout = Readout.from_selection(stages["select-layer"], cfg["features"])
            checkpoint = run / stages["train-gan"]["checkpoint"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise MapError(f"--run: {run} is not a finished ganloc run directory with "
                           f"select-layer results ({e})") from None
        return cls.from_files(checkpoint, readout, source=str(run.resolve()), device=device)

    @classmethod
    def resolve(cls, source: str, device: Optional[str] = None) -> FusedFeatures:
        """:meth:`named` for a shipped weights name (or ``"bundled"``), else :meth:`from_run`."""
        from ganloc.models.bundle import ALIASES, weight_names

        if source in ALIASES or source in weight_names():
            return cls.named(source, device)
        return cls.from_run(source, device)


#: How the demo bundle's read-out was made.
DEMO_READOUT_COMMAND = ("ganloc select-layer --preset cpu-demo --set "
                        "'gan.weights=\"bundled\"' && python -m "
                        "ganloc.localization.features RUN_DIR")


def export_readout(run_dir: PathLike, out: PathLike = BUNDLED_READOUT,
                   command: str = DEMO_READOUT_COMMAND) -> Path:
    """Write the read-out of a run directory (its select-layer result) as JSON, atomically.

    When ``out`` lies in a weights folder (one with a ``manifest.json``), its sha256 is
    recorded there.
    """
    from ganloc.models.bundle import record_file
    from ganloc.utils.files import atomic_file

    run = Path(run_dir)
    cfg = json.loads((run / "config.json").read_text())
    sel = json.loads((run / "select-layer" / "stage.json").read_text())["result"]
    readout = Readout.from_selection(sel, cfg["features"])
    out = Path(out)
    with atomic_file(out) as f:
        f.write((json.dumps({**readout.to_dict(), "command": command},
                            indent=1, sort_keys=True) + "\n").encode())
    if (out.parent / "manifest.json").is_file():
        record_file(out.parent, out.name)
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m ganloc.localization.features RUN_DIR [--out FILE]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m ganloc.localization.features",
                                 description="export a run's fused-map read-out as JSON")
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--out", type=Path, default=BUNDLED_READOUT)
    args = ap.parse_args(argv)
    print(export_readout(args.run_dir, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
