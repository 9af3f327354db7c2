"""voxformer_edu.probes: cell and block labels, the linear probe, its scores, and the features
of every stage of a VoxFormer (one forward pass with hooks)."""

import math

import numpy as np
import pytest
import torch

from voxformer_edu import kitti, probes, queries
from voxformer_edu.geometry import Camera
from voxformer_edu.grid import BENCHMARK_GRID, VoxelGrid
from voxformer_edu.model import VoxFormer, VoxFormerConfig

torch.set_num_threads(1)

# A pinhole camera 2 at the LiDAR's origin, looking along LiDAR x: camera x = -LiDAR y,
# camera y = -LiDAR z, camera z = LiDAR x; f = 20 px, principal point (u, v) = (20, 8).
P2_TOY = np.array([[20.0, 0, 20, 0], [0, 20, 8, 0], [0, 0, 1, 0]])
TR_TOY = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
IMAGE_TOY = (32, 48)  # 2 x 3 cells of 16 px
# voxel (i, j, k) of 1 m has its centre at (1 + i, j - 1, k - 1): (i, 1, 1) lies on the optical axis, i + 1 m deep
GRID_TOY = VoxelGrid((4, 3, 3), 1.0, (0.5, -1.5, -1.5))


# ----------------------------------------------------------------------------------------
# cell_labels


def test_cell_labels_by_hand():
    target = np.zeros(GRID_TOY.shape, np.uint8)
    target[0, 1, 1] = 255  # nearest on the axis (u, v) = (20, 8) -> cell (0, 1), but ignored
    target[1, 1, 1] = 13  # building, 2 m deep, same pixel
    target[3, 1, 1] = 9  # road, 4 m deep, same pixel: the building is nearer and wins
    target[1, 2, 1] = 15  # vegetation at (2, 1, 0) m: u = 20 - 20 / 2 = 10 -> cell (0, 0)
    target[0, 0, 1] = 255  # ignored at (1, -1, 0) m: u = 40 -> cell (0, 2), alone there: stays 255
    labels = probes.cell_labels(target, GRID_TOY, (P2_TOY, TR_TOY), IMAGE_TOY)
    assert labels.dtype == np.uint8 and labels.shape == (2, 3)
    np.testing.assert_array_equal(labels, [[15, 13, 255], [255, 255, 255]])
    # the same camera as a Camera (B = 1) and as a calib dict
    camera = Camera.from_calib({"P2": P2_TOY, "Tr": TR_TOY}, IMAGE_TOY)
    np.testing.assert_array_equal(probes.cell_labels(target, GRID_TOY, camera, IMAGE_TOY), labels)
    np.testing.assert_array_equal(probes.cell_labels(target, GRID_TOY, {"P2": P2_TOY, "Tr": TR_TOY}, IMAGE_TOY), labels)


def test_cell_labels_of_an_empty_target_are_all_ignored(calib):
    labels = probes.cell_labels(np.zeros(BENCHMARK_GRID.shape, np.uint8), BENCHMARK_GRID, calib)
    assert labels.shape == (24, 77) == (math.ceil(370 / 16), math.ceil(1220 / 16))
    assert (labels == 255).all()


def _cell_labels_naive(target, grid, P2, Tr, image_hw, stride):
    """One voxel at a time, in float64: the nearest labelled voxel per cell."""
    H, W = image_hw
    Hf, Wf = math.ceil(H / stride), math.ceil(W / stride)
    best = np.full((Hf, Wf), np.inf)
    labels = np.full((Hf, Wf), 255, np.uint8)
    M = P2 @ Tr
    for (i, j, k), c in np.ndenumerate(target):
        if c in (0, 255):
            continue
        centre = np.array(grid.origin) + (np.array([i, j, k]) + 0.5) * grid.voxel_size
        x, y, z = M[:, :3] @ centre + M[:, 3]
        if z <= 0:
            continue
        u, v = x / z, y / z
        if not (-0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5):
            continue
        r, q = int(np.floor(v + 0.5)) // stride, int(np.floor(u + 0.5)) // stride
        if z < best[r, q]:
            best[r, q], labels[r, q] = z, c
    return labels


