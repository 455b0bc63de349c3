"""``ganloc map build`` + ``ganloc localize`` + ``ganloc eval-pose`` on a tiny synthetic route."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from ganloc.cli import main


@pytest.fixture(scope="module")
def synth_route(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from ganloc.data import generate_synthetic_route

    root = tmp_path_factory.mktemp("cli") / "route"
    generate_synthetic_route(root, n_frames=16, size=96, conditions=["summer", "rain"],
                             seed=3, workers=1, progress=False)
    return root


@pytest.fixture(scope="module")
def built_map(synth_route: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("maps") / "summer.map"
    assert main(["map", "build", str(synth_route), "--condition", "summer", "--out",
                 str(out)]) == 0
    return out


def test_build_localize_eval_round_trip(built_map, synth_route, tmp_path, capsys):
    from ganloc.data.folder import read_poses_csv
    from ganloc.evaluation.pose import evaluate_poses
    from ganloc.localization import CSV_HEADER, Map

    m = Map.load(built_map)
    assert len(m) == 16 and m.has_depth and m.has_keypoints
    assert m.manifest["features"]["source"] == "bundled"
    out = tmp_path / "poses.csv"
    # a 96 x 96 route has fewer keypoints than the default's 30 inliers need: 12 here
    assert main(["localize", str(built_map), str(synth_route / "rain"), "--out", str(out),
                 "--top-k", "3", "--set", "localize.min_inliers=12"]) == 0
    lines = out.read_text().splitlines()
    assert tuple(lines[0].split(",")) == CSV_HEADER
    assert len(lines) == 17
    pred = read_poses_csv(out)
    gt = read_poses_csv(synth_route / "rain" / "poses.csv")
    assert set(pred) == set(gt)
    names = sorted(gt)
    err = evaluate_poses(np.stack([pred[n] for n in names]), np.stack([gt[n] for n in names]))
    # a 16-frame, 96 x 96 route: not the benchmark, but PnP must beat the spacing (2 m)
    assert err.median_translation < 1.0
    rows = [ln.split(",") for ln in lines[1:]]
    assert {r[10] for r in rows} <= {"pnp", "interpolated", "retrieval"}
    assert any(r[10] == "pnp" and int(r[11]) >= 12 for r in rows)
    capsys.readouterr()
    assert main(["eval-pose", str(out), str(synth_route / "rain" / "poses.csv")]) == 0
    assert "median" in capsys.readouterr().out
    # stream mode over the same folder: one row per frame, causal
    out2 = tmp_path / "stream.csv"
    assert main(["localize", str(built_map), str(synth_route / "rain"), "--out", str(out2),
                 "--stream", "--set", "localize.stream.ds=4"]) == 0
    assert len(out2.read_text().splitlines()) == 17


def _err(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("ganloc: error: "), err
    assert "Traceback" not in "\n".join(err)
    return err[-1]


def test_bad_inputs_are_one_line_errors_and_write_nothing(built_map, synth_route, tmp_path,
                                                          capsys):
    out = tmp_path / "p.csv"
    # corrupted map file
    bad = tmp_path / "bad.map"
    shutil.copytree(built_map, bad)
    f = bad / "kp_xyz.npy"
    b = bytearray(f.read_bytes())
    b[-3] ^= 0x55
    f.write_bytes(bytes(b))
    capsys.readouterr()
    assert main(["localize", str(bad), str(synth_route / "rain"), "--out", str(out)]) == 2
    assert "kp_xyz.npy is corrupted" in _err(capsys)
    # truncated
    f.write_bytes(f.read_bytes()[:100])
    assert main(["localize", str(bad), str(synth_route / "rain"), "--out", str(out)]) == 2
    assert "truncated" in _err(capsys)
    # a map of another format version
    other = tmp_path / "v2.map"
    shutil.copytree(built_map, other)
    man = json.loads((other / "manifest.json").read_text())
    man["version"] = 99
    (other / "manifest.json").write_text(json.dumps(man))
    assert main(["localize", str(other), str(synth_route / "rain"), "--out", str(out)]) == 2
    assert "format version 99" in _err(capsys)
    # built with another generator than the one it names
    foreign = tmp_path / "foreign.map"
    shutil.copytree(built_map, foreign)
    man = json.loads((foreign / "manifest.json").read_text())
    man["features"]["generator_sha256"] = "0" * 64
    (foreign / "manifest.json").write_text(json.dumps(man))
    assert main(["localize", str(foreign), str(synth_route / "rain"), "--out", str(out)]) == 2
    assert "another generator" in _err(capsys)
    # query images of another size, another channel count, an empty folder
    small = tmp_path / "small"
    small.mkdir()
    cv2.imwrite(str(small / "a.png"), np.zeros((40, 50, 3), np.uint8))
    assert main(["localize", str(built_map), str(small), "--out", str(out)]) == 2
    assert "50 x 40" in _err(capsys)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["localize", str(built_map), str(empty), "--out", str(out)]) == 2
    assert "no images in folder" in _err(capsys)
    assert main(["localize", str(built_map), str(tmp_path / "nope.png"), "--out",
                 str(out)]) == 2
    assert "no such file" in _err(capsys)
    assert not out.exists()
    # map build: unknown condition, existing output, non-finite poses, missing depth
    assert main(["map", "build", str(synth_route), "--condition", "winter", "--out",
                 str(tmp_path / "m1")]) == 2
    assert "winter" in _err(capsys)
    assert main(["map", "build", str(synth_route), "--condition", "summer", "--out",
                 str(built_map)]) == 2
    assert "exists" in _err(capsys)
    broken = tmp_path / "broken"
    shutil.copytree(synth_route, broken)
    p = broken / "summer" / "poses.csv"
    lines = p.read_text().splitlines()
    lines[3] = ",".join(lines[3].split(",")[:1] + ["nan"] + lines[3].split(",")[2:])
    p.write_text("\n".join(lines) + "\n")
    assert main(["map", "build", str(broken), "--condition", "summer", "--out",
                 str(tmp_path / "m2")]) == 2
    assert "poses.csv" in _err(capsys)
    nodepth = tmp_path / "nodepth"
    shutil.copytree(synth_route, nodepth)
    next((nodepth / "summer" / "depth").iterdir()).unlink()
    assert main(["map", "build", str(nodepth), "--condition", "summer", "--out",
                 str(tmp_path / "m3")]) == 2
    assert "depth" in _err(capsys)
    assert main(["map", "build", str(synth_route), "--condition", "summer", "--out",
                 str(tmp_path / "m4"), "--set", "localize.local_features='surf'"]) == 2
    assert "surf" in _err(capsys)
    assert not any((tmp_path / f"m{i}").exists() for i in range(1, 5))


def test_stream_says_how_it_ordered_unsorted_names(built_map, synth_route, tmp_path, capsys):
    files = sorted((synth_route / "rain").glob("*.png"))[:5]
    out = tmp_path / "s.csv"
    capsys.readouterr()
    assert main(["localize", str(built_map), *map(str, files[::-1]), "--out", str(out),
                 "--stream"]) == 0
    assert "order given on the command line" in capsys.readouterr().err


def test_map_build_with_named_weights(synth_route, tmp_path, capsys):
    from ganloc.localization import Map

    out = tmp_path / "demo.map"
    assert main(["map", "build", str(synth_route), "--condition", "summer", "--out", str(out),
                 "--weights", "demo"]) == 0
    assert Map.load(out).manifest["features"]["source"] == "demo"
    for extra, match in ((["--weights", "nope"], "weights 'nope': weights: unknown name"),
                         (["--weights", "demo", "--run", str(tmp_path)], "--run, --weights")):
        capsys.readouterr()
        assert main(["map", "build", str(synth_route), "--condition", "summer", "--out",
                     str(tmp_path / "x.map"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and match in err[0], err
        assert not (tmp_path / "x.map").exists()


@pytest.mark.parametrize("setting, match", [
    ("localize.top_k=0", "localize.top_k: must be >= 1"),
    ("localize.ratio=2.0", "localize.ratio: must be a number in (0, 1]"),
    ('localize.local_features="surf"', "localize.local_features: unknown 'surf'"),
    ("localize.max_keypoints=2", "localize.max_keypoints: must be an int >= 8"),
    ("localize.stream.ds=-1", "localize.stream.ds: must be >= 0"),
    ("localize.stream.vmin=5.0", "localize.stream.vmax: must be finite and >= vmin"),
    ("localize.stream.pixel_weight=1.5", "localize.stream.pixel_weight: must be in [0, 1]"),
])
def test_localize_settings_are_checked_when_the_configuration_loads(tmp_path, capsys, setting,
                                                                    match):
    capsys.readouterr()
    assert main(["config", "show", "--preset", "tiny", "--set", setting]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0], err
    assert main(["experiment", "--preset", "tiny", "--runs-root", str(tmp_path), "--set",
                 setting]) == 2
    assert not any(tmp_path.iterdir())
