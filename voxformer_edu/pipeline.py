"""The pipeline between the trained models and their users (paper Fig. 2, end to end).

    depth map --Eq. 1--> pseudo points --voxelize--> M_in --Θ_occ--> M_out --Eq. 2-5--> classes

For one frame: `m_in` (a depth map to M_in), `m_out` (stage 1's occupancy), and
`predict_frame` (the 256 x 256 x 32 train ids of VoxFormer-S/T or of the LMSCNet*
baseline). For sequences of a SemanticKITTI root: the datasets that feed the trainer and
the evaluation (`Stage1Frames`: M_in and targets; `Stage2Frames`: images, cameras,
targets and M_out), `predict_batch` on their batches, and the exports, stage 1's
proposals as packed-bit files (`predict_proposals`, `write_proposals`, `read_proposals`)
and stage 2's predictions as the benchmark's raw-id `.label` files (`predict_labels`).
`load_model` rebuilds any committed model from its file alone (`checkpoint`).

Everything here only uses trained models; training lives in `train`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm

from voxformer_edu import geometry, kitti
from voxformer_edu.checkpoint import load_checkpoint, load_model, model_from_checkpoint, resolve_recorded_path
from voxformer_edu.data import SemanticKittiSSC
from voxformer_edu.distributed import World, default_device, sum_over_ranks
from voxformer_edu.geometry import Camera
from voxformer_edu.grid import QUERY_GRID
from voxformer_edu.model import VoxFormer, upsample_to_benchmark
from voxformer_edu.occupancy import OccupancyNet, predict_occupancy

__all__ = [
    "load_model", "m_in", "m_out", "predict_frame", "camera_of", "predict_batch", "Stage1Frames", "Stage2Frames",
    "write_proposals", "read_proposals", "predict_proposals", "predict_labels",
]

PROPOSAL_BYTES = QUERY_GRID.n_voxels // 8  # 32,768: one packed M_out


# ----------------------------------------------------------------------------------------
# One frame


def _crop(array: np.ndarray, name: str) -> np.ndarray:
    """The paper's top-left 370 x 1220 crop of a full KITTI image or depth map."""
    h, w = kitti.IMAGE_CROP
    array = np.asarray(array)
    if array.ndim < 2 or array.shape[0] < h or array.shape[1] < w:
        raise ValueError(f"{name}: shape {array.shape} is smaller than the {h} x {w} crop (rows x cols)")
    return np.ascontiguousarray(array[:h, :w])


def m_in(depth: np.ndarray, calib: dict) -> np.ndarray:
    """M_in (Eq. 1 and §3.3): camera 2's depth map back-projected and voxelized.

    Args:
        depth: float array (H, W) giving camera 2's depth in metres, 0 = none; cropped
            to the paper's 370 x 1220 when larger.
        calib: `kitti.read_calib`'s dict (its "P2" and "Tr" are used).

    Returns:
        bool array (256, 256, 32), indexed [x, y, z] in the LiDAR frame.
    """
    depth = _crop(np.asarray(depth, dtype=np.float32), "depth")
    return geometry.depth_to_m_in(depth, calib["P2"], calib["Tr"])


@torch.no_grad()
def occupancy_of(stage1: nn.Module, m_in_grid) -> torch.Tensor:
    """M_out = Θ_occ(M_in): bool Tensor (128, 128, 16) on the CPU from a bool (256, 256, 32) M_in."""
    if not isinstance(stage1, OccupancyNet) or stage1.config.classes != 2:
        raise ValueError("stage 1 must be the occupancy network (kind 'occupancy'); a semantic stage-1 network "
                         "(the LMSCNet* baseline) predicts classes, not M_out")
    device = next(stage1.parameters()).device
    grid = torch.as_tensor(np.asarray(m_in_grid))[None].to(device)  # (1, 256, 256, 32)
    return predict_occupancy(stage1(grid))[0].cpu()  # (128, 128, 16)


def m_out(stage1: nn.Module, depth: np.ndarray, calib: dict) -> np.ndarray:
    """Stage 1's corrected occupancy M_out of one frame.

    Args:
        stage1: the occupancy network (`load_model` of a kind "occupancy" checkpoint).
        depth: float array (H, W) giving camera 2's depth in metres, 0 = none.
        calib: `kitti.read_calib`'s dict.

    Returns:
        bool array (128, 128, 16): the 1:2 grid of 0.4 m voxels, indexed [x, y, z].
    """
    return occupancy_of(stage1, m_in(depth, calib)).numpy()


