"""Files and folders that appear complete or not at all, and file identities.

Every write ganloc makes goes through here: :func:`atomic_file` (any bytes),
:func:`atomic_text`, :func:`atomic_json`, :func:`atomic_npy` (on it), :func:`copy_atomic`,
and :func:`atomic_directory` for a folder built in one go. A temporary file with a random name
in the destination's folder is written, flushed to disk (``fsync``), renamed over the
destination, and the folder itself is synced so that the rename survives a crash: a reader
(or a process killed mid-write) finds the old file or the new one, never a part of one.

A leaf module (standard library only; NumPy imported by :func:`atomic_npy` when called).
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
from typing import Any, BinaryIO, Union

__all__ = ["atomic_directory", "atomic_file", "atomic_json", "atomic_npy", "atomic_text",
           "copy_atomic", "file_sha256", "sync_folder"]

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
    for _ in range(100):
        tmp = dest.with_name(f".{dest.name}.{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            break
        except FileExistsError:
            continue
    else:  # pragma: no cover - 100 collisions of 32 random bits
        raise FileExistsError(f"cannot create a temporary file next to {dest}")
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
