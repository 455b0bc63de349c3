"""One entry point for every dataset kind: :func:`load_route` (used by the CLI)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ganloc.data.base import Route
from ganloc.data.folder import load_folder
from ganloc.data.images import PathLike
from ganloc.data.nordland import load_nordland, load_partitioned_nordland, load_vprbench_nordland
from ganloc.data.robotcar import load_robotcar
from ganloc.data.synthetic import generate_synthetic_route
from ganloc.data.vkitti import load_vkitti
from ganloc.exceptions import DatasetNotFoundError, GanlocValueError

__all__ = ["DATASET_KINDS", "load_route"]


def _robotcar(root: PathLike, **kw: Any) -> Route:
    p = Path(root)
    if not p.is_dir():
        raise DatasetNotFoundError(f"RobotCar root not found: {p}")
    runs = kw.pop("run_dirs", None)
    if runs is not None:
        run_paths = [Path(r) if Path(r).is_absolute() else p / r for r in runs]
    elif (p / "stereo").is_dir() or (p / "gps").is_dir():
        run_paths = [p]
    else:
        run_paths = sorted(d for d in p.iterdir() if d.is_dir() and not d.name.startswith("."))
    return load_robotcar(run_paths, **kw)


def _synthetic(root: PathLike, **kw: Any) -> Route:
    p = Path(root)
    if (p / "route.json").is_file():
        return load_folder(p, kw.pop("conditions", None))
    return generate_synthetic_route(p, **kw)


DATASET_KINDS: dict[str, Callable[..., Route]] = {
    "folder": load_folder,
    "nordland": load_nordland,
    "partitioned-nordland": load_partitioned_nordland,
    "vprbench-nordland": load_vprbench_nordland,
    "vkitti": load_vkitti,
    "robotcar": _robotcar,
    "synthetic": _synthetic,
}


def load_route(kind: str, root: PathLike, **kwargs: Any) -> Route:
    """Load a dataset of the given kind.

    Args:
        kind: One of :data:`DATASET_KINDS`: ``folder``, ``nordland``, ``partitioned-nordland``,
            ``vprbench-nordland``, ``vkitti``, ``robotcar`` (``root`` = one run folder or a
            folder of runs; ``run_dirs=`` to pick), ``synthetic`` (loads ``root`` if it holds a
            generated route, else generates it there).
        root: Dataset root.
        **kwargs: Passed to the loader (see each loader's documentation).

    Returns:
        The route.
    """
    if kind not in DATASET_KINDS:
        raise GanlocValueError(f"kind: unknown dataset kind {kind!r}; choose from "
                               f"{sorted(DATASET_KINDS)}")
    return DATASET_KINDS[kind](root, **kwargs)
