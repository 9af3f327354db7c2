"""Eq. 3, the core op of deformable attention (paper §3.4), for many queries, heads, levels
and points at once, on 2D feature maps (bilinear) and on voxel volumes (trilinear).

`attention` predicts the op's inputs from the queries: the projected values W_s F, the sampling
locations p + δp_s and the attention weights A_s. The op reads the values at the locations and
returns the weighted sums. `deformable_attention_core_reference` writes Eq. 3 out, to be read
beside the paper; `deformable_attention_core` (2D) and `deformable_attention_core_3d` (3D) check
their inputs and run one of three implementations of it, chosen by `core`
(`VoxFormerConfig.attention_core` in the model):

- "reference": `deformable_attention_core_reference` itself, `F.grid_sample` per level and a
  weighted sum of the samples, differentiated by autograd. It holds every sample, so its
  memory grows with N·Lq·M·L·P·D.
- "fast" (the default): `ops.fast`, one `F.embedding_bag` per map and head over the cells
  around every point, with a custom backward; it never holds the samples and is deterministic.
- "compiled": `ops.compiled`, a C++ CPU kernel of the same loop, built on first use (a C++
  compiler and ninja); where it cannot be built, a warning says so once and "fast" runs.

The three agree up to float rounding. tests/test_attention_core.py checks each of them against
a float64 loop written from Eq. 3 (the output and the gradients of all three tensor inputs, to
1e-10 relative), against hand-computed values and by gradcheck, and "fast" and "compiled"
against the reference in float32 at the model's sizes (to 1e-5 relative).
"""

from __future__ import annotations

import math

import torch.nn.functional as F
from torch import Tensor

from voxformer_edu.ops import compiled, fast

__all__ = [
    "CORES", "check_core", "deformable_attention_core", "deformable_attention_core_3d",
    "deformable_attention_core_reference",
]

CORES = ("reference", "fast", "compiled")  # the implementations of Eq. 3 (`core`; see the module docstring)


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


