"""Stage 2, VoxFormer-S and -T (§3.2, §3.4, Fig. 2): shapes, proposals, batching with padding,
mask tokens, gradients, the benchmark-grid prediction and the paper's parameter count."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from voxformer_edu import geometry, queries
from voxformer_edu.backbone import Bottleneck, conv1x1
from voxformer_edu.geometry import Camera
from voxformer_edu.model import OFFSETS_S, OFFSETS_T
from voxformer_edu.model import (
    RESNET50_LAYER4_PARAMETERS,
    VoxFormer,
    VoxFormerConfig,
    parameter_table,
    upsample_to_benchmark,
)

torch.set_num_threads(1)

# KITTI odometry sequence 00 (DESIGN.md §3)
P2_SEQ00 = np.array(
    [[718.856, 0, 607.1928, 45.38225], [0, 718.856, 185.2157, -0.1130887], [0, 0, 1, 0.003779761]]
)
TR_SEQ00 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0, 0, 0, 1],
    ]
)
SCALE = 0.25  # test images are the 370 x 1220 crop at a quarter size, with P2 scaled to match
IMAGE_HW = (92, 305)


def inputs(config, B=1, seed=0):
    """Data-like tensors: random images, seq-00 calibration at quarter size, and poses of a car
    driving 0.5 m per frame straight ahead (camera-0 z), current frame 15."""
    g = torch.Generator().manual_seed(seed)
    T = config.n_frames
    images = torch.randint(0, 256, (B, T, *IMAGE_HW, 3), dtype=torch.uint8, generator=g)
    P2 = np.diag([SCALE, SCALE, 1.0]) @ P2_SEQ00
    poses = np.tile(np.eye(4), (20, 1, 1))
    poses[:, 2, 3] = 0.5 * np.arange(20)
    current = 15
    offsets = config.frame_offsets
    lidar_to_frame = np.stack([geometry.relative_transform(poses, TR_SEQ00, current, current + o) for o in offsets])
    return (
        images,
        torch.as_tensor(P2).expand(B, 3, 4),
        torch.as_tensor(TR_SEQ00).expand(B, 4, 4),
        torch.as_tensor(lidar_to_frame).expand(B, T, 4, 4),
    )


def cam(P2, Tr, lidar_to_frame):
    """The `geometry.Camera` of `inputs`' matrices."""
    return Camera(P2, Tr, lidar_to_frame, IMAGE_HW)


def random_m_out(B, fractions, shape=(128, 128, 16), seed=0):
    """Stage-1-like occupancy (B, 128, 128, 16): sample b occupied with probability fractions[b]."""
    g = torch.Generator().manual_seed(seed)
    return torch.stack([torch.rand(shape, generator=g) < f for f in fractions[:B]])


@pytest.fixture(scope="module")
def paper_s():
    """The paper-size VoxFormer-S, for counting only: never run forward in the tests."""
    return VoxFormer(VoxFormerConfig.paper())


@pytest.fixture(scope="module")
def tiny_s():
    torch.manual_seed(0)
    return VoxFormer(VoxFormerConfig.tiny()).eval()


@pytest.fixture(scope="module")
def tiny_t():
    torch.manual_seed(0)
    return VoxFormer(VoxFormerConfig.tiny(temporal=True)).eval()


# ----------------------------------------------------------------------------------------
# Configs


