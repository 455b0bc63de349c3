"""The ``ganloc`` command line (also ``python -m ganloc``).

Pipeline commands (``demo``, ``experiment``, ``train-gan``, ``select-layer``, ``train-pose``)
run the stages of :func:`ganloc.pipeline.run_pipeline` in a new timestamped run directory
(or resume one with ``--resume``); utility commands (``synth``, ``extract``, ``match``,
``evaluate``, ``eval-pose``) work on files.

Under ``torchrun --nproc_per_node=N -m ganloc <pipeline command> ...`` the pipeline commands
train with PyTorch DDP (:mod:`ganloc.utils.ddp`): rank 0 makes the run directory, writes
every file and prints; the other ranks log warnings only.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Any, NoReturn, Optional, Sequence

__all__ = ["main"]

_FMT = argparse.ArgumentDefaultsHelpFormatter
_MAX_IMAGE_SIDE = 4096  # --image-size / --out-size: 16 x the paper's 256 (memory grows as side**2)


class _Parser(argparse.ArgumentParser):
    """argparse with ganloc's one-line ``ganloc: error: ...`` (exit 2) for bad arguments."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"ganloc: error: {message} (see {self.prog} --help)\n")


def _config_args(p: argparse.ArgumentParser, default_preset: Optional[str]) -> None:
    from ganloc import presets

    p.add_argument("--config", type=Path, help="TOML configuration file "
                   "(tables: data, synth, gan, features, experiment, pose, localize)")
    p.add_argument("--preset", default=default_preset, choices=presets.names("pipeline"),
                   help="named pipeline preset applied before the file (default: the "
                        "file's, else cpu-demo); its CycleGAN / PoseNet tables name the "
                        "component presets (gan.preset: "
                        f"{', '.join(presets.names('cyclegan'))}; pose.preset: "
                        f"{', '.join(presets.names('posenet'))})")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE",
                   help="override one setting (TOML value syntax), repeatable; e.g. "
                        "--set gan.overrides.n_iters=1000 --set data.root=/data/nordland")


def _pipeline_args(p: argparse.ArgumentParser, default_preset: Optional[str]) -> None:
    _config_args(p, default_preset)
    p.add_argument("--runs-root", type=Path, default=Path("runs"),
                   help="parent folder of new run directories")
    p.add_argument("--resume", type=Path, metavar="RUN_DIR",
                   help="continue this run directory: finished stages with the same "
                        "configuration are reused")
    p.add_argument("--device", help="auto, cpu, cuda or cuda:N (overrides the config)")


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    from ganloc.pipeline.config import load_config, parse_override
    from ganloc.pipeline.experiment import check_config

    overrides = tuple(parse_override(o) for o in args.overrides)
    if getattr(args, "device", None):
        overrides += ({"device": args.device},)
    cfg = load_config(args.config, preset=args.preset, overrides=overrides)
    check_config(cfg)
    return cfg


def _cmd_config_show(args: argparse.Namespace) -> int:
    from ganloc.pipeline.config import dump_toml, gan_config, pose_config
    from ganloc.pipeline.experiment import check_inputs

    cfg = _resolve(args)  # every setting
    check_inputs(cfg)  # and the weights files it names (the dataset is not listed)
    print(f"# resolved configuration (preset {cfg['preset']!r}"
          + (f", file {args.config}" if args.config else "") + ")")
    print(dump_toml(cfg), end="")
    print("\n# what the stages build from it (fields of ganloc.training.CycleGANConfig /"
          " PoseTrainConfig):")
    print("# [resolved.cyclegan]")
    gan = {k: v for k, v in gan_config(cfg).to_dict().items() if v is not None}
    print("\n".join(f"# {line}" for line in dump_toml(gan).splitlines()))
    if cfg["pose"]["enabled"]:
        print("# [resolved.posenet]")
        pose = {k: v for k, v in pose_config(cfg).to_dict().items() if v is not None}
        print("\n".join(f"# {line}" for line in dump_toml(pose).splitlines()))
    return 0


def _run_dir(args: argparse.Namespace, name: str) -> Path:
    """The new (marked) run directory, or the ``--resume`` one if ganloc made it."""
    from ganloc.pipeline.rundir import check_resumable, create_run_dir

    if args.resume is not None:
        return check_resumable(args.resume)
    return create_run_dir(args.runs_root, name)


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from ganloc.utils import ddp

    ddp.setup()  # under torchrun: one process group for every stage (no-op otherwise)
    try:
        return _pipeline(args)
    finally:
        ddp.cleanup()


