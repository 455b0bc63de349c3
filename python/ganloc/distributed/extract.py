"""Fused feature maps of a large image set with a FeatureExtractor on Dask workers, to zarr."""

from __future__ import annotations

import os
import uuid
from collections.abc import Sequence
from typing import Any, Optional, Union

import dask
import dask.array as da
import numpy as np
import zarr

from ganloc.distributed._common import (
    as_parts,
    check_client,
    check_flag,
    check_out_not_input,
    create_array,
    new_store,
    resolve,
    run,
    splits,
    use_client,
)
from ganloc.exceptions import ParameterError, ShapeError, check_int, check_ndim
from ganloc.features.extractor import FeatureExtractor

__all__ = ["extract_features"]


def _extract_write(fx: FeatureExtractor, part: Any, start: int, layer: str, path: str) -> int:
    """Maps of one batch of images written into rows ``start ..`` (whole chunks) of ``path``."""
    maps = fx.extract(resolve(part))[layer]
    z = zarr.open_array(store=path, mode="r+")
    z[start:start + maps.shape[0]] = maps
    return start


def _images(images: Any) -> tuple[Any, int, Any]:
    """(images as kept, N, the first image for the probe)."""
    if isinstance(images, (np.ndarray, da.Array, zarr.Array)):
        if np.dtype(images.dtype) != np.uint8:
            raise TypeError(f"images: expected RGB uint8 images, got dtype "
                            f"{np.dtype(images.dtype)}")
        check_ndim(images, "images", 4, "(N, H, W, 3)")
        n = int(images.shape[0])
        first = np.asarray(images[:1]) if n else None
    elif isinstance(images, Sequence) and not isinstance(images, (str, bytes)):
        if not all(isinstance(p, (str, os.PathLike)) for p in images):
            raise TypeError("images: expected an (N, H, W, 3) uint8 array or a sequence of "
                            "image paths")
        images = [os.fspath(p) for p in images]
        n = len(images)
        first = images[:1]
    else:
        raise TypeError(f"images: expected an (N, H, W, 3) uint8 array (NumPy, zarr, Dask) or "
                        f"a sequence of image paths, got {type(images).__name__}")
    if n == 0:
        raise ShapeError("images: no images given")
    return images, n, first


def extract_features(
    images: Union[np.ndarray, Sequence[Union[str, os.PathLike[str]]], Any],
    extractor: FeatureExtractor,
    out: Union[str, os.PathLike[str]],
    *,
    layer: Optional[str] = None,
    client: Any = None,
    batch: int = 64,
    overwrite: bool = False,
    progress: bool = False,
) -> Any:
    """Fused maps of every image, computed by ``extractor`` on the workers, into a zarr store.

    One task per ``batch`` images runs ``extractor.extract`` on them (in forward passes of
    ``extractor.batch_size``) and writes its rows, whole chunks, into the store, so a
    re-executed task rewrites the same rows. The extractor (its frozen generator) travels
    once per worker, as one graph value every task depends on, and stays loaded there; it
    runs on ``extractor.device``, which each worker must have.

    Args:
        images: RGB uint8 images, an (N, H, W, 3) NumPy / zarr / Dask array, or a sequence
            of N image paths that the workers read (same paths on every worker).
        extractor: A :class:`ganloc.features.FeatureExtractor`.
        out: Path of the new zarr store, written under a temporary name next to it and
            renamed at the end (see :func:`ganloc.distributed.score_matrix`).
        layer: Which of ``extractor.layers`` to store (default: the only one).
        client: A ``distributed.Client``; ``None``: the default client, else a temporary
            in-process cluster.
        batch: Images per task (>= 1), the store's chunk length (at most N).
        overwrite: Replace an existing zarr store at ``out``.
        progress: Show a tqdm bar of finished batches on stderr.

    Returns:
        The new store's zarr array (read only): (N, h, w) float32 (or (N, K, h, w) for
        ``(C, K)`` fusion weights), equal to ``extractor.extract(images)[layer]``.

    Raises:
        TypeError: Bad ``images`` or ``extractor``.
        ParameterError: ``layer`` not among the extractor's layers (or none given with
            several), bad ``batch``.
        ShapeError: ``out`` is (or holds) the zarr store ``images`` is read from.
        FileExistsError: ``out`` exists (without ``overwrite``, or not a zarr store).
    """
    if not isinstance(extractor, FeatureExtractor):
        raise TypeError(f"extractor: expected a ganloc.features.FeatureExtractor, got "
                        f"{type(extractor).__name__}")
    if layer is None:
        if len(extractor.layers) != 1:
            raise ParameterError(f"layer: the extractor has layers {extractor.layers}; name "
                                 "the one to store")
        layer = extractor.layers[0]
    if layer not in extractor.layers:
        raise ParameterError(f"layer: {layer!r} is not among the extractor's layers "
                             f"{extractor.layers}")
    batch = check_int(batch, "batch", 1)
    overwrite = check_flag(overwrite, "overwrite")
    progress = check_flag(progress, "progress")
    check_client(client)
    images, n, first = _images(images)
    check_out_not_input(out, {"images": images})
    probe = extractor.extract(first)[layer]  # validates the images and gives the map shape
    shape = (n, *probe.shape[1:])
    token = uuid.uuid4().hex[:12]
    bounds = splits(n, batch)
    parts = as_parts(images, "images", bounds, token)
    fx = dask.delayed(extractor, name=f"ganloc-extractor-{token}", traverse=False)
    attrs = {"ganloc": {"what": "fused feature maps", "layer": layer, "tap": extractor.tap,
                        "repr": repr(extractor)}}
    with new_store(out, "out", overwrite) as tmp:
        create_array(tmp, shape, (min(batch, n), *shape[1:]), "float32", attrs)
        tasks = [dask.delayed(_extract_write, pure=True)(
                     fx, p, s, layer, str(tmp), dask_key_name=f"ganloc-extract-{token}-{s}")
                 for (s, _), p in zip(bounds, parts)]
        with use_client(client) as c:
            run(c, tasks, range(len(tasks)), progress=progress, desc="feature batches")
    return zarr.open_array(store=str(out), mode="r")
