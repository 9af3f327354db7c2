"""Voxel queries, 3D positional embedding, mask token and query proposal (§3.2, §3.3 Eq. 2)."""

import numpy as np
import pytest
import torch

from voxformer_edu.grid import QUERY_GRID, VoxelGrid
from voxformer_edu.queries import (
    Proposals,
    VoxelQueries,
    gather,
    index_to_voxel,
    propose,
    random_like,
    scatter,
)

torch.set_num_threads(1)

GRID = (2, 3, 2)  # h, w, z: 12 voxels


def small_m_out():
    """A 2x3x2 grid with 3 occupied voxels: (0,1,1) -> 3, (1,0,0) -> 6, (1,2,1) -> 11."""
    m = torch.zeros(1, *GRID, dtype=torch.bool)
    m[0, 0, 1, 1] = m[0, 1, 0, 0] = m[0, 1, 2, 1] = True
    return m


# ----------------------------------------------------------------------------------------
# propose


def test_eq2_by_hand():
    queries = VoxelQueries(GRID, d=4)
    p = propose(small_m_out())
    # index = i*w*z + j*z + k with w*z = 6, z = 2
    assert p.index.tolist() == [[3, 6, 11]]
    assert p.mask.tolist() == [[True, True, True]] and p.count.tolist() == [3]
    q_p, pos_p = queries(p)
    assert q_p.shape == (1, 3, 4)
    torch.testing.assert_close(q_p[0], queries.table[[3, 6, 11]])
    # Q viewed as the (h, w, z, d) grid of the paper: the same rows, read at (i, j, k)
    Q = queries.table.view(*GRID, 4)
    torch.testing.assert_close(q_p[0], torch.stack([Q[0, 1, 1], Q[1, 0, 0], Q[1, 2, 1]]))
    # positional embedding of (i, j, k) is E_x[i] + E_y[j] + E_z[k]
    ijk = [(0, 1, 1), (1, 0, 0), (1, 2, 1)]
    expected_pos = torch.stack([queries.pos_x[i] + queries.pos_y[j] + queries.pos_z[k] for i, j, k in ijk])
    torch.testing.assert_close(pos_p[0], expected_pos)


def test_index_order_matches_the_voxel_centres():
    # The flattening is the one of VoxelGrid.centres().reshape(-1, 3).
    m = torch.rand(1, 8, 6, 4, generator=torch.Generator().manual_seed(0)) < 0.3
    p = propose(m)
    ijk = index_to_voxel(p.index[0], (8, 6, 4))
    assert m[0, ijk[:, 0], ijk[:, 1], ijk[:, 2]].all() and len(ijk) == int(m.sum())
    grid = VoxelGrid((8, 6, 4), 0.4, (0.0, 0.0, 0.0))
    centres = grid.centres().reshape(-1, 3)
    by_ijk = grid.centres()[tuple(ijk.T.numpy())]
    np.testing.assert_allclose(centres[p.index[0].numpy()], by_ijk)


def test_batch_with_different_counts_is_padded():
    m = torch.zeros(3, *GRID, dtype=torch.bool)
    m[0] = small_m_out()[0]
    m[1, 0, 0, 0] = True  # one proposal: index 0, like the padding value
    # sample 2 proposes nothing
    p = propose(m)
    assert p.index.shape == (3, 3) and p.count.tolist() == [3, 1, 0]
    assert p.mask.tolist() == [[True] * 3, [True, False, False], [False] * 3]
    assert p.index[1, 0] == 0 and (p.index[~p.mask] == 0).all()
    queries = VoxelQueries(GRID, d=5)
    q_p, pos_p = queries(p)
    torch.testing.assert_close(q_p[1, 0], queries.table[0])
    assert (q_p[~p.mask] == 0).all() and (pos_p[~p.mask] == 0).all()


def test_accepts_numeric_occupancy():
    m = small_m_out()
    assert torch.equal(propose(m.float()).index, propose(m).index)
    assert torch.equal(propose(m.to(torch.uint8)).index, propose(m).index)


def test_zero_proposals_give_all_mask_tokens():
    queries = VoxelQueries(GRID, d=3)
    p = propose(torch.zeros(2, *GRID))
    assert p.index.shape == (2, 0) and p.count.tolist() == [0, 0]
    q_p, _ = queries(p)
    assert q_p.shape == (2, 0, 3)
    full = queries.complete(q_p, p)
    assert full.shape == (2, 12, 3)
    torch.testing.assert_close(full, queries.mask_token.expand(2, 12, 3))


