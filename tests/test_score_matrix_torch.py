"""ganloc.score_matrix(device=...): the torch path against the Rust path (issue 14, part 3).

Everything runs on CPU torch (``device="cpu"`` is the same code as on a GPU); the CUDA test
runs where a GPU is present. Agreement with the Rust path: within 1e-5 absolute.
"""

from __future__ import annotations

import sys

import ganloc
import numpy as np
import pytest
from conftest import plateau_maps
from ganloc import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from skimage.metrics import structural_similarity

torch = pytest.importorskip("torch")
from ganloc.evaluation import ssim_torch  # noqa: E402  (after the torch skip)

TOL = 1e-5


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """The machine is shared: one intra-op thread for torch in these tests."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _both(q, db, device="cpu", **kw):
    """(Rust result, torch result) of the same call."""
    return (ganloc.score_matrix(q, db, threads=1, **kw),
            ganloc.score_matrix(q, db, device=device, **kw))


def _close(q, db, device="cpu", **kw):
    rust, tch = _both(q, db, device, **kw)
    assert tch.dtype == np.float32 and tch.shape == rust.shape
    np.testing.assert_allclose(tch, rust, atol=TOL, rtol=0)
    return tch


@pytest.mark.parametrize(("window", "shape"), [
    *((w, s) for w in ("gaussian", "uniform") for s in ((64, 64), (37, 53), (11, 30), (30, 11))),
    ("gaussian", (11, 11)), ("uniform", (7, 7)), ("uniform", (7, 12)),  # H or W = window
])
def test_random_maps_match_rust(rng, window, shape):
    q = rng.standard_normal((3, *shape)).astype(np.float32) * 40 + 7
    db = rng.standard_normal((5, *shape)).astype(np.float32) * 40 + 7
    _close(q, db, window=window)


@pytest.mark.parametrize("window", ["gaussian", "uniform"])
def test_options_match_rust(rng, window):
    q = rng.random((2, 25, 31)) * 3.0  # float64
    db = rng.random((4, 25, 31)) * 3.0
    _close(q, db, window=window, normalize=False, data_range=3.0)
    _close(q, db, window=window, data_range=2.5)
    _close(q, db, window=window, k1=0.05, k2=0.2)
    _close(q, db, window=window, win_size=5, sigma=0.8)
    _close(q, db, window=window, win_size=9)
    if window == "gaussian":
        _close(q, db, window=window, sigma=1.0)  # default win_size 2 * int(4.0) + 1 = 9


def test_constant_maps_and_single_maps(rng):
    c = np.full((16, 16), 5.0, np.float32)
    z = np.zeros((16, 16), np.float32)
    maps = np.stack([c, z, rng.random((16, 16), dtype=np.float32)])
    got = _close(maps, maps)
    assert got[0, 1] == pytest.approx(1.0, abs=1e-6)  # both normalise to zeros
    _close(maps, maps, normalize=False)
    one = _close(maps[2], maps)  # a single (H, W) query
    assert one.shape == (1, 3)
    assert _close(maps, maps[2]).shape == (3, 1)


@pytest.mark.parametrize("window", ["uniform", "gaussian"])
@pytest.mark.parametrize(("levels", "normalize", "data_range"), [
    ((0.0, 1.0), True, 1.0),
    ((1000.0, 1000.3, 1000.9), False, 1.0),
])
def test_nearly_constant_plateaus_match_rust(window, levels, normalize, data_range):
    """The adversarial maps of issue 16.12 (flat regions far from the mean), where the
    float32 cross term is a small difference of large products."""
    for noise in (0.0, 1e-7, 1e-5):
        q = plateau_maps(3, levels, noise, 1)
        db = np.concatenate([q, plateau_maps(5, levels, noise, 2)]).astype(np.float32)
        _close(q.astype(np.float32), db, window=window, normalize=normalize,
               data_range=data_range)


def test_chunks_and_blocks_with_ragged_edges(rng, monkeypatch):
    q = rng.random((7, 20, 18), dtype=np.float32)
    db = rng.random((5, 20, 18), dtype=np.float32)
    want = ganloc.score_matrix(q, db, threads=1)
    per_pair, per_map = 4 * 3 * 20 * 18, 8 * 8 * 20 * 18
    seen = set()
    for chunk, maps in [(per_pair, per_map), (3 * per_pair, 3 * per_map),
                        (6 * per_pair, 3 * per_map), (10 * per_pair, 100 * per_map),
                        (2 * per_pair, 100 * per_map), (1 << 30, 1 << 30)]:
        pl = ssim_torch.plan(7, 5, 20, 18, chunk, maps)
        seen.add((pl.map_block, pl.bq, pl.bd))
        monkeypatch.setitem(ssim_torch.CHUNK_BYTES, "cpu", chunk)
        monkeypatch.setattr(ssim_torch, "MAP_BYTES", maps)
        np.testing.assert_allclose(ganloc.score_matrix(q, db, device="cpu"), want, atol=TOL,
                                   rtol=0)
    # blocks of 1 and 3 maps (7 = 3 + 3 + 1, 5 = 3 + 2) or all; ragged chunks (2 + 1 in a
    # block of 3, 2 + 2 + 2 + 1, 2 + 2 + 1) up to the whole problem in one chunk
    assert seen == {(1, 1, 1), (3, 1, 3), (3, 2, 3), (100, 2, 5), (100, 1, 2),
                    ((1 << 30) // per_map, 7, 5)}, seen


def test_out_array_and_empty_inputs(rng, tmp_path):
    q = rng.random((4, 24, 24), dtype=np.float32)
    db = rng.random((6, 24, 24), dtype=np.float32)
    want = ganloc.score_matrix(q, db)
    out = np.full((4, 6), -9, np.float32)
    assert ganloc.score_matrix(q, db, out=out, device="cpu") is out
    np.testing.assert_allclose(out, want, atol=TOL, rtol=0)
    mm = np.lib.format.open_memmap(tmp_path / "s.npy", mode="w+", dtype=np.float32,
                                   shape=(4, 6))
    ganloc.score_matrix(q, db, out=mm, device=torch.device("cpu"))
    mm.flush()
    np.testing.assert_allclose(np.load(tmp_path / "s.npy"), want, atol=TOL, rtol=0)
    wide = np.zeros((4, 12), np.float32)
    ganloc.score_matrix(q, db, out=wide[:, ::2], device="cpu")
    np.testing.assert_allclose(wide[:, ::2], want, atol=TOL, rtol=0)
    assert not wide[:, 1::2].any()
    assert ganloc.score_matrix(q[:0], db, device="cpu").shape == (0, 6)
    assert ganloc.score_matrix(q, db[:0], device="cpu").shape == (4, 0)


def test_strides_byte_order_and_dtypes(rng):
    big = rng.random((8, 30, 40))
    q = big[::2, :, ::2]  # non-contiguous float64
    db = np.asfortranarray(big[1::2, :, 1::2].astype(np.float32))
    _close(q, db)
    _close(q, db.astype(">f4"))
    ro = db.copy()
    ro.flags.writeable = False  # as a read-only memory map
    _close(q, ro)


def _norm(x):
    x = x.astype(np.float64)
    return (x - x.min()) / (x.max() - x.min())


def test_scikit_image_reference(rng):
    a, b = rng.random((2, 33, 47))
    got = ganloc.score_matrix(np.stack([a, b]), np.stack([b, a]), device="cpu")
    g = structural_similarity(_norm(a), _norm(b), gaussian_weights=True, sigma=1.5,
                              use_sample_covariance=False, data_range=1.0)
    assert got[0, 0] == pytest.approx(g, abs=TOL) and got[1, 1] == pytest.approx(g, abs=TOL)
    assert got[0, 1] == pytest.approx(1.0, abs=TOL)
    u = ganloc.score_matrix(a, b, window="uniform", device="cpu")[0, 0]
    assert u == pytest.approx(structural_similarity(_norm(a), _norm(b), data_range=1.0),
                              abs=TOL)


_maps = arrays(np.float32, st.tuples(st.integers(1, 3), st.integers(7, 16), st.integers(7, 16)),
               elements=st.floats(-1e3, 1e3, width=32))


@settings(max_examples=30, deadline=None)
@given(_maps, st.integers(0, 2**32 - 1), st.sampled_from(["gaussian", "uniform"]),
       st.booleans())
def test_property_matches_rust(maps, seed, window, normalize):
    if window == "gaussian" and min(maps.shape[1:]) < 11:
        window = "uniform"
    other = np.random.default_rng(seed).permutation(maps.reshape(-1)).reshape(maps.shape)
    kw = dict(window=window, normalize=normalize, data_range=1.0 if normalize else 2e3)
    _close(maps, other, **kw)
    _close(maps, maps, **kw)


def test_bad_device_and_threads(rng):
    q = rng.random((2, 16, 16), dtype=np.float32)
    with pytest.raises(TypeError, match="device: expected a str or torch.device, got int"):
        ganloc.score_matrix(q, q, device=0)
    with pytest.raises(ParameterError, match="device: not a device name"):
        ganloc.score_matrix(q, q, device="gpu-please")
    with pytest.raises(ParameterError, match="device: must be 'cpu' or a CUDA device"):
        ganloc.score_matrix(q, q, device="meta")
    if not torch.cuda.is_available():
        with pytest.raises(ParameterError, match="device: 'cuda' requested, but CUDA is not"):
            ganloc.score_matrix(q, q, device="cuda")
    else:
        with pytest.raises(ParameterError, match="device: 'cuda:99' does not exist"):
            ganloc.score_matrix(q, q, device="cuda:99")
    with pytest.raises(ParameterError, match="threads: applies to the Rust path"):
        ganloc.score_matrix(q, q, device="cpu", threads=2)
    with pytest.raises(TypeError, match="threads"):
        ganloc.score_matrix(q, q, device="cpu", threads=True)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        (dict(db=np.zeros((3, 16, 17), np.float32)), ShapeError, "db: maps must have the same"),
        (dict(q=np.zeros((2, 8, 8), np.float32), db=np.zeros((3, 8, 8), np.float32)),
         ShapeError, "q: maps of \\(8, 8\\) are smaller than the 11 x 11 window"),
        (dict(q=np.zeros((2, 16, 16), np.float16)), TypeError, "q: expected dtype float32"),
        (dict(db=np.zeros((2, 16, 16), np.int32)), TypeError, "db: expected dtype"),
        (dict(win_size=4), ParameterError, "win_size"),
        (dict(sigma=-1.0), ParameterError, "sigma"),
        (dict(data_range=0.0), ParameterError, "data_range"),
        (dict(k1=0.0), ParameterError, "k1"),
        (dict(window="box"), ParameterError, "window"),
        (dict(sigma="abc"), TypeError, "sigma: expected a number"),
        (dict(out=np.zeros((3, 3), np.float32)), ShapeError, "out: must have shape \\(2, 3\\)"),
        (dict(out=np.zeros((2, 3), np.float64)), ShapeError, "out: expected dtype float32"),
        (dict(out=[[0.0] * 3] * 2), ShapeError, "out: expected a numpy array"),
        (dict(out=np.zeros(6, np.float32)), ShapeError, "out: expected a 2-D array"),
    ],
)
def test_bad_input_names_the_argument_as_the_rust_path(kwargs, exc, match):
    args = dict(q=np.random.default_rng(0).random((2, 16, 16), dtype=np.float32),
                db=np.random.default_rng(1).random((3, 16, 16), dtype=np.float32))
    args.update(kwargs)
    q, db = args.pop("q"), args.pop("db")
    with pytest.raises(exc, match=match):
        ganloc.score_matrix(q, db, **args)
    with pytest.raises(exc, match=match):
        ganloc.score_matrix(q, db, device="cpu", **args)


def test_non_finite_read_only_and_shared_out(rng):
    q = rng.random((2, 16, 16), dtype=np.float32)
    for bad in (np.nan, np.inf, -np.inf):
        db = q.copy()
        db[1, 4, 5] = bad
        target = np.full((2, 2), 7.0, np.float32)
        with pytest.raises(NonFiniteError, match=r"db: .*\[1, 4, 5\]"):
            ganloc.score_matrix(q, db, out=target, device="cpu")
        assert np.all(target == 7.0)
        with pytest.raises(NonFiniteError, match=r"q: .*\[1, 4, 5\]"):
            ganloc.score_matrix(db, q, device="cpu")
    with pytest.raises(ParameterError, match="data_range: .*q holds values up to"):
        ganloc.score_matrix(q * 1e9, q, normalize=False, device="cpu")
    ro = np.zeros((2, 2), np.float32)
    ro.flags.writeable = False
    with pytest.raises(ShapeError, match="read-only"):
        ganloc.score_matrix(q, q, out=ro, device="cpu")
    qq = rng.random((4, 16, 16), dtype=np.float32)
    with pytest.raises(ShapeError, match="out: shares memory with an input"):
        ganloc.score_matrix(qq, qq.copy(), out=qq[:, 0, :4], device="cpu")


def test_matmul_precision_is_forced_and_restored(rng):
    q = rng.random((2, 20, 20), dtype=np.float32)
    old = torch.get_float32_matmul_precision()
    try:
        torch.set_float32_matmul_precision("medium")  # would allow bf16/TF32 products
        _close(q, q[::-1].copy())
        assert torch.get_float32_matmul_precision() == "medium"
    finally:
        torch.set_float32_matmul_precision(old)


def test_rust_path_does_not_import_torch():
    import subprocess

    code = ("import sys, numpy as np, ganloc; m = np.random.rand(2, 16, 16);"
            "ganloc.score_matrix(m, m); assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("window", ["gaussian", "uniform"])
def test_cuda_matches_rust(rng, window, monkeypatch):
    q = rng.standard_normal((9, 37, 53)).astype(np.float32) * 40 + 7
    db = rng.standard_normal((20, 37, 53)).astype(np.float32) * 40 + 7
    _close(q, db, device="cuda", window=window)
    _close(q, db, device=torch.device("cuda", 0), window=window, normalize=False,
           data_range=300.0)
    p = plateau_maps(6, (0.0, 1.0), 1e-7, 3).astype(np.float32)
    _close(p, p[::-1].copy(), device="cuda", window=window)
    monkeypatch.setitem(ssim_torch.CHUNK_BYTES, "cuda", 3 * 4 * 3 * 37 * 53)
    _close(q, db, device="cuda", window=window)
