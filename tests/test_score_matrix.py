"""ganloc.score_matrix / ganloc.ssim against scikit-image, properties, and bad input."""

from __future__ import annotations

import os
import threading
import time

import ganloc
import numpy as np
import pytest
from conftest import load_nordland, plateau_maps, sigint_latency
from ganloc import NonFiniteError, ParameterError, ShapeError
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.ndimage import gaussian_filter
from skimage.metrics import structural_similarity

TOL = 1e-5


def _norm(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    lo, hi = x.min(), x.max()
    return (x - lo) / (hi - lo) if hi > lo else np.zeros_like(x)


def _skimage_matrix(q, db, window="gaussian", normalize=True, data_range=1.0):
    prep = _norm if normalize else (lambda x: x.astype(np.float64))
    kw = (dict(gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
          if window == "gaussian" else {})
    return np.array([[structural_similarity(prep(a), prep(b), data_range=data_range, **kw)
                      for b in db] for a in q])


@pytest.mark.parametrize("window", ["gaussian", "uniform"])
@pytest.mark.parametrize("shape", [(64, 64), (37, 53), (11, 30), (32, 64)])
def test_random_maps_match_skimage(rng, window, shape):
    q = rng.standard_normal((3, *shape)).astype(np.float32) * 40 + 7
    db = rng.standard_normal((18, *shape)).astype(np.float32) * 40 + 7
    got = ganloc.score_matrix(q, db, window=window)
    assert got.shape == (3, 18) and got.dtype == np.float32
    np.testing.assert_allclose(got, _skimage_matrix(q, db, window), atol=TOL, rtol=0)


@pytest.mark.parametrize("window", ["gaussian", "uniform"])
def test_smooth_and_correlated_maps_match_skimage(rng, window):
    base = gaussian_filter(rng.standard_normal((6, 64, 64)), sigma=(0, 4, 4))
    q = base + 0.05 * base.std() * rng.standard_normal(base.shape)  # near-duplicates
    db = np.concatenate([base, gaussian_filter(rng.standard_normal((12, 64, 64)), (0, 3, 3))])
    got = ganloc.score_matrix(q, db, window=window)  # float64 input
    want = _skimage_matrix(q, db, window)
    np.testing.assert_allclose(got, want, atol=TOL, rtol=0)
    assert np.all(np.diag(got[:, :6]) > 0.9)


def test_unnormalised_maps_use_data_range(rng):
    q = rng.random((2, 40, 40)) * 2.0
    db = rng.random((17, 40, 40)) * 2.0
    got = ganloc.score_matrix(q, db, normalize=False, data_range=2.0)
    np.testing.assert_allclose(got, _skimage_matrix(q, db, normalize=False, data_range=2.0),
                               atol=TOL, rtol=0)


def test_real_nordland_frames_match_skimage(nordland_root):
    names = [f"images-{i:05d}.png" for i in range(100, 2100, 100)]
    summer = load_nordland(nordland_root, "summer", names)
    winter = load_nordland(nordland_root, "winter", names)
    got = ganloc.score_matrix(winter, summer)
    np.testing.assert_allclose(got, _skimage_matrix(winter, summer), atol=TOL, rtol=0)


@pytest.fixture(scope="module")
def nordland_64x64(nordland_root):
    """Every shared Nordland frame of both seasons, 64 x 32 grayscale resized bilinearly to
    64 x 64 (as the issue's report), float32 in [0, 1]; read in place, never copied."""
    import cv2

    names = sorted(p.name for p in (nordland_root / "summer").glob("images-*.png"))
    names = [n for n in names if (nordland_root / "winter" / n).is_file()]
    out = {}
    for season in ("summer", "winter"):
        frames = load_nordland(nordland_root, season, names)
        out[season] = np.stack([cv2.resize(f, (64, 64), interpolation=cv2.INTER_LINEAR)
                                for f in frames])
    return out


def _pair_scores(a, b, window):
    """score_matrix entry [i, i] of ``a`` against ``b``, in blocks of 16 x 16."""
    return np.concatenate([np.diag(ganloc.score_matrix(a[i:i + 16], b[i:i + 16], window=window))
                           for i in range(0, len(a), 16)])


@pytest.mark.parametrize("window", ["uniform", "gaussian"])
@pytest.mark.parametrize("family", ["summer-summer", "winter-winter", "summer-winter",
                                    "winter-summer"])
def test_every_nordland_frame_pair_family_is_exact(nordland_64x64, window, family):
    """Issue 16.12: window="uniform" differed from scikit-image by up to 2.8e-5 on these frames
    (the float32 cross term: f32 weights not summing to 1, and a per-tap rounding of large
    products on flat regions such as a saturated sky). Every frame, paired with itself or the
    other season at the same place (offset 0), its neighbour (1) and a frame 7 places on."""
    qs, ds = family.split("-")
    a, b = nordland_64x64[qs], nordland_64x64[ds]
    worst = 0.0
    for off in (0, 1, 7):
        aa, bb = a[:len(a) - off], b[off:]
        got = _pair_scores(aa, bb, window).astype(np.float64)
        want = np.array([ganloc.ssim(x, y, window=window) for x, y in zip(aa, bb)])
        worst = max(worst, float(np.abs(got - want).max()))
        # The float64 reference itself against scikit-image, on every 97th pair.
        sub = slice(0, None, 97)
        sk = _skimage_matrix(aa[sub], bb[sub], window).diagonal()
        np.testing.assert_allclose(want[sub], sk, atol=1e-10, rtol=0)
    assert worst <= TOL, worst


@pytest.mark.parametrize("window", ["uniform", "gaussian"])
@pytest.mark.parametrize("noise", [0.0, 1e-7, 1e-5, 1e-3])
@pytest.mark.parametrize(("levels", "normalize", "data_range"), [
    ((0.0, 1.0), True, 1.0),                  # two levels far from the map's mean
    ((0.13, 0.57, 0.91), True, 1.0),
    ((1000.0, 1000.3, 1000.9), False, 1.0),  # large means, low contrast, no normalisation
    ((0.0, 255.0), False, 255.0),
])
def test_nearly_constant_plateaus_far_from_the_mean_are_exact(window, noise, levels, normalize,
                                                              data_range):
    """Issue 16.12: the adversarial kind of map (nearly constant regions, large offsets from
    the mean), where the float32 cross term is a small difference of large products."""
    scale = 1.0 if normalize else data_range
    q = plateau_maps(4, levels, noise * scale, 1)
    db = np.concatenate([q, plateau_maps(14, levels, noise * scale, 2)])  # identical pairs too
    for dtype in (np.float32, np.float64):
        qd, dd = q.astype(dtype), db.astype(dtype)
        got = ganloc.score_matrix(qd, dd, window=window, normalize=normalize,
                                  data_range=data_range)
        want = _skimage_matrix(qd, dd, window, normalize=normalize, data_range=data_range)
        np.testing.assert_allclose(got, want, atol=TOL, rtol=0)


def test_single_maps_strides_and_dtypes(rng):
    big = rng.random((8, 50, 90))
    q = big[::2, :, ::2]  # non-contiguous float64
    db = np.asfortranarray(big[1::2, :, 1::2].astype(np.float32))
    want = _skimage_matrix(q, db)
    np.testing.assert_allclose(ganloc.score_matrix(q, db), want, atol=TOL, rtol=0)
    np.testing.assert_allclose(ganloc.score_matrix(q[1], db), want[1:2], atol=TOL, rtol=0)
    np.testing.assert_allclose(ganloc.score_matrix(q, db[2]), want[:, 2:3], atol=TOL, rtol=0)
    big_endian = db.astype(">f4")
    np.testing.assert_allclose(ganloc.score_matrix(q, big_endian), want, atol=TOL, rtol=0)


def test_many_queries_few_database_maps(rng):
    # Internally the roles are swapped (the database runs along the SIMD lanes).
    q = rng.random((40, 20, 20), dtype=np.float32)
    db = rng.random((3, 20, 20), dtype=np.float32)
    np.testing.assert_allclose(ganloc.score_matrix(q, db), _skimage_matrix(q, db), atol=TOL)


def test_ssim_single_pair(rng):
    a, b = rng.random((2, 33, 47))
    want = structural_similarity(_norm(a), _norm(b), gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=1.0)
    assert ganloc.ssim(a, b) == pytest.approx(want, abs=1e-10)
    assert ganloc.ssim(a, b) == pytest.approx(float(ganloc.score_matrix(a, b)[0, 0]), abs=1e-6)
    u = structural_similarity(_norm(a), _norm(b), data_range=1.0)
    assert ganloc.ssim(a, b, window="uniform") == pytest.approx(u, abs=1e-10)


def test_constant_map_normalises_to_zeros():
    c = np.full((1, 16, 16), 5.0, np.float32)
    z = np.zeros((1, 16, 16), np.float32)
    assert ganloc.score_matrix(c, z)[0, 0] == pytest.approx(1.0, abs=1e-6)


def test_thread_count_gives_identical_bits(rng):
    q = rng.random((9, 30, 30), dtype=np.float32)
    db = rng.random((37, 30, 30), dtype=np.float32)
    ref = ganloc.score_matrix(q, db, threads=1)
    for t in (2, 3, 8, None):
        assert np.array_equal(ganloc.score_matrix(q, db, threads=t), ref)


def test_out_fills_in_place_including_memmap(rng, tmp_path):
    q = rng.random((5, 24, 24), dtype=np.float32)
    db = rng.random((7, 24, 24), dtype=np.float32)
    want = ganloc.score_matrix(q, db)
    out = np.full((5, 7), -9, np.float32)
    assert ganloc.score_matrix(q, db, out=out) is out
    assert np.array_equal(out, want)
    mm = np.lib.format.open_memmap(tmp_path / "s.npy", mode="w+", dtype=np.float32, shape=(5, 7))
    ganloc.score_matrix(q, db, out=mm)
    mm.flush()
    assert np.array_equal(np.load(tmp_path / "s.npy"), want)
    wide = np.zeros((5, 14), np.float32)
    ganloc.score_matrix(q, db, out=wide[:, ::2])  # strided output view
    assert np.array_equal(wide[:, ::2], want) and not wide[:, 1::2].any()


def test_empty_inputs(rng):
    db = rng.random((4, 16, 16), dtype=np.float32)
    assert ganloc.score_matrix(np.zeros((0, 16, 16), np.float32), db).shape == (0, 4)
    assert ganloc.score_matrix(db, np.zeros((0, 16, 16))).shape == (4, 0)


def test_gil_is_released_during_the_work(rng):
    q = rng.random((150, 64, 64), dtype=np.float32)
    done = threading.Event()
    worker = threading.Thread(target=lambda: (ganloc.score_matrix(q, q, threads=1), done.set()))
    ticks = 0
    worker.start()
    time.sleep(0.01)
    while not done.is_set():
        ticks += 1
    worker.join()
    # With the GIL held this thread could not run until the call returned.
    assert ticks > 1000


@pytest.mark.skipif(not hasattr(os, "kill") or os.name != "posix", reason="needs POSIX signals")
def test_ctrl_c_stops_a_one_block_call_within_a_fraction_of_it(rng):
    """Issue 16.6: a 3,000 x 3,000 call on 32 x 32 maps is one block; SIGINT used to take
    effect only when the whole call ended."""
    q = rng.random((3000, 32, 32), dtype=np.float32)
    t = time.perf_counter()
    ganloc.score_matrix(q[:150], q)
    full = (time.perf_counter() - t) * 3000 / 150  # what the whole call would take (~8 s here)
    out = np.full((3000, 3000), -7.0, np.float32)
    latency = sigint_latency(lambda: ganloc.score_matrix(q, q, out=out), 0.3)
    assert latency < min(1.0, full / 5), (latency, full)
    assert np.all(out == -7.0)  # one block: nothing of the interrupted block is written


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        (dict(q=np.zeros((2, 16, 16), np.int32)), TypeError, "q: expected dtype float32"),
        (dict(db=np.zeros((2, 16, 16), np.uint8)), TypeError, "db: expected dtype"),
        (dict(q=np.zeros((1, 2, 16, 16), np.float32)), TypeError, "q: expected a 2-D or 3-D"),
        (dict(q=np.zeros(16, np.float32)), TypeError, "q: expected a 2-D or 3-D"),
        (dict(q="maps"), TypeError, "q: expected a float32"),
        (dict(db=np.zeros((2, 16, 17), np.float32)), ShapeError, "same \\(H, W\\)"),
        (dict(q=np.zeros((2, 8, 8), np.float32), db=np.zeros((2, 8, 8), np.float32)),
         ShapeError, "smaller than the 11 x 11 window"),
        (dict(window="box"), ParameterError, "window"),
        (dict(win_size=4), ParameterError, "win_size"),
        (dict(win_size=1), ParameterError, "win_size"),
        (dict(win_size=-3), ParameterError, "win_size"),
        (dict(data_range=0.0), ParameterError, "data_range"),
        (dict(data_range=-1.0), ParameterError, "data_range"),
        (dict(sigma=0.0), ParameterError, "sigma"),
        (dict(k1=float("nan")), ParameterError, "k1"),
        (dict(k2=-0.1), ParameterError, "k2"),
        (dict(threads=0), ParameterError, "threads"),
        (dict(threads=-2), ParameterError, "threads"),
        (dict(out=np.zeros((3, 3), np.float32)), ShapeError, "out: must have shape \\(2, 3\\)"),
        (dict(out=np.zeros((2, 3), np.float64)), ShapeError, "out: expected dtype float32"),
        (dict(out=[[0.0] * 3] * 2), ShapeError, "out: expected a numpy array"),
        # Issue 16.11: every option is named, with TypeError for a wrong type.
        (dict(sigma="abc"), TypeError, "sigma: expected a number, got str"),
        (dict(sigma=None), TypeError, "sigma: expected a number, got NoneType"),
        (dict(window=None), TypeError, "window: expected a str, got NoneType"),
        (dict(data_range="1"), TypeError, "data_range: expected a number"),
        (dict(k2=None), TypeError, "k2: expected a number"),
        (dict(win_size=5.0), TypeError, "win_size: expected an int"),
        (dict(win_size=10**30), ParameterError, "win_size: must be a non-negative integer"),
        (dict(threads=10**30), ParameterError, "threads: must be an integer in 1"),
        (dict(sigma=0.1), ParameterError, "sigma: must be at least 1/7"),
        (dict(out=np.zeros((2, 3), ">f4")), ShapeError, "out: expected dtype float32"),
    ],
)
def test_bad_input_names_the_argument(kwargs, exc, match):
    args = dict(q=np.random.default_rng(0).random((2, 16, 16), dtype=np.float32),
                db=np.random.default_rng(1).random((3, 16, 16), dtype=np.float32))
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        ganloc.score_matrix(args.pop("q"), args.pop("db"), **args)


