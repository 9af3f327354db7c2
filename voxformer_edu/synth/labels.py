"""Semantic scene completion ground truth: voxel labels from the primitives
(`voxel_labels`, `LABEL_PRIORITY`) and the masks of what the sweeps observe
(`ground_truth`, `GroundTruth`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from voxformer_edu import kitti
from voxformer_edu.geometry import voxelize
from voxformer_edu.synth.config import SynthConfig
from voxformer_edu.synth.lidar import observed_voxels, return_points, sweep_ranges, voxel_centres
from voxformer_edu.synth.primitives import BOX, CYLINDER
from voxformer_edu.synth.scene import Scene

__all__ = ["LABEL_PRIORITY", "voxel_labels", "GroundTruth", "ground_truth"]

# Voxel class priority, first wins: thin and rare things before what they stand on.
LABEL_PRIORITY = (81, 80, 30, 31, 32, 11, 15, 10, 18, 20, 70, 71, 51, 50, 48, 44, 40, 49, 72)
_RANK = {raw: rank for rank, raw in enumerate(LABEL_PRIORITY)}


def voxel_labels(primitives, pose):
    """Raw ids uint16 (X, Y, Z) of the solid occupancy in the LiDAR frame of `pose`.

    A voxel takes the raw id of every primitive that overlaps it; where several do, the
    one first in `LABEL_PRIORITY` wins (primitives are written from the last rank to the
    first). Boxes: separating-axis test of two boxes that differ by a yaw; cylinders:
    exact square-circle test; ellipsoids: a first-order distance estimate against the
    voxel's extent along the surface normal.
    """
    X, Y, Z = kitti.GRID_SHAPE
    half_voxel = 0.5 * kitti.VOXEL_SIZE
    inv = np.linalg.inv(pose)
    R, t = inv[:3, :3], inv[:3, 3]
    center = primitives.center @ R.T + t  # (N, 3)
    yaw = primitives.yaw - math.atan2(pose[1, 0], pose[0, 0])
    corners = primitives.corners() @ R.T + t  # (N, 8, 3)
    origin = np.array(kitti.VOX_ORIGIN)
    lo = np.floor((corners.min(1) - origin) / kitti.VOXEL_SIZE).astype(np.int64)  # voxel index range of each box
    hi = np.floor((corners.max(1) - origin) / kitti.VOXEL_SIZE).astype(np.int64) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, (X, Y, Z))
    in_grid = np.nonzero((hi > lo).all(1))[0]
    rank = np.array([_RANK[int(raw)] for raw in primitives.raw[in_grid]], dtype=np.int64)
    order = in_grid[np.lexsort((in_grid, -rank))]  # last rank first, stable
    xs, ys, zs = voxel_centres()
    label = np.zeros((X, Y, Z), dtype=np.uint16)
    for p in order.tolist():
        (i0, j0, k0), (i1, j1, k1) = lo[p], hi[p]
        dx = xs[i0:i1, None, None] - np.float32(center[p, 0])
        dy = ys[None, j0:j1, None] - np.float32(center[p, 1])
        dz = zs[None, None, k0:k1] - np.float32(center[p, 2])
        hx, hy, hz = primitives.half[p]
        cos_yaw, sin_yaw = math.cos(yaw[p]), math.sin(yaw[p])
        kind = primitives.kind[p]
        z_ok = np.abs(dz) < half_voxel + hz - 1e-4
        if kind == BOX:
            abs_cos, abs_sin = abs(cos_yaw), abs(sin_yaw)
            mask = ((np.abs(dx) < half_voxel + hx * abs_cos + hy * abs_sin - 1e-4)
                    & (np.abs(dy) < half_voxel + hx * abs_sin + hy * abs_cos - 1e-4)
                    & (np.abs(cos_yaw * dx + sin_yaw * dy) < hx + half_voxel * (abs_cos + abs_sin) - 1e-4)
                    & (np.abs(-sin_yaw * dx + cos_yaw * dy) < hy + half_voxel * (abs_cos + abs_sin) - 1e-4) & z_ok)
        elif kind == CYLINDER:
            gap_x, gap_y = np.maximum(np.abs(dx) - half_voxel, 0), np.maximum(np.abs(dy) - half_voxel, 0)
            mask = (gap_x * gap_x + gap_y * gap_y < hx * hx) & z_ok
        else:
            lx, ly = cos_yaw * dx + sin_yaw * dy, -sin_yaw * dx + cos_yaw * dy
            level = np.sqrt((lx / hx) ** 2 + (ly / hy) ** 2 + (dz / hz) ** 2)  # 1 on the surface
            gx, gy, gz = lx / hx ** 2, ly / hy ** 2, dz / hz ** 2
            grad_norm = np.maximum(np.sqrt(gx * gx + gy * gy + gz * gz), 1e-9)
            dist = level * (level - 1) / grad_norm
            nx, ny = (cos_yaw * gx - sin_yaw * gy) / grad_norm, (sin_yaw * gx + cos_yaw * gy) / grad_norm
            mask = dist < half_voxel * (np.abs(nx) + np.abs(ny) + np.abs(gz / grad_norm))
        label[i0:i1, j0:j1, k0:k1][mask] = primitives.raw[p]
    return label


@dataclass
class GroundTruth:
    """SSC ground truth of one frame, on the 256 x 256 x 32 grid of its LiDAR frame.

    label: uint16 (X, Y, Z) raw SemanticKITTI ids (0 = empty).
    invalid: bool (X, Y, Z) voxels no sweep (current or future) observes.
    occluded: bool (X, Y, Z) voxels the current sweep does not observe.
    bin: bool (X, Y, Z) voxels holding a return of the current sweep.
    points: float32 (N, 3) the current sweep's returns (LiDAR frame, metres).
    """

    label: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    bin: np.ndarray
    points: np.ndarray = field(repr=False)


def ground_truth(scene: Scene, frame: int, config: SynthConfig | None = None) -> GroundTruth:
    """Labels, visibility masks and the voxelized sweep of one frame.

    Moving objects are frozen at `frame` for every sweep (the current one and the
    `future_sweeps` ones from the poses of frames frame + k * future_stride).

    Args:
        scene: `Scene` from `make_scene`.
        frame: int in 0..scene.n_frames-1 giving the frame index.
        config: `SynthConfig` (LiDAR resolution, future sweeps, range noise).

    Returns:
        `GroundTruth` with label, invalid, occluded and bin arrays of shape (256, 256, 32).
    """
    cfg = config or SynthConfig()
    if not 0 <= frame < len(scene.lidar_poses):
        raise ValueError(f"ground_truth: frame {frame} outside 0..{len(scene.lidar_poses) - 1}")
    primitives = scene.primitives(frame)
    pose = scene.lidar_poses[frame]
    label = voxel_labels(primitives, pose)
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, scene.sequence_id, 2, frame]))
    ranges = sweep_ranges(primitives, pose, cfg)
    points = return_points(ranges, np.eye(4), cfg, rng)
    occupied = voxelize(points)
    seen_now = observed_voxels(ranges, np.eye(4), cfg) | occupied
    seen = seen_now.copy()
    grid_from_world = np.linalg.inv(pose)
    for k in range(1, cfg.future_sweeps + 1):
        later = scene.lidar_poses[min(frame + k * cfg.future_stride, len(scene.lidar_poses) - 1)]
        later_ranges = sweep_ranges(primitives, later, cfg)
        seen |= observed_voxels(later_ranges, np.linalg.inv(later) @ pose, cfg)
        seen |= voxelize(return_points(later_ranges, grid_from_world @ later, replace(cfg, lidar_noise=0.0), rng))
    return GroundTruth(label=label, invalid=~seen, occluded=~seen_now, bin=occupied, points=points)
