"""Benchmark: ganloc.score_matrix against the strongest PyTorch formulation and scikit-image.

Run: ``python benches/bench_score_matrix.py [--quick]``. Prints medians and ratios, all
measured in the same process on the same inputs (random 64 x 64 float32 maps).

Peers:
* ``torch``: per-map statistics (min-max normalisation, local means, local variances)
  computed once per map; per pair only the cross term ``blur(a * b)``: the products of a
  chunk of queries with all database maps, blurred with the separable 11-tap Gaussian as
  two batched banded matmuls (``P @ Wh.T`` then ``Wv @ .``), then the SSIM formula and the
  mean. The same cross term done with two 1-D ``conv2d`` passes is measured too, and the
  faster of the two is the peer. float32, ``torch.set_num_threads(<all cores>)``.
* ``skimage``: ``structural_similarity`` in a Python loop (gaussian, sigma 1.5,
  population covariance), timed on a subset and extrapolated.
"""

from __future__ import annotations

import argparse
import os

import ganloc
import numpy as np
import torch
import torch.nn.functional as F
from _common import median_seconds


def gaussian_1d(sigma: float = 1.5, radius: int = 5) -> torch.Tensor:
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    w = torch.exp(-0.5 * x * x / sigma**2)
    return (w / w.sum()).float()


