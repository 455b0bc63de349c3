"""Networks: CycleGAN generator / discriminator (official layout), PoseNet, NetVLAD.

The NetVLAD baseline is :mod:`ganloc.models.netvlad`; its weight loaders are
:mod:`ganloc.models.netvlad_weights`.
"""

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
from ganloc.models.netvlad import NetVLAD, NetVLADModel, NetVLADSpec
from ganloc.models.posenet import PoseNet, PoseNetSpec

__all__ = [
    "GeneratorLayer",
    "NLayerDiscriminator",
    "NetVLAD",
    "NetVLADModel",
    "NetVLADSpec",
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
