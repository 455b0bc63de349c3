"""ganloc's exception types.

Every ValueError ganloc raises for bad input is a :class:`GanlocValueError`; wrong types and
dtypes raise the built-in :class:`TypeError`.
"""

from ganloc._core import GanlocValueError, NonFiniteError, ParameterError, ShapeError

__all__ = ["GanlocValueError", "NonFiniteError", "ParameterError", "ShapeError"]
