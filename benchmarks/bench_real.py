"""The real KITTI frames beside the generated sample: the first release's shift, stereo depth
against the LiDAR, and the committed models scored against the scans' partial truth.
Prints Markdown tables for the README.

    python benchmarks/bench_real.py [--shared ../shared/real_kitti]

Real frames: the bundled one (`resources.real_root()`, sequence 00 frame 000000) and every
frame with a scan and point labels under `--shared` (frame 000005), when that folder exists.
Generated frames: the labelled frames of the bundled sample (`resources.sample_root()`).

The model scores are NOT the benchmark's IoU: a single scan gives no free space and no
full scene, so what is measured is the recall of the voxels the scan hit and the class
accuracy at the voxels its labelled points fell in (`lidar.partial_truth_scores`), in
camera 2's view and over the whole grid. The generated frames are scored the same way,
at the voxels of their simulated scan (`voxels/*.bin`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from measure import machine

from voxformer_edu import depth, kitti, lidar, pipeline, resources

REPO = Path(__file__).resolve().parent.parent
BIN_EDGES = (0, 10, 20, 30, 40, 50, 60)  # metres of true depth
MODELS = (("VoxFormer-S tiny", "voxformer_s_tiny"), ("VoxFormer-S small", "voxformer_s_small"),
          ("VoxFormer-S small, seed 1", "voxformer_s_small_seed1"), ("LMSCNet*", "lmscnet_paper"))
# VoxFormer-T is left out: the real frames have no earlier images (frames 0 and 5 of the sequence)


def real_frames(root: Path) -> list[int]:
    """Frames of sequence 00 under `root` with a scan and point labels."""
    seq = kitti.sequence_dir(root, "00")
    if not (seq / lidar.VELODYNE).is_dir():
        return []
    return [f for f in kitti.frame_files(seq / lidar.VELODYNE, ".bin")
            if kitti.frame_path(root, "00", lidar.POINT_LABELS, f, ".label").is_file()]


def depth_row(name: str, stereo: np.ndarray, true: np.ndarray) -> str:
    e = depth.depth_errors(stereo, true)
    _, median, _ = depth.error_by_distance(stereo, true, edges=BIN_EDGES)
    bins = " | ".join("–" if np.isnan(m) else f"{m:.2f}" for m in median)
    return f"| {name} | {e['abs_rel']:.3f} | {e['rmse']:.2f} | {e['delta1']:.3f} | {bins} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=REPO.parent / "shared" / "real_kitti",
                        help="a root with more real frames (skipped when missing)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    print(f"machine: {machine()}; one thread\n")
    real = [(resources.real_root(), f) for f in real_frames(resources.real_root())]
    if args.shared.is_dir():  # its frames of sequence 00 that are not bundled (the bundled one is the same file)
        real += [(args.shared, f) for f in real_frames(args.shared) if f not in {g for _, g in real}]
    sample = resources.sample_root()
    stage1 = pipeline.load_model(resources.checkpoint_path("stage1_tiny"))
    models = {name: pipeline.load_model(resources.checkpoint_path(ckpt)) for name, ckpt in MODELS}

    print("## The first release's shift (scan voxelized vs voxels/NNNNNN.bin, IoU)\n")
    print("| frame | as read | converted (np.roll -1) | first release |\n|---|---:|---:|---|")
    for root, f in real:
        scan = lidar.read_scan(kitti.frame_path(root, "00", lidar.VELODYNE, f, ".bin"))
        shifted, ious = lidar.first_release_shift(kitti.read_bin(kitti.frame_path(root, "00", kitti.VOXELS, f, ".bin")),
                                                  lidar.scan_voxels(scan))
        print(f"| real 00/{kitti.frame_name(f)} | {ious['as_read']:.3f} | {ious['converted']:.3f} | {shifted} |")

    bins = " | ".join(f"{a}–{b} m" for a, b in zip(BIN_EDGES[:-1], BIN_EDGES[1:]))
    print("\n## Stereo depth (SGBM, `depth.stereo_depth`) against the truth\n")
    print("Real: against the scan projected into camera 2 (`lidar.depth_map`, sparse). Generated: against the "
          "renderer's depth (`depth_true/`, dense). Median absolute error per bin of true depth, metres.\n")
    print(f"| frame | AbsRel | RMSE m | δ<1.25 | {bins} |\n|---|---:|---:|---:|" + "---:|" * (len(BIN_EDGES) - 1))
    groups = {"real": [], "generated": []}  # per frame: (prediction per model, truth, observed, region)
    for root, f in real:
        frame = lidar.read_frame(root, "00", f)
        P2, P3 = frame.calib["P2"], frame.calib["P3"]
        stereo = depth.stereo_depth(frame.left, frame.right, P2, P3)
        print(depth_row(f"real 00/{kitti.frame_name(f)}", stereo, frame.lidar_depth()))
        groups["real"].append((frame.calib, [frame.left], stereo, *frame.partial_truth()))
    for f in kitti.labelled_frames(sample, "00"):
        calib = kitti.read_calib(kitti.sequence_dir(sample, "00") / "calib.txt")
        stereo = kitti.read_depth(kitti.frame_path(sample, "00", kitti.DEPTH, f, ".npy"), crop=False)
        true = kitti.read_depth(kitti.frame_path(sample, "00", kitti.DEPTH_TRUE, f, ".npy"), crop=False)
        print(depth_row(f"generated 00/{kitti.frame_name(f)}", stereo, true))
        observed = kitti.read_bin(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".bin"))
        target = kitti.completion_target(kitti.read_label(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".label")),
                                         kitti.read_bin(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".invalid")))
        left = kitti.read_image(kitti.frame_path(sample, "00", kitti.IMAGES_LEFT, f, ".png"), crop=False)
        groups["generated"].append((calib, [left], stereo, lidar.observed_target(target, observed), observed))

    for group, frames in groups.items():
        preds = {"M_in": [], "M_out": [], **{name: [] for name in models}}
        for calib, images, stereo, _, _ in frames:
            preds["M_in"].append(pipeline.m_in(stereo, calib))
            preds["M_out"].append(pipeline.m_out(stage1, stereo, calib))
            for name, model in models.items():
                s1 = stage1 if name.startswith("VoxFormer") else None
                preds[name].append(pipeline.predict_frame(model, images, calib, stereo, stage1=s1))
        truth = np.stack([t for *_, t, _ in frames])  # (B, 256, 256, 32)
        observed = np.stack([o for *_, o in frames])
        view = lidar.in_view(frames[0][0]["P2"], frames[0][0]["Tr"], kitti.IMAGE_CROP)
        for where, region in (("in camera 2's view", view), ("whole grid", None)):
            scores = {name: lidar.partial_truth_scores(np.stack(p), truth, observed, region)
                      for name, p in preds.items()}
            print(f"\n## Partial-truth scores, {group} frames ({len(frames)}), {where}, percent\n")
            print("Recall of the voxels the scan hit and class accuracy at its labelled voxels: not the benchmark's "
                  "IoU.\n")
            print(lidar.format_partial_scores(scores))
    print(f"\ndone in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
