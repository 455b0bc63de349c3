"""ganloc's exception types, every one of them, and the helpers that apply the error rule.

The rule (README "Errors"): a wrong type, dtype or number of dimensions raises the built-in
:class:`TypeError`; everything else ganloc rejects raises a subclass of
:class:`GanlocValueError` (a :class:`ValueError`), naming the argument:

=========================  ===========================================================
:class:`ShapeError`        mismatched, empty or too small arrays, wrong ``out``
:class:`DimensionError`    an array with the wrong number of dimensions: a
                           :class:`TypeError` by the rule, and a :class:`ShapeError` too
                           (what such input raised before the rule was applied everywhere)
:class:`ParameterError`    an option outside its range, an unknown name
:class:`NonFiniteError`    NaN/Inf in an input array
:class:`DatasetError`      a malformed dataset on disk (:class:`DatasetNotFoundError`:
                           a missing one, also a :class:`FileNotFoundError`)
:class:`CheckpointError`   a missing, truncated, corrupted or foreign checkpoint
:class:`MapError`          a localization map that is missing, truncated, corrupted, of
                           another format version, or built with other features
:class:`RunDirError`       a run directory that ganloc did not make, or that another
                           ganloc process is using
=========================  ===========================================================

:func:`check_ndim`, :func:`check_int` and :func:`check_bool` are the one place that decides
which of these a bad array rank, integer or boolean option raises; every module uses them.
:func:`check_fields` refuses the unknown keys of a dict a dataclass is rebuilt from.

This module is a leaf (it imports only NumPy and the Rust core's base classes).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Union

import numpy as np

from ganloc._core import GanlocValueError, NonFiniteError, ParameterError, ShapeError

# The extension creates these classes in a module named plain "_core", which pickle cannot
# import: name them by this module, where they live for users, so that they pickle by
# reference (errors raised in Dask workers or multiprocessing children arrive as these very
# classes, not as look-alike copies).
for _cls in (GanlocValueError, NonFiniteError, ParameterError, ShapeError):
    _cls.__module__ = __name__
del _cls

__all__ = [
    "CheckpointError",
    "DatasetError",
    "DatasetNotFoundError",
    "DimensionError",
    "GanlocValueError",
    "MapError",
    "NonFiniteError",
    "ParameterError",
    "RunDirError",
    "ShapeError",
    "check_bool",
    "check_fields",
    "check_int",
    "check_ndim",
]


class DimensionError(ShapeError, TypeError):
    """An array with the wrong number of dimensions (a TypeError and a ShapeError)."""


class DatasetError(GanlocValueError):
    """A dataset on disk is malformed: unreadable image, bad pose file, mismatched counts.

    The message names the file (and the line for text files).
    """


class DatasetNotFoundError(DatasetError, FileNotFoundError):
    """A dataset folder or file that must exist is missing (also a FileNotFoundError)."""


class CheckpointError(GanlocValueError):
    """A checkpoint file that is missing, truncated, corrupted or not a ganloc checkpoint."""


class MapError(GanlocValueError):
    """A map that cannot be used: missing, truncated, corrupted, foreign or mismatched."""


class RunDirError(GanlocValueError):
    """A run directory that cannot be used: not made by ganloc, or locked by another process.

    The message names the directory (and the process holding it).
    """


def check_ndim(a: Any, name: str, ndims: Union[int, tuple[int, ...]], layout: str = "") -> None:
    """Raise :class:`DimensionError` unless ``a.ndim`` is one of ``ndims``.

    The message reads ``"{name}: expected a 2-D (Q, D) array, got shape (3,)"`` (``layout``
    is the optional ``"(Q, D)"`` part).
    """
    want = (ndims,) if isinstance(ndims, int) else tuple(ndims)
    if a.ndim not in want:
        dims = " or ".join(f"{d}-D" for d in want)
        raise DimensionError(f"{name}: expected a {dims}{' ' + layout if layout else ''} array, "
                             f"got shape {tuple(a.shape)}")


def check_int(value: Any, name: str, minimum: int, maximum: Union[int, None] = None) -> int:
    """``value`` as an int.

    Raises:
        TypeError: Not an integer (bools are not integers here).
        ParameterError: Below ``minimum`` or above ``maximum`` (when given).
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    if value < minimum:
        raise ParameterError(f"{name}: must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ParameterError(f"{name}: must be <= {maximum}, got {value}")
    return int(value)


def check_bool(value: Any, name: str) -> bool:
    """``value`` as a bool: ``True`` / ``False`` (or a NumPy bool), nothing read by truthiness.

    A string such as ``"no"`` or ``"False"`` is truthy, so ``bool(value)`` would turn it
    into ``True``; numbers and None are refused too.

    Raises:
        TypeError: Not a bool.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected a bool (True or False), got "
                        f"{type(value).__name__} {value!r}")
    return bool(value)


def check_fields(cls: Any, d: Mapping[str, Any]) -> None:
    """Refuse the keys of ``d`` that are not fields of the dataclass ``cls``.

    The message reads ``"{cls.__name__}: unknown fields [...]"``.

    Raises:
        ParameterError: ``d`` has keys that are not fields of ``cls``.
    """
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ParameterError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
