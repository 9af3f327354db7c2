"""Training (paper §4.1 "implementation details"): one loop for both stages, in one
process or in many (DistributedDataParallel), and the export of what the stages predict.

AdamW (lr 2e-4, weight decay 0.01), gradient clipping at 35, a cosine schedule after a
linear warm-up, fixed seeds, periodic validation with the benchmark's metrics, and
checkpoints written atomically (a temporary file, then a rename) that resume exactly:
a resumed run draws the same batches and the same random numbers (dropout included) as
an uninterrupted one. Checkpoints hold only tensors and plain values, so they load with
`torch.load(path, weights_only=True)`; the flat `TrainConfig` stored in them rebuilds
the model (`load_model`).

Stage 1 trains Θ_occ (`occupancy.OccupancyNet`) to map M_in, the voxelized depth, to the
occupancy of the 1:2 ground truth with `losses.occupancy_bce_loss`. With `semantic` the same
network gets a 20-class head and stage 2's loss: the paper's LMSCNet* baseline (semantics
from the pseudo point cloud alone, no image features), scored like stage 2.

Stage 2 trains VoxFormer (`model.VoxFormer`; VoxFormer-T with `temporal`) from the images
and stage 1's occupancy M_out (128 x 128 x 16) with the release's loss,
`losses.ce_ssc_loss` + `losses.sem_scal_loss` + `losses.geo_scal_loss`, against the target
on the model's output grid: `target_1_2` (128 x 128 x 16) for `tiny`, the full
256 x 256 x 32 target for `paper`. M_out comes either from a stage-1 model.pt run once per
frame on M_in when training starts (`stage1_checkpoint`; kept in memory as packed bits), or
from the packed-bit files that `predict_proposals` (`voxformer-edu predict --stage 1`)
writes once (`proposals_dir`). Validation is always on the benchmark grid 256 x 256 x 32
(`VoxFormer.predict`), with the benchmark's scores per range (`metrics.RangeMetrics`).
`predict_labels` (`voxformer-edu predict --stage 2`) exports raw-id `.label` files, the
benchmark's submission format, which `voxformer-edu evaluate` scores.

Several GPUs, several machines. torchrun starts one process per GPU and sets RANK,
WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and MASTER_PORT; `train` sees them, joins the process
group (NCCL when CUDA is available, else gloo), runs each process on GPU LOCAL_RANK (or on
the CPU) and wraps the model in DistributedDataParallel, which averages the gradients of
all processes at every step. `batch_size` is per process: one step sees batch_size x
world-size samples, rank r taking every world-size-th sample of the `EpochSampler` order
from position r, so the batches stay a function of (seed, position) and a resumed run
continues exactly (with the same number of processes; with another number the sample
order still continues exactly, the dropout draws do not). Exactly means bit for bit on
the CPU; CUDA's atomic additions (in the backward pass of grid sampling, say) are not
deterministic, so a GPU run repeats itself only up to rounding. Only rank 0 prints and
writes checkpoints; validation frames are shared out among the ranks and their
confusion matrices summed. Without torchrun the same command trains in one process::

    # one machine, 4 GPUs (a step = 4 x batch_size samples)
    torchrun --nproc_per_node 4 -m voxformer_edu train --stage 2 --preset paper \\
        --dataset ROOT --train-sequences 00 01 02 03 04 05 06 07 09 10 --val-sequences 08 \\
        --proposals PROPOSALS --pretrained resnet50-0676ba61.pth --out checkpoints/stage2

    # two machines of 4 GPUs: the same command on both, --node_rank 0 on the machine at
    # HOST and --node_rank 1 on the other; OUT on a shared filesystem (rank 0 writes it,
    # every rank reads it on --resume)
    torchrun --nnodes 2 --node_rank 0 --nproc_per_node 4 --master_addr HOST --master_port 29500 \\
        -m voxformer_edu train --stage 2 ...

    # the same without fixing the node ranks (c10d rendezvous; run it on both machines)
    torchrun --nnodes 2 --nproc_per_node 4 --rdzv_backend c10d --rdzv_endpoint HOST:29500 \\
        --rdzv_id stage2 -m voxformer_edu train --stage 2 ...

    # two CPU processes (gloo), to try it on a laptop
    OMP_NUM_THREADS=1 torchrun --nproc_per_node 2 -m voxformer_edu train --stage 1 ...

`python -m torch.distributed.run` is the same as `torchrun`.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as tdist
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm

from voxformer_edu import geometry, kitti, losses, metrics
from voxformer_edu.data import OFFSETS_S, SemanticKittiSSC
from voxformer_edu.model import VoxFormer, VoxFormerConfig, upsample_to_benchmark
from voxformer_edu.occupancy import OccupancyConfig, OccupancyNet, predict_occupancy
from voxformer_edu.queries import QUERY_GRID

PROPOSAL_BYTES = QUERY_GRID[0] * QUERY_GRID[1] * QUERY_GRID[2] // 8  # 32,768: one packed M_out
CLASS_WEIGHTS = ("semantickitti", "dataset")  # the sources of Eq. 6's class weights


@dataclass
class TrainConfig:
    """What to train on and how; the model's own shape lives in its stage's config.

    The defaults are the paper's optimiser and schedule. The presets `paper()` and
    `tiny()` differ in the model size and in stage 2's class weights (Eq. 6): `paper`
    uses "semantickitti", the voxel counts of SemanticKITTI's training split that
    the release hard-codes (`losses.SEMANTIC_KITTI_FREQUENCIES`): on that dataset they are
    the training targets' own frequencies, and counting them again would read every label
    file first. `tiny` uses "dataset", the counts of the training targets at the output
    grid (`losses.frequencies_from_targets`): the tiny model trains on the synthetic scenes
    of `synth` and the bundled sample, whose class mix is not KITTI's.
    """

    stage: int = 1  # 1: occupancy network Θ_occ; 2: VoxFormer (images + M_out -> classes)
    semantic: bool = False  # stage 1: 20 classes from M_in alone with stage 2's loss (the LMSCNet* baseline)
    preset: str = "tiny"  # model size: "tiny" or "paper" (the stage config's classmethods)
    dataset: str = "data"  # SemanticKITTI-layout root
    train_sequences: tuple[str, ...] = ("00",)  # sequences to train on
    val_sequences: tuple[str, ...] = ()  # sequences to validate on (none: no validation)
    depth_dir: str = "depth"  # per-frame depth maps (.npy) under each sequence (stage 1, and stage 2's M_in)
    steps: int = 1000  # optimiser steps in all
    batch_size: int = 1  # samples per step and process (a step sees batch_size x world size)
    lr: float = 2e-4  # peak learning rate (paper: 2e-4)
    weight_decay: float = 0.01  # AdamW weight decay
    grad_clip: float = 35.0  # max gradient norm (the release's value)
    warmup_steps: int = 500  # linear warm-up from lr/3 to lr, then cosine down to lr * min_lr_ratio
    min_lr_ratio: float = 1e-3  # final learning rate as a fraction of lr
    pos_weight: float | None = None  # stage 1: weight of occupied voxels in the BCE (None: 1)
    seed: int = 0  # seeds the model's initialisation, the batch order and dropout
    checkpoint_every: int = 100  # steps between checkpoints
    val_every: int = 500  # steps between validations (also at the end)
    out: str = "checkpoints/run"  # folder of checkpoint.pt and the final model.pt
    temporal: bool = False  # stage 2: VoxFormer-T (current + 4 earlier images) instead of VoxFormer-S
    stage1_checkpoint: str | None = None  # stage 2: stage-1 model.pt giving M_out from M_in (or proposals_dir)
    proposals_dir: str | None = None  # stage 2: root of sequences/XX/proposals/NNNNNN.bin (or stage1_checkpoint)
    class_weights: str = "semantickitti"  # stage 2: Eq. 6's w_c from "semantickitti" or "dataset" (see above)
    pretrained: str | None = None  # stage 2, paper preset: local torchvision ResNet-50 weights (.pth)

    @classmethod
    def paper(cls, **overrides) -> "TrainConfig":
        """The paper's models and recipe; stage 2 weighs classes by SemanticKITTI's table."""
        return cls(**{"preset": "paper", "class_weights": "semantickitti", **overrides})

    @classmethod
    def tiny(cls, **overrides) -> "TrainConfig":
        """The tiny models (CPU-sized); stage 2 weighs classes by the training targets."""
        return cls(**{"preset": "tiny", "class_weights": "dataset", **overrides})


def check_config(cfg: TrainConfig) -> None:
    """Errors that would otherwise surface late (after the data is prepared), by field."""
    if cfg.stage not in (1, 2):
        raise ValueError(f"TrainConfig.stage must be 1 or 2, got {cfg.stage!r}")
    if cfg.preset not in ("tiny", "paper"):
        raise ValueError(f"TrainConfig.preset must be 'tiny' or 'paper', got {cfg.preset!r}")
    if cfg.class_weights not in CLASS_WEIGHTS:
        raise ValueError(f"TrainConfig.class_weights must be one of {CLASS_WEIGHTS}, got {cfg.class_weights!r}")
    if cfg.stage == 1:
        extra = [name for name in ("temporal", "stage1_checkpoint", "proposals_dir", "pretrained")
                 if getattr(cfg, name) not in (None, False)]
        if extra:
            raise ValueError(f"TrainConfig: {extra} apply to stage 2 only")
        if cfg.semantic and cfg.pos_weight is not None:
            raise ValueError("TrainConfig.pos_weight: the occupancy BCE's weight; a semantic stage 1 trains with stage 2's loss")
        return
    if cfg.semantic:
        raise ValueError("TrainConfig.semantic applies to stage 1 only (stage 2 is semantic anyway)")
    if (cfg.stage1_checkpoint is None) == (cfg.proposals_dir is None):
        raise ValueError("TrainConfig: stage 2 needs exactly one source of M_out, stage1_checkpoint or proposals_dir")
    if cfg.pretrained is not None and cfg.preset != "paper":
        raise ValueError("TrainConfig.pretrained: only the paper preset's ResNet-50 loads torchvision weights")


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate of optimiser step `step` (0-based): linear warm-up, then cosine."""
    if step < cfg.warmup_steps:
        return cfg.lr * (1 / 3 + (2 / 3) * step / cfg.warmup_steps)
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


