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

What the benchmark scores: only voxels whose target is not 255 count. A prediction fills the
whole volume, most of it never observed, while the ground truth is drawn without its 255
voxels; pass `observed=target != 255` to a voxel view and the prediction is drawn in its class
colours only where it is scored, the rest in grey stripes whatever its class
(`unobserved="hatched"`: no pale class colour that could pass for another class) or not at all
("off"). Every view of class ids carries a legend of the classes it shows, beside the view,
never over it (`legend=False` drops it); `class_iou_bars` marks the classes the data lack.
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from mpl_toolkits.axes_grid1 import make_axes_locatable

from voxformer_edu.grid import VoxelGrid
from voxformer_edu.kitti import CLASS_COLORS, CLASS_NAMES, IGNORE, N_CLASSES
from voxformer_edu.drawing import IGNORED_COLOR, OCCUPIED_COLOR, check_voxel_grid, drawn_voxels, grid_of, occupied_voxels

__all__ = [
    "BACKGROUND_COLOR", "UNSCORED_COLOR", "show_image", "show_depth", "occupancy_by_truth", "bev_image", "side_image",
    "bev_share_image", "bev", "bev_share", "side_view", "voxels_3d", "legend", "class_legend", "attention_samples",
    "class_iou_bars", "error_vs_distance",
]

BACKGROUND_COLOR = (255, 255, 255)  # RGB of columns with nothing occupied
UNSCORED_COLOR = (150, 150, 150)  # RGB of the stripes (and 3D crosses) that draw what is not scored, whatever its class
UNSCORED_STRIPES = 4  # a stripe every 4 pixels (one pixel wide), diagonal, over the background
UNOBSERVED_LABEL = "grey stripes: not scored (never observed)"
UNOBSERVED_LABEL_3D = "grey x: not scored (never observed)"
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
    bar_axes = make_axes_locatable(ax).append_axes("right", size="1.5%", pad=0.05)  # exactly the image's height
    ax.figure.colorbar(overlay, cax=bar_axes, label="depth (m)")
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    return ax


# ----------------------------------------------------------------------------------------
# Voxel grids


def _hatch(image: np.ndarray, unscored: np.ndarray, background) -> np.ndarray:
    """`image` (R, C, 3) with the pixels of `unscored` (R, C) in diagonal stripes: `UNSCORED_COLOR`
    where (r + c) % UNSCORED_STRIPES == 0, `background` elsewhere."""
    r, c = np.indices(unscored.shape)
    image[unscored] = background
    image[unscored & ((r + c) % UNSCORED_STRIPES == 0)] = UNSCORED_COLOR
    return image


def _check_observed(observed, shape, unobserved: str):
    """`observed` as a bool array of `shape` (None passes), and `unobserved` checked."""
    if unobserved not in ("hatched", "off"):
        raise ValueError(f'unobserved must be "hatched" or "off", got {unobserved!r}')
    if observed is None:
        return None
    observed = np.asarray(observed)
    if observed.dtype != bool or observed.shape != shape:
        raise ValueError(f"observed must be a bool mask of the grid's shape {shape} (e.g. target != 255), "
                         f"got {observed.dtype} {observed.shape}")
    return observed


def _first_drawn_colour(grid, axis: int, from_end: bool, hide_ignored: bool, background, drawn=None) -> np.ndarray:
    """RGB of the first drawn voxel along `axis` (searching from the high end if `from_end`).

    Returns an array of the grid's shape without `axis`, plus a trailing 3; `background`
    where no voxel along the axis is drawn. `drawn` overrides the mask of drawn voxels.
    """
    drawn = drawn_voxels(grid, hide_ignored) if drawn is None else drawn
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


def _view_colours(grid, axis: int, from_end: bool, hide_ignored: bool, background, observed, unobserved):
    """`_first_drawn_colour` of the observed voxels, and the bool mask of the lines of voxels that
    hold none but some unobserved drawn voxel (to be hatched; all False when `unobserved` is "off")."""
    if observed is None:
        rgb = _first_drawn_colour(grid, axis, from_end, hide_ignored, background)
        return rgb, np.zeros(rgb.shape[:2], dtype=bool)
    drawn = drawn_voxels(grid, hide_ignored)
    rgb = _first_drawn_colour(grid, axis, from_end, hide_ignored, background, drawn & observed)
    unscored = ~(drawn & observed).any(axis) & (drawn & ~observed).any(axis)
    return rgb, unscored & (unobserved == "hatched")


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


