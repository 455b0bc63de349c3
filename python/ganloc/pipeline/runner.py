"""Stage-by-stage run directories with exact cache keys.

Each stage writes its files under ``run_dir/<stage>/`` and records, in
``run_dir/<stage>/stage.json``, the hash of its key (everything its result depends on:
its own settings, the identity of its data and the *tokens* of the upstream stages whose
outputs it reads, which :meth:`StageRunner.run` adds itself), its status and its result:

* finished with the same key -> the stored result is reused;
* interrupted (status ``"running"``) with the same key -> the stage runs again **in the
  same folder** with ``resume=True``, so trainers continue from their last checkpoint;
* anything else (other key, unreadable marker) -> the old folder is moved aside to
  ``<stage>.old-<time>`` (never deleted) and the stage runs fresh.

The marker also records the SHA-256 of every file the result names (``outputs``, paths
relative to the run directory; a named folder: every file under it). Before a finished
stage is reused they are verified: a file deleted or replaced since (a checkpoint swapped
for another run's) makes the stage run again, with a warning naming the file.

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
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Callable, Mapping

from ganloc._logging import logger
from ganloc.exceptions import ParameterError
from ganloc.pipeline.config import config_hash
from ganloc.utils import ddp
from ganloc.utils.files import atomic_file, file_sha256

__all__ = ["StageRunner", "write_json"]

StageFn = Callable[[Path, bool], dict[str, Any]]


def write_json(path: Path, obj: Any) -> None:
    """``obj`` as JSON at ``path``, atomically (:func:`ganloc.utils.files.atomic_file`)."""
    with atomic_file(path) as f:
        f.write(json.dumps(obj, indent=2, default=str).encode())


def _paths(obj: Any, prefix: str) -> list[str]:
    """The strings in a stage result (nested dicts / lists) that start with ``prefix``."""
    if isinstance(obj, str):
        return [obj] if obj.startswith(prefix) else []
    if isinstance(obj, dict):
        return [p for v in obj.values() for p in _paths(v, prefix)]
    if isinstance(obj, (list, tuple)):
        return [p for v in obj for p in _paths(v, prefix)]
    return []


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

    def run(self, name: str, params: Any, fn: StageFn, collective: bool = False,
            upstream: Mapping[str, str] | None = None) -> dict[str, Any]:
        """Run stage ``name`` (or reuse / resume it).

        Args:
            name: Stage name, also its folder name.
            params: Everything else the stage's result depends on (JSON-serialisable).
            fn: ``fn(stage_dir, resume) -> result dict``; ``resume`` is True when an
                interrupted attempt with the same key left files in ``stage_dir``.
            collective: Under DDP, run ``fn`` on every rank (it trains with DDP) instead
                of on rank 0 alone.
            upstream: ``key -> upstream stage``: the key is ``params`` (a dict) plus each
                upstream stage's current token under its key.

        Returns:
            The stage's result dict.

        Raises:
            ParameterError: An upstream stage with no token in this run, or a key that
                ``params`` already holds.
        """
        params = self._with_tokens(name, params, upstream or {})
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

    def _with_tokens(self, name: str, params: Any, upstream: Mapping[str, str]) -> Any:
        """``params`` with the tokens of ``upstream`` added (``params`` itself without)."""
        if not upstream:
            return params
        clash = sorted(k for k in upstream if k in params)
        missing = sorted(s for s in upstream.values() if s not in self.tokens)
        if clash or missing:
            raise ParameterError(f"stage {name}: cannot add the upstream tokens {dict(upstream)}"
                                 f" to its key: " + (f"it already has {clash}" if clash else
                                                    f"no token of {missing} in this run"))
        return {**params, **{k: self.tokens[s] for k, s in upstream.items()}}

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
        done = same and saved.get("status", "done") == "done" and "result" in saved
        if done:
            changed = self._changed_output(saved.get("outputs") or {})
            if changed is not None:
                logger.warning("stage %s: its output %s %s since the stage finished; "
                               "computing the stage again", name, changed[0], changed[1])
                same = done = False
        if done:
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
            write_json(marker, {"hash": key, "status": "running", "params": params})
        if prepare_only:
            return "resume" if resume else "fresh"
        t0 = time.perf_counter()
        result = fn(d, resume)
        self._finish(name, params, result, time.perf_counter() - t0)
        return result

    def _finish(self, name: str, params: Any, result: dict[str, Any], seconds: float) -> None:
        """Record a finished stage: timing, a new token, its outputs' digests, ``done``."""
        self.timings[name] = seconds
        token = uuid.uuid4().hex[:16]
        self.tokens[name] = token
        write_json(self.run_dir / name / "stage.json",
                    {"hash": config_hash(params), "status": "done", "token": token,
                     "params": params, "result": result, "seconds": seconds,
                     "outputs": self._outputs(name, result)})

    def _outputs(self, name: str, result: dict[str, Any]) -> dict[str, str]:
        """Run-relative path -> SHA-256 of every file the result names.

        Files under a named folder included: what a later run reuses, verified by
        :meth:`_changed_output`.
        """
        out: dict[str, str] = {}
        for rel in _paths(result, f"{name}/"):
            p = self.run_dir / rel
            files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
            for f in files:
                if f.is_file():
                    out[f.relative_to(self.run_dir).as_posix()] = file_sha256(f)
        return out

    def _changed_output(self, outputs: dict[str, str]) -> tuple[str, str] | None:
        """The first recorded output that is missing or changed.

        Returns:
            (path, ``"is missing"`` or ``"changed"``); None when every one is as recorded
            (or none was recorded).
        """
        for rel, digest in outputs.items():
            p = self.run_dir / rel
            try:
                if file_sha256(p) != digest:
                    return str(p), "changed"
            except OSError:
                return str(p), "is missing"
        return None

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
