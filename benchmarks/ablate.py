"""The paper's ablations at our scale (Table 4: which queries; Table 8: which parts): every
variant trained on the same data with the same schedule and seeds, scored on the validation
sequences, and timed per training step.

    python benchmarks/ablate.py --dataset data/synth --stage1-checkpoint checkpoints/stage1_tiny/model.pt \\
        --seeds 0 1 [--variants voxformer_s no_self_attention ...] [--steps 400] [--runs runs/ablations] \\
        [--attention-core compiled]
    python benchmarks/ablate.py --collect [--runs runs/ablations]      # gather what is done
    python benchmarks/ablate.py --retime [--variants ...] [--attention-core compiled]  # time the finished runs' steps again
    python benchmarks/ablate.py --dataset data_samples --train-sequences 00 --val-sequences 00 \
        --preset tiny --steps 2 --repeats 1 --runs /tmp/ablations --results /tmp/ablations.json  # a try-out

Each (variant, seed) trains into RUNS/VARIANT/seed_S, one thread, with its preset's attention
core or `--attention-core` (`VoxFormerConfig.attention_core`, recorded in the result as
"attention_core"; a result.json that records a "kernel" instead, "torch" or "compiled", ran the
"fast" or the "compiled" core): resumed from its checkpoint.pt when one is
there (a stopped run continues bit for bit), scored when its model.pt is there, skipped when
its result.json is. A run's result.json holds the command and commit that made it, its scores
per range (fractions in [0, 1]), the median time of one training step, the peak memory of the
process and what a step adds to it, measured in a fresh process on frame 0 of the bundled
sample (`bench_step.step_cost`; beside another run, the time is that of a shared machine:
`--retime` measures it again, alone on the machine, once all runs are done). At
the end every result under RUNS is gathered into results/ablations.json (`--results`), with
the runs' commands and commits, the machine and the paper's rows. A run that `--results`
already records, made with the same sequences, steps, preset and attention core, is written
back into RUNS and kept (`restore`): a table fills in over sittings that keep only that file.
Two invocations with disjoint seeds or variants run side by side.

The variants (`VARIANTS`): the reference VoxFormer-S (preset small, or `--preset`); without
depth correction (raw-depth M_in pooled to 0.4 m as the proposals); random proposals (as many
voxels as M_out proposes, drawn uniformly) and dense queries (all 262,144 voxels); without
cross-attention; without self-attention; VoxFormer-T (needs the earlier frames' images: full
sequences, or `synth --labelled-only --temporal`); LMSCNet* at paper size; and raw-depth M_in
itself (no training, no semantics). results/ablations.json holds them on the committed recipe
(`--preset lite0_finetune --attention-core compiled --steps 600`), and
results/ablations_scratch_backbone.json on the earlier reference (preset small, its image trunk
trained from scratch, 400 steps).

The levers (`LEVERS`, run only when named, best with `--preset lite0` beside the reference
`voxformer_s` at the same preset): stage 2 closer to the paper's, one change at a time, to
measure on short runs what a longer training should spend its steps on: the paper's 8
sampling points per head instead of 4; the paper's two self-attention layers instead of one;
twice the width, d = 64 for the queries, the image features (the backbone's FPN output) and
the voxels, the feed-forward layers 2 d wide; Lite0's last stage fine-tuned (blocks 0-7 stay
cached; the preset `lite0_finetune`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch

from measure import in_child, machine

from voxformer_edu import backbone, checkpoint, data, evaluation, export, files, kitti, metrics, pipeline, train
from voxformer_edu.attention_core import CORES

REPO = Path(__file__).resolve().parent.parent
TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", *(f"{i:02d}" for i in range(10, 44)))  # the 400 labelled frames
VAL_SEQUENCES = ("08", "09")  # generated with seed 2, like checkpoints/validation.json's
RANGES = ("12.8", "25.6", "51.2")
KERNEL_CORES = {"torch": "fast", "compiled": "compiled"}  # the "kernel" of a result.json -> the attention core it ran


@dataclass(frozen=True)
class Variant:
    """One row of the ablation table."""

    description: str
    model: str = "voxformer-s"  # a key of checkpoint.MODELS; None: not trained (raw depth)
    preset: str = "small"
    options: dict = field(default_factory=dict)  # fields of the model config to replace (the section's options)
    proposals: str = "m_out"  # VoxFormer's M_out source: "m_out" (stage 1) or "m_in" (raw depth, no correction)
    width: int | None = None  # d of queries, image features and voxels (FFN 2 d); None: the preset's
    backbone: dict = field(default_factory=dict)  # fields of the image backbone's config to replace


VARIANTS = {
    "voxformer_s": Variant("VoxFormer-S at the run's preset: 0.4 m queries proposed by stage 1's M_out "
                           "(the reference row)"),
    "m_in_proposals": Variant("without depth correction: raw-depth M_in pooled to 0.4 m proposes the queries",
                              proposals="m_in"),
    "random_proposals": Variant("random queries: as many voxels as M_out proposes, drawn uniformly",
                                options={"proposals": "random"}),
    "dense_queries": Variant("dense queries: all 128 x 128 x 16 voxels attend to the image",
                             options={"proposals": "dense"}),
    "no_cross_attention": Variant("without cross-attention: the queries never see the image", options={"n_cross": 0}),
    "no_self_attention": Variant("without self-attention: no voxel-to-voxel attention", options={"n_self": 0}),
    "voxformer_t": Variant("VoxFormer-T at the run's preset: the current and 4 earlier images "
                           "(offsets -12, -9, -6, -3)", model="voxformer-t"),
    "lmscnet": Variant("LMSCNet*: stage 1's network at paper size with a 20-class head, on M_in alone",
                       model="lmscnet", preset="paper"),
    "m_in": Variant("raw depth M_in on the benchmark grid (not trained, no semantics)", model=None),
}
LEVERS = {
    "eight_points": Variant("8 sampling points per head and frame, the paper's, instead of 4", options={"points": 8}),
    "two_self": Variant("2 self-attention layers, the paper's, instead of 1", options={"n_self": 2}),
    "finetune_last_stage": Variant("Lite0's last stage (blocks 8-10) fine-tuned, on blocks 0-7's cached output",
                                   backbone={"frozen_stages": 4}),
    "wide": Variant("d = 64: twice the width of the queries, the image features and the voxels", width=64),
}
ALL = {**VARIANTS, **LEVERS}

# The paper's rows (SemanticKITTI val, 51.2 m, %; memory in GB of GPU memory in training).
PAPER = {
    "table4": {"dense": {"iou": 34.6, "miou": 10.1, "memory_gb": 18.5},
               "random_10": {"iou": 24.6, "miou": 3.8, "memory_gb": 14.4},
               "random_20": {"iou": 33.5, "miou": 8.9, "memory_gb": 14.9},
               "random_50": {"iou": 33.9, "miou": 9.5, "memory_gb": 16.3},
               "occupancy": {"iou": 44.0, "miou": 12.4, "memory_gb": 14.6}},
    "table8": {"ours": {"iou": 44.02, "miou": 12.35},
               "without_depth_estimation": {"iou": 34.64, "miou": 10.14},
               "without_depth_correction": {"iou": 36.95, "miou": 11.36},
               "without_cross_attention": {"iou": 32.74, "miou": 9.94},
               "without_self_attention": {"iou": 43.73, "miou": 10.70}},
    "table1": {name: {r: {k: metrics.PAPER_TABLE1[name][float(r)][k] for k in ("iou", "miou")} for r in RANGES}
               for name in ("LMSCNet*", "VoxFormer-S", "VoxFormer-T")},
}


# Each variant's rows of the paper (table, row), for the README's table. The paper's occupancy
# proposals take 10-20 % of the voxels: its random rows at 10 % and 20 % bracket them.
PAPER_ROWS = {"voxformer_s": [("table8", "ours")], "m_in_proposals": [("table8", "without_depth_correction")],
              "random_proposals": [("table4", "random_10"), ("table4", "random_20")],
              "dense_queries": [("table4", "dense")], "no_cross_attention": [("table8", "without_cross_attention")],
              "no_self_attention": [("table8", "without_self_attention")]}


def paper_row(name: str) -> str:
    """The paper's IoU / mIoU at 51.2 m for a variant (and its training memory in Table 4), or "–"."""
    rows = []
    for table, row in PAPER_ROWS.get(name, []):
        p = PAPER[table][row]
        memory = f", {p['memory_gb']} GB" if "memory_gb" in p else ""
        rows.append(f"{p['iou']:.2f} / {p['miou']:.2f}{memory} (Table {table[5:]}: {row.replace('_', ' ')})")
    if name in ("voxformer_t", "lmscnet"):
        p = PAPER["table1"]["VoxFormer-T" if name == "voxformer_t" else "LMSCNet*"]["51.2"]
        rows.append(f"{p['iou']:.2f} / {p['miou']:.2f} (Table 1)")
    return "; ".join(rows) or "–"


