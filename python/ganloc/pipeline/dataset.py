"""The dataset of a run: loading, filtering, train / evaluation splits, identity.

Used by the pipeline stages and by the up-front validation (:func:`check_data`), which
reads only file listings, never images, so a configuration mistake is reported before a
run directory is created.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from ganloc.data.base import Route
from ganloc.data.images import gray_images
from ganloc.exceptions import ParameterError

__all__ = ["DEFAULTS", "check", "check_conditions", "check_data", "data_identity",
           "fingerprint", "gray", "load_dataset", "needed_conditions", "pairs", "split"]

#: The ``[data]`` table: the dataset (no stage owns it; every stage reads it).
DEFAULTS: dict[str, dict[str, Any]] = {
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
}


def data_identity(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """The data-table entries that decide which images a run sees (not how it scores them)."""
    d = cfg["data"]
    root = str(Path(d["root"]).expanduser().resolve()) if d["root"] else ""
    return {"kind": d["kind"], "root": root, "options": d["options"],
            "conditions": d["conditions"], "dark_threshold": d["dark_threshold"],
            "max_frames": d["max_frames"]}


def load_dataset(cfg: Mapping[str, Any], synth_root: Optional[Path] = None) -> Route:
    """The configured route, conditions selected, dark frames dropped, subsampled.

    Args:
        cfg: A resolved configuration.
        synth_root: For ``data.kind = "synthetic"``: the folder the synth stage wrote.

    Raises:
        ParameterError: No root for a real dataset, unknown conditions.
        FileNotFoundError: The dataset root does not exist.
    """
    d = cfg["data"]
    route = _open(cfg, synth_root)
    if d["dark_threshold"] > 0 and route.aligned:
        route = route.filter_dark(d["dark_threshold"])
    n = min(route.n_images(c) for c in route.conditions)
    if d["max_frames"] and n > d["max_frames"] and route.aligned:
        route = route.subset(np.linspace(0, n - 1, d["max_frames"]).round().astype(int))
    return route


def _open(cfg: Mapping[str, Any], synth_root: Optional[Path]) -> Route:
    """The route as listed, conditions selected (reads file listings only)."""
    from ganloc import data

    d = cfg["data"]
    kind = d["kind"]
    if kind == "synthetic":
        if synth_root is None:
            raise ParameterError("data.kind='synthetic': the synth stage has not run")
        route = data.load_folder(synth_root)
    else:
        if not d["root"]:
            raise ParameterError(f"data.root: a dataset root is needed for data.kind={kind!r}")
        root = Path(d["root"]).expanduser()
        if not root.exists():
            raise FileNotFoundError(f"data.root: dataset root not found: {root}")
        route = data.load_route(kind, root, **d["options"])
    if d["conditions"]:
        check_conditions(route.conditions, list(d["conditions"]), "data.conditions")
        route = route.select(d["conditions"])
    return route


def split(route: Route, rng: Sequence[float], what: str) -> Route:
    """The frames of an aligned route in the fraction range ``rng = [start, stop)``."""
    lo, hi = float(rng[0]), float(rng[1])
    if not 0.0 <= lo < hi <= 1.0:
        raise ParameterError(f"{what}: expected 0 <= start < stop <= 1, got {list(rng)}")
    if (lo, hi) == (0.0, 1.0):
        return route
    if not route.aligned:
        raise ParameterError(f"{what}: only aligned routes (same frame count per condition) "
                             "can be split by frame range")
    n = route.n_images(route.conditions[0])
    idx = np.arange(int(round(lo * n)), int(round(hi * n)))
    if len(idx) < 2:
        raise ParameterError(f"{what}: {list(rng)} keeps fewer than 2 of {n} frames")
    return route.subset(idx)


def check_conditions(have: Sequence[str], names: Sequence[str], what: str) -> None:
    """Raise a ParameterError naming ``what`` for a condition not in ``have``."""
    for c in names:
        if c not in have:
            raise ParameterError(f"{what}: unknown condition {c!r}; the dataset has "
                                 f"{list(have)}")


def pairs(cfg: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The (database, query) condition pairs of place recognition."""
    e = cfg["experiment"]
    if e["pairs"]:
        return [(str(p[0]), str(p[1])) for p in e["pairs"]]
    return [(e["database"], q) for q in e["queries"]]


