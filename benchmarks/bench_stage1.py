"""Stage 1 measured: the occupancy network's correction vs raw depth, the proposal ratio,
and Θ_occ's forward time and memory. Prints Markdown tables for the README.

    python benchmarks/bench_stage1.py --checkpoint checkpoints/stage1_tiny/model.pt \
        --dataset data/synth --sequences 08

The validation sequence is generated when missing (`voxformer-edu synth --out data/synth
--sequences 1 --frames 50 --seed 2 --first 8`, stereo depth included).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from measure import machine, peak_mb, reset_peak

from voxformer_edu import checkpoint, data, evaluation, kitti, pipeline, queries, synth
from voxformer_edu.occupancy import OccupancyConfig, OccupancyNet, predict_occupancy


def ensure_validation(root: Path, sequence: str, frames: int, seed: int) -> None:
    seq_dir = kitti.sequence_dir(root, sequence)
    if (seq_dir / "voxels").is_dir():
        return
    synth.generate(root, 1, frames, seed, first_sequence=int(sequence), stereo=True)


def forward_cost(preset: str, threads: int, repeats: int) -> tuple[float, float]:
    """Median forward time (s) of one 256x256x32 frame, and the most resident memory a
    forward pass adds (MB): the kernel's high-water mark over the resident set before it."""
    torch.set_num_threads(threads)
    net = OccupancyNet(getattr(OccupancyConfig, preset)()).eval()
    m_in = torch.rand(1, 256, 256, 32) < 0.02
    times, added = [], []
    with torch.no_grad():
        net(m_in)  # warm-up
        for _ in range(repeats):
            before = reset_peak()
            t0 = time.perf_counter()
            net(m_in)
            times.append(time.perf_counter() - t0)
            added.append(peak_mb() - before)
    return statistics.median(times), max(added)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default="checkpoints/stage1_tiny/model.pt")
    parser.add_argument("--dataset", default="data/synth")
    parser.add_argument("--sequences", nargs="+", default=["08"])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--cost-only", nargs=2, metavar=("PRESET", "THREADS"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.cost_only:  # a fresh process per measurement, so no earlier run's memory is reused
        print(*forward_cost(args.cost_only[0], int(args.cost_only[1]), args.repeats))
        return
    for seq in args.sequences:
        ensure_validation(Path(args.dataset), seq, frames=50, seed=2)
    state = checkpoint.load_checkpoint(args.checkpoint)
    model = pipeline.load_model(args.checkpoint, kind="occupancy")
    frames = data.Stage1Frames(args.dataset, args.sequences, progress=False)
    scores = evaluation.evaluate_stage1(model, frames)

    print(f"Machine: {machine()}\n")
    print(f"Stage-1 completion at 1:2 (128 x 128 x 16) on sequence(s) {', '.join(args.sequences)}, "
          f"{len(frames)} labelled frames; checkpoint {args.checkpoint} ({state['step']} steps)\n")
    print("| range | M_in IoU | M_in precision | M_in recall | M_out IoU | M_out precision | M_out recall |")
    print("|---|---|---|---|---|---|---|")
    for r in scores["m_in"]:
        a, b = scores["m_in"][r], scores["m_out"][r]
        print(f"| {r:g} m | {100 * a['iou']:.2f} | {100 * a['precision']:.2f} | {100 * a['recall']:.2f} "
              f"| {100 * b['iou']:.2f} | {100 * b['precision']:.2f} | {100 * b['recall']:.2f} |")

    model.eval()
    counts = []
    with torch.no_grad():
        for item in frames:
            m_out = predict_occupancy(model(torch.from_numpy(item["m_in"])[None]))
            counts.append(int(queries.propose(m_out).count[0]))
    nq = 128 * 128 * 16
    ratios = [c / nq for c in counts]
    print(f"\nProposal ratio Np/Nq: mean {100 * statistics.mean(ratios):.1f} %, "
          f"min {100 * min(ratios):.1f} %, max {100 * max(ratios):.1f} % (the paper: 10-20 %)\n")

    print("| Θ_occ forward, one frame | threads | time | peak memory of the forward pass |\n|---|---|---|---|")
    for preset in ("paper", "tiny"):
        params = sum(p.numel() for p in OccupancyNet(getattr(OccupancyConfig, preset)()).parameters())
        for threads in (1, 2):
            out = subprocess.run([sys.executable, __file__, "--cost-only", preset, str(threads), "--repeats",
                                  str(args.repeats)], check=True, capture_output=True, text=True).stdout.split()
            seconds, peak = float(out[0]), float(out[1])
            print(f"| {preset} ({params:,} parameters) | {threads} | {1000 * seconds:.0f} ms | {peak:.0f} MB |")


if __name__ == "__main__":
    main()
