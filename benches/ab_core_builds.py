"""A/B of several builds of ``ganloc._core`` in one process, interleaved call by call.

On a shared, loaded machine two benchmark runs minutes apart see different loads; here every
build is called in turn on the same inputs, so each round sees the same conditions, and the
per-round ratio to the first build is what is reported (median over the rounds), with CPU
time (``time.process_time``, all threads of the process) rather than wall time.

Run: ``python benches/ab_core_builds.py old=OLD.so,new=python/ganloc/_core.abi3.so``
(``OLD.so``: build an older commit with ``git archive <rev> | tar -x -C /tmp/old && cd /tmp/old &&
maturin build --release`` and ``pip install --no-deps --target /tmp/oldpkg <wheel>``).
"""

from __future__ import annotations

import argparse
import importlib.machinery
import importlib.util
import statistics
import sys
import time

import numpy as np


def load(path: str):
    loader = importlib.machinery.ExtensionFileLoader("_core", path)
    spec = importlib.util.spec_from_file_location("_core", path, loader=loader)
    assert spec is not None
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    sys.modules.pop("_core", None)  # so that the next build loads as a module of its own
    return module


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("builds", help="tag=path[,tag=path...]; the first is the reference")
    ap.add_argument("--shape", default="400x400", help="Q x D maps of 64 x 64 (default 400x400)")
    ap.add_argument("--window", default="gaussian", choices=["gaussian", "uniform"])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=15)
    args = ap.parse_args()
    builds = {}
    for item in args.builds.split(","):
        tag, path = item.split("=", 1)
        builds[tag] = load(path)
    nq, nd = (int(x) for x in args.shape.split("x"))
    rng = np.random.default_rng(0)
    q = rng.random((nq, 64, 64), dtype=np.float32)
    db = rng.random((nd, 64, 64), dtype=np.float32)
    kw = dict(window=args.window, threads=args.threads)
    for m in builds.values():
        m.score_matrix(q, db, **kw)  # warm-up
    times: dict[str, list[float]] = {t: [] for t in builds}
    for _ in range(args.rounds):
        for tag, m in builds.items():
            t0 = time.process_time()
            m.score_matrix(q, db, **kw)
            times[tag].append(time.process_time() - t0)
    ref = next(iter(builds))
    print(f"{nq} x {nd} maps of 64 x 64, {args.window}, threads={args.threads}, "
          f"{args.rounds} rounds (CPU seconds per call)")
    for tag, ts in times.items():
        ratio = statistics.median(a / b for a, b in zip(ts, times[ref]))
        print(f"  {tag:10s} median {statistics.median(ts):.3f}  min {min(ts):.3f}  "
              f"per-round ratio to {ref}: median {ratio:.3f}")


if __name__ == "__main__":
    main()
