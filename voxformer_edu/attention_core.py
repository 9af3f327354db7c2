"""Eq. 3, the core op of deformable attention (paper §3.4), for many queries, heads,
levels and points at once, on 2D feature maps (bilinear) and on voxel volumes (trilinear).

    DA(q, p, F) = Σ_s A_s W_s F(p + δp_s)

These functions take the already-projected values W_s F, the sampling locations p + δp_s
and the weights A_s, and return the weighted sums; `attention` predicts those inputs
from the queries. Locations are normalised: 0 and 1 are the outer edges of a map, pixel
(voxel) i of a map n wide is centred at (i + 0.5) / n (`align_corners=False`, the
convention of Deformable DETR's reference op), and the map is zero outside [0, 1].

Two formulations of the same op:

- `deformable_attention_core` / `deformable_attention_core_3d`, the fast path used by the
  model. Every sample is a weighted sum of the 2^dims cells around it (its corners), so
  Eq. 3 for one query and head is one weighted sum of cell rows. Per map and head, the
  map gets a ring of zero cells (every corner of a point that touches the map is then a
  row, and a point off the map just gets weight 0); for a chunk of queries at a time the
  corner rows and weights (interpolation weight × A) are small (corners, points)
  tensors, and one `F.embedding_bag(mode="sum")` call gathers and sums the rows without
  ever holding the (samples × channels) tensor. A custom autograd Function does the
  backward pass. It keeps only the row of each point's lower corner (one int32 per
  point), recomputes the rest, and sorts the points by that row. The points that share
  a row are then a run, so the gradient of the map is, per corner, one more
  `embedding_bag` summing runs, added to the map shifted by the corner's offset. The
  gradients of the locations and weights come from the dot products of the output
  gradient with the corner values, interpolated (or differenced) one axis at a time.
  Beyond its inputs, outputs and gradients, the op holds one padded map and chunk-sized
  temporaries, and its results are deterministic (no atomic adds, a stable sort).
- An optional compiled CPU kernel (`csrc/deformable_core.cpp`) of the same op, used by
  the two functions above instead when the environment variable VOXFORMER_EDU_KERNEL is
  "compiled": one loop over the points of every (sample, head) that reads the corners
  directly, the backward pass one (sample, head) block per thread, so deterministic at
  any thread count. torch builds it on first use with its C++ extension tools (a C++
  compiler and ninja; about a minute, cached in ~/.cache/torch_extensions). Where it
  cannot be built, a warning says why and the PyTorch path runs. The default ("torch")
  never compiles anything: the notebooks and tests run the same everywhere.
- `deformable_attention_core_reference` / `deformable_attention_core_3d_reference`, the
  plain formulation that the tests compare against: `F.grid_sample` per level, then a
  weighted sum of the stacked (samples × channels) tensor, differentiated by autograd.
"""

from __future__ import annotations

import math
import os
import warnings
from pathlib import Path
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = [
    "KERNELS",
    "kernel",
    "compiled_kernel",
    "deformable_attention_core",
    "deformable_attention_core_3d",
    "deformable_attention_core_reference",
    "deformable_attention_core_3d_reference",
]


def _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims):
    """Shape checks shared by the 2D and 3D core ops (dims = 2 or 3)."""
    axes = "(H, W)" if dims == 2 else "(X, Y, Z)"
    if value.dim() != 4:
        raise ValueError(f"value must be (N, S, M, D), got shape {tuple(value.shape)}")
    if spatial_shapes.dim() != 2 or spatial_shapes.shape[1] != dims or spatial_shapes.is_floating_point():
        raise ValueError(
            f"spatial_shapes must be an integer tensor (L, {dims}) of {axes}, "
            f"got {spatial_shapes.dtype} {tuple(spatial_shapes.shape)}"
        )
    N, S, M, _ = value.shape
    L = spatial_shapes.shape[0]
    loc = sampling_locations.shape
    if len(loc) != 6 or loc[0] != N or loc[2] != M or loc[3] != L or loc[5] != dims:
        raise ValueError(f"sampling_locations must be (N={N}, Lq, M={M}, L={L}, P, {dims}), got {tuple(loc)}")
    if attention_weights.shape != loc[:-1]:
        raise ValueError(f"attention_weights must be {tuple(loc[:-1])} (N, Lq, M, L, P), got {tuple(attention_weights.shape)}")
    n_cells = int(spatial_shapes.prod(1).sum())
    if n_cells != S:
        raise ValueError(f"value has S={S} rows but spatial_shapes {spatial_shapes.tolist()} hold {n_cells} cells")


