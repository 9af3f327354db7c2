"""`voxformer-edu demo` (`make demo`): the pipeline on the bundled sample, end to end.

For every labelled frame of the sample: stereo depth from the image pair (§3.3) →
the pseudo point cloud by Eq. 1 in the LiDAR frame → M_in, the voxelized point cloud →
M_out = Θ_occ(M_in) with the committed stage-1 checkpoint → the query proposals (Eq. 2);
completion scores of M_in and M_out against the ground truth, per range. Every
intermediate 3D state goes to `OUT/demo.rrd` on the `frame` timeline; figures go to
`OUT/*.png`.
"""

from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # the demo writes files; it never opens a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from voxformer_edu import depth, geometry, kitti, metrics, queries, record, train, viz  # noqa: E402
from voxformer_edu.data import SemanticKittiSSC  # noqa: E402
from voxformer_edu.occupancy import predict_occupancy  # noqa: E402

STAGE1_CHECKPOINT = Path(__file__).resolve().parent.parent / "checkpoints" / "stage1_tiny" / "model.pt"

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


def run(sample_root, out_dir, sequence: str = "00", stage1_checkpoint=STAGE1_CHECKPOINT) -> dict:
    """Run the demo and return {"m_in": {range_m: scores}, "m_out": {range_m: scores}}
    (completion scores; M_in at 1:1, M_out at 1:2).

    Raises:
        FileNotFoundError / KittiFormatError / ValueError: the sample or the checkpoint is
        missing or a file is corrupt; the message names the file.
    """
    t0 = time.perf_counter()
    occupancy_net = train.load_model(stage1_checkpoint)
    sample_root, out_dir = Path(sample_root), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dataset = SemanticKittiSSC(sample_root, [sequence], depth_dir=None, images=False)  # images read below, whole
    seq_dir = kitti.sequence_dir(sample_root, sequence)
    if len(dataset) == 0:
        raise kitti.KittiFormatError(f"{seq_dir}: no labelled frames")
    P3 = dataset.calib[seq_dir.name]["P3"]
    H, W = kitti.IMAGE_CROP
    scores = {"m_in": metrics.RangeMetrics(), "m_out": metrics.RangeMetrics()}
    rrd = out_dir / "demo.rrd"
    with record.Recorder(rrd) as rec:
        for i in tqdm(range(len(dataset)), desc="demo", unit="frame"):
            item = dataset[i]
            frame, target = item["frame"], item["target"]
            P2, Tr = item["P2"], item["Tr"]
            # 1. stereo depth (cam2 | cam3, full images, then the paper's crop)
            stem = kitti.frame_name(frame)
            left = kitti.read_image(seq_dir / "image_2" / f"{stem}.png", crop=False)
            right = kitti.read_image(seq_dir / "image_3" / f"{stem}.png", crop=False)
            image = np.ascontiguousarray(left[:H, :W])
            stereo = depth.stereo_depth(left, right, P2, P3)[:H, :W]
            # 2. Eq. 1: the pseudo point cloud in the LiDAR frame -> 3. M_in
            points = geometry.depth_to_lidar(stereo, P2, Tr)
            m_in = geometry.voxelize(points)
            # 4. depth correction: M_out = Θ_occ(M_in) on the 1:2 query grid -> 5. proposals (Eq. 2)
            with torch.no_grad():
                m_out = predict_occupancy(occupancy_net(torch.from_numpy(m_in)[None]))  # (1, 128, 128, 16)
            proposals = queries.propose(m_out)
            m_out = m_out[0].numpy()
            # class 1 = "occupied": completion scores only
            scores["m_in"].add_batch(m_in.astype(np.uint8), target)
            scores["m_out"].add_batch(m_out.astype(np.uint8), item["target_1_2"])
            false_pos, false_neg = occupancy_errors(m_in, target)

            rec.set_frame(frame)
            rec.log_camera("world/camera", image, P2, Tr, depth=stereo)
            valid = stereo > 0
            rec.log_points("world/pseudo_points", points, colors=image[valid], radii=0.03)
            rec.log_voxels("world/m_in", m_in)
            rec.log_voxels("world/m_out", m_out)
            query_centres = geometry.voxel_centers(m_out.shape, 2 * kitti.VOXEL_SIZE).reshape(-1, 3)  # (Nq, 3)
            rec.log_points("world/proposals", query_centres[proposals.index[0, proposals.mask[0]].numpy()],
                           colors=np.array([20, 20, 20], np.uint8), radii=0.1)
            rec.log_voxels("world/ground_truth", target)
            rec.log_voxels("world/errors/false_positive", false_pos, color=ERROR_COLORS["false_positive"])
            rec.log_voxels("world/errors/false_negative", false_neg, color=ERROR_COLORS["false_negative"])

            if i == 0:
                write_figures(out_dir, image, stereo, m_in, m_out, target, item["target_1_2"], seq_dir, frame)
    results = {name: m.compute() for name, m in scores.items()}
    print(f"Completion vs ground truth, sequence {sequence}: M_in (voxelized stereo depth, 1:1) and "
          f"M_out (corrected by Θ_occ, 1:2)")
    print(f"{'range':>8} | {'M_in IoU':>8} {'prec.':>6} {'recall':>6} | {'M_out IoU':>9} {'prec.':>6} {'recall':>6}")
    for r in results["m_in"]:
        a, b = results["m_in"][r], results["m_out"][r]
        print(f"{r:>7g}m | {100 * a['iou']:8.2f} {100 * a['precision']:6.2f} {100 * a['recall']:6.2f} | "
              f"{100 * b['iou']:9.2f} {100 * b['precision']:6.2f} {100 * b['recall']:6.2f}")
    print(f"recording: {rrd}  (open it with: rerun {rrd})")
    print(f"figures:   {', '.join(str(p) for p in sorted(out_dir.glob('*.png')))}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return results


def write_figures(out_dir: Path, image, stereo, m_in, m_out, target, target_1_2, seq_dir: Path, frame: int) -> None:
    """image.png, depth.png (and depth_error.png when the true depth exists), bev.png, bev_stage1.png."""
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
    fig, axes = plt.subplots(1, 2, figsize=(10, 5))
    viz.bev(viz.occupancy_by_truth(m_out, target_1_2), ax=axes[0], title="M_out (true class; grey: empty/unknown)")
    viz.bev(target_1_2, ax=axes[1], hide_ignored=True, title="1:2 ground truth (evaluated voxels)")
    fig.savefig(out_dir / "bev_stage1.png", dpi=100, bbox_inches="tight")
    plt.close("all")
