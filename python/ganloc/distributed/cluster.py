"""The Dask client of a computation: none, a local cluster of worker processes, or a scheduler's.

``ganloc match --scheduler`` computes through :func:`dask_client`; so can a script::

    >>> with gd.dask_client("local", workers=4) as client:   # doctest: +SKIP
    ...     S = gd.score_matrix(q, db, client=client, out="S.zarr")
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from typing import Any, Optional

import distributed

from ganloc.exceptions import ParameterError

__all__ = ["dask_client"]


@contextlib.contextmanager
def dask_client(scheduler: Optional[str], workers: Optional[int] = None, *,
                names: tuple[str, str] = ("scheduler", "workers"),
                verbose: bool = False) -> Iterator[Optional[Any]]:
    """A :class:`distributed.Client` for the block, closed (with its cluster) at the end.

    Everything is checked before a worker process starts; a cluster whose client cannot be
    made is closed again, so no worker processes are left behind.

    Args:
        scheduler: None (no client: the ``ganloc.distributed`` functions then use the
            current default client, else a temporary in-process cluster); ``"local"``: a
            :class:`distributed.LocalCluster` of ``workers`` processes of one thread each
            on this machine; else a scheduler's address (``tcp://HOST:8786``), connected
            to with a 30 s timeout.
        workers: ``scheduler="local"`` only: worker processes, 1 ..= 4 x the cores
            (default: the cores).
        names: How ``scheduler`` and ``workers`` are called in error messages (the
            command line passes its flags).
        verbose: Say on stderr how many worker processes a local cluster has.

    Yields:
        The client, or None for ``scheduler=None``.

    Raises:
        ParameterError: ``workers`` without ``scheduler="local"`` or out of range; a
            ``scheduler`` that is neither ``"local"`` nor an address.
        OSError: The scheduler cannot be reached.
    """
    s_name, w_name = names
    if workers is not None and scheduler != "local":
        raise ParameterError(f"{w_name}: only with {s_name} local")
    if scheduler is None:
        yield None
        return
    if scheduler == "local":
        cores = os.cpu_count() or 1
        n = workers if workers is not None else cores
        if not 1 <= n <= 4 * cores:
            raise ParameterError(f"{w_name}: must be in 1..={4 * cores}, got {n}")
        with contextlib.ExitStack() as stack:
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=n, threads_per_worker=1, processes=True, dashboard_address=":0"))
            if verbose:
                print(f"local Dask cluster: {n} worker processes x 1 thread", file=sys.stderr)
            yield stack.enter_context(distributed.Client(cluster))
        return
    if "://" not in scheduler and ":" not in scheduler:
        raise ParameterError(f"{s_name}: expected 'local' or an address such as "
                             f"tcp://HOST:8786, got {scheduler!r}")
    try:
        client = distributed.Client(scheduler, timeout=30)
    except OSError as e:
        raise OSError(f"{s_name}: cannot reach {scheduler}: {e}") from e
    with client:
        yield client
