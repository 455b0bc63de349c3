"""Stage ``synth``: render ganloc's synthetic multi-condition route (synthetic data only)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Optional

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "synth"
SUMMARY: Optional[str] = None


def applies(ctx: Context) -> bool:
    """Only for ``data.kind = "synthetic"``."""
    return bool(ctx.cfg["data"]["kind"] == "synthetic")


def key(ctx: Context) -> dict[str, Any]:
    """The synth table and the seed."""
    return {"synth": ctx.cfg["synth"], "seed": ctx.cfg["seed"]}


def run(ctx: Context, stage: Path, resume: bool) -> dict[str, Any]:
    """Render the route into ``stage/route`` (a half-written one is rendered again)."""
    from ganloc.data import generate_synthetic_route

    s = ctx.cfg["synth"]
    out = stage / "route"
    if out.exists():  # an interrupted render: start it over
        shutil.rmtree(out)
    generate_synthetic_route(out, n_frames=s["n_frames"], size=s["size"],
                             conditions=s["conditions"], seed=ctx.cfg["seed"],
                             jitter=s["jitter"])
    return {"root": ctx.runner.rel(out)}
