"""Loading the NetVLAD weights users already have, strictly, into a :class:`NetVLADModel`.

Three formats (:func:`detect_format` tells them apart by their first bytes):

``"matlab"`` - the ``*_struct.mat`` exports of Arandjelović's MATLAB NetVLAD networks
(e.g. ``Pitts30K_struct.mat``, ``TokyoTM_struct.mat`` as used by hloc), read with
``scipy.io.loadmat(path, struct_as_record=False, squeeze_me=True)`` (scipy is the optional
extra ``ganloc[netvlad]``). The layout read (after ``squeeze_me``):

* ``net.layers``: a sequence of layer structs with ``type`` / ``name`` / ``weights``;
* the **VGG16 convolutions**: the layers of ``type == "conv"`` before the NetVLAD layer,
  exactly 13, in order conv1_1 .. conv5_3, with ``weights[0]`` of shape S x S x IN x OUT
  (3 x 3 x IN x OUT, MatConvNet's H x W x in x out) and ``weights[1]`` of shape (OUT,);
  they become ``encoder.i.weight = permute(w, [3, 2, 0, 1])`` (OUT x IN x S x S). Between
  them there must be exactly 4 ``"pool"`` layers; ``stride`` / ``pad`` fields, where
  present, must be 1; no ``relu`` / ``pool`` / ``conv`` may follow conv5_3 before NetVLAD
  (the network is cropped at conv5_3, before its ReLU, as in the paper);
* the **NetVLAD layer**: the first non-conv layer after conv5_3 whose ``weights`` are two
  arrays of one shape D x K (hloc's ``net.layers[30]``): ``weights[0]`` the 1x1
  assignment filters (D x K, no bias), ``weights[1]`` the **negated** centres (D x K:
  MATLAB adds it to every descriptor, ``x + weights[1] = x - c``);
* the **whitening** (WPCA) layer: the first ``"conv"`` layer after NetVLAD (hloc's
  ``net.layers[33]``), ``weights[0]`` of shape (1 x 1 x) K*D x OUT and ``weights[1]`` of
  shape (OUT,). Its input is MATLAB's NetVLAD vector, flattened **descriptor-major**
  (column-major ``reshape`` of 1 x K x D: ``index = k + K * d``); ganloc's vector is
  cluster-major (``k * D + d``), so the whitening columns are permuted accordingly;
* ``net.meta.normalization.averageImage``: the mean RGB pixel (3,) (a 1 x 1 x 3 or
  H x W x 3 image is read at pixel (0, 0), as hloc does), subtracted from 0..255 inputs
  (``input_scale = 255``, ``std = 1``).

``"pytorch"`` - checkpoints of the pytorch-NetVlad training code (and of code that keeps
its layout, e.g. Patch-NetVLAD): a ``state_dict`` - on its own or as ``{"state_dict":
..., "epoch": ..., ...}`` - with ``encoder.i.weight`` / ``.bias`` for VGG16's 13
convolutions (``i`` in 0, 2, 5, 7, 10, 12, 14, 17, 19, 21, 24, 26, 28), ``pool.centroids``
(K x D), ``pool.conv.weight`` (K x D x 1 x 1), optional ``pool.conv.bias`` (K,,
``vladv2``) and an optional PCA layer ``WPCA.0.weight`` (OUT x K*D x 1 x 1, or OUT x K*D)
with ``WPCA.0.bias`` (OUT,). ``nn.DataParallel``'s ``module.`` is removed where it wraps the
model (``module.encoder.0.weight``) or one of its parts (``encoder.module.0.weight``,
``pool.module.centroids``), and nowhere else. Loaded
with ``torch.load(..., weights_only=True)`` (NumPy scalars, as in pytorch-NetVlad's
``recalls``, are allowed; nothing that can run code). Inputs are normalised with the
ImageNet statistics, as pytorch-NetVlad trains them.

``"ganloc"`` - a model written by :func:`save_netvlad` (the route-trained variant).

Loading is strict: a missing, unexpected or mis-shaped tensor, weights that are not
floating-point (complex, bool, int), a non-finite value, a network that is not VGG16 up to
conv5_3, or a K / dimension other than one the caller states raises one
:class:`~ganloc.utils.checkpoint.CheckpointError` naming the file, the layer and the expected
shape. Nothing is written.

Memory is bounded before anything is built: a file's tensors may claim no more bytes than
the file holds for them (:func:`~ganloc.utils.checkpoint.check_tensor_storage`: no stride-0
or overlapping views), and the sizes it declares - K, the backbone width, the whitening
dimension, the parameter count - stay within :data:`~ganloc.models.netvlad.MAX_CLUSTERS`,
:data:`~ganloc.models.netvlad.MAX_WIDTH`, :data:`~ganloc.models.netvlad.MAX_WHITEN_DIM` and
:data:`~ganloc.models.netvlad.MAX_PARAMETERS`; every tensor's shape is checked against the
spec before the model is allocated.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Optional, Union

import numpy as np
import torch

from ganloc._logging import logger
from ganloc.exceptions import ParameterError, check_bool
from ganloc.models.netvlad import (
    MAX_CLUSTERS,
    MAX_WHITEN_DIM,
    MAX_WIDTH,
    VGG16_CFG,
    NetVLADModel,
    NetVLADSpec,
)
from ganloc.utils.checkpoint import (
    CheckpointError,
    check_finite_tensors,
    check_tensor_storage,
    load_checkpoint,
    save_checkpoint,
    state_digest,
    verify_digest,
)
from ganloc.utils.files import read_head

__all__ = [
    "FORMATS",
    "detect_format",
    "load_matlab",
    "load_netvlad",
    "load_pytorch",
    "save_netvlad",
    "vgg16_conv_indices",
    "weights_name",
]

PathLike = Union[str, "os.PathLike[str]"]
Format = Literal["auto", "matlab", "pytorch", "ganloc"]
#: The formats :func:`load_netvlad` reads.
FORMATS = ("auto", "matlab", "pytorch", "ganloc")
_CKPT_KIND = "ganloc.netvlad"
_CKPT_VERSION = 1


def vgg16_conv_indices() -> list[int]:
    """Indices of VGG16's 13 convolutions in ``torchvision.models.vgg16().features``."""
    out, i = [], 0
    for v in VGG16_CFG:
        if v == "M":
            i += 1
        else:
            out.append(i)
            i += 2  # conv + ReLU
    return out


