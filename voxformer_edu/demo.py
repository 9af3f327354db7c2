"""`voxformer-edu demo` (`make demo`): the pipeline on the bundled sample, end to end.

For every labelled frame of the sample: stereo depth from the image pair (§3.3) →
the pseudo point cloud by Eq. 1 in the LiDAR frame → M_in, the voxelized point cloud →
M_out = Θ_occ(M_in) with the committed stage-1 checkpoint → the query proposals (Eq. 2)
→ stage 2, the committed VoxFormer-S: deformable cross-attention to the image (Eq. 4),
mask tokens, 3D self-attention (Eq. 5) → a class per voxel. Scores against the ground
truth per range: completion of M_in and M_out, and the benchmark's IoU and mIoU of the
prediction. Every intermediate 3D state goes to `OUT/demo.rrd` on the `frame` timeline;
figures go to `OUT/*.png`.
"""

from __future__ import annotations

import shlex
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # the demo writes files; it never opens a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from voxformer_edu import (  # noqa: E402
    depth, drawing, files, geometry, kitti, lidar, metrics, pipeline, record, resources, viz,
)
from voxformer_edu.data import SemanticKittiSSC  # noqa: E402

__all__ = ["run", "run_real", "attention_queries", "write_figures", "rerun_command"]

# the committed models (`resources`); stage 2 is the best committed VoxFormer-S: the `lite0_finetune` preset
# (ImageNet features with Lite0's last stage fine-tuned, the paper's 0.4 m query grid), seed 0
STAGE1, STAGE2, LMSCNET = "stage1_tiny", "voxformer_s_lite0_finetune", "lmscnet_paper"
N_ATTENTION_QUERIES = 6  # queries whose cross-attention samples are recorded

QUERY_COLORS = np.array([(228, 26, 28), (55, 126, 184), (77, 175, 74), (152, 78, 163), (255, 127, 0), (166, 86, 40)],
                        np.uint8)  # one per recorded query


def attention_queries(centres: np.ndarray, hit: np.ndarray, n: int = N_ATTENTION_QUERIES) -> np.ndarray:
    """Indices of `n` proposals the camera sees, spread from near to far (forward distance x).

    Args:
        centres: (Np, 3) proposal centres in the LiDAR frame, metres.
        hit: bool (Np,) proposals that project into the image.

    Returns:
        int array of at most `n` indices into the proposals, nearest first.
    """
    seen = np.flatnonzero(hit)
    if len(seen) == 0:
        return seen
    by_distance = seen[np.argsort(centres[seen, 0], kind="stable")]
    picks = np.linspace(0, len(by_distance) - 1, min(n, len(by_distance))).round().astype(int)
    return by_distance[np.unique(picks)]


