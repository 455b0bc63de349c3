"""ganloc.utils.files: every write appears complete or not at all, even when killed."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from ganloc.utils.files import (
    atomic_directory,
    atomic_file,
    atomic_json,
    atomic_npy,
    atomic_path,
    atomic_text,
)


def test_writers_round_trip_and_leave_no_temporary_file(tmp_path):
    atomic_json(tmp_path / "a.json", {"x": [1, 2]}, indent=1)
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": [1, 2]}
    atomic_npy(tmp_path / "b.npy", np.arange(6).reshape(2, 3))
    np.testing.assert_array_equal(np.load(tmp_path / "b.npy"), np.arange(6).reshape(2, 3))
    atomic_npy(tmp_path / "c", np.ones(2))       # exactly the name given, no .npy appended
    assert (tmp_path / "c").is_file() and not (tmp_path / "c.npy").exists()
    atomic_text(tmp_path / "d.txt", "é\n")
    assert (tmp_path / "d.txt").read_text(encoding="utf-8") == "é\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "b.npy", "c", "d.txt"]


def test_a_failing_write_keeps_the_old_file(tmp_path):
    atomic_text(tmp_path / "f", "old")
    with pytest.raises(RuntimeError):
        with atomic_file(tmp_path / "f") as f:
            f.write(b"new, half")
            raise RuntimeError("stop")
    assert (tmp_path / "f").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f"]
    with pytest.raises(RuntimeError):
        with atomic_directory(tmp_path / "d") as d:
            (d / "x").write_text("1")
            raise RuntimeError("stop")
    assert not (tmp_path / "d").exists() and [p.name for p in tmp_path.iterdir()] == ["f"]


def test_atomic_path_for_a_memmap_and_its_failure(tmp_path):
    ref = np.arange(12, dtype=np.float32).reshape(3, 4)
    with atomic_path(tmp_path / "m.npy") as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith(".m.npy.") and tmp.is_file()
        m = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float32, shape=(3, 4))
        m[:] = ref
        m.flush()
        del m
        assert not (tmp_path / "m.npy").exists()          # only once the block has ended
    np.testing.assert_array_equal(np.load(tmp_path / "m.npy"), ref)
    with pytest.raises(RuntimeError):
        with atomic_path(tmp_path / "m.npy") as tmp:
            tmp.write_bytes(b"half")
            raise RuntimeError("stop")
    np.testing.assert_array_equal(np.load(tmp_path / "m.npy"), ref)   # the old file kept
    assert [p.name for p in tmp_path.iterdir()] == ["m.npy"]


_WRITER = textwrap.dedent("""
    import sys, time
    from ganloc.utils.files import atomic_file, atomic_text
    dest = sys.argv[1]
    atomic_text(dest, "old, complete")
    with atomic_file(dest) as f:
        for i in range(10_000):
            f.write(b"n" * (1 << 20))
            f.flush()
            if i == 2:
                print("writing", flush=True)
            time.sleep(0.01)
""")


@pytest.mark.skipif(sys.platform == "win32", reason="SIGKILL")
def test_a_writer_killed_mid_write_leaves_the_old_file(tmp_path):
    dest = tmp_path / "state.json"
    proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(dest)], stdout=subprocess.PIPE,
                            text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "writing"
        temps = [p for p in tmp_path.iterdir() if p.name != "state.json"]
        assert temps and temps[0].stat().st_size >= 3 << 20   # the new file was being written
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        if proc.stdout is not None:
            proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    assert dest.read_text() == "old, complete"       # never a partial file under the name
    assert all(p.name.startswith(".state.json.") and p.name.endswith(".tmp")
               for p in tmp_path.iterdir() if p != dest)
