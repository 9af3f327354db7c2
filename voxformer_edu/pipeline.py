"""The pipeline between the trained models and their users (paper Fig. 2, end to end).

    depth map --Eq. 1--> pseudo points --voxelize--> M_in --Θ_occ--> M_out --Eq. 2-5--> classes

`Pipeline` holds a semantic model (VoxFormer-S/T, or the LMSCNet* baseline) and, for
VoxFormer, the occupancy network that gives its M_out; called on one frame it returns a
`FrameResult` with every intermediate state (M_in, M_out, the proposals, the labels and,
when asked, where the first cross-attention layer sampled the images). `m_in`, `m_out` and
`predict_frame` are the same steps as functions. `load_model` rebuilds any committed model
from its file alone (`checkpoint`); the datasets are in `data`, the exports to files in
`export`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from voxformer_edu import data, geometry, kitti
from voxformer_edu.checkpoint import SEMANTIC, check_kind, load_model
from voxformer_edu.geometry import Camera

__all__ = ["load_model", "m_in", "m_out", "predict_frame", "FrameResult", "Pipeline"]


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


def m_out(stage1: nn.Module, depth: np.ndarray, calib: dict) -> np.ndarray:
    """Stage 1's corrected occupancy M_out of one frame.

    Args:
        stage1: the occupancy network (`load_model` of a kind "occupancy" checkpoint).
        depth: float array (H, W) giving camera 2's depth in metres, 0 = none.
        calib: `kitti.read_calib`'s dict.

    Returns:
        bool array (128, 128, 16): the 1:2 grid of 0.4 m voxels, indexed [x, y, z].
    """
    check_kind(stage1, "occupancy", "stage 1 (M_out)")
    return data.m_out_of(stage1, m_in(depth, calib))


@dataclass
class FrameResult:
    """What the pipeline computed for one frame, every array on the CPU.

    m_in: bool (256, 256, 32), the voxelized depth (Eq. 1), indexed [x, y, z] in the LiDAR frame.
    m_out: bool (128, 128, 16), stage 1's occupancy; None without a stage 1 (LMSCNet* alone).
    proposals: float32 (Np, 3), the voxel centres of the query proposals (Eq. 2, `VoxFormer.propose`),
        metres in the LiDAR frame; None for LMSCNet*.
    labels: uint8 (256, 256, 32), the predicted train ids 0..19.
    attention: with `Pipeline(..., attention=True)`, where the first cross-attention layer
        sampled the images (`VoxFormer.predict_with_attention`'s dict for the one sample:
        "centres" (Np, 3), "mask", "pixels", "weights", "hit"); else None.
    """

    m_in: np.ndarray
    m_out: np.ndarray | None
    proposals: np.ndarray | None
    labels: np.ndarray
    attention: dict | None = None


class Pipeline:
    """Semantic scene completion of single frames with trained models.

    Args:
        stage2: a semantic model in eval mode (`load_model` of a VoxFormer-S/T or LMSCNet*
            checkpoint); what it reads (`protocol`, `stage2.reads`) decides what is computed.
        stage1: the occupancy network giving M_out: needed by a model that reads M_out
            (VoxFormer); with LMSCNet* its M_out is computed for the result, not read.
    """

    def __init__(self, stage2: nn.Module, stage1: nn.Module | None = None):
        check_kind(stage2, SEMANTIC, "stage2")
        if stage1 is not None:
            check_kind(stage1, "occupancy", "stage1")
        elif "m_out" in stage2.reads:
            raise ValueError(f"Pipeline: {stage2.kind} reads M_out; pass stage1, the occupancy network")
        self.stage2, self.stage1 = stage2, stage1

    @property
    def frame_offsets(self) -> tuple[int, ...]:
        """The frames whose images the model reads, relative to the current one (current first);
        (0,) for a model that reads no image."""
        return tuple(self.stage2.config.frame_offsets) if "images" in self.stage2.reads else (0,)

    def __call__(self, images, calib: dict, depth: np.ndarray, camera: Camera | None = None,
                 attention: bool = False) -> FrameResult:
        """One frame through the models.

        Args:
            images: sequence of T uint8 arrays (H, W, 3), the RGB images of `frame_offsets`
                (current first), full KITTI size (cropped here); read by a model that reads
                images (VoxFormer), not by LMSCNet*, which may be given none.
            calib: `kitti.read_calib`'s dict.
            depth: float array (H, W) giving camera 2's depth of the current frame in metres, 0 = none.
            camera: `geometry.Camera.from_kitti(calib, poses, frame, offsets)` for VoxFormer-T;
                None: `Camera.from_calib(calib, kitti.IMAGE_CROP, poses)` with an identity pose for
                each of the model's frames (VoxFormer-S: the current frame alone).
            attention: also return where the first cross-attention layer sampled the images.

        Returns:
            `FrameResult`.
        """
        reads = self.stage2.reads
        if attention and "images" not in reads:
            raise ValueError(f"Pipeline: {self.stage2.kind} reads no image: it has no attention samples")
        grid = m_in(depth, calib)  # (256, 256, 32)
        batch = {"m_in": torch.from_numpy(grid)[None]}  # (1, 256, 256, 32)
        occupancy = None if self.stage1 is None else data.m_out_of(self.stage1, grid)  # (128, 128, 16)
        proposals = samples = None
        if "images" in reads:
            batch.update(self._image_batch(images, calib, depth, camera))
        if "m_out" in reads:
            batch["m_out"] = torch.from_numpy(occupancy)[None]  # (1, 128, 128, 16)
            chosen = self.stage2.propose(batch["m_out"])  # Eq. 2, as the forward pass chooses them
            proposals = self.stage2.voxel_centres[chosen.index[0][chosen.mask[0]]].cpu().numpy()  # (Np, 3)
        if attention:
            labels, samples = self.stage2.predict_with_attention(batch["images"], Camera.from_batch(batch),
                                                                 batch["m_out"])
            samples = {k: v[0].cpu() for k, v in samples.items()}  # the one sample
        else:
            labels = self.stage2.predict_batch(batch)  # (1, 256, 256, 32)
        return FrameResult(grid, occupancy, proposals, labels[0].cpu().numpy().astype(np.uint8), samples)

    def _image_batch(self, images, calib: dict, depth, camera: Camera | None) -> dict:
        """The batch keys of the images and the camera (B = 1), checked against the model's frames."""
        T = len(self.frame_offsets)
        if len(images) != T:
            raise ValueError(f"Pipeline: the model reads T={T} images (offsets {self.frame_offsets}), "
                             f"got {len(images)}")
        crops = np.stack([_crop(image, f"images[{t}]") for t, image in enumerate(images)])  # (T, 370, 1220, 3)
        if crops.dtype != np.uint8 or crops.shape[-1] != 3:
            raise ValueError(f"Pipeline: images must be uint8 RGB (H, W, 3), got {crops.dtype} {crops.shape[1:]}")
        if np.shape(depth)[:2] not in (np.shape(images[0])[:2], kitti.IMAGE_CROP):  # a larger map is no crop of it
            raise ValueError(f"Pipeline: depth is {np.shape(depth)[:2]}, the current image "
                             f"{np.shape(images[0])[:2]}: a depth map is at its image's resolution (or the "
                             f"{kitti.IMAGE_CROP} crop)")
        camera = camera or Camera.from_calib(calib, kitti.IMAGE_CROP, np.tile(np.eye(4), (T, 1, 1)))
        if camera.P2.shape[0] != 1 or camera.n_frames != T or camera.image_hw != kitti.IMAGE_CROP:
            raise ValueError(f"Pipeline: the camera must hold one sample of T={T} frames of the "
                             f"{kitti.IMAGE_CROP} crop, got {camera.P2.shape[0]} of {camera.n_frames} of {camera.image_hw}")
        return {"images": torch.from_numpy(crops)[None], "P2": camera.P2, "Tr": camera.Tr,
                "lidar_to_frame": camera.lidar_to_frame}