# ----------------------------------------------------------------------------------------
# The fast path


def _chunk_elements(device: torch.device) -> int:
    """Corner entries × channels that the fast path handles at once: on CPU its
    temporaries stay a few MiB (in cache); on a GPU, larger chunks mean fewer kernels."""
    return 2**20 if device.type == "cpu" else 2**24


class _Grid(NamedTuple):
    """One level's map with a ring of zero cells around it, flattened to rows.

    The lower corner of a point that touches the map lies in [-1, n - 1] along an axis of
    n cells, its upper corner in [0, n]: with the ring both are rows of the padded map.
    """

    shape: tuple[int, ...]  # cells in memory order: (H, W) in 2D, (X, Y, Z) in 3D
    sizes: tuple[int, ...]  # cells along each location axis: (W, H) for (x, y), (X, Y, Z) for (x, y, z)
    strides: tuple[int, ...]  # padded rows between neighbours along each location axis
    offsets: tuple[int, ...]  # padded row of each of the 2^dims corners minus that of the lower corner


def _grid(shape: tuple[int, ...]) -> _Grid:
    """The `_Grid` of a level of `shape` cells ((H, W) or (X, Y, Z), flattened row-major)."""
    dims = len(shape)
    axes = (1, 0) if dims == 2 else (0, 1, 2)  # memory axis of location axis x, y(, z)
    padded = [n + 2 for n in shape]
    row_step = [1] * dims  # rows between neighbours along each memory axis, last axis fastest
    for axis in range(dims - 2, -1, -1):
        row_step[axis] = row_step[axis + 1] * padded[axis + 1]
    strides = tuple(row_step[a] for a in axes)
    offsets = [0]
    for stride in strides:  # corner order: the first location axis is the most significant bit
        offsets = [o + bit * stride for o in offsets for bit in (0, 1)]
    return _Grid(shape, tuple(shape[a] for a in axes), strides, tuple(offsets))


def _pad(cells: Tensor, grid: _Grid, channels_first: bool = False) -> Tensor:
    """One map and head with its ring of zeros, flattened.

    Args:
        cells: Tensor of shape (cells, D) giving the map's rows (row-major / x-major).
        grid: the map's `_Grid`.
        channels_first: return (D, padded cells) instead of (padded cells, D).

    Returns:
        Tensor of shape (padded cells, D), or (D, padded cells).
    """
    D, dims = cells.shape[-1], len(grid.shape)
    volume = cells.reshape(*grid.shape, D)  # (H, W, D) or (X, Y, Z, D)
    if channels_first:
        return F.pad(volume.movedim(-1, 0), (1, 1) * dims).view(D, -1)  # (D, padded cells)
    return F.pad(volume, (0, 0) + (1, 1) * dims).view(-1, D)  # (padded cells, D)


def _crop(padded: Tensor, grid: _Grid) -> Tensor:
    """(padded cells, D) → (*shape, D): drop the ring (the inverse of `_pad`)."""
    volume = padded.view(*[n + 2 for n in grid.shape], padded.shape[-1])  # (H + 2, W + 2, D) or (X + 2, …, D)
    return volume[(slice(1, -1),) * len(grid.shape)]  # (H, W, D) or (X, Y, Z, D)


def _locate(locations: Tensor, grid: _Grid) -> tuple[Tensor, Tensor, Tensor]:
    """Where normalised points fall on a map. Points are the last axis throughout (so
    every elementwise op runs along n contiguous values).

    Args:
        locations: Tensor of shape (dims, n) giving normalised points (any value).
        grid: the map's `_Grid`.

    Returns:
        low: Tensor of shape (dims, n) giving the cell of each point's lower corner along
            each axis, in [-1, n - 1] (clamped there for points off the map).
        frac: Tensor of shape (dims, n) in [0, 1) giving the position between the lower
            and the upper corner along each axis.
        inside: bool Tensor of shape (n,): the point has a corner on the map (its sample
            can be non-zero).
    """
    size = locations.new_tensor(grid.sizes)[:, None]  # (dims, 1)
    # Cell coordinates (cell i centred at i), clamped so that far-away points stay finite.
    p = torch.minimum((locations * size - 0.5).clamp(min=-2.0), size + 1)  # (dims, n)
    low = p.floor()
    frac = p - low
    inside = ((low >= -1) & (low < size)).all(0)  # lower corner in [-1, n - 1] along every axis
    return torch.minimum(low.clamp(min=-1.0), size - 1), frac, inside


