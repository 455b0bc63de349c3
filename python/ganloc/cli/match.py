"""``ganloc match`` (SSIM score matrices or top-K, here or on Dask) and ``ganloc evaluate``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ganloc.cli._common import FMT, check_out, save_npy

__all__ = ["register"]

_MAPS = ("(Q, H, W) maps (or one (H, W) map)", "(D, H, W) maps (or one (H, W) map)")


def _cmd_match(args: argparse.Namespace) -> int:
    import ganloc
    from ganloc.utils.files import load_npy

    name = args.out.name.lower()
    if (args.scheduler is not None or args.top_k is not None or name.endswith(".zarr")
            or args.block is not None):
        return _match_dask(args)
    q = load_npy(args.queries, "queries", (2, 3), _MAPS[0])
    db = load_npy(args.database, "database", (2, 3), _MAPS[1])
    check_out(args.out)
    s = ganloc.score_matrix(q, db, window=args.window, threads=args.threads)
    out = save_npy(args.out, s)
    print(f"{out}: ({s.shape[0]}, {s.shape[1]}) SSIM score matrix")
    return 0


def _match_dask(args: argparse.Namespace) -> int:
    """``match`` through ganloc.distributed: zarr store, .npy or top-K .npz."""
    import numpy as np

    from ganloc.exceptions import GanlocValueError, ParameterError
    from ganloc.utils.files import atomic_file, atomic_path, load_npy

    name = args.out.name.lower()
    if args.top_k is not None and not name.endswith(".npz"):
        raise ParameterError(f"--out: with --top-k, a .npz file (indices, scores), got "
                             f"{args.out}")
    if args.top_k is None and not name.endswith((".zarr", ".npy")):
        raise ParameterError(f"--out: expected a .zarr store or a .npy file, got {args.out}")
    q = load_npy(args.queries, "queries", (2, 3), _MAPS[0], mmap=True)
    db = load_npy(args.database, "database", (2, 3), _MAPS[1], mmap=True)
    if not name.endswith(".zarr"):
        check_out(args.out)
    try:
        import ganloc.distributed as gd
    except ImportError as e:  # the extra is missing: name the module that is
        raise GanlocValueError(f"--scheduler / --out .zarr / --top-k / --block need Dask: "
                               f'pip install "ganloc[distributed]" ({e.__cause__ or e})'
                               ) from e
    with gd.dask_client(args.scheduler, args.workers, names=("--scheduler", "--workers"),
                        verbose=True) as client:
        block = tuple(args.block) if args.block is not None else gd.DEFAULT_BLOCK
        opts: dict[str, Any] = {"window": args.window,
                                "threads": 1 if args.threads is None else args.threads}
        if args.top_k is not None:
            idx, val = gd.top_k(q, db, args.top_k, client=client, block=block,
                                progress=True, **opts)
            with atomic_file(args.out) as f:
                np.savez(f, indices=idx, scores=val)
            print(f"{args.out}: top-{args.top_k} database indices (int64) and scores "
                  f"(float32) of {idx.shape[0]} queries")
            return 0
        if name.endswith(".zarr"):
            z = gd.score_matrix(q, db, client=client, block=block, out=args.out,
                                overwrite=args.overwrite, progress=True, **opts)
            print(f"{args.out}: {tuple(z.shape)} SSIM score matrix (zarr, chunks "
                  f"{tuple(z.chunks)})")
            return 0
        nq = 1 if q.ndim == 2 else q.shape[0]
        nd = 1 if db.ndim == 2 else db.shape[0]
        with atomic_path(args.out) as tmp:  # the matrix filled in place as blocks arrive
            s = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(nq, nd))
            gd.score_matrix(q, db, client=client, block=block, out=s, progress=True, **opts)
            s.flush()
            del s
        print(f"{args.out}: ({nq}, {nd}) SSIM score matrix")
        return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ganloc.evaluation import metrics
    from ganloc.utils.files import load_npy

    s = load_npy(args.scores, "scores", (2,), "a (Q, D) score matrix")
    if s.shape[0] == 0 or s.shape[1] == 0:
        raise ValueError(f"scores: {args.scores} is an empty {s.shape} matrix")
    # any tolerance >= max(Q, D) - 1 matches every pair: clamp huge values (2**63, ...)
    tolerance = args.tolerance if args.tolerance < 0 else min(args.tolerance, max(s.shape))
    gt = metrics.gt_from_tolerance(s.shape[0], s.shape[1], tolerance)
    r = metrics.evaluate(s, gt, higher_is_better=not args.lower_is_better,
                         protocol=args.protocol, ks=tuple(args.k))
    print(f"protocol {r.protocol}, tolerance ±{args.tolerance} frames, {r.n_queries} queries")
    print(f"max F1 {r.max_f1:.4f} (threshold {r.f1_threshold:.4g}), AUC-PR {r.auc_pr:.4f}, "
          f"AP {r.average_precision:.4f}, R@100P {r.recall_at_100_precision:.4f}")
    print("  ".join(f"R@{k} {v:.4f}" for k, v in r.recall_at_k.items()))
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``match`` and ``evaluate`` to ``sub``, the ganloc subparsers."""
    sp = sub.add_parser("match", help="SSIM score matrix (or top-K) of two .npy stacks of maps",
                        formatter_class=FMT)
    sp.add_argument("queries", type=Path, help="(Q, H, W) .npy")
    sp.add_argument("database", type=Path, help="(D, H, W) .npy")
    sp.add_argument("--out", type=Path, required=True,
                    help="output (Q, D) float32 .npy, written under exactly this name; a "
                         ".zarr store (computed block by block with Dask, written by the "
                         "workers); with --top-k a .npz of indices and scores")
    sp.add_argument("--window", default="gaussian", choices=["gaussian", "uniform"],
                    help="SSIM window")
    sp.add_argument("--threads", type=int, default=None,
                    help="threads (default all); through Dask: threads per task (default 1)")
    sp.add_argument("--scheduler", default=None, metavar="ADDRESS",
                    help="compute on Dask: a scheduler address (tcp://HOST:8786) or 'local' "
                         "(a local cluster of --workers processes); needs ganloc[distributed]")
    sp.add_argument("--workers", type=int, default=None,
                    help="--scheduler local: worker processes, 1 thread each (default: cores)")
    sp.add_argument("--block", type=int, nargs=2, default=None, metavar=("BQ", "BD"),
                    help="query and database maps per Dask task (default 1024 1024)")
    sp.add_argument("--top-k", type=int, default=None, metavar="K",
                    help="instead of the matrix, each query's K best database maps "
                         "(indices int64, scores float32, best first; ties: lower index)")
    sp.add_argument("--overwrite", action="store_true",
                    help="replace an existing .zarr store at --out")
    sp.set_defaults(func=_cmd_match)

    sp = sub.add_parser("evaluate", help="PR/F1/recall@K of a score matrix of aligned "
                                         "sequences", formatter_class=FMT)
    sp.add_argument("scores", type=Path, help="(Q, D) .npy score matrix")
    sp.add_argument("--tolerance", type=int, default=2,
                    help="query i matches database j when |i - j| <= tolerance")
    sp.add_argument("--protocol", default="single", choices=["single", "vprbench", "multi"],
                    help="PR protocol")
    sp.add_argument("--lower-is-better", action="store_true",
                    help="scores are distances (e.g. SeqSLAM differences)")
    sp.add_argument("-k", type=int, nargs="+", default=[1, 5, 10], help="recall@K values")
    sp.set_defaults(func=_cmd_evaluate)
