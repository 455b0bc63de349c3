"""Benchmark of the synthetic route generator and of its appearance change.

1. Generation: ``generate_synthetic_route`` at the budget size (default 400 frames x 6
   conditions at 256x256, 2 worker processes) — wall time, CPU time of the workers, images/s,
   and the machine's load average (the machine is shared, so wall time depends on it).
2. Per-frame render cost per condition (median of single-process renders, CPU ms).
3. Appearance change: raw-pixel SSIM (``ganloc.score_matrix``, 64x64 grayscale, Gaussian
   window, ``normalize=False``) between the same places
   * within a condition: the generated traversal vs a second traversal of the same condition
     (another jitter, rendered in memory, ``run=1``),
   * across conditions: every pair of generated conditions,
   as the mean of the diagonal (same place) and, through the metrics core, max F1
   ("single" protocol) and recall@1 with the route's tolerance (2 frames).
4. A sample grid PNG (conditions x places) in ``--out``.

Run: ``python benches/bench_synthetic.py [--frames 400] [--size 256] [--workers 2]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import time
from itertools import combinations
from pathlib import Path

import cv2
import ganloc
import numpy as np
from ganloc.data import SyntheticScene, generate_synthetic_route
from ganloc.data.synthetic import SYNTHETIC_CONDITIONS
from ganloc.evaluation.metrics import evaluate, gt_from_route


def _gray64(imgs: np.ndarray) -> np.ndarray:
    return np.stack([cv2.resize(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY), (64, 64),
                                interpolation=cv2.INTER_AREA) for im in imgs]).astype(
        np.float32) / 255.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=400)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--conditions", nargs="+",
                    default=["summer", "fall", "winter", "spring", "rain", "fog"])
    ap.add_argument("--within", nargs="+", default=["summer", "winter"],
                    help="conditions whose second traversal is rendered for the within score")
    ap.add_argument("--out", type=Path, default=Path("/tmp/ganloc_bench_synthetic"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    route_dir = args.out / "route"
    if route_dir.exists():
        shutil.rmtree(route_dir)
    res: dict[str, object] = {"machine": {"cpus": os.cpu_count(),
                                          "loadavg_before": os.getloadavg()}}

    # 1. generation at the budget size
    ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s0 = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    route = generate_synthetic_route(route_dir, n_frames=args.frames, size=args.size,
                                     conditions=args.conditions, seed=args.seed,
                                     workers=args.workers, progress=False)
    wall = time.perf_counter() - t0
    ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    s1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime + ru1.ru_stime - ru0.ru_utime - ru0.ru_stime
           + s1.ru_utime + s1.ru_stime - s0.ru_utime - s0.ru_stime)
    n_img = args.frames * len(args.conditions)
    res["generation"] = {"frames": args.frames, "conditions": args.conditions, "size": args.size,
                         "workers": args.workers, "wall_s": round(wall, 2),
                         "cpu_s": round(cpu, 2), "images_per_s": round(n_img / wall, 1),
                         "cpu_ms_per_image": round(1000 * cpu / n_img, 2),
                         "loadavg_after": os.getloadavg()}
    print(json.dumps(res["generation"]))

    # 2. per-frame render cost, one process
    scene = SyntheticScene(args.seed, args.frames * 2.0, 2.0)
    per = {}
    for c in SYNTHETIC_CONDITIONS + ("dusk",):
        poses = scene.traversal(args.frames, c)
        ts = []
        for i in range(0, args.frames, max(1, args.frames // 15)):
            t = time.process_time()
            scene.render(poses[i], c, args.size, i)
            ts.append(1000 * (time.process_time() - t))
        per[c] = round(statistics.median(ts), 2)
    res["render_cpu_ms_median"] = per
    print("render ms:", per)

    # 3. SSIM within vs across conditions
    maps = {c: _gray64(route.load_images(c)) for c in route.conditions}
    scores: dict[str, dict[str, float]] = {}

    def score(name: str, q: np.ndarray, d: np.ndarray) -> None:
        s = ganloc.score_matrix(q, d, normalize=False)
        ev = evaluate(s, gt_from_route(route, route.conditions[0], route.conditions[0]), ks=(1,))
        scores[name] = {"same_place_ssim": round(float(np.diag(s).mean()), 4),
                        "max_f1": round(ev.max_f1, 4), "recall_at_1": round(ev.recall_at_k[1], 4)}

    for c in args.within:
        poses = scene.traversal(args.frames, c, 1.0, run=1)
        imgs = np.stack([scene.render(p, c, args.size, noise_seed=10_000 + i)
                         for i, p in enumerate(poses)])
        score(f"within:{c}", _gray64(imgs), maps[c])
    for a, b in combinations(route.conditions, 2):
        score(f"{b}->{a}", maps[b], maps[a])
    res["ssim"] = scores
    within = [v["same_place_ssim"] for k, v in scores.items() if k.startswith("within")]
    across = [v["same_place_ssim"] for k, v in scores.items() if not k.startswith("within")]
    res["ssim_summary"] = {"within_mean": round(float(np.mean(within)), 4),
                           "across_mean": round(float(np.mean(across)), 4),
                           "across_min": round(float(np.min(across)), 4),
                           "across_max": round(float(np.max(across)), 4)}
    for k, v in scores.items():
        print(f"{k:>16s}  SSIM {v['same_place_ssim']:.3f}  F1 {v['max_f1']:.3f}  "
              f"R@1 {v['recall_at_1']:.3f}")
    print("summary:", res["ssim_summary"])

    # 4. sample grid
    idx = np.linspace(0, args.frames - 1, 6).astype(int)
    rows = [np.concatenate([route.load_image(c, int(i)) for i in idx], 1) for c in route.conditions]
    grid = np.concatenate(rows, 0)
    cv2.imwrite(str(args.out / "synthetic_grid.png"), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR))
    (args.out / "bench_synthetic.json").write_text(json.dumps(res, indent=2))
    print("wrote", args.out / "synthetic_grid.png", args.out / "bench_synthetic.json")


if __name__ == "__main__":
    main()