def test_presets():
    paper, tiny = VoxFormerConfig.paper(), VoxFormerConfig.tiny()
    assert (paper.query_grid, paper.queries.voxel_size, paper.d, paper.backbone.out_channels) == ((128, 128, 16), 0.4, 128, 128)
    assert (paper.n_cross, paper.n_self, paper.heads, paper.points, paper.ffn_dim) == (3, 2, 8, 8, 256)
    assert paper.output_shape == (256, 256, 32) and paper.n_classes == 20 and paper.backbone.depth == 50
    assert paper.frame_offsets == OFFSETS_S and paper.n_frames == 1
    assert VoxFormerConfig.paper(temporal=True).frame_offsets == OFFSETS_T == (0, -12, -9, -6, -3)
    assert (tiny.query_grid, tiny.queries.voxel_size, tiny.d, tiny.backbone.out_channels) == ((64, 64, 8), 0.8, 32, 32)
    assert tiny.output_shape == (128, 128, 16) and VoxFormerConfig.tiny(temporal=True).n_frames == 5
    small = VoxFormerConfig.small()
    assert (small.query_grid, small.queries.voxel_size, small.output_shape) == ((128, 128, 16), 0.4, (128, 128, 16))
    assert {**small.__dict__, "query_grid": None, "attention_core": None} == \
        {**tiny.__dict__, "query_grid": None, "attention_core": None}  # tiny's widths
    # the notebooks' tiny model runs the readable core, the trained presets the fast one
    assert (tiny.attention_core, small.attention_core, paper.attention_core) == ("reference", "fast", "fast")
    assert VoxFormerConfig.lite0().attention_core == VoxFormerConfig().attention_core == "fast"
    assert VoxFormerConfig.small(temporal=True).frame_offsets == OFFSETS_T
    tuned, lite0 = VoxFormerConfig.lite0_finetune(temporal=True), VoxFormerConfig.lite0(temporal=True)
    assert replace(tuned, backbone=lite0.backbone) == lite0 and (tuned.backbone.frozen_stages, lite0.backbone.frozen_stages) == (4, 5)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"d": 64}, "share d"),
        ({"query_grid": (64, 32, 8)}, "query_grid: .*not proportioned"),
        ({"output_shape": (100, 256, 32)}, "divide"),
        ({"frame_offsets": (-3, 0)}, "start with 0"),
        ({"proposals": "sparse"}, "proposals must be one of"),
        ({"n_self": -1}, "n_self must be an int >= 0"),
        ({"attention_core": "cuda"},
         r"VoxFormerConfig: attention_core must be one of \('reference', 'fast', 'compiled'\), got 'cuda'"),
    ],
)
def test_inconsistent_config_is_refused(overrides, message):
    with pytest.raises(ValueError, match=message):
        VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, **overrides}))


def test_the_configured_attention_core_runs_in_every_layer(graph_nodes):
    # The same weights with the readable and the fast core: the layers hold the config's core,
    # its autograd node is in the graph, and the logits agree up to float32 rounding.
    images, P2, Tr, l2f = inputs(VoxFormerConfig.tiny(), B=1)
    m_out = random_m_out(1, [0.02])
    node = {"reference": "GridSampler3DBackward0", "fast": "_DeformableAttentionCoreBackward"}
    logits = {}
    for core in ("reference", "fast"):
        torch.manual_seed(0)
        model = VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "attention_core": core})).eval()
        assert {layer.attn.core for layer in [*model.cross_layers, *model.self_layers]} == {core}
        logits[core] = model(images, cam(P2, Tr, l2f), m_out)
        nodes = graph_nodes(logits[core])
        assert {name for name in node.values() if name in nodes} == {node[core]}
        assert core != "reference" or "GridSampler2DBackward0" in nodes  # the cross-attention's bilinear sampling
    torch.testing.assert_close(logits["fast"], logits["reference"], rtol=1e-4, atol=1e-4)


def test_voxel_centres_of_the_query_grid(tiny_s, paper_s):
    # the volume starts at (0, -25.6, -2.0) m; paper voxels are 0.4 m, tiny ones 0.8 m
    torch.testing.assert_close(paper_s.voxel_centres[[0, -1]], torch.tensor([[0.2, -25.4, -1.8], [51.0, 25.4, 4.2]]))
    c = tiny_s.voxel_centres
    assert c.shape == (64 * 64 * 8, 3)
    torch.testing.assert_close(c[[0, -1]], torch.tensor([[0.4, -25.2, -1.6], [50.8, 25.2, 4.0]]))
    torch.testing.assert_close(c[1] - c[0], torch.tensor([0.0, 0.0, 0.8]))  # x-major: z fastest


# ----------------------------------------------------------------------------------------
# Proposals