def camera_of(batch: dict) -> Camera:
    """The `geometry.Camera` of a collated batch of `Stage2Frames` (or `SemanticKittiSSC`) items."""
    H, W = batch["images"].shape[-3:-1]
    return Camera(torch.as_tensor(batch["P2"]), torch.as_tensor(batch["Tr"]), torch.as_tensor(batch["lidar_to_frame"]),
                  (H, W))


@torch.no_grad()
def predict_batch(model: nn.Module, batch: dict) -> torch.Tensor:
    """Train ids on the benchmark grid of a semantic model, for a collated batch.

    Args:
        model: `model.VoxFormer` (reads "images", "P2", "Tr", "lidar_to_frame", "m_out"),
            or the LMSCNet* baseline, a 20-class `occupancy.OccupancyNet` (reads "m_in").
        batch: collated items of `Stage2Frames` or `Stage1Frames`.

    Returns:
        int64 Tensor of shape (B, 256, 256, 32) giving the argmax class 0..19 of every
        voxel, nearest-upsampled from a coarser output grid, on the model's device.
    """
    if isinstance(model, VoxFormer):
        return model.predict(batch["images"], camera_of(batch), batch["m_out"])
    if not isinstance(model, OccupancyNet) or model.config.classes != kitti.N_CLASSES:
        raise ValueError("predict_batch: needs VoxFormer or the LMSCNet* baseline (a 20-class OccupancyNet)")
    grid = torch.as_tensor(batch["m_in"]).to(next(model.parameters()).device)  # (B, 256, 256, 32)
    return upsample_to_benchmark(model(grid).argmax(1))  # (B, 256, 256, 32)


def predict_frame(stage2: nn.Module, images, calib: dict, depth: np.ndarray, stage1: nn.Module | None = None,
                  lidar_to_frame=None) -> np.ndarray:
    """Semantic scene completion of one frame: the benchmark's 256 x 256 x 32 train ids.

    Args:
        stage2: `model.VoxFormer` (VoxFormer-S or -T), or the LMSCNet* baseline (which
            reads M_in alone and ignores the images), in eval mode.
        images: sequence of T uint8 arrays (H, W, 3), the RGB images of the model's
            frames (`config.frame_offsets`, current first), full KITTI size (cropped here).
        calib: `kitti.read_calib`'s dict.
        depth: float array (H, W) giving camera 2's depth of the current frame in metres, 0 = none.
        stage1: the occupancy network giving M_out (needed by VoxFormer).
        lidar_to_frame: float array (T, 4, 4) giving the transform from the current LiDAR
            frame to each frame's (`geometry.relative_transform`); None: identities.

    Returns:
        uint8 array (256, 256, 32) of train ids 0..19, indexed [x, y, z] in the LiDAR frame.
    """
    grid = m_in(depth, calib)
    if not isinstance(stage2, VoxFormer):
        return predict_batch(stage2, {"m_in": torch.from_numpy(grid)[None]})[0].cpu().numpy().astype(np.uint8)
    if stage1 is None:
        raise ValueError("predict_frame: VoxFormer needs stage1, the occupancy network that gives M_out")
    T = stage2.config.n_frames
    if len(images) != T:
        raise ValueError(f"predict_frame: the model reads T={T} images (offsets {stage2.config.frame_offsets}), "
                         f"got {len(images)}")
    crops = np.stack([_crop(image, f"images[{t}]") for t, image in enumerate(images)])  # (T, 370, 1220, 3)
    if crops.dtype != np.uint8 or crops.shape[-1] != 3:
        raise ValueError(f"predict_frame: images must be uint8 RGB (H, W, 3), got {crops.dtype} {crops.shape[1:]}")
    if np.shape(depth)[:2] not in (np.shape(images[0])[:2], kitti.IMAGE_CROP):  # a larger map is no crop of it
        raise ValueError(f"predict_frame: depth is {np.shape(depth)[:2]}, the current image {np.shape(images[0])[:2]}: "
                         f"a depth map is at its image's resolution (or the {kitti.IMAGE_CROP} crop)")
    poses = np.tile(np.eye(4), (T, 1, 1)) if lidar_to_frame is None else np.asarray(lidar_to_frame, np.float64)
    if poses.shape != (T, 4, 4):
        raise ValueError(f"predict_frame: lidar_to_frame must be (T={T}, 4, 4), got {poses.shape}")
    camera = Camera.from_calib(calib, kitti.IMAGE_CROP, poses)
    occupancy = occupancy_of(stage1, grid)[None]  # (1, 128, 128, 16)
    labels = stage2.predict(torch.from_numpy(crops)[None], camera, occupancy)  # (1, 256, 256, 32)
    return labels[0].cpu().numpy().astype(np.uint8)