def _lower_rows(low: Tensor, grid: _Grid) -> Tensor:
    """(dims, n) lower-corner cells from `_locate` → int64 (n,) rows of the padded map."""
    strides = torch.tensor(grid.strides, device=low.device)[:, None]  # (dims, 1)
    return (low.long() * strides).sum(0) + sum(grid.strides)  # +1 cell along each axis for the ring


def _corner_weights(frac: Tensor, scale: Tensor) -> Tensor:
    """Interpolation weights Π_a (1 - frac_a or frac_a) of the 2^dims corners, times a scale.

    Args:
        frac: Tensor of shape (dims, n) from `_locate`.
        scale: Tensor of shape (n,) multiplying every corner's weight (A, 0 off the map).

    Returns:
        Tensor of shape (2^dims, n), corners in the order of `_Grid.offsets`.
    """
    weights = scale[None]  # (1, n)
    for f in frac:
        weights = (weights[:, None] * torch.stack([1 - f, f])[None]).flatten(0, 1)  # (2 · corners so far, n)
    return weights


def _interpolate(corners: Tensor, frac: Tensor) -> Tensor:
    """Σ_c w_c · corners_c with the weights of `_corner_weights`, one axis at a time.

    Args:
        corners: Tensor of shape (2^k, n) giving a value per corner of the first k axes
            (the first axis the most significant bit of the corner index).
        frac: Tensor of shape (k, n) from `_locate`.

    Returns:
        Tensor of shape (n,).
    """
    for f in frac:
        half = corners.shape[0] // 2
        corners = torch.lerp(corners[:half], corners[half:], f)  # (half the corners, n)
    return corners[0]


def _slopes(corners: Tensor, frac: Tensor) -> Tensor:
    """The derivatives of `_interpolate(corners, frac)` with respect to frac.

    Args:
        corners: Tensor of shape (2^dims, n); frac: Tensor of shape (dims, n).

    Returns:
        Tensor of shape (dims, n).
    """
    dims, n = frac.shape
    slopes = []
    for axis in range(dims):
        pairs = corners.view(2**axis, 2, -1, n)  # (corners before, low/high along axis, after, n)
        others = torch.cat([frac[:axis], frac[axis + 1 :]])  # (dims - 1, n)
        slopes.append(_interpolate((pairs[:, 1] - pairs[:, 0]).flatten(0, 1), others))
    return torch.stack(slopes)  # (dims, n)


