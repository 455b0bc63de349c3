"""Corrupted generator weights are rejected (issue 16.8): digests of ganloc checkpoints,
non-finite tensors of files without one."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from ganloc.models import define_G, load_generator
from ganloc.training import CycleGANConfig, CycleGANTrainer
from ganloc.utils import CheckpointError, load_checkpoint, save_checkpoint

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(0)

    def ims(n: int) -> list[np.ndarray]:
        return [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(n)]

    cfg = CycleGANConfig.from_preset("tiny", threads=1, n_iters=1)
    out: Path = CycleGANTrainer(cfg, {"summer": ims(2)}, ims(2),
                                run_dir=tmp_path_factory.mktemp("gan") / "r").train(
        progress=False)
    return out


def _flip_in_every_tensor(src: Path, dst: Path, fill: bytes | None = None) -> int:
    """Change the payload of every stored tensor of a torch zip file in place.

    ``fill=None`` flips one low mantissa bit in the middle of each payload (the values stay
    finite and plausible); otherwise the payload's first bytes are overwritten with ``fill``.
    """
    data = bytearray(src.read_bytes())
    n = 0
    with zipfile.ZipFile(src) as z:
        for info in z.infolist():
            if "/data/" not in info.filename or info.file_size < 4:
                continue
            off = info.header_offset
            name_len, extra_len = struct.unpack("<HH", data[off + 26:off + 30])
            start = off + 30 + name_len + extra_len
            if fill is None:
                data[start + (info.file_size // 8) * 4] ^= 0x01
            else:
                k = min(len(fill), info.file_size)
                data[start:start + k] = fill[:k]
            n += 1
    dst.write_bytes(bytes(data))
    return n


def test_ganloc_checkpoint_with_flipped_bits_is_rejected(run: Path, tmp_path: Path) -> None:
    ckpt = run / "checkpoints" / "latest.pt"
    g = load_generator(ckpt)                      # the intact file loads
    assert isinstance(g, torch.nn.Module)
    bad = tmp_path / "flipped.pt"
    assert _flip_in_every_tensor(ckpt, bad) > 10
    state = torch.load(bad, weights_only=True)    # torch itself notices nothing
    assert all(torch.isfinite(v).all() for v in state["G_A"].values())
    with pytest.raises(CheckpointError, match=r"flipped.pt: checksum mismatch"):
        load_generator(bad)
    with pytest.raises(CheckpointError, match="checksum mismatch"):
        load_generator(bad, key="G_B")


def test_ganloc_checkpoint_without_digest_is_rejected(run: Path, tmp_path: Path) -> None:
    state = load_checkpoint(run / "checkpoints" / "latest.pt")
    del state["digest"]
    save_checkpoint(tmp_path / "nodigest.pt", state)
    with pytest.raises(CheckpointError, match=r"nodigest.pt: no checksum"):
        load_generator(tmp_path / "nodigest.pt")
    assert isinstance(load_generator(state), torch.nn.Module)  # in memory: nothing to check


def test_in_memory_checkpoint_with_wrong_digest(run: Path) -> None:
    state = load_checkpoint(run / "checkpoints" / "latest.pt")
    state["G_A"]["model.1.weight"][0, 0, 0, 0] += 1.0
    with pytest.raises(CheckpointError, match="state_dict: checksum mismatch"):
        load_generator(state)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_foreign_pth_with_non_finite_tensor(run: Path, tmp_path: Path, value: float) -> None:
    sd = torch.load(run / "latest_net_G_A.pth", weights_only=True)
    assert isinstance(load_generator(run / "latest_net_G_A.pth"), torch.nn.Module)
    sd["model.4.bias"].fill_(value)
    torch.save(sd, tmp_path / "latest_net_G_A.pth")
    with pytest.raises(CheckpointError,
                       match=r"latest_net_G_A.pth: tensor 'model.4.bias' holds .* non-finite"):
        load_generator(tmp_path / "latest_net_G_A.pth")
    with pytest.raises(CheckpointError, match="'model.4.bias'"):
        load_generator(sd)


def test_foreign_pth_with_flipped_bytes(run: Path, tmp_path: Path) -> None:
    bad = tmp_path / "latest_net_G_A.pth"
    assert _flip_in_every_tensor(run / "latest_net_G_A.pth", bad, fill=b"\xff" * 4) > 10
    with pytest.raises(CheckpointError, match=r"latest_net_G_A.pth: tensor 'model\.\d+\."):
        load_generator(bad)


def test_official_state_dict_still_loads() -> None:
    g = define_G(ngf=8, n_blocks=2)
    sd = {f"module.{k}": v for k, v in g.state_dict().items()}
    assert isinstance(load_generator(sd), torch.nn.Module)


def test_extract_cli_rejects_corrupted_checkpoint(run: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    from ganloc.cli import main

    bad = tmp_path / "flipped.pt"
    _flip_in_every_tensor(run / "checkpoints" / "latest.pt", bad)
    (tmp_path / "imgs").mkdir()
    rc = main(["extract", "--checkpoint", str(bad), "--images", str(tmp_path / "imgs"),
               "--out", str(tmp_path / "m.npy")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "checksum mismatch" in err[0]
    assert not (tmp_path / "m.npy").exists()


def test_posenet_checkpoint_digest_and_finite(tmp_path):
    """PoseNet files carry a digest too: flipped bytes and NaN weights are rejected."""
    from ganloc.models.posenet import PoseNet, PoseNetSpec
    from ganloc.training.posenet import load_posenet, save_posenet

    model = PoseNet(PoseNetSpec(in_channels=1, width=0.125, aux_heads=False, input_size=32))
    path = save_posenet(tmp_path / "p.pt", model)
    assert load_posenet(path) is not None
    state = load_checkpoint(path)
    name = next(k for k, v in state["model"].items() if v.is_floating_point() and v.numel() > 4)
    flipped = dict(state)
    flipped["model"] = dict(state["model"])
    t = flipped["model"][name].clone()
    t.view(torch.int32)[0] ^= 1  # one mantissa bit: finite, silently wrong
    flipped["model"][name] = t
    torch.save(flipped, tmp_path / "flipped.pt")
    with pytest.raises(CheckpointError, match="checksum"):
        load_posenet(tmp_path / "flipped.pt")
    nan = {k: v for k, v in flipped.items() if k != "digest"}
    nan["model"] = dict(state["model"])
    nan["model"][name] = torch.full_like(state["model"][name], float("nan"))
    torch.save(nan, tmp_path / "nan.pt")
    with pytest.raises(CheckpointError, match="non-finite"):
        load_posenet(tmp_path / "nan.pt")
