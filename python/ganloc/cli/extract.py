"""``ganloc extract``: fused feature maps (or NetVLAD descriptors) of a folder of images."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from ganloc.cli._common import FMT, check_out, save_npy

__all__ = ["register"]

_MAX_IMAGE_SIDE = 4096  # --image-size / --out-size: 16 x the paper's 256 (memory grows as side**2)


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
    check_out(args.out)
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
    out = save_npy(args.out, np.asarray(maps, dtype=np.float32))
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
    check_out(args.out)
    feats = FusedFeatures.named(args.weights, device=args.device)
    ro = feats.readout
    side = ro.image_size if isinstance(ro.image_size, int) else max(ro.image_size)
    maps = feats.extract(_read_images(_image_files(args.images), side), progress=True)
    out = save_npy(args.out, np.asarray(maps, dtype=np.float32))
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
    out = save_npy(args.out, np.asarray(d, dtype=np.float32))
    print(f"{out}: {d.shape[0]} NetVLAD ({weights_name(args.checkpoint)} weights) "
          f"descriptors of {d.shape[1]} dimensions")
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``extract`` to ``sub``, the ganloc subparsers."""
    sp = sub.add_parser("extract", help="fused feature maps (or NetVLAD descriptors) of a "
                        "folder of images", formatter_class=FMT)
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
