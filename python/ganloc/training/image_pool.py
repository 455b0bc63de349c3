"""The history buffer of generated images that the discriminators are trained on."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np
import torch

from ganloc.exceptions import ParameterError
from ganloc.utils.checkpoint import CheckpointError

__all__ = ["ImagePool"]


class ImagePool:
    """CycleGAN's image pool (Shrivastava et al. 2017): D sees a history of fakes.

    For each image of a batch: while the pool holds fewer than ``pool_size`` images, the
    image is stored and returned; afterwards, with probability 1/2 a uniformly chosen
    stored image is returned and replaced by the new one, otherwise the new image is
    returned. ``pool_size = 0`` disables the pool.

    Randomness comes from the NumPy generator passed to :meth:`query`, so a run can draw it
    from a counter-based stream and reproduce it after a resume. The state
    (:meth:`state_dict`) is a plain dict with one stacked tensor.

    Args:
        pool_size: Capacity (50 in CycleGAN and ganloc).
    """

    def __init__(self, pool_size: int = 50) -> None:
        if isinstance(pool_size, bool) or not isinstance(pool_size, int) or pool_size < 0:
            raise ParameterError(f"pool_size: must be an integer >= 0, got {pool_size!r}")
        self.pool_size = pool_size
        self.images: list[torch.Tensor] = []

    def __len__(self) -> int:
        return len(self.images)

    def query(self, images: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """Return a batch of the same shape drawn from the history (see the class doc).

        Args:
            images: (N, C, H, W) freshly generated images (detached internally).
            rng: Source of the coin flips and indices.

        Returns:
            (N, C, H, W) tensor, detached.
        """
        images = images.detach()
        if self.pool_size == 0:
            return images
        out = []
        for image in images:
            image = image.unsqueeze(0)
            if len(self.images) < self.pool_size:
                self.images.append(image.clone())
                out.append(image)
            elif rng.random() > 0.5:
                k = int(rng.integers(0, self.pool_size))
                out.append(self.images[k].clone())
                self.images[k] = image.clone()
            else:
                out.append(image)
        return torch.cat(out, 0)

    def state_dict(self) -> dict[str, Any]:
        """``{"pool_size": int, "images": (n, C, H, W) CPU tensor}`` (n = 0: empty (0,) tensor)."""
        imgs = torch.cat(self.images).cpu() if self.images else torch.zeros(0)
        return {"pool_size": self.pool_size, "images": imgs}

    def load_state_dict(self, state: Mapping[str, Any], device: torch.device | str = "cpu") -> None:
        """Restore the pool from :meth:`state_dict` output."""
        try:
            size = int(state["pool_size"])
            imgs = state["images"]
        except (KeyError, TypeError, ValueError) as e:
            raise CheckpointError(f"image pool state is malformed: {e}") from e
        if size != self.pool_size:
            raise CheckpointError(
                f"image pool: checkpoint has pool_size {size}, this run uses {self.pool_size}"
            )
        if (
            not isinstance(imgs, torch.Tensor)
            or (imgs.numel() and imgs.ndim != 4)
            or len(imgs) > size
        ):
            raise CheckpointError(
                "image pool: 'images' must be an (n, C, H, W) tensor with n <= pool_size"
            )
        self.images = (
            [imgs[i : i + 1].to(device).clone() for i in range(imgs.shape[0])]
            if imgs.numel()
            else []
        )
