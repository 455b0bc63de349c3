"""What a CycleGAN run trains on each iteration, as network inputs on the device.

:class:`Batches` draws, for iteration ``t``, the unpaired A and B batch (this rank's share
of the global batch under DDP) and, with the place term on, the paired views of its places;
every draw comes from streams keyed by (seed, ``t``), so a resumed run draws what an
uninterrupted one would.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Callable, Optional

import numpy as np
import torch

from ganloc.exceptions import ParameterError
from ganloc.features.images import resize_input, to_network_input
from ganloc.training.config import CycleGANConfig
from ganloc.training.sampling import DistributedUnpairedSampler, PlaceSampler, UnpairedSampler
from ganloc.utils import ddp

__all__ = ["Batches"]


class Batches:
    """The images of each iteration: the unpaired A / B batch and the place term's views.

    Args:
        config: The run's configuration.
        domain_a: Condition name -> images of domain A (as for the trainer).
        domain_b: Images of domain B.
        places: Paired images of the place term (needed when ``config.lambda_place > 0``,
            ignored otherwise): condition -> images aligned by place.
        reader: Optional function path -> (H, W, 3) uint8 RGB for path inputs.
        device: Where the batches go.
        memory_format: The networks' memory format.

    Attributes:
        sampler: The :class:`~ganloc.training.sampling.UnpairedSampler` of all the images.
        place_sampler: The paired places of the place term (``None`` when
            ``lambda_place`` is 0).
        shard: This rank's :class:`~ganloc.training.sampling.DistributedUnpairedSampler`
            under DDP, else ``None``.

    Raises:
        ParameterError: ``lambda_place > 0`` without ``places``.
    """

    def __init__(self, config: CycleGANConfig, domain_a: Mapping[str, Any], domain_b: Any,
                 places: Optional[Mapping[str, Any]],
                 reader: Optional[Callable[[Any], np.ndarray]], device: torch.device,
                 memory_format: torch.memory_format) -> None:
        c = self._config = config
        self._device, self._memory_format = device, memory_format
        self.sampler = UnpairedSampler(domain_a, domain_b, seed=c.seed, balanced=c.balanced,
                                       reader=reader)
        if c.lambda_place > 0 and places is None:
            raise ParameterError("places: lambda_place > 0 needs paired images (condition -> "
                                 "images aligned by place, e.g. Route.paired_images); pass "
                                 "places= or set lambda_place = 0")
        self.place_sampler: Optional[PlaceSampler] = (
            PlaceSampler(places, seed=c.seed, reader=reader)
            if c.lambda_place > 0 and places is not None else None
        )
        self._rank, self._world_size = ddp.rank(), ddp.world_size()
        self.shard: Optional[DistributedUnpairedSampler] = (
            DistributedUnpairedSampler(self.sampler, self._rank, self._world_size)
            if ddp.is_distributed() else None
        )

    def to_input(self, batch: np.ndarray) -> torch.Tensor:
        """(N, H, W, 3) uint8 RGB as (N, 3, H, W) network input in [-1, 1] on the device."""
        return to_network_input(batch, self._device).contiguous(memory_format=self._memory_format)

    def unpaired(self, iteration: int) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        """The augmented A and B batches of ``iteration`` and the A conditions.

        Under DDP: this rank's share of the global batch, with the A conditions of the whole
        global batch (what the loss log records).
        """
        c = self._config
        src = self.shard if self.shard is not None else self.sampler
        a, b, conds = src.batch(iteration, c.batch_size, c.preprocess, c.image_size,
                                c.load_size, c.flip)
        if self.shard is not None:
            conds = self.shard.global_conditions(iteration, c.batch_size)
        return self.to_input(a), self.to_input(b), conds

    def place_views(self, iteration: int) -> torch.Tensor:
        """The place term's (2K, 3, H, W) views of ``iteration``: place ``i`` at ``i``, ``K + i``.

        ``config.place_batch`` places, each under two different conditions, at
        ``config.place_size`` when set. Under DDP each rank draws its own places (stream
        ``iteration * W + rank``).
        """
        c = self._config
        assert self.place_sampler is not None, "place views need lambda_place > 0"
        a, b = self.place_sampler.batch(iteration * self._world_size + self._rank,
                                        c.place_batch, c.place_jitter)
        x = torch.cat([self.to_input(a), self.to_input(b)])
        if c.place_size is not None:
            x = resize_input(x, (c.place_size[0], c.place_size[1]))
        return x
