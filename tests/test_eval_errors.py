"""Evaluation helpers reject degenerate input with errors naming the argument (issue 16.11)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from ganloc.evaluation.pose import plot_trajectories
from ganloc.evaluation.seqslam import preprocess, seqslam
from ganloc.exceptions import ParameterError, ShapeError


@pytest.mark.parametrize("shape", [(5, 0, 0), (5, 0, 8), (5, 8, 0), (5, 0, 0, 3), (0, 0, 0)])
def test_seqslam_empty_images_are_shape_errors(shape: tuple[int, ...]) -> None:
    ok = np.zeros((5, 8, 8), np.uint8)
    empty = np.zeros(shape, np.uint8)
    with pytest.raises(ShapeError, match=r"query_images: images must be at least 1 x 1"):
        seqslam(empty, ok)
    with pytest.raises(ShapeError, match=r"db_images: images must be at least 1 x 1"):
        seqslam(ok, empty)
    with pytest.raises(ShapeError, match=r"images: images must be at least 1 x 1"):
        preprocess(empty)


def test_seqslam_tiny_images_still_work() -> None:
    rng = np.random.default_rng(0)
    db = rng.integers(0, 256, (30, 1, 1), dtype=np.uint8)
    m = seqslam(db[5:20], db, ds=5)
    assert m.best_index.shape == (15,)


def _poses() -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 20)
    gt = np.zeros((20, 7))
    gt[:, 0], gt[:, 1], gt[:, 3] = 10 * np.cos(t), 10 * np.sin(t), 1.0
    return gt


def test_plot_trajectories_directory_path_is_an_error(tmp_path: Path) -> None:
    gt = _poses()
    with pytest.raises(ParameterError, match=r"path: .* is a directory"):
        plot_trajectories(gt, {"gt": gt}, tmp_path)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["traj", "traj.xyz"])
def test_plot_trajectories_needs_an_image_suffix(tmp_path: Path, name: str) -> None:
    gt = _poses()
    with pytest.raises(ParameterError, match=r"path: .*needs an image suffix"):
        plot_trajectories(gt, {"gt": gt}, tmp_path / name)
    assert list(tmp_path.iterdir()) == []  # before: wrote traj.png and returned traj


def test_plot_trajectories_writes_exactly_path_atomically(tmp_path: Path) -> None:
    gt = _poses()
    for name in ("t.png", "t.PDF", "t.svg"):
        out = plot_trajectories(gt, {"gt": gt}, tmp_path / "sub" / name)
        assert out == tmp_path / "sub" / name and out.stat().st_size > 100
    assert (tmp_path / "sub" / "t.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "sub" / "t.PDF").read_bytes()[:5] == b"%PDF-"
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["t.PDF", "t.png", "t.svg"]
    with pytest.raises(TypeError, match="path"):
        plot_trajectories(gt, {"gt": gt}, 3)  # type: ignore[arg-type]
