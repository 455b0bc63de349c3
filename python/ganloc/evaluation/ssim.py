"""SSIM between fused feature maps, and the query x database SSIM score matrix.

The work runs in ganloc's Rust core (``ganloc._core``) with the GIL released; this module
checks arguments so every mistake is reported with the argument's name. With ``device=``,
:func:`score_matrix` runs the same formulation in PyTorch instead
(:mod:`ganloc.evaluation.ssim_torch`, imported only then), after the same validation.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
from ganloc.exceptions import ParameterError, ShapeError, check_ndim

if TYPE_CHECKING:
    import torch

__all__ = ["prepare_database", "score_matrix", "score_prepared", "ssim"]

WindowName = Literal["gaussian", "uniform"]


def _as_maps(x: Any, name: str, ndims: tuple[int, ...]) -> npt.NDArray[np.floating[Any]]:
    """Return ``x`` as a float32/float64 ndarray (no copy when possible) or raise TypeError."""
    if x is None or isinstance(x, (str, bytes)):
        raise TypeError(f"{name}: expected a float32 or float64 array, got {type(x).__name__}")
    arr = np.asarray(x)
    if arr.dtype.kind != "f" or arr.dtype.itemsize not in (4, 8):
        raise TypeError(
            f"{name}: expected dtype float32 or float64, got {arr.dtype} "
            f"(convert with .astype(np.float32))"
        )
    check_ndim(arr, name, ndims)
    if not arr.dtype.isnative:
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def score_matrix(
    q: npt.ArrayLike,
    db: npt.ArrayLike,
    *,
    window: WindowName = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
    out: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
    device: Union[str, torch.device, None] = None,
) -> npt.NDArray[np.float32]:
    """Mean SSIM between every query map and every database map.

    Entry ``[i, j]`` is the mean SSIM of ``q[i]`` and ``db[j]`` over the valid region (every
    pixel whose window lies inside the map), exactly scikit-image's
    ``structural_similarity``:

    * ``window="gaussian"`` (the paper's setting): 11 x 11 Gaussian, sigma 1.5, population
      covariance, i.e. ``structural_similarity(a, b, gaussian_weights=True, sigma=1.5,
      use_sample_covariance=False, data_range=1.0)``.
    * ``window="uniform"``: 7 x 7 uniform window with sample covariance, scikit-image's
      defaults.

    Per-map statistics are computed once per map in float64 on the map centred on its mean
    (about each window's own mean where that would still cancel); the cross term runs in
    float32 on the mean-centred maps. Results do not depend on ``threads``.

    Accuracy: the contract is against the definition evaluated in exact arithmetic (tested
    with :class:`fractions.Fraction`): within 1e-5 on random, textured and real maps, and on
    maps with exactly constant regions (plateaus, a saturated sky) at any scale and any
    ``data_range`` within the 1e8 limit below. scikit-image evaluates ``w * x^2 - mu^2`` on
    the raw values, which cancels where the local means are far from zero against the local
    spread (plateau maps with a small ``data_range``: 0.630 for an exact 0.674, 0.237 for an
    exact 0.542); there it is off, and this function agrees with exact arithmetic instead.
    Limit of the float32 cross term: windows that are *nearly* (not exactly) constant, with
    a spread near ``k2 * data_range``, at a level ``D * data_range`` away from their map's
    mean lose about 1e-6 x D^2 (measured worst: 3e-6 at D = 1, the most ``normalize=True``
    with ``data_range=1`` allows; 3e-5 at D = 3, 2e-4 at D = 10, 2e-2 at D = 100); for such
    maps use :func:`ssim`, which is exact, or a larger ``data_range``.

    Args:
        q: Query maps, shape (Q, H, W), or one (H, W) map. float32 or float64, any strides.
        db: Database maps, shape (D, H, W), or one (H, W) map, same H and W as ``q``.
        window: ``"gaussian"`` or ``"uniform"``.
        win_size: Odd window side >= 3. ``None``: 2 * int(3.5 * sigma + 0.5) + 1 (11) for
            the Gaussian window (as scikit-image), 7 for the uniform one. A Gaussian window
            with an explicit ``win_size`` is truncated to that size and renormalised.
        sigma: Standard deviation of the Gaussian window.
        data_range: Dynamic range L used in C1 = (k1 L)^2 and C2 = (k2 L)^2. SSIM is
            computed on the values divided by L (the same SSIM, and safe at any scale), so
            ``|value| / L`` must stay within 1e8 (a ParameterError otherwise).
        normalize: Rescale each map to [0, 1] by its own min and max first (fused maps are
            unbounded channel sums); a constant map becomes all zeros. ``False`` uses the
            values as given. A bool (``"no"`` or ``0`` is a TypeError).
        k1: SSIM constant K1, in [1e-8, 1e4].
        k2: SSIM constant K2, in [1e-8, 1e4].
        out: Optional writable float32 array of shape (Q, D), e.g. an ``np.memmap``, filled
            in place and returned. The inputs are packed block by block, so the call needs
            at most about 128 MiB on top of the inputs and ``out`` whatever Q and D: with
            memory-mapped ``q``, ``db`` and ``out``, a database larger than RAM is scored
            with bounded memory. Ctrl-C stops the call within tens of milliseconds; ``out``
            then holds the finished (query block x database block) tiles and its old values
            elsewhere (nothing is written by a call that fits one block).
        threads: Number of worker threads, 1 ..= 4 x the cores (at least 8); ``None``
            uses all cores (or ``RAYON_NUM_THREADS``). Rust path only: with ``device`` set
            it must be ``None`` (torch's own thread setting, ``torch.set_num_threads``,
            applies on the CPU).
        device: ``None`` (default): the Rust core. ``"cuda"``, ``"cuda:1"``, ``"cpu"`` or a
            ``torch.device``: the same per-map statistics + cross-term formulation in
            PyTorch on that device (difference-form banded matrix products in IEEE
            float32, per-map statistics in float64), equal to the Rust result within 1e-5
            (``"cpu"`` runs that code on the CPU, for testing). Inputs stay host arrays;
            they are sent to the device one block at a time, and the device holds at most
            about 3 x 256 MiB of intermediate tensors whatever Q and D. Arguments are
            validated exactly as on the Rust path. Ctrl-C stops the call between chunks
            (``out`` then holds the finished tiles).

    Returns:
        The (Q, D) float32 score matrix (``out`` itself when given). Values lie in [-1, 1];
        higher means more similar.

    Raises:
        TypeError: ``q``, ``db`` not float32/float64, or not 2-D/3-D; an option of the
            wrong type (e.g. ``sigma="abc"``, ``normalize="no"``, ``threads=True``,
            ``device=0``), named in the message.
        ShapeError: Different H, W; maps smaller than the window; ``out`` of the wrong
            shape.
        ParameterError: Even or too small ``win_size``; ``sigma``, ``data_range`` not finite
            and positive, values more than 1e8 x ``data_range``; ``k1``, ``k2`` outside
            [1e-8, 1e4]; bad ``threads`` or ``window``; ``threads`` with ``device``; a
            ``device`` that is not the CPU or an available CUDA device.
        NonFiniteError: NaN or Inf in ``q`` or ``db`` (found before anything is written).
        ValueError: ``out`` not a writable float32 ndarray (all of the above except
            TypeError are ValueErrors too).

    Example:
        >>> import numpy as np, ganloc
        >>> rng = np.random.default_rng(0)
        >>> db = rng.random((5, 64, 64), dtype=np.float32)
        >>> S = ganloc.score_matrix(db[:2], db)
        >>> S.shape, int(S[1].argmax())
        ((2, 5), 1)
    """
    qa = _as_maps(q, "q", (2, 3))
    da = _as_maps(db, "db", (2, 3))
    if qa.ndim == 2:
        qa = qa[None]
    if da.ndim == 2:
        da = da[None]
    # The core checks every option (types and ranges, `out` included) and names it; a
    # `normalize` that is not a bool (``"no"``) is a TypeError there, never coerced here.
    opts = _core.SsimOptions(window=window, win_size=win_size, sigma=sigma,
                             data_range=data_range, normalize=normalize, k1=k1, k2=k2)
    if device is not None:
        return _score_matrix_torch(qa, da, opts, out, threads, device, dict(
            window=window, win_size=win_size, sigma=sigma, data_range=data_range,
            normalize=bool(normalize), k1=k1, k2=k2))
    res = _core.score_matrix(qa, da, opts, out=out, threads=threads)
    if out is not None:
        return out
    assert res is not None  # the core returns a new array when no `out` is given
    return res


def _score_matrix_torch(
    qa: npt.NDArray[np.floating[Any]],
    da: npt.NDArray[np.floating[Any]],
    opts: _core.SsimOptions,
    out: Optional[npt.NDArray[np.float32]],
    threads: Optional[int],
    device: Any,
    options: dict[str, Any],
) -> npt.NDArray[np.float32]:
    """:func:`score_matrix` with ``device`` set: validated by the Rust core, run by torch.

    Args:
        qa: Query maps, shape (Q, H, W).
        da: Database maps, shape (D, H, W).
        opts: The options, converted (types checked) by the core.
        out: Optional (Q, D) float32 output.
        threads: Must be ``None`` (checked by the core's rule first).
        device: The ``device`` argument.
        options: The SSIM keyword arguments, as given.

    Returns:
        The (Q, D) score matrix (``out`` when given).
    """
    from ganloc.evaluation import ssim_torch  # torch is imported only when asked for

    dev = ssim_torch.resolve_device(device)
    # The Rust path's own checks, on calls with no pair to score: options and their ranges,
    # shapes, the window size, `out`'s type (on an empty view of it) and `threads`...
    probe = out[:0, :0] if isinstance(out, np.ndarray) and out.ndim == 2 else out
    _core.score_matrix(qa[:0], da[:0], opts, out=probe, threads=threads)
    if threads is not None:
        raise ParameterError(
            f"threads: applies to the Rust path (device=None) only, got threads={threads} with "
            f"device={str(dev)!r}; torch's own setting (torch.set_num_threads) applies there")
    nq, nd = qa.shape[0], da.shape[0]
    if out is not None:
        if out.shape != (nq, nd):
            raise ShapeError(f"out: must have shape ({nq}, {nd}), got {tuple(out.shape)}")
        if np.may_share_memory(out, qa) or np.may_share_memory(out, da):
            raise ShapeError("out: shares memory with an input array; pass a separate array")
    # ... then the values of each input (finite, within 1e8 x data_range).
    _core.score_matrix(qa, da[:0], opts)
    _core.score_matrix(qa[:0], da, opts)
    k = ssim_torch.TorchSsim.from_options(**options)
    return ssim_torch.score_matrix_torch(qa, da, k, dev, out=out)


def ssim(
    a: npt.ArrayLike,
    b: npt.ArrayLike,
    *,
    window: WindowName = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
) -> float:
    """Mean SSIM of one pair of maps, computed in float64.

    The options are those of :func:`score_matrix`; this function does not use the batched
    float32 kernel, so it also serves as a reference for it. It computes on the values
    divided by ``data_range`` and centred on each map's mean, with the (co)variances of any
    window whose separable ``w * x^2 - mu^2`` would cancel taken about that window's own
    means: it agrees with exact (rational) arithmetic to about 1e-9 at any scale within the
    1e8 limit (plateau maps included, where scikit-image can be off by 0.3, see
    :func:`score_matrix`).

    Args:
        a: A map, shape (H, W), float32 or float64.
        b: A map of the same shape.
        window: ``"gaussian"`` or ``"uniform"``.
        win_size: Odd window side >= 3, or ``None`` for the window's default.
        sigma: Standard deviation of the Gaussian window.
        data_range: Dynamic range L used in C1 and C2.
        normalize: Rescale each map to [0, 1] by its own min and max first (a bool).
        k1: SSIM constant K1 > 0.
        k2: SSIM constant K2 > 0.

    Returns:
        The mean SSIM, in [-1, 1].

    Raises:
        TypeError: Wrong dtype or not 2-D; an option of the wrong type (``normalize="no"``).
        ShapeError, ParameterError, NonFiniteError: As in :func:`score_matrix`.
    """
    aa = _as_maps(a, "a", (2,))
    ba = _as_maps(b, "b", (2,))
    if aa.shape != ba.shape:
        raise ShapeError(f"b: must have the shape of a {aa.shape}, got {ba.shape}")
    opts = _core.SsimOptions(window=window, win_size=win_size, sigma=sigma,
                             data_range=data_range, normalize=normalize, k1=k1, k2=k2)
    return float(_core.ssim(aa, ba, opts))


def prepare_database(
    db: npt.ArrayLike,
    *,
    window: WindowName = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
    out: Optional[npt.NDArray[np.uint32]] = None,
    threads: Optional[int] = None,
) -> npt.NDArray[np.uint32]:
    """Database maps prepared once for many :func:`score_prepared` calls.

    :func:`score_matrix` computes each database map's statistics (local means, variances,
    the packed float32 data of its kernel) on every call, which costs about as much as
    scoring that map against a dozen queries: a single query against a few maps (a
    localizer's shortlist) or a live stream's frame against a whole map is dominated by it.
    This function stores those statistics, one opaque row per map, so that scoring only
    does the per-pair work. Scores from the prepared rows are those of
    :func:`score_matrix` on the maps themselves (bit for bit; see :func:`score_prepared`).

    Each row holds about ``H * W + 3 * (H - win + 1) * (W - win + 1)`` 32-bit words (51 kB
    for a 64 x 64 map and the 11 x 11 window, 3.5 x the float32 map), plus a fingerprint of
    the options and the map size: rows are refused by :func:`score_prepared` with other
    options. Store them with ``np.save`` and open them memory-mapped.

    Args:
        db: Database maps, shape (D, H, W) (or one (H, W) map), float32 or float64.
        window: SSIM window, as in :func:`score_matrix` (the same options must be passed
            to :func:`score_prepared`).
        win_size: Window side, as in :func:`score_matrix`.
        sigma: Gaussian window's standard deviation.
        data_range: Dynamic range L.
        normalize: Per-map min-max normalisation first.
        k1: SSIM constant K1.
        k2: SSIM constant K2.
        out: Optional writable uint32 array of shape (D, P) (e.g. an ``np.memmap`` from
            ``np.lib.format.open_memmap``), filled in place and returned; P is the row
            length of a new call's result.
        threads: Worker threads, as in :func:`score_matrix`.

    Returns:
        (D, P) uint32 prepared rows (``out`` itself when given).

    Raises:
        TypeError, ShapeError, ParameterError, NonFiniteError: As :func:`score_matrix`.
    """
    da = _as_maps(db, "db", (2, 3))
    if da.ndim == 2:
        da = da[None]
    opts = _core.SsimOptions(window=window, win_size=win_size, sigma=sigma,
                             data_range=data_range, normalize=normalize, k1=k1, k2=k2)
    res = _core.prepare_database(da, opts, out=out, threads=threads)
    if out is not None:
        return out
    assert res is not None
    return res


def score_prepared(
    q: npt.ArrayLike,
    db: npt.NDArray[np.uint32],
    *,
    rows: Optional[npt.ArrayLike] = None,
    window: WindowName = "gaussian",
    win_size: Optional[int] = None,
    sigma: float = 1.5,
    data_range: float = 1.0,
    normalize: bool = True,
    k1: float = 0.01,
    k2: float = 0.03,
    out: Optional[npt.NDArray[np.float32]] = None,
    threads: Optional[int] = None,
) -> npt.NDArray[np.float32]:
    """:func:`score_matrix` of queries against a :func:`prepare_database` database.

    Args:
        q: Query maps, shape (Q, H, W) (or one (H, W) map), float32 or float64, the map
            size the database was prepared for.
        db: (D, P) uint32 rows from :func:`prepare_database` (memory-mapped is fine: only
            the rows scored are read).
        rows: Optional 1-D integer indices into ``db`` (any order, repeats allowed): score
            only those maps, in that order. ``None``: all D.
        window: The SSIM window the database was prepared with (a row prepared with
            other options is refused).
        win_size: Its window side.
        sigma: Its Gaussian window's standard deviation.
        data_range: Its dynamic range L.
        normalize: Its per-map min-max normalisation.
        k1: Its SSIM constant K1.
        k2: Its SSIM constant K2.
        out: Optional writable float32 array of shape (Q, len(rows)).
        threads: Worker threads, as in :func:`score_matrix`.

    Returns:
        (Q, R) float32 scores, R = ``len(rows)`` (or D): bit for bit
        ``score_matrix(q, maps[rows], ...)`` when R >= Q (with fewer maps than queries
        :func:`score_matrix` swaps the two sides, and they agree within float32
        rounding, ~1e-7).

    Raises:
        TypeError: ``q`` or ``db`` of the wrong dtype, ``rows`` not integers.
        ShapeError: ``db`` not 2-D, rows of another map size, an index out of range,
            ``out`` of the wrong shape.
        ParameterError: Rows prepared with other options; as :func:`score_matrix`.
        NonFiniteError: NaN or Inf in ``q``.
    """
    qa = _as_maps(q, "q", (2, 3))
    if qa.ndim == 2:
        qa = qa[None]
    if not isinstance(db, np.ndarray) or db.dtype != np.uint32:
        raise TypeError(f"db: expected the uint32 array of prepare_database, got "
                        f"{getattr(db, 'dtype', type(db).__name__)}")
    check_ndim(db, "db", (2,))
    idx = None
    if rows is not None:
        r = np.asarray(rows)
        if r.dtype.kind not in "iu" and not (r.size == 0 and r.dtype.kind == "f"):
            raise TypeError(f"rows: expected integer indices, got dtype {r.dtype}")
        check_ndim(r, "rows", (1,))
        if r.dtype.kind == "u" and r.size and int(r.max()) > np.iinfo(np.int64).max:
            raise ShapeError(f"rows: index {int(r.max())} is out of range for a database of "
                             f"{db.shape[0]} maps")
        idx = np.ascontiguousarray(r, dtype=np.int64)
    opts = _core.SsimOptions(window=window, win_size=win_size, sigma=sigma,
                             data_range=data_range, normalize=normalize, k1=k1, k2=k2)
    res = _core.score_prepared(qa, db, opts, rows=idx, out=out, threads=threads)
    if out is not None:
        return out
    assert res is not None
    return res
