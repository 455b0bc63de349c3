"""Every figure ganloc draws, on :class:`matplotlib.figure.Figure` objects.

Library code never touches pyplot's global state or the backend, so importing or calling
ganloc does not switch a notebook user's matplotlib backend; each figure is saved straight
to its file (atomically: a temporary file in the same folder, then a rename).

The functions take plain arrays and numbers (validated by their callers: the pose errors in
:mod:`ganloc.evaluation.pose`, the trainer in :mod:`ganloc.training.cyclegan`, the layer
ranking in :mod:`ganloc.features.layer_selection`), so this module is a leaf: it imports
nothing of ganloc but the exceptions and :mod:`ganloc.utils.files`.

============================  ==================================================
:func:`plot_pr`               precision-recall curves of several methods (Fig. 6)
:func:`plot_trajectories`     top-down ground truth and estimated poses (Fig. 8)
:func:`plot_losses`           CycleGAN losses against the iteration (Fig. 4)
:func:`plot_translations`     a grid of images, translations and reconstructions (Fig. 3)
:func:`plot_layer_f1`         max F1 per layer (Fig. 5)
:func:`plot_layer_overview`   every layer's fused maps of a few images
:func:`plot_layer_grid`       one layer's fused maps of several places, both conditions
============================  ==================================================
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Optional, Union

import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.utils.files import atomic_file

__all__ = [
    "figure_path",
    "new_figure",
    "plot_layer_f1",
    "plot_layer_grid",
    "plot_layer_overview",
    "plot_losses",
    "plot_pr",
    "plot_trajectories",
    "plot_translations",
    "save_figure",
]

PathLike = Union[str, "os.PathLike[str]"]


def new_figure(figsize: tuple[float, float], dpi: Optional[float] = None) -> Any:
    """A pyplot-free :class:`matplotlib.figure.Figure` (``dpi=None``: matplotlib's default)."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


def figure_path(path: Any) -> tuple[Path, str]:
    """``path`` as a :class:`~pathlib.Path` and the image format its suffix names.

    Raises:
        TypeError: ``path`` is not a str or path.
        ParameterError: ``path`` is a directory or lacks a suffix matplotlib can write.
    """
    from matplotlib.figure import Figure

    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path: expected a file path, got {type(path).__name__}")
    out = Path(path)
    if out.is_dir():
        raise ParameterError(f"path: {out} is a directory; expected an image file name, "
                             f"e.g. {out / 'figure.png'}")
    formats = Figure().canvas.get_supported_filetypes()
    fmt = out.suffix[1:].lower()
    if fmt not in formats:
        raise ParameterError(f"path: {out} needs an image suffix ({', '.join(sorted(formats))}); "
                             f"got {out.suffix or 'none'!r}")
    return out, fmt


def save_figure(fig: Any, path: PathLike, dpi: Optional[float] = None) -> Path:
    """Write ``fig`` to exactly ``path`` (format from the suffix; folders are created).

    The file is written atomically: a temporary file in the same folder, then a rename, so
    no half-written figure ever appears under ``path``.

    Returns:
        ``path``.

    Raises:
        TypeError, ParameterError: See :func:`figure_path`.
    """
    out, fmt = figure_path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out) as f:
        fig.savefig(f, format=fmt, dpi="figure" if dpi is None else dpi)
    return out


