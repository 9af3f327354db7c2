"""Figures for the notebooks and the demo: images, depth, voxel grids, metrics (matplotlib).

Every plotting helper takes an optional `ax` (a new figure is made when it is None) and
returns the Axes it drew on; none calls `plt.show()` or touches the backend, so the
caller decides where the figure goes (inline in a notebook, a PNG file in the demo).
The voxel views are built by pure functions (`bev_image`, `side_image`) that return
plain uint8 RGB images, so their pixels can be checked exactly.

Voxel grids are (X, Y, Z) arrays indexed [x, y, z] in the LiDAR frame (x forward, y left,
z up), holding either train ids (0 empty, 1..19 classes, 255 ignored; colours from
`kitti.CLASS_COLORS`) or booleans (occupied or not, drawn in `OCCUPIED_COLOR`). Any grid
that spans the SSC volume (51.2 x 51.2 x 6.4 m) works: 256 x 256 x 32 at 0.2 m, the
128 x 128 x 16 query grid at 0.4 m, or smaller ones for tests; its voxel size is
inferred from its shape unless given.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Patch

from voxformer_edu.grid import VoxelGrid
from voxformer_edu.kitti import CLASS_COLORS, CLASS_NAMES, IGNORE, N_CLASSES
from voxformer_edu.voxels import IGNORED_COLOR, OCCUPIED_COLOR, check_voxel_grid, drawn_voxels, grid_of, occupied_voxels

__all__ = [
    "BACKGROUND_COLOR", "show_image", "show_depth", "occupancy_by_truth", "bev_image", "side_image", "bev",
    "side_view", "voxels_3d", "legend", "class_iou_bars", "error_vs_distance",
]

BACKGROUND_COLOR = (255, 255, 255)  # RGB of columns with nothing occupied
# Colour of every uint8 label value: train ids 0..19 and 255 (ignored); 20..254 never occur.
_PALETTE = np.zeros((256, 3), dtype=np.uint8)
_PALETTE[:N_CLASSES] = CLASS_COLORS
_PALETTE[IGNORE] = IGNORED_COLOR


def _axes(ax, projection=None):
    """The given Axes, or the Axes of a new figure."""
    if ax is not None:
        return ax
    _, ax = plt.subplots(subplot_kw={"projection": projection} if projection else None)
    return ax


def _check_image(image, name: str = "image") -> np.ndarray:
    """`image` as numpy, checked to be uint8 RGB of shape (H, W, 3)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"{name} must be a uint8 RGB array of shape (H, W, 3), got {image.dtype} {image.shape}")
    return image


# ----------------------------------------------------------------------------------------
# Images


def show_image(image, ax=None, title: str | None = None):
    """Show an RGB camera image without axis ticks.

    Args:
        image: uint8 array of shape (H, W, 3) giving RGB values 0..255.
        ax: Axes to draw on; None makes a new figure.
        title: optional title.

    Returns:
        the Axes.
    """
    image = _check_image(image)
    ax = _axes(ax)
    ax.imshow(image)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    return ax


def show_depth(image, depth, ax=None, max_depth: float = 60.0, alpha: float = 0.7, title: str | None = None):
    """Show an image with a depth map drawn over it and a colour bar in metres.

    Pixels without a depth (0 or non-finite) stay transparent, so sparse depth (projected
    LiDAR, pseudo points) shows the image between its samples.

    Args:
        image: uint8 array of shape (H, W, 3) giving RGB values 0..255.
        depth: float array of shape (H, W) giving depth along the optical axis in metres
            (0 = none); colours saturate at `max_depth`.
        ax: Axes to draw on; None makes a new figure.
        max_depth: depth in metres at the top of the colour scale.
        alpha: opacity of the depth overlay, 0..1.
        title: optional title.

    Returns:
        the Axes.
    """
    image = _check_image(image)
    depth = np.asarray(depth, dtype=np.float64)
    if depth.shape != image.shape[:2]:
        raise ValueError(f"depth must have the image's shape {image.shape[:2]} (H, W), got {depth.shape}")
    ax = _axes(ax)
    ax.imshow(image)
    shown = np.ma.masked_where(~np.isfinite(depth) | (depth <= 0), depth)
    overlay = ax.imshow(shown, cmap="turbo", vmin=0.0, vmax=max_depth, alpha=alpha, interpolation="nearest")
    ax.figure.colorbar(overlay, ax=ax, label="depth (m)", fraction=0.046, pad=0.02)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    return ax