def test_m_out_is_max_pooled_to_the_query_grid(tiny_s):
    m_out = torch.zeros(2, 128, 128, 16, dtype=torch.bool)
    m_out[0, 5, 7, 3] = True  # in query (2, 3, 1)
    m_out[0, 4, 6, 2] = True  # the same 2 x 2 x 2 block: still one query
    m_out[1, 127, 0, 15] = True  # query (63, 0, 7)
    p = tiny_s.propose(m_out)
    assert p.count.tolist() == [1, 1]
    assert p.index[:, 0].tolist() == [2 * 64 * 8 + 3 * 8 + 1, 63 * 64 * 8 + 7]
    # m_out already on the query grid is used as it is
    on_grid = torch.zeros(2, 64, 64, 8, dtype=torch.bool)
    on_grid[0, 2, 3, 1] = on_grid[1, 63, 0, 7] = True
    assert tiny_s.propose(on_grid).index.tolist() == p.index.tolist()


@pytest.mark.parametrize("shape", [(64, 64, 4), (96, 128, 16), (32, 32, 4)])
def test_m_out_not_a_multiple_of_the_query_grid_is_refused(tiny_s, shape):
    with pytest.raises(ValueError, match="multiples of the query grid"):
        tiny_s.propose(torch.zeros(1, *shape, dtype=torch.bool))


# ----------------------------------------------------------------------------------------
# Forward


@pytest.mark.parametrize("temporal", [False, True])
def test_forward_shapes(tiny_s, tiny_t, temporal):
    model = tiny_t if temporal else tiny_s
    images, P2, Tr, l2f = inputs(model.config, B=1)
    assert images.shape[1] == (5 if temporal else 1)
    logits = model(images, cam(P2, Tr, l2f), random_m_out(1, [0.02]))
    assert logits.shape == (1, 20, 128, 128, 16) and torch.isfinite(logits).all()


def test_temporal_model_reads_the_earlier_frames(tiny_t):
    images, P2, Tr, l2f = inputs(tiny_t.config, B=1)
    m_out = random_m_out(1, [0.02])
    before = tiny_t(images, cam(P2, Tr, l2f), m_out)
    changed = images.clone()
    changed[:, 2] = 255 - changed[:, 2]  # frame offset -9
    assert not torch.allclose(before, tiny_t(changed, cam(P2, Tr, l2f), m_out))


def test_batch_with_different_proposal_counts_matches_single_samples(tiny_s):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=2)
    m_out = random_m_out(2, [0.01, 0.04])
    p = tiny_s.propose(m_out)
    assert p.count[0] < p.count[1] and not p.mask[0].all()  # sample 0 is padded
    batched = tiny_s(images, cam(P2, Tr, l2f), m_out)
    for b in range(2):
        alone = tiny_s(images[b : b + 1], cam(P2[b : b + 1], Tr[b : b + 1], l2f[b : b + 1]), m_out[b : b + 1])
        torch.testing.assert_close(batched[b : b + 1], alone, atol=1e-5, rtol=1e-5)


def test_zero_proposals_are_all_mask_tokens(tiny_s):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=2)
    empty = torch.zeros(2, 128, 128, 16, dtype=torch.bool)
    logits = tiny_s(images, cam(P2, Tr, l2f), empty)
    assert logits.shape == (2, 20, 128, 128, 16) and torch.isfinite(logits).all()
    # nothing attends to the images, so the output depends on nothing but the parameters
    torch.testing.assert_close(logits[0], logits[1])
    torch.testing.assert_close(logits, tiny_s(torch.zeros_like(images), cam(P2, Tr, l2f), empty))


@pytest.mark.parametrize("ijk, seen", [((20, 32, 2), True), ((0, 0, 2), False)])
def test_only_proposals_in_view_read_the_image(tiny_s, ijk, seen):
    # (20, 32, 2): centre (16.4, 0.4, 0.0) m, straight ahead of the camera;
    # (0, 0, 2): centre (0.4, -25.2, 0.0) m, beside the car, outside the camera's view
    images, P2, Tr, l2f = inputs(tiny_s.config, B=1)
    m_out = torch.zeros(1, 64, 64, 8, dtype=torch.bool)
    m_out[(0, *ijk)] = True
    before = tiny_s(images, cam(P2, Tr, l2f), m_out)
    after = tiny_s(255 - images, cam(P2, Tr, l2f), m_out)
    assert torch.allclose(before, after) != seen


