"""Localization against a map on the demo route: accuracy, the stream, speed.

    python benches/bench_localize.py [--out benches/results/localize.json] [--frames 200]

1. Renders the demo's synthetic route (seed 0, 200 frames, 128 x 128, jitter 1; the
   conditions summer, rain, fog, night) with depth, builds a map of summer with the
   generator bundled with ganloc and its read-out, and localizes every rain / fog / night
   frame: "Ours + PnP" (the default localizer), "Retrieval (ours) + interpolation"
   (no verification) and top-1 retrieval. Mean and median errors, the fractions within
   (0.25 m, 2°), (0.5 m, 5°), (5 m, 10°), and how the poses were obtained.
2. Held-out places: a map of summer without every 5th frame (the pose stage's hold-out),
   the held-out frames localized from their neighbours.
3. The causal stream (``Localizer.stream``) against SeqSLAM and "ours + SeqSLAM" (both with
   OpenSeqSLAM's centred window, as the place-recognition table runs them): correct places
   (match within the route's tolerance of 2 frames); and what the causal window costs.
4. Speed: one query against a 10,000-image map (the summer map tiled 50 times, noise added
   to the tiles' fused maps so they are not identical), retrieval + top-5 verification,
   the CNN timed separately; ``Map.build`` of 1,000 rendered frames, CNN time separately.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT))


def errors(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    from ganloc.evaluation.pose import evaluate_poses

    e = evaluate_poses(pred, gt)
    t, r = e.translation, e.rotation
    out = {k: float(v) for k, v in e.summary().items()}
    for tt, rr in ((0.25, 2), (0.5, 5), (5.0, 10)):
        out[f"within_{tt}m_{rr}deg"] = float(np.mean((t <= tt) & (r <= rr)))
    return out


def localize_all(loc, images, gt):
    t0 = time.perf_counter()
    res = loc.localize(images)
    dt = time.perf_counter() - t0
    pred = np.stack([r.pose for r in res])
    out = errors(pred, gt)
    half = len(images) // 2   # frames 0 .. half-1 chose min_inliers; the rest never chose
    out["test_stretch"] = errors(pred[half:], gt[half:])
    from ganloc.localization.localizer import method_counts

    out["methods"] = method_counts(res)
    out["refined"] = out["methods"].pop("refined")
    out["seconds_per_query_with_cnn"] = dt / len(images)
    out["median_inliers"] = float(np.median([r.inliers for r in res]))
    return out, res


def correct(places, tol=2):
    p = np.asarray(places)
    return int(np.sum(np.abs(p - np.arange(len(p))) <= tol))


def tiled_map(src, out: Path, copies: int, seed: int = 0):
    """A map of ``copies`` x the source map's images (fused maps jittered), for timing."""
    from ganloc.localization.map import MAP_FORMAT, _describe_files, coarse_vectors

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True)
    n = len(src)
    fused = np.lib.format.open_memmap(out / "fused.npy", "w+", np.float32,
                                      (n * copies, *src.fused.shape[1:]))
    for c in range(copies):
        f = np.asarray(src.fused, np.float32)
        noise = rng.normal(0, 0.02 * float(f.std()), f.shape).astype(np.float32) if c else 0
        fused[c * n:(c + 1) * n] = f + noise
    fused.flush()
    np.save(out / "coarse.npy", coarse_vectors(np.asarray(fused)))
    if src.prepared is not None:  # prepared rows of the jittered maps, chunk by chunk
        from ganloc.localization import FusedFeatures

        prep = np.lib.format.open_memmap(out / "prepared.npy", "w+", np.uint32,
                                         (n * copies, *src.prepared.shape[1:]))
        for a in range(0, n * copies, 500):
            prep[a:a + 500] = FusedFeatures.prepare(np.asarray(fused[a:a + 500]))
        prep.flush()
        del prep
    del fused
    poses = np.concatenate([np.asarray(src.poses) + [[1000.0 * c, 0, 0, 0, 0, 0, 0]]
                            for c in range(copies)])
    np.save(out / "poses.npy", poses)
    np.save(out / "sequence.npy", np.concatenate([np.asarray(src.sequence)] * copies))
    counts = np.diff(src.kp_offsets)
    np.save(out / "kp_offsets.npy", np.concatenate([[0], np.cumsum(np.tile(counts, copies))]))
    for name in ("kp_uv", "kp_desc"):
        np.save(out / f"{name}.npy", np.concatenate([np.asarray(getattr(src, name))] * copies))
    np.save(out / "kp_xyz.npy", np.concatenate([np.asarray(src.kp_xyz) + [1000.0 * c, 0, 0]
                                                for c in range(copies)]))
    (out / "names.json").write_text(json.dumps([f"{c}/{nm}" for c in range(copies)
                                                for nm in src.names]))
    man = dict(src.manifest)
    man.update(format=MAP_FORMAT, n_images=n * copies)
    man["files"] = _describe_files(out)
    (out / "manifest.json").write_text(json.dumps(man))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "localize.json")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--work", type=Path, default=None, help="keep the route here")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument("--skip-stream", action="store_true")
    ap.add_argument("--parts", default="accuracy,held_out,stream,speed",
                    help="comma-separated parts to run; results merge into --out")
    args = ap.parse_args()

    from ganloc.data import generate_synthetic_route, load_folder
    from ganloc.evaluation.seqslam import seqslam, seqslam_on_difference
    from ganloc.localization import FusedFeatures, Localizer, Map

    work = args.work or Path(tempfile.mkdtemp(prefix="bench-localize-"))
    route_dir = work / "route"
    t0 = time.perf_counter()
    if (route_dir / "route.json").is_file():
        route = load_folder(route_dir)
    else:
        route = generate_synthetic_route(route_dir, n_frames=args.frames, size=128,
                                         conditions=["summer", "rain", "fog", "night"],
                                         seed=0, jitter=1.0)
    parts = set(args.parts.split(","))
    if args.skip_stream:
        parts.discard("stream")
    if args.skip_speed:
        parts.discard("speed")
    results: dict = json.loads(args.out.read_text()) if args.out.is_file() else {}
    results.update({"route": route.describe(), "cpu": os.cpu_count()})

    def save() -> None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))

    feats = FusedFeatures.bundled(device="cpu")
    t0 = time.perf_counter()
    if (work / "summer.map").is_dir():
        m = Map.load(work / "summer.map")
    else:
        m = Map.build(route, "summer", feats, out=work / "summer.map", progress=False)
        results["map_build_seconds"] = time.perf_counter() - t0
    results["map_keypoints"] = int(m.kp_offsets[-1]) if m.has_keypoints else 0
    variants = {"Ours + PnP + refinement": dict(), "Ours + PnP": dict(refine=False),
                "Retrieval (ours) + interpolation + refinement": dict(verify=False),
                "Retrieval (ours) + interpolation": dict(verify=False, refine=False),
                "Retrieval (ours), top-1": dict(verify=False, top_k=1, refine=False)}
    locs = {k: Localizer(m, feats, **v) for k, v in variants.items()}
    for c in ("rain", "fog", "night") if "accuracy" in parts else ():
        imgs = route.load_images(c)
        gt = route.poses(c)
        per = {}
        for name, loc in locs.items():
            per[name], _ = localize_all(loc, imgs, gt)
            print(f"{c:6s} {name:34s} median {per[name]['median_translation_m']:.3f} m "
                  f"{per[name]['median_rotation_deg']:.2f} deg, mean "
                  f"{per[name]['mean_translation_m']:.2f} m {per[name]['mean_rotation_deg']:.2f}"
                  f" deg, {per[name]['methods']}", flush=True)
        results.setdefault("conditions", {})[c] = per
        save()

    # held-out places: every 5th summer frame left out of the map
    n = route.n_images("summer")
    held = np.arange(2, n, 5)
    if "held_out" not in parts:
        held = held[:0]
    keep = np.setdiff1d(np.arange(n), held)
    mh = Map.build(route, "summer", feats, indices=keep, progress=False) if held.size else None
    ho = {}
    for name, kw in variants.items() if held.size else ():
        ho[name], _ = localize_all(Localizer(mh, feats, **kw),
                                   route.load_images("summer", held), route.poses("summer")[held])
        print(f"held-out {name:34s} median {ho[name]['median_translation_m']:.3f} m, mean "
              f"{ho[name]['mean_translation_m']:.2f} m, {ho[name]['methods']}", flush=True)
    if ho:
        results["held_out_summer"] = ho
        save()

    # the causal stream vs SeqSLAM and ours + SeqSLAM (centred, offline)
    from ganloc.pipeline.dataset import gray

    stream: dict = {}
    db_gray = gray(route.load_images("summer"), (32, 64))
    for c in ("rain", "fog", "night") if "stream" in parts else ():
        imgs = route.load_images(c)
        row: dict = {}
        s_ours = feats.score(feats.extract(imgs), np.asarray(m.fused))
        row["seqslam (centred)"] = correct(seqslam(gray(imgs, (32, 64)), db_gray,
                                                   "openseqslam").best_index)
        row["ours_seqslam (centred)"] = correct(seqslam_on_difference(
            1.0 - s_ours, "openseqslam").best_index)
        row["ours_seqslam (causal)"] = correct(seqslam_on_difference(
            1.0 - s_ours, "openseqslam", window="causal").best_index)
        row["seqslam (causal)"] = correct(seqslam(gray(imgs, (32, 64)), db_gray, "openseqslam",
                                                  window="causal").best_index)
        row["ours single-frame top-1"] = correct(s_ours.argmax(1))
        for pw in (0.0, 0.5, 1.0):
            # places only: verification rarely changes a place; the default also gives poses
            loc = locs["Ours + PnP + refinement" if pw == 0.5
                       else "Retrieval (ours) + interpolation"]
            t0 = time.perf_counter()
            res = loc.stream(pixel_weight=pw).run(imgs)
            dt = time.perf_counter() - t0
            label = f"stream (causal), pixel_weight {pw}" + (" (default)" if pw == 0.5 else "")
            row[label] = correct([r.place for r in res])
            if pw == 0.5:
                pred = np.stack([r.pose for r in res])
                row["stream pose"] = errors(pred, route.poses(c))
                row["stream seconds per frame with cnn"] = dt / len(imgs)
        row["n"] = len(imgs)
        stream[c] = row
        print(c, {k: v for k, v in row.items() if not isinstance(v, dict)}, flush=True)
        results["stream"] = stream
        save()

    if "speed" in parts:
        results["speed"] = speed(m, feats, route, work)
        save()
    print(args.out)
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


