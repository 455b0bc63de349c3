"""ganloc: appearance-invariant 6-DoF visual localization with GAN fusion features.

The retrieval core (SSIM score matrices over fused feature maps) is written in Rust and
exposed here as plain NumPy functions::

    >>> import numpy as np, ganloc
    >>> q = np.random.rand(4, 64, 64).astype(np.float32)
    >>> ganloc.score_matrix(q, q).shape
    (4, 4)
"""

from ganloc._core import __version__
from ganloc._logging import logger
from ganloc.evaluation.ssim import score_matrix, ssim
from ganloc.exceptions import (
    GanlocValueError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)

__all__ = [
    "GanlocValueError",
    "NonFiniteError",
    "ParameterError",
    "ShapeError",
    "__version__",
    "logger",
    "score_matrix",
    "ssim",
]
