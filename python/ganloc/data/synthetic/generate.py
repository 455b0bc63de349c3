"""Writing the synthetic route to disk: :func:`generate_synthetic_route` (in worker processes)."""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import cv2
import numpy as np

from ganloc._logging import logger
from ganloc.data.base import Route, atomic_directory
from ganloc.data.depth import write_depth_png
from ganloc.data.folder import load_folder, write_poses_csv
from ganloc.data.images import PathLike, Size, name_list, size_hw
from ganloc.data.synthetic.looks import ALL_CONDITIONS, LOOKS, SYNTHETIC_CONDITIONS
from ganloc.data.synthetic.scene import SyntheticScene
from ganloc.data.synthetic.world import CAMERA_HEIGHT, HFOV_DEG, intrinsics
from ganloc.exceptions import DatasetError, GanlocValueError

__all__ = ["generate_synthetic_route"]

_WORKER_SCENE: dict[tuple[int, float, float], SyntheticScene] = {}


def _worker_init() -> None:
    cv2.setNumThreads(1)


def _worker_render(args: tuple[int, float, float, str, np.ndarray, tuple[int, int], int, str,
                               list[str], bool]) -> int:
    seed, length, spacing, cond, poses, hw, start, out_dir, names, depth = args
    key = (seed, length, spacing)
    if key not in _WORKER_SCENE:
        _WORKER_SCENE.clear()
        _WORKER_SCENE[key] = SyntheticScene(seed, length, spacing)
    scene = _WORKER_SCENE[key]
    ci = ALL_CONDITIONS.index(cond)
    for j, (pose, name) in enumerate(zip(poses, names)):
        out = scene.render(pose, cond, hw, noise_seed=(start + j) * 16 + ci, depth=depth)
        img, dmap = out if isinstance(out, tuple) else (out, None)
        path = os.path.join(out_dir, name)
        ok = cv2.imwrite(path, cv2.cvtColor(img, cv2.COLOR_RGB2BGR),
                         [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise DatasetError(f"cannot write image {path}")
        if dmap is not None:  # the route folder is moved into place only when complete
            write_depth_png(os.path.join(out_dir, "depth", name), dmap, atomic=False)
    return len(names)


def _render_parallel(tasks: list[Any], n_workers: int, bar: Any) -> list[Any]:
    """Render ``tasks`` in worker processes; returns the tasks left for in-process rendering.

    Workers are *spawned*, not forked: forking a process whose OpenCV/BLAS thread pools are
    running can deadlock the children. A spawned worker imports the caller's main script
    again; a script without an ``if __name__ == "__main__":`` guard would then call this
    from inside the worker. There it raises (:class:`RuntimeError`, naming the guard)
    instead of rendering - and so instead of running the rest of the script a second time
    in every worker, writing the same run directory as its parent. The parent's pool then
    breaks, and the remaining tasks are returned and rendered in-process, with a warning;
    rendering errors (DatasetError) propagate.
    """
    import multiprocessing as mp
    from concurrent.futures.process import BrokenProcessPool

    if getattr(mp.current_process(), "_inheriting", False):  # a spawned child's bootstrap
        raise RuntimeError(
            "generate_synthetic_route was called while a worker process re-imported the "
            "main script: put the script's top-level code under "
            "'if __name__ == \"__main__\":'")
    done_idx: set[int] = set()
    try:
        with ProcessPoolExecutor(n_workers, mp_context=mp.get_context("spawn"),
                                 initializer=_worker_init) as ex:
            for k, done in enumerate(ex.map(_worker_render, tasks)):
                done_idx.add(k)
                if bar is not None:
                    bar.update(done)
    except (BrokenProcessPool, RuntimeError, OSError) as e:
        if isinstance(e, OSError) and not isinstance(e, BrokenProcessPool):
            raise
        logger.warning("synthetic route: worker processes unavailable (%s); rendering in this "
                       "process (a script that renders a route needs an "
                       "'if __name__ == \"__main__\":' guard to use them)", e)
        return [t for k, t in enumerate(tasks) if k not in done_idx]
    return []


def generate_synthetic_route(
    out_dir: PathLike,
    n_frames: int = 400,
    size: Size = 256,
    conditions: Sequence[str] = SYNTHETIC_CONDITIONS,
    seed: int = 0,
    jitter: float = 1.0,
    *,
    spacing: float = 2.0,
    tolerance: float = 2.0,
    workers: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    depth: bool = True,
) -> Route:
    """Render the synthetic multi-condition route and write it as a plain folder.

    Output layout (see :mod:`ganloc.data.folder`)::

        out_dir/route.json                 name, conditions, gt_mode "place", tolerance, generator
        out_dir/<condition>/000000.png ... n_frames RGB PNGs per condition
        out_dir/<condition>/poses.csv      name,x,y,z,qw,qx,qy,qz (exact rendering poses)
        out_dir/<condition>/depth/000000.png ...  with ``depth``: 16-bit z-depth in cm
                                           (0 = sky / beyond 250 m; see :func:`read_depth`)

    ``route.json``'s ``meta.intrinsics`` is the camera matrix of the rendered size, so the
    loaded route has :meth:`Route.intrinsics` for every condition (and, with ``depth``,
    :meth:`Route.load_depth`): enough to lift any pixel to world coordinates with the pose.

    Frame ``i`` of every condition is the same place (arclength ``i * spacing``, up to the
    traversal jitter). The folder is written to a temporary sibling and renamed at the end,
    so an interrupted or failed run leaves nothing at ``out_dir``.

    Args:
        out_dir: Output folder; must not exist unless ``overwrite``.
        n_frames: Frames per condition.
        size: Image size (int = square, or ``(height, width)``).
        conditions: Conditions to render (any of :data:`ALL_CONDITIONS`), in output order.
        seed: Scene seed; the same arguments give byte-identical images.
        jitter: Scale of the per-traversal pose jitter (0 = identical poses).
        spacing: Metres between consecutive frames.
        tolerance: Ground-truth tolerance in frames recorded in ``route.json``.
        workers: Processes (default: CPU count, at most 4, or 1 for jobs under ~120 frames
            of 256x256; 1 = in-process). Workers are
            spawned, so a script calling this at import time needs the usual
            ``if __name__ == "__main__":`` guard (otherwise it falls back to one process).
        overwrite: Replace an existing ``out_dir``.
        progress: Show a tqdm bar.
        depth: Also write each frame's depth map (exactly what the image shows, at pixel
            centres, rounded to the centimetre; the images are the same either way).

    Returns:
        The :class:`Route` loaded from ``out_dir``.

    Raises:
        GanlocValueError: Unknown condition, non-positive sizes or counts.
        FileExistsError: ``out_dir`` exists and ``overwrite`` is False.
    """
    if not isinstance(n_frames, (int, np.integer)) or isinstance(n_frames, bool):
        raise TypeError(f"n_frames: expected int, got {type(n_frames).__name__}")
    if n_frames < 1:
        raise GanlocValueError(f"n_frames: must be >= 1, got {n_frames}")
    hw = size_hw(size)
    assert hw is not None
    if hw[0] < 8 or hw[1] < 8:
        raise GanlocValueError(f"size: at least 8x8 pixels, got {size!r}")
    conditions = name_list(conditions, "conditions", "condition")
    for c in conditions:
        if c not in LOOKS:
            raise GanlocValueError(f"conditions: unknown {c!r}; choose from {list(ALL_CONDITIONS)}")
    if len(set(conditions)) != len(conditions):
        raise GanlocValueError(f"conditions: duplicated names in {conditions}")
    if not (np.isfinite(jitter) and jitter >= 0):
        raise GanlocValueError(f"jitter: must be >= 0, got {jitter}")
    length = n_frames * float(spacing)
    t0 = time.perf_counter()
    scene = SyntheticScene(seed, length, spacing)
    if workers is None:  # small jobs are not worth the worker start-up (~1 s each)
        small = n_frames * len(conditions) * hw[0] * hw[1] < 120 * 256 * 256
        n_workers = 1 if small else min(4, os.cpu_count() or 1)
    else:
        n_workers = workers
    if n_workers < 1:
        raise GanlocValueError(f"workers: must be >= 1, got {workers}")
    names = [f"{i:06d}.png" for i in range(n_frames)]
    with atomic_directory(out_dir, overwrite=overwrite) as tmp:
        tasks = []
        chunk = max(8, int(math.ceil(n_frames / max(1, n_workers * 2))))
        for c in conditions:
            (tmp / c).mkdir()
            if depth:
                (tmp / c / "depth").mkdir()
            poses = scene.traversal(n_frames, c, jitter)
            write_poses_csv(tmp / c / "poses.csv", names, poses)
            for a in range(0, n_frames, chunk):
                tasks.append((scene.seed, length, float(spacing), c, poses[a:a + chunk], hw, a,
                              str(tmp / c), names[a:a + chunk], bool(depth)))
        bar: Any = None
        if progress:
            from tqdm.auto import tqdm
            bar = tqdm(total=n_frames * len(conditions), desc="synthetic route", unit="img")
        try:
            pending = tasks
            if n_workers > 1:
                pending = _render_parallel(tasks, n_workers, bar)
            if pending:
                _WORKER_SCENE[(scene.seed, length, float(spacing))] = scene
                for tk in pending:
                    done = _worker_render(tk)
                    if bar is not None:
                        bar.update(done)
        finally:
            if bar is not None:
                bar.close()
            _WORKER_SCENE.clear()
        info = {
            "name": "synthetic",
            "conditions": conditions,
            "gt_mode": "place",
            "tolerance": float(tolerance),
            "roles": {},
            "meta": {"generator": "ganloc.data.synthetic", "seed": int(seed),
                     "n_frames": int(n_frames), "size": list(hw), "jitter": float(jitter),
                     "spacing_m": float(spacing), "camera_height_m": CAMERA_HEIGHT,
                     "hfov_deg": HFOV_DEG,
                     "intrinsics": intrinsics(hw).tolist(),
                     "zones": [[float(a), b] for a, b in zip(scene.zone_start, scene.zone_kind)]},
        }
        (tmp / "route.json").write_text(json.dumps(info, indent=2), encoding="utf-8")
    logger.info("synthetic route: %d frames x %d conditions at %dx%d in %.1f s -> %s",
                n_frames, len(conditions), hw[1], hw[0], time.perf_counter() - t0, out_dir)
    return load_folder(out_dir)
