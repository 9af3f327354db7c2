"""Predictions written to files, sequence by sequence: stage 1's proposals as packed-bit
files (`predict_proposals`, read back by `kitti.read_proposals`) and the semantic models'
predictions in the benchmark's submission format (`predict_labels`, raw-id `.label` files
that `voxformer-edu evaluate --predictions` scores like the benchmark's own script).

Frames are the labelled ones of a sequence with a voxels/ folder, else every 5th image.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch.utils.data import default_collate
from tqdm import tqdm

from voxformer_edu import geometry, kitti
from voxformer_edu.checkpoint import load_model, load_semantic
from voxformer_edu.data import SemanticKittiSSC, frames_for, m_in_of, m_out_of
from voxformer_edu.distributed import default_device

__all__ = ["predict_proposals", "predict_labels"]


@torch.no_grad()
def predict_proposals(checkpoint, dataset, sequences, out, depth_dir: str = kitti.DEPTH, device: str | None = None,
                      progress: bool = True) -> list[Path]:
    """Write stage 1's M_out of every frame: OUT/sequences/XX/proposals/NNNNNN.bin.

    The files (`kitti.write_proposals`) are what `VoxFormerTraining.m_out` (a folder) and
    `predict_labels(proposals_dir=...)` read, so stage 1 runs once per frame.

    Args:
        checkpoint: an occupancy-network checkpoint (model.pt or checkpoint.pt); None
            writes M_in itself max-pooled to 1:2 (a voxel occupied when any of its eight
            is), the proposals without depth correction of the paper's Table 8.
        dataset: dataset root with sequences/XX/ depth maps and calib.txt.
        sequences: sequence ids.
        out: root to write under (may be the dataset root).
        depth_dir: folder of depth maps under each sequence.
        device: where stage 1 runs (None: CUDA when available).
        progress: show a progress bar.

    Returns:
        The paths written, in order.
    """
    stage1 = None if checkpoint is None else load_model(checkpoint, default_device(device), kind="occupancy")
    written = []
    for sequence in kitti.sequence_names(sequences):
        frames = SemanticKittiSSC(dataset, [sequence], depth_dir=depth_dir, images=False, targets=False,
                                  labelled=kitti.has_labels(dataset, sequence))
        desc = f"{'stage 1' if stage1 else 'M_in'}, sequence {sequence}"
        with tqdm(range(len(frames)), desc=desc, unit="frame", disable=not progress) as bar:
            for i in bar:
                item = frames[i]
                path = kitti.frame_path(out, item["sequence"], kitti.PROPOSALS, item["frame"], ".bin")
                grid = m_in_of(item)  # (256, 256, 32)
                if stage1 is None:
                    kitti.write_proposals(path, geometry.downsample_occupancy(torch.from_numpy(grid)[None])[0])
                else:
                    kitti.write_proposals(path, m_out_of(stage1, grid))  # (128, 128, 16)
                written.append(path)
    return written


@torch.no_grad()
def predict_labels(checkpoint, dataset, sequences, out, stage1_checkpoint=None, proposals_dir=None,
                   depth_dir: str = kitti.DEPTH, device: str | None = None, progress: bool = True) -> list[Path]:
    """Write a semantic model's predictions in the benchmark's submission format:
    OUT/sequences/XX/predictions/NNNNNN.label, the raw ids (`kitti.train_to_raw`,
    `kitti.write_label`) of its 256 x 256 x 32 train ids (`predict_batch`).

    Args:
        checkpoint: a VoxFormer-S/T or LMSCNet* checkpoint.
        dataset: dataset root with sequences/XX/ images, calib.txt and poses.txt.
        sequences: sequence ids.
        out: root to write under (may be the dataset root).
        stage1_checkpoint: for a model that reads M_out (VoxFormer), the occupancy network
            giving it from the depth maps, or
        proposals_dir: the root of `predict_proposals`' files; with neither, the source the
            checkpoint was trained with. LMSCNet* reads M_in and takes neither.
        depth_dir: folder of depth maps under each sequence.
        device: where the models run (None: CUDA when available).
        progress: show a progress bar.

    Returns:
        The paths written, in order.
    """
    model, source = load_semantic(checkpoint, stage1_checkpoint, proposals_dir, default_device(device),
                                  " (predictions of classes; `predict_proposals` writes stage 1's M_out)")
    written = []
    for sequence in kitti.sequence_names(sequences):
        frames = frames_for(model, dataset, [sequence], depth_dir=depth_dir, targets=False,
                            labelled=kitti.has_labels(dataset, sequence), progress=progress, **source)
        with tqdm(range(len(frames)), desc=f"{model.kind}, sequence {sequence}", unit="frame",
                  disable=not progress) as bar:
            for i in bar:
                batch = default_collate([frames[i]])
                labels = model.predict_batch(batch)[0].cpu().numpy()  # (256, 256, 32) train ids
                path = kitti.frame_path(out, batch["sequence"][0], kitti.PREDICTIONS, batch["frame"][0], ".label")
                kitti.write_label(path, kitti.train_to_raw(labels, str(path)))
                written.append(path)
    return written