# ----------------------------------------------------------------------------------------
# Processes: one, or a torchrun job


@dataclass
class World:
    """Where this process stands among the processes of a run (rank 0 of 1 without torchrun)."""

    rank: int = 0  # this process's rank, 0..size-1
    size: int = 1  # number of processes (world size)
    device: torch.device = torch.device("cpu")  # where this process computes
    owns_group: bool = False  # this module started the process group (and ends it)

    @property
    def main(self) -> bool:
        """Rank 0: the process that prints and writes checkpoints."""
        return self.rank == 0


def _launched() -> bool:
    """True inside a torchrun job (or any launch that sets the env:// variables)."""
    return all(k in os.environ for k in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"))


def _device(device: str | None) -> torch.device:
    """`device`, or CUDA when available, else the CPU."""
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def setup_world(device: str | None = None) -> World:
    """Join the torchrun job this process belongs to, if any.

    Args:
        device: "cpu", "cuda" or "cuda:N" for a single process; None: CUDA when available.
            Under torchrun each process takes GPU LOCAL_RANK when CUDA is available
            (NCCL) and the CPU otherwise, or when `device` is "cpu" (gloo).

    Returns:
        `World` of this process.
    """
    if not _launched() and not tdist.is_initialized():
        return World(device=_device(device))
    use_cuda = torch.cuda.is_available() and device != "cpu"
    owns = not tdist.is_initialized()
    if owns:
        tdist.init_process_group("nccl" if use_cuda else "gloo")  # env://, as torchrun sets it
    if use_cuda:
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    return World(tdist.get_rank(), tdist.get_world_size(), dev, owns)


def _sum_over_ranks(array: np.ndarray, world: World) -> np.ndarray:
    """Elementwise sum of a numpy array over every process (itself in a single process)."""
    if world.size == 1:
        return array
    tensor = torch.from_numpy(np.ascontiguousarray(array)).to(world.device)
    tdist.all_reduce(tensor)
    return tensor.cpu().numpy()


def _mean_over_ranks(tensor: torch.Tensor, world: World) -> torch.Tensor:
    """Mean of a tensor over every process."""
    tensor = tensor.detach().clone()
    if world.size > 1:
        tdist.all_reduce(tensor)
        tensor /= world.size
    return tensor


def _check_replicas(model: torch.nn.Module, world: World) -> None:
    """Raise when the processes' parameters differ (gradients not synchronised): every rank
    compares a float64 sum and sum of squares of each parameter with rank 0's."""
    if world.size == 1:
        return
    params = [p.detach().double() for p in model.parameters()]
    mine = torch.stack([torch.stack([p.sum(), (p * p).sum()]) for p in params])  # (n_params, 2)
    every = [torch.empty_like(mine) for _ in range(world.size)]
    tdist.all_gather(every, mine)
    for rank, theirs in enumerate(every[1:], start=1):
        if not torch.equal(theirs, every[0]):
            name = [n for (n, _), a, b in zip(model.named_parameters(), theirs, every[0]) if not torch.equal(a, b)][0]
            raise RuntimeError(f"DistributedDataParallel: rank {rank}'s parameter {name!r} differs from rank 0's")


def _barrier(world: World) -> None:
    """Wait for every process (after rank 0 writes a file the others may read)."""
    if world.size > 1:
        tdist.barrier()


def _broadcast_buffers(model: torch.nn.Module, world: World) -> None:
    """Rank 0's buffers (BatchNorm's running statistics) to every rank, as
    DistributedDataParallel does before each forward: validation needs them too."""
    if world.size > 1:
        for buffer in model.buffers():
            tdist.broadcast(buffer, 0)


def _rng_state(world: World) -> dict:
    """This process's random-number state (CPU and, on a GPU, CUDA)."""
    cuda = torch.cuda.get_rng_state(world.device) if world.device.type == "cuda" else None
    return {"cpu": torch.get_rng_state(), "cuda": cuda}


def _gather_rng(world: World) -> list[dict]:
    """Every rank's random-number state, in rank order."""
    if world.size == 1:
        return [_rng_state(world)]
    states = [None] * world.size
    tdist.all_gather_object(states, _rng_state(world))
    return [{k: None if v is None else v.cpu() for k, v in s.items()} for s in states]


def _restore_rng(saved: list[dict], world: World, cfg: TrainConfig, step: int) -> None:
    """Restore this rank's saved random-number state; with another number of processes
    than the checkpoint's, draw from a fresh seed instead (and say so)."""
    if len(saved) == world.size:
        torch.set_rng_state(saved[world.rank]["cpu"])
        if saved[world.rank]["cuda"] is not None and world.device.type == "cuda":
            torch.cuda.set_rng_state(saved[world.rank]["cuda"], world.device)
        return
    torch.manual_seed(cfg.seed + 1_000_003 * (step + 1) + world.rank)
    if world.main:
        print(f"resume: checkpoint of {len(saved)} process(es), now {world.size}: "
              "the sample order continues exactly, the dropout draws do not")


# ----------------------------------------------------------------------------------------
# Data


class EpochSampler(torch.utils.data.Sampler):
    """Indices of a dataset in the order of global sample `start` onwards.

    Epoch e is a permutation drawn from `seed + e`, so the order at any point of training
    is a function of (seed, position) alone: a resumed run continues exactly. Under
    DistributedDataParallel rank r of `world_size` takes the global positions
    start + r, start + r + world_size, ... (the `DistributedSampler` rule, rank::world_size).
    """

    def __init__(self, n: int, seed: int, start: int = 0, rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"EpochSampler: rank must lie in 0..{world_size - 1}, got {rank}")
        self.n, self.seed, self.start, self.rank, self.world_size = n, seed, start, rank, world_size

    def _global(self):
        position = self.start
        while True:
            epoch, offset = divmod(position, self.n)
            order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + epoch))
            for i in order[offset:].tolist():
                yield i
            position = (epoch + 1) * self.n

    def __iter__(self):
        for k, i in enumerate(self._global()):
            if k % self.world_size == self.rank:
                yield i


