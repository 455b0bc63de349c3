"""The public surface: exports, version, typing files."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import ganloc
import ganloc._core as core
import pytest


def test_all_names_exist():
    for name in ganloc.__all__:
        assert hasattr(ganloc, name), name
    assert {"score_matrix", "ssim", "__version__"} <= set(ganloc.__all__)


def test_version_comes_from_cargo():
    cargo = Path(__file__).resolve().parent.parent / "Cargo.toml"
    if cargo.is_file():
        m = re.search(r'^version = "([^"]+)"', cargo.read_text(), re.M)
        assert m and ganloc.__version__ == m.group(1).replace("-alpha", "a").replace("-beta", "b")
    assert ganloc.__version__ == core.__version__


def test_typing_files_ship():
    pkg = Path(ganloc.__file__).parent
    assert (pkg / "py.typed").is_file()
    assert (pkg / "_core.pyi").is_file()


def test_kernel_and_threads_are_reported():
    assert core.simd_kernel() in {"avx512", "avx2", "portable"}
    assert core.default_threads() >= 1


def test_core_stub_matches_the_built_extension():
    """``_core.pyi`` cannot drift from the extension: mypy's stubtest compares every name,
    signature, default and class (issue 15.4). Skipped where mypy is not installed."""
    pytest.importorskip("mypy.stubtest")
    r = subprocess.run([sys.executable, "-m", "mypy.stubtest", "ganloc._core"],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout[-6000:] + r.stderr[-2000:])
