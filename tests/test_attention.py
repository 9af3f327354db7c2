"""Deformable attention (§3.4): Eq. 4 over the hit views, Eq. 5 in true 3D, the post-norm
layers and their dropout. The Eq. 3 core itself, in each of its implementations, is tested in
tests/test_attention_core.py."""

import math

import pytest
import torch

from voxformer_edu import attention
from voxformer_edu.attention_core import CORES
from voxformer_edu.geometry import Camera
from voxformer_edu.ops import Dropout

torch.set_num_threads(1)


# ----------------------------------------------------------------------------------------
# Eq. 4: cross-attention over the hit views
#
# A pinhole camera 2 with f = 50 px on a 64 x 128 image, 5 cm beside camera 0, and the
# KITTI axes: camera x = -LiDAR y, camera y = -LiDAR z, camera z = LiDAR x. So the LiDAR
# point (x, y, z) projects to u = 50 (0.05 - y) / x + 64, v = -50 z / x + 32.

IMAGE_HW = (64, 128)
FEAT_HW = (4, 8)  # stride 16


def camera(B=1, f=50.0):
    K = torch.tensor([[f, 0.0, 64.0], [0.0, f, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    P2 = torch.cat([K, K @ torch.tensor([[0.05], [0.0], [0.0]], dtype=torch.float64)], 1)
    Tr = torch.tensor([[0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], dtype=torch.float64)
    return P2.expand(B, 3, 4), Tr.expand(B, 4, 4)


def shift(dy):
    """Current LiDAR frame -> a frame whose LiDAR sits dy metres further left."""
    T = torch.eye(4, dtype=torch.float64)
    T[1, 3] = -dy
    return T


def randomise(module, seed=0):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return module


def cross_inputs(points, T=1, B=1, d=8, seed=0, feature_hw=FEAT_HW):
    g = torch.Generator().manual_seed(seed)
    Np = points.shape[-2]
    points = points.expand(B, Np, 3)
    query = torch.randn(B, Np, d, generator=g, dtype=torch.float64)
    pos = torch.randn(B, Np, d, generator=g, dtype=torch.float64)
    features = torch.randn(B, T, d, *feature_hw, generator=g, dtype=torch.float64)
    return query, pos, points, features


def test_reference_points_by_hand():
    points = torch.tensor([[[10.0, 0.5, 0.3], [-10.0, 0.0, 0.0], [10.0, 40.0, 0.0]]], dtype=torch.float64)
    P2, Tr = camera()
    l2f = torch.stack([torch.eye(4, dtype=torch.float64), shift(-1.0)])[None]  # (1, 2, 4, 4)
    ref, hit = Camera(P2, Tr, l2f, IMAGE_HW).project(points)
    assert ref.shape == (1, 2, 3, 2) and hit.tolist() == [[[True, False, False], [True, False, False]]]
    for t, y in ((0, 0.5), (1, 1.5)):  # frame 1's LiDAR is 1 m to the right: the point is at y + 1
        u, v = 50 * (0.05 - y) / 10 + 64, -50 * 0.3 / 10 + 32
        torch.testing.assert_close(ref[0, t, 0], torch.tensor([(u + 0.5) / 128, (v + 0.5) / 64], dtype=torch.float64))


def test_cross_attention_samples_at_the_projected_voxel_centre():
    # Feature channel 0 is the column index, channel 1 the row index: bilinear sampling of
    # this ramp returns the sampled position in feature-map pixels.
    Hf, Wf = FEAT_HW
    rows, cols = torch.meshgrid(torch.arange(Hf, dtype=torch.float64), torch.arange(Wf, dtype=torch.float64), indexing="ij")
    features = torch.stack([cols, rows])[None, None]  # (1, 1, 2, Hf, Wf)
    attn = attention.DeformableCrossAttention(d=2, heads=1, points=1).double()
    with torch.no_grad():
        for proj in (attn.value_proj, attn.output_proj):
            proj.weight.copy_(torch.eye(2))
    points = torch.tensor([[[10.0, 0.5, 0.3], [20.0, -2.0, 1.0], [8.0, 1.0, -0.5]]], dtype=torch.float64)
    P2, Tr = camera()
    same_frame = torch.eye(4, dtype=torch.float64)[None, None]
    out = attn(torch.randn(1, 3, 2, dtype=torch.float64), None, points, features, Camera(P2, Tr, same_frame, IMAGE_HW))
    x, y, z = points[0].T
    u, v = 50 * (0.05 - y) / x + 64, -50 * z / x + 32  # full P2: camera 2 sits 5 cm beside camera 0
    col, row = (u + 0.5) / 128 * Wf - 0.5, (v + 0.5) / 64 * Hf - 0.5  # same point in feature pixels
    # The ring starts head 0, point 0 one feature-map pixel to the right (+x) of the reference point.
    torch.testing.assert_close(out[0], torch.stack([col + 1, row], -1), rtol=1e-12, atol=1e-12)


def test_ring_initialisation():
    M, P = 4, 3
    attn = attention.DeformableCrossAttention(d=16, heads=M, points=P)
    ring = attn.sampling_offsets.bias.detach().view(M, P, 2)  # feature-map pixels
    for h in range(M):
        for i in range(P):
            angle = 2 * math.pi * h / M
            expected = torch.tensor([(i + 1) * math.cos(angle), (i + 1) * math.sin(angle)])
            torch.testing.assert_close(ring[h, i], expected)
    torch.testing.assert_close(ring[1, 2], torch.tensor([0.0, 3.0]))  # head 1 looks along +y
    assert attn.sampling_offsets.weight.abs().max() == 0
    assert attn.attention_weights.weight.abs().max() == 0 and attn.attention_weights.bias.abs().max() == 0  # uniform
    assert attn.value_proj.bias.abs().max() == 0 and attn.output_proj.bias.abs().max() == 0


def test_cross_attention_average_over_hit_views():
    # Frame 1's LiDAR sits 6 m to the left: there a point is at y - 6.
    points = torch.tensor(
        [
            [10.0, 0.0, 0.0], [10.0, 3.0, 0.5],  # seen in both frames
            [10.0, -10.0, 0.0],  # frame 0 only
            [10.0, 15.0, 0.0],  # frame 1 only
            [-10.0, 0.0, 0.0], [10.0, 40.0, 0.0],  # behind the camera / far outside in both
        ],
        dtype=torch.float64,
    )[None]
    l2f = torch.stack([torch.eye(4, dtype=torch.float64), shift(6.0)])[None]  # (1, 2, 4, 4)
    P2, Tr = camera()
    _, hit = Camera(P2, Tr, l2f, IMAGE_HW).project(points)
    assert hit[0].T.tolist() == [[True, True], [True, True], [True, False], [False, True], [False, False], [False, False]]

    attn = randomise(attention.DeformableCrossAttention(d=8, heads=2, points=3).double())
    query, pos, points, features = cross_inputs(points, T=2)
    both = attn(query, pos, points, features, Camera(P2, Tr, l2f, IMAGE_HW))
    single = [attn(query, pos, points, features[:, [t]], Camera(P2, Tr, l2f[:, [t]], IMAGE_HW)) for t in (0, 1)]
    torch.testing.assert_close(both[0, :2], (single[0][0, :2] + single[1][0, :2]) / 2, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(both[0, 2], single[0][0, 2], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(both[0, 3], single[1][0, 3], rtol=1e-12, atol=1e-12)
    assert both[0, 4:].abs().max() == 0.0  # no view: no update (the residual keeps the query)
    assert both[0, :4].abs().min(-1).values.gt(0).all()


def test_cross_attention_hand_value_of_eq4():
    # Constant feature maps c_t, identity projections, no offsets: DA in frame t is c_t,
    # so Eq. 4 gives the mean of c_t over the frames the point falls in.
    attn = attention.DeformableCrossAttention(d=2, heads=1, points=2).double()
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
        for proj in (attn.value_proj, attn.output_proj):
            proj.weight.copy_(torch.eye(2))
    c = torch.tensor([[1.0, -1.0], [3.0, 5.0], [8.0, 0.0]], dtype=torch.float64)  # (T, d)
    features = c[None, :, :, None, None].expand(1, 3, 2, *FEAT_HW)  # (B, T, d, Hf, Wf)
    points = torch.tensor([[[10.0, 0.0, 0.0], [10.0, -10.0, 0.0]]], dtype=torch.float64)
    l2f = torch.stack([torch.eye(4, dtype=torch.float64), shift(6.0), shift(5.0)])[None]  # point 1 is seen by frame 0 only
    P2, Tr = camera()
    out = attn(torch.zeros(1, 2, 2, dtype=torch.float64), None, points, features, Camera(P2, Tr, l2f, IMAGE_HW))
    torch.testing.assert_close(out[0], torch.stack([c.mean(0), c[0]]))


def test_cross_attention_padding():
    counts = (5, 3)
    P2 = torch.cat([camera(1, f=50.0)[0], camera(1, f=40.0)[0]])  # a different camera per sample
    Tr = camera(2)[1]
    l2f = torch.stack([torch.eye(4, dtype=torch.float64), shift(-2.0)]).expand(2, 2, 4, 4)
    g = torch.Generator().manual_seed(5)
    low, high = torch.tensor([5.0, -5.0, -1.0]), torch.tensor([25.0, 5.0, 1.0])  # metres
    points = (low + (high - low) * torch.rand(5, 3, generator=g)).to(torch.float64)[None].repeat(2, 1, 1)  # (2, 5, 3)
    query, pos, _, features = cross_inputs(points, T=2, B=2, seed=6)
    mask = torch.tensor([[True] * 5, [True] * 3 + [False] * 2])
    attn = randomise(attention.DeformableCrossAttention(d=8, heads=2, points=2).double(), seed=7)
    out = attn(query, pos, points, features, Camera(P2, Tr, l2f, IMAGE_HW), mask)
    assert out[1, 3:].abs().max() == 0.0
    for b, n in enumerate(counts):  # each sample alone, unpadded
        alone = attn(query[[b], :n], pos[[b], :n], points[[b], :n], features[[b]], Camera(P2[[b]], Tr[[b]], l2f[[b]], IMAGE_HW))
        torch.testing.assert_close(out[b, :n], alone[0], rtol=1e-12, atol=1e-12)
    # Whatever the padding holds changes nothing.
    query2, points2 = query.clone(), points.clone()
    query2[1, 3:] = 1e3
    points2[1, 3:] = torch.tensor([10.0, 0.0, 0.0], dtype=torch.float64)  # would hit the image
    torch.testing.assert_close(attn(query2, pos, points2, features, Camera(P2, Tr, l2f, IMAGE_HW), mask), out, rtol=0, atol=0)


@pytest.mark.parametrize("B, T, feature_hw", [(1, 1, FEAT_HW), (2, 3, FEAT_HW), (2, 2, (8, 16))])
def test_cross_attention_shapes_and_gradients(B, T, feature_hw):
    points = torch.tensor([[10.0, 0.0, 0.0], [15.0, 2.0, 0.5], [-3.0, 0.0, 0.0]], dtype=torch.float64)[None]
    query, pos, points, features = cross_inputs(points, T=T, B=B, feature_hw=feature_hw)
    attn = attention.DeformableCrossAttention(d=8, heads=2, points=3)
    P2, Tr = camera(B)
    l2f = torch.eye(4, dtype=torch.float64).expand(B, T, 4, 4)
    out = attn(query.float(), pos.float(), points, features.float().requires_grad_(), Camera(P2, Tr, l2f, IMAGE_HW))
    assert out.shape == (B, 3, 8) and out.dtype == torch.float32
    out.square().sum().backward()
    for name, p in attn.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name  # offsets learn even from their zero start


def test_cross_attention_rejects_bad_features():
    attn = attention.DeformableCrossAttention(d=8, heads=2)
    query, pos, points, features = cross_inputs(torch.zeros(1, 3, 3, dtype=torch.float64), T=2)
    P2, Tr = camera()
    one_frame = Camera(P2, Tr, torch.eye(4, dtype=torch.float64)[None, None], IMAGE_HW)
    with pytest.raises(ValueError, match=r"features must be one Tensor \(B=1, T=1, d=8, Hf, Wf\), got \(1, 2, 8, 4, 8\)"):
        attn(query, pos, points, features, one_frame)
    with pytest.raises(ValueError, match="features must be one Tensor .*, got a list"):
        attn(query, pos, points, [features[:, :1]], one_frame)  # a list of levels: the model has one map


def test_attention_layers_refuse_an_unknown_core():
    for make in (attention.DeformableCrossAttention, attention.DeformableSelfAttention3D, attention.CrossAttentionLayer,
                 attention.SelfAttentionLayer):
        with pytest.raises(ValueError, match=r"core must be one of \('reference', 'fast', 'compiled'\), got 'cuda'"):
            make(d=8, heads=2, core="cuda")
    assert {attention.DeformableSelfAttention3D(d=8, heads=2, core=core).core for core in CORES} == set(CORES)


# ----------------------------------------------------------------------------------------
# Eq. 5: 3D deformable self-attention


def identity_projections(attn):
    with torch.no_grad():
        for proj in (attn.value_proj, attn.output_proj):
            proj.weight.copy_(torch.eye(proj.weight.shape[0]))
    return attn


@pytest.mark.parametrize("B, grid, heads, points", [(1, (4, 3, 2), 1, 1), (2, (2, 5, 3), 2, 4), (3, (3, 3, 3), 4, 2)])
def test_self_attention_shapes(B, grid, heads, points):
    N = math.prod(grid)
    attn = attention.DeformableSelfAttention3D(d=8, heads=heads, points=points)
    out = attn(torch.randn(B, N, 8), torch.randn(1, N, 8), grid)  # a positional embedding shared by the batch
    assert out.shape == (B, N, 8)


def test_self_attention_zero_offsets_read_the_own_voxel():
    B, grid, d = 2, (4, 3, 2), 8
    attn = attention.DeformableSelfAttention3D(d=d, heads=2, points=1).double()
    with torch.no_grad():
        attn.sampling_offsets.bias.zero_()
    x = torch.randn(B, math.prod(grid), d, dtype=torch.float64)
    out = attn(x, torch.randn_like(x), grid)
    torch.testing.assert_close(out, attn.output_proj(attn.value_proj(x)), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_self_attention_offsets_are_in_voxels(axis):
    # An offset of one voxel along an axis reads the next voxel along it (0 past the end).
    grid, d = (5, 4, 3), 4
    attn = identity_projections(attention.DeformableSelfAttention3D(d=d, heads=2, points=1).double())
    step = torch.zeros(3, dtype=torch.float64)
    step[axis] = 1.0
    with torch.no_grad():
        attn.sampling_offsets.bias.copy_(step.repeat(2))
    x = torch.randn(2, math.prod(grid), d, dtype=torch.float64)
    out = attn(x, None, grid).view(2, *grid, d)  # (B, X, Y, Z, d)
    expected = torch.zeros_like(out)
    n = grid[axis]
    expected.narrow(axis + 1, 0, n - 1).copy_(x.view(2, *grid, d).narrow(axis + 1, 1, n - 1))
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


def test_self_attention_batch_is_per_sample():
    grid, d = (3, 4, 2), 8
    attn = randomise(attention.DeformableSelfAttention3D(d=d, heads=2, points=3).double(), seed=2)
    x = torch.randn(3, math.prod(grid), d, dtype=torch.float64)
    pos = torch.randn_like(x)
    out = attn(x, pos, grid)
    for b in range(3):
        torch.testing.assert_close(out[b], attn(x[[b]], pos[[b]], grid)[0], rtol=1e-12, atol=1e-12)


def test_self_attention_initialisation():
    M, P = 8, 3
    attn = attention.DeformableSelfAttention3D(d=16, heads=M, points=P)
    offsets = attn.sampling_offsets.bias.detach().view(M, P, 3)  # voxels
    torch.testing.assert_close(offsets.norm(dim=-1), torch.arange(1.0, P + 1).expand(M, P))  # point i at i + 1 voxels
    directions = offsets[:, 0]
    assert (directions @ directions.T - torch.eye(M)).max() < 0.9  # M distinct directions
    assert directions[:, 2].max() > 0.8 and directions[:, 2].min() < -0.8  # up and down too: truly 3D
    assert attn.sampling_offsets.weight.abs().max() == 0
    assert attn.attention_weights.weight.abs().max() == 0 and attn.attention_weights.bias.abs().max() == 0
    with pytest.raises(ValueError, match="X·Y·Z"):
        attn(torch.zeros(1, 10, 16), None, (2, 2, 2))


# ----------------------------------------------------------------------------------------
# The post-norm layers


def test_cross_attention_layer():
    torch.manual_seed(0)
    points = torch.tensor([[10.0, 0.0, 0.0], [-10.0, 0.0, 0.0], [12.0, 1.0, 0.0]])[None]
    layer = attention.CrossAttentionLayer(d=8, heads=2, points=2, ffn_dim=16, dropout=0.1).eval()
    query, pos, points, features = cross_inputs(points.double(), T=1)
    P2, Tr = camera()
    mask = torch.tensor([[True, True, False]])
    same_frame = torch.eye(4, dtype=torch.float64)[None, None]
    args = (query.float(), pos.float(), points, features.float(), Camera(P2, Tr, same_frame, IMAGE_HW))
    out = layer(*args, mask)
    assert out.shape == (1, 3, 8)
    assert out[0, 2].abs().max() == 0.0  # padding
    # Point 1 is behind the camera: zero update, so the layer is LN(x + FFN(x)) with x = LN(q).
    x = layer.norm1(query[0, 1].float())
    torch.testing.assert_close(out[0, 1], layer.norm2(x + layer.ffn(x)))
    torch.testing.assert_close(out[0, :2].mean(-1), torch.zeros(2), atol=1e-6, rtol=0)  # post-norm output
    assert not torch.equal(layer.train()(*args, mask), out)  # dropout is active in training


def test_self_attention_layer():
    grid, d = (4, 3, 2), 8
    layer = attention.SelfAttentionLayer(d=d, heads=2, points=2, ffn_dim=16, dropout=0.0)
    x = torch.randn(2, math.prod(grid), d)
    out = layer(x, None, grid)
    assert out.shape == x.shape
    h = layer.norm1(x + layer.attn(x, None, grid))
    torch.testing.assert_close(out, layer.norm2(h + layer.ffn(h)))


# ----------------------------------------------------------------------------------------
# Dropout


def test_dropout_drops_p_and_scales_the_rest():
    drop = Dropout(0.1).train()
    x = torch.randn(1000, 1000, dtype=torch.float64, requires_grad=True)
    torch.manual_seed(0)
    y = drop(x)
    kept = y != 0
    # 10^6 draws: the dropped fraction is within 5 standard deviations of 6554 / 65536
    p = 6554 / 65536
    assert abs((~kept).double().mean().item() - p) < 5 * math.sqrt(p * (1 - p) / 1e6)
    torch.testing.assert_close(y[kept], x[kept] * (1 / 0.9), rtol=0, atol=0)  # inverted: scaled by 1 / (1 - p)
    y.sum().backward()
    torch.testing.assert_close(x.grad, kept.double() * (1 / 0.9), rtol=0, atol=0)
    torch.manual_seed(0)
    assert torch.equal(drop(x), y)  # torch's generator: seeded, the same mask


def test_dropout_is_the_identity_in_eval_mode_and_at_p_0():
    x = torch.randn(7, 5)
    assert Dropout(0.5).eval()(x) is x and Dropout(0.0).train()(x) is x
    with pytest.raises(ValueError, match="p must lie in"):
        Dropout(1.0)
