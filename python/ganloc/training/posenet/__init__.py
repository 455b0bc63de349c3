"""Training PoseNet on fused feature maps ("ours") or RGB (PoseNet / PoseNet++).

The loss is the paper's Eq. 5, ``||x_hat - x||_2 + beta * ||q_hat - q / ||q|| ||_2``
(``loss="fixed"``), or Kendall & Cipolla's (2017) learned homoscedastic weighting
``L_x * exp(-s_x) + s_x + L_q * exp(-s_q) + s_q`` with ``s_x = 0``, ``s_q = -3``
initially (``loss="learned"``; this loss can go negative, which is expected).

Positions are regressed in normalised units ``(x - mean) / scale`` (training
statistics, stored in the model). The fixed loss is computed as Eq. 5 divided by
``scale`` (``beta`` stays in metres per unit quaternion distance, as in PoseNet), which
Adam's scale invariance makes equivalent to Eq. 5 in metres. Training quaternions are
normalised and flipped into the hemisphere of their principal direction (``q_ref``,
stored in the model), so ``q`` and ``-q`` never appear as two different targets.

Inputs are arrays ``(N, C, H, W)`` float32 (fused maps: C = 1 at 64x64, resized to the
model's ``input_size`` inside the model; RGB: C = 3 in [0, 1]). :class:`FeatureCache`
runs a frozen feature extractor once per image (in memory and, optionally, on disk) so
maps are never recomputed per epoch.

Training is resumable: ``run_dir/last.pt`` holds the model, optimizer, learned loss
weights, sampler and RNG states; ``run_dir/loss_log.csv`` the loss log.

Example:
    >>> cfg = PoseTrainConfig.from_preset("cpu-demo", iterations=20)          # doctest: +SKIP
    >>> result = train_posenet(x_train, poses_train, cfg, run_dir="runs/p")  # doctest: +SKIP
    >>> pred = predict_poses(result.model, x_test)                       # doctest: +SKIP
"""

from ganloc.training.posenet.config import PRESETS, PoseTrainConfig
from ganloc.training.posenet.data import (
    FeatureCache,
    align_quaternions,
    as_network_input,
    fused_feature_fn,
    pose_statistics,
)
from ganloc.training.posenet.train import (
    PoseLoss,
    PoseTrainResult,
    evaluate_model,
    load_posenet,
    predict_poses,
    save_posenet,
    train_posenet,
)

__all__ = [
    "PRESETS",
    "FeatureCache",
    "PoseLoss",
    "PoseTrainConfig",
    "PoseTrainResult",
    "align_quaternions",
    "as_network_input",
    "evaluate_model",
    "fused_feature_fn",
    "load_posenet",
    "pose_statistics",
    "predict_poses",
    "save_posenet",
    "train_posenet",
]
