"""Stage-by-stage run directories with exact cache keys.

Each stage writes its files under ``run_dir/<stage>/`` and records, in
``run_dir/<stage>/stage.json``, the hash of its key (everything its result depends on:
its own settings, the identity of its data and the *tokens* of the upstream stages whose
outputs it reads), its status and its result:

* finished with the same key -> the stored result is reused;
* interrupted (status ``"running"``) with the same key -> the stage runs again **in the
  same folder** with ``resume=True``, so trainers continue from their last checkpoint;
* anything else (other key, unreadable marker) -> the old folder is moved aside to
  ``<stage>.old-<time>`` (never deleted) and the stage runs fresh.

A finished stage gets a new random token each time it is computed; downstream keys hold
it, so recomputing a stage recomputes everything that read its outputs, and reusing it
reuses them. Paths inside results are stored relative to the run directory, so a copied
run directory refers to its own files.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable

from ganloc._logging import logger
from ganloc.pipeline.config import config_hash

__all__ = ["StageRunner"]

StageFn = Callable[[Path, bool], dict[str, Any]]


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)


class StageRunner:
    """Runs named stages inside a run directory, caching their JSON results.

    Args:
        run_dir: The run directory (must exist).

    Attributes:
        timings: Stage -> seconds this call spent in it (0 when reused).
        skipped: Stages whose finished result was reused.
        resumed: Stages continued from an interrupted attempt.
        tokens: Stage -> token of its current result (see the module docstring).
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.timings: dict[str, float] = {}
        self.skipped: list[str] = []
        self.resumed: list[str] = []
        self.tokens: dict[str, str] = {}

    def run(self, name: str, params: Any, fn: StageFn) -> dict[str, Any]:
        """Run stage ``name`` (or reuse / resume it).

        Args:
            name: Stage name, also its folder name.
            params: Everything the stage's result depends on (JSON-serialisable),
                including upstream tokens.
            fn: ``fn(stage_dir, resume) -> result dict``; ``resume`` is True when an
                interrupted attempt with the same key left files in ``stage_dir``.

        Returns:
            The stage's result dict.
        """
        d = self.run_dir / name
        marker = d / "stage.json"
        key = config_hash(params)
        saved: dict[str, Any] = {}
        if marker.is_file():
            try:
                saved = json.loads(marker.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError):
                saved = {}
        same = saved.get("hash") == key
        if same and saved.get("status", "done") == "done" and "result" in saved:
            logger.info("stage %s: reusing the finished result in %s", name, d)
            self.skipped.append(name)
            self.timings[name] = 0.0
            self.tokens[name] = str(saved.get("token", key))
            return dict(saved["result"])
        resume = same and saved.get("status") == "running"
        if resume:
            logger.info("stage %s: continuing the interrupted attempt in %s", name, d)
            self.resumed.append(name)
        else:
            if d.exists():
                old = d.with_name(f"{name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
                k = 1
                while old.exists():
                    old = d.with_name(f"{name}.old-{time.strftime('%Y%m%d-%H%M%S')}-{k}")
                    k += 1
                logger.info("stage %s: configuration changed; keeping the old results in %s",
                            name, old)
                shutil.move(str(d), str(old))
            d.mkdir(parents=True)
            logger.info("stage %s: running", name)
            _write_json(marker, {"hash": key, "status": "running", "params": params})
        t0 = time.perf_counter()
        result = fn(d, resume)
        self.timings[name] = time.perf_counter() - t0
        token = uuid.uuid4().hex[:16]
        self.tokens[name] = token
        _write_json(marker, {"hash": key, "status": "done", "token": token, "params": params,
                             "result": result, "seconds": self.timings[name]})
        return result

    def rel(self, path: Path | str) -> str:
        """``path`` relative to the run directory (for stage results)."""
        p = Path(path)
        try:
            return str(p.resolve().relative_to(self.run_dir.resolve()))
        except ValueError:
            return str(p)

    def path(self, rel: str) -> Path:
        """A path stored by :meth:`rel`, resolved against this run directory."""
        p = Path(rel)
        return p if p.is_absolute() else self.run_dir / p