def test_out_sharing_memory_with_an_input_is_named(rng):
    """Issue 16.11: used to be ``TypeError: The given array is already borrowed``."""
    q = rng.random((4, 16, 16), dtype=np.float32)
    db = q.copy()
    with pytest.raises(ShapeError, match="out: shares memory with an input"):
        ganloc.score_matrix(q, db, out=q[:, 0, :4])
    with pytest.raises(ShapeError, match="out: shares memory with an input"):
        ganloc.score_matrix(q, db, out=db[0, :4, :4])
    out = np.zeros((4, 4), np.float32)
    ganloc.score_matrix(q, db, out=out)
    assert np.array_equal(out, ganloc.score_matrix(q, db))


def test_ssim_errors_name_a_and_b(rng):
    """Issue 16.11: ssim's errors said ``q``."""
    a = rng.random((8, 8))
    with pytest.raises(ShapeError, match="^a: maps of \\(8, 8\\) are smaller"):
        ganloc.ssim(a, a)
    with pytest.raises(NonFiniteError, match="^b: "):
        ganloc.ssim(rng.random((16, 16)), np.full((16, 16), np.inf))
    with pytest.raises(TypeError, match="sigma: expected a number"):
        ganloc.ssim(a, a, sigma="abc")


def test_readonly_out_and_non_finite_values(rng):
    q = rng.random((2, 16, 16), dtype=np.float32)
    out = np.zeros((2, 2), np.float32)
    out.flags.writeable = False
    with pytest.raises(ShapeError, match="read-only"):
        ganloc.score_matrix(q, q, out=out)
    for bad in (np.nan, np.inf, -np.inf):
        db = q.copy()
        db[1, 4, 5] = bad
        target = np.full((2, 2), 7.0, np.float32)
        with pytest.raises(NonFiniteError, match=r"db: .*\[1, 4, 5\]"):
            ganloc.score_matrix(q, db, out=target)
        assert np.all(target == 7.0)  # nothing written before the error
    with pytest.raises(NonFiniteError, match="a: "):
        ganloc.ssim(np.full((16, 16), np.nan), q[0])
    with pytest.raises(ShapeError, match="b: must have the shape"):
        ganloc.ssim(q[0], q[0, :, :12])
    assert issubclass(NonFiniteError, ValueError) and issubclass(ShapeError, ValueError)