def _pipeline(args: argparse.Namespace) -> int:
    from ganloc.pipeline import run_pipeline, validate
    from ganloc.pipeline.rundir import RunLock, check_resumable
    from ganloc.utils import ddp

    if args.resume is not None:  # a folder ganloc did not make: refused before reading it
        check_resumable(args.resume)
    cfg = _resolve(args)
    if args.run_name == "demo":
        _demo_generator(cfg, args.train, args.resume)
    validate(cfg)  # the whole configuration and the dataset, before creating anything
    main = ddp.is_main()
    made: tuple[Optional[Path], str] = (None, "")
    lock: Optional[RunLock] = None
    if main:
        try:
            rd = _run_dir(args, args.run_name).resolve()
            lock = RunLock(rd).acquire()  # one process per run directory
            made = (rd, "")
        except Exception as e:
            ddp.broadcast_object((None, str(e)))
            raise
    try:
        run_dir, failed = ddp.broadcast_object(made)  # rank 0's new run directory
        if run_dir is None:
            return 2  # rank 0 reports the error
        args.run_dir = run_dir  # named by main() if interrupted
        if main:
            print(f"run directory: {run_dir}", file=sys.stderr)
        summary = run_pipeline(cfg, run_dir, stop_after=args.stop_after)
        if not main:
            return 0
        return _finish(args, summary, run_dir)
    finally:
        if lock is not None:
            lock.release()


def _finish(args: argparse.Namespace, summary: dict[str, Any], run_dir: Path) -> int:
    """The report and the F1 table of a finished run (rank 0)."""
    from ganloc.pipeline import write_report

    if args.stop_after is None:
        md, html = write_report(summary, run_dir)
        from ganloc.pipeline.report import f1_table

        header, rows = f1_table(summary)
        if rows:
            print("F1 (max over thresholds, protocol single):")
            print("  " + " | ".join(header))
            for r in rows:
                print("  " + " | ".join(c.replace("**", "") for c in r))
        print(f"report: {html}")
    print(run_dir)
    return 0


def _demo_generator(cfg: dict[str, Any], train: bool, resume: Optional[Path] = None) -> None:
    """``ganloc demo``: the bundled generator when it was trained with this configuration.

    Sets ``gan.weights = "bundled"`` unless ``--train`` is given, ``gan.weights`` is
    already set, or the configuration differs from the bundle's (then the demo trains,
    and says why). A resumed demo (``--resume RUN_DIR`` without ``--train``) keeps the
    choice its run directory was started with, so it never swaps a generator it trained
    for the bundled one.
    """
    import json

    from ganloc.exceptions import ParameterError
    from ganloc.pipeline import bundled

    if train or cfg["gan"]["weights"]:
        return
    if resume is not None:
        try:
            started = json.loads((Path(resume) / "config.json").read_text())["gan"]
        except (OSError, ValueError, KeyError, TypeError):
            started = None
        if isinstance(started, dict):
            cfg["gan"]["weights"] = str(started.get("weights", ""))
            return
    try:
        diff = bundled.mismatch(cfg)
    except ParameterError as e:
        print(f"demo: training the CycleGAN ({e})", file=sys.stderr)
        return
    if diff is None:
        cfg["gan"]["weights"] = "bundled"
        print("demo: using the CycleGAN generator bundled with ganloc (trained with this "
              "configuration; --train trains it from scratch)", file=sys.stderr)
    else:
        print(f"demo: training the CycleGAN (the bundled generator was trained with the "
              f"default demo configuration; this one differs in {diff!r})", file=sys.stderr)


def _cmd_synth(args: argparse.Namespace) -> int:
    from ganloc.data import generate_synthetic_route

    route = generate_synthetic_route(args.out_dir, n_frames=args.frames, size=args.size,
                                     conditions=args.conditions, seed=args.seed,
                                     jitter=args.jitter, depth=args.depth)
    print(route.describe())
    return 0