def test_predict_with_attention_samples_on_the_ring_around_the_projected_centre(tiny_s):
    """At initialisation the first cross-attention layer samples point i of head h at
    (i + 1) feature-map pixels from the reference point P(p, t), in direction 2πh/M, with
    uniform weights; the reference is the voxel centre through P2 · Tr (float64 here)."""
    images, P2, Tr, l2f = inputs(tiny_s.config, B=1)
    m_out = torch.zeros(1, 64, 64, 8, dtype=torch.bool)
    m_out[0, 20, 32, 2] = m_out[0, 0, 0, 2] = True  # ahead of the camera; beside the car, unseen
    labels, out = tiny_s.predict_with_attention(images, cam(P2, Tr, l2f), m_out)
    assert torch.equal(labels, tiny_s.predict(images, cam(P2, Tr, l2f), m_out))  # the same forward pass
    c = tiny_s.config
    assert out["pixels"].shape == (1, 1, 2, c.heads, c.points, 2) and out["hit"].tolist() == [[[False, True]]]
    assert out["weights"].shape == (1, 1, 2, c.heads, c.points)
    centre = out["centres"][0, 1].double()  # index order: (0, 0, 2) first, then (20, 32, 2)
    assert torch.allclose(centre, torch.tensor([16.4, 0.4, 0.0], dtype=torch.float64), atol=1e-5)
    pixel = P2[0].double() @ Tr[0].double() @ torch.cat([centre, torch.ones(1, dtype=torch.float64)])
    reference = pixel[:2] / pixel[2]  # (u, v) pixels
    H, W = IMAGE_HW
    Hf, Wf = -(-H // 16), -(-W // 16)  # the stride-16 feature map
    for h in range(c.heads):
        angle = 2 * np.pi * h / c.heads
        for i in range(c.points):
            expected = reference + (i + 1) * torch.tensor([np.cos(angle) * W / Wf, np.sin(angle) * H / Hf])
            assert torch.allclose(out["pixels"][0, 0, 1, h, i].double(), expected, atol=1e-3)
    assert torch.allclose(out["weights"], torch.full_like(out["weights"], 1 / c.points))


def test_dense_proposals(tiny_s):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=1)
    dense = queries.propose(torch.zeros(1, 64, 64, 8), "dense")
    assert dense.count.item() == 64 * 64 * 8
    logits = tiny_s(images, cam(P2, Tr, l2f), dense)
    assert logits.shape == (1, 20, 128, 128, 16) and torch.isfinite(logits).all()


def test_configured_dense_and_random_proposals(tiny_s):
    m_out = random_m_out(2, [0.01, 0.03])  # 128 x 128 x 16, pooled to 64 x 64 x 8
    occupied = geometry.downsample_occupancy(m_out, (2, 2, 2)).reshape(2, -1).sum(1)  # (2,) Eq. 2's counts
    dense = VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "proposals": "dense"})).eval()
    assert dense.propose(m_out).count.tolist() == [64 * 64 * 8] * 2
    random = VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "proposals": "random"})).eval()
    drawn = random.propose(m_out)
    assert drawn.count.tolist() == occupied.tolist()  # as many as M_out proposes, sample by sample
    assert torch.equal(drawn.index, random.propose(m_out).index)  # evaluation draws the same voxels every time
    eq2 = tiny_s.propose(m_out)
    overlap = np.intersect1d(drawn.index[0, : drawn.count[0]], eq2.index[0, : eq2.count[0]]).size
    assert overlap < 0.5 * int(occupied[0])  # not M_out's voxels: a uniform draw meets ~10 % of them
    random.train()
    torch.manual_seed(3)
    a = random.propose(m_out).index
    assert not torch.equal(a, random.propose(m_out).index)  # training draws anew from torch's stream
    torch.manual_seed(3)
    assert torch.equal(a, random.propose(m_out).index)


