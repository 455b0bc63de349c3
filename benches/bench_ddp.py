"""DDP step time (issue 14.2): one CycleGAN iteration with 1 vs 2 processes (CPU, gloo).

Every variant is a fresh launch (``python -m torch.distributed.run`` for the DDP ones) of
this file in ``--worker`` mode, which builds a :class:`ganloc.training.CycleGANTrainer` on
a seeded synthetic image set, runs ``--warmup`` iterations, then times ``--steps``
iterations (``next_batch`` + ``train_step``, a barrier before each under DDP) and reports
the median. Variants (per-rank batch ``b``, ``--batch``):

* ``single``: 1 process, no process group, batch b, 1 thread (today's path);
* ``ddp1``: 1 process in a gloo group of 1 (the DDP wrappers' own overhead), batch b;
* ``ddp2``: 2 processes x batch b, 1 thread each (global batch 2b);
* ``single-2b``: 1 process, batch 2b, 1 thread (the same work as ``ddp2`` on one core; with 2
  OpenMP threads the shared machine made it erratic, up to 80x slower).

Rounds interleave the variants; the table gives medians over rounds. Writes
``benches/results/bench_ddp.json`` and the ``ddp-step`` block of benches/README.md.

    python benches/bench_ddp.py --rounds 3 --steps 20 --sizes 64 128
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
VARIANTS = ("single", "ddp1", "ddp2", "single-2b")


def _worker(args: argparse.Namespace) -> None:
    import numpy as np
    import torch
    from ganloc.training import CycleGANConfig, CycleGANTrainer
    from ganloc.utils import ddp

    torch.set_num_threads(args.threads)
    ddp.setup(force=args.force_ddp)
    rng = np.random.default_rng(0)
    s = args.size + 8

    def imgs(n: int) -> list[Any]:
        return list(rng.integers(0, 256, (n, s, s, 3), dtype=np.uint8))

    cfg = CycleGANConfig.from_preset(
        args.preset, batch_size=args.batch, amp=args.amp, threads=args.threads,
        image_size=args.size, load_size=s, n_iters=10**6, checkpoint_every=0,
        sample_every=0, plot_every=0, device="cpu")
    t = CycleGANTrainer(cfg, {"summer": imgs(8), "winter": imgs(8)}, imgs(8),
                        run_dir=args.out_dir)
    times = []
    for i in range(args.warmup + args.steps):
        ddp.barrier()
        t0 = time.perf_counter()
        a, b, _ = t.next_batch()
        t.train_step(a, b)
        t.iteration += 1
        dt = time.perf_counter() - t0
        if i >= args.warmup:
            times.append(dt)
    # the slowest rank sets the pace: report the per-step maximum over the ranks
    per_rank = ddp.gather_objects(times)
    if ddp.is_main():
        steps = [max(col) for col in zip(*per_rank)]
        print("RESULT " + json.dumps({"median_s": statistics.median(steps),
                                      "world": ddp.world_size(), "ddp": ddp.is_distributed()}))
    ddp.cleanup()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _launch(variant: str, args: argparse.Namespace, tmp: Path) -> float:
    common = ["--worker", "--preset", args.preset, "--size", str(args.size),
              "--amp", args.amp, "--warmup", str(args.warmup), "--steps", str(args.steps),
              "--out-dir", str(tmp / variant)]
    b = args.batch
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = [sys.executable, "-m", "torch.distributed.run", f"--master_port={_free_port()}"]
    if variant == "single":
        cmd = [sys.executable, __file__, *common, "--batch", str(b), "--threads", "1"]
    elif variant == "single-2b":
        cmd = [sys.executable, __file__, *common, "--batch", str(2 * b), "--threads", "1"]
    elif variant == "ddp1":
        cmd = [*run, "--nproc_per_node=1", __file__, *common, "--batch", str(b),
               "--threads", "1", "--force-ddp"]
    else:
        cmd = [*run, "--nproc_per_node=2", __file__, *common, "--batch", str(b),
               "--threads", "1"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        raise RuntimeError(f"{variant} failed:\n{out.stderr[-3000:]}")
    line = next(x for x in out.stdout.splitlines() if x.startswith("RESULT "))
    return float(json.loads(line[7:])["median_s"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--force-ddp", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--out-dir", default="/tmp/bench_ddp", help=argparse.SUPPRESS)
    p.add_argument("--threads", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--preset", default="cpu", help="CycleGAN preset")
    p.add_argument("--size", type=int, default=64, help=argparse.SUPPRESS)
    p.add_argument("--sizes", type=int, nargs="+", default=[64, 128], help="crop sides")
    p.add_argument("--batch", type=int, default=1, help="per-rank batch")
    p.add_argument("--amp", default="none", choices=["none", "bf16", "auto"])
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--steps", type=int, default=15)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--no-readme", action="store_true")
    args = p.parse_args()
    if args.worker:
        _worker(args)
        return
    import tempfile

    sys.path.insert(0, str(HERE))
    from _results import save_rows, write_block

    b = args.batch
    imgs = {"single": b, "ddp1": b, "ddp2": 2 * b, "single-2b": 2 * b}
    procs = {"single": "1 (no DDP)", "ddp1": "1 (DDP, world 1)", "ddp2": "2 (DDP, gloo)",
             "single-2b": "1 (no DDP)"}
    lines = ["| crop | variant | processes | images / step | s / step (median) | images / s "
             "| throughput vs `single` | rounds (s / step) |",
             "|---|---|---|---|---|---|---|---|"]
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for size in args.sizes:
            args.size = size
            res: dict[str, list[float]] = {v: [] for v in VARIANTS}
            for r in range(args.rounds):
                for v in VARIANTS:
                    res[v].append(_launch(v, args, Path(d) / f"{size}-r{r}"))
                    print(f"{size} px round {r} {v}: {res[v][-1]:.4f} s/step", flush=True)
            med = {v: statistics.median(res[v]) for v in VARIANTS}
            for v in VARIANTS:
                thr = imgs[v] / med[v]
                rows.append({"variant": f"{v}@{size}", "seed": 0, "rounds": res[v],
                             "median_s": med[v], "images_per_step": imgs[v],
                             "preset": args.preset, "size": size, "amp": args.amp,
                             "steps": args.steps})
                lines.append(f"| {size} x {size} | `{v}` | {procs[v]} | {imgs[v]} | "
                             f"{med[v]:.3f} | {thr:.1f} | "
                             f"{thr / (imgs['single'] / med['single']):.2f}x | "
                             + ", ".join(f"{x:.3f}" for x in res[v]) + " |")
    save_rows(rows, HERE / "results" / "bench_ddp.json")
    body = "\n".join(lines)
    print(body)
    if not args.no_readme:
        write_block("ddp-step", "DDP training step, 1 vs 2 processes (`benches/bench_ddp.py`, "
                    "issue 14)", body)


if __name__ == "__main__":
    main()