# ----------------------------------------------------------------------------------------
# Sequences: the datasets of training and evaluation


def m_in_of(item: dict) -> np.ndarray:
    """M_in of a dataset item with a depth map (its "depth", "P2", "Tr"): bool (256, 256, 32)."""
    return geometry.depth_to_m_in(item["depth"], item["P2"], item["Tr"])


class Stage1Frames(Dataset):
    """Stage-1 pairs (M_in, 1:2 target), computed once per frame and kept in memory.

    M_in is the voxelized pseudo point cloud of the frame's depth map (Eq. 1); the
    target is the 1:2 train-id grid (`kitti.downsample_target`), 255 ignored.
    Items: {"m_in": bool (256, 256, 32), "target_1_2": uint8 (128, 128, 16)}, and with
    `full_target` also "target": uint8 (256, 256, 32), the benchmark grid (2 MB a frame).
    """

    def __init__(self, root, sequences, depth_dir: str = kitti.DEPTH, progress: bool = True,
                 full_target: bool = False):
        frames = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False)
        keys = ("target_1_2", "target") if full_target else ("target_1_2",)
        self.items = []
        with tqdm(range(len(frames)), desc="preparing frames", unit="frame", disable=not progress) as bar:
            for i in bar:  # (a bar in `with` is closed before an error's message is printed)
                item = frames[i]
                self.items.append({"m_in": m_in_of(item), **{k: item[k] for k in keys}})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        return self.items[i]


def write_proposals(path, occupancy) -> None:
    """Write M_out, bool (or 0/1) array/tensor of shape (128, 128, 16), as packed bits.

    The layout of SemanticKITTI's voxel files (`kitti.write_bin`) on the query grid:
    128·128·16 bits MSB-first in 32,768 bytes, voxel k = x·128·16 + y·16 + z at
    (byte[k // 8] >> (7 - k % 8)) & 1. The file is written atomically.
    """
    occupancy = occupancy.detach().cpu().numpy() if isinstance(occupancy, torch.Tensor) else np.asarray(occupancy)
    kitti.write_bin(path, occupancy, shape=QUERY_GRID.shape)