def _vgg16_shapes(out0: int, where: str, tensor: str) -> list[tuple[int, int]]:
    """(in, out) channels of VGG16's 13 convolutions scaled to ``out0`` channels in conv1_1.

    Raises:
        CheckpointError: ``out0`` (read from ``tensor`` of the file ``where``) is 0 or above
            64 * :data:`~ganloc.models.netvlad.MAX_WIDTH`.
    """
    if not 1 <= out0 <= 64 * MAX_WIDTH:
        raise CheckpointError(f"{where}: {tensor}: {out0} output channels in conv1_1; expected "
                              f"1..={int(64 * MAX_WIDTH)} (64 for VGG16)")
    spec = NetVLADSpec(backbone="vgg16", width=out0 / 64.0)
    chans = [max(1, int(round(v * spec.width))) for v in VGG16_CFG if not isinstance(v, str)]
    return list(zip([3, *chans[:-1]], chans))


def weights_name(path: PathLike) -> str:
    """The name a weights file gives its report label: ``Pitts30K_struct.mat`` -> ``Pitts30K``.

    The file stem, without a trailing ``_struct`` and the ``.pth`` of ``.pth.tar``.
    """
    name = Path(path).name
    for suffix in (".pth.tar", ".tar", ".pth", ".pt", ".mat"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
            break
    if name.lower().endswith("_struct"):
        name = name[: -len("_struct")]
    return name or Path(path).name


def detect_format(path: PathLike) -> str:
    """``"matlab"``, ``"ganloc"`` or ``"pytorch"`` from the file's first bytes.

    MATLAB files start with the text ``MATLAB``; PyTorch files are zip archives (``PK``) or
    legacy pickles (``0x80``). A zip that :func:`load_checkpoint` reads as a ganloc NetVLAD
    model is ``"ganloc"``; the distinction is made when loading.

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: An empty file or one of no known format.
    """
    p = Path(path)
    head = read_head(p, 128, "netvlad weights")
    if not head:
        raise CheckpointError(f"{p}: empty file (0 bytes), not NetVLAD weights")
    if head.startswith(b"MATLAB"):
        return "matlab"
    if head.startswith(b"PK") or head[:1] == b"\x80":
        return "pytorch"
    raise CheckpointError(f"{p}: not a MATLAB .mat or PyTorch checkpoint (unknown first bytes "
                          f"{head[:8]!r}); expected a NetVLAD *_struct.mat or .pth(.tar)")


# ---------------------------------------------------------------------------- shared checks
def _expect(arr: Any, shape: Sequence[int], where: str, what: str) -> np.ndarray:
    """``arr`` as a float32 array of exactly ``shape``, else a CheckpointError naming it.

    The dtype and shape are checked before anything is copied; weights must be real
    floating-point numbers (not complex, bool or integer).
    """
    if isinstance(arr, torch.Tensor):
        dtype: Any = arr.dtype
        ok = arr.is_floating_point()
    else:
        try:
            arr = np.asarray(arr)
        except Exception as e:  # pragma: no cover - objects numpy cannot convert
            raise CheckpointError(f"{where}: {what}: not an array ({e})") from e
        dtype, ok = arr.dtype, arr.dtype.kind == "f"
    if not ok:
        raise CheckpointError(f"{where}: {what}: expected floating-point weights of shape "
                              f"{tuple(shape)}, got dtype {dtype}")
    if tuple(arr.shape) != tuple(shape):
        raise CheckpointError(f"{where}: {what}: expected shape {tuple(shape)}, got "
                              f"{tuple(arr.shape)}")
    a = (arr.detach().cpu().float().numpy() if isinstance(arr, torch.Tensor)
         else arr.astype(np.float32))
    if not np.isfinite(a).all():
        raise CheckpointError(f"{where}: {what}: holds NaN/Inf values: corrupted weights")
    return a


def _spec(where: str, **kw: Any) -> NetVLADSpec:
    """``NetVLADSpec(**kw)`` of the network in the file ``where``; a CheckpointError naming it."""
    try:
        return NetVLADSpec(**kw)
    except (ParameterError, TypeError) as e:
        raise CheckpointError(f"{where}: the network it holds is not a valid NetVLAD: "
                              f"{e}") from e


def _check_clusters(k: int, where: str, tensor: str) -> None:
    if not 1 <= k <= MAX_CLUSTERS:
        raise CheckpointError(f"{where}: {tensor}: K = {k} clusters; expected 1..={MAX_CLUSTERS}")


def _check_whiten(dim: int, where: str, tensor: str) -> None:
    if not 1 <= dim <= MAX_WHITEN_DIM:
        raise CheckpointError(f"{where}: {tensor}: a whitening to {dim} dimensions; expected "
                              f"1..={MAX_WHITEN_DIM}")


def _finish(spec: NetVLADSpec, state: dict[str, torch.Tensor], where: str,
            clusters: Optional[int], whiten_dim: Optional[int]) -> NetVLADModel:
    """Check the stated K / output dimension and every tensor's shape, then build and load.

    The model is allocated only after every check, and ``state`` is loaded strictly.
    """
    if clusters is not None and clusters != spec.clusters:
        raise CheckpointError(f"{where}: the NetVLAD layer has K = {spec.clusters} clusters, "
                              f"expected {clusters}")
    if whiten_dim is not None and whiten_dim != spec.output_dim:
        raise CheckpointError(f"{where}: the descriptor has {spec.output_dim} dimensions"
                              f"{' (whitened)' if spec.whiten_dim else ' (no whitening layer)'}"
                              f", expected {whiten_dim}")
    check_finite_tensors(state, where)
    want = spec.parameter_shapes()
    missing = sorted(set(want) - set(state))
    extra = sorted(set(state) - set(want))
    if missing or extra:  # pragma: no cover - the format readers fill every tensor
        raise CheckpointError(f"{where}: tensors missing {missing} / unexpected {extra}")
    for k, shape in want.items():
        if tuple(state[k].shape) != shape:  # pragma: no cover - checked by readers
            raise CheckpointError(f"{where}: {k}: expected shape {shape}, got "
                                  f"{tuple(state[k].shape)}")
    model = NetVLADModel(spec)  # only now: every size is bounded and every shape checked
    model.load_state_dict(state, strict=True)
    return model.eval()


# ---------------------------------------------------------------------------- MATLAB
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
    """A MATLAB NetVLAD ``*_struct.mat`` export (layout: the module docstring).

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
    io_ch = _vgg16_shapes(out0, where, f"{names[0]} filters")
    state: dict[str, torch.Tensor] = {}
    for (_, ly), name, idx, (cin, cout) in zip(convs, names, vgg16_conv_indices(), io_ch):
        w = _weights(ly)
        if len(w) != 2:
            raise CheckpointError(f"{where}: {name}: expected 2 weight arrays (filters, "
                                  f"biases), got {len(w)}")
        for fld in ("stride", "pad"):
            if hasattr(ly, fld) and not _is_one(getattr(ly, fld)):
                raise CheckpointError(f"{where}: {name}: {fld} {np.asarray(getattr(ly, fld))}"
                                      f", VGG16 has 1")
        filt = _expect(w[0], (3, 3, cin, cout), where, f"{name} filters (S x S x IN x OUT)")
        bias = _expect(w[1].reshape(-1) if w[1].size == cout else w[1], (cout,), where,
                       f"{name} biases")
        state[f"encoder.{idx}.weight"] = torch.from_numpy(
            np.ascontiguousarray(filt.transpose(3, 2, 0, 1)))
        state[f"encoder.{idx}.bias"] = torch.from_numpy(bias)
    d = io_ch[-1][1]
    vw = _weights(layers[vlad_i])
    vname = _str(layers[vlad_i], "name") or f"layers[{vlad_i}]"
    k = int(vw[0].shape[1])
    _check_clusters(k, where, f"{vname} assignment filters (D x K)")
    assign = _expect(vw[0], (d, k), where, f"{vname} assignment filters (D x K)")
    neg_c = _expect(vw[1], (d, k), where, f"{vname} negated centres (D x K)")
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
            _check_whiten(wdim, where, f"{wname} whitening matrix (K*D x OUT)")
            wm = _expect(w2, (k * d, wdim), where, f"{wname} whitening matrix (K*D x OUT)")
            wb = _expect(ww[1].reshape(-1) if ww[1].size == wdim else ww[1], (wdim,), where,
                         f"{wname} whitening bias")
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
    spec = _spec(where, backbone="vgg16", width=out0 / 64.0, clusters=k, vlad_bias=False,
                 whiten_dim=wdim, input_scale=255.0, mean=mean, std=(1.0, 1.0, 1.0))
    logger.info("netvlad: %s: MATLAB VGG16 NetVLAD, K = %d, D = %d, whitening %s", where, k, d,
                wdim or "none")
    return _finish(spec, state, where, clusters, whiten_dim)


# ---------------------------------------------------------------------------- PyTorch
def _numpy_safe_globals() -> list[Any]:
    """NumPy scalars and dtypes (data only) for ``weights_only`` loading."""
    core = getattr(np, "_core", None) or np.core
    out: list[Any] = [core.multiarray.scalar, np.dtype]
    for t in (np.float64, np.float32, np.float16, np.int64, np.int32, np.bool_):
        out.append(type(np.dtype(t)))
    return out


def _torch_load(p: Path) -> Any:
    try:
        with torch.serialization.safe_globals(_numpy_safe_globals()):
            obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # RuntimeError, UnpicklingError, EOFError, zip errors, ...
        raise CheckpointError(f"{p}: cannot be loaded as a weights-only PyTorch checkpoint "
                              f"(truncated, corrupted or holding objects other than tensors): "
                              f"{str(e).splitlines()[0] if str(e) else type(e).__name__}"
                              ) from e
    check_tensor_storage(obj, str(p))
    return obj


#: The parts of a NetVLAD model that pytorch-NetVlad may wrap in ``nn.DataParallel``.
_PARALLEL_PARTS = ("encoder", "pool", "WPCA")


def _strip_parallel(key: str) -> str:
    """``key`` without ``nn.DataParallel``'s ``module.``, where DataParallel puts it.

    That is as a prefix (the whole model wrapped) or right after the name of one of
    :data:`_PARALLEL_PARTS` (that part wrapped); a ``module`` anywhere else stays.
    """
    parts = key.split(".")
    if parts[0] == "module" and len(parts) > 1:
        parts = parts[1:]
    if len(parts) > 2 and parts[0] in _PARALLEL_PARTS and parts[1] == "module":
        parts = [parts[0], *parts[2:]]
    return ".".join(parts)


def load_pytorch(path: PathLike, *, whiten: bool = True, clusters: Optional[int] = None,
                 whiten_dim: Optional[int] = None,
                 obj: Optional[Mapping[str, Any]] = None) -> NetVLADModel:
    """A pytorch-NetVlad checkpoint (layout: the module docstring).

    Args:
        path: The ``.pth`` / ``.pth.tar`` file.
        whiten: Use the ``WPCA`` layer when the checkpoint has one.
        clusters: The K the caller expects (None: the file's).
        whiten_dim: The descriptor dimension the caller expects (None: the file's).
        obj: The already loaded file contents (internal: :func:`load_netvlad`).

    Returns:
        The model in eval mode, on the CPU.

    Raises:
        FileNotFoundError: No such file.
        CheckpointError: Unreadable, truncated, another network, a missing, unexpected or
            mis-shaped tensor.
    """
    check_bool(whiten, "whiten")
    p = Path(path)
    where = str(p)
    if obj is None:
        if not p.is_file():
            raise FileNotFoundError(f"netvlad weights: file not found: {p}")
        obj = _torch_load(p)
    if not isinstance(obj, Mapping):
        raise CheckpointError(f"{where}: expected a state_dict or {{'state_dict': ...}}, got "
                              f"{type(obj).__name__}")
    sd = obj.get("state_dict", obj)
    if not isinstance(sd, Mapping):
        raise CheckpointError(f"{where}: 'state_dict' is a {type(sd).__name__}, not a dict")
    check_tensor_storage(sd, where)  # (again, for an ``obj`` from elsewhere: nothing is copied)
    tensors: dict[str, Any] = {}
    for key, v in sd.items():
        name = _strip_parallel(str(key))
        if name in tensors:
            raise CheckpointError(f"{where}: two tensors are {name!r} once nn.DataParallel's "
                                  f"'module.' is removed (one of them {key!r})")
        tensors[name] = v
    bad = [k for k, v in tensors.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{where}: state_dict entries {bad[:5]} are not tensors")
    if not any(k.startswith("pool.") for k in tensors):
        raise CheckpointError(f"{where}: no 'pool.*' (NetVLAD) tensors; keys start with "
                              f"{sorted({k.split('.')[0] for k in tensors})}: not a "
                              "pytorch-NetVlad checkpoint")

    def get(name: str, shape: Sequence[int]) -> torch.Tensor:
        if name not in tensors:
            raise CheckpointError(f"{where}: missing tensor {name!r} (expected shape "
                                  f"{tuple(shape)})")
        return torch.from_numpy(_expect(tensors[name], shape, where, name))

    idx = vgg16_conv_indices()
    if "encoder.0.weight" not in tensors:
        raise CheckpointError(f"{where}: missing tensor 'encoder.0.weight' (expected shape "
                              "(64, 3, 3, 3), VGG16's conv1_1)")
    w0 = tensors["encoder.0.weight"]
    out0 = int(w0.shape[0]) if w0.ndim >= 1 else -1
    state: dict[str, torch.Tensor] = {}
    io_ch = _vgg16_shapes(out0, where, "encoder.0.weight")
    for i, (cin, cout) in zip(idx, io_ch):
        state[f"encoder.{i}.weight"] = get(f"encoder.{i}.weight", (cout, cin, 3, 3))
        state[f"encoder.{i}.bias"] = get(f"encoder.{i}.bias", (cout,))
    d = io_ch[-1][1]
    cent = tensors.get("pool.centroids")
    if cent is None or cent.ndim != 2:
        raise CheckpointError(f"{where}: missing tensor 'pool.centroids' (expected shape "
                              f"(K, {d}))" if cent is None else
                              f"{where}: pool.centroids: expected shape (K, {d}), got "
                              f"{tuple(cent.shape)}")
    k = int(cent.shape[0])
    _check_clusters(k, where, "pool.centroids")
    state["pool.centroids"] = get("pool.centroids", (k, d))
    state["pool.conv.weight"] = get("pool.conv.weight", (k, d, 1, 1))
    has_bias = "pool.conv.bias" in tensors
    if has_bias:
        state["pool.conv.bias"] = get("pool.conv.bias", (k,))
    wdim = 0
    wkeys = [key for key in tensors if key.startswith("WPCA.")]
    if wkeys and whiten:
        w = tensors.get("WPCA.0.weight")
        if w is None:
            raise CheckpointError(f"{where}: missing tensor 'WPCA.0.weight' (expected shape "
                                  f"(OUT, {k * d}, 1, 1)); has {sorted(wkeys)}")
        wdim = int(w.shape[0]) if w.ndim >= 1 else 0
        _check_whiten(wdim, where, "WPCA.0.weight")
        shape = (wdim, k * d, 1, 1) if w.ndim == 4 else (wdim, k * d)
        state["whiten.weight"] = get("WPCA.0.weight", shape).reshape(wdim, k * d)
        state["whiten.bias"] = get("WPCA.0.bias", (wdim,))
    known = {f"encoder.{i}.{s}" for i in idx for s in ("weight", "bias")}
    known |= {"pool.centroids", "pool.conv.weight", "pool.conv.bias", *wkeys}
    extra = sorted(set(tensors) - known)
    if extra:
        raise CheckpointError(f"{where}: unexpected tensors {extra[:6]}"
                              f"{' ...' if len(extra) > 6 else ''}: not VGG16 cropped at "
                              "conv5_3 + NetVLAD (+ WPCA)")
    spec = _spec(where, backbone="vgg16", width=out0 / 64.0, clusters=k, vlad_bias=has_bias,
                 whiten_dim=wdim)
    logger.info("netvlad: %s: pytorch-NetVlad VGG16, K = %d, D = %d, whitening %s", where, k,
                d, wdim or "none")
    return _finish(spec, state, where, clusters, whiten_dim)


# ---------------------------------------------------------------------------- ganloc's own
def save_netvlad(path: PathLike, model: NetVLADModel,
                 extra: Optional[Mapping[str, Any]] = None) -> Path:
    """Write a model-only checkpoint (spec + weights + digest) atomically, weights_only-safe.

    Args:
        path: Destination (its folder is created).
        model: The model.
        extra: More plain entries (e.g. the training config).

    Returns:
        The path.
    """
    if not isinstance(model, NetVLADModel):
        raise TypeError(f"model: expected a NetVLADModel, got {type(model).__name__}")
    state: dict[str, Any] = {"kind": _CKPT_KIND, "version": _CKPT_VERSION,
                             "spec": model.spec.to_dict(),
                             "model": {k: v.detach().cpu() for k, v in
                                       model.state_dict().items()}}
    if extra:
        state.update(extra)
    state["digest"] = state_digest(state)
    return save_checkpoint(path, state)


def _load_ganloc(obj: Mapping[str, Any], where: str, clusters: Optional[int],
                 whiten_dim: Optional[int]) -> NetVLADModel:
    """A :func:`save_netvlad` file (its tensors' storage already checked by the caller)."""
    verify_digest(obj, where)
    if "spec" not in obj or "model" not in obj:
        raise CheckpointError(f"{where}: a ganloc NetVLAD checkpoint without spec / model")
    if not isinstance(obj["spec"], Mapping) or not isinstance(obj["model"], Mapping):
        raise CheckpointError(f"{where}: spec / model are not dicts")
    try:
        spec = NetVLADSpec.from_dict(obj["spec"])
    except (ParameterError, TypeError) as e:
        raise CheckpointError(f"{where}: bad NetVLAD spec: {e}") from e
    want = spec.parameter_shapes()  # from the spec alone: nothing is allocated yet
    sd = obj["model"]
    for key, shape in want.items():
        if key not in sd:
            raise CheckpointError(f"{where}: missing tensor {key!r} (expected shape {shape})")
    state = {key: torch.from_numpy(_expect(sd[key], shape, where, key))
             for key, shape in want.items()}
    extra = sorted(set(sd) - set(want))
    if extra:
        raise CheckpointError(f"{where}: unexpected tensors {extra[:6]}")
    return _finish(spec, state, where, clusters, whiten_dim)


def load_netvlad(path: PathLike, format: str = "auto", *, whiten: bool = True,
                 clusters: Optional[int] = None, whiten_dim: Optional[int] = None,
                 device: Optional[str] = "cpu") -> NetVLADModel:
    """Load NetVLAD weights of any supported format.

    Args:
        path: The weights file.
        format: ``"auto"`` (detected from the first bytes), ``"matlab"``, ``"pytorch"`` or
            ``"ganloc"``.
        whiten: Use the file's whitening layer when it has one (ganloc models keep theirs).
        clusters: The K the caller expects (None: the file's).
        whiten_dim: The descriptor dimension the caller expects (None: the file's).
        device: Where to put the model.

    Returns:
        The :class:`NetVLADModel` in eval mode.

    Raises:
        ParameterError: Unknown ``format``.
        FileNotFoundError: No such file.
        CheckpointError: See :func:`load_matlab` / :func:`load_pytorch`.
    """
    from ganloc.utils import resolve_device

    check_bool(whiten, "whiten")
    if format not in FORMATS:
        raise ParameterError(f"format: expected one of {list(FORMATS)}, got {format!r}")
    p = Path(path)
    fmt = detect_format(p) if format == "auto" else format
    if not p.is_file():
        raise FileNotFoundError(f"netvlad weights: file not found: {p}")
    if fmt == "matlab":
        model = load_matlab(p, whiten=whiten, clusters=clusters, whiten_dim=whiten_dim)
    else:
        obj = load_checkpoint(p) if fmt == "ganloc" else _torch_load(p)
        if isinstance(obj, Mapping) and obj.get("kind") == _CKPT_KIND:
            model = _load_ganloc(obj, str(p), clusters, whiten_dim)
        elif fmt == "ganloc":
            raise CheckpointError(f"{p}: not a ganloc NetVLAD checkpoint (kind "
                                  f"{obj.get('kind')!r})")
        else:
            model = load_pytorch(p, whiten=whiten, clusters=clusters, whiten_dim=whiten_dim,
                                 obj=obj)
    return model.to(resolve_device(device))
