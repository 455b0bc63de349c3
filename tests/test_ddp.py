"""PyTorch DDP training (issue 14.2): 2 CPU processes with gloo against one process.

* CycleGAN: 2 ranks x batch 1 give the loss sequence of 1 process x batch 2 on the same
  samples (the counter-based sampler sharded by ``DistributedUnpairedSampler``; image pools
  off, since each rank keeps its own pool; float32, ``amp="none"``: bf16 autocast rounds
  each half-batch differently, ~0.5 %), within ``RTOL``: the only differences are float32
  summation orders (gradients averaged by gloo's all-reduce instead of summed inside one
  batched convolution); measured <= 1e-7 relative over 5 iterations.
* The rank-0 checkpoint loads into a single-process trainer and generator
  (``weights_only=True``); a DDP resume from a kept checkpoint continues the uninterrupted
  DDP run exactly; only rank 0 writes files.
* PoseNet: the same equivalence within ``RTOL_POSE`` (dropout off: each rank draws its own
  masks).
* The command line: ``python -m torch.distributed.run --nproc_per_node=2 -m ganloc
  train-gan`` makes one run directory (rank 0's) holding a loadable checkpoint.
"""

from __future__ import annotations

import csv
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp
from ganloc.models import load_generator
from ganloc.training import CycleGANConfig, CycleGANTrainer, PoseTrainConfig, train_posenet
from ganloc.training.sampling import DistributedUnpairedSampler, UnpairedSampler
from ganloc.utils import ddp

#: Relative tolerance of the CycleGAN loss sequences (measured: <= 1e-7 over 5 iterations).
RTOL = 1e-5
#: PoseNet's (measured 3.7e-5 at step 5, 2e-6 at step 2: Adam's normalised steps carry the
#: float32 rounding differences of the gradients into the weights, and they grow).
RTOL_POSE = 2e-4
WORLD = 2
N_ITERS = 5
#: Seconds the 2-process runs may take before the test fails instead of hanging (measured
#: ~20 s on the shared 2 cores); a collective waiting for a dead rank gives up after
#: ``COLLECTIVE_TIMEOUT_S`` (``GANLOC_DDP_TIMEOUT_S``).
DEADLINE_S = 300
COLLECTIVE_TIMEOUT_S = 120

pytestmark = pytest.mark.skipif(not torch.distributed.is_available()
                                or not torch.distributed.is_gloo_available(),
                                reason="needs torch.distributed with gloo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _domains() -> tuple[dict[str, list[np.ndarray]], list[np.ndarray]]:
    rng = np.random.default_rng(0)

    def imgs(n: int) -> list[np.ndarray]:
        return list(rng.integers(0, 256, (n, 40, 40, 3), dtype=np.uint8))

    return {"summer": imgs(3), "fall": imgs(2), "winter": imgs(2)}, imgs(3)


def _gan_config(batch_size: int, **kw: Any) -> CycleGANConfig:
    return CycleGANConfig.from_preset("tiny", threads=1, pool_size=0, batch_size=batch_size,
                                      amp="none",
                                      n_iters=N_ITERS, checkpoint_every=2, keep_every=3,
                                      **kw)


def _pose_data() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    x = rng.random((12, 1, 16, 16), dtype=np.float32)
    q = rng.normal(size=(12, 4))
    p = np.concatenate([rng.normal(size=(12, 3)) * 5, q / np.linalg.norm(q, axis=1,
                                                                         keepdims=True)], 1)
    return x, p


def _pose_config(batch_size: int) -> PoseTrainConfig:
    return PoseTrainConfig.from_preset("tiny", batch_size=batch_size, dropout=0.0,
                                       log_every=1, checkpoint_every=2, iterations=N_ITERS,
                                       input_size=32, progress=False, device="cpu")


def _worker(rank: int, port: int, tmp: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port),
                      GANLOC_DDP_TIMEOUT_S=str(COLLECTIVE_TIMEOUT_S))
    torch.set_num_threads(1)
    assert ddp.setup() and ddp.world_size() == WORLD
    try:
        a, b = _domains()
        root = Path(tmp)
        # an uninterrupted DDP run in a new run directory under runs_root (rank 0 makes it)
        t = CycleGANTrainer(_gan_config(1), a, b, runs_root=root / "runs", name="ddp")
        run = t.train(progress=False)
        assert t.world_size == WORLD and len(t.history) == N_ITERS
        # a DDP resume from the kept iteration-3 checkpoint, in another directory
        r = CycleGANTrainer.resume(run / "checkpoints" / "iter_0000003.pt", a, b,
                                   run_dir=root / "resumed")
        assert r.iteration == 3
        r.train(progress=False)
        # PoseNet: 2 ranks x batch 2
        x, p = _pose_data()
        res = train_posenet(x, p, _pose_config(2), run_dir=root / "pose")
        assert res.iterations == N_ITERS
    finally:
        ddp.cleanup()


def _losses(path: Path, cols: tuple[str, ...]) -> np.ndarray:
    with open(path, newline="") as fh:
        return np.array([[float(r[c]) for c in cols] for r in csv.DictReader(fh)])


@pytest.fixture(scope="module")
def ddp_runs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("ddp")
    ctx = mp.start_processes(_worker, args=(_free_port(), str(tmp)), nprocs=WORLD, join=False,
                             start_method="spawn")
    deadline = time.monotonic() + DEADLINE_S
    try:
        while not ctx.join(timeout=1):  # raises ProcessRaisedException if a rank failed
            if time.monotonic() > deadline:
                pytest.fail(f"the {WORLD} DDP ranks did not finish in {DEADLINE_S} s")
    finally:
        for p in ctx.processes:
            if p.is_alive():
                p.kill()
            p.join(timeout=10)
    return tmp