def _sample_level(
    table: Tensor, locations: Tensor, weights: Tensor, grid: _Grid, P: int, out: Tensor, lower: Tensor
) -> None:
    """Add Σ_p A_p · F(location_p) of one map and one head to `out`, in place.

    Args:
        table: Tensor of shape (padded cells, D) from `_pad`.
        locations: Tensor of shape (dims, Lq·P) giving normalised points, query-major.
        weights: Tensor of shape (Lq·P,) giving A.
        grid: the map's `_Grid`.
        P: points per query.
        out: Tensor of shape (Lq, D) that the sums are added to.
        lower: int32 Tensor of shape (Lq·P,), filled with each point's lower-corner row
            (`_lower_rows`) for the backward pass.
    """
    Lq, C = out.shape[0], len(grid.offsets)
    offsets = torch.tensor(grid.offsets, device=table.device)[:, None]  # (C, 1)
    step = max(1, _chunk_elements(table.device) // max(1, P * C * table.shape[1]))  # queries per chunk
    for q in range(0, Lq, step):
        Qc = min(step, Lq - q)
        chunk = slice(q * P, (q + Qc) * P)
        low, frac, inside = _locate(locations[:, chunk], grid)  # (dims, Qc·P), (dims, Qc·P), (Qc·P,)
        rows = _lower_rows(low, grid)  # (Qc·P,)
        lower[chunk] = rows
        rows = (rows + offsets).view(C * Qc, P)  # (C·Qc, P): one bag per corner and query
        corner = _corner_weights(frac, weights[chunk] * inside).view(C * Qc, P)  # (C·Qc, P)
        sums = F.embedding_bag(rows, table, per_sample_weights=corner.to(table.dtype), mode="sum")  # (C·Qc, D)
        out[q : q + Qc] += sums.view(C, Qc, -1).sum(0)  # (Qc, D)


def _level_gradients(
    table_t: Tensor,
    locations: Tensor,
    weights: Tensor,
    grid: _Grid,
    P: int,
    lower: Tensor,
    grad: Tensor,
    grad_locations: Tensor,
    grad_weights: Tensor,
) -> Tensor:
    """Gradients of `_sample_level`'s sums for one map and one head.

    Args:
        table_t: Tensor of shape (D, padded cells) from `_pad(..., channels_first=True)`.
        locations, weights, grid, P, lower: as for `_sample_level` (lower filled).
        grad: Tensor of shape (Lq, D) giving the gradient of the loss w.r.t. the sums.
        grad_locations: Tensor of shape (Lq, P, dims), filled with the gradient w.r.t.
            the locations.
        grad_weights: Tensor of shape (Lq, P), filled with the gradient w.r.t. the weights.

    Returns:
        Tensor of shape (padded cells, D): the gradient w.r.t. the padded map.
    """
    D, n_rows = table_t.shape
    C, n_points = len(grid.offsets), locations.shape[1]
    # Sort the points by their lower corner (stable, so the sums below have a fixed order):
    # the points that share a row are then a run.
    lower, order = torch.sort(lower, stable=True)  # (Lq·P,) non-decreasing, (Lq·P,)
    offsets = torch.tensor(grid.offsets, device=table_t.device)[:, None]  # (C, 1)
    size = locations.new_tensor(grid.sizes)[:, None]  # (dims, 1): d(cell coordinate) / d(location)
    grad_table = table_t.new_zeros(n_rows, D)
    step = max(1, _chunk_elements(table_t.device) // max(1, C * D))  # points per chunk
    chunks = range(0, n_points, step)
    firsts = lower[list(chunks)].tolist()  # first and last row of every chunk, read at once
    lasts = lower[[min(a + step, n_points) - 1 for a in chunks]].tolist()
    sequence = torch.arange(step, device=table_t.device).repeat(C)  # (C·step,): row i of g for every corner
    for a, first, last in zip(chunks, firsts, lasts):
        points, rows = order[a : a + step], lower[a : a + step]  # (n,), (n,)
        n, queries, within = len(points), points // P, points % P  # n, (n,), (n,)
        _, frac, inside = _locate(locations.index_select(1, points), grid)  # (dims, n), (n,)
        scale = weights.index_select(0, points) * inside  # (n,): A, or 0 for points off the map
        g = grad.index_select(0, queries)  # (n, D): the gradient of each point's query
        # The map: point i adds corner_ci · g_i to row rows_i + offset_c (corner includes A).
        # One bag per corner and row from first to last sums the run of points of the row.
        every_row = torch.arange(first, last + 1, dtype=rows.dtype, device=rows.device)  # (R,)
        runs = torch.searchsorted(rows, every_row)  # (R,): where each row's run starts in the chunk
        bags = (runs + n * torch.arange(C, device=runs.device)[:, None]).view(-1)  # (C·R,)
        corner = _corner_weights(frac, scale).view(-1).to(g.dtype)  # (C·n,)
        if n < step:  # the last chunk
            sequence = torch.arange(n, device=table_t.device).repeat(C)  # (C·n,)
        sums = F.embedding_bag(sequence, g, bags, per_sample_weights=corner, mode="sum").view(C, -1, D)  # (C, R, D)
        for c, offset in enumerate(grid.offsets):
            grad_table[first + offset : last + 1 + offset] += sums[c]
        # Weights and locations: corner c contributes dot(g, value of corner c).
        values = table_t.index_select(1, (rows + offsets).view(-1)).view(D, C, n)  # (D, C, n)
        g = g.t()  # (D, n)
        dots = values[0] * g[0]  # (C, n)
        for d in range(1, D):
            dots.addcmul_(values[d], g[d])
        dots = dots.to(frac.dtype)
        grad_weights.index_put_((queries, within), _interpolate(dots, frac) * inside)
        grad_locations.index_put_((queries, within), (_slopes(dots, frac) * scale * size).t())
    return grad_table


class _DeformableAttentionCore(torch.autograd.Function):
    """Eq. 3 on L maps of 2 or 3 dimensions, per map and head; see the module docstring."""

    @staticmethod
    def forward(ctx, value: Tensor, shapes: tuple, locations: Tensor, weights: Tensor) -> Tensor:
        N, _, M, D = value.shape
        _, Lq, _, L, P, dims = locations.shape
        out = value.new_zeros(N, Lq, M, D)
        lower = torch.empty(N, M, L, Lq * P, dtype=torch.int32, device=value.device)  # kept for backward
        for n, m, level, cells, grid in _blocks(shapes, N, M):
            table = _pad(value[n, cells, m], grid)  # (padded cells, D)
            points = locations[n, :, m, level].permute(2, 0, 1).reshape(dims, Lq * P)  # (dims, Lq·P)
            weights_nml = weights[n, :, m, level].reshape(Lq * P)  # (Lq·P,)
            _sample_level(table, points, weights_nml, grid, P, out[n, :, m], lower[n, m, level])
        ctx.save_for_backward(value, locations, weights, lower)
        ctx.shapes = shapes
        return out.view(N, Lq, M * D)  # (N, Lq, M·D)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        value, locations, weights, lower = ctx.saved_tensors
        N, _, M, D = value.shape
        _, Lq, _, _, P, dims = locations.shape
        grad = grad_out.reshape(N, Lq, M, D)  # (N, Lq, M, D)
        grad_value = value.new_empty(value.shape)  # every block below fills its part
        grad_locations = locations.new_empty(locations.shape)
        grad_weights = weights.new_empty(weights.shape)
        for n, m, level, cells, grid in _blocks(ctx.shapes, N, M):
            table_t = _pad(value[n, cells, m], grid, channels_first=True)  # (D, padded cells)
            points = locations[n, :, m, level].permute(2, 0, 1).reshape(dims, Lq * P)  # (dims, Lq·P)
            weights_nml = weights[n, :, m, level].reshape(Lq * P)  # (Lq·P,)
            grad_table = _level_gradients(
                table_t, points, weights_nml, grid, P, lower[n, m, level], grad[n, :, m],
                grad_locations[n, :, m, level], grad_weights[n, :, m, level],
            )
            grad_value[n, cells, m].view(*grid.shape, D).copy_(_crop(grad_table, grid))
        return grad_value, None, grad_locations, grad_weights


KERNELS = ("torch", "compiled")  # the values of VOXFORMER_EDU_KERNEL
_BUILT: dict = {}  # the compiled module once built (or the reason it could not be)


def kernel() -> str:
    """The implementation the fast core uses: VOXFORMER_EDU_KERNEL, "torch" (default) or "compiled"."""
    name = os.environ.get("VOXFORMER_EDU_KERNEL", "torch")
    if name not in KERNELS:
        raise ValueError(f"VOXFORMER_EDU_KERNEL={name!r}: expected one of {KERNELS}")
    return name


def compiled_kernel():
    """The compiled CPU kernel of csrc/deformable_core.cpp, built on first use; None (with a
    warning, once) where it cannot be built, e.g. without a C++ compiler."""
    if "module" not in _BUILT:
        try:
            from torch.utils import cpp_extension

            source = Path(__file__).resolve().parent / "csrc" / "deformable_core.cpp"
            _BUILT["module"] = cpp_extension.load("voxformer_edu_deformable_core", [str(source)],
                                                  extra_cflags=["-O3"], verbose=False)
        except Exception as exc:  # no compiler, no ninja, a failed build: the PyTorch path runs
            _BUILT["module"] = None
            warnings.warn(f"VOXFORMER_EDU_KERNEL=compiled: the kernel could not be built ({type(exc).__name__}: "
                          f"{str(exc).strip().splitlines()[-1][:200] if str(exc).strip() else ''}); "
                          "using the PyTorch path", stacklevel=3)
    return _BUILT["module"]


class _CompiledCore(torch.autograd.Function):
    """Eq. 3 through the compiled kernel (CPU, float32 or float64)."""

    @staticmethod
    def forward(ctx, module, value: Tensor, shapes: Tensor, starts: Tensor, locations: Tensor, weights: Tensor) -> Tensor:
        value, locations, weights = value.contiguous(), locations.contiguous(), weights.contiguous()
        ctx.module = module
        ctx.save_for_backward(value, shapes, starts, locations, weights)
        N, _, M, D = value.shape
        return module.forward(value, shapes, starts, locations, weights).view(N, -1, M * D)  # (N, Lq, M·D)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out: Tensor):
        value, shapes, starts, locations, weights = ctx.saved_tensors
        N, _, M, D = value.shape
        grad = grad_out.reshape(N, -1, M, D)  # (N, Lq, M, D)
        grad_value, grad_locations, grad_weights = ctx.module.backward(grad, value, shapes, starts, locations, weights)
        return None, grad_value, None, None, grad_locations, grad_weights


def _core(value: Tensor, shapes: tuple, locations: Tensor, weights: Tensor) -> Tensor:
    """The fast core: the compiled kernel when chosen and usable, else the PyTorch path."""
    if kernel() == "compiled" and value.device.type == "cpu" and value.dtype in (torch.float32, torch.float64) \
            and locations.dtype == value.dtype == weights.dtype:
        module = compiled_kernel()
        if module is not None:
            sizes = torch.tensor(shapes, dtype=torch.int64)  # (L, dims)
            starts = torch.cumsum(sizes.prod(1), 0) - sizes.prod(1)  # (L,) first row of each map
            return _CompiledCore.apply(module, value, sizes, starts, locations, weights)
    return _DeformableAttentionCore.apply(value, shapes, locations, weights)


def _blocks(shapes: tuple, N: int, M: int):
    """Every (batch n, head m, level, slice of value rows, `_Grid`) the fast path visits."""
    grids, slices, start = [], [], 0
    for shape in shapes:
        grids.append(_grid(shape))
        slices.append(slice(start, start + math.prod(shape)))
        start += math.prod(shape)
    for n in range(N):
        for m in range(M):
            for level, grid in enumerate(grids):
                yield n, m, level, slices[level], grid


def deformable_attention_core(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on 2D feature maps: bilinear samples, weighted sum over levels and points.

    Computed per map and head as one `embedding_bag` over the 4 pixels around every point
    (see the module docstring), with a custom backward; equal to
    `deformable_attention_core_reference` up to floating-point rounding.

    Args:
        value: Tensor of shape (N, S, M, D) giving the projected values (W_s F of Eq. 3)
            of M heads with D channels each. The L feature maps are each flattened
            row-major (index = row·W_l + col) and concatenated, S = Σ_l H_l·W_l.
        spatial_shapes: integer Tensor of shape (L, 2) giving (H_l, W_l) of every level,
            in the order the levels are concatenated in `value`.
        sampling_locations: Tensor of shape (N, Lq, M, L, P, 2) giving the points
            p + δp_s as normalised (x, y): x along the width, y along the height, 0 and 1
            the outer edges of the map, pixel (col, row) centred at
            ((col + 0.5) / W_l, (row + 0.5) / H_l). Any value is allowed; the map is zero
            outside [0, 1].
        attention_weights: Tensor of shape (N, Lq, M, L, P) giving A_s, used as given
            (callers normalise them with a softmax).

    Returns:
        Tensor of shape (N, Lq, M·D): Σ_{l, p} A · F_l(location) per head, bilinear with
        zero padding, heads concatenated. Differentiable in all three tensor inputs (once:
        no gradients of gradients).
    """
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=2)
    shapes = tuple((int(h), int(w)) for h, w in spatial_shapes.tolist())
    return _core(value, shapes, sampling_locations, attention_weights)


def deformable_attention_core_3d(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on voxel volumes: trilinear samples, weighted sum over levels and points.

    Computed per volume and head as one `embedding_bag` over the 8 voxels around every
    point (see the module docstring), with a custom backward; equal to
    `deformable_attention_core_3d_reference` up to floating-point rounding.

    Args:
        value: Tensor of shape (N, S, M, D) giving the projected values of M heads with D
            channels each. The L volumes are each flattened x-major
            (index = x·Y_l·Z_l + y·Z_l + z, z fastest) and concatenated,
            S = Σ_l X_l·Y_l·Z_l.
        spatial_shapes: integer Tensor of shape (L, 3) giving (X_l, Y_l, Z_l) of every
            level, in the order the levels are concatenated in `value`.
        sampling_locations: Tensor of shape (N, Lq, M, L, P, 3) giving the points as
            normalised (x, y, z): 0 and 1 the outer faces of the volume, voxel (i, j, k)
            centred at ((i + 0.5) / X_l, (j + 0.5) / Y_l, (k + 0.5) / Z_l). The volume is
            zero outside [0, 1]^3.
        attention_weights: Tensor of shape (N, Lq, M, L, P) giving A_s, used as given.

    Returns:
        Tensor of shape (N, Lq, M·D): Σ_{l, p} A · F_l(location) per head, trilinear with
        zero padding, heads concatenated. Differentiable in all three tensor inputs (once:
        no gradients of gradients).
    """
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=3)
    shapes = tuple((int(x), int(y), int(z)) for x, y, z in spatial_shapes.tolist())
    return _core(value, shapes, sampling_locations, attention_weights)


# ----------------------------------------------------------------------------------------
# The reference: the plain formulation the tests compare the fast path against

def _weighted_sum(samples, attention_weights):
    """Σ over levels and points of A · sample, heads concatenated.

    samples: list of L tensors (N·M, D, Lq, P); attention_weights: (N, Lq, M, L, P).
    """
    N, Lq, M, L, P = attention_weights.shape
    D = samples[0].shape[1]
    samples = torch.stack(samples, dim=3)  # (N·M, D, Lq, L, P)
    weights = attention_weights.permute(0, 2, 1, 3, 4).reshape(N * M, 1, Lq, L, P)  # (N·M, 1, Lq, L, P)
    out = (samples * weights).sum(dim=(3, 4))  # (N·M, D, Lq)
    return out.view(N, M * D, Lq).transpose(1, 2).contiguous()  # (N, Lq, M·D)


def deformable_attention_core_reference(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on 2D feature maps, the plain formulation: `F.grid_sample` per level, then
    the weighted sum of the stacked (samples × channels) tensor, differentiated by autograd.

    The reference that `deformable_attention_core` is tested against: the same arguments, result
    and input checks; differentiable to any order (the fast op once). Memory grows with
    N·Lq·M·L·P·D.
    """
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=2)
    N, S, M, D = value.shape
    _, Lq, _, L, P, _ = sampling_locations.shape
    shapes = [(int(h), int(w)) for h, w in spatial_shapes.tolist()]
    per_level = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * sampling_locations - 1  # [0, 1] -> grid_sample's [-1, 1]
    samples = []
    for level, (H, W) in enumerate(shapes):
        v = per_level[level].permute(0, 2, 3, 1).reshape(N * M, D, H, W)  # (N·M, D, H, W)
        g = grids[:, :, :, level].permute(0, 2, 1, 3, 4).reshape(N * M, Lq, P, 2)  # (N·M, Lq, P, 2)
        samples.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False))  # (N·M, D, Lq, P)
    return _weighted_sum(samples, attention_weights)


def deformable_attention_core_3d_reference(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on voxel volumes, the plain formulation: `F.grid_sample` (trilinear) per
    level, then the weighted sum of the stacked (samples × channels) tensor.

    The reference that `deformable_attention_core_3d` is tested against: the same arguments, result
    and input checks; differentiable to any order (the fast op once). Memory grows with
    N·Lq·M·L·P·D.
    """
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=3)
    N, S, M, D = value.shape
    _, Lq, _, L, P, _ = sampling_locations.shape
    shapes = [(int(x), int(y), int(z)) for x, y, z in spatial_shapes.tolist()]
    per_level = value.split([x * y * z for x, y, z in shapes], dim=1)
    # grid_sample on a (N, C, D_in, H_in, W_in) volume reads its grid's last axis as
    # (W_in, H_in, D_in). Our volume is (X, Y, Z), so the grid must be given as (z, y, x).
    grids = (2 * sampling_locations - 1).flip(-1)  # (N, Lq, M, L, P, 3) as (z, y, x) in [-1, 1]
    samples = []
    for level, (X, Y, Z) in enumerate(shapes):
        v = per_level[level].permute(0, 2, 3, 1).reshape(N * M, D, X, Y, Z)  # (N·M, D, X, Y, Z)
        g = grids[:, :, :, level].permute(0, 2, 1, 3, 4).reshape(N * M, Lq, P, 1, 3)  # (N·M, Lq, P, 1, 3)
        s = F.grid_sample(v, g, mode="bilinear", padding_mode="zeros", align_corners=False)  # (N·M, D, Lq, P, 1), trilinear
        samples.append(s.squeeze(-1))  # (N·M, D, Lq, P)
    return _weighted_sum(samples, attention_weights)
