"""Benchmark: the torch scoring path (``ganloc.score_matrix(..., device=...)``) vs the Rust path.

Run: ``python benches/bench_score_matrix_torch.py`` (``--quick`` for a short run; ``--json
PATH`` also writes the rows). One prepared script for a later session with a GPU: on a CUDA
machine it times the CUDA path on the full problem (and a larger one), next to the Rust path
on the same machine, and prints a Markdown block to paste into benches/README.md
("GPU/torch scoring path").

Method: random float32 maps (seed 0), Gaussian window, ``normalize=True``; wall time of the
whole call (host -> device transfer, per-map statistics, the pairs, the result copied back),
median of ``--repeat`` calls after one warm-up.

* Rust: ``ganloc.score_matrix(q, db, threads=T)`` for T = ``--threads`` (2) and, where the
  machine has more cores, all of them.
* torch CPU: ``device="cpu"`` with ``torch.set_num_threads(T)``, on a ``--cpu-nq`` x
  ``--cpu-nd`` subset (the CPU path exists for testing; it is slower than the Rust one), as
  pairs per second, and extrapolated to the full problem.
* torch CUDA (when available): ``device="cuda"``, full problem and ``--big``, with the peak
  device memory; max |CUDA - Rust| on the full problem.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from typing import Any

import ganloc
import numpy as np
import torch
from _common import median_seconds


def maps(n: int, size: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random((n, size, size), dtype=np.float32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nq", type=int, default=500)
    ap.add_argument("--nd", type=int, default=2000)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--cpu-nq", type=int, default=100)
    ap.add_argument("--cpu-nd", type=int, default=500)
    ap.add_argument("--big", type=int, nargs=2, default=[2000, 10000], metavar=("NQ", "ND"),
                    help="a larger problem for the CUDA path only (0 0 to skip)")
    ap.add_argument("--quick", action="store_true", help="repeat 3, smaller subsets")
    ap.add_argument("--json", default=None, help="also write the rows to this file")
    a = ap.parse_args()
    if a.quick:
        a.repeat, a.cpu_nq, a.cpu_nd = 3, 50, 200
    q, db = maps(a.nq, a.size, 0), maps(a.nd, a.size, 1)
    pairs = a.nq * a.nd
    cores = os.cpu_count() or 1
    cuda = torch.cuda.is_available()
    gpu = torch.cuda.get_device_name(0) if cuda else "none"
    print(f"# {a.nq} x {a.nd} maps of {a.size} x {a.size}; {cores} cores "
          f"({platform.processor() or platform.machine()}), GPU: {gpu}, torch {torch.__version__}, "
          f"SIMD kernel {ganloc._core.simd_kernel()}, load {os.getloadavg()[0]:.1f}")
    rows: list[dict[str, Any]] = []

    def row(name: str, n_pairs: int, secs: float, **extra: Any) -> None:
        r = dict(path=name, pairs=n_pairs, seconds=secs, pairs_per_s=n_pairs / secs, **extra)
        rows.append(r)
        more = "".join(f", {k}={v}" for k, v in extra.items())
        print(f"{name:<40s} {secs:9.3f} s  {n_pairs / secs:12,.0f} pairs/s{more}",
              flush=True)

    thread_counts = [a.threads] + ([cores] if cores > a.threads else [])
    rust: dict[int, float] = {}
    ref = ganloc.score_matrix(q, db, threads=a.threads)
    for t in thread_counts:
        rust[t] = median_seconds(lambda t=t: ganloc.score_matrix(q, db, threads=t), a.repeat)
        row(f"rust, threads={t}", pairs, rust[t])

    # torch on the CPU, a subset (extrapolated linearly in the number of pairs), with one
    # torch thread and with --threads.
    old = torch.get_num_threads()
    qs, ds = q[:a.cpu_nq], db[:a.cpu_nd]
    sub = qs.shape[0] * ds.shape[0]
    t_rust_sub = median_seconds(lambda: ganloc.score_matrix(qs, ds, threads=a.threads), a.repeat)
    row(f"rust, threads={a.threads} ({qs.shape[0]} x {ds.shape[0]})", sub, t_rust_sub)
    t_cpu: dict[int, float] = {}
    diff_cpu = 0.0
    for t in sorted({1, a.threads}):
        torch.set_num_threads(t)
        t_cpu[t] = median_seconds(lambda: ganloc.score_matrix(qs, ds, device="cpu"),
                          max(1, a.repeat // 2))
        got = ganloc.score_matrix(qs, ds, device="cpu")
        diff_cpu = max(diff_cpu, float(np.abs(got - ref[:a.cpu_nq, :a.cpu_nd]).max()))
        row(f"torch cpu, {t} thread(s) ({qs.shape[0]} x {ds.shape[0]})", sub, t_cpu[t],
            max_abs_diff_vs_rust=f"{diff_cpu:.1e}")
        print(f"  extrapolated to {a.nq} x {a.nd}: {t_cpu[t] * pairs / sub:.1f} s "
              f"({t_cpu[t] / t_rust_sub:.1f}x the Rust path at {a.threads} threads, same subset)")
    torch.set_num_threads(old)

    lines = [
        f"Machine: {cores} cores, GPU {gpu}, torch {torch.__version__}; "
        f"{a.nq} x {a.nd} random float32 maps of {a.size} x {a.size}, Gaussian window, "
        f"median of {a.repeat} calls after a warm-up (whole call: transfers, per-map "
        f"statistics, pairs, result copied back).",
        "",
        f"| path | wall | pairs/s | vs Rust (threads={a.threads}) |",
        "| --- | --- | --- | --- |",
    ]
    for t, s in rust.items():
        lines.append(f"| Rust, `threads={t}` | {s:.3f} s | {pairs / s:,.0f} | "
                     f"{rust[a.threads] / s:.2f}x |")
    for t, s in t_cpu.items():
        lines.append(f"| torch CPU, {t} thread(s) ({qs.shape[0]} x {ds.shape[0]}, "
                     f"extrapolated) | {s * pairs / sub:.1f} s | {sub / s:,.0f} | "
                     f"{t_rust_sub / s:.3f}x (max abs diff {diff_cpu:.1e}) |")
    if cuda:
        torch.cuda.reset_peak_memory_stats()
        t_gpu = median_seconds(lambda: ganloc.score_matrix(q, db, device="cuda"), a.repeat,
                               sync=True)
        peak = torch.cuda.max_memory_allocated() / 2**20
        diff = float(np.abs(ganloc.score_matrix(q, db, device="cuda") - ref).max())
        row("torch cuda", pairs, t_gpu, peak_mib=round(peak), max_abs_diff_vs_rust=f"{diff:.1e}")
        lines.append(f"| torch CUDA ({gpu}) | {t_gpu:.3f} s | {pairs / t_gpu:,.0f} | "
                     f"**{rust[a.threads] / t_gpu:.1f}x** (all {cores} cores: "
                     f"{rust[max(rust)] / t_gpu:.1f}x); max abs diff {diff:.1e}, peak "
                     f"{peak:.0f} MiB |")
        nq2, nd2 = a.big
        if nq2 and nd2:
            q2, d2 = maps(nq2, a.size, 2), maps(nd2, a.size, 3)
            torch.cuda.reset_peak_memory_stats()
            t2 = median_seconds(lambda: ganloc.score_matrix(q2, d2, device="cuda"), 2, sync=True)
            peak2 = torch.cuda.max_memory_allocated() / 2**20
            row(f"torch cuda ({nq2} x {nd2})", nq2 * nd2, t2, peak_mib=round(peak2))
            lines.append(f"| torch CUDA, {nq2} x {nd2} | {t2:.2f} s | "
                         f"{nq2 * nd2 / t2:,.0f} | peak {peak2:.0f} MiB |")
            full = 27592 ** 2 / (nq2 * nd2 / t2)
            lines.append("")
            lines.append(f"Projected full Nordland (27,592 x 27,592) on this GPU: "
                         f"{full / 60:.1f} min.")
    else:
        lines.append("| torch CUDA | no GPU available in this run | | |")
    print("\n--- paste into benches/README.md ('GPU/torch scoring path') ---")
    print("\n".join(lines))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