def test_dense_proposes_every_voxel():
    p = propose(torch.zeros(2, *QUERY_GRID.shape, dtype=torch.bool), strategy="dense")
    n_q = 128 * 128 * 16
    assert p.index.shape == (2, n_q) and p.mask.all() and p.count.tolist() == [n_q, n_q]
    assert torch.equal(p.index[1], torch.arange(n_q))


@pytest.mark.parametrize("ratio, expected", [(0.25, 3), (0.5, 6), (1.0, 12), (0.01, 0), (0.3, 4)])
def test_random_ratio_gives_the_exact_count(ratio, expected):
    p = propose(torch.zeros(2, *GRID), strategy="random", ratio=ratio, generator=torch.Generator().manual_seed(0))
    assert p.count.tolist() == [expected, expected] and p.index.shape == (2, expected)
    for row in p.index:
        assert len(set(row.tolist())) == expected  # without replacement
        assert row.tolist() == sorted(row.tolist()) and (row < 12).all()


def test_random_is_seeded_and_differs_per_sample():
    m = torch.zeros(2, *QUERY_GRID.shape)
    a = propose(m, "random", 0.1, torch.Generator().manual_seed(7))
    b = propose(m, "random", 0.1, torch.Generator().manual_seed(7))
    c = propose(m, "random", 0.1, torch.Generator().manual_seed(8))
    assert torch.equal(a.index, b.index) and not torch.equal(a.index, c.index)
    assert a.count.tolist() == [26214, 26214]
    assert not torch.equal(a.index[0], a.index[1])


def test_random_like_draws_as_many_as_m_out_occupies():
    m = torch.zeros(3, *QUERY_GRID.shape, dtype=torch.bool)
    m[0, :10, 0, 0] = True  # 10 voxels
    m[2, 5, 5, :] = True  # 16 voxels; sample 1 none
    a = random_like(m, torch.Generator().manual_seed(1))
    assert a.count.tolist() == [10, 0, 16] and a.index.shape == (3, 16) and a.mask.sum(1).tolist() == [10, 0, 16]
    for row, n in zip(a.index, (10, 0, 16)):
        real = row[:n].tolist()
        assert real == sorted(set(real))  # ascending, without replacement
    assert torch.equal(a.index, random_like(m, torch.Generator().manual_seed(1)).index)
    assert not torch.equal(a.index, random_like(m, torch.Generator().manual_seed(2)).index)
    with pytest.raises(ValueError, match=r"random_like: m_out must have shape \(B, h, w, z\)"):
        random_like(m[0])


def test_bad_inputs():
    with pytest.raises(ValueError, match=r"\(B, h, w, z\)"):
        propose(torch.zeros(*GRID))
    with pytest.raises(ValueError, match="unknown strategy"):
        propose(torch.zeros(1, *GRID), strategy="sparse")
    for ratio in (0.0, 1.5, -0.1, None):
        with pytest.raises(ValueError, match=r"ratio in \(0, 1\]"):
            propose(torch.zeros(1, *GRID), strategy="random", ratio=ratio)
    with pytest.raises(ValueError, match="only to strategy 'random'"):
        propose(torch.zeros(1, *GRID), strategy="occupancy", ratio=0.5)
    p = propose(small_m_out())
    with pytest.raises(ValueError, match="queries_table must have shape"):
        gather(torch.zeros(2, 12, 4), p)
    with pytest.raises(ValueError, match=r"updated must have shape \(1, 3, d\)"):
        scatter(torch.zeros(1, 2, 4), p, torch.zeros(4), GRID)
    with pytest.raises(ValueError, match=r"mask_token must have shape \(4,\)"):
        scatter(torch.zeros(1, 3, 4), p, torch.zeros(5), GRID)


# ----------------------------------------------------------------------------------------
# gather / scatter


