"""Frames, Eq. 1 back-projection, voxelization and projection with the full P2."""

import numpy as np
import pytest
import torch

from voxformer_edu import geometry
from voxformer_edu.grid import BENCHMARK_GRID, QUERY_GRID


def test_project_known_point_by_hand(calib):
    # A point 10 m ahead of camera 0 on its optical axis, written in the LiDAR frame.
    P2, TR = calib["P2"], calib["Tr"]
    X_cam0 = np.array([0.0, 0.0, 10.0])
    X_velo = np.linalg.inv(TR) @ np.append(X_cam0, 1.0)
    uv, depth = geometry.project_to_image(X_velo[None, :3], P2, TR)
    # P2 @ [0, 0, 10, 1] = (607.1928*10 + 45.38225, 185.2157*10 - 0.1130887, 10 + 0.003779761)
    w = 10.003779761
    np.testing.assert_allclose(depth, [w], rtol=1e-12)
    np.testing.assert_allclose(uv[0], [(6071.928 + 45.38225) / w, (1852.157 - 0.1130887) / w], rtol=1e-12)
    # Dropping P2's 4th column (what the release does) moves it by about 4.5 px at 10 m.
    assert abs(uv[0, 0] - 607.1928) > 4.0


def test_split_projection_offset(calib):
    P2 = calib["P2"]
    K, t = geometry.split_projection(P2)
    np.testing.assert_allclose(K @ t, P2[:, 3], rtol=1e-12)
    assert 0.059 < t[0] < 0.061  # camera 2 sits about 6 cm from camera 0


def test_backproject_then_project_is_identity_on_valid_pixels(calib):
    P2, TR = calib["P2"], calib["Tr"]
    rng = np.random.default_rng(0)
    H, W = 37, 122
    depth = rng.uniform(2.0, 60.0, (H, W))
    depth[rng.random((H, W)) < 0.2] = 0.0  # no depth there
    depth[0, 0] = np.nan
    points = geometry.depth_to_lidar(depth, P2, TR)
    valid = np.isfinite(depth) & (depth > 0)
    assert points.shape == (valid.sum(), 3)
    uv, d = geometry.project_to_image(points, P2, TR)
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=1e-7)
    np.testing.assert_allclose(d, depth[valid], rtol=1e-9)


def test_eq1_by_hand(calib):
    P2 = calib["P2"]
    depth = np.zeros((200, 700))
    depth[185, 607] = 20.0  # near the principal point
    pts, valid = geometry.backproject_depth(depth, P2)
    assert valid.sum() == 1
    expected = [(607 - 607.1928) * 20 / 718.856, (185 - 185.2157) * 20 / 718.856, 20.0]
    np.testing.assert_allclose(pts[0], expected, rtol=1e-12)


def test_torch_and_numpy_agree(calib):
    P2, TR = calib["P2"], calib["Tr"]
    rng = np.random.default_rng(1)
    depth = rng.uniform(1, 50, (20, 30))
    pn = geometry.depth_to_lidar(depth, P2, TR)
    pt = geometry.depth_to_lidar(torch.from_numpy(depth), P2, TR)
    assert isinstance(pt, torch.Tensor)
    np.testing.assert_allclose(pt.numpy(), pn, rtol=1e-12)
    gn = geometry.voxelize(pn)
    gt = geometry.voxelize(pt)
    np.testing.assert_array_equal(gt.numpy(), gn)
    uvn, dn = geometry.project_to_image(pn, P2, TR)
    uvt, dt = geometry.project_to_image(pt, P2, TR)
    np.testing.assert_allclose(uvt.numpy(), uvn, rtol=1e-12, atol=1e-9)