def _image_files(folder: Path) -> list[Path]:
    """The image files directly in ``folder``, in natural order (at least one).

    Only the images count: a ``poses.csv``, ``route.json`` or anything else in the folder
    or its parent is no concern of ``extract``.
    """
    from ganloc.data.folder import IMAGE_EXTENSIONS, list_images
    from ganloc.exceptions import DatasetError

    files = list_images(folder)
    if not files:
        raise DatasetError(f"--images: no image files ({', '.join(IMAGE_EXTENSIONS)}) in "
                           f"{folder}")
    return files


def _read_images(files: list[Path], side: int) -> list[Any]:
    """``files`` as (H, W, 3) uint8 RGB arrays.

    Images may differ in size (every image is resized to the network input ``side`` x
    ``side`` anyway); a note says so.
    """
    from ganloc.data.images import read_rgb

    imgs = [read_rgb(f) for f in files]
    sizes = sorted({im.shape[:2] for im in imgs})
    if len(sizes) > 1:
        shown = ", ".join(f"{h} x {w}" for h, w in sizes[:3]) + (" ..." if len(sizes) > 3 else "")
        print(f"extract: the {len(imgs)} images have {len(sizes)} sizes ({shown}); each is "
              f"resized to the network input {side} x {side} (--image-size)", file=sys.stderr)
    return imgs


def _cmd_extract(args: argparse.Namespace) -> int:
    import numpy as np

    from ganloc.exceptions import ParameterError
    from ganloc.features import FeatureExtractor
    from ganloc.models.cyclegan import load_generator

    if not args.images.is_dir():
        raise FileNotFoundError(f"--images: folder not found: {args.images}")
    if (args.checkpoint is None) == (args.weights is None) or \
            (args.weights is not None and args.method != "fused"):
        raise ParameterError("--checkpoint, --weights: give one (--weights: fused maps only)")
    if args.weights is not None:
        return _extract_named(args)
    for name, default in (("layer", "conv3"), ("tap", "conv"), ("out_size", 64),
                          ("image_size", 256)):
        if getattr(args, name) is None:
            setattr(args, name, default)
    for opt, v in (("--image-size", args.image_size), ("--out-size", args.out_size)):
        if not 1 <= v <= _MAX_IMAGE_SIDE:
            raise ParameterError(f"{opt}: must be in 1..={_MAX_IMAGE_SIDE} pixels, got {v}")
    _check_out(args.out)
    if args.method == "netvlad":
        return _extract_netvlad(args)
    gen = load_generator(args.checkpoint)
    files = _image_files(args.images)
    fx = FeatureExtractor(gen, layers=(args.layer,), tap=args.tap, out_size=args.out_size,
                          image_size=args.image_size, device=args.device, progress=True)
    try:
        maps = fx.extract(_read_images(files, args.image_size))[args.layer]
    except RuntimeError as e:  # torch's allocators: CPU "can't allocate memory", CUDA OOM
        if "memory" not in str(e).lower():
            raise
        raise MemoryError(f"out of memory extracting at --image-size {args.image_size}; "
                          "use a smaller --image-size or another --device") from e
    out = _save_npy(args.out, np.asarray(maps, dtype=np.float32))
    print(f"{out}: {maps.shape[0]} fused {args.layer} maps of {maps.shape[1:]}")
    return 0


def _extract_named(args: argparse.Namespace) -> int:
    """Fused maps of a folder with pretrained weights that ship with ganloc (--weights)."""
    import numpy as np

    from ganloc.exceptions import ParameterError
    from ganloc.localization import FusedFeatures

    for opt in ("layer", "tap", "out_size", "image_size"):
        if getattr(args, opt) is not None:
            raise ParameterError(f"--{opt.replace('_', '-')}: --weights {args.weights} has "
                                 "its read-out (layers, tap, sizes); leave it out")
    _check_out(args.out)
    feats = FusedFeatures.named(args.weights, device=args.device)
    ro = feats.readout
    side = ro.image_size if isinstance(ro.image_size, int) else max(ro.image_size)
    maps = feats.extract(_read_images(_image_files(args.images), side), progress=True)
    out = _save_npy(args.out, np.asarray(maps, dtype=np.float32))
    print(f"{out}: {maps.shape[0]} fused maps of {maps.shape[1:]} ({args.weights}: "
          f"{'+'.join(ro.layers)})")
    return 0


