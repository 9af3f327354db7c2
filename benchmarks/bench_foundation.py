"""Timings of the foundation (the generator, stereo depth, back-projection + voxelization,
each notebook) and the stereo depth errors on a generated sequence. Prints Markdown tables
(with the machine) for the README.

    python benchmarks/bench_foundation.py [--frames 20] [--repeats 5] [--skip-notebooks]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from measure import machine

from voxformer_edu import depth, geometry, kitti, synth

REPO = Path(__file__).resolve().parent.parent


def timed(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=20, help="frames of the timed synthetic sequence")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-notebooks", action="store_true")
    args = parser.parse_args()
    rows = []

    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        synth.generate(tmp, 1, args.frames, seed=123, progress=False)
        per_frame = (time.perf_counter() - t0) / args.frames
        rows.append(("synthetic frame (stereo pair + true depth + GT every 5th)", f"{per_frame:.2f} s/frame", f"{args.frames}-frame sequence"))

        seq_dir = kitti.sequence_dir(tmp, 0)
        calib = kitti.read_calib(seq_dir / "calib.txt")
        left = kitti.read_image(seq_dir / "image_2" / "000000.png", crop=False)
        right = kitti.read_image(seq_dir / "image_3" / "000000.png", crop=False)
        t = timed(lambda: depth.stereo_depth(left, right, calib["P2"], calib["P3"]), args.repeats)
        rows.append(("stereo depth (SGBM, 1241 x 376)", f"{statistics.median(t) * 1e3:.0f} ms/frame", f"median of {args.repeats}"))

        depth_rows = depth_table(seq_dir, calib)
        d = depth.stereo_depth(left, right, calib["P2"], calib["P3"])[: kitti.IMAGE_CROP[0], : kitti.IMAGE_CROP[1]]
        step = lambda: geometry.voxelize(geometry.depth_to_lidar(d, calib["P2"], calib["Tr"]))  # noqa: E731
        t = timed(step, args.repeats)
        rows.append(("Eq. 1 back-projection + voxelization to M_in", f"{statistics.median(t) * 1e3:.0f} ms/frame", f"median of {args.repeats}, numpy"))
        dt = torch.from_numpy(d)
        step_t = lambda: geometry.voxelize(geometry.depth_to_lidar(dt, calib["P2"], calib["Tr"]))  # noqa: E731
        t = timed(step_t, args.repeats)
        rows.append(("Eq. 1 back-projection + voxelization to M_in", f"{statistics.median(t) * 1e3:.0f} ms/frame", f"median of {args.repeats}, torch"))

    if not args.skip_notebooks:
        for nb in sorted((REPO / "notebooks").glob("*.ipynb")):
            t0 = time.perf_counter()
            subprocess.run(
                [sys.executable, "-m", "jupyter", "nbconvert", "--to", "notebook", "--execute", "--stdout", str(nb)],
                check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=nb.parent,
            )
            rows.append((f"notebook {nb.name}", f"{time.perf_counter() - t0:.1f} s", "nbconvert --execute, kernel start included"))

    print(f"Machine: {machine()}\n")
    print("| step | time | how |\n|---|---|---|")
    for row in rows:
        print("| " + " | ".join(row) + " |")
    print(f"\nStereo depth (SGBM) vs the true depth, labelled frames of a {args.frames}-frame sequence (seed 123):\n")
    print("\n".join(depth_rows))


def depth_table(seq_dir: Path, calib: dict) -> list[str]:
    """Markdown rows: AbsRel, RMSE, delta1, coverage, and the median error per distance bin."""
    preds, trues = [], []
    for f in kitti.labelled_frames(seq_dir.parent.parent, seq_dir.name):
        stem = kitti.frame_name(f)
        left = kitti.read_image(seq_dir / "image_2" / f"{stem}.png", crop=False)
        right = kitti.read_image(seq_dir / "image_3" / f"{stem}.png", crop=False)
        preds.append(depth.stereo_depth(left, right, calib["P2"], calib["P3"]))
        trues.append(kitti.read_depth(seq_dir / "depth_true" / f"{stem}.npy", crop=False))
    pred, true = np.stack(preds), np.stack(trues)
    e = depth.depth_errors(pred, true)
    rows = ["| AbsRel | RMSE (m) | δ < 1.25 | pixels with a depth |", "|---|---|---|---|",
            f"| {e['abs_rel']:.3f} | {e['rmse']:.2f} | {100 * e['delta1']:.1f} % | {100 * e['coverage']:.1f} % |", ""]
    centres, median, count = depth.error_by_distance(pred, true, edges=(0, 10, 20, 30, 40, 50, 60))
    rows += ["| true distance (m) | " + " | ".join(f"{c - 5:.0f}–{c + 5:.0f}" for c in centres) + " |",
             "|---|" + "---|" * len(centres),
             "| median abs. error (m) | " + " | ".join(f"{m:.2f}" for m in median) + " |",
             "| ÷ bin centre | " + " | ".join(f"{100 * m / c:.1f} %" for m, c in zip(median, centres)) + " |"]
    return rows


if __name__ == "__main__":
    main()
