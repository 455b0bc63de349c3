"""Stage ``train-gan``: the multi-condition CycleGAN (domain A = several conditions).

With ``gan.weights`` set nothing is trained: G_AB comes from that file, from the generator
bundled with ganloc for the demo (``"bundled"``, :mod:`ganloc.pipeline.bundled`, only for
the configuration it was trained with), or from a named pretrained set that ships with
ganloc (``"nordland-64x32"``, ``"demo"``: :mod:`ganloc.models.bundle`, for any data), copied
into the stage folder so the run directory stays self-contained.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping, Optional

from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.utils.files import copy_atomic, file_sha256

if TYPE_CHECKING:
    from ganloc.models.cyclegan import ResnetGenerator
    from ganloc.pipeline.stages import Context

NAME = "train-gan"
SUMMARY = "gan"
#: Under DDP every rank trains (:class:`ganloc.training.CycleGANTrainer` uses DDP).
COLLECTIVE = True
#: Reads the training images only (:meth:`Context.train_route`).
REQUIRES: tuple[ModuleType, ...] = ()
#: Its token enters the keys of the stages that read G_AB as ``"gan"``.
TOKEN_KEY = "gan"
#: Other stages' tables this one reads (besides the run's ``seed``): the place term's
#: input size (``features.image_size``, :func:`ganloc.pipeline.components.place_input`).
READS: tuple[str, ...] = ("data", "features")

#: The ``[gan]`` table: the multi-condition CycleGAN (:class:`ganloc.training.CycleGANConfig`).
DEFAULTS: dict[str, dict[str, Any]] = {
    "gan": {
        "preset": "cpu-demo",     # ganloc.presets.CYCLEGAN
        "domain_a": ["summer", "fall", "winter"],
        "domain_b": "spring",
        "overrides": {},          # CycleGANConfig fields on top of the preset
        # "" = train; a path = G_AB from that file (a ganloc CycleGAN checkpoint or a
        # latest_net_G_A.pth), nothing trained; "bundled" = the generator that ships with
        # ganloc (ganloc.pipeline.bundled), only for the configuration it was trained with
        "weights": "",
    },
}


def applies(ctx: Context) -> bool:
    """Always."""
    return True


def key(ctx: Context) -> dict[str, Any]:
    """The gan table, the seed and the training images (not the evaluation settings).

    With the place term on, also the network input size it takes from ``features``.
    """
    from ganloc.pipeline.components import place_input

    w = ctx.cfg["gan"]["weights"]
    if w:  # by content: a moved file is the same generator, a changed one is not
        key = {"weights": _weights_file(ctx.cfg).name, "sha256": _sha256(ctx.cfg),
               "bundled": w == "bundled"}
        return {**key, "named": w} if shipped_name(w) else key
    # without "weights", so a run directory from before that key existed keeps its training
    gan = {k: v for k, v in ctx.cfg["gan"].items() if k != "weights"}
    return {"gan": gan, "seed": ctx.cfg["seed"], "data": ctx.data_key("train"),
            **place_input(ctx.cfg)}


def shipped_name(w: str) -> bool:
    """Whether ``gan.weights`` names a pretrained set that ships with ganloc (not "bundled")."""
    from ganloc.models.bundle import weight_names

    return bool(w) and w != "bundled" and w in weight_names()


def _weights_file(cfg: Mapping[str, Any]) -> Path:
    from ganloc.models.bundle import weights_dir
    from ganloc.pipeline.bundled import BUNDLE_DIR, FILES

    w = cfg["gan"]["weights"]
    if shipped_name(w):
        return weights_dir(w) / FILES[0]
    return BUNDLE_DIR / FILES[0] if w == "bundled" else Path(w).expanduser()


def _sha256(cfg: Mapping[str, Any]) -> str:
    path = _weights_file(cfg)
    try:
        return file_sha256(path)
    except OSError as e:
        raise ParameterError(f"gan.weights: cannot read {path}: {e}") from None


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[gan]`` table (values only; :func:`check_inputs` reads the weights).

    The domains (distinct conditions, ``domain_b`` not among ``domain_a``), and the
    :class:`~ganloc.training.CycleGANConfig` that ``gan.preset`` + ``gan.overrides`` build,
    its device name included.

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    from ganloc.pipeline import checks
    from ganloc.pipeline.components import gan_config

    g = cfg["gan"]
    a = checks.names(g["domain_a"], "gan.domain_a", nonempty=True)
    b = g["domain_b"]
    if not isinstance(b, str) or not b:
        raise ParameterError(f"gan.domain_b: expected a condition name, got {b!r}")
    if b in a:
        raise ParameterError(f"gan.domain_b: {b!r} is also in gan.domain_a {a}; the CycleGAN "
                             "translates domain A into another condition")
    if not isinstance(g["weights"], str):
        raise ParameterError(f"gan.weights: expected a path, 'bundled' or '', got "
                             f"{g['weights']!r}")
    conf = gan_config(cfg)
    checks.device_name(conf.device, "gan.overrides.device")


def check_inputs(cfg: Mapping[str, Any]) -> None:
    """Validate ``gan.weights`` before anything is created (nothing is written).

    A file must hold a loadable generator (strict, digest or finiteness checked by
    :func:`ganloc.models.cyclegan.load_generator`); ``"bundled"`` needs the bundle intact
    and a configuration whose training identity is the bundle's.

    Raises:
        ParameterError: The first problem, naming ``gan.weights``.
    """
    from ganloc.pipeline import bundled

    w = cfg["gan"]["weights"]
    if not w:
        return
    if shipped_name(w):
        from ganloc.models.bundle import verify_bundle

        try:
            verify_bundle(w)
        except CheckpointError as e:
            raise ParameterError(f"gan.weights = {w!r}: {e}") from None
        return
    if w == "bundled":
        diff = bundled.mismatch(cfg)
        if diff is not None:
            raise ParameterError(
                f"gan.weights = 'bundled': ganloc's bundled generator was trained with the "
                f"demo's configuration; this one differs in {diff!r}. Set gan.weights = '' "
                f"to train (ganloc demo --train), or give the path of your own generator")
        return
    path = _weights_file(cfg)
    if not path.is_file():
        raise ParameterError(f"gan.weights: no such file: {path}")
    try:
        generator(path)  # kept: the run's Context.generator takes this very load
    except (CheckpointError, ValueError, KeyError, RuntimeError) as e:
        raise ParameterError(f"gan.weights: {path} holds no loadable CycleGAN generator: "
                             f"{e}") from None


#: The generator loaded last: (SHA-256 of its file, the generator).
_LOADED: Optional[tuple[str, ResnetGenerator]] = None


def generator(path: Path) -> ResnetGenerator:
    """G_AB of the checkpoint ``path``, loaded once per process and file content.

    Keyed by the file's SHA-256, not its name: the validation of ``gan.weights``
    (:func:`check_inputs`) and the run (:attr:`Context.generator`, which reads the copy in
    the stage folder) share one load. Callers treat it as read-only (the feature
    extractors work on copies).

    Raises:
        OSError: The file cannot be read.
        CheckpointError: It holds no loadable generator
            (:func:`ganloc.models.cyclegan.load_generator`).
    """
    from ganloc.models.cyclegan import load_generator

    global _LOADED
    try:
        digest = file_sha256(path)
    except OSError:
        return load_generator(path)  # it says what is wrong with the file
    if _LOADED is None or _LOADED[0] != digest:
        _LOADED = (digest, load_generator(path))
    return _LOADED[1]


def condition_uses(cfg: Mapping[str, Any]) -> list[tuple[str, list[str]]]:
    """The conditions the ``[gan]`` table names (the two domains)."""
    g = cfg["gan"]
    return [("gan.domain_a / gan.domain_b", [*g["domain_a"], g["domain_b"]])]


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Train in ``stage/cyclegan``, continuing from its checkpoint after an interruption."""
    from ganloc.pipeline.components import gan_config
    from ganloc.training import train_cyclegan

    g = ctx.cfg["gan"]
    if g["weights"]:
        return _use_weights(ctx, stage)
    conf = gan_config(ctx.cfg, ctx.device)
    route = ctx.train_route
    places = (route.paired_images([*g["domain_a"], g["domain_b"]])
              if conf.lambda_place > 0 else None)
    gan_dir = train_cyclegan(conf, {c: route.images[c] for c in g["domain_a"]},
                             route.images[g["domain_b"]], run_dir=stage / "cyclegan",
                             reader=route.reader, places=places)
    return {"run_dir": ctx.runner.rel(gan_dir),
            "checkpoint": ctx.runner.rel(gan_dir / "checkpoints" / "latest.pt"),
            "config": conf.to_dict()}