def m_in_of(item: dict) -> np.ndarray:
    """M_in (Eq. 1): the voxelized pseudo point cloud of an item's depth map, bool (256, 256, 32)."""
    return geometry.voxelize(geometry.depth_to_lidar(item["depth"], item["P2"], item["Tr"]))


class Stage1Frames(Dataset):
    """Stage-1 pairs (M_in, 1:2 target), computed once per frame and kept in memory.

    M_in is the voxelized pseudo point cloud of the frame's depth map (Eq. 1); the
    target is the 1:2 train-id grid (`kitti.downsample_target`), 255 ignored.
    Items: {"m_in": bool (256, 256, 32), "target_1_2": uint8 (128, 128, 16)}, and with
    `full_target` also "target": uint8 (256, 256, 32), the benchmark grid (2 MB a frame).
    """

    def __init__(self, root, sequences, depth_dir: str = "depth", progress: bool = True, full_target: bool = False):
        frames = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False)
        keys = ("target_1_2", "target") if full_target else ("target_1_2",)
        self.items = []
        for i in tqdm(range(len(frames)), desc="preparing frames", unit="frame", disable=not progress):
            item = frames[i]
            self.items.append({"m_in": m_in_of(item), **{k: item[k] for k in keys}})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def proposals_path(root, sequence, frame: int) -> Path:
    """ROOT/sequences/XX/proposals/NNNNNN.bin, where `predict_proposals` writes M_out."""
    return kitti.sequence_dir(root, sequence) / "proposals" / f"{kitti.frame_name(frame)}.bin"


