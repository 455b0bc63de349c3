"""The multi-condition CycleGAN trainer: :class:`CycleGANTrainer` and :func:`train_cyclegan`.

See :mod:`ganloc.training.cyclegan` for the objective and the run directory's layout. The
trainer holds the networks, optimisers, pools and samplers and runs the step and the loop;
the checkpoint (what it holds, writing, reading, resuming) and the loss log belong to
:mod:`ganloc.training.cyclegan.state`, each iteration's images to
:mod:`ganloc.training.cyclegan.batches`, the feature and place terms to
:mod:`ganloc.training.losses`, the figures and translations to
:mod:`ganloc.training.cyclegan.preview`.
"""

from __future__ import annotations

import contextlib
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

from ganloc._logging import logger
from ganloc.exceptions import ParameterError
from ganloc.models.cyclegan import NLayerDiscriminator, ResnetGenerator, define_D, define_G
from ganloc.training.config import CycleGANConfig
from ganloc.training.cyclegan import state as ckpt
from ganloc.training.cyclegan.batches import Batches
from ganloc.training.cyclegan.preview import Previews, translate_images
from ganloc.training.cyclegan.state import LOSS_COLUMNS
from ganloc.training.image_pool import ImagePool
from ganloc.training.losses import GANLoss, encoder_place_loss, feature_consistency_loss
from ganloc.utils import ddp
from ganloc.utils.budget import CYCLEGAN_PAPER_CPU_SECONDS, estimate_seconds, warn_cpu_duration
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


