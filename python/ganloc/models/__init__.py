"""Networks: the CycleGAN ResNet generator and PatchGAN discriminator (official layout)."""

from ganloc.models.cyclegan import (
    GeneratorLayer,
    NLayerDiscriminator,
    ResnetBlock,
    ResnetGenerator,
    count_parameters,
    define_D,
    define_G,
    init_weights,
    load_generator,
)
from ganloc.models.posenet import PoseNet, PoseNetSpec

__all__ = [
    "GeneratorLayer",
    "NLayerDiscriminator",
    "PoseNet",
    "PoseNetSpec",
    "ResnetBlock",
    "ResnetGenerator",
    "count_parameters",
    "define_D",
    "define_G",
    "init_weights",
    "load_generator",
]
