"""The three implementations of the deformable attention core (Eq. 3): forward + backward time
and the memory the call adds, at the sizes the model runs.

    python benchmarks/bench_attention_core.py [--threads 1] [--repeats 3]

Cases: (a) 3D self-attention, the paper's 128 x 128 x 16 query grid as values and as
queries (262,144), at the tiny model's widths (M = 4 heads, P = 4 points, D = 8 channels
per head); (b) 2D cross-attention at the paper's size, one level of 24 x 77 image
features, M = 8, P = 8, D = 16, Nq = 28,706 (the occupancy proposals of a sample frame);
(c) the same at the tiny widths. The three cores of `attention_core.CORES`: "reference"
(grid_sample), "fast" (embedding_bag) and "compiled" (the C++ kernel, CPU only; its build is
not timed). Locations are uniform over the map, weights a softmax
over P, batch 1; the time is one call, its output's backward (a fixed random gradient)
included, median of --repeats.

Every measurement runs in a fresh child process, one at a time, so no memory is reused
from an earlier one. CPU memory is read from /proc/self/status: the peak resident set
is reset just before the call (benchmarks/measure.py), and "memory" is the most the
process held during the call minus what it held just before: the output, the
gradients of the three inputs and every intermediate, not the inputs themselves (the
most over the repeats). On CUDA (measured as well when a GPU is there) the time is taken
between torch.cuda.synchronize() calls after one warm-up call, and the memory is
torch.cuda.max_memory_allocated() over the allocation before the call.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import statistics
import time
from pathlib import Path

import torch

from measure import in_child, machine, peak_mb, reset_peak

from voxformer_edu.attention_core import deformable_attention_core, deformable_attention_core_3d
from voxformer_edu.ops import compiled

REPO = Path(__file__).resolve().parent.parent
CASES = {  # name: (spatial shape, Nq, M heads, P points, D channels per head)
    "3D (trilinear)": ((128, 128, 16), 128 * 128 * 16, 4, 4, 8),
    "2D (bilinear)": ((24, 77), 28_706, 8, 8, 16),
    "2D (bilinear), tiny widths": ((24, 77), 28_706, 4, 4, 8),
}
OPS = {2: deformable_attention_core, 3: deformable_attention_core_3d}  # dims: op


# ----------------------------------------------------------------------------------------
# One measurement, in a child process


def inputs(case: str, device: str) -> tuple[torch.Tensor, ...]:
    """value, spatial_shapes, locations, weights (the three float ones requiring grad) and
    the output gradient of one case, seeded."""
    shape, n_queries, M, P, D = CASES[case]
    g = torch.Generator().manual_seed(0)
    value = torch.randn(1, math.prod(shape), M, D, generator=g)  # (N, S, M, D)
    spatial_shapes = torch.tensor([shape])  # (L, dims)
    locations = torch.rand(1, n_queries, M, 1, P, len(shape), generator=g)  # (N, Lq, M, L, P, dims)
    weights = torch.randn(1, n_queries, M, 1, P, generator=g).softmax(-1)  # (N, Lq, M, L, P)
    grad = torch.randn(1, n_queries, M * D, generator=g)  # (N, Lq, M·D)
    tensors = [t.to(device) for t in (value, spatial_shapes, locations, weights, grad)]
    for t in (tensors[0], tensors[2], tensors[3]):
        t.requires_grad_()
    return tuple(tensors)


def step(op, value, spatial_shapes, locations, weights, grad) -> None:
    """One forward + backward; the gradients land in the inputs' .grad."""
    op(value, spatial_shapes, locations, weights).backward(grad)


