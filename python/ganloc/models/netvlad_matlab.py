"""Reading Arandjelović's MATLAB NetVLAD ``*_struct.mat`` exports (scipy: ``ganloc[netvlad]``).

The layout read is described in :mod:`ganloc.models.netvlad_weights` (format
``"matlab"``); the checks are those of :mod:`ganloc.models.netvlad_checks`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Optional

import numpy as np
import torch

from ganloc._logging import logger
from ganloc.exceptions import check_bool
from ganloc.models import netvlad_checks as chk
from ganloc.models.netvlad import NetVLADModel
from ganloc.models.netvlad_checks import PathLike
from ganloc.utils.checkpoint import CheckpointError

__all__ = ["load_matlab"]


def _field(obj: Any, name: str, where: str, what: str) -> Any:
    if not hasattr(obj, name):
        raise CheckpointError(f"{where}: {what} has no field {name!r}: not a NetVLAD "
                              "*_struct.mat export")
    return getattr(obj, name)


def _weights(layer: Any) -> list[np.ndarray]:
    w = getattr(layer, "weights", None)
    if w is None:
        return []
    if isinstance(w, np.ndarray) and w.dtype == object:
        return [np.asarray(x) for x in w.reshape(-1)]
    if isinstance(w, (list, tuple)):
        return [np.asarray(x) for x in w]
    return [np.asarray(w)]  # a single array (squeeze_me of a 1-element cell)


def _str(layer: Any, name: str) -> str:
    v = getattr(layer, name, "")
    return v if isinstance(v, str) else ""


def _is_one(v: Any) -> bool:
    a = np.asarray(v).reshape(-1)
    return a.size > 0 and bool(np.all(a == 1))


def load_matlab(path: PathLike, *, whiten: bool = True, clusters: Optional[int] = None,
                whiten_dim: Optional[int] = None) -> NetVLADModel:
    """A MATLAB NetVLAD ``*_struct.mat`` export (layout: :mod:`ganloc.models.netvlad_weights`).

    Args:
        path: The ``.mat`` file.
        whiten: Use the file's whitening (WPCA) layer when it has one.
        clusters: The K the caller expects (None: the file's).
        whiten_dim: The descriptor dimension the caller expects (None: the file's).

    Returns:
        The model in eval mode, on the CPU.

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: Unreadable, truncated, another network, or a mis-shaped tensor.
        ImportError: scipy is not installed (``pip install ganloc[netvlad]``).
    """
    check_bool(whiten, "whiten")
    p = Path(path)
    where = str(p)
    if not p.is_file():
        raise FileNotFoundError(f"netvlad weights: file not found: {p}")
    try:
        import scipy.io
    except ImportError as e:  # pragma: no cover - scipy is in the test extra
        raise ImportError("reading MATLAB NetVLAD weights needs scipy: "
                          "pip install 'ganloc[netvlad]'") from e
    try:
        mat = scipy.io.loadmat(str(p), struct_as_record=False, squeeze_me=True)
    except NotImplementedError as e:  # MATLAB v7.3 (HDF5)
        raise CheckpointError(f"{where}: a MATLAB v7.3 (HDF5) file; save the struct with "
                              f"save(..., '-v7') ({e})") from e
    except Exception as e:  # truncated / corrupted: ValueError, TypeError, OSError, ...
        raise CheckpointError(f"{where}: cannot be read as a MATLAB .mat file (truncated or "
                              f"corrupted): {type(e).__name__}: {e}") from e
    if "net" not in mat:
        names = sorted(k for k in mat if not k.startswith("__"))
        raise CheckpointError(f"{where}: no 'net' variable (has {names}); not a NetVLAD "
                              "*_struct.mat export")
    net = mat["net"]
    layers = _field(net, "layers", where, "net")
    layers = list(np.asarray(layers, dtype=object).reshape(-1))

    # the NetVLAD layer: first non-conv layer with two same-shape 2-D weight arrays
    vlad_i = -1
    for i, ly in enumerate(layers):
        w = _weights(ly)
        if (_str(ly, "type") != "conv" and len(w) == 2 and w[0].ndim == 2
                and w[0].shape == w[1].shape):
            vlad_i = i
            break
    if vlad_i < 0:
        raise CheckpointError(f"{where}: no NetVLAD layer (a layer with two D x K weight "
                              "arrays: assignment filters and negated centres): not a "
                              "NetVLAD network")
    convs = [(i, ly) for i, ly in enumerate(layers[:vlad_i]) if _str(ly, "type") == "conv"]
    names = [_str(ly, "name") or f"layers[{i}]" for i, ly in convs]
    if len(convs) != 13:
        raise CheckpointError(f"{where}: expected VGG16's 13 convolutions (conv1_1 .. conv5_3) "
                              f"before the NetVLAD layer, found {len(convs)} ({names}): "
                              "not a VGG16 NetVLAD network")
    first, last = convs[0][0], convs[-1][0]
    between = [_str(ly, "type") for ly in layers[first:last]]
    if any(between) and between.count("pool") != 4:
        raise CheckpointError(f"{where}: expected 4 max-pool layers between conv1_1 and "
                              f"conv5_3, found {between.count('pool')}: not VGG16")
    after = [_str(ly, "type") for ly in layers[last + 1:vlad_i]]
    bad = [t for t in after if t in ("relu", "pool", "conv")]
    if bad:
        raise CheckpointError(f"{where}: layers {bad} between conv5_3 and the NetVLAD layer; "
                              "supported: the network cropped at conv5_3 (before its ReLU)")

    w0 = _weights(convs[0][1])
    out0 = int(w0[0].shape[-1]) if w0 and w0[0].ndim == 4 else -1
    if out0 < 0:
        raise CheckpointError(f"{where}: {names[0]}: expected weights S x S x 3 x OUT, got "
                              f"{[tuple(x.shape) for x in w0]}")
    io_ch = chk.vgg16_shapes(out0, where, f"{names[0]} filters")
    state: dict[str, torch.Tensor] = {}
    for (_, ly), name, idx, (cin, cout) in zip(convs, names, chk.vgg16_conv_indices(), io_ch):
        w = _weights(ly)
        if len(w) != 2:
            raise CheckpointError(f"{where}: {name}: expected 2 weight arrays (filters, "
                                  f"biases), got {len(w)}")
        for fld in ("stride", "pad"):
            if hasattr(ly, fld) and not _is_one(getattr(ly, fld)):
                raise CheckpointError(f"{where}: {name}: {fld} {np.asarray(getattr(ly, fld))}"
                                      f", VGG16 has 1")
        filt = chk.expect_weights(w[0], (3, 3, cin, cout), where,
                                  f"{name} filters (S x S x IN x OUT)")
        bias = chk.expect_weights(w[1].reshape(-1) if w[1].size == cout else w[1], (cout,),
                                  where, f"{name} biases")
        state[f"encoder.{idx}.weight"] = torch.from_numpy(
            np.ascontiguousarray(filt.transpose(3, 2, 0, 1)))
        state[f"encoder.{idx}.bias"] = torch.from_numpy(bias)
    d = io_ch[-1][1]
    vw = _weights(layers[vlad_i])
    vname = _str(layers[vlad_i], "name") or f"layers[{vlad_i}]"
    k = int(vw[0].shape[1])
    chk.check_clusters(k, where, f"{vname} assignment filters (D x K)")
    assign = chk.expect_weights(vw[0], (d, k), where, f"{vname} assignment filters (D x K)")
    neg_c = chk.expect_weights(vw[1], (d, k), where, f"{vname} negated centres (D x K)")
    state["pool.conv.weight"] = torch.from_numpy(np.ascontiguousarray(assign.T)[:, :, None, None])
    state["pool.centroids"] = torch.from_numpy(np.ascontiguousarray(-neg_c.T))

    wdim = 0
    if whiten:
        for j in range(vlad_i + 1, len(layers)):
            ly = layers[j]
            if _str(ly, "type") != "conv":
                continue
            ww = _weights(ly)
            wname = _str(ly, "name") or f"layers[{j}]"
            if len(ww) != 2 or ww[0].ndim < 2:
                raise CheckpointError(f"{where}: {wname}: expected the whitening weights "
                                      f"(1 x 1 x {k * d} x OUT, OUT), got "
                                      f"{[tuple(x.shape) for x in ww]}")
            full = tuple(int(n) for n in ww[0].shape)
            if full[-2] != k * d or full[-2] * full[-1] != ww[0].size:
                raise CheckpointError(f"{where}: {wname} whitening matrix (K*D x OUT): "
                                      f"expected shape ({k * d}, OUT) for K = {k}, D = {d}, "
                                      f"got {full}")
            w2: np.ndarray = ww[0].reshape(full[-2], full[-1])  # drop the 1 x 1 of a conv
            wdim = int(w2.shape[1])
            chk.check_whiten(wdim, where, f"{wname} whitening matrix (K*D x OUT)")
            wm = chk.expect_weights(w2, (k * d, wdim), where,
                                    f"{wname} whitening matrix (K*D x OUT)")
            wb = chk.expect_weights(ww[1].reshape(-1) if ww[1].size == wdim else ww[1], (wdim,),
                                    where, f"{wname} whitening bias")
            # MATLAB input index k + K * d -> ganloc's k * D + d
            wt = wm.T.reshape(wdim, d, k).transpose(0, 2, 1).reshape(wdim, k * d)
            state["whiten.weight"] = torch.from_numpy(np.ascontiguousarray(wt))
            state["whiten.bias"] = torch.from_numpy(wb)
            break

    meta = _field(net, "meta", where, "net")
    norm = _field(meta, "normalization", where, "net.meta")
    avg = np.asarray(_field(norm, "averageImage", where, "net.meta.normalization"))
    if avg.dtype.kind not in "fiu":
        raise CheckpointError(f"{where}: net.meta.normalization.averageImage: expected an RGB "
                              f"mean of numbers (3,) or (H, W, 3), got dtype {avg.dtype}"
                              f"{f' ({avg.item()!r})' if avg.size == 1 else ''}")
    avg = avg.astype(np.float64)
    if avg.ndim >= 1 and avg.shape[-1] == 3 and avg.size >= 3:
        pix = avg.reshape(-1, 3)
        if not np.allclose(pix, pix[0]):
            logger.warning("%s: averageImage is not constant; using its pixel (0, 0) as the "
                           "mean (as hloc does)", where)
        mean = tuple(float(v) for v in pix[0])
    else:
        raise CheckpointError(f"{where}: net.meta.normalization.averageImage: expected an RGB "
                              f"mean (3,) or (H, W, 3), got shape {avg.shape}")
    if not all(np.isfinite(mean)):
        raise CheckpointError(f"{where}: net.meta.normalization.averageImage is not finite")
    spec = chk.netvlad_spec(where, backbone="vgg16", width=out0 / 64.0, clusters=k,
                            vlad_bias=False, whiten_dim=wdim, input_scale=255.0, mean=mean,
                            std=(1.0, 1.0, 1.0))
    logger.info("netvlad: %s: MATLAB VGG16 NetVLAD, K = %d, D = %d, whitening %s", where, k, d,
                wdim or "none")
    return chk.build_model(spec, state, where, clusters, whiten_dim)
