"""Scoring and evaluation: score matrices and the metrics computed from them.

The package re-exports :mod:`ganloc.evaluation.metrics` (every name of its ``__all__``) and
the score matrix of :mod:`ganloc.evaluation.ssim`.
"""

from ganloc.evaluation import metrics as _metrics
from ganloc.evaluation.metrics import *  # noqa: F403 - the metrics API, name for name
from ganloc.evaluation.ssim import prepare_database, score_matrix, score_prepared, ssim

__all__ = ["prepare_database", "score_matrix", "score_prepared", "ssim"]
__all__ += _metrics.__all__