def run(sample_root=None, out_dir="outputs", sequence: str = "00", stage1_checkpoint=None, stage2_checkpoint=None,
        real: bool = True) -> dict:
    """Run the demo and return {"m_in": {range_m: scores}, "m_out": {...}, "prediction": {...}}
    (completion scores of M_in at 1:1 and M_out at 1:2; the benchmark's scores, mIoU
    included, of stage 2's prediction at 1:1), and with `real` also "real": `run_real`'s
    partial-truth scores of the bundled real KITTI frame. The sample and the checkpoints
    default to the bundled ones (`resources`: the sample, the committed stage 1 and VoxFormer-S lite0_finetune).

    Raises:
        FileNotFoundError / KittiFormatError / ValueError: the sample or a checkpoint is
        missing or a file is corrupt; the message names the file.
    """
    t0 = time.perf_counter()
    occupancy_net = pipeline.load_model(stage1_checkpoint or resources.checkpoint_path(STAGE1), kind="occupancy")
    voxformer = pipeline.load_model(stage2_checkpoint or resources.checkpoint_path(STAGE2), kind="voxformer-s")
    stages = pipeline.Pipeline(voxformer, occupancy_net)
    sample_root, out_dir = Path(sample_root or resources.sample_root()), Path(out_dir)
    files.check_writable(out_dir, "demo's output")  # before any compute
    dataset = SemanticKittiSSC(sample_root, [sequence], depth_dir=None, images=False)  # images read below, whole
    seq_dir = kitti.sequence_dir(sample_root, sequence)
    if len(dataset) == 0:
        raise kitti.KittiFormatError(f"{seq_dir}: no labelled frames")
    scores = {"m_in": metrics.RangeMetrics(), "m_out": metrics.RangeMetrics(), "prediction": metrics.RangeMetrics()}
    rrd = out_dir / "demo.rrd"
    views = {"prediction (scored voxels)": ["world/prediction", "world/prediction_unscored", "world/errors"],
             "ground truth": ["world/ground_truth"],
             "stage 1": ["world/pseudo_points", "world/m_in", "world/m_out", "world/proposals", "world/attention"]}
    layout = record.blueprint(views, camera="world/camera",
                              hidden=["world/prediction_unscored", "world/errors", "world/m_in", "world/pseudo_points"],
                              eyes=dict.fromkeys(views, record.CHASE_VIEW))
    with record.Recorder(rrd, blueprint=layout) as rec, tqdm(range(len(dataset)), desc="demo", unit="frame") as bar:
        for i in bar:
            item = dataset[i]
            frame, target = item["frame"], item["target"]
            P2, Tr = item["P2"], item["Tr"]
            # 1. stereo depth -> 2. Eq. 1 -> 3. M_in -> 4. M_out -> 5. proposals -> 6. stage 2
            left, right = _stereo_pair(sample_root, sequence, frame)
            image, stereo, points, result = _stages(left, right, dataset.calib[seq_dir.name], stages)
            m_in, m_out, prediction, samples = result.m_in, result.m_out, result.labels, result.attention
            scores["m_in"].add_batch(m_in.astype(np.uint8), target)  # class 1 = "occupied": completion only
            scores["m_out"].add_batch(m_out.astype(np.uint8), item["target_1_2"])
            scores["prediction"].add_batch(prediction, target)

            rec.set_frame(frame)
            rec.log_camera("world/camera", image, P2, Tr, depth=stereo)
            valid = stereo > 0
            rec.log_points("world/pseudo_points", points, colors=image[valid], radii=0.03)
            rec.log_voxels("world/m_in", m_in)
            rec.log_voxels("world/m_out", m_out)
            centres = result.proposals  # (Np, 3)
            rec.log_points("world/proposals", centres, colors=np.array([20, 20, 20], np.uint8), radii=0.15)
            mask = samples["mask"]  # (Np,) real proposals, the padding left out
            picked = attention_queries(centres, samples["hit"][0][mask].numpy())
            picked_pixels = samples["pixels"][0][mask][picked].numpy()  # (n, M, P, 2)
            _log_attention(rec, centres[picked], picked_pixels, samples["weights"][0][mask][picked].numpy())
            rec.log_voxels("world/prediction", drawing.observed_only(prediction, target))
            rec.log_voxels("world/prediction_unscored", np.where(target == kitti.IGNORE, prediction, 0).astype(np.uint8))
            rec.log_voxels("world/ground_truth", target)
            for name, grid in metrics.voxel_errors(prediction, target).items():
                rec.log_voxels(f"world/errors/{name}", grid, color=drawing.ERROR_COLORS[name])

            if i == 0:
                references, _ = geometry.project_to_image(centres[picked], P2, Tr)  # (n, 2) pixels
                write_figures(out_dir, image, stereo, m_in, m_out, prediction, target, item["target_1_2"], seq_dir,
                              frame, (picked_pixels, centres[picked], references))
    results = {name: m.compute() for name, m in scores.items()}
    scored = results["prediction"][51.2]
    viz.class_iou_bars(scored["iou_per_class"], ax=plt.subplots(figsize=(11, 4), layout="constrained")[1],
                       reference=np.array(metrics.PAPER_TABLE1["VoxFormer-S"][51.2]["iou_per_class"]) / 100,
                       label="VoxFormer-S, this sample", reference_label="paper, SemanticKITTI val",
                       title="per-class IoU, 51.2 m", present=scored["confusion"].sum(0) > 0)  # columns: truth
    plt.savefig(out_dir / "class_iou.png", dpi=100, bbox_inches="tight")
    plt.close("all")
    _print_results(results, sequence)
    print(f"recording: {rrd}  (open it with: {rerun_command(rrd)})")
    if real:
        lmscnet = pipeline.load_model(resources.checkpoint_path(LMSCNET), kind="lmscnet")
        results["real"] = run_real(out_dir, occupancy_net, voxformer, lmscnet)
    print(f"figures:   {', '.join(str(p) for p in sorted(out_dir.glob('*.png')))}")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return results


def rerun_command(path) -> str:
    """The shell command that opens a recording, its path quoted for the shell."""
    return f"rerun {shlex.quote(str(path))}"


def _stages(left, right, calib: dict, stages: pipeline.Pipeline):
    """The pipeline on one stereo pair: stereo depth (full images, then the paper's crop) →
    Eq. 1's pseudo points in the LiDAR frame → M_in → M_out = Θ_occ(M_in) on the 1:2 grid →
    proposals on VoxFormer's query grid (Eq. 2) → stage 2 (cross-attention, mask tokens,
    self-attention, a class per voxel).

    Returns:
        image uint8 (370, 1220, 3), stereo depth float32 (370, 1220) in metres, points (N, 3)
        in the LiDAR frame, and the `pipeline.FrameResult` of `stages`, with its attention samples.
    """
    H, W = kitti.IMAGE_CROP
    image = np.ascontiguousarray(left[:H, :W])
    stereo = depth.stereo_depth(left, right, calib["P2"], calib["P3"])[:H, :W]
    points = geometry.depth_to_lidar(stereo, calib["P2"], calib["Tr"])
    return image, stereo, points, stages([left], calib, stereo, attention=True)