def table(payload: dict) -> str:
    """Markdown: per variant the mean ± half the spread over seeds of IoU and mIoU per range (%),
    the step time and peak memory, beside the paper's row."""
    ranges = " | ".join(f"IoU {r}" for r in RANGES) + " | " + " | ".join(f"mIoU {r}" for r in RANGES)
    lines = [f"| variant | seeds | {ranges} | step (s) | peak (MiB) | paper IoU / mIoU 51.2 m |", "|---" * 11 + "|"]
    mean = lambda v: sum(v) / len(v)  # noqa: E731
    for name, variant in payload["variants"].items():
        runs = variant["runs"]
        scores = []
        for key in ("iou", "miou"):
            for r in RANGES:
                v = [run["ranges"][r][key] for run in runs]
                scores.append("–" if None in v else f"{100 * mean(v):.2f} ± {50 * (max(v) - min(v)):.2f}")
        step, peak = [run["step_seconds"] for run in runs], [run["peak_memory_mib"] for run in runs]
        cost = "– | –" if None in step else f"{mean(step):.2f} | {mean(peak):.0f}"
        scores = " | ".join(scores)
        lines.append(f"| {name} | {', '.join(str(run['seed']) for run in runs)} | {scores} | {cost} | {paper_row(name)} |")
    return "\n".join(lines)


