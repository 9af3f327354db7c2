"""The real KITTI frames beside the generated sample: the first release's shift, stereo depth
against the LiDAR, and the committed models scored against the scans' partial truth, pooled
over all real frames, per sequence and class by class. Prints Markdown tables for the README.

    python benchmarks/bench_real.py [--shared ../shared/real_kitti] [--json results/real_frames.json]

Real frames: the bundled one (`resources.real_root()`, sequence 00 frame 000000) and every
frame with a scan and point labels under `--shared`, in every sequence there
(`lidar.labelled_scans`; the project's shared copy holds frames 000000 and 000005 of sequences
00-07, 09 and 10: twenty frames with the bundled one). A frame of both roots is read from the
package (the two copies must be the same bytes). Each frame is read with its own sequence's
calib.txt (P2, P3, Tr) and its own image size (1241 x 376, 1242 x 375 or 1226 x 370, all
cropped top-left to 370 x 1220 by the pipeline); a file that cannot be read stops the script
with its name. Generated frames: the labelled frames of the bundled sample (`resources.sample_root()`).

The model scores are NOT the benchmark's IoU: a single scan gives no free space and no
full scene, so what is measured is the recall of the voxels the scan hit and the class
accuracy at the voxels its labelled points fell in (`lidar.partial_truth_scores`), in
camera 2's view (each frame's own) and over the whole grid. Frames are pooled by summing
their voxel counts (`lidar.pool_partial_scores`), never by averaging per-frame ratios. The
generated frames are scored the same way, at the voxels of their simulated scan (`voxels/*.bin`).

`--json PATH` writes the real frames' pooled, per-sequence and per-class numbers (fractions,
not percent; null where there is nothing to count) for notebooks and tests.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from measure import machine

from voxformer_edu import depth, files, kitti, lidar, pipeline, resources

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SHARED = REPO.parent / "shared" / "real_kitti"
BIN_EDGES = (0, 10, 20, 30, 40, 50, 60)  # metres of true depth
MODELS = (("VoxFormer-S tiny", "voxformer_s_tiny"), ("VoxFormer-S small", "voxformer_s_small"),
          ("VoxFormer-S small, seed 1", "voxformer_s_small_seed1"), ("VoxFormer-S lite0", "voxformer_s_lite0"),
          ("VoxFormer-S lite0, seed 1", "voxformer_s_lite0_seed1"),
          ("VoxFormer-S lite0_finetune", "voxformer_s_lite0_finetune"),
          ("VoxFormer-S lite0_finetune, seed 1", "voxformer_s_lite0_finetune_seed1"),
          ("LMSCNet*", "lmscnet_paper"))
# VoxFormer-T is left out: the real frames have no earlier images (frames 0 and 5 of the sequence)
OCCUPANCIES = ("M_in", "M_out")  # stage 1's input and output, scored as occupancies
REGIONS = ("in camera 2's view", "whole grid")
COUNT_KEYS = ("labelled_accuracy", "observed_recall", "predicted_share", "n_labelled", "n_right", "n_observed",
              "n_observed_hit", "n_region", "n_predicted")


def real_frames(bundled: Path, shared: Path | None) -> list[tuple[Path, str, int]]:
    """(root, sequence, frame) of every real frame with a scan and point labels: the bundled
    root's, then the shared root's that are not bundled (`lidar.labelled_scans`)."""
    frames = [(bundled, s, f) for s, f in lidar.labelled_scans(bundled)]
    if shared is None:
        return frames
    have = {(s, f) for _, s, f in frames}
    for s, f in lidar.labelled_scans(shared):
        if (s, f) not in have:
            frames.append((shared, s, f))
            continue
        for folder, suffix in ((lidar.VELODYNE, ".bin"), (lidar.POINT_LABELS, ".label")):  # the same frame twice
            ours, theirs = (kitti.frame_path(r, s, folder, f, suffix) for r in (bundled, shared))
            if ours.read_bytes() != theirs.read_bytes():
                raise SystemExit(f"{theirs} differs from the bundled {ours}: the two roots disagree on one frame")
    return sorted(frames, key=lambda t: (t[1], t[2]))


def frame_label(sequence: str, frame: int) -> str:
    return f"{sequence}/{kitti.frame_name(frame)}"


def depth_row(name: str, stereo: np.ndarray, true: np.ndarray) -> str:
    """A Markdown row of `depth.depth_errors` and the median error per bin; the maps may be
    whole (H, W) or the flattened pixels with a true depth of several frames."""
    e = depth.depth_errors(stereo, true)
    _, median, _ = depth.error_by_distance(stereo, true, edges=BIN_EDGES)
    bins = " | ".join("–" if np.isnan(m) else f"{m:.2f}" for m in median)
    return f"| {name} | {e['abs_rel']:.3f} | {e['rmse']:.2f} | {e['delta1']:.3f} | {bins} |"


def predictions(frame_calib: dict, images: list, stereo: np.ndarray, pipelines: dict) -> dict:
    """M_in, M_out and every model's train ids of one frame, from its stereo depth
    (`pipelines`: {name: `pipeline.Pipeline` with the committed stage 1})."""
    out = {}
    for name, run in pipelines.items():
        result = run(images, frame_calib, stereo)
        out.update({"M_in": result.m_in, "M_out": result.m_out, name: result.labels})
    return out


def score_frame(preds: dict, truth: np.ndarray, observed: np.ndarray, view: np.ndarray) -> dict:
    """{region: {prediction: partial_truth_scores}} of one frame, in its view and over the grid."""
    return {region: {name: lidar.partial_truth_scores(p, truth, observed, mask) for name, p in preds.items()}
            for region, mask in zip(REGIONS, (view, None))}


def pooled(per_frame: list[dict], region: str) -> dict:
    """{prediction: pool_partial_scores over the frames} for one region."""
    names = per_frame[0][region]
    return {name: lidar.pool_partial_scores(f[region][name] for f in per_frame) for name in names}


def pct(x: float) -> str:
    return "–" if np.isnan(x) else f"{100 * x:.2f}"


def sequence_tables(by_sequence: dict[str, dict], frames_of: dict[str, list[int]], names: list[str]) -> str:
    """Two Markdown tables, a row per sequence: class accuracy at the labelled voxels, then the
    recall of the observed voxels (percent)."""
    semantic = [n for n in names if n not in OCCUPANCIES]
    lines = [f"| sequence | frames | labelled voxels | {' | '.join(semantic)} |",
             "|---|---|---:|" + "---:|" * len(semantic)]
    for seq, scores in by_sequence.items():
        cells = " | ".join(pct(scores[n]["labelled_accuracy"]) for n in semantic)
        frames = ", ".join(kitti.frame_name(f) for f in frames_of[seq])
        lines.append(f"| {seq} | {frames} | {scores[semantic[0]]['n_labelled']} | {cells} |")
    lines += ["", f"| sequence | observed voxels | {' | '.join(names)} |", "|---|---:|" + "---:|" * len(names)]
    for seq, scores in by_sequence.items():
        cells = " | ".join(pct(scores[n]["observed_recall"]) for n in names)
        lines.append(f"| {seq} | {scores[names[0]]['n_observed']} | {cells} |")
    return "\n".join(lines)


def as_json(x):
    """Numbers of a score dict as JSON values: nan -> None, numpy scalars -> Python."""
    x = float(x) if isinstance(x, (float, np.floating)) else int(x)
    return None if isinstance(x, float) and np.isnan(x) else (round(x, 6) if isinstance(x, float) else x)


def summary(scores: dict) -> dict:
    return {key: as_json(scores[key]) for key in COUNT_KEYS}


def per_class(scores: dict[str, dict]) -> dict:
    """{"n_labelled": {class: n}, prediction: {class: accuracy or None}} for classes 1..19."""
    first, classes = next(iter(scores.values())), range(1, kitti.N_CLASSES)
    out = {"n_labelled": {kitti.CLASS_NAMES[c]: int(first["n_labelled_per_class"][c]) for c in classes}}
    for name, s in scores.items():
        if not s["is_occupancy"]:
            out[name] = {kitti.CLASS_NAMES[c]: as_json(s["accuracy_per_class"][c]) for c in classes}
    return out


def git_commit() -> dict:
    """The commit the script ran at, and whether the working tree had changes (None without git)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True,
                               text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "tree_modified": None}
    return {"commit": head.stdout.strip(), "tree_modified": bool(dirty.stdout.strip())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shared", type=Path, default=None,
                        help=f"a root with more real frames (default {DEFAULT_SHARED}, skipped when missing; "
                             "a root given here must exist)")
    parser.add_argument("--json", type=Path, default=None, help="write the real frames' numbers here as JSON")
    args = parser.parse_args()
    shared = args.shared
    if shared is None:
        shared = DEFAULT_SHARED if DEFAULT_SHARED.is_dir() else None
    elif not shared.is_dir():
        raise SystemExit(f"--shared {shared}: not a folder")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    print(f"machine: {machine()}; one thread\n")
    real = real_frames(resources.real_root(), shared)
    frames_of = defaultdict(list)  # sequence -> its frames
    for _, s, f in real:
        frames_of[s].append(f)
    print(f"real frames: {len(real)} ({', '.join(frame_label(s, f) for _, s, f in real)}); bundled: "
          f"{resources.real_root()}; shared: {shared or 'none'}\n")
    sample = resources.sample_root()
    stage1 = pipeline.load_model(resources.checkpoint_path("stage1_tiny"))
    pipelines = {name: pipeline.Pipeline(pipeline.load_model(resources.checkpoint_path(ckpt)), stage1)
                 for name, ckpt in MODELS}

    # 1. every real frame: shift check, stereo depth, predictions and their scores (grids dropped after each)
    shift_rows, depth_rows, shift_json, depth_json = [], [], [], {}
    real_scores, depth_pixels = [], defaultdict(list)  # per frame; sequence -> (stereo, true) at true pixels
    for root, s, f in real:
        name = frame_label(s, f) + (" (bundled)" if root == resources.real_root() else "")
        frame = lidar.read_frame(root, s, f)
        truth, observed = frame.partial_truth()
        bin_path = kitti.frame_path(root, s, kitti.VOXELS, f, ".bin")
        if bin_path.is_file():
            shifted, ious = lidar.first_release_shift(kitti.read_bin(bin_path), observed)
            shift_rows.append(f"| {name} | {frame.left.shape[1]} x {frame.left.shape[0]} | {ious['as_read']:.3f} | "
                              f"{ious['converted']:.3f} | {shifted} |")
            shift_json.append({"frame": frame_label(s, f), "as_read": round(ious["as_read"], 4),
                               "converted": round(ious["converted"], 4), "first_release": bool(shifted)})
        else:
            shift_rows.append(f"| {name} | {frame.left.shape[1]} x {frame.left.shape[0]} | – | – | "
                              f"no {bin_path.name} |")
        stereo = depth.stereo_depth(frame.left, frame.right, frame.calib["P2"], frame.calib["P3"])
        true = frame.lidar_depth()  # (H, W) at the frame's own image size
        depth_rows.append(depth_row(f"real {name}", stereo, true))
        depth_pixels[s].append((stereo[true > 0], true[true > 0]))
        e = depth.depth_errors(stereo, true)
        depth_json[frame_label(s, f)] = {k: round(v, 4) for k, v in e.items()}
        preds = predictions(frame.calib, [frame.left], stereo, pipelines)
        real_scores.append(score_frame(preds, truth, observed, frame.in_view()))

    # 2. the generated frames, scored the same way
    gen_scores = []
    for f in kitti.labelled_frames(sample, "00"):
        calib = kitti.read_calib(kitti.sequence_dir(sample, "00") / "calib.txt")
        stereo = kitti.read_depth(kitti.frame_path(sample, "00", kitti.DEPTH, f, ".npy"), crop=False)
        true = kitti.read_depth(kitti.frame_path(sample, "00", kitti.DEPTH_TRUE, f, ".npy"), crop=False)
        depth_rows.append(depth_row(f"generated 00/{kitti.frame_name(f)}", stereo, true))
        observed = kitti.read_bin(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".bin"))
        target = kitti.completion_target(kitti.read_label(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".label")),
                                         kitti.read_bin(kitti.frame_path(sample, "00", kitti.VOXELS, f, ".invalid")))
        left = kitti.read_image(kitti.frame_path(sample, "00", kitti.IMAGES_LEFT, f, ".png"), crop=False)
        preds = predictions(calib, [left], stereo, pipelines)
        view = lidar.in_view(calib["P2"], calib["Tr"], kitti.IMAGE_CROP)
        gen_scores.append(score_frame(preds, lidar.observed_target(target, observed), observed, view))

    # 3. the tables
    print("## The first release's shift (scan voxelized vs voxels/NNNNNN.bin, IoU)\n")
    print("| frame | image (cols x rows) | as read | converted (np.roll -1) | first release |\n|---|---|---:|---:|---|")
    print("\n".join(shift_rows))

    bins = " | ".join(f"{a}–{b} m" for a, b in zip(BIN_EDGES[:-1], BIN_EDGES[1:]))
    header = f"| {{}} | AbsRel | RMSE m | δ<1.25 | {bins} |\n|---|---:|---:|---:|" + "---:|" * (len(BIN_EDGES) - 1)
    print("\n## Stereo depth (SGBM, `depth.stereo_depth`) against the truth\n")
    print("Real: against the scan projected into camera 2 (`lidar.depth_map`, sparse), with each sequence's own P2, "
          "P3 and Tr, at its own image size. Generated: against the renderer's depth (`depth_true/`, dense). Median "
          "absolute error per bin of true depth, metres.\n")
    print(header.format("frame"))
    print("\n".join(depth_rows))
    print("\nReal frames per sequence (the pixels with a LiDAR depth of its frames pooled):\n")
    print(header.format("sequence"))
    for s, pairs in depth_pixels.items():
        print(depth_row(s, np.concatenate([p for p, _ in pairs]), np.concatenate([t for _, t in pairs])))
    all_pairs = [pair for pairs in depth_pixels.values() for pair in pairs]
    print(depth_row(f"all {len(real)} frames", np.concatenate([p for p, _ in all_pairs]),
                    np.concatenate([t for _, t in all_pairs])))

    names = list(real_scores[0][REGIONS[0]])
    real_pooled = {region: pooled(real_scores, region) for region in REGIONS}
    by_sequence = {region: {s: pooled([sc for (_, s2, _), sc in zip(real, real_scores) if s2 == s], region)
                            for s in frames_of} for region in REGIONS}
    note = ("Recall of the voxels the scan hit and class accuracy at its labelled voxels: not the benchmark's IoU. "
            "Frames pooled by their voxel counts. Classes with no labelled voxel: –.\n")
    for region in REGIONS:
        print(f"\n## Partial-truth scores, real frames ({len(real)}, {len(frames_of)} sequences) pooled, {region}, "
              "percent\n")
        print(note)
        print(lidar.format_partial_scores(real_pooled[region], min_voxels=0))
    for region in REGIONS:
        print(f"\n## Partial-truth scores per sequence, real frames, {region}, percent\n")
        print("Class accuracy at the labelled voxels (first table), recall of the observed voxels (second).\n")
        print(sequence_tables(by_sequence[region], frames_of, names))
    view = real_pooled[REGIONS[0]]
    print(f"\nStage 1 on the real frames, pooled in camera 2's view: recall of the scans' voxels M_in "
          f"{view['M_in']['observed_recall']:.3f}, M_out {view['M_out']['observed_recall']:.3f} (M_out fills "
          f"{view['M_out']['predicted_share']:.3f} of the view, M_in {view['M_in']['predicted_share']:.3f}); "
          f"over the whole grid M_in {real_pooled[REGIONS[1]]['M_in']['observed_recall']:.3f}, M_out "
          f"{real_pooled[REGIONS[1]]['M_out']['observed_recall']:.3f}.")
    for region in REGIONS:
        print(f"\n## Partial-truth scores, generated frames ({len(gen_scores)}), {region}, percent\n")
        print(note)
        print(lidar.format_partial_scores(pooled(gen_scores, region)))
    seconds = time.perf_counter() - t0
    print(f"\ndone in {seconds:.1f} s")

    # 4. the JSON for notebooks and tests
    if args.json is not None:
        regions = {}
        for region, key in zip(REGIONS, ("in_view", "whole_grid")):
            regions[key] = {
                "pooled": {n: summary(s) for n, s in real_pooled[region].items()},
                "per_sequence": {s: {"frames": frames_of[s], **{n: summary(sc) for n, sc in scores.items()}}
                                 for s, scores in by_sequence[region].items()},
                "per_class": per_class(real_pooled[region]),
            }
        payload = {
            "command": " ".join(["python", "benchmarks/bench_real.py", *sys.argv[1:]]), **git_commit(),
            "machine": machine(), "threads": 1, "seconds": round(seconds, 1),
            "what": "partial-truth scores of the real frames against their LiDAR scans (lidar.partial_truth_scores), "
                    "not the benchmark's IoU; fractions; frames pooled by voxel counts; in_view: each frame's camera "
                    "2 view (370 x 1220 crop); M_in and M_out are occupancies (no class accuracy)",
            "frames": [frame_label(s, f) for _, s, f in real],
            "models": dict(MODELS),
            **regions,
            "shift": shift_json,
            "depth_per_frame": depth_json,
        }
        files.atomic_write(args.json, lambda tmp: Path(tmp).write_text(json.dumps(payload, indent=1) + "\n"))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
