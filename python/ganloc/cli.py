"""The ``ganloc`` command line."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Optional, Sequence

import numpy as np

__all__ = ["main"]


def _demo(args: argparse.Namespace) -> int:
    import ganloc

    rng = np.random.default_rng(args.seed)
    n, size = args.places, 64
    # Smooth "fused maps" of n places; the query set sees each place again with an
    # appearance change (gain, offset, noise), like a second traversal of a route.
    base = rng.standard_normal((n, size, size)).astype(np.float32)
    kernel = np.exp(-0.5 * (np.arange(-6, 7) / 2.5) ** 2)
    kernel /= kernel.sum()
    for axis in (1, 2):
        base = np.apply_along_axis(lambda v: np.convolve(v, kernel, mode="same"), axis, base)
    db = base.astype(np.float32)
    q = (1.7 * db + 0.4 + 0.15 * rng.standard_normal(db.shape)).astype(np.float32)
    t0 = time.perf_counter()
    scores = ganloc.score_matrix(q, db)
    dt = time.perf_counter() - t0
    hits = float(np.mean(scores.argmax(axis=1) == np.arange(n)))
    print(f"ganloc {ganloc.__version__}: SSIM score matrix {scores.shape} of {size}x{size} maps "
          f"in {dt * 1e3:.1f} ms ({ganloc._core.simd_kernel()} kernel, "
          f"{ganloc._core.default_threads()} threads)")
    print(f"mean SSIM of true matches {np.mean(np.diag(scores)):.3f}, "
          f"of other pairs {np.mean(scores[~np.eye(n, dtype=bool)]):.3f}; "
          f"recall@1 {hits:.3f}")
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="ganloc", description=__doc__,
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="score generated fused maps and print the result",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d.add_argument("--places", type=int, default=200, help="number of places")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    d.set_defaults(func=_demo)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``ganloc`` command line.

    Args:
        argv: Arguments without the program name; ``None`` reads ``sys.argv``.

    Returns:
        The process exit status.
    """
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ValueError, OSError) as e:
        print(f"ganloc: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