def bev_image(labels, hide_ignored: bool = False, background=BACKGROUND_COLOR, observed=None,
              unobserved: str = "hatched") -> np.ndarray:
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
        observed: optional bool array of shape (X, Y, Z) giving the voxels the benchmark
            scores (`target != 255`). Then a column shows its highest observed drawn voxel,
            and a column with none but with unobserved drawn voxels shows diagonal stripes,
            whatever their class: pixel (r, c) is `UNSCORED_COLOR` where (r + c) %
            `UNSCORED_STRIPES` is 0, the background elsewhere; the background alone when
            `unobserved` is "off".
        unobserved: "hatched" or "off", used with `observed`.

    Returns:
        uint8 array of shape (X, Y, 3) giving RGB values.
    """
    grid = check_voxel_grid(labels)
    observed = _check_observed(observed, grid.shape, unobserved)
    top, unscored = _view_colours(grid, 2, True, hide_ignored, background, observed, unobserved)  # (X, Y, 3), highest z
    # (X, Y, 3): rows x descending, cols y descending
    return _hatch(np.ascontiguousarray(top[::-1, ::-1]), unscored[::-1, ::-1], background)


def side_image(labels, hide_ignored: bool = False, background=BACKGROUND_COLOR, observed=None,
               unobserved: str = "hatched") -> np.ndarray:
    """Side view of a voxel grid, seen from the car's right (from -y, looking towards +y).

    x (forward) points right and z (up) points up: pixel (r, c) shows the first drawn
    voxel of the row of voxels (x, z) = (c, Z - 1 - r), i.e. the one with the smallest y.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        hide_ignored: treat 255 as empty (otherwise drawn in `IGNORED_COLOR`).
        background: (3,) RGB of rows of voxels with nothing drawn.
        observed: optional bool array of shape (X, Y, Z) giving the scored voxels, as in
            `bev_image` (the first observed drawn voxel wins; stripes or nothing otherwise).
        unobserved: "hatched" or "off", used with `observed`.

    Returns:
        uint8 array of shape (Z, X, 3) giving RGB values.
    """
    grid = check_voxel_grid(labels)
    observed = _check_observed(observed, grid.shape, unobserved)
    side, unscored = _view_colours(grid, 1, False, hide_ignored, background, observed, unobserved)  # (X, Z, 3)
    # (Z, X, 3): rows z descending
    return _hatch(np.ascontiguousarray(side.transpose(1, 0, 2)[::-1]), unscored.T[::-1], background)


def _shown_classes(grid, hide_ignored: bool, observed, unobserved: str) -> list[int]:
    """Train ids a view of `grid` draws (1..19, and 255 when drawn), in id order."""
    if grid.dtype == bool:
        return []
    drawn = drawn_voxels(grid, hide_ignored)
    if observed is not None and unobserved == "off":
        drawn = drawn & observed
    return [int(c) for c in np.unique(grid[drawn])]


def _view_legend(ax, grid, hide_ignored, observed, unobserved, legend, rows: int):
    """The legend of a voxel view: the classes it draws (in its class colours), and the entry of
    what is not scored when there is some."""
    if legend is False or grid.dtype == bool:
        return
    labels = legend if isinstance(legend, dict) else {}
    drawn = drawn_voxels(grid, hide_ignored)
    classes = _shown_classes(grid, hide_ignored, observed, unobserved)
    if observed is not None:
        classes = [c for c in classes if (drawn & observed & (grid == c)).any()]  # unscored ones are grey
    unscored = observed is not None and unobserved == "hatched" and bool((drawn & ~observed).any())
    if classes or unscored:
        class_legend(ax, classes, labels=labels, unscored=unscored, rows=rows, three_d=ax.name == "3d")


def bev(labels, ax=None, hide_ignored: bool = False, voxels: VoxelGrid | None = None, title: str | None = None,
        observed=None, unobserved: str = "hatched", legend: bool | dict = True):
    """Draw `bev_image` with axis ticks in metres, a marker at the ego car and a class legend.

    x (forward) points up the figure and y (left) points left; the ego car (the LiDAR
    origin) is the triangle at the bottom middle.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        ax: Axes to draw on; None makes a new figure.
        hide_ignored: treat 255 as empty (otherwise drawn light grey).
        voxels: the `grid.VoxelGrid` of `labels`; None: the SSC volume at its shape.
        title: optional title.
        observed: optional bool array of the grid's shape giving the voxels the benchmark
            scores (`target != 255`): what lies outside is drawn in grey stripes or not at all.
        unobserved: "hatched" or "off", used with `observed`.
        legend: for a grid of train ids, a legend of the classes drawn, right of the Axes;
            a dict maps ids to other names (e.g. {255: "empty in the truth"}); False: none.

    Returns:
        the Axes.
    """
    grid = check_voxel_grid(labels)
    observed = _check_observed(observed, grid.shape, unobserved)
    image = bev_image(grid, hide_ignored, observed=observed, unobserved=unobserved)
    X, Y = image.shape[:2]
    voxels = grid_of(grid.shape) if voxels is None else voxels
    size, (x0, y0, _) = voxels.voxel_size, voxels.origin
    ax = _axes(ax)
    # extent = (left, right, bottom, top): +y on the left, +x at the top.
    ax.imshow(image, extent=(y0 + Y * size, y0, x0, x0 + X * size), interpolation="nearest")
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=8, clip_on=False)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title)
    _view_legend(ax, grid, hide_ignored, observed, unobserved, legend, rows=20)
    return ax


def bev_share_image(mask) -> np.ndarray:
    """Bird's-eye view of a bool grid as the share of each column's voxels that are set.

    Laid out like `bev_image` (pixel (r, c) is column (x, y) = (X - 1 - r, Y - 1 - c)).

    Args:
        mask: bool array of shape (X, Y, Z), e.g. `.invalid` or M_out.

    Returns:
        float64 array of shape (X, Y) giving the share in [0, 1].
    """
    mask = np.asarray(mask)
    if mask.ndim != 3 or mask.dtype != bool:
        raise ValueError(f"mask must be a bool voxel grid of shape (X, Y, Z), got {mask.dtype} {mask.shape}")
    return np.ascontiguousarray(mask.mean(axis=2)[::-1, ::-1])


def bev_share(mask, ax=None, voxels: VoxelGrid | None = None, title: str | None = None,
              label: str = "share of the column's voxels", cmap: str = "viridis"):
    """Draw `bev_share_image` (0..1, with a colour bar) in metres, like `bev`.

    Where `bev` of a bool grid paints every column with any voxel set in one grey (nearly the
    whole volume for `.invalid` or M_out), this shows how much of each column is set.

    Args:
        mask: bool array of shape (X, Y, Z).
        ax: Axes to draw on; None makes a new figure.
        voxels: the `grid.VoxelGrid` of `mask`; None: the SSC volume at its shape.
        title: optional title.
        label: colour bar label.
        cmap: matplotlib colour map (0 at its low end).

    Returns:
        the Axes.
    """
    share = bev_share_image(mask)
    X, Y = share.shape
    voxels = grid_of(np.shape(mask)) if voxels is None else voxels
    size, (x0, y0, _) = voxels.voxel_size, voxels.origin
    ax = _axes(ax)
    shown = ax.imshow(share, extent=(y0 + Y * size, y0, x0, x0 + X * size), interpolation="nearest", cmap=cmap,
                      vmin=0.0, vmax=1.0)
    ax.figure.colorbar(shown, ax=ax, label=label, fraction=0.046, pad=0.04)
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=8, clip_on=False)
    ax.set_xlabel("y (m, left)")
    ax.set_ylabel("x (m, forward)")
    if title:
        ax.set_title(title)
    return ax


def side_view(labels, ax=None, hide_ignored: bool = False, voxels: VoxelGrid | None = None, title: str | None = None,
              observed=None, unobserved: str = "hatched", legend: bool | dict = True):
    """Draw `side_image` (x to the right, z up) with axis ticks in metres and a class legend.

    Args:
        labels: array of shape (X, Y, Z) giving train ids (0 empty, 1..19, 255 ignored)
            or booleans (occupied).
        ax: Axes to draw on; None makes a new figure.
        hide_ignored: treat 255 as empty (otherwise drawn light grey).
        voxels: the `grid.VoxelGrid` of `labels`; None: the SSC volume at its shape.
        title: optional title.
        observed: optional bool mask of the scored voxels, as in `bev`.
        unobserved: "hatched" or "off", used with `observed`.
        legend: as in `bev` (a short legend in several columns, right of the Axes).

    Returns:
        the Axes.
    """
    grid = check_voxel_grid(labels)
    observed = _check_observed(observed, grid.shape, unobserved)
    image = side_image(grid, hide_ignored, observed=observed, unobserved=unobserved)
    Z, X = image.shape[:2]
    voxels = grid_of(grid.shape) if voxels is None else voxels
    size, (x0, _, z0) = voxels.voxel_size, voxels.origin
    ax = _axes(ax)
    ax.imshow(image, extent=(x0, x0 + X * size, z0, z0 + Z * size), interpolation="nearest")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("z (m, up)")
    if title:
        ax.set_title(title)
    _view_legend(ax, grid, hide_ignored, observed, unobserved, legend, rows=4)
    return ax


def voxels_3d(labels, ax=None, max_voxels: int = 20000, hide_ignored: bool = False, voxels: VoxelGrid | None = None,
              title: str | None = None, observed=None, unobserved: str = "hatched", legend: bool | dict = True):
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
        observed: optional bool mask of the scored voxels, as in `bev`: the others are drawn
            as small grey crosses whatever their class ("hatched") or left out ("off").
        unobserved: "hatched" or "off", used with `observed`.
        legend: as in `bev`.

    Returns:
        the 3D Axes.
    """
    if max_voxels < 1:
        raise ValueError(f"max_voxels must be at least 1, got {max_voxels}")
    if ax is not None and ax.name != "3d":
        raise ValueError("voxels_3d needs a 3D Axes: make it with projection='3d'")
    grid = check_voxel_grid(labels)
    observed = _check_observed(observed, grid.shape, unobserved)
    voxels = grid_of(grid.shape) if voxels is None else voxels
    centres, ids = occupied_voxels(grid, voxels, hide_ignored)
    seen = np.ones(len(centres), dtype=bool) if observed is None else observed[drawn_voxels(grid, hide_ignored)]
    if observed is not None and unobserved == "off":
        centres, seen = centres[seen], seen[seen]
        ids = None if ids is None else ids[observed[drawn_voxels(grid, hide_ignored)]]
    if len(centres) > max_voxels:
        keep = np.linspace(0, len(centres) - 1, max_voxels).round().astype(np.int64)
        centres, seen = centres[keep], seen[keep]
        ids = None if ids is None else ids[keep]
    rgb = np.broadcast_to(np.array(OCCUPIED_COLOR, dtype=np.uint8), centres.shape).copy() if ids is None else _PALETTE[ids]
    ax = _axes(ax, projection="3d")
    if (~seen).any():  # first, so the scored voxels are drawn over them
        ax.scatter(centres[~seen, 0], centres[~seen, 1], centres[~seen, 2], color=np.array(UNSCORED_COLOR) / 255.0,
                   s=3, marker="x", linewidths=0.4, depthshade=False)
    ax.scatter(centres[seen, 0], centres[seen, 1], centres[seen, 2], c=rgb[seen] / 255.0, s=2, marker="s",
               depthshade=False)
    span, origin = np.array(voxels.extent), voxels.origin
    ax.set_xlim(origin[0], origin[0] + span[0])
    ax.set_ylim(origin[1], origin[1] + span[1])
    ax.set_zlim(origin[2], origin[2] + span[2])
    ax.set_box_aspect(tuple(span))
    ax.set_zticks([origin[2], origin[2] + span[2]])  # the volume's floor and top: the short axis has room for two
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    if title:
        ax.set_title(title)
    _view_legend(ax, grid, hide_ignored, observed, unobserved, legend, rows=20)
    return ax