def _extract_netvlad(args: argparse.Namespace) -> int:
    """NetVLAD descriptors (N, dim) float32 of a folder, from the weights in --checkpoint."""
    import numpy as np

    from ganloc.models.netvlad_weights import load_netvlad, weights_name

    model = load_netvlad(args.checkpoint, args.format, whiten=not args.no_whiten,
                         device=args.device)
    imgs = _read_images(_image_files(args.images), args.image_size)
    by_size: dict[Any, list[int]] = {}
    for i, im in enumerate(imgs):
        by_size.setdefault(im.shape, []).append(i)
    d = np.empty((len(imgs), model.spec.output_dim), np.float32)
    try:
        for idx in by_size.values():  # describe() takes one stack of equal-sized images
            d[idx] = model.describe(np.stack([imgs[i] for i in idx]),
                                    image_size=(args.image_size, args.image_size),
                                    progress=True)
    except RuntimeError as e:
        if "memory" not in str(e).lower():
            raise
        raise MemoryError(f"out of memory describing at --image-size {args.image_size}; "
                          "use a smaller --image-size or another --device") from e
    out = _save_npy(args.out, np.asarray(d, dtype=np.float32))
    print(f"{out}: {d.shape[0]} NetVLAD ({weights_name(args.checkpoint)} weights) "
          f"descriptors of {d.shape[1]} dimensions")
    return 0


def _check_out(path: Path) -> None:
    """Fail before any work when ``--out`` cannot be written."""
    if path.is_dir():
        raise IsADirectoryError(f"--out: {path} is a directory, expected a .npy file name")
    if not path.parent.is_dir():
        raise FileNotFoundError(f"--out: folder not found: {path.parent}")


def _save_npy(path: Path, arr: Any) -> Path:
    """Write ``arr`` to exactly ``path`` (no ``.npy`` appended) atomically.

    The array goes to a temporary file in the same folder, is flushed to disk and then
    renamed over ``path``, so an interrupted write never leaves a truncated file under the
    final name.
    """
    import numpy as np

    from ganloc.utils.files import atomic_file

    _check_out(path)
    with atomic_file(path) as f:
        np.save(f, arr, allow_pickle=False)
    return path


def _load_npy(path: Path, what: str, ndims: tuple[int, ...], shape: str,
              mmap: bool = False) -> Any:
    """A float32/float64 array of ``ndims`` dimensions from a .npy file, in native byte order.

    ``mmap=True`` memory-maps the file (read only) instead of reading it, unless it must be
    converted to native byte order.

    Raises:
        FileNotFoundError: No such file.
        GanlocValueError: Empty file, a .npz archive, or not a readable .npy file.
        TypeError: Another dtype (ints, bools, float16, complex, objects) or ndim.
    """
    import numpy as np

    from ganloc.exceptions import GanlocValueError

    if not path.is_file():
        raise FileNotFoundError(f"{what}: file not found: {path}")
    with open(path, "rb") as f:
        head = f.read(6)
    if not head:
        raise GanlocValueError(f"{what}: {path} is empty (0 bytes), not a NumPy .npy file")
    if head.startswith(b"PK"):
        raise GanlocValueError(f"{what}: {path} is a .npz archive, not a .npy file; save "
                               f"{shape} with np.save")
    try:
        arr = np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (ValueError, EOFError, OSError) as e:
        raise GanlocValueError(f"{what}: {path} is not a readable NumPy .npy file: {e}") from e
    if not isinstance(arr, np.ndarray):
        raise GanlocValueError(f"{what}: {path} is not a NumPy .npy array")
    if arr.dtype.kind != "f" or arr.dtype.itemsize not in (4, 8):
        raise TypeError(f"{what}: {path} holds {arr.dtype} values; expected float32 or "
                        "float64 (convert with .astype(np.float32))")
    if arr.ndim not in ndims:
        raise TypeError(f"{what}: {path} has shape {arr.shape}; expected {shape}")
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def _cmd_match(args: argparse.Namespace) -> int:
    import ganloc

    name = args.out.name.lower()
    if (args.scheduler is not None or args.top_k is not None or name.endswith(".zarr")
            or args.block is not None):
        return _match_dask(args)
    q = _load_npy(args.queries, "queries", (2, 3), "(Q, H, W) maps (or one (H, W) map)")
    db = _load_npy(args.database, "database", (2, 3), "(D, H, W) maps (or one (H, W) map)")
    _check_out(args.out)
    s = ganloc.score_matrix(q, db, window=args.window, threads=args.threads)
    out = _save_npy(args.out, s)
    print(f"{out}: ({s.shape[0]}, {s.shape[1]}) SSIM score matrix")
    return 0


