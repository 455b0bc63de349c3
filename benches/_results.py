"""Result files and README tables shared by the study scripts (bench_invariance, bench_pose,
bench_synthetic).

Every run of a study writes its own JSON list of rows (``benches/results/<stem>*.json``), so
parallel runs never write the same file; tables merge all of them, keeping the newest row per
(variant, seed). README blocks live between ``<!-- name:begin -->`` / ``<!-- name:end -->``
markers and are replaced under a lock, so studies running at the same time do not undo each
other's tables.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import statistics
from pathlib import Path
from typing import Any, Optional

HERE = Path(__file__).resolve().parent
RESULTS_DIR = HERE / "results"
README = HERE / "README.md"

__all__ = ["README", "RESULTS_DIR", "study_args", "load_rows", "mean_sd", "merged_rows",
           "put_row", "save_rows", "write_block"]


def study_args(ap: argparse.ArgumentParser, work: str, results: Path,
                   results_help: Optional[str] = None) -> None:
    """The options every study takes: ``--seeds``, ``--work``, ``--results``, ``--report-only``.

    Args:
        ap: The study's parser.
        work: Default folder of its runs.
        results: Default results file of this run.
        results_help: Help text of ``--results``.
    """
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--work", type=Path, default=Path(work))
    ap.add_argument("--results", type=Path, default=results, help=results_help)
    ap.add_argument("--report-only", action="store_true")


def put_row(rows: list[dict[str, Any]], row: dict[str, Any]) -> list[dict[str, Any]]:
    """``rows`` with ``row`` in place of the earlier one of its (variant, seed), at the end."""
    key = (row["variant"], row["seed"])
    return [r for r in rows if (r["variant"], r["seed"]) != key] + [row]


def mean_sd(xs: list[float], digits: int = 3) -> str:
    """A table cell: the value (one run), mean ± sample standard deviation, or "–" (none)."""
    if not xs:
        return "–"
    if len(xs) == 1:
        return f"{xs[0]:.{digits}f}"
    return f"{statistics.mean(xs):.{digits}f} ± {statistics.stdev(xs):.{digits}f}"


def load_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of one results file ([] when it does not exist yet)."""
    return json.loads(path.read_text()) if path.exists() else []


def merged_rows(stem: str) -> list[dict[str, Any]]:
    """Rows of every ``results/<stem>*.json``, the newest file winning per (variant, seed)."""
    rows: dict[tuple[str, int], dict[str, Any]] = {}
    for f in sorted(RESULTS_DIR.glob(f"{stem}*.json"), key=lambda p: p.stat().st_mtime):
        for r in load_rows(f):
            rows[(r["variant"], r["seed"])] = r
    return list(rows.values())


def save_rows(rows: list[dict[str, Any]], path: Path) -> None:
    """Write a results file atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(rows, indent=1))
    os.replace(tmp, path)


def write_block(name: str, heading: str, body: str, readme: Path = README) -> None:
    """Replace the ``name`` block of benches/README.md (append it under ``heading`` if new)."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    block = f"{begin}\n{body}\n{end}"
    with open(readme.with_name(f".{readme.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        text = readme.read_text()
        if begin in text:
            i, j = text.index(begin), text.index(end) + len(end)
            text = text[:i] + block + text[j:]
        else:
            text = text.rstrip() + f"\n\n## {heading}\n\n{block}\n"
        tmp = readme.with_name(f".{readme.name}.tmp")
        tmp.write_text(text)
        os.replace(tmp, readme)
