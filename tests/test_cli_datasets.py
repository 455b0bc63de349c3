"""The shipped paper configurations run end to end on small datasets in the real layouts.

A tiny synthetic route is written in the Virtual KITTI 1.3.1 layout (RGB frames per
variation, world-to-camera extrinsics), then ``ganloc experiment --config
configs/vkitti-paper.toml --preset tiny`` runs the whole protocol on it.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from ganloc.data import generate_synthetic_route
from ganloc.geometry import invert_se3, matrix_from_pose

CONFIGS = Path(__file__).resolve().parent.parent / "configs"
# synthetic condition -> VKITTI variation
RENAME = {"summer": "morning", "fall": "overcast", "rain": "rain", "winter": "fog",
          "spring": "sunset"}


def _write_vkitti_v1(route, root: Path) -> None:
    for cond, var in RENAME.items():
        d = root / "vkitti_1.3.1_rgb" / "0006" / var
        d.mkdir(parents=True)
        for i in range(route.n_images(cond)):
            cv2.imwrite(str(d / f"{i:05d}.png"), route.load_image(cond, i)[:, :, ::-1])
        ext = root / "vkitti_1.3.1_extrinsicsgt"
        ext.mkdir(exist_ok=True)
        lines = ["frame r1,1 r1,2 r1,3 t1 r2,1 r2,2 r2,3 t2 r3,1 r3,2 r3,3 t3 0 0 0 1"]
        for i, pose in enumerate(route.poses(cond)):
            w2c = invert_se3(matrix_from_pose(pose))
            lines.append(" ".join([str(i)] + [repr(float(v)) for v in w2c.ravel()]))
        (ext / f"0006_{var}.txt").write_text("\n".join(lines) + "\n")


@pytest.mark.skipif(not (CONFIGS / "vkitti-paper.toml").is_file(), reason="configs/ not found")
def test_vkitti_paper_config_end_to_end(tmp_path):
    route = generate_synthetic_route(tmp_path / "syn", n_frames=20, size=64,
                                     conditions=list(RENAME), seed=3, progress=False)
    root = tmp_path / "vkitti"
    _write_vkitti_v1(route, root)
    r = subprocess.run(
        [sys.executable, "-m", "ganloc", "experiment", "--config",
         str(CONFIGS / "vkitti-paper.toml"), "--preset", "tiny",
         "--set", f'data.root="{root}"', "--runs-root", str(tmp_path / "runs")],
        capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    run_dir = Path(r.stdout.strip().splitlines()[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    pairs = {(p["database"], p["query"]) for p in summary["place_recognition"]["pairs"]}
    assert pairs == {("overcast", "morning"), ("rain", "morning"), ("overcast", "rain")}
    pose = summary["pose"]
    assert set(pose["errors"]) == {"morning", "overcast (held-out frames)"}
    assert pose["train_conditions"]["PoseNet"] == ["overcast"]
    assert pose["train_conditions"]["PoseNet++"] == ["overcast", "rain", "fog", "sunset"]
    for errs in pose["errors"]["morning"].values():
        assert np.isfinite(list(errs.values())).all()
    assert "Dataset" in (run_dir / "report.md").read_text()
