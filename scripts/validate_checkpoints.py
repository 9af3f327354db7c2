"""Score the committed checkpoints on the validation sequences; write the results to
checkpoints/validation.json (which tests/test_checkpoints*.py reproduce) and print the
README's tables.

The validation sequences are generated, not committed (about 4 s a labelled frame)::

    voxformer-edu synth --out data/synth --sequences 2 --frames 50 --seed 2 --first 8 --labelled-only --temporal
    python scripts/validate_checkpoints.py --dataset data/synth

Rows: the raw-depth baseline (M_in, the voxelized stereo depth, as a prediction without
semantics; on the benchmark grid and pooled to 1:2), stage 1's M_out (completion only: on its
1:2 grid, upsampled to the benchmark grid, and first pooled to the tiny VoxFormer-S's 0.8 m
query grid), LMSCNet* (the stage-1 network with a 20-class head on M_in), VoxFormer-S tiny
(0.8 m queries), VoxFormer-S small (the paper's 0.4 m queries), VoxFormer-T small and
VoxFormer-S lite0 (ImageNet-pretrained EfficientNet-Lite0 features) and lite0_finetune (its last
stage fine-tuned), and VoxFormer-T lite0_finetune; every score on the benchmark grid 256 x 256 x 32
except the two at 1:2.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from voxformer_edu import data, evaluation, geometry, metrics, pipeline
from voxformer_edu.kitti import CLASS_NAMES
from voxformer_edu.model import upsample_to_benchmark
from voxformer_edu.occupancy import predict_occupancy

ROOT = Path(__file__).resolve().parent.parent
# every committed semantic model: name -> (checkpoint, its row of the tables, its column of the per-class table)
MODELS = {
    "lmscnet": ("checkpoints/lmscnet_paper/model.pt", "LMSCNet* (Θ_occ + 20-class head on M_in)", "LMSCNet*"),
    "voxformer_s": ("checkpoints/voxformer_s_tiny/model.pt", "VoxFormer-S tiny (0.8 m queries)", "VoxFormer-S tiny"),
    "voxformer_s_small": ("checkpoints/voxformer_s_small/model.pt", "VoxFormer-S small (0.4 m queries), seed 0",
                          "VoxFormer-S small (seed 0)"),
    "voxformer_s_small_seed1": ("checkpoints/voxformer_s_small_seed1/model.pt", "VoxFormer-S small, seed 1",
                                "VoxFormer-S small (seed 1)"),
    "voxformer_t_small": ("checkpoints/voxformer_t_small/model.pt",
                          "VoxFormer-T small (0.4 m queries, 5 images), seed 0", "VoxFormer-T small"),
    "voxformer_s_lite0": ("checkpoints/voxformer_s_lite0/model.pt",
                          "VoxFormer-S lite0 (ImageNet Lite0 trunk, 3 cross-attention layers), seed 0",
                          "VoxFormer-S lite0 (seed 0)"),
    "voxformer_s_lite0_seed1": ("checkpoints/voxformer_s_lite0_seed1/model.pt", "VoxFormer-S lite0, seed 1",
                                "VoxFormer-S lite0 (seed 1)"),
    "voxformer_s_lite0_finetune": ("checkpoints/voxformer_s_lite0_finetune/model.pt",
                                   "VoxFormer-S lite0_finetune (lite0, Lite0's last stage fine-tuned), seed 0",
                                   "VoxFormer-S lite0_finetune (seed 0)"),
    "voxformer_s_lite0_finetune_seed1": ("checkpoints/voxformer_s_lite0_finetune_seed1/model.pt",
                                         "VoxFormer-S lite0_finetune, seed 1", "VoxFormer-S lite0_finetune (seed 1)"),
    "voxformer_t_lite0_finetune": ("checkpoints/voxformer_t_lite0_finetune/model.pt",
                                   "VoxFormer-T lite0_finetune (5 images), seed 0", "VoxFormer-T lite0_finetune (seed 0)"),
    "voxformer_t_lite0_finetune_seed1": ("checkpoints/voxformer_t_lite0_finetune_seed1/model.pt",
                                         "VoxFormer-T lite0_finetune, seed 1", "VoxFormer-T lite0_finetune (seed 1)"),
}
CHECKPOINTS = {"stage1": "checkpoints/stage1_tiny/model.pt", **{name: m[0] for name, m in MODELS.items()}}
VOXFORMERS = tuple(name for name in MODELS if name.startswith("voxformer"))  # scored with stage 1's M_out
STAGE1_ROWS = {"m_in": "raw depth M_in (no semantics)", "m_in_1_2": "raw depth M_in at 1:2 (no semantics)",
               "m_out": "stage 1 M_out (1:2, no semantics)",
               "m_out_full": "stage 1 M_out upsampled to 1:1 (no semantics)",
               "m_out_query_grid": "M_out pooled to the tiny VoxFormer-S's 0.8 m queries, on 1:1"}
NAMES = {**STAGE1_ROWS, **{name: m[1] for name, m in MODELS.items()}}  # the tables' rows
VALIDATION = {"seed": 2, "sequences": ["08", "09"], "frames": 50, "temporal": True}  # `voxformer-edu synth` arguments


def validate(dataset, sequences, models=("stage1", *MODELS)) -> dict:
    """`metrics.results_to_json` dicts on the sequences, one per row of `models`' scores.

    "stage1" gives the rows of `STAGE1_ROWS`: "m_in" (256 x 256 x 32), "m_in_1_2" and "m_out"
    (stage 1's grid, 128 x 128 x 16), "m_out_full" and "m_out_query_grid" (256 x 256 x 32, see
    `m_out_on_benchmark_grid`); a name of `MODELS` gives that model's row (a VoxFormer scored on
    stage 1's M_out)."""
    unknown = sorted(set(models) - set(CHECKPOINTS))
    if unknown:
        raise ValueError(f"validate: no committed model {unknown}; models are {sorted(CHECKPOINTS)}")
    results = {}
    if "stage1" in models:
        stage1 = pipeline.load_model(ROOT / CHECKPOINTS["stage1"], kind="occupancy")
        frames = data.Stage1Frames(dataset, sequences, progress=False, full_target=True)
        occupancy = evaluation.evaluate_stage1(stage1, frames)
        results.update(m_in=occupancy["m_in_full"], m_in_1_2=occupancy["m_in"], m_out=occupancy["m_out"])
        query_grid = pipeline.load_model(ROOT / CHECKPOINTS["voxformer_s"], kind="voxformer-s").config.query_grid
        results["m_out_full"], results["m_out_query_grid"] = m_out_on_benchmark_grid(stage1, frames, query_grid)
    for name in (n for n in MODELS if n in models):
        stage1_checkpoint = ROOT / CHECKPOINTS["stage1"] if name in VOXFORMERS else None  # LMSCNet* reads M_in
        results[name] = evaluation.evaluate_checkpoint(ROOT / CHECKPOINTS[name], dataset, sequences,
                                                       stage1_checkpoint=stage1_checkpoint, device="cpu")
    return {name: metrics.results_to_json(r) for name, r in results.items()}


