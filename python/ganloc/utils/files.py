"""Files that appear complete or not at all (:func:`atomic_file`), and file identities.

A leaf module (standard library only), so writing a figure or a table never imports torch.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO, Union

__all__ = ["atomic_file", "copy_atomic", "file_sha256"]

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


def copy_atomic(src: PathLike, dst: PathLike) -> None:
    """Copy ``src`` to ``dst`` through :func:`atomic_file` (``dst`` complete or untouched)."""
    import shutil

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
