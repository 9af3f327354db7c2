"""Frames, back-projection (paper Eq. 1), voxelization and projection (paper §3.3, §3.4).

Three frames appear everywhere, all in metres:

- LiDAR (velodyne) frame: x forward, y left, z up. The SSC grid lives here.
- rectified camera-0 frame: x right, y down, z forward. `Tr` maps LiDAR -> camera 0;
  `poses.txt` gives camera-0 poses.
- camera-2 frame (left colour camera): camera 0 shifted by t = K^-1 P2[:, 3]
  (about 6 cm to the left for KITTI). `P2 = K [I | t]` projects camera-0 points.

We project with the full `P2`, offset included. (The VoxFormer release uses only
`P2[:3, :3]` with `Tr` and so places every reference point as if cam2 sat at cam0; we
do not copy that.)

Pixel coordinates (u, v) are column and row with pixel (i, j)'s centre at u = i, v = j.
Functions that only multiply and index accept numpy arrays or torch tensors alike and
return the same kind.

`Camera` bundles what projecting into camera 2 needs over the T frames of a sample (P2,
Tr, the per-frame transforms and the image size), as one value that the cross-attention
and the model take.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from voxformer_edu.grid import BENCHMARK_GRID, VoxelGrid
from voxformer_edu.kitti import IMAGE_CROP

__all__ = [
    "Camera", "transform_points", "split_projection", "backproject_depth", "depth_to_lidar", "points_to_voxels",
    "voxelize", "depth_to_m_in", "downsample_occupancy", "project_to_image", "image_hits", "normalize_pixels",
    "lidar_poses", "relative_transform", "frames_at", "lidar_to_frames",
]


def _inv(T):
    """Inverse of a (…, 4, 4) transform, numpy or torch."""
    return torch.linalg.inv(T) if isinstance(T, torch.Tensor) else np.linalg.inv(T)


def transform_points(T, points):
    """Apply a rigid transform to points.

    Args:
        T: array/tensor of shape (4, 4) giving the transform from frame A to frame B.
        points: array/tensor of shape (..., 3) giving points in frame A (metres).

    Returns:
        array/tensor of shape (..., 3): the points in frame B.
    """
    return points @ T[:3, :3].T + T[:3, 3]


def split_projection(P):
    """Split a rectified projection matrix P = K [I | t] into K and t.

    Args:
        P: array of shape (3, 4) giving a KITTI projection matrix (pixels).

    Returns:
        K: (3, 3) intrinsics (fu, fv, cu, cv in pixels).
        t: (3,) offset of this camera from camera 0, in camera-0 axes (metres): a camera-0
           point X is at X + t in this camera's frame.
    """
    P = np.asarray(P, dtype=np.float64)
    K = P[:, :3].copy()
    t = np.linalg.solve(K, P[:, 3])
    return K, t


def backproject_depth(depth, P):
    """Eq. 1: lift every pixel with a depth to a 3D point in this camera's frame.

    x = (u - c_u) z / f_u,  y = (v - c_v) z / f_v,  z = Z(u, v).

    Args:
        depth: array/tensor of shape (H, W) giving the depth Z along the optical axis
            (metres); 0 or non-finite means "no depth".
        P: array of shape (3, 4), the camera's projection matrix (only K is used here).

    Returns:
        points: (N, 3) camera-frame points (x right, y down, z forward; metres) of the N
            valid pixels, in row-major pixel order.
        valid: bool (H, W) marking those pixels.
    """
    K, _ = split_projection(P)
    fu, fv, cu, cv = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    is_torch = isinstance(depth, torch.Tensor)
    lib = torch if is_torch else np
    H, W = depth.shape
    if is_torch:
        v, u = torch.meshgrid(torch.arange(H, dtype=depth.dtype), torch.arange(W, dtype=depth.dtype), indexing="ij")
    else:
        v, u = np.meshgrid(np.arange(H, dtype=depth.dtype), np.arange(W, dtype=depth.dtype), indexing="ij")
    valid = lib.isfinite(depth) & (depth > 0)
    z = depth[valid]
    x = (u[valid] - cu) * z / fu
    y = (v[valid] - cv) * z / fv
    return lib.stack([x, y, z], -1), valid  # (N, 3)


def depth_to_lidar(depth, P2, Tr):
    """Pseudo point cloud: a camera-2 depth map to points in the LiDAR frame.

    Args:
        depth: (H, W) camera-2 depth in metres (0 = none).
        P2: (3, 4) projection matrix of camera 2.
        Tr: (4, 4) LiDAR -> camera-0 transform.

    Returns:
        (N, 3) points in the LiDAR frame (metres), same kind as `depth`.
    """
    points_cam2, _ = backproject_depth(depth, P2)
    _, t = split_projection(P2)
    velo_from_cam0 = np.linalg.inv(np.asarray(Tr, dtype=np.float64))
    if isinstance(points_cam2, torch.Tensor):
        t = torch.as_tensor(t, dtype=points_cam2.dtype)
        velo_from_cam0 = torch.as_tensor(velo_from_cam0, dtype=points_cam2.dtype)
    return transform_points(velo_from_cam0, points_cam2 - t)  # cam2 -> cam0 -> LiDAR


def points_to_voxels(points, grid: VoxelGrid = BENCHMARK_GRID):
    """Voxel index of each point, and whether it falls inside the grid.

    Args:
        points: (N, 3) LiDAR-frame points in metres.
        grid: the voxel grid (default the benchmark's 256 x 256 x 32 of 0.2 m).

    Returns:
        idx: int64 (N, 3) voxel indices (meaningful where `inside`).
        inside: bool (N,) true for points inside the volume.
    """
    if isinstance(points, torch.Tensor):
        o = torch.tensor(grid.origin, dtype=points.dtype, device=points.device)
        n = torch.tensor(grid.shape, device=points.device)
        idx = torch.floor((points - o) / grid.voxel_size).long()
    else:
        o, n = np.asarray(grid.origin, dtype=points.dtype), np.asarray(grid.shape)
        idx = np.floor((points - o) / grid.voxel_size).astype(np.int64)
    inside = ((idx >= 0) & (idx < n)).all(-1)
    return idx, inside


def voxelize(points, grid: VoxelGrid = BENCHMARK_GRID):
    """M_in: mark every voxel that holds at least one point (paper §3.3).

    Points outside the volume do not belong to the scene being completed and are not
    counted; `points_to_voxels` tells which those are.

    Args:
        points: (N, 3) LiDAR-frame points in metres.
        grid: the voxel grid (default the benchmark's 256 x 256 x 32 of 0.2 m).

    Returns:
        bool (X, Y, Z) occupancy grid, same kind as `points`.
    """
    idx, inside = points_to_voxels(points, grid)
    idx = idx[inside]
    if isinstance(points, torch.Tensor):
        occupied = torch.zeros(grid.shape, dtype=torch.bool, device=points.device)
    else:
        occupied = np.zeros(grid.shape, dtype=bool)
    occupied[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return occupied


def depth_to_m_in(depth, P2, Tr):
    """M_in of a depth map: Eq. 1's pseudo point cloud (`depth_to_lidar`), voxelized on the
    benchmark grid (`voxelize`). bool (256, 256, 32), same kind as `depth`."""
    return voxelize(depth_to_lidar(depth, P2, Tr))


def downsample_occupancy(occupied, factor=2):
    """Occupancy on a coarser grid: a block of factor voxels per axis is occupied unless all
    of them are empty (max-pooling). For a grid without ignored voxels this is the 1:2
    target's rule (`kitti.downsample_target`); the model uses it to propose a coarse query
    wherever any of its finer voxels is occupied.

    Args:
        occupied: bool (or 0/1) Tensor of shape (B, X, Y, Z).
        factor: int or (fx, fy, fz) dividing X, Y, Z.

    Returns:
        bool Tensor of shape (B, X/fx, Y/fy, Z/fz).
    """
    return torch.nn.functional.max_pool3d((occupied != 0).float()[:, None], factor)[:, 0] > 0  # (B, X/f, Y/f, Z/f)


def project_to_image(points, P2, Tr):
    """Project LiDAR-frame points into camera 2 with the full P2.

    Batched over any leading dimensions, which broadcast between the three arguments;
    torch tensors stay on their device.

    Args:
        points: (..., N, 3) LiDAR-frame points in metres (numpy or torch).
        P2: (..., 3, 4) projection matrix of camera 2.
        Tr: (..., 4, 4) LiDAR -> camera-0 transform.

    Returns:
        uv: (..., N, 2) pixel coordinates (u = column, v = row; pixel centres at integers).
        depth: (..., N) depth along camera 2's optical axis in metres (<= 0 behind the camera).
    """
    if isinstance(points, torch.Tensor):
        P2 = torch.as_tensor(P2, dtype=points.dtype, device=points.device)
        Tr = torch.as_tensor(Tr, dtype=points.dtype, device=points.device)
    else:
        P2, Tr = np.asarray(P2, dtype=np.float64), np.asarray(Tr, dtype=np.float64)
    M = (P2 @ Tr)[..., None, :, :]  # (..., 1, 3, 4) LiDAR -> pixels
    homog = (M[..., :3] @ points[..., None])[..., 0] + M[..., 3]  # (..., N, 3)
    depth = homog[..., 2]
    safe = depth + (depth == 0) * 1e-9  # keep the division finite; such points are no hits
    uv = homog[..., :2] / safe[..., None]  # (..., N, 2)
    return uv, depth


def image_hits(uv, depth, image_hw):
    """Which projected points land on the image: depth > 0 and inside its H x W pixels.

    Args:
        uv: (..., N, 2) pixel coordinates from `project_to_image`.
        depth: (..., N) camera depth in metres.
        image_hw: (H, W) of the image in pixels.

    Returns:
        bool (..., N).
    """
    H, W = image_hw
    u, v = uv[..., 0], uv[..., 1]
    return (depth > 0) & (u >= -0.5) & (u < W - 0.5) & (v >= -0.5) & (v < H - 0.5)


def normalize_pixels(uv, image_hw):
    """Pixel coordinates to [0, 1] image coordinates (x, y) for `grid_sample`-style ops.

    With align_corners=False, 0 and 1 are the outer edges of the image, so pixel i's
    centre (u = i) maps to (i + 0.5) / W.
    """
    H, W = image_hw
    x = (uv[..., 0] + 0.5) / W
    y = (uv[..., 1] + 0.5) / H
    lib = torch if isinstance(uv, torch.Tensor) else np
    return lib.stack([x, y], -1)  # (..., N, 2)


def lidar_poses(poses, Tr):
    """Camera-0 poses from poses.txt to LiDAR-frame poses: inv(Tr) · pose · Tr.

    Args:
        poses: (F, 4, 4) camera-0 poses in frame 0's camera-0 coordinates.
        Tr: (4, 4) LiDAR -> camera-0 transform.

    Returns:
        (F, 4, 4): pose of the LiDAR at frame f in frame 0's LiDAR coordinates.
    """
    return _inv(Tr) @ poses @ Tr


def relative_transform(poses, Tr, ref: int, tgt: int):
    """Transform taking LiDAR-frame points of frame `ref` into the LiDAR frame of `tgt`.

    inv(pose_tgt) · pose_ref with LiDAR-frame poses (see `lidar_poses`).

    Returns:
        (4, 4) transform.
    """
    L = lidar_poses(poses[[ref, tgt]], Tr)
    return _inv(L[1]) @ L[0]


def frames_at(frame: int, offsets) -> np.ndarray:
    """The frame index of each offset from `frame` (current first); an offset that falls
    before the sequence's first frame gives the current frame, as in the release.

    Returns:
        int64 array (T,).
    """
    return np.array([frame + o if frame + o >= 0 else frame for o in offsets], dtype=np.int64)


def lidar_to_frames(poses, Tr, frame: int, offsets) -> np.ndarray:
    """The transforms from frame `frame`'s LiDAR frame to that of each frame at `offsets`
    (`frames_at`, `relative_transform`): float64 array (T, 4, 4), the identity for offset 0."""
    return np.stack([relative_transform(poses, Tr, frame, int(f)) for f in frames_at(frame, offsets)])


@dataclass
class Camera:
    """Camera 2 over the T frames of B samples: what projecting a voxel into its images needs.

    P2: Tensor of shape (B, 3, 4) giving camera 2's projection matrix (pixels).
    Tr: Tensor of shape (B, 4, 4) giving the LiDAR -> camera-0 transform (metres).
    lidar_to_frame: Tensor of shape (B, T, 4, 4) giving, per frame t, the transform from
        the current LiDAR frame to frame t's LiDAR frame (identity for the current frame).
    image_hw: (H, W) of the images in pixels.
    """

    P2: torch.Tensor
    Tr: torch.Tensor
    lidar_to_frame: torch.Tensor
    image_hw: tuple[int, int]

    def __post_init__(self):
        B, T = self.lidar_to_frame.shape[:2] if self.lidar_to_frame.dim() == 4 else (-1, -1)
        if self.P2.shape != (B, 3, 4) or self.Tr.shape != (B, 4, 4) or self.lidar_to_frame.shape != (B, T, 4, 4):
            raise ValueError(
                f"Camera: expected P2 (B, 3, 4), Tr (B, 4, 4), lidar_to_frame (B, T, 4, 4); got {tuple(self.P2.shape)}, "
                f"{tuple(self.Tr.shape)}, {tuple(self.lidar_to_frame.shape)}"
            )
        self.image_hw = (int(self.image_hw[0]), int(self.image_hw[1]))

    @classmethod
    def from_calib(cls, calib: dict, image_hw: tuple[int, int], lidar_to_frame=None) -> "Camera":
        """One sample's camera (B = 1) from `kitti.read_calib`'s dict; `lidar_to_frame`
        (T, 4, 4) defaults to the identity (T = 1, VoxFormer-S)."""
        poses = np.eye(4)[None] if lidar_to_frame is None else lidar_to_frame
        as64 = lambda m: torch.as_tensor(np.asarray(m), dtype=torch.float64)[None]  # noqa: E731
        return cls(as64(calib["P2"]), as64(calib["Tr"]), as64(poses), image_hw)

    @classmethod
    def from_kitti(cls, calib: dict, poses=None, frame: int = 0, offsets=(0,),
                   image_hw: tuple[int, int] = IMAGE_CROP) -> "Camera":
        """One sample's camera (B = 1) from a sequence's files: the frames at `offsets` from `frame`.

        Args:
            calib: `kitti.read_calib`'s dict (its "P2" and "Tr").
            poses: `kitti.read_poses`' (F, 4, 4) camera-0 poses; may be None when `offsets` is (0,).
            frame: the current frame's index.
            offsets: frames relative to the current one, current first (`VoxFormerConfig.frame_offsets`).
            image_hw: (H, W) of the images the model reads (the paper's 370 x 1220 crop).
        """
        if tuple(offsets) == (0,):
            return cls.from_calib(calib, image_hw)
        if poses is None:
            raise ValueError(f"Camera.from_kitti: offsets {tuple(offsets)} need the sequence's poses")
        return cls.from_calib(calib, image_hw, lidar_to_frames(poses, calib["Tr"], frame, offsets))

    @classmethod
    def from_batch(cls, batch: dict) -> "Camera":
        """The camera of a collated batch of dataset items ("P2", "Tr", "lidar_to_frame" and
        the size of "images" (B, T, H, W, 3))."""
        H, W = batch["images"].shape[-3:-1]
        return cls(torch.as_tensor(batch["P2"]), torch.as_tensor(batch["Tr"]), torch.as_tensor(batch["lidar_to_frame"]),
                   (H, W))

    @property
    def n_frames(self) -> int:
        """T."""
        return self.lidar_to_frame.shape[1]

    def to(self, device=None, dtype=None) -> "Camera":
        """The same camera with its matrices on `device` in `dtype`."""
        move = lambda m: m.to(device=device, dtype=dtype)  # noqa: E731
        return Camera(move(self.P2), move(self.Tr), move(self.lidar_to_frame), self.image_hw)

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """P(p, t) of Eq. 4: points of the current LiDAR frame projected into every frame's
        image with the full P2 (its 4th column, camera 2's offset from camera 0, included).

        Args:
            points: Tensor of shape (B, N, 3) giving 3D points (voxel centres) in the
                current frame's LiDAR coordinates, metres.

        Returns:
            reference: Tensor of shape (B, T, N, 2) giving the points as normalised image
                coordinates (x, y) (see `normalize_pixels`); in [0, 1] where `hit`.
            hit: bool Tensor of shape (B, T, N): depth > 0 and inside the image.
        """
        B, N, _ = points.shape
        if points.shape != (self.P2.shape[0], N, 3):
            raise ValueError(f"Camera.project: points must be (B={self.P2.shape[0]}, N, 3), got {tuple(points.shape)}")
        to_frame = self.lidar_to_frame.to(points.dtype)
        in_frame = points[:, None] @ to_frame[..., :3, :3].transpose(-1, -2) + to_frame[..., None, :3, 3]  # (B, T, N, 3)
        uv, depth = project_to_image(in_frame, self.P2[:, None], self.Tr[:, None])  # (B, T, N, 2), (B, T, N)
        return normalize_pixels(uv, self.image_hw), image_hits(uv, depth, self.image_hw)
