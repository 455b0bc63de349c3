"""Run directories: one process at a time (a lock naming its holder), and --resume of a
folder only when ganloc made it."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ganloc.cli import main
from ganloc.exceptions import RunDirError
from ganloc.pipeline.rundir import LOCK, MARKER, RunLock, check_resumable, claim_run_dir

TINY = ("--preset", "tiny", "--set", "pose.enabled=false")


def ganloc(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ganloc", *args], capture_output=True,
                          text=True, timeout=timeout)


def _tree(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"<dir>"
            for p in sorted(root.rglob("*"))}


# ---------------------------------------------------------------------------- the lock
def test_second_process_is_refused_and_a_dead_holders_lock_is_taken_over(tmp_path: Path
                                                                         ) -> None:
    """Two real ganloc processes on one run directory; then the first is killed (-9)."""
    runs = tmp_path / "runs"
    long = ("--set", "gan.overrides.n_iters=100000")
    a = subprocess.Popen([sys.executable, "-m", "ganloc", "train-gan", *TINY, *long,
                          "--runs-root", str(runs)], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        lock: Path | None = None
        while time.monotonic() < deadline and a.poll() is None:
            found = list(runs.glob(f"train-gan/*/{LOCK}"))
            if found and found[0].read_text():
                lock = found[0]
                break
            time.sleep(0.05)
        assert lock is not None, a.stderr.read() if a.poll() is not None else "no lock"
        run = lock.parent
        assert json.loads(lock.read_text())["pid"] == a.pid
        # B: the same command on A's directory, while A trains
        b = ganloc("train-gan", *TINY, *long, "--resume", str(run))
        assert a.poll() is None, "A ended before B was refused"
        lines = b.stderr.strip().splitlines()
        assert b.returncode == 2, b.stderr[-2000:]
        assert len(lines) == 1 and lines[0].startswith("ganloc: error: "), b.stderr[-2000:]
        assert f"in use by ganloc process {a.pid} on host {socket.gethostname()}" in lines[0]
        assert not list(run.glob("*.old-*"))  # B moved nothing of A's
    finally:
        a.send_signal(signal.SIGKILL)
        a.communicate()
    # A died holding the lock: its file stays, the kernel's lock is gone; C takes it over
    assert json.loads(lock.read_text())["pid"] == a.pid
    c = ganloc("train-gan", *TINY, "--set", "gan.overrides.n_iters=4", "--resume", str(run))
    assert c.returncode == 0, c.stderr[-3000:]
    assert f"taking over the lock left by ganloc process {a.pid}" in c.stderr
    assert not lock.exists()  # released at the end
    assert json.loads((run / "summary.json").read_text())["reused_stages"] == ["synth"]


def test_lock_in_process(tmp_path: Path) -> None:
    with RunLock(tmp_path):
        info = json.loads((tmp_path / LOCK).read_text())
        assert info["pid"] == os.getpid() and info["host"] == socket.gethostname()
        with RunLock(tmp_path):  # re-entrant within the process (CLI around run_pipeline)
            pass
        assert (tmp_path / LOCK).exists()
        # another open file description of the same process is the "other process" here
        child = subprocess.run(
            [sys.executable, "-c", "import sys; from ganloc.pipeline.rundir import RunLock; "
             "RunLock(sys.argv[1]).acquire()", str(tmp_path)], capture_output=True, text=True)
        assert child.returncode != 0 and "RunDirError" in child.stderr
        assert f"ganloc process {os.getpid()}" in child.stderr
    assert not (tmp_path / LOCK).exists()


# ---------------------------------------------------------------------------- --resume
def test_resume_of_a_foreign_folder_touches_nothing(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    proj = tmp_path / "myproj"
    proj.mkdir()
    (proj / "config.json").write_text('{"my":"precious"}')
    (proj / "notes.txt").write_text("mine")
    before = _tree(proj)
    for cmd in ("train-gan", "experiment", "demo"):
        rc = main([cmd, *TINY, "--resume", str(proj)])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert rc == 2, err
        assert len(err) == 1 and "is not a ganloc run directory" in err[0], err
        assert _tree(proj) == before
    from ganloc.pipeline import load_config, run_pipeline

    with pytest.raises(RunDirError, match="not a ganloc run directory"):
        run_pipeline(load_config(preset="tiny"), proj)
    assert _tree(proj) == before


def test_resume_accepts_ganloc_run_directories(tmp_path: Path) -> None:
    from ganloc.pipeline import load_config

    marked = tmp_path / "marked"
    marked.mkdir()
    claim_run_dir(marked)  # empty: claimed
    assert (marked / MARKER).is_file() and check_resumable(marked) == marked
    legacy = tmp_path / "legacy"  # a run of a version before the marker
    (legacy / "synth").mkdir(parents=True)
    (legacy / "config.json").write_text(json.dumps(load_config(preset="tiny")))
    (legacy / "synth" / "stage.json").write_text('{"hash": "x", "status": "done"}')
    assert check_resumable(legacy) == legacy and (legacy / MARKER).is_file()
    half = tmp_path / "half"  # a ganloc-looking config.json, no stage: not enough
    half.mkdir()
    (half / "config.json").write_text(json.dumps(load_config(preset="tiny")))
    with pytest.raises(RunDirError):
        check_resumable(half)
    assert not (half / MARKER).exists()


def test_interrupted_run_names_its_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import ganloc.pipeline as pipeline

    def interrupted(*a: object, **k: object) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "run_pipeline", interrupted)
    rc = main(["train-gan", *TINY, "--runs-root", str(tmp_path / "runs")])
    err = capsys.readouterr().err.strip().splitlines()
    (run,) = (tmp_path / "runs" / "train-gan").iterdir()
    assert rc == 130
    assert err[-1] == (f"ganloc: interrupted (finished stages are kept; rerun with --resume "
                       f"{run})")
    assert not (run / LOCK).exists()  # released
    # a command without a run directory does not talk of one
    import ganloc

    monkeypatch.setattr(ganloc, "score_matrix", interrupted)
    import numpy as np

    np.save(tmp_path / "q.npy", np.zeros((2, 8, 8), np.float32))
    rc = main(["match", str(tmp_path / "q.npy"), str(tmp_path / "q.npy"),
               "--out", str(tmp_path / "s.npy")])
    assert rc == 130 and capsys.readouterr().err.strip() == "ganloc: interrupted"
