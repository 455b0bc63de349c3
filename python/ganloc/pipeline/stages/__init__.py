"""The stages of a run, one module each, in the order :data:`STAGES` runs them.

Every stage module defines:

* ``NAME``: its folder and stage name (the one place it is spelled: everything else uses
  the constant); ``SUMMARY``: its key in ``summary.json`` (or None); optionally
  ``COLLECTIVE = True``: under DDP every rank runs it (its trainers use DDP; rank 0 alone
  writes), else rank 0 runs it while the others wait;
* ``REQUIRES``: the upstream stage modules whose results it reads. They are data: the
  runner adds the token of each one that ran to the stage's key (under the upstream's
  ``TOKEN_KEY``), and :meth:`Context.input` - the one way a stage reads another's result,
  also behind :attr:`Context.generator`, :attr:`Context.features` and the other
  properties - refuses a stage that is not in it. A required stage that does not apply
  to the configuration (netvlad without the ``"netvlad"`` method) adds nothing;
* ``TOKEN_KEY``: the key under which its own token enters downstream keys (None: no
  stage reads its result). ``synth`` is the data source: its token enters every key
  through :meth:`Context.data_key`, its route is read through :attr:`Context.full`;
* ``DEFAULTS``: ``{table: defaults}`` of the configuration tables it owns (see below),
  optionally ``SIZE_KEYS`` (its settings that take an int or ``[height, width]``), and
  ``READS``: the tables owned elsewhere that it reads (the run-level ``preset``, ``seed``
  and ``device`` aside);
* ``applies(ctx) -> bool``: whether the configuration runs it;
* ``key(ctx) -> dict``: exactly what its result depends on besides its upstream tokens -
  its own settings and the identity of the data it reads (:meth:`Context.data_key`);
  nothing else, so an evaluation-only change never retrains a network and a training
  change recomputes everything downstream;
* ``run(ctx, stage_dir, resume) -> dict``: computes the JSON result, with every input
  taken from ``ctx`` explicitly; ``resume`` means an interrupted attempt with the same key
  left its files (checkpoints) in ``stage_dir``;
* optionally ``check(cfg)`` (its tables' values, nothing read), ``check_inputs(cfg)`` (the
  files its settings name, loaded strictly, nothing written) and ``condition_uses(cfg)``
  (the conditions its settings name, checked against the dataset): the loops of
  :mod:`ganloc.pipeline.experiment` call them in run order.

**Who owns a setting.** Every configuration table has exactly one owner, the module that
declares its defaults and validates it: the stage the table configures (``synth`` ->
``[synth]``, ``train-gan`` -> ``[gan]``, ``select-layer`` -> ``[features]``, ``netvlad`` ->
``[netvlad]``, ``match`` -> ``[experiment]``, ``pose`` -> ``[pose]``), or, for what no stage
owns, :mod:`ganloc.pipeline.dataset` (``[data]``) and :mod:`ganloc.pipeline.config` (the
run-level keys and ``[localize]``, which ``ganloc map build`` / ``localize`` read too).
Other modules may read an owner's settings (extract and pose key on the read-out in
``[features]``) - each stage names those tables in ``READS`` - but never declare or check
them. :data:`ganloc.pipeline.config.DEFAULTS` is assembled from the owners' tables.

:func:`run_stages` drives them for ``experiment``, ``demo``, ``train-gan``,
``select-layer`` and ``--resume``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import cached_property, partial
from types import ModuleType
from typing import TYPE_CHECKING, Any, Generic, Mapping, Optional, TypeVar, overload

import numpy as np

from ganloc.exceptions import ParameterError
from ganloc.pipeline import dataset
from ganloc.pipeline.stages import (
    extract,
    match,
    netvlad,
    pose,
    select_layer,
    synth,
    train_gan,
)

if TYPE_CHECKING:
    from ganloc.data.base import Route
    from ganloc.features import FeatureExtractor
    from ganloc.localization import FusedFeatures
    from ganloc.models.cyclegan import ResnetGenerator
    from ganloc.pipeline.runner import StageRunner

__all__ = ["STAGES", "STAGE_NAMES", "Context", "run_stages", "upstream_tokens"]

#: The stages in run order.
STAGES: tuple[ModuleType, ...] = (synth, train_gan, select_layer, extract, netvlad, match,
                                  pose)
STAGE_NAMES: tuple[str, ...] = tuple(m.NAME for m in STAGES)

_T = TypeVar("_T")


class _Built(Generic[_T]):
    """A :class:`Context` property that ``build`` makes once from the results of ``stages``.

    Every read first checks (:meth:`Context._require`) that the stage being computed may read
    ``stages``; the value is kept in the instance (as :func:`functools.cached_property`).
    """

    def __init__(self, build: Callable[[Context], _T], stages: tuple[str, ...]) -> None:
        self.build, self.stages = build, stages
        self.__doc__ = build.__doc__
        self.key = f"_{build.__name__}"

    @overload
    def __get__(self, ctx: None, owner: type) -> _Built[_T]: ...

    @overload
    def __get__(self, ctx: Context, owner: type) -> _T: ...

    def __get__(self, ctx: Optional[Context], owner: type) -> _Built[_T] | _T:
        if ctx is None:
            return self
        ctx._require(*self.stages)
        if self.key not in ctx.__dict__:
            ctx.__dict__[self.key] = self.build(ctx)
        value: _T = ctx.__dict__[self.key]
        return value


def _built(*stages: str) -> Callable[[Callable[[Context], _T]], _Built[_T]]:
    """Decorator: a :class:`_Built` property readable with the results of ``stages``."""
    return partial(_Built, stages=stages)


@dataclass
class Context:
    """What the stages of one run share: configuration, device, results so far, data.

    Args:
        cfg: The resolved configuration.
        runner: The run directory's :class:`~ganloc.pipeline.runner.StageRunner`.
        device: The resolved torch device string.

    Attributes:
        results: Stage name -> its result dict (once it has run or been reused).
        stage: The stage module whose key or run is being computed (None between stages):
            :meth:`input` allows it its ``REQUIRES`` only.
    """

    cfg: Mapping[str, Any]
    runner: StageRunner
    device: str
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    stage: Optional[ModuleType] = None

    # ------------------------------------------------------------------ upstream results
    def input(self, name: str) -> dict[str, Any]:
        """The result of upstream stage ``name``, for the stage being computed.

        Between stages (the summary) any stage that ran may be read.

        Raises:
            ParameterError: ``name`` is not in the current stage's ``REQUIRES``, or has
                no result in this run (it did not apply, or has not run yet).
        """
        if self.stage is not None:
            allowed = [m.NAME for m in self.stage.REQUIRES]
            if name not in allowed:
                raise ParameterError(f"stage {self.stage.NAME}: reads the result of stage "
                                     f"{name!r}, which is not in its REQUIRES {allowed}")
        if name not in self.results:
            raise ParameterError(f"stage {name!r} has no result in this run (it does not "
                                 f"apply to this configuration, or has not run yet)")
        return self.results[name]

    def _require(self, *names: str) -> None:
        """Raise (as :meth:`input`) unless the stage being computed may read ``names``.

        For the properties that hold on to what they build from upstream results.
        """
        for name in names:
            self.input(name)

    def has_result(self, name: str) -> bool:
        """Whether stage ``name`` has run (or been reused) in this run."""
        return name in self.results

    @contextmanager
    def computing(self, stage: ModuleType) -> Iterator[None]:
        """Within: ``stage``'s key or run is being computed (:attr:`stage`)."""
        outer, self.stage = self.stage, stage
        try:
            yield
        finally:
            self.stage = outer

    # ------------------------------------------------------------------ data
    @cached_property
    def full(self) -> Route:
        """The whole route (after the synth stage when the data is synthetic)."""
        root = None
        if self.cfg["data"]["kind"] == "synthetic":  # the data source (not an input)
            root = self.runner.path(self.results[synth.NAME]["root"])
        return dataset.load_dataset(self.cfg, root)

    @cached_property
    def train_route(self) -> Route:
        """The frames in ``data.train_range`` (networks, layer selection)."""
        return dataset.split(self.full, self.cfg["data"]["train_range"], "data.train_range")

    @cached_property
    def eval_route(self) -> Route:
        """The frames in ``data.eval_range`` (place recognition)."""
        return dataset.split(self.full, self.cfg["data"]["eval_range"], "data.eval_range")

    @cached_property
    def _source(self) -> str:
        if self.cfg["data"]["kind"] == "synthetic":
            return f"synth:{self.runner.tokens[synth.NAME]}"
        return f"files:{dataset.fingerprint(self.full)}"

    def data_key(self, part: str) -> dict[str, Any]:
        """Identity of the images a stage reads: ``part`` is "train", "eval" or "full"."""
        key: dict[str, Any] = {"data": dataset.data_identity(self.cfg), "source": self._source}
        if part != "full":
            key["range"] = list(self.cfg["data"][f"{part}_range"])
        return key

    # ------------------------------------------------------------------ networks
    @_built(train_gan.NAME)
    def generator(self) -> ResnetGenerator:
        """G_AB of the train-gan stage, loaded once (:func:`train_gan.generator`)."""
        return train_gan.generator(self.runner.path(self.input(train_gan.NAME)["checkpoint"]))

    @property
    def layer(self) -> str:
        """The fused-feature layer chosen by the select-layer stage."""
        return str(self.input(select_layer.NAME)["best_layer"])

    @property
    def feature_layers(self) -> list[str]:
        """The layers the features read: the best one, or the ``features.combine`` best."""
        sel = self.input(select_layer.NAME)
        return list(sel.get("layers") or {}) or [self.layer]

    @property
    def feature_groups(self) -> Optional[list[int]]:
        """Maps per combined layer (fitted fusion), None for one (N, h, w) map per image."""
        sel = self.input(select_layer.NAME)
        if sel.get("fusion") != "fitted":
            return None
        return [int(sel["layers"][ly]["n_maps"]) for ly in self.feature_layers]

    @_built(train_gan.NAME, select_layer.NAME)
    def extractor(self) -> FeatureExtractor:
        """The fused-feature extractor of :attr:`feature_layers` (built once)."""
        from ganloc.features import FeatureExtractor

        f = self.cfg["features"]
        sel = self.input(select_layer.NAME)
        weights = None
        if sel.get("fusion") == "fitted":
            weights = {ly: np.asarray(sel["layers"][ly]["weights"], dtype=np.float32)
                       for ly in self.feature_layers}
        return FeatureExtractor(self.generator, layers=tuple(self.feature_layers),
                                tap=f["tap"], out_size=f["out_size"],
                                image_size=f["image_size"], device=self.device, weights=weights)

    @_built(train_gan.NAME, select_layer.NAME)
    def fused_features(self) -> FusedFeatures:
        """The generator and read-out as :mod:`ganloc.localization` uses them (by digest)."""
        from ganloc.localization import FusedFeatures, Readout
        from ganloc.utils.files import file_sha256

        ckpt = self.runner.path(self.input(train_gan.NAME)["checkpoint"])
        readout = Readout.from_selection(self.input(select_layer.NAME), self.cfg["features"])
        return FusedFeatures(self.generator, readout, generator_sha256=file_sha256(ckpt),
                             source=str(self.runner.run_dir), device=self.device)

    def features(self, images: Any) -> np.ndarray:
        """The fused features of ``images``.

        Returns:
            (N, h, w) maps, or (N, K, h, w) stacked over the combined layers' fitted maps
            (:attr:`feature_groups` gives each layer's K).
        """
        maps = self.extractor.extract(images)
        if self.feature_groups is None:
            return maps[self.layer]
        return np.concatenate([maps[ly] for ly in self.feature_layers], axis=1)


