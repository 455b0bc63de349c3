"""Shared fixtures: the real Nordland frames (skipped cleanly when absent), RNGs, CLI runs."""

from __future__ import annotations

import os
import subprocess
import sys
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


def ganloc(*args: str, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """``python -m ganloc ARGS`` in a subprocess, its output captured as text."""
    return subprocess.run([sys.executable, "-m", "ganloc", *args], capture_output=True,
                          text=True, timeout=timeout)


def last_dir(r: subprocess.CompletedProcess[str]) -> Path:
    """The run directory a ``ganloc`` pipeline command printed last (it must have succeeded)."""
    assert r.returncode == 0, r.stderr[-3000:]
    return Path(r.stdout.strip().splitlines()[-1])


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


@pytest.fixture(scope="module")
def tiny_features():
    """A 1-block random generator with a 16 x 16 channel-sum read-out (for map tests)."""
    import torch
    from ganloc.localization import FusedFeatures, Readout
    from ganloc.models import define_G

    torch.manual_seed(0)
    gen = define_G(ngf=4, n_blocks=1)
    return FusedFeatures(gen, Readout(layers=("conv2",), image_size=32, out_size=16),
                         generator_sha256="a" * 64, source="test", device="cpu")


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