def plot_pr(curves: Mapping[str, Any], title: str, path: PathLike) -> Path:
    """Precision-recall curves of several methods on one pair (the paper's Fig. 6).

    Args:
        curves: Label -> an evaluation result with ``.curve.recall``, ``.curve.precision``
            and ``.max_f1`` (:class:`ganloc.evaluation.metrics.EvalResult`).
        title: Figure title.
        path: Output image file.

    Returns:
        ``path``.
    """
    fig = new_figure((4.8, 4.0), dpi=120)
    ax = fig.add_subplot()
    for name, res in curves.items():
        c = res.curve
        ax.plot(c.recall, c.precision, label=f"{name} (F1 {res.max_f1:.2f})")
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_trajectories(gt: np.ndarray, predictions: Mapping[str, np.ndarray], path: PathLike,
                      axes: tuple[int, int], *, title: Optional[str] = None,
                      dpi: float = 120) -> Path:
    """Top-down plot of a ground-truth trajectory and each method's estimates (Fig. 8).

    Ground truth is drawn as a line, each method's per-frame estimates as markers joined
    by a thin line.

    Args:
        gt: (N, 7) ground-truth poses (checked by the caller).
        predictions: Method -> (N, 7) poses.
        path: Output image file.
        axes: The two world axes to draw (0 = x, 1 = y, 2 = z).
        title: Figure title.
        dpi: Raster resolution.

    Returns:
        ``path``.
    """
    a, b = axes
    fig = new_figure((6.0, 5.0))
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt[:, a], gt[:, b], "k-", lw=2.0, label="GT")
    markers = "os^vD<>p*h"
    for i, (name, arr) in enumerate(predictions.items()):
        ax.plot(arr[:, a], arr[:, b], ls="-", lw=0.5, marker=markers[i % len(markers)],
                ms=3, alpha=0.8, label=name)
    ax.set_xlabel(f"{'xyz'[a]} (m)")
    ax.set_ylabel(f"{'xyz'[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=dpi)


def plot_losses(history: Sequence[Mapping[str, float]], path: PathLike) -> Path:
    """Fig. 4: the Eq. 3 generator loss and the discriminator / cycle losses vs iteration.

    Args:
        history: Rows with ``"iteration"``, ``"G"``, ``"D_A"``, ``"D_B"``, ``"cycle_A"`` and
            ``"cycle_B"`` (the CycleGAN trainer's :attr:`history`), at least one.
        path: Output image file.

    Returns:
        ``path``.
    """
    it = np.array([h["iteration"] for h in history])
    fig = new_figure((11, 3.8))
    axes = fig.subplots(1, 2)
    win = max(1, len(it) // 50)
    kernel = np.ones(win) / win

    def smooth(v: np.ndarray) -> np.ndarray:
        return np.convolve(v, kernel, mode="valid") if len(v) >= win else v

    g = np.array([h["G"] for h in history])
    axes[0].plot(it, g, color="tab:blue", alpha=0.3, lw=0.8, label="per iteration")
    axes[0].plot(it[win - 1 :], smooth(g), color="tab:blue", lw=1.6, label=f"mean of {win}")
    axes[0].set(xlabel="iteration", ylabel="loss", title="generator loss (Eq. 3)")
    axes[0].legend(fontsize=8)
    for key, col in (
        ("D_A", "tab:red"),
        ("D_B", "tab:green"),
        ("cycle_A", "tab:purple"),
        ("cycle_B", "tab:orange"),
    ):
        v = np.array([h[key] for h in history])
        axes[1].plot(it[win - 1 :], smooth(v), color=col, lw=1.2, label=key)
    axes[1].set(xlabel="iteration", ylabel="loss", title="parts (moving mean)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def plot_translations(rows: Sequence[tuple[str, Sequence[np.ndarray]]],
                      titles: Sequence[str], suptitle: str, path: PathLike,
                      copies: Sequence[PathLike] = ()) -> Path:
    """A grid of RGB images, one row per sample (Fig. 3-like translations).

    Args:
        rows: ``(row label, [(H, W, 3) float images in [0, 1], ...])`` per row.
        titles: Column titles (shown on the first row).
        suptitle: Figure title.
        path: Output image file.
        copies: Further files to write the same figure to.

    Returns:
        ``path``.
    """
    fig = new_figure((6.0, 2.0 * len(rows)))
    axes = fig.subplots(len(rows), len(titles), squeeze=False)
    for r, (lab, ims) in enumerate(rows):
        for k, im in enumerate(ims):
            ax = axes[r][k]
            ax.imshow(im)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[k], fontsize=8)
            if k == 0:
                ax.set_ylabel(lab, fontsize=8)
    fig.suptitle(suptitle, fontsize=9)
    # tight_layout ignores the suptitle: keep ~0.35 in above the column titles for it
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.35 / fig.get_figheight()))
    out = save_figure(fig, path, dpi=100)
    for extra in copies:
        save_figure(fig, extra, dpi=100)
    return out


