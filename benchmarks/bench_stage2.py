"""Stage 2 measured: the deformable attention core against the number of queries, the
paper's Table 4 (training memory by query proposal) on our code, one inference pass at
paper size, and the parameter count per module. Prints Markdown tables for the README.

    python benchmarks/bench_stage2.py [--threads 2] [--repeats 3] [--limit-gib 20]

Every measurement runs in a fresh child process, so no memory is reused from an earlier
one, and the child caps its own address space at --limit-gib before it allocates: a case
that needs more fails inside the child with an allocation error and is reported as
"> 20 GiB" instead of waking the kernel's OOM killer. The children run one at a time.

Memory is read from /proc/self/status: the peak resident set (VmHWM) is reset through
/proc/self/clear_refs just before the measured call, so "peak" is the most memory the
process held during that call, and "added" is that peak minus the resident set just
before it. This is CPU memory: the paper's Table 4 reports GPU memory, where the model,
its gradients and the optimiser state are counted the same way but the allocator and
the kernels differ, so compare the trend, not the absolute figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from measure import in_child, machine, peak_mb, reset_peak

from voxformer_edu import data, geometry, kitti, losses, model, pipeline, queries
from voxformer_edu.attention import deformable_attention_core, deformable_attention_core_3d
from voxformer_edu.data import SemanticKittiSSC
from voxformer_edu.geometry import Camera
from voxformer_edu.grid import QUERY_GRID

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "data_samples"
STAGE1 = REPO / "checkpoints" / "stage1_tiny" / "model.pt"
NQ = 128 * 128 * 16  # the paper's query grid
M, P, D = 8, 8, 16  # heads, points per head, channels per head (d = 128)
IMAGE_FEATURES = (24, 77)  # F^2D of a 370 x 1220 image at stride 16
# The paper's Table 4: training memory (GB, GPU) per query proposal.
PAPER_MEMORY = {"dense": 18.5, "random 90 %": 18.2, "random 50 %": 16.3, "random 10 %": 14.4, "occupancy": 14.6}
PAPER_PARAMETERS = 57.90e6  # Table 7, 1/16 features
DOES_NOT_FIT = "does not fit"


# ----------------------------------------------------------------------------------------
# The measurements, each run in a child process


def core_cost(dims: int, n_queries: int, repeats: int) -> dict:
    """Forward of the deformable attention core at paper settings, no gradients.

    2D: one level of 24 x 77 image features; 3D: the 128 x 128 x 16 voxel volume as
    values. Sampling locations are uniform over the map, weights a softmax over P.
    """
    g = torch.Generator().manual_seed(0)
    shape = IMAGE_FEATURES if dims == 2 else (128, 128, 16)
    S = int(np.prod(shape))
    value = torch.randn(1, S, M, D, generator=g)  # (N, S, M, D)
    spatial_shapes = torch.tensor([shape])  # (L, dims)
    locations = torch.rand(1, n_queries, M, 1, P, dims, generator=g)  # (N, Lq, M, L, P, dims)
    weights = torch.randn(1, n_queries, M, 1, P, generator=g).softmax(-1)  # (N, Lq, M, L, P)
    core = deformable_attention_core if dims == 2 else deformable_attention_core_3d
    times, peaks, added = [], [], []
    with torch.no_grad():
        for _ in range(repeats):
            before = reset_peak()
            t0 = time.perf_counter()
            out = core(value, spatial_shapes, locations, weights)  # (N, Lq, M·D)
            times.append(time.perf_counter() - t0)
            peaks.append(peak_mb())
            added.append(peaks[-1] - before)
            del out
    return {"time": statistics.median(times), "peak": max(peaks), "added": max(added)}


def _frame0(depth: bool) -> dict:
    """Frame 0 of the sample as a batch of 1; with `depth`, also M_in from its stereo depth (Eq. 1)."""
    item = SemanticKittiSSC(SAMPLE, ["00"], depth_dir="depth" if depth else None)[0]
    m_in = geometry.depth_to_m_in(item["depth"], item["P2"], item["Tr"]) if depth else None
    return {
        "images": torch.from_numpy(item["images"])[None],  # (1, 1, 370, 1220, 3) uint8
        "camera": Camera.from_calib(item, kitti.IMAGE_CROP, item["lidar_to_frame"]),  # B = 1, T = 1
        "target": torch.from_numpy(item["target"])[None],  # (1, 256, 256, 32) uint8
        "m_in": m_in,  # bool (256, 256, 32) or None
    }


def _proposals(strategy: str, ratio: float | None, frame: dict) -> queries.Proposals:
    """Proposals on the 128 x 128 x 16 query grid for frame 0 of the sample."""
    grid = torch.zeros(1, *QUERY_GRID.shape, dtype=torch.bool)
    if strategy != "occupancy":
        return queries.propose(grid, strategy, ratio, generator=torch.Generator().manual_seed(0))
    # Stage 1 on the frame's stereo depth: the committed Θ_occ applied to M_in.
    m_out = data.m_out_of(pipeline.load_model(STAGE1, kind="occupancy"), frame["m_in"])  # (128, 128, 16)
    return queries.propose(torch.from_numpy(m_out)[None])


def stage2_cost(strategy: str, ratio: float | None, training: bool) -> dict:
    """One stage-2 step at paper size on frame 0 of the sample, batch 1.

    training: forward + the stage-2 loss (class-weighted CE + sem_scal + geo_scal) +
    backward + gradient clipping at 35 + one AdamW step, the model in train mode.
    Otherwise: one forward under torch.no_grad(), the model in eval mode.
    """
    torch.manual_seed(0)
    frame = _frame0(depth=strategy == "occupancy")
    proposals = _proposals(strategy, ratio, frame)
    net = model.VoxFormer(model.VoxFormerConfig.paper())  # random weights
    inputs = (frame["images"], frame["camera"], proposals)
    result = {"proposals": int(proposals.count[0])}
    phase = ["forward"]  # where the step is, for a case that runs out of memory
    try:
        if training:
            net.train()
            params = [p for p in net.parameters() if p.requires_grad]
            optimiser = torch.optim.AdamW(params, lr=2e-4, weight_decay=0.01)
            weights = losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES)
            target = frame["target"]
            before = reset_peak()
            t0 = time.perf_counter()
            logits = net(*inputs)  # (1, 20, 256, 256, 32)
            phase[0] = "loss"
            loss = losses.ssc_loss(logits, target, weights)["loss"]
            phase[0] = "backward"
            loss.backward()
            phase[0] = "optimiser step"
            torch.nn.utils.clip_grad_norm_(params, 35.0)
            optimiser.step()
        else:
            net.eval()
            before = reset_peak()
            t0 = time.perf_counter()
            with torch.no_grad():
                logits = net(*inputs)  # (1, 20, 256, 256, 32)
    except (MemoryError, RuntimeError) as exc:
        if _out_of_memory(exc):
            return {"error": DOES_NOT_FIT, "phase": phase[0], "peak": peak_mb(), "proposals": result["proposals"]}
        raise
    result.update(time=time.perf_counter() - t0, peak=peak_mb(), added=peak_mb() - before, before=before)
    return result


def _out_of_memory(exc: BaseException) -> bool:
    """An allocation refused under the address-space cap (torch's CPU allocator raises RuntimeError)."""
    return isinstance(exc, MemoryError) or "can't allocate memory" in str(exc)


def child(task: dict, limit_gib: float, threads: int) -> None:
    """Run one measurement under an address-space cap; print one JSON line."""
    limit = int(limit_gib * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    torch.set_num_threads(threads)
    try:
        if task["kind"] == "core":
            out = core_cost(task["dims"], task["n_queries"], task["repeats"])
        else:
            out = stage2_cost(task["strategy"], task["ratio"], task["training"])
    except (MemoryError, RuntimeError) as exc:
        if not _out_of_memory(exc):
            raise
        out = {"error": DOES_NOT_FIT}
    print(json.dumps(out))


def measure(task: dict, args) -> dict:
    """One child process per measurement; never more than one at a time."""
    return in_child(__file__, "--child", json.dumps(task), "--threads", str(args.threads), "--limit-gib", str(args.limit_gib))


# ----------------------------------------------------------------------------------------
# Tables


def gib(mb: float) -> str:
    return f"{mb / 1024:.2f} GiB"


def core_table(args) -> list[str]:
    rows = [
        f"Deformable attention core (Eq. 3), forward without gradients, M = {M} heads, P = {P} points, "
        f"D = {D} channels per head (d = 128), batch 1; median of {args.repeats} runs, {args.threads} threads. "
        "2D: one level of 24 x 77 image features (1,848 values); 3D: the 128 x 128 x 16 volume as values "
        "(262,144), trilinear. Memory: the most the call adds to the process (its inputs excluded).",
        "",
        "| op | Nq | % of 262,144 | time | time / Nq | memory added | memory / Nq |",
        "|---|---|---|---|---|---|---|",
    ]
    for dims in (2, 3):
        for fraction in (0.1, 0.2, 0.5, 1.0):
            n = int(fraction * NQ + 0.5)
            r = measure({"kind": "core", "dims": dims, "n_queries": n, "repeats": args.repeats}, args)
            name = "2D (bilinear)" if dims == 2 else "3D (trilinear)"
            if "error" in r:
                limit = f"> {args.limit_gib:g} GiB" if r["error"] == DOES_NOT_FIT else r["error"]
                rows.append(f"| {name} | {n:,} | {100 * fraction:.0f} % | – | – | {limit} | – |")
                continue
            rows.append(f"| {name} | {n:,} | {100 * fraction:.0f} % | {r['time']:.2f} s | {1e6 * r['time'] / n:.2f} µs "
                        f"| {r['added']:.0f} MiB | {1024 * r['added'] / n:.2f} KiB |")
    return rows


def stage2_table(args) -> list[str]:
    cases = [("dense", "dense", None), ("random 90 %", "random", 0.9), ("random 50 %", "random", 0.5),
             ("random 10 %", "random", 0.1), ("occupancy", "occupancy", None)]
    rows = [
        "The paper's Table 4 on our code: one stage-2 training step at paper size (VoxFormerConfig.paper(), "
        "random weights, ResNet-50 stem and layer1 frozen as in the release), batch 1, frame 0 of the sample "
        "(its image and its 256 x 256 x 32 ground truth): forward, class-weighted CE + sem_scal + geo_scal, "
        f"backward, clipping at 35, one AdamW step. **Measured on CPU** ({args.threads} threads), one step in a fresh "
        "process; the paper's figures are GPU memory. Occupancy: the proposals of the committed stage-1 network "
        "(checkpoints/stage1_tiny/model.pt) on frame 0's stereo depth. Peak: the process's peak resident memory "
        "during the step (model, gradients, optimiser state, activations); added: peak minus the memory held "
        "before the step (model and inputs).",
        "",
        "| queries | Np | ratio | time | peak memory | added by the step | paper (GPU) |",
        "|---|---|---|---|---|---|---|",
    ]
    limit = f"> {args.limit_gib:g} GiB"
    for label, strategy, ratio in cases:
        r = measure({"kind": "stage2", "strategy": strategy, "ratio": ratio, "training": True}, args)
        paper = f"{PAPER_MEMORY[label]} G"
        if "error" in r:
            if r["error"] == DOES_NOT_FIT and "phase" in r:
                rows.append(f"| {label} | {r['proposals']:,} | {100 * r['proposals'] / NQ:.1f} % | – | {limit} (refused "
                            f"in the {r['phase']} at {gib(r['peak'])} resident) | – | {paper} |")
            elif r["error"] == DOES_NOT_FIT:  # refused while building the model or the inputs
                rows.append(f"| {label} | – | – | – | {limit} | – | {paper} |")
            else:
                rows.append(f"| {label} | – | – | – | {r['error']} | – | {paper} |")
            continue
        rows.append(f"| {label} | {r['proposals']:,} | {100 * r['proposals'] / NQ:.1f} % | {r['time']:.1f} s "
                    f"| {gib(r['peak'])} | {gib(r['added'])} | {paper} |")

    r = measure({"kind": "stage2", "strategy": "occupancy", "ratio": None, "training": False}, args)
    rows += ["", "One forward pass at paper size under torch.no_grad() (eval mode, occupancy proposals, frame 0), "
             f"measured on CPU ({args.threads} threads):", "",
             "| pass | Np | time | peak memory | added by the pass | fits 24 GB |", "|---|---|---|---|---|---|"]
    if "error" in r:
        shown = limit if r["error"] == DOES_NOT_FIT else r["error"]
        rows.append(f"| forward, no_grad | – | – | {shown} | – | – |")
    else:
        fits = "yes" if r["peak"] * 2**20 < 24e9 else "no"
        rows.append(f"| forward, no_grad | {r['proposals']:,} | {r['time']:.1f} s | {gib(r['peak'])} "
                    f"| {gib(r['added'])} | {fits} |")
    return rows


def parameter_rows() -> list[str]:
    table = model.parameter_table(model.VoxFormer(model.VoxFormerConfig.paper()))
    layer4 = model.RESNET50_LAYER4_PARAMETERS
    rows = ["Parameters of the paper preset (model.parameter_table); the paper reports 57.90 M (Table 7), which "
            "counts ResNet-50's layer4: built by the release, never used, not built here.", "",
            "| module | parameters |", "|---|---|"]
    rows += [f"| {name} | {count:,} |" for name, count in table.items() if name != "total"]
    with_layer4 = table["total"] + layer4
    rows += [f"| **total built and used** | **{table['total']:,}** ({table['total'] / 1e6:.2f} M) |",
             f"| + ResNet-50 layer4 (unused) | {layer4:,} |",
             f"| total as the paper counts | {with_layer4:,} ({with_layer4 / 1e6:.2f} M; paper 57.90 M, "
             f"{100 * (with_layer4 / PAPER_PARAMETERS - 1):+.2f} %) |"]
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--repeats", type=int, default=3, help="runs of the attention core per size (median)")
    parser.add_argument("--limit-gib", type=float, default=20.0, help="address-space cap of every child")
    parser.add_argument("--skip-training", action="store_true", help="only the attention core and the parameters")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:  # a fresh process per measurement
        child(json.loads(args.child), args.limit_gib, args.threads)
        return

    t0 = time.perf_counter()
    load = os.getloadavg()[0]
    print(f"Machine: {machine()}; {args.threads} torch threads; load average {load:.1f} at the start\n")
    print("\n".join(core_table(args)), end="\n\n")
    if not args.skip_training:
        print("\n".join(stage2_table(args)), end="\n\n")
    print("\n".join(parameter_rows()))
    print(f"\n(benchmark took {(time.perf_counter() - t0) / 60:.1f} min; load average {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    main()