# ----------------------------------------------------------------------------------------
# Voxel grids


def _first_drawn_colour(grid, axis: int, from_end: bool, hide_ignored: bool, background) -> np.ndarray:
    """RGB of the first drawn voxel along `axis` (searching from the high end if `from_end`).

    Returns an array of the grid's shape without `axis`, plus a trailing 3; `background`
    where no voxel along the axis is drawn.
    """
    drawn = drawn_voxels(grid, hide_ignored)
    if from_end:
        drawn = np.flip(drawn, axis)
    hit = drawn.any(axis)
    pos = drawn.argmax(axis)
    if from_end:
        pos = grid.shape[axis] - 1 - pos
    if grid.dtype == bool:
        rgb = np.broadcast_to(np.array(OCCUPIED_COLOR, dtype=np.uint8), hit.shape + (3,)).copy()
    else:
        label = np.take_along_axis(grid, np.expand_dims(pos, axis), axis).squeeze(axis)
        rgb = _PALETTE[label]
    rgb[~hit] = background
    return rgb


def occupancy_by_truth(occupied, target) -> np.ndarray:
    """Colour an occupancy grid by the ground truth, to see what it gets right.

    Args:
        occupied: bool array of shape (X, Y, Z) giving predicted occupancy (M_in, M_out).
        target: uint8 array of the same shape giving train ids (0 empty, 255 ignored).

    Returns:
        uint8 array (X, Y, Z): 0 where not occupied; the true class where occupied and the
        target is a class; 255 (drawn grey) where occupied but the target is empty or ignored.
    """
    occupied, target = np.asarray(occupied, dtype=bool), np.asarray(target)
    if occupied.shape != target.shape:
        raise ValueError(f"occupied has shape {occupied.shape} but target has shape {target.shape}")
    return np.where(occupied, np.where(target == 0, IGNORE, target), 0).astype(np.uint8)


def bev_image(labels, hide_ignored: bool = False, background=BACKGROUND_COLOR) -> np.ndarray:
    """Bird's-eye view of a voxel grid: per (x, y) column, the colour of its highest voxel.

    The image is laid out as seen from above with the car looking up the page: x
    (forward) points up and y (left) points left, so row 0 is the far edge of the volume
    (largest x), column 0 its left edge (largest y), and the ego car sits at the bottom
    middle. Pixel (r, c) shows voxel column (x, y) = (X - 1 - r, Y - 1 - c).

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        hide_ignored: treat 255 as empty, so the voxel below it shows; otherwise an ignored
            voxel on top is drawn in `IGNORED_COLOR`.
        background: (3,) RGB of columns with no drawn voxel.

    Returns:
        uint8 array of shape (X, Y, 3) giving RGB values.
    """
    grid = check_voxel_grid(labels)
    top = _first_drawn_colour(grid, 2, True, hide_ignored, background)  # (X, Y, 3), highest z
    return np.ascontiguousarray(top[::-1, ::-1])  # (X, Y, 3): rows x descending, cols y descending


def side_image(labels, hide_ignored: bool = False, background=BACKGROUND_COLOR) -> np.ndarray:
    """Side view of a voxel grid, seen from the car's right (from -y, looking towards +y).

    x (forward) points right and z (up) points up: pixel (r, c) shows the first drawn
    voxel of the row of voxels (x, z) = (c, Z - 1 - r), i.e. the one with the smallest y.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        hide_ignored: treat 255 as empty (otherwise drawn in `IGNORED_COLOR`).
        background: (3,) RGB of rows of voxels with nothing drawn.

    Returns:
        uint8 array of shape (Z, X, 3) giving RGB values.
    """
    grid = check_voxel_grid(labels)
    side = _first_drawn_colour(grid, 1, False, hide_ignored, background)  # (X, Z, 3), smallest y
    return np.ascontiguousarray(side.transpose(1, 0, 2)[::-1])  # (Z, X, 3): rows z descending


