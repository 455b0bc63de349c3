"""Figures, drawn on :class:`matplotlib.figure.Figure` objects.

Library code never touches pyplot's global state or the backend, so importing or calling
ganloc does not switch a notebook user's matplotlib backend; each figure is saved straight
to its file (atomically: a temporary file, then a rename).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

__all__ = ["new_figure", "plot_pr", "save_figure"]


def new_figure(figsize: tuple[float, float], dpi: int = 120) -> Any:
    """A pyplot-free :class:`matplotlib.figure.Figure`."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


def save_figure(fig: Any, path: Path | str) -> Path:
    """Save ``fig`` to ``path`` (format from the suffix) via a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp)
    os.replace(tmp, path)
    return path


def plot_pr(curves: Mapping[str, Any], title: str, path: Path | str) -> Path:
    """Precision-recall curves of several methods on one pair (the paper's Fig. 6).

    Args:
        curves: Label -> an evaluation result with ``.curve.recall``, ``.curve.precision``
            and ``.max_f1`` (:class:`ganloc.evaluation.metrics.Evaluation`).
        title: Figure title.
        path: Output image file.

    Returns:
        ``path``.
    """
    fig = new_figure((4.8, 4.0))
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
