"""PoseNet benchmarks: CPU speed, and the synthetic-route localisation experiment.

Two sub-commands (results go to ``--out``, default ``/tmp/ganloc-bench-posenet``, never
into the repository):

``speed``
    Training iterations/s and inference images/s of PoseNet on CPU: the paper's network
    (GoogLeNet width 1, 256 x 256, aux heads, batch 75) and the ``cpu-demo`` network
    (width 1/8, 64 x 64, batch 32), for 1-channel fused maps and 3-channel RGB, plus the
    cost of the frozen conv3 feature extraction that "ours" runs once per image.
    Medians over timed repetitions after a warm-up.

``experiment``
    Table 3 on the embedded synthetic route (``ganloc.data.generate_synthetic_route``):
    a multi-condition CycleGAN (domain A = summer, fall, winter; B = spring, as in the
    paper's section III-A; unlabelled images only) is trained, then

    * PoseNet    - RGB, trained on summer poses;
    * PoseNet++  - RGB, trained on summer + fall + spring poses;
    * Ours       - conv3 fused maps of G_AB, trained on summer poses;
    * Ours++     - conv3 fused maps, trained on summer + fall + spring poses;
    * Ours (untrained G) - the same with a randomly initialised generator (control);

    tested on winter (no pose labels seen; unlabelled winter images were in CycleGAN's
    domain A, the paper's setting) and on night (never seen by anything). Writes
    ``results.json``, ``table.md`` and ``fig8_<condition>.png``.

Usage::

    python benches/bench_posenet.py speed
    python benches/bench_posenet.py experiment --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any, Callable

import ganloc
import numpy as np
import torch
from _common import median_seconds
from ganloc.evaluation.pose import PoseErrors, plot_trajectories, pose_table
from ganloc.models.posenet import PoseNet
from ganloc.training.posenet import (
    FeatureCache,
    PoseTrainConfig,
    fused_feature_fn,
)
from ganloc.training.posenet.compare import compare_on_route


def _train_step_fn(net: PoseNet, x: torch.Tensor) -> Callable[[], None]:
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    y = torch.zeros(x.shape[0], 7)
    y[:, 3] = 1.0
    net.train()

    def step() -> None:
        outs = net.forward_all(x)
        loss = sum(((o - y) ** 2).sum(1).sqrt().mean() for o in outs)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[union-attr]
        opt.step()

    return step


def cmd_speed(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    cases = [
        ("paper (GoogLeNet w=1, aux, 256x256)", dict(width=1.0, aux_heads=True, norm="lrn",
                                                     input_size=256), 75, 256,
         args.paper_reps),
        ("cpu-demo (w=1/8, 64x64)", dict(width=0.125, aux_heads=False, norm="lrn",
                                         input_size=64), 32, 64, args.demo_reps),
    ]
    for name, spec, batch, size, reps in cases:
        for cin in (1, 3):
            net = PoseNet(in_channels=cin, **spec)  # type: ignore[arg-type]
            x = torch.rand(batch, cin, size, size)
            t_train = median_seconds(_train_step_fn(net, x), reps)
            net.eval()
            xi = x[: min(batch, 32)]
            with torch.no_grad():
                t_inf = median_seconds(lambda net=net, xi=xi: net(xi), reps)
            rows.append({"network": name, "input": "fused (1 ch)" if cin == 1 else "RGB (3 ch)",
                         "params": net.num_parameters(), "batch": batch,
                         "train_it_per_s": 1.0 / t_train,
                         "train_img_per_s": batch / t_train,
                         "infer_img_per_s": xi.shape[0] / t_inf})
            print(f"{name:38s} {rows[-1]['input']:12s} params {rows[-1]['params']:>10,d}  "
                  f"train {rows[-1]['train_it_per_s']:8.3f} it/s (batch {batch}, "
                  f"{rows[-1]['train_img_per_s']:7.1f} img/s)  "
                  f"infer {rows[-1]['infer_img_per_s']:8.1f} img/s", flush=True)
    # The once-per-image cost of "ours": conv3 fused maps of G_AB.
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G

    fx_rows = []
    for gname, g, isize in [("paper G (ngf 64, 9 blocks), 256x256", define_G(), 256),
                            ("cpu G (ngf 16, 3 blocks), 64x64", define_G(ngf=16, n_blocks=3), 64)]:
        fx = FeatureExtractor(g, layers=("conv3",), image_size=isize, out_size=64, device="cpu",
                              batch_size=16)
        imgs = np.random.default_rng(0).integers(0, 255, (16, isize, isize, 3), dtype=np.uint8)
        t = median_seconds(lambda fx=fx, imgs=imgs: fx.extract(imgs), max(2, args.demo_reps // 4))
        fx_rows.append({"extractor": gname, "img_per_s": 16 / t})
        print(f"conv3 feature extraction, {gname:36s} {16 / t:8.1f} img/s", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = _meta(args)
    (out / "speed.json").write_text(json.dumps({"meta": meta, "posenet": rows,
                                                "features": fx_rows}, indent=2))
    print(f"wrote {out / 'speed.json'}")
    return 0


def _meta(args: argparse.Namespace) -> dict[str, Any]:
    return {"ganloc": ganloc.__version__, "torch": torch.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "threads": torch.get_num_threads(), "argv": sys.argv[1:],
            "date_utc": time.strftime("%Y-%m-%d %H:%M", time.gmtime())}


def _train_cyclegan(route: Any, out: Path, seed: int, iters: int) -> Path:
    from ganloc.training import CycleGANConfig, CycleGANTrainer

    ckpt = out / f"cyclegan_seed{seed}_{iters}" / "latest_net_G_A.pth"
    if ckpt.is_file():
        print(f"reusing {ckpt}")
        return ckpt
    domain_a = {c: list(route.load_images(c)) for c in ("summer", "fall", "winter")}
    domain_b = list(route.load_images("spring"))
    cfg = CycleGANConfig.from_preset("cpu", n_iters=iters, seed=seed, device="cpu",
                                     threads=torch.get_num_threads(), sample_every=0,
                                     plot_every=0, checkpoint_every=max(1, iters // 4))
    t = time.perf_counter()
    trainer = CycleGANTrainer(cfg, domain_a, domain_b, run_dir=ckpt.parent)
    trainer.train(progress=True)
    print(f"CycleGAN: {iters} iterations in {time.perf_counter() - t:.0f} s")
    return ckpt


def cmd_experiment(args: argparse.Namespace) -> int:
    from ganloc.data import generate_synthetic_route, load_folder
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G, load_generator

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    conds = ["summer", "fall", "spring", "winter", "night"]
    rdir = out / f"route_{args.frames}_{args.size}_seed{args.route_seed}"
    if (rdir / "route.json").is_file():
        route = load_folder(rdir)
    else:
        route = generate_synthetic_route(rdir, n_frames=args.frames, size=args.size,
                                         conditions=conds, seed=args.route_seed, workers=1,
                                         progress=False)
    print(route.describe())
    g_ckpt = _train_cyclegan(route, out, args.cyclegan_seed, args.cyclegan_iters)
    g_trained = load_generator(g_ckpt)
    torch.manual_seed(args.cyclegan_seed)
    from ganloc.training.config import PRESETS as CG_PRESETS

    g_random = define_G(ngf=CG_PRESETS["cpu"]["ngf"], n_blocks=CG_PRESETS["cpu"]["n_blocks"])

    def feats(g: Any, key: str) -> FeatureCache:
        fx = FeatureExtractor(g, layers=("conv3",), image_size=args.size, out_size=args.size,
                              device="cpu", batch_size=32)
        return FeatureCache(fused_feature_fn(fx, "conv3"), key=key, cache_dir=out / "features",
                            progress=False)

    f_trained = feats(g_trained, f"conv3-{g_ckpt.parent.name}")
    f_random = feats(g_random, f"conv3-randomG-seed{args.cyclegan_seed}")
    train = ["summer", "fall", "spring"]
    all_results: dict[str, Any] = {"meta": _meta(args), "runs": []}
    per_test: dict[str, dict[str, list[PoseErrors]]] = {}
    preds_seed0: dict[str, dict[str, np.ndarray]] = {}
    gts: dict[str, np.ndarray] = {}
    for seed in args.seeds:
        cfg = PoseTrainConfig.from_preset("cpu-demo", iterations=args.iters, seed=seed,
                                     beta=args.beta, progress=False, device="cpu")
        runs = [("PoseNet", "PoseNet", None, None), ("PoseNet++", "PoseNet++", None, None),
                ("Ours", "Ours", f_trained, ["summer"]),
                ("Ours++", "Ours", f_trained, train),
                ("Ours (untrained G)", "Ours", f_random, ["summer"])]
        if args.methods:
            runs = [r for r in runs if r[0] in args.methods]
        for label, method, f, oc in runs:
            t0 = time.perf_counter()
            res = compare_on_route(route, train, args.test, features=f, config=cfg,
                                   methods=[method], ours_conditions=oc)
            for test in args.test:
                e = res.errors[test][method]
                per_test.setdefault(test, {}).setdefault(label, []).append(e)
                gts[test] = res.gt[test]
                if seed == args.seeds[0]:
                    preds_seed0.setdefault(test, {})[label] = res.predictions[test][method]
                all_results["runs"].append({
                    "seed": seed, "test": test, "method": label,
                    "train_conditions": res.train_conditions[method],
                    **e.summary(), "train_s": res.train_seconds[method],
                    "train_it_per_s": res.iterations_per_second[method]})
                print(f"seed {seed} test {test:7s} {label:20s} {e}", flush=True)
            print(f"  ({label}: {time.perf_counter() - t0:.0f} s, "
                  f"{res.iterations_per_second[method]:.1f} it/s)", flush=True)
    # Pooled over seeds: per-pose errors concatenated, so mean = mean over seeds.
    pooled = {f"synthetic/{t}": {m: PoseErrors(np.concatenate([e.translation for e in es]),
                                               np.concatenate([e.rotation for e in es]))
                                 for m, es in per.items()} for t, per in per_test.items()}
    spread = {t: {m: {"mean_t_per_seed": [e.mean_translation for e in es],
                      "mean_r_per_seed": [e.mean_rotation for e in es]}
                  for m, es in per.items()} for t, per in per_test.items()}
    all_results["per_seed"] = spread
    tables = (pose_table(pooled, stat="mean") + "\n" + pose_table(pooled, stat="median"))
    tag = f"_{args.tag}" if args.tag else ""
    (out / f"table{tag}.md").write_text(tables)
    (out / f"results{tag}.json").write_text(json.dumps(all_results, indent=2))
    for test, preds in preds_seed0.items():
        plot_trajectories(gts[test], preds, out / f"fig8_{test}{tag}.png", plane="xy",
                          title=f"synthetic route, test: {test} (seed {args.seeds[0]})")
    print(tables)
    print(f"wrote {out}/results.json, table.md, fig8_*.png")
    return 0


def cmd_diagnostics(args: argparse.Namespace) -> int:
    """Reference rows that make the comparison interpretable.

    * "mean pose": always answer the mean training (summer) pose - the error of a
      regressor that learned nothing about the input;
    * "same condition": PoseNet (RGB) and Ours trained on even summer frames, tested on
      odd summer frames (interpolation within one appearance: can the regressor localise
      at all at this budget?);
    * feature invariance: recall@1 (+/-2 frames) of SSIM score matrices winter/night
      queries vs a summer database, for gray images, conv3 maps of the trained G_AB and of
      an untrained G (through ganloc.score_matrix and ganloc.recall_at_k).
    """
    from ganloc.data import load_folder
    from ganloc.features import FeatureExtractor
    from ganloc.models import define_G, load_generator
    from ganloc.training.config import PRESETS as CG_PRESETS
    from ganloc.training.posenet import pose_statistics, predict_poses, train_posenet

    torch.set_num_threads(args.threads)
    out = Path(args.out)
    rdir = out / f"route_{args.frames}_{args.size}_seed{args.route_seed}"
    route = load_folder(rdir)
    g_ckpt = (out / f"cyclegan_seed{args.cyclegan_seed}_{args.cyclegan_iters}"
              / "latest_net_G_A.pth")
    g_trained = load_generator(g_ckpt)
    torch.manual_seed(args.cyclegan_seed)
    g_random = define_G(ngf=CG_PRESETS["cpu"]["ngf"], n_blocks=CG_PRESETS["cpu"]["n_blocks"])
    fx = {name: FeatureExtractor(g, layers=("conv3",), image_size=args.size, out_size=args.size,
                                 device="cpu", batch_size=32)
          for name, g in (("trained", g_trained), ("untrained", g_random))}
    res: dict[str, Any] = {"meta": _meta(args)}
    summer = route.poses("summer")
    st = pose_statistics(summer)
    rows = {}
    for test in args.test:
        gt = route.poses(test)
        const = np.tile(np.r_[st["pos_mean"], st["q_ref"]], (gt.shape[0], 1))
        e = ganloc.evaluate_poses(const, gt)
        rows[test] = e.summary()
        print(f"mean pose         test {test:7s} {e}")
    res["mean_pose"] = rows
    # Feature invariance.
    inv: dict[str, dict[str, float]] = {}
    db_img = route.load_images("summer", gray=True).astype(np.float32) / 255.0
    db_maps = {k: f.extract(route.load_images("summer"))["conv3"] for k, f in fx.items()}
    n = db_img.shape[0]
    gt_m = ganloc.gt_from_tolerance(n, n, 2)
    for test in args.test:
        q_img = route.load_images(test, gray=True).astype(np.float32) / 255.0
        cand = {"gray image": (q_img, db_img)}
        for k, f in fx.items():
            cand[f"conv3, {k} G"] = (f.extract(route.load_images(test))["conv3"], db_maps[k])
        inv[test] = {}
        for name, (q, db) in cand.items():
            r1 = ganloc.recall_at_k(ganloc.score_matrix(q, db), gt_m, ks=(1,))[1]
            inv[test][name] = r1
            print(f"recall@1 (+/-2 frames) {test:7s} vs summer, {name:18s} {r1:.3f}")
    res["feature_recall_at_1"] = inv
    # Same-condition interpolation.
    cfg = PoseTrainConfig.from_preset("cpu-demo", iterations=args.iters, seed=args.seeds[0],
                                 beta=args.beta, progress=False, device="cpu")
    even, odd = np.arange(0, n, 2), np.arange(1, n, 2)
    imgs = route.load_images("summer")
    inputs = {"PoseNet (RGB)": imgs,
              "Ours (conv3, trained G)": fx["trained"].extract(imgs)["conv3"]}
    same = {}
    for name, x in inputs.items():
        r = train_posenet(x[even], summer[even], cfg)
        e = ganloc.evaluate_poses(predict_poses(r.model, x[odd]), summer[odd])
        e_tr = ganloc.evaluate_poses(predict_poses(r.model, x[even]), summer[even])
        same[name] = {"test_odd": e.summary(), "train_even": e_tr.summary()}
        print(f"same condition (summer even -> odd) {name:24s} test {e}; train {e_tr}")
    res["same_condition"] = same
    # Ablation: per-image standardisation of the fused maps (gain/offset invariant input).
    f = FeatureCache(fused_feature_fn(fx["trained"], "conv3"), key=f"conv3-{g_ckpt.parent.name}",
                     cache_dir=out / "features", progress=False)
    import dataclasses

    cfg_pi = dataclasses.replace(cfg, input_norm="per_image")
    abl = {}
    for label, oc in (("Ours (per-image norm)", ["summer"]),
                      ("Ours++ (per-image norm)", ["summer", "fall", "spring"])):
        r = compare_on_route(route, ["summer", "fall", "spring"], args.test, features=f,
                             config=cfg_pi, methods=["Ours"], ours_conditions=oc)
        abl[label] = {t: r.errors[t]["Ours"].summary() for t in args.test}
        for t in args.test:
            print(f"{label:24s} test {t:7s} {r.errors[t]['Ours']}")
    res["per_image_norm"] = abl
    (out / "diagnostics.json").write_text(json.dumps(res, indent=2))
    print(f"wrote {out / 'diagnostics.json'}")
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="/tmp/ganloc-bench-posenet")
    p.add_argument("--threads", type=int, default=1,
                   help="torch CPU threads (1 is fastest for small nets on a shared machine)")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("speed")
    s.add_argument("--paper-reps", type=int, default=3)
    s.add_argument("--demo-reps", type=int, default=20)
    s.set_defaults(func=cmd_speed)
    e = sub.add_parser("experiment")
    e.add_argument("--frames", type=int, default=200)
    e.add_argument("--size", type=int, default=64)
    e.add_argument("--route-seed", type=int, default=0)
    e.add_argument("--cyclegan-iters", type=int, default=2000)
    e.add_argument("--cyclegan-seed", type=int, default=0)
    e.add_argument("--iters", type=int, default=1000, help="PoseNet iterations per method")
    e.add_argument("--beta", type=float, default=500.0)
    e.add_argument("--seeds", type=int, nargs="+", default=[0])
    e.add_argument("--test", nargs="+", default=["winter", "night"])
    e.add_argument("--methods", nargs="+", default=None,
                   help="only these rows (e.g. PoseNet Ours), for re-runs")
    e.add_argument("--tag", default="", help="suffix of the result files")
    e.set_defaults(func=cmd_experiment)
    d = sub.add_parser("diagnostics", help="reference rows (run after experiment)")
    for a in ("frames", "size", "route_seed", "cyclegan_iters", "cyclegan_seed", "iters"):
        d.add_argument("--" + a.replace("_", "-"), type=int,
                       default=e.get_default(a))
    d.add_argument("--beta", type=float, default=500.0)
    d.add_argument("--seeds", type=int, nargs="+", default=[0])
    d.add_argument("--test", nargs="+", default=["winter", "night"])
    d.set_defaults(func=cmd_diagnostics)
    args = p.parse_args()
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
