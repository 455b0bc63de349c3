"""ganloc.distributed refuses outputs that an input is read from, and runs the single call's
checks before any task is submitted (issue 26.2), on an in-process LocalCluster."""

from __future__ import annotations

import numpy as np
import pytest

dask = pytest.importorskip("dask")
da = pytest.importorskip("dask.array")
distributed = pytest.importorskip("distributed")
zarr = pytest.importorskip("zarr")

import ganloc  # noqa: E402
import ganloc.distributed as gd  # noqa: E402
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError  # noqa: E402


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                  dashboard_address=":0") as cluster, \
            distributed.Client(cluster) as c:
        yield c


@pytest.fixture
def submitted(client, monkeypatch):
    """Counts the client's compute / submit calls: a refused call must make none."""
    calls = []
    for name in ("compute", "submit", "map"):
        orig = getattr(client, name)
        monkeypatch.setattr(client, name,
                            lambda *a, _o=orig, _n=name, **k: (calls.append(_n), _o(*a, **k))[1])
    return calls


def _maps(n, seed):
    return np.random.default_rng(seed).random((n, 12, 12), dtype=np.float32)


def test_out_viewing_q_or_db_is_refused_and_nothing_is_touched(client, submitted):
    """Used to be accepted: q was overwritten and the scores were off by up to 0.218."""
    store = np.zeros(4 * 12 * 12 + 4 * 6, np.float32)
    q = store[:4 * 144].reshape(4, 12, 12)
    q[:] = _maps(4, 1)
    db = np.zeros((6, 12, 12), np.float32)
    db[:] = _maps(6, 2)
    before_q, before_db = q.copy(), db.copy()
    # Single machine: the reference behaviour.
    with pytest.raises(ShapeError, match="out: shares memory"):
        ganloc.score_matrix(q, db, out=q.reshape(-1)[:24].reshape(4, 6))
    for out in (q.reshape(-1)[:24].reshape(4, 6),          # the first query's pixels
                q[:, 0, :6],                                # a strided view of q
                db.reshape(-1)[-24:].reshape(4, 6)):        # the last database map
        with pytest.raises(ShapeError, match="^out: shares memory .* input (q|db)"):
            gd.score_matrix(q, db, client=client, block=(2, 3), out=out)
    # q given as one (H, W) map
    with pytest.raises(ShapeError, match="input q"):
        gd.score_matrix(q[0], db, client=client, out=q[0, 0, :6].reshape(1, 6))
    assert submitted == []
    assert np.array_equal(q, before_q) and np.array_equal(db, before_db)
    # a separate array is fine, and equals the single call bit for bit
    out = np.zeros((4, 6), np.float32)
    assert gd.score_matrix(q, db, client=client, block=(2, 3), out=out) is out
    assert np.array_equal(out, ganloc.score_matrix(q, db))
    # memory that is merely adjacent (the tail of `store`) is not an input
    tail = store[4 * 144:].reshape(4, 6)
    gd.score_matrix(q, db, client=client, block=(2, 3), out=tail)
    assert np.array_equal(tail, out)


def test_memmap_out_over_an_input_file_is_refused(client, submitted, tmp_path):
    path = tmp_path / "maps.npy"
    m = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=(8, 12, 12))
    m[:] = _maps(8, 3)
    m.flush()
    q = np.load(path, mmap_mode="r")           # read by the workers from the file
    other = np.memmap(path, dtype=np.float32, mode="r+", offset=128, shape=(8, 8))
    with pytest.raises(ShapeError, match="input q"):
        gd.score_matrix(q, _maps(8, 4), client=client, block=(4, 4), out=other)
    assert submitted == []
    assert np.array_equal(np.load(path), m)


