"""Stage dependencies are data: REQUIRES, tokens added by the runner, owned settings.

Every stage module declares the upstream stages it reads (``REQUIRES``), the configuration
tables it owns (``DEFAULTS``) and the other tables it reads (``READS``);
:data:`ganloc.pipeline.config.DEFAULTS` is assembled from the owners, the runner adds the
upstream tokens to each key, and :meth:`Context.input` refuses a stage not required.
"""

from __future__ import annotations

import ast
import inspect
import json
from pathlib import Path
from typing import Any

import ganloc.pipeline
import pytest
from ganloc.exceptions import ParameterError
from ganloc.pipeline import StageRunner, config
from ganloc.pipeline.config import config_hash, load_config
from ganloc.pipeline.stages import (
    STAGES,
    Context,
    extract,
    match,
    netvlad,
    select_layer,
    train_gan,
    upstream_tokens,
)

#: The installed package's pipeline (an editable install: the source tree; a plain install:
#: site-packages), the same files the stage modules were imported from.
PIPELINE = Path(ganloc.pipeline.__file__).resolve().parent
#: Top-level keys every stage may read.
RUN_KEYS = set(config.RUN_DEFAULTS)


def _owned_tables() -> dict[str, str]:
    """Table -> the one module that declares it (fails on a table declared twice)."""
    owners: dict[str, str] = {}
    sources = [(m.__name__, m.DEFAULTS) for m in config.OWNERS]
    sources.append((config.__name__, config.LOCALIZE_DEFAULTS))
    for who, tables in sources:
        for name in tables:
            assert name not in owners, f"[{name}]: declared by {owners[name]} and {who}"
            owners[name] = who
    return owners


def test_every_setting_has_exactly_one_owner() -> None:
    owners = _owned_tables()
    assert not set(owners) & RUN_KEYS
    # the assembled defaults are exactly the owners' tables, nothing else, nothing lost
    assert set(config.DEFAULTS) == set(owners) | RUN_KEYS
    for name, who in owners.items():
        module = next((m for m in config.OWNERS if m.__name__ == who), None)
        table = (module.DEFAULTS if module is not None else config.LOCALIZE_DEFAULTS)[name]
        assert config.DEFAULTS[name] == table and config.DEFAULTS[name] is not table
    for key in RUN_KEYS:
        assert config.DEFAULTS[key] == config.RUN_DEFAULTS[key]
    # every setting (flattened key) lies in exactly one owner's table
    for path in config.DEFAULTS_FLAT:
        head = path.split(".")[0]
        assert head in RUN_KEYS or head in owners, path
    # the stages own the tables they configure (the rule of ganloc.pipeline.stages)
    assert {owners[t] for t in ("synth", "gan", "features", "netvlad", "experiment", "pose")} \
        == {m.__name__ for m in (*STAGES,) if m.DEFAULTS}
    sizes = [k for m in config.OWNERS for k in getattr(m, "SIZE_KEYS", ())]
    assert len(sizes) == len(set(sizes))
    for k in sizes:
        module = next(m for m in config.OWNERS if k in getattr(m, "SIZE_KEYS", ()))
        assert k.split(".")[0] in module.DEFAULTS and k in config.DEFAULTS_FLAT, k


def _table_reads(module: Any) -> set[str]:
    """The tables a module subscripts from a configuration (``cfg[...]``, ``ctx.cfg[...]``)."""
    tree = ast.parse(inspect.getsource(module))
    out = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.Subscript):
            continue
        v = node.value
        is_cfg = (isinstance(v, ast.Name) and v.id == "cfg") or (
            isinstance(v, ast.Attribute) and v.attr == "cfg")
        if is_cfg and isinstance(node.slice, ast.Constant) and isinstance(node.slice.value, str):
            out.add(node.slice.value)
    return out


@pytest.mark.parametrize("stage", STAGES, ids=lambda m: m.NAME)
def test_each_stage_reads_its_own_table_or_a_declared_one(stage: Any) -> None:
    own, reads = set(stage.DEFAULTS), set(stage.READS)
    assert not own & reads, f"{stage.NAME}: READS names its own tables {own & reads}"
    assert reads <= set(_owned_tables()), f"{stage.NAME}: READS {reads}"
    undeclared = _table_reads(stage) - own - reads - RUN_KEYS
    assert not undeclared, f"{stage.NAME} reads {sorted(undeclared)}, neither owned nor in READS"


def test_requires_are_upstream_stages_with_a_token_key() -> None:
    order = list(STAGES)
    keys = [m.TOKEN_KEY for m in STAGES if m.TOKEN_KEY is not None]
    assert len(keys) == len(set(keys))
    for stage in STAGES:
        for up in stage.REQUIRES:
            assert up in order[:order.index(stage)], f"{stage.NAME} requires {up.NAME}"
            assert up.TOKEN_KEY is not None, f"{stage.NAME} requires {up.NAME}, no TOKEN_KEY"
    assert extract.REQUIRES == (train_gan, select_layer)
    assert match.REQUIRES == (extract, netvlad)


