"""The multi-condition CycleGAN trainer: :class:`CycleGANTrainer` and :func:`train_cyclegan`.

See :mod:`ganloc.training.cyclegan` for the objective and the run directory's layout; the
checkpoint and RNG state live in :mod:`ganloc.training.cyclegan.state`, the figures are drawn
by :mod:`ganloc.viz`.

This file is longer than ganloc's ~600-line guide (about 730 lines) for a reason: it is one
class whose step, loop, state and output methods share the four networks, both optimisers,
the image pools and the sampler; splitting it further would pass that state around instead.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm.auto import tqdm

import ganloc.viz as viz
from ganloc._logging import logger
from ganloc.exceptions import CheckpointError, ParameterError
from ganloc.features.images import as_rgb_uint8, resize_input, to_network_input
from ganloc.models.cyclegan import (
    CHECKPOINT_FORMAT,
    NLayerDiscriminator,
    ResnetGenerator,
    define_D,
    define_G,
)
from ganloc.training.config import CycleGANConfig
from ganloc.training.cyclegan.state import (
    LOSS_COLUMNS,
    cpu_state_dict,
    load_training_state,
    read_loss_log,
    training_state,
    truncate_loss_log,
)
from ganloc.training.image_pool import ImagePool
from ganloc.training.losses import GANLoss, place_contrastive_loss
from ganloc.training.sampling import (
    DistributedUnpairedSampler,
    PlaceSampler,
    UnpairedSampler,
    center_view,
)
from ganloc.utils import ddp
from ganloc.utils.budget import CYCLEGAN_PAPER_CPU_SECONDS, estimate_seconds, warn_cpu_duration
from ganloc.utils.checkpoint import load_checkpoint, save_checkpoint, state_digest
from ganloc.utils.files import atomic_json
from ganloc.utils.rundir import new_run_dir, resolve_device

if TYPE_CHECKING:
    from ganloc.data.base import Route

__all__ = ["CycleGANTrainer", "cpu_has_native_bf16", "resolve_amp", "train_cyclegan"]

PathLike = Union[str, "os.PathLike[str]"]
_STREAM_POOL = 15

def _set_requires_grad(nets: Sequence[nn.Module], flag: bool) -> None:
    for net in nets:
        for p in net.parameters():
            p.requires_grad_(flag)


def _encoder_activations(gen: ResnetGenerator, x: torch.Tensor,
                         indices: Sequence[int]) -> list[torch.Tensor]:
    """Outputs of ``gen.model[i]`` for each ``i`` in ``indices`` (ascending), one pass."""
    out: list[torch.Tensor] = []
    want = set(indices)
    for i, module in enumerate(gen.model):
        x = module(x)
        if i in want:
            out.append(x)
            if len(out) == len(want):
                break
    return out


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has AMX or AVX-512 BF16 instructions (oneDNN's fast bf16 paths)."""
    for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(torch.cpu, name, None)
        try:
            if fn is not None and fn():
                return True
        except RuntimeError:  # pragma: no cover - very old builds
            pass
    return False


def resolve_amp(amp: str, device: torch.device) -> str:
    """``"none"`` or ``"bf16"``: the autocast mode a config's ``amp`` means on ``device``."""
    if amp == "auto":
        return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "none"
    return amp