def bev(labels, ax=None, hide_ignored: bool = False, voxels: VoxelGrid | None = None, title: str | None = None):
    """Draw `bev_image` with axis ticks in metres and a marker at the ego car.

    x (forward) points up the figure and y (left) points left; the ego car (the LiDAR
    origin) is the triangle at the bottom middle.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        ax: Axes to draw on; None makes a new figure.
        hide_ignored: treat 255 as empty (otherwise drawn light grey).
        voxels: the `grid.VoxelGrid` of `labels`; None: the SSC volume at its shape.
        title: optional title.

    Returns:
        the Axes.
    """
    image = bev_image(labels, hide_ignored)
    X, Y = image.shape[:2]
    voxels = grid_of(np.shape(labels)) if voxels is None else voxels
    size, (x0, y0, _) = voxels.voxel_size, voxels.origin
    ax = _axes(ax)
    # extent = (left, right, bottom, top): +y on the left, +x at the top.
    ax.imshow(image, extent=(y0 + Y * size, y0, x0, x0 + X * size), interpolation="nearest")
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=8, clip_on=False)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title)
    return ax


def side_view(labels, ax=None, hide_ignored: bool = False, voxels: VoxelGrid | None = None, title: str | None = None):
    """Draw `side_image` (x to the right, z up) with axis ticks in metres.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        ax: Axes to draw on; None makes a new figure.
        hide_ignored: treat 255 as empty (otherwise drawn light grey).
        voxels: the `grid.VoxelGrid` of `labels`; None: the SSC volume at its shape.
        title: optional title.

    Returns:
        the Axes.
    """
    image = side_image(labels, hide_ignored)
    Z, X = image.shape[:2]
    voxels = grid_of(np.shape(labels)) if voxels is None else voxels
    size, (x0, _, z0) = voxels.voxel_size, voxels.origin
    ax = _axes(ax)
    ax.imshow(image, extent=(x0, x0 + X * size, z0, z0 + Z * size), interpolation="nearest")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("z (m, up)")
    if title:
        ax.set_title(title)
    return ax


def voxels_3d(labels, ax=None, max_voxels: int = 20000, hide_ignored: bool = False, voxels: VoxelGrid | None = None,
              title: str | None = None):
    """3D scatter of the drawn voxels' centres in class colours, light enough for a notebook.

    When more than `max_voxels` voxels are drawn, an evenly spaced subset of them (in
    memory order, so the same grid always gives the same subset) is shown.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        ax: 3D Axes (projection="3d") to draw on; None makes a new figure.
        max_voxels: the most points drawn (>= 1).
        hide_ignored: leave out voxels labelled 255 (otherwise drawn light grey).
        voxels: the `grid.VoxelGrid` of `labels`; None: the SSC volume at its shape.
        title: optional title.

    Returns:
        the 3D Axes.
    """
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be at least 1, got {max_voxels}")
    if ax is not None and ax.name != "3d":
        raise ValueError("voxels_3d needs a 3D Axes: make it with projection='3d'")
    grid = check_voxel_grid(labels)
    voxels = grid_of(grid.shape) if voxels is None else voxels
    centres, ids = occupied_voxels(grid, voxels, hide_ignored)
    if len(centres) > max_voxels:
        keep = np.linspace(0, len(centres) - 1, max_voxels).round().astype(np.int64)
        centres = centres[keep]
        ids = None if ids is None else ids[keep]
    rgb = np.broadcast_to(np.array(OCCUPIED_COLOR), centres.shape) if ids is None else _PALETTE[ids]
    ax = _axes(ax, projection="3d")
    ax.scatter(centres[:, 0], centres[:, 1], centres[:, 2], c=rgb / 255.0, s=2, marker="s", depthshade=False)
    span, origin = np.array(voxels.extent), voxels.origin
    ax.set_xlim(origin[0], origin[0] + span[0])
    ax.set_ylim(origin[1], origin[1] + span[1])
    ax.set_zlim(origin[2], origin[2] + span[2])
    ax.set_box_aspect(tuple(span))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    if title:
        ax.set_title(title)
    return ax


