"""Files and folders that appear complete or not at all, file identities, and user files.

Every write ganloc makes goes through here: :func:`atomic_file` (any bytes),
:func:`atomic_text`, :func:`atomic_json`, :func:`atomic_npy` (on it), :func:`copy_atomic`,
:func:`atomic_path` for writers that need a file name (a memory-mapped ``.npy``), and
:func:`atomic_directory` for a folder built in one go. A temporary file with a random name
in the destination's folder is written, flushed to disk (``fsync``), renamed over the
destination, and the folder itself is synced so that the rename survives a crash: a reader
(or a process killed mid-write) finds the old file or the new one, never a part of one.

Reading a file a user names: :func:`read_head` (its first bytes, to tell formats apart) and
:func:`load_npy` (a float array from a ``.npy`` file, checked; never unpickled).

A leaf module (standard library only; NumPy and :mod:`ganloc.exceptions` imported by
:func:`atomic_npy` and :func:`load_npy` when called).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Union

if TYPE_CHECKING:
    import numpy as np

__all__ = ["atomic_directory", "atomic_file", "atomic_json", "atomic_npy", "atomic_path",
           "atomic_text", "copy_atomic", "file_sha256", "load_npy", "read_head", "sync_folder"]

PathLike = Union[str, "os.PathLike[str]"]


@contextlib.contextmanager
def atomic_file(path: PathLike) -> Iterator[BinaryIO]:
    """Open a temporary file next to ``path`` for writing; on success it replaces ``path``.

    The temporary file (``.<name>.<random>.tmp`` in the same folder, created with the
    usual umask permissions) is flushed to disk and renamed over ``path`` when the block
    ends; if the block raises (or is interrupted) it is removed and ``path`` is untouched,
    so no half-written file ever appears under the final name.

    Args:
        path: The destination file; its folder must exist.

    Yields:
        The open binary file.
    """
    dest = Path(path)
    tmp, fd = _temporary_next_to(dest)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    sync_folder(dest.parent)


@contextlib.contextmanager
def atomic_path(path: PathLike) -> Iterator[Path]:
    """:func:`atomic_file` for writers that open the file themselves: a temporary path.

    The temporary file (created empty, as :func:`atomic_file` makes it) is for the block to
    write by name, e.g. ``np.lib.format.open_memmap(tmp, mode="w+", ...)``; every handle on
    it must be closed (a memmap flushed and deleted) when the block ends. It is then
    flushed to disk and renamed over ``path``; if the block raises it is removed and
    ``path`` is untouched.

    Args:
        path: The destination file; its folder must exist.

    Yields:
        The temporary file's path, in the destination's folder.
    """
    dest = Path(path)
    tmp, fd = _temporary_next_to(dest)
    os.close(fd)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDWR)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    sync_folder(dest.parent)


def _temporary_next_to(dest: Path) -> tuple[Path, int]:
    """A new ``.<name>.<random>.tmp`` file in ``dest``'s folder and its write descriptor."""
    for _ in range(100):
        tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}.tmp")
        try:
            return tmp, os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
    raise FileExistsError(f"cannot create a temporary file next to {dest}")  # pragma: no cover


def sync_folder(folder: PathLike) -> None:
    """``fsync`` a folder, so that a rename into it is on disk (a no-op where unsupported)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # pragma: no cover - e.g. Windows cannot open folders
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - file systems without folder fsync
        pass
    finally:
        os.close(fd)


def atomic_text(path: PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Write ``text`` to ``path`` through :func:`atomic_file`; returns the path."""
    with atomic_file(path) as f:
        f.write(text.encode(encoding))
    return Path(path)


def atomic_json(path: PathLike, obj: Any, **dumps: Any) -> Path:
    """Write ``json.dumps(obj, **dumps)`` (plus a newline) to ``path`` atomically."""
    return atomic_text(path, json.dumps(obj, **dumps) + "\n")


def atomic_npy(path: PathLike, arr: Any) -> Path:
    """``np.save`` of ``arr`` to exactly ``path`` (no ``.npy`` appended), atomically."""
    import numpy as np

    with atomic_file(path) as f:
        np.save(f, np.asarray(arr), allow_pickle=False)
    return Path(path)