def _use_weights(ctx: Context, stage: Path) -> dict[str, Any]:
    """Copy the given generator (and a bundle's figures) into ``stage/cyclegan``."""
    from ganloc.pipeline import bundled

    w = ctx.cfg["gan"]["weights"]
    out = stage / "cyclegan"
    out.mkdir(parents=True, exist_ok=True)
    from ganloc.models.bundle import READOUT, verify_bundle

    src = _weights_file(ctx.cfg)
    named = shipped_name(w)
    names: tuple[str, ...] = (*bundled.FILES, READOUT) if named else \
        bundled.FILES if w == "bundled" else (src.name,)
    for name in names:
        if (src.parent / name).is_file():
            copy_atomic(src.parent / name, out / name)
    info: dict[str, Any] = {"source": w if named else "bundled" if w == "bundled"
                            else str(src), "sha256": _sha256(ctx.cfg)}
    config: dict[str, Any] = {}
    if w == "bundled" or named:
        man = bundled.load_manifest() if w == "bundled" else verify_bundle(w)
        info["command"], config = man["command"], man["config"]
        if named:
            info["named"] = w
            info["description"] = man.get("description", "")
    return {"run_dir": ctx.runner.rel(out), "checkpoint": ctx.runner.rel(out / names[0]),
            "config": config, "weights": info}