def legend(ax, classes=None):
    """Add a legend of class colours to `ax`, outside its right edge.

    Args:
        ax: Axes to put the legend on.
        classes: train ids to list (1..19 by default); 255 adds an "ignored" entry.

    Returns:
        the Axes.
    """
    classes = range(1, N_CLASSES) if classes is None else [int(c) for c in classes]
    handles = []
    for c in classes:
        if c == IGNORE:
            handles.append(Patch(color=np.array(IGNORED_COLOR) / 255.0, label="ignored"))
        elif 0 <= c < N_CLASSES:
            handles.append(Patch(color=CLASS_COLORS[c] / 255.0, label=CLASS_NAMES[c]))
        else:
            raise ValueError(f"classes must hold train ids 0..19 or {IGNORE}, got {c}")
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize="small", frameon=False)
    return ax


# ----------------------------------------------------------------------------------------
# Metrics


def _semantic_iou(values, name: str) -> np.ndarray:
    """IoU of classes 1..19 from an array of 20 (entry 0, empty, dropped) or 19 fractions."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape not in ((N_CLASSES,), (N_CLASSES - 1,)):
        raise ValueError(f"{name} must have shape (20,) or (19,) (one IoU per class), got {values.shape}")
    if np.nanmax(values) > 1.0 or np.nanmin(values) < 0.0:
        raise ValueError(f"{name} must hold fractions in [0, 1] (percentages divided by 100)")
    return values[-(N_CLASSES - 1):]


def class_iou_bars(iou_per_class, ax=None, reference=None, label: str = "ours", reference_label: str = "paper",
                   title: str | None = None):
    """Bar chart of per-class IoU in percent, optionally beside reference numbers.

    Args:
        iou_per_class: array of shape (20,) (entry 0, empty, is skipped) or (19,) giving
            the IoU of each class as a fraction in [0, 1], e.g. `SSCMetrics.compute()`'s
            "iou_per_class".
        ax: Axes to draw on; None makes a new figure.
        reference: optional array of the same kind giving reference IoUs (fractions), e.g.
            the paper's Table 1 row divided by 100; drawn as grey bars beside ours.
        label: legend name of `iou_per_class`.
        reference_label: legend name of `reference`.
        title: optional title.

    Returns:
        the Axes.
    """
    ours = _semantic_iou(iou_per_class, "iou_per_class") * 100.0
    ax = _axes(ax)
    x = np.arange(N_CLASSES - 1)
    width = 0.8 if reference is None else 0.4
    ax.bar(x - (0 if reference is None else width / 2), ours, width, color=CLASS_COLORS[1:] / 255.0,
           edgecolor="black", linewidth=0.5, label=label)
    if reference is not None:
        ref = _semantic_iou(reference, "reference") * 100.0
        ax.bar(x + width / 2, ref, width, color="0.75", edgecolor="black", linewidth=0.5, hatch="//",
               label=reference_label)
        ax.legend(fontsize="small")
    ax.set_xticks(x, CLASS_NAMES[1:], rotation=90)
    ax.set_ylabel("IoU (%)")
    ax.set_xlim(-0.6, N_CLASSES - 1.4)
    if title:
        ax.set_title(title)
    return ax


def error_vs_distance(bin_centres, errors, ax=None, label: str | None = None, title: str | None = None):
    """Line plot of a depth error against distance (bins without samples may hold NaN).

    Args:
        bin_centres: array of shape (B,) giving the centre of each distance bin in metres.
        errors: array of shape (B,) giving the error in each bin in metres (e.g. mean
            absolute depth error); NaN marks an empty bin and leaves a gap.
        ax: Axes to draw on; None makes a new figure (call again with the same Axes to
            compare several curves).
        label: legend name of this curve.
        title: optional title.

    Returns:
        the Axes.
    """
    bin_centres = np.asarray(bin_centres, dtype=np.float64)
    errors = np.asarray(errors, dtype=np.float64)
    if bin_centres.ndim != 1 or errors.shape != bin_centres.shape:
        raise ValueError(
            f"bin_centres and errors must be 1-D of the same length, got {bin_centres.shape} and {errors.shape}"
        )
    ax = _axes(ax)
    ax.plot(bin_centres, errors, marker="o", markersize=3, label=label)
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("depth error (m)")
    ax.grid(True, alpha=0.3)
    if label is not None:
        ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    return ax
