"""Scoring and evaluation: score matrices and the metrics computed from them."""

from ganloc.evaluation.ssim import score_matrix, ssim

__all__ = ["score_matrix", "ssim"]
