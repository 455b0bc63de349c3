"""PoseNet, PoseNet++ and ours on a route, against baselines that need no training.

:func:`compare_on_route` is Table 3 of the paper (regressors compared with each other) plus
two kinds of baseline that tell whether a regressor learned anything at all:

* ``"Mean pose"``: every query gets the training poses' mean position and mean rotation;
* ``"Retrieval (ours)"`` / ``"Retrieval (raw SSIM)"``: every query gets the pose of its
  top-1 database image (the pose-labelled training frames of the first training
  condition) by fused-map SSIM / raw-pixel SSIM;
* beyond the paper, a localizer on a map of the same database frames
  (:data:`LOCALIZER_BASELINES`, given as a :class:`RouteLocalizer`; the pipeline's pose
  stage passes ganloc's, :mod:`ganloc.localization`): ``"Ours + PnP"`` (top-K retrieval,
  local features lifted with the database's depth, PnP with RANSAC; interpolation where no
  candidate verifies or the data has no depth) and ``"Retrieval (ours) + interpolation"``
  (the score-weighted interpolation of the top-K poses alone) - what hloc-style pipelines
  do.

Besides the unseen test conditions, a row of held-out frames of the first training
condition (every ``holdout_every``-th place, left out of every method's training data)
tests interpolation within a known appearance.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Optional, Protocol, Sequence, Union

import numpy as np

from ganloc._logging import logger
from ganloc.exceptions import GanlocValueError, ParameterError

if TYPE_CHECKING:
    from ganloc.data.base import Route
    from ganloc.evaluation.pose import PoseErrors
    from ganloc.training.posenet.config import PoseTrainConfig

__all__ = ["BASELINES", "LOCALIZER_BASELINES", "METHODS", "PoseComparison", "RouteLocalizer",
           "compare_on_route", "mean_pose"]

#: Regressors (trained).
METHODS = ("PoseNet", "PoseNet++", "Ours")
#: Baselines (no training).
BASELINES = ("Mean pose", "Retrieval (ours)", "Retrieval (raw SSIM)", "Ours + PnP",
             "Retrieval (ours) + interpolation")
#: Baselines computed by a localizer (they need ``compare_on_route(localizer=...)``).
LOCALIZER_BASELINES = ("Ours + PnP", "Retrieval (ours) + interpolation")


class RouteLocalizer(Protocol):
    """Localizes query frames against a map of database frames (the localizer baselines).

    Called as ``localizer(route, database, db_indices, condition, indices, verify=...)``:
    images ``indices`` of ``condition`` against a map of frames ``db_indices`` of
    ``database``; ``verify`` is True for ``"Ours + PnP"`` (PnP-verified poses) and False
    for ``"Retrieval (ours) + interpolation"``. Returns one result per image, each with a
    ``pose`` ((7,) position and quaternion) and a ``method`` (``"pnp"``,
    ``"interpolated"`` or ``"retrieval"``).
    """

    def __call__(self, route: Route, database: str, db_indices: np.ndarray, condition: str,
                 indices: np.ndarray, *, verify: bool) -> Sequence[Any]:
        """Localize images ``indices`` of ``condition``."""


@dataclass
class PoseComparison:
    """Result of :func:`compare_on_route`.

    Attributes:
        gt: Test set -> (N, 7) ground-truth poses (unseen conditions by name, the held-out
            frames as ``"<condition> (held-out frames)"``).
        predictions: Test set -> method -> (N, 7) predicted poses.
        errors: Test set -> method -> errors against ``gt`` (the input format of
            :func:`ganloc.evaluation.pose.pose_table`).
        train_conditions: Method -> conditions it was trained on (baselines: the
            conditions whose poses / images they use).
        train_seconds: Regressor -> training wall time.
        iterations_per_second: Regressor -> training speed.
        parameters: Regressor -> parameter count of its network.
        input_shape: Regressor -> (C, H, W) of its training inputs.
        localizer_methods: Test set -> localizer baseline -> how many poses came from
            ``"pnp"``, ``"interpolated"`` and ``"retrieval"``, and how many were refined.
    """

    gt: dict[str, np.ndarray] = field(default_factory=dict)
    predictions: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    errors: dict[str, dict[str, PoseErrors]] = field(default_factory=dict)
    train_conditions: dict[str, list[str]] = field(default_factory=dict)
    train_seconds: dict[str, float] = field(default_factory=dict)
    iterations_per_second: dict[str, float] = field(default_factory=dict)
    parameters: dict[str, int] = field(default_factory=dict)
    input_shape: dict[str, tuple[int, ...]] = field(default_factory=dict)
    localizer_methods: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)


def mean_pose(poses: np.ndarray) -> np.ndarray:
    """(7,) the mean position and the quaternion mean (Markley) of (N, 7) poses."""
    from ganloc.training.posenet.data import align_quaternions

    _, q = align_quaternions(poses[:, 3:])
    return np.concatenate([poses[:, :3].mean(axis=0), q])


def compare_on_route(route: Route, train_conditions: Sequence[str],
                     test_conditions: Union[str, Sequence[str]], *,
                     features: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                     feature_groups: Optional[Sequence[int]] = None,
                     config: Optional[PoseTrainConfig] = None,
                     methods: Sequence[str] = METHODS,
                     baselines: Sequence[str] = (),
                     ours_conditions: Optional[Sequence[str]] = None,
                     image_size: Optional[Union[int, tuple[int, int]]] = None,
                     raw_size: tuple[int, int] = (32, 64),
                     holdout_every: int = 0,
                     augment: int = 0,
                     localizer: Optional[RouteLocalizer] = None,
                     run_dir: Optional[Union[str, Path]] = None,
                     resume: bool = True) -> PoseComparison:
    """Train PoseNet, PoseNet++ and "ours" on a route, test them with the baselines.

    * ``"PoseNet"``: RGB, trained on ``train_conditions[0]`` only;
    * ``"PoseNet++"``: RGB, trained on all ``train_conditions``;
    * ``"Ours"``: the frozen extractor's fused maps (``features``), trained on
      ``ours_conditions`` (default ``train_conditions[:1]``, the paper's "train on
      overcast, test on morning");
    * baselines (:data:`BASELINES`, module docstring): mean pose, top-1 retrieval.

    Every regressor uses the same config (architecture, iterations, seed); each is tested
    on every test set.

    Args:
        route: A :class:`ganloc.data.Route` with poses.
        train_conditions: Conditions with pose labels used for training.
        test_conditions: One or more unseen test conditions.
        features: ``images (n, H, W, 3) uint8 -> maps (n, h, w)`` (e.g.
            ``fused_feature_fn(FeatureExtractor(G_AB))``), wrapped in a
            :class:`~ganloc.training.posenet.FeatureCache` unless it already is one.
            Needed for "Ours" and "Retrieval (ours)". (N, K, h, w) maps are K input
            channels of "Ours".
        feature_groups: Maps per combined layer of (N, K, h, w) features, for the
            retrieval scores (:func:`ganloc.features.fused_score_matrix`).
        config: Training config (default: the "cpu-demo" preset).
        methods: Which of :data:`METHODS` to train.
        baselines: Which of :data:`BASELINES` to add.
        ours_conditions: Training conditions of "Ours".
        image_size: Resize images on loading (int or (h, w)); None keeps them.
        raw_size: (h, w) of the grayscale images of "Retrieval (raw SSIM)".
        holdout_every: > 0: every ``holdout_every``-th place (aligned routes) is left out
            of all training data and tested as ``"<train_conditions[0]> (held-out
            frames)"``; 0: no such row.
        augment: Photometric copies of every training image added to every regressor's
            training set (:func:`ganloc.data.augment.photometric_copies`, seeded by
            ``config.seed``; "Ours" sees them through the feature function); 0: none.
        localizer: What the localizer baselines (:data:`LOCALIZER_BASELINES`) call
            (:class:`RouteLocalizer`; the pipeline's pose stage gives ganloc's localizer on
            a map of the database frames, built with the generator + read-out of
            ``features``).
        run_dir: Optional parent directory; each regressor writes ``run_dir/<method>/``.
        resume: Continue a regressor from ``run_dir/<method>/last.pt`` when it exists.

    Returns:
        Predictions and errors per test set and method.

    Raises:
        ParameterError: Unknown method, no training or test condition, a test condition
            among the training conditions, "Ours" without ``features``, a hold-out on an
            unaligned route.
        GanlocValueError: A condition that the route does not have.
        DatasetError: The route has no poses.
    """
    import torch

    from ganloc.data.images import gray_images
    from ganloc.evaluation.pose import evaluate_poses
    from ganloc.features import fused_score_matrix
    from ganloc.training.posenet.config import PoseTrainConfig
    from ganloc.training.posenet.data import FeatureCache, as_network_input
    from ganloc.training.posenet.train import predict_poses, train_posenet

    cfg = config if config is not None else PoseTrainConfig.from_preset("cpu-demo")
    train_conditions = list(train_conditions)
    tests = [test_conditions] if isinstance(test_conditions, str) else list(test_conditions)
    if not train_conditions:
        raise ParameterError("train_conditions: at least one training condition is needed")
    if not tests:
        raise ParameterError("test_conditions: at least one test condition is needed")
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ParameterError(f"methods: unknown {unknown}; choose from {list(METHODS)}")
    unknown = [m for m in baselines if m not in BASELINES]
    if unknown:
        raise ParameterError(f"baselines: unknown {unknown}; choose from {list(BASELINES)}")
    if isinstance(holdout_every, bool) or not isinstance(holdout_every, int) or (
            holdout_every < 0 or holdout_every == 1):
        raise ParameterError(f"holdout_every: expected 0 or an int >= 2, got {holdout_every!r}")
    if isinstance(augment, bool) or not isinstance(augment, int) or augment < 0:
        raise ParameterError(f"augment: expected a non-negative int, got {augment!r}")
    ours = list(ours_conditions) if ours_conditions is not None else train_conditions[:1]
    conds = list(dict.fromkeys(train_conditions + tests + ours))
    have = tuple(route.conditions)
    missing = [c for c in conds if c not in have]
    if missing:
        raise GanlocValueError(f"route {route.name!r} has no condition(s) {missing}; it has "
                               f"{list(have)}")
    leak = [t for t in tests if t in train_conditions or t in ours]
    if leak:
        raise ParameterError(f"test_conditions: {leak} also used as training condition(s)")
    if ("Ours" in methods or "Retrieval (ours)" in baselines) and features is None:
        raise ParameterError("features: 'Ours' needs a feature function (fused maps)")
    if any(b in LOCALIZER_BASELINES for b in baselines) and localizer is None:
        raise ParameterError(f"localizer: the baselines {list(LOCALIZER_BASELINES)} need a "
                             "localizer (ganloc's: the pipeline's pose stage)")
    poses = {c: route.poses(c) for c in conds}  # DatasetError when the route has no poses
    train_idx = {c: np.arange(len(poses[c])) for c in conds}
    test_sets: list[tuple[str, str, np.ndarray]] = [(t, t, np.arange(len(poses[t])))
                                                    for t in tests]
    if holdout_every:
        if not route.aligned:
            raise ParameterError("holdout_every: needs an aligned route (one frame per place "
                                 "in every condition)")
        n = len(poses[train_conditions[0]])
        held = np.arange(holdout_every // 2, n, holdout_every)
        keep = np.setdiff1d(np.arange(n), held)
        train_idx.update({c: keep for c in train_conditions + ours})
        test_sets.append((f"{train_conditions[0]} (held-out frames)", train_conditions[0], held))

    images: dict[str, np.ndarray] = {}

    def imgs(c: str) -> np.ndarray:
        if c not in images:
            images[c] = route.load_images(c, size=image_size)
        return images[c]

    cache: Optional[FeatureCache] = None
    if features is not None:
        cache = features if isinstance(features, FeatureCache) else FeatureCache(
            features, key="fused", progress=cfg.progress)

    def maps(c: str) -> np.ndarray:
        assert cache is not None
        return np.asarray(cache(imgs(c)))

    augmented: dict[str, np.ndarray] = {}

    def aug(c: str) -> np.ndarray:
        """(augment * n_train, H, W, 3) photometric copies of c's training images."""
        if c not in augmented:
            from ganloc.data.augment import photometric_copies

            augmented[c] = photometric_copies(imgs(c)[train_idx[c]], augment,
                                              seed=cfg.seed * 1009 + conds.index(c))
        return augmented[c]

    result = PoseComparison(gt={label: poses[c][idx] for label, c, idx in test_sets})

    def record(method: str, label: str, pred: np.ndarray) -> None:
        result.predictions.setdefault(label, {})[method] = pred
        result.errors.setdefault(label, {})[method] = evaluate_poses(pred, result.gt[label])

    plan = {"PoseNet": train_conditions[:1], "PoseNet++": train_conditions, "Ours": ours}
    for method in methods:
        tc = plan[method]

        def inp(c: str, idx: np.ndarray, method: str = method) -> torch.Tensor:
            if method == "Ours":
                return as_network_input(maps(c)[idx], f"features[{c}]")
            return as_network_input(imgs(c)[idx], f"images[{c}]")

        def train_inp(c: str, method: str = method) -> torch.Tensor:
            x = inp(c, train_idx[c])
            if not augment:
                return x
            a = aug(c)
            xa = as_network_input(np.asarray(cache(a)) if method == "Ours" and cache
                                  else a, f"augmented[{c}]")
            return torch.cat([x, xa])

        x = torch.cat([train_inp(c) for c in tc])
        p = np.concatenate([np.tile(poses[c][train_idx[c]], (1 + augment, 1)) for c in tc])
        logger.info("pose comparison: %s on %s (%d images, %d channels)", method, tc,
                    x.shape[0], x.shape[1])
        rd = Path(run_dir) / method.replace("+", "p") if run_dir is not None else None
        res = train_posenet(x, p, cfg, run_dir=rd, resume=resume)
        for label, c, idx in test_sets:
            record(method, label, predict_poses(res.model, inp(c, idx)))
        result.train_conditions[method] = list(tc)
        result.train_seconds[method] = res.seconds
        result.iterations_per_second[method] = res.iterations_per_second
        result.parameters[method] = sum(int(q.numel()) for q in res.model.parameters())
        result.input_shape[method] = tuple(int(v) for v in x.shape[1:])

    db = train_conditions[0]
    db_idx = train_idx[db]
    for b in baselines:
        if b == "Mean pose":
            tc = train_conditions
            m = mean_pose(np.concatenate([poses[c][train_idx[c]] for c in tc]))
            for label, _, idx in test_sets:
                record(b, label, np.repeat(m[None], len(idx), axis=0))
        elif b in LOCALIZER_BASELINES:
            tc = [db]
            assert localizer is not None
            for label, c, idx in test_sets:
                found = localizer(route, db, db_idx, c, idx, verify=b == "Ours + PnP")
                record(b, label, np.stack([r.pose for r in found]))
                counts = {k: sum(r.method == k for r in found)
                          for k in ("pnp", "interpolated", "retrieval")}
                counts["refined"] = sum(bool(getattr(r, "refined", False)) for r in found)
                result.localizer_methods.setdefault(label, {})[b] = counts
        else:
            tc = [db]
            if b == "Retrieval (ours)":
                def enc(c: str, idx: np.ndarray) -> np.ndarray:
                    return np.asarray(maps(c)[idx], dtype=np.float32)
            else:
                def enc(c: str, idx: np.ndarray) -> np.ndarray:
                    return gray_images(imgs(c)[idx], raw_size)
            ref = enc(db, db_idx)
            for label, c, idx in test_sets:
                groups = feature_groups if b == "Retrieval (ours)" else None
                best = fused_score_matrix(enc(c, idx), ref, groups=groups).argmax(axis=1)
                record(b, label, poses[db][db_idx][best])
        result.train_conditions[b] = list(tc)
    return result