def write_proposals(path, m_out) -> None:
    """Write M_out, bool (or 0/1) array/tensor of shape (128, 128, 16), as packed bits.

    The layout of SemanticKITTI's voxel files (`kitti.write_bin`) on the query grid:
    128·128·16 bits MSB-first in 32,768 bytes, voxel k = x·128·16 + y·16 + z at
    (byte[k // 8] >> (7 - k % 8)) & 1. The file is written atomically.
    """
    m_out = m_out.detach().cpu().numpy() if isinstance(m_out, torch.Tensor) else np.asarray(m_out)
    kitti.write_bin(path, m_out, shape=QUERY_GRID)


def read_proposals(path) -> np.ndarray:
    """Read a file of `write_proposals`: bool array (128, 128, 16), indexed [x, y, z]."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: proposals file not found (write them with `voxformer-edu predict --stage 1`)")
    return kitti.read_bin(path, shape=QUERY_GRID)


@torch.no_grad()
def occupancy_of(stage1: torch.nn.Module, item: dict) -> torch.Tensor:
    """M_out = Θ_occ(M_in) of one item with a depth map: bool (128, 128, 16) on the CPU."""
    if stage1.config.classes != 2:
        raise ValueError("a semantic stage-1 network (the LMSCNet* baseline) predicts classes, not M_out; "
                         "give the occupancy network")
    device = next(stage1.parameters()).device
    m_in = torch.from_numpy(m_in_of(item))[None].to(device)  # (1, 256, 256, 32)
    return predict_occupancy(stage1(m_in))[0].cpu()  # (128, 128, 16)


class Stage2Frames(Dataset):
    """Stage-2 samples: the images of the frames, calibration, poses, targets and M_out.

    Args:
        root: dataset root holding `sequences/`.
        sequences: sequence ids.
        frame_offsets: frames per item relative to the labelled one (`data.OFFSETS_S`/_T).
        stage1: a stage-1 network (eval mode); M_out of every frame is computed once here,
            from the depth maps in `depth_dir`, and kept as packed bits (32 KB a frame).
        proposals_dir: root of the files of `write_proposals` instead of `stage1`.
        depth_dir: folder of depth maps under each sequence (with `stage1`).
        targets: read the ground truth (False for frames without labels).
        world: the processes sharing out the M_out computation (each its rank::size frames).
        progress: show a progress bar while computing M_out.

    Items: the `data.SemanticKittiSSC` item ("images" uint8 (T, 370, 1220, 3), "P2",
    "Tr", "lidar_to_frame" (T, 4, 4), "target", "target_1_2", "sequence", "frame", ...)
    plus "m_out": bool (128, 128, 16).
    """

    def __init__(self, root, sequences, frame_offsets=OFFSETS_S, stage1: torch.nn.Module | None = None,
                 proposals_dir=None, depth_dir: str = "depth", targets: bool = True, world: World | None = None,
                 progress: bool = True):
        if (stage1 is None) == (proposals_dir is None):
            raise ValueError("Stage2Frames: pass exactly one source of M_out, stage1 or proposals_dir")
        self.frames = SemanticKittiSSC(root, sequences, frame_offsets, depth_dir=None, targets=targets)
        self.proposals_dir = None if proposals_dir is None else Path(proposals_dir)
        self.packed = None
        if stage1 is not None:
            world = world or World()
            depth = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False, targets=targets)
            packed = np.zeros((len(depth), PROPOSAL_BYTES), np.uint8)  # (n, 32768), this rank's rows filled
            mine = range(world.rank, len(depth), world.size)
            for i in tqdm(mine, desc="stage 1 -> M_out", unit="frame", disable=not progress):
                packed[i] = kitti.pack_bits(occupancy_of(stage1, depth[i]).numpy())
            self.packed = _sum_over_ranks(packed, world)  # every rank's rows, in every rank

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        item = self.frames[i]
        if self.packed is not None:
            item["m_out"] = kitti.unpack_bits(self.packed[i], QUERY_GRID)
        else:
            item["m_out"] = read_proposals(proposals_path(self.proposals_dir, item["sequence"], item["frame"]))
        return item


def _has_labels(root, sequence) -> bool:
    return (kitti.sequence_dir(root, sequence) / "voxels").is_dir()


def stage2_class_weights(cfg: TrainConfig, frames: SemanticKittiSSC, key: str, world: World | None = None) -> torch.Tensor:
    """Eq. 6's class weights w_c for `cfg.class_weights` (see `TrainConfig`).

    Args:
        cfg: the run's configuration.
        frames: the training frames (read for "dataset" only; images need not be read).
        key: the item's target on the grid the loss sees, "target" or "target_1_2" (`target_key`).
        world: the processes sharing out the counting.

    Returns:
        float32 tensor (20,).
    """
    if cfg.class_weights == "semantickitti":
        return losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES)
    world = world or World()
    counts = losses.frequencies_from_targets(frames[i][key] for i in range(world.rank, len(frames), world.size))
    return losses.class_weights(_sum_over_ranks(counts, world))


def _class_weights(cfg: TrainConfig, state: dict | None, key: str, world: World, device) -> torch.Tensor:
    """Eq. 6's weights of a run: those saved in the checkpoint it resumes, else counted."""
    if state is not None and "class_weights" in state:
        return state["class_weights"].to(device)
    labels = SemanticKittiSSC(cfg.dataset, cfg.train_sequences, depth_dir=None, images=False)
    return stage2_class_weights(cfg, labels, key, world).to(device)


# ----------------------------------------------------------------------------------------
# Models and checkpoints