def read_proposals(path) -> np.ndarray:
    """Read a file of `write_proposals`: bool array (128, 128, 16), indexed [x, y, z]."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: proposals file not found (write them with `voxformer-edu predict` "
                                "and a stage-1 checkpoint)")
    return kitti.read_bin(path, shape=QUERY_GRID.shape)


class Stage2Frames(Dataset):
    """Stage-2 samples: the images of the frames, calibration, poses, targets and M_out.

    Args:
        root: dataset root holding `sequences/`.
        sequences: sequence ids.
        frame_offsets: frames per item relative to the labelled one (`VoxFormerConfig.frame_offsets`).
        stage1: the occupancy network (eval mode); M_out of every frame is computed once
            here, from the depth maps in `depth_dir`, and kept as packed bits (32 KB a frame).
        proposals_dir: root of the files of `write_proposals` instead of `stage1`.
        depth_dir: folder of depth maps under each sequence (with `stage1`).
        targets: read the ground truth (False for frames without labels, or when it is not used).
        labelled: the items are the labelled frames (True) or every 5th image (False);
            default: `targets` (`data.SemanticKittiSSC`).
        world: the processes sharing out the M_out computation (each its rank::size frames).
        progress: show a progress bar while computing M_out.

    Items: the `data.SemanticKittiSSC` item ("images" uint8 (T, 370, 1220, 3), "P2",
    "Tr", "lidar_to_frame" (T, 4, 4), "target", "target_1_2", "sequence", "frame", ...)
    plus "m_out": bool (128, 128, 16).
    """

    def __init__(self, root, sequences, frame_offsets=(0,), stage1: nn.Module | None = None, proposals_dir=None,
                 depth_dir: str = kitti.DEPTH, targets: bool = True, world: World | None = None, progress: bool = True,
                 labelled: bool | None = None):
        if (stage1 is None) == (proposals_dir is None):
            raise ValueError("Stage2Frames: pass exactly one source of M_out, stage1 or proposals_dir")
        self.frames = SemanticKittiSSC(root, sequences, frame_offsets, depth_dir=None, targets=targets,
                                       labelled=labelled)
        self.proposals_dir = None if proposals_dir is None else Path(proposals_dir)
        self.packed = None
        if stage1 is not None:
            world = world or World()
            depth = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False, targets=False,
                                     labelled=self.frames.targets if labelled is None else labelled)
            packed = np.zeros((len(depth), PROPOSAL_BYTES), np.uint8)  # (n, 32768), this rank's rows filled
            mine = range(world.rank, len(depth), world.size)
            with tqdm(mine, desc="stage 1 -> M_out", unit="frame", disable=not progress) as bar:
                for i in bar:
                    packed[i] = kitti.pack_bits(occupancy_of(stage1, m_in_of(depth[i])).numpy())
            self.packed = sum_over_ranks(packed, world)  # every rank's rows, in every rank

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        item = self.frames[i]
        if self.packed is not None:
            item["m_out"] = kitti.unpack_bits(self.packed[i], QUERY_GRID.shape)
        else:
            path = kitti.frame_path(self.proposals_dir, item["sequence"], kitti.PROPOSALS, item["frame"], ".bin")
            item["m_out"] = read_proposals(path)
        return item


# ----------------------------------------------------------------------------------------
# Export: stage 1's proposals, stage 2's predictions


def _depth_items(dataset, sequences, depth_dir: str, desc: str, progress: bool):
    """Items with depth maps (no images, no ground truth) of `predict_*`'s frames, sequence
    by sequence: the labelled ones of a sequence with a voxels/ folder, else every 5th."""
    for sequence in kitti.sequence_names(sequences):
        frames = SemanticKittiSSC(dataset, [sequence], depth_dir=depth_dir, images=False, targets=False,
                                  labelled=kitti.has_labels(dataset, sequence))
        with tqdm(range(len(frames)), desc=f"{desc}, sequence {sequence}", unit="frame", disable=not progress) as bar:
            for i in bar:
                yield frames[i]


@torch.no_grad()
def predict_proposals(checkpoint, dataset, sequences, out, depth_dir: str = kitti.DEPTH, device: str | None = None,
                      progress: bool = True) -> list[Path]:
    """Write stage 1's M_out of every frame: OUT/sequences/XX/proposals/NNNNNN.bin.

    Frames are the labelled ones of a sequence with a voxels/ folder, else every 5th
    image. The files (`write_proposals`) are what `TrainConfig.proposals_dir` and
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
    for item in _depth_items(dataset, sequences, depth_dir, "stage 1" if stage1 else "M_in", progress):
        path = kitti.frame_path(out, item["sequence"], kitti.PROPOSALS, item["frame"], ".bin")
        grid = m_in_of(item)  # (256, 256, 32)
        if stage1 is None:
            write_proposals(path, geometry.downsample_occupancy(torch.from_numpy(grid)[None])[0])  # (128, 128, 16)
        else:
            write_proposals(path, occupancy_of(stage1, grid))
        written.append(path)
    return written


