"""VPR-Bench ground truth is read without unpickling (issue 16.3): a malicious file never runs."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from ganloc.data import DatasetError, load_route, load_vprbench_nordland


def _dataset(root: Path, n_ref: int = 10, n_query: int = 4) -> Path:
    for sub, n in (("ref", n_ref), ("query", n_query)):
        (root / sub).mkdir(parents=True, exist_ok=True)
        for i in range(n):
            cv2.imwrite(str(root / sub / f"{i:07d}.jpg"), np.full((32, 64, 3), 20 * i, np.uint8))
    return root


class _System:
    """Unpickles to ``os.system(cmd)``."""

    def __init__(self, cmd: str) -> None:
        self.cmd = cmd

    def __reduce__(self) -> Any:
        return (os.system, (self.cmd,))


class _Mkdir:
    """Unpickles to ``os.mkdir(path)``."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)

    def __reduce__(self) -> Any:
        return (os.mkdir, (self.path,))


def _evil_gt(path: Path, marker: Path, how: str) -> None:
    gt = np.empty(4, dtype=object)
    for k in range(4):
        gt[k] = [k]
    gt[2] = _System(f"mkdir '{marker}'") if how == "system" else _Mkdir(marker)
    np.save(path, gt, allow_pickle=True)
    # the file is live: NumPy's own loader runs it
    np.load(path, allow_pickle=True)
    assert marker.is_dir()
    marker.rmdir()


@pytest.mark.parametrize("how", ["system", "mkdir"])
def test_malicious_gt_does_not_run_api(tmp_path: Path, how: str) -> None:
    root = _dataset(tmp_path / "ds")
    marker = tmp_path / "MARKER"
    _evil_gt(root / "evil_gt.npy", marker, how)  # picked up by the *gt*.npy search
    with pytest.raises(DatasetError, match=r"evil_gt.npy: cannot be read safely: refusing"):
        load_route("vprbench-nordland", root)
    with pytest.raises(DatasetError, match="refusing"):
        load_vprbench_nordland(root, gt=root / "evil_gt.npy")
    assert not marker.exists()


def test_malicious_gt_does_not_run_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    from ganloc.cli import main

    root = _dataset(tmp_path / "ds")
    marker = tmp_path / "MARKER"
    _evil_gt(root / "Nordland_gt.npy", marker, "system")
    rc = main(["experiment", "--set", 'data.kind="vprbench-nordland"',
               "--set", f'data.root="{root}"', "--runs-root", str(tmp_path / "runs")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("ganloc: error: ground truth ")
    assert "refusing" in err[0] and "Nordland_gt.npy" in err[0]
    assert not marker.exists()
    assert not (tmp_path / "runs").exists()


def _npy_with_pickle(obj: Any, protocol: int, shape: tuple[int, ...]) -> bytes:
    b = io.BytesIO()
    np.lib.format.write_array_header_1_0(b, {"descr": "|O", "fortran_order": False,
                                             "shape": shape})
    pickle.dump(obj, b, protocol=protocol)
    return b.getvalue()


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_vprbench_layouts_parse_without_pickle(tmp_path: Path, protocol: int) -> None:
    root = _dataset(tmp_path / "ds")
    # VPR-Bench's [k, [positives]] rows, NumPy arrays and scalars as entries
    gt = np.empty((4, 2), dtype=object)
    for k, pos in enumerate([[0, 1], np.array([2, 3]), [np.int64(4)], []]):
        gt[k, 0], gt[k, 1] = k, pos
    (root / "Nordland_gt.npy").write_bytes(_npy_with_pickle(gt, protocol, (4, 2)))
    names = np.array([f"ref/{i:07d}.jpg" for i in range(10)], dtype=object)
    (root / "Nordland_dbImages.npy").write_bytes(_npy_with_pickle(names, protocol, (10,)))
    r = load_vprbench_nordland(root)
    assert [x.tolist() for x in r.ground_truth("summer", "winter")] == [[0, 1], [2, 3], [4], []]
    assert [p.name for p in r.images["winter"]] == [f"{i:07d}.jpg" for i in range(10)]


def test_plain_integer_gt_and_bad_entries(tmp_path: Path) -> None:
    root = _dataset(tmp_path / "ds")
    np.save(root / "Nordland_gt.npy", np.array([[0, 1], [1, 2], [2, 3], [3, 4]]))
    r = load_vprbench_nordland(root)
    assert [x.tolist() for x in r.ground_truth("summer", "winter")] == \
        [[0, 1], [1, 2], [2, 3], [3, 4]]
    gt = np.empty(4, dtype=object)
    gt[:] = [[0], [1.5], [2], [3]]          # 1.5 would have been truncated to 1
    np.save(root / "Nordland_gt.npy", gt, allow_pickle=True)
    with pytest.raises(DatasetError, match="entry 1: not a list of integer indices"):
        load_vprbench_nordland(root)
    gt[:] = [[0], [1], ["2"], [3]]
    np.save(root / "Nordland_gt.npy", gt, allow_pickle=True)
    with pytest.raises(DatasetError, match="entry 2: not a list of integer indices"):
        load_vprbench_nordland(root)


def test_several_gt_candidates_are_an_error(tmp_path: Path) -> None:
    root = _dataset(tmp_path / "ds")
    for name in ("a_gt.npy", "b_gt.npy"):
        np.save(root / name, np.arange(4)[:, None])
    with pytest.raises(DatasetError, match="several candidates.*a_gt.npy, b_gt.npy.*gt="):
        load_vprbench_nordland(root)
    assert load_vprbench_nordland(root, gt=root / "b_gt.npy").gt_mode == "explicit"


def test_hostile_streams_are_errors(tmp_path: Path) -> None:
    from ganloc.data._safe_npy import read_npy

    p = tmp_path / "x_gt.npy"
    lst: list[Any] = [1]
    for _ in range(60):                      # 2**60 items through memo references
        lst = [lst, lst]
    loop: list[Any] = [1]
    loop.append(loop)
    for obj, msg in ((lst, "expands to far more"), (loop, "levels deep")):
        arr = np.empty(1, dtype=object)
        arr[0] = obj
        np.save(p, arr, allow_pickle=True)
        with pytest.raises(DatasetError, match=msg):
            read_npy(p)
    good = np.empty(2, dtype=object)
    good[:] = [[1, 2], [3]]
    np.save(p, good, allow_pickle=True)
    data = p.read_bytes()
    for cut in (0, 8, 60, len(data) - 1):
        p.write_bytes(data[:cut])
        with pytest.raises(DatasetError, match="x_gt.npy"):
            read_npy(p)
    rng = np.random.default_rng(0)
    for _ in range(300):                     # random corruption: an error or some value
        b = bytearray(data)
        for i in rng.integers(128, len(b), 3):
            b[i] = int(rng.integers(256))
        p.write_bytes(bytes(b))
        try:
            read_npy(p)
        except DatasetError:
            pass
