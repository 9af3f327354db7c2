"""A `torch.utils.data.Dataset` over SemanticKITTI SSC sequences (paper §4.1).

One item per labelled frame (every 5th). VoxFormer-S reads the current image only;
VoxFormer-T adds earlier images at `frame_offsets` (the release uses −12, −9, −6, −3;
where an offset falls before the sequence starts, the current frame stands in).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from torch.utils.data import Dataset

from voxformer_edu import geometry, kitti

__all__ = ["SemanticKittiSSC"]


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
        labelled = targets if labelled is None else labelled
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
        # frames before the start of the sequence fall back to the current one
        frames = np.array([frame + o if frame + o >= 0 else frame for o in self.frame_offsets], dtype=np.int64)
        item = {
            "sequence": seq,
            "frame": frame,
            "frames": frames,
            "lidar_to_frame": np.stack([geometry.relative_transform(poses, calib["Tr"], frame, int(f)) for f in frames]),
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
