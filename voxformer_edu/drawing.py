"""Voxel grids as things to draw, shared by the figures (`viz`, matplotlib) and the
recordings (`record`, rerun): which voxels are drawn, where their centres lie, and the
colours of what carries no class.

A grid to draw is an (X, Y, Z) array indexed [x, y, z] in the LiDAR frame, holding
either train ids (0 empty, 1..19 classes, 255 ignored; colours `kitti.CLASS_COLORS`) or
booleans (occupied or not, drawn in `OCCUPIED_COLOR`). Any grid that spans the SSC
volume works (256 x 256 x 32 at 0.2 m, the 128 x 128 x 16 query grid at 0.4 m, smaller
ones for tests): `grid_of` infers its voxel size from its shape.
"""

from __future__ import annotations

import numpy as np

from voxformer_edu.grid import BENCHMARK_GRID, VoxelGrid
from voxformer_edu.kitti import IGNORE, N_CLASSES

__all__ = ["IGNORED_COLOR", "OCCUPIED_COLOR", "ERROR_COLORS", "check_voxel_grid", "grid_of", "drawn_voxels",
           "occupied_voxels", "observed_only"]

IGNORED_COLOR = (200, 200, 200)  # RGB of voxels labelled 255 (light grey)
OCCUPIED_COLOR = (90, 90, 90)  # RGB of occupied voxels of a bool grid, which carry no class
ERROR_COLORS = {"false_positive": (230, 30, 30), "false_negative": (30, 90, 230),
                "wrong_class": (240, 160, 0)}  # RGB of `metrics.voxel_errors`' kinds


def check_voxel_grid(grid, name: str = "labels") -> np.ndarray:
    """Check that `grid` is a voxel grid of train ids or booleans and return it as numpy.

    Args:
        grid: array of shape (X, Y, Z) giving train ids (0..19 or 255) or booleans.
        name: argument name used in the error messages.

    Returns:
        the grid as a numpy array (bool, or the integer dtype it came with).

    Raises:
        ValueError: the grid is not 3-D, not integer or bool, or holds ids outside 0..19 and 255.
    """
    grid = np.asarray(grid)
    if grid.ndim != 3:
        raise ValueError(f"{name} must be a voxel grid of shape (X, Y, Z), got an array of shape {grid.shape}")
    if grid.dtype != bool and not np.issubdtype(grid.dtype, np.integer):
        raise ValueError(f"{name} must hold train ids (integers) or booleans, got dtype {grid.dtype}")
    if grid.dtype != bool:
        bad = ((grid < 0) | (grid >= N_CLASSES)) & (grid != IGNORE)
        if bad.any():
            raise ValueError(
                f"{name} holds values {np.unique(grid[bad])[:10].tolist()} that are neither train ids 0..19 "
                f"nor {IGNORE} (ignored); raw SemanticKITTI ids must go through kitti.completion_target first"
            )
    return grid


def grid_of(shape) -> VoxelGrid:
    """The `grid.VoxelGrid` of an array of `shape` that spans the SSC volume (0.2 m voxels
    for 256 x 256 x 32, 0.4 m for 128 x 128 x 16).

    Raises:
        ValueError: the shape is not a scaled copy of the SSC grid (pass the grid then).
    """
    return BENCHMARK_GRID.at_shape(tuple(shape)[-3:])


def drawn_voxels(grid: np.ndarray, hide_ignored: bool) -> np.ndarray:
    """Bool mask of the voxels a view draws: occupied ones, or non-empty ids (255 unless hidden)."""
    if grid.dtype == bool:
        return grid
    drawn = grid != 0
    if hide_ignored:
        drawn &= grid != IGNORE
    return drawn


def occupied_voxels(grid, voxels: VoxelGrid | None = None, hide_ignored: bool = False):
    """Centres and labels of the drawn voxels of a grid, in memory (x-major) order.

    Args:
        grid: array of shape (X, Y, Z) giving train ids (0 empty, 255 ignored) or booleans.
        voxels: the `grid.VoxelGrid` it lies on; None: the SSC volume at the array's shape
            (`grid_of`).
        hide_ignored: leave out voxels labelled 255 (they are kept otherwise).

    Returns:
        centres: float32 array of shape (N, 3) giving voxel centres in the LiDAR frame
            (metres), `VoxelGrid.centres_of` the drawn indices.
        labels: uint8 array of shape (N,) giving their train ids (1..19 or 255), or None
            for a bool grid.
    """
    grid = check_voxel_grid(grid, "grid")
    voxels = grid_of(grid.shape) if voxels is None else voxels
    drawn = drawn_voxels(grid, hide_ignored)
    idx = np.argwhere(drawn)  # (N, 3)
    centres = voxels.centres_of(idx).astype(np.float32)  # (N, 3)
    labels = None if grid.dtype == bool else grid[drawn].astype(np.uint8)
    return centres, labels


def observed_only(grid, target) -> np.ndarray:
    """What the benchmark scores of a grid: a copy with every voxel whose target is 255 emptied.

    Args:
        grid: array of shape (X, Y, Z) giving train ids or booleans (a prediction, M_out).
        target: uint8 array of the same shape giving the ground truth's train ids (255 =
            not scored: never observed, or without a class).

    Returns:
        array like `grid`, 0 (False) wherever `target` is 255.
    """
    grid, target = check_voxel_grid(grid, "grid"), np.asarray(target)
    if target.shape != grid.shape:
        raise ValueError(f"grid has shape {grid.shape} but target has shape {target.shape}")
    return np.where(target == IGNORE, np.zeros((), grid.dtype), grid)
