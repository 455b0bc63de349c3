"""Training loops."""

from ganloc.training.posenet import PoseTrainConfig, predict_poses, train_posenet

__all__ = ["PoseTrainConfig", "predict_poses", "train_posenet"]