class CycleGANTrainer:
    """Trains G_AB / G_BA and D_A / D_B on a multi-condition domain A and a domain B.

    Args:
        config: The configuration (e.g. ``CycleGANConfig.from_preset("paper")``).
        domain_a: Condition name -> images of that condition: (H, W, 3) uint8 RGB arrays or
            image paths, or one (N, H, W, 3) uint8 array. M >= 1 conditions.
        domain_b: Images of domain B, in the same forms.
        run_dir: Directory of this run (created; an existing one is reused, as on resume).
            ``None``: a new timestamped directory under ``runs_root/name``, made when
            training starts.
        runs_root: Parent of new run directories.
        name: Run family name.
        reader: Optional function path -> (H, W, 3) uint8 RGB for path inputs (default
            OpenCV decoding).
        places: Paired images for the place term (needed when ``config.lambda_place > 0``,
            ignored otherwise): condition -> images aligned by place, item ``i`` of every
            condition showing place ``i`` (:meth:`ganloc.data.Route.paired_images`).

    Attributes:
        G_A, G_B: :class:`~ganloc.models.ResnetGenerator` (A->B = G_AB, B->A = G_BA).
        D_A, D_B: :class:`~ganloc.models.NLayerDiscriminator` (D_A judges B, D_B judges A).
        iteration: Number of completed iterations.
        history: Per-iteration loss rows (dicts) of this run, including resumed parts.

    Example:
        >>> import numpy as np
        >>> from ganloc.training import CycleGANConfig, CycleGANTrainer
        >>> rng = np.random.default_rng(0)
        >>> imgs = lambda n: list(rng.integers(0, 255, (n, 40, 40, 3), dtype=np.uint8))
        >>> cfg = CycleGANConfig.from_preset("tiny", n_iters=2)
        >>> t = CycleGANTrainer(cfg, {"summer": imgs(3), "fall": imgs(2)}, imgs(3),
        ...                     run_dir=tmp_dir)                      # doctest: +SKIP
        >>> run = t.train(progress=False)                             # doctest: +SKIP
    """

    def __init__(
        self,
        config: CycleGANConfig,
        domain_a: Mapping[str, Any],
        domain_b: Any,
        *,
        run_dir: Optional[PathLike] = None,
        runs_root: PathLike = "runs",
        name: str = "cyclegan",
        reader: Optional[Callable[[Any], np.ndarray]] = None,
        places: Optional[Mapping[str, Any]] = None,
    ) -> None:
        if not isinstance(config, CycleGANConfig):
            raise TypeError(f"config: expected a CycleGANConfig, got {type(config).__name__}")
        config.validate()
        self.config = config
        ddp.setup()  # under torchrun: join the process group (no-op otherwise)
        self.device = ddp.local_device(resolve_device(config.device))
        if config.threads is not None and self.device.type == "cpu":
            torch.set_num_threads(config.threads)
        if self.device.type == "cuda":
            torch.backends.cudnn.benchmark = True  # fixed input sizes: as upstream
        self.amp = resolve_amp(config.amp, self.device)
        self.sampler = UnpairedSampler(
            domain_a, domain_b, seed=config.seed, balanced=config.balanced, reader=reader
        )
        if config.lambda_place > 0 and places is None:
            raise ParameterError(
                "places: lambda_place > 0 needs paired images (condition -> images aligned "
                "by place, e.g. Route.paired_images); pass places= or set lambda_place = 0"
            )
        #: The paired places of the place term (``None`` when ``lambda_place`` is 0).
        self.place_sampler: Optional[PlaceSampler] = (
            PlaceSampler(places, seed=config.seed, reader=reader)
            if config.lambda_place > 0 and places is not None else None
        )
        self.rank, self.world_size = ddp.rank(), ddp.world_size()
        self._shard: Optional[DistributedUnpairedSampler] = (
            DistributedUnpairedSampler(self.sampler, self.rank, self.world_size)
            if ddp.is_distributed() else None
        )
        c = config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c.seed)
            self.G_A: ResnetGenerator = define_G(c.ngf, c.n_blocks, init_gain=c.init_gain)
            self.G_B: ResnetGenerator = define_G(c.ngf, c.n_blocks, init_gain=c.init_gain)
            self.D_A: NLayerDiscriminator = define_D(c.ndf, c.n_layers_D, init_gain=c.init_gain)
            self.D_B: NLayerDiscriminator = define_D(c.ndf, c.n_layers_D, init_gain=c.init_gain)
        self._memory_format = torch.channels_last if c.channels_last else torch.contiguous_format
        for net in self.nets.values():
            net.to(self.device).to(memory_format=self._memory_format).train()
        #: What the training step calls: the networks, or their DDP wrappers under DDP.
        self._fwd: dict[str, nn.Module] = self.nets
        if ddp.is_distributed():
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            # (instance norm keeps no running statistics: the networks have no buffers)
            self._fwd = {k: DistributedDataParallel(net, device_ids=ids)
                         for k, net in self.nets.items()}
        self.opt_G = torch.optim.Adam(
            itertools.chain(self.G_A.parameters(), self.G_B.parameters()),
            lr=c.lr,
            betas=(c.beta1, c.beta2),
            eps=c.eps,
        )
        self.opt_D = torch.optim.Adam(
            itertools.chain(self.D_A.parameters(), self.D_B.parameters()),
            lr=c.lr,
            betas=(c.beta1, c.beta2),
            eps=c.eps,
        )
        self.sched_G = torch.optim.lr_scheduler.LambdaLR(self.opt_G, lambda t: c.lr_multiplier(t))
        self.sched_D = torch.optim.lr_scheduler.LambdaLR(self.opt_D, lambda t: c.lr_multiplier(t))
        self.pool_A = ImagePool(c.pool_size)  # fakes of A (G_B outputs), seen by D_B
        self.pool_B = ImagePool(c.pool_size)  # fakes of B (G_A outputs), seen by D_A
        self.gan_loss = GANLoss(c.gan_mode)
        self.iteration = 0
        self.history: list[dict[str, float]] = []
        self._run_dir: Optional[Path] = Path(run_dir) if run_dir is not None else None
        self._runs_root, self._name = Path(runs_root), name
        self._samples: Optional[tuple[torch.Tensor, torch.Tensor, list[str]]] = None

    @classmethod
    def from_route(
        cls,
        config: CycleGANConfig,
        route: Route,
        domain_a: Sequence[str],
        domain_b: str,
        **kwargs: Any,
    ) -> CycleGANTrainer:
        """Build from a :class:`ganloc.data.Route` (its image paths and its reader).

        With ``config.lambda_place > 0`` the place term's pairs are the route's images of
        the places that every condition of A and B shows (:meth:`Route.paired_images`).

        Args:
            config: The configuration.
            route: The route.
            domain_a: The M conditions of domain A (paper: e.g. summer, fall, winter).
            domain_b: The condition of domain B (paper: spring).
            **kwargs: ``run_dir``, ``runs_root``, ``name``.
        """
        for c in [*domain_a, domain_b]:
            if c not in route.images:
                raise ParameterError(
                    f"condition {c!r} is not in the route (it has {list(route.images)})"
                )
        reader = route.reader
        places = (route.paired_images([*domain_a, domain_b])
                  if config.lambda_place > 0 else None)
        return cls(
            config,
            {c: list(route.images[c]) for c in domain_a},
            list(route.images[domain_b]),
            reader=reader,
            places=places,
            **kwargs,
        )

    # ------------------------------------------------------------------ basics
    @property
    def nets(self) -> dict[str, nn.Module]:
        """The four networks by their official names."""
        return {"G_A": self.G_A, "G_B": self.G_B, "D_A": self.D_A, "D_B": self.D_B}

    @property
    def run_dir(self) -> Path:
        """The run directory (created on first access)."""
        if self._run_dir is None:
            self._run_dir = new_run_dir(self._runs_root, self._name)
        self._run_dir.mkdir(parents=True, exist_ok=True)
        return self._run_dir

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        if self.amp == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def _to_input(self, batch: np.ndarray) -> torch.Tensor:
        return to_network_input(batch, self.device).contiguous(memory_format=self._memory_format)

    # ------------------------------------------------------------------ the step
    def train_step(
        self, real_a: torch.Tensor, real_b: torch.Tensor, rng: Optional[np.random.Generator] = None
    ) -> dict[str, float]:
        """One optimisation step of both generators and both discriminators.

        Does not advance :attr:`iteration` or the schedulers (:meth:`train` does).

        Args:
            real_a: (N, 3, S, S) domain-A images in [-1, 1] on the trainer's device.
            real_b: (N, 3, S, S) domain-B images in [-1, 1].
            rng: Source of the image pools' random choices (default: the stream of the
                current iteration).

        Returns:
            The losses (keys :data:`LOSS_COLUMNS`).
        """
        c = self.config
        if rng is None:
            key = [c.seed, _STREAM_POOL, self.iteration]
            # under DDP each rank keeps its own pool, drawn from its own stream
            rng = np.random.default_rng(key + [self.rank] if self.world_size > 1 else key)
        gan = self.gan_loss
        lam, lam_id, lam_f = c.lambda_cycle, c.lambda_identity, c.lambda_feature
        # the generators (and the discriminators' own step) go through the DDP wrappers, so
        # their gradients are averaged over the ranks; the frozen discriminators of the
        # generator step are called unwrapped (no gradient of theirs to reduce)
        g_a, g_b, d_a, d_b = (self._fwd[k] for k in ("G_A", "G_B", "D_A", "D_B"))
        # --- generators (discriminators frozen, as upstream)
        _set_requires_grad([self.D_A, self.D_B], False)
        self.opt_G.zero_grad(set_to_none=True)
        with self._autocast():
            fake_b = g_a(real_a)
            rec_a = g_b(fake_b)
            fake_a = g_b(real_b)
            rec_b = g_a(fake_a)
            loss_g_a = gan(self.D_A(fake_b), True) * c.lambda_gan
            loss_g_b = gan(self.D_B(fake_a), True) * c.lambda_gan
            if lam_id > 0:
                loss_idt_a = F.l1_loss(g_a(real_b).float(), real_b) * lam_id
                loss_idt_b = F.l1_loss(g_b(real_a).float(), real_a) * lam_id
            else:
                loss_idt_a = loss_idt_b = torch.zeros((), device=real_a.device)
            if lam_f > 0:
                loss_feat = self.feature_consistency(real_a, fake_b, real_b, fake_a) * lam_f
            else:
                loss_feat = torch.zeros((), device=real_a.device)
            if self.place_sampler is not None:
                loss_place = self.place_term() * c.lambda_place
            else:
                loss_place = torch.zeros((), device=real_a.device)
        loss_cyc_a = F.l1_loss(rec_a.float(), real_a) * lam
        loss_cyc_b = F.l1_loss(rec_b.float(), real_b) * lam
        loss_g = (loss_g_a + loss_g_b + loss_cyc_a + loss_cyc_b + loss_idt_a + loss_idt_b
                  + loss_feat + loss_place)
        loss_g.backward()
        self.opt_G.step()
        # --- discriminators
        _set_requires_grad([self.D_A, self.D_B], True)
        self.opt_D.zero_grad(set_to_none=True)
        pool_b = self.pool_B.query(fake_b.float(), rng).contiguous(
            memory_format=self._memory_format
        )
        pool_a = self.pool_A.query(fake_a.float(), rng).contiguous(
            memory_format=self._memory_format
        )
        with self._autocast():
            loss_d_a = 0.5 * (gan(d_a(real_b), True) + gan(d_a(pool_b), False))
        loss_d_a.backward()
        with self._autocast():
            loss_d_b = 0.5 * (gan(d_b(real_a), True) + gan(d_b(pool_a), False))
        loss_d_b.backward()
        self.opt_D.step()
        stacked = torch.stack(
            [
                loss_g,
                loss_g_a,
                loss_g_b,
                loss_cyc_a,
                loss_cyc_b,
                loss_idt_a,
                loss_idt_b,
                loss_feat,
                loss_place,
                loss_d_a,
                loss_d_b,
            ]
        ).detach().float()
        # under DDP: the mean over the ranks, i.e. the loss of the whole global batch
        vals = ddp.all_reduce_mean(stacked).cpu().tolist()
        return dict(zip(LOSS_COLUMNS, vals))

    def feature_consistency(self, real_a: torch.Tensor, fake_b: torch.Tensor,
                            real_b: torch.Tensor, fake_a: torch.Tensor) -> torch.Tensor:
        """Encoder-feature consistency of G_AB across its own translations (beyond the paper).

        The fused features come from G_AB's encoder for every condition, so the encoder
        should describe a place the same way whatever its appearance. Each image and its
        translation into the other domain (same place, other appearance; the translation
        detached, so the generators are not pushed towards the identity) are encoded by
        G_AB, and the mean L1 distance between their instance-normalised activations
        (each channel standardised per image, so shrinking the activations cannot lower
        the loss) is averaged over the encoder layers conv1 .. ``config.feature_layer``::

            L_feat = mean_l ( |z_l(a) - z_l(G_AB(a))|_1 + |z_l(b) - z_l(G_BA(b))|_1 )

        Args:
            real_a: (N, 3, S, S) domain-A images in [-1, 1].
            fake_b: (N, 3, S, S) their translations G_AB(real_a).
            real_b: (N, 3, S, S) domain-B images.
            fake_a: (N, 3, S, S) their translations G_BA(real_b).

        Returns:
            The unweighted loss (a scalar tensor).
        """
        idx = self._feature_indices()
        pairs = ((real_a, fake_b.detach()), (real_b, fake_a.detach()))
        total = torch.zeros((), device=real_a.device)
        for x, y in pairs:
            fx = _encoder_activations(self.G_A, torch.cat([x, y]), idx)
            for f in fx:
                z = F.instance_norm(f.float())
                total = total + F.l1_loss(z[: len(x)], z[len(x):])
        return total / len(idx)

    def place_term(self) -> torch.Tensor:
        """The unweighted place-contrastive term of this iteration (beyond the paper).

        :attr:`place_sampler` draws ``config.place_batch`` places of the route, each under
        two different conditions (real images, not translations); G_AB's encoder, the one
        the fused features are read from, encodes both views at ``config.place_size`` (the
        feature extractor's input size) and
        :func:`~ganloc.training.losses.place_contrastive_loss` asks each view to pick its
        own place's other view among the batch, averaged over ``config.place_layers``.
        Under DDP each rank draws its own places (stream ``iteration * W + rank``), so the
        negatives are the rank's own: the term is not the same as one process's with a W
        times larger batch.

        Returns:
            The scalar loss; ``log K`` when the encoder tells no place apart.
        """
        c = self.config
        assert self.place_sampler is not None, "place_term needs lambda_place > 0"
        a, b = self.place_sampler.batch(self.iteration * self.world_size + self.rank,
                                        c.place_batch, c.place_jitter)
        x = torch.cat([self._to_input(a), self._to_input(b)])
        if c.place_size is not None:
            x = resize_input(x, (c.place_size[0], c.place_size[1]))
        layers = self.G_A.layers()
        idx = sorted(layers[n].conv for n in c.resolved_place_layers)
        acts = _encoder_activations(self.G_A, x, idx)
        k = len(a)
        total = torch.zeros((), device=x.device)
        for f in acts:
            total = total + place_contrastive_loss(f[:k], f[k:], c.place_temperature)
        return total / len(acts)

    def _feature_indices(self) -> list[int]:
        layers = self.G_A.layers()
        names = list(layers)
        last = names.index(self.config.feature_layer)
        return [layers[n].conv for n in names[: last + 1]]

    def next_batch(self) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        """The augmented A and B batches of the current iteration, on the device.

        Under DDP: this rank's share of the global batch
        (:class:`~ganloc.training.sampling.DistributedUnpairedSampler`), with the A
        conditions of the whole global batch (what the loss log records).
        """
        c = self.config
        if self._shard is not None:
            a, b, _ = self._shard.batch(
                self.iteration, c.batch_size, c.preprocess, c.image_size, c.load_size, c.flip
            )
            conds = self._shard.global_conditions(self.iteration, c.batch_size)
            return self._to_input(a), self._to_input(b), conds
        a, b, conds = self.sampler.batch(
            self.iteration, c.batch_size, c.preprocess, c.image_size, c.load_size, c.flip
        )
        return self._to_input(a), self._to_input(b), conds

    # ------------------------------------------------------------------ the loop
    def train(self, until: Optional[int] = None, progress: bool = True) -> Path:
        """Train until ``until`` completed iterations (default ``config.total_iters``).

        Writes losses, plots, samples and checkpoints into :attr:`run_dir` as configured;
        on KeyboardInterrupt the state is checkpointed before re-raising. Under DDP every
        rank calls this; rank 0 alone writes (a new run directory is made by rank 0 and
        shared), the logged losses are the ranks' means, and an interrupt keeps the last
        periodic checkpoint (a collective save could wait forever for a dead rank).

        Args:
            until: Absolute iteration count to stop at.
            progress: Show a tqdm bar.

        Returns:
            The run directory.
        """
        c = self.config
        end = c.total_iters if until is None else int(until)
        if end < self.iteration:
            raise ParameterError(f"until: {end} is before the current iteration {self.iteration}")
        main = ddp.is_main()
        if self._run_dir is None and self.world_size > 1:
            self._run_dir = ddp.broadcast_object(self.run_dir if main else None)
        run = self.run_dir if main else Path(str(self._run_dir))
        csv_path = run / "losses.csv"
        if main:
            self.warn_duration(end)
            self._write_config()
            truncate_loss_log(csv_path, self.iteration)
        logger.info(
            "CycleGAN training in %s: iterations %d -> %d on %s (%s)%s",
            run,
            self.iteration,
            end,
            self.device,
            ", ".join(f"{k}={v}" for k, v in self.sampler.sizes.items()),
            f", DDP {self.world_size} ranks x batch {c.batch_size}" if self._shard else "",
        )
        with contextlib.ExitStack() as files:
            writer: Any = None
            fh: Any = None
            if main:
                new_file = not csv_path.exists()
                fh = files.enter_context(open(csv_path, "a", newline=""))
                writer = csv.writer(fh)
                if new_file:
                    writer.writerow(("iteration", *LOSS_COLUMNS, "lr", "seconds", "condition"))
            bar = tqdm(
                total=end,
                initial=self.iteration,
                desc="cyclegan",
                unit="it",
                disable=not progress or not main,
                dynamic_ncols=True,
            )
            consistent = True  # False while an iteration is half done
            try:
                while self.iteration < end:
                    t0 = time.perf_counter()
                    real_a, real_b, conds = self.next_batch()
                    lr = self.opt_G.param_groups[0]["lr"]
                    consistent = False
                    losses = self.train_step(real_a, real_b)
                    self.sched_G.step()
                    self.sched_D.step()
                    self.iteration += 1
                    consistent = True
                    dt = time.perf_counter() - t0
                    row = {"iteration": float(self.iteration), **losses, "lr": lr, "seconds": dt}
                    self.history.append(row)
                    if writer is not None:
                        writer.writerow(
                            (
                                self.iteration,
                                *(repr(losses[k]) for k in LOSS_COLUMNS),
                                repr(lr),
                                f"{dt:.4f}",
                                "|".join(conds),
                            )
                        )
                        fh.flush()
                    bar.update(1)
                    if self.iteration % 10 == 0 or self.iteration == end:
                        bar.set_postfix(
                            G=f"{losses['G']:.3f}",
                            D_A=f"{losses['D_A']:.3f}",
                            D_B=f"{losses['D_B']:.3f}",
                        )
                    self._periodic(end)
            except KeyboardInterrupt:
                if self.world_size > 1:
                    logger.warning("interrupted at iteration %d under DDP; keeping the last "
                                   "periodic checkpoint", self.iteration)
                elif consistent:
                    logger.warning(
                        "interrupted at iteration %d; saving a checkpoint", self.iteration
                    )
                    self.save()
                else:  # G already stepped, D not: such a state would not resume exactly
                    logger.warning(
                        "interrupted inside iteration %d; keeping the last periodic checkpoint",
                        self.iteration + 1,
                    )
                raise
            finally:
                bar.close()
        self.save()
        if main:
            self.export_official(run)
            self.plot_losses()
            self.save_translations()
            logger.info("CycleGAN training done: %s", run)
        ddp.barrier()  # rank 0's files exist when any rank returns
        return run

    def warn_duration(self, end: int) -> bool:
        """Warn (one log line) when training to ``end`` on the CPU will take over an hour.

        The estimate scales the paper network's measured CPU step time
        (:data:`ganloc.utils.budget.CYCLEGAN_PAPER_CPU_SECONDS`) by
        ``(ngf / 64)^2 (image_size / 256)^2 batch_size``.

        Returns:
            Whether it warned.
        """
        c = self.config
        scale = (c.ngf / 64) ** 2 * (c.image_size / 256) ** 2 * c.batch_size
        todo = end - self.iteration
        secs = estimate_seconds(CYCLEGAN_PAPER_CPU_SECONDS, scale, todo)
        return warn_cpu_duration(f"CycleGAN preset {c.preset!r} (ngf {c.ngf}, {c.n_blocks} "
                                 f"blocks, {c.image_size} x {c.image_size})", self.device,
                                 secs, todo, "--preset cpu-demo, or gan.preset = \"cpu\"")

    def _periodic(self, end: int) -> None:
        c, it = self.config, self.iteration
        if it == end:
            return  # the end-of-training outputs are written by train()
        if c.checkpoint_every and it % c.checkpoint_every == 0:
            self.save()
        if c.keep_every and it % c.keep_every == 0:
            self.save(self._dir() / "checkpoints" / f"iter_{it:07d}.pt")
        if not ddp.is_main():
            return
        if c.plot_every and it % c.plot_every == 0:
            self.plot_losses()
        if c.sample_every and it % c.sample_every == 0:
            self.save_translations()

    def _dir(self) -> Path:
        """The run directory; created by rank 0 only (under DDP the others just name it)."""
        if ddp.is_main() or self._run_dir is None:
            return self.run_dir
        return self._run_dir

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The full training state (weights-only loadable; :func:`.state.training_state`).

        Under DDP a collective (every rank's image pools are gathered): call it on all ranks.
        """
        return training_state(self)

    def load_state_dict(self, state: Mapping[str, Any], where: str = "checkpoint") -> None:
        """Restore :meth:`state_dict` output (networks, optimisers, schedulers, pools, RNGs).

        Raises:
            CheckpointError: Not a ganloc CycleGAN checkpoint, or it does not fit this
                trainer's networks.
        """
        load_training_state(self, state, where)

    def save(self, path: Optional[PathLike] = None) -> Path:
        """Write the full state atomically (default ``run_dir/checkpoints/latest.pt``).

        Under DDP every rank calls it (the state gathers the ranks' image pools) and rank 0
        alone writes; the networks are the unwrapped modules, so the file loads into a
        single-process trainer or :func:`ganloc.models.load_generator`.
        """
        dest = Path(path) if path is not None else self._dir() / "checkpoints" / "latest.pt"
        state = self.state_dict()
        if not ddp.is_main():
            return dest
        state["digest"] = state_digest(state)
        save_checkpoint(dest, state)
        logger.debug("checkpoint %s (iteration %d)", dest, self.iteration)
        return dest

    def export_official(self, directory: PathLike, prefix: str = "latest") -> list[Path]:
        """Write ``<prefix>_net_{G_A,G_B,D_A,D_B}.pth`` bare state_dicts (official layout)."""
        out = []
        for k, net in self.nets.items():
            out.append(
                save_checkpoint(Path(directory) / f"{prefix}_net_{k}.pth", cpu_state_dict(net))
            )
        return out

    @classmethod
    def resume(
        cls,
        checkpoint: PathLike,
        domain_a: Mapping[str, Any],
        domain_b: Any,
        *,
        run_dir: Optional[PathLike] = None,
        reader: Optional[Callable[[Any], np.ndarray]] = None,
        places: Optional[Mapping[str, Any]] = None,
        **overrides: Any,
    ) -> CycleGANTrainer:
        """Rebuild a trainer from a checkpoint and continue where it stopped.

        Args:
            checkpoint: A ``checkpoints/*.pt`` file written by :meth:`save`.
            domain_a: The same images as the original run.
            domain_b: Idem.
            run_dir: Where to continue; default: the run directory the checkpoint lies in
                (``<run>/checkpoints/x.pt``), whose ``losses.csv`` is continued.
            reader: Optional path -> image function, as for the constructor.
            places: The same paired images as the original run (its ``lambda_place > 0``).
            **overrides: Config fields to change, e.g. ``n_iters`` to train longer or
                ``device``; architecture changes are rejected.

        Returns:
            The trainer at the checkpoint's iteration.

        Raises:
            FileNotFoundError: No such file.
            CheckpointError: Truncated/corrupted/foreign file or mismatched state.
        """
        path = Path(checkpoint)
        state = load_checkpoint(path)
        if state.get("format") != CHECKPOINT_FORMAT or not isinstance(state.get("config"), Mapping):
            raise CheckpointError(f"{path}: not a ganloc CycleGAN training checkpoint")
        arch = ("ngf", "ndf", "n_blocks", "n_layers_D", "pool_size")
        bad = [k for k in overrides if k in arch and overrides[k] != state["config"].get(k)]
        if bad:
            raise ParameterError(f"cannot change {bad} when resuming (architecture / pool size)")
        config = CycleGANConfig.from_dict({**state["config"], **overrides})
        if run_dir is None and path.parent.name == "checkpoints":
            run_dir = path.parent.parent
        trainer = cls(config, domain_a, domain_b, run_dir=run_dir, reader=reader,
                      places=places)
        trainer.load_state_dict(state, where=str(path))
        trainer.history = read_loss_log(trainer.run_dir / "losses.csv", trainer.iteration)
        logger.info("resumed %s at iteration %d", path, trainer.iteration)
        return trainer

    # ------------------------------------------------------------------ outputs
    def _write_config(self) -> None:
        info = {
            "config": self.config.to_dict(),
            "conditions": list(self.sampler.conditions),
            "sizes": self.sampler.sizes,
            "device": str(self.device),
            "amp": self.amp,
            "torch": torch.__version__,
        }
        if self.world_size > 1:
            info["ddp"] = {"world_size": self.world_size,
                           "global_batch": self.world_size * self.config.batch_size}
        atomic_json(self.run_dir / "config.json", info, indent=2, sort_keys=True)

    def plot_losses(self, path: Optional[PathLike] = None) -> Optional[Path]:
        """Fig. 4: the Eq. 3 generator loss and the discriminator losses vs iteration.

        Drawn by :func:`ganloc.viz.plot_losses` into ``path`` (default
        ``run_dir/loss_curve.png``); nothing (None) before the first iteration.
        """
        if not self.history:
            return None
        dest = Path(path) if path is not None else self.run_dir / "loss_curve.png"
        return viz.plot_losses(self.history, dest)

    def _sample_batch(self) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        if self._samples is None:
            c, s = self.config, self.sampler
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
                to_network_input(np.stack(a_imgs), self.device),
                to_network_input(np.stack(b_imgs), self.device),
                labels,
            )
        return self._samples

    @torch.no_grad()
    def translate(
        self, images: Union[np.ndarray, Sequence[Any]], direction: str = "AB"
    ) -> np.ndarray:
        """Translate RGB uint8 images with G_AB (``"AB"``) or G_BA (``"BA"``).

        Args:
            images: (N, H, W, 3) uint8 array or a sequence of (H, W, 3) arrays / paths of
                one size (sides multiples of 4).
            direction: ``"AB"`` or ``"BA"``.

        Returns:
            (N, H, W, 3) uint8 translations.
        """
        if direction not in ("AB", "BA"):
            raise ParameterError(f"direction: must be 'AB' or 'BA', got {direction!r}")
        arr = np.stack([as_rgb_uint8(im, f"images[{i}]") for i, im in enumerate(images)])
        g = self.G_A if direction == "AB" else self.G_B
        out = g(self._to_input(arr)).float()
        res: np.ndarray = (
            ((out.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).cpu().numpy()
        )
        return res

    @torch.no_grad()
    def save_translations(self, path: Optional[PathLike] = None) -> Path:
        """Fig. 3-like grid: A images -> G_AB -> G_BA(G_AB) and B -> G_BA -> G_AB(G_BA).

        Drawn by :func:`ganloc.viz.plot_translations` into ``path`` (default
        ``run_dir/translations.png``, copied to ``run_dir/samples/iter_<n>.png``).
        """
        real_a, real_b, labels = self._sample_batch()
        rows: list[tuple[str, list[torch.Tensor]]] = []
        for g in (self.G_A, self.G_B):
            g.eval()
        try:
            fa = self.G_A(real_a.contiguous(memory_format=self._memory_format))
            ra = self.G_B(fa)
            fb = self.G_B(real_b.contiguous(memory_format=self._memory_format))
            rb = self.G_A(fb)
        finally:
            for g in (self.G_A, self.G_B):
                g.train()
        for i, lab in enumerate(labels):
            rows.append((f"A: {lab}", [real_a[i], fa[i], ra[i]]))
        for i in range(real_b.shape[0]):
            rows.append(("B", [real_b[i], fb[i], rb[i]]))
        images = [(lab, [((im.float().clamp(-1, 1) + 1) / 2).permute(1, 2, 0).cpu().numpy()
                         for im in ims]) for lab, ims in rows]
        dest = Path(path) if path is not None else self.run_dir / "translations.png"
        copies = ([self.run_dir / "samples" / f"iter_{self.iteration:07d}.png"]
                  if path is None else [])
        return viz.plot_translations(images, ("input", "G_AB(a) / G_BA(b)", "reconstruction"),
                                     f"iteration {self.iteration}", dest, copies)


def train_cyclegan(
    config: CycleGANConfig,
    domain_a: Mapping[str, Any],
    domain_b: Any,
    *,
    runs_root: PathLike = "runs",
    name: str = "cyclegan",
    resume: Optional[PathLike] = None,
    progress: bool = True,
    reader: Optional[Callable[[Any], np.ndarray]] = None,
    run_dir: Optional[PathLike] = None,
    places: Optional[Mapping[str, Any]] = None,
) -> Path:
    """Train (or resume) a multi-condition CycleGAN and return its run directory.

    Args:
        config: Configuration (ignored for the architecture when resuming; its
            ``n_iters``/``n_iters_decay`` extend the run).
        domain_a: Condition name -> images.
        domain_b: Images of domain B.
        runs_root: Parent of the new run directory.
        name: Run family name.
        resume: A checkpoint to continue from (in its own run directory).
        progress: tqdm bar.
        reader: Optional function path -> (H, W, 3) uint8 RGB for path inputs.
        run_dir: Train in this directory instead of a new one under ``runs_root``; when it
            already holds ``checkpoints/latest.pt`` (an interrupted run), training
            continues from that checkpoint.
        places: Paired images of the place term (``config.lambda_place > 0``):
            condition -> images aligned by place.

    Returns:
        The run directory.
    """
    if resume is None and run_dir is not None and (Path(run_dir) / "checkpoints" /
                                                   "latest.pt").is_file():
        resume = Path(run_dir) / "checkpoints" / "latest.pt"
        logger.info("continuing the interrupted CycleGAN training from %s", resume)
    if resume is not None:
        trainer = CycleGANTrainer.resume(
            resume,
            domain_a,
            domain_b,
            run_dir=run_dir,
            reader=reader,
            places=places,
            n_iters=config.n_iters,
            n_iters_decay=config.n_iters_decay,
            device=config.device,
        )
    else:
        trainer = CycleGANTrainer(
            config, domain_a, domain_b, run_dir=run_dir, runs_root=runs_root, name=name,
            reader=reader, places=places,
        )
    return trainer.train(progress=progress)
