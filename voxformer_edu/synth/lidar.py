"""The simulated 64-beam LiDAR (HDL-64E-like): beam directions, sweeps (`lidar_sweep`),
the voxels a sweep observes and its return points."""

from __future__ import annotations

import math

import numpy as np

from voxformer_edu import kitti
from voxformer_edu.synth.config import SynthConfig
from voxformer_edu.synth.primitives import cast_rays
from voxformer_edu.synth.scene import Scene

__all__ = ["beam_directions", "sweep_ranges", "lidar_sweep", "voxel_centres", "observed_voxels", "return_points"]


def beam_directions(cfg):
    """Elevations (B,) and unit directions of a sweep in the sensor frame: 3 x float32 (B, A),
    for B beams (rings) and A azimuth steps."""
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    elevation = np.linspace(top, bottom, cfg.lidar_beams)
    azimuth = -math.pi + (np.arange(cfg.lidar_azimuth_steps) + 0.5) * (2 * math.pi / cfg.lidar_azimuth_steps)
    cos_el = np.cos(elevation)[:, None]
    dirs = (cos_el * np.cos(azimuth)[None, :], cos_el * np.sin(azimuth)[None, :],
            np.sin(elevation)[:, None] * np.ones_like(azimuth)[None, :])
    return elevation, tuple(d.astype(np.float32) for d in dirs)


def _panorama_rects(primitives, position, heading, cfg):
    """(beam, azimuth) rectangles of a sweep from `position` (world) heading `heading` that
    each primitive's bounding box can cover: int (M, 5) rows (primitive, row0, row1, col0,
    col1); a rectangle across azimuth -180 degrees is split in two."""
    n_beams, n_steps = cfg.lidar_beams, cfg.lidar_azimuth_steps
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    el_step = (top - bottom) / (n_beams - 1)
    az_step = 2 * math.pi / n_steps
    # 1. nearest and farthest horizontal distance of each box from the sensor
    cos_yaw, sin_yaw = np.cos(primitives.yaw), np.sin(primitives.yaw)
    px, py = position[0] - primitives.center[:, 0], position[1] - primitives.center[:, 1]
    lx, ly = cos_yaw * px + sin_yaw * py, -sin_yaw * px + cos_yaw * py  # sensor in each primitive's axes
    hx, hy = primitives.half[:, 0], primitives.half[:, 1]
    nearest = np.hypot(np.maximum(np.abs(lx) - hx, 0), np.maximum(np.abs(ly) - hy, 0))
    footprint = primitives.corners()[:, [0, 2, 4, 6], :2] - position[:2]  # (N, 4, 2)
    farthest = np.sqrt((footprint ** 2).sum(-1)).max(1)
    in_range = nearest < cfg.lidar_max_range
    inside = (np.abs(lx) <= hx + 0.3) & (np.abs(ly) <= hy + 0.3)  # around the sensor: every azimuth
    # 2. azimuth columns spanned by the footprint's corners
    azimuth = np.arctan2(footprint[..., 1], footprint[..., 0]) - heading  # (N, 4)
    rel = np.angle(np.exp(1j * (azimuth - azimuth[:, :1])))
    az_lo, az_hi = azimuth[:, 0] + rel.min(1), azimuth[:, 0] + rel.max(1)
    col0 = np.floor((az_lo + math.pi) / az_step - 0.5).astype(np.int64)
    col1 = np.ceil((az_hi + math.pi) / az_step - 0.5).astype(np.int64) + 1
    shift = np.floor_divide(col0, n_steps) * n_steps  # bring col0 into [0, n_steps)
    col0, col1 = col0 - shift, col1 - shift
    col0 = np.where(inside, 0, col0)
    col1 = np.where(inside, n_steps, col1)
    # 3. beam rows between the elevations of its bottom and top
    z_lo = primitives.center[:, 2] - primitives.half[:, 2] - position[2]
    z_hi = primitives.center[:, 2] + primitives.half[:, 2] - position[2]
    d_lo, d_hi = np.where(inside, 0.0, nearest), farthest
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, d_lo, d_hi))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, d_lo, d_hi))
    row0 = np.clip(np.floor((top - el_hi) / el_step), 0, n_beams).astype(np.int64)
    row1 = np.clip(np.ceil((top - el_lo) / el_step) + 1, 0, n_beams).astype(np.int64)
    index = np.arange(len(primitives))
    ok = in_range & (row1 > row0)
    first = np.stack([index, row0, row1, col0, np.minimum(col1, n_steps)], 1)[ok]  # (M, 5)
    wrap = ok & (col1 > n_steps)
    second = np.stack([index, row0, row1, np.zeros_like(col0), col1 - n_steps], 1)[wrap]  # (M', 5)
    return np.concatenate([first, second])


