"""SSIM score matrices and top-K retrieval, block by block on Dask workers.

Every task scores one (query block x database block) pair with :func:`ganloc.score_matrix`;
since the SSIM of a pair depends only on that pair, the blocks put together equal the
single-machine matrix bit for bit, whatever the block shapes.
"""

from __future__ import annotations

import os
import uuid
from typing import Any, Union

import dask
import dask.array as da
import numpy as np
import zarr

from ganloc.distributed._common import (
    Parts,
    check_block,
    check_client,
    check_flag,
    check_out_not_input,
    check_zarr_out,
    create_array,
    float_maps_info,
    new_store,
    resolve,
    run,
    splits,
    use_client,
)
from ganloc.evaluation.ssim import score_matrix as _score_matrix
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_int

__all__ = ["DEFAULT_BLOCK", "score_matrix", "top_k"]

#: Default (query, database) maps per task: about 4 s of one core for 64 x 64 maps,
#: 16 MiB of float32 maps per side (benches/README.md, block-size sweep).
DEFAULT_BLOCK = (1024, 1024)

_OutLike = Union[None, str, "os.PathLike[str]", np.ndarray, Any]


#: Database maps per SIMD group of the core (``LANES`` in rust/src/simd.rs). The core scores
#: a call with fewer database maps than this and more queries with the roles swapped
#: (rust/src/ssim.rs), which rounds differently in the last bit; see :func:`_plan`.
_LANES = 16


class _Task:
    """One block ``[qs, qe) x [ds, de)``, computed by a call on rows ``qw`` x ``dw``."""

    __slots__ = ("de", "ds", "dw", "qe", "qs", "qw")

    def __init__(self, qs: int, qe: int, ds: int, de: int, qw: tuple[int, int],
                 dw: tuple[int, int]) -> None:
        self.qs, self.qe, self.ds, self.de, self.qw, self.dw = qs, qe, ds, de, qw, dw

    @property
    def crop(self) -> tuple[int, int, int, int]:
        """The block's rows and columns inside the call's result."""
        return (self.qs - self.qw[0], self.qe - self.qw[0], self.ds - self.dw[0],
                self.de - self.dw[0])


def _swaps(nq: int, nd: int) -> bool:
    """Whether the core computes a (nq, nd) call with the roles of q and db swapped."""
    return nd < _LANES and nq > nd


def _plan(nq: int, nd: int, bq: int, bd: int) -> list[list[_Task]]:
    """The blocks of a (nq, nd) matrix, each with the rows its core call must be given.

    The core puts 16 database maps in the SIMD lanes and swaps the roles of the two sides
    for calls with fewer than 16 database maps and more queries; the two orientations round
    differently in the last bit. Each block's call is therefore widened where needed (a
    ragged tail of fewer than 16 maps gets neighbouring maps, cropped away after) so that
    it is computed in the orientation of the single ``ganloc.score_matrix(q, db)`` call:
    lane results do not depend on which other maps share the group, so the blocks then
    equal that call's matrix bit for bit.
    """
    whole = _swaps(nq, nd)
    rows = []
    for qs, qe in splits(nq, bq):
        row = []
        for ds, de in splits(nd, bd):
            qw, dw = (qs, qe), (ds, de)
            if _swaps(qe - qs, de - ds) != whole:
                if not whole:  # the block would swap: give it >= 16 (or all nd) db maps
                    n = min(nd, max(de - ds, _LANES))
                    start = max(0, de - n)
                    dw = (start, start + n)
                else:  # the block would not swap: give it more queries than db maps
                    n = min(nq, max(qe - qs, _LANES))
                    start = max(0, qe - n)
                    qw = (start, start + n)
                assert _swaps(qw[1] - qw[0], dw[1] - dw[0]) == whole
            row.append(_Task(qs, qe, ds, de, qw, dw))
        rows.append(row)
    return rows


