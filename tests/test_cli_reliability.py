"""CLI reliability (issue 16.7, 16.9): atomic outputs under the exact --out name, and one-line
errors (exit 2) for every malformed input file or argument. In-process via ganloc.cli.main."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from cli_helpers import run_cli
from ganloc.models import define_G

torch.set_num_threads(1)


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, list[str]]:
    # extract's tqdm progress bar ("features: ...") is not an error line
    return run_cli(capsys, *args, ignore=("features:",))


def _one_line_error(rc: int, err: list[str], fragment: str) -> None:
    assert rc == 2, err
    assert len(err) == 1, err
    assert err[0].startswith("ganloc: error: ") and fragment in err[0], err[0]


@pytest.fixture
def maps(tmp_path: Path) -> Path:
    rng = np.random.default_rng(0)
    db = rng.random((6, 16, 16), dtype=np.float32)
    np.save(tmp_path / "db.npy", db)
    np.save(tmp_path / "q.npy", db + 0.05 * rng.random(db.shape, dtype=np.float32))
    return tmp_path


@pytest.fixture
def images_and_ckpt(tmp_path: Path) -> tuple[Path, Path]:
    torch.manual_seed(0)
    ckpt = tmp_path / "latest_net_G_A.pth"
    torch.save(define_G(ngf=4, n_blocks=1).state_dict(), ckpt)
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(imgs / f"{i:03d}.png"), rng.integers(0, 256, (32, 32, 3), np.uint8))
    return imgs, ckpt


def _extract_args(imgs: Path, ckpt: Path, out: Path) -> list[str]:
    return ["extract", "--checkpoint", str(ckpt), "--images", str(imgs), "--out", str(out),
            "--image-size", "32", "--out-size", "8", "--device", "cpu"]


# ----------------------------------------------------------------- 16.7 atomic, exact outputs
def test_match_writes_exactly_out_and_reports_it(maps: Path, capsys: Any) -> None:
    out = maps / "S"                                   # no .npy suffix
    rc, stdout, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                           "--out", str(out))
    assert rc == 0, err
    assert stdout.startswith(f"{out}: (6, 6) SSIM score matrix")
    s = np.load(out)                                   # complete, under exactly that name
    assert s.shape == (6, 6) and s.dtype == np.float32 and np.all(s.argmax(1) == np.arange(6))
    assert sorted(p.name for p in maps.iterdir()) == ["S", "db.npy", "q.npy"]  # no temp left


def test_extract_writes_exactly_out_and_reports_it(images_and_ckpt: tuple[Path, Path],
                                                   tmp_path: Path, capsys: Any) -> None:
    imgs, ckpt = images_and_ckpt
    out = tmp_path / "out" / "maps"
    out.parent.mkdir()
    rc, stdout, err = _run(capsys, *_extract_args(imgs, ckpt, out))
    assert rc == 0, err
    assert stdout.startswith(f"{out}: 3 fused conv3 maps of (8, 8)")
    assert np.load(out).shape == (3, 8, 8)
    assert [p.name for p in out.parent.iterdir()] == ["maps"]


def _half_then_fail(monkeypatch: pytest.MonkeyPatch, exc: BaseException) -> None:
    real = np.save

    def broken(file: Any, arr: Any, *a: Any, **kw: Any) -> None:
        import io

        buf = io.BytesIO()
        real(buf, arr, *a, **kw)
        file.write(buf.getvalue()[: len(buf.getvalue()) // 2])  # half the bytes, then die
        raise exc

    monkeypatch.setattr(np, "save", broken)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()])
def test_interrupted_match_write_leaves_no_file(maps: Path, capsys: Any,
                                                monkeypatch: pytest.MonkeyPatch,
                                                exc: BaseException) -> None:
    _half_then_fail(monkeypatch, exc)
    rc, _, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                      "--out", str(maps / "S.npy"))
    assert rc == (2 if isinstance(exc, OSError) else 130), err
    assert sorted(p.name for p in maps.iterdir()) == ["db.npy", "q.npy"]


def test_interrupted_write_keeps_the_previous_file(maps: Path, capsys: Any,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    old = np.arange(4.0, dtype=np.float32)
    np.save(maps / "S.npy", old)
    _half_then_fail(monkeypatch, OSError(28, "No space left on device"))
    rc, _, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                      "--out", str(maps / "S.npy"))
    _one_line_error(rc, err, "No space left on device")
    monkeypatch.undo()
    assert np.array_equal(np.load(maps / "S.npy"), old)
    assert sorted(p.name for p in maps.iterdir()) == ["S.npy", "db.npy", "q.npy"]


def test_interrupted_extract_write_leaves_no_file(images_and_ckpt: tuple[Path, Path],
                                                  tmp_path: Path, capsys: Any,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    imgs, ckpt = images_and_ckpt
    outdir = tmp_path / "o"
    outdir.mkdir()
    _half_then_fail(monkeypatch, OSError(28, "No space left on device"))
    rc, _, err = _run(capsys, *_extract_args(imgs, ckpt, outdir / "maps.npy"))
    _one_line_error(rc, err, "No space left on device")
    assert list(outdir.iterdir()) == []


@pytest.mark.parametrize(("out", "fragment"), [("missing_dir/S.npy", "--out: folder not found"),
                                               (".", "is a directory")])
def test_unwritable_out_fails_before_work(maps: Path, capsys: Any, out: str,
                                          fragment: str) -> None:
    rc, _, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                      "--out", str(maps / out))
    _one_line_error(rc, err, fragment)


# ----------------------------------------------------------------- 16.9 one-line errors
def _bad_file(path: Path, kind: str) -> None:
    rng = np.random.default_rng(1)
    a = rng.random((6, 16, 16))
    if kind == "int32":
        np.save(path, (a * 100).astype(np.int32))
    elif kind == "float16":
        np.save(path, a.astype(np.float16))
    elif kind == "complex":
        np.save(path, a.astype(np.complex64))
    elif kind == "1-D":
        np.save(path, a.ravel().astype(np.float32))
    elif kind == "4-D":
        np.save(path, a[None].astype(np.float32))
    elif kind == "zero-byte":
        path.write_bytes(b"")
    elif kind == "npz":
        with open(path, "wb") as f:
            np.savez(f, maps=a.astype(np.float32))
    elif kind == "truncated":
        np.save(path, a.astype(np.float32))
        path.write_bytes(path.read_bytes()[:300])
    elif kind == "int":
        np.save(path, (a[0] * 10).astype(np.int64))
    elif kind == "bool":
        np.save(path, a[0] > 0.5)
    else:
        raise AssertionError(kind)


#: Files that are no float array, whatever their shape, and the one-line error's words: the
#: same for every command (one loader, ganloc.utils.files.load_npy, reads them all).
_NOT_FLOAT_NPY = [
    ("int32", "holds int32 values; expected float32 or float64"),
    ("int", "holds int64 values; expected float32 or float64"),
    ("bool", "holds bool values"),
    ("float16", "holds float16 values"),
    ("complex", "holds complex64 values"),
    ("zero-byte", "is empty (0 bytes)"),
    ("npz", "is a .npz archive"),
    ("truncated", "is not a readable NumPy .npy file"),
]


@pytest.mark.parametrize(("kind", "fragment"), [
    *_NOT_FLOAT_NPY,
    ("1-D", "has shape (1536,); expected ("),
    ("4-D", "has shape (1, 6, 16, 16); expected ("),
])
def test_match_bad_inputs_are_one_line(maps: Path, capsys: Any, kind: str,
                                       fragment: str) -> None:
    bad = maps / "bad.npy"
    _bad_file(bad, kind)
    for args in ([str(bad), str(maps / "db.npy")], [str(maps / "q.npy"), str(bad)]):
        rc, _, err = _run(capsys, "match", *args, "--out", str(maps / "S.npy"))
        _one_line_error(rc, err, fragment)
        assert ("queries: " if args[0] == str(bad) else "database: ") in err[0]
        assert "bad.npy" in err[0]
    assert not (maps / "S.npy").exists()


@pytest.mark.parametrize(("value", "fragment"), [
    ("1e23", "argument --threads: invalid int value: '1e23'"),
    ("0", "threads: must be an integer in 1..="),
    (str(10**23), "threads: must be an integer in 1..="),
])
def test_match_bad_threads_are_one_line(maps: Path, capsys: Any, value: str,
                                        fragment: str) -> None:
    rc, _, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                      "--out", str(maps / "S.npy"), "--threads", value)
    _one_line_error(rc, err, fragment)
    assert not (maps / "S.npy").exists()


def test_type_error_from_the_core_is_one_line(maps: Path, capsys: Any,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import ganloc

    def raises(*a: Any, **kw: Any) -> None:
        raise TypeError("q: expected a 2-D or 3-D array")

    monkeypatch.setattr(ganloc, "score_matrix", raises)
    rc, _, err = _run(capsys, "match", str(maps / "q.npy"), str(maps / "db.npy"),
                      "--out", str(maps / "S.npy"))
    _one_line_error(rc, err, "q: expected a 2-D or 3-D array")


def test_match_through_dask_without_dask_is_one_line(maps: Path) -> None:
    args = ["match", str(maps / "q.npy"), str(maps / "db.npy"), "--out", str(maps / "b.npz"),
            "--top-k", "2"]
    code = ("import sys\nsys.modules['dask'] = None\nfrom ganloc.cli import main\n"
            f"sys.exit(main({args!r}))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2, r.stderr
    assert [ln for ln in r.stderr.splitlines() if ln.strip()] == [
        'ganloc: error: --scheduler / --out .zarr / --top-k / --block need Dask: pip install '
        '"ganloc[distributed]" (import of dask halted; None in sys.modules)']
    assert not (maps / "b.npz").exists()


@pytest.fixture
def scores(tmp_path: Path) -> Path:
    rng = np.random.default_rng(2)
    s = rng.random((8, 8)) + 2.0 * np.eye(8)
    np.save(tmp_path / "s.npy", s)
    return tmp_path


@pytest.mark.parametrize(("kind", "fragment"), [
    *_NOT_FLOAT_NPY,
    ("1-D", "expected a (Q, D) score matrix"),
])
def test_evaluate_bad_inputs_are_one_line(scores: Path, capsys: Any, kind: str,
                                          fragment: str) -> None:
    bad = scores / "bad.npy"
    _bad_file(bad, kind)
    rc, _, err = _run(capsys, "evaluate", str(bad))
    _one_line_error(rc, err, fragment)
    assert err[0].startswith(f"ganloc: error: scores: {bad}")


def test_evaluate_big_endian_and_huge_tolerance(scores: Path, capsys: Any) -> None:
    s = np.load(scores / "s.npy")
    np.save(scores / "be.npy", s.astype(">f8"))
    rc, native, err = _run(capsys, "evaluate", str(scores / "s.npy"), "--tolerance", "1")
    assert rc == 0, err
    rc, big, err = _run(capsys, "evaluate", str(scores / "be.npy"), "--tolerance", "1")
    assert rc == 0, err
    assert big == native and "max F1" in big
    # a tolerance beyond the matrix matches every pair: the same as tolerance = D
    rc, huge, err = _run(capsys, "evaluate", str(scores / "s.npy"), "--tolerance", str(2**63))
    assert rc == 0, err
    rc, whole, _ = _run(capsys, "evaluate", str(scores / "s.npy"), "--tolerance", "8")
    assert huge.splitlines()[1:] == whole.splitlines()[1:]
    assert f"±{2**63} frames" in huge
    rc, _, err = _run(capsys, "evaluate", str(scores / "s.npy"), "--tolerance", "-1")
    _one_line_error(rc, err, "tolerance: must be >= 0")


@pytest.mark.parametrize(("option", "value"), [("--image-size", "100000"),
                                               ("--out-size", "100000"),
                                               ("--image-size", "0")])
def test_extract_huge_sizes_are_one_line(images_and_ckpt: tuple[Path, Path], tmp_path: Path,
                                         capsys: Any, option: str, value: str) -> None:
    imgs, ckpt = images_and_ckpt
    args = _extract_args(imgs, ckpt, tmp_path / "m.npy")
    args[args.index(option) + 1] = value
    rc, _, err = _run(capsys, *args)
    _one_line_error(rc, err, f"{option}: must be in 1..=4096 pixels, got {value}")
    assert not (tmp_path / "m.npy").exists()


def test_argparse_errors_are_one_line(capsys: Any) -> None:
    rc, _, err = _run(capsys, "match")
    _one_line_error(rc, err, "the following arguments are required")
    assert "ganloc match --help" in err[0]
