"""Stage ``synth``: render ganloc's synthetic multi-condition route (synthetic data only)."""

from __future__ import annotations

import shutil
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any, Mapping, Optional

from ganloc.pipeline import checks

if TYPE_CHECKING:
    from ganloc.pipeline.stages import Context

NAME = "synth"
SUMMARY: Optional[str] = None
#: The data source: no stage reads its result through ``ctx.input``; its token enters the
#: keys of the stages that read images through :meth:`Context.data_key` (``"source"``).
REQUIRES: tuple[ModuleType, ...] = ()
TOKEN_KEY: Optional[str] = None
#: Other stages' tables this one reads (besides the run's ``seed``).
READS: tuple[str, ...] = ("data",)

#: The ``[synth]`` table (``data.kind = "synthetic"`` only).
DEFAULTS: dict[str, dict[str, Any]] = {
    "synth": {
        "n_frames": 200,
        "size": 128,
        "conditions": ["summer", "fall", "winter", "spring", "rain", "fog", "night"],
        "jitter": 1.0,
    },
}
#: Settings that take an int (square) or [height, width].
SIZE_KEYS = ("synth.size",)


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


def rendered_conditions(cfg: Mapping[str, Any]) -> list[str]:
    """The conditions a synthetic route has (``synth.conditions``)."""
    return list(cfg["synth"]["conditions"])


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