def _score_block(qpart: Any, dpart: Any, crop: tuple[int, int, int, int],
                 origin: tuple[int, int], opts: dict[str, Any]) -> np.ndarray:
    """One block of float32 scores (the call's result cropped to it), where the task runs.

    ``origin``: the first q and db rows the call is given (for error messages).
    """
    q, db = resolve(qpart), resolve(dpart)
    r0, r1, c0, c1 = crop
    try:
        s = _score_matrix(q, db, **opts)
    except NonFiniteError as e:
        raise NonFiniteError(f"{e} (in the block of q rows {origin[0]}.. x db rows "
                             f"{origin[1]}..; indices relative to those rows)") from None
    if (r0, r1, c0, c1) != (0, s.shape[0], 0, s.shape[1]):
        s = np.ascontiguousarray(s[r0:r1, c0:c1])
    return s


def _score_write(qpart: Any, dpart: Any, crop: tuple[int, int, int, int],
                 origin: tuple[int, int], q0: int, d0: int, opts: dict[str, Any],
                 path: Any) -> tuple[int, int]:
    """Score one block and write it into its own region (whole chunks) of a zarr array.

    A re-executed task (its worker died) writes the same bytes into the same region.
    """
    s = _score_block(qpart, dpart, crop, origin, opts)
    z = zarr.open_array(store=path, mode="r+") if isinstance(path, str) else path
    z[q0:q0 + s.shape[0], d0:d0 + s.shape[1]] = s
    return q0, d0


