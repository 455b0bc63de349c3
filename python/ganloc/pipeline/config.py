"""Configuration of end-to-end runs: TOML files, named presets, ``--set`` overrides.

A configuration has one table per stage::

    preset = "cpu-demo"          # start from a named pipeline preset, then apply this file
    seed = 0
    device = "auto"              # "auto" | "cpu" | "cuda" | "cuda:N"

    [data]                       # the dataset (kind = "synthetic" renders ganloc's own route)
    kind = "synthetic"           # synthetic, or any ganloc.data.DATASET_KINDS: folder,
                                 # nordland, partitioned-nordland, vprbench-nordland,
                                 # vkitti, robotcar
    root = ""                    # dataset root (all kinds but synthetic)
    conditions = []              # conditions to load, in order ([] = all)
    max_frames = 0               # evenly subsample to at most this many frames (0 = all)
    dark_threshold = 5.0         # drop frames darker than this mean in any condition (0 = keep)

    [synth]                      # data.kind = "synthetic" only
    n_frames = 200 ...

    [gan]                        # multi-condition CycleGAN (ganloc.training.CycleGANConfig)
    preset = "cpu-demo"          # a CycleGAN preset of ganloc.presets.CYCLEGAN
    domain_a = ["summer", "fall", "winter"]
    domain_b = "spring"
    [gan.overrides]              # CycleGANConfig fields changed on top of gan.preset
    n_iters = 3000

    [features]  ...  [experiment]  ...  [netvlad]  ...  [pose]  ...

Each table's defaults live with the module that owns it (the stage it configures, or
:mod:`ganloc.pipeline.dataset` for ``[data]``; the run-level keys and ``[localize]`` here:
the rule in :mod:`ganloc.pipeline.stages`); :data:`DEFAULTS` is assembled from them
(:data:`OWNERS`).

Layers, in order: :data:`DEFAULTS` (the ``"cpu-demo"`` run), the named pipeline preset
(:data:`ganloc.presets.PIPELINE`), the file, then ``--set`` overrides. Ordinary keys of a
later layer replace earlier values; every key is checked (an unknown table or key, or a
value of the wrong type, is an error naming it).

Free tables - ``gan.overrides``, ``pose.overrides`` (fields of the component's dataclass)
and ``data.options`` (keyword arguments of the dataset loader) - follow one rule: **a layer
that names a component states it whole.** When a layer sets ``gan.preset`` (``pose.preset``,
``data.kind``), the ``overrides`` (``options``) collected from the earlier layers are
dropped and only that layer's own (and later layers') apply: they were written for another
preset or dataset. A layer that does not name the component merges its free-table keys into
the earlier ones. Component sizes therefore live in the component presets
(:mod:`ganloc.presets`), never in a pipeline preset's overrides: the ``"paper"`` run trains
exactly ``CycleGANConfig.from_preset("paper")`` (9 blocks, ngf 64, 256 x 256, 45,000
iterations). ``ganloc config show`` prints the resolved configuration.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
from pathlib import Path
from types import ModuleType
from typing import Any, Mapping, Union

import ganloc.presets as _presets
from ganloc.exceptions import ParameterError
from ganloc.pipeline import dataset
from ganloc.pipeline.components import gan_config, place_input
from ganloc.pipeline.stages import extract, match, netvlad, pose, select_layer, synth, train_gan
from ganloc.pipeline.stages.pose import pose_config

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = [
    "DEFAULTS",
    "LOCALIZE_DEFAULTS",
    "OWNERS",
    "PRESETS",
    "RUN_DEFAULTS",
    "config_hash",
    "dump_toml",
    "gan_config",
    "place_input",
    "load_config",
    "parse_override",
    "pose_config",
]

#: The run-level keys (no table; owned here).
RUN_DEFAULTS: dict[str, Any] = {
    "preset": "cpu-demo",
    "seed": 0,
    "device": "auto",
}

#: The tables no stage owns besides ``[data]`` (:data:`ganloc.pipeline.dataset.DEFAULTS`):
#: ``[localize]``, read by ``ganloc map build`` / ``ganloc localize``
#: (:mod:`ganloc.localization`) and by the pose stage's localizer baselines.
LOCALIZE_DEFAULTS: dict[str, dict[str, Any]] = {
    "localize": {
        "top_k": 5,               # candidates verified by PnP per query
        "shortlist": 16,          # pooled-map shortlist rescored by exact SSIM (0 = all)
        "local_features": "sift",  # sift | orb
        "max_keypoints": 1000,
        "contrast_threshold": 0.01,  # SIFT (lower: more keypoints on small images)
        "upscale": 2,             # detect on the image enlarged by this factor
        "min_inliers": 30,        # PnP inliers for a verified pose (chosen on a select stretch)
        "ratio": 0.85,            # Lowe's ratio test
        "reprojection_px": 2.0,   # RANSAC inlier threshold (query pixels)
        "ransac_iterations": 1000,
        "pool": 5.0,              # metres: candidates near the winner join the final solve
        "interp_radius": 10.0,    # metres: interpolation only among candidates this close
        "max_offset": 10.0,       # metres: a PnP pose this far from its map image is rejected
        "refine": True,           # dense refinement against the nearest map images with depth
        "refine_images": 3,       # map images the refinement aligns to
        "stream": {"ds": 10, "vmin": 0.8, "vmax": 1.2, "r_window": 10,
                   "contrast_window": 10, "pixel_weight": 0.5},
    },
}

#: The owners of the configuration, in the order of its tables (``ganloc config show``):
#: each declares ``DEFAULTS`` (its tables) and, optionally, ``SIZE_KEYS`` (the rule:
#: :mod:`ganloc.pipeline.stages`).
OWNERS: tuple[ModuleType, ...] = (dataset, synth, train_gan, select_layer, extract, match,
                                  netvlad, pose)


def _assemble() -> dict[str, Any]:
    out: dict[str, Any] = copy.deepcopy(RUN_DEFAULTS)
    for tables in (*(m.DEFAULTS for m in OWNERS), LOCALIZE_DEFAULTS):
        for name, table in tables.items():
            if name in out:  # (a programming error: the test suite catches it)
                raise RuntimeError(f"config: table {name!r} is declared twice")
            out[name] = copy.deepcopy(table)
    return out


#: Every table and key, with the defaults of the "cpu-demo" preset: the owners' tables.
DEFAULTS: dict[str, Any] = _assemble()

#: Named pipeline presets (differences from :data:`DEFAULTS`): :data:`ganloc.presets.PIPELINE`.
PRESETS = _presets.PIPELINE


#: Tables whose keys are passed through to another API (checked there, not here).
_FREE_TABLES = {"overrides", "options"}

#: Free table -> the key of its table that names the component it configures.
_NAMED_BY = {"overrides": "preset", "options": "kind"}
#: Table -> (the key naming its component, its free table): a layer that sets the first
#: replaces the free table of earlier layers (module docstring).
_OWNERS = {name: (_NAMED_BY[free], free) for name, table in DEFAULTS.items()
           if isinstance(table, dict) for free in _FREE_TABLES if free in table}


def _merge(base: dict[str, Any], over: Mapping[str, Any], where: str, strict: bool) -> None:
    owner = _OWNERS.get(where)
    if owner is not None and owner[0] in over:
        base[owner[1]] = {}
    for key, val in over.items():
        path = f"{where}.{key}" if where else key
        if key not in base:
            if strict:
                raise ParameterError(f"config: unknown key {path!r}")
            base[key] = copy.deepcopy(val)
            continue
        if isinstance(base[key], dict) and key not in _FREE_TABLES:
            if not isinstance(val, Mapping):
                raise ParameterError(f"config: {path!r} must be a table")
            _merge(base[key], val, path, strict)
        elif key in _FREE_TABLES:
            if not isinstance(val, Mapping):
                raise ParameterError(f"config: {path!r} must be a table")
            base[key].update(copy.deepcopy(dict(val)))
        else:
            want = type(DEFAULTS_FLAT.get(path, base[key]))
            if path in _SIZE_KEYS and isinstance(val, list):
                if len(val) != 2 or not all(isinstance(v, int) and v > 0 for v in val):
                    raise ParameterError(f"config: {path!r} must be an int or [height, width]")
                base[key] = list(val)
                continue
            if want is float and isinstance(val, int) and not isinstance(val, bool):
                val = float(val)
            if not isinstance(val, want) or (want is int and isinstance(val, bool)):
                raise ParameterError(f"config: {path!r} must be {want.__name__}, "
                                     f"got {type(val).__name__} {val!r}")
            base[key] = copy.deepcopy(val)


#: Keys that take an int (square) or [height, width].
_SIZE_KEYS = {k for m in OWNERS for k in getattr(m, "SIZE_KEYS", ())}


def _flatten(d: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        path = f"{where}.{k}" if where else k
        if isinstance(v, dict) and k not in _FREE_TABLES:
            out.update(_flatten(v, path))
        else:
            out[path] = v
    return out


DEFAULTS_FLAT = _flatten(DEFAULTS)


def parse_override(text: str) -> dict[str, Any]:
    """Turn ``"section.key=value"`` into a nested dict.

    The value is read as TOML (bare words are taken as strings).

    Raises:
        ParameterError: No ``=`` or an empty key.
    """
    if "=" not in text:
        raise ParameterError(f"--set: expected section.key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key:
        raise ParameterError(f"--set: empty key in {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    out: dict[str, Any] = {}
    node = out
    parts = key.split(".")
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value
    return out


def load_config(path: Union[str, Path, None] = None, *, preset: str | None = None,
                overrides: tuple[Mapping[str, Any], ...] = ()) -> dict[str, Any]:
    """Resolve a configuration: defaults, then the preset, then the file, then overrides.

    Args:
        path: A TOML file (``None``: none).
        preset: Preset name; default the file's ``preset`` key, else ``"cpu-demo"``.
        overrides: Nested dicts (e.g. from :func:`parse_override`) applied last.

    Returns:
        The resolved configuration (plain dict, JSON-serialisable).

    Raises:
        FileNotFoundError: ``path`` does not exist.
        ParameterError: Invalid TOML, unknown preset, unknown key or wrong type; a file
            whose ``data.kind`` needs a dataset folder that no layer gives (``data.root``).
    """
    file_cfg: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"config file not found: {p}")
        try:
            file_cfg = tomllib.loads(p.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ParameterError(f"config: {p}: {e}") from e
    for o in overrides:  # the preset is the first layer: it cannot come after the file
        if "preset" in o:
            raise ParameterError(f"config: 'preset' cannot be overridden (it is applied "
                                 f"before the file and the other settings); choose it with "
                                 f"--preset {o['preset']} or the file's preset key")
    name = preset or file_cfg.get("preset") or DEFAULTS["preset"]
    cfg = copy.deepcopy(DEFAULTS)
    _merge(cfg, _presets.get("pipeline", name), "", strict=True)
    _merge(cfg, file_cfg, "", strict=True)
    for o in overrides:
        _merge(cfg, o, "", strict=True)
    # a file that names a real dataset but no folder for it: say so before anything runs
    kind = file_cfg.get("data", {}).get("kind", "synthetic")
    if kind != "synthetic" and not cfg["data"]["root"]:
        raise ParameterError(f"data.root: {path} needs the folder of your {kind!r} dataset: "
                             "--set data.root=PATH")
    cfg["preset"] = name
    return cfg


def config_hash(obj: Any) -> str:
    """A short stable hash of a JSON-serialisable object (stage cache keys)."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def _toml_value(v: Any, where: str) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a valid TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x, where) for x in v) + "]"
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x, where)}"
                                for k, x in v.items()) + " }"
    if v is None:
        raise ParameterError(f"config: {where!r} is None, which TOML cannot express")
    raise ParameterError(f"config: {where!r} has a {type(v).__name__}, which TOML cannot "
                         "express")


def _toml_key(k: str) -> str:
    bare = k.replace("_", "").replace("-", "").isalnum() and k.isascii()
    return k if bare else json.dumps(k)


def dump_toml(cfg: Mapping[str, Any]) -> str:
    """A configuration as TOML text that :func:`load_config` reads back to the same dict.

    Plain keys first, then one ``[table]`` per nested table (free tables as
    ``[table.overrides]`` sub-tables).

    Args:
        cfg: A resolved configuration (or any nested dict of TOML-expressible values).

    Raises:
        ParameterError: A value TOML cannot express (e.g. ``None``).
    """
    lines: list[str] = []

    def table(d: Mapping[str, Any], where: str) -> None:
        subs = [(k, v) for k, v in d.items() if isinstance(v, Mapping)]
        for k, v in d.items():
            if not isinstance(v, Mapping):
                lines.append(f"{_toml_key(k)} = {_toml_value(v, f'{where}{k}')}")
        for k, v in subs:
            name = f"{where}{_toml_key(k)}"
            lines.append("")
            lines.append(f"[{name}]")
            table(v, name + ".")

    table(cfg, "")
    return "\n".join(lines).lstrip("\n") + "\n"
