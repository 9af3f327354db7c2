"""Off-the-shelf depth (paper §3.3, "depth estimation"): stereo matching and depth errors.

The paper takes depth from a stereo network (MobileStereoNet). We use OpenCV's
semi-global matcher on the rectified pair (cam2 left, cam3 right): it needs no weights,
runs on a laptop, and fails where learned stereo fails too (sky, blank walls, mirrors,
far away), which is what stage 1 is there to correct. Depth from any other network is
read from one float32 `.npy` per frame with `kitti.read_depth`.

For a rectified pair, depth = f·B / disparity with f the focal length in pixels and B the
baseline in metres; both come from P2 and P3 (`stereo_focal_baseline`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from voxformer_edu.geometry import split_projection

__all__ = [
    "StereoConfig", "stereo_focal_baseline", "stereo_disparity", "disparity_to_depth", "stereo_depth",
    "depth_errors", "error_by_distance",
]


@dataclass
class StereoConfig:
    """Semi-global matching parameters (tuned on the synthetic sample)."""

    num_disparities: int = 192  # search range in pixels, a multiple of 16; 192 px ≈ 2 m depth
    block_size: int = 5  # matching window side in pixels (odd)
    p1_scale: int = 8  # P1 = p1_scale * channels * block_size^2: small disparity change penalty
    p2_scale: int = 32  # P2 = p2_scale * channels * block_size^2: large disparity jump penalty
    uniqueness_ratio: int = 10  # percent by which the best cost must beat the second best
    speckle_window: int = 100  # largest blob (pixels) of disparities treated as noise
    speckle_range: int = 2  # disparity variation (pixels) allowed inside a blob
    disp12_max_diff: int = 1  # left-right consistency check tolerance in pixels
    max_depth: float = 80.0  # depths beyond this (metres) are dropped as unreliable


def stereo_focal_baseline(P2: np.ndarray, P3: np.ndarray) -> float:
    """f·B in pixel·metres of the rectified pair (cam2, cam3).

    P = K [I | t] for both cameras (`geometry.split_projection`), so f·B = f_u (t2_x − t3_x):
    383.36 for KITTI sequence 00, a 0.5333 m baseline (not the nominal 0.54 m, and not
    P2[0, 3] − P3[0, 3] = 382.67, which mixes in c_u (t2_z − t3_z)).
    """
    K2, t2 = split_projection(P2)
    K3, t3 = split_projection(P3)
    if not np.allclose(K2, K3):
        raise ValueError("P2 and P3 must share the intrinsics of a rectified pair")
    fb = K2[0, 0] * (t2[0] - t3[0])
    if fb <= 0:
        raise ValueError(f"P2/P3 give a baseline f·B = {fb:.3f}: cam3 must sit right of cam2")
    return float(fb)


def stereo_disparity(left: np.ndarray, right: np.ndarray, config: StereoConfig | None = None) -> np.ndarray:
    """Disparity of the left image by semi-global matching.

    Args:
        left, right: uint8 arrays (H, W, 3) RGB or (H, W) grey, the rectified pair.

    Returns:
        float32 (H, W) disparity in pixels (left u minus right u); 0 where matching failed.
    """
    cfg = config or StereoConfig()
    if left.shape != right.shape or left.dtype != np.uint8 or left.ndim not in (2, 3):
        raise ValueError(f"stereo_disparity: left {left.dtype} {left.shape} and right {right.dtype} "
                         f"{right.shape} must be uint8 images of the same shape")
    if left.ndim == 3:
        left, right = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY), cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    area = cfg.block_size**2
    matcher = cv2.StereoSGBM_create(
        minDisparity=0,
        numDisparities=cfg.num_disparities,
        blockSize=cfg.block_size,
        P1=cfg.p1_scale * area,
        P2=cfg.p2_scale * area,
        disp12MaxDiff=cfg.disp12_max_diff,
        uniquenessRatio=cfg.uniqueness_ratio,
        speckleWindowSize=cfg.speckle_window,
        speckleRange=cfg.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )
    disparity = matcher.compute(left, right).astype(np.float32) / 16.0  # fixed point, 4 fractional bits
    disparity[disparity <= 0] = 0.0
    return disparity


def disparity_to_depth(disparity: np.ndarray, focal_baseline: float, max_depth: float = np.inf) -> np.ndarray:
    """depth = f·B / disparity, 0 where disparity is 0 or the depth exceeds `max_depth` (metres)."""
    depth = np.zeros_like(disparity, dtype=np.float32)
    ok = disparity > 0
    depth[ok] = focal_baseline / disparity[ok]
    depth[depth > max_depth] = 0.0
    return depth


def stereo_depth(left, right, P2, P3, config: StereoConfig | None = None) -> np.ndarray:
    """Depth map of the left camera (cam2) from a rectified pair.

    Args:
        left, right: uint8 (H, W, 3) RGB images of cam2 and cam3.
        P2, P3: (3, 4) projection matrices of the two cameras.

    Returns:
        float32 (H, W) depth along cam2's optical axis in metres; 0 = no depth.
    """
    cfg = config or StereoConfig()
    return disparity_to_depth(stereo_disparity(left, right, cfg), stereo_focal_baseline(P2, P3), cfg.max_depth)


def depth_errors(pred: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """Standard depth metrics on pixels where both maps have a depth (> 0).

    Args:
        pred, true: float arrays (H, W) in metres, 0 = no depth.

    Returns:
        dict: "abs_rel" mean |pred − true| / true, "rmse" in metres, "delta1" fraction of
        pixels with max(pred/true, true/pred) < 1.25, "coverage" fraction of the pixels with a
        true depth that also have a predicted one.
    """
    if pred.shape != true.shape:
        raise ValueError(f"depth_errors: pred {pred.shape} and true {true.shape} differ in shape")
    has_true = true > 0
    both = has_true & (pred > 0)
    if not both.any():
        return {"abs_rel": 0.0, "rmse": 0.0, "delta1": 0.0, "coverage": 0.0}
    p, t = pred[both].astype(np.float64), true[both].astype(np.float64)
    return {
        "abs_rel": float(np.mean(np.abs(p - t) / t)),
        "rmse": float(np.sqrt(np.mean((p - t) ** 2))),
        "delta1": float(np.mean(np.maximum(p / t, t / p) < 1.25)),
        "coverage": float(both.sum() / has_true.sum()),
    }


def error_by_distance(pred: np.ndarray, true: np.ndarray, edges=(0, 5, 10, 15, 20, 30, 40, 50, 60),
                      statistic: str = "median"):
    """Absolute depth error per true-distance bin (pixels where both have a depth).

    Args:
        pred, true: float arrays (H, W) in metres, 0 = no depth.
        edges: bin edges in metres; bin k holds edges[k] <= true < edges[k + 1].
        statistic: "median" (the typical error) or "mean" (which mismatches dominate).

    Returns:
        centres: float64 (K,) bin centres in metres; error: float64 (K,) the statistic of
        |pred − true| in metres (nan for an empty bin); count: int64 (K,) pixels per bin.
    """
    if statistic not in ("median", "mean"):
        raise ValueError(f"statistic must be 'median' or 'mean', got {statistic!r}")
    edges = np.asarray(edges, np.float64)
    both = (true > 0) & (pred > 0)
    t, err = true[both].astype(np.float64), np.abs(pred[both] - true[both]).astype(np.float64)
    bins = np.digitize(t, edges) - 1  # bin k holds edges[k] <= t < edges[k+1]
    K = len(edges) - 1
    reduce = np.median if statistic == "median" else np.mean
    error = np.array([reduce(err[bins == k]) if (bins == k).any() else np.nan for k in range(K)])
    count = np.array([(bins == k).sum() for k in range(K)], dtype=np.int64)
    return (edges[:-1] + edges[1:]) / 2, error, count

