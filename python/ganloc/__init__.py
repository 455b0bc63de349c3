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
from ganloc.evaluation.flow import flow_baseline, flow_match
from ganloc.evaluation.metrics import (
    EvalResult,
    GroundTruth,
    PRCurve,
    auc_pr,
    average_precision,
    best_matches,
    binary_pr_curve,
    evaluate,
    evaluate_matches,
    extended_precision,
    gt_from_bool,
    gt_from_lists,
    gt_from_tolerance,
    max_f1,
    pr_curve,
    pr_from_matches,
    recall_at_100_precision,
    recall_at_k,
)
from ganloc.evaluation.pose import PoseErrors, evaluate_poses, plot_trajectories, pose_table
from ganloc.evaluation.seqslam import sad_matrix, seqslam, seqslam_search
from ganloc.evaluation.ssim import score_matrix, ssim
from ganloc.exceptions import (
    GanlocValueError,
    NonFiniteError,
    ParameterError,
    ShapeError,
)

__all__ = [
    "EvalResult",
    "GroundTruth",
    "PRCurve",
    "PoseErrors",
    "GanlocValueError",
    "NonFiniteError",
    "ParameterError",
    "ShapeError",
    "__version__",
    "logger",
    "auc_pr",
    "average_precision",
    "best_matches",
    "binary_pr_curve",
    "evaluate",
    "evaluate_matches",
    "evaluate_poses",
    "extended_precision",
    "flow_baseline",
    "flow_match",
    "gt_from_bool",
    "gt_from_lists",
    "gt_from_tolerance",
    "max_f1",
    "plot_trajectories",
    "pose_table",
    "pr_curve",
    "pr_from_matches",
    "recall_at_100_precision",
    "recall_at_k",
    "sad_matrix",
    "score_matrix",
    "seqslam",
    "seqslam_search",
    "ssim",
]