def _settings(v: Variant) -> set[str]:
    """The settings of the variant's model section (`train.SECTIONS`)."""
    return {f.name for f in dataclasses.fields(train.SECTIONS[v.model])}


def preset(v: Variant, args) -> str:
    """The variant's preset, or `--preset` for the VoxFormer variants, the ones that read M_out
    (a quick run at "tiny")."""
    return args.preset if args.preset and "m_out" in _settings(v) else v.preset


def section(v: Variant, preset_name: str, core: str | None, m_out: str | None = None) -> train.ModelTraining:
    """The variant's model section at `preset_name`: Eq. 6's weights from the training targets,
    its options, the attention core `core` where its model has attention (None: the preset's),
    and M_out from `m_out` where it reads M_out."""
    config = checkpoint.model_config(v.model, preset_name)
    options = {**v.options, **({"attention_core": core} if core is not None and hasattr(config, "attention_core") else {})}
    if v.width is not None:  # one width for the features the queries read and the queries themselves
        options.update(d=v.width, ffn_dim=2 * v.width, backbone=dataclasses.replace(config.backbone, out_channels=v.width))
    if v.backbone:
        options["backbone"] = dataclasses.replace(options.get("backbone", config.backbone), **v.backbone)
    source = {"m_out": m_out} if m_out is not None and "m_out" in _settings(v) else {}
    return train.recipe(v.model, preset_name, options=options, class_weights="dataset", **source)


