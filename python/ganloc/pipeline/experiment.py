"""The paper's protocol end to end: the stages of :mod:`ganloc.pipeline.stages` in one run.

Data, CycleGAN, layer selection, fused features, place recognition against the baselines,
and pose regression. Every method's Q x D scores (ours, raw-pixel SSIM) or matches
(SeqSLAM, HOG + network flow) go through the one evaluation path,
:mod:`ganloc.evaluation.metrics`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping, Optional

from ganloc.exceptions import ParameterError
from ganloc.pipeline import checks, dataset
from ganloc.pipeline.rundir import RunLock, claim_run_dir
from ganloc.pipeline.runner import StageRunner, write_json
from ganloc.pipeline.stages import (
    STAGE_NAMES,
    STAGES,
    Context,
    netvlad,
    pose,
    run_stages,
    synth,
    train_gan,
)
from ganloc.pipeline.stages.match import METHOD_LABELS

__all__ = ["METHOD_LABELS", "STAGE_NAMES", "check_config", "check_inputs", "run_pipeline",
           "validate"]


def check_config(cfg: Mapping[str, Any]) -> None:
    """Validate every setting of a resolved configuration (values only; nothing is read).

    One loop over the owners of the settings: the run-level keys here, ``[data]`` by
    :func:`ganloc.pipeline.dataset.check`, every stage's tables by the ``check(cfg)`` of
    its module (:data:`ganloc.pipeline.stages.STAGES`, in run order), ``[localize]`` by
    the localizer's rules: types, ranges, finiteness, known names and the component
    configurations (CycleGAN / PoseNet / NetVLAD fields).

    Raises:
        ParameterError: The first problem, naming the setting.
    """
    for check in (_check_run, dataset.check,
                  *(s.check for s in STAGES if hasattr(s, "check")), _check_localize):
        check(cfg)


def _check_run(cfg: Mapping[str, Any]) -> None:
    """The run-level keys (``seed``, ``device``)."""
    seed = cfg["seed"]
    if not 0 <= seed < 2**32:
        raise ParameterError(f"config: 'seed' must be in [0, 2**32), got {seed}")
    checks.device_name(cfg["device"], "device")


def _check_localize(cfg: Mapping[str, Any]) -> None:
    """The ``[localize]`` table (ganloc map build / localize and the pose stage read it)."""
    from ganloc.localization.localizer import check_settings

    check_settings(cfg["localize"])


def validate(cfg: Mapping[str, Any]) -> None:
    """Check a whole configuration before anything is created.

    Every setting (:func:`check_config`: each stage module's ``check``), the device, the
    dataset (root, kind, loader options, every condition the stages' ``condition_uses``
    name; file listings only) and the files the stages read (``check_inputs`` of the stage
    modules that have one: weights loaded strictly, nothing written).

    Raises:
        ParameterError, FileNotFoundError: The first problem, naming the setting.
    """
    from ganloc.utils import resolve_device

    check_config(cfg)
    resolve_device(cfg["device"])
    uses = [u for s in STAGES if hasattr(s, "condition_uses") for u in s.condition_uses(cfg)]
    dataset.check_data(cfg, uses, synth.rendered_conditions(cfg))
    check_inputs(cfg)


def check_inputs(cfg: Mapping[str, Any]) -> None:
    """The files a configuration names for the stages (weights): ``check_inputs`` of each.

    Loaded strictly, nothing written; the dataset is not listed (:func:`validate` does).

    Raises:
        ParameterError, FileNotFoundError, CheckpointError: The first problem, naming it.
    """
    for stage in STAGES:
        inputs = getattr(stage, "check_inputs", None)
        if inputs is not None:
            inputs(cfg)


def run_pipeline(cfg: Mapping[str, Any], run_dir: Path, *, stop_after: Optional[str] = None
                 ) -> dict[str, Any]:
    """Run (or resume) every stage of the protocol in ``run_dir``.

    Stages (:data:`STAGE_NAMES`): ``synth`` (synthetic data only), ``train-gan``,
    ``select-layer``, ``extract``, ``match`` (place recognition per condition pair, PR
    figures), ``pose`` (PoseNet, PoseNet++, ours and the baselines); the report files are
    written by :mod:`ganloc.pipeline.report`.

    Args:
        cfg: A resolved configuration (:func:`ganloc.pipeline.config.load_config`),
            validated by :func:`validate` (the CLI does so before creating ``run_dir``).
        run_dir: The run directory (created by the caller, never overwritten).
        stop_after: Stop after this stage (for the per-stage CLI commands).

    Under DDP (``torchrun``) every rank calls this with the same ``run_dir``; rank 0
    alone writes (see :class:`~ganloc.pipeline.runner.StageRunner`).

    ``run_dir`` must be a ganloc run directory or empty (:func:`~ganloc.pipeline.rundir.
    claim_run_dir`), and is locked (:class:`~ganloc.pipeline.rundir.RunLock`) while the
    stages run: a second process fails at once.

    Returns:
        A summary dict (also written to ``run_dir/summary.json``).

    Raises:
        RunDirError: ``run_dir`` is a foreign folder or another process is using it.
    """
    from ganloc.utils import ddp

    run_dir = Path(run_dir)
    if not ddp.is_main():
        return _run(cfg, run_dir, stop_after)
    claim_run_dir(run_dir)
    with RunLock(run_dir):
        return _run(cfg, run_dir, stop_after)


def _run(cfg: Mapping[str, Any], run_dir: Path, stop_after: Optional[str]) -> dict[str, Any]:
    from ganloc.models.cyclegan import count_parameters
    from ganloc.utils import ddp, resolve_device

    t_start = time.perf_counter()
    device = str(ddp.local_device(resolve_device(cfg["device"])))  # DDP: cuda:LOCAL_RANK
    runner = StageRunner(run_dir)
    if ddp.is_main():
        write_json(run_dir / "config.json", cfg)
    ctx = Context(cfg, runner, device)
    summary: dict[str, Any] = {"run_dir": str(run_dir), "preset": cfg["preset"],
                               "device": device}
    results = run_stages(ctx, stop_after)
    summary["dataset"] = ctx.full.describe()
    summary.update(results)
    if ctx.has_result(train_gan.NAME):
        gan = ctx.input(train_gan.NAME)
        g, gc = ctx.generator, gan.get("config") or {}
        given = gan.get("weights")  # not trained in this run
        label = "CycleGAN generator G_AB" + (
            "" if not given else " (bundled)" if given["source"] == "bundled"
            else f" (pretrained {given['named']})" if given.get("named") else " (gan.weights)")
        size = gc.get("image_size")
        summary["networks"] = {label: {
            "parameters": count_parameters(g), "preset": gc.get("preset") or "-",
            "architecture": f"ngf {g.ngf}, {g.n_blocks} residual blocks",
            "input": f"{size} x {size} crops" if size else "-",
            "iterations": gc.get("n_iters") or "-"}}
    nv = ctx.input(netvlad.NAME) if ctx.has_result(netvlad.NAME) else {}
    if nv.get("network"):  # the route-trained NetVLAD
        summary.setdefault("networks", {})[nv["label"]] = nv["network"]
    if stop_after is None:
        summary.setdefault(pose.SUMMARY, None)
    summary["stage_seconds"] = runner.timings
    summary["reused_stages"] = runner.skipped
    summary["resumed_stages"] = runner.resumed
    summary["total_seconds"] = time.perf_counter() - t_start
    if ddp.is_main():
        write_json(run_dir / "summary.json", summary)
    return summary