def run_stages(ctx: Context, stop_after: Optional[str] = None) -> dict[str, Any]:
    """Run (or reuse / resume) every applicable stage up to ``stop_after``.

    Returns:
        ``summary key -> stage result`` of the stages that ran.

    Raises:
        ParameterError: ``stop_after`` is not a stage name.
    """
    if stop_after is not None and stop_after not in STAGE_NAMES:
        raise ParameterError(f"stop_after: unknown stage {stop_after!r}; stages are "
                             f"{list(STAGE_NAMES)}")
    out: dict[str, Any] = {}
    for stage in STAGES:
        if stage.applies(ctx):
            with ctx.computing(stage):
                res = ctx.runner.run(stage.NAME, stage.key(ctx), partial(stage.run, ctx),
                                     collective=getattr(stage, "COLLECTIVE", False),
                                     upstream=upstream_tokens(ctx, stage))
            ctx.results[stage.NAME] = res
            if stage.SUMMARY:
                out[stage.SUMMARY] = res
        if stage.NAME == stop_after:
            break
    return out


def upstream_tokens(ctx: Context, stage: ModuleType) -> dict[str, str]:
    """``TOKEN_KEY -> stage name`` of the stages in ``stage.REQUIRES`` that ran in this run.

    What :meth:`~ganloc.pipeline.runner.StageRunner.run` adds to the stage's key (their
    tokens); a required stage that does not apply to the configuration adds nothing.
    """
    return {up.TOKEN_KEY: up.NAME for up in stage.REQUIRES if ctx.has_result(up.NAME)}