def needed_conditions(cfg: Mapping[str, Any]) -> list[str]:
    """The conditions place recognition needs, sorted."""
    return sorted({c for p in pairs(cfg) for c in p})


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[data]`` settings (values only: no file is read).

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    import inspect

    from ganloc import data as _data
    from ganloc.pipeline import checks

    d = cfg["data"]
    kind = checks.choice(d["kind"], "data.kind", sorted(_data.DATASET_KINDS))
    opts = d["options"]
    if kind == "synthetic" and opts:
        raise ParameterError(f"data.options: data.kind = 'synthetic' takes no loader options "
                             f"(the [synth] table sets the route), got {sorted(opts)}")
    if kind != "synthetic":
        params = list(inspect.signature(_data.DATASET_KINDS[kind]).parameters.values())[1:]
        if not any(p.kind is p.VAR_KEYWORD for p in params):  # (the first one is the root)
            known = [p.name for p in params]
            for k in opts:
                if k not in known:
                    raise ParameterError(f"data.options.{k}: not an option of the {kind!r} "
                                         f"loader; it takes {known}")
    checks.names(d["conditions"], "data.conditions")
    mf = checks.integer(d["max_frames"], "data.max_frames", 0)
    if mf == 1:
        raise ParameterError("data.max_frames: expected 0 (all) or at least 2 frames, got 1")
    checks.number(d["dark_threshold"], "data.dark_threshold", 0.0, 255.0)
    # < 0: the dataset's own; beyond 1e9 (frames or metres) every pair matches anyway
    checks.number(d["tolerance"], "data.tolerance", -1e9, 1e9)
    for what in ("train_range", "eval_range"):
        rng = d[what]
        ok = (isinstance(rng, list) and len(rng) == 2
              and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng)
              and 0.0 <= rng[0] < rng[1] <= 1.0)
        if not ok:
            raise ParameterError(f"data.{what}: expected [start, stop] with 0 <= start < stop "
                                 f"<= 1, got {rng!r}")


def check_data(cfg: Mapping[str, Any], uses: Sequence[tuple[str, Sequence[str]]],
               rendered: Sequence[str]) -> None:
    """Validate the dataset part of a configuration without reading any image.

    (The settings' values are checked by :func:`check`, when the configuration is loaded.)
    Real datasets are listed (their loaders read only file names and pose files);
    synthetic ones are checked against the conditions the synth stage renders. Every
    condition the configuration names must exist.

    Args:
        cfg: A resolved configuration.
        uses: Every place the configuration names conditions: (setting, names) (the
            stages' ``condition_uses``).
        rendered: The conditions of a synthetic route (``synth.conditions``).

    Raises:
        ParameterError, FileNotFoundError: The first problem, naming the setting.
    """
    d = cfg["data"]
    if d["kind"] == "synthetic":
        have = list(d["conditions"] or rendered)
        check_conditions(rendered, have, "data.conditions")
    else:
        have = list(_open(cfg, None).conditions)  # lists files, reads no image
    for what, names in uses:
        check_conditions(have, names, what)


def fingerprint(route: Route) -> str:
    """A digest of a route's image files (names, sizes, modification times) and poses.

    Changes when any image is added, removed, replaced or touched, so a cached stage
    computed on other files is never reused.
    """
    h = hashlib.blake2b(digest_size=12)
    for c in route.conditions:
        h.update(f"\0{c}\0".encode())
        for p in route.images[c]:
            h.update(str(p).encode())
            try:
                st = Path(p).stat()
                h.update(f":{st.st_size}:{st.st_mtime_ns}".encode())
            except (OSError, TypeError):
                h.update(b":?")
        if route.has_poses:
            h.update(np.ascontiguousarray(route.poses(c), dtype=np.float64).tobytes())
    return h.hexdigest()


def gray(images: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, h, w) float32 in [0, 1] (area-resampled grayscale)."""
    return gray_images(images, hw)