def predict_frame(stage2: nn.Module, images, calib: dict, depth: np.ndarray, stage1: nn.Module | None = None,
                  lidar_to_frame=None) -> np.ndarray:
    """Semantic scene completion of one frame: the benchmark's 256 x 256 x 32 train ids
    (`Pipeline(stage2, stage1)(...)`'s labels).

    Args:
        stage2: `model.VoxFormer` (VoxFormer-S or -T), or the LMSCNet* baseline (which
            reads M_in alone and ignores the images), in eval mode.
        images: sequence of T uint8 arrays (H, W, 3), the RGB images of the model's
            frames (`config.frame_offsets`, current first), full KITTI size (cropped here).
        calib: `kitti.read_calib`'s dict.
        depth: float array (H, W) giving camera 2's depth of the current frame in metres, 0 = none.
        stage1: the occupancy network giving M_out (needed by VoxFormer; ignored by LMSCNet*).
        lidar_to_frame: float array (T, 4, 4) giving the transform from the current LiDAR
            frame to each frame's (`geometry.lidar_to_frames`); None: identities.

    Returns:
        uint8 array (256, 256, 32) of train ids 0..19, indexed [x, y, z] in the LiDAR frame.
    """
    pipeline = Pipeline(stage2, stage1 if "m_out" in getattr(stage2, "reads", ()) else None)
    camera = None
    if lidar_to_frame is not None and "images" in stage2.reads:
        T = len(pipeline.frame_offsets)
        poses = np.asarray(lidar_to_frame, np.float64)
        if poses.shape != (T, 4, 4):
            raise ValueError(f"predict_frame: lidar_to_frame must be (T={T}, 4, 4), got {poses.shape}")
        camera = Camera.from_calib(calib, kitti.IMAGE_CROP, poses)
    return pipeline(images, calib, depth, camera).labels
