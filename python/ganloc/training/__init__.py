"""Training loops: multi-condition CycleGAN (paper section III-A)."""

from ganloc.training.config import PRESETS, CycleGANConfig
from ganloc.training.cyclegan import LOSS_COLUMNS, CycleGANTrainer, train_cyclegan
from ganloc.training.image_pool import ImagePool
from ganloc.training.losses import GANLoss
from ganloc.training.posenet import (
    FeatureCache,
    PoseTrainConfig,
    load_posenet,
    predict_poses,
    train_posenet,
)
from ganloc.training.sampling import DistributedUnpairedSampler, UnpairedSampler

__all__ = [
    "LOSS_COLUMNS",
    "PRESETS",
    "CycleGANConfig",
    "CycleGANTrainer",
    "DistributedUnpairedSampler",
    "FeatureCache",
    "GANLoss",
    "ImagePool",
    "PoseTrainConfig",
    "UnpairedSampler",
    "load_posenet",
    "predict_poses",
    "train_cyclegan",
    "train_posenet",
]