def deformable_attention_core_reference(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 of the paper, DA(q, p, F) = Σ_s A_s W_s F(p + δp_s), for every query and head.

    The paper writes one head; with M heads, each head m reads its own D channels of the
    values with its own points and weights, and the heads are concatenated. For query q
    and head m, over the L levels and the P points per level (the N_s = L·P samples s):

        out[q, m] = Σ_l Σ_p A[q, m, l, p] · F_lm(loc[q, m, l, p])

    - F_lm is map l of head m of `value`, which already holds the projected values W_s F.
    - loc = p + δp_s is a normalised point, A = A_s its weight (used as given).
    - F_lm(loc) is bilinear interpolation on 2D maps, trilinear on 3D volumes: the 2^dims
      cell centres around the point, weighted by 1 - a or a along each axis, where a is
      the point's distance past the lower centre, in cells.
    - align_corners=False: 0 and 1 are the outer edges of a map, so cell i of a map n
      cells wide is centred at (i + 0.5) / n, and a location x is at x·n - 0.5 in cell units.
    - Zero padding: cells beyond the map read 0, so a point half off an edge gets part of
      the nearest cells and a point far outside gets 0.

    `F.grid_sample` does the interpolation, autograd the gradients (to any order).

    Args:
        value, spatial_shapes, sampling_locations, attention_weights: as for
            `deformable_attention_core` on 2D maps (spatial_shapes (L, 2) of (H, W),
            locations (x, y)) or `deformable_attention_core_3d` on 3D volumes
            (spatial_shapes (L, 3) of (X, Y, Z), locations (x, y, z)); the width of
            spatial_shapes says which.

    Returns:
        Tensor of shape (N, Lq, M·D): out[q, m] of every query and head, channel m·D + c
        being channel c of head m.
    """
    dims = 3 if spatial_shapes.dim() == 2 and spatial_shapes.shape[1] == 3 else 2
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims)
    N, S, M, D = value.shape
    _, Lq, _, L, P, _ = sampling_locations.shape
    sizes = [tuple(size) for size in spatial_shapes.tolist()]  # per level (H, W) or (X, Y, Z)
    maps = value.split([math.prod(size) for size in sizes], dim=1)  # L tensors (N, S_l, M, D)
    # grid_sample takes points in [-1, 1], and reads their last axis as (W, H) of an (H, W)
    # map but as (W, H, D) of a (D, H, W) volume: our volumes are (X, Y, Z), so (z, y, x).
    grid = 2 * sampling_locations - 1  # (N, Lq, M, L, P, dims)
    if dims == 3:
        grid = grid.flip(-1)  # (N, Lq, M, L, P, 3) as (z, y, x)
    out = value.new_zeros(N * M, D, Lq)
    for level, size in enumerate(sizes):
        # 1. F_lm: map l of every head, channels first.
        F_l = maps[level].permute(0, 2, 3, 1).reshape(N * M, D, *size)  # (N·M, D, H, W) or (N·M, D, X, Y, Z)
        # 2. F_lm(loc) at every point: bilinear (trilinear), zeros outside, align_corners=False.
        points = grid[:, :, :, level].transpose(1, 2)  # (N, M, Lq, P, dims)
        points = points.reshape(N * M, Lq, P, *(1,) * (dims - 2), dims)  # (N·M, Lq, P, 2) or (N·M, Lq, P, 1, 3)
        samples = F.grid_sample(F_l, points, mode="bilinear", padding_mode="zeros", align_corners=False)
        samples = samples.view(N * M, D, Lq, P)  # (N·M, D, Lq, P)
        # 3. Σ_p A · F_lm(loc), summed over the levels.
        A = attention_weights[:, :, :, level].transpose(1, 2).reshape(N * M, 1, Lq, P)  # (N·M, 1, Lq, P)
        out = out + (A * samples).sum(-1)  # (N·M, D, Lq)
    # 4. The heads concatenated.
    return out.view(N, M * D, Lq).transpose(1, 2).contiguous()  # (N, Lq, M·D)


def _run(core: str, value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor,
         attention_weights: Tensor) -> Tensor:
    """Eq. 3 by the implementation `core` (inputs checked)."""
    if core == "reference":
        return deformable_attention_core_reference(value, spatial_shapes, sampling_locations, attention_weights)
    shapes = tuple(tuple(int(n) for n in size) for size in spatial_shapes.tolist())  # per level (H, W) or (X, Y, Z)
    if core == "fast":
        return fast.deformable_core(value, shapes, sampling_locations, attention_weights)
    return compiled.deformable_core(value, shapes, sampling_locations, attention_weights)


def check_core(core: str, name: str = "core") -> None:
    """Raises ValueError naming `name` unless `core` is one of `CORES`."""
    if core not in CORES:
        raise ValueError(f"{name} must be one of {CORES}, got {core!r}")


def deformable_attention_core(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor, *, core: str = "fast"
) -> Tensor:
    """Eq. 3 on 2D feature maps (written out in `deformable_attention_core_reference`), by `core`.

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
        core: the implementation, one of `CORES`: "reference", "fast" or "compiled".

    Returns:
        Tensor of shape (N, Lq, M·D) giving every head's weighted sum of bilinear samples,
        heads concatenated. Differentiable in all three tensor inputs ("fast" and
        "compiled" once: no gradients of gradients).
    """
    check_core(core)
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=2)
    return _run(core, value, spatial_shapes, sampling_locations, attention_weights)


def deformable_attention_core_3d(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor, *, core: str = "fast"
) -> Tensor:
    """Eq. 3 on voxel volumes (written out in `deformable_attention_core_reference`), by `core`.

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
        core: the implementation, one of `CORES`: "reference", "fast" or "compiled".

    Returns:
        Tensor of shape (N, Lq, M·D) giving every head's weighted sum of trilinear samples,
        heads concatenated. Differentiable in all three tensor inputs ("fast" and
        "compiled" once: no gradients of gradients).
    """
    check_core(core)
    _check_core(value, spatial_shapes, sampling_locations, attention_weights, dims=3)
    return _run(core, value, spatial_shapes, sampling_locations, attention_weights)
