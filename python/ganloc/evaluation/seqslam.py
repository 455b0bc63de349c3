"""SeqSLAM (OpenSeqSLAM / OpenSeqSLAM2) as a baseline, and sequence scoring of any matrix.

The pipeline (:func:`seqslam`) is grayscale -> resize to 64 x 32 -> patch normalisation
(8 x 8; or local contrast normalisation for the ``"openseqslam2"`` preset) -> mean absolute
difference matrix (:func:`sad_matrix`) -> local contrast enhancement along the database axis
(:func:`enhance_contrast`) -> trajectory search (:func:`seqslam_search`; for the newest frame
of a live stream alone, :func:`seqslam_search_last`, O(ds * V * D) per frame). The last two steps
work on **any** (Q, D) difference matrix, e.g. ``1 - ganloc.score_matrix(q, db)``, so
sequence scoring can be stacked on top of ganloc's own features. The heavy steps run in
ganloc's Rust core (``rust/src/seqslam.rs``) with the GIL released.

Conventions:
    * Matrices are (Q, D): row = query, column = database (OpenSeqSLAM stores the
      transpose). Lower difference / score / ratio = better.
    * The output of a search is a :class:`SequenceMatches`: per query the matched database
      index, the sequence score, and the uniqueness ratio (best score / best score outside
      +-Rwindow/2, in [0, 1], lower = more distinctive). Its :meth:`SequenceMatches.evaluate`
      hands it to :func:`ganloc.evaluation.metrics.evaluate_matches` (``higher_is_better=
      False``), so SeqSLAM gets PR curves and F1 exactly like every other method.
    * Border queries (whose sequence window does not fit into the query sequence: the first
      ds/2 and last ds/2 centred, the first ds causal) are OpenSeqSLAM's NaN rows. Here
      ``border="truncate"`` (default) scores them with the frames that exist, so every query
      gets a finite answer; ``border="skip"`` marks them invalid, and they enter the metrics
      as "no match" (index -1: never a predicted positive, still in the recall denominator).
      No NaN is ever produced.

Presets (:data:`PRESETS`):
    ``"openseqslam"``: OpenSeqSLAM's ``defaultParameters``: patch normalisation 8 x 8
    (mode 1: ``127 + round((p - mean) / std)``), ds = 10, vmin = 0.8, vmax = 1.2 (integer
    moves 8..12, i.e. five velocities), contrast window R = 10, Rwindow = 10, centred window.
    ``"openseqslam2"``: OpenSeqSLAM2's ``default.xml``: d_s = 15, v 0.8..1.2 in steps of
    0.1, R = 10, Rwindow = 10, with a local contrast normalisation of the images instead of
    patch normalisation. OpenSeqSLAM2 calls MATLAB's ``localcontrast`` (an edge-aware local
    Laplacian filter); ganloc uses a Gaussian local contrast normalisation
    (:func:`local_contrast_normalize`), which plays the same role but is not numerically
    MATLAB's filter.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

import ganloc._core as _core
import ganloc.presets as _presets
from ganloc._logging import logger
from ganloc.evaluation.images import (
    check_images,
    local_contrast_normalize,
    patch_normalize,
    sad_matrix,
)
from ganloc.evaluation.metrics import EvalResult, GroundTruth, evaluate_matches
from ganloc.exceptions import ParameterError, check_int, check_ndim

__all__ = [
    "PRESETS",
    "SeqSLAMParams",
    "SequenceMatches",
    "SequenceStep",
    "enhance_contrast",
    "local_contrast_normalize",
    "patch_normalize",
    "preprocess",
    "sad_matrix",
    "seqslam",
    "seqslam_on_difference",
    "seqslam_search",
    "seqslam_params",
    "seqslam_search_last",
    "seqslam_velocities",
]

WindowName = Literal["centred", "centered", "causal"]
BorderName = Literal["truncate", "skip"]


@dataclasses.dataclass(frozen=True)
class SeqSLAMParams:
    """All SeqSLAM options (see :data:`PRESETS` for the two named settings).

    Attributes:
        image_size: (width, height) the images are resized to (OpenCV Lanczos-4; MATLAB's
            ``imresize`` uses Lanczos-3, so resized pixels differ slightly).
        normalization: ``"patch"`` (OpenSeqSLAM), ``"lcn"`` (local contrast normalisation,
            OpenSeqSLAM2-like) or ``"none"``.
        patch_size: Side of the non-overlapping patches of ``"patch"``.
        patch_mode: 1: ``127 + round(z)`` per patch (OpenSeqSLAM default); 0: min-max
            stretch of each patch to 0..255.
        lcn_sigma: Gaussian sigma (pixels) of ``"lcn"``.
        ds: Sequence length; a trajectory spans ``ds + 1`` query frames.
        vmin: Smallest velocity (database frames per query frame).
        vmax: Largest velocity.
        v_step: ``None``: OpenSeqSLAM's integer moves ``vmin*ds .. vmax*ds`` divided by ds;
            a float: ``vmin, vmin + v_step, ... <= vmax`` (OpenSeqSLAM2).
        r: Window of the local contrast enhancement (``j - r/2 .. j + r/2``).
        r_window: Starts within +-r_window/2 of the best are excluded from the ratio.
        window: ``"centred"`` (OpenSeqSLAM's code) or ``"causal"`` (the SeqSLAM paper).
        border: ``"truncate"`` or ``"skip"`` (module docstring).
    """

    image_size: tuple[int, int] = (64, 32)
    normalization: Literal["patch", "lcn", "none"] = "patch"
    patch_size: int = 8
    patch_mode: int = 1
    lcn_sigma: float = 2.0
    ds: int = 10
    vmin: float = 0.8
    vmax: float = 1.2
    v_step: Optional[float] = None
    r: int = 10
    r_window: int = 10
    window: WindowName = "centred"
    border: BorderName = "truncate"


#: The named settings, built from :data:`ganloc.presets.SEQSLAM`.
PRESETS: dict[str, SeqSLAMParams] = {
    name: SeqSLAMParams(**_presets.get("seqslam", name)) for name in _presets.names("seqslam")
}


@dataclasses.dataclass
class SequenceMatches:
    """Per-query result of a SeqSLAM search.

    Attributes:
        best_index: (Q,) int64 matched database index; -1 for invalid (skipped) queries.
        score: (Q,) float32 best sequence score (lower = better); +inf if invalid.
        ratio: (Q,) float32 uniqueness ratio in [0, 1] (lower = more distinctive); +inf if
            invalid.
        valid: (Q,) bool, False only for ``border="skip"`` border queries.
        length: (Q,) number of query frames of each query's trajectory (0 if invalid).
        velocity: (Q,) float64 velocity of the best trajectory (NaN-free: 0 if invalid).
        scores: Optional (Q, D) float32 sequence score matrix aligned with ``best_index``
            (``scores[q].argmin() == best_index[q]``), +inf where no trajectory fits; use
            :meth:`score_matrix` for a finite copy.
    """

    best_index: npt.NDArray[np.int64]
    score: npt.NDArray[np.float32]
    ratio: npt.NDArray[np.float32]
    valid: npt.NDArray[np.bool_]
    length: npt.NDArray[np.uint32]
    velocity: npt.NDArray[np.float64]
    scores: Optional[npt.NDArray[np.float32]] = None

    def matches(self, confidence: Literal["ratio", "score"] = "ratio"
                ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]:
        """(best_index, confidence) for the metrics module (``higher_is_better=False``).

        For :func:`ganloc.evaluation.metrics.pr_from_matches`: invalid queries get index -1
        (no match).

        Args:
            confidence: ``"ratio"`` (OpenSeqSLAM's criterion) or ``"score"``.

        Returns:
            (Q,) int64 indices and (Q,) float64 confidences (1.0 / 0.0 placeholders, never
            read, for invalid queries; all finite).
        """
        if confidence not in ("ratio", "score"):
            raise ParameterError(f"confidence: must be 'ratio' or 'score', got {confidence!r}")
        c = self.ratio if confidence == "ratio" else self.score
        idx = np.where(self.valid, self.best_index, -1).astype(np.int64)
        return idx, np.where(self.valid, c, 1.0).astype(np.float64)

    def evaluate(self, gt: Union[GroundTruth, npt.ArrayLike], *,
                 confidence: Literal["ratio", "score"] = "ratio",
                 **kwargs: Any) -> EvalResult:
        """Evaluate through :func:`ganloc.evaluation.metrics.evaluate_matches`.

        Args:
            gt: Ground truth (a ``GroundTruth`` or a (Q, D) bool matrix).
            confidence: ``"ratio"`` or ``"score"`` (both lower-is-better).
            **kwargs: Passed on (``protocol``, ``soft``).

        Returns:
            The metrics module's ``EvalResult``.
        """
        idx, conf = self.matches(confidence)
        return evaluate_matches(idx, conf, gt, higher_is_better=False, **kwargs)

    def score_matrix(self) -> npt.NDArray[np.float32]:
        """A finite copy of :attr:`scores` (lower = better) for the matrix metrics.

        Entries without a trajectory (+inf) become the largest finite score + 1, so they
        rank below every real candidate.

        Raises:
            ParameterError: The search ran without ``return_scores=True``.
        """
        if self.scores is None:
            raise ParameterError("scores: the search ran without return_scores=True")
        s = self.scores.copy()
        fin = np.isfinite(s)
        fill = float(s[fin].max()) + 1.0 if fin.any() else 0.0
        s[~fin] = fill
        return s


@dataclasses.dataclass(frozen=True)
class SequenceStep:
    """The causal SeqSLAM search's answer for the newest frame of a query stream.

    One row of a :class:`SequenceMatches` (``window="causal"``, ``border="truncate"``), as
    :func:`seqslam_search_last` returns it.

    Attributes:
        best_index: Matched database index, ``start + length - 1`` clamped to D - 1; -1 if
            not ``valid``.
        score: Best sequence score (lower = better); +inf if not ``valid``.
        ratio: Uniqueness ratio in [0, 1] (lower = more distinctive); +inf if not ``valid``.
        velocity: Velocity of the best trajectory (0 if not ``valid``).
        start: Database index of the best trajectory's first frame; -1 if not ``valid``.
        length: Query frames of the trajectory, ``min(L, ds + 1)``; 0 if not ``valid``.
        valid: False only when every trajectory's sum overflows float32.
        scores: Optional (D,) float32 sequence scores aligned with ``best_index``: row ``t``
            of :attr:`SequenceMatches.scores` (``scores[j]`` scores the trajectory that ends
            at database index ``j``; +inf for ``j < length - 1`` and where none fits).
    """

    best_index: int
    score: float
    ratio: float
    velocity: float
    start: int
    length: int
    valid: bool
    scores: Optional[npt.NDArray[np.float32]] = None


def preprocess(images: npt.ArrayLike, params: Union[str, SeqSLAMParams] = "openseqslam"
               ) -> npt.NDArray[Any]:
    """SeqSLAM's image preprocessing: grayscale, resize, normalisation.

    Args:
        images: (N, H, W) grayscale or (N, H, W, 3) RGB images, uint8 or float in [0, 1]
            (float images are scaled by 255).
        params: A preset name or :class:`SeqSLAMParams`.

    Returns:
        (N, h, w) uint8 for ``"patch"`` and ``"none"``, float32 for ``"lcn"``, with
        (w, h) = ``params.image_size``.
    """
    import cv2

    p = _params(params, {})
    a = check_images(images, "images")
    if a.dtype.kind == "f":
        a = np.round(a * 255.0).astype(np.uint8)
    if a.ndim == 4:
        code = cv2.COLOR_RGB2GRAY if a.shape[-1] == 3 else cv2.COLOR_RGBA2GRAY
        if len(a):
            a = np.stack([cv2.cvtColor(np.ascontiguousarray(im), code) for im in a])
        else:
            a = a[..., 0]
    w, h = p.image_size
    if a.shape[1:] != (h, w):
        a = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_LANCZOS4) for im in a]) \
            if len(a) else np.zeros((0, h, w), np.uint8)
    if p.normalization == "patch":
        return patch_normalize(a, p.patch_size, p.patch_mode)
    if p.normalization == "lcn":
        return local_contrast_normalize(a, p.lcn_sigma)
    return a


def enhance_contrast(diff: npt.ArrayLike, r: int = 10, *, overwrite: bool = False,
                     threads: Optional[int] = None) -> npt.NDArray[np.float32]:
    """OpenSeqSLAM's local contrast enhancement of a (Q, D) difference matrix.

    ``E[q, j] = (M[q, j] - mean) / std`` over ``M[q, j - r//2 : j + r//2 + 1]`` (clipped to
    the matrix; std with ddof = 1 as MATLAB), then ``E -= E.min()``. A window whose values
    are all equal gives 0 (OpenSeqSLAM: NaN).

    Args:
        diff: (Q, D) difference matrix (lower = more similar), any float dtype.
        r: Window size >= 2.
        overwrite: Work in place when ``diff`` is already a writable C-contiguous float32
            array (saves a (Q, D) copy for large matrices).
        threads: Worker threads.

    Returns:
        (Q, D) float32, >= 0.
    """
    r = check_int(r, "r", 2)
    a = np.asarray(diff)
    if a.dtype.kind not in "fiu" or a.dtype == np.bool_:
        raise TypeError(f"diff: expected a float array, got dtype {a.dtype}")
    check_ndim(a, "diff", 2, "(Q, D)")
    if not (overwrite and a.dtype == np.float32 and a.flags.c_contiguous and a.flags.writeable):
        a = np.array(a, dtype=np.float32, order="C", copy=True)
    _core.enhance_contrast_inplace(a, r, threads=threads)
    return a


def seqslam_velocities(ds: int = 10, vmin: float = 0.8, vmax: float = 1.2,
                       v_step: Optional[float] = None) -> list[float]:
    """The velocities SeqSLAM searches (see :class:`SeqSLAMParams`).

    ``(10, 0.8, 1.2)`` gives 0.8, 0.9, 1.0, 1.1, 1.2.
    """
    return list(_core.seqslam_velocities(check_int(ds, "ds", 0), float(vmin), float(vmax),
                                         None if v_step is None else float(v_step)))


def _difference_rows(dd: npt.ArrayLike, name: str, layout: str,
                     last: Optional[int] = None) -> npt.NDArray[np.float32]:
    """A 2-D (enhanced) difference matrix as C-contiguous float32: all rows, or the last ``last``.

    Only the rows kept are converted (a stream may pass its whole history).

    Raises:
        TypeError: A non-numeric dtype. DimensionError: not 2-D.
    """
    a = np.asarray(dd)
    if a.dtype.kind not in "fiu" or a.dtype == np.bool_:
        raise TypeError(f"{name}: expected a float array, got dtype {a.dtype}")
    check_ndim(a, name, 2, layout)
    if last is not None:
        a = a[max(a.shape[0] - last, 0):]
    return np.ascontiguousarray(a, dtype=np.float32)


def _velocity_list(ds: int, vmin: float, vmax: float, v_step: Optional[float],
                   velocities: Optional[npt.ArrayLike]) -> list[float]:
    """The searched velocities: ``velocities`` as given, else from ``vmin``/``vmax``/``v_step``."""
    if velocities is None:
        return seqslam_velocities(ds, vmin, vmax, v_step) if ds > 0 else [1.0]
    return [float(v) for v in np.asarray(velocities, dtype=np.float64).ravel()]


def seqslam_search(
    dd: npt.ArrayLike,
    *,
    ds: int = 10,
    vmin: float = 0.8,
    vmax: float = 1.2,
    v_step: Optional[float] = None,
    velocities: Optional[npt.ArrayLike] = None,
    window: WindowName = "centred",
    r_window: int = 10,
    border: BorderName = "truncate",
    return_scores: bool = False,
    threads: Optional[int] = None,
) -> SequenceMatches:
    """SeqSLAM's trajectory search over a (Q, D) (enhanced) difference matrix.

    For query q the trajectory covers query frames ``c0 .. c0 + ds`` (``c0 = q - ds//2``
    centred, ``q - ds`` causal). Its score for database start s and velocity v is
    ``sum_k dd[c0 + k, s + floor(k v)]`` (+inf when it leaves the database); the start's
    score is the minimum over v; the match is ``argmin_s + (q - c0)`` (OpenSeqSLAM's
    ``min_idx + ds/2``, clamped to D - 1); the ratio is best / (best outside
    +-r_window//2 of the best start).

    Args:
        dd: (Q, D) difference matrix, lower = more similar (normally from
            :func:`enhance_contrast`), finite.
        ds: Sequence length >= 0 (``ds + 1`` frames; OpenSeqSLAM rounds an odd ds up).
        vmin: Smallest velocity.
        vmax: Largest velocity.
        v_step: Velocity step (``None``: OpenSeqSLAM's integer moves).
        velocities: Explicit velocities (overrides vmin/vmax/v_step).
        window: ``"centred"`` or ``"causal"``.
        r_window: Exclusion window of the uniqueness ratio, >= 0.
        border: ``"truncate"`` or ``"skip"``.
        return_scores: Also return the aligned (Q, D) sequence score matrix.
        threads: Worker threads.

    Returns:
        A :class:`SequenceMatches`.

    Raises:
        ParameterError: Invalid options. ShapeError: a database shorter than every
        trajectory. NonFiniteError: NaN/Inf in ``dd``.
    """
    ds = check_int(ds, "ds", 0)
    r_window = check_int(r_window, "r_window", 0)
    a = _difference_rows(dd, "dd", "(Q, D)")
    vel = _velocity_list(ds, vmin, vmax, v_step, velocities)
    if window not in ("centred", "centered", "causal"):
        raise ParameterError(f"window: must be 'centred' or 'causal', got {window!r}")
    if border not in ("truncate", "skip"):
        raise ParameterError(f"border: must be 'truncate' or 'skip', got {border!r}")
    scores = np.empty(a.shape, dtype=np.float32) if return_scores else None
    r = _core.seqslam_search(
        a, ds=ds, velocities=vel, window=window, r_window=r_window, border=border,
        scores=scores, threads=threads)
    bi, bv, sc, ratio, valid, length = (r.best_index, r.best_velocity, r.best_score, r.ratio,
                                        r.valid, r.length)
    velarr = np.asarray(vel, dtype=np.float64)
    velocity = np.where(bv >= 0, velarr[np.maximum(bv, 0)], 0.0)
    n_bad = int((~valid).sum())
    if n_bad:
        logger.info("seqslam_search: %d of %d queries have no complete window (border='skip')",
                    n_bad, len(valid))
    return SequenceMatches(best_index=bi, score=sc, ratio=ratio, valid=valid, length=length,
                           velocity=velocity, scores=scores)


def seqslam_search_last(
    window: npt.ArrayLike,
    *,
    ds: int = 10,
    vmin: float = 0.8,
    vmax: float = 1.2,
    v_step: Optional[float] = None,
    velocities: Optional[npt.ArrayLike] = None,
    r_window: int = 10,
    return_scores: bool = False,
    threads: Optional[int] = None,
) -> SequenceStep:
    """SeqSLAM's causal trajectory search for the newest frame of a live query stream.

    ``window`` holds the (enhanced) difference rows of the stream up to and including the
    newest frame t, oldest first; only its last ``ds + 1`` rows are read (the trajectory
    covers frames ``t - ds .. t``, fewer at the start of the stream), so a ring buffer of
    ``ds + 1`` rows or the whole history may be passed. The answer equals row t of
    ``seqslam_search(E, window="causal", border="truncate")`` on the whole matrix exactly
    (the same Rust kernel), at O(ds * V * D) work per frame instead of a search over every
    query. Databases of at least 16,384 images are scored on ``threads`` in parallel,
    smaller ones on the calling thread; the GIL is released.

    :func:`enhance_contrast` works along the database axis, so a stream can enhance each new
    row on its own (``enhance_contrast(row[None])``). That subtracts the row's own minimum
    instead of the whole matrix's: a constant per frame's trajectories, which changes no
    match, only the scores and ratios.

    Args:
        window: (L, D) difference rows, lower = more similar, finite (L >= 1; rows before
            the last ``ds + 1`` are neither read nor checked).
        ds: Sequence length >= 0 (``ds + 1`` frames).
        vmin: Smallest velocity.
        vmax: Largest velocity.
        v_step: Velocity step (``None``: OpenSeqSLAM's integer moves).
        velocities: Explicit velocities (overrides vmin/vmax/v_step).
        r_window: Exclusion window of the uniqueness ratio, >= 0.
        return_scores: Also return the (D,) sequence scores aligned with ``best_index``.
        threads: Worker threads (``None``: all cores).

    Returns:
        A :class:`SequenceStep`.

    Raises:
        TypeError: A non-numeric dtype. DimensionError: ``window`` not 2-D. ShapeError: no
        rows or no columns, or a database shorter than every trajectory. ParameterError:
        invalid options. NonFiniteError: NaN/Inf in the rows read.

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> E = rng.random((30, 200), dtype=np.float32)
        >>> E[np.arange(30), 50 + np.arange(30)] = 0.0  # the route, one frame per frame
        >>> [seqslam_search_last(E[:t + 1]).best_index for t in (0, 5, 29)]
        [50, 55, 79]
    """
    ds = check_int(ds, "ds", 0)
    r_window = check_int(r_window, "r_window", 0)
    a = _difference_rows(window, "window", "(L, D)", last=ds + 1)
    vel = _velocity_list(ds, vmin, vmax, v_step, velocities)
    r = _core.seqslam_search_last(a, ds=ds, velocities=vel, r_window=r_window,
                                  return_scores=return_scores, threads=threads)
    velocity = vel[r.best_velocity] if r.best_velocity >= 0 else 0.0
    return SequenceStep(best_index=r.best_index, score=r.best_score, ratio=r.ratio,
                        velocity=velocity, start=r.best_start, length=r.length, valid=r.valid,
                        scores=r.scores)


def seqslam_params(preset: Union[str, SeqSLAMParams] = "openseqslam",
                   **overrides: Any) -> SeqSLAMParams:
    """The :class:`SeqSLAMParams` of a preset name (or params) with field overrides, checked.

    Raises:
        ParameterError: An unknown preset or field, or a bad value.
    """
    return _params(preset, overrides)


def _params(preset: Union[str, SeqSLAMParams], overrides: dict[str, Any]) -> SeqSLAMParams:
    if isinstance(preset, SeqSLAMParams):
        p = preset
    elif isinstance(preset, str):
        if preset not in PRESETS:
            raise ParameterError(f"preset: must be one of {sorted(PRESETS)}, got {preset!r}")
        p = PRESETS[preset]
    else:
        raise TypeError(f"preset: expected a name or SeqSLAMParams, got {type(preset).__name__}")
    fields = {f.name for f in dataclasses.fields(SeqSLAMParams)}
    bad = sorted(set(overrides) - fields)
    if bad:
        raise ParameterError(f"unknown SeqSLAM option(s) {bad}; valid: {sorted(fields)}")
    p = dataclasses.replace(p, **overrides)
    if p.normalization not in ("patch", "lcn", "none"):
        raise ParameterError(f"normalization: must be 'patch', 'lcn' or 'none', got "
                             f"{p.normalization!r}")
    if (len(p.image_size) != 2 or any(not isinstance(v, (int, np.integer)) or v < 1
                                      for v in p.image_size)):
        raise ParameterError(f"image_size: must be (width, height) >= 1, got {p.image_size!r}")
    return p


def seqslam(
    query_images: npt.ArrayLike,
    db_images: npt.ArrayLike,
    preset: Union[str, SeqSLAMParams] = "openseqslam",
    *,
    return_scores: bool = False,
    threads: Optional[int] = None,
    **overrides: Any,
) -> SequenceMatches:
    """The full SeqSLAM baseline: preprocessing, difference matrix, enhancement, search.

    Args:
        query_images: (Q, H, W) or (Q, H, W, 3) query images in sequence order, uint8 or
            float in [0, 1].
        db_images: (D, H', W'[, 3]) database images in sequence order.
        preset: ``"openseqslam"``, ``"openseqslam2"`` or a :class:`SeqSLAMParams`.
        return_scores: Keep the aligned (Q, D) sequence score matrix.
        threads: Worker threads.
        **overrides: Any :class:`SeqSLAMParams` field, e.g. ``ds=20, window="causal"``.

    Returns:
        A :class:`SequenceMatches`; ``.evaluate(gt)`` gives PR/F1 via the metrics module.

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> db = rng.integers(0, 256, (40, 32, 64), dtype=np.uint8)
        >>> m = seqslam(db[5:25], db)
        >>> m.best_index[:3].tolist()
        [5, 6, 7]
    """
    p = _params(preset, overrides)
    qa = preprocess(check_images(query_images, "query_images"), p)  # errors name the argument
    da = preprocess(check_images(db_images, "db_images"), p)
    diff = sad_matrix(qa, da, threads=threads)
    return seqslam_on_difference(diff, p, return_scores=return_scores, threads=threads,
                                 overwrite=True)


def seqslam_on_difference(
    diff: npt.ArrayLike,
    preset: Union[str, SeqSLAMParams] = "openseqslam",
    *,
    return_scores: bool = False,
    threads: Optional[int] = None,
    overwrite: bool = False,
    **overrides: Any,
) -> SequenceMatches:
    """SeqSLAM's contrast enhancement and trajectory search on any difference matrix.

    The sequence half of :func:`seqslam`, for the differences of another method, e.g.
    ``1 - S`` of fused-map SSIM scores (ganloc's ``ours_seqslam``) or of raw-pixel SSIM
    (``ssim_seqslam``). The image options of ``preset`` (size, normalisation) are unused.

    Args:
        diff: (Q, D) differences, lower = more similar, finite.
        preset: ``"openseqslam"``, ``"openseqslam2"`` or a :class:`SeqSLAMParams`
            (``r``, ``ds``, velocities, ``window``, ``r_window``, ``border`` are used).
        return_scores: Keep the aligned (Q, D) sequence score matrix.
        threads: Worker threads.
        overwrite: Enhance ``diff`` in place when it is a C-contiguous float32 array.
        **overrides: Any :class:`SeqSLAMParams` field.

    Returns:
        A :class:`SequenceMatches`.
    """
    p = _params(preset, overrides)
    dd = enhance_contrast(diff, p.r, overwrite=overwrite, threads=threads)
    return seqslam_search(dd, ds=p.ds, vmin=p.vmin, vmax=p.vmax, v_step=p.v_step,
                          window=p.window, r_window=p.r_window, border=p.border,
                          return_scores=return_scores, threads=threads)