@contextlib.contextmanager
def atomic_directory(out_dir: PathLike, *, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory in a temporary sibling and move it into place only on success.

    Nothing is left at ``out_dir`` if the body raises; the temporary directory is removed.

    Args:
        out_dir: Final directory; must not exist unless ``overwrite``.
        overwrite: Replace an existing ``out_dir`` (only after the new one is complete).

    Yields:
        The temporary directory to write into.

    Raises:
        FileExistsError: If ``out_dir`` exists and ``overwrite`` is False.
    """
    out = Path(out_dir)
    if out.exists() and not overwrite:
        raise FileExistsError(f"output directory already exists: {out}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}-{secrets.token_hex(3)}"
        os.replace(out, old)
    os.replace(tmp, out)
    sync_folder(out.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def copy_atomic(src: PathLike, dst: PathLike) -> None:
    """Copy ``src`` to ``dst`` through :func:`atomic_file` (``dst`` complete or untouched)."""
    with open(src, "rb") as fin, atomic_file(dst) as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)


def file_sha256(path: PathLike) -> str:
    """The SHA-256 hex digest of a file's bytes (read in 1 MiB chunks).

    What a cached pipeline stage that reads a user's file (weights) is keyed by: the
    content, so a changed file recomputes the stage and a moved or touched one does not.

    Args:
        path: The file.

    Returns:
        64 hex digits.

    Raises:
        OSError: The file cannot be read (callers name the setting it came from).
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_head(path: PathLike, n: int, what: str) -> bytes:
    """The first ``n`` bytes of a file a user names (fewer for a shorter file, none if empty).

    What callers tell formats apart by (a ``.npz`` from a ``.npy``, a MATLAB file from a
    PyTorch checkpoint) before handing the file to a reader.

    Args:
        path: The file.
        n: How many bytes at the most.
        what: The setting or argument the file came from, for the error message.

    Raises:
        FileNotFoundError: No such file (``"<what>: file not found: <path>"``).
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: file not found: {p}")
    with open(p, "rb") as f:
        return f.read(n)


def load_npy(path: PathLike, what: str, ndims: tuple[int, ...], shape: str,
             mmap: bool = False) -> np.ndarray[Any, Any]:
    """A float32/float64 array of ``ndims`` dimensions from a .npy file, in native byte order.

    Nothing in the file is unpickled (``allow_pickle=False``): an object array is refused.

    Args:
        path: The ``.npy`` file.
        what: The argument the file came from, at the start of every error message.
        ndims: The numbers of dimensions accepted.
        shape: The expected layout in words (e.g. ``"(Q, H, W) maps"``), for the messages.
        mmap: Memory-map the file (read only) instead of reading it, unless it must be
            converted to native byte order.

    Returns:
        The array (a read-only memmap with ``mmap=True`` and a native-order file).

    Raises:
        FileNotFoundError: No such file.
        GanlocValueError: Empty file, a .npz archive, or not a readable .npy file.
        TypeError: Another dtype (ints, bools, float16, complex, objects) or ndim.
    """
    import numpy as np

    from ganloc.exceptions import GanlocValueError

    head = read_head(path, 6, what)
    if not head:
        raise GanlocValueError(f"{what}: {path} is empty (0 bytes), not a NumPy .npy file")
    if head.startswith(b"PK"):
        raise GanlocValueError(f"{what}: {path} is a .npz archive, not a .npy file; save "
                               f"{shape} with np.save")
    try:
        arr: Any = np.load(path, allow_pickle=False, mmap_mode="r" if mmap else None)
    except (ValueError, EOFError, OSError) as e:
        raise GanlocValueError(f"{what}: {path} is not a readable NumPy .npy file: {e}") from e
    if not isinstance(arr, np.ndarray):
        raise GanlocValueError(f"{what}: {path} is not a NumPy .npy array")
    if arr.dtype.kind != "f" or arr.dtype.itemsize not in (4, 8):
        raise TypeError(f"{what}: {path} holds {arr.dtype} values; expected float32 or "
                        "float64 (convert with .astype(np.float32))")
    if arr.ndim not in ndims:
        raise TypeError(f"{what}: {path} has shape {arr.shape}; expected {shape}")
    out: np.ndarray[Any, Any] = arr
    if not out.dtype.isnative:
        out = out.astype(out.dtype.newbyteorder("="))
    return out
