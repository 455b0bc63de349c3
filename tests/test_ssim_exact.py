"""ganloc.ssim / ganloc.score_matrix against exact rational arithmetic (issue 26.1).

scikit-image evaluates the local (co)variances as ``w * x² − μ²`` on the raw values; where the
local means are far from zero against the local spread (plateaus, a small ``data_range``)
that cancels catastrophically, so the reference here is the definition evaluated exactly
with :class:`fractions.Fraction` (window weights: the float64 weights, renormalised to sum
to exactly 1; every input value taken as the float it is).
"""

from __future__ import annotations

from fractions import Fraction

import ganloc
import numpy as np
import pytest
from ganloc import ParameterError
from hypothesis import given, settings
from hypothesis import strategies as st

TOL = 1e-5


def _weights(window: str, sigma: float = 1.5) -> list[Fraction]:
    if window == "uniform":
        return [Fraction(1, 7)] * 7
    r = int(3.5 * sigma + 0.5)
    raw = np.exp(-0.5 * (np.arange(2 * r + 1) - r) ** 2 / sigma**2)
    w = [Fraction(float(v)) for v in raw / raw.sum()]
    total = sum(w)
    return [v / total for v in w]


def exact_ssim(a: np.ndarray, b: np.ndarray, window: str, data_range: float,
               normalize: bool) -> float:
    """Mean SSIM over the valid region, every operation exact (rounded once, at the end)."""
    w = _weights(window)
    n = len(w)

    def prep(x: np.ndarray) -> list[list[Fraction]]:
        v = [[Fraction(float(t)) for t in row] for row in x]
        if normalize:
            lo, hi = min(map(min, v)), max(map(max, v))
            v = [[(t - lo) / (hi - lo) if hi > lo else Fraction(0) for t in row] for row in v]
        return v

    xa, xb = prep(a), prep(b)
    h, wd = a.shape
    cov = Fraction(n * n, n * n - 1) if window == "uniform" else Fraction(1)
    c1 = (Fraction(0.01) * Fraction(data_range)) ** 2
    c2 = (Fraction(0.03) * Fraction(data_range)) ** 2
    total = Fraction(0)
    for r in range(h - n + 1):
        for c in range(wd - n + 1):
            cells = [(w[i] * w[j], xa[r + i][c + j], xb[r + i][c + j])
                     for i in range(n) for j in range(n)]
            ma = sum(t * x for t, x, _ in cells)
            mb = sum(t * y for t, _, y in cells)
            va = cov * sum(t * (x - ma) ** 2 for t, x, _ in cells)
            vb = cov * sum(t * (y - mb) ** 2 for t, _, y in cells)
            vab = cov * sum(t * (x - ma) * (y - mb) for t, x, y in cells)
            total += ((2 * ma * mb + c1) * (2 * vab + c2)
                      / ((ma * ma + mb * mb + c1) * (va + vb + c2)))
    return float(total / ((h - n + 1) * (wd - n + 1)))