@pytest.mark.parametrize("stride", [4, 16])
def test_cell_labels_match_a_loop_over_voxels(calib, stride):
    grid = VoxelGrid((16, 16, 4), 1.6, BENCHMARK_GRID.origin)  # the benchmark volume in 1.6 m voxels
    rng = np.random.default_rng(0)
    target = rng.choice([0, 0, 0, 255, 1, 9, 13, 15, 18], size=grid.shape).astype(np.uint8)
    image_hw, P2 = (92, 305), np.diag([0.25, 0.25, 1.0]) @ calib["P2"]  # the crop at a quarter size
    expected = _cell_labels_naive(target, grid, P2, calib["Tr"], image_hw, stride)
    labels = probes.cell_labels(target, grid, (P2, calib["Tr"]), image_hw, stride)
    assert (expected != 255).sum() > 10  # the check sees labelled cells
    np.testing.assert_array_equal(labels, expected)


# ----------------------------------------------------------------------------------------
# block_labels


def test_block_labels_follow_the_release_rule():
    rng = np.random.default_rng(0)
    target = rng.choice([0, 0, 0, 0, 255, 9, 13], size=(16, 16, 8)).astype(np.uint8)
    coarse = kitti.downsample_target(target)  # (8, 8, 4)
    np.testing.assert_array_equal(probes.block_labels(target, (8, 8, 4)), coarse.reshape(-1))
    np.testing.assert_array_equal(probes.block_labels(coarse, (8, 8, 4)), coarse.reshape(-1))  # factor 1: as it is
    index = torch.tensor([0, 5, 255])
    np.testing.assert_array_equal(probes.block_labels(target, (8, 8, 4), index), coarse.reshape(-1)[[0, 5, 255]])
    by_4 = kitti.downsample_target(target, 4).reshape(-1)
    np.testing.assert_array_equal(probes.block_labels(target, (4, 4, 2)), by_4)
    with pytest.raises(ValueError, match="not one multiple"):
        probes.block_labels(target, (8, 4, 4))


# ----------------------------------------------------------------------------------------
# The probe and its scores


def test_probe_fits_separable_classes_and_never_predicts_absent_ones():
    rng = np.random.default_rng(0)
    centres = {1: (0.0, 0.0, 0.0), 9: (4.0, 0.0, 1.0), 13: (0.0, 4.0, -1.0)}  # classes far apart in 3D
    x = np.concatenate([rng.normal(c, 0.5, size=(200, 3)) for c in centres.values()]).astype(np.float32)
    y = np.repeat(list(centres), 200)
    probe = probes.LinearProbe().fit(x, y)
    assert (probe.predict(x) == y).all()  # 100 %
    anywhere = rng.normal(0, 10, size=(1000, 3))
    assert set(probe.predict(anywhere)) <= set(centres)  # only classes seen in training
    assert torch.isinf(probe.logits(x[:2])[:, 0]).all()


def test_class_weights_recall_a_rare_class():
    # a frequent class spread around 0 and a rare one (1 %) near 1.5 on the first axis
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(0, 1, size=(2000, 2)), rng.normal((1.5, 0), (0.3, 1), size=(20, 2))])
    y = np.r_[np.full(2000, 9), np.full(20, 18)]
    weighted = probes.probe_scores(probes.LinearProbe().fit(x, y).predict(x), y)
    plain = probes.probe_scores(probes.LinearProbe(class_weighted=False).fit(x, y).predict(x), y)
    assert plain["recall"][18] <= 0.1 and plain["recall"][9] > 0.99  # unweighted: the rare class is missed
    assert weighted["recall"][18] >= 0.8 and weighted["mean_recall"] > plain["mean_recall"] + 0.2


def test_probe_is_reproducible_and_leaves_the_thread_count():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(300, 4)), rng.integers(1, 4, size=300)
    threads = torch.get_num_threads()
    a, b = probes.LinearProbe().fit(x, y), probes.LinearProbe().fit(x, y)
    assert torch.equal(a.weight, b.weight) and torch.get_num_threads() == threads


def test_probe_scores_by_hand():
    labels = np.array([1, 1, 1, 1, 9, 9, 255, 13])
    predicted = np.array([1, 1, 9, 1, 9, 1, 1, 1])
    s = probes.probe_scores(predicted, labels)
    assert s["n"] == 7 and s["count"][[1, 9, 13]].tolist() == [4, 2, 1] and s["count"].sum() == 7
    assert s["accuracy"] == pytest.approx(4 / 7)  # 3 of class 1, 1 of class 9; the 255 is left out
    assert s["recall"][1] == 0.75 and s["recall"][9] == 0.5 and s["recall"][13] == 0.0
    assert np.isnan(s["recall"][0]) and np.isnan(s["recall"][19])
    assert s["predicted"][[1, 9]].tolist() == [5, 2] and s["predicted"].sum() == 7
    assert s["mean_recall"] == pytest.approx((0.75 + 0.5 + 0.0) / 3)  # over the classes present


