"""Pose errors, the Table 3 table and the trajectory plot (ganloc.evaluation.pose)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from ganloc.evaluation.pose import (
    PoseErrors,
    check_poses,
    evaluate_poses,
    plot_trajectories,
    pose_table,
    rotation_errors,
    translation_errors,
)
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics.pairwise import paired_euclidean_distances


def _quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """[qw, qx, qy, qz] of an axis-angle vector (test-side closed form)."""
    th = np.linalg.norm(r)
    if th < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return np.concatenate([[np.cos(th / 2)], np.sin(th / 2) * r / th])


def _random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    rv = rng.normal(size=(n, 3)) * rng.uniform(0, np.pi / np.sqrt(3), size=(n, 1))
    poses = np.zeros((n, 7))
    poses[:, :3] = rng.normal(scale=20, size=(n, 3))
    poses[:, 3:] = np.stack([_quat_from_rotvec(r) for r in rv])
    return poses, rv


def test_translation_matches_sklearn(rng: np.random.Generator) -> None:
    gt, _ = _random_poses(rng, 50)
    pred, _ = _random_poses(rng, 50)
    ref = paired_euclidean_distances(pred[:, :3], gt[:, :3])
    np.testing.assert_allclose(translation_errors(pred, gt), ref, rtol=1e-12)


def test_rotation_matches_opencv_relative_rotation(rng: np.random.Generator) -> None:
    # Reference: the angle of R_gt^T R_pred via OpenCV's Rodrigues (independent of the
    # quaternion dot-product formula under test).
    gt, rv_gt = _random_poses(rng, 40)
    pred, rv_pred = _random_poses(rng, 40)
    ref = []
    for a, b in zip(rv_gt, rv_pred):
        ra, _ = cv2.Rodrigues(a.reshape(3, 1))
        rb, _ = cv2.Rodrigues(b.reshape(3, 1))
        rel, _ = cv2.Rodrigues(ra.T @ rb)
        ref.append(np.degrees(np.linalg.norm(rel)))
    np.testing.assert_allclose(rotation_errors(pred, gt), ref, atol=1e-6)


def test_rotation_hand_cases() -> None:
    gt = np.array([[0, 0, 0, 1, 0, 0, 0]] * 3, dtype=float)
    s = np.sqrt(0.5)
    pred = np.array([
        [0, 0, 0, s, 0, 0, s],        # 90 deg about z
        [0, 0, 0, -1, 0, 0, 0],       # -q: the same rotation
        [0, 0, 0, 0, 1, 0, 0],        # 180 deg about x
    ])
    np.testing.assert_allclose(rotation_errors(pred, gt), [90.0, 0.0, 180.0], atol=1e-6)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 1e-3), st.floats(0.01, 100.0), st.booleans())
def test_rotation_invariant_to_scale_and_sign(q: list[float], scale: float, flip: bool) -> None:
    gt = np.array([[1, 2, 3, *q]], dtype=float)
    pred = gt.copy()
    pred[0, 3:] *= scale * (-1 if flip else 1)
    assert rotation_errors(pred, gt)[0] == pytest.approx(0.0, abs=1e-4)


def test_summary_statistics(rng: np.random.Generator) -> None:
    gt, _ = _random_poses(rng, 21)
    pred, _ = _random_poses(rng, 21)
    e = evaluate_poses(pred, gt)
    t, r = translation_errors(pred, gt), rotation_errors(pred, gt)
    assert e.n == 21
    assert e.mean_translation == pytest.approx(np.mean(t))
    assert e.median_translation == pytest.approx(np.median(t))
    assert e.mean_rotation == pytest.approx(np.mean(r))
    assert e.median_rotation == pytest.approx(np.median(r))
    assert set(e.summary()) == {"n", "mean_translation_m", "median_translation_m",
                                "mean_rotation_deg", "median_rotation_deg"}
    assert "m," in str(e)


def test_bad_poses() -> None:
    good = np.array([[0, 0, 0, 1, 0, 0, 0]], dtype=float)
    with pytest.raises(TypeError, match="missing"):
        check_poses(None)
    with pytest.raises(ShapeError, match=r"\(N, 7\)"):
        check_poses(np.zeros((3, 6)))
    with pytest.raises(ShapeError, match="N = 0"):
        check_poses(np.zeros((0, 7)))
    nan = good.copy()
    nan[0, 1] = np.nan
    with pytest.raises(NonFiniteError, match="row 0"):
        evaluate_poses(nan, good)
    zero = good.copy()
    zero[0, 3] = 0.0
    with pytest.raises(ParameterError, match="zero norm"):
        evaluate_poses(good, zero)
    with pytest.raises(ShapeError, match="same number"):
        evaluate_poses(np.repeat(good, 2, 0), good)
    with pytest.raises(TypeError):
        check_poses(np.array([["a"] * 7]))


def _errors(t: list[float], r: list[float]) -> PoseErrors:
    return PoseErrors(np.asarray(t, float), np.asarray(r, float))


def test_pose_table_layout_and_average() -> None:
    res = {
        "Robotcar": {"PoseNet": _errors([28.0, 29.2], [1.8, 1.8]),
                     "PoseNet++": _errors([19.3], [1.1]), "Ours": _errors([10.5], [0.8])},
        "VKITTI": {"PoseNet": _errors([42.2], [2.5]), "PoseNet++": _errors([22.1], [2.0]),
                   "Ours": _errors([12.7], [1.3])},
    }
    md = pose_table(res)
    lines = md.strip().splitlines()
    assert lines[0] == "| Dataset | PoseNet | PoseNet++ | Ours |"
    assert lines[2] == "| Robotcar | 28.6 m, 1.8° | 19.3 m, 1.1° | **10.5 m, 0.8°** |"
    # The paper's Table 3 average row: 35.4 m, 2.2 deg / 20.7 m, 1.6 deg / 11.6 m, 1.1 deg
    # (its numbers round half-up; ours are means of the per-dataset means).
    assert lines[4].startswith("| Average | 35.4 m, 2.1")
    assert "| 20.7 m, 1.6° | **11.6 m, 1.1" in lines[4]
    med = pose_table(res, stat="median", fmt="text", methods=["Ours", "PoseNet"])
    assert med.splitlines()[0].split() == ["Dataset", "Ours", "PoseNet"]
    assert "28.6 m" in med  # median of two values
    tex = pose_table(res, fmt="latex")
    assert tex.startswith("\\begin{tabular}{cccc}")
    assert "\\textbf{10.5}m, \\textbf{0.8}$^\\circ$" in tex
    with pytest.raises(ParameterError):
        pose_table(res, stat="max")  # type: ignore[arg-type]
    with pytest.raises(ParameterError):
        pose_table({})
    with pytest.raises(ParameterError, match="NetVLAD"):
        pose_table(res, methods=["NetVLAD"])


def test_pose_table_missing_cell() -> None:
    res = {"a": {"X": _errors([1.0], [1.0])}, "b": {"X": _errors([3.0], [3.0]),
                                                   "Y": _errors([2.0], [2.0])}}
    md = pose_table(res)
    assert "| a | 1.0 m, 1.0° | – |" in md
    assert "| Average | 2.0 m, 2.0° | – |" in md  # no average over an incomplete column


def test_plot_trajectories(tmp_path, rng: np.random.Generator) -> None:  # noqa: ANN001
    t = np.linspace(0, 2 * np.pi, 30)
    gt = np.zeros((30, 7))
    gt[:, 0], gt[:, 2], gt[:, 3] = 50 * np.cos(t), 30 * np.sin(t), 1.0
    pred = gt.copy()
    pred[:, :3] += rng.normal(scale=2, size=(30, 3))
    out = plot_trajectories(gt, {"PoseNet": pred, "Ours": gt}, tmp_path / "sub" / "fig8.png",
                            title="synthetic")
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 100 and img.shape[1] > 100
    assert img.std() > 5  # something was drawn
    with pytest.raises(ParameterError, match="plane"):
        plot_trajectories(gt, {}, tmp_path / "x.png", plane="xx")
    with pytest.raises(ShapeError, match="poses like gt"):
        plot_trajectories(gt, {"bad": gt[:5]}, tmp_path / "x.png")


def test_plot_auto_plane_picks_largest_variance(tmp_path) -> None:  # noqa: ANN001
    from ganloc.evaluation.pose import _plane_axes

    gt = np.zeros((10, 7))
    gt[:, 3] = 1
    gt[:, 0] = np.arange(10)        # x varies most
    gt[:, 1] = 0.01 * np.arange(10)  # y (down) nearly constant
    gt[:, 2] = 0.5 * np.arange(10)
    assert _plane_axes(gt, "auto") == (0, 2)
    assert _plane_axes(gt, "xy") == (0, 1)
