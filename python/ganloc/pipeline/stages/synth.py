"""Stage ``synth``: render ganloc's synthetic multi-condition route (synthetic data only)."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Optional

from ganloc.pipeline import checks

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "synth"
SUMMARY: Optional[str] = None


def applies(ctx: Context) -> bool:
    """Only for ``data.kind = "synthetic"``."""
    return bool(ctx.cfg["data"]["kind"] == "synthetic")


def check(cfg: Mapping[str, Any]) -> None:
    """Validate the ``[synth]`` table (frame count, image size, conditions, pose jitter).

    Raises:
        ParameterError: The first bad setting, naming it.
    """
    s = cfg["synth"]
    checks.integer(s["n_frames"], "synth.n_frames", 2, 100_000)
    checks.size(s["size"], "synth.size", 16)
    checks.names(s["conditions"], "synth.conditions", nonempty=True)
    checks.number(s["jitter"], "synth.jitter", 0.0, 100.0)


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