def _dask_client(args: argparse.Namespace) -> Any:
    """A context manager giving the ``--scheduler`` client (a nullcontext(None) without one)."""
    import contextlib
    import os

    try:
        import distributed
    except ImportError as e:
        from ganloc.exceptions import GanlocValueError

        raise GanlocValueError(f"--scheduler / --out .zarr / --top-k / --block need Dask: "
                               f'pip install "ganloc[distributed]" ({e})') from e
    from ganloc.exceptions import ParameterError

    if args.workers is not None and args.scheduler != "local":
        raise ParameterError("--workers: only with --scheduler local")
    if args.scheduler is None:
        return contextlib.nullcontext(None)
    if args.scheduler == "local":
        n = args.workers if args.workers is not None else (os.cpu_count() or 1)
        if not 1 <= n <= 4 * (os.cpu_count() or 1):
            raise ParameterError(f"--workers: must be in 1..={4 * (os.cpu_count() or 1)}, "
                                 f"got {n}")
        stack = contextlib.ExitStack()
        try:
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"))
            print(f"local Dask cluster: {n} worker processes x 1 thread", file=sys.stderr)
            client = stack.enter_context(distributed.Client(cluster))
        except BaseException:
            stack.close()  # no worker processes left behind
            raise

        @contextlib.contextmanager
        def local() -> Any:
            with stack:
                yield client

        return local()
    if "://" not in args.scheduler and ":" not in args.scheduler:
        raise ParameterError(f"--scheduler: expected 'local' or an address such as "
                             f"tcp://HOST:8786, got {args.scheduler!r}")
    try:
        client = distributed.Client(args.scheduler, timeout=30)
    except OSError as e:
        raise OSError(f"--scheduler: cannot reach {args.scheduler}: {e}") from e
    return client


def _match_dask(args: argparse.Namespace) -> int:
    """``match`` through ganloc.distributed: zarr store, .npy or top-K .npz."""
    import os
    import secrets

    import numpy as np

    from ganloc.exceptions import ParameterError

    name = args.out.name.lower()
    if args.top_k is not None and not name.endswith(".npz"):
        raise ParameterError(f"--out: with --top-k, a .npz file (indices, scores), got "
                             f"{args.out}")
    if args.top_k is None and not name.endswith((".zarr", ".npy")):
        raise ParameterError(f"--out: expected a .zarr store or a .npy file, got {args.out}")
    q = _load_npy(args.queries, "queries", (2, 3), "(Q, H, W) maps (or one (H, W) map)",
                  mmap=True)
    db = _load_npy(args.database, "database", (2, 3), "(D, H, W) maps (or one (H, W) map)",
                   mmap=True)
    if not name.endswith(".zarr"):
        _check_out(args.out)
    with _dask_client(args) as client:
        import ganloc.distributed as gd

        block = tuple(args.block) if args.block is not None else gd.DEFAULT_BLOCK
        opts: dict[str, Any] = {"window": args.window,
                                "threads": 1 if args.threads is None else args.threads}
        if args.top_k is not None:
            idx, val = gd.top_k(q, db, args.top_k, client=client, block=block,
                                progress=True, **opts)
            from ganloc.utils.files import atomic_file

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
        tmp = args.out.with_name(f".{args.out.name}.{secrets.token_hex(4)}.tmp")
        try:
            s = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(nq, nd))
            gd.score_matrix(q, db, client=client, block=block, out=s, progress=True, **opts)
            s.flush()
            del s
            os.replace(tmp, args.out)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        print(f"{args.out}: ({nq}, {nd}) SSIM score matrix")
        return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from ganloc.evaluation import metrics

    s = _load_npy(args.scores, "scores", (2,), "a (Q, D) score matrix")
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