_maps = arrays(np.float32, st.tuples(st.integers(1, 4), st.integers(11, 20), st.integers(11, 20)),
               elements=st.floats(-1e3, 1e3, width=32))


@settings(max_examples=40, deadline=None)
@given(_maps, st.integers(0, 2**32 - 1))
def test_properties_symmetry_range_identity(maps, seed):
    other = np.random.default_rng(seed).permutation(maps.reshape(-1)).reshape(maps.shape)
    s_ab = ganloc.score_matrix(maps, other)
    s_ba = ganloc.score_matrix(other, maps)
    np.testing.assert_allclose(s_ab, s_ba.T, atol=2e-6)
    assert np.all(s_ab <= 1 + 1e-6) and np.all(s_ab >= -1 - 1e-6)
    s_aa = ganloc.score_matrix(maps, maps)
    non_constant = np.ptp(maps.reshape(len(maps), -1), axis=1) > 0
    np.testing.assert_allclose(np.diag(s_aa)[non_constant], 1.0, atol=1e-5)


@settings(max_examples=40, deadline=None)
@given(st.floats(-30, 30), st.sampled_from([np.float32, np.float64]),
       st.sampled_from(["gaussian", "uniform"]), st.integers(0, 2**32 - 1))
def test_any_scale_with_matching_data_range_matches_skimage(exponent, dtype, window, seed):
    """Issue 16.4: Q * s, D * s with data_range=s used to give all-NaN for s >= 1e10."""
    rng = np.random.default_rng(seed)
    s = 10.0**exponent
    q = (rng.random((2, 20, 20)) * s).astype(dtype)
    db = (rng.random((3, 20, 20)) * s).astype(dtype)
    got = ganloc.score_matrix(q, db, normalize=False, data_range=s, window=window)
    assert np.isfinite(got).all()
    want = _skimage_matrix(q, db, window, normalize=False, data_range=s)
    np.testing.assert_allclose(got, want, atol=TOL, rtol=0)
    one = ganloc.ssim(q[0], db[1], normalize=False, data_range=s, window=window)
    assert one == pytest.approx(want[0, 1], abs=1e-9)


