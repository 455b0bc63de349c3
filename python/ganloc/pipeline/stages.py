"""Stage-by-stage run directories.

Each stage's outputs are reused when it is rerun with the same configuration, so an
interrupted run resumes at least stage by stage.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any, Callable

from ganloc._logging import logger
from ganloc.pipeline.config import config_hash

__all__ = ["StageRunner"]


class StageRunner:
    """Runs named stages inside a run directory, caching their JSON results.

    A stage ``name`` writes its files under ``run_dir/<name>/`` and returns a
    JSON-serialisable dict, stored with the hash of its parameters in
    ``run_dir/<name>/stage.json`` once the stage has finished. A later call with the same
    parameters returns the stored dict without running; different parameters rerun it into
    a fresh folder (the old one is kept as ``<name>.old-<time>``, never deleted).

    Args:
        run_dir: The run directory (must exist).
    """

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.timings: dict[str, float] = {}
        self.skipped: list[str] = []

    def run(self, name: str, params: Any, fn: Callable[[Path], dict[str, Any]]) -> dict[str, Any]:
        """Run stage ``name`` (or reuse its result).

        Args:
            name: Stage name, also its folder name.
            params: Everything the stage's result depends on (JSON-serialisable).
            fn: ``fn(stage_dir) -> result dict``.

        Returns:
            The stage's result dict.
        """
        d = self.run_dir / name
        marker = d / "stage.json"
        key = config_hash(params)
        if marker.is_file():
            try:
                saved = json.loads(marker.read_text())
            except json.JSONDecodeError:
                saved = {}
            if saved.get("hash") == key:
                logger.info("stage %s: reusing the finished result in %s", name, d)
                self.skipped.append(name)
                self.timings[name] = 0.0
                return dict(saved["result"])
        if d.exists():
            old = d.with_name(f"{name}.old-{time.strftime('%Y%m%d-%H%M%S')}")
            shutil.move(str(d), str(old))
        d.mkdir(parents=True)
        logger.info("stage %s: running", name)
        t0 = time.perf_counter()
        result = fn(d)
        self.timings[name] = time.perf_counter() - t0
        tmp = marker.with_suffix(".tmp")
        tmp.write_text(json.dumps({"hash": key, "params": params, "result": result,
                                   "seconds": self.timings[name]}, indent=2, default=str))
        tmp.replace(marker)
        return result
