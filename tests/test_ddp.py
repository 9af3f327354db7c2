"""DistributedDataParallel: `torchrun -m voxformer_edu train` on 2 CPU processes (gloo).

Stage 1 is checked against a reference computed here in one process: two replicas that
each see their rank's samples, whose gradients are averaged before every step. A run
without that averaging (rank 0 on its own samples) ends elsewhere, so the comparison
fails if the ranks do not share their gradients. Stage 2 runs in a script under torchrun:
the ranks end with the same weights, an interrupted and resumed run repeats an
uninterrupted one, and the validation shared out among the ranks equals one process's.
"""

import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from voxformer_edu import checkpoint, data, evaluation, kitti, losses, pipeline, train

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples"
STAGE1 = Path(__file__).resolve().parent.parent / "checkpoints" / "stage1_tiny" / "model.pt"


@pytest.fixture(scope="module")
def root(tmp_path_factory, calib):
    """One sequence of 2 labelled frames: a wall of depth in front of the camera."""
    root = tmp_path_factory.mktemp("ddp")
    rng = np.random.default_rng(0)
    seq_dir = kitti.sequence_dir(root, 0)
    kitti.write_calib(seq_dir / "calib.txt", calib)
    kitti.write_poses(seq_dir / "poses.txt", np.tile(np.eye(4), (6, 1, 1)))
    for f in (0, 5):
        depth = np.full((376, 1241), 8.0 + f, np.float32)
        depth[:150] = 0.0  # "sky"
        kitti.write_depth(seq_dir / "depth" / f"{f:06d}.npy", depth)
        raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
        raw[:, :, :2] = 40  # road
        raw[40 + 5 * f : 44 + 5 * f, 100:160, :20] = 50  # a building
        kitti.write_label(seq_dir / "voxels" / f"{f:06d}.label", raw)
        kitti.write_bin(seq_dir / "voxels" / f"{f:06d}.invalid", rng.random(kitti.GRID_SHAPE) < 0.01)
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(args, timeout=240):
    """`python -m torch.distributed.run --nproc_per_node 2 ARGS` on the CPU; the finished process."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(free_port()), *args]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)


def build(cfg):
    """The freshly initialised model of a training config."""
    return checkpoint.build_model(cfg.model.kind, cfg.model.model_config())


def reference_stage1(cfg, frames, average: bool):
    """Stage 1 as 2 DDP ranks would train it, in one process: rank r's batch is every
    other sample of the global order; with `average` both ranks' gradients are averaged
    (what DDP does), without it rank 0 follows its own. BatchNorm's running statistics
    are rank 0's (DDP broadcasts them from rank 0 before each forward)."""
    torch.manual_seed(cfg.seed)
    net = build(cfg)
    optimizer = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    order = iter(train.EpochSampler(len(frames), cfg.seed))
    step_losses = []
    net.train()
    for step in range(cfg.steps):
        for group in optimizer.param_groups:
            group["lr"] = train.lr_at(step, cfg)
        grads, rank_losses = [], []
        for rank in range(2):
            item = frames[next(order)]
            buffers = [b.clone() for b in net.buffers()]
            logits = net(torch.from_numpy(item["m_in"])[None])
            loss = losses.occupancy_bce_loss(logits, torch.from_numpy(item["target_1_2"])[None])
            net.zero_grad()
            loss.backward()
            grads.append([p.grad.clone() for p in net.parameters()])
            rank_losses.append(loss.item())
            if rank == 1:  # rank 1's statistics never reach rank 0
                for b, saved in zip(net.buffers(), buffers):
                    b.copy_(saved)
        for p, g0, g1 in zip(net.parameters(), *grads):
            p.grad = (g0 + g1) / 2 if average else g0
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        optimizer.step()
        step_losses.append(np.mean(rank_losses))
    return net.state_dict(), step_losses


def test_ddp_stage1_averages_gradients(root, tmp_path):
    out = tmp_path / "ddp"
    run = torchrun(["-m", "voxformer_edu", "train", "--model", "occupancy", "--preset", "tiny", "--dataset", str(root),
                    "--train-sequences", "00", "--steps", "3", "--batch-size", "1", "--lr", "1e-2",
                    "--warmup-steps", "1", "--checkpoint-every", "2", "--seed", "3", "--out", str(out)])
    assert run.returncode == 0, run.stderr[-3000:]
    assert run.stdout.count("model: ") == 1  # rank 0 alone prints
    state = torch.load(out / "model.pt", weights_only=True)
    checkpoint = torch.load(out / "checkpoint.pt", weights_only=True)
    assert state["step"] == 3 and checkpoint["world_size"] == 2 and len(checkpoint["rng"]) == 2

    cfg = train.config_from_record(state["train_config"], out / "model.pt")
    frames = data.Stage1Frames(root, ["00"], progress=False)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        synced, synced_losses = reference_stage1(cfg, frames, average=True)
        alone, _ = reference_stage1(cfg, frames, average=False)
    finally:
        torch.set_num_threads(threads)
    # the DDP run is the averaged-gradient reference...
    for name, tensor in state["model"].items():
        assert torch.allclose(tensor.double(), synced[name].double(), rtol=1e-4, atol=1e-6), name
    np.testing.assert_allclose([h["loss"] for h in state["history"]], synced_losses, rtol=1e-5)
    # ...and not rank 0 on its own samples
    gap = max((state["model"][n].double() - alone[n].double()).abs().max().item()
              for n, _ in build(cfg).named_parameters())
    assert gap > 1e-3


