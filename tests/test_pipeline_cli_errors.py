"""One line instead of a traceback, one test per class of failure that used to escape the
pipeline commands (in process, through ganloc.cli.main)."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from ganloc.cli import main

torch.set_num_threads(1)

TINY = ("--preset", "tiny", "--set", "pose.enabled=false")


def _run(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, list[str]]:
    rc = main(list(args))
    return rc, [ln for ln in capsys.readouterr().err.splitlines()
                if ln.startswith("ganloc: ") or "Traceback" in ln]


def test_torch_allocation_failure_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """A real allocator RuntimeError inside a stage (what ngf = 1000000 met after the run
    directory existed, before the sizes were bounded)."""
    from ganloc.pipeline.stages import train_gan

    def huge(ctx: object, stage: Path, resume: bool) -> dict:
        torch.empty(2**50, dtype=torch.uint8)  # 1 PiB: the allocator refuses
        return {}

    monkeypatch.setattr(train_gan, "run", huge)
    rc, err = _run(capsys, "train-gan", *TINY, "--runs-root", str(tmp_path / "runs"))
    (run,) = (tmp_path / "runs" / "train-gan").iterdir()
    assert rc == 2, err
    assert len(err) == 1 and err[0].startswith("ganloc: error: out of memory ("), err
    assert "can't allocate memory" in err[0] and str(run) in err[0]


def test_other_runtime_errors_still_raise(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                          ) -> None:
    """A bug is not dressed up as a user error."""
    from ganloc.pipeline.stages import train_gan

    def bug(ctx: object, stage: Path, resume: bool) -> dict:
        raise RuntimeError("a bug")

    monkeypatch.setattr(train_gan, "run", bug)
    with pytest.raises(RuntimeError, match="a bug"):
        main(["train-gan", *TINY, "--runs-root", str(tmp_path / "runs")])


@pytest.mark.parametrize(("value", "fragment"), [
    ("gan.overrides.ngf=1000000", "ngf: must be <= 1024"),             # allocator RuntimeError
    ('device="meta"', "device: 'meta' is not a device ganloc runs on"),  # NotImplementedError
    ("experiment.raw_size=[0,0]", "experiment.raw_size"),              # cv2.error
])
def test_former_tracebacks_are_one_line_before_the_run_directory(
        value: str, fragment: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    runs = tmp_path / "runs"
    rc, err = _run(capsys, "experiment", *TINY, "--runs-root", str(runs), "--set", value)
    assert rc == 2 and len(err) == 1 and fragment in err[0], err
    assert not runs.exists()
