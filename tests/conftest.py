"""Shared fixtures: the real Nordland frames (skipped cleanly when absent) and RNGs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

_HERE = Path(__file__).resolve().parent
#: The real 64 x 32 Nordland frames (``summer/``, ``winter/``): ``GANLOC_NORDLAND_64X32``, else
#: the development checkout's sibling data folder (a test-only fallback; the tests that need
#: the frames skip when neither exists).
NORDLAND_64X32 = Path(
    os.environ.get("GANLOC_NORDLAND_64X32",
                   _HERE.parent.parent / "shared" / "data" / "nordland-64x32")
)


@pytest.fixture
def rng() -> np.random.Generator:
    """A seeded NumPy generator."""
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def nordland_root() -> Path:
    """Root of the 64x32 Nordland frames (``summer/``, ``winter/``); skips when absent."""
    if not (NORDLAND_64X32 / "summer").is_dir() or not (NORDLAND_64X32 / "winter").is_dir():
        pytest.skip(f"Nordland frames not found at {NORDLAND_64X32}")
    return NORDLAND_64X32


def load_nordland(root: Path, season: str, names: list[str]) -> np.ndarray:
    """Load frames ``names`` of ``season`` as a (N, 32, 64) float32 array in [0, 1]."""
    import cv2

    out = []
    for name in names:
        img = cv2.imread(str(root / season / name), cv2.IMREAD_GRAYSCALE)
        assert img is not None, f"cannot read {root / season / name}"
        out.append(img.astype(np.float32) / 255.0)
    return np.stack(out)


def plateau_maps(n: int, levels: tuple[float, ...], noise: float, seed: int) -> np.ndarray:
    """(n, 64, 64) float64 maps of random rectangular plateaus at ``levels`` plus Gaussian
    noise of std ``noise``: flat regions far from the map's mean (issue 16.12)."""
    r = np.random.default_rng(seed)
    rows, cols = np.arange(64)[:, None] // 16, np.arange(64)[None, :] // 21
    maps = [np.asarray(levels)[r.integers(0, len(levels), (4, 4))][rows, cols] for _ in range(n)]
    return np.stack(maps) + noise * r.standard_normal((n, 64, 64))


def sigint_latency(call: Callable[[], object], delay: float) -> float:
    """Seconds from a SIGINT sent ``delay`` s into ``call()`` to its return; the call must
    raise KeyboardInterrupt (a handler raises it only while the call runs, never outside,
    which would abort the session). POSIX only."""
    import signal
    import threading
    import time

    in_call = threading.Event()
    sent: list[float] = []

    def handler(signum: int, frame: object) -> None:
        if in_call.is_set():
            raise KeyboardInterrupt

    def send() -> None:
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGINT)

    old = signal.signal(signal.SIGINT, handler)
    timer = threading.Timer(delay, send)
    try:
        in_call.set()
        timer.start()
        with pytest.raises(KeyboardInterrupt):
            call()
        returned = time.perf_counter()
    finally:
        in_call.clear()
        timer.cancel()
        timer.join()
        signal.signal(signal.SIGINT, old)
    assert sent, "the timer did not fire"
    return returned - sent[0]
