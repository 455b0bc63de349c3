"""The public surface: exports, version, typing files."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import ganloc
import ganloc._core as core
import numpy as np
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


def test_core_results_are_named_objects():
    """Issue 15.4: the core's results are classes with named fields, not 7-tuples that every
    caller unpacks by position."""
    s = np.random.default_rng(0).random((6, 8))
    scan = core.pr_scan_rows(s, None)
    assert isinstance(scan, core.RowScan)
    assert np.array_equal(scan.best_index, s.argmax(axis=1))
    gt = core.GroundTruth(6, 8, np.arange(7, dtype=np.int64), np.arange(6, dtype=np.int64),
                          np.zeros(7, np.int64), np.zeros(0, np.int64))
    with pytest.raises(TypeError):  # ground truth crosses as its class, not a 6-tuple
        core.pr_multi_curve(s, (6, 8, *([np.zeros(7, np.int64)] * 4)))
    multi = core.pr_multi_curve(s, gt, binned=16)
    assert isinstance(multi, core.Curve) and multi.max_recall_gap is not None
    assert multi.precision.shape == multi.recall.shape == (len(multi.thresholds) + 1,)
    single = core.pr_matches_curve(scan.best_index, scan.best_score, gt)
    assert single.outcome is not None and single.outcome.shape == (6,)
    r = core.seqslam_search(s.astype(np.float32), ds=2, velocities=[1.0])
    assert isinstance(r, core.SeqSearch) and r.best_index.shape == r.ratio.shape == (6,)
    f = core.flow_match(s.astype(np.float32), fan_out=2, hidden_cost=10.0)
    assert isinstance(f, core.FlowMatch) and f.index.shape == (6,) and f.total_cost > 0
    with pytest.raises(AttributeError):
        f.total_cost = 0.0  # frozen


def test_pr_core_modules_form_no_cycle():
    """Issue 15.3: ``pr/fused.rs`` and ``pr/sweep.rs`` used each other; the shared curve types
    live in ``pr/curve.rs`` now. The ``use super::…`` graph of the pr modules must be acyclic."""
    src = Path(__file__).resolve().parent.parent / "rust" / "src" / "pr"
    if not src.is_dir():
        pytest.skip("Rust sources not present")
    deps = {p.stem: set(re.findall(r"^use super::(\w+)", p.read_text(), re.M)) - {p.stem}
            for p in src.glob("*.rs")}
    state: dict[str, int] = {}

    def visit(m: str, path: list[str]) -> None:
        if state.get(m) == 1:
            raise AssertionError(f"module cycle: {' -> '.join(path + [m])}")
        if state.get(m) == 2:
            return
        state[m] = 1
        for d in sorted(deps.get(m, ())):
            visit(d, path + [m])
        state[m] = 2

    for m in sorted(deps):
        visit(m, [])
    assert "curve" in deps["fused"] and "sweep" not in deps["fused"]
