"""Datasets over SemanticKITTI SSC sequences (paper §4.1), for training and evaluation.

`SemanticKittiSSC` reads the files: one item per labelled frame (every 5th). VoxFormer-S
reads the current image only; VoxFormer-T adds earlier images at `frame_offsets` (the
release uses −12, −9, −6, −3; where an offset falls before the sequence starts, the
current frame stands in). Over it, what the models read (`protocol`):

- `Stage1Frames`: M_in (Eq. 1, the voxelized depth) and the targets, computed once per
  frame and kept in memory (the occupancy network and LMSCNet*);
- `Stage2Frames`: the images, cameras and targets, with stage 1's M_out from an occupancy
  network run once per frame, from proposal files (`kitti.read_proposals`), or given
  (VoxFormer-S/T);
- `frames_for(model, ...)`: whichever of the two a model reads.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from voxformer_edu import geometry, kitti
from voxformer_edu.grid import QUERY_GRID

__all__ = ["SemanticKittiSSC", "m_in_of", "m_out_of", "packed_m_out", "Stage1Frames", "Stage2Frames", "frames_for"]

M_OUT_BYTES = QUERY_GRID.n_voxels // 8  # 32,768: one packed M_out


class SemanticKittiSSC(Dataset):
    """Labelled frames of ROOT/sequences/XX in the SemanticKITTI SSC layout.

    Args:
        root: dataset root holding `sequences/`.
        sequences: sequence ids, e.g. ["00"] or [8].
        frame_offsets: frames to read per item relative to the labelled frame; the first
            must be 0 (the current frame). `OFFSETS_S` or `OFFSETS_T`.
        depth_dir: folder under each sequence holding one float32 `.npy` depth map per
            frame (metres), or None to read no depth.
        images: read the images (stage 1 needs only depth and targets).
        right: also read image_3 of the current frame.
        targets: read the voxel ground truth.
        labelled: the items are the labelled frames, those with a voxels/NNNNNN.label
            (True), or every 5th frame of image_2 (False, a split without labels);
            default: `targets`. Listing the labelled frames reads no label file.

    Each item is a dict of numpy arrays (the default collate turns them into tensors):
        "sequence" str, "frame" int,
        "images": uint8 (T, 370, 1220, 3) RGB, T = len(frame_offsets), current first
            (when `images`);
        "frames": int64 (T,) the frame index of each image;
        "lidar_to_frame": float64 (T, 4, 4): current LiDAR frame -> LiDAR frame of image t
            (identity for t = 0), from poses.txt;
        "P2": float64 (3, 4), "Tr": float64 (4, 4);
        "image_right": uint8 (370, 1220, 3) when `right`;
        "depth": float32 (370, 1220) metres, 0 = none, when `depth_dir`;
        "target": uint8 (256, 256, 32) train ids, 255 ignored (invalid voxels included);
        "target_1_2": uint8 (128, 128, 16), downsampled with `kitti.downsample_target`.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        sequences,
        frame_offsets=(0,),
        depth_dir: str | None = "depth",
        images: bool = True,
        right: bool = False,
        targets: bool = True,
        labelled: bool | None = None,
    ):
        if not frame_offsets or frame_offsets[0] != 0:
            raise ValueError(f"frame_offsets must start with 0 (the current frame), got {frame_offsets}")
        self.root = Path(root)
        if not (self.root / "sequences").is_dir():
            raise FileNotFoundError(f"{self.root}: no sequences/ folder (is this a SemanticKITTI root?)")
        self.frame_offsets = tuple(int(o) for o in frame_offsets)
        self.depth_dir, self.images, self.right, self.targets = depth_dir, images, right, targets
        self.labelled = labelled = targets if labelled is None else labelled
        if targets and not labelled:
            raise ValueError("SemanticKittiSSC: targets need the labelled frames (labelled=True)")
        self.items: list[tuple[str, int]] = []
        self.calib: dict[str, dict] = {}
        self.poses: dict[str, np.ndarray] = {}
        for name in kitti.sequence_names(sequences):
            seq_dir = kitti.existing_sequence_dir(self.root, name)
            self.calib[name] = kitti.read_calib(seq_dir / "calib.txt")
            self.poses[name] = kitti.read_poses(seq_dir / "poses.txt")
            if labelled:
                frames = kitti.labelled_frames(self.root, name)
            else:
                images = seq_dir / kitti.IMAGES_LEFT
                if not images.is_dir():
                    raise kitti.KittiFormatError(f"{images}: no image_2/ folder (the frames of a split without labels)")
                frames = [f for f in kitti.frame_files(images, ".png") if f % kitti.LABELLED_EVERY == 0]
            for f in frames:
                if f >= len(self.poses[name]):
                    raise kitti.KittiFormatError(f"{seq_dir / 'poses.txt'}: no pose for frame {f}")
            self.items += [(name, f) for f in frames]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict:
        seq, frame = self.items[index]
        calib, poses = self.calib[seq], self.poses[seq]
        frames = geometry.frames_at(frame, self.frame_offsets)  # (T,)
        item = {
            "sequence": seq,
            "frame": frame,
            "frames": frames,
            "lidar_to_frame": geometry.lidar_to_frames(poses, calib["Tr"], frame, self.frame_offsets),  # (T, 4, 4)
            "P2": calib["P2"],
            "Tr": calib["Tr"],
        }
        if self.images:
            item["images"] = np.stack([kitti.read_image(kitti.frame_path(self.root, seq, kitti.IMAGES_LEFT, f, ".png"))
                                       for f in frames])
        if self.right:
            item["image_right"] = kitti.read_image(kitti.frame_path(self.root, seq, kitti.IMAGES_RIGHT, frame, ".png"))
        if self.depth_dir is not None:
            image = kitti.frame_path(self.root, seq, kitti.IMAGES_LEFT, frame, ".png")
            size = kitti.image_shape(image) if image.is_file() else None  # the depth map must be at its resolution
            item["depth"] = kitti.read_depth(kitti.frame_path(self.root, seq, self.depth_dir, frame, ".npy"),
                                             image_size=size)
        if self.targets:
            label_path = kitti.frame_path(self.root, seq, kitti.VOXELS, frame, ".label")
            invalid = kitti.read_bin(kitti.frame_path(self.root, seq, kitti.VOXELS, frame, ".invalid"))
            target = kitti.completion_target(kitti.read_label(label_path), invalid, str(label_path))
            item["target"] = target
            item["target_1_2"] = kitti.downsample_target(target)
        return item