def attention_core_of(v: Variant, preset_name: str, core: str | None) -> str | None:
    """The attention core the variant runs (None: a model without attention)."""
    return getattr(section(v, preset_name, core).model_config(), "attention_core", None)


def recorded_core(entry: dict) -> str | None:
    """The attention core a result.json says its run used."""
    return entry["attention_core"] if "attention_core" in entry else KERNEL_CORES.get(entry.get("kernel"))


def train_config(name: str, seed: int, args, run: Path) -> train.TrainConfig:
    """The variant's training: the small VoxFormer-S recipe (AdamW, lr 1e-3 after a linear
    warm-up of a twelfth of the steps, then cosine; batch 1; Eq. 6's weights from the
    training targets) at `args.steps`."""
    v = ALL[name]
    m_out = str(Path(args.runs) / "raw_depth_proposals") if v.proposals == "m_in" else str(args.stage1_checkpoint)
    return train.TrainConfig(
        model=section(v, preset(v, args), args.attention_core, m_out), dataset=str(args.dataset),
        train_sequences=tuple(args.train_sequences), val_sequences=(), steps=args.steps, batch_size=1, lr=1e-3,
        warmup_steps=max(1, round(args.steps / 12)), seed=seed, checkpoint_every=50, out=str(run))


def image_side(cfg: train.TrainConfig) -> dict:
    """The run's image trunk: "backbone" ("efficientnet-lite0", "resnet-18/16" for depth 18 at
    base width 16; None for a model that reads no image), "pretrained" (starts from ImageNet
    weights) and "frozen" (no trunk parameter trains and no BatchNorm updates: its output is
    the image's alone, cached in training)."""
    config = getattr(cfg.model.model_config(), "backbone", None)
    if config is None:
        return {"backbone": None, "pretrained": None, "frozen": None}
    name = config.architecture if config.architecture != "resnet" else f"resnet-{config.depth}/{config.base_width}"
    return {"backbone": name, "pretrained": config.pretrained is not None,
            "frozen": backbone.ImageBackbone(config).trunk.fully_frozen}


def scores(results: dict) -> dict:
    """{range: {"iou", "precision", "recall", "miou"}} as fractions (miou None without semantics)."""
    plain = metrics.results_to_json(results)["ranges"]
    return {r: {k: plain[r][k] for k in ("iou", "precision", "recall", "miou")} for r in RANGES}


def raw_depth_scores(args) -> dict:
    """M_in itself against the benchmark target (completion only: mIoU is None)."""
    frames = data.Stage1Frames(args.dataset, args.val_sequences, progress=False, full_target=True)
    stage1 = pipeline.load_model(args.stage1_checkpoint, kind="occupancy")
    result = scores(evaluation.evaluate_stage1(stage1, frames)["m_in_full"])
    return {r: {**s, "miou": None} for r, s in result.items()}


def step_cost(name: str, preset_name: str, repeats: int, core: str | None = None) -> dict:
    """Median training-step time (s) and peak memory (MiB) of a variant, on the sample, with
    the attention core `core` (None: the preset's)."""
    import bench_step  # the benchmark of one step, beside this script

    v = ALL[name]
    config = section(v, preset_name, core).model_config()
    return bench_step.step_cost(v.model, config, repeats, m_in_proposals=v.proposals == "m_in")


def write_json(path, obj) -> None:
    """`obj` as indented JSON at `path`, written whole or not at all."""
    files.atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1) + "\n"))


def timed_step(name: str, preset_name: str, args) -> dict:
    """The result.json keys of a variant's step cost, measured in a fresh process (no memory reused)."""
    core = ["--attention-core", args.attention_core] if args.attention_core else []
    cost = in_child(__file__, "--child", name, "--preset", preset_name, "--repeats", str(args.repeats), *core)
    if "error" in cost:
        raise SystemExit(f"{name}: timing the step {cost['error']}")
    return {"step_seconds": round(cost["step"], 3), "peak_memory_mib": round(cost["peak"], 1),
            "step_memory_mib": round(cost["added"], 1)}