@torch.no_grad()
def predict_labels(checkpoint, dataset, sequences, out, stage1_checkpoint=None, proposals_dir=None,
                   depth_dir: str = kitti.DEPTH, device: str | None = None, progress: bool = True) -> list[Path]:
    """Write stage 2's predictions in the benchmark's submission format:
    OUT/sequences/XX/predictions/NNNNNN.label, raw ids of `predict_batch`'s 256 x 256 x 32
    train ids (`kitti.train_to_raw`, `kitti.write_label`), for VoxFormer or for the
    LMSCNet* baseline (on M_in).

    Frames are the labelled ones of a sequence with a voxels/ folder, else every 5th
    image. `voxformer-edu evaluate --predictions OUT` scores them.

    Args:
        checkpoint: a VoxFormer-S/T or LMSCNet* checkpoint.
        dataset: dataset root with sequences/XX/ images, calib.txt and poses.txt.
        sequences: sequence ids.
        out: root to write under (may be the dataset root).
        stage1_checkpoint: the occupancy network giving M_out from the depth maps, or
        proposals_dir: root of `predict_proposals`' files; with neither, the source the
            VoxFormer checkpoint was trained with.
        depth_dir: folder of depth maps under each sequence.
        device: where the models run (None: CUDA when available).
        progress: show a progress bar.

    Returns:
        The paths written, in order.
    """
    device = default_device(device)
    state = load_checkpoint(checkpoint)
    model = model_from_checkpoint(state, device, str(checkpoint))
    if state["kind"] == "occupancy":
        raise ValueError(f"{checkpoint}: an occupancy network predicts M_out, not classes; "
                         "`predict_proposals` writes its output")
    if state["kind"] == "lmscnet":  # the baseline: from the depth maps alone
        if stage1_checkpoint is not None or proposals_dir is not None:
            raise ValueError(f"{checkpoint}: the LMSCNet* baseline reads the depth maps, not M_out")
        written = []
        for item in _depth_items(dataset, sequences, depth_dir, "LMSCNet*", progress):
            batch = {"m_in": torch.from_numpy(m_in_of(item))[None], "sequence": [item["sequence"]],
                     "frame": [item["frame"]]}
            written.append(_write_prediction(out, model, batch))
        return written
    stage1_checkpoint, proposals_dir = _m_out_source(state, checkpoint, stage1_checkpoint, proposals_dir)
    stage1 = None if stage1_checkpoint is None else load_model(stage1_checkpoint, device, kind="occupancy")
    written = []
    for sequence in kitti.sequence_names(sequences):
        frames = Stage2Frames(dataset, [sequence], model.config.frame_offsets, stage1, proposals_dir, depth_dir,
                              targets=False, labelled=kitti.has_labels(dataset, sequence), progress=progress)
        with tqdm(range(len(frames)), desc=f"stage 2, sequence {sequence}", unit="frame", disable=not progress) as bar:
            for i in bar:
                written.append(_write_prediction(out, model, default_collate([frames[i]])))
    return written


def _m_out_source(state: dict, checkpoint, stage1_checkpoint, proposals_dir) -> tuple:
    """(stage1_checkpoint, proposals_dir) for a VoxFormer checkpoint: the ones given, else
    the source it was trained with (its training config; a relative path there is
    relative to the checkpoint's folder, `checkpoint.resolve_recorded_path`)."""
    if stage1_checkpoint is not None and proposals_dir is not None:
        raise ValueError("pass stage1_checkpoint or proposals_dir, not both")
    if stage1_checkpoint is None and proposals_dir is None:
        trained = state.get("train_config", {})
        stage1_checkpoint = resolve_recorded_path(trained.get("stage1_checkpoint"), checkpoint)
        proposals_dir = resolve_recorded_path(trained.get("proposals_dir"), checkpoint)
        if stage1_checkpoint is None and proposals_dir is None:
            raise ValueError(f"{checkpoint}: says nothing of its M_out source; pass the stage-1 checkpoint")
        if stage1_checkpoint is not None and not stage1_checkpoint.is_file():
            raise FileNotFoundError(f"{checkpoint}: the stage-1 checkpoint it was trained with, {stage1_checkpoint}, "
                                    "is not there; pass --stage1-checkpoint")
    return stage1_checkpoint, proposals_dir


def _write_prediction(out, model, batch) -> Path:
    """OUT/sequences/XX/predictions/NNNNNN.label of a one-item batch, raw ids."""
    labels = predict_batch(model, batch)[0].cpu().numpy()  # (256, 256, 32) train ids
    path = kitti.frame_path(out, batch["sequence"][0], kitti.PREDICTIONS, batch["frame"][0], ".label")
    kitti.write_label(path, kitti.train_to_raw(labels, str(path)))
    return path
