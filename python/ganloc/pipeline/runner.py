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

Under DDP (``torchrun``, :mod:`ganloc.utils.ddp`) rank 0 alone reads and writes the
markers and moves folders; a *collective* stage (one whose trainers use DDP: ``train-gan``,
``pose``) runs on every rank, any other on rank 0 while the others wait, and every rank
returns rank 0's result.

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
from ganloc.utils import ddp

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
        self._last_result: dict[str, Any] = {}

    def run(self, name: str, params: Any, fn: StageFn, collective: bool = False
            ) -> dict[str, Any]:
        """Run stage ``name`` (or reuse / resume it).

        Args:
            name: Stage name, also its folder name.
            params: Everything the stage's result depends on (JSON-serialisable),
                including upstream tokens.
            fn: ``fn(stage_dir, resume) -> result dict``; ``resume`` is True when an
                interrupted attempt with the same key left files in ``stage_dir``.
            collective: Under DDP, run ``fn`` on every rank (it trains with DDP) instead
                of on rank 0 alone.

        Returns:
            The stage's result dict.
        """
        if not ddp.is_distributed():
            return dict(self._run(name, params, fn))
        main = ddp.is_main()
        # rank 0 decides (reuse / resume / fresh) and prepares the folder; all follow
        if main:
            try:
                out: Any = ("done", self._run(name, params, fn, prepare_only=True))
            except Exception as e:  # the others must not wait for a result forever
                out = ("error", f"{type(e).__name__}: {e}")
                ddp.broadcast_object(out)
                raise
        out = ddp.broadcast_object(out if main else None)
        if out[0] == "error":
            raise RuntimeError(f"stage {name}: rank 0 failed: {out[1]}")
        mode = out[1]
        d = self.run_dir / name
        if mode == "reused":
            shared = ddp.broadcast_object(
                (self.tokens.get(name), self._last_result) if main else None)
            if not main:
                self.skipped.append(name)
                self.timings[name] = 0.0
            self.tokens[name] = str(shared[0])
            return dict(shared[1])
        resume = mode == "resume"
        if resume and not main:
            self.resumed.append(name)
        t0 = time.perf_counter()
        result: Any = None
        error: Exception | None = None
        if collective or main:
            try:
                result = fn(d, resume)
            except Exception as e:
                if collective:
                    raise  # every rank runs it: every rank raises
                error = e
        if main and error is None:
            self._finish(name, params, result, time.perf_counter() - t0)
        failed = f"{type(error).__name__}: {error}" if error is not None else None
        shared = ddp.broadcast_object((failed, self.tokens.get(name), result) if main else None)
        if error is not None:
            raise error
        if shared[0] is not None:
            raise RuntimeError(f"stage {name}: rank 0 failed: {shared[0]}")
        self.timings[name] = time.perf_counter() - t0
        self.tokens[name] = str(shared[1])
        return dict(shared[2])

    def _run(self, name: str, params: Any, fn: StageFn, prepare_only: bool = False) -> Any:
        """The single-process :meth:`run`; ``prepare_only``: stop before ``fn``, return the mode."""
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
            if prepare_only:
                self._last_result = dict(saved["result"])
                return "reused"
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
        if prepare_only:
            return "resume" if resume else "fresh"
        t0 = time.perf_counter()
        result = fn(d, resume)
        self._finish(name, params, result, time.perf_counter() - t0)
        return result

    def _finish(self, name: str, params: Any, result: dict[str, Any], seconds: float) -> None:
        """Record a finished stage: timing, a new token, the ``done`` marker."""
        self.timings[name] = seconds
        token = uuid.uuid4().hex[:16]
        self.tokens[name] = token
        _write_json(self.run_dir / name / "stage.json",
                    {"hash": config_hash(params), "status": "done", "token": token,
                     "params": params, "result": result, "seconds": seconds})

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