def speed(m, feats, route, work: Path) -> dict:
    from ganloc.data import generate_synthetic_route
    from ganloc.localization import Localizer, Map

    out: dict = {}
    big_dir = work / "big.map"
    if big_dir.exists():
        shutil.rmtree(big_dir)
    tiled_map(m, big_dir, 50)
    big = Map.load(big_dir, verify=False)
    loc = Localizer(big, feats, top_k=5)
    imgs = route.load_images("rain")[::4][:50]
    t_cnn, t_ret, t_ver, t_sift = [], [], [], []
    for im in imgs:
        t0 = time.perf_counter()
        f = feats.extract(im[None])
        t1 = time.perf_counter()
        idx, sc = loc.retrieve(f)
        t2 = time.perf_counter()
        loc._resolve(None, im, idx[0], sc[0])
        t3 = time.perf_counter()
        loc._lf.detect(im)            # the query's SIFT, part of _resolve: reported apart
        t4 = time.perf_counter()
        t_cnn.append(t1 - t0)
        t_ret.append(t2 - t1)
        t_sift.append(t4 - t3)
        t_ver.append(t3 - t2 - (t4 - t3))
    # the peer in the same run: the same map scored from its fused maps (no prepared rows)
    plain = Map.load(big_dir, verify=False)
    plain.prepared = None
    loc_plain = Localizer(plain, feats, top_k=5)
    t_plain = []
    for im in imgs:
        f = feats.extract(im[None])
        t0 = time.perf_counter()
        idx_p, _ = loc_plain.retrieve(f)
        t_plain.append(time.perf_counter() - t0)
        assert np.array_equal(idx_p, loc.retrieve(f)[0])  # the same candidates
    tot = np.add(t_ret, t_ver)   # retrieval + matching + PnP (no feature extraction)
    out["query_vs_10000"] = {"n_map": len(big), "median_ms_retrieval_plus_verification":
                             1e3 * float(np.median(tot)),
                             "median_ms_retrieval": 1e3 * float(np.median(t_ret)),
                             "median_ms_retrieval_unprepared": 1e3 * float(np.median(t_plain)),
                             "median_ms_verification_top5": 1e3 * float(np.median(t_ver)),
                             "median_ms_cnn": 1e3 * float(np.median(t_cnn)),
                             "median_ms_query_sift": 1e3 * float(np.median(t_sift))}
    print("10,000-image map:", out["query_vs_10000"], flush=True)
    r1k = generate_synthetic_route(work / "route1k", n_frames=1000, size=128, overwrite=True,
                                   conditions=["summer"], seed=1, progress=False)
    t0 = time.perf_counter()
    Map.build(r1k, "summer", feats, out=work / "1k.map", overwrite=True, progress=False)
    total = time.perf_counter() - t0
    t0 = time.perf_counter()
    for a in range(0, 1000, 64):
        feats.extract(r1k.load_images("summer", np.arange(a, min(1000, a + 64))))
    cnn = time.perf_counter() - t0
    out["map_build_1000"] = {"seconds_total": total, "seconds_cnn_alone": cnn,
                             "seconds_without_cnn": total - cnn}
    print("map build of 1,000 images:", out["map_build_1000"], flush=True)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
