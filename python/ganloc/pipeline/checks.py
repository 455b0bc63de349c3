"""Value checks of configuration settings, shared by the stage modules' ``check(cfg)``.

:func:`ganloc.pipeline.config.load_config` has already checked each key's *type* against
:data:`~ganloc.pipeline.config.DEFAULTS`; these helpers check what a type cannot say -
ranges, finiteness, the elements of lists, known names - and raise one
:class:`~ganloc.exceptions.ParameterError` that names the setting (``what``) and the value.
"""

from __future__ import annotations

import math
from typing import Any, Collection, Optional, Union

from ganloc.exceptions import ParameterError

__all__ = ["MAX_IMAGE_SIDE", "MAX_INT", "SSIM_WINDOW", "choice", "device_name", "integer",
           "names", "number", "size"]

#: The largest image side a setting may ask for (16 x the paper's 256; memory grows as side**2).
MAX_IMAGE_SIDE = 4096
#: The largest count or K a setting may hold (an int32: what the native code takes).
MAX_INT = 2**31 - 1
#: The side of the SSIM window the pipeline scores with (the default Gaussian window): the
#: smallest fused map (``features.out_size``) and raw-pixel image (``experiment.raw_size``).
SSIM_WINDOW = 11


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def integer(value: Any, what: str, lo: int = 0, hi: int = MAX_INT) -> int:
    """``value`` as an int in ``[lo, hi]``.

    Raises:
        ParameterError: Not an int (bools are not), or out of range.
    """
    if not _is_int(value) or not lo <= value <= hi:
        raise ParameterError(f"{what}: expected an int in [{lo}, {hi}], got {value!r}")
    return int(value)


def number(value: Any, what: str, lo: float = -math.inf, hi: float = math.inf, *,
           lo_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``).

    Raises:
        ParameterError: Not a number, NaN, infinite, or out of range.
    """
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(value) and lo <= value <= hi and not (lo_open and value == lo))
    if not ok:
        rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}]"
        raise ParameterError(f"{what}: expected a finite number in {rng}, got {value!r}")
    return float(value)


def choice(value: Any, what: str, allowed: Collection[str]) -> str:
    """``value``, one of ``allowed``.

    Raises:
        ParameterError: Anything else.
    """
    if not isinstance(value, str) or value not in allowed:
        raise ParameterError(f"{what}: expected one of {list(allowed)}, got {value!r}")
    return value


def names(value: Any, what: str, allowed: Optional[Collection[str]] = None, *,
          nonempty: bool = False) -> list[str]:
    """``value`` as a list of distinct non-empty strings (each in ``allowed`` when given).

    Raises:
        ParameterError: Not a list, a non-string or empty element, a repeated or unknown
            name, or an empty list when ``nonempty``.
    """
    if not isinstance(value, (list, tuple)):
        raise ParameterError(f"{what}: expected a list of names, got {value!r}")
    if nonempty and not value:
        raise ParameterError(f"{what}: expected at least one name, got []")
    for v in value:
        if not isinstance(v, str) or not v:
            raise ParameterError(f"{what}: expected names (non-empty strings), got {v!r} in "
                                 f"{list(value)}")
        if allowed is not None and v not in allowed:
            raise ParameterError(f"{what}: unknown {v!r}; choose from {list(allowed)}")
    dup = sorted({v for v in value if list(value).count(v) > 1})
    if dup:
        raise ParameterError(f"{what}: {dup} named more than once")
    return list(value)


def size(value: Any, what: str, lo: int = 1, hi: int = MAX_IMAGE_SIDE, *,
         zero: bool = False, multiple: int = 1) -> Optional[tuple[int, int]]:
    """An image size setting - an int (square) or ``[height, width]`` - as ``(h, w)``.

    Args:
        value: The setting.
        what: Its name, for the message.
        lo: The smallest side.
        hi: The largest side.
        zero: ``0`` is allowed and means "none" (returns None).
        multiple: Each side must be a multiple of this.

    Raises:
        ParameterError: Anything else.
    """
    if zero and _is_int(value) and value == 0:
        return None
    sides: list[Any] = [value, value] if _is_int(value) else value
    ok = (isinstance(sides, (list, tuple)) and len(sides) == 2
          and all(_is_int(v) and lo <= v <= hi and v % multiple == 0 for v in sides))
    if not ok:
        also = f", multiples of {multiple}" if multiple > 1 else ""
        zero_ = "0, " if zero else ""
        raise ParameterError(f"{what}: expected {zero_}an int or [height, width] in "
                             f"[{lo}, {hi}]{also}, got {value!r}")
    return int(sides[0]), int(sides[1])


def device_name(value: Union[str, None], what: str) -> None:
    """A device setting: ``"auto"``, ``"cpu"``, ``"cuda"`` or ``"cuda:N"`` (not whether it exists).

    Raises:
        ParameterError: Any other name (``"meta"``, ``"quantum"``, ...).
    """
    from ganloc.utils.rundir import check_device_name

    check_device_name(value, what)
