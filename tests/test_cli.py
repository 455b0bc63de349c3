"""The ``ganloc`` command line, through subprocesses, on tiny configurations."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

COMMANDS = ["demo", "experiment", "train-gan", "select-layer", "train-pose", "synth",
            "extract", "match", "evaluate", "eval-pose"]


def ganloc(*args: str, cwd: Path | None = None,
           timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ganloc", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=timeout)


def test_help_lists_every_command(capsys):
    from ganloc.cli import main

    r = ganloc("--help")  # the console entry point itself
    assert r.returncode == 0
    for c in COMMANDS:
        assert c in r.stdout
    for c in COMMANDS:
        with pytest.raises(SystemExit) as e:
            main([c, "--help"])
        assert e.value.code == 0
        assert "usage: ganloc " + c in capsys.readouterr().out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["experiment", "--config", "missing.toml"], "config file not found: missing.toml"),
        (["experiment", "--set", "gan.bogus=1"], "unknown key 'gan.bogus'"),
        (["experiment", "--set", "synth.n_frames=abc"], "'synth.n_frames' must be int"),
        (["experiment", "--set", "data.kind=folder", "--set", "data.root=/no/such/dir"],
         "dataset root not found: /no/such/dir"),
        (["experiment", "--set", "nonsense"], "expected section.key=value"),
        (["match", "nope_q.npy", "nope_db.npy", "--out", "s.npy"], "queries: file not found"),
        (["evaluate", "nope.npy"], "scores: file not found"),
    ],
)
def test_user_errors_are_one_line(tmp_path, args, message):
    r = ganloc(*args, "--runs-root", str(tmp_path)) if args[0] == "experiment" else \
        ganloc(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert lines[-1].startswith("ganloc: error: ") and message in lines[-1], r.stderr
    assert "Traceback" not in r.stderr


def test_gpu_asked_for_but_absent(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is present")
    r = ganloc("experiment", "--device", "cuda", "--runs-root", str(tmp_path))
    assert r.returncode == 2 and "no CUDA GPU is available" in r.stderr
    assert not any(tmp_path.iterdir())  # nothing created before the check


def test_unknown_condition_is_reported(tmp_path):
    r = ganloc("experiment", "--preset", "tiny", "--set", 'experiment.queries=["snowstorm"]',
               "--set", "pose.enabled=false", "--set", 'gan.domain_b="autumn"',
               "--runs-root", str(tmp_path))
    assert r.returncode == 2 and "unknown condition 'autumn'" in r.stderr, r.stderr


def test_match_and_evaluate_files(tmp_path):
    rng = np.random.default_rng(0)
    db = rng.random((12, 32, 32), dtype=np.float32)
    q = db + 0.05 * rng.random(db.shape, dtype=np.float32)
    np.save(tmp_path / "q.npy", q)
    np.save(tmp_path / "db.npy", db)
    r = ganloc("match", "q.npy", "db.npy", "--out", "s.npy", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    s = np.load(tmp_path / "s.npy")
    assert s.shape == (12, 12) and np.all(s.argmax(1) == np.arange(12))
    r = ganloc("evaluate", "s.npy", "--tolerance", "0", "-k", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "max F1 1.0000" in r.stdout and "R@1 1.0000" in r.stdout


def test_whole_demo_with_tiny_budget_then_resume(tmp_path):
    r = ganloc("demo", "--preset", "tiny", "--runs-root", str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    run_dir = Path(r.stdout.strip().splitlines()[-1])
    assert run_dir.parent == tmp_path / "demo"
    html = (run_dir / "report.html").read_text()
    md = (run_dir / "report.md").read_text()
    assert "data:image/png;base64," in html  # figures embedded
    for section in ("Multi-condition CycleGAN", "Layer selection", "Place recognition",
                    "6-DoF pose regression"):
        assert section in md
    summary = json.loads((run_dir / "summary.json").read_text())
    pairs = summary["place_recognition"]["pairs"]
    assert {m for p in pairs for m in p["results"]} == {"ours", "ssim", "seqslam", "flow",
                                                         "ours_seqslam", "ssim_seqslam",
                                                         "netvlad"}
    assert summary["place_recognition"]["labels"]["netvlad"] == "NetVLAD (trained on route)"
    for p in pairs:
        for res in p["results"].values():
            assert 0.0 <= res["max_f1"] <= 1.0
            assert (run_dir / "match" / Path(p["figure"]).name).is_file()
    errors = summary["pose"]["errors"]
    assert set(errors) == {"rain", "summer (held-out frames)"}
    for per in errors.values():
        assert set(per) == {"PoseNet", "PoseNet++", "Ours", "Mean pose", "Retrieval (ours)",
                            "Retrieval (raw SSIM)", "Ours + PnP",
                            "Retrieval (ours) + interpolation"}
        for m in ("Ours + PnP", "Retrieval (ours) + interpolation"):
            assert per[m]["median_translation_m"] >= 0.0
    how = summary["pose"]["localizer_methods"]
    assert set(how) == set(errors)
    from ganloc.localization import METHODS

    assert all(sum(c[k] for k in METHODS) == errors[t]["Ours + PnP"]["n"]
               for t, per in how.items() for c in per.values())
    assert all(0 <= c["refined"] <= errors[t]["Ours + PnP"]["n"]
               for t, per in how.items() for c in per.values())
    assert all(per["Retrieval (ours) + interpolation"]["refined"] == 0 for per in how.values())
    assert "Ours + PnP" in md and "Median translation" in md
    # A second demo never overwrites the first; resuming reuses every finished stage.
    r2 = ganloc("demo", "--preset", "tiny", "--runs-root", str(tmp_path), "--resume",
                str(run_dir))
    assert r2.returncode == 0, r2.stderr[-3000:]
    again = json.loads((run_dir / "summary.json").read_text())
    assert set(again["reused_stages"]) >= {"synth", "train-gan", "select-layer", "extract",
                                           "match", "pose"}