# ----------------------------------------------------------------------------------------
# What the models read


def m_in_of(item: dict) -> np.ndarray:
    """M_in of an item with a depth map (its "depth", "P2", "Tr"): bool (256, 256, 32), [x, y, z]."""
    return geometry.depth_to_m_in(item["depth"], item["P2"], item["Tr"])


def m_out_of(stage1, m_in) -> np.ndarray:
    """M_out = Θ_occ(M_in) of one frame: bool array (128, 128, 16) from a bool (256, 256, 32) M_in.

    Args:
        stage1: the occupancy network (`occupancy.OccupancyNet`, eval mode, on any device).
        m_in: bool array or tensor (256, 256, 32), indexed [x, y, z].
    """
    batch = {"m_in": torch.as_tensor(np.asarray(m_in))[None]}  # (1, 256, 256, 32)
    return stage1.predict_batch(batch)[0].cpu().numpy()  # (128, 128, 16)


def packed_m_out(stage1, depth: Dataset, rows=None, progress: bool = True) -> np.ndarray:
    """M_out of frames with depth maps, packed (`kitti.pack_bits`).

    Args:
        stage1: the occupancy network (eval mode).
        depth: items with "depth", "P2" and "Tr" (`SemanticKittiSSC` with a depth_dir).
        rows: the items to compute (default all); the others stay zero (the trainer's
            processes each compute a share and sum them).
        progress: show a progress bar.

    Returns:
        uint8 array (len(depth), 32768), row i item i's M_out (128, 128, 16) in bits.
    """
    packed = np.zeros((len(depth), M_OUT_BYTES), np.uint8)  # (n, 32768)
    rows = range(len(depth)) if rows is None else rows
    for i in tqdm(rows, desc="stage 1 -> M_out", unit="frame", disable=not progress):
        packed[i] = kitti.pack_bits(m_out_of(stage1, m_in_of(depth[i])))
    return packed


class Stage1Frames(Dataset):
    """Stage-1 items: M_in and the targets, computed once per frame and kept in memory.

    M_in is the voxelized pseudo point cloud of the frame's depth map (Eq. 1), kept as
    packed bits (256 KB a frame); the target is the 1:2 train-id grid
    (`kitti.downsample_target`), 255 ignored.
    Items: {"m_in": bool (256, 256, 32), "target_1_2": uint8 (128, 128, 16), "sequence",
    "frame"}, with `full_target` also "target": uint8 (256, 256, 32), the benchmark grid
    (2 MB a frame); without `targets` no target (frames without labels).

    Args:
        root, sequences, depth_dir: as `SemanticKittiSSC`.
        progress: show a progress bar while preparing the frames.
        full_target: keep the benchmark-grid target too.
        targets: read the ground truth.
        labelled: the labelled frames (True) or every 5th image (False); default `targets`.
    """

    def __init__(self, root, sequences, depth_dir: str = kitti.DEPTH, progress: bool = True,
                 full_target: bool = False, targets: bool = True, labelled: bool | None = None):
        frames = SemanticKittiSSC(root, sequences, depth_dir=depth_dir, images=False, targets=targets,
                                  labelled=labelled)
        keys = (("target_1_2", "target") if full_target else ("target_1_2",)) if targets else ()
        self.items = []
        with tqdm(range(len(frames)), desc="preparing frames", unit="frame", disable=not progress) as bar:
            for i in bar:  # (a bar in `with` is closed before an error's message is printed)
                item = frames[i]
                self.items.append({"m_in": kitti.pack_bits(m_in_of(item)), "sequence": item["sequence"],
                                   "frame": item["frame"], **{k: item[k] for k in keys}})

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        item = dict(self.items[i])
        item["m_in"] = kitti.unpack_bits(item["m_in"])  # (256, 256, 32)
        return item