def sweep_ranges(primitives, pose, cfg):
    """Ranges (B, A) float32 of one LiDAR sweep from `pose` (world from LiDAR, 4 x 4).

    Beams without a return within lidar_max_range hold inf; returns closer than
    lidar_min_range are not seen.
    """
    _, sensor_dirs = beam_directions(cfg)
    R = pose[:3, :3]
    dirs = tuple((R[k, 0] * sensor_dirs[0] + R[k, 1] * sensor_dirs[1] + R[k, 2] * sensor_dirs[2]).astype(np.float32)
                 for k in range(3))
    position = pose[:3, 3]
    rects = _panorama_rects(primitives, position, math.atan2(R[1, 0], R[0, 0]), cfg)
    shape = dirs[0].shape
    t_best = np.full(shape, cfg.lidar_max_range, np.float32)
    prim_id = np.full(shape, -1, np.int32)
    cast_rays(primitives, position, rects, (0.0, 0.0, 0.0), dirs, t_best, prim_id, cfg.lidar_min_range)
    return np.where(prim_id >= 0, t_best, np.inf).astype(np.float32)


def lidar_sweep(scene: Scene, frame: int, config: SynthConfig | None = None, sensor_frame: int | None = None):
    """The simulated 64-beam sweep (HDL-64E-like) seen at `frame`.

    Args:
        scene: `Scene`.
        frame: int giving the frame whose objects are swept (moving objects frozen there).
        config: `SynthConfig` (beams, elevations, azimuth steps, ranges).
        sensor_frame: int giving the frame whose pose the sensor has (default `frame`).

    Returns:
        float32 array of shape (B, A) giving the range in metres of each beam (rows from
        the top ring down, columns from azimuth -180 degrees, counter-clockwise seen from
        above), inf where a beam has no return.
    """
    cfg = config or SynthConfig()
    sensor = frame if sensor_frame is None else sensor_frame
    for name, f in (("frame", frame), ("sensor_frame", sensor)):
        if not 0 <= f < len(scene.lidar_poses):
            raise ValueError(f"lidar_sweep: {name} {f} outside 0..{len(scene.lidar_poses) - 1}")
    return sweep_ranges(scene.primitives(frame), scene.lidar_poses[sensor], cfg)


def voxel_centres():
    """Voxel-centre coordinates along x, y, z of the SSC grid (LiDAR frame, metres)."""
    return tuple(
        (kitti.VOX_ORIGIN[a] + (np.arange(n) + 0.5) * kitti.VOXEL_SIZE).astype(np.float32)
        for a, n in enumerate(kitti.GRID_SHAPE)
    )


def observed_voxels(ranges, sensor_from_grid, cfg):
    """Voxels (X, Y, Z) bool that a sweep observes: the nearest beam (in elevation and
    azimuth) passes within half a voxel diagonal of the centre, before its return plus
    half a voxel. `sensor_from_grid` (4 x 4) maps grid (LiDAR-frame) points to the sweep's
    sensor frame; `ranges` (B, A) are the sweep's returns."""
    xs, ys, zs = voxel_centres()
    R, t = sensor_from_grid[:3, :3].astype(np.float32), sensor_from_grid[:3, 3].astype(np.float32)
    q = [R[k, 0] * xs[:, None, None] + R[k, 1] * ys[None, :, None] + R[k, 2] * zs[None, None, :] + t[k] for k in range(3)]
    r2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
    r = np.sqrt(r2)
    n_beams, n_steps = ranges.shape
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    el_step = (top - bottom) / (n_beams - 1)
    beam = np.rint((top - np.arcsin(np.clip(q[2] / np.maximum(r, 1e-6), -1, 1))) / el_step).astype(np.int64)
    step = np.floor((np.arctan2(q[1], q[0]) + math.pi) / (2 * math.pi / n_steps)).astype(np.int64) % n_steps
    ok = (beam >= 0) & (beam < n_beams)
    beam = np.clip(beam, 0, n_beams - 1)
    _, dirs = beam_directions(cfg)
    along = q[0] * dirs[0][beam, step] + q[1] * dirs[1][beam, step] + q[2] * dirs[2][beam, step]
    half_voxel = 0.5 * kitti.VOXEL_SIZE
    reach = np.where(np.isfinite(ranges), ranges, cfg.lidar_max_range)[beam, step]
    return ok & (r2 - along * along <= 3 * half_voxel * half_voxel) & (along <= reach + half_voxel) & (along > 0)


def return_points(ranges, grid_from_sensor, cfg, rng):
    """Return points float32 (N, 3) of a sweep in the grid's LiDAR frame, with range noise."""
    _, dirs = beam_directions(cfg)
    hit = np.isfinite(ranges)
    r = ranges[hit]
    if cfg.lidar_noise > 0:
        r = r + rng.normal(0, cfg.lidar_noise, r.shape).astype(np.float32)
    p = [d[hit] * r for d in dirs]
    R, t = grid_from_sensor[:3, :3], grid_from_sensor[:3, 3]
    return np.stack([R[k, 0] * p[0] + R[k, 1] * p[1] + R[k, 2] * p[2] + t[k] for k in range(3)],
                    -1).astype(np.float32)  # (N, 3)
