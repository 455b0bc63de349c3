"""Benchmarks of ganloc's SeqSLAM and network-flow cores against NumPy peers, plus the
real-data F1 of the sequence baselines on Nordland summer vs winter.

    python benches/bench_seqslam.py            # everything (a few minutes on 2 cores)
    python benches/bench_seqslam.py --skip-f1  # speed only
    python benches/bench_seqslam.py --json out.json

Speed peers, run in the same process on the same matrices:

* ``numpy_plain``: the plain NumPy transcription of OpenSeqSLAM's ``findSingleMatch.m``
  (tests/seqslam_reference.py ``find_single_match``, the tests' reference), one query at a
  time; timed on ~140 evenly spaced queries and scaled to all of them.

* ``numpy_vectorised``: the OpenSeqSLAM search written as whole-matrix NumPy (tests/
  seqslam_reference.py ``search_vectorised``): for each velocity, ds + 1 in-place shifted adds
  of the (Q, D) matrix, one in-place minimum, then the vectorised argmin / ratio. No Python
  loop over queries; float32.
* ``numpy_trie``: the same whole-matrix NumPy, but evaluating the shared-prefix trie with
  diagonal blocks that the Rust kernel uses (19 instead of 60 passes for ds 10 and five
  velocities): the strongest NumPy formulation we know.

Medians over ``--repeat`` runs (wall clock, ``time.perf_counter``). The machine is shared,
so absolute numbers move; ratios are taken within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))

import ganloc  # noqa: E402
import seqslam_reference as ref  # noqa: E402
from ganloc.evaluation import flow as fl  # noqa: E402
from ganloc.evaluation import metrics  # noqa: E402
from ganloc.evaluation import seqslam as ss  # noqa: E402


def timed(f: Callable[[], Any], repeat: int) -> tuple[float, Any]:
    ts, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = f()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


# ------------------------------------------------------------------ NumPy trie peer


def _trie_terms(offs: np.ndarray, length: int, max_level: int = 2):  # type: ignore[no-untyped-def]
    """The trie of offset sequences as nested (terms, children) with diagonal-block terms
    (level, k, o) -- the same decomposition as rust/src/seqslam.rs ``Program``."""
    def build(prefix_rows: list[int], k: int):  # type: ignore[no-untyped-def]
        chain = [(k, int(offs[prefix_rows[0], k]))]
        rows = prefix_rows
        while True:
            nk = chain[-1][0] + 1
            if nk >= length:
                children = []
                break
            groups: dict[int, list[int]] = {}
            for r in rows:
                groups.setdefault(int(offs[r, nk]), []).append(r)
            if len(groups) == 1:
                chain.append((nk, next(iter(groups))))
                continue
            children = [build(g, nk) for g in groups.values()]
            break
        terms, i = [], 0
        while i < len(chain):
            j = i
            while j + 1 < len(chain) and chain[j + 1][1] == chain[j][1] + 1:
                j += 1
            start, m = i, j - i + 1
            while m > 0:
                lvl = min(int(np.log2(m)), max_level)
                terms.append((lvl, chain[start][0], chain[start][1]))
                start += 1 << lvl
                m -= 1 << lvl
            i = j + 1
        return terms, children
    return build(list(range(len(offs))), 0)


def search_numpy_trie(dd: np.ndarray, ds: int, velocities: np.ndarray, r_window: int):  # type: ignore[no-untyped-def]
    """Interior-query centred search, whole-matrix NumPy on the trie with diagonal blocks."""
    q, d = dd.shape
    off = np.floor(np.arange(ds + 1)[None, :] * velocities[:, None]).astype(np.int64)
    halo = int(off.max()) + 1
    g = [np.full((q, d + halo), np.inf, np.float32)]
    g[0][:, :d] = dd
    for i in (1, 2):
        h = 1 << (i - 1)
        nxt = np.full_like(g[0], np.inf)
        np.add(g[i - 1][:q - h, :-h], g[i - 1][h:, h:], out=nxt[:q - h, :-h])
        g.append(nxt)
    nv = q - ds

    def term(t):  # type: ignore[no-untyped-def]
        lvl, k, o = t
        return g[lvl][k:k + nv, o:o + d]

    def ev(node):  # type: ignore[no-untyped-def]
        terms, children = node
        if children:
            acc = ev(children[0])
            for c in children[1:]:
                np.minimum(acc, ev(c), out=acc)
            rest = terms
        else:
            acc = term(terms[0]).copy()
            rest = terms[1:]
        for t in rest:
            np.add(acc, term(t), out=acc)
        return acc

    score = ev(_trie_terms(off, ds + 1))
    best_start = np.argmin(score, axis=1)
    best = score[np.arange(nv), best_start]
    outside = np.abs(np.arange(d)[None, :] - best_start[:, None]) > r_window // 2
    second = np.where(outside, score, np.inf).min(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isinf(second), 0.0, best / second)
    return best_start + ds // 2, best, ratio


# ------------------------------------------------------------------ speed


def bench_speed(args: argparse.Namespace) -> dict[str, Any]:
    rng = np.random.default_rng(0)
    n = args.n
    res: dict[str, Any] = {"n": n, "threads": ganloc._core.default_threads()}
    dd = ss.enhance_contrast(rng.random((n, n), dtype=np.float32), 10)
    vel = np.array(ss.seqslam_velocities(10, 0.8, 1.2))
    t_rust, m = timed(lambda: ss.seqslam_search(dd, ds=10, border="skip"), args.repeat)
    t_np, r_np = timed(lambda: ref.search_vectorised(dd, 10, vel, 10), max(1, args.repeat // 3))
    t_tr, r_tr = timed(lambda: search_numpy_trie(dd, 10, vel, 10), max(1, args.repeat // 3))
    sl = slice(5, n - 5)
    agree = float(np.mean(m.best_index[sl] == r_np[0]))
    agree_tr = float(np.mean(m.best_index[sl] == r_tr[0]))
    res["search"] = {"rust_s": t_rust, "numpy_vectorised_s": t_np, "numpy_trie_s": t_tr,
                     "speedup_vs_vectorised": t_np / t_rust, "speedup_vs_trie": t_tr / t_rust,
                     "best_index_agreement_vectorised": agree,
                     "best_index_agreement_trie": agree_tr}
    print(f"search {n}x{n} ds10 v5: rust {t_rust * 1e3:.1f} ms | numpy vectorised "
          f"{t_np * 1e3:.0f} ms ({t_np / t_rust:.0f}x) | numpy trie {t_tr * 1e3:.0f} ms "
          f"({t_tr / t_rust:.0f}x) | agreement {agree:.4f}/{agree_tr:.4f}", flush=True)
    t1, _ = timed(lambda: ss.seqslam_search(dd, ds=10, border="skip", threads=1), args.repeat)
    res["search"]["rust_1thread_s"] = t1
    # On a shared VM the second core is sometimes unavailable for a whole call: a 2-thread
    # speedup near 1 flags such a run (its 2-thread ratios are then about halved).
    res["search"]["two_thread_speedup"] = t1 / t_rust
    print(f"  rust 1 thread {t1 * 1e3:.1f} ms (2-thread speedup {t1 / t_rust:.2f}x)", flush=True)
    # The plain transcription of findSingleMatch.m (tests/seqslam_reference.py, the issue's
    # reference): one query at a time, timed on about 140 evenly spaced interior queries and
    # scaled to all of them (its cost is the same for every query). Its matches are checked.
    interior = np.arange(5, n - 5)
    sample = interior[:: max(1, len(interior) // 140)]
    t0 = time.perf_counter()
    plain = [ref.find_single_match(dd.T, int(qq), 10, 0.8, 1.2, 10) for qq in sample]
    t_plain = (time.perf_counter() - t0) * len(interior) / len(sample)
    agree_plain = float(np.mean([int(pm[0]) == m.best_index[qq] for pm, qq in zip(plain, sample)]))
    res["search"].update({"numpy_plain_projected_s": t_plain, "speedup_vs_plain": t_plain / t_rust,
                          "plain_sampled_queries": int(len(sample)),
                          "best_index_agreement_plain": agree_plain})
    print(f"  numpy plain transcription (projected from {len(sample)} queries) {t_plain:.1f} s "
          f"({t_plain / t_rust:.0f}x) | agreement {agree_plain:.4f}", flush=True)

    # Projection to 27,592 x 27,592: time Q = n_proj queries against D = 27,592, scale by Q.
    big_d, nq_p = 27592, args.proj_queries
    ddb = rng.random((nq_p, big_d), dtype=np.float32)
    t_big, _ = timed(lambda: ss.seqslam_search(ddb, ds=10, border="skip"), max(1, args.repeat // 2))
    res["projection_27592"] = {"measured_queries": nq_p, "measured_s": t_big,
                               "projected_s": t_big * big_d / nq_p}
    print(f"search {nq_p}x{big_d}: {t_big:.2f} s -> projected 27592x27592 "
          f"{t_big * big_d / nq_p:.1f} s", flush=True)

    raw = rng.random((n, n), dtype=np.float32)
    t_enh, _ = timed(lambda: ss.enhance_contrast(raw, 10), max(1, args.repeat // 2))
    res["enhance_s"] = t_enh
    print(f"enhance {n}x{n} R=10: {t_enh * 1e3:.0f} ms", flush=True)

    imgs = rng.integers(0, 256, (n, 32, 64), dtype=np.uint8)
    pn = ss.patch_normalize(imgs)
    t_sad, _ = timed(lambda: ss.sad_matrix(pn, pn), 1)
    sub = 300
    a64 = pn[:sub].reshape(sub, -1).astype(np.int16)
    t0 = time.perf_counter()
    for i in range(sub):
        np.abs(a64 - a64[i]).sum(axis=1)
    t_sad_np = (time.perf_counter() - t0) * (n / sub) ** 2
    res["sad"] = {"rust_s": t_sad, "numpy_projected_s": t_sad_np}
    print(f"sad {n}x{n} 64x32 u8: rust {t_sad:.2f} s | numpy (projected from {sub}x{sub}) "
          f"{t_sad_np:.1f} s", flush=True)

    # Flow: the exact DP on a 3,576 x 3,576 cost matrix, K = 5; and the whole HOG pipeline.
    sim = rng.random((n, n), dtype=np.float32)
    cost = fl.similarity_to_cost(sim)
    t_flow, _ = timed(lambda: fl.flow_match(cost, fan_out=5, hidden_cost=4.0), args.repeat)
    t_auto, _ = timed(lambda: fl.estimate_hidden_cost(cost), 1)
    t_pipe, _ = timed(lambda: fl.flow_baseline(imgs, imgs, fan_out=5), 1)
    t_hog, _ = timed(lambda: fl.hog_descriptors(imgs), 1)
    res["flow"] = {"dp_s": t_flow, "estimate_w_s": t_auto, "pipeline_s": t_pipe, "hog_s": t_hog}
    print(f"flow {n}x{n} K=5: DP {t_flow * 1e3:.0f} ms | W estimate {t_auto * 1e3:.0f} ms | "
          f"HOG of {n} images {t_hog:.2f} s | whole HOG pipeline {t_pipe:.2f} s", flush=True)
    return res


# ------------------------------------------------------------------ real data


def load_season(root: Path, season: str) -> tuple[list[str], np.ndarray]:
    import cv2

    names = sorted(p.name for p in (root / season).glob("images-*.png"))
    imgs = np.stack([cv2.imread(str(root / season / nm), cv2.IMREAD_GRAYSCALE) for nm in names])
    return names, imgs


def bench_f1(args: argparse.Namespace) -> dict[str, Any]:
    root = Path(args.nordland)
    if not (root / "summer").is_dir():
        print(f"no Nordland frames at {root}; skipping F1")
        return {}
    ns, summer = load_season(root, "summer")
    nw, winter = load_season(root, "winter")
    assert ns == nw, "summer and winter frame names differ"
    keep = (summer.mean(axis=(1, 2)) >= 5) & (winter.mean(axis=(1, 2)) >= 5)
    db, q = summer[keep], winter[keep]
    n = len(db)
    out: dict[str, Any] = {"frames": len(ns), "kept": int(n), "dark_filtered": int((~keep).sum()),
                           "protocol": "single", "tolerances": args.tolerances}
    print(f"Nordland 64x32: {len(ns)} frames, {int((~keep).sum())} dark (mean < 5 in either "
          f"season) removed, {n} pairs; database = summer, queries = winter", flush=True)
    methods: dict[str, Callable[[Any], Any]] = {}
    t0 = time.perf_counter()
    m_oss = ss.seqslam(q, db, "openseqslam")
    m_oss_skip = ss.seqslam(q, db, "openseqslam", border="skip")
    m_oss2 = ss.seqslam(q, db, "openseqslam2")
    t_ss = time.perf_counter() - t0
    t0 = time.perf_counter()
    m_flow = fl.flow_baseline(q, db, fan_out=5)
    t_fl = time.perf_counter() - t0
    qf, dbf = q.astype(np.float32) / 255, db.astype(np.float32) / 255
    t0 = time.perf_counter()
    S = ganloc.score_matrix(qf, dbf)
    t_ssim = time.perf_counter() - t0
    # Sequence scoring on top of the SSIM matrix (difference = 1 - SSIM).
    m_ssim_seq = ss.seqslam_search(ss.enhance_contrast(1.0 - S, 10), ds=10)
    methods = {
        "SeqSLAM openseqslam (ratio, truncated borders)": lambda gt: m_oss.evaluate(gt),
        "SeqSLAM openseqslam (ratio, borders skipped = no match)":
            lambda gt: m_oss_skip.evaluate(gt),
        "SeqSLAM openseqslam2 (ratio)": lambda gt: m_oss2.evaluate(gt),
        "HOG + network flow K=5, W auto (hidden = no match)": lambda gt: m_flow.evaluate(gt),
        "HOG + network flow K=5, W auto (hidden swept)":
            lambda gt: m_flow.evaluate(gt, hidden="sweep"),
        "raw-pixel SSIM (score matrix)": lambda gt: metrics.evaluate(S, gt),
        "raw-pixel SSIM + SeqSLAM search (ratio)": lambda gt: m_ssim_seq.evaluate(gt),
    }
    out["timing_s"] = {"seqslam_three_variants": t_ss, "flow_pipeline": t_fl, "ssim_matrix": t_ssim}
    out["flow_hidden_cost"] = m_flow.hidden_cost
    out["flow_hidden_fraction"] = float(1 - m_flow.matched.mean())
    out["results"] = {}
    for tol in args.tolerances:
        gt = metrics.gt_from_tolerance(n, n, tol)
        for name, f in methods.items():
            r = f(gt)
            out["results"].setdefault(name, {})[f"tol{tol}"] = {
                "max_f1": r.max_f1, "auc_pr": r.auc_pr, "recall@1": r.recall_at_k.get(1),
                "recall_at_100_precision": r.recall_at_100_precision}
            print(f"  tol {tol}: {name:58s} F1 {r.max_f1:.3f}  AUC {r.auc_pr:.3f}  "
                  f"R@1 {r.recall_at_k.get(1, float('nan')):.3f}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=3576)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--proj-queries", type=int, default=1000)
    ap.add_argument("--nordland", default=os.environ.get(
        "GANLOC_NORDLAND_64X32", str(HERE.parent.parent / "shared" / "data" / "nordland-64x32")))
    ap.add_argument("--tolerances", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-f1", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    res: dict[str, Any] = {"cpu_count": os.cpu_count(), "load_average": os.getloadavg()}
    if not args.skip_speed:
        res["speed"] = bench_speed(args)
    if not args.skip_f1:
        res["f1"] = bench_f1(args)
    res["load_average_end"] = os.getloadavg()
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
