"""Evaluation of trained models with the benchmark's metrics (paper §4.1, `metrics`).

`evaluate` scores any model's prediction (`protocol`: `predict_batch` against the target
it names, `scored_against`) per range: the occupancy network's M_out as completion on the
1:2 grid, a semantic model (VoxFormer or LMSCNet*) on the benchmark grid 256 x 256 x 32.
`evaluate_stage1` scores M_out beside the raw M_in it corrects; `evaluate_checkpoint`
scores a semantic model from its checkpoint file on a SemanticKITTI root. Frames can be
shared out among the processes of a torchrun job (`distributed.World`), whose confusion
matrices are then summed.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm

from voxformer_edu import geometry, kitti, metrics
from voxformer_edu.checkpoint import check_kind, load_semantic
from voxformer_edu.data import frames_for
from voxformer_edu.distributed import World, default_device, sum_over_ranks

__all__ = ["scalar_scores", "evaluate", "evaluate_stage1", "evaluate_checkpoint"]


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
        dataset: `data.Stage1Frames` (with `full_target` for "m_in_full").
        batch_size: frames per forward pass.
        world: the processes sharing out the frames (rank::size each, matrices summed).

    Returns:
        {"m_out": {range: scores}, "m_in": {range: scores}} with `metrics.RangeMetrics`
        scores (only the completion ones mean anything: the prediction's class 1 is
        "occupied"), plus "m_in_full": M_in (256 x 256 x 32) against "target", the
        raw-depth baseline on the benchmark grid, when the items hold it.
    """
    check_kind(model, "occupancy", "evaluate_stage1")
    world = world or World()
    was_training = model.training
    model.eval()
    scores = {"m_out": metrics.RangeMetrics(), "m_in": metrics.RangeMetrics()}
    if len(dataset) and "target" in dataset[0]:
        scores["m_in_full"] = metrics.RangeMetrics()
    mine = list(range(world.rank, len(dataset), world.size))
    for start in range(0, len(mine), batch_size):
        batch = default_collate([dataset[i] for i in mine[start:start + batch_size]])
        m_out = model.predict_batch(batch).cpu()  # (B, 128, 128, 16)
        scores["m_out"].add_batch(m_out.to(torch.uint8), batch["target_1_2"])
        scores["m_in"].add_batch(geometry.downsample_occupancy(batch["m_in"]).to(torch.uint8), batch["target_1_2"])
        if "m_in_full" in scores:
            scores["m_in_full"].add_batch(batch["m_in"].to(torch.uint8), batch["target"])
    model.train(was_training)
    return {name: _all_reduce_metrics(s, world).compute() for name, s in scores.items()}


@torch.no_grad()
def evaluate(model: nn.Module, dataset: Dataset, world: World | None = None, progress: bool = False) -> dict:
    """The benchmark's scores of a model's prediction (`model.predict_batch`, in eval mode)
    against the target it names (`model.scored_against`), accumulated over the frames.

    Args:
        model: any model of `checkpoint.MODELS` (on any device).
        dataset: its frames with that target (`data.frames_for(model, ..., keys=(model.scored_against,))`).
        world: the processes sharing out the frames (rank::size each, matrices summed).
        progress: show a progress bar.

    Returns:
        {range_m: `metrics.SSCMetrics.compute()` dict} for 12.8, 25.6 and 51.2 m: for a
        semantic model on the benchmark grid 256 x 256 x 32; for the occupancy network, M_out
        as completion on the 1:2 grid (its class 1 is "occupied").
    """
    world = world or World()
    was_training = model.training
    model.eval()
    scores = metrics.RangeMetrics()
    with tqdm(range(world.rank, len(dataset), world.size), desc="validation", unit="frame",
              disable=not progress) as bar:
        for i in bar:
            batch = default_collate([dataset[i]])
            scores.add_batch(model.predict_batch(batch).cpu().to(torch.uint8), batch[model.scored_against])
    model.train(was_training)
    return _all_reduce_metrics(scores, world).compute()


def evaluate_checkpoint(checkpoint, dataset, sequences, stage1_checkpoint=None, depth_dir: str = kitti.DEPTH,
                        device: str | None = None, progress: bool = False, proposals_dir=None) -> dict:
    """The benchmark's scores of a trained semantic model on labelled sequences.

    Args:
        checkpoint: a VoxFormer-S/T or an LMSCNet* checkpoint.
        dataset: dataset root with the sequences' images, depth maps and voxels/.
        sequences: sequence ids.
        stage1_checkpoint: for a model that reads M_out (VoxFormer), the occupancy network
            giving it; None: `proposals_dir`, else the stage-1 checkpoint or proposal files it
            was trained with (its training config's). LMSCNet* reads M_in and takes neither.
        depth_dir: folder of depth maps under each sequence.
        device: where the models run (None: CUDA when available).
        progress: show progress bars.
        proposals_dir: VoxFormer: root of the sequences' proposal files instead of stage 1.

    Returns:
        {range_m: `metrics.SSCMetrics.compute()` dict} for 12.8, 25.6 and 51.2 m
        (`metrics.check_scored`: an error where no voxel is scored).
    """
    model, source = load_semantic(checkpoint, stage1_checkpoint, proposals_dir, default_device(device),
                                  " (score an occupancy network with `evaluate_stage1`)")
    frames = frames_for(model, dataset, sequences, keys=(model.scored_against,), depth_dir=depth_dir,
                        progress=progress, **source)
    results = evaluate(model, frames, progress=progress)
    metrics.check_scored(results, f"{dataset}, sequences {', '.join(kitti.sequence_names(sequences))}")
    return results
