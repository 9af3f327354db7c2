"""`voxformer-edu demo` (`make demo`): the pipeline on the bundled sample, end to end.

For every labelled frame of the sample: stereo depth from the image pair (§3.3) →
the pseudo point cloud by Eq. 1 in the LiDAR frame → M_in, the voxelized point cloud →
its completion scores against the ground truth, per range. Every intermediate 3D state
goes to `OUT/demo.rrd` on the `frame` timeline; figures go to `OUT/*.png`.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # the demo writes files; it never opens a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from voxformer_edu import depth, geometry, kitti, metrics, record, viz  # noqa: E402
from voxformer_edu.data import SemanticKittiSSC  # noqa: E402

ERROR_COLORS = {"false_positive": (230, 30, 30), "false_negative": (30, 90, 230)}  # RGB


def occupancy_errors(occupied: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """False-positive and false-negative voxels of an occupancy grid vs an SSC target.

    Args:
        occupied: bool (X, Y, Z) predicted occupancy.
        target: uint8 (X, Y, Z) train ids, 255 not evaluated.

    Returns:
        two bool (X, Y, Z) grids: predicted occupied but empty; occupied but missed.
    """
    evaluated = target != kitti.IGNORE
    truth = evaluated & (target != 0)
    return occupied & evaluated & ~truth, truth & ~occupied


def run(sample_root, out_dir, sequence: str = "00") -> dict:
    """Run the demo and return {range_m: completion scores of M_in}.

    Raises:
        FileNotFoundError / KittiFormatError: the sample is missing or a file is corrupt;
        the message names the file.
    """
    t0 = time.perf_counter()
    sample_root, out_dir = Path(sample_root), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = SemanticKittiSSC(sample_root, [sequence], depth_dir=None)
    if len(dataset) == 0:
        raise kitti.KittiFormatError(f"{kitti.sequence_dir(sample_root, sequence)}: no labelled frames")
    seq_dir = kitti.sequence_dir(sample_root, sequence)
    P3 = kitti.read_calib(seq_dir / "calib.txt")["P3"]
    scores = metrics.RangeMetrics()
    rrd = out_dir / "demo.rrd"
    with record.Recorder(rrd) as rec:
        for i in tqdm(range(len(dataset)), desc="demo", unit="frame"):
            item = dataset[i]
            frame, image, target = item["frame"], item["images"][0], item["target"]
            P2, Tr = item["P2"], item["Tr"]
            # 1. stereo depth (cam2 | cam3, full images, then the paper's crop)
            stem = kitti.frame_name(frame)
            left = kitti.read_image(seq_dir / "image_2" / f"{stem}.png", crop=False)
            right = kitti.read_image(seq_dir / "image_3" / f"{stem}.png", crop=False)
            stereo = depth.stereo_depth(left, right, P2, P3)[: image.shape[0], : image.shape[1]]
            # 2. Eq. 1: the pseudo point cloud in the LiDAR frame -> 3. M_in
            points = geometry.depth_to_lidar(stereo, P2, Tr)
            m_in = geometry.voxelize(points)
            scores.add_batch(m_in.astype(np.uint8), target)  # class 1 = "occupied": completion scores only
            false_pos, false_neg = occupancy_errors(m_in, target)

            rec.set_frame(frame)
            rec.log_camera("world/camera", image, P2, Tr, depth=stereo)
            valid = stereo > 0
            rec.log_points("world/pseudo_points", points, colors=image[valid], radii=0.03)
            rec.log_voxels("world/m_in", m_in)
            rec.log_voxels("world/ground_truth", target)
            rec.log_voxels("world/errors/false_positive", false_pos, color=ERROR_COLORS["false_positive"])
            rec.log_voxels("world/errors/false_negative", false_neg, color=ERROR_COLORS["false_negative"])

            if i == 0:
                write_figures(out_dir, image, stereo, m_in, target, seq_dir, frame)
    results = scores.compute()
    print("M_in (voxelized stereo depth) as a completion, vs ground truth, sequence", sequence)
    print(f"{'range':>8} {'IoU %':>8} {'Prec. %':>8} {'Recall %':>9}")
    for r, s in results.items():
        print(f"{r:>7g}m {100 * s['iou']:8.2f} {100 * s['precision']:8.2f} {100 * s['recall']:9.2f}")
    print(f"recording: {rrd}  (open it with: rerun {rrd})")
    print(f"figures:   {', '.join(str(p) for p in sorted(out_dir.glob('*.png')))}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return results


def write_figures(out_dir: Path, image, stereo, m_in, target, seq_dir: Path, frame: int) -> None:
    """image.png, depth.png (and depth error when the true depth exists), bev.png."""
    viz.show_image(image, title=f"cam2, frame {frame}")
    plt.savefig(out_dir / "image.png", dpi=100, bbox_inches="tight")
    plt.close("all")
    viz.show_depth(image, stereo, title="stereo depth (m)")
    plt.savefig(out_dir / "depth.png", dpi=100, bbox_inches="tight")
    plt.close("all")
    true_path = seq_dir / "depth_true" / f"{kitti.frame_name(frame)}.npy"
    if true_path.is_file():
        centres, err, _ = depth.error_by_distance(stereo, kitti.read_depth(true_path))
        viz.error_vs_distance(centres, err, label="stereo (SGBM)", title="median depth error vs distance")
        plt.savefig(out_dir / "depth_error.png", dpi=100, bbox_inches="tight")
        plt.close("all")
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    viz.bev(m_in, ax=axes[0], title="M_in (voxelized stereo depth)")
    viz.bev(target, ax=axes[1], hide_ignored=True, title="ground truth (evaluated voxels)")
    fig.savefig(out_dir / "bev.png", dpi=100, bbox_inches="tight")
    plt.close("all")