def test_without_cross_attention_the_images_are_never_read():
    torch.manual_seed(0)
    model = VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_cross": 0})).eval()
    images, P2, Tr, l2f = inputs(model.config, B=1)
    m_out = random_m_out(1, [0.02])
    out = model(images, cam(P2, Tr, l2f), m_out)
    torch.testing.assert_close(model(torch.zeros_like(images), cam(P2, Tr, l2f), m_out), out, atol=0, rtol=0)
    with pytest.raises(ValueError, match="no cross-attention layer"):
        model.predict_with_attention(images, cam(P2, Tr, l2f), m_out)
    no_self = VoxFormer(VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_self": 0})).eval()
    assert len(no_self.self_layers) == 0 and no_self(images, cam(P2, Tr, l2f), m_out).shape == (1, 20, 128, 128, 16)


def test_eval_mode_is_deterministic(tiny_s):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=1)
    m_out = random_m_out(1, [0.02])
    torch.testing.assert_close(tiny_s(images, cam(P2, Tr, l2f), m_out), tiny_s(images, cam(P2, Tr, l2f), m_out), atol=0, rtol=0)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda a: {**a, "images": a["images"].float()}, "uint8"),
        (lambda a: {**a, "images": a["images"][:, :, :, :, :2]}, "uint8"),
        (lambda a: {**a, "P2": a["P2"][:, :, :3]}, "P2"),
        (lambda a: {**a, "lidar_to_frame": a["lidar_to_frame"].expand(1, 5, 4, 4)}, "T=1 frames"),
        (lambda a: {**a, "m_out": a["m_out"].expand(2, -1, -1, -1)}, "samples"),
    ],
)
def test_bad_inputs_are_refused(tiny_s, change, message):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=1)
    args = change({"images": images, "P2": P2, "Tr": Tr, "lidar_to_frame": l2f, "m_out": random_m_out(1, [0.02])})
    with pytest.raises(ValueError, match=message):
        tiny_s(args["images"], cam(args["P2"], args["Tr"], args["lidar_to_frame"]), args["m_out"])


# ----------------------------------------------------------------------------------------
# Benchmark grid