def _issue_maps(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The maps of issue 26.1: a textured band 1e-3 high over a plateau at 0.999."""
    rng = np.random.default_rng(seed)
    a = np.full((15, 12), 0.999)
    a[:7] = rng.random((7, 12)) * 1e-3 + 0.999
    b = np.full((15, 12), 0.999)
    b[:7] = rng.random((7, 12)) * 1e-3 + 0.999
    return a, b


@pytest.mark.parametrize(("normalize", "want"), [(True, 0.668862), (False, 0.674216)])
def test_issue_plateau_maps_with_a_small_data_range_are_exact(normalize, want):
    """Used to give -0.3157 (ssim) with normalisation, 0.4532 (both) without."""
    a, b = _issue_maps()
    kw = dict(window="uniform", data_range=1e-7, normalize=normalize)
    exact = exact_ssim(a, b, "uniform", 1e-7, normalize)
    assert exact == pytest.approx(want, abs=1e-6)
    assert ganloc.ssim(a, b, **kw) == pytest.approx(exact, abs=1e-9)
    assert float(ganloc.score_matrix(a, b, **kw)[0, 0]) == pytest.approx(exact, abs=TOL)
    pytest.importorskip("torch")
    assert float(ganloc.score_matrix(a, b, device="cpu", **kw)[0, 0]) == pytest.approx(
        exact, abs=TOL)
    # With a full lane group of database maps (the batch kernel's usual shape) too.
    s = ganloc.score_matrix(np.stack([a, b]), np.stack([b] * 17 + [a]), **kw)
    assert s[0, :17] == pytest.approx(exact, abs=TOL)


def _plateau_map(rng: np.random.Generator, base: float, amp: float) -> np.ndarray:
    """A 15 x 12 map at ``base`` with one textured region of height ``amp``: a band of
    rows, a band of columns or a rectangle, the rest an exact plateau."""
    m = np.full((15, 12), base)
    kind = rng.integers(3)
    if kind == 0:
        r = rng.integers(1, 15)
        m[:r] = base + amp * rng.random((r, 12))
    elif kind == 1:
        c = rng.integers(1, 12)
        m[:, c:] = base + amp * rng.random((15, 12 - c))
    else:
        r, c = rng.integers(0, 11), rng.integers(0, 7)
        m[r:r + 4, c:c + 5] = base + amp * rng.random((4, 5))
    return m


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), scale_exp=st.integers(-12, 12),
       window=st.sampled_from(["uniform", "gaussian"]), normalize=st.booleans(),
       base=st.sampled_from([0.999, 0.5, -3.0, 0.0]), amp_exp=st.floats(-6, 0),
       rel_range_exp=st.floats(-7.9, 1))
def test_plateau_maps_at_any_scale_match_exact_arithmetic(seed, scale_exp, window, normalize,
                                                          base, amp_exp, rel_range_exp):
    """Plateau maps scaled by 1e-12 .. 1e12 with data_range down to the 1e8 limit."""
    rng = np.random.default_rng(seed)
    scale = 10.0**scale_exp
    amp = 10.0**amp_exp
    a = _plateau_map(rng, base, amp) * scale
    b = _plateau_map(rng, base, amp) * scale
    data_range = scale * 10.0**rel_range_exp
    if normalize:
        data_range = max(10.0**rel_range_exp, 1.01e-8)  # values in [0, 1]
    else:  # |value| / data_range within the documented 1e8
        data_range = max(data_range, float(np.abs(np.stack([a, b])).max()) * 1.01e-8)
    exact = exact_ssim(a, b, window, data_range, normalize)
    kw = dict(window=window, data_range=data_range, normalize=normalize)
    assert ganloc.ssim(a, b, **kw) == pytest.approx(exact, abs=1e-9)
    for dq, dd in ((a, b), (np.stack([a] * 3), np.stack([b] * 17))):
        got = ganloc.score_matrix(dq, dd, **kw)
        np.testing.assert_allclose(got, exact, atol=TOL, rtol=0)


def test_the_documented_limit_is_refused_not_approximated():
    a, b = _issue_maps()
    with pytest.raises(ParameterError, match="data_range"):
        ganloc.ssim(a * 1e4, b * 1e4, normalize=False, data_range=1e-5)
    with pytest.raises(ParameterError, match="data_range"):
        ganloc.score_matrix(a, b, window="uniform", data_range=1e-9)


@pytest.mark.parametrize("value", ["no", "False", 1, 0, None, 1.0])
@pytest.mark.parametrize("func", ["ssim", "score_matrix", "score_matrix_torch"])
def test_normalize_must_be_a_bool(func, value):
    """Issue 26.9: ``normalize="no"`` used to mean True."""
    a, b = _issue_maps()
    call = {"ssim": lambda **kw: ganloc.ssim(a, b, **kw),
            "score_matrix": lambda **kw: ganloc.score_matrix(a, b, **kw),
            "score_matrix_torch": lambda **kw: ganloc.score_matrix(a, b, device="cpu", **kw)}
    with pytest.raises(TypeError, match="^normalize: expected a bool"):
        call[func](normalize=value)
    assert call[func](normalize=np.bool_(False)) is not None
