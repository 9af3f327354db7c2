"""The fast path of Eq. 3 (`attention_core`'s core "fast"): the deformable attention core by
`F.embedding_bag`, with a custom backward. `attention_core.deformable_attention_core_reference`
writes the op out; this computes the same sums up to float rounding, in less time and memory.

Every sample is a weighted sum of the 2^dims cells around it (its corners), so Eq. 3 for one
query and head is one weighted sum of cell rows. Per map and head, the map gets a ring of zero
cells (every corner of a point that touches the map is then a row, and a point off the map just
gets weight 0); for a chunk of queries at a time the corner rows and weights (interpolation
weight × A) are small (corners, points) tensors, and one `F.embedding_bag(mode="sum")` call
gathers and sums the rows without ever holding the (samples × channels) tensor.

The backward pass keeps only the row of each point's lower corner (one int32 per point),
recomputes the rest, and sorts the points by that row. The points that share a row are then a
run, so the gradient of the map is, per corner, one more `embedding_bag` summing runs, added to
the map shifted by the corner's offset. The gradients of the locations and weights come from the
dot products of the output gradient with the corner values, interpolated (or differenced) one
axis at a time. Beyond its inputs, outputs and gradients, the op holds one padded map and
chunk-sized temporaries, and its results are deterministic (no atomic adds, a stable sort).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["deformable_core"]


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
    """`deformable_core` as an autograd Function: per map and head, forward and backward."""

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


def deformable_core(value: Tensor, shapes: tuple[tuple[int, ...], ...], locations: Tensor, weights: Tensor) -> Tensor:
    """Eq. 3 by `embedding_bag` (see the module docstring), on 2D maps or 3D volumes.

    Args:
        value: Tensor of shape (N, S, M, D), as for `attention_core.deformable_attention_core`.
        shapes: the L maps' sizes as ints, (H, W) each in 2D or (X, Y, Z) each in 3D.
        locations: Tensor of shape (N, Lq, M, L, P, dims) giving normalised points.
        weights: Tensor of shape (N, Lq, M, L, P) giving A.

    Returns:
        Tensor of shape (N, Lq, M·D); differentiable once in value, locations and weights.
        The inputs are taken as checked (`attention_core` checks them).
    """
    return _DeformableAttentionCore.apply(value, shapes, locations, weights)
