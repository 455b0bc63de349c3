"""A ``torch.utils.data.Dataset`` view of a :class:`~ganloc.data.base.Route`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import torch
from torch.utils.data import Dataset

from ganloc.data.images import Size, resize_image, size_hw
from ganloc.exceptions import GanlocValueError

if TYPE_CHECKING:  # pragma: no cover
    from ganloc.data.base import Route

__all__ = ["TorchRouteDataset"]


class TorchRouteDataset(Dataset):  # type: ignore[type-arg]
    """Images of some conditions of a route, concatenated in condition order.

    Item ``k`` is a dict:

    * ``"image"``: float32 tensor ``(3, H, W)`` (``(1, H, W)`` with ``gray``) scaled linearly
      from [0, 255] to ``value_range`` (``(-1, 1)`` for CycleGAN's tanh generators), or
      whatever ``transform`` returns when given (it receives the ``(H, W, 3)`` uint8 RGB array
      after resizing);
    * ``"condition"``: int label, the condition's position in :attr:`conditions`;
    * ``"index"``: int image index within its condition;
    * ``"pose"``: float32 tensor ``(7,)`` ``[x, y, z, qw, qx, qy, qz]`` (only when the route
      has poses).

    Args:
        route: The route.
        conditions: Conditions to include (default all, in route order).
        size: Resize to this (int or ``(height, width)``).
        transform: Optional callable applied instead of the default tensor conversion.
        value_range: Output range of the default conversion.
        gray: Single-channel luminance images.
    """

    def __init__(self, route: Route, conditions: Sequence[str] | None = None, *,
                 size: Size = None, transform: Callable[[np.ndarray], Any] | None = None,
                 value_range: tuple[float, float] = (0.0, 1.0), gray: bool = False) -> None:
        if isinstance(conditions, str):
            conditions = [conditions]
        self.route = route
        self.conditions: tuple[str, ...] = tuple(conditions or route.conditions)
        if not self.conditions:
            raise GanlocValueError("conditions: at least one condition is needed")
        for c in self.conditions:
            route.n_images(c)  # validates the name
        self.size = size_hw(size)
        self.transform = transform
        lo, hi = (float(v) for v in value_range)
        if not hi > lo:
            raise GanlocValueError(f"value_range: need low < high, got {value_range}")
        self.value_range = (lo, hi)
        self.gray = gray
        counts = [route.n_images(c) for c in self.conditions]
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def indices_of(self, condition: str) -> range:
        """Dataset indices of ``condition``'s images (for balanced per-condition sampling)."""
        k = self.conditions.index(condition) if condition in self.conditions else -1
        if k < 0:
            raise GanlocValueError(f"condition: {condition!r} not in {list(self.conditions)}")
        return range(int(self._offsets[k]), int(self._offsets[k + 1]))

    def locate(self, k: int) -> tuple[str, int]:
        """``(condition, image index)`` of dataset item ``k``."""
        if not 0 <= k < len(self):
            raise IndexError(f"index {k} out of range for {len(self)} items")
        c = int(np.searchsorted(self._offsets, k, side="right") - 1)
        return self.conditions[c], int(k - self._offsets[c])

    def __getitem__(self, k: int) -> dict[str, Any]:
        if k < 0:
            k += len(self)
        cond, i = self.locate(int(k))
        img = self.route.load_image(cond, i)
        if self.size is not None:
            img = resize_image(img, self.size)
        if self.transform is not None:
            x = self.transform(img)
        else:
            arr = img.astype(np.float32)
            if self.gray:
                arr = (arr @ np.array([0.299, 0.587, 0.114], dtype=np.float32))[..., None]
            lo, hi = self.value_range
            arr = arr * ((hi - lo) / 255.0) + lo
            x = torch.from_numpy(np.ascontiguousarray(arr.transpose(2, 0, 1)))
        item: dict[str, Any] = {"image": x, "condition": self.route.condition_index(cond),
                                "index": i}
        if self.route.has_poses:
            item["pose"] = torch.from_numpy(self.route.poses(cond)[i].astype(np.float32))
        return item
