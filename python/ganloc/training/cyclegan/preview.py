"""What a CycleGAN run shows of itself: the loss curve, the translation grid, translations.

:class:`Previews` draws Fig. 4 (the losses) and the Fig. 3-like grid of the translations of
fixed preview images (the first ``config.n_samples`` images of every condition, centre
views) into the run directory; the figures themselves are drawn by :mod:`ganloc.viz`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Callable, Optional, Union

import numpy as np
import torch
from torch import nn

import ganloc.viz as viz
from ganloc.features.images import as_rgb_uint8, to_network_input
from ganloc.training.config import CycleGANConfig
from ganloc.training.sampling import UnpairedSampler, center_view

__all__ = ["Previews", "to_rgb_uint8", "translate_images"]

PathLike = Union[str, "os.PathLike[str]"]

#: Column titles of the translation grid.
_COLUMNS = ("input", "G_AB(a) / G_BA(b)", "reconstruction")


def to_rgb_uint8(out: torch.Tensor) -> np.ndarray:
    """(N, 3, H, W) network outputs in [-1, 1] as (N, H, W, 3) uint8 RGB."""
    res: np.ndarray = (
        ((out.float().clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu().numpy()
    )
    return res


@torch.no_grad()
def translate_images(gen: nn.Module, images: Union[np.ndarray, Sequence[Any]],
                     device: torch.device, memory_format: torch.memory_format) -> np.ndarray:
    """Translate RGB uint8 images (an (N, H, W, 3) array or (H, W, 3) arrays / paths) by ``gen``."""
    arr = np.stack([as_rgb_uint8(im, f"images[{i}]") for i, im in enumerate(images)])
    return to_rgb_uint8(gen(to_network_input(arr, device).contiguous(memory_format=memory_format)))


class Previews:
    """The figures of a run: its loss curve and the translation grid of its preview images.

    Args:
        sampler: The run's sampler (its images; nothing is drawn at random).
        config: The run's configuration (``n_samples``, ``image_size``, ``preprocess``).
        device: Where the networks are.
        memory_format: The networks' memory format.
        run_dir: The run directory (called when a figure goes to its default place).
    """

    def __init__(self, sampler: UnpairedSampler, config: CycleGANConfig, device: torch.device,
                 memory_format: torch.memory_format, run_dir: Callable[[], Path]) -> None:
        self._sampler, self._config = sampler, config
        self._device, self._memory_format = device, memory_format
        self._run_dir = run_dir
        self._samples: Optional[tuple[torch.Tensor, torch.Tensor, list[str]]] = None

    def plot_losses(self, history: Sequence[Mapping[str, float]],
                    path: Optional[PathLike] = None) -> Optional[Path]:
        """Fig. 4: the Eq. 3 generator loss and the discriminator losses vs iteration.

        Drawn by :func:`ganloc.viz.plot_losses` into ``path`` (default
        ``run_dir/loss_curve.png``); nothing (None) before the first iteration.
        """
        if not history:
            return None
        dest = Path(path) if path is not None else self._run_dir() / "loss_curve.png"
        return viz.plot_losses(history, dest)

    def samples(self) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        """The preview A and B images in [-1, 1] on the device and A's condition labels."""
        if self._samples is None:
            c, s = self._config, self._sampler
            a_imgs, labels = [], []
            for ci, cond in enumerate(s.conditions):
                for j in range(min(c.n_samples, len(s.a[ci]))):
                    a_imgs.append(center_view(s.image("A", ci, j), c.image_size, c.preprocess))
                    labels.append(cond)
            b_imgs = [
                center_view(s.image("B", 0, j), c.image_size, c.preprocess)
                for j in range(min(c.n_samples, len(s.b)))
            ]
            self._samples = (
                to_network_input(np.stack(a_imgs), self._device),
                to_network_input(np.stack(b_imgs), self._device),
                labels,
            )
        return self._samples

    @torch.no_grad()
    def save_translations(self, g_ab: nn.Module, g_ba: nn.Module, iteration: int,
                          path: Optional[PathLike] = None) -> Path:
        """Fig. 3-like grid: A images -> G_AB -> G_BA(G_AB) and B -> G_BA -> G_AB(G_BA).

        Drawn by :func:`ganloc.viz.plot_translations` into ``path`` (default
        ``run_dir/translations.png``, copied to ``run_dir/samples/iter_<n>.png``). The
        generators are put in eval mode for the grid and back in train mode after.
        """
        real_a, real_b, labels = self.samples()
        mf = self._memory_format
        for g in (g_ab, g_ba):
            g.eval()
        try:
            fa = g_ab(real_a.contiguous(memory_format=mf))
            ra = g_ba(fa)
            fb = g_ba(real_b.contiguous(memory_format=mf))
            rb = g_ab(fb)
        finally:
            for g in (g_ab, g_ba):
                g.train()
        rows: list[tuple[str, list[torch.Tensor]]] = []
        for i, lab in enumerate(labels):
            rows.append((f"A: {lab}", [real_a[i], fa[i], ra[i]]))
        for i in range(real_b.shape[0]):
            rows.append(("B", [real_b[i], fb[i], rb[i]]))
        images = [(lab, [((im.float().clamp(-1, 1) + 1) / 2).permute(1, 2, 0).cpu().numpy()
                         for im in ims]) for lab, ims in rows]
        dest = Path(path) if path is not None else self._run_dir() / "translations.png"
        copies = ([self._run_dir() / "samples" / f"iter_{iteration:07d}.png"]
                  if path is None else [])
        return viz.plot_translations(images, _COLUMNS, f"iteration {iteration}", dest, copies)
