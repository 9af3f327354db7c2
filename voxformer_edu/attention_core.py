"""Eq. 3, the core op of deformable attention (paper §3.4), for many queries, heads,
levels and points at once, on 2D feature maps (bilinear) and on voxel volumes (trilinear).

    DA(q, p, F) = Σ_s A_s W_s F(p + δp_s)

These functions take the already-projected values W_s F, the sampling locations p + δp_s
and the weights A_s, and return the weighted sums; `attention` predicts those inputs
from the queries. Locations are normalised: 0 and 1 are the outer edges of a map, pixel
(voxel) i of a map n wide is centred at (i + 0.5) / n (`align_corners=False`, the
convention of Deformable DETR's reference op), and the map is zero outside [0, 1].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["deformable_attention_core", "deformable_attention_core_3d"]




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


def deformable_attention_core(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on 2D feature maps: bilinear samples, weighted sum over levels and points.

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
        zero padding, heads concatenated. Differentiable in all three tensor inputs.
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


def deformable_attention_core_3d(
    value: Tensor, spatial_shapes: Tensor, sampling_locations: Tensor, attention_weights: Tensor
) -> Tensor:
    """Eq. 3 on voxel volumes: trilinear samples, weighted sum over levels and points.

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
        zero padding, heads concatenated. Differentiable in all three tensor inputs.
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