# ----------------------------------------------------------------------------------------
# pipeline_features

SCALE = 0.25  # quarter-size images (the crop 370 x 1220 -> 92 x 305), P2 scaled to match
IMAGE_HW = (92, 305)


def _inputs(config, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (1, config.n_frames, *IMAGE_HW, 3), dtype=torch.uint8, generator=g)
    calib = kitti.sequence_00_calibration()
    P2 = torch.as_tensor(np.diag([SCALE, SCALE, 1.0]) @ calib["P2"])[None]
    camera = Camera(P2, torch.as_tensor(calib["Tr"])[None], torch.eye(4, dtype=torch.float64)[None, None], IMAGE_HW)
    m_out = torch.rand((1, 128, 128, 16), generator=g) < 0.01
    return images, camera, m_out


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return VoxFormer(VoxFormerConfig.tiny())


def test_pipeline_features_shapes_and_consistency(tiny):
    c = tiny.config
    images, camera, m_out = _inputs(c)
    tiny.train()  # pipeline_features runs in eval mode and gives the mode back
    out = probes.pipeline_features(tiny, images, camera, m_out)
    assert tiny.training and not tiny.backbone.fpn._forward_hooks and not tiny.queries._forward_pre_hooks
    tiny.eval()
    proposals = tiny.propose(m_out)
    Np, Nq = int(proposals.count[0]), math.prod(c.query_grid)
    assert Np > 0
    assert out["trunk"].shape == (1, 64, 6, 20) and out["image"].shape == (1, c.d, 6, 20)
    assert out["queries_in"].shape == out["queries_out"].shape == (Np, c.d)
    assert out["voxels"].shape == (Nq, c.d) and out["logits"].shape == (math.prod(c.output_shape), c.n_classes)
    assert torch.equal(out["index"], proposals.index[0])
    with torch.no_grad():
        logits = tiny(images, camera, m_out)  # (1, 20, 128, 128, 16)
        # the logits are the model's output, x-major per voxel
        torch.testing.assert_close(out["logits"], logits[0].flatten(1).T)
        # F^2D is the backbone's, and its trunk the FPN's input: the convolutions run again in another
        # call, whose float32 rounding may differ by a few 1e-5 with the buffers' alignment on some CPUs
        conv = {"rtol": 1e-4, "atol": 1e-4}
        torch.testing.assert_close(out["image"], probes.image_features(tiny, images[0])["image"], **conv)
        torch.testing.assert_close(out["image"], tiny.backbone.fpn(out["trunk"]), **conv)
        # queries_in: the table rows plus the positional embedding; queries_out: the cross-attention layer on them
        x, pos = tiny.queries(proposals)  # (1, Np, d) each
        torch.testing.assert_close(out["queries_in"], (x + pos)[0])
        centres = tiny.voxel_centres[proposals.index]
        refined = tiny.cross_layers[0](x, pos, centres, out["image"][None], camera.to(dtype=torch.float32),
                                       proposals.mask)
        torch.testing.assert_close(out["queries_out"], refined[0])
        # the voxels are what the output head reads
        torch.testing.assert_close(out["logits"], tiny.head(out["voxels"][None], c.query_grid)[0].flatten(1).T)


@pytest.mark.parametrize("n_cross, n_self, missing", [(0, 1, {"trunk", "image", "queries_out"}), (1, 0, {"voxels"})])
def test_pipeline_features_without_a_kind_of_layer(n_cross, n_self, missing):
    torch.manual_seed(0)
    config = VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_cross": n_cross, "n_self": n_self})
    model = VoxFormer(config).eval()
    images, camera, m_out = _inputs(config)
    out = probes.pipeline_features(model, images, camera, m_out)
    assert set(out) == {"trunk", "image", "queries_in", "queries_out", "voxels", "logits", "index"} - missing
    with torch.no_grad():
        torch.testing.assert_close(out["logits"], model(images, camera, m_out)[0].flatten(1).T)


def test_pipeline_features_takes_proposals_and_refuses_batches(tiny):
    images, camera, m_out = _inputs(tiny.config)
    proposals = queries.propose(torch.zeros(1, 64, 64, 8), "dense")
    out = probes.pipeline_features(tiny, images, camera, proposals)
    assert out["queries_in"].shape == (64 * 64 * 8, 32) and torch.equal(out["index"], torch.arange(64 * 64 * 8))
    with pytest.raises(ValueError, match="one sample at a time"):
        probes.pipeline_features(tiny, images.expand(2, -1, -1, -1, -1), camera, m_out)
