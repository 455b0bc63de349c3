"""The ``poses.csv`` that ``ganloc localize`` writes (and ``ganloc eval-pose`` reads).

Header ``name,x,y,z,qw,qx,qy,qz,place,score,method,inliers,confidence,refined``: the
first eight columns are the ``poses.csv`` of a dataset folder (camera-to-world, metres,
unit quaternion w first), so the file is a prediction ``ganloc eval-pose`` compares with the
ground truth as it is.
"""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path
from typing import Sequence, Union

from ganloc.localization.localizer import Localization

__all__ = ["CSV_HEADER", "read_localizations", "write_localizations"]

CSV_HEADER = ("name", "x", "y", "z", "qw", "qx", "qy", "qz", "place", "score", "method",
              "inliers", "confidence", "refined")


def write_localizations(path: Union[str, os.PathLike[str]],
                        results: Sequence[Localization]) -> Path:
    """Write results as ``poses.csv`` rows, atomically (complete or not at all).

    Returns:
        The path.
    """
    from ganloc.utils.files import atomic_file

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(CSV_HEADER), lineterminator="\n")
    w.writeheader()
    for r in results:
        row = r.row()
        # repr-exact floats: metres at UTM scale (northing ~ 6e6) keep their millimetres
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in row.items()})
    with atomic_file(path) as f:
        f.write(buf.getvalue().encode("utf-8"))
    return Path(path)


def read_localizations(path: Union[str, os.PathLike[str]]) -> list[dict[str, str]]:
    """The rows of a file :func:`write_localizations` wrote, as dicts of strings."""
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))