def test_values_far_outside_data_range_raise(rng):
    q = rng.random((2, 16, 16)) * 1e9
    with pytest.raises(ParameterError, match="data_range: .*q holds values up to"):
        ganloc.score_matrix(q, q, normalize=False)
    with pytest.raises(ParameterError, match="data_range"):
        ganloc.ssim(q[0], q[1], normalize=False)
    with pytest.raises(ParameterError, match="data_range"):
        ganloc.score_matrix(q, q, data_range=1e-9)
    with pytest.raises(ParameterError, match="k1: must lie in"):
        ganloc.score_matrix(q, q, k1=1e-12)
    assert np.isfinite(ganloc.score_matrix(q, q, normalize=False, data_range=1e9)).all()


def _threads_calls():
    """One call per public function that takes ``threads`` (flow_match has no threads)."""
    from ganloc.evaluation import metrics
    from ganloc.evaluation import seqslam as ss

    maps = np.random.default_rng(3).random((2, 16, 16), dtype=np.float32)
    s = np.random.default_rng(4).random((6, 6))
    gt = metrics.gt_from_tolerance(6, 6, 1)
    return {
        "score_matrix": lambda t: ganloc.score_matrix(maps, maps, threads=t),
        "best_matches": lambda t: metrics.best_matches(s, threads=t),
        "pr_curve": lambda t: metrics.pr_curve(s, gt, threads=t),
        "pr_curve multi": lambda t: metrics.pr_curve(s, gt, protocol="multi", threads=t),
        "binary_pr_curve": lambda t: metrics.binary_pr_curve(s.ravel() > 0.5, s.ravel(),
                                                             threads=t),
        "recall_at_k": lambda t: metrics.recall_at_k(s, gt, threads=t),
        "evaluate": lambda t: metrics.evaluate(s, gt, threads=t),
        "sad_matrix": lambda t: ss.sad_matrix(maps, maps, threads=t),
        "enhance_contrast": lambda t: ss.enhance_contrast(s, 4, threads=t),
        "seqslam_search": lambda t: ss.seqslam_search(s, ds=2, threads=t),
    }