def test_zarr_out_that_is_an_input_is_refused(client, submitted, tmp_path):
    zq = zarr.open_array(store=str(tmp_path / "q.zarr"), mode="w", shape=(6, 6),
                         chunks=(3, 3), dtype="float32")
    zq[:] = 0.5
    maps = zarr.open_array(store=str(tmp_path / "m.zarr"), mode="w", shape=(6, 12, 12),
                           chunks=(3, 12, 12), dtype="float32")
    maps[:] = _maps(6, 5)
    again = zarr.open_array(store=str(tmp_path / "m.zarr"), mode="r+")
    # `again` is not (6, 6), but the aliasing is what is named, before anything else
    with pytest.raises(ShapeError, match="input db"):
        gd.score_matrix(_maps(6, 6), maps, client=client, block=(3, 3), out=again)
    # a path out: an input's store is never replaced, overwrite or not
    for overwrite in (False, True):
        with pytest.raises(ShapeError, match="out: .*m.zarr holds the zarr store q"):
            gd.score_matrix(maps, _maps(6, 7), client=client, out=tmp_path / "m.zarr",
                            overwrite=overwrite)
        with pytest.raises(ShapeError, match="holds the zarr store db"):
            gd.score_matrix(_maps(2, 8), da.from_zarr(maps), client=client,
                            out=tmp_path / "m.zarr", overwrite=overwrite)
    assert submitted == []
    np.testing.assert_array_equal(maps[:], _maps(6, 5))
    # another zarr array of the same shape is written in place
    assert gd.score_matrix(_maps(6, 6), maps, client=client, block=(3, 3), out=zq) is zq
    assert np.array_equal(zq[:], ganloc.score_matrix(_maps(6, 6), maps[:]))


def test_values_of_in_memory_inputs_are_checked_before_any_task(client, submitted, tmp_path):
    q, db = _maps(5, 9), _maps(7, 10)
    db[4, 2, 3] = np.nan
    out = np.full((5, 7), -3.0, np.float32)
    for call in (lambda: gd.score_matrix(q, db, client=client, block=(2, 2), out=out),
                 lambda: gd.score_matrix(q, db, client=client, out=tmp_path / "S.zarr"),
                 lambda: gd.top_k(q, db, 2, client=client, block=(2, 2))):
        with pytest.raises(NonFiniteError, match=r"^db: .*NaN at \[4, 2, 3\]"):
            call()
    with pytest.raises(ParameterError, match="data_range"):
        gd.top_k(q * 1e9, _maps(7, 10), 2, client=client, normalize=False)
    with pytest.raises(TypeError, match="normalize: expected a bool"):
        gd.top_k(q, _maps(7, 10), 2, client=client, normalize="no")
    assert submitted == []
    assert (out == -3.0).all() and list(tmp_path.iterdir()) == []


def test_extract_features_out_holding_the_images_store_is_refused(submitted, tmp_path):
    pytest.importorskip("torch")
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G

    imgs = zarr.open_array(store=str(tmp_path / "imgs.zarr"), mode="w", shape=(2, 32, 32, 3),
                           chunks=(1, 32, 32, 3), dtype="uint8")
    imgs[:] = 7
    fx = FeatureExtractor(define_G(ngf=4, n_blocks=1), layers=("conv3",), image_size=32,
                          out_size=None, device="cpu", batch_size=2)
    with pytest.raises(ShapeError, match="holds the zarr store images"):
        gd.extract_features(imgs, fx, tmp_path / "imgs.zarr", overwrite=True)
    with pytest.raises(ShapeError, match="holds the zarr store images"):
        gd.extract_features(da.from_zarr(imgs), fx, tmp_path / "imgs.zarr", overwrite=True)
    assert submitted == []
    assert (imgs[:] == 7).all() and sorted(p.name for p in tmp_path.iterdir()) == ["imgs.zarr"]


def test_flags_must_be_bools(client, submitted, tmp_path):
    """Issue 26.9: ``overwrite="no"`` used to replace an existing store."""
    q = _maps(3, 11)
    gd.score_matrix(q, q, client=client, out=tmp_path / "S.zarr")
    before = zarr.open_array(store=str(tmp_path / "S.zarr"), mode="r")[:]
    submitted.clear()
    for kw in (dict(overwrite="no"), dict(overwrite=0), dict(progress="no")):
        with pytest.raises(TypeError, match=f"^{next(iter(kw))}: expected a bool"):
            gd.score_matrix(q[:2], q, client=client, out=tmp_path / "S.zarr", **kw)
    with pytest.raises(TypeError, match="^progress: expected a bool"):
        gd.top_k(q, q, 1, client=client, progress=1)
    assert submitted == []
    assert np.array_equal(zarr.open_array(store=str(tmp_path / "S.zarr"), mode="r")[:], before)