def _topk_of_block(qpart: Any, dpart: Any, crop: tuple[int, int, int, int],
                   origin: tuple[int, int], d0: int, k: int,
                   opts: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The (bq, min(k, bd)) best database indices and scores of one block."""
    s = _score_block(qpart, dpart, crop, origin, opts)
    kk = min(k, s.shape[1])
    order = np.argsort(-s, axis=1, kind="stable")[:, :kk]  # score desc, index asc on ties
    return order.astype(np.int64) + d0, np.take_along_axis(s, order, axis=1)


def _topk_merge(k: int, *parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Merge partial top-K lists of the same queries: the best ``k`` by (score desc, index asc).

    The order (higher score, then lower index) is total, so merging in any grouping gives the
    top-K of the whole database exactly.
    """
    idx = np.concatenate([p[0] for p in parts], axis=1)
    val = np.concatenate([p[1] for p in parts], axis=1)
    order = np.lexsort((idx, -val), axis=1)[:, :k]
    return np.take_along_axis(idx, order, axis=1), np.take_along_axis(val, order, axis=1)


def _prepare(q: Any, db: Any, block: Any, ssim_options: dict[str, Any]) -> tuple[
        Any, Any, tuple[int, int], dict[str, Any]]:
    """Validated inputs, block and options (checked here, on one pair of zero maps)."""
    q, qdt = float_maps_info(q, "q")
    db, ddt = float_maps_info(db, "db")
    if tuple(q.shape[1:]) != tuple(db.shape[1:]):
        raise ShapeError(f"db: maps must have the (H, W) of q's {tuple(q.shape[1:])}, got "
                         f"{tuple(db.shape[1:])}")
    bq, bd = check_block(block)
    if "device" in ssim_options:
        raise TypeError("device: not an option of ganloc.distributed; its tasks run the Rust "
                        "path (device=None), whose blocks equal the single call bit for bit")
    opts = dict(ssim_options)
    opts.setdefault("threads", 1)
    # the options, the window against (H, W) and the dtypes, before anything is scheduled
    hw = tuple(int(s) for s in q.shape[1:])
    _score_matrix(np.zeros((1, *hw), qdt), np.zeros((1, *hw), ddt), **opts)
    # ... and, as the single call, the values (finite, within 1e8 x data_range) of inputs
    # held in memory here (file-backed and Dask inputs are read by the tasks, which check
    # their blocks)
    for name, x, other in (("q", q, db), ("db", db, q)):
        if isinstance(x, np.ndarray) and not isinstance(x, np.memmap):
            empty = np.zeros((0, *hw), np.dtype(other.dtype))
            _score_matrix(*((x, empty) if name == "q" else (empty, x)), **opts)
    return q, db, (bq, bd), opts


def _pair_tasks(q: Any, db: Any, bq: int, bd: int, func: Any, name: str, *args: Any
                ) -> tuple[list[list[_Task]], list[list[Any]]]:
    """The block plan and one Delayed ``func(q part, db part, crop, origin, *args)`` per block.

    ``_QS`` / ``_DS`` in ``args`` stand for the block's first query / database row.
    """
    token = uuid.uuid4().hex[:12]
    nq, nd = int(q.shape[0]), int(db.shape[0])
    plan = _plan(nq, nd, bq, bd)
    qparts = Parts(q, "q", splits(nq, bq), token)
    dparts = Parts(db, "db", splits(nd, bd), token)
    tasks = []
    for row in plan:
        trow = []
        for t in row:
            a = [t.qs if x is _QS else t.ds if x is _DS else x for x in args]
            trow.append(dask.delayed(func, pure=True)(
                qparts(*t.qw), dparts(*t.dw), t.crop, (t.qw[0], t.dw[0]), *a,
                dask_key_name=f"ganloc-{name}-{token}-{t.qs}-{t.ds}"))
        tasks.append(trow)
    return plan, tasks


_QS, _DS = object(), object()  # placeholders for a block's first query / database row


def score_matrix(
    q: Any,
    db: Any,
    *,
    client: Any = None,
    block: tuple[int, int] = DEFAULT_BLOCK,
    out: _OutLike = None,
    overwrite: bool = False,
    progress: bool = False,
    **ssim_options: Any,
) -> Any:
    """The (Q, D) SSIM score matrix of :func:`ganloc.score_matrix`, block by block on Dask.

    Each task computes one ``(bq, bd)`` block (ragged at the edges) with
    ``ganloc.score_matrix(q_block, db_block, **ssim_options)``; the result is bit-identical
    to ``ganloc.score_matrix(q, db, **ssim_options)`` on one machine. Neither the inputs nor
    the result need to fit in one machine's memory: a task holds one block of each side and
    its (bq, bd) scores.

    Inputs: NumPy arrays (cut into blocks that travel in the task graph), memory-mapped
    ``.npy`` files (``np.load(path, mmap_mode="r")``; the workers re-open the file by name),
    zarr arrays (read by the workers from their store) or Dask arrays (rechunked). File
    inputs must be reachable by the workers under the same path or URL.

    Args:
        q: Query maps (Q, H, W) or one (H, W) map, float32 or float64.
        db: Database maps (D, H, W) or one (H, W) map, same H, W.
        client: A ``distributed.Client``. ``None``: the current default client, else a
            temporary in-process cluster (threads) when something must be computed here
            (``out`` given). Not used when ``out`` is ``None``.
        block: ``(bq, bd)`` query and database maps per task. Memory per running task:
            the two input blocks, ``(bq + bd) * H * W * 4`` bytes (float32), the core's
            packing of them, about 4 times that but at most 128 MiB, and the
            ``bq * bd * 4`` bytes of scores: 170 MiB for 1024 x 1024 blocks of 64 x 64
            maps (measured peak), on top of the worker process itself.
        out: Where the scores go:

            * ``None``: a lazy ``dask.array.Array`` (Q, D) float32 with chunks (bq, bd);
              compute or store it on any scheduler.
            * a path (``"S.zarr"``): a new zarr store (the installed zarr's default format)
              with chunks ``block`` (clipped to (Q, D)), written by the workers themselves,
              one whole chunk per task (so its folder must be visible to the workers under
              the same path). It is written under a temporary name next to ``out`` and
              renamed to ``out`` at the end, so ``out`` never holds a partial result; an existing
              ``out`` is an error unless ``overwrite=True`` (and then only a zarr store is
              replaced). Attributes record Q, D and the SSIM options.
            * an open ``zarr.Array`` (Q, D) float32 whose chunks divide ``block``: written
              in place by the workers (not atomic: an interrupted call leaves the finished
              blocks and NaN / old values elsewhere).
            * a writable NumPy (Q, D) float32 array (e.g. ``np.lib.format.open_memmap``):
              filled here as the blocks arrive from the workers.
        overwrite: Replace an existing zarr store at a path ``out``.
        progress: Show a tqdm bar of finished blocks on stderr.
        **ssim_options: Options of :func:`ganloc.score_matrix` (``window``, ``sigma``, ...).
            ``threads`` is the number of threads of each task (default 1: a worker runs as
            many tasks at once as it has threads).

    Returns:
        ``out=None``: the lazy (Q, D) Dask array. A path: the new store's zarr array (read
        only). A zarr or NumPy array: ``out`` itself.

    Raises:
        TypeError: A bad input type or dtype (named), unknown option (``device`` too: the
            tasks run the Rust path), bad ``client``, ``overwrite`` / ``progress`` (or an
            SSIM flag such as ``normalize``) not a bool.
        ShapeError: Different (H, W), no maps, maps smaller than the window, ``out`` of the
            wrong shape, or an ``out`` that an input is read from (sharing memory with a
            NumPy ``q`` / ``db``, a memory map of the same file range, the same zarr array,
            or a path holding an input's zarr store), as ``ganloc.score_matrix`` refuses.
        ParameterError: Bad ``block`` (or not a multiple of ``out``'s chunks), bad SSIM
            option.
        FileExistsError: ``out`` exists (without ``overwrite``, or not a zarr store).
        NonFiniteError: NaN or Inf in ``q`` or ``db``: for in-memory NumPy inputs found
            before any task is submitted (as ``ganloc.score_matrix``, with the same message;
            values beyond 1e8 x ``data_range`` likewise give its ParameterError); in
            file-backed or Dask inputs by the task that reads them (the message names the
            block).

    Example:
        >>> import numpy as np, ganloc, ganloc.distributed as gd
        >>> m = np.random.default_rng(0).random((5, 16, 16), dtype=np.float32)
        >>> S = gd.score_matrix(m[:3], m, block=(2, 2))
        >>> bool(np.array_equal(S.compute(scheduler="sync"), ganloc.score_matrix(m[:3], m)))
        True
    """
    q, db, (bq, bd), opts = _prepare(q, db, block, ssim_options)
    check_client(client)
    overwrite = check_flag(overwrite, "overwrite")
    progress = check_flag(progress, "progress")
    nq, nd = int(q.shape[0]), int(db.shape[0])
    if out is not None:
        check_out_not_input(out, {"q": q, "db": db})

    if out is None:
        plan, tasks = _pair_tasks(q, db, bq, bd, _score_block, "score", opts)
        return da.block([[da.from_delayed(d, shape=(t.qe - t.qs, t.de - t.ds), dtype=np.float32)
                          for t, d in zip(prow, trow)] for prow, trow in zip(plan, tasks)])

    attrs = {"ganloc": {"what": "SSIM score matrix", "shape": [nq, nd],
                        "options": {k: v for k, v in opts.items() if k != "threads"}}}
    if isinstance(out, (str, os.PathLike)):
        with new_store(out, "out", overwrite) as tmp:
            create_array(tmp, (nq, nd), (min(bq, nq), min(bd, nd)), "float32", attrs)
            _, tasks = _pair_tasks(q, db, bq, bd, _score_write, "write", _QS, _DS, opts,
                                   str(tmp))
            _write_all(client, tasks, progress)
        return zarr.open_array(store=str(out), mode="r")
    if isinstance(out, zarr.Array):
        check_zarr_out(out, (nq, nd), "float32", (bq, bd))
        _, tasks = _pair_tasks(q, db, bq, bd, _score_write, "write", _QS, _DS, opts, out)
        _write_all(client, tasks, progress)
        return out
    if isinstance(out, np.ndarray):
        if out.shape != (nq, nd) or out.dtype != np.float32 or not out.flags.writeable:
            raise ShapeError(f"out: expected a writable ({nq}, {nd}) float32 array, got "
                             f"{out.dtype} {out.shape}")
        plan, tasks = _pair_tasks(q, db, bq, bd, _score_block, "score", opts)
        where = [(t.qs, t.ds) for prow in plan for t in prow]
        with use_client(client) as c:
            _fill(c, [d for trow in tasks for d in trow], where, out, progress)
        return out
    raise TypeError(f"out: expected None, a path, a zarr array or a NumPy array, got "
                    f"{type(out).__name__}")


def _write_all(client: Any, tasks: list[list[Any]], progress: bool) -> None:
    flat = [d for trow in tasks for d in trow]
    with use_client(client) as c:
        run(c, flat, range(len(flat)), progress=progress, desc="score blocks")


def _fill(client: Any, tasks: list[Any], where: list[tuple[int, int]], out: np.ndarray,
          progress: bool) -> None:
    """Blocks into ``out`` on the client, as they finish (each one released after)."""
    import sys

    import distributed
    from tqdm.auto import tqdm

    futures = client.compute(tasks)
    pos = {f.key: w for f, w in zip(futures, where)}
    ac = distributed.as_completed(futures, with_results=True)
    del futures
    try:
        with tqdm(total=len(tasks), desc="score blocks", unit="task", disable=not progress,
                  file=sys.stderr) as bar:
            for f, s in ac:
                qs, ds = pos[f.key]
                out[qs:qs + s.shape[0], ds:ds + s.shape[1]] = s
                bar.update(1)
                del f, s
    except BaseException:
        ac.clear()
        raise


def top_k(
    q: Any,
    db: Any,
    k: int,
    *,
    client: Any = None,
    block: tuple[int, int] = DEFAULT_BLOCK,
    split_every: int = 8,
    progress: bool = False,
    **ssim_options: Any,
) -> tuple[np.ndarray, np.ndarray]:
    """Each query's ``k`` best database maps by SSIM, without the full (Q, D) matrix.

    Each task scores one (bq, bd) block and keeps its rows' best ``min(k, bd)`` entries;
    the partial lists of a query block are merged on the workers in a tree of
    ``split_every`` lists per merge. Memory per task is O(bq x bd) for a block and
    O(bq x k x split_every) for a merge; only the (Q, k) result reaches the client.

    Tie rule: entries are ordered by score, higher first, then by database index, lower
    first; the first ``k`` in that order are kept. The result therefore equals
    ``idx = np.argsort(-S, axis=1, kind="stable")[:, :k]`` and
    ``np.take_along_axis(S, idx, axis=1)`` of the full matrix ``S`` exactly.

    Args:
        q: Query maps (Q, H, W) or one (H, W) map (as for :func:`score_matrix`).
        db: Database maps (D, H, W), same H, W.
        k: Entries per query, 1 ..= D.
        client: A ``distributed.Client``; ``None``: the default client, else a temporary
            in-process cluster.
        block: ``(bq, bd)`` maps per task.
        split_every: Partial lists merged per merge task, >= 2.
        progress: Show a tqdm bar of finished tasks on stderr.
        **ssim_options: Options of :func:`ganloc.score_matrix` (``threads``: per task,
            default 1).

    Returns:
        ``(indices, scores)``: (Q, k) int64 database indices and their (Q, k) float32
        scores, best first.

    Raises:
        ParameterError: ``k`` outside 1 ..= D, bad ``block`` or ``split_every``.
        TypeError, ShapeError, NonFiniteError: As in :func:`score_matrix`.
    """
    q, db, (bq, bd), opts = _prepare(q, db, block, ssim_options)
    check_client(client)
    progress = check_flag(progress, "progress")
    nq, nd = int(q.shape[0]), int(db.shape[0])
    if isinstance(k, (bool, np.bool_)) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"k: expected an int, got {type(k).__name__}")
    if not 1 <= k <= nd:
        raise ParameterError(f"k: must be in 1..={nd} (the database size), got {k}")
    k = int(k)
    split_every = check_int(split_every, "split_every", 2)
    plan, blocks = _pair_tasks(q, db, bq, bd, _topk_of_block, "topk", _DS, k, opts)
    token = uuid.uuid4().hex[:12]
    tasks: list[Any] = []
    finals: list[int] = []
    for prow, level in zip(plan, blocks):
        qs = prow[0].qs
        tasks += level
        depth = 0
        while len(level) > 1:
            depth += 1
            level = [dask.delayed(_topk_merge, pure=True)(
                         k, *level[i:i + split_every],
                         dask_key_name=f"ganloc-topk-merge-{token}-{qs}-{depth}-{i}")
                     for i in range(0, len(level), split_every)]
            tasks += level
        finals.append(len(tasks) - 1)
    with use_client(client) as c:
        res = run(c, tasks, finals, progress=progress, desc="top-k tasks")
    idx = np.empty((nq, k), np.int64)
    val = np.empty((nq, k), np.float32)
    for prow, (i, v) in zip(plan, res):
        idx[prow[0].qs:prow[0].qe], val[prow[0].qs:prow[0].qe] = i, v
    return idx, val
