"""Run directories: the marker that says ganloc made one, and one process at a time in it.

* **Marker** (:data:`MARKER`, ``ganloc-run.json``): written when ganloc creates a run
  directory (:func:`create_run_dir`, or :func:`claim_run_dir` on an empty folder). Only a
  directory with it may be resumed (:func:`check_resumable`); any other folder is refused
  before anything in it is read or written. Run directories of earlier versions (a ganloc
  ``config.json`` and at least one stage marker, no ``ganloc-run.json``) are recognised and
  get the marker.
* **Lock** (:class:`RunLock`, ``.ganloc.lock``): an exclusive ``flock`` on a file that names
  the holder (pid, host, start time). A second process fails at once with a
  :class:`~ganloc.exceptions.RunDirError` naming the holder; the kernel drops the lock of
  a process that dies, so a lock file left by a killed process is taken over (with a
  warning naming it).
"""

from __future__ import annotations

import errno
import json
import os
import socket
import time
from pathlib import Path
from types import TracebackType
from typing import Any, Optional, Union

from ganloc._logging import logger
from ganloc.exceptions import RunDirError
from ganloc.utils.files import atomic_file

__all__ = ["LOCK", "MARKER", "RunLock", "check_resumable", "claim_run_dir", "create_run_dir",
           "is_run_dir"]

#: The file that marks a directory ganloc made.
MARKER = "ganloc-run.json"
#: The lock file of the process using a run directory.
LOCK = ".ganloc.lock"

PathLike = Union[str, "os.PathLike[str]"]