STAGE2_RUNS = """
import sys
import torch
from voxformer_edu import distributed, train

sample, stage1, out = sys.argv[1:]
world = distributed.setup_world("cpu")  # the group outlives the three runs below
base = dict(model=train.recipe("voxformer-s", "tiny", m_out=stage1), dataset=sample, train_sequences=("00",), steps=2,
            warmup_steps=1, checkpoint_every=1, seed=1)
full = train.train(train.TrainConfig(**base, val_sequences=("00",), val_every=2, out=out + "/full"), progress=False)
part = train.TrainConfig(**base, out=out + "/part")
train.train(part, stop_at=1, progress=False)
resumed = train.train(part, resume=True, progress=False)
torch.save({"full": full["model"], "resumed": resumed["model"]}, f"{out}/rank{world.rank}.pt")
torch.distributed.destroy_process_group()
"""


@pytest.mark.repeatability
def test_ddp_stage2_resumes_exactly_with_replicas_in_sync(tmp_path):
    script = tmp_path / "stage2.py"
    script.write_text(STAGE2_RUNS)
    run = torchrun([str(script), str(SAMPLE), str(STAGE1), str(tmp_path)])
    assert run.returncode == 0, run.stderr[-3000:]
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    # checkpoint.pt: the float32 weights of the last step (model.pt keeps the query table in float16)
    full = torch.load(tmp_path / "full" / "checkpoint.pt", weights_only=True)
    resumed = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    # both ranks hold the same weights, which rank 0 saved
    for name, tensor in full["model"].items():
        assert torch.equal(ranks[0]["full"][name], tensor) and torch.equal(ranks[1]["full"][name], tensor), name
    # interrupted after step 1 and resumed (each rank its own dropout state): the same run
    steps = [h for h in full["history"] if "loss" in h]
    assert len(steps) == 2 and [h for h in resumed["history"] if "loss" in h] == steps
    for name, tensor in full["model"].items():
        assert torch.equal(resumed["model"][name], tensor), name
        if not name.endswith(("running_mean", "running_var", "num_batches_tracked")):  # rank 1's own statistics
            assert torch.equal(ranks[1]["resumed"][name], tensor), name
    # rank 0 scored frame 0, rank 1 frame 5: their summed counts are one process scoring both
    val = [h["val"] for h in full["history"] if "val" in h]
    assert len(val) == 1
    model = pipeline.load_model(tmp_path / "full" / "checkpoint.pt")
    frames = data.Stage2Frames(SAMPLE, ["00"], stage1=pipeline.load_model(STAGE1), progress=False)
    direct = evaluation.evaluate(model, frames)
    for r, scores in val[0].items():
        for k, v in scores.items():
            assert v == pytest.approx(direct[float(r)][k], abs=1e-4), (r, k)


REPLICA_CHECK = """
import sys
from pathlib import Path

import torch
from voxformer_edu import distributed

world = distributed.setup_world("cpu")
lines = []
torch.manual_seed(world.rank)  # different weights on each rank
try:
    distributed.check_replicas(torch.nn.Linear(3, 2), world)
    lines.append("agree")
except RuntimeError as exc:
    lines.append(str(exc))
torch.manual_seed(0)  # the same weights
distributed.check_replicas(torch.nn.Linear(3, 2), world)
lines.append("same seed agree")
Path(sys.argv[1], f"rank{world.rank}.txt").write_text("\\n".join(lines))  # one file per rank: no interleaving
torch.distributed.destroy_process_group()
"""


def test_replica_check_catches_diverged_ranks(tmp_path):
    script = tmp_path / "replicas.py"
    script.write_text(REPLICA_CHECK)
    run = torchrun([str(script), str(tmp_path)])
    assert run.returncode == 0, run.stderr[-3000:]
    for rank in (0, 1):
        lines = (tmp_path / f"rank{rank}.txt").read_text().splitlines()
        assert lines == ["DistributedDataParallel: rank 1's parameter 'weight' differs from rank 0's", "same seed agree"]
