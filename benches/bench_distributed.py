"""Benchmark: ganloc.distributed on a local Dask cluster against one ganloc.score_matrix call.

Run: ``OMP_NUM_THREADS=1 python benches/bench_distributed.py [--repeat 3] [--quick]
[--only-compare]``.

Measured in one process, on the same random 64 x 64 float32 maps (2,000 x 2,000 pairs;
``--quick``: 1,000 x 1,000), inputs as memory-mapped ``.npy`` files (what ``ganloc match``
gives the workers):

* ``single``: ``ganloc.score_matrix(q, db, threads=2)`` (inputs in memory) - the baseline;
* ``dask -> numpy``: ``ganloc.distributed.score_matrix(..., out=<NumPy array>)`` on a
  ``LocalCluster`` of 2 worker processes x 1 thread (blocks sent back to this process);
* ``dask -> zarr``: the same, ``out="S.zarr"`` (the workers write the store);
* ``top-K``: ``ganloc.distributed.top_k(..., k=10)``;

interleaved (single, dask -> numpy, dask -> zarr, ... per repetition) so that load changes hit
all alike; medians. Then a block-size sweep, the per-task overhead (tiny tasks), the cost of
writing one block to zarr, and a projection of 27,592 x 27,592 and 100,000 x 100,000 maps on N
workers from the measured costs. Writes ``benches/results/distributed.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import distributed
import ganloc
import ganloc.distributed as gd
import numpy as np
import zarr

HERE = Path(__file__).resolve().parent


def _noop(x: int) -> int:
    return x


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only-compare", action="store_true",
                    help="only the interleaved single / dask comparison (results file "
                         "distributed-compare.json)")
    args = ap.parse_args()
    n = 1000 if args.quick else 2000
    rng = np.random.default_rng(0)
    q = rng.random((n, 64, 64), dtype=np.float32)
    db = rng.random((n, 64, 64), dtype=np.float32)
    tmp = Path(tempfile.mkdtemp(prefix="ganloc-bench-dist-"))
    np.save(tmp / "q.npy", q)
    np.save(tmp / "db.npy", db)
    qm = np.load(tmp / "q.npy", mmap_mode="r")
    dm = np.load(tmp / "db.npy", mmap_mode="r")
    res: dict = {"n": n, "map": [64, 64], "repeat": args.repeat, "cores": os.cpu_count(),
                 "load_before": os.getloadavg()}
    print(f"{n} x {n} maps of 64 x 64, {os.cpu_count()} cores, load {os.getloadavg()}")
    t0 = time.perf_counter()
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster, \
            distributed.Client(cluster) as client:
        res["cluster_start_s"] = time.perf_counter() - t0
        ref = ganloc.score_matrix(q, db, threads=2)  # warm-up and reference
        out = np.empty((n, n), np.float32)
        gd.score_matrix(qm[:64], dm[:64], client=client, block=(32, 32),
                        out=out[:64, :64])  # warm-up of the workers (imports)
        runs: dict[str, list[float]] = {"single": [], "dask_numpy": [], "dask_zarr": []}
        for r in range(args.repeat):
            runs["single"].append(timed(lambda: ganloc.score_matrix(q, db, threads=2)))
            out[:] = np.nan
            runs["dask_numpy"].append(timed(lambda: gd.score_matrix(
                qm, dm, client=client, block=(1024, 1024), out=out)))
            assert np.array_equal(out, ref)
            path = tmp / f"S{r}.zarr"
            runs["dask_zarr"].append(timed(lambda path=path: gd.score_matrix(
                qm, dm, client=client, block=(1024, 1024), out=path)))
            assert np.array_equal(zarr.open_array(store=str(path), mode="r")[:], ref)
            shutil.rmtree(path)
            print(f"rep {r}: " + ", ".join(f"{k} {v[-1]:.2f} s" for k, v in runs.items()),
                  flush=True)
        res["runs"] = runs
        med = {k: statistics.median(v) for k, v in runs.items()}
        res["median"] = med
        if args.only_compare:
            print(f"single {med['single']:.2f} s, dask -> numpy {med['dask_numpy']:.2f} s "
                  f"({med['dask_numpy'] / med['single']:.3f}x), dask -> zarr "
                  f"{med['dask_zarr']:.2f} s ({med['dask_zarr'] / med['single']:.3f}x); "
                  f"load {os.getloadavg()}")
            res["load_after"] = os.getloadavg()
            (HERE / "results" / "distributed-compare.json").write_text(
                json.dumps(res, indent=1, default=float))
            shutil.rmtree(tmp)
            return

        topk = []
        for _ in range(max(1, args.repeat - 1)):
            topk.append(timed(lambda: gd.top_k(qm, dm, 10, client=client,
                                               block=(1024, 1024))))
        res["top_k"] = topk
        idx, val = gd.top_k(qm, dm, 10, client=client, block=(1024, 1024))
        ri = np.argsort(-ref, axis=1, kind="stable")[:, :10]
        assert np.array_equal(idx, ri)

        sweep: dict[str, list[float]] = {}
        for b in (250, 500, 667, 1000, n):
            ts = []
            for _ in range(args.repeat):
                ts.append(timed(lambda b=b: gd.score_matrix(qm, dm, client=client,
                                                            block=(b, b), out=out)))
            sweep[str(b)] = ts
            tasks = math.ceil(n / b) ** 2
            print(f"block {b}: {tasks} tasks, median {statistics.median(ts):.2f} s", flush=True)
        res["sweep"] = sweep

        # per-task overhead: tiny tasks (one 16 x 16 pair each, blocks gathered here) and
        # no-op tasks (the scheduler alone)
        tq = rng.random((48, 16, 16), dtype=np.float32)
        small = np.empty((48, 48), np.float32)
        n_tiny = 48 * 48
        tiny = [timed(lambda: gd.score_matrix(tq, tq, client=client, block=(1, 1), out=small))
                for _ in range(args.repeat)]
        noop = [timed(lambda: client.gather(client.map(_noop, range(n_tiny), pure=False)))
                for _ in range(args.repeat)]
        res["tiny_tasks"] = {"n": n_tiny, "score_blocks_s": tiny, "noop_s": noop}
        print(f"{n_tiny} tiny tasks: {statistics.median(tiny):.2f} s "
              f"({statistics.median(tiny) / n_tiny * 1e3:.2f} ms wall per task, 2 workers); "
              f"no-op tasks {statistics.median(noop):.2f} s", flush=True)

    # single-thread per-pair cost, and the cost of writing / reading one 1024 x 1024 block
    c1 = statistics.median(timed(lambda: ganloc.score_matrix(q[:500], db[:1024], threads=1))
                           for _ in range(args.repeat)) / (500 * 1024)
    z = zarr.open_array(store=str(tmp / "w.zarr"), mode="w", shape=(2048, 2048),
                        chunks=(1024, 1024), dtype="float32")
    blk = ref[:1024, :1024] if n >= 1024 else np.tile(ref, (2, 2))[:1024, :1024]

    def write() -> None:
        z[:1024, :1024] = blk

    w = statistics.median(timed(write) for _ in range(5))
    rd = statistics.median(timed(lambda: np.array(qm[:1024])) for _ in range(5)) * 2
    res["per_pair_1thread_s"] = c1
    res["zarr_write_block_s"] = w
    res["read_blocks_s"] = rd
    res["load_after"] = os.getloadavg()
    shutil.rmtree(tmp)

    # projection: tasks of 1024 x 1024 pairs in waves over N one-thread workers
    tiny_per_task = statistics.median(tiny) * 2 / n_tiny  # worker-seconds per tiny task
    per_task = tiny_per_task + w + rd
    proj = {}
    for m in (27_592, 100_000):
        tasks = math.ceil(m / 1024) ** 2
        t_task = 1024 * 1024 * c1 + per_task
        proj[m] = {str(nw): math.ceil(tasks / nw) * t_task for nw in (1, 2, 16, 64, 256)}
        proj[m]["tasks"] = tasks
    res["projection_s"] = proj

    ratio = med["dask_numpy"] / med["single"]
    print(f"\nsingle (threads=2) {med['single']:.2f} s | dask -> numpy {med['dask_numpy']:.2f} s "
          f"({ratio:.3f}x) | dask -> zarr {med['dask_zarr']:.2f} s "
          f"({med['dask_zarr'] / med['single']:.3f}x) | top-10 {statistics.median(topk):.2f} s")
    print(f"per pair (1 thread) {c1 * 1e6:.2f} us; per task overhead {tiny_per_task * 1e3:.2f} ms "
          f"worker time; zarr block write {w * 1e3:.1f} ms; block reads {rd * 1e3:.1f} ms")
    for m, p in proj.items():
        print(f"{m} x {m}: {p['tasks']} tasks; " + ", ".join(
            f"{k} workers {v / 3600:.2f} h" for k, v in p.items() if k != "tasks"))
    out_file = HERE / "results" / "distributed.json"
    out_file.parent.mkdir(exist_ok=True)
    out_file.write_text(json.dumps(res, indent=1, default=float))
    print(f"wrote {out_file}")


if __name__ == "__main__":
    main()
