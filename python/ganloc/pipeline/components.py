"""Component configurations built from a resolved configuration: the CycleGAN's, and the rule.

:func:`build` is the one place that turns a component's preset and fields into its
dataclass (a :class:`~ganloc.exceptions.ParameterError` naming the free table on failure):
:func:`gan_config` here, ``pose_config`` and ``train_config`` in the pose and netvlad stage
modules. :func:`gan_config` and :func:`place_input` live here rather than in the train-gan
stage because :mod:`ganloc.pipeline.bundled` (which that stage imports) needs them too.

This module imports no stage and not :mod:`ganloc.pipeline.config` (which re-exports these
functions under their old names): the stage modules, whose defaults that module assembles,
can use it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable, Mapping

import ganloc.presets as _presets
from ganloc.exceptions import ParameterError

if TYPE_CHECKING:
    from ganloc.training import CycleGANConfig

__all__ = ["build", "gan_config", "place_input"]


def build(factory: Callable[..., Any], table: str, preset: str,
          fields: Mapping[str, Any]) -> Any:
    """``factory(preset, **fields)``: a component configuration from its preset.

    Args:
        factory: The dataclass's ``from_preset``.
        table: The free table the fields come from (``"gan.overrides"``), for the message.
        preset: The component preset's name.
        fields: Field values on top of the preset.

    Raises:
        ParameterError: An unknown preset or field, or a bad value, naming ``table``.
    """
    try:
        return factory(preset, **fields)
    except (TypeError, ParameterError) as e:
        raise ParameterError(f"config: {table}: {e}") from None


def gan_config(cfg: Mapping[str, Any], device: str | None = None) -> CycleGANConfig:
    """The :class:`~ganloc.training.CycleGANConfig` a resolved configuration trains.

    ``CycleGANConfig.from_preset(gan.preset, seed=seed, device=device, **gan.overrides)``.

    Raises:
        ParameterError: An unknown preset or field, or a bad value, naming ``gan.overrides``.
    """
    from ganloc.training import CycleGANConfig

    g = cfg["gan"]
    fields = {"seed": cfg["seed"], "device": device, **place_input(cfg), **g["overrides"]}
    return build(CycleGANConfig.from_preset, "gan.overrides", g["preset"], fields)  # type: ignore[no-any-return]


def place_input(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """``{"place_size": [H, W]}``: the place term sees what the feature extractor is fed.

    Only when the CycleGAN preset or ``gan.overrides`` turns the place term on
    (``lambda_place > 0``) and neither gives a ``place_size``; ``features.image_size`` (an
    int, ``[H, W]`` or none) is the size. Empty otherwise, so configurations without the
    term train exactly as before.
    """
    g = cfg["gan"]
    try:
        fields = {**_presets.get("cyclegan", g["preset"]), **g["overrides"]}
    except ParameterError:
        return {}  # an unknown preset is reported by gan_config
    lam = fields.get("lambda_place", 0)
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or lam <= 0 \
            or "place_size" in fields:
        return {}
    size = cfg["features"].get("image_size")
    if size is None:
        return {}
    return {"place_size": [int(size), int(size)] if isinstance(size, int) else
            [int(v) for v in size]}

