"""The SSIM score matrix in PyTorch: ``ganloc.score_matrix(..., device="cuda")``.

The same formulation as the Rust core (``rust/src/ssim.rs``), written as dense tensor
operations for an accelerator:

* Per map, once (float64 on the device): the min-max normalisation, the division by
  ``data_range``, the map's mean, its local means ``mu = w * x`` and local variances
  ``n (w * x'^2 - (w * x')^2)`` of the mean-centred map ``x'`` over the valid region
  (about each window's own mean where that would cancel: :data:`RECOMPUTE_RISK`), ``x'`` rounded to
  float32, its local sums ``S = w' * x'`` under the window ``w'`` that the float32 filter
  coefficients realise exactly, and which of its windows are flat (hold a single value).
* Per pair, only the cross term ``v = w' * (a' b')``, in float32, as two banded matrix
  products of the (query, database) product maps, in the *difference form* of the Rust
  kernel: each pass sums ``coef[m] * (p(c + m) - p(c + m - 1))`` (small on smooth regions)
  and adds the centre value ``p(c + R)`` last, so a pass costs about one rounding. The
  covariance is ``n (v - Sa Sb)``, exactly 0 on a window where either map is flat, and the
  SSIM formula is applied per valid pixel and averaged in float64.

The product maps are formed ``bq x bd`` pairs at a time, sized to :data:`CHUNK_BYTES`, and
per-map statistics are kept for one block of queries and one block of database maps (sized
to :data:`MAP_BYTES`), so the device memory in use is bounded whatever Q and D. Matrix
products run in IEEE float32 (TF32 and reduced-precision CPU products are switched off for
the call and restored: process-wide settings, so a concurrent torch matmul in another thread
also runs in IEEE float32 meanwhile).

This module imports torch; :mod:`ganloc.evaluation.ssim` imports it only when a ``device``
is given, so ``import ganloc`` stays free of torch. The arguments are validated there, by
the Rust core (one validation path); the functions here assume valid input.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any, Union

import numpy as np
import numpy.typing as npt
import torch

from ganloc.exceptions import ParameterError

__all__ = ["CHUNK_BYTES", "MAP_BYTES", "RECOMPUTE_RISK", "Plan", "TorchSsim", "plan",
           "resolve_device", "score_matrix_torch"]

#: Bytes of per-pair intermediate tensors (product maps, their filtered versions, the SSIM
#: map) formed at a time, per device type: large on a GPU (few, long kernels), small on the
#: CPU, where chunks that stay in cache run ~3x faster (measured at 64 x 64: 16 MiB chunks
#: 21k pairs/s on one core, 256 MiB ones 7k).
CHUNK_BYTES: dict[str, int] = {"cuda": 256 << 20, "cpu": 16 << 20}

#: Bytes of per-map statistics (with their float64 temporaries) kept per side at a time.
MAP_BYTES = 256 << 20

#: Pixels whose local second moment exceeds this multiple of their local variance (+ C2 / 2)
#: get their variance recomputed about the window's own mean (``RECOMPUTE_RISK`` in
#: ``rust/src/ssim/pack.rs``): plateaus far from the map's mean, where ``w * x^2 - mu^2``
#: would cancel.
RECOMPUTE_RISK = 1e5

#: Windows recomputed per tensor operation there (bounds that step's memory, 8 win^2 bytes each).
_RECOMPUTE_CHUNK = 1 << 16


def resolve_device(device: Any) -> torch.device:
    """``device`` as a usable :class:`torch.device`: the CPU or an available CUDA device.

    Args:
        device: A ``str`` such as ``"cpu"``, ``"cuda"``, ``"cuda:1"``, or a
            :class:`torch.device`.

    Returns:
        The device (``"cuda"`` resolved to the current CUDA device).

    Raises:
        TypeError: ``device`` is neither a str nor a torch.device.
        ParameterError: An unknown device string, a device type other than CPU and CUDA,
            or a CUDA device that is not available here.
    """
    if isinstance(device, bool) or not isinstance(device, (str, torch.device)):
        raise TypeError(f"device: expected a str or torch.device, got {type(device).__name__}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise ParameterError(f"device: not a device name ({device!r}): {e}") from None
    if dev.type == "cpu":
        return torch.device("cpu")
    if dev.type != "cuda":
        raise ParameterError(f"device: must be 'cpu' or a CUDA device, got {str(dev)!r}")
    if not torch.cuda.is_available():
        raise ParameterError(
            f"device: {str(dev)!r} requested, but CUDA is not available here (torch "
            f"{torch.__version__}); use device='cpu' or device=None (the Rust path)")
    n = torch.cuda.device_count()
    index = torch.cuda.current_device() if dev.index is None else dev.index
    if not 0 <= index < n:
        raise ParameterError(f"device: {str(dev)!r} does not exist ({n} CUDA device(s) here)")
    return torch.device("cuda", index)


@dataclass(frozen=True)
class TorchSsim:
    """Resolved SSIM constants (from options the Rust core has already validated).

    Attributes:
        win: Window side (odd).
        w64: The 1-D window, shape (win,), float64, summing to 1 (the 2-D window is its
            outer product).
        coef32: Difference-form coefficients, shape (win,), float32 values (entry 0
            unused): ``coef[m] = sum(w[m:])`` for ``m > win // 2``, ``-sum(w[:m])`` else.
        w_kernel: The 1-D window ``coef32`` realises exactly, shape (win,), float64.
        cov_norm: Covariance factor n: 1 (Gaussian), ``N / (N - 1)`` (uniform, N = win^2).
        c1: ``k1 ** 2`` (the constants of the maps divided by ``data_range``).
        c2: ``k2 ** 2``.
        data_range: Dynamic range L.
        normalize: Min-max normalise each map first.
    """

    win: int
    w64: npt.NDArray[np.float64]
    coef32: npt.NDArray[np.float32]
    w_kernel: npt.NDArray[np.float64]
    cov_norm: float
    c1: float
    c2: float
    data_range: float
    normalize: bool

    @classmethod
    def from_options(cls, *, window: str, win_size: int | None, sigma: float,
                     data_range: float, normalize: bool, k1: float, k2: float) -> TorchSsim:
        """The constants of validated ``score_matrix`` options (as ``SsimParams::kernel``).

        Args:
            window: ``"gaussian"`` or ``"uniform"``.
            win_size: Odd window side, or ``None`` for the window's default.
            sigma: Gaussian standard deviation.
            data_range: Dynamic range L.
            normalize: Min-max normalise each map first.
            k1: SSIM constant K1.
            k2: SSIM constant K2.

        Returns:
            The resolved constants.
        """
        sigma = float(sigma)
        if win_size is not None:
            win = int(win_size)
        elif window == "gaussian":
            win = 2 * int(np.floor(3.5 * sigma + 0.5)) + 1
        else:
            win = 7
        if window == "gaussian":
            x = np.arange(win, dtype=np.float64) - win // 2
            raw = np.exp(-0.5 * x * x / (sigma * sigma))
            w64 = raw / raw.sum()
            cov_norm = 1.0
        else:
            w64 = np.full(win, 1.0 / win)
            cov_norm = win * win / (win * win - 1.0)
        r = win // 2
        coef = np.zeros(win, dtype=np.float32)
        for m in range(1, win):
            coef[m] = np.float32(w64[m:].sum() if m > r else -w64[:m].sum())
        c64 = np.append(coef.astype(np.float64), 0.0)
        w_kernel = np.array([float(j == r) + c64[j] - c64[j + 1] for j in range(win)])
        return cls(win=win, w64=w64, coef32=coef, w_kernel=w_kernel, cov_norm=cov_norm,
                   c1=float(k1) ** 2, c2=float(k2) ** 2, data_range=float(data_range),
                   normalize=bool(normalize))


def _band(weights: npt.NDArray[Any], n: int, dtype: torch.dtype,
          device: torch.device) -> torch.Tensor:
    """The (n, n - len(weights) + 1) banded matrix ``B[c + k, c] = weights[k]``.

    ``x @ B`` filters the rows of ``x`` (length n) over the valid positions.
    """
    k = len(weights)
    nv = n - k + 1
    b = np.zeros((n, nv), dtype=np.float64)
    cols = np.arange(nv)
    for i, wk in enumerate(weights):
        b[cols + i, cols] = wk
    return torch.from_numpy(b).to(device=device, dtype=dtype)


@dataclass
class _Bands:
    """The banded filter matrices of one map size on one device."""

    h64: torch.Tensor  # (H, Hv) float64, w64: valid filter down the columns (transposed use)
    w64: torch.Tensor  # (W, Wv) float64, w64: along the rows
    hk: torch.Tensor  # (H, Hv) float64, w_kernel
    wk: torch.Tensor  # (W, Wv) float64, w_kernel
    dh_t: torch.Tensor  # (Hv, H - 1) float32, difference-form coefficients (transposed)
    dw: torch.Tensor  # (W - 1, Wv) float32
    c1: torch.Tensor  # () float32 C1, C2 on the device (no host copy per chunk)
    c2: torch.Tensor


def _bands(k: TorchSsim, h: int, w: int, device: torch.device) -> _Bands:
    f64, f32 = torch.float64, torch.float32
    coef = k.coef32[1:]  # D(c + m) = p(c + m) - p(c + m - 1) sits at index c + m - 1
    return _Bands(h64=_band(k.w64, h, f64, device), w64=_band(k.w64, w, f64, device),
                  hk=_band(k.w_kernel, h, f64, device), wk=_band(k.w_kernel, w, f64, device),
                  dh_t=_band(coef, h - 1, f32, device).T.contiguous(),
                  dw=_band(coef, w - 1, f32, device),
                  c1=torch.tensor(k.c1, dtype=f32, device=device),
                  c2=torch.tensor(k.c2, dtype=f32, device=device))


def _filter64(x: torch.Tensor, bh: torch.Tensor, bw: torch.Tensor) -> torch.Tensor:
    """Valid separable filter of (M, H, W) float64 maps: (M, Hv, Wv)."""
    return torch.einsum("ho,mhv->mov", bh, x @ bw)


@dataclass
class _MapStats:
    """Per-map quantities of a block of M maps, on the device, float32, rows outermost.

    ``centred``: (H, M, W), the mean-centred maps. The others are (Hv, M, Wv), over the
    valid region: ``mu`` local means; ``mu_sq`` their squares + C1 / 2 and ``var`` local
    variances + C2 / 2 (so a pair's SSIM denominators are sums of the two maps' terms);
    ``s`` local sums of ``centred`` under the kernel's window; ``open`` 1 where the window
    holds more than one value, else 0; ``open2`` that times 2 n.
    """

    centred: torch.Tensor
    mu: torch.Tensor
    mu_sq: torch.Tensor
    var: torch.Tensor
    s: torch.Tensor
    open: torch.Tensor
    open2: torch.Tensor

    def block(self, i: int, j: int) -> _MapStats:
        """Maps ``i:j`` of the block (views)."""
        return _MapStats(*(t[:, i:j] for t in (self.centred, self.mu, self.mu_sq, self.var,
                                                self.s, self.open, self.open2)))


def _rows_outer(x: torch.Tensor) -> torch.Tensor:
    """(M, H, W) -> contiguous (H, M, W) float32."""
    return x.to(torch.float32).permute(1, 0, 2).contiguous()


def _recompute_risky(var: torch.Tensor, x: torch.Tensor, cmu: torch.Tensor,
                     k: TorchSsim) -> None:
    """Recompute ``var`` (in place) about the local means where it may have cancelled.

    Wherever the separable ``w * x^2 - mu^2`` of the centred maps ``x`` may cancel
    (``pixel_risk`` > ``RECOMPUTE_RISK`` in ``rust/src/ssim/pack.rs``), the two-pass
    ``n sum w (x - mu)^2`` of that window replaces it.
    """
    v = var.clamp(min=0.0)
    risky = (cmu * cmu + v / k.cov_norm) > RECOMPUTE_RISK * (v + 0.5 * k.c2)
    if not bool(risky.any()):
        return
    win = k.win
    w1 = torch.as_tensor(k.w64, dtype=torch.float64, device=x.device)
    w2 = w1[:, None] * w1[None, :]
    windows = x.unfold(1, win, 1).unfold(2, win, 1)  # (M, Hv, Wv, win, win), a view
    where = risky.nonzero(as_tuple=True)
    for i in range(0, where[0].numel(), _RECOMPUTE_CHUNK):
        m, r, c = (t[i:i + _RECOMPUTE_CHUNK] for t in where)
        d = windows[m, r, c] - cmu[m, r, c][:, None, None]
        var[m, r, c] = k.cov_norm * (w2 * d * d).sum(dim=(1, 2))


def _map_stats(maps: npt.NDArray[np.floating[Any]], k: TorchSsim, bands: _Bands,
               device: torch.device) -> _MapStats:
    """Statistics of (M, H, W) host maps, computed in float64 on ``device``.

    As ``map_stats``, ``kernel_view`` and ``flat_windows`` in ``rust/src/ssim/pack.rs``.
    """
    with warnings.catch_warnings():  # read-only inputs (memory maps): the view is only read
        warnings.filterwarnings("ignore", "The given NumPy array is not writable")
        host = torch.from_numpy(np.ascontiguousarray(maps))
    x = host.to(device).to(torch.float64)
    if k.normalize:
        lo = x.amin(dim=(1, 2), keepdim=True)
        hi = x.amax(dim=(1, 2), keepdim=True)
        span = torch.where(hi > lo, hi - lo, 1.0)
        x = torch.where(hi > lo, (x - lo) / span, 0.0)
    if k.data_range != 1.0:
        x = x / k.data_range
    mean = x.mean(dim=(1, 2), keepdim=True)
    x = x - mean  # no product sees the values' offset from zero
    cmu = _filter64(x, bands.h64, bands.w64)
    var = k.cov_norm * (_filter64(x * x, bands.h64, bands.w64) - cmu * cmu)
    _recompute_risky(var, x, cmu, k)
    mu = cmu + mean
    centred = x.to(torch.float32)
    del x, cmu
    s = _filter64(centred.to(torch.float64), bands.hk, bands.wk)
    # A window is flat where its (separable) running maximum equals its minimum.
    win = k.win
    hi32 = centred.unfold(2, win, 1).amax(-1).unfold(1, win, 1).amax(-1)
    lo32 = centred.unfold(2, win, 1).amin(-1).unfold(1, win, 1).amin(-1)
    is_open = (hi32 != lo32).to(torch.float64)
    return _MapStats(centred=_rows_outer(centred), mu=_rows_outer(mu),
                     mu_sq=_rows_outer(mu * mu + 0.5 * k.c1), var=_rows_outer(var + 0.5 * k.c2),
                     s=_rows_outer(s), open=_rows_outer(is_open),
                     open2=_rows_outer((2.0 * k.cov_norm) * is_open))


def _pair_chunk(q: _MapStats, d: _MapStats, k: TorchSsim, bands: _Bands) -> torch.Tensor:
    """Mean SSIM of every (query, database) pair of two small blocks: (bq, bd) float32.

    The pair tensors are laid out (rows, bq, bd, columns), so that both filter passes are
    single matrix products over contiguous memory.
    """
    a, b = q.centred, d.centred  # (H, bq, W), (H, bd, W)
    h, bq, bd, w = a.shape[0], a.shape[1], b.shape[1], a.shape[2]
    r = k.win // 2
    hv, wv = h - 2 * r, w - 2 * r
    n = bq * bd
    p = (a[:, :, None, :] * b[:, None, :, :]).view(h, n, w)
    # Horizontal pass in difference form: the differences first, the centre value last.
    hz = torch.diff(p, dim=2) @ bands.dw  # (h, n, wv)
    hz += p[:, :, r:r + wv]
    del p
    v = (bands.dh_t @ torch.diff(hz, dim=0).view(h - 1, n * wv)).view(hv, n, wv)
    v += hz[r:r + hv]
    del hz
    v = v.view(hv, bq, bd, wv)

    def qs(t: torch.Tensor) -> torch.Tensor:
        return t[:, :, None, :]

    def ds(t: torch.Tensor) -> torch.Tensor:
        return t[:, None, :, :]

    # 2 n (v - Sa Sb) + C2, with the covariance exactly 0 where either window is flat.
    cov = v.addcmul_(qs(q.s), ds(d.s), value=-1.0).mul_(qs(q.open))
    a2 = torch.addcmul(bands.c2, cov, ds(d.open2), out=cov)
    num = torch.addcmul(bands.c1, qs(q.mu), ds(d.mu), value=2.0).mul_(a2)
    den = torch.add(qs(q.mu_sq), ds(d.mu_sq))
    den.mul_(torch.add(qs(q.var), ds(d.var), out=a2))
    num.div_(den)
    mean = num.sum(dim=(0, 3), dtype=torch.float64) / float(hv * wv)
    return mean.to(torch.float32)


@contextlib.contextmanager
def _ieee_matmul() -> Iterator[None]:
    """Full float32 precision for the matrix products inside the block.

    No TF32 on CUDA, no bfloat16 in oneDNN on the CPU; the previous settings are restored.
    """
    slots = [getattr(getattr(torch.backends, name, None), "matmul", None)
             for name in ("cuda", "mkldnn")]
    fine = [s for s in slots if s is not None and hasattr(s, "fp32_precision")]
    if fine:
        old = [s.fp32_precision for s in fine]
        try:
            for s in fine:
                s.fp32_precision = "ieee"
            yield
        finally:
            for s, o in zip(fine, old):
                s.fp32_precision = o
    else:  # torch before the fp32_precision settings
        prec, tf32 = torch.get_float32_matmul_precision(), torch.backends.cuda.matmul.allow_tf32
        try:
            torch.set_float32_matmul_precision("highest")
            torch.backends.cuda.matmul.allow_tf32 = False
            yield
        finally:
            torch.set_float32_matmul_precision(prec)
            torch.backends.cuda.matmul.allow_tf32 = tf32


@dataclass(frozen=True)
class Plan:
    """How a (Q, D) problem is split.

    Attributes:
        map_block: Maps whose statistics are kept on the device per side at a time.
        bq: Queries per pair chunk.
        bd: Database maps per pair chunk.
    """

    map_block: int
    bq: int
    bd: int


def plan(nq: int, nd: int, h: int, w: int, chunk_bytes: int, map_bytes: int = MAP_BYTES) -> Plan:
    """Block and chunk sizes for ``nq`` x ``nd`` maps of ``h`` x ``w``.

    Args:
        nq: Number of queries.
        nd: Number of database maps.
        h: Map height.
        w: Map width.
        chunk_bytes: Budget of one pair chunk's intermediate tensors.
        map_bytes: Budget of one block of per-map statistics (with float64 temporaries).

    Returns:
        The plan (every size at least 1).
    """
    per_map = 8 * 8 * h * w  # peak of the statistics with their float64 temporaries
    map_block = max(1, map_bytes // per_map)
    per_pair = 4 * 3 * h * w  # product map, its differences and filtered rows, in float32
    bd = max(1, min(nd, map_block, chunk_bytes // per_pair))
    bq = max(1, min(nq, map_block, chunk_bytes // (per_pair * bd)))
    return Plan(map_block=map_block, bq=bq, bd=bd)


def score_matrix_torch(q: npt.NDArray[np.floating[Any]], db: npt.NDArray[np.floating[Any]],
                       k: TorchSsim, device: torch.device,
                       out: Union[npt.NDArray[np.float32], None] = None,
                       chunk_bytes: Union[int, None] = None,
                       map_bytes: Union[int, None] = None) -> npt.NDArray[np.float32]:
    """Fill a (Q, D) score matrix with mean SSIM computed by torch on ``device``.

    Args:
        q: Query maps, shape (Q, H, W), float32 or float64, validated (finite, in range).
        db: Database maps, shape (D, H, W), same H and W, validated.
        k: Resolved constants.
        device: Where to compute (:func:`resolve_device`).
        out: Writable float32 (Q, D) array to fill (a new one when ``None``); filled one
            (query block x database block) tile at a time.
        chunk_bytes: Memory budget of one pair chunk (see :func:`plan`); ``None``: the
            device type's entry of :data:`CHUNK_BYTES` (read at call time).
        map_bytes: Memory budget of one block of per-map statistics; ``None``:
            :data:`MAP_BYTES` (read at call time).

    Returns:
        ``out``, or the new (Q, D) float32 array.
    """
    nq, nd = q.shape[0], db.shape[0]
    res = np.zeros((nq, nd), dtype=np.float32) if out is None else out
    if nq == 0 or nd == 0:
        return res
    h, w = q.shape[1], q.shape[2]
    pl = plan(nq, nd, h, w, CHUNK_BYTES[device.type] if chunk_bytes is None else chunk_bytes,
              MAP_BYTES if map_bytes is None else map_bytes)
    with torch.no_grad(), _ieee_matmul():
        bands = _bands(k, h, w, device)
        single = _map_stats(q, k, bands, device) if nq <= pl.map_block else None
        for d0 in range(0, nd, pl.map_block):
            d1 = min(d0 + pl.map_block, nd)
            ds = _map_stats(db[d0:d1], k, bands, device)
            for q0 in range(0, nq, pl.map_block):
                q1 = min(q0 + pl.map_block, nq)
                qs = single if single is not None else _map_stats(q[q0:q1], k, bands, device)
                tile = torch.empty((q1 - q0, d1 - d0), dtype=torch.float32, device=device)
                for i in range(0, q1 - q0, pl.bq):
                    i1 = min(i + pl.bq, q1 - q0)
                    qc = qs.block(i, i1)
                    for j in range(0, d1 - d0, pl.bd):
                        j1 = min(j + pl.bd, d1 - d0)
                        tile[i:i1, j:j1] = _pair_chunk(qc, ds.block(j, j1), k, bands)
                res[q0:q1, d0:d1] = tile.cpu().numpy()
    return res