def _legend_handles(classes, labels=None, unscored: bool = False, three_d: bool = False) -> list:
    """Patches of the class colours (255 "ignored"), plus the entry of what is not scored (grey
    stripes; in a 3D view grey crosses)."""
    labels = {} if labels is None else {int(k): v for k, v in labels.items()}
    handles = []
    for c in classes:
        c = int(c)
        if c == IGNORE:
            handles.append(Patch(color=np.array(IGNORED_COLOR) / 255.0, label=labels.get(c, "ignored")))
        elif 0 <= c < N_CLASSES:
            handles.append(Patch(color=CLASS_COLORS[c] / 255.0, label=labels.get(c, CLASS_NAMES[c])))
        else:
            raise ValueError(f"classes must hold train ids 0..19 or {IGNORE}, got {c}")
    if unscored and three_d:
        handles.append(Line2D([], [], ls="none", marker="x", markersize=5, markeredgewidth=1.0,
                              color=np.array(UNSCORED_COLOR) / 255.0, label=labels.get(-1, UNOBSERVED_LABEL_3D)))
    elif unscored:
        handles.append(Patch(facecolor=np.array(BACKGROUND_COLOR) / 255.0, edgecolor=np.array(UNSCORED_COLOR) / 255.0,
                             hatch="////", linewidth=0.0, label=labels.get(-1, UNOBSERVED_LABEL)))
    return handles