class TorchSSIM:
    """Peer: SSIM score matrix in PyTorch with per-map statistics computed once."""

    def __init__(self, h: int, w: int, mode: str = "gemm", chunk: int = 4):
        k = gaussian_1d()
        self.k = k
        self.win = len(k)
        self.mode = mode
        self.chunk = chunk
        ho, wo = h - self.win + 1, w - self.win + 1
        wv = torch.zeros(ho, h)
        for i in range(ho):
            wv[i, i:i + self.win] = k
        wh = torch.zeros(wo, w)
        for i in range(wo):
            wh[i, i:i + self.win] = k
        self.wv, self.whT = wv, wh.T.contiguous()
        self.c1, self.c2 = 0.01**2, 0.03**2

    def blur(self, x: torch.Tensor) -> torch.Tensor:  # (..., H, W) -> (..., Ho, Wo)
        if self.mode == "matmul":
            return self.wv @ (x @ self.whT)
        if self.mode == "gemm":
            # Two plain 2-D sgemms (the fastest layout for MKL/OpenBLAS): rows, then columns
            # after one transposing copy; the result is transposed back as a view.
            shp = x.shape
            h, w = shp[-2], shp[-1]
            y = x.reshape(-1, w) @ self.whT                            # (N*H, Wo)
            y = y.view(-1, h, self.whT.shape[1]).transpose(1, 2).contiguous()
            y = y.view(-1, h) @ self.wv.T                              # (N*Wo, Ho)
            y = y.view(-1, self.whT.shape[1], self.wv.shape[0]).transpose(1, 2)
            return y.reshape(*shp[:-2], self.wv.shape[0], self.whT.shape[1])
        shp = x.shape
        y = x.reshape(-1, 1, shp[-2], shp[-1])
        y = F.conv2d(y, self.k.view(1, 1, 1, -1))
        y = F.conv2d(y, self.k.view(1, 1, -1, 1))
        return y.reshape(*shp[:-2], y.shape[-2], y.shape[-1])

    def stats(self, x: torch.Tensor):
        lo = x.amin(dim=(1, 2), keepdim=True)
        hi = x.amax(dim=(1, 2), keepdim=True)
        x = torch.where(hi > lo, (x - lo) / (hi - lo).clamp_min(1e-30), torch.zeros_like(x))
        mu = self.blur(x)
        var = self.blur(x * x) - mu * mu
        return x, mu, var

    def __call__(self, q: np.ndarray, db: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            qx, qmu, qvar = self.stats(torch.from_numpy(q))
            dx, dmu, dvar = self.stats(torch.from_numpy(db))
            out = torch.empty(len(q), len(db))
            b1d = dmu * dmu + self.c1
            b2d = dvar + self.c2
            for s in range(0, len(q), self.chunk):
                e = min(s + self.chunk, len(q))
                prod = qx[s:e, None] * dx[None]                 # (c, D, H, W)
                cross = self.blur(prod)                          # (c, D, Ho, Wo)
                mumu = qmu[s:e, None] * dmu[None]
                num = (2 * mumu + self.c1) * (2 * (cross - mumu) + self.c2)
                den = (qmu[s:e, None] ** 2 + b1d[None]) * (qvar[s:e, None] + b2d[None])
                out[s:e] = (num / den).mean(dim=(2, 3))
            return out.numpy()


def skimage_matrix(q: np.ndarray, db: np.ndarray) -> np.ndarray:
    from skimage.metrics import structural_similarity

    def norm(x):
        x = x.astype(np.float64)
        return (x - x.min()) / (x.max() - x.min())

    return np.array([[structural_similarity(norm(a), norm(b), gaussian_weights=True, sigma=1.5,
                                            use_sample_covariance=False, data_range=1.0)
                      for b in db] for a in q])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repeats, no 2000 x 2000")
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    torch.set_num_threads(cores)
    rep = 3 if args.quick else 7
    rng = np.random.default_rng(0)
    q = rng.random((400, 64, 64), dtype=np.float32)
    db = rng.random((400, 64, 64), dtype=np.float32)

    print(f"ganloc {ganloc.__version__}, kernel {ganloc._core.simd_kernel()}, "
          f"{ganloc._core.default_threads()} threads; torch {torch.__version__} "
          f"({torch.get_num_threads()} threads)")
    ours = median_seconds(lambda: ganloc.score_matrix(q, db), rep)
    ours1 = median_seconds(lambda: ganloc.score_matrix(q, db, threads=1), max(1, rep // 2))
    peers = {}
    for mode in ("gemm", "matmul", "conv"):
        peer = TorchSSIM(64, 64, mode)
        sub = slice(0, 80)
        got = peer(q[sub], db)
        err = np.abs(got - ganloc.score_matrix(q[sub], db)).max()
        peers[mode] = (median_seconds(lambda p=peer: p(q, db), max(1, rep // 2)), err)
    best_mode = min(peers, key=lambda m: peers[m][0])
    t_peer = peers[best_mode][0]
    n_sk = 40
    t_sk = median_seconds(lambda: skimage_matrix(q[:2], db[:n_sk // 2]), 1) * (400 * 400) / n_sk

    print("\n400 x 400 maps of 64 x 64, gaussian window (median wall time)")
    print(f"  ganloc (all cores)        {ours:8.3f} s")
    print(f"  ganloc (threads=1)        {ours1:8.3f} s   ({ours1 / ours:.2f}x the all-core time)")
    for mode, (t, err) in peers.items():
        print(f"  torch peer ({mode:6s})      {t:8.3f} s   ({t / ours:5.1f}x slower; "
              f"max |diff| vs ganloc {err:.1e})")
    print(f"  scikit-image loop         {t_sk:8.1f} s   ({t_sk / ours:5.0f}x slower; "
          f"extrapolated from {n_sk} pairs)")
    print(f"  speed-up vs strongest torch peer ({best_mode}): {t_peer / ours:.1f}x")
    gflop = 400 * 400 * 180e3 / 1e9
    print(f"  ~{gflop:.0f} Gflop of minimal work -> {gflop / ours:.0f} Gflop/s")

    if not args.quick:
        big = rng.random((2000, 64, 64), dtype=np.float32)
        t_big = median_seconds(lambda: ganloc.score_matrix(big, big), 1)
        per_pair = t_big / 2000**2
        print("\n2000 x 2000: "
              f"{t_big:.2f} s ({per_pair * 1e9:.0f} ns per pair); "
              f"projected 27,592 x 27,592 (full Nordland): {per_pair * 27592**2 / 60:.1f} min")


if __name__ == "__main__":
    main()