def build_model(cfg: TrainConfig, load_pretrained: bool = True) -> torch.nn.Module:
    """The network of stage `cfg.stage` at `cfg.preset`, freshly initialised.

    Args:
        cfg: the run's configuration (`stage`, `preset`, `temporal`, `pretrained`).
        load_pretrained: load `cfg.pretrained` into the backbone (False when a checkpoint's
            weights follow anyway, so the file need not exist where the model is rebuilt).
    """
    check_config(cfg)
    if cfg.stage == 1:
        occupancy = OccupancyConfig.tiny() if cfg.preset == "tiny" else OccupancyConfig.paper()
        return OccupancyNet(replace(occupancy, classes=kitti.N_CLASSES) if cfg.semantic else occupancy)
    if cfg.preset == "tiny":
        return VoxFormer(VoxFormerConfig.tiny(cfg.temporal))
    return VoxFormer(VoxFormerConfig.paper(cfg.temporal, cfg.pretrained if load_pretrained else None))


def target_key(model: VoxFormer) -> str:
    """The item key of the target on a stage-2 model's output grid."""
    shape = tuple(model.config.output_shape)
    if shape == kitti.GRID_SHAPE:
        return "target"
    if shape == tuple(n // 2 for n in kitti.GRID_SHAPE):
        return "target_1_2"
    raise ValueError(f"no target at the output grid {shape}: train at {kitti.GRID_SHAPE} or at 1:2")


def save_checkpoint(path: Path, payload: dict) -> None:
    """torch.save to a temporary file beside `path`, then rename: never a half-written file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path) -> dict:
    """Load a checkpoint written by `train` (tensors and plain values only)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated or foreign file: say which
        raise ValueError(f"{path}: not a readable voxformer_edu checkpoint ({exc})") from None


def config_of(state: dict) -> TrainConfig:
    """The `TrainConfig` stored in a checkpoint (fields it predates take their defaults)."""
    return TrainConfig(**state["config"])


def model_from_state(state: dict, stage: int | None = None, device=None, source="checkpoint") -> torch.nn.Module:
    """The trained network of a loaded checkpoint, on `device` (default the CPU) in eval mode.

    Args:
        state: what `load_checkpoint` returned.
        stage: refuse a checkpoint of the other stage (None: either).
        device: where the model goes.
        source: the checkpoint's name for error messages.
    """
    cfg = config_of(state)
    if stage is not None and cfg.stage != stage:
        raise ValueError(f"{source}: a stage-{cfg.stage} checkpoint, expected stage {stage}")
    model = build_model(cfg, load_pretrained=False)
    model.load_state_dict(state["model"])
    return model.to(device or "cpu").eval()


def load_model(path, stage: int | None = None, device=None) -> torch.nn.Module:
    """The trained network of a checkpoint written by `train`, on `device` (default the
    CPU) in eval mode: `occupancy.OccupancyNet` (stage 1) or `model.VoxFormer` (stage 2);
    with `stage`, a checkpoint of the other stage is refused."""
    return model_from_state(load_checkpoint(path), stage, device, source=str(path))


def _scalar_scores(results: dict, keys=("iou", "precision", "recall")) -> dict:
    """{range: {key: float}}, for checkpoints and printing."""
    return {f"{r:g}": {k: float(s[k]) for k in keys} for r, s in results.items()}


# ----------------------------------------------------------------------------------------
# Validation


def _all_reduce_metrics(scores: metrics.RangeMetrics, world: World) -> metrics.RangeMetrics:
    """Sum every range's confusion matrix over the processes."""
    for m in scores.per_range.values():
        m.confusion[:] = _sum_over_ranks(m.confusion, world)
    return scores


@torch.no_grad()
def evaluate_stage1(model: torch.nn.Module, dataset: Dataset, batch_size: int = 1, world: World | None = None) -> dict:
    """Completion scores of M_out and of the raw M_in (at 1:2) against the 1:2 targets,
    and of M_in on the benchmark grid when the items hold the full target.

    Args:
        model: the occupancy network (on any device).
        dataset: `Stage1Frames` (with `full_target` for "m_in_full").
        batch_size: frames per forward pass.
        world: the processes sharing out the frames (rank::size each, matrices summed).

    Returns:
        {"m_out": {range: scores}, "m_in": {range: scores}} with `metrics.RangeMetrics`
        scores (only the completion ones mean anything: the prediction's class 1 is
        "occupied"), plus "m_in_full": M_in (256 x 256 x 32) against "target", the
        raw-depth baseline on the benchmark grid, when the items hold it.
    """
    world = world or World()
    device = next(model.parameters()).device
    was_training = model.training
    model.eval()
    scores = {"m_out": metrics.RangeMetrics(), "m_in": metrics.RangeMetrics()}
    if len(dataset) and "target" in dataset[0]:
        scores["m_in_full"] = metrics.RangeMetrics()
    mine = list(range(world.rank, len(dataset), world.size))
    for start in range(0, len(mine), batch_size):
        batch = default_collate([dataset[i] for i in mine[start:start + batch_size]])
        m_out = predict_occupancy(model(batch["m_in"].to(device))).cpu()
        scores["m_out"].add_batch(m_out.to(torch.uint8), batch["target_1_2"])
        scores["m_in"].add_batch(geometry.downsample_occupancy(batch["m_in"]).to(torch.uint8), batch["target_1_2"])
        if "m_in_full" in scores:
            scores["m_in_full"].add_batch(batch["m_in"].to(torch.uint8), batch["target"])
    model.train(was_training)
    return {name: _all_reduce_metrics(s, world).compute() for name, s in scores.items()}


@torch.no_grad()
def predict_batch(model: torch.nn.Module, batch: dict) -> torch.Tensor:
    """Train ids on the benchmark grid of a semantic model, for a collated batch.

    Args:
        model: `model.VoxFormer` (reads "images", "P2", "Tr", "lidar_to_frame", "m_out"),
            or a semantic `occupancy.OccupancyNet`, the LMSCNet* baseline (reads "m_in").
        batch: collated items of `Stage2Frames` or `Stage1Frames`.

    Returns:
        int64 Tensor of shape (B, 256, 256, 32) giving the argmax class 0..19 of every
        voxel, nearest-upsampled from a coarser output grid, on the model's device.
    """
    if isinstance(model, VoxFormer):
        return model.predict(batch["images"], batch["P2"], batch["Tr"], batch["lidar_to_frame"], batch["m_out"])
    if not isinstance(model, OccupancyNet) or model.config.classes != kitti.N_CLASSES:
        raise ValueError("predict_batch: needs VoxFormer or a semantic (20-class) OccupancyNet")
    m_in = batch["m_in"].to(next(model.parameters()).device)  # (B, 256, 256, 32)
    return upsample_to_benchmark(model(m_in).argmax(1))  # (B, 256, 256, 32)


@torch.no_grad()
def evaluate_ssc(model: torch.nn.Module, dataset: Dataset, world: World | None = None, progress: bool = False) -> dict:
    """The benchmark's scores of a semantic model on the 256 x 256 x 32 grid.

    Predictions are `predict_batch` (nearest-upsampled to the benchmark grid for a
    coarser output) in eval mode, against the full target, accumulated over the frames.

    Args:
        model: `model.VoxFormer`, or the LMSCNet* baseline (on any device).
        dataset: `Stage2Frames` (VoxFormer) or `Stage1Frames(full_target=True)`, with targets.
        world: the processes sharing out the frames (rank::size each, matrices summed).
        progress: show a progress bar.

    Returns:
        {range_m: `metrics.SSCMetrics.compute()` dict} for 12.8, 25.6 and 51.2 m.
    """
    world = world or World()
    was_training = model.training
    model.eval()
    scores = metrics.RangeMetrics()
    for i in tqdm(range(world.rank, len(dataset), world.size), desc="validation", unit="frame", disable=not progress):
        batch = default_collate([dataset[i]])
        scores.add_batch(predict_batch(model, batch).cpu(), batch["target"])
    model.train(was_training)
    return _all_reduce_metrics(scores, world).compute()


def evaluate_checkpoint(checkpoint, dataset, sequences, stage1_checkpoint=None, depth_dir: str = "depth",
                        device: str | None = None, progress: bool = False) -> dict:
    """The benchmark's scores of a trained semantic model on labelled sequences.

    Args:
        checkpoint: a stage-2 checkpoint (VoxFormer) or a semantic stage-1 one (LMSCNet*).
        dataset: dataset root with the sequences' images, depth maps and voxels/.
        sequences: sequence ids.
        stage1_checkpoint: VoxFormer's M_out source; None: the stage-1 checkpoint it was
            trained with (its `stage1_checkpoint`; a training on proposal files needs this).
        depth_dir: folder of depth maps under each sequence.
        device: where the models run (None: CUDA when available).
        progress: show progress bars.

    Returns:
        {range_m: `metrics.SSCMetrics.compute()` dict} for 12.8, 25.6 and 51.2 m.
    """
    device = _device(device)
    state = load_checkpoint(checkpoint)
    cfg = config_of(state)
    if cfg.stage == 1:
        if not cfg.semantic:
            raise ValueError(f"{checkpoint}: an occupancy network; score it with `evaluate_stage1`")
        frames = Stage1Frames(dataset, sequences, depth_dir, progress, full_target=True)
        return evaluate_ssc(model_from_state(state, 1, device), frames, progress=progress)
    model = model_from_state(state, 2, device, source=str(checkpoint))
    stage1_checkpoint = stage1_checkpoint or cfg.stage1_checkpoint
    if stage1_checkpoint is None:
        raise ValueError(f"{checkpoint}: trained on proposal files; pass the stage-1 checkpoint that gives M_out")
    stage1 = load_model(stage1_checkpoint, 1, device)
    frames = Stage2Frames(dataset, sequences, model.config.frame_offsets, stage1, depth_dir=depth_dir, progress=progress)
    return evaluate_ssc(model, frames, progress=progress)


# ----------------------------------------------------------------------------------------
# Losses


def stage2_loss(logits: torch.Tensor, target: torch.Tensor, class_weights: torch.Tensor) -> dict[str, torch.Tensor]:
    """The release's stage-2 loss: ce_ssc + sem_scal + geo_scal (weights 1).

    Args:
        logits: Tensor of shape (B, 20, X, Y, Z) giving the model's class scores.
        target: integer Tensor of shape (B, X, Y, Z) giving train ids, 255 ignored.
        class_weights: Tensor of shape (20,) giving Eq. 6's w_c.

    Returns:
        {"loss": the sum, "ce_ssc", "sem_scal", "geo_scal": its terms}, scalar tensors.
    """
    parts = {
        "ce_ssc": losses.ce_ssc_loss(logits, target, class_weights),
        "sem_scal": losses.sem_scal_loss(logits, target),
        "geo_scal": losses.geo_scal_loss(logits, target),
    }
    return {"loss": sum(parts.values()), **parts}


# ----------------------------------------------------------------------------------------
# The loop


def train(cfg: TrainConfig, resume: bool = False, stop_at: int | None = None, progress: bool = True,
          device: str | None = None, workers: int = 0) -> dict:
    """Train stage `cfg.stage`; return the last checkpoint's contents.

    Under torchrun every process calls this (see the module docstring); each returns its
    own replica's state, identical on every rank.

    Args:
        cfg: the run's configuration.
        resume: continue from `cfg.out/checkpoint.pt` (saved with the same config).
        stop_at: leave after this step with a checkpoint, as an interrupted run would
            (the schedule still runs to `cfg.steps`; resume to finish).
        progress: show progress bars (rank 0 only).
        device: "cpu", "cuda" or "cuda:N" for a single process; None: CUDA when
            available. Under torchrun: GPU LOCAL_RANK, or the CPU when CUDA is not
            available or `device` is "cpu".
        workers: DataLoader worker processes reading the stage-2 images (0: in this
            process); they change nothing in the result.
    """
    check_config(cfg)
    world = setup_world(device)
    try:
        return _train(cfg, world, resume, stop_at, progress and world.main, workers)
    finally:
        if world.owns_group:
            tdist.destroy_process_group()


def _train(cfg: TrainConfig, world: World, resume: bool, stop_at: int | None, progress: bool, workers: int) -> dict:
    out, device = Path(cfg.out), world.device

    # 1. The model (the same initialisation on every rank) and its optimiser.
    torch.manual_seed(cfg.seed)
    net = build_model(cfg).to(device)
    if world.rank > 0:  # rank 0 keeps a single process's stream; the others draw their own dropout
        torch.manual_seed(cfg.seed + 1_000_003 * world.rank)
    optimizer = torch.optim.AdamW([p for p in net.parameters() if p.requires_grad], lr=cfg.lr,
                                  weight_decay=cfg.weight_decay)
    step, samples, history, state = 0, 0, [], None  # samples: position in the global sample order
    if resume:
        state = load_checkpoint(out / "checkpoint.pt")
        if "samples" not in state:
            raise ValueError(f"{out / 'checkpoint.pt'}: written by an older trainer without the sample position; "
                             "start the run again")
        saved = asdict(config_of(state))
        if saved != asdict(cfg):
            changed = sorted(k for k in saved if saved[k] != asdict(cfg)[k])
            raise ValueError(f"{out / 'checkpoint.pt'}: saved with a different config ({changed}); resume needs the same")
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, samples, history = state["step"], state["samples"], list(state["history"])

    # 2. The data: M_in and targets (stage 1); images, M_out and targets (stage 2).
    if cfg.stage == 1:
        train_set = Stage1Frames(cfg.dataset, cfg.train_sequences, cfg.depth_dir, progress)
        val_set = None
        if cfg.val_sequences:
            val_set = Stage1Frames(cfg.dataset, cfg.val_sequences, cfg.depth_dir, progress, full_target=cfg.semantic)
        key, weights = "target_1_2", None
        if cfg.semantic:
            weights = _class_weights(cfg, state, key, world, device)
    else:
        stage1 = load_model(cfg.stage1_checkpoint, 1, device) if cfg.stage1_checkpoint else None
        offsets = net.config.frame_offsets

        def frames(sequences):
            return Stage2Frames(cfg.dataset, sequences, offsets, stage1, cfg.proposals_dir, cfg.depth_dir,
                                world=world, progress=progress)

        train_set = frames(cfg.train_sequences)
        val_set = frames(cfg.val_sequences) if cfg.val_sequences else None
        key = target_key(net)
        weights = _class_weights(cfg, state, key, world, device)
    if len(train_set) == 0:
        raise ValueError(f"{cfg.dataset}: no labelled frames in sequences {cfg.train_sequences}")
    sampler = EpochSampler(len(train_set), cfg.seed, start=samples, rank=world.rank, world_size=world.size)
    loader = torch.utils.data.DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler,
                                         num_workers=workers, pin_memory=device.type == "cuda")
    batches = iter(loader)  # draws the loader's base seed from torch's generator: before the restore below
    if state is not None:
        _restore_rng(state["rng"], world, cfg, step)

    # 3. DistributedDataParallel averages the gradients of the ranks in backward.
    model = net
    if world.size > 1:
        model = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)

    def checkpoint() -> dict:
        _check_replicas(net, world)
        payload = {"config": asdict(cfg), "model": net.state_dict(), "optimizer": optimizer.state_dict(),
                   "rng": _gather_rng(world), "world_size": world.size, "step": step, "samples": samples,
                   "history": history}
        if weights is not None:
            payload["class_weights"] = weights.cpu()
        return payload

    # 4. The loop.
    model.train()
    bar = tqdm(total=cfg.steps, initial=step, desc=f"stage {cfg.stage}", unit="step", disable=not progress)
    t0, start = time.perf_counter(), step
    last = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    payload = None
    while step < last:
        batch = next(batches)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        target = batch[key].to(device, non_blocking=True)
        if cfg.stage == 1:
            logits = model(batch["m_in"].to(device, non_blocking=True))
            if cfg.semantic:
                parts = stage2_loss(logits, target, weights)
            else:
                parts = {"loss": losses.occupancy_bce_loss(logits, target, pos_weight=cfg.pos_weight)}
        else:
            logits = model(batch["images"].to(device, non_blocking=True), batch["P2"], batch["Tr"],
                           batch["lidar_to_frame"], batch["m_out"].to(device, non_blocking=True))
            parts = stage2_loss(logits, target, weights)
        optimizer.zero_grad(set_to_none=True)
        parts["loss"].backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
        optimizer.step()
        step, samples = step + 1, samples + cfg.batch_size * world.size
        logged = _mean_over_ranks(torch.stack(list(parts.values())), world).tolist()  # the step's loss, all ranks
        history.append({"step": step, **dict(zip(parts, logged))})
        bar.update(1)
        rate = cfg.batch_size * world.size * (step - start) / (time.perf_counter() - t0)
        bar.set_postfix(loss=f"{history[-1]['loss']:.4f}", samples_per_s=f"{rate:.2f}")
        if val_set is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            _broadcast_buffers(net, world)
            if cfg.stage == 1 and not cfg.semantic:
                scores = _scalar_scores(evaluate_stage1(net, val_set, world=world)["m_out"])
            else:
                scores = _scalar_scores(evaluate_ssc(net, val_set, world=world), ("iou", "precision", "recall", "miou"))
            history.append({"step": step, "val": scores})
            line = ", ".join(f"{r} m {100 * s['iou']:.2f}" for r, s in scores.items())
            if cfg.stage == 2 or cfg.semantic:
                line += f"; mIoU {100 * scores['51.2']['miou']:.2f}"
            if world.main:
                bar.write(f"step {step}: val IoU {line}")
        if step % cfg.checkpoint_every == 0 or step == last:
            payload = checkpoint()
            if world.main:
                save_checkpoint(out / "checkpoint.pt", payload)
            _barrier(world)  # no rank goes on before the file is there
    bar.close()
    final = payload if payload is not None and payload["step"] == step else checkpoint()
    if step == cfg.steps and world.main:  # the finished model, without optimiser state
        save_checkpoint(out / "model.pt", {k: final[k] for k in ("config", "model", "step", "history")})
    _barrier(world)
    return final


