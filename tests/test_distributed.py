"""ganloc.distributed on a real distributed.LocalCluster (worker processes), issue 14.

One module-scoped cluster of 2 worker processes x 1 thread serves every test; maps are small
so that the file stays within about a minute. Equality with the single-machine results is
exact (np.array_equal) throughout.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

dask = pytest.importorskip("dask")
da = pytest.importorskip("dask.array")
distributed = pytest.importorskip("distributed")
zarr = pytest.importorskip("zarr")

import ganloc  # noqa: E402
import ganloc.distributed as gd  # noqa: E402
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def client():
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0", scheduler_port=0,
                                  worker_dashboard_address=None) as cluster, \
            distributed.Client(cluster) as c:
        yield c


@pytest.fixture(scope="module")
def maps():
    rng = np.random.default_rng(7)
    q = rng.random((61, 16, 16), dtype=np.float32)
    db = rng.random((83, 16, 16), dtype=np.float32)
    db[40] = db[3]  # exact ties for the top-K tie rule
    db[41] = db[3]
    q[5] = db[3]
    return q, db, ganloc.score_matrix(q, db, threads=1)


def _stable_topk(s, k):
    idx = np.argsort(-s, axis=1, kind="stable")[:, :k]
    return idx, np.take_along_axis(s, idx, axis=1)


# ---------------------------------------------------------------- blocks (no cluster)
@pytest.mark.parametrize("nq,nd", [(40, 37), (30, 9), (9, 30), (33, 2), (1, 20), (20, 1),
                                   (16, 15)])
def test_every_block_shape_is_bit_identical(nq, nd):
    # ragged tails of fewer than 16 maps included (the core's lane / role-swap rule)
    rng = np.random.default_rng(nq * 100 + nd)
    q = rng.random((nq, 12, 12), dtype=np.float32)
    db = rng.random((nd, 12, 12), dtype=np.float64)
    ref = ganloc.score_matrix(q, db)
    for bq in sorted({1 if nq < 40 else 2, 3, 7, 16, 17, nq}):
        for bd in sorted({1, 5, 15, 17, nd}):
            s = gd.score_matrix(q, db, block=(bq, bd)).compute(scheduler="sync")
            assert s.dtype == np.float32 and np.array_equal(s, ref), (bq, bd)


def test_ssim_options_pass_through():
    rng = np.random.default_rng(1)
    q = rng.random((9, 20, 20), dtype=np.float32)
    ref = ganloc.score_matrix(q, q, window="uniform", normalize=False)
    s = gd.score_matrix(q, q, block=(4, 5), window="uniform", normalize=False)
    assert np.array_equal(s.compute(scheduler="sync"), ref)
    assert s.chunks == ((4, 4, 1), (5, 4))


# ---------------------------------------------------------------- on the cluster
def test_cluster_result_equals_single_machine_for_every_input_kind(client, maps, tmp_path):
    q, db, ref = maps
    np.save(tmp_path / "q.npy", q)
    np.save(tmp_path / "db.npy", db)
    qm = np.load(tmp_path / "q.npy", mmap_mode="r")
    dm = np.load(tmp_path / "db.npy", mmap_mode="r")
    zq = zarr.open_array(store=str(tmp_path / "q.zarr"), mode="w", shape=q.shape,
                         chunks=(10, 16, 16), dtype="float32")
    zq[:] = q
    dq = da.from_array(db, chunks=(20, 16, 16))
    lazy = gd.score_matrix(q, db, block=(17, 23))
    assert np.array_equal(client.compute(lazy).result(), ref)
    for qi, di in ((qm, dm), (zq, dq), (qm[7:], db[2:]), (q, dm[30:31]), (qm[60], dm)):
        out = np.zeros((qi.shape[0] if qi.ndim == 3 else 1, di.shape[0]), np.float32)
        got = gd.score_matrix(qi, di, client=client, block=(17, 23), out=out)
        # the single call on these very inputs (a (61, 1) call is computed with the roles
        # of q and db swapped by the core, so it is compared with itself, not with ref)
        assert got is out and np.array_equal(out, ganloc.score_matrix(np.asarray(qi),
                                                                      np.asarray(di)))
    assert np.array_equal(ganloc.score_matrix(qm[7:], db[2:]), ref[7:, 2:])


def test_zarr_store_round_trip_atomic_and_no_overwrite(client, maps, tmp_path):
    q, db, ref = maps
    path = tmp_path / "S.zarr"
    z = gd.score_matrix(q, db, client=client, block=(17, 23), out=path, progress=True)
    assert tuple(z.chunks) == (17, 23) and z.dtype == np.float32
    again = zarr.open_array(store=str(path), mode="r")
    assert np.array_equal(again[:], ref)
    assert again.attrs["ganloc"]["shape"] == [61, 83]
    assert np.array_equal(da.from_zarr(str(path)).compute(), ref)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["S.zarr"]  # no temporary left
    with pytest.raises(FileExistsError, match="overwrite"):
        gd.score_matrix(q, db, client=client, out=path)
    gd.score_matrix(q[:5], db, client=client, out=path, overwrite=True)
    assert zarr.open_array(store=str(path), mode="r").shape == (5, 83)
    (tmp_path / "user").mkdir()
    with pytest.raises(FileExistsError, match="not a zarr store"):
        gd.score_matrix(q, db, client=client, out=tmp_path / "user", overwrite=True)
    with pytest.raises(FileNotFoundError, match="folder not found"):
        gd.score_matrix(q, db, client=client, out=tmp_path / "nope" / "S.zarr")


def test_failed_run_leaves_nothing(client, maps, tmp_path):
    q, db, _ = maps
    src, dest = tmp_path / "in", tmp_path / "out"
    src.mkdir()
    dest.mkdir()
    bad = np.lib.format.open_memmap(src / "db.npy", mode="w+", dtype=db.dtype, shape=db.shape)
    bad[:] = db
    bad[70, 3, 3] = np.nan
    bad.flush()
    # file-backed, so read (and checked) by the tasks; in-memory inputs are checked before
    # any task (test_distributed_aliasing.py)
    bad = np.load(src / "db.npy", mmap_mode="r")
    with pytest.raises(NonFiniteError, match=r"NaN at \[10, 3, 3\].*db rows 60\.\."):
        gd.score_matrix(q, bad, client=client, block=(30, 30), out=dest / "S.zarr")
    assert list(dest.iterdir()) == []


def test_open_zarr_array_out_is_written_in_place(client, maps, tmp_path):
    q, db, ref = maps
    z = zarr.open_array(store=str(tmp_path / "mine.zarr"), mode="w", shape=ref.shape,
                        chunks=(10, 20), dtype="float32")
    assert gd.score_matrix(q, db, client=client, block=(20, 40), out=z) is z
    assert np.array_equal(z[:], ref)
    with pytest.raises(ParameterError, match="multiple of out's chunks"):
        gd.score_matrix(q, db, client=client, block=(15, 40), out=z)
    with pytest.raises(ShapeError, match="shape"):
        gd.score_matrix(q[:3], db, client=client, block=(20, 40), out=z)


def test_top_k_equals_stable_argsort_of_the_full_matrix(client, maps):
    q, db, ref = maps
    for k, block, split in ((1, (17, 23), 8), (5, (13, 7), 2), (83, (61, 83), 8),
                            (9, (8, 5), 3)):
        idx, val = gd.top_k(q, db, k, client=client, block=block, split_every=split)
        ri, rv = _stable_topk(ref, k)
        assert idx.dtype == np.int64 and val.dtype == np.float32
        assert np.array_equal(idx, ri) and np.array_equal(val, rv), (k, block)
    # the ties: db 3, 40, 41 are one map; query 5 is that map too
    idx, val = gd.top_k(q[5:6], db, 3, client=client, block=(1, 10))
    assert idx.tolist() == [[3, 40, 41]] and val[0, 0] == val[0, 2]


def test_arguments_are_checked_before_any_work(client, maps, tmp_path):
    q, db, _ = maps
    with pytest.raises(ParameterError, match=r"block\[0\]"):
        gd.score_matrix(q, db, block=(0, 4))
    with pytest.raises(TypeError, match="block"):
        gd.score_matrix(q, db, block=5)
    with pytest.raises(ShapeError, match="db: maps must have"):
        gd.score_matrix(q, db[:, :8], client=client)
    with pytest.raises(TypeError, match="q: expected dtype"):
        gd.score_matrix(q.astype(np.int32), db)
    with pytest.raises(ParameterError, match="window"):
        gd.score_matrix(q, db, window="box")
    with pytest.raises(TypeError, match="device: not an option of ganloc.distributed"):
        gd.score_matrix(q, db, device="cpu", threads=None)
    with pytest.raises(ParameterError, match="k: must be in 1..=83"):
        gd.top_k(q, db, 84, client=client)
    with pytest.raises(ParameterError, match="split_every"):
        gd.top_k(q, db, 2, split_every=1)
    with pytest.raises(TypeError, match="client"):
        gd.score_matrix(q, db, client="tcp://x", out=tmp_path / "S.zarr")
    with pytest.raises(TypeError, match="out"):
        gd.score_matrix(q, db, client=client, out=3)
    assert list(tmp_path.iterdir()) == []


def test_extraction_to_zarr_equals_in_process(client, tmp_path):
    import cv2
    import torch
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G

    torch.manual_seed(0)
    fx = FeatureExtractor(define_G(ngf=4, n_blocks=1), layers=("conv3",), image_size=32,
                          out_size=None, device="cpu", batch_size=3)
    rng = np.random.default_rng(3)
    images = rng.integers(0, 256, (11, 40, 40, 3), dtype=np.uint8)
    ref = fx.extract(images)["conv3"]
    z = gd.extract_features(images, fx, tmp_path / "F.zarr", client=client, batch=6)
    assert z.shape == ref.shape == (11, 8, 8) and tuple(z.chunks) == (6, 8, 8)
    np.testing.assert_allclose(z[:], ref, rtol=0, atol=1e-6)
    paths = []
    for i, im in enumerate(images[:5]):
        paths.append(tmp_path / f"{i}.png")
        cv2.imwrite(str(paths[-1]), im[:, :, ::-1])
    z2 = gd.extract_features(paths, fx, tmp_path / "P.zarr", client=client, batch=2)
    np.testing.assert_allclose(z2[:], fx.extract([str(p) for p in paths])["conv3"],
                               rtol=0, atol=1e-6)
    with pytest.raises(TypeError, match="uint8"):
        gd.extract_features(images.astype(np.float32), fx, tmp_path / "X.zarr")
    with pytest.raises(ParameterError, match="layer"):
        gd.extract_features(images, fx, tmp_path / "X.zarr", layer="conv1")


def test_cli_match_through_dask(client, maps, tmp_path, capsys):
    from ganloc.cli import main

    q, db, ref = maps
    np.save(tmp_path / "q.npy", q)
    np.save(tmp_path / "db.npy", db)
    addr = client.scheduler.address
    qp, dp = str(tmp_path / "q.npy"), str(tmp_path / "db.npy")
    assert main(["match", qp, dp, "--out", str(tmp_path / "S.zarr"), "--scheduler", addr,
                 "--block", "17", "23"]) == 0
    assert np.array_equal(zarr.open_array(store=str(tmp_path / "S.zarr"), mode="r")[:], ref)
    assert main(["match", qp, dp, "--out", str(tmp_path / "S.zarr"), "--scheduler", addr]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["match", qp, dp, "--out", str(tmp_path / "S.npy"), "--scheduler", addr,
                 "--block", "20", "30"]) == 0
    assert np.array_equal(np.load(tmp_path / "S.npy"), ref)
    assert main(["match", qp, dp, "--out", str(tmp_path / "best.npz"), "--top-k", "4",
                 "--scheduler", addr, "--block", "16", "16"]) == 0
    with np.load(tmp_path / "best.npz") as f:
        ri, rv = _stable_topk(ref, 4)
        assert np.array_equal(f["indices"], ri) and np.array_equal(f["scores"], rv)
    assert main(["match", qp, dp, "--out", str(tmp_path / "x.zarr"), "--top-k", "4"]) == 2
    assert "--top-k, a .npz" in capsys.readouterr().err
    assert main(["match", qp, dp, "--out", str(tmp_path / "y.zarr"), "--block", "0", "3"]) == 2
    assert main(["match", qp, dp, "--out", str(tmp_path / "y.zarr"), "--threads", "0"]) == 2
    assert "threads: must be" in capsys.readouterr().err
    assert main(["match", qp, dp, "--out", str(tmp_path / "y.zarr"), "--workers", "2"]) == 2
    assert "only with --scheduler local" in capsys.readouterr().err
    # no scheduler: a temporary in-process cluster
    assert main(["match", qp, dp, "--out", str(tmp_path / "T.zarr")]) == 0
    assert np.array_equal(zarr.open_array(store=str(tmp_path / "T.zarr"), mode="r")[:], ref)


def test_cli_match_scheduler_local(maps, tmp_path, capsys):
    from ganloc.cli import main

    q, db, ref = maps
    np.save(tmp_path / "q.npy", q[:20])
    np.save(tmp_path / "db.npy", db)
    assert main(["match", str(tmp_path / "q.npy"), str(tmp_path / "db.npy"), "--out",
                 str(tmp_path / "S.zarr"), "--scheduler", "local", "--workers", "1",
                 "--block", "7", "40"]) == 0
    err = capsys.readouterr().err
    assert "local Dask cluster: 1 worker" in err and "score blocks" in err
    assert np.array_equal(zarr.open_array(store=str(tmp_path / "S.zarr"), mode="r")[:],
                          ref[:20])


def test_dask_client_is_checked_before_anything_starts():
    with gd.dask_client(None) as c:
        assert c is None
    with pytest.raises(ParameterError, match=r"^workers: only with scheduler local$"):
        with gd.dask_client(None, 2):
            pass
    with pytest.raises(ParameterError, match=r"^--workers: must be in 1\.\.=\d+, got 0$"):
        with gd.dask_client("local", 0, names=("--scheduler", "--workers")):
            pass
    with pytest.raises(ParameterError, match=r"^scheduler: expected 'local' or an address"):
        with gd.dask_client("nohost"):
            pass


def test_dask_client_of_a_scheduler_is_closed_at_the_end(client):
    with gd.dask_client(client.scheduler.address) as c:
        assert c is not client and len(c.scheduler_info()["workers"]) == 2
    assert c.status == "closed" and client.status == "running"


def test_core_import_does_not_need_dask():
    code = ("import sys\nimport ganloc\nassert 'dask' not in sys.modules\n"
            "sys.modules['dask'] = None\n"
            "try:\n    import ganloc.distributed\nexcept ImportError as e:\n"
            "    assert 'pip install \"ganloc[distributed]\"' in str(e), e\n    print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


def _chunk_files(store: Path) -> list[Path]:
    meta = {".zarray", ".zattrs", ".zgroup", "zarr.json"}
    return [p for p in store.rglob("*") if p.is_file() and p.name not in meta]


# Run on the workers (``exec`` is a builtin, so the call pickles without this module): each
# block's scoring sleeps first, so the computation lasts seconds whatever the machine's speed
# or load and the kill below always lands mid-computation.
_SLOW_BLOCKS = """
import time
import ganloc.distributed.scoring as s
if not hasattr(s, "_unslowed"):
    s._unslowed = s._score_matrix
    def _slow(*a, **k):
        time.sleep(0.05)
        return s._unslowed(*a, **k)
    s._score_matrix = _slow
