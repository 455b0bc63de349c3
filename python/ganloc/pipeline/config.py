"""Configuration of end-to-end runs: TOML files, named presets, ``--set`` overrides.

A configuration has one table per stage::

    preset = "cpu-demo"          # start from a named preset, then apply this file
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
    n_frames = 120 ...

    [gan]                        # multi-condition CycleGAN (ganloc.training.CycleGANConfig)
    preset = "cpu"
    domain_a = ["summer", "fall", "winter"]
    domain_b = "spring"
    [gan.overrides]              # any CycleGANConfig field
    n_iters = 300

    [features]  ...  [experiment]  ...  [pose]  ...

Every key is checked: an unknown table or key is an error naming it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Union

from ganloc.exceptions import ParameterError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["DEFAULTS", "PRESETS", "config_hash", "load_config", "parse_override"]

#: Every table and key, with the defaults of the "cpu-demo" preset.
DEFAULTS: dict[str, Any] = {
    "preset": "cpu-demo",
    "seed": 0,
    "device": "auto",
    "data": {
        "kind": "synthetic",
        "root": "",
        "options": {},            # keyword arguments of the loader (ganloc.data.load_route)
        "conditions": [],
        "max_frames": 0,
        "dark_threshold": 5.0,
        "tolerance": -1.0,  # < 0: the dataset's own tolerance
        # Fractions [start, stop) of the (aligned) route used to train the networks
        # (CycleGAN, layer selection, PoseNet) and to evaluate; disjoint ranges keep the
        # evaluation places unseen (e.g. train [0, 0.5], eval [0.5, 1]).
        "train_range": [0.0, 1.0],
        "eval_range": [0.0, 1.0],
    },
    "synth": {
        "n_frames": 200,
        "size": 128,
        "conditions": ["summer", "fall", "winter", "spring", "rain", "fog", "night"],
        "jitter": 1.0,
    },
    "gan": {
        "preset": "cpu",
        "domain_a": ["summer", "fall", "winter"],
        "domain_b": "spring",
        "overrides": {"n_iters": 1500, "image_size": 128, "load_size": 140, "ngf": 16,
                      "ndf": 16, "n_blocks": 4, "checkpoint_every": 100, "sample_every": 0,
                      "plot_every": 0},
    },
    "features": {
        "layer": "auto",          # "auto" = select by F1 on the paired set below
        "tap": "conv",            # ganloc.features.DEFAULT_TAP: before instance norm
        "out_size": 64,
        "image_size": 128,
        "select_database": "summer",
        "select_query": "winter",
    },
    "experiment": {
        "database": "summer",
        "queries": ["rain", "fog", "night"],
        "methods": ["ours", "ssim", "seqslam", "flow"],
        "pairs": [],              # explicit [["db", "query"], ...] pairs instead
        "raw_size": [32, 64],     # (h, w) of raw-pixel SSIM, SeqSLAM and HOG inputs
        "seqslam_preset": "openseqslam",
        "flow_fan_out": 5,
        "ks": [1, 5],
    },
    "pose": {
        "enabled": True,
        "train_conditions": ["summer", "fall", "winter"],
        "test_conditions": ["rain", "night"],
        "preset": "cpu-demo",
        "image_size": 64,
        "methods": ["PoseNet", "PoseNet++", "Ours"],
        "overrides": {},
    },
}

#: Named presets: differences from :data:`DEFAULTS`.
PRESETS: dict[str, dict[str, Any]] = {
    "cpu-demo": {},
    "paper": {
        "synth": {"n_frames": 400, "size": 256},
        "gan": {"preset": "paper", "overrides": {}},
        "features": {"image_size": 256},
        "experiment": {"raw_size": [32, 64]},
        "pose": {"preset": "paper", "image_size": 256},
    },
    "tiny": {  # for tests: seconds, not minutes
        "synth": {"n_frames": 24, "size": 64, "conditions": ["summer", "fall", "winter",
                                                              "spring", "rain"]},
        "gan": {"preset": "tiny", "overrides": {"n_iters": 4, "image_size": 32,
                                                "load_size": 36, "checkpoint_every": 2,
                                                "sample_every": 0, "plot_every": 0}},
        "features": {"image_size": 32, "out_size": 16},
        "experiment": {"queries": ["rain"], "raw_size": [16, 32]},
        "pose": {"preset": "cpu-demo", "image_size": 32, "test_conditions": ["rain"],
                 "overrides": {"iterations": 4, "batch_size": 4}},
    },
}


#: Tables whose keys are passed through to another API (checked there, not here).
_FREE_TABLES = {"overrides", "options"}


def _merge(base: dict[str, Any], over: Mapping[str, Any], where: str, strict: bool) -> None:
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
_SIZE_KEYS = {"synth.size", "features.image_size", "features.out_size", "pose.image_size"}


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
        ParameterError: Invalid TOML, unknown preset, unknown key or wrong type.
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
    name = preset or file_cfg.get("preset") or DEFAULTS["preset"]
    if name not in PRESETS:
        raise ParameterError(f"preset: unknown {name!r}; choose from {sorted(PRESETS)}")
    cfg = copy.deepcopy(DEFAULTS)
    _merge(cfg, PRESETS[name], "", strict=True)
    _merge(cfg, file_cfg, "", strict=True)
    for o in overrides:
        _merge(cfg, o, "", strict=True)
    cfg["preset"] = name
    return cfg


def config_hash(obj: Any) -> str:
    """A short stable hash of a JSON-serialisable object (stage cache keys)."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]