@torch.no_grad()
def m_out_on_benchmark_grid(stage1, frames, query_grid) -> tuple[dict, dict]:
    """Completion scores on the benchmark grid of M_out (nearest-upsampled from 1:2) and of
    M_out max-pooled to VoxFormer's query grid first (what its proposals can resolve)."""
    full, pooled = metrics.RangeMetrics(), metrics.RangeMetrics()
    for item in frames:
        m_out = predict_occupancy(stage1(torch.from_numpy(item["m_in"])[None]))  # (1, 128, 128, 16)
        factor = tuple(n // q for n, q in zip(m_out.shape[1:], query_grid))
        target = item["target"][None]  # (1, 256, 256, 32)
        full.add_batch(upsample_to_benchmark(m_out).to(torch.uint8), target)
        pooled.add_batch(upsample_to_benchmark(geometry.downsample_occupancy(m_out, factor)).to(torch.uint8), target)
    return full.compute(), pooled.compute()


def tables(results: dict) -> str:
    """Markdown: IoU / mIoU per range, then per-class IoU at 51.2 m, beside the paper's."""
    ranges = ("12.8", "25.6", "51.2")
    lines = ["| model | " + " | ".join(f"IoU {r} m" for r in ranges) + " | " + " | ".join(f"mIoU {r} m" for r in ranges) + " |",
             "|---" * 7 + "|"]
    for key, name in NAMES.items():
        row = results[key]["ranges"]
        miou = ["–"] * 3 if key.startswith("m_") else [f"{100 * row[r]['miou']:.2f}" for r in ranges]
        lines.append(f"| {name} | " + " | ".join(f"{100 * row[r]['iou']:.2f}" for r in ranges) + " | " + " | ".join(miou) + " |")
    for method in ("LMSCNet*", "VoxFormer-S", "VoxFormer-T"):
        paper = metrics.PAPER_TABLE1[method]
        lines.append(f"| paper: {method} (SemanticKITTI val) | " + " | ".join(f"{paper[float(r)]['iou']:.2f}" for r in ranges)
                     + " | " + " | ".join(f"{paper[float(r)]['miou']:.2f}" for r in ranges) + " |")
    columns = [MODELS[k][2] for k in MODELS] + ["paper LMSCNet*", "paper VoxFormer-S", "paper VoxFormer-T"]
    lines += ["", "| class (51.2 m) | " + " | ".join(columns) + " |", "|---" * (len(columns) + 1) + "|"]
    for c in range(1, len(CLASS_NAMES)):
        ours = [100 * results[k]["ranges"]["51.2"]["iou_per_class"][c] for k in MODELS]
        paper = [metrics.PAPER_TABLE1[m][51.2]["iou_per_class"][c - 1] for m in ("LMSCNet*", "VoxFormer-S", "VoxFormer-T")]
        lines.append(f"| {CLASS_NAMES[c]} | " + " | ".join(f"{v:.2f}" for v in ours + paper) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="data/synth", help="root holding the validation sequences")
    parser.add_argument("--out", default=str(ROOT / "checkpoints" / "validation.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = validate(args.dataset, VALIDATION["sequences"])
    payload = {"validation": VALIDATION, "checkpoints": CHECKPOINTS, "results": results}
    Path(args.out).write_text(json.dumps(payload, indent=1) + "\n")
    print(tables(results))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