def test_voxelize_by_hand():
    points = np.array(
        [
            [0.1, -25.5, -1.9],  # voxel (0, 0, 0)
            [0.15, -25.45, -1.85],  # same voxel
            [10.0, 0.0, 0.0],  # (50, 128, 10)
            [51.3, 0.0, 0.0],  # beyond 51.2 m: outside the volume
            [5.0, 0.0, -2.1],  # below the volume
        ]
    )
    idx, inside = geometry.points_to_voxels(points)
    assert inside.tolist() == [True, True, True, False, False]
    assert idx[2].tolist() == [50, 128, 10]
    grid = geometry.voxelize(points)
    assert grid.sum() == 2 and grid[0, 0, 0] and grid[50, 128, 10]


def test_image_hits_and_normalisation():
    uv = np.array([[0.0, 0.0], [1219.4, 369.4], [1219.6, 10], [-0.6, 10], [600, 200]])
    depth = np.array([1.0, 1.0, 1.0, 1.0, -1.0])
    assert geometry.image_hits(uv, depth, (370, 1220)).tolist() == [True, True, False, False, False]
    n = geometry.normalize_pixels(np.array([[0.0, 0.0], [1219.0, 369.0]]), (370, 1220))
    np.testing.assert_allclose(n, [[0.5 / 1220, 0.5 / 370], [1219.5 / 1220, 369.5 / 370]])


def test_poses_between_frames(calib):
    # camera 0 moves 2 m forward (its z) from frame 0 to frame 1
    TR = calib["Tr"]
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 2, 3] = 2.0
    L = geometry.lidar_poses(poses, TR)
    np.testing.assert_allclose(L[0], np.eye(4), atol=1e-12)
    # in the LiDAR frame that is about +2 m along x (forward)
    np.testing.assert_allclose(L[1][:3, 3], [2.0, 0.0, 0.0], atol=0.03)
    # a point 10 m ahead in frame 0 is about 8 m ahead in frame 1
    T = geometry.relative_transform(poses, TR, ref=0, tgt=1)
    p = geometry.transform_points(T, np.array([[10.0, 0.0, 0.0]]))
    np.testing.assert_allclose(p[0], [8.0, 0.0, 0.0], atol=0.03)
    np.testing.assert_allclose(geometry.relative_transform(poses, TR, 1, 0) @ T, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("grid", [BENCHMARK_GRID, QUERY_GRID, BENCHMARK_GRID.at_shape((64, 64, 8))])
def test_voxel_centres_voxelize_back(grid):
    c = grid.centres().reshape(-1, 3)
    assert geometry.voxelize(c, grid).all()
    assert geometry.voxelize(torch.as_tensor(c), grid).all()


def test_projection_is_batched_over_frames(calib):
    P2, TR = calib["P2"], calib["Tr"]
    rng = np.random.default_rng(4)
    points = rng.uniform([1, -20, -2], [50, 20, 4], (7, 3))
    Ts = np.stack([np.eye(4), np.eye(4)])
    Ts[1, :3, 3] = [1.0, 0.5, 0.0]
    Tr_batch = TR @ Ts  # (2, 4, 4): a different pose per frame
    uv, d = geometry.project_to_image(torch.from_numpy(points), torch.from_numpy(P2), torch.from_numpy(Tr_batch))
    assert uv.shape == (2, 7, 2) and d.shape == (2, 7)
    for t in range(2):
        uv_t, d_t = geometry.project_to_image(points, P2, Tr_batch[t])
        np.testing.assert_allclose(uv[t].numpy(), uv_t, rtol=1e-12)
        np.testing.assert_allclose(d[t].numpy(), d_t, rtol=1e-12)
    hits = geometry.image_hits(uv, d, (370, 1220))
    assert hits.shape == (2, 7)


def test_downsample_occupancy():
    m = torch.zeros(1, 4, 4, 2, dtype=torch.bool)
    m[0, 3, 0, 1] = True
    out = geometry.downsample_occupancy(m)
    assert out.shape == (1, 2, 2, 1) and out.sum() == 1 and out[0, 1, 0, 0]
    out = geometry.downsample_occupancy(m.to(torch.uint8), (4, 1, 2))  # any factor per axis, 0/1 input
    assert out.shape == (1, 1, 4, 1) and out[0, 0].tolist() == [[True], [False], [False], [False]]
