"""Training NetVLAD on a route: the "NetVLAD (trained on route)" baseline.

When no NetVLAD weights are given (no network can be downloaded here), the baseline is the
NetVLAD head on the small backbone (:data:`ganloc.models.netvlad.SMALL_CFG`), trained on the
training part of the route with NetVLAD's weakly supervised triplet ranking loss
(Arandjelović et al., Eq. 7, with squared distances and margin ``m``):

* **queries**: every training image (condition, frame), visited in a seeded random order;
* **positives**: images of *other* conditions within the ground-truth tolerance of the
  query; the one the current network finds closest is used (the "best potential
  positive" of weak supervision);
* **negatives**: images of any condition outside ``negative_scale`` times the tolerance
  (:func:`route_triplet_masks`); from ``negative_pool`` of them drawn at random, the
  ``n_negatives`` hardest (closest) ones;
* loss ``mean_n max(0, m + ||q - p||^2 - ||q - n||^2)`` over the batch.

Mining uses a cache of every training image's descriptor, recomputed every
``refresh_every`` steps (as pytorch-NetVlad refreshes its cache per sub-epoch). Centres start
from k-means of local descriptors of the (randomly initialised) backbone, with NetVLAD's
assignment initialisation (:meth:`NetVLAD.init_from_centres`).

Runs are seeded and resumable like :func:`ganloc.training.posenet.train_posenet`:
``run_dir/last.pt`` (written atomically every ``checkpoint_every`` steps and at the end)
holds the model, optimizer, sampler and RNG states, the mining cache and the loss sums
since the last log row, so a resumed run continues (weights and log) as an uninterrupted
one would; ``run_dir/model.pt`` is the final model
(:func:`ganloc.models.netvlad_weights.load_netvlad` reads it) and ``loss_log.csv`` the log.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import io
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Optional, Union

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from ganloc import presets as _presets
from ganloc._logging import logger
from ganloc.exceptions import NonFiniteError, ParameterError, ShapeError, check_fields, check_ndim
from ganloc.models.netvlad import NetVLADModel, NetVLADSpec, as_image_tensor
from ganloc.models.netvlad_weights import save_netvlad
from ganloc.training.run_files import open_run
from ganloc.utils.checkpoint import (
    CheckpointError,
    check_finite_tensors,
    save_checkpoint,
    state_digest,
    verify_digest,
)
from ganloc.utils.files import atomic_file

if TYPE_CHECKING:
    from ganloc.data.base import Route

__all__ = [
    "NetVLADTrainConfig",
    "NetVLADTrainResult",
    "kmeans",
    "route_triplet_masks",
    "train_netvlad",
]

PathLike = Union[str, "os.PathLike[str]"]
_CKPT_KIND = "ganloc.netvlad-train"
_LOG_FIELDS = ["iteration", "loss", "active", "elapsed_s"]


@dataclass
class NetVLADTrainConfig:
    """Everything that defines a route-trained NetVLAD.

    Attributes:
        backbone: ``"small"`` (default) or ``"vgg16"`` (randomly initialised; slow on CPU).
        width: Backbone channel multiplier.
        clusters: K.
        image_size: (h, w) network input; every image is resized to it (an int: square).
        iterations: Optimizer steps.
        batch_size: Queries per step (each with 1 positive and ``n_negatives`` negatives).
        n_negatives: Hardest negatives per query.
        negative_pool: Random negatives per query the hardest are chosen from.
        margin: The triplet margin ``m`` on squared distances (NetVLAD: 0.1).
        mining: ``"hardest"`` (NetVLAD's: the closest negatives of the pool; the default)
            or ``"semi-hard"`` (FaceNet's: the closest negatives still farther than the
            positive first, then the hardest; gentler from a random backbone).
        lr: Adam learning rate.
        weight_decay: Adam weight decay.
        refresh_every: Steps between recomputations of the mining cache.
        negative_scale: Negatives lie outside ``negative_scale x tolerance``.
        kmeans_images: Training images whose local descriptors initialise the centres.
        kmeans_iters: Lloyd iterations of that k-means.
        amp: ``"none"`` or ``"bf16"``: bfloat16 autocast of the backbone when describing
            (cache and evaluation; the training steps are float32).
        checkpoint_every: Write ``last.pt`` every this many steps (and at the end).
        log_every: Loss-log row every this many steps.
        seed: Seed of initialisation, k-means, sampling and mining.
        device: ``None``/``"auto"``, ``"cpu"`` or ``"cuda[:N]"``.
        progress: Show a tqdm bar.
    """

    backbone: Literal["vgg16", "small"] = "small"
    width: float = 0.5
    clusters: int = 16
    image_size: Union[int, tuple[int, int]] = (64, 64)
    iterations: int = 200
    batch_size: int = 8
    n_negatives: int = 4
    negative_pool: int = 10
    margin: float = 0.1
    mining: Literal["hardest", "semi-hard"] = "hardest"
    lr: float = 3e-4
    weight_decay: float = 0.0
    refresh_every: int = 50
    negative_scale: float = 2.0
    kmeans_images: int = 100
    kmeans_iters: int = 20
    amp: Literal["none", "bf16"] = "none"
    checkpoint_every: int = 50
    log_every: int = 10
    seed: int = 0
    device: Optional[str] = None
    progress: bool = True

    def __post_init__(self) -> None:
        size = self.image_size
        hw = (size, size) if isinstance(size, int) else tuple(size)
        if len(hw) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 8
                                   for v in hw):
            raise ParameterError(f"image_size: expected an int or (h, w) >= 8, got {size!r}")
        self.image_size = (int(hw[0]), int(hw[1]))
        for name in ("iterations", "batch_size", "n_negatives", "negative_pool",
                     "refresh_every", "kmeans_images", "kmeans_iters", "checkpoint_every",
                     "log_every"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ParameterError(f"{name}: expected a positive int, got {v!r}")
        if self.negative_pool < self.n_negatives:
            raise ParameterError(f"negative_pool: must be >= n_negatives ({self.n_negatives}), "
                                 f"got {self.negative_pool}")
        for name in ("margin", "lr", "negative_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)
                                           and v > 0):
                raise ParameterError(f"{name}: expected a positive finite number, got {v!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ParameterError(f"weight_decay: expected >= 0, got {self.weight_decay!r}")
        if self.mining not in ("hardest", "semi-hard"):
            raise ParameterError(f"mining: expected 'hardest' or 'semi-hard', got "
                                 f"{self.mining!r}")
        if self.amp not in ("none", "bf16"):
            raise ParameterError(f"amp: expected 'none' or 'bf16', got {self.amp!r}")
        if not isinstance(self.seed, int) or not 0 <= self.seed < 2**63:
            raise ParameterError(f"seed: expected an int in [0, 2**63), got {self.seed!r}")
        if min(self.image_size) < self.spec().stride:
            raise ParameterError(f"image_size: {self.image_size} is smaller than the "
                                 f"backbone's stride {self.spec().stride}")

    def spec(self) -> NetVLADSpec:
        """The architecture this config trains (ImageNet input statistics, no whitening)."""
        return NetVLADSpec(backbone=self.backbone, width=self.width, clusters=self.clusters)

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (checkpoint-safe)."""
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size)  # type: ignore[arg-type]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> NetVLADTrainConfig:
        """Rebuild a config from :meth:`to_dict`; unknown keys are an error."""
        check_fields(cls, d)
        kw = dict(d)
        if isinstance(kw.get("image_size"), list):
            kw["image_size"] = tuple(kw["image_size"])
        return cls(**kw)

    @classmethod
    def from_preset(cls, name: str, **overrides: Any) -> NetVLADTrainConfig:
        """A preset of :data:`ganloc.presets.NETVLAD` with field overrides.

        Raises:
            ParameterError: Unknown preset or field.
        """
        return cls.from_dict({**_presets.get("netvlad", name), **overrides})