"""
_UNSLOW_BLOCKS = """
import ganloc.distributed.scoring as s
if hasattr(s, "_unslowed"):
    s._score_matrix = s._unslowed
    del s._unslowed
"""


def test_killed_worker_mid_computation_loses_and_duplicates_nothing(client, tmp_path):
    rng = np.random.default_rng(11)
    q = rng.random((600, 32, 32), dtype=np.float32)
    db = rng.random((590, 32, 32), dtype=np.float32)
    np.save(tmp_path / "db.npy", db)
    dm = np.load(tmp_path / "db.npy", mmap_mode="r")  # read by the workers; q in the graph
    ref = ganloc.score_matrix(q, db, threads=2)
    out = tmp_path / "S.zarr"
    result: dict[str, object] = {}

    def compute():
        try:
            result["z"] = gd.score_matrix(q, dm, client=client, block=(60, 59), out=out)
        except BaseException as e:  # pragma: no cover - reported by the assertion below
            result["error"] = e

    def chunks_written() -> int:
        return len([c for t in tmp_path.glob(".S.zarr.*.tmp") for c in _chunk_files(t)])

    n_blocks = 10 * 10
    client.run(exec, _SLOW_BLOCKS, {})  # fresh globals; 100 blocks x 50 ms on 2 workers
    try:
        th = threading.Thread(target=compute)
        th.start()
        deadline = time.monotonic() + 120
        busy: list[str] = []
        while time.monotonic() < deadline and not busy:
            if chunks_written():  # the computation is under way: find a worker mid-block
                busy = [w for w, tasks in client.processing().items() if tasks]
            time.sleep(0.005)
        assert busy, "no worker was computing a block"
        victim = busy[0]  # a worker with blocks assigned: they must be recomputed elsewhere
        pid = client.run(os.getpid, workers=[victim])[victim]
        os.kill(pid, signal.SIGKILL)  # the worker process dies; its nanny starts a new one
        at_kill = chunks_written()
        th.join(timeout=240)
        assert not th.is_alive() and "error" not in result, result.get("error")
        assert at_kill < n_blocks, "the computation was over before the kill"
        client.wait_for_workers(2, timeout=60)  # (leaves the cluster whole for later tests)
        assert pid not in client.run(os.getpid).values()  # the victim really died
    finally:
        client.run(exec, _UNSLOW_BLOCKS, {})
    z = zarr.open_array(store=str(out), mode="r")
    assert np.array_equal(z[:], ref)  # every block complete, none missing (NaN fill)
    assert len(_chunk_files(out)) == n_blocks  # one chunk per block, nothing else
