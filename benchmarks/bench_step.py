"""One VoxFormer-S training step per CPU-sized preset, the budget of the retrained models.

    python benchmarks/bench_step.py [--threads 1] [--repeats 5] [--presets tiny small] [--cores fast compiled]

A step is what the trainer does per batch of one: the forward pass on frame 0 of the bundled
sample (its image, the committed stage-1 network's M_out, the 1:2 target), the release's
loss (`losses.ssc_loss`), backward, gradient clipping at 35 and one AdamW step, the model in
train mode (dropout on). Each preset runs in a fresh child process: two warm-up steps, then
the median of `--repeats` steps; the forward pass alone is timed the same way. Memory is the
child's peak resident set during the timed steps (VmHWM, reset just before them). Every
preset runs with each implementation of the attention core given (`--cores`, set as the
preset's `VoxFormerConfig.attention_core`; "fast" and "compiled" by default). A preset whose
image trunk is frozen to stride 16 (`lite0`, or `lite0_finetune` to block 7) runs with and
without the trainer's feature cache (`ImageBackbone.cache_features`: the warm-up steps fill
it, so the timed steps run only the trained stages and the FPN). Prints a Markdown table for
the README.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import torch

from measure import in_child, machine, peak_mb, reset_peak

from voxformer_edu import checkpoint, data, geometry, losses, pipeline
from voxformer_edu.attention_core import CORES
from voxformer_edu.backbone import ImageBackbone
from voxformer_edu.data import SemanticKittiSSC
from voxformer_edu.model import VoxFormerConfig
from voxformer_edu.ops import compiled
from voxformer_edu.resources import checkpoint_path, sample_root


def step_cost(kind: str, config, repeats: int, m_in_proposals: bool = False, cache: bool = True) -> dict:
    """Median step and forward times (s) and the peak memory (MiB) of one model.

    Args:
        kind: "voxformer-s", "voxformer-t" or "lmscnet" (a key of `checkpoint.MODELS`).
        config: its `VoxFormerConfig` or `OccupancyConfig`.
        repeats: timed steps (and forward passes) after two warm-up steps.
        m_in_proposals: VoxFormer proposed by raw-depth M_in pooled to 0.4 m, not M_out.
        cache: VoxFormer whose trunk is frozen to stride 16: keep the frozen stages' output per
            image as the trainer does (`ImageBackbone.cache_features`; the warm-up steps fill
            it); False runs the whole trunk every step.
    """
    torch.manual_seed(0)
    stage1 = pipeline.load_model(checkpoint_path("stage1_tiny"), kind="occupancy")
    net = checkpoint.build_model(kind, config).train()
    if cache:
        net.prepare_training()  # the frozen stages' feature cache, as the trainer attaches it
    source = {"stage1": stage1} if "m_out" in net.reads else {}
    frames = data.frames_for(net, sample_root(), ["00"], keys=(net.target_key,), progress=False, **source)
    batch = torch.utils.data.default_collate([frames[0]])
    if m_in_proposals:
        item = SemanticKittiSSC(sample_root(), ["00"], images=False, targets=False)[0]  # frame 0's depth map
        batch["m_out"] = geometry.downsample_occupancy(torch.from_numpy(data.m_in_of(item))[None])  # (1, 128, 128, 16)
    inputs = net.inputs_of(batch)

    def forward():
        return net(*inputs)  # (1, 20, X, Y, Z)
    target = batch[net.target_key]
    weights = losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES)
    params = [p for p in net.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)

    def step():
        loss = losses.ssc_loss(forward(), target, weights)["loss"]
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 35.0)
        optimiser.step()

    def median_time(f) -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    for _ in range(2):
        step()
    before = reset_peak()
    step_s = median_time(step)
    peak = peak_mb()
    with torch.no_grad():
        forward_s = median_time(forward)
    return {"step": step_s, "forward": forward_s, "peak": peak, "added": peak - before,
            "parameters": sum(p.numel() for p in net.parameters())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--presets", nargs="+", default=["tiny", "small", "lite0"])
    parser.add_argument("--cores", nargs="+", default=["fast", "compiled"], choices=CORES)
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:  # a fresh process per preset, core and cache: no memory reused from an earlier one
        torch.set_num_threads(args.threads)
        preset, core, cache = args.child.split(",")
        if core == "compiled" and compiled.compiled_kernel() is None:
            raise SystemExit("the compiled kernel cannot be built here")
        config = replace(getattr(VoxFormerConfig, preset)(), attention_core=core)
        print(json.dumps(step_cost("voxformer-s", config, args.repeats, cache=cache == "cache")))
        return
    print(f"Machine: {machine()}\n")
    print(f"One VoxFormer-S training step (forward, ssc_loss, backward, clip, AdamW), batch 1, frame 0 of the sample, "
          f"{args.threads} thread(s); median of {args.repeats} after 2 warm-up steps.\n")
    print("| preset | query grid | image trunk | layers (cross + self) x points | parameters | attention core | "
          "feature cache | step | forward (no grad) | peak memory |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for preset in args.presets:
        config = getattr(VoxFormerConfig, preset)()
        image_trunk = ImageBackbone(config.backbone).trunk
        frozen = ", frozen" if image_trunk.fully_frozen else (
            f", frozen to stage {image_trunk.frozen_stages}" if image_trunk.cacheable else "")
        trunk = f"{config.backbone.architecture}{frozen}"
        for core in args.cores:
            for cache in ("cache", "none") if image_trunk.cacheable else ("none",):
                r = in_child(__file__, "--child", f"{preset},{core},{cache}", "--threads", str(args.threads),
                             "--repeats", str(args.repeats))
                row = (f"| {preset} | {' x '.join(map(str, config.query_grid))} | {trunk} | "
                       f"({config.n_cross} + {config.n_self}) x {config.points} | "
                       f"{r.get('parameters', 0):,} | {core} | {'yes' if cache == 'cache' else 'no'} | ")
                if "error" in r:
                    print(row + f"{r['error']} | – | – |")
                    continue
                print(row + f"{r['step']:.2f} s | {r['forward']:.2f} s | {r['peak']:.0f} MiB |", flush=True)


if __name__ == "__main__":
    main()
