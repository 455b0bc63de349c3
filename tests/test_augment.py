"""Photometric copies for pose training (ganloc.data.augment)."""

from __future__ import annotations

import numpy as np
import pytest
from ganloc.data.augment import photometric_copies
from ganloc.exceptions import DimensionError, ParameterError, ShapeError


def _images(n: int = 5, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:24, 0:32]
    base = (127 + 100 * np.sin(xx / 3.0) * np.cos(yy / 4.0))[None, ..., None]
    return np.clip(base + rng.normal(0, 10, (n, 24, 32, 3)), 0, 255).astype(np.uint8)


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a, b = a.mean(-1).ravel(), b.mean(-1).ravel()
    a, b = a - a.mean(), b - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def test_layout_seed_and_structure() -> None:
    im = _images()
    out = photometric_copies(im, 3, seed=7)
    assert out.shape == (15, 24, 32, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, photometric_copies(im, 3, seed=7))
    assert not np.array_equal(out, photometric_copies(im, 3, seed=8))
    # copy k of image i sits at k * N + i: same scene (high correlation), other appearance
    for k in range(3):
        for i in range(5):
            c = out[k * 5 + i]
            assert _ncc(c, im[i]) > 0.8
            assert np.abs(c.astype(float) - im[i]).mean() > 1.0
    # global appearance really varies across copies (brightness spread)
    assert np.std(out.reshape(15, -1).mean(1)) > 5.0
    assert photometric_copies(im, 0).shape == (0, 24, 32, 3)


def test_bad_arguments() -> None:
    with pytest.raises(TypeError, match="images"):
        photometric_copies(_images().astype(np.float32), 1)
    with pytest.raises(DimensionError, match="images"):  # wrong ndim: a TypeError
        photometric_copies(_images()[..., 0], 1)
    with pytest.raises(ShapeError, match=r"images: expected \(N, H, W, 3\)"):
        photometric_copies(_images()[..., :2], 1)
    with pytest.raises(ParameterError, match="copies"):
        photometric_copies(_images(), -1)
    for bad in (1.5, True):  # not an int: a TypeError
        with pytest.raises(TypeError, match="copies"):
            photometric_copies(_images(), bad)  # type: ignore[arg-type]