# ----------------------------------------------------------------------------------------
# Export: stage 1's proposals, stage 2's predictions


@torch.no_grad()
def predict_proposals(checkpoint, dataset, sequences, out, depth_dir: str = "depth", device: str | None = None,
                      progress: bool = True) -> list[Path]:
    """Write stage 1's M_out of every frame: OUT/sequences/XX/proposals/NNNNNN.bin.

    Frames are the labelled ones of a sequence with a voxels/ folder, else every 5th
    image. The files (`write_proposals`) are what `TrainConfig.proposals_dir` and
    `predict_labels(proposals_dir=...)` read, so stage 1 runs once per frame.

    Args:
        checkpoint: a stage-1 checkpoint (model.pt or checkpoint.pt).
        dataset: dataset root with sequences/XX/ depth maps and calib.txt.
        sequences: sequence ids.
        out: root to write under (may be the dataset root).
        depth_dir: folder of depth maps under each sequence.
        device: where stage 1 runs (None: CUDA when available).
        progress: show a progress bar.

    Returns:
        The paths written, in order.
    """
    stage1 = load_model(checkpoint, 1, _device(device))
    written = []
    for item in _depth_items(dataset, sequences, depth_dir, "stage 1", progress):
        path = proposals_path(out, item["sequence"], item["frame"])
        write_proposals(path, occupancy_of(stage1, item))
        written.append(path)
    return written


