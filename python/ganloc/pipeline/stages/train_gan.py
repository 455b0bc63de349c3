"""Stage ``train-gan``: the multi-condition CycleGAN (domain A = several conditions)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "train-gan"
SUMMARY = "gan"


def applies(ctx: Context) -> bool:
    """Always."""
    return True


def key(ctx: Context) -> dict[str, Any]:
    """The gan table, the seed and the training images (not the evaluation settings)."""
    return {"gan": ctx.cfg["gan"], "seed": ctx.cfg["seed"], "data": ctx.data_key("train")}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Train in ``stage/cyclegan``, continuing from its checkpoint after an interruption."""
    from ganloc.pipeline.config import gan_config
    from ganloc.training import train_cyclegan

    g = ctx.cfg["gan"]
    conf = gan_config(ctx.cfg, ctx.device)
    route = ctx.train_route
    gan_dir = train_cyclegan(conf, {c: route.images[c] for c in g["domain_a"]},
                             route.images[g["domain_b"]], run_dir=stage / "cyclegan",
                             reader=route.reader)
    return {"run_dir": ctx.runner.rel(gan_dir),
            "checkpoint": ctx.runner.rel(gan_dir / "checkpoints" / "latest.pt"),
            "config": conf.to_dict()}
