"""Training (paper §4.1 "implementation details"): one loop for every stage.

AdamW (lr 2e-4, weight decay 0.01), gradient clipping at 35, a cosine schedule after a
linear warm-up, fixed seeds, periodic validation with the benchmark's metrics, and
checkpoints written atomically (a temporary file, then a rename) that resume exactly:
a resumed run draws the same batches and the same random numbers as an uninterrupted
one. Checkpoints hold only tensors and plain values, so they load with
`torch.load(path, weights_only=True)`.

Stage 1 trains Θ_occ (`occupancy.OccupancyNet`) to map M_in, the voxelized depth, to the
occupancy of the 1:2 ground truth with `losses.occupancy_bce_loss`.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from voxformer_edu import geometry, losses, metrics
from voxformer_edu.data import SemanticKittiSSC
from voxformer_edu.occupancy import OccupancyConfig, OccupancyNet, predict_occupancy


@dataclass
class TrainConfig:
    """What to train on and how; the model's own shape lives in its stage's config."""

    stage: int = 1  # 1: occupancy network Θ_occ
    preset: str = "tiny"  # model size: "tiny" or "paper" (the config's classmethods)
    dataset: str = "data"  # SemanticKITTI-layout root
    train_sequences: tuple[str, ...] = ("00",)  # sequences to train on
    val_sequences: tuple[str, ...] = ()  # sequences to validate on (none: no validation)
    depth_dir: str = "depth"  # per-frame depth maps (.npy) under each sequence
    steps: int = 1000  # optimiser steps in all
    batch_size: int = 1  # samples per step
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


def lr_at(step: int, cfg: TrainConfig) -> float:
    """Learning rate of optimiser step `step` (0-based): linear warm-up, then cosine."""
    if step < cfg.warmup_steps:
        return cfg.lr * (1 / 3 + (2 / 3) * step / cfg.warmup_steps)
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


class EpochSampler(torch.utils.data.Sampler):
    """Indices of a dataset in the order of global sample `start` onwards.

    Epoch e is a permutation drawn from `seed + e`, so the order at any point of training
    is a function of (seed, position) alone: a resumed run continues exactly.
    """

    def __init__(self, n: int, seed: int, start: int = 0):
        self.n, self.seed, self.start = n, seed, start

    def __iter__(self):
        position = self.start
        while True:
            epoch, offset = divmod(position, self.n)
            order = torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed + epoch))
            for i in order[offset:].tolist():
                yield i
            position = (epoch + 1) * self.n


class Stage1Frames(Dataset):
    """Stage-1 pairs (M_in, 1:2 target), computed once per frame and kept in memory.

    M_in is the voxelized pseudo point cloud of the frame's depth map (Eq. 1); the
    target is the 1:2 train-id grid (`kitti.downsample_target`), 255 ignored.
    Items: {"m_in": bool (256, 256, 32), "target_1_2": uint8 (128, 128, 16)}.
    """

    def __init__(self, root, sequences, depth_dir: str = "depth", progress: bool = True):
        frames = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False)
        self.items = []
        for i in tqdm(range(len(frames)), desc="preparing frames", unit="frame", disable=not progress):
            item = frames[i]
            points = geometry.depth_to_lidar(item["depth"], item["P2"], item["Tr"])
            self.items.append({"m_in": geometry.voxelize(points), "target_1_2": item["target_1_2"]})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def build_model(cfg: TrainConfig) -> torch.nn.Module:
    if cfg.stage != 1:
        raise ValueError(f"stage {cfg.stage} is not implemented yet; only stage 1 trains here")
    presets = {"tiny": OccupancyConfig.tiny, "paper": OccupancyConfig.paper}
    if cfg.preset not in presets:
        raise ValueError(f"preset must be one of {list(presets)}, got {cfg.preset!r}")
    return OccupancyNet(presets[cfg.preset]())


def downsample_occupancy(m_in: torch.Tensor) -> torch.Tensor:
    """M_in at 1:2 by the target's rule for a grid without ignored voxels: a 2x2x2 block is
    occupied unless all 8 of its voxels are empty (max-pooling).

    Args:
        m_in: bool Tensor of shape (B, X, Y, Z).

    Returns:
        bool Tensor of shape (B, X/2, Y/2, Z/2).
    """
    return torch.nn.functional.max_pool3d(m_in.float()[:, None], 2)[:, 0] > 0  # (B, X/2, Y/2, Z/2)


@torch.no_grad()
def evaluate_stage1(model: torch.nn.Module, dataset: Dataset, batch_size: int = 1) -> dict:
    """Completion scores of M_out and of the raw M_in (at 1:2) against the 1:2 targets.

    Returns:
        {"m_out": {range: scores}, "m_in": {range: scores}} with `metrics.RangeMetrics`
        scores (only the completion ones mean anything: the prediction's class 1 is
        "occupied").
    """
    was_training = model.training
    model.eval()
    scores = {"m_out": metrics.RangeMetrics(), "m_in": metrics.RangeMetrics()}
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size)
    for batch in loader:
        m_out = predict_occupancy(model(batch["m_in"]))
        scores["m_out"].add_batch(m_out.to(torch.uint8), batch["target_1_2"])
        scores["m_in"].add_batch(downsample_occupancy(batch["m_in"]).to(torch.uint8), batch["target_1_2"])
    model.train(was_training)
    return {name: s.compute() for name, s in scores.items()}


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


def load_model(path) -> torch.nn.Module:
    """The trained network of a checkpoint written by `train`, in eval mode."""
    state = load_checkpoint(path)
    model = build_model(TrainConfig(**state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()


def _scalar_scores(results: dict) -> dict:
    """{range: {iou, precision, recall}} as plain floats, for checkpoints and printing."""
    return {f"{r:g}": {k: float(s[k]) for k in ("iou", "precision", "recall")} for r, s in results.items()}


def train(cfg: TrainConfig, resume: bool = False, stop_at: int | None = None, progress: bool = True) -> dict:
    """Train stage `cfg.stage`; return the last checkpoint's contents.

    Args:
        cfg: the run's configuration.
        resume: continue from `cfg.out/checkpoint.pt` (saved with the same config).
        stop_at: leave after this step with a checkpoint, as an interrupted run would
            (the schedule still runs to `cfg.steps`; resume to finish).
        progress: show progress bars.
    """
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed)
    model = build_model(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    step, history = 0, []
    if resume:
        state = load_checkpoint(out / "checkpoint.pt")
        if state["config"] != asdict(cfg):
            changed = sorted(k for k in state["config"] if state["config"][k] != asdict(cfg).get(k))
            raise ValueError(f"{out / 'checkpoint.pt'}: saved with a different config ({changed}); resume needs the same")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"])
        step, history = state["step"], list(state["history"])

    train_set = Stage1Frames(cfg.dataset, cfg.train_sequences, cfg.depth_dir, progress)
    val_set = Stage1Frames(cfg.dataset, cfg.val_sequences, cfg.depth_dir, progress) if cfg.val_sequences else None
    if len(train_set) == 0:
        raise ValueError(f"{cfg.dataset}: no labelled frames in sequences {cfg.train_sequences}")
    sampler = EpochSampler(len(train_set), cfg.seed, start=step * cfg.batch_size)
    batches = iter(torch.utils.data.DataLoader(train_set, batch_size=cfg.batch_size, sampler=sampler))

    def checkpoint() -> dict:
        return {"config": asdict(cfg), "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "rng": torch.get_rng_state(), "step": step, "history": history}

    model.train()
    bar = tqdm(total=cfg.steps, initial=step, desc=f"stage {cfg.stage}", unit="step", disable=not progress)
    t0, start = time.perf_counter(), step
    last = cfg.steps if stop_at is None else min(cfg.steps, stop_at)
    while step < last:
        batch = next(batches)
        for group in optimizer.param_groups:
            group["lr"] = lr_at(step, cfg)
        logits = model(batch["m_in"])
        loss = losses.occupancy_bce_loss(logits, batch["target_1_2"], pos_weight=cfg.pos_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        step += 1
        history.append({"step": step, "loss": loss.item()})
        bar.update(1)
        rate = cfg.batch_size * (step - start) / (time.perf_counter() - t0)
        bar.set_postfix(loss=f"{history[-1]['loss']:.4f}", samples_per_s=f"{rate:.2f}")
        if val_set is not None and (step % cfg.val_every == 0 or step == cfg.steps):
            scores = _scalar_scores(evaluate_stage1(model, val_set)["m_out"])
            history.append({"step": step, "val": scores})
            bar.write(f"step {step}: val IoU " + ", ".join(f"{r} m {100 * s['iou']:.2f}" for r, s in scores.items()))
        if step % cfg.checkpoint_every == 0 or step == last:
            save_checkpoint(out / "checkpoint.pt", checkpoint())
    bar.close()
    final = checkpoint()
    if step == cfg.steps:  # the finished model, without optimiser state
        save_checkpoint(out / "model.pt", {k: final[k] for k in ("config", "model", "step", "history")})
    return final