def run_one(name: str, seed: int, args) -> Path:
    """Train, score and time one (variant, seed); returns its result.json."""
    v = ALL[name]
    run = Path(args.runs) / name / f"seed_{seed}"
    result = run / "result.json"
    if result.exists():
        return result
    entry = {"seed": seed, "command": args.command, "commit": commit()}
    if v.model is None:
        entry.update(ranges=raw_depth_scores(args), backbone=None, pretrained=None, frozen=None, step_seconds=None,
                     peak_memory_mib=None, train_seconds=None)
    else:
        if v.proposals == "m_in":
            m_in_proposals(args)
        cfg = train_config(name, seed, args, run)
        if not (run / "model.pt").exists():
            resume = (run / "checkpoint.pt").exists()
            t0 = time.perf_counter()
            train.train(cfg, resume=resume, device="cpu")
            entry["train_seconds"] = None if resume else round(time.perf_counter() - t0, 1)  # a resumed run: unknown
        entry["ranges"] = scores(evaluation.evaluate_checkpoint(run / "model.pt", args.dataset, args.val_sequences,
                                                                device="cpu"))
        entry.update(**image_side(cfg), **timed_step(name, cfg.model.preset, args), steps=cfg.steps,
                     preset=cfg.model.preset, attention_core=attention_core_of(v, cfg.model.preset, args.attention_core))
    write_json(result, entry)
    return result


def retime(name: str, args) -> None:
    """Times the variant's training step again in a fresh process and writes it into every finished
    run of it (the timed step is seeded, so it is the same for every seed), as "retimed_by" the command."""
    paths = sorted((Path(args.runs) / name).glob("seed_*/result.json"))
    entries = [json.loads(p.read_text()) for p in paths]
    if not entries or ALL[name].model is None:
        return
    now = attention_core_of(ALL[name], entries[0]["preset"], args.attention_core)
    cores = {recorded_core(entry) for entry in entries}
    if now is not None and cores != {now}:
        raise SystemExit(f"{name}: its runs used the {sorted(map(str, cores))} attention core(s), the retiming "
                         f"{now!r}; pass --attention-core with the one of their result.json")
    cost = timed_step(name, entries[0]["preset"], args)
    for path, entry in zip(paths, entries):
        entry.update(cost, retimed_by=args.command)
        write_json(path, entry)


def m_in_proposals(args) -> None:
    """Raw-depth proposals of the training and validation frames, written once."""
    root = Path(args.runs) / "raw_depth_proposals"
    done = root / "complete"
    if not done.exists():
        sequences = sorted({kitti.sequence_name(s) for s in [*args.train_sequences, *args.val_sequences]})
        export.predict_proposals(None, args.dataset, sequences, root, progress=False)
        done.write_text("written by benchmarks/ablate.py\n")


def restore(args) -> list[Path]:
    """Writes back the result.json of every run that `--results` records and the runs folder
    lacks (an earlier sitting's, its folder gone) where it was made as this command would make
    it: the same training and validation sequences, and for a trained variant the same steps,
    preset and attention core. Such a run is not trained again and `collect` keeps it, so a
    table can fill in over sittings that keep only the results file. Returns the files written."""
    path = Path(args.results)
    if not path.exists():
        return []
    recorded = json.loads(path.read_text())
    if [recorded.get(k) for k in ("train_sequences", "val_sequences")] != [list(args.train_sequences),
                                                                          list(args.val_sequences)]:
        return []
    written = []
    for name, variant in recorded.get("variants", {}).items():
        if name not in ALL:  # a variant this script no longer has
            continue
        for entry in variant["runs"]:
            result = Path(args.runs) / name / f"seed_{entry['seed']}" / "result.json"
            if not result.exists() and made_alike(entry, ALL[name], args):
                result.parent.mkdir(parents=True, exist_ok=True)
                write_json(result, entry)
                written.append(result)
    return written


