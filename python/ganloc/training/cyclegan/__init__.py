"""Multi-condition CycleGAN training (paper section III-A, Eq. 1-3) with exact resume.

Domain A is the union of M conditions sampled in balance, domain B one condition. The
training step is the official one (pytorch-CycleGAN-and-pix2pix ``CycleGANModel``):
``G_A`` (= the paper's G_AB) and ``G_B`` (= G_BA) are updated together by one Adam
optimiser on

    L_G = L_GAN(G_A, D_A) + L_GAN(G_B, D_B) + omega (|G_B(G_A(a)) - a|_1 + |G_A(G_B(b)) - b|_1)
          [+ lambda_id (|G_A(b) - b|_1 + |G_B(a) - a|_1)]

with the discriminators frozen, then ``D_A`` (judges B) and ``D_B`` (judges A) by a second
Adam on ``0.5 (L(D(real), 1) + L(D(pool(fake)), 0))`` each.

A run directory holds::

    config.json           resolved configuration (+ conditions and sizes)
    losses.csv            one row per iteration
    loss_curve.png        Fig. 4: L_G (Eq. 3) and the discriminator losses vs iteration
    translations.png      Fig. 3-like grid of G_AB / G_BA translations (also samples/)
    checkpoints/latest.pt full training state, written atomically (+ iter_<n>.pt)
    latest_net_G_A.pth .. latest_net_D_B.pth   bare state_dicts in the official layout

Checkpoints hold only tensors, numbers, strings and containers, so they load with
``torch.load(weights_only=True)``. All randomness of the data pipeline and the image pools
comes from counter-based streams keyed by (seed, iteration), so a resumed CPU run
reproduces the loss sequence of an uninterrupted one bit for bit.

Example:
    >>> import numpy as np
    >>> from ganloc.training import CycleGANConfig, CycleGANTrainer
    >>> rng = np.random.default_rng(0)
    >>> imgs = lambda n: list(rng.integers(0, 255, (n, 40, 40, 3), dtype=np.uint8))
    >>> cfg = CycleGANConfig.from_preset("tiny", n_iters=2)
    >>> t = CycleGANTrainer(cfg, {"summer": imgs(3), "fall": imgs(2)}, imgs(3),
    ...                     run_dir=tmp_dir)                      # doctest: +SKIP
    >>> run = t.train(progress=False)                             # doctest: +SKIP

The modules: :mod:`.trainer` (the trainer: networks, step, loop), :mod:`.batches` (what
each iteration trains on), :mod:`.state` (the checkpoint and the loss log),
:mod:`.preview` (the translation grid, translations).
"""

from ganloc.training.cyclegan.state import LOSS_COLUMNS
from ganloc.training.cyclegan.trainer import (
    CycleGANTrainer,
    cpu_has_native_bf16,
    resolve_amp,
    train_cyclegan,
)

__all__ = ["LOSS_COLUMNS", "CycleGANTrainer", "cpu_has_native_bf16", "resolve_amp",
           "train_cyclegan"]
