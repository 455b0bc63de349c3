"""Plain NumPy transcription of OpenSeqSLAM (Sünderhauf 2013, MATLAB), used as the reference
for ganloc's Rust SeqSLAM in the tests and benchmarks. Test-only code.

The MATLAB functions (``patchNormalize``, ``doDifferenceMatrix``,
``doContrastEnhancement``, ``doFindMatches`` / ``findSingleMatch``) are followed step by step
in their own orientation (difference matrix rows = reference/database, columns = query) and
with 0-based indices. The only deliberate departures: a flat patch / a flat enhancement
window gives 127 / 0 instead of MATLAB's NaN (ganloc's documented guard), and the
difference matrix is divided by the number of pixels (OpenSeqSLAM2's constant;
OpenSeqSLAM divides by the number of images, which the enhancement's z-scoring cancels).

``search_vectorised`` is the fastest formulation we could write in NumPy (whole-matrix
shifted adds, in place, no Python loop over queries) and serves as the benchmark peer.
"""

from __future__ import annotations

import numpy as np


def patch_normalize(img: np.ndarray, side: int = 8, mode: int = 1) -> np.ndarray:
    """``patchNormalize.m`` on one (H, W) image, patch by patch (uint8 out)."""
    img = img.astype(np.float64).copy()
    h, w = img.shape
    for r0 in range(0, h, side):
        for c0 in range(0, w, side):
            p = img[r0:r0 + side, c0:c0 + side]
            pp = p.ravel()
            if mode != 0:
                sd = pp.std(ddof=1) if pp.size > 1 else 0.0
                z = (pp - pp.mean()) / sd if sd > 0 else np.zeros_like(pp)
                # MATLAB round: halves away from zero.
                r = np.array([np.floor(abs(v) + 0.5) * (1 if v >= 0 else -1) for v in z])
                img[r0:r0 + side, c0:c0 + side] = (127 + r).reshape(p.shape)
            else:
                span = pp.max() - pp.min()
                f = 255.0 / span if span > 0 else 0.0
                img[r0:r0 + side, c0:c0 + side] = np.floor(f * (p - pp.min()) + 0.5)
    return np.clip(img, 0, 255).astype(np.uint8)


def difference_matrix(ref: np.ndarray, query: np.ndarray) -> np.ndarray:
    """``doDifferenceMatrix.m``: D[i, j] = sum |ref_i - query_j| / n_pixels, (R, Q) float64."""
    r = ref.reshape(len(ref), -1).astype(np.float64)
    q = query.reshape(len(query), -1).astype(np.float64)
    d = np.empty((len(r), len(q)))
    for j in range(len(q)):
        d[:, j] = np.abs(r - q[j]).sum(axis=1) / r.shape[1]
    return d


def contrast_enhancement(d: np.ndarray, r: int) -> np.ndarray:
    """``doContrastEnhancement.m`` on an (R, Q) matrix: z-score each row against the rows
    i - R/2 .. i + R/2, then subtract the global minimum."""
    dd = np.zeros_like(d, dtype=np.float64)
    n = d.shape[0]
    for i in range(n):
        a = max(0, i - r // 2)
        b = min(n - 1, i + r // 2)
        v = d[a:b + 1, :]
        mu = v.mean(axis=0)
        sd = v.std(axis=0, ddof=1) if len(v) > 1 else np.zeros(d.shape[1])
        dd[i, :] = np.divide(d[i, :] - mu, sd, out=np.zeros(d.shape[1]), where=sd > 0)
    return dd - dd.min()


def find_single_match(dd: np.ndarray, n: int, ds: int, vmin: float, vmax: float,
                      r_window: int) -> tuple[float, float]:
    """``findSingleMatch.m`` for query column ``n`` (0-based) of an (R, Q) matrix."""
    move_min = vmin * ds
    move_max = vmax * ds
    move = np.arange(move_min, move_max + 1e-9, 1.0)
    v = move / ds
    idx_add = np.floor(np.arange(ds + 1)[None, :] * v[:, None]).astype(np.int64)
    n_start = n - ds // 2
    x = np.arange(n_start, n_start + ds + 1)
    ddp = np.vstack([dd, np.full((1, dd.shape[1]), np.inf)])
    y_max = ddp.shape[0]
    s = np.arange(y_max)                                   # MATLAB: s = 1:size(DD,1)
    y = np.minimum(idx_add[:, :, None] + s[None, None, :], y_max - 1)
    score = ddp[y, x[None, :, None]].sum(axis=1).min(axis=0)
    min_idx = int(np.argmin(score))
    min_value = score[min_idx]
    lo = max(0, min_idx - r_window // 2)
    hi = min(len(score) - 1, min_idx + r_window // 2)
    not_window = np.r_[0:lo, hi + 1:len(score)]
    min_value_2nd = score[not_window].min()
    return float(min_idx + ds // 2), float(min_value / min_value_2nd)


def find_matches(dd: np.ndarray, ds: int = 10, vmin: float = 0.8, vmax: float = 1.2,
                 r_window: int = 10) -> np.ndarray:
    """``doFindMatches.m``: (Q, 2) [match, ratio], NaN rows at the borders."""
    ds = ds + ds % 2
    nq = dd.shape[1]
    matches = np.full((nq, 2), np.nan)
    for n in range(ds // 2, nq - ds // 2):
        matches[n] = find_single_match(dd, n, ds, vmin, vmax, r_window)
    return matches


def openseqslam(ref_imgs: np.ndarray, query_imgs: np.ndarray, ds: int = 10, r: int = 10,
                r_window: int = 10) -> np.ndarray:
    """The whole OpenSeqSLAM pipeline on (N, H, W) grayscale uint8 images."""
    ref = np.stack([patch_normalize(im) for im in ref_imgs])
    qry = np.stack([patch_normalize(im) for im in query_imgs])
    dd = contrast_enhancement(difference_matrix(ref, qry), r)
    return find_matches(dd, ds, 0.8, 1.2, r_window)


def search_vectorised(dd: np.ndarray, ds: int, velocities: np.ndarray, r_window: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred search of the interior queries of a (Q, D) float32 matrix, fully vectorised.

    ``score_v[q, s] = sum_k dd[q - ds/2 + k, s + off_v[k]]`` as ``ds + 1`` whole-matrix
    shifted in-place adds per velocity on an inf-padded copy, then one in-place minimum.
    Sums are float32 in the order k = 0..ds (the same order as the Rust kernel).

    Returns:
        (best_index, best_score, ratio) for queries ``ds//2 .. Q - 1 - (ds - ds//2)``.
    """
    q, d = dd.shape
    off = np.floor(np.arange(ds + 1)[None, :] * np.asarray(velocities)[:, None]).astype(np.int64)
    pad = np.full((q, d + int(off.max()) + 1), np.inf, dtype=np.float32)
    pad[:, :d] = dd
    nv = q - ds
    score = np.full((nv, d), np.inf, dtype=np.float32)
    acc = np.empty((nv, d), dtype=np.float32)
    for o in off:
        np.copyto(acc, pad[0:nv, o[0]:o[0] + d])
        for k in range(1, ds + 1):
            np.add(acc, pad[k:k + nv, o[k]:o[k] + d], out=acc)
        np.minimum(score, acc, out=score)
    best_start = np.argmin(score, axis=1)
    best = score[np.arange(nv), best_start]
    cols = np.arange(d)
    outside = np.abs(cols[None, :] - best_start[:, None]) > r_window // 2
    second = np.where(outside, score, np.inf).min(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(np.isinf(second), 0.0, best / second)
    return best_start + ds // 2, best, ratio