def test_no_stage_name_spelled_outside_its_module() -> None:
    """``NAME`` constants, never the strings (docstrings aside), in ``ganloc.pipeline``."""
    names = {m.NAME: Path(m.__file__).resolve() for m in STAGES}
    found = []
    for path in sorted(PIPELINE.rglob("*.py")):
        if path.name == "bundled.py":
            # cannot import the stage modules (train-gan imports it); its stage folder
            # names are the command line's area
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docs = {id(n.body[0].value) for n in ast.walk(tree)
                if isinstance(n, (ast.Module, ast.ClassDef, ast.FunctionDef))
                and n.body and isinstance(n.body[0], ast.Expr)}
        found += [f"{path.name}:{n.lineno} {n.value!r}" for n in ast.walk(tree)
                  if isinstance(n, ast.Constant) and n.value in names and id(n) not in docs
                  and names[n.value] != path.resolve()]
    assert found == []


def _context(tmp_path: Path) -> Context:
    return Context(load_config(preset="tiny"), StageRunner(tmp_path), "cpu")


def test_input_refuses_a_stage_not_required(tmp_path: Path) -> None:
    ctx = _context(tmp_path)
    ctx.results = {train_gan.NAME: {"checkpoint": "x.pt"}, select_layer.NAME: {},
                   extract.NAME: {"files": {}}}
    with ctx.computing(match):
        assert ctx.input(extract.NAME) == {"files": {}}
        with pytest.raises(ParameterError, match=r"stage match: reads the result of stage "
                                                 r"'train-gan', which is not in its REQUIRES "
                                                 r"\['extract', 'netvlad'\]"):
            ctx.input(train_gan.NAME)
        with pytest.raises(ParameterError, match="not in its REQUIRES"):
            ctx.generator  # noqa: B018 (the properties read through input as well)
        with pytest.raises(ParameterError, match="not in its REQUIRES"):
            ctx.layer  # noqa: B018
        with pytest.raises(ParameterError, match="'netvlad' has no result in this run"):
            ctx.input(netvlad.NAME)  # required, but it did not apply
    with ctx.computing(netvlad):
        with pytest.raises(ParameterError, match="stage netvlad: reads .* 'extract'"):
            ctx.input(extract.NAME)
    assert ctx.stage is None
    assert ctx.input(train_gan.NAME) == {"checkpoint": "x.pt"}  # between stages: any


def test_upstream_tokens_of_the_stages_that_ran(tmp_path: Path) -> None:
    ctx = _context(tmp_path)
    ctx.results = {extract.NAME: {}}
    assert upstream_tokens(ctx, match) == {"features": extract.NAME}
    ctx.results[netvlad.NAME] = {}
    assert upstream_tokens(ctx, match) == {"features": extract.NAME, "netvlad": netvlad.NAME}
    ctx.results.update({train_gan.NAME: {}, select_layer.NAME: {}})
    assert upstream_tokens(ctx, extract) == {"gan": train_gan.NAME, "layer": select_layer.NAME}


def test_the_runner_adds_the_upstream_tokens(tmp_path: Path) -> None:
    runner = StageRunner(tmp_path)
    runner.run("a", {"n": 1}, lambda d, resume: {"v": 1})
    runner.run("b", {"n": 2}, lambda d, resume: {"v": 2}, upstream={"up": "a"})
    marker = json.loads((tmp_path / "b" / "stage.json").read_text())
    assert marker["params"] == {"n": 2, "up": runner.tokens["a"]}
    assert marker["hash"] == config_hash({"n": 2, "up": runner.tokens["a"]})
    # the same key again: reused; a recomputed upstream: a new token, recomputed
    again = StageRunner(tmp_path)
    again.run("a", {"n": 1}, lambda d, resume: {"v": 1})
    again.run("b", {"n": 2}, lambda d, resume: {"v": 2}, upstream={"up": "a"})
    assert again.skipped == ["a", "b"]
    fresh = StageRunner(tmp_path)
    fresh.run("a", {"n": 5}, lambda d, resume: {"v": 1})
    fresh.run("b", {"n": 2}, lambda d, resume: {"v": 2}, upstream={"up": "a"})
    assert fresh.skipped == []
    with pytest.raises(ParameterError, match="already has \\['n'\\]"):
        fresh.run("c", {"n": 3}, lambda d, resume: {}, upstream={"n": "a"})
    with pytest.raises(ParameterError, match="no token of \\['zzz'\\]"):
        fresh.run("c", {"n": 3}, lambda d, resume: {}, upstream={"up": "zzz"})