def test_sharded_sampler_covers_the_single_process_batch() -> None:
    a, b = _domains()
    s = UnpairedSampler(a, b, seed=3)
    single_a, single_b, conds = s.batch(4, 6, "resize_and_crop", 32, 36, True)
    shards = [DistributedUnpairedSampler(s, r, 3) for r in range(3)]
    parts = [sh.batch(4, 2, "resize_and_crop", 32, 36, True) for sh in shards]
    assert np.array_equal(np.concatenate([q[0] for q in parts]), single_a)
    assert np.array_equal(np.concatenate([q[1] for q in parts]), single_b)
    assert sum((q[2] for q in parts), []) == conds == shards[1].global_conditions(4, 2)
    with pytest.raises(ValueError, match="rank"):
        DistributedUnpairedSampler(s, 2, 2)


def test_ddp_cyclegan_matches_one_process(ddp_runs: Path) -> None:
    from ganloc.training import LOSS_COLUMNS

    runs = list((ddp_runs / "runs" / "ddp").iterdir())
    assert len(runs) == 1, runs  # rank 0 alone made a run directory
    run = runs[0]
    a, b = _domains()
    single = CycleGANTrainer(_gan_config(WORLD), a, b, run_dir=ddp_runs / "single")
    single.train(progress=False)
    want = np.array([[h[k] for k in LOSS_COLUMNS] for h in single.history])
    got = _losses(run / "losses.csv", LOSS_COLUMNS)
    assert got.shape == want.shape == (N_ITERS, len(LOSS_COLUMNS))
    np.testing.assert_allclose(got, want, rtol=RTOL, atol=1e-7)
    with open(run / "losses.csv", newline="") as fh:
        conds = [r["condition"] for r in csv.DictReader(fh)]
    with open(ddp_runs / "single" / "losses.csv", newline="") as fh:
        assert conds == [r["condition"] for r in csv.DictReader(fh)]
    # the rank-0 checkpoint loads into a single-process trainer and generator
    ck = run / "checkpoints" / "latest.pt"
    state = torch.load(ck, weights_only=True)
    assert state["world_size"] == WORLD and len(state["pools_by_rank"]) == WORLD
    resumed = CycleGANTrainer.resume(ck, a, b, run_dir=ddp_runs / "single-resume")
    assert resumed.iteration == N_ITERS
    g = load_generator(ck).eval()
    assert g.state_dict().keys() == single.G_A.state_dict().keys()  # no "module." prefix
    x = torch.from_numpy(np.stack(a["summer"])).permute(0, 3, 1, 2).float() / 127.5 - 1
    with torch.no_grad():
        # the same function: Adam turns the rounding noise of gradients that are zero in
        # exact arithmetic (conv biases before instance norm) into +-lr steps, so single
        # weights may differ by a few lr; outputs agree
        torch.testing.assert_close(g(x), single.G_A.eval()(x), rtol=0, atol=2e-3)
    assert (run / "latest_net_G_A.pth").is_file() and (run / "config.json").is_file()


def test_ddp_resume_continues_the_run(ddp_runs: Path) -> None:
    from ganloc.training import LOSS_COLUMNS

    run = next((ddp_runs / "runs" / "ddp").iterdir())
    full = _losses(run / "losses.csv", LOSS_COLUMNS)
    cont = _losses(ddp_runs / "resumed" / "losses.csv", LOSS_COLUMNS)
    np.testing.assert_array_equal(cont, full[3:])  # same ranks, same ops: bit for bit


def test_ddp_posenet_matches_one_process(ddp_runs: Path, tmp_path: Path) -> None:
    x, p = _pose_data()
    single = train_posenet(x, p, _pose_config(2 * WORLD), run_dir=tmp_path / "pose")
    cols = ("loss", "loss_x", "loss_q")
    got = _losses(ddp_runs / "pose" / "loss_log.csv", cols)
    want = np.array([[r[c] for c in cols] for r in single.log])
    np.testing.assert_allclose(got, want, rtol=RTOL_POSE)
    ck = torch.load(ddp_runs / "pose" / "last.pt", weights_only=True)
    assert ck["world_size"] == WORLD and ck["iteration"] == N_ITERS
    assert sorted(f.name for f in (ddp_runs / "pose").iterdir()) == [
        "last.pt", "loss_log.csv", "model.pt"]


def test_torchrun_cli_train_gan(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "GANLOC_DDP_TIMEOUT_S": str(COLLECTIVE_TIMEOUT_S)}
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={WORLD}",
           f"--master_port={_free_port()}", "-m", "ganloc", "train-gan", "--preset", "tiny",
           "--runs-root", str(tmp_path), "--set", "gan.overrides.n_iters=2",
           "--set", "gan.overrides.threads=1"]
    # its own session, so that a timeout kills torchrun's ranks too, not torchrun alone
    with subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          text=True, start_new_session=True) as proc:
        try:
            stdout, stderr = proc.communicate(timeout=DEADLINE_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            pytest.fail(f"torchrun did not finish in {DEADLINE_S} s")
    out = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    assert out.returncode == 0, out.stderr[-3000:]
    runs = list((tmp_path / "train-gan").iterdir())
    assert len(runs) == 1, runs  # one run directory, made by rank 0
    assert out.stdout.strip().splitlines()[-1] == str(runs[0].resolve())  # printed once
    gan = runs[0] / "train-gan" / "cyclegan"
    assert len(_losses(gan / "losses.csv", ("G",))) == 2
    load_generator(gan / "checkpoints" / "latest.pt")
    assert (runs[0] / "summary.json").is_file() and (runs[0] / "config.json").is_file()
