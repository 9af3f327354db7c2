"""Voxel queries, mask token and query proposal (paper §3.2 "Predefined Parameters", §3.3 Eq. 2).

The query grid has h x w x z = 128 x 128 x 16 voxels of 0.4 m (the SSC volume at half
resolution). Each voxel (i, j, k) owns one learnable query of dimension d (the table Q,
N_q = h·w·z rows) and a learnable positional embedding; one extra learnable vector, the
mask token m, stands in for every voxel that is not proposed. Voxels are numbered
x-major, like the SSC files and `grid.VoxelGrid.centres().reshape(-1, 3)`:

    index = i·w·z + j·z + k.

Stage 1's occupancy M_out picks the proposals (Eq. 2): Q_p = Reshape(Q[M_out]), N_p rows.
Samples of a batch propose different numbers of voxels, so `Proposals` holds them padded
to the largest count, with a mask of the real entries. After cross-attention the updated
proposals go back to their voxels and the mask token fills every other voxel (`scatter`,
§3.4: "combine the updated query proposals and the mask tokens"), giving the full
(B, N_q, d) voxel features for self-attention.

The positional embedding is geometrically 3D: three learned per-axis tables, summed,

    pos(i, j, k) = E_x[i] + E_y[j] + E_z[k],

so voxels that share a row, column or height share that part of their code and the
embedding knows which axis is which. (The VoxFormer release instead embeds the flat
index of the 128·128·16 voxels as a 512 x 512 image with row and column tables; a row
there mixes x with y, a column y with z, and neighbours in 3D get unrelated codes.)
Positional embeddings are not added to the features here: each attention layer adds them
to its queries (`query + query_pos`, as in Deformable DETR and BEVFormer), so
`VoxelQueries.forward` returns them beside the queries.

`propose` also gives the two baselines of the paper's Table 4 ablation: all voxels
("dense") and a random subset of a given ratio ("random").
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn

from voxformer_edu.grid import QUERY_GRID

__all__ = ["STRATEGIES", "Proposals", "propose", "random_like", "gather", "scatter", "index_to_voxel", "VoxelQueries"]

STRATEGIES = ("occupancy", "dense", "random")


@dataclass
class Proposals:
    """Proposed voxels of a batch, padded to the largest count.

    index: LongTensor (B, Np_max): flattened voxel indices (x-major, i·w·z + j·z + k) in
        ascending order; padded entries hold 0.
    mask: bool Tensor (B, Np_max): True for real entries, False for padding.
    count: LongTensor (B,): number of real entries of each sample (Np_max = count.max(),
        0 when no sample proposes anything).
    """

    index: torch.Tensor
    mask: torch.Tensor
    count: torch.Tensor


def _pad(indices: list[torch.Tensor], device: torch.device) -> Proposals:
    """Stack per-sample index lists into a padded `Proposals`."""
    count = torch.tensor([len(i) for i in indices], dtype=torch.long, device=device)
    n_max = int(count.max()) if len(indices) else 0
    index = torch.zeros(len(indices), n_max, dtype=torch.long, device=device)
    for b, idx in enumerate(indices):
        index[b, : len(idx)] = idx
    mask = torch.arange(n_max, device=device)[None, :] < count[:, None]  # (B, Np_max)
    return Proposals(index=index, mask=mask, count=count)


def propose(m_out: torch.Tensor, strategy: str = "occupancy", ratio: float | None = None,
            generator: torch.Generator | None = None) -> Proposals:
    """Choose the voxel queries that attend to the images (Eq. 2 and Table 4's baselines).

    Args:
        m_out: Tensor of shape (B, h, w, z) giving stage 1's occupancy M_out (bool, or 0/1
            of any dtype; nonzero = occupied), indexed [x, y, z] on the query grid. Only its
            shape and device are used by "dense" and "random".
        strategy: "occupancy" (Eq. 2: the voxels where M_out is 1), "dense" (every voxel)
            or "random" (⌊ratio · h·w·z + 0.5⌋ voxels drawn uniformly without replacement,
            independently for each sample).
        ratio: fraction of voxels for "random", in (0, 1]; must be None otherwise.
        generator: torch.Generator seeding "random" (for reproducible draws); None uses
            torch's global generator.

    Returns:
        `Proposals` with indices in ascending order.
    """
    if m_out.ndim != 4:
        raise ValueError(f"propose: m_out must have shape (B, h, w, z), got {tuple(m_out.shape)}")
    if strategy not in STRATEGIES:
        raise ValueError(f"propose: unknown strategy {strategy!r}, expected one of {STRATEGIES}")
    if strategy == "random":
        if ratio is None or not 0 < ratio <= 1:
            raise ValueError(f"propose: strategy 'random' needs a ratio in (0, 1], got {ratio!r}")
    elif ratio is not None:
        raise ValueError(f"propose: ratio applies only to strategy 'random', not {strategy!r}")
    B, h, w, z = m_out.shape
    n_q = h * w * z
    device = m_out.device
    if strategy == "occupancy":
        occupied = (m_out != 0).reshape(B, n_q)  # (B, Nq)
        indices = [occupied[b].nonzero().squeeze(1) for b in range(B)]  # B x (count_b,)
    elif strategy == "dense":
        indices = [torch.arange(n_q, device=device) for _ in range(B)]
    else:
        n = int(ratio * n_q + 0.5)
        rng_device = generator.device if generator is not None else device
        indices = [
            torch.randperm(n_q, generator=generator, device=rng_device)[:n].sort().values.to(device)
            for _ in range(B)
        ]
    return _pad(indices, device)


def random_like(m_out: torch.Tensor, generator: torch.Generator | None = None) -> Proposals:
    """Table 4's random baseline at the occupancy proposals' ratio: for each sample as many
    voxels as `m_out` has occupied (Eq. 2's count), drawn uniformly without replacement.

    Args:
        m_out: Tensor of shape (B, h, w, z) as in `propose`.
        generator: torch.Generator seeding the draws; None uses torch's global generator.

    Returns:
        `Proposals` with indices in ascending order, count[b] = the occupied voxels of m_out[b].
    """
    if m_out.ndim != 4:
        raise ValueError(f"random_like: m_out must have shape (B, h, w, z), got {tuple(m_out.shape)}")
    B, h, w, z = m_out.shape
    n_q = h * w * z
    counts = (m_out != 0).reshape(B, n_q).sum(1).tolist()  # B x Np_b
    rng_device = generator.device if generator is not None else m_out.device
    indices = [torch.randperm(n_q, generator=generator, device=rng_device)[:n].sort().values.to(m_out.device)
               for n in counts]
    return _pad(indices, m_out.device)


def gather(queries_table: torch.Tensor, proposals: Proposals) -> torch.Tensor:
    """Eq. 2: Q_p = Reshape(Q[M_out]), the rows of a per-voxel table at the proposals.

    Args:
        queries_table: Tensor of shape (Nq, d) giving one row per voxel (the query table Q,
            or the positional embeddings), or (B, Nq, d) for a different table per sample.
        proposals: `Proposals` from `propose`, with B samples.

    Returns:
        Tensor of shape (B, Np_max, d): row index[b, n] of the table; padded entries are 0.
    """
    index, mask = proposals.index, proposals.mask
    B, n_max = index.shape
    if queries_table.ndim == 2:
        queries_table = queries_table.expand(B, *queries_table.shape)  # (B, Nq, d)
    if queries_table.ndim != 3 or queries_table.shape[0] != B:
        raise ValueError(
            f"gather: queries_table must have shape (Nq, d) or ({B}, Nq, d) for {B} samples, "
            f"got {tuple(queries_table.shape)}"
        )
    d = queries_table.shape[2]
    rows = queries_table.gather(1, index[:, :, None].expand(B, n_max, d))  # (B, Np_max, d)
    return rows * mask[:, :, None]  # (B, Np_max, d), padding zeroed


def scatter(updated: torch.Tensor, proposals: Proposals, mask_token: torch.Tensor,
            grid: tuple[int, int, int]) -> torch.Tensor:
    """Full voxel features F^3D: updated proposals at their voxels, the mask token elsewhere.

    Positional embeddings are not added (the attention layers add them to their queries).

    Args:
        updated: Tensor of shape (B, Np_max, d) giving the proposals' features after
            cross-attention (Q̂_p); padded entries are ignored.
        proposals: `Proposals` the features belong to.
        mask_token: Tensor of shape (d,) giving the mask token m.
        grid: (h, w, z) of the query grid.

    Returns:
        Tensor of shape (B, h·w·z, d), voxels in x-major order.
    """
    index, mask = proposals.index, proposals.mask
    B, n_max = index.shape
    if updated.ndim != 3 or updated.shape[:2] != (B, n_max):
        raise ValueError(
            f"scatter: updated must have shape ({B}, {n_max}, d) like the proposals, got {tuple(updated.shape)}"
        )
    d = updated.shape[2]
    if mask_token.shape != (d,):
        raise ValueError(f"scatter: mask_token must have shape ({d},), got {tuple(mask_token.shape)}")
    h, w, z = grid
    # 1. Every voxel starts as the mask token.
    full = mask_token.to(updated.dtype).expand(B, h * w * z, d)  # (B, Nq, d)
    # 2. The real proposals overwrite their voxels.
    batch_of = torch.arange(B, device=index.device)[:, None].expand(B, n_max)  # (B, Np_max)
    return full.index_put((batch_of[mask], index[mask]), updated[mask])  # (B, Nq, d)


def index_to_voxel(index: torch.Tensor, grid: tuple[int, int, int]) -> torch.Tensor:
    """Flattened voxel indices back to (i, j, k) on the grid.

    Args:
        index: LongTensor of any shape giving x-major indices i·w·z + j·z + k.
        grid: (h, w, z).

    Returns:
        LongTensor of shape (*index.shape, 3) giving (i, j, k).
    """
    _, w, z = grid
    return torch.stack([index // (w * z), (index // z) % w, index % z], dim=-1)  # (..., 3)


class VoxelQueries(nn.Module):
    """The learnable parameters of §3.2: query table Q, 3D positional embedding, mask token.

    Initialisation: every parameter is drawn from N(0, 0.02²), the convention of ViT and
    MAE for learned tokens and embeddings. (The release uses nn.Embedding's N(0, 1); the
    post-norm attention layers forget the scale after their first LayerNorm.)
    """

    def __init__(self, grid: tuple[int, int, int] = QUERY_GRID.shape, d: int = 128):
        super().__init__()
        h, w, z = grid
        self.grid = (h, w, z)
        self.d = d
        self.table = nn.Parameter(torch.empty(h * w * z, d))  # Q, one row per voxel (x-major)
        self.pos_x = nn.Parameter(torch.empty(h, d))  # E_x, one row per x index
        self.pos_y = nn.Parameter(torch.empty(w, d))  # E_y, one row per y index
        self.pos_z = nn.Parameter(torch.empty(z, d))  # E_z, one row per height
        self.mask_token = nn.Parameter(torch.empty(d))  # m
        for p in (self.table, self.pos_x, self.pos_y, self.pos_z, self.mask_token):
            nn.init.normal_(p, std=0.02)

    def extra_repr(self) -> str:
        return f"grid={self.grid}, d={self.d}"

    def positional_embedding(self) -> torch.Tensor:
        """pos(i, j, k) = E_x[i] + E_y[j] + E_z[k] for every voxel: Tensor (h·w·z, d), x-major."""
        h, w, z = self.grid
        pos = self.pos_x[:, None, None] + self.pos_y[None, :, None] + self.pos_z[None, None, :]  # (h, w, z, d)
        return pos.reshape(h * w * z, self.d)  # (Nq, d)

    def forward(self, proposals: Proposals) -> tuple[torch.Tensor, torch.Tensor]:
        """The proposals' queries Q_p (Eq. 2) and their positional embeddings.

        Args:
            proposals: `Proposals` on this module's grid.

        Returns:
            queries: Tensor of shape (B, Np_max, d) giving Q_p (padding 0).
            pos: Tensor of shape (B, Np_max, d) giving the proposals' positional embeddings
                (padding 0).
        """
        return gather(self.table, proposals), gather(self.positional_embedding(), proposals)

    def complete(self, updated: torch.Tensor, proposals: Proposals) -> torch.Tensor:
        """F^3D: `scatter` of the updated proposals with this module's mask token, (B, Nq, d)."""
        return scatter(updated, proposals, self.mask_token, self.grid)