def test_upsample_to_benchmark_by_hand():
    coarse = torch.arange(128 * 128 * 16).view(1, 128, 128, 16)
    fine = upsample_to_benchmark(coarse)
    assert fine.shape == (1, 256, 256, 32) and fine.dtype == coarse.dtype
    # fine voxel (i, j, k) lies in coarse voxel (i // 2, j // 2, k // 2)
    for i, j, k in [(0, 0, 0), (1, 1, 1), (2, 3, 5), (255, 128, 31)]:
        assert fine[0, i, j, k] == coarse[0, i // 2, j // 2, k // 2]
    logits = torch.randn(1, 3, 64, 64, 8)
    assert upsample_to_benchmark(logits).shape == (1, 3, 256, 256, 32)
    assert upsample_to_benchmark(fine) is fine
    with pytest.raises(ValueError, match="divide"):
        upsample_to_benchmark(torch.zeros(1, 100, 128, 16))


def test_predict_gives_benchmark_labels(tiny_s):
    images, P2, Tr, l2f = inputs(tiny_s.config, B=2)
    m_out = random_m_out(2, [0.01, 0.03])
    labels = tiny_s.predict(images, cam(P2, Tr, l2f), m_out)
    assert labels.shape == (2, 256, 256, 32) and labels.dtype == torch.int64
    assert 0 <= labels.min() and labels.max() <= 19
    torch.testing.assert_close(labels[:, ::2, ::2, ::2], tiny_s(images, cam(P2, Tr, l2f), m_out).argmax(1))


# ----------------------------------------------------------------------------------------
# Training


def test_gradients_reach_proposed_queries_mask_token_and_backbone():
    torch.manual_seed(0)
    model = VoxFormer(VoxFormerConfig.tiny()).train()
    images, P2, Tr, l2f = inputs(model.config, B=2)
    m_out = random_m_out(2, [0.01, 0.02])
    target = torch.randint(0, 20, (2, 128, 128, 16))
    F.cross_entropy(model(images, cam(P2, Tr, l2f), m_out), target).backward()
    proposed = torch.zeros(64 * 64 * 8, dtype=torch.bool)
    p = model.propose(m_out)
    proposed[p.index[p.mask]] = True
    row_grad = model.queries.table.grad.abs().sum(1)  # (Nq,)
    assert (row_grad[proposed] > 0).all()  # every proposed query learns
    assert (row_grad[~proposed] == 0).all()  # the others are never read
    assert model.queries.mask_token.grad.abs().sum() > 0
    # the positional embedding only steers offsets and attention weights, whose layers start
    # at weight 0 (ring and sphere offsets, uniform weights): no gradient before the first step
    assert all((e.grad == 0).all() for e in (model.queries.pos_x, model.queries.pos_y, model.queries.pos_z))
    assert model.backbone.resnet.conv1.weight.grad.abs().sum() > 0
    assert model.backbone.fpn.fpn_conv.weight.grad.abs().sum() > 0


def test_a_few_steps_overfit_one_sample():
    torch.manual_seed(0)
    model = VoxFormer(VoxFormerConfig.tiny()).train()
    images, P2, Tr, l2f = inputs(model.config, B=1)
    m_out = random_m_out(1, [0.02])
    g = torch.Generator().manual_seed(1)
    target = torch.randint(0, 20, (1, 128, 128, 16), generator=g)
    target[torch.rand(target.shape, generator=g) < 0.2] = 255
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(4):
        loss = F.cross_entropy(model(images, cam(P2, Tr, l2f), m_out), target, ignore_index=255)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.01, losses
    # after the first step the positional embedding steers the sampling too
    assert all(e.grad.abs().sum() > 0 for e in (model.queries.pos_x, model.queries.pos_y, model.queries.pos_z))


# ----------------------------------------------------------------------------------------
# Parameters


def test_layer4_constant_is_resnet50_layer4():
    # layer4 as torchvision builds it: 3 bottlenecks of 512 planes from 1024 channels, stride 2
    down = torch.nn.Sequential(conv1x1(1024, 2048, 2), torch.nn.BatchNorm2d(2048))
    layer4 = torch.nn.Sequential(
        Bottleneck(1024, 512, 2, down), Bottleneck(2048, 512, 1, None), Bottleneck(2048, 512, 1, None)
    )
    assert sum(p.numel() for p in layer4.parameters()) == RESNET50_LAYER4_PARAMETERS


def test_paper_parameter_count(paper_s):
    """Every part counted by hand from the paper's sizes (d = 128, 8 heads x 8 points, FFN 256, 3 + 2 layers), and
    with the unused layer4 the paper's 57.90 M (Table 7) to the 0.2 % that model.py's docstring states."""
    d, heads, points, ffn = 128, 8, 8, 256
    linear = lambda i, o: i * o + o  # noqa: E731  weights and bias
    attention = lambda dims: linear(d, heads * points * dims) + linear(d, heads * points) + 2 * linear(d, d)  # noqa: E731
    layer = lambda dims: attention(dims) + linear(d, ffn) + linear(ffn, d) + 2 * 2 * d  # noqa: E731  + 2 LayerNorms
    by_hand = {
        "backbone (ResNet to layer3)": 25_557_032 - RESNET50_LAYER4_PARAMETERS - linear(2048, 1000),  # torchvision's total
        "FPN": linear(1024, d) + 9 * d * d + d,
        "query table Q": 128 * 128 * 16 * d,
        "positional embedding + mask token": (128 + 128 + 16 + 1) * d,
        "cross-attention layers": 3 * layer(2),
        "self-attention layers": 2 * layer(3),
        "output head": 2 * d + linear(d, 20),
    }
    table = parameter_table(paper_s)
    assert {k: v for k, v in table.items() if k != "total"} == by_hand
    assert table["total"] == sum(p.numel() for p in paper_s.parameters()) == 43_051_924
    assert abs(table["total"] + RESNET50_LAYER4_PARAMETERS - 57.90e6) < 0.0025 * 57.90e6  # 58,016,660: 0.20 % above
