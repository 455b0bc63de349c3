"""Scale-out on Dask: score matrices, top-K retrieval and feature extraction on a cluster.

An optional part of ganloc (``pip install "ganloc[distributed]"``: dask, distributed,
zarr); ``import ganloc`` never imports it. Each function splits the work into blocks that
Dask workers compute with ganloc's single-machine code, so the results equal the
single-machine ones exactly::

    >>> from distributed import Client                          # doctest: +SKIP
    >>> import ganloc.distributed as gd                         # doctest: +SKIP
    >>> client = Client("tcp://scheduler:8786")                 # doctest: +SKIP
    >>> S = gd.score_matrix(q, db, client=client, out="S.zarr")  # doctest: +SKIP
    >>> idx, scores = gd.top_k(q, db, 10, client=client)        # doctest: +SKIP

:func:`dask_client` opens and closes a client: a local cluster of worker processes or a
running scheduler's (what ``ganloc match --scheduler`` uses).
"""

from __future__ import annotations

try:
    import dask  # noqa: F401
    import dask.array  # noqa: F401
    import distributed  # noqa: F401
    import zarr  # noqa: F401
except ImportError as e:  # pragma: no cover - exercised without the extra installed
    raise ImportError(
        f"ganloc.distributed needs dask, distributed and zarr ({e}); install them with "
        'pip install "ganloc[distributed]"'
    ) from e

from ganloc.distributed.cluster import dask_client
from ganloc.distributed.extract import extract_features
from ganloc.distributed.scoring import DEFAULT_BLOCK, score_matrix, top_k

__all__ = ["DEFAULT_BLOCK", "dask_client", "extract_features", "score_matrix", "top_k"]
