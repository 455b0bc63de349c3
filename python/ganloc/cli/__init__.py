"""The ``ganloc`` command line (also ``python -m ganloc``).

Pipeline commands (``demo``, ``experiment``, ``train-gan``, ``select-layer``, ``train-pose``)
run the stages of :func:`ganloc.pipeline.run_pipeline` in a new timestamped run directory
(or resume one with ``--resume``); utility commands (``synth``, ``extract``, ``match``,
``evaluate``, ``eval-pose``) work on files.

Under ``torchrun --nproc_per_node=N -m ganloc <pipeline command> ...`` the pipeline commands
train with PyTorch DDP (:mod:`ganloc.utils.ddp`): rank 0 makes the run directory, writes
every file and prints; the other ranks log warnings only.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import NoReturn, Optional, Sequence

from ganloc.cli import extract, localize, match, pipeline
from ganloc.cli._common import FMT

__all__ = ["main"]

#: The command modules, in the order their commands are listed: each has ``register(sub)``.
COMMANDS = (pipeline, extract, match, localize)


class _Parser(argparse.ArgumentParser):
    """argparse with ganloc's one-line ``ganloc: error: ...`` (exit 2) for bad arguments."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"ganloc: error: {message} (see {self.prog} --help)\n")


def _out_of_memory(e: BaseException) -> bool:
    """Whether ``e`` is an allocation failure of torch (CPU allocator or CUDA)."""
    import torch

    if isinstance(e, torch.cuda.OutOfMemoryError):
        return True
    msg = str(e).lower()
    return "out of memory" in msg or ("alloc" in msg and "memory" in msg)


def _parser() -> argparse.ArgumentParser:
    from ganloc import __version__

    p = _Parser(prog="ganloc", description=__doc__, formatter_class=FMT)
    p.add_argument("--version", action="version", version=f"ganloc {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``ganloc`` command line.

    Mistakes a user can make (bad arguments, missing or malformed files, input arrays of
    the wrong dtype or shape, bad configuration, unknown conditions, a GPU asked for but
    absent) print one ``ganloc: error: ...`` line and exit with status 2 (``-v`` shows the
    traceback instead).

    Args:
        argv: Arguments without the program name; ``None`` reads ``sys.argv``.

    Returns:
        The process exit status.
    """
    args = _parser().parse_args(argv)
    import os

    from ganloc._logging import setup_logging

    level = logging.DEBUG if args.verbose else logging.INFO
    if os.environ.get("RANK", "0") != "0":  # torchrun's other ranks: rank 0 logs
        level = logging.WARNING
    setup_logging(level)
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        run_dir = getattr(args, "run_dir", None)  # set by the pipeline commands
        if run_dir is not None:
            import shlex

            print(f"ganloc: interrupted (finished stages are kept; rerun with --resume "
                  f"{shlex.quote(str(run_dir))})", file=sys.stderr)
        else:
            print("ganloc: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError, TypeError, MemoryError, RuntimeError) as e:
        # TypeError: a wrong dtype / shape of an input file, as the core reports it;
        # RuntimeError: only torch's allocators (CPU "not enough memory", CUDA OOM)
        if args.verbose or (isinstance(e, RuntimeError) and not _out_of_memory(e)):
            raise
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if isinstance(e, RuntimeError):
            run_dir = getattr(args, "run_dir", None)
            msg = (f"out of memory ({msg.strip()}); use smaller sizes or another --device"
                   + (f" (finished stages are kept in {run_dir})" if run_dir else ""))
        print(f"ganloc: error: {msg}", file=sys.stderr)
        return 2