def made_alike(entry: dict, v: Variant, args) -> bool:
    """Whether a recorded run has the steps, preset and attention core this command gives the
    variant (always, for the untrained raw-depth row)."""
    if v.model is None:
        return True
    name = preset(v, args)
    core = attention_core_of(v, name, args.attention_core)
    return (entry.get("steps"), entry.get("preset")) == (args.steps, name) and core in (None, recorded_core(entry))


def commit() -> str | None:
    """The repository's HEAD, or None outside a git checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def collect(args) -> dict:
    """Every result.json under RUNS in the schema of results/ablations.json."""
    variants = {}
    for name, v in ALL.items():
        runs = sorted((json.loads(p.read_text()) for p in (Path(args.runs) / name).glob("seed_*/result.json")),
                      key=lambda r: r["seed"])
        if runs:
            variants[name] = {"description": v.description, "model": v.model, "model_options": v.options,
                              "proposals": v.proposals, "runs": runs, **({"width": v.width} if v.width else {}),
                              **({"backbone_options": v.backbone} if v.backbone else {})}
    made_by = sorted({(run.get("command"), run.get("commit")) for v in variants.values() for run in v["runs"]},
                     key=str)
    return {"command": args.command, "commit": commit(), "runs_made_by": [{"command": c, "commit": h} for c, h in made_by],
            "machine": machine(), "threads": 1, "train_sequences": list(args.train_sequences),
            "val_sequences": list(args.val_sequences), "paper": PAPER, "variants": variants}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (`argv`, None: sys.argv's), and the command itself as "command"."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", default="data/synth", help="root with the training and validation sequences")
    parser.add_argument("--stage1-checkpoint", default=str(REPO / "checkpoints" / "stage1_tiny" / "model.pt"))
    parser.add_argument("--train-sequences", nargs="+", default=list(TRAIN_SEQUENCES))
    parser.add_argument("--val-sequences", nargs="+", default=list(VAL_SEQUENCES))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(ALL),
                        help="the variants to run (default: all of VARIANTS; LEVERS only when named)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=400, help="optimiser steps of every run (400)")
    parser.add_argument("--preset", default=None, help="the VoxFormer variants' preset (default: small)")
    parser.add_argument("--attention-core", default=None, choices=CORES,
                        help="the VoxFormer variants' implementation of Eq. 3 (default: the preset's)")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps per variant (median)")
    parser.add_argument("--runs", default="runs/ablations", help="folder of the runs")
    parser.add_argument("--results", default=str(REPO / "results" / "ablations.json"))
    parser.add_argument("--collect", action="store_true", help="only gather the finished runs into --results")
    parser.add_argument("--retime", action="store_true",
                        help="time the finished runs' training steps again (alone on the machine), then gather")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.command = " ".join(["python", "benchmarks/ablate.py", *(sys.argv[1:] if argv is None else argv)])
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    torch.set_num_threads(1)
    if args.child:  # a fresh process per timing: no memory reused from the training
        print(json.dumps(step_cost(args.child, args.preset, args.repeats, args.attention_core)))
        return
    for path in restore(args):
        print(f"kept from {args.results}: {path}")
    if args.retime:
        for name in args.variants:
            retime(name, args)
    elif not args.collect:
        for seed in args.seeds:
            for name in args.variants:
                print(f"{name}, seed {seed}: {run_one(name, seed, args)}", flush=True)
    payload = collect(args)
    write_json(args.results, payload)
    done = ", ".join(f"{name} ({len(v['runs'])} runs)" for name, v in payload["variants"].items())
    print(table(payload))
    print(f"wrote {args.results}: {done}")


if __name__ == "__main__":
    main()