def plot_layer_f1(f1: Mapping[str, float], best: str, title: str, path: PathLike,
                  reference: Optional[float] = None) -> Path:
    """Bar chart of the max F1 of every layer, the best one in red (Fig. 5).

    Args:
        f1: Layer -> max F1.
        best: The chosen layer.
        title: Chart title.
        path: Output image file.
        reference: Raw-pixel SSIM's max F1 on the same pairs, drawn as a dashed line.

    Returns:
        ``path``.
    """
    names = list(f1)
    vals = [f1[n] for n in names]
    fig = new_figure((max(6.0, 0.55 * len(names)), 3.6))
    ax = fig.add_subplot()
    colors = ["tab:red" if n == best else "tab:blue" for n in names]
    ax.bar(range(len(names)), vals, color=colors)
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=45, ha="right")
    ax.set_ylim(0, 1)
    ax.set_ylabel("max F1")
    ax.set_title(title)
    for i, v in enumerate(vals):
        ax.text(i, v + 0.01, f"{v:.2f}", ha="center", fontsize=7)
    if reference is not None:
        ax.axhline(reference, color="0.3", linestyle="--", linewidth=1,
                   label=f"raw-pixel SSIM, same pairs: {reference:.2f}")
        ax.legend(loc="upper left", fontsize=7, frameon=False)
    fig.tight_layout()
    return save_figure(fig, path, dpi=110)


def plot_layer_overview(names: Sequence[str],
                        rows: Sequence[tuple[str, np.ndarray, Mapping[str, np.ndarray]]],
                        path: PathLike) -> Path:
    """Each row: an input image and its fused map of every layer in ``names``.

    Args:
        names: The layers, one column each.
        rows: ``(label, (H, W, 3) uint8 image, {layer: (h, w) map})`` per row.
        path: Output image file.

    Returns:
        ``path``.
    """
    fig = new_figure((1.3 * (len(names) + 1), 1.4 * len(rows)))
    axes = fig.subplots(len(rows), len(names) + 1, squeeze=False)
    for r, (lab, img, maps) in enumerate(rows):
        axes[r][0].imshow(img)
        axes[r][0].set_ylabel(lab, fontsize=7)
        for k, n in enumerate(names):
            axes[r][k + 1].imshow(maps[n], cmap="gray")
            if r == 0:
                axes[r][k + 1].set_title(n, fontsize=7)
        for ax in axes[r]:
            ax.set_xticks([])
            ax.set_yticks([])
    axes[0][0].set_title("input", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi=100)


def plot_layer_grid(title: str, places: Sequence[int],
                    rows: Sequence[tuple[str, Sequence[np.ndarray], bool]],
                    path: PathLike) -> Path:
    """One layer's fused maps next to their images, one column per place.

    Args:
        title: Figure title (the layer and its F1).
        places: The place index of each column.
        rows: ``(label, one image or map per place, is_map)`` per row; maps are drawn in
            gray.
        path: Output image file.

    Returns:
        ``path``.
    """
    k = len(places)
    fig = new_figure((1.8 * k, 7.0))
    axes = fig.subplots(len(rows), k, squeeze=False)
    for r, (lab, items, is_map) in enumerate(rows):
        for j in range(k):
            ax = axes[r][j]
            if is_map:
                ax.imshow(items[j], cmap="gray")
            else:
                ax.imshow(items[j])
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"place {places[j]}", fontsize=8)
            if j == 0:
                ax.set_ylabel(lab, fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout(rect=(0.0, 0.0, 1.0, 1.0 - 0.35 / fig.get_figheight()))
    return save_figure(fig, path, dpi=100)