def class_legend(ax, classes, labels=None, unscored: bool = False, rows: int = 12, three_d: bool = False):
    """Put a legend of the given classes' colours right of `ax`, in as many columns as needed.

    Args:
        ax: Axes to put the legend on (2D or 3D).
        classes: train ids to list (1..19; 255 adds an "ignored" entry).
        labels: optional dict from id to the name shown instead (255: what grey means here;
            -1: the entry of what is not scored).
        unscored: add an entry for what is drawn as not scored (grey stripes).
        rows: the most entries per column.
        three_d: the entry of what is not scored is a grey cross (`voxels_3d`), not stripes.

    Returns:
        the Legend.
    """
    handles = _legend_handles(classes, labels, unscored, three_d)
    if not handles:
        raise ValueError("class_legend needs at least one class to list")
    ncol = max(1, math.ceil(len(handles) / max(rows, 1)))
    right = 1.15 if ax.name == "3d" else 1.02  # a 3D view's z-axis labels stand outside its box
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(right, 1.0), fontsize="small", frameon=False,
                     ncol=ncol, handlelength=1.2, columnspacing=0.8, borderaxespad=0.0)


def legend(ax, classes=None, columns: int = 5):
    """A legend-only panel: the class colours filling `ax`, whose axes are switched off
    (beside a view, `class_legend` puts them right of it instead).

    Args:
        ax: Axes to fill.
        classes: train ids to list (1..19 by default); 255 adds an "ignored" entry.
        columns: entries per row.

    Returns:
        the Axes.
    """
    classes = range(1, N_CLASSES) if classes is None else [int(c) for c in classes]
    ax.set_axis_off()
    ax.legend(handles=_legend_handles(classes), loc="center", ncol=columns, fontsize="small", frameon=False)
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