def _cmd_eval_pose(args: argparse.Namespace) -> int:
    import numpy as np

    from ganloc.data.folder import read_poses_csv
    from ganloc.evaluation.pose import evaluate_poses
    from ganloc.exceptions import DatasetError

    pred = read_poses_csv(args.predicted)
    gt = read_poses_csv(args.ground_truth)
    for path, poses in ((args.predicted, pred), (args.ground_truth, gt)):
        if not poses:
            raise DatasetError(f"{path}: no poses (only the header "
                               "name,x,y,z,qw,qx,qy,qz)")
    missing = sorted(set(gt) - set(pred))
    if missing:
        raise ValueError(f"{args.predicted}: no pose for {len(missing)} ground-truth images, "
                         f"e.g. {missing[0]!r}")
    names = sorted(gt)
    err = evaluate_poses(np.stack([pred[n] for n in names]), np.stack([gt[n] for n in names]))
    print(err)
    return 0


def _out_of_memory(e: BaseException) -> bool:
    """Whether ``e`` is an allocation failure of torch (CPU allocator or CUDA)."""
    import torch

    if isinstance(e, torch.cuda.OutOfMemoryError):
        return True
    msg = str(e).lower()
    return "out of memory" in msg or ("alloc" in msg and "memory" in msg)


def _parser() -> argparse.ArgumentParser:
    from ganloc import __version__

    p = _Parser(prog="ganloc", description=__doc__, formatter_class=_FMT)
    p.add_argument("--version", action="version", version=f"ganloc {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    pipe = [
        ("demo", "the whole protocol on ganloc's synthetic route, with a report "
                 "(no arguments needed)", "cpu-demo", None),
        ("experiment", "the whole protocol on a dataset, with a report", None, None),
        ("train-gan", "data + multi-condition CycleGAN training only", None, "train-gan"),
        ("select-layer", "... + layer selection by F1 (Fig. 5)", None, "select-layer"),
        ("train-pose", "... + place recognition + PoseNet training and evaluation", None,
         None),
    ]
    for name, help_, preset, stop in pipe:
        sp = sub.add_parser(name, help=help_, description=help_, formatter_class=_FMT)
        _pipeline_args(sp, preset)
        if name == "demo":
            sp.add_argument("--train", action="store_true",
                            help="train the CycleGAN from scratch instead of using the "
                                 "generator bundled with ganloc (used only when the "
                                 "configuration is the one it was trained with)")
        sp.set_defaults(func=_cmd_pipeline, stop_after=stop, run_name=name)

    sp = sub.add_parser("config", help="show the resolved configuration of a run",
                        formatter_class=_FMT)
    csub = sp.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    show = csub.add_parser("show", help="print the fully resolved configuration (TOML) of "
                           "--config / --preset / --set, and the CycleGAN / PoseNet settings "
                           "it resolves to", formatter_class=_FMT)
    _config_args(show, None)
    show.set_defaults(func=_cmd_config_show)

    sp = sub.add_parser("synth", help="render the synthetic multi-condition route",
                        formatter_class=_FMT)
    sp.add_argument("out_dir", type=Path, help="output folder (must not exist)")
    sp.add_argument("--frames", type=int, default=400, help="frames per condition")
    sp.add_argument("--size", type=int, default=256, help="image side in pixels")
    sp.add_argument("--conditions", nargs="+",
                    default=["summer", "fall", "winter", "spring", "rain", "fog", "night"],
                    help="conditions to render")
    sp.add_argument("--seed", type=int, default=0, help="scene seed")
    sp.add_argument("--jitter", type=float, default=1.0, help="traversal pose jitter scale")
    sp.add_argument("--no-depth", dest="depth", action="store_false",
                    help="do not write <condition>/depth/ (16-bit z-depth PNGs in cm)")
    sp.set_defaults(func=_cmd_synth)

    sp = sub.add_parser("extract", help="fused feature maps (or NetVLAD descriptors) of a "
                        "folder of images", formatter_class=_FMT)
    sp.add_argument("--method", default="fused", choices=["fused", "netvlad"],
                    help="fused: CycleGAN fused maps (N, h, w); netvlad: NetVLAD global "
                         "descriptors (N, dim) of the weights in --checkpoint")
    sp.add_argument("--checkpoint", type=Path, default=None,
                    help="ganloc CycleGAN checkpoint or official latest_net_G_A.pth; with "
                         "--method netvlad: NetVLAD weights (MATLAB *_struct.mat, "
                         "pytorch-NetVlad .pth[.tar] or a ganloc NetVLAD model.pt)")
    sp.add_argument("--weights", default=None, metavar="NAME",
                    help="instead of --checkpoint: pretrained weights that ship with ganloc "
                         "(demo, nordland-64x32), their generator and fitted read-out: "
                         "(N, K, h, w) maps; the read-out fixes layer, tap and sizes")
    sp.add_argument("--format", default="auto", choices=["auto", "matlab", "pytorch", "ganloc"],
                    help="--method netvlad: the weights format (auto: detected)")
    sp.add_argument("--no-whiten", action="store_true",
                    help="--method netvlad: skip the file's PCA whitening layer")
    sp.add_argument("--images", type=Path, required=True,
                    help="folder of images (only its image files are read; their sizes may "
                         "differ, every image is resized to --image-size)")
    sp.add_argument("--out", type=Path, required=True,
                    help="output .npy, (N, h, w) float32, written under exactly this name")
    sp.add_argument("--layer", default=None, help="layer to tap (conv1..uconv3; default conv3)")
    sp.add_argument("--tap", default=None, choices=["relu", "norm", "conv"],
                    help="tap point (default conv = before instance norm)")
    sp.add_argument("--out-size", type=int, default=None, help="fused map side (default 64)")
    sp.add_argument("--image-size", type=int, default=None,
                    help="network input side (default 256)")
    sp.add_argument("--device", default=None, help="auto, cpu, cuda")
    sp.set_defaults(func=_cmd_extract)

    sp = sub.add_parser("match", help="SSIM score matrix (or top-K) of two .npy stacks of maps",
                        formatter_class=_FMT)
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
                                         "sequences", formatter_class=_FMT)
    sp.add_argument("scores", type=Path, help="(Q, D) .npy score matrix")
    sp.add_argument("--tolerance", type=int, default=2,
                    help="query i matches database j when |i - j| <= tolerance")
    sp.add_argument("--protocol", default="single", choices=["single", "vprbench", "multi"],
                    help="PR protocol")
    sp.add_argument("--lower-is-better", action="store_true",
                    help="scores are distances (e.g. SeqSLAM differences)")
    sp.add_argument("-k", type=int, nargs="+", default=[1, 5, 10], help="recall@K values")
    sp.set_defaults(func=_cmd_evaluate)

    from ganloc.cli.localize import add_commands

    add_commands(sub, _FMT, _config_args, _resolve)

    sp = sub.add_parser("eval-pose", help="translation/rotation errors of a poses.csv",
                        formatter_class=_FMT)
    sp.add_argument("predicted", type=Path, help="poses.csv: name,x,y,z,qw,qx,qy,qz")
    sp.add_argument("ground_truth", type=Path, help="poses.csv of the same images")
    sp.set_defaults(func=_cmd_eval_pose)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``ganloc`` command line.

    Mistakes a user can make (bad arguments, missing or malformed files, input arrays of
    the wrong dtype or shape, bad configuration, unknown conditions, a GPU asked for but
    absent) print one ``ganloc: error: ...`` line and exit with status 2 (``-v`` shows the
    traceback instead).

    Args:
        argv: Arguments without the program name; ``None`` reads ``sys.argv``.

    Returns:
        The process exit status.
    """
    args = _parser().parse_args(argv)
    import os

    from ganloc._logging import setup_logging

    level = logging.DEBUG if args.verbose else logging.INFO
    if os.environ.get("RANK", "0") != "0":  # torchrun's other ranks: rank 0 logs
        level = logging.WARNING
    setup_logging(level)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        run_dir = getattr(args, "run_dir", None)  # set by the pipeline commands
        if run_dir is not None:
            import shlex

            print(f"ganloc: interrupted (finished stages are kept; rerun with --resume "
                  f"{shlex.quote(str(run_dir))})", file=sys.stderr)
        else:
            print("ganloc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, TypeError, MemoryError, RuntimeError) as e:
        # TypeError: a wrong dtype / shape of an input file, as the core reports it;
        # RuntimeError: only torch's allocators (CPU "not enough memory", CUDA OOM)
        if args.verbose or (isinstance(e, RuntimeError) and not _out_of_memory(e)):
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, RuntimeError):
            run_dir = getattr(args, "run_dir", None)
            msg = (f"out of memory ({msg.strip()}); use smaller sizes or another --device"
                   + (f" (finished stages are kept in {run_dir})" if run_dir else ""))
        print(f"ganloc: error: {msg}", file=sys.stderr)
        return 2
