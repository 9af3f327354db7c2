"""Stereo depth and depth errors."""

import numpy as np
import pytest

from voxformer_edu import depth


def test_focal_baseline_of_sequence_00(calib):
    # f (t2x - t3x) with t = K^-1 P[:, 3]: t_x = (P[0, 3] - c_u P[2, 3]) / f
    P2, P3 = calib["P2"], calib["P3"]
    expected = (45.38225 - 607.1928 * 0.003779761) - (-337.2877 - 607.1928 * 0.004915215)
    assert depth.stereo_focal_baseline(P2, P3) == pytest.approx(expected, rel=1e-12)
    assert depth.stereo_focal_baseline(P2, P3) / 718.856 == pytest.approx(0.5333, abs=1e-4)
    with pytest.raises(ValueError, match="right of cam2"):
        depth.stereo_focal_baseline(P3, P2)


def test_fronto_parallel_plane_is_recovered():
    # A textured plane at constant depth: the right image is the left shifted by d pixels.
    rng = np.random.default_rng(0)
    d = 12
    texture = rng.integers(0, 256, (120, 400 + d), dtype=np.uint8)
    texture = np.repeat(np.repeat(texture[::2, ::2], 2, 0), 2, 1)[:120, : 400 + d]
    left = np.ascontiguousarray(texture[:, :-d])
    right = np.ascontiguousarray(texture[:, d:])  # texture column k: left u = k, right u = k - d
    cfg = depth.StereoConfig(num_disparities=32)
    disp = depth.stereo_disparity(left, right, cfg)
    inner = disp[10:-10, 40:-10]
    assert np.median(inner) == pytest.approx(d, abs=0.1)
    assert (np.abs(inner - d) < 0.5).mean() > 0.95
    z = depth.disparity_to_depth(disp, 382.67)
    assert np.median(z[10:-10, 40:-10]) == pytest.approx(382.67 / d, rel=0.01)


def test_disparity_to_depth_by_hand():
    disp = np.array([[0.0, 10.0, 2.0]], np.float32)
    np.testing.assert_allclose(depth.disparity_to_depth(disp, 400.0), [[0.0, 40.0, 200.0]])
    np.testing.assert_allclose(depth.disparity_to_depth(disp, 400.0, max_depth=80), [[0.0, 40.0, 0.0]])


def test_depth_errors_by_hand():
    true = np.array([[10.0, 20.0, 0.0, 40.0]])
    pred = np.array([[11.0, 20.0, 5.0, 0.0]])
    e = depth.depth_errors(pred, true)
    assert e["abs_rel"] == pytest.approx((0.1 + 0.0) / 2)
    assert e["rmse"] == pytest.approx(np.sqrt(0.5))
    assert e["delta1"] == 1.0
    assert e["coverage"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="differ in shape"):
        depth.depth_errors(pred, true[:, :3])


def test_error_by_distance_bins():
    true = np.array([2.0, 7.0, 8.0, 45.0, 70.0])
    pred = np.array([3.0, 7.5, 9.5, 40.0, 60.0])
    centres, mean_abs, count = depth.error_by_distance(pred, true, edges=(0, 5, 10, 50), statistic="mean")
    np.testing.assert_allclose(centres, [2.5, 7.5, 30.0])
    np.testing.assert_allclose(mean_abs, [1.0, 1.0, 5.0])
    assert count.tolist() == [1, 2, 1]  # 70 m lies beyond the last edge
    true = np.array([6.0, 7.0, 8.0, 20.0])
    pred = np.array([6.1, 7.5, 12.0, 0.0])  # no prediction at 20 m
    _, median_abs, count = depth.error_by_distance(pred, true, edges=(5, 10, 50))
    np.testing.assert_allclose(median_abs, [0.5, np.nan])
    assert count.tolist() == [3, 0]
    with pytest.raises(ValueError, match="statistic"):
        depth.error_by_distance(pred, true, statistic="max")


def test_stereo_rejects_mismatched_images():
    with pytest.raises(ValueError, match="same shape"):
        depth.stereo_disparity(np.zeros((10, 20), np.uint8), np.zeros((10, 21), np.uint8))