@pytest.mark.parametrize("name", list(_threads_calls()))
def test_threads_follow_one_rule_everywhere(name):
    """Issue 16.5: the same rule for every function; bool is a TypeError."""
    call = _threads_calls()[name]
    limit = max(4 * (os.cpu_count() or 1), 8)
    call(None)
    call(1)
    call(np.int64(2))
    for bad in (True, False, np.bool_(True), 1.5, "2"):
        with pytest.raises(TypeError, match="threads"):
            call(bad)
    for bad in (0, -1, limit + 1, 10**6, 10**30):
        t = time.perf_counter()
        with pytest.raises(ParameterError, match=rf"threads: must be an integer in 1\.\.={limit}"):
            call(bad)
        assert time.perf_counter() - t < 1.0  # rejected up front, no pool is built


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_thread_pools_are_not_kept_per_thread_count(rng):
    """Issue 16.5: threads=1..N used to leave one pool per count alive (1,832 OS threads)."""
    q = rng.random((2, 16, 16), dtype=np.float32)
    limit = max(4 * (os.cpu_count() or 1), 8)

    def n_threads() -> int:
        return len(os.listdir("/proc/self/task"))

    ganloc.score_matrix(q, q)  # the global pool exists
    before = n_threads()
    sizes = list(range(1, limit + 1))
    for _ in range(2):
        for t in sizes:
            ganloc.score_matrix(q, q, threads=t)
    kept = sum(sorted(sizes)[-4:])  # at most four cached pools, the last four sizes
    deadline = time.monotonic() + 10
    while n_threads() - before > kept and time.monotonic() < deadline:
        time.sleep(0.05)  # dropped pools' threads exit asynchronously
    assert n_threads() - before <= kept, (n_threads(), before, kept)


@pytest.mark.filterwarnings("ignore:.*fork.*:DeprecationWarning")
def test_forked_child_does_not_hang(rng):
    """A fork (e.g. a DataLoader worker) of a process that used the thread pools."""
    import multiprocessing as mp

    q = rng.random((20, 24, 24), dtype=np.float32)
    want = ganloc.score_matrix(q, q)  # the parent's thread pools now exist
    ganloc.score_matrix(q, q, threads=2)
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        got = pool.apply_async(_child_scores, (q,)).get(timeout=60)
    assert np.array_equal(got[0], want) and np.array_equal(got[1], want)


def _child_scores(q):
    return ganloc.score_matrix(q, q), ganloc.score_matrix(q, q, threads=2)