def cost(case: str, formulation: str, device: str, repeats: int) -> dict:
    """Median time (s) and most memory added (MiB) of `repeats` forward + backward calls."""
    value, spatial_shapes, locations, weights, grad = inputs(case, device)
    if formulation == "compiled" and compiled.compiled_kernel() is None:  # built (or loaded from the cache) before timing
        raise RuntimeError("the compiled kernel cannot be built here")
    op = functools.partial(OPS[len(CASES[case][0])], core=formulation)
    times, added = [], []
    if device == "cuda":
        step(op, value, spatial_shapes, locations, weights, grad)  # warm-up: kernels, allocator
    for _ in range(repeats):
        for t in (value, locations, weights):
            t.grad = None
        if device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            before = torch.cuda.memory_allocated()
            t0 = time.perf_counter()
            step(op, value, spatial_shapes, locations, weights, grad)
            torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
            added.append((torch.cuda.max_memory_allocated() - before) / 2**20)
        else:
            before = reset_peak()
            t0 = time.perf_counter()
            step(op, value, spatial_shapes, locations, weights, grad)
            times.append(time.perf_counter() - t0)
            added.append(peak_mb() - before)
    return {"time": statistics.median(times), "memory": max(added)}


def measure(task: dict, args) -> dict:
    """One child process per measurement; never more than one at a time."""
    return in_child(__file__, "--child", json.dumps(task), "--threads", str(args.threads), "--repeats", str(args.repeats))


# ----------------------------------------------------------------------------------------
# The table


def size_label(case: str) -> str:
    shape, n_queries, M, P, D = CASES[case]
    return f"{' x '.join(map(str, shape))}, Nq = {n_queries:,}, M = {M}, P = {P}, D = {D}"


def row(case: str, device: str, args) -> str:
    formulations = ("reference", "fast") + (("compiled",) if device == "cpu" else ())
    r = {f: measure({"case": case, "formulation": f, "device": device}, args) for f in formulations}
    name = f"{case}, {device.upper() if device == 'cuda' else 'CPU'}"
    ref = r["reference"]
    if "error" in ref:
        return f"| {name} | {size_label(case)} | {ref['error']} |" + " – |" * 9

    def cells(f: str) -> str:  # time, speed-up, memory, memory ratio of one fast formulation
        if f not in r:
            return "– | – | – | –"
        if "error" in r[f]:
            return f"{r[f]['error']} | – | – | –"
        t, mem = r[f]["time"], r[f]["memory"]
        return f"{t:.3f} s | {ref['time'] / t:.2f}x | {mem:.0f} MiB | {mem / max(ref['memory'], 1e-9):.2f}"

    return (f"| {name} | {size_label(case)} | {ref['time']:.3f} s | {ref['memory']:.0f} MiB "
            f"| {cells('fast')} | {cells('compiled')} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of every child")
    parser.add_argument("--repeats", type=int, default=3, help="calls per measurement (median time)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:  # a fresh process per measurement
        task = json.loads(args.child)
        torch.set_num_threads(args.threads)
        print(json.dumps(cost(task["case"], task["formulation"], task["device"], args.repeats)))
        return

    t0 = time.perf_counter()
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    print(f"Machine: {machine()}; {args.threads} torch threads; load average {os.getloadavg()[0]:.1f} at the start")
    if "cuda" in devices:
        print(f"GPU: {torch.cuda.get_device_name()}")
    print(f"\nDeformable attention core (Eq. 3), forward + backward, batch 1, median of {args.repeats} calls, each "
          "core in a fresh process (deformable_attention_core* with core=...). Reference: grid_sample per level "
          "and a weighted sum of the samples; fast: embedding_bag over the corners with a custom backward; "
          "compiled: the C++ kernel. Memory: the most the call adds (output, input gradients and "
          "intermediates); speed-ups and ratios against the reference.\n")
    print("| op | size | reference time | reference memory | fast time | speed-up | fast memory | ratio "
          "| compiled time | speed-up | compiled memory | ratio |")
    print("|---" * 12 + "|")
    for device in devices:
        for case in CASES:
            print(row(case, device, args), flush=True)
    print(f"\n(benchmark took {(time.perf_counter() - t0) / 60:.1f} min; load average {os.getloadavg()[0]:.1f} at the end)")


if __name__ == "__main__":
    main()
