"""Every exception type in ganloc.exceptions, and one rule for a wrong ndim (issue 15.4)."""

from __future__ import annotations

import ast
from pathlib import Path

import ganloc
import ganloc.exceptions as exc
import numpy as np
import pytest
import torch
from ganloc.data import augment
from ganloc.evaluation import flow, metrics, retrieval, seqslam
from ganloc.models import netvlad

PKG = Path(ganloc.__file__).resolve().parent


def test_every_exception_class_is_in_ganloc_exceptions() -> None:
    defined = set()
    for path in PKG.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef) and any(
                    isinstance(b, ast.Name) and b.id.endswith(("Error", "Exception"))
                    for b in node.bases):
                defined.add(node.name)
    assert defined and defined <= set(exc.__all__), defined - set(exc.__all__)
    for name in ("GanlocValueError", "ShapeError", "ParameterError", "NonFiniteError"):
        assert getattr(exc, name) is getattr(ganloc._core, name)
    from ganloc.data import DatasetError, DatasetNotFoundError
    from ganloc.utils import CheckpointError

    assert (DatasetError, DatasetNotFoundError, CheckpointError) == (
        exc.DatasetError, exc.DatasetNotFoundError, exc.CheckpointError)


def test_dimension_error_is_a_type_error_and_a_shape_error() -> None:
    assert issubclass(exc.DimensionError, TypeError)
    assert issubclass(exc.DimensionError, exc.ShapeError)
    with pytest.raises(exc.DimensionError, match=r"x: expected a 2-D \(Q, D\) array"):
        exc.check_ndim(np.zeros(3), "x", 2, "(Q, D)")
    exc.check_ndim(np.zeros((2, 2)), "x", (2, 3))


@pytest.mark.parametrize("call", [
    lambda: flow.flow_match(np.ones(3), hidden_cost=1.0),
    lambda: flow.estimate_hidden_cost(np.ones(3)),
    lambda: flow.cosine_similarity(np.ones(3), np.ones((2, 3))),
    lambda: flow.hog_descriptors(np.zeros((1, 2, 16, 16, 1), np.uint8)),
    lambda: metrics.pr_curve(np.zeros(4), metrics.gt_from_tolerance(3, 4, 0)),
    lambda: metrics.gt_from_bool(np.ones(3, bool)),
    lambda: seqslam.enhance_contrast(np.ones(3)),
    lambda: seqslam.sad_matrix(np.ones((1, 1, 4, 4)), np.ones((1, 4, 4))),
    lambda: ganloc.score_matrix(np.zeros(16, np.float32), np.zeros((1, 16, 16), np.float32)),
    lambda: retrieval.cosine_scores(np.ones((1, 2, 3), np.float32), np.ones((2, 3), np.float32)),
    lambda: augment.photometric_copies(np.zeros((4, 4, 3), np.uint8), 1),
    lambda: netvlad.as_image_tensor(np.zeros((1, 1, 4, 4, 3), np.uint8)),
    lambda: netvlad.as_image_tensor(np.zeros((4, 4), np.float32)),
    lambda: netvlad.NetVLADModel(netvlad.NetVLADSpec(backbone="small", width=0.25, clusters=2))(
        torch.zeros(3, 16, 16)),
])
def test_a_wrong_ndim_is_one_error_everywhere(call) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(exc.DimensionError):
        call()


def test_a_wrong_channel_count_is_a_shape_error_not_a_type_error() -> None:
    m = netvlad.NetVLADModel(netvlad.NetVLADSpec(backbone="small", width=0.25, clusters=2))
    for call in (lambda: m(torch.zeros(1, 4, 16, 16)),
                 lambda: netvlad.as_image_tensor(np.zeros((1, 8, 8, 4), np.uint8)),
                 lambda: augment.photometric_copies(np.zeros((1, 8, 8, 4), np.uint8), 1)):
        with pytest.raises(exc.ShapeError) as info:
            call()
        assert not isinstance(info.value, TypeError)