def _setup_device(c: CycleGANConfig) -> torch.device:
    """The device ``c`` trains on (this rank's under torchrun, after joining the group)."""
    ddp.setup()  # under torchrun: join the process group (no-op otherwise)
    device = ddp.local_device(resolve_device(c.device))
    if c.threads is not None and device.type == "cpu":
        torch.set_num_threads(c.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input sizes: as upstream
    return device


def _autocast(amp: str, device: torch.device) -> contextlib.AbstractContextManager[Any]:
    """bf16 autocast on ``device`` for ``amp == "bf16"``, else nothing."""
    if amp == "bf16":
        return torch.autocast(device_type=device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def _networks(c: CycleGANConfig, device: torch.device, memory_format: torch.memory_format
              ) -> tuple[ResnetGenerator, ResnetGenerator, NLayerDiscriminator,
                         NLayerDiscriminator]:
    """G_A, G_B, D_A, D_B of ``c``, initialised from ``c.seed``, in train mode on ``device``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(c.seed)
        g_a = define_G(c.ngf, c.n_blocks, init_gain=c.init_gain)
        g_b = define_G(c.ngf, c.n_blocks, init_gain=c.init_gain)
        d_a = define_D(c.ndf, c.n_layers_D, init_gain=c.init_gain)
        d_b = define_D(c.ndf, c.n_layers_D, init_gain=c.init_gain)
    for net in (g_a, g_b, d_a, d_b):
        net.to(device).to(memory_format=memory_format).train()
    return g_a, g_b, d_a, d_b


def _ddp_wrapped(nets: dict[str, nn.Module], device: torch.device) -> dict[str, nn.Module]:
    """``nets``, each in a ``DistributedDataParallel`` under DDP (as they are otherwise)."""
    if not ddp.is_distributed():
        return nets
    from torch.nn.parallel import DistributedDataParallel

    ids = [device.index] if device.type == "cuda" else None
    # (instance norm keeps no running statistics: the networks have no buffers)
    return {k: DistributedDataParallel(net, device_ids=ids) for k, net in nets.items()}


def _adam(c: CycleGANConfig, a: nn.Module, b: nn.Module) -> torch.optim.Adam:
    """One Adam over the parameters of ``a`` and ``b`` (the paper's: G_AB with G_BA, ...)."""
    return torch.optim.Adam(itertools.chain(a.parameters(), b.parameters()), lr=c.lr,
                            betas=(c.beta1, c.beta2), eps=c.eps)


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

    An example is in :mod:`ganloc.training.cyclegan`.
    """

    def __init__(self, config: CycleGANConfig, domain_a: Mapping[str, Any], domain_b: Any, *,
                 run_dir: Optional[PathLike] = None, runs_root: PathLike = "runs",
                 name: str = "cyclegan", reader: Optional[Callable[[Any], np.ndarray]] = None,
                 places: Optional[Mapping[str, Any]] = None) -> None:
        if not isinstance(config, CycleGANConfig):
            raise TypeError(f"config: expected a CycleGANConfig, got {type(config).__name__}")
        config.validate()
        self.config = c = config
        self.device = _setup_device(c)
        self.amp = resolve_amp(c.amp, self.device)
        self._memory_format = torch.channels_last if c.channels_last else torch.contiguous_format
        self._batches = Batches(c, domain_a, domain_b, places, reader, self.device,
                                self._memory_format)
        #: The unpaired images, and the place term's pairs (``None`` when ``lambda_place`` is 0).
        self.sampler, self.place_sampler = self._batches.sampler, self._batches.place_sampler
        self.rank, self.world_size = ddp.rank(), ddp.world_size()
        self.G_A, self.G_B, self.D_A, self.D_B = _networks(c, self.device, self._memory_format)
        #: What the training step calls: the networks, or their DDP wrappers under DDP.
        self._fwd: dict[str, nn.Module] = _ddp_wrapped(self.nets, self.device)
        self.opt_G, self.opt_D = _adam(c, self.G_A, self.G_B), _adam(c, self.D_A, self.D_B)
        self.sched_G = torch.optim.lr_scheduler.LambdaLR(self.opt_G, lambda t: c.lr_multiplier(t))
        self.sched_D = torch.optim.lr_scheduler.LambdaLR(self.opt_D, lambda t: c.lr_multiplier(t))
        self.pool_A = ImagePool(c.pool_size)  # fakes of A (G_B outputs), seen by D_B
        self.pool_B = ImagePool(c.pool_size)  # fakes of B (G_A outputs), seen by D_A
        self.gan_loss = GANLoss(c.gan_mode)
        self.iteration = 0
        self.history: list[dict[str, float]] = []
        self._run_dir: Optional[Path] = Path(run_dir) if run_dir is not None else None
        self._runs_root, self._name = Path(runs_root), name
        self._previews = Previews(self.sampler, c, self.device, self._memory_format,
                                  lambda: self.run_dir)

    @classmethod
    def from_route(cls, config: CycleGANConfig, route: Route, domain_a: Sequence[str],
                   domain_b: str, **kwargs: Any) -> CycleGANTrainer:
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
                    f"condition {c!r} is not in the route (it has {list(route.images)})")
        places = (route.paired_images([*domain_a, domain_b])
                  if config.lambda_place > 0 else None)
        return cls(config, {c: list(route.images[c]) for c in domain_a},
                   list(route.images[domain_b]), reader=route.reader, places=places, **kwargs)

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

    # ------------------------------------------------------------------ the step
    def train_step(self, real_a: torch.Tensor, real_b: torch.Tensor,
                   rng: Optional[np.random.Generator] = None) -> dict[str, float]:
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
        with _autocast(self.amp, self.device):
            fake_b = g_a(real_a)
            rec_a = g_b(fake_b)
            fake_a = g_b(real_b)
            rec_b = g_a(fake_a)
            loss_g_a = gan(self.D_A(fake_b), True) * c.lambda_gan
            loss_g_b = gan(self.D_B(fake_a), True) * c.lambda_gan
            zero = torch.zeros((), device=real_a.device)  # an unused term's value
            loss_idt_a = F.l1_loss(g_a(real_b).float(), real_b) * lam_id if lam_id > 0 else zero
            loss_idt_b = F.l1_loss(g_b(real_a).float(), real_a) * lam_id if lam_id > 0 else zero
            loss_feat = (feature_consistency_loss(self.G_A, real_a, fake_b, real_b, fake_a,
                                                  c.feature_layer) * lam_f if lam_f > 0 else zero)
            loss_place = (self.place_term() * c.lambda_place
                          if self.place_sampler is not None else zero)
        loss_cyc_a = F.l1_loss(rec_a.float(), real_a) * lam
        loss_cyc_b = F.l1_loss(rec_b.float(), real_b) * lam
        loss_g = (loss_g_a + loss_g_b + loss_cyc_a + loss_cyc_b + loss_idt_a + loss_idt_b
                  + loss_feat + loss_place)
        loss_g.backward()
        self.opt_G.step()
        # --- discriminators
        _set_requires_grad([self.D_A, self.D_B], True)
        self.opt_D.zero_grad(set_to_none=True)
        mf = self._memory_format
        pool_b = self.pool_B.query(fake_b.float(), rng).contiguous(memory_format=mf)
        pool_a = self.pool_A.query(fake_a.float(), rng).contiguous(memory_format=mf)
        with _autocast(self.amp, self.device):
            loss_d_a = 0.5 * (gan(d_a(real_b), True) + gan(d_a(pool_b), False))
        loss_d_a.backward()
        with _autocast(self.amp, self.device):
            loss_d_b = 0.5 * (gan(d_b(real_a), True) + gan(d_b(pool_a), False))
        loss_d_b.backward()
        self.opt_D.step()
        stacked = torch.stack([loss_g, loss_g_a, loss_g_b, loss_cyc_a, loss_cyc_b, loss_idt_a,
                               loss_idt_b, loss_feat, loss_place, loss_d_a, loss_d_b]
                              ).detach().float()
        # under DDP: the mean over the ranks, i.e. the loss of the whole global batch
        vals = ddp.all_reduce_mean(stacked).cpu().tolist()
        return dict(zip(LOSS_COLUMNS, vals))

    def place_term(self) -> torch.Tensor:
        """The unweighted place term of this iteration (beyond the paper; ``lambda_place > 0``).

        :func:`~ganloc.training.losses.encoder_place_loss` of G_AB on the iteration's place
        views (:meth:`.batches.Batches.place_views`); under DDP the negatives are the rank's
        own places, so the term is not one process's with a W times larger batch.
        """
        c = self.config
        views = self._batches.place_views(self.iteration)  # (asserts lambda_place > 0)
        return encoder_place_loss(self.G_A, views, c.resolved_place_layers, c.place_temperature)

    def next_batch(self) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
        """The augmented A and B batches of this iteration on the device, and A's conditions.

        Under DDP: this rank's share, with the conditions of the global batch
        (:meth:`.batches.Batches.unpaired`).
        """
        return self._batches.unpaired(self.iteration)

    # ------------------------------------------------------------------ the loop
    def train(self, until: Optional[int] = None, progress: bool = True) -> Path:
        """Train until ``until`` completed iterations (default ``config.total_iters``).

        Writes losses, plots, samples and checkpoints into :attr:`run_dir` as configured;
        a KeyboardInterrupt is re-raised after :func:`.state.checkpoint_on_interrupt`. Under
        DDP every rank calls this; rank 0 alone writes (a new run directory is made by rank
        0 and shared), and the logged losses are the ranks' means.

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
            ckpt.truncate_loss_log(csv_path, self.iteration)
        logger.info("CycleGAN training in %s: iterations %d -> %d on %s (%s)%s", run,
                    self.iteration, end, self.device,
                    ", ".join(f"{k}={v}" for k, v in self.sampler.sizes.items()),
                    f", DDP {self.world_size} ranks x batch {c.batch_size}"
                    if self._batches.shard else "")
        with contextlib.ExitStack() as files:
            log = files.enter_context(ckpt.LossLog(csv_path)) if main else None
            bar = tqdm(total=end, initial=self.iteration, desc="cyclegan", unit="it",
                       disable=not progress or not main, dynamic_ncols=True)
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
                    if log is not None:
                        log.write(self.iteration, losses, lr, dt, conds)
                    bar.update(1)
                    if self.iteration % 10 == 0 or self.iteration == end:
                        bar.set_postfix(G=f"{losses['G']:.3f}", D_A=f"{losses['D_A']:.3f}",
                                        D_B=f"{losses['D_B']:.3f}")
                    self._periodic(end)
            except KeyboardInterrupt:
                ckpt.checkpoint_on_interrupt(self, consistent, self.save)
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
        return ckpt.training_state(self)

    def load_state_dict(self, state: Mapping[str, Any], where: str = "checkpoint") -> None:
        """Restore :meth:`state_dict` output (networks, optimisers, schedulers, pools, RNGs).

        Raises:
            CheckpointError: Not a ganloc CycleGAN checkpoint, or it does not fit this
                trainer's networks.
        """
        ckpt.load_training_state(self, state, where)

    def save(self, path: Optional[PathLike] = None) -> Path:
        """Write the full state atomically (default ``run_dir/checkpoints/latest.pt``).

        Under DDP every rank calls it and rank 0 alone writes
        (:func:`.state.write_checkpoint`).
        """
        dest = Path(path) if path is not None else self._dir() / "checkpoints" / "latest.pt"
        return ckpt.write_checkpoint(self, dest)

    def export_official(self, directory: PathLike, prefix: str = "latest") -> list[Path]:
        """Write ``<prefix>_net_{G_A,G_B,D_A,D_B}.pth`` bare state_dicts (official layout)."""
        return ckpt.export_official(self.nets, Path(directory), prefix)

    @classmethod
    def resume(cls, checkpoint: PathLike, domain_a: Mapping[str, Any], domain_b: Any, *,
               run_dir: Optional[PathLike] = None,
               reader: Optional[Callable[[Any], np.ndarray]] = None,
               places: Optional[Mapping[str, Any]] = None, **overrides: Any) -> CycleGANTrainer:
        """Rebuild a trainer from a checkpoint and continue where it stopped.

        Args:
            checkpoint: A ``checkpoints/*.pt`` file written by :meth:`save`.
            domain_a: The original run's images, as for the constructor.
            domain_b: Idem.
            reader: Idem.
            places: Idem.
            run_dir: Where to continue; default: the run directory the checkpoint lies in
                (``<run>/checkpoints/x.pt``), whose ``losses.csv`` is continued.
            **overrides: Config fields to change, e.g. ``n_iters`` to train longer or
                ``device``; architecture changes are rejected.

        Returns:
            The trainer at the checkpoint's iteration.

        Raises:
            FileNotFoundError: No such file.
            CheckpointError: Truncated/corrupted/foreign file or mismatched state.
        """
        path = Path(checkpoint)
        config, state = ckpt.read_resume_checkpoint(path, overrides)
        if run_dir is None and path.parent.name == "checkpoints":
            run_dir = path.parent.parent
        trainer = cls(config, domain_a, domain_b, run_dir=run_dir, reader=reader, places=places)
        trainer.load_state_dict(state, where=str(path))
        trainer.history = ckpt.read_loss_log(trainer.run_dir / "losses.csv", trainer.iteration)
        logger.info("resumed %s at iteration %d", path, trainer.iteration)
        return trainer

    # ------------------------------------------------------------------ outputs
    def _write_config(self) -> None:
        info = {"config": self.config.to_dict(), "conditions": list(self.sampler.conditions),
                "sizes": self.sampler.sizes, "device": str(self.device), "amp": self.amp,
                "torch": torch.__version__}
        if self.world_size > 1:
            info["ddp"] = {"world_size": self.world_size,
                           "global_batch": self.world_size * self.config.batch_size}
        atomic_json(self.run_dir / "config.json", info, indent=2, sort_keys=True)

    def plot_losses(self, path: Optional[PathLike] = None) -> Optional[Path]:
        """Fig. 4 of :attr:`history` (:meth:`.preview.Previews.plot_losses`; None before any)."""
        return self._previews.plot_losses(self.history, path)

    def translate(self, images: Union[np.ndarray, Sequence[Any]],
                  direction: str = "AB") -> np.ndarray:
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
        g = self.G_A if direction == "AB" else self.G_B
        return translate_images(g, images, self.device, self._memory_format)

    def save_translations(self, path: Optional[PathLike] = None) -> Path:
        """Fig. 3-like grid of the previews' translations (:meth:`.preview.Previews`)."""
        return self._previews.save_translations(self.G_A, self.G_B, self.iteration, path)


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
        trainer = CycleGANTrainer.resume(resume, domain_a, domain_b, run_dir=run_dir,
                                         reader=reader, places=places, n_iters=config.n_iters,
                                         n_iters_decay=config.n_iters_decay,
                                         device=config.device)
    else:
        trainer = CycleGANTrainer(config, domain_a, domain_b, run_dir=run_dir,
                                  runs_root=runs_root, name=name, reader=reader, places=places)
    return trainer.train(progress=progress)