def _stereo_pair(root: Path, sequence: str, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """The full images of cameras 2 and 3 of a frame, checked: each holds the paper's crop,
    and the two have one size (the stereo matcher needs a rectified pair)."""
    paths = [kitti.frame_path(root, sequence, side, frame, ".png") for side in (kitti.IMAGES_LEFT, kitti.IMAGES_RIGHT)]
    left, right = (kitti.read_image(path, crop=False) for path in paths)
    H, W = kitti.IMAGE_CROP
    for path, image in zip(paths, (left, right)):
        if image.shape[0] < H or image.shape[1] < W:
            raise kitti.KittiFormatError(f"{path}: image is {image.shape[0]}x{image.shape[1]}, smaller than the "
                                         f"{H}x{W} crop")
    if left.shape != right.shape:
        raise kitti.KittiFormatError(f"{paths[1]}: image is {right.shape[0]}x{right.shape[1]}, its left image "
                                     f"{paths[0].name} {left.shape[0]}x{left.shape[1]}: a stereo pair has one size")
    return left, right


def run_real(out_dir, occupancy_net, voxformer, lmscnet=None, root=None) -> dict:
    """The pipeline on the bundled real KITTI frame (sequence 00, frame 000000 of
    `resources.real_root()`): stereo depth → M_in → M_out → VoxFormer-S (and LMSCNet*),
    scored against what the frame's one LiDAR scan shows and recorded in OUT/real.rrd.

    A single labelled scan is a partial truth (`lidar.partial_truth_scores`): the share of
    the scan's occupied voxels a prediction marks occupied (observed recall), and the share
    of its labelled voxels that get their class (class accuracy), in camera 2's view. Neither
    is the benchmark's IoU, which needs the completed ground truth the frame does not have.

    Returns:
        {name: `lidar.partial_truth_scores` dict} for "M_in", "M_out", "VoxFormer-S" and,
        with `lmscnet`, "LMSCNet*".
    """
    frame = lidar.read_frame(root or resources.real_root(), "00", 0)
    calib, H, W = frame.calib, *kitti.IMAGE_CROP
    # 1. stereo depth of the real pair -> ... -> 6. VoxFormer-S, as on the sample
    image, stereo, points, result = _stages(frame.left, frame.right, calib, pipeline.Pipeline(voxformer, occupancy_net))
    m_in = result.m_in
    predictions = {"M_in": m_in, "M_out": result.m_out, "VoxFormer-S": result.labels}
    if lmscnet is not None:
        predictions["LMSCNet*"] = pipeline.Pipeline(lmscnet)([], calib, stereo).labels
    # 5. scores against the scan's partial truth, in camera 2's view
    truth, observed = frame.partial_truth()
    view = lidar.in_view(calib["P2"], calib["Tr"], (H, W))
    scores = {name: lidar.partial_truth_scores(p, truth, observed, view) for name, p in predictions.items()}

    rrd = Path(out_dir) / "real.rrd"
    views = {"VoxFormer-S on the real frame": ["world/prediction"],
             "the scan's labelled voxels (partial truth)": ["world/lidar_truth", "world/lidar"],
             "stage 1": ["world/pseudo_points", "world/m_in", "world/m_out", "world/proposals"]}
    layout = record.blueprint(views, camera="world/camera", hidden=["world/m_in", "world/pseudo_points"],
                              eyes=dict.fromkeys(views, record.CHASE_VIEW))
    with record.Recorder(rrd, blueprint=layout) as rec:
        rec.set_frame(frame.frame)
        rec.log_camera("world/camera", image, calib["P2"], calib["Tr"], depth=stereo)
        rec.log_points("world/pseudo_points", points, colors=image[stereo > 0], radii=0.03)
        rec.log_points("world/lidar", frame.points[:, :3], class_ids=kitti.raw_to_train(frame.raw_ids, "point labels"),
                       radii=0.03)
        rec.log_voxels("world/m_in", m_in)
        rec.log_voxels("world/m_out", predictions["M_out"])
        rec.log_points("world/proposals", result.proposals, colors=np.array([20, 20, 20], np.uint8), radii=0.15)
        rec.log_voxels("world/prediction", predictions["VoxFormer-S"])
        rec.log_voxels("world/lidar_truth", truth)
    print("\nThe bundled real KITTI frame (sequence 00, frame 0), against its LiDAR scan's partial truth in camera 2's "
          "view (not the benchmark's IoU):")
    print(lidar.format_partial_scores(scores))
    print(f"recording: {rrd}  (open it with: {rerun_command(rrd)})")
    return scores


def _log_attention(rec: record.Recorder, centres: np.ndarray, pixels: np.ndarray, weights: np.ndarray) -> None:
    """A few queries (world/attention) and where their first cross-attention layer samples
    the image (world/camera/image/attention), one colour per query, radius ~ weight."""
    n, M, P, _ = pixels.shape  # (n, M, P, 2)
    colors = QUERY_COLORS[np.arange(n) % len(QUERY_COLORS)]  # (n, 3)
    rec.log_points("world/attention", centres, colors=colors, radii=0.3)
    per_sample = np.repeat(colors, M * P, axis=0)  # (n·M·P, 3)
    radii = 2.0 + 8.0 * weights.reshape(-1)  # pixels: a head's P weights sum to 1
    rec.log_image_points("world/camera/image/attention", pixels.reshape(-1, 2), colors=per_sample, radii=radii)


def _print_results(results: dict, sequence: str) -> None:
    print(f"Scores vs ground truth, sequence {sequence}: completion IoU of M_in (voxelized stereo depth, 1:1) "
          f"and M_out (Θ_occ, 1:2); IoU and mIoU of VoxFormer-S (1:1)")
    print(f"{'range':>8} | {'M_in IoU':>8} | {'M_out IoU':>9} | {'VoxFormer IoU':>13} {'mIoU':>6}")
    for r in results["m_in"]:
        a, b, c = results["m_in"][r], results["m_out"][r], results["prediction"][r]
        print(f"{r:>7g}m | {100 * a['iou']:8.2f} | {100 * b['iou']:9.2f} | {100 * c['iou']:13.2f} {100 * c['miou']:6.2f}")


def write_figures(out_dir: Path, image, stereo, m_in, m_out, prediction, target, target_1_2, seq_dir: Path, frame: int,
                  attention) -> None:
    """image.png, depth.png (and depth_error.png when the true depth exists), bev.png,
    bev_stage1.png, bev_prediction.png, attention.png (`attention`: the recorded queries'
    sampling pixels (n, M, P, 2), voxel centres (n, 3) and reference pixels (n, 2))."""
    viz.show_image(image, ax=plt.subplots(figsize=(12, 4))[1], title=f"cam2, frame {frame}")
    plt.savefig(out_dir / "image.png", dpi=100, bbox_inches="tight")
    plt.close("all")
    viz.show_depth(image, stereo, ax=plt.subplots(figsize=(12, 4))[1], title="stereo depth (m)")
    plt.savefig(out_dir / "depth.png", dpi=100, bbox_inches="tight")
    plt.close("all")
    true_path = seq_dir / kitti.DEPTH_TRUE / f"{kitti.frame_name(frame)}.npy"
    if true_path.is_file():
        centres, err, _ = depth.error_by_distance(stereo, kitti.read_depth(true_path))
        viz.error_vs_distance(centres, err, label="stereo (SGBM)", title="median depth error vs distance")
        plt.savefig(out_dir / "depth_error.png", dpi=100, bbox_inches="tight")
        plt.close("all")
    pairs = {
        "bev.png": ((m_in, False, "M_in (voxelized stereo depth)", {}), (target, True, "ground truth (evaluated voxels)", {})),
        "bev_stage1.png": ((viz.occupancy_by_truth(m_out, target_1_2), False,
                            "M_out (grey: empty in the truth; stripes: not observed)",
                            {"observed": target_1_2 != kitti.IGNORE, "legend": {kitti.IGNORE: "occupied, empty in the truth"}}),
                           (target_1_2, True, "1:2 ground truth (evaluated voxels)", {})),
        "bev_prediction.png": ((prediction, False, "VoxFormer-S prediction (stripes: not scored)",
                                {"observed": target != kitti.IGNORE}),
                               (target, True, "ground truth (evaluated voxels)", {})),
    }
    for name, panels in pairs.items():
        fig, axes = plt.subplots(1, 2, figsize=(14, 5.5), layout="constrained")
        for ax, (grid, hide, title, options) in zip(axes, panels):
            viz.bev(grid, ax=ax, hide_ignored=hide, title=title, **options)
        fig.savefig(out_dir / name, dpi=100, bbox_inches="tight")
        plt.close("all")
    pixels, centres, references = attention  # (n, M, P, 2), (n, 3), (n, 2)
    labels = [f"query {q + 1}: voxel {c[0]:.1f} m ahead, {c[1]:+.1f} m left" for q, c in enumerate(centres)]
    viz.attention_samples(image, pixels, references, labels, QUERY_COLORS[np.arange(len(pixels)) % len(QUERY_COLORS)],
                          title="cross-attention samples of a few queries (layer 1, Eq. 4); x: the voxel centre projected")
    plt.savefig(out_dir / "attention.png", dpi=100, bbox_inches="tight")
    plt.close("all")