@dataclass
class NetVLADTrainResult:
    """The outcome of :func:`train_netvlad`.

    Attributes:
        model: The trained model (eval mode).
        run_dir: Where its files are (None: in memory).
        log: Loss-log rows (``iteration``, ``loss``, ``active`` = fraction of violated
            triplets, ``elapsed_s``).
        iterations: Steps of the model.
        new_iterations: Steps this call ran.
        seconds: Wall time of this call's steps.
    """

    model: NetVLADModel
    run_dir: Optional[Path]
    log: list[dict[str, float]]
    iterations: int
    new_iterations: int
    seconds: float


# ---------------------------------------------------------------------------- supervision
def route_triplet_masks(route: Route, conditions: Sequence[str], tolerance: Optional[float],
                        negative_scale: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Positives and possible negatives over all images of ``conditions``, from ground truth.

    Images are numbered condition by condition (``conditions[0]``'s frames first).

    Args:
        route: The training route (any ground-truth mode).
        conditions: Its conditions to train on (at least 2).
        tolerance: The positive tolerance (frames or metres; None: the route's own).
        negative_scale: Negatives lie outside ``negative_scale * tolerance`` (for routes
            with explicit lists: outside the positives).

    Returns:
        ``(positive, negative)`` (N, N) bool matrices: ``positive[i, j]`` - image j is of
        another condition and within the tolerance of image i; ``negative[i, j]`` - image
        j (of any condition) is outside the negative radius of image i.

    Raises:
        ParameterError: Fewer than 2 conditions.
    """
    conds = list(conditions)
    if len(conds) < 2:
        raise ParameterError(f"conditions: NetVLAD's positives come from another condition; "
                             f"need at least 2, got {conds}")
    explicit = route.gt_mode == "explicit"
    tol = None if explicit else (route.tolerance if tolerance is None else float(tolerance))
    neg_tol = None if tol is None else tol * float(negative_scale)
    sizes = [route.n_images(c) for c in conds]
    off = np.concatenate([[0], np.cumsum(sizes)])
    n = int(off[-1])
    pos = np.zeros((n, n), dtype=bool)
    near = np.zeros((n, n), dtype=bool)
    for a, ca in enumerate(conds):
        for b, cb in enumerate(conds):
            rows, cols = slice(off[a], off[a + 1]), slice(off[b], off[b + 1])
            if a != b:
                pos[rows, cols] = route.ground_truth_matrix(ca, cb, tol)
            if explicit and a == b:
                near[rows, cols] = np.eye(sizes[a], dtype=bool)
            elif explicit:
                near[rows, cols] = pos[rows, cols]
            else:
                near[rows, cols] = route.ground_truth_matrix(ca, cb, neg_tol)
    np.fill_diagonal(near, True)
    return pos, ~near


def kmeans(x: torch.Tensor, k: int, iters: int, generator: torch.Generator) -> torch.Tensor:
    """Lloyd's k-means with k-means++ seeding (seeded).

    Args:
        x: (M, D) float32 points, M >= k.
        k: Number of centres.
        iters: Lloyd iterations.
        generator: The torch generator of the seeding.

    Returns:
        (k, D) float32 centres (an empty cluster keeps its previous centre).
    """
    check_ndim(x, "x", 2, "(M, D)")
    if x.shape[0] < k:
        raise ShapeError(f"x: k-means of {k} centres needs (M >= {k}, D) points, got "
                         f"{tuple(x.shape)}")
    first = int(torch.randint(x.shape[0], (1,), generator=generator))
    centres = [x[first]]
    d2 = ((x - x[first]) ** 2).sum(1)
    for _ in range(1, k):
        p = d2.clamp_min(0) + 1e-12
        i = int(torch.multinomial(p / p.sum(), 1, generator=generator))
        centres.append(x[i])
        d2 = torch.minimum(d2, ((x - x[i]) ** 2).sum(1))
    c = torch.stack(centres)
    for _ in range(iters):
        lab = torch.cdist(x, c).argmin(1)
        for j in range(k):
            m = lab == j
            if bool(m.any()):
                c[j] = x[m].mean(0)
    return c


# ---------------------------------------------------------------------------- log
def _write_log(path: Path, rows: Sequence[Mapping[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_LOG_FIELDS)
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in _LOG_FIELDS})
    with atomic_file(path) as f:
        f.write(buf.getvalue().encode())


def _read_log(path: Path, upto: int) -> list[dict[str, float]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        rows = [{k: float(v) for k, v in r.items() if v not in ("", None)}
                for r in csv.DictReader(f)]
    return [r for r in rows if r.get("iteration", math.inf) <= upto]


def _data_digest(x: torch.Tensor, pos: np.ndarray, neg: np.ndarray) -> str:
    h = hashlib.blake2b(digest_size=12)
    h.update(str(tuple(x.shape)).encode())
    h.update(x.numpy().tobytes())
    h.update(np.packbits(pos).tobytes())
    h.update(np.packbits(neg).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------- training
def _prepare(images: Any, hw: tuple[int, int]) -> torch.Tensor:
    """All training images, resized once to ``hw``: (N, 3, h, w) float32 in [0, 1]."""
    x = as_image_tensor(images)
    if tuple(x.shape[2:]) != hw:
        parts = [F.interpolate(x[s:s + 256], size=hw, mode="bilinear", align_corners=False,
                               antialias=True).clamp_(0.0, 1.0)
                 for s in range(0, x.shape[0], 256)]
        x = torch.cat(parts)
    return x.contiguous()


def train_netvlad(images: Any, positive: np.ndarray, negative: np.ndarray,
                  config: Optional[NetVLADTrainConfig] = None, *,
                  run_dir: Optional[PathLike] = None, resume: bool = True
                  ) -> NetVLADTrainResult:
    """Train NetVLAD with the weakly supervised triplet ranking loss (module docstring).

    Args:
        images: All training images, (N, H, W, 3) uint8 RGB (or see
            :func:`ganloc.models.netvlad.as_image_tensor`), numbered as the masks.
        positive: (N, N) bool, ``positive[i, j]``: image j may be a positive of query i
            (:func:`route_triplet_masks`).
        negative: (N, N) bool, ``negative[i, j]``: image j may be a negative of query i.
        config: The training config (default :class:`NetVLADTrainConfig()`).
        run_dir: Directory of ``last.pt``, ``model.pt`` and ``loss_log.csv``; None keeps
            everything in memory.
        resume: Continue from ``run_dir/last.pt`` when it exists (same config, data and
            architecture; ``iterations`` may be raised). With False an existing checkpoint
            is an error.

    Returns:
        The trained model and its log.

    Raises:
        TypeError: Bad image or mask types.
        ShapeError: Masks that do not fit the images; no query with a positive and
            ``n_negatives`` negatives.
        FileExistsError: ``run_dir`` has a checkpoint and ``resume`` is False.
        CheckpointError: The checkpoint is unreadable or from another setup.
        NonFiniteError: The loss became NaN / Inf.
    """
    from ganloc.utils import resolve_device

    cfg = config if config is not None else NetVLADTrainConfig()
    if not isinstance(cfg, NetVLADTrainConfig):
        raise TypeError(f"config: expected a NetVLADTrainConfig, got {type(cfg).__name__}")
    hw = cfg.image_size
    assert isinstance(hw, tuple)
    for name, m in (("positive", positive), ("negative", negative)):
        if not isinstance(m, np.ndarray) or m.dtype != np.bool_ or m.ndim != 2:
            raise TypeError(f"{name}: expected an (N, N) bool numpy array, got "
                            f"{type(m).__name__} {getattr(m, 'dtype', '')} "
                            f"{getattr(m, 'shape', '')}")
    x = _prepare(images, hw)
    n = x.shape[0]
    for name, m in (("positive", positive), ("negative", negative)):
        if m.shape != (n, n):
            raise ShapeError(f"{name}: expected ({n}, {n}) for {n} images, got {m.shape}")
    queries = np.flatnonzero(positive.any(1) & (negative.sum(1) >= cfg.n_negatives))
    if queries.size == 0:
        raise ShapeError(f"no training image has a positive and {cfg.n_negatives} negatives "
                         "(route too short or tolerance too large?)")
    device = resolve_device(cfg.device)
    gen = torch.Generator().manual_seed(cfg.seed)
    torch.manual_seed(cfg.seed)
    model = NetVLADModel(cfg.spec())
    model.reset_backbone(gen)
    digest = _data_digest(x, positive, negative)

    # k-means initialisation of the centres on the random backbone's local descriptors
    with torch.no_grad():
        pick = torch.randperm(n, generator=gen)[:cfg.kmeans_images]
        loc = model.local_descriptors(x[pick]).permute(0, 2, 3, 1).reshape(-1,
                                                                            model.spec.feature_dim)
        sample = loc[torch.randperm(loc.shape[0], generator=gen)[:max(20 * cfg.clusters,
                                                                      2000)]]
        if sample.shape[0] < cfg.clusters:
            raise ShapeError(f"k-means: {sample.shape[0]} local descriptors for "
                             f"{cfg.clusters} clusters; use more kmeans_images or larger "
                             "images")
        model.pool.init_from_centres(kmeans(sample, cfg.clusters, cfg.kmeans_iters, gen), sample)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    start = 0
    perm = torch.from_numpy(queries[torch.randperm(queries.size, generator=gen).numpy()])
    cursor = 0
    cache: Optional[torch.Tensor] = None
    log: list[dict[str, float]] = []
    # loss / violated-fraction sums of the steps since the last log row (checkpointed, so a
    # run resumed between two log rows writes the rows an uninterrupted one would)
    acc: dict[str, float] = {"loss": 0.0, "active": 0.0, "k": 0}
    rd, ckpt_path, log_path, ck = open_run(run_dir, resume)
    if ck is not None:
        if ck.get("kind") != _CKPT_KIND:
            raise CheckpointError(f"{ckpt_path}: not a NetVLAD training checkpoint")
        verify_digest(ck, str(ckpt_path))
        check_finite_tensors(ck["model"], str(ckpt_path))
        old = dict(ck["config"])
        now = cfg.to_dict()
        for k in now:
            if k not in ("iterations", "checkpoint_every", "log_every", "progress", "device") \
                    and old.get(k) != now[k]:
                raise CheckpointError(f"{ckpt_path}: config {k}={old.get(k)!r} differs from "
                                      f"{now[k]!r}; cannot resume")
        if ck.get("data") != digest:
            raise CheckpointError(f"{ckpt_path}: trained on other images or ground truth; "
                                  "cannot resume")
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["sampler_rng"])
        torch.set_rng_state(ck["torch_rng"])
        perm, cursor, start = ck["perm"], int(ck["cursor"]), int(ck["iteration"])
        cache = ck["cache"].to(device)
        acc = {k: float(v) for k, v in ck.get("log_acc", acc).items()}
        log = _read_log(log_path, start) if log_path is not None else []
        logger.info("netvlad: resumed %s at iteration %d", ckpt_path, start)

    amp = cfg.amp == "bf16"

    def refresh() -> torch.Tensor:
        return torch.from_numpy(model.describe(x, batch_size=64, amp=amp, device=str(device))
                                ).to(device)

    def checkpoint(it: int) -> None:
        if ckpt_path is None or log_path is None:
            return
        assert cache is not None
        state = {"kind": _CKPT_KIND, "version": 1, "spec": model.spec.to_dict(),
                 "config": cfg.to_dict(), "data": digest,
                 "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                 "optimizer": opt.state_dict(), "iteration": it, "perm": perm,
                 "cursor": cursor, "sampler_rng": gen.get_state(),
                 "torch_rng": torch.get_rng_state(), "cache": cache.cpu(),
                 "log_acc": dict(acc)}
        state["digest"] = state_digest(state)
        save_checkpoint(ckpt_path, state)
        _write_log(log_path, log)

    if rd is not None:
        rd.mkdir(parents=True, exist_ok=True)
    pos_t = torch.from_numpy(positive)
    neg_t = torch.from_numpy(negative)
    bs = min(cfg.batch_size, int(queries.size))
    t0 = time.perf_counter()
    bar = tqdm(range(start, cfg.iterations), initial=start, total=cfg.iterations,
               desc="netvlad", disable=not cfg.progress, leave=False)
    for it in bar:
        if cache is None or it % cfg.refresh_every == 0:  # the same steps when resumed
            cache = refresh()
        if cursor + bs > perm.numel():
            perm = torch.from_numpy(queries[torch.randperm(queries.size, generator=gen).numpy()])
            cursor = 0
        q = perm[cursor:cursor + bs]
        cursor += bs
        with torch.no_grad():
            sims = cache[q.to(device)] @ cache.T                       # (B, N)
            ps = sims.masked_fill(~pos_t[q].to(device), -math.inf)
            s_pos, p = ps.max(1)
            p = p.cpu()
            negs = []
            for r, qi in enumerate(q.tolist()):
                cand = torch.nonzero(neg_t[qi], as_tuple=True)[0]
                cand = cand[torch.randperm(cand.numel(), generator=gen)[:cfg.negative_pool]]
                s_neg = sims[r, cand.to(device)]
                if cfg.mining == "semi-hard":  # closest negatives still farther than p first
                    s_neg = torch.where(s_neg < s_pos[r], s_neg, s_neg - 4.0)
                hard = s_neg.topk(cfg.n_negatives).indices.cpu()
                negs.append(cand[hard])
            nidx = torch.stack(negs)                                   # (B, n_neg)
        model.train()
        idx = torch.cat([q, p, nidx.reshape(-1)])
        d = model(x[idx].to(device))
        dq, dp = d[:bs], d[bs:2 * bs]
        dn = d[2 * bs:].view(bs, cfg.n_negatives, -1)
        d_pos = ((dq - dp) ** 2).sum(1, keepdim=True)                 # (B, 1)
        d_neg = ((dq.unsqueeze(1) - dn) ** 2).sum(2)                  # (B, n_neg)
        viol = F.relu(cfg.margin + d_pos - d_neg)
        loss = viol.mean()
        if not torch.isfinite(loss):
            raise NonFiniteError(f"netvlad: loss became non-finite at iteration {it + 1} "
                                 f"(lr {cfg.lr} too high?)")
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        acc["loss"] += float(loss.detach())
        acc["active"] += float((viol > 0).float().mean())
        acc["k"] += 1
        done = it + 1
        if done % cfg.log_every == 0 or done == cfg.iterations:
            cnt = acc["k"]
            log.append({"iteration": float(done), "loss": acc["loss"] / cnt,
                        "active": acc["active"] / cnt, "elapsed_s": time.perf_counter() - t0})
            bar.set_postfix(loss=f"{acc['loss'] / cnt:.4f}",
                            active=f"{acc['active'] / cnt:.2f}")
            acc = {"loss": 0.0, "active": 0.0, "k": 0}
        if done % cfg.checkpoint_every == 0 or done == cfg.iterations:
            checkpoint(done)
    bar.close()
    seconds = time.perf_counter() - t0
    model.eval()
    if rd is not None:
        save_netvlad(rd / "model.pt", model, {"config": cfg.to_dict()})
    new = max(0, cfg.iterations - start)
    logger.info("netvlad: %d iterations (%d new) in %.1f s", max(cfg.iterations, start), new,
                seconds)
    return NetVLADTrainResult(model=model, run_dir=rd, log=log,
                              iterations=max(cfg.iterations, start), new_iterations=new,
                              seconds=seconds)

