"""A/B of several builds of ``ganloc._core`` in one process, interleaved call by call.

On a shared, loaded machine two benchmark runs minutes apart see different loads; here every
build is called in turn on the same inputs (in alternating order), so each round sees the
same conditions, and the per-round ratio to the first build is what is reported (median over
the rounds), with CPU time (``time.process_time``, all threads of the process) rather than
wall time.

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
    ap.add_argument("--op", default="score_matrix",
                    choices=["score_matrix", "enhance", "search", "sad"],
                    help="the SSIM score matrix (default) or a SeqSLAM stage on 3,576 x 3,576")
    args = ap.parse_args()
    builds = {}
    for item in args.builds.split(","):
        tag, path = item.split("=", 1)
        builds[tag] = load(path)
    nq, nd = (int(x) for x in args.shape.split("x"))
    rng = np.random.default_rng(0)
    if args.op == "score_matrix":
        q = rng.random((nq, 64, 64), dtype=np.float32)
        db = rng.random((nd, 64, 64), dtype=np.float32)

        def call(m):
            if hasattr(m, "SsimOptions"):  # builds since the options object (issue 15)
                m.score_matrix(q, db, m.SsimOptions(window=args.window), threads=args.threads)
            else:
                m.score_matrix(q, db, window=args.window, threads=args.threads)
    else:
        dd = rng.random((3576, 3576), dtype=np.float32)
        imgs = rng.integers(0, 256, (1000, 32, 64), dtype=np.uint8)

        def call(m):
            if args.op == "enhance":
                m.enhance_contrast_inplace(dd.copy(), 10, threads=args.threads)
            elif args.op == "search":
                m.seqslam_search(dd, ds=10, velocities=[0.8, 0.9, 1.0, 1.1, 1.2],
                                 border="skip", threads=args.threads)
            else:
                m.sad_matrix(imgs, imgs, threads=args.threads)
    for m in builds.values():
        call(m)  # warm-up
    times: dict[str, list[float]] = {t: [] for t in builds}
    order = list(builds.items())
    for r in range(args.rounds):
        # The order alternates round by round: a build's position in a round matters by a few
        # per cent on this machine (the same build loaded twice differed by 4 % in a fixed
        # order).
        for tag, m in (order if r % 2 == 0 else order[::-1]):
            t0 = time.process_time()
            call(m)
            times[tag].append(time.process_time() - t0)
    ref = next(iter(builds))
    what = (f"{nq} x {nd} maps of 64 x 64, {args.window}" if args.op == "score_matrix"
            else f"{args.op}, 3,576 x 3,576")
    print(f"{what}, threads={args.threads}, {args.rounds} rounds (CPU seconds per call)")
    for tag, ts in times.items():
        ratio = statistics.median(a / b for a, b in zip(ts, times[ref]))
        print(f"  {tag:10s} median {statistics.median(ts):.3f}  min {min(ts):.3f}  "
              f"per-round ratio to {ref}: median {ratio:.3f}")


if __name__ == "__main__":
    main()