class Stage2Frames(Dataset):
    """Stage-2 samples: the images of the frames, calibration, poses, targets and M_out.

    Args:
        root: dataset root holding `sequences/`.
        sequences: sequence ids.
        frame_offsets: frames per item relative to the labelled one (`VoxFormerConfig.frame_offsets`).
        stage1: the occupancy network (eval mode); M_out of every frame is computed once
            here, from the depth maps in `depth_dir`, and kept as packed bits (32 KB a frame);
        proposals_dir: or the root of `kitti.write_proposals`' files;
        m_out: or every item's M_out, packed (`kitti.pack_bits`): uint8 array (n, 32768) in
            the order of `depth_frames(...)`'s items (the trainer shares its computation
            out among the processes).
        depth_dir: folder of depth maps under each sequence (with `stage1`).
        targets: read the ground truth (False for frames without labels, or when it is not used).
        labelled: the items are the labelled frames (True) or every 5th image (False);
            default: `targets` (`SemanticKittiSSC`).
        progress: show a progress bar while computing M_out.

    Items: the `SemanticKittiSSC` item ("images" uint8 (T, 370, 1220, 3), "P2",
    "Tr", "lidar_to_frame" (T, 4, 4), "target", "target_1_2", "sequence", "frame", ...)
    plus "m_out": bool (128, 128, 16).
    """

    def __init__(self, root, sequences, frame_offsets=(0,), stage1=None, proposals_dir=None,
                 depth_dir: str = kitti.DEPTH, targets: bool = True, progress: bool = True,
                 labelled: bool | None = None, m_out: np.ndarray | None = None):
        if sum(source is not None for source in (stage1, proposals_dir, m_out)) != 1:
            raise ValueError("Stage2Frames: pass exactly one source of M_out: stage1, proposals_dir or m_out")
        self.frames = SemanticKittiSSC(root, sequences, frame_offsets, depth_dir=None, targets=targets,
                                       labelled=labelled)
        self.proposals_dir = None if proposals_dir is None else Path(proposals_dir)
        self.packed = m_out
        if stage1 is not None:
            self.packed = packed_m_out(stage1, self.depth_frames(depth_dir), progress=progress)
        if self.packed is not None and self.packed.shape != (len(self.frames), M_OUT_BYTES):
            raise ValueError(f"Stage2Frames: m_out must be ({len(self.frames)}, {M_OUT_BYTES}) packed rows, "
                             f"got {self.packed.shape}")

    def depth_frames(self, depth_dir: str = kitti.DEPTH) -> SemanticKittiSSC:
        """The items' depth maps (no images, no targets), in the items' order."""
        return SemanticKittiSSC(self.frames.root, list(self.frames.calib), depth_dir=depth_dir, images=False,
                                targets=False, labelled=self.labelled)

    @property
    def labelled(self) -> bool:
        """Whether the items are the labelled frames (else every 5th image)."""
        return self.frames.labelled

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        item = self.frames[i]
        if self.packed is not None:
            item["m_out"] = kitti.unpack_bits(self.packed[i], QUERY_GRID.shape)
        else:
            path = kitti.frame_path(self.proposals_dir, item["sequence"], kitti.PROPOSALS, item["frame"], ".bin")
            item["m_out"] = kitti.read_proposals(path)
        return item


def frames_for(model, root, sequences, keys=(), stage1=None, proposals_dir=None, m_out=None,
               depth_dir: str = kitti.DEPTH, targets: bool = True, labelled: bool | None = None,
               progress: bool = True) -> Dataset:
    """The frames of `sequences` as `model` reads them (`model.reads`, `protocol`), with the
    targets named in `keys` ("target_1_2", "target") when `targets`.

    A model that reads images and M_out gets `Stage2Frames` at its `config.frame_offsets`
    (one source of M_out: `stage1`, `proposals_dir` or `m_out`); a model that reads M_in
    gets `Stage1Frames` (and no M_out source). `labelled` as `SemanticKittiSSC`.
    """
    if "m_out" in model.reads:
        return Stage2Frames(root, sequences, model.config.frame_offsets, stage1, proposals_dir, depth_dir,
                            targets=targets, progress=progress, labelled=labelled, m_out=m_out)
    if any(source is not None for source in (stage1, proposals_dir, m_out)):
        raise ValueError(f"{model.kind}: reads M_in from the depth maps, not M_out (no stage-1 checkpoint or "
                         "proposals)")
    return Stage1Frames(root, sequences, depth_dir, progress, full_target="target" in keys, targets=targets,
                        labelled=labelled)
