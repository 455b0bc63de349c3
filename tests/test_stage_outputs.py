"""A stage's recorded outputs carry their digests: a resume that would reuse a file deleted
or replaced since computes the stage again; run-relative paths everywhere."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from conftest import ganloc, last_dir
from ganloc.pipeline import StageRunner
from ganloc.utils.files import file_sha256


@pytest.mark.parametrize("damage", ["delete", "replace", "delete-in-folder"])
def test_changed_output_recomputes_the_stage(tmp_path: Path, damage: str,
                                             caplog: pytest.LogCaptureFixture) -> None:
    calls: list[int] = []

    def stage(d: Path, resume: bool) -> dict:
        calls.append(1)
        (d / "model.bin").write_bytes(b"weights %d" % len(calls))
        (d / "route").mkdir()
        (d / "route" / "0.png").write_bytes(b"png")
        return {"checkpoint": "s/model.bin", "root": "s/route", "note": "s is a stage"}

    StageRunner(tmp_path).run("s", {"a": 1}, stage)
    marker = json.loads((tmp_path / "s" / "stage.json").read_text())
    assert marker["outputs"] == {"s/model.bin": file_sha256(tmp_path / "s" / "model.bin"),
                                 "s/route/0.png": file_sha256(tmp_path / "s" / "route" / "0.png")}
    again = StageRunner(tmp_path)
    again.run("s", {"a": 1}, stage)
    assert again.skipped == ["s"] and len(calls) == 1  # unchanged: reused
    target = tmp_path / "s" / ("route/0.png" if damage == "delete-in-folder" else "model.bin")
    if damage == "replace":
        target.write_bytes(b"another run's weights")
    else:
        target.unlink()
    third = StageRunner(tmp_path)
    with caplog.at_level("WARNING", logger="ganloc"):
        third.run("s", {"a": 1}, stage)
    assert len(calls) == 2 and third.skipped == []
    assert str(target) in caplog.text
    assert ("changed" if damage == "replace" else "is missing") in caplog.text
    assert third.tokens["s"] != again.tokens["s"]  # downstream stages recompute too
    assert len(list(tmp_path.glob("s.old-*"))) == 1  # the damaged folder is kept aside


def test_replaced_checkpoint_is_not_reused(tmp_path: Path) -> None:
    """Another run's valid checkpoint in place of train-gan's: train-gan runs again."""
    base = ("--preset", "tiny", "--runs-root", str(tmp_path / "runs"))
    run = last_dir(ganloc("select-layer", *base))
    other = last_dir(ganloc("train-gan", *base, "--set", "seed=1"))
    ckpt = run / "train-gan" / "cyclegan" / "checkpoints" / "latest.pt"
    shutil.copy2(other / ckpt.relative_to(run), ckpt)
    r = ganloc("select-layer", "--preset", "tiny", "--resume", str(run),
               "--set", "features.out_size=12")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"stage train-gan: its output {ckpt} changed" in r.stderr
    s = json.loads((run / "summary.json").read_text())
    assert s["reused_stages"] == ["synth"]
    assert list(run.glob("train-gan.old-*"))
    done = json.loads((run / "train-gan" / "stage.json").read_text())
    assert done["outputs"][ckpt.relative_to(run).as_posix()] == file_sha256(ckpt)
    # layer_selection.json holds run-relative paths, like the stage marker
    sel = json.loads((run / "select-layer" / "layer_selection.json").read_text())
    assert sel["files"]["json"] == "select-layer/layer_selection.json"
    assert not any(Path(v).is_absolute() for v in sel["files"].values())
