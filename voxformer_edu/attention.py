"""Deformable attention: cross-attention to the images and 3D self-attention over the
voxels (paper §3.4, Eq. 3, 4, 5).

Eq. 3, the general deformable attention DA(q, p, F), is `attention_core`'s op (written out
in `attention_core.deformable_attention_core_reference`). The layers here predict its inputs:
the offsets δp_s and the weights A_s from the query q by two linear layers (A_s a softmax over
the sampled points), and the values W_s F by a projection of the features; with M heads, each
head works on its own D = d / M channels. Which implementation of Eq. 3 runs is the layers'
`core` (`VoxFormerConfig.attention_core`).

- Eq. 4, `DeformableCrossAttention`: a proposal query attends to the image features
  around the projections of its voxel centre, one per frame, and the results are
  averaged over the frames whose image the centre falls in (the hit views V_t).
- Eq. 5, `DeformableSelfAttention3D`: every voxel attends to the voxel volume around its
  own centre with 3D offsets and trilinear sampling.
- `CrossAttentionLayer`, `SelfAttentionLayer`: either attention + residual + LayerNorm +
  feed-forward + LayerNorm (post-norm), the layers that stage 2 stacks.

Conventions used throughout:

- Sampling locations are normalised: 0 and 1 are the outer edges of a map, so the centre
  of pixel (or voxel) i of a map n wide is at (i + 0.5) / n (`align_corners=False`, the
  convention of Deformable DETR's reference op). Outside the map the features are zero.
- Learned offsets are in pixels (voxels) of the map they sample and are divided by the
  map's size before being added to the normalised reference point.
- Output channel m·D + c is channel c of head m (heads concatenated).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from voxformer_edu.attention_core import check_core, deformable_attention_core, deformable_attention_core_3d
from voxformer_edu.geometry import Camera
from voxformer_edu.grid import VoxelGrid
from voxformer_edu.ops import Dropout

__all__ = [
    "deformable_attention_core", "deformable_attention_core_3d", "DeformableCrossAttention",
    "DeformableSelfAttention3D", "FeedForward", "CrossAttentionLayer", "SelfAttentionLayer",
]

# ----------------------------------------------------------------------------------------
# Eq. 4: deformable cross-attention over the hit views


def _ring_offsets(heads: int, points: int) -> Tensor:
    """(heads, points, 2) offsets: head h at angle 2πh/heads, point i at radius i + 1."""
    angle = 2 * math.pi * torch.arange(heads, dtype=torch.float64) / heads  # (M,)
    direction = torch.stack([angle.cos(), angle.sin()], -1)  # (M, 2) as (x, y)
    radius = torch.arange(1, points + 1, dtype=torch.float64)  # (P,)
    return (direction[:, None, :] * radius[None, :, None]).float()  # (M, P, 2)


class DeformableCrossAttention(nn.Module):
    """Eq. 4: DCA(q_p, F^2D) = 1/|V_t| Σ_{t ∈ V_t} DA(q_p, P(p, t), F^2D_t).

    Every proposal query is projected into each of the T frames; in each frame it samples
    M heads × P points of the frame's feature map around its reference point with Eq. 3, and
    the results are averaged over the frames it hits. Offsets are learned in pixels of the
    feature map and start on a ring (head h at angle 2πh/M, point i at radius i + 1
    feature-map pixels); attention weights start uniform over the P points of a head.

    All T frames are sampled for every query and the misses are dropped afterwards: simple
    and fully batched, at the cost of sampling the missed views too.
    """

    def __init__(self, d: int = 128, heads: int = 8, points: int = 8, core: str = "fast"):
        super().__init__()
        if d % heads:
            raise ValueError(f"d={d} must be divisible by heads={heads}")
        check_core(core)
        self.d, self.heads, self.points = d, heads, points
        self.core = core  # the implementation of Eq. 3 (`attention_core.CORES`)
        self.sampling_offsets = nn.Linear(d, heads * points * 2)  # δp, feature-map pixels
        self.attention_weights = nn.Linear(d, heads * points)  # A before the softmax
        self.value_proj = nn.Linear(d, d)  # W_s
        self.output_proj = nn.Linear(d, d)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(_ring_offsets(self.heads, self.points).flatten())  # (M·P·2,)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for proj in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor | None,
        reference_points: Tensor,
        features: Tensor,
        camera: Camera,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Attend from the proposals to the images of all frames.

        Args:
            query: Tensor of shape (B, Np, d) giving the proposal queries q_p; samples
                with fewer proposals are padded to Np (see `mask`).
            query_pos: Tensor of shape (B, Np, d) giving their positional embedding, added
                to the query where offsets and weights are predicted (not to the values);
                None for none.
            reference_points: Tensor of shape (B, Np, 3) giving each proposal's voxel centre
                in the current LiDAR frame, metres.
            features: Tensor of shape (B, T, d, Hf, Wf) giving the image features F^2D_t of
                the T frames (the order of `camera.lidar_to_frame`); each map is taken to
                cover the whole H × W image.
            camera: `geometry.Camera` of the T frames (projection, frame transforms,
                image size), on the query's device.
            mask: bool Tensor of shape (B, Np), True for real proposals and False for
                padding; None means all are real.

        Returns:
            Tensor of shape (B, Np, d) giving the update DCA(q_p, F^2D): the output
            projection of the mean of Eq. 3 over the hit views. It is exactly 0 for a
            proposal that no frame sees and for padded rows. The residual is not
            included: the caller adds it, so an unseen proposal keeps its query.
        """
        B, Np, d = query.shape
        T = camera.n_frames
        M, P = self.heads, self.points
        if not isinstance(features, Tensor) or features.dim() != 5 or features.shape[:3] != (B, T, d):
            got = tuple(features.shape) if isinstance(features, Tensor) else f"a {type(features).__name__}"
            raise ValueError(f"features must be one Tensor (B={B}, T={T}, d={d}, Hf, Wf), got {got}")
        Hf, Wf = features.shape[-2:]

        # 1-3. Reference points, sampling locations and attention weights in every frame.
        locations, weights, hit = self.sampling(query, query_pos, reference_points, (Hf, Wf), camera,
                                                mask)  # (B, T, Np, M, P, 2), (B, T, Np, M, P), (B, T, Np)

        # 4. Values of every frame, then Eq. 3 in all frames at once (one feature map: L = 1).
        value = self.value_proj(features.flatten(3).transpose(2, 3))  # (B, T, Hf·Wf, d)
        value = value.reshape(B * T, Hf * Wf, M, d // M)  # (B·T, Hf·Wf, M, D)
        sampled = deformable_attention_core(
            value,
            torch.tensor([[Hf, Wf]], device=query.device),  # (L=1, 2) as (H, W)
            locations.reshape(B * T, Np, M, 1, P, 2),  # (B·T, Np, M, L=1, P, 2)
            weights.reshape(B * T, Np, M, 1, P),  # (B·T, Np, M, L=1, P)
            core=self.core,
        )  # (B·T, Np, d)
        sampled = sampled.view(B, T, Np, d)  # (B, T, Np, d)

        # 5. Eq. 4: mean over the hit views V_t only.
        n_views = hit.sum(1)  # (B, Np)
        summed = torch.where(hit[..., None], sampled, 0.0).sum(1)  # (B, Np, d)
        mean = summed / n_views.clamp(min=1)[..., None].to(summed.dtype)  # (B, Np, d)

        # 6. Output projection; a proposal seen by no frame (or padding) gets no update.
        return torch.where((n_views > 0)[..., None], self.output_proj(mean), 0.0)

    def sampling(
        self,
        query: Tensor,
        query_pos: Tensor | None,
        reference_points: Tensor,
        feature_hw: tuple[int, int],
        camera: Camera,
        mask: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Where each proposal samples the images, and with which weights (steps 1-3 of
        `forward`; arguments as there, with the feature map's size (Hf, Wf) in `feature_hw`).

        Returns:
            locations: Tensor of shape (B, T, Np, M, P, 2) giving P(p, t) + δp as
                normalised (x, y) image coordinates (multiply by (W, H) for pixels); a
                missed view's reference is parked at the image centre.
            weights: Tensor of shape (B, T, Np, M, P) giving A, a softmax over the P
                points of each head (the same in every frame).
            hit: bool Tensor of shape (B, T, Np): the views that count (padding hits none).
        """
        B, Np, d = query.shape
        T = camera.n_frames
        M, P = self.heads, self.points
        Hf, Wf = feature_hw
        if d != self.d:
            raise ValueError(f"expected query (B, Np, {self.d}), got {tuple(query.shape)}")
        if mask is not None and mask.shape != (B, Np):
            raise ValueError(f"mask must be (B, Np) = ({B}, {Np}), got {tuple(mask.shape)}")

        # 1. Reference points P(p, t) in every frame; a view counts if the point hits it.
        reference, hit = camera.project(reference_points)  # (B, T, Np, 2), (B, T, Np)
        if mask is not None:
            hit = hit & mask[:, None, :]  # padding hits nothing
        reference = torch.where(hit[..., None], reference.to(query.dtype), 0.5)  # park the misses mid-image; step 5 drops them

        # 2. Offsets from the query, in feature-map pixels, normalised by the map's size.
        q = query if query_pos is None else query + query_pos
        map_wh = torch.tensor([Wf, Hf], dtype=query.dtype, device=query.device)  # (2,) as (W, H)
        offsets = self.sampling_offsets(q).view(B, 1, Np, M, P, 2)  # (B, 1, Np, M, P, 2)
        locations = reference[:, :, :, None, None, :] + offsets / map_wh  # (B, T, Np, M, P, 2)

        # 3. Attention weights: softmax over the P points of each head.
        weights = self.attention_weights(q).view(B, Np, M, P).softmax(-1)  # (B, Np, M, P)
        weights = weights.view(B, 1, Np, M, P).expand(B, T, Np, M, P)  # (B, T, Np, M, P)
        return locations, weights, hit


# ----------------------------------------------------------------------------------------
# Eq. 5: 3D deformable self-attention over the voxel grid


def _sphere_offsets(heads: int, points: int) -> Tensor:
    """(heads, points, 3) offsets: head h along the h-th of `heads` directions spread evenly
    over the unit sphere (Fibonacci lattice), point i at distance i + 1 along it."""
    h = torch.arange(heads, dtype=torch.float64)
    z = 1 - (2 * h + 1) / heads  # (M,) evenly spaced heights in (-1, 1)
    r = (1 - z**2).sqrt()
    phi = h * math.pi * (3 - math.sqrt(5))  # golden-angle steps around the vertical
    direction = torch.stack([r * phi.cos(), r * phi.sin(), z], -1)  # (M, 3) unit vectors (x, y, z)
    radius = torch.arange(1, points + 1, dtype=torch.float64)  # (P,)
    return (direction[:, None, :] * radius[None, :, None]).float()  # (M, P, 3)


class DeformableSelfAttention3D(nn.Module):
    """Eq. 5: DSA(F^3D, F^3D) = DA(f, p, F^3D), with 3D reference points, 3D offsets and
    trilinear sampling of the voxel volume.

    The reference point of a voxel is its own centre in normalised grid coordinates,
    ((i + 0.5)/X, (j + 0.5)/Y, (k + 0.5)/Z). Offsets are learned in voxels and divided by
    the grid size. At initialisation head h looks along the h-th of M directions spread
    evenly over the sphere (a Fibonacci lattice; with M = 8 a mix of up, down and
    sideways directions) and point i sits i + 1 voxels along it; attention weights start
    uniform over the P points.

    The VoxFormer release runs its "self-attention" on the 128·128·16 voxels reshaped into
    a flat 512 × 512 image with 2D offsets, which is not geometrically 3D (neighbours in
    that image are not neighbours in space). Ours is truly 3D.
    """

    def __init__(self, d: int = 128, heads: int = 8, points: int = 8, core: str = "fast"):
        super().__init__()
        if d % heads:
            raise ValueError(f"d={d} must be divisible by heads={heads}")
        check_core(core)
        self.d, self.heads, self.points = d, heads, points
        self.core = core  # the implementation of Eq. 3 (`attention_core.CORES`)
        self.sampling_offsets = nn.Linear(d, heads * points * 3)  # δp, voxels
        self.attention_weights = nn.Linear(d, heads * points)  # A before the softmax
        self.value_proj = nn.Linear(d, d)  # W_s
        self.output_proj = nn.Linear(d, d)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.zeros_(self.sampling_offsets.weight)
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(_sphere_offsets(self.heads, self.points).flatten())  # (M·P·3,)
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for proj in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(proj.weight)
            nn.init.zeros_(proj.bias)

    def forward(self, x: Tensor, pos: Tensor | None, grid_shape: tuple[int, int, int]) -> Tensor:
        """Let every voxel attend to the volume around itself.

        Args:
            x: Tensor of shape (B, X·Y·Z, d) giving the voxel features F^3D (updated
                proposals and mask tokens), flattened x-major (index = x·Y·Z + y·Z + z).
            pos: Tensor of shape (B, X·Y·Z, d) (or (1, X·Y·Z, d), shared) giving the
                positional embedding, added where offsets and weights are predicted (not
                to the values); None for none.
            grid_shape: (X, Y, Z) of the voxel grid.

        Returns:
            Tensor of shape (B, X·Y·Z, d) giving the update DSA (residual not included).
        """
        B, N, d = x.shape
        X, Y, Z = grid_shape
        M, P = self.heads, self.points
        if d != self.d or N != X * Y * Z:
            raise ValueError(
                f"x must be (B, X·Y·Z, d) = (B, {X * Y * Z}, {self.d}) for grid {tuple(grid_shape)}, got {tuple(x.shape)}"
            )

        # 1. Reference points: every voxel's own centre, normalised, in x's x-major order.
        size = torch.tensor([X, Y, Z], dtype=x.dtype, device=x.device)  # (3,)
        centres = VoxelGrid(grid_shape, 1.0, (0.0, 0.0, 0.0)).centres()  # (X, Y, Z, 3), i + 0.5
        reference = torch.as_tensor(centres, dtype=x.dtype, device=x.device).view(N, 3) / size  # (N, 3)

        # 2. 3D offsets from the query, in voxels, normalised by the grid size.
        q = x if pos is None else x + pos
        offsets = self.sampling_offsets(q).view(B, N, M, 1, P, 3)  # (B, N, M, L=1, P, 3)
        locations = reference[None, :, None, None, None, :] + offsets / size  # (B, N, M, L=1, P, 3)

        # 3. Attention weights: softmax over the P points of each head.
        weights = self.attention_weights(q).view(B, N, M, P).softmax(-1)  # (B, N, M, P)
        weights = weights.view(B, N, M, 1, P)  # (B, N, M, L=1, P)

        # 4. Values, then Eq. 3 with trilinear sampling of the volume (one volume: L = 1).
        value = self.value_proj(x).view(B, N, M, d // M)  # (B, N, M, D)
        shapes = torch.tensor([[X, Y, Z]], device=x.device)  # (L=1, 3)
        out = deformable_attention_core_3d(value, shapes, locations, weights, core=self.core)  # (B, N, d)

        # 5. Output projection.
        return self.output_proj(out)


# ----------------------------------------------------------------------------------------
# The stage-2 layers: attention, residual, norm, feed-forward, norm (post-norm)


class FeedForward(nn.Module):
    """The position-wise MLP of a transformer layer: d -> ffn_dim -> d, ReLU, dropout."""

    def __init__(self, d: int = 128, ffn_dim: int = 256, dropout: float = 0.1):
        super().__init__()
        self.fc1 = nn.Linear(d, ffn_dim)
        self.fc2 = nn.Linear(ffn_dim, d)
        self.dropout = Dropout(dropout)
        for fc in (self.fc1, self.fc2):
            nn.init.xavier_uniform_(fc.weight)
            nn.init.zeros_(fc.bias)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.fc2(self.dropout(F.relu(self.fc1(x)))))


def _layer_norm(d: int) -> nn.LayerNorm:
    norm = nn.LayerNorm(d)
    nn.init.ones_(norm.weight)
    nn.init.zeros_(norm.bias)
    return norm


class CrossAttentionLayer(nn.Module):
    """One stage-2 cross-attention layer (Eq. 4), post-norm:
    x = LN(q + DCA(q)); out = LN(x + FFN(x))."""

    def __init__(self, d: int = 128, heads: int = 8, points: int = 8, ffn_dim: int = 256, dropout: float = 0.1,
                 core: str = "fast"):
        super().__init__()
        self.attn = DeformableCrossAttention(d, heads, points, core)
        self.dropout = Dropout(dropout)
        self.norm1 = _layer_norm(d)
        self.ffn = FeedForward(d, ffn_dim, dropout)
        self.norm2 = _layer_norm(d)

    def forward(
        self,
        query: Tensor,
        query_pos: Tensor | None,
        reference_points: Tensor,
        features: Tensor,
        camera: Camera,
        mask: Tensor | None = None,
    ) -> Tensor:
        """Arguments as in `DeformableCrossAttention.forward`.

        Returns:
            Tensor of shape (B, Np, d) giving the refined proposals; padded rows are 0.
        """
        # 1. Cross-attention to the hit views, residual, norm.
        update = self.attn(query, query_pos, reference_points, features, camera, mask)
        x = self.norm1(query + self.dropout(update))
        # 2. Feed-forward, residual, norm.
        x = self.norm2(x + self.ffn(x))
        return x if mask is None else torch.where(mask[..., None], x, 0.0)


class SelfAttentionLayer(nn.Module):
    """One stage-2 3D self-attention layer (Eq. 5), post-norm:
    x = LN(f + DSA(f)); out = LN(x + FFN(x))."""

    def __init__(self, d: int = 128, heads: int = 8, points: int = 8, ffn_dim: int = 256, dropout: float = 0.1,
                 core: str = "fast"):
        super().__init__()
        self.attn = DeformableSelfAttention3D(d, heads, points, core)
        self.dropout = Dropout(dropout)
        self.norm1 = _layer_norm(d)
        self.ffn = FeedForward(d, ffn_dim, dropout)
        self.norm2 = _layer_norm(d)

    def forward(self, x: Tensor, pos: Tensor | None, grid_shape: tuple[int, int, int]) -> Tensor:
        """Arguments as in `DeformableSelfAttention3D.forward`.

        Returns:
            Tensor of shape (B, X·Y·Z, d) giving the refined voxel features.
        """
        # 1. 3D self-attention, residual, norm.
        x = self.norm1(x + self.dropout(self.attn(x, pos, grid_shape)))
        # 2. Feed-forward, residual, norm.
        return self.norm2(x + self.ffn(x))
