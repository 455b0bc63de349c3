"""The pipeline commands, ``config show`` and ``synth``.

A pipeline command (``demo``, ``experiment``, ``train-gan``, ``select-layer``,
``train-pose``) runs the stages of :func:`ganloc.pipeline.run_pipeline` in a new
timestamped run directory (or resumes one with ``--resume``); under ``torchrun`` rank 0
makes the run directory, writes every file and prints.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Optional

from ganloc.cli._common import FMT, config_args, resolve

__all__ = ["register"]

#: (command, help, default preset, the module of the last stage run; its ``NAME`` is read
#: when the command runs, so that ``--help`` does not import the pipeline).
_PIPELINE = (
    ("demo", "the whole protocol on ganloc's synthetic route, with a report "
             "(no arguments needed)", "cpu-demo", None),
    ("experiment", "the whole protocol on a dataset, with a report", None, None),
    ("train-gan", "data + multi-condition CycleGAN training only", None, "train_gan"),
    ("select-layer", "... + layer selection by F1 (Fig. 5)", None, "select_layer"),
    ("train-pose", "... + place recognition + PoseNet training and evaluation", None, None),
)


def _cmd_config_show(args: argparse.Namespace) -> int:
    from ganloc.pipeline.config import dump_toml, gan_config, pose_config
    from ganloc.pipeline.experiment import check_inputs

    cfg = resolve(args)  # every setting
    check_inputs(cfg)  # and the weights files it names (the dataset is not listed)
    print(f"# resolved configuration (preset {cfg['preset']!r}"
          + (f", file {args.config}" if args.config else "") + ")")
    print(dump_toml(cfg), end="")
    print("\n# what the stages build from it (fields of ganloc.training.CycleGANConfig /"
          " PoseTrainConfig):")
    print("# [resolved.cyclegan]")
    gan = {k: v for k, v in gan_config(cfg).to_dict().items() if v is not None}
    print("\n".join(f"# {line}" for line in dump_toml(gan).splitlines()))
    if cfg["pose"]["enabled"]:
        print("# [resolved.posenet]")
        pose = {k: v for k, v in pose_config(cfg).to_dict().items() if v is not None}
        print("\n".join(f"# {line}" for line in dump_toml(pose).splitlines()))
    return 0


def _run_dir(args: argparse.Namespace, name: str) -> Path:
    """The new (marked) run directory, or the ``--resume`` one if ganloc made it."""
    from ganloc.pipeline.rundir import check_resumable, create_run_dir

    if args.resume is not None:
        return check_resumable(args.resume)
    return create_run_dir(args.runs_root, name)


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from ganloc.utils import ddp

    ddp.setup()  # under torchrun: one process group for every stage (no-op otherwise)
    try:
        return _pipeline(args)
    finally:
        ddp.cleanup()


def _pipeline(args: argparse.Namespace) -> int:
    from ganloc.pipeline import run_pipeline, validate
    from ganloc.pipeline.bundled import choose_demo_weights
    from ganloc.pipeline.rundir import RunLock, check_resumable
    from ganloc.utils import ddp

    if args.resume is not None:  # a folder ganloc did not make: refused before reading it
        check_resumable(args.resume)
    cfg = resolve(args)
    if args.run_name == "demo":
        note = choose_demo_weights(cfg, args.train, args.resume)
        if note is not None:
            print(f"demo: {note}", file=sys.stderr)
    validate(cfg)  # the whole configuration and the dataset, before creating anything
    main = ddp.is_main()
    made: tuple[Optional[Path], str] = (None, "")
    lock: Optional[RunLock] = None
    if main:
        try:
            rd = _run_dir(args, args.run_name).resolve()
            lock = RunLock(rd).acquire()  # one process per run directory
            made = (rd, "")
        except Exception as e:
            ddp.broadcast_object((None, str(e)))
            raise
    try:
        run_dir, failed = ddp.broadcast_object(made)  # rank 0's new run directory
        if run_dir is None:
            return 2  # rank 0 reports the error
        args.run_dir = run_dir  # named by main() if interrupted
        if main:
            print(f"run directory: {run_dir}", file=sys.stderr)
        summary = run_pipeline(cfg, run_dir, stop_after=_stage_name(args.stop_after))
        if not main:
            return 0
        return _finish(args, summary, run_dir)
    finally:
        if lock is not None:
            lock.release()


def _stage_name(module: Optional[str]) -> Optional[str]:
    """The stage name of a stage module of :mod:`ganloc.pipeline.stages` (None = all)."""
    if module is None:
        return None
    import importlib

    name: str = importlib.import_module(f"ganloc.pipeline.stages.{module}").NAME
    return name


def _finish(args: argparse.Namespace, summary: dict[str, Any], run_dir: Path) -> int:
    """The report and the F1 table of a finished run (rank 0)."""
    from ganloc.pipeline import write_report

    if args.stop_after is None:
        md, html = write_report(summary, run_dir)
        from ganloc.pipeline.report import f1_table

        header, rows = f1_table(summary)
        if rows:
            print("F1 (max over thresholds, protocol single):")
            print("  " + " | ".join(header))
            for r in rows:
                print("  " + " | ".join(c.replace("**", "") for c in r))
        print(f"report: {html}")
    print(run_dir)
    return 0


def _cmd_synth(args: argparse.Namespace) -> int:
    from ganloc.data import generate_synthetic_route

    route = generate_synthetic_route(args.out_dir, n_frames=args.frames, size=args.size,
                                     conditions=args.conditions, seed=args.seed,
                                     jitter=args.jitter, depth=args.depth)
    print(route.describe())
    return 0


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the pipeline commands, ``config show``, ``synth`` to ``sub``, the ganloc subparsers."""
    for name, help_, preset, stop in _PIPELINE:
        sp = sub.add_parser(name, help=help_, description=help_, formatter_class=FMT)
        config_args(sp, preset)
        sp.add_argument("--runs-root", type=Path, default=Path("runs"),
                        help="parent folder of new run directories")
        sp.add_argument("--resume", type=Path, metavar="RUN_DIR",
                        help="continue this run directory: finished stages with the same "
                             "configuration are reused")
        sp.add_argument("--device", help="auto, cpu, cuda or cuda:N (overrides the config)")
        if name == "demo":
            sp.add_argument("--train", action="store_true",
                            help="train the CycleGAN from scratch instead of using the "
                                 "generator bundled with ganloc (used only when the "
                                 "configuration is the one it was trained with)")
        sp.set_defaults(func=_cmd_pipeline, stop_after=stop, run_name=name)

    sp = sub.add_parser("config", help="show the resolved configuration of a run",
                        formatter_class=FMT)
    csub = sp.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    show = csub.add_parser("show", help="print the fully resolved configuration (TOML) of "
                           "--config / --preset / --set, and the CycleGAN / PoseNet settings "
                           "it resolves to", formatter_class=FMT)
    config_args(show, None)
    show.set_defaults(func=_cmd_config_show)

    sp = sub.add_parser("synth", help="render the synthetic multi-condition route",
                        formatter_class=FMT)
    sp.add_argument("out_dir", type=Path, help="output folder (must not exist)")
    sp.add_argument("--frames", type=int, default=400, help="frames per condition")
    sp.add_argument("--size", type=int, default=256, help="image side in pixels")
    sp.add_argument("--conditions", nargs="+",
                    default=["summer", "fall", "winter", "spring", "rain", "fog", "night"],
                    help="conditions to render")
    sp.add_argument("--seed", type=int, default=0, help="scene seed")
    sp.add_argument("--jitter", type=float, default=1.0, help="traversal pose jitter scale")
    sp.add_argument("--no-depth", dest="depth", action="store_false",
                    help="do not write <condition>/depth/ (16-bit z-depth PNGs in cm)")
    sp.set_defaults(func=_cmd_synth)
