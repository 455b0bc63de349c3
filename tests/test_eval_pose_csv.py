"""``ganloc eval-pose`` and the pose maths on extreme but valid CSV files (issue 26.9): huge
quaternions and positions, a header-only file, a UTF-8 BOM, a UTF-16 file."""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from cli_helpers import run_cli
from ganloc.data.folder import read_poses_csv
from ganloc.evaluation.pose import check_poses, evaluate_poses, translation_errors
from ganloc.exceptions import DatasetError, NonFiniteError, ParameterError
from ganloc.geometry import normalize_quat, rotation_error_deg, stable_norm

HEADER = "name,x,y,z,qw,qx,qy,qz\n"


def _csv(path: Path, rows: str, *, encoding: str = "utf-8") -> Path:
    path.write_bytes((HEADER + rows).encode(encoding))
    return path


def _exact_norm(v: Any) -> float:
    """The 2-norm by exact rational arithmetic, rounded once."""
    s = sum(Fraction(float(x)) ** 2 for x in v)
    n, d = s.numerator, s.denominator
    # sqrt(n / d) = sqrt(n d) / d; the integer square root of n d 4^200 is exact to 2^-200
    return float(Fraction(math.isqrt(n * d * 4 ** 200), d * 2 ** 200))


@pytest.mark.parametrize("v", [(1e200, 1e200, 0, 0), (3e-200, 4e-200, 0, 0), (1e308, 1e308, 1e308),
                               (0.3, 0.4, 1.2), (2e-320, 0, 0)])
def test_stable_norm_exact(v: tuple[float, ...]) -> None:
    got = float(stable_norm(np.array(v, dtype=np.float64)))
    assert got == pytest.approx(_exact_norm(v), rel=4e-16, abs=0)
    rows = np.array([v, v])
    np.testing.assert_allclose(stable_norm(rows, axis=1), [_exact_norm(v)] * 2, rtol=4e-16)


def test_stable_norm_is_numpy_on_ordinary_values(rng: np.random.Generator) -> None:
    x = rng.normal(size=(20, 4))
    assert np.array_equal(stable_norm(x, axis=1), np.linalg.norm(x, axis=1))
    assert np.array_equal(stable_norm(x, axis=-1, keepdims=True),
                          np.linalg.norm(x, axis=-1, keepdims=True))
    assert float(stable_norm(x[0])) == float(np.linalg.norm(x[0]))


def test_huge_quaternion_is_a_rotation() -> None:
    q = np.array([1e200, 1e200, 0.0, 0.0])
    np.testing.assert_allclose(normalize_quat(q), [2 ** -0.5, 2 ** -0.5, 0, 0], rtol=1e-15)
    # (1, 1, 0, 0) is 90 degrees about x
    assert rotation_error_deg(np.array([1.0, 0, 0, 0]), q) == pytest.approx(90.0, abs=1e-9)
    p = np.array([[0, 0, 0, *q]])
    assert check_poses(p).shape == (1, 7)
    with pytest.raises(ParameterError, match="zero norm"):  # a really zero one still is
        check_poses(np.array([[0, 0, 0, 1e-300, 0, 0, 0]]))


def test_huge_positions() -> None:
    gt = np.array([[0, 0, 0, 1, 0, 0, 0.0]])
    pred = np.array([[1e308, 0, 0, 1, 0, 0, 0.0]])
    assert translation_errors(pred, gt)[0] == 1e308
    e = evaluate_poses(np.repeat(pred, 2, 0), np.repeat(gt, 2, 0))
    assert e.mean_translation == 1e308 and e.median_translation == 1e308
    assert "inf" not in str(e) and "1e+308 m" in str(e)
    far = np.array([[1.5e308, 1.5e308, 0, 1, 0, 0, 0.0]])
    with pytest.raises(NonFiniteError, match=r"row 0.*float64"):  # 2.1e308 m: not representable
        translation_errors(far, gt)


def test_read_poses_csv_huge_quaternion_and_bom(tmp_path: Path) -> None:
    p = _csv(tmp_path / "q.csv", "a,0,0,0,1e200,1e200,0,0\n")
    np.testing.assert_allclose(read_poses_csv(p)["a"][3:], [2 ** -0.5, 2 ** -0.5, 0, 0],
                               rtol=1e-15)
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + (HEADER + "a,1,2,3,1,0,0,0\n").encode())
    np.testing.assert_array_equal(read_poses_csv(bom)["a"], [1, 2, 3, 1, 0, 0, 0])


def test_read_poses_csv_utf16_names_the_file(tmp_path: Path) -> None:
    p = _csv(tmp_path / "u16.csv", "a,0,0,0,1,0,0,0\n", encoding="utf-16")
    with pytest.raises(DatasetError, match=r"u16\.csv.*UTF-8"):
        read_poses_csv(p)
    nul = tmp_path / "nul.csv"
    nul.write_bytes(HEADER.encode() + b"a,0,0\x00,0,1,0,0,0\n")
    with pytest.raises(DatasetError, match=r"nul\.csv"):
        read_poses_csv(nul)


# ---------------------------------------------------------------- the CLI, in one line each
def test_eval_pose_cli_extreme_values(tmp_path: Path, capsys: Any) -> None:
    gt = _csv(tmp_path / "gt.csv", "a,0,0,0,1,0,0,0\nb,0,0,0,1,0,0,0\n")
    q = _csv(tmp_path / "q.csv", "a,0,0,0,1e200,1e200,0,0\nb,0,0,0,1,0,0,0\n")
    rc, out, err = run_cli(capsys, "eval-pose", str(q), str(gt))
    assert rc == 0 and err == [], err
    assert out.startswith("0.00 m, 45.00 deg (mean); 0.00 m, 45.00 deg (median)")
    x = _csv(tmp_path / "x.csv", "a,1e308,0,0,1,0,0,0\nb,1e308,0,0,1,0,0,0\n")
    rc, out, err = run_cli(capsys, "eval-pose", str(x), str(gt))
    assert rc == 0 and err == [], err
    assert out.startswith("1e+308 m, 0.00 deg (mean); 1e+308 m, 0.00 deg (median)"), out


@pytest.mark.parametrize("which", ["predicted", "ground_truth"])
def test_eval_pose_cli_header_only(tmp_path: Path, capsys: Any, which: str) -> None:
    full = _csv(tmp_path / "full.csv", "a,0,0,0,1,0,0,0\n")
    empty = _csv(tmp_path / "empty.csv", "")
    args = (empty, full) if which == "predicted" else (full, empty)
    rc, _, err = run_cli(capsys, "eval-pose", *map(str, args))
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("ganloc: error: ") and "empty.csv" in err[0], err
    assert "stack" not in err[0]


def test_eval_pose_cli_bom_and_utf16(tmp_path: Path, capsys: Any) -> None:
    gt = _csv(tmp_path / "gt.csv", "a,0,0,0,1,0,0,0\n")
    bom = tmp_path / "bom.csv"
    bom.write_bytes(b"\xef\xbb\xbf" + (HEADER + "a,3,4,0,1,0,0,0\n").encode())
    rc, out, err = run_cli(capsys, "eval-pose", str(bom), str(gt))
    assert rc == 0 and out.startswith("5.00 m, 0.00 deg (mean)"), (out, err)
    u16 = _csv(tmp_path / "u16.csv", "a,0,0,0,1,0,0,0\n", encoding="utf-16")
    rc, _, err = run_cli(capsys, "eval-pose", str(u16), str(gt))
    assert rc == 2 and len(err) == 1 and "u16.csv" in err[0], err
