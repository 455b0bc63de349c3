"""Pipeline stages: exact cache keys, resume after a kill, validation before creating anything.

Issues 15 (stages as modules) and 16 (stale results on --resume, lost training on resume,
run directories left behind by user errors, run-relative paths).
"""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import ganloc, last_dir
from ganloc.pipeline import STAGE_NAMES, StageRunner


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())


NO_POSE = ("--set", "pose.enabled=false")


def test_stage_order():
    assert STAGE_NAMES == ("synth", "train-gan", "select-layer", "extract", "netvlad", "match",
                           "pose")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return last_dir(ganloc("experiment", "--preset", "tiny", "--runs-root", str(root),
                           *NO_POSE))


def test_evaluation_change_reuses_the_networks(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)  # also: a copied run directory is self-contained
    before = summary(run)["place_recognition"]
    r = ganloc("experiment", "--preset", "tiny", "--resume", str(run), *NO_POSE,
               "--set", "data.tolerance=0", "--set", "experiment.ks=[1, 2]")
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(run)
    assert set(s["reused_stages"]) == {"synth", "train-gan", "select-layer", "extract"}
    assert "match" in s["stage_seconds"] and "match" not in s["reused_stages"]
    assert s["place_recognition"]["tolerance"][0] == 0
    assert before["tolerance"][0] != 0
    assert not list(run.glob("train-gan.old-*"))  # the CycleGAN was not retrained
    # The copy used its own files, not the original's.
    stage = json.loads((run / "train-gan" / "stage.json").read_text())
    assert str(tiny_run) not in json.dumps(stage["result"])
    assert not Path(stage["result"]["checkpoint"]).is_absolute()


def test_gan_change_recomputes_everything_downstream(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    r = ganloc("experiment", "--preset", "tiny", "--resume", str(run), *NO_POSE,
               "--set", "gan.overrides.n_iters=6")
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(run)
    assert s["reused_stages"] == ["synth", "netvlad"]  # NetVLAD does not read the GAN
    for name in ("train-gan", "select-layer", "extract", "match"):
        assert list(run.glob(f"{name}.old-*")), name  # the old results are kept aside
    cfg = json.loads(next(run.glob("train-gan/cyclegan/config.json")).read_text())
    assert cfg["config"]["n_iters"] == 6


def test_unchanged_resume_reuses_every_stage(tiny_run, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    r = ganloc("experiment", "--preset", "tiny", "--resume", str(run), *NO_POSE)
    assert r.returncode == 0, r.stderr[-3000:]
    assert set(summary(run)["reused_stages"]) == {"synth", "train-gan", "select-layer",
                                                  "extract", "netvlad", "match"}


def test_same_configuration_resume_continues_training(tmp_path):
    """kill -9 during training, then --resume with the same configuration: no restart."""
    sets = ["--set", "gan.overrides.n_iters=40", "--set", "gan.overrides.checkpoint_every=2"]
    args = ["train-gan", "--preset", "tiny", "--runs-root", str(tmp_path), *sets]
    proc = subprocess.Popen([sys.executable, "-m", "ganloc", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        ckpts: list[Path] = []
        while time.monotonic() < deadline and proc.poll() is None:
            ckpts = list(tmp_path.glob("train-gan/*/train-gan/cyclegan/checkpoints/latest.pt"))
            if ckpts:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate()
    if not ckpts:
        pytest.skip("training finished before it could be interrupted")
    from ganloc.utils import load_checkpoint

    run = ckpts[0].parents[3]
    stage = json.loads((run / "train-gan" / "stage.json").read_text())
    assert stage["status"] == "running"
    at_kill = int(load_checkpoint(ckpts[0])["iteration"])
    r = ganloc("train-gan", "--preset", "tiny", "--resume", str(run), *sets)
    assert r.returncode == 0, r.stderr[-3000:]
    s = summary(run)
    assert s["resumed_stages"] == ["train-gan"]
    assert not list(run.glob("train-gan.old-*"))  # the valid checkpoint was kept
    assert "continuing the interrupted CycleGAN training" in r.stderr
    assert f"at iteration {at_kill}" in r.stderr
    rows = (run / "train-gan" / "cyclegan" / "losses.csv").read_text().splitlines()[1:]
    iters = [int(x.split(",")[0]) for x in rows]
    assert iters == list(range(1, 41))  # one row per iteration, none repeated or lost


def test_stage_runner_resume_semantics(tmp_path):
    runner = StageRunner(tmp_path)
    calls = []

    def crash(d: Path, resume: bool) -> dict:
        calls.append(resume)
        (d / "partial.txt").write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        runner.run("s", {"a": 1}, crash)

    def finish(d: Path, resume: bool) -> dict:
        calls.append(resume)
        assert (d / "partial.txt").read_text() == "half"  # same folder, files kept
        return {"ok": True}

    assert runner.run("s", {"a": 1}, finish) == {"ok": True}
    assert calls == [False, True]
    tok = runner.tokens["s"]
    again = StageRunner(tmp_path)
    assert again.run("s", {"a": 1}, crash) == {"ok": True}  # finished: reused
    assert again.tokens["s"] == tok and again.skipped == ["s"]
    third = StageRunner(tmp_path)
    assert third.run("s", {"a": 2}, lambda d, r: {"ok": r}) == {"ok": False}  # new key: fresh
    assert third.tokens["s"] != tok
    assert len(list(tmp_path.glob("s.old-*"))) == 1


@pytest.mark.parametrize("sets, message", [
    (["seed=-1"], "'seed' must be in [0, 2**32)"),
    (["seed=18446744073709551616"], "'seed' must be in [0, 2**32)"),
    (['data.kind="nordland"'], "data.root: a dataset root is needed"),
    (['data.kind="nordland"', 'data.root="/nonexistent/nordland"'], "dataset root not found"),
    (['data.kind="nope"', 'data.root="."'], "nope"),
    (["synth.size=-3"], "synth.size"),
    (["synth.n_frames=0"], "synth.n_frames"),
    (['experiment.queries=["snowstorm"]'], "unknown condition 'snowstorm'"),
    (['pose.test_conditions=["snowstorm"]'], "unknown condition 'snowstorm'"),
    (['experiment.methods=["ours", "magic"]'], "experiment.methods: unknown 'magic'"),
    (["gan.overrides.n_iters=abc"], "gan.overrides: n_iters"),
    (["netvlad.overrides.margin=-1"], "netvlad.overrides: margin"),
    (['netvlad.weights="/nonexistent/Pitts30K_struct.mat"'], "netvlad.weights: file not found"),
    (['netvlad.format="caffe"'], "netvlad.format"),
])
def test_user_errors_leave_nothing_behind(tmp_path, sets, message):
    args = ["experiment", "--preset", "tiny", "--runs-root", str(tmp_path / "runs")]
    for s in sets:
        args += ["--set", s]
    r = ganloc(*args)
    assert r.returncode == 2, r.stderr[-2000:]
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("ganloc: error: "), r.stderr[-2000:]
    assert message in lines[0]
    assert not (tmp_path / "runs").exists()
