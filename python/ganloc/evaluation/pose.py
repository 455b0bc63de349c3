"""6-DoF pose errors, the Table 3 comparison table and the Fig. 8 trajectory plot.

Poses are ``(N, 7)`` arrays ``[x, y, z, qw, qx, qy, qz]`` (camera-to-world position in
metres and orientation quaternion, scalar first).

* translation error: ``||x_hat - x||_2`` in metres;
* rotation error: ``2 * acos(|<q, q_hat>|)`` in degrees, with both quaternions
  normalised first (``q`` and ``-q`` are the same rotation, hence the absolute value).

The paper reports mean errors (Table 3); localisation papers on Cambridge/7-Scenes
report medians. :class:`PoseErrors` carries both, and :func:`pose_table` prints either.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Sequence, Union

import numpy as np

import ganloc.viz as viz
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_ndim
from ganloc.geometry import rotation_error_deg, stable_norm

__all__ = [
    "PoseErrors",
    "check_poses",
    "evaluate_poses",
    "plot_trajectories",
    "pose_table",
    "rotation_errors",
    "translation_errors",
]

_QUAT_EPS = 1e-8


def check_poses(poses: Any, name: str = "poses", *, allow_empty: bool = False) -> np.ndarray:
    """Validate an (N, 7) pose array and return it as float64.

    Args:
        poses: Array-like ``(N, 7)`` ``[x, y, z, qw, qx, qy, qz]``.
        name: Argument name used in error messages.
        allow_empty: Accept N = 0.

    Returns:
        The poses as a float64 array (quaternions not modified).

    Raises:
        TypeError: ``poses`` is None or not numeric.
        ShapeError: Not (N, 7), or empty when not allowed.
        NonFiniteError: A NaN or infinite value.
        ParameterError: A quaternion with (near-)zero norm.
    """
    if poses is None:
        raise TypeError(f"{name}: poses are missing (got None)")
    arr = np.asarray(poses)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating)
                                   or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    check_ndim(arr, name, 2, "(N, 7)")
    if arr.shape[1] != 7:
        raise ShapeError(f"{name}: expected shape (N, 7) [x, y, z, qw, qx, qy, qz], "
                         f"got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ShapeError(f"{name}: no poses (N = 0)")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        rows = np.flatnonzero(bad)
        raise NonFiniteError(f"{name}: {rows.size} pose(s) contain NaN/inf, first at row "
                             f"{int(rows[0])}: {arr[rows[0]].tolist()}")
    norms = stable_norm(arr[:, 3:], axis=1)
    zero = norms < _QUAT_EPS
    if zero.any():
        rows = np.flatnonzero(zero)
        raise ParameterError(f"{name}: {rows.size} quaternion(s) have zero norm, first at row "
                             f"{int(rows[0])}; a rotation needs a non-zero quaternion")
    return arr


def _pair(pred: Any, gt: Any) -> tuple[np.ndarray, np.ndarray]:
    p = check_poses(pred, "pred")
    g = check_poses(gt, "gt")
    if p.shape != g.shape:
        raise ShapeError(f"pred and gt: expected the same number of poses, got {p.shape[0]} "
                         f"and {g.shape[0]}")
    return p, g


def translation_errors(pred: Any, gt: Any) -> np.ndarray:
    """Per-pose position error ``||x_hat - x||_2``.

    Args:
        pred: (N, 7) predicted poses.
        gt: (N, 7) ground-truth poses.

    Returns:
        (N,) float64 errors in the poses' unit (metres), exact for any finite positions
        (no overflow of the squares).

    Raises:
        NonFiniteError: An error beyond the float64 range (positions ~1e308 apart).
    """
    p, g = _pair(pred, gt)
    with np.errstate(over="ignore"):
        d = p[:, :3] - g[:, :3]
    over = ~np.isfinite(d).all(axis=1)
    d[over] = 0.5 * p[over, :3] - 0.5 * g[over, :3]  # halved: no overflow, the same direction
    err = stable_norm(d, axis=1)
    with np.errstate(over="ignore"):
        err[over] *= 2.0
    if not np.isfinite(err).all():
        row = int(np.flatnonzero(~np.isfinite(err))[0])
        raise NonFiniteError(f"pred and gt: row {row}: the position error exceeds the float64 "
                             f"range (pred {p[row, :3].tolist()}, gt {g[row, :3].tolist()})")
    return np.asarray(err)


def rotation_errors(pred: Any, gt: Any) -> np.ndarray:
    """Per-pose orientation error ``2 * acos(|<q, q_hat>|)`` in degrees.

    Both quaternions are normalised first; the absolute value makes ``q`` and ``-q``
    (the same rotation) give zero error.

    Args:
        pred: (N, 7) predicted poses.
        gt: (N, 7) ground-truth poses.

    Returns:
        (N,) float64 errors in degrees, in [0, 180].
    """
    p, g = _pair(pred, gt)
    return np.asarray(rotation_error_deg(g[:, 3:], p[:, 3:]), dtype=np.float64)


def _mean(x: np.ndarray) -> float:
    """The mean, also of values near the float64 limit (whose sum overflows)."""
    with np.errstate(over="ignore"):
        m = float(np.mean(x))
    return m if math.isfinite(m) or not np.isfinite(x).all() else float(np.sum(x / x.size))


def _median(x: np.ndarray) -> float:
    """The median, also of values near the float64 limit (two of which overflow a sum)."""
    with np.errstate(over="ignore"):
        m = float(np.median(x))
    return m if math.isfinite(m) or not np.isfinite(x).all() else 2.0 * float(np.median(x / 2))


def _num(v: float) -> str:
    """``v`` with 2 decimals, or 3 significant digits when that would be very long."""
    return f"{v:.2f}" if abs(v) < 1e9 else f"{v:.3g}"


@dataclass(frozen=True)
class PoseErrors:
    """Per-pose errors and their summaries.

    Attributes:
        translation: (N,) position errors (m).
        rotation: (N,) orientation errors (deg).
    """

    translation: np.ndarray
    rotation: np.ndarray

    @property
    def n(self) -> int:
        """Number of poses."""
        return int(self.translation.size)

    @property
    def mean_translation(self) -> float:
        """Mean position error (m)."""
        return _mean(self.translation)

    @property
    def median_translation(self) -> float:
        """Median position error (m)."""
        return _median(self.translation)

    @property
    def mean_rotation(self) -> float:
        """Mean orientation error (deg)."""
        return _mean(self.rotation)

    @property
    def median_rotation(self) -> float:
        """Median orientation error (deg)."""
        return _median(self.rotation)

    def summary(self) -> dict[str, float]:
        """Mean and median translation/rotation errors as a flat dict."""
        return {"n": float(self.n),
                "mean_translation_m": self.mean_translation,
                "median_translation_m": self.median_translation,
                "mean_rotation_deg": self.mean_rotation,
                "median_rotation_deg": self.median_rotation}

    def __str__(self) -> str:
        return (f"{_num(self.mean_translation)} m, {_num(self.mean_rotation)} deg (mean); "
                f"{_num(self.median_translation)} m, {_num(self.median_rotation)} deg (median); "
                f"n = {self.n}")


def evaluate_poses(pred: Any, gt: Any) -> PoseErrors:
    """Translation and rotation errors of predicted poses.

    Args:
        pred: (N, 7) predicted poses ``[x, y, z, qw, qx, qy, qz]``.
        gt: (N, 7) ground-truth poses.

    Returns:
        The per-pose errors with mean/median summaries.

    Raises:
        TypeError, ShapeError, NonFiniteError, ParameterError: see :func:`check_poses`;
            ShapeError also when the counts differ.
    """
    return PoseErrors(translation_errors(pred, gt), rotation_errors(pred, gt))


def pose_table(results: Mapping[str, Mapping[str, PoseErrors]],
               methods: Optional[Sequence[str]] = None, *,
               stat: Literal["mean", "median"] = "mean",
               fmt: Literal["markdown", "text", "latex"] = "markdown",
               average: bool = True, digits: tuple[int, int] = (1, 1)) -> str:
    """A table in the layout of the paper's Table 3: datasets × methods, "t m, r°" cells.

    Args:
        results: ``{dataset: {method: PoseErrors}}``.
        methods: Column order (default: order of first appearance).
        stat: Cell statistic, ``"mean"`` (the paper) or ``"median"``.
        fmt: ``"markdown"``, ``"text"`` (aligned plain text) or ``"latex"`` (tabular).
        average: Append an "Average" row (mean over datasets of each method's statistic;
            "–" for a method missing a dataset).
        digits: Decimals for metres and degrees.

    Returns:
        The table as a string; the best (lowest-translation) cell of each row in bold
        (markdown/latex).

    Raises:
        ParameterError: Empty results, unknown ``stat``/``fmt``, or an unknown method.
    """
    if stat not in ("mean", "median"):
        raise ParameterError(f"stat: expected 'mean' or 'median', got {stat!r}")
    if fmt not in ("markdown", "text", "latex"):
        raise ParameterError(f"fmt: expected 'markdown', 'text' or 'latex', got {fmt!r}")
    if not results:
        raise ParameterError("results: no datasets")
    if methods is None:
        seen: dict[str, None] = {}
        for per in results.values():
            seen.update(dict.fromkeys(per))
        methods = list(seen)
    methods = list(methods)
    for m in methods:
        if not any(m in per for per in results.values()):
            raise ParameterError(f"methods: {m!r} has no result in any dataset")

    def value(e: PoseErrors) -> tuple[float, float]:
        if stat == "mean":
            return e.mean_translation, e.mean_rotation
        return e.median_translation, e.median_rotation

    rows: list[tuple[str, list[Optional[tuple[float, float]]]]] = []
    for ds, per in results.items():
        rows.append((ds, [value(per[m]) if m in per else None for m in methods]))
    if average and len(rows) > 1:
        avg: list[Optional[tuple[float, float]]] = []
        for j in range(len(methods)):
            vals = [r[1][j] for r in rows]
            done = [v for v in vals if v is not None]
            avg.append(None if len(done) < len(vals) else (
                float(np.mean([v[0] for v in done])), float(np.mean([v[1] for v in done]))))
        rows.append(("Average", avg))

    dt, dr = digits
    deg = "$^\\circ$" if fmt == "latex" else "°"

    def cell(v: Optional[tuple[float, float]], best: bool) -> str:
        if v is None:
            return "–"
        t, r = f"{v[0]:.{dt}f}", f"{v[1]:.{dr}f}"
        if best and fmt == "markdown":
            return f"**{t} m, {r}{deg}**"
        if best and fmt == "latex":
            return f"\\textbf{{{t}}}m, \\textbf{{{r}}}{deg}"
        return f"{t} m, {r}{deg}" if fmt != "latex" else f"{t}m, {r}{deg}"

    body: list[list[str]] = []
    for name, vals in rows:
        present = [v[0] for v in vals if v is not None]
        best_t = min(present) if present else math.nan
        body.append([name] + [cell(v, v is not None and v[0] == best_t and len(present) > 1)
                              for v in vals])
    header = ["Dataset"] + methods
    caption = f"{stat} translation (m) and orientation (deg) error"
    if fmt == "markdown":
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(r) + " |" for r in body]
        return "\n".join(lines) + f"\n\n{caption[0].upper()}{caption[1:]}.\n"
    if fmt == "latex":
        lines = ["\\begin{tabular}{" + "c" * len(header) + "}", "\\hline",
                 "&".join(header) + "\\\\", "\\hline"]
        for i, r in enumerate(body):
            if average and len(rows) > 1 and i == len(body) - 1:
                lines.append("\\hline")
            lines.append("&".join(r) + "\\\\")
        lines += ["\\hline", "\\end{tabular}"]
        return "\n".join(lines) + "\n"
    widths = [max(len(x) for x in col) for col in zip(header, *body)]
    lines = ["  ".join(h.ljust(w) for h, w in zip(header, widths)),
             "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in body]
    return "\n".join(lines) + f"\n({caption})\n"


_AXES = {"x": 0, "y": 1, "z": 2}


def _plane_axes(gt: np.ndarray, plane: str) -> tuple[int, int]:
    if plane == "auto":
        var = np.var(gt[:, :3], axis=0)
        a, b = sorted(np.argsort(var)[::-1][:2].tolist())
        return int(a), int(b)
    if len(plane) != 2 or any(c not in _AXES for c in plane) or plane[0] == plane[1]:
        raise ParameterError(f"plane: expected 'auto' or two distinct axes of 'xyz' "
                             f"such as 'xz', got {plane!r}")
    return _AXES[plane[0]], _AXES[plane[1]]


def plot_trajectories(gt: Any, predictions: Mapping[str, Any],
                      path: Union[str, os.PathLike[str]], *, plane: str = "auto",
                      title: Optional[str] = None, dpi: int = 120) -> Path:
    """Top-down plot of the ground-truth trajectory and each method's estimates (Fig. 8).

    Ground truth is drawn as a line, each method's per-frame estimates as markers joined
    by a thin line (drawn by :func:`ganloc.viz.plot_trajectories`; no display needed).

    Args:
        gt: (N, 7) ground-truth poses.
        predictions: ``{method: (N, 7) poses}``.
        path: Output image file (``.png``, ``.pdf``, ``.svg``...); directories are created.
        plane: Two axes to plot, e.g. ``"xy"`` (z-up world) or ``"xz"`` (camera-style
            y-down world); ``"auto"`` picks the two ground-truth axes with the largest
            variance.
        title: Figure title.
        dpi: Raster resolution.

    Returns:
        The written path (exactly ``path``; written atomically: a temporary file in the
        same folder, then a rename).

    Raises:
        TypeError: ``path`` is not a str or path.
        ShapeError, NonFiniteError, ParameterError: Invalid poses (see
            :func:`check_poses`), mismatched counts, an invalid ``plane``, or a ``path``
            that is a directory or lacks a known image suffix.
    """
    out, _ = viz.figure_path(path)
    g = check_poses(gt, "gt")
    preds = {}
    for name, p in predictions.items():
        arr = check_poses(p, f"predictions[{name!r}]")
        if arr.shape != g.shape:
            raise ShapeError(f"predictions[{name!r}]: expected {g.shape[0]} poses like gt, "
                             f"got {arr.shape[0]}")
        preds[name] = arr
    return viz.plot_trajectories(g, preds, out, _plane_axes(g, plane), title=title, dpi=dpi)