def attention_samples(image, pixels, references, labels, colors, ax=None, title: str | None = None):
    """An image with the cross-attention sampling points of a few queries (Eq. 4), one colour
    per query, each query's reference point (its voxel centre projected, P(p, t)) as a
    cross, and a legend naming the queries. Samples that fall off the image are drawn too:
    the view widens to hold them (the image reads zeros there).

    Args:
        image: uint8 array (H, W, 3), RGB.
        pixels: float array (n, ..., 2) giving each query's sampling points as pixel (u, v).
        references: float array (n, 2) giving each query's reference point, pixels.
        labels: n strings, the legend's entries.
        colors: uint8 array (n, 3), RGB per query.
        ax: Axes to draw on; None makes a new figure sized to the image.
        title: optional title.

    Returns:
        the Axes.
    """
    image = _check_image(image)
    pixels, references = np.asarray(pixels, dtype=np.float64), np.asarray(references, dtype=np.float64)
    if ax is None:
        H, W = image.shape[:2]
        _, ax = plt.subplots(figsize=(14, 14 * H / W + 1.2), layout="constrained")
    ax.imshow(image)
    for uv, ref, label, color in zip(pixels, references, labels, np.asarray(colors) / 255):
        uv = uv.reshape(-1, 2)
        ax.scatter(uv[:, 0], uv[:, 1], s=10, color=color, label=label)
        ax.scatter([ref[0]], [ref[1]], s=120, marker="x", color=color, linewidths=2.5)
    every = np.concatenate([pixels.reshape(-1, 2), references, [[0, 0], [image.shape[1], image.shape[0]]]])
    (u0, v0), (u1, v1) = every.min(0) - 10, every.max(0) + 10
    ax.set_xlim(u0, u1)
    ax.set_ylim(v1, v0)
    ax.scatter([], [], s=120, marker="x", color="black", label="reference point P(p, t)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=9, frameon=False)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    if title:
        ax.set_title(title)
    return ax


def class_iou_bars(iou_per_class, ax=None, reference=None, label: str = "ours", reference_label: str = "paper",
                   title: str | None = None, present=None):
    """Bar chart of per-class IoU in percent, optionally beside reference numbers.

    A class the evaluated data lack has IoU 0 in the benchmark's mean, yet it says nothing of
    the model: with `present`, such a class gets no bar but a "–" (and a grey tick label), and
    the title's second line gives the benchmark's mIoU (over the 19 classes, absent ones
    counting 0) beside the mean over the classes present, in the legend. The legend sits right
    of the bars, never over them.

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
        present: optional bool array of shape (20,) or (19,) marking the classes the
            evaluated ground truth holds (e.g. `confusion.sum(0) > 0`, columns = truth).

    Returns:
        the Axes.
    """
    ours = _semantic_iou(iou_per_class, "iou_per_class") * 100.0
    shown = np.ones(N_CLASSES - 1, dtype=bool)
    if present is not None:
        present = np.asarray(present, dtype=bool)
        if present.shape not in ((N_CLASSES,), (N_CLASSES - 1,)):
            raise ValueError(f"present must have shape (20,) or (19,) (one flag per class), got {present.shape}")
        shown = present[-(N_CLASSES - 1):]
        if not shown.any():
            raise ValueError("present marks no class: the data hold none of classes 1..19")
    ax = _axes(ax)
    x = np.arange(N_CLASSES - 1)
    width = 0.8 if reference is None else 0.4
    left = x - (0 if reference is None else width / 2)
    ax.bar(left[shown], ours[shown], width, color=CLASS_COLORS[1:][shown] / 255.0, edgecolor="black", linewidth=0.5)
    handles = [Patch(facecolor="white", edgecolor="black", linewidth=0.5, label=f"{label} (class colours)")]
    if reference is not None:
        ref = _semantic_iou(reference, "reference") * 100.0
        ax.bar(x + width / 2, ref, width, color="0.75", edgecolor="black", linewidth=0.5, hatch="//")
        handles.append(Patch(facecolor="0.75", edgecolor="black", linewidth=0.5, hatch="//", label=reference_label))
    ax.set_xticks(x, CLASS_NAMES[1:], rotation=90)
    if not shown.all():
        for c in np.flatnonzero(~shown):
            ax.text(left[c], 0.3, "–", ha="center", va="bottom", fontsize=14, fontweight="bold", color="0.2")
            ax.get_xticklabels()[c].set_color("0.55")
        handles.append(Line2D([], [], ls="none", marker="$–$", markersize=9, color="0.2",
                              label="– : not in the data (grey name), no bar"))
        handles += [Line2D([], [], ls="none", label=text) for text in (
            f"{label}, mIoU:", f"  {ours.mean():.2f} % over the 19 classes (the", "  benchmark's: absent ones count 0)",
            f"  {ours[shown].mean():.2f} % over the {int(shown.sum())} classes present")]
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small", frameon=False,
              handlelength=1.5)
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
