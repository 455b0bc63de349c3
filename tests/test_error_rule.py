"""The error rule: a wrong number of dimensions is decided by ``check_ndim`` everywhere."""

from __future__ import annotations

import ast
from pathlib import Path

import ganloc

_REJECTING = (ast.NotEq, ast.Lt, ast.Gt, ast.LtE, ast.GtE, ast.NotIn)


def _rank_checks_raising_shape_error(source: str) -> list[int]:
    """Lines of ``raise ShapeError(...)`` under an ``if`` that rejects an array's ``ndim``."""
    out = []
    for node in ast.walk(ast.parse(source)):
        if not isinstance(node, ast.If):
            continue
        rejects_rank = any(
            isinstance(c, ast.Compare) and isinstance(c.left, ast.Attribute)
            and c.left.attr == "ndim" and any(isinstance(op, _REJECTING) for op in c.ops)
            for c in ast.walk(node.test))
        if not rejects_rank:
            continue
        for st in node.body:
            if (isinstance(st, ast.Raise) and isinstance(st.exc, ast.Call)
                    and getattr(st.exc.func, "id", None) == "ShapeError"):
                out.append(st.lineno)
    return out


def test_no_module_raises_a_plain_shape_error_on_a_rank_check():
    root = Path(ganloc.__file__).parent
    found = {str(p.relative_to(root)): lines for p in sorted(root.rglob("*.py"))
             if (lines := _rank_checks_raising_shape_error(p.read_text()))}
    assert found == {}, f"use check_ndim for rank checks: {found}"


def test_the_scan_finds_what_it_names():
    bad = "if x.ndim != 2 or x.shape[0] < 3:\n    raise ShapeError('x')\n"
    ok = ("check_ndim(x, 'x', 2)\nif x.shape[0] < 3:\n    raise ShapeError('x')\n"
          "if x.ndim == 4 and x.shape[-1] != 3:\n    raise ShapeError('x')\n")
    assert _rank_checks_raising_shape_error(bad) == [2]
    assert _rank_checks_raising_shape_error(ok) == []


def test_a_rank_error_is_a_dimension_error_naming_the_argument():
    import numpy as np
    import pytest
    from ganloc.exceptions import DimensionError, ShapeError
    from ganloc.features.weights import fused_score_matrix

    with pytest.raises(DimensionError, match=r"db: expected a 4-D \(N, K, h, w\) array") as e:
        fused_score_matrix(np.zeros((2, 3, 16, 16), np.float32), np.zeros((2, 16, 16),
                                                                           np.float32))
    assert isinstance(e.value, TypeError) and isinstance(e.value, ShapeError)
