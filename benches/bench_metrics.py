"""Benchmark of ganloc's PR sweeps against scikit-learn, in one process (same run).

    python benches/bench_metrics.py [--repeats 5] [--n 10000000] [--large] [--out FILE]

* ``binary``: ``sklearn.metrics.precision_recall_curve(y, s)`` vs ``ganloc.binary_pr_curve``
  on ``--n`` random float32 scores (10 % positives), float32 and float64; the outputs are
  checked to be identical first.
* ``multi``: the same ``--n`` pairs as a (1000, n / 1000) matrix, ``pr_curve(protocol="multi")``
  vs scikit-learn on the raveled matrix.
* ``single``: ``ganloc.evaluate`` ("single" PR curve + max F1, AUC, AP, R@100P, EP and
  recall@1/5/10) of a random 2,760 x 27,592 float32 matrix (VPR-Bench Nordland size) with
  Nordland*-style ground truth (query i at database 10 i, +-1 frame). Generating the
  matrix is not timed.
* ``--large``: the binned sweep on 1e8 scores (2**16 bins).

Calls alternate between the two implementations; medians over ``--repeats`` calls are
reported (wall clock, ``time.perf_counter``), with the load average of the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from typing import Any, Callable

import numpy as np


def _time(fn: Callable[[], Any]) -> float:
    t = time.perf_counter()
    out = fn()
    dt = time.perf_counter() - t
    del out
    return dt


def _pair(a: Callable[[], Any], b: Callable[[], Any], repeats: int) -> tuple[float, float]:
    ta, tb = [], []
    for _ in range(repeats):
        ta.append(_time(a))
        tb.append(_time(b))
    return statistics.median(ta), statistics.median(tb)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print a JSON summary."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--n", type=int, default=10_000_000)
    ap.add_argument("--large", action="store_true", help="also the binned sweep on 1e8 scores")
    ap.add_argument("--out", default=None, help="write the JSON summary here too")
    args = ap.parse_args(argv)

    import ganloc
    from sklearn.metrics import precision_recall_curve

    rng = np.random.default_rng(0)
    res: dict[str, Any] = {"threads": ganloc._core.default_threads(),
                           "cpu_count": os.cpu_count(), "loadavg_start": os.getloadavg()}
    n = args.n
    y = rng.random(n) < 0.1
    for dtype in (np.float32, np.float64):
        s = rng.random(n).astype(dtype)
        c = ganloc.binary_pr_curve(y, s)
        p, r, t = precision_recall_curve(y, s)
        same = bool(np.array_equal(c.precision, p) and np.array_equal(c.recall, r)
                    and np.array_equal(c.thresholds, t))
        del c, p, r, t
        sk, gl = _pair(lambda: precision_recall_curve(y, s),  # noqa: B023
                       lambda: ganloc.binary_pr_curve(y, s), args.repeats)  # noqa: B023
        res[f"binary_{np.dtype(dtype).name}"] = {
            "n": n, "identical_to_sklearn": same, "sklearn_s": sk, "ganloc_s": gl,
            "speedup": sk / gl}
        print(f"binary {np.dtype(dtype).name}: sklearn {sk:.3f} s, ganloc {gl:.3f} s, "
              f"x{sk / gl:.1f}, identical={same}", file=sys.stderr)
        del s

    q = 1000
    d = n // q
    sm = rng.random((q, d), dtype=np.float32)
    hard = np.zeros((q, d), bool)
    hard[np.arange(q), (np.arange(q) * 7) % d] = True
    gtm = ganloc.gt_from_bool(hard)
    sk, gl = _pair(lambda: precision_recall_curve(hard.ravel(), sm.ravel()),
                   lambda: ganloc.pr_curve(sm, gtm, protocol="multi"), args.repeats)
    res["multi_f32"] = {"shape": [q, d], "sklearn_s": sk, "ganloc_s": gl, "speedup": sk / gl}
    print(f"multi {q}x{d}: sklearn {sk:.3f} s, ganloc {gl:.3f} s, x{sk / gl:.1f}",
          file=sys.stderr)

    nq, nd = 2760, 27592
    ss = rng.random((nq, nd), dtype=np.float32)
    gts = ganloc.gt_from_tolerance(nq, nd, 1, query_indices=np.arange(nq) * 10)
    ts = [_time(lambda: ganloc.evaluate(ss, gts, protocol="single", ks=(1, 5, 10)))
          for _ in range(args.repeats)]
    res["single_eval_2760x27592_f32"] = {"median_s": statistics.median(ts), "min_s": min(ts)}
    print(f"evaluate single + R@1/5/10, {nq}x{nd}: median {statistics.median(ts):.3f} s",
          file=sys.stderr)

    if args.large:
        big = 100_000_000
        s = rng.random(big, dtype=np.float32)
        yb = rng.random(big) < 0.01
        ts = [_time(lambda: ganloc.binary_pr_curve(yb, s, binned=1 << 16))  # noqa: B023
              for _ in range(max(1, args.repeats // 2))]
        c = ganloc.binary_pr_curve(yb, s, binned=1 << 16)
        res["binned_1e8_f32"] = {"median_s": statistics.median(ts), "bins": 1 << 16,
                                 "thresholds": len(c), "max_recall_gap": c.max_recall_gap}
        print(f"binned 1e8: median {statistics.median(ts):.3f} s, max_recall_gap "
              f"{c.max_recall_gap:.2e}", file=sys.stderr)

    res["loadavg_end"] = os.getloadavg()
    text = json.dumps(res, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
