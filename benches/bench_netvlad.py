"""NetVLAD speed on this CPU: descriptor extraction images/s and matching 2,000 x 2,000.

Extraction: the paper's network (VGG16 to conv5_3, K = 64, PCA whitening to 4,096; random
weights - the speed does not depend on them) and the route-trained variant (``cpu-demo``
preset: small backbone at width 0.5, K = 16, 1,024-D), at 64 x 64, 128 x 128 and 256 x 256,
float32 and bfloat16 autocast of the backbone (``NetVLADModel(..., amp=True)``); medians
of timed repetitions after a warm-up, ``torch.get_num_threads()`` threads.

Matching: the (2,000, 2,000) cosine score matrix (``cosine_scores``) and the top-10 by
blocked products (``top_k``) of 4,096-D and 1,024-D descriptors.

Usage::

    python benches/bench_netvlad.py [--reps 3] [--out results.json]
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from _common import median_seconds
from ganloc.evaluation.retrieval import cosine_scores, top_k
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
from ganloc.training.netvlad import NetVLADTrainConfig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.manual_seed(0)
    nets = {"VGG16 + NetVLAD (K 64) + WPCA 4096": NetVLADModel(NetVLADSpec(whiten_dim=4096)),
            "route-trained (small, K 16)": NetVLADModel(
                NetVLADTrainConfig.from_preset("cpu-demo").spec())}
    res: dict = {"threads": torch.get_num_threads(), "extract": [], "match": []}
    with torch.no_grad():
        for name, m in nets.items():
            m.eval()
            for side in (64, 128, 256):
                n = {64: 16, 128: 8, 256: 4}[side] if "VGG" in name else 32
                x = torch.rand(n, 3, side, side)
                row = {"network": name, "size": side, "batch": n}
                for amp in (False, True):
                    s = median_seconds(lambda m=m, x=x, amp=amp: m(x, amp=amp), args.reps)
                    row["bf16" if amp else "fp32"] = n / s
                d32, d16 = m(x), m(x, amp=True)
                row["bf16_cosine_min"] = float((d32 * d16).sum(1).min())
                res["extract"].append(row)
                print(f"{name:38s} {side:4d} px: fp32 {row['fp32']:8.1f} img/s, bf16 "
                      f"{row['bf16']:8.1f} img/s (x{row['bf16'] / row['fp32']:.2f}; "
                      f"min cosine to fp32 {row['bf16_cosine_min']:.4f})", flush=True)
    rng = np.random.default_rng(0)
    for dim in (4096, 1024):
        q = rng.standard_normal((2000, dim)).astype(np.float32)
        db = rng.standard_normal((2000, dim)).astype(np.float32)
        q /= np.linalg.norm(q, axis=1, keepdims=True)
        db /= np.linalg.norm(db, axis=1, keepdims=True)
        s_full = median_seconds(lambda q=q, db=db: cosine_scores(q, db), args.reps)
        s_topk = median_seconds(lambda q=q, db=db: top_k(q, db, 10), args.reps)
        res["match"].append({"dim": dim, "cosine_scores_s": s_full, "top10_s": s_topk})
        print(f"2000 x 2000, {dim}-D: cosine score matrix {s_full * 1e3:.0f} ms, "
              f"top-10 {s_topk * 1e3:.0f} ms", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(res, f, indent=2)


if __name__ == "__main__":
    main()
