"""Evaluation of trained models with the benchmark's metrics (paper §4.1, `metrics`).

`evaluate_stage1` scores the occupancy network's M_out (and the raw M_in beside it) as
completion; `evaluate_ssc` scores a semantic model (VoxFormer or LMSCNet*) on the
benchmark grid 256 x 256 x 32 per range; `evaluate_checkpoint` does the latter from a
checkpoint file and a SemanticKITTI root. Frames can be shared out among the processes
of a torchrun job (`distributed.World`), whose confusion matrices are then summed.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm

from voxformer_edu import geometry, kitti, metrics
from voxformer_edu.checkpoint import load_checkpoint, load_model, model_from_checkpoint, resolve_recorded_path
from voxformer_edu.distributed import World, default_device, sum_over_ranks
from voxformer_edu.occupancy import predict_occupancy
from voxformer_edu.pipeline import Stage1Frames, Stage2Frames, predict_batch

__all__ = ["scalar_scores", "evaluate_stage1", "evaluate_ssc", "evaluate_checkpoint"]


def scalar_scores(results: dict, keys=("iou", "precision", "recall")) -> dict:
    """{range: {key: float}}, for checkpoints and printing."""
    return {f"{r:g}": {k: float(s[k]) for k in keys} for r, s in results.items()}


def _all_reduce_metrics(scores: metrics.RangeMetrics, world: World) -> metrics.RangeMetrics:
    """Sum every range's confusion matrix over the processes."""
    for m in scores.per_range.values():
        m.confusion[:] = sum_over_ranks(m.confusion, world)
    return scores


@torch.no_grad()
def evaluate_stage1(model: nn.Module, dataset: Dataset, batch_size: int = 1, world: World | None = None) -> dict:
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
def evaluate_ssc(model: nn.Module, dataset: Dataset, world: World | None = None, progress: bool = False) -> dict:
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
    with tqdm(range(world.rank, len(dataset), world.size), desc="validation", unit="frame",
              disable=not progress) as bar:
        for i in bar:
            batch = default_collate([dataset[i]])
            scores.add_batch(predict_batch(model, batch).cpu(), batch["target"])
    model.train(was_training)
    return _all_reduce_metrics(scores, world).compute()


def evaluate_checkpoint(checkpoint, dataset, sequences, stage1_checkpoint=None, depth_dir: str = kitti.DEPTH,
                        device: str | None = None, progress: bool = False, proposals_dir=None) -> dict:
    """The benchmark's scores of a trained semantic model on labelled sequences.

    Args:
        checkpoint: a VoxFormer-S/T or an LMSCNet* checkpoint.
        dataset: dataset root with the sequences' images, depth maps and voxels/.
        sequences: sequence ids.
        stage1_checkpoint: VoxFormer's M_out source; None: `proposals_dir`, else the
            stage-1 checkpoint or proposal files it was trained with (its training config's).
        depth_dir: folder of depth maps under each sequence.
        device: where the models run (None: CUDA when available).
        progress: show progress bars.
        proposals_dir: VoxFormer: root of the sequences' proposal files instead of stage 1.

    Returns:
        {range_m: `metrics.SSCMetrics.compute()` dict} for 12.8, 25.6 and 51.2 m
        (`metrics.check_scored`: an error where no voxel is scored).
    """
    device = default_device(device)
    state = load_checkpoint(checkpoint)
    model = model_from_checkpoint(state, device, str(checkpoint))
    if state["kind"] == "occupancy":
        raise ValueError(f"{checkpoint}: an occupancy network; score it with `evaluate_stage1`")
    split = f"{dataset}, sequences {', '.join(kitti.sequence_names(sequences))}"
    if state["kind"] == "lmscnet":
        frames = Stage1Frames(dataset, sequences, depth_dir, progress, full_target=True)
        results = evaluate_ssc(model, frames, progress=progress)
        metrics.check_scored(results, split)  # no score of a split where none is scored
        return results
    if stage1_checkpoint is None and proposals_dir is None:  # what it was trained with, relative to its folder
        recorded = state.get("train_config", {})
        stage1_checkpoint = resolve_recorded_path(recorded.get("stage1_checkpoint"), checkpoint)
        proposals_dir = resolve_recorded_path(recorded.get("proposals_dir"), checkpoint)
    if (stage1_checkpoint is None) == (proposals_dir is None):
        raise ValueError(f"{checkpoint}: pass one source of M_out, the stage-1 checkpoint or the proposals folder")
    stage1 = None if stage1_checkpoint is None else load_model(stage1_checkpoint, device, kind="occupancy")
    frames = Stage2Frames(dataset, sequences, model.config.frame_offsets, stage1, proposals_dir, depth_dir=depth_dir,
                          progress=progress)
    results = evaluate_ssc(model, frames, progress=progress)
    metrics.check_scored(results, split)
    return results