def test_gather_per_sample_tables():
    m = torch.zeros(2, *GRID, dtype=torch.bool)
    m[0, 0, 0, 1] = m[1, 1, 2, 0] = m[1, 0, 0, 0] = True
    p = propose(m)
    tables = torch.arange(2 * 12 * 2, dtype=torch.float32).reshape(2, 12, 2)
    out = gather(tables, p)
    torch.testing.assert_close(out[0], torch.stack([tables[0, 1], torch.zeros(2)]))
    torch.testing.assert_close(out[1], tables[1, [0, 10]])


def test_gather_scatter_round_trip():
    queries = VoxelQueries(GRID, d=4)
    m = torch.zeros(2, *GRID, dtype=torch.bool)
    m[0] = small_m_out()[0]
    m[1, 1, 1, 1] = True
    p = propose(m)
    full = queries.complete(queries(p)[0], p)  # (B, Nq, d)
    assert full.shape == (2, 12, 4)
    for b in range(2):
        for n in range(12):
            expected = queries.table[n] if m[b].reshape(-1)[n] else queries.mask_token
            torch.testing.assert_close(full[b, n], expected)


def test_scatter_writes_updates_and_ignores_padding():
    p = propose(torch.tensor([[[[1, 0]], [[0, 1]]], [[[0, 0]], [[1, 0]]]]))  # grid (2, 1, 2)
    assert p.index.tolist() == [[0, 3], [2, 0]] and p.count.tolist() == [2, 1]
    updated = torch.tensor([[[1.0], [2.0]], [[3.0], [99.0]]])  # 99 sits in a padded slot
    out = scatter(updated, p, torch.tensor([-1.0]), (2, 1, 2))
    assert out[..., 0].tolist() == [[1.0, -1.0, -1.0, 2.0], [-1.0, -1.0, 3.0, -1.0]]


def test_gradients_reach_queries_positions_and_mask_token():
    queries = VoxelQueries(GRID, d=4)
    p = propose(small_m_out())
    q_p, pos_p = queries(p)
    updated = q_p + pos_p  # stands in for cross-attention
    full = queries.complete(updated, p)
    (full * torch.randn_like(full)).sum().backward()
    proposed = torch.zeros(12, dtype=torch.bool)
    proposed[[3, 6, 11]] = True
    assert (queries.table.grad[proposed] != 0).all() and (queries.table.grad[~proposed] == 0).all()
    assert (queries.mask_token.grad != 0).all()
    for table in (queries.pos_x, queries.pos_y, queries.pos_z):
        assert table.grad.abs().sum() > 0


def test_mask_token_gradient_counts_only_unproposed_voxels():
    queries = VoxelQueries(GRID, d=2)
    p = propose(small_m_out())
    queries.complete(queries(p)[0], p).sum().backward()
    torch.testing.assert_close(queries.mask_token.grad, torch.full((2,), 12.0 - 3.0))


# ----------------------------------------------------------------------------------------
# VoxelQueries


def test_paper_sizes_and_init():
    queries = VoxelQueries()
    assert queries.grid == (128, 128, 16) and queries.table.shape == (262144, 128)
    n = sum(p.numel() for p in queries.parameters())
    assert n == 262144 * 128 + (128 + 128 + 16) * 128 + 128  # 33,589,376
    assert abs(queries.table.std().item() - 0.02) < 1e-3 and abs(queries.table.mean().item()) < 1e-3
    pos = queries.positional_embedding()
    assert pos.shape == (262144, 128)
    # voxel (i, j, k) sits at row i*2048 + j*16 + k
    i, j, k = 100, 7, 13
    torch.testing.assert_close(pos[i * 2048 + j * 16 + k], queries.pos_x[i] + queries.pos_y[j] + queries.pos_z[k])


def test_positional_embedding_is_separable_in_3d():
    queries = VoxelQueries(GRID, d=3)
    pos = queries.positional_embedding().view(*GRID, 3)
    # moving along x changes the code by the same amount in every column and height
    step = pos[1] - pos[0]  # (w, z, d)
    torch.testing.assert_close(step, (queries.pos_x[1] - queries.pos_x[0]).expand_as(step))
    step_z = pos[:, :, 1] - pos[:, :, 0]
    torch.testing.assert_close(step_z, (queries.pos_z[1] - queries.pos_z[0]).expand_as(step_z))


def test_proposals_dataclass_fields():
    p = propose(small_m_out())
    assert isinstance(p, Proposals)
    assert p.index.dtype == torch.long and p.mask.dtype == torch.bool and p.count.dtype == torch.long
