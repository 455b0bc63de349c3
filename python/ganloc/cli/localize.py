"""``ganloc map build``, ``localize`` and ``eval-pose``: a map, poses of new images, errors.

A map is built once; ``localize`` finds the poses of new images against it, ``eval-pose``
the errors of a ``poses.csv`` against the ground truth.

The settings of ``map build`` and ``localize`` come from the ``[localize]`` table of the
configuration (``--config`` / ``--preset`` / ``--set localize.top_k=10``), as for the
pipeline commands; the most used ones also have their own flags.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ganloc.cli._common import FMT, config_args, resolve

__all__ = ["register"]


def _settings(args: argparse.Namespace) -> dict[str, Any]:
    cfg = resolve(args)  # the pipeline commands' --config / --preset / --set
    loc = dict(cfg["localize"])
    if getattr(args, "top_k", None) is not None:
        loc["top_k"] = args.top_k
    return {"cfg": cfg, "localize": loc}


def _cmd_map_build(args: argparse.Namespace) -> int:
    from ganloc.data import load_route
    from ganloc.exceptions import DatasetError, ParameterError
    from ganloc.localization import FusedFeatures, LocalFeatures, Map

    s = _settings(args)
    loc = s["localize"]
    lf = LocalFeatures.from_settings(loc)   # every setting checked before any work
    if args.run is not None and args.weights is not None:
        raise ParameterError("--run, --weights: give one (a run's generator and read-out, or "
                         "pretrained weights that ship with ganloc)")
    if args.out.exists():
        raise FileExistsError(f"--out: {args.out} exists (choose a new map folder)")
    if not args.data.is_dir():
        raise FileNotFoundError(f"DATA: dataset folder not found: {args.data}")
    route = load_route(args.kind, args.data, **dict(s["cfg"]["data"]["options"]))
    if args.condition not in route.conditions:
        raise DatasetError(f"--condition: {args.condition!r} is not in {args.data} "
                           f"(conditions: {list(route.conditions)})")
    device = args.device or None
    feats = (FusedFeatures.from_run(args.run, device) if args.run is not None
             else FusedFeatures.named(args.weights or "bundled", device))
    m = Map.build(route, args.condition, feats, out=args.out, local_features=lf,
                  progress=True, source={"root": str(args.data.resolve()), "kind": args.kind})
    print(f"{m}", file=sys.stderr)
    print(args.out)
    return 0


def _query_files(paths: list[Path]) -> list[Path]:
    from ganloc.data.folder import list_images

    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = list_images(p)
            if not found:
                raise FileNotFoundError(f"QUERY: no images in folder {p}")
            files.extend(found)
        elif p.is_file():
            files.append(p)
        else:
            raise FileNotFoundError(f"QUERY: no such file or folder: {p}")
    return files


def _cmd_localize(args: argparse.Namespace) -> int:
    import numpy as np

    from ganloc.data.images import read_rgb
    from ganloc.exceptions import DatasetError
    from ganloc.localization import Localizer, Map, write_localizations

    s = _settings(args)
    loc_cfg = s["localize"]
    if args.out.is_dir():
        raise IsADirectoryError(f"--out: {args.out} is a directory, expected a .csv file")
    if not args.out.parent.is_dir():
        raise FileNotFoundError(f"--out: folder not found: {args.out.parent}")
    files = _query_files(list(args.queries))
    m = Map.load(args.map)
    loc = Localizer.from_settings(m, None, loc_cfg, device=args.device or None)
    if args.stream:
        names = [f.name for f in files]
        if names != sorted(names, key=_natural) or len(set(names)) != len(names):
            print("localize --stream: frames are taken in the order given on the command "
                  "line, folder contents in natural name order (frame 2 before frame 10)",
                  file=sys.stderr)
    images = []
    for f in files:
        try:
            images.append(read_rgb(f))
        except (DatasetError, OSError) as e:
            raise DatasetError(f"QUERY: cannot read {f}: {e}") from None
        if images[-1].shape[:2] != m.image_size:
            raise DatasetError(f"QUERY: {f} is {images[-1].shape[1]} x {images[-1].shape[0]} "
                               f"pixels; the map's images are {m.image_size[1]} x "
                               f"{m.image_size[0]} (same camera and size needed)")
    names = [f.name for f in files]
    if args.stream:
        st = loc.stream(**dict(loc_cfg["stream"]))
        results = st.run(images, names, progress=True)
    else:
        results = loc.localize(np.stack(images), names, progress=True)
    write_localizations(args.out, results)
    from ganloc.localization.localizer import method_counts

    counts = method_counts(results)
    print(f"{len(results)} poses ({', '.join(f'{v} {k}' for k, v in counts.items())}) -> "
          f"{args.out}", file=sys.stderr)
    print(args.out)
    return 0


def _natural(name: str) -> list[Any]:
    from ganloc.data.folder import _natural_key

    return _natural_key(name)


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


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``map build``, ``localize`` and ``eval-pose`` to ``sub``, the ganloc subparsers."""
    sp = sub.add_parser("map", help="build a localization map of one traversal",
                        formatter_class=FMT)
    msub = sp.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    b = msub.add_parser("build", help="fused maps, poses and 3-D keypoints (where the data "
                        "has depth) of one condition of a dataset", formatter_class=FMT)
    b.add_argument("data", type=Path, metavar="DATA",
                   help="dataset root (a `ganloc synth` folder works as is)")
    b.add_argument("--condition", required=True, help="the traversal to map")
    b.add_argument("--out", type=Path, required=True, help="new map folder")
    b.add_argument("--kind", default="folder",
                   help="dataset kind (ganloc.data.DATASET_KINDS: folder, vkitti, nordland, "
                        "robotcar, ...)")
    b.add_argument("--run", type=Path, default=None, metavar="RUN_DIR",
                   help="the generator and read-out of this finished run (default: the "
                        "generator that ships with ganloc and its read-out)")
    b.add_argument("--weights", default=None, metavar="NAME",
                   help="pretrained weights that ship with ganloc: demo (the default), "
                        "nordland-64x32")
    b.add_argument("--device", default=None, help="auto, cpu, cuda")
    config_args(b, None)
    b.set_defaults(func=_cmd_map_build)

    sp = sub.add_parser("localize", help="6-DoF poses of query images against a map",
                        formatter_class=FMT)
    sp.add_argument("map", type=Path, metavar="MAP", help="map folder (ganloc map build)")
    sp.add_argument("queries", type=Path, nargs="+", metavar="QUERY",
                    help="image files or folders (with --stream: in time order)")
    sp.add_argument("--out", type=Path, required=True,
                    help="poses.csv: name,x,y,z,qw,qx,qy,qz,place,score,method,inliers,"
                         "confidence")
    sp.add_argument("--stream", action="store_true",
                    help="causal sequence mode: each frame localized from it and the "
                         "frames before it")
    sp.add_argument("--top-k", type=int, default=None, metavar="K",
                    help="candidates verified per query (default: localize.top_k)")
    sp.add_argument("--device", default=None, help="auto, cpu, cuda")
    config_args(sp, None)
    sp.set_defaults(func=_cmd_localize)

    sp = sub.add_parser("eval-pose", help="translation/rotation errors of a poses.csv",
                        formatter_class=FMT)
    sp.add_argument("predicted", type=Path, help="poses.csv: name,x,y,z,qw,qx,qy,qz")
    sp.add_argument("ground_truth", type=Path, help="poses.csv of the same images")
    sp.set_defaults(func=_cmd_eval_pose)


