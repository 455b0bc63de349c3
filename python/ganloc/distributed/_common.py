"""What the Dask functions share: input sources, block splits, new zarr stores, running tasks.

Inputs become per-block *parts* that a task turns into a NumPy array where it runs:

* file-backed inputs (memory-mapped ``.npy`` files, zarr arrays) become :class:`Rows`
  references (file name and offset, or the zarr array): the task reads its own rows, so
  nothing but the reference travels and a re-executed task simply reads them again;
* in-memory NumPy arrays are cut into blocks that travel inside the task graph (the
  scheduler holds them, so a block lost with a worker is sent again);
* Dask arrays keep their own graph, rechunked to the blocks.
"""

from __future__ import annotations

import contextlib
import mmap
import os
import secrets
import shutil
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Optional, Union

import dask
import dask.array as da
import distributed
import numpy as np
import zarr
from tqdm.auto import tqdm

from ganloc.exceptions import ParameterError, ShapeError, check_int

__all__ = [
    "Parts",
    "Rows",
    "as_parts",
    "check_block",
    "check_client",
    "check_flag",
    "check_out_not_input",
    "float_maps_info",
    "new_store",
    "resolve",
    "run",
    "splits",
    "use_client",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Files that mark a folder as a zarr store (zarr 2 arrays / groups, zarr 3).
_ZARR_MARKERS = (".zarray", ".zgroup", "zarr.json")


class _MemmapReader:
    """Rows of a C-contiguous array in a file, opened with :class:`numpy.memmap` on read."""

    __slots__ = ("dtype", "offset", "path", "shape")

    def __init__(self, path: str, offset: int, dtype: str, shape: tuple[int, ...]) -> None:
        self.path, self.offset, self.dtype, self.shape = path, offset, dtype, shape

    def read(self, start: int, stop: int) -> np.ndarray:
        m = np.memmap(self.path, dtype=np.dtype(self.dtype), mode="r", offset=self.offset,
                      shape=self.shape)
        return np.array(m[start:stop])


class _ZarrReader:
    """Rows of a zarr array (pickled with its store, e.g. a local path)."""

    __slots__ = ("array",)

    def __init__(self, array: Any) -> None:
        self.array = array

    def read(self, start: int, stop: int) -> np.ndarray:
        return np.asarray(self.array[start:stop])


class Rows:
    """Rows ``[start, stop)`` of a file-backed input, read by the task that needs them."""

    __slots__ = ("reader", "start", "stop")

    def __init__(self, reader: Union[_MemmapReader, _ZarrReader], start: int, stop: int) -> None:
        self.reader, self.start, self.stop = reader, start, stop

    def load(self) -> np.ndarray:
        return self.reader.read(self.start, self.stop)


def resolve(part: Any) -> Any:
    """The array (or list of paths) a part stands for, where the task runs."""
    return part.load() if isinstance(part, Rows) else part


def splits(n: int, b: int) -> list[tuple[int, int]]:
    """``[(0, b), (b, 2b), ..., (.., n)]``: the last block may be shorter (ragged)."""
    return [(s, min(s + b, n)) for s in range(0, n, b)]


def check_block(block: Any, name: str = "block") -> tuple[int, int]:
    """``block`` as two ints >= 1, or a clear error naming ``name``."""
    if not isinstance(block, (tuple, list)) or len(block) != 2:
        raise TypeError(f"{name}: expected a pair (bq, bd) of ints, got {block!r}")
    bq = check_int(block[0], f"{name}[0]", 1)
    bd = check_int(block[1], f"{name}[1]", 1)
    return bq, bd


def check_flag(value: Any, name: str) -> bool:
    """``value`` as a bool, or a TypeError naming ``name`` (``"no"`` and ``1`` are not bools)."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected a bool, got {type(value).__name__}")
    return bool(value)


def check_client(client: Any) -> None:
    if client is not None and not isinstance(client, distributed.Client):
        raise TypeError(f"client: expected a distributed.Client or None, got "
                        f"{type(client).__name__}")


def _memmap_reader(x: np.ndarray) -> Optional[_MemmapReader]:
    """A by-file reference to memmap ``x``, or None when ``x`` cannot be re-read from its file.

    Views are allowed as long as they are C-contiguous: their file offset is the mapping's
    start plus their distance from the mapping's first byte.
    """
    if not isinstance(x, np.memmap) or getattr(x, "filename", None) is None:
        return None
    mm = getattr(x, "_mmap", None)
    if mm is None or getattr(x, "mode", "c") == "c" or not x.flags.c_contiguous:
        return None  # copy-on-write memmaps may differ from their file
    try:
        first = np.frombuffer(mm, dtype=np.uint8, count=1).ctypes.data
    except (TypeError, ValueError):  # pragma: no cover - a closed or odd mapping
        return None
    start = int(x.offset) - int(x.offset) % mmap.ALLOCATIONGRANULARITY
    offset = start + (x.ctypes.data - first)
    return _MemmapReader(str(x.filename), offset, x.dtype.str, tuple(int(s) for s in x.shape))


def float_maps_info(x: Any, name: str, ndims: tuple[int, ...] = (2, 3)) -> tuple[Any, np.dtype]:
    """``x`` as an (N, ...) array-like of float32/float64 values (2-D: one map), and its dtype.

    NumPy arrays (memmaps included), zarr arrays and Dask arrays are kept as they are; other
    array-likes are converted with :func:`numpy.asarray`.

    Raises:
        TypeError: Another type or dtype, or another number of dimensions.
        ShapeError: No maps.
    """
    if x is None or isinstance(x, (str, bytes, os.PathLike)):
        raise TypeError(f"{name}: expected a float32 or float64 array (NumPy, memmap, zarr or "
                        f"Dask), got {type(x).__name__}")
    if not isinstance(x, (np.ndarray, da.Array, zarr.Array)):
        x = np.asarray(x)
    dt = np.dtype(x.dtype)
    if dt.kind != "f" or dt.itemsize not in (4, 8):
        raise TypeError(f"{name}: expected dtype float32 or float64, got {dt} "
                        f"(convert with .astype(np.float32))")
    if len(x.shape) not in ndims:
        from ganloc.exceptions import DimensionError

        raise DimensionError(f"{name}: expected a 3-D (N, H, W) array or one (H, W) map, got "
                             f"shape {tuple(x.shape)}")
    if any(isinstance(n, float) and np.isnan(n) for n in x.shape):
        raise ShapeError(f"{name}: a Dask array of unknown chunk sizes {tuple(x.shape)}; call "
                         ".compute_chunk_sizes() first")
    if len(x.shape) == 2:
        x = np.asarray(x)[None]  # one map: small, held in memory
    if x.shape[0] == 0:
        raise ShapeError(f"{name}: no maps (shape {tuple(x.shape)})")
    return x, dt


class Parts:
    """Parts of one input for row ranges: the regular blocks, and any other window on demand.

    Each distinct window becomes one part (one graph key for in-memory and Dask inputs),
    shared by every task that uses it.

    Args:
        x: (N, ...) NumPy array / memmap, zarr array or Dask array, or a list of paths.
        name: Used in the graph keys.
        bounds: The regular row ranges (blocks) covering ``0 .. N``.
        token: Makes the keys of this call unique.
    """

    def __init__(self, x: Any, name: str, bounds: Sequence[tuple[int, int]], token: str) -> None:
        self.x, self.name, self.token = x, name, token
        self.reader: Optional[Union[_MemmapReader, _ZarrReader]] = None
        if isinstance(x, zarr.Array):
            self.reader = _ZarrReader(x)
        elif isinstance(x, np.ndarray) and not isinstance(x, da.Array):
            self.reader = _memmap_reader(x)
        self.cache: dict[tuple[int, int], Any] = {}
        if isinstance(x, da.Array) and bounds:
            chunks = (tuple(e - s for s, e in bounds),) + tuple((n,) for n in x.shape[1:])
            for w, blk in zip(bounds, x.rechunk(chunks).to_delayed().ravel()):
                self.cache[w] = blk

    def __call__(self, start: int, stop: int) -> Any:
        w = (start, stop)
        if w not in self.cache:
            self.cache[w] = self._make(start, stop)
        return self.cache[w]

    def _make(self, s: int, e: int) -> Any:
        x = self.x
        if self.reader is not None:
            return Rows(self.reader, s, e)
        if isinstance(x, da.Array):
            return x[s:e].rechunk(-1).to_delayed().ravel()[0]
        if isinstance(x, np.ndarray):
            return dask.delayed(np.ascontiguousarray(x[s:e]),
                                name=f"ganloc-{self.name}-{self.token}-{s}-{e}",
                                traverse=False)
        return list(x[s:e])  # image paths: plain data


def as_parts(x: Any, name: str, bounds: Sequence[tuple[int, int]], token: str) -> list[Any]:
    """One part per ``(start, stop)`` of ``bounds`` (see :class:`Parts`)."""
    parts = Parts(x, name, bounds, token)
    return [parts(s, e) for s, e in bounds]


# ---------------------------------------------------------------------------- aliasing
def _backing(x: Any) -> list[Any]:
    """The NumPy and zarr arrays whose memory or store input ``x`` is read from.

    ``x`` itself, or for a Dask array the ones its graph holds (``da.from_zarr``; NumPy
    arrays that ``da.from_array`` keeps).
    """
    if isinstance(x, (np.ndarray, zarr.Array)):
        return [x]
    if not isinstance(x, da.Array):
        return []
    try:
        from dask._task_spec import DataNode
    except ImportError:  # pragma: no cover - older dask: plain graph values
        DataNode = ()  # noqa: N806
    found = []
    for v in dict(x.__dask_graph__()).values():
        if isinstance(v, DataNode):
            v = v.value
        if isinstance(v, (np.ndarray, zarr.Array)):
            found.append(v)
    return found


def _zarr_location(z: Any) -> tuple[Any, str]:
    """(store folder, or the store object for other stores; array path) of a zarr array."""
    store = z.store
    root = getattr(store, "root", None) or getattr(store, "path", None)  # zarr 3 / zarr 2
    if isinstance(root, (str, os.PathLike)) and str(root):
        return os.path.realpath(os.fspath(root)), str(z.path or "")
    return id(store), str(z.path or "")


def _memmap_bytes(x: np.ndarray) -> Optional[tuple[str, Optional[tuple[int, int]]]]:
    """(real file path, the byte range ``x`` covers in it, or None when unknown) of a memmap."""
    if not isinstance(x, np.memmap) or getattr(x, "filename", None) is None:
        return None
    r = _memmap_reader(x)
    span = (r.offset, r.offset + x.nbytes) if r is not None else None
    return os.path.realpath(str(x.filename)), span


def _shares(out: Any, x: Any) -> bool:
    """Whether writing NumPy / zarr ``out`` could change what input array ``x`` reads."""
    if isinstance(out, np.ndarray) and isinstance(x, np.ndarray):
        if np.may_share_memory(out, x):
            return True
        fo, fx = _memmap_bytes(out), _memmap_bytes(x)
        if fo is None or fx is None or fo[0] != fx[0]:
            return False
        if fo[1] is None or fx[1] is None:  # the same file, ranges unknown
            return True
        return fo[1][0] < fx[1][1] and fx[1][0] < fo[1][1]
    if isinstance(out, zarr.Array) and isinstance(x, zarr.Array):
        return _zarr_location(out) == _zarr_location(x)
    return False


def check_out_not_input(out: Any, inputs: dict[str, Any]) -> None:
    """Refuse an ``out`` that an input is read from, before anything is scheduled.

    As ``ganloc.score_matrix`` refuses an ``out`` sharing memory with ``q`` or ``db``: the
    tasks read their input blocks while results are written, so such an ``out`` would
    change the inputs of later tasks (and the input itself). ``out`` is a NumPy array
    (memory maps of the same file count), a zarr array (the same array of the same store),
    or the path of a new zarr store (an input zarr store at or inside that path). Dask
    inputs are checked through the NumPy / zarr arrays their graph holds.

    Raises:
        ShapeError: ``out`` is (part of) the memory or the store of an input, named.
    """
    for name, x in inputs.items():
        backing = _backing(x)
        if isinstance(out, (str, os.PathLike)):
            dest = os.path.realpath(os.fspath(out))
            for z in backing:
                loc = _zarr_location(z)[0] if isinstance(z, zarr.Array) else None
                if isinstance(loc, str) and (loc == dest or loc.startswith(dest + os.sep)):
                    raise ShapeError(f"out: {out} holds the zarr store {name} is read from; "
                                     "write the result to another path")
        elif any(_shares(out, b) for b in backing):
            raise ShapeError(f"out: shares memory (or its store) with the input {name}; pass "
                             "a separate array")


# ---------------------------------------------------------------------------- zarr stores
def is_zarr_store(path: Path) -> bool:
    return path.is_dir() and any((path / m).exists() for m in _ZARR_MARKERS)


def _check_new_path(path: Path, name: str, overwrite: bool) -> None:
    if not path.parent.is_dir():
        raise FileNotFoundError(f"{name}: folder not found: {path.parent}")
    if path.exists() or path.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{name}: {path} already exists (pass overwrite=True / "
                                  "--overwrite to replace it)")
        if not is_zarr_store(path):
            raise FileExistsError(f"{name}: {path} exists and is not a zarr store; not "
                                  "replacing it")


@contextlib.contextmanager
def new_store(out: PathLike, name: str, overwrite: bool) -> Iterator[Path]:
    """A temporary folder next to ``out`` for a new zarr store; on success it becomes ``out``.

    The store is written under ``.<name>.<random>.tmp`` in the same folder (so the workers
    must see that folder under the same path: a local cluster, or a shared filesystem) and
    renamed to ``out`` when the block ends without error; on error it is removed, and
    ``out`` (absent, or with ``overwrite`` an existing zarr store) is untouched.

    Raises:
        FileExistsError: ``out`` exists and ``overwrite`` is false, or it is not a zarr
            store (never removed).
        FileNotFoundError: Its folder does not exist.
    """
    dest = Path(out).absolute()
    _check_new_path(dest, name, overwrite)
    tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}.tmp")
    try:
        yield tmp
        _check_new_path(dest, name, overwrite)  # again: it may have appeared meanwhile
        if dest.exists():
            old = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}.old")
            os.rename(dest, old)
            os.rename(tmp, dest)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, dest)
    except BaseException:
        remove_settled(tmp)
        raise


def remove_settled(path: Path, settle: float = 0.5, timeout: float = 10.0) -> None:
    """Remove the folder ``path`` and keep removing it until it stays absent ``settle`` s.

    After a failed run a cancelled task that had already opened the store may still write
    one chunk (recreating folders while the first removal runs); tasks that open the store
    later fail to (``mode="r+"``), so the folder settles as absent within one write.
    """
    deadline = time.monotonic() + timeout
    gone_since: Optional[float] = None
    while time.monotonic() < deadline:
        if os.path.lexists(path):
            shutil.rmtree(path, ignore_errors=True)
            gone_since = None
        elif gone_since is None:
            gone_since = time.monotonic()
        elif time.monotonic() - gone_since >= settle:
            return
        time.sleep(0.02)


def create_array(path: Path, shape: tuple[int, ...], chunks: tuple[int, ...],
                 dtype: str, attrs: dict[str, Any]) -> Any:
    """A new zarr array at ``path`` (zarr 2 or 3, each in its default format), NaN-filled."""
    z = zarr.open_array(store=str(path), mode="w-", shape=shape, chunks=chunks, dtype=dtype,
                        fill_value=np.nan if np.dtype(dtype).kind == "f" else 0)
    z.attrs.update(attrs)
    return z


def check_zarr_out(out: Any, shape: tuple[int, ...], dtype: str, block: tuple[int, ...]) -> None:
    """An existing zarr array given as ``out``: shape, dtype, and blocks = whole chunks."""
    if tuple(out.shape) != shape:
        raise ShapeError(f"out: expected a zarr array of shape {shape}, got {tuple(out.shape)}")
    if np.dtype(out.dtype) != np.dtype(dtype):
        raise TypeError(f"out: expected dtype {dtype}, got {np.dtype(out.dtype)}")
    for ax, (b, c) in enumerate(zip(block, out.chunks)):
        if b % c:
            raise ParameterError(
                f"block: {block} must be a multiple of out's chunks {tuple(out.chunks)} "
                f"(axis {ax}) so that no two tasks write into the same chunk")
    store = getattr(out, "store", None)
    if isinstance(store, dict) or "Memory" in type(store).__name__:
        raise ParameterError("out: an in-memory zarr store cannot be written by the workers; "
                             "give a path or a store on disk / object storage")


# ---------------------------------------------------------------------------- running
@contextlib.contextmanager
def use_client(client: Any) -> Iterator[Any]:
    """``client``; else the current default client; else a temporary in-process cluster.

    The temporary cluster (threads of this process, one per core) needs no set-up and
    gives the same results; it is closed at the end.
    """
    check_client(client)
    if client is not None:
        yield client
        return
    try:
        current = distributed.default_client()
    except ValueError:
        current = None
    if current is not None:
        yield current
        return
    with distributed.LocalCluster(n_workers=1, threads_per_worker=os.cpu_count() or 1,
                                  processes=False, dashboard_address=":0") as cluster, \
            distributed.Client(cluster) as tmp:
        yield tmp


def run(client: Any, tasks: Sequence[Any], keep: Sequence[int], *, progress: bool,
        desc: str) -> list[Any]:
    """Compute Delayed ``tasks`` on ``client``; return the results of ``tasks[i]``, i in keep.

    Other results are released as soon as they are done (their dependents still get
    them). A tqdm bar on stderr counts finished tasks. On error or Ctrl-C the remaining
    tasks are cancelled and the error re-raised.
    """
    futures = client.compute(list(tasks))
    kept = [futures[i] for i in keep]
    ac = distributed.as_completed(futures)
    del futures
    try:
        with tqdm(total=len(tasks), desc=desc, unit="task", disable=not progress,
                  file=sys.stderr) as bar:
            for f in ac:
                if f.status == "error":
                    f.result()  # raises the task's exception
                bar.update(1)
                del f
        return list(client.gather(kept))
    except BaseException:
        ac.clear()
        client.cancel(kept)
        raise