def _depth_items(dataset, sequences, depth_dir: str, desc: str, progress: bool):
    """Items with depth maps (no images) of `predict_*`'s frames, sequence by sequence: the
    labelled ones of a sequence with a voxels/ folder, else every 5th."""
    for sequence in sequences:
        frames = SemanticKittiSSC(dataset, [sequence], depth_dir=depth_dir, images=False,
                                  targets=_has_labels(dataset, sequence))
        for i in tqdm(range(len(frames)), desc=f"{desc}, sequence {sequence}", unit="frame", disable=not progress):
            yield frames[i]


@torch.no_grad()
def predict_labels(checkpoint, dataset, sequences, out, stage1_checkpoint=None, proposals_dir=None,
                   depth_dir: str = "depth", device: str | None = None, progress: bool = True) -> list[Path]:
    """Write stage 2's predictions in the benchmark's submission format:
    OUT/sequences/XX/predictions/NNNNNN.label, raw ids of `VoxFormer.predict`'s
    256 x 256 x 32 train ids (`kitti.train_to_raw`, `kitti.write_label`); for a semantic
    stage-1 checkpoint (the LMSCNet* baseline), those of `predict_batch` on M_in.

    Frames are the labelled ones of a sequence with a voxels/ folder, else every 5th
    image. `voxformer-edu evaluate --predictions OUT` scores them.

    Args:
        checkpoint: a stage-2 checkpoint, or a semantic stage-1 one.
        dataset: dataset root with sequences/XX/ images, calib.txt and poses.txt.
        sequences: sequence ids.
        out: root to write under (may be the dataset root).
        stage1_checkpoint: stage-1 model giving M_out from the depth maps, or
        proposals_dir: root of `predict_proposals`' files; with neither, the source the
            stage-2 checkpoint was trained with.
        depth_dir: folder of depth maps under each sequence (with stage1_checkpoint).
        device: where the models run (None: CUDA when available).
        progress: show a progress bar.

    Returns:
        The paths written, in order.
    """
    device = _device(device)
    state = load_checkpoint(checkpoint)
    cfg = config_of(state)
    if cfg.stage == 1 and cfg.semantic:  # the LMSCNet* baseline: from the depth maps alone
        if stage1_checkpoint is not None or proposals_dir is not None:
            raise ValueError(f"{checkpoint}: the semantic stage-1 baseline reads the depth maps, not M_out")
        return _predict_labels_from_depth(model_from_state(state, 1, device), dataset, sequences, out, depth_dir, progress)
    model = model_from_state(state, 2, device, source=str(checkpoint))
    if stage1_checkpoint is None and proposals_dir is None:
        stage1_checkpoint, proposals_dir = cfg.stage1_checkpoint, cfg.proposals_dir
    if stage1_checkpoint is not None and proposals_dir is not None:
        raise ValueError("predict_labels: pass stage1_checkpoint or proposals_dir, not both")
    stage1 = None if stage1_checkpoint is None else load_model(stage1_checkpoint, 1, device)
    written = []
    for sequence in sequences:
        frames = Stage2Frames(dataset, [sequence], model.config.frame_offsets, stage1, proposals_dir, depth_dir,
                              targets=_has_labels(dataset, sequence), progress=progress)
        for i in tqdm(range(len(frames)), desc=f"stage 2, sequence {sequence}", unit="frame", disable=not progress):
            written.append(_write_prediction(out, model, default_collate([frames[i]])))
    return written


def _predict_labels_from_depth(model, dataset, sequences, out, depth_dir, progress) -> list[Path]:
    """`predict_labels` of the semantic stage-1 baseline: M_in of every frame's depth map."""
    written = []
    for item in _depth_items(dataset, sequences, depth_dir, "LMSCNet*", progress):
        batch = {"m_in": torch.from_numpy(m_in_of(item))[None], "sequence": [item["sequence"]], "frame": [item["frame"]]}
        written.append(_write_prediction(out, model, batch))
    return written


def _write_prediction(out, model, batch) -> Path:
    """OUT/sequences/XX/predictions/NNNNNN.label of a one-item batch, raw ids."""
    labels = predict_batch(model, batch)[0].cpu().numpy()  # (256, 256, 32) train ids
    path = kitti.sequence_dir(out, batch["sequence"][0]) / "predictions" / f"{kitti.frame_name(batch['frame'][0])}.label"
    kitti.write_label(path, kitti.train_to_raw(labels, str(path)))
    return path