def _write_marker(run_dir: Path, command: str) -> None:
    from ganloc._core import __version__

    with atomic_file(run_dir / MARKER) as f:
        f.write(json.dumps({"ganloc": __version__, "command": command,
                            "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}, indent=2)
                .encode())


def create_run_dir(root: PathLike, name: str) -> Path:
    """A new run directory ``root/name/<time>/`` (:func:`ganloc.utils.new_run_dir`), marked."""
    from ganloc.utils import new_run_dir

    d = new_run_dir(root, name)
    _write_marker(d, name)
    return d


def _legacy(run_dir: Path) -> bool:
    """A run directory of a ganloc version before the marker: its config and a stage marker."""
    from ganloc.pipeline.stages import STAGE_NAMES

    try:
        cfg = json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return False
    if not isinstance(cfg, dict) or not {"preset", "seed", "data", "gan"} <= set(cfg):
        return False
    for name in STAGE_NAMES:
        try:
            st = json.loads((run_dir / name / "stage.json").read_text())
        except (OSError, ValueError):
            continue
        if isinstance(st, dict) and "hash" in st and "status" in st:
            return True
    return False


def is_run_dir(path: PathLike) -> bool:
    """Whether ``path`` is a directory ganloc made (its marker, or an earlier version's run)."""
    p = Path(path)
    return p.is_dir() and ((p / MARKER).is_file() or _legacy(p))


def check_resumable(path: PathLike) -> Path:
    """``path`` as a run directory to resume; nothing in a refused folder is touched.

    A run directory of an earlier version gets the marker.

    Raises:
        FileNotFoundError: No such directory.
        RunDirError: A folder ganloc did not make.
    """
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"--resume: run directory not found: {p}")
    if (p / MARKER).is_file():
        return p
    if _legacy(p):
        _write_marker(p, "resume")
        return p
    raise RunDirError(f"--resume: {p} is not a ganloc run directory (no {MARKER}); refusing "
                      f"to write into it (start a new run without --resume)")


def claim_run_dir(path: PathLike, command: str = "run_pipeline") -> Path:
    """``path`` for :func:`ganloc.pipeline.run_pipeline`, marked.

    A run directory, or a folder holding nothing but what ganloc writes in one (nothing, or
    stage folders copied from another run), gets the marker.

    Raises:
        FileNotFoundError: No such directory.
        RunDirError: A folder ganloc did not make, holding other files.
    """
    p = Path(path)
    if not p.is_dir():
        raise FileNotFoundError(f"run directory not found: {p}")
    if is_run_dir(p):
        if not (p / MARKER).is_file():
            _write_marker(p, command)
        return p
    foreign = [e.name for e in p.iterdir() if not _run_entry(e.name)]
    if foreign:
        raise RunDirError(f"run directory: {p} is not a ganloc run directory (no {MARKER}) "
                          f"and holds other files ({sorted(foreign)[:3]}); refusing to write "
                          f"into it")
    _write_marker(p, command)
    return p


def _run_entry(name: str) -> bool:
    """A name ganloc writes in a run directory (a stage folder, an old one, the run files)."""
    from ganloc.pipeline.stages import STAGE_NAMES

    stage = name.split(".old-")[0]
    return (stage in STAGE_NAMES or name == LOCK
            or name in ("config.json", "summary.json", "report.md", "report.html"))


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's
        return True
    except (OSError, OverflowError):
        return False
    return True


class RunLock:
    """An exclusive lock on a run directory, held by this process (a context manager).

    Args:
        run_dir: The run directory (must exist).

    Example:
        >>> with RunLock(run_dir):  # doctest: +SKIP
        ...     run_pipeline(cfg, run_dir)
    """

    #: Lock files this process holds -> how many RunLock objects hold each (re-entrant).
    _held: dict[str, int] = {}

    def __init__(self, run_dir: PathLike) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK
        self._fd: Optional[int] = None
        self._nested = False

    @staticmethod
    def _read(fd: int) -> dict[str, Any]:
        try:
            os.lseek(fd, 0, os.SEEK_SET)
            info = json.loads(os.read(fd, 4096).decode() or "{}")
        except (OSError, ValueError):
            return {}
        return info if isinstance(info, dict) else {}

    @staticmethod
    def _describe(info: dict[str, Any]) -> str:
        if not info.get("pid"):
            return "a ganloc process"
        return (f"ganloc process {info.get('pid')} on host {info.get('host', '?')}, started "
                f"{info.get('started', '?')}")

    def _busy(self, info: dict[str, Any]) -> RunDirError:
        return RunDirError(f"run directory {self.run_dir} is in use by "
                           f"{self._describe(info)} (lock file {self.path}); wait for it to "
                           f"finish or stop it, then resume")

    def acquire(self) -> RunLock:
        """Take the lock.

        Raises:
            RunDirError: Another live process holds it (the message names it).
        """
        import fcntl

        if self._fd is not None or self._nested:
            return self
        key = str(self.path.resolve())
        if key in RunLock._held:  # this process holds it already (the CLI around run_pipeline)
            RunLock._held[key] += 1
            self._nested = True
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                info = self._read(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise self._busy(info) from None
                # a file system without flock: judge by the pid on this host
                if info.get("host") == socket.gethostname() and isinstance(
                        info.get("pid"), int) and info["pid"] != os.getpid() and _pid_alive(
                        info["pid"]):
                    os.close(fd)
                    raise self._busy(info) from None
            try:  # a holder that finished removed the file we locked: lock the new one
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        old = self._read(fd)
        if old.get("pid"):
            logger.warning("run directory %s: taking over the lock left by %s, which is no "
                           "longer running", self.run_dir, self._describe(old))
        me = {"pid": os.getpid(), "host": socket.gethostname(),
              "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, json.dumps(me).encode())
        os.fsync(fd)
        self._fd = fd
        RunLock._held[key] = 1
        return self

    def release(self) -> None:
        """Remove the lock file and drop the lock (nothing when not held)."""
        key = str(self.path.resolve())
        if self._nested:
            RunLock._held[key] -= 1
            self._nested = False
            return
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None
            RunLock._held.pop(key, None)

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, exc_type: Optional[type[BaseException]],
                 exc: Optional[BaseException], tb: Optional[TracebackType]) -> None:
        self.release()
