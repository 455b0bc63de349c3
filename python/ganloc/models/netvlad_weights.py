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

The MATLAB reader is :mod:`ganloc.models.netvlad_matlab`; the checks all readers share are
:mod:`ganloc.models.netvlad_checks`.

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

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np
import torch

from ganloc._logging import logger
from ganloc.exceptions import ParameterError, check_bool
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec
from ganloc.models.netvlad_checks import (
    PathLike,
    build_model,
    check_clusters,
    check_whiten,
    expect_weights,
    netvlad_spec,
    vgg16_conv_indices,
    vgg16_shapes,
)
from ganloc.models.netvlad_matlab import load_matlab
from ganloc.utils.checkpoint import (
    CheckpointError,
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

Format = Literal["auto", "matlab", "pytorch", "ganloc"]
#: The formats :func:`load_netvlad` reads.
FORMATS = ("auto", "matlab", "pytorch", "ganloc")
_CKPT_KIND = "ganloc.netvlad"
_CKPT_VERSION = 1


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
        return torch.from_numpy(expect_weights(tensors[name], shape, where, name))

    idx = vgg16_conv_indices()
    if "encoder.0.weight" not in tensors:
        raise CheckpointError(f"{where}: missing tensor 'encoder.0.weight' (expected shape "
                              "(64, 3, 3, 3), VGG16's conv1_1)")
    w0 = tensors["encoder.0.weight"]
    out0 = int(w0.shape[0]) if w0.ndim >= 1 else -1
    state: dict[str, torch.Tensor] = {}
    io_ch = vgg16_shapes(out0, where, "encoder.0.weight")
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
    check_clusters(k, where, "pool.centroids")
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
        check_whiten(wdim, where, "WPCA.0.weight")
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
    spec = netvlad_spec(where, backbone="vgg16", width=out0 / 64.0, clusters=k,
                        vlad_bias=has_bias, whiten_dim=wdim)
    logger.info("netvlad: %s: pytorch-NetVlad VGG16, K = %d, D = %d, whitening %s", where, k,
                d, wdim or "none")
    return build_model(spec, state, where, clusters, whiten_dim)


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
    state = {key: torch.from_numpy(expect_weights(sd[key], shape, where, key))
             for key, shape in want.items()}
    extra = sorted(set(sd) - set(want))
    if extra:
        raise CheckpointError(f"{where}: unexpected tensors {extra[:6]}")
    return build_model(spec, state, where, clusters, whiten_dim)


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
