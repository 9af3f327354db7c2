"""Command line: `voxformer-edu {demo,synth,train,evaluate,predict}` (also `python -m voxformer_edu`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

from voxformer_edu.attention_core import CORES
from voxformer_edu.checkpoint import MODELS
from voxformer_edu.train import CLASS_WEIGHTS, ConfigError, TrainConfig

__all__ = ["build_parser", "main"]

# TrainConfig fields whose option is not --field-with-dashes (a field of the model section is "model.<field>")
_OPTIONS = {"model.m_out": "--stage1-checkpoint / --proposals"}


def _option(field: str) -> str:
    return _OPTIONS.get(field, "--" + field.removeprefix("model.").replace("_", "-"))


def _check_device(value: str | None) -> None:
    """--device names a device this machine has (before anything is read or computed)."""
    from voxformer_edu.distributed import default_device

    if value is not None:
        try:
            default_device(value)
        except ValueError as exc:
            raise ValueError(f"--{exc}") from None  # "--device 'tpu': not a torch device ..."


def _synth(args) -> int:
    from voxformer_edu import synth
    from voxformer_edu.model import OFFSETS_T

    synth.generate(args.out, args.sequences, args.frames, args.seed, first_sequence=args.first, stereo=not args.no_stereo,
                   labelled_only=args.labelled_only, overwrite=args.overwrite,
                   temporal_offsets=OFFSETS_T[1:] if args.temporal else ())
    print(f"wrote {args.sequences} sequence(s) under {Path(args.out) / 'sequences'}")
    return 0


def _evaluate(args) -> int:
    from voxformer_edu import metrics

    results = metrics.score_label_files(args.dataset, args.predictions, args.sequences)
    if args.json:
        print(json.dumps(metrics.results_to_json(results)))
    else:
        print(metrics.format_results(results))
    return 0


def _train(args) -> int:
    from voxformer_edu import train

    if args.workers < 0:
        raise ValueError(f"--workers must be >= 0, got {args.workers}")

    # The model's section: the preset's recipe, then every model option given on the command line.
    if args.stage1_checkpoint is not None and args.proposals is not None:
        raise ValueError("give one source of M_out, --stage1-checkpoint or --proposals, not both")
    kind = args.model or "occupancy"
    model = {"m_out": args.stage1_checkpoint or args.proposals, "pos_weight": args.pos_weight,
             "class_weights": args.class_weights, "pretrained": args.pretrained}
    if args.attention_core is not None:  # a field of VoxFormer's config: an option of the model
        if not hasattr(train.recipe(kind, args.preset).model_config(), "attention_core"):
            raise ValueError("--attention-core applies to --model voxformer-s and voxformer-t only")
        model["options"] = {"attention_core": args.attention_core}
    try:
        section = train.recipe(kind, args.preset, **{k: v for k, v in model.items() if v is not None})
    except ConfigError as exc:  # a model option the model does not have: name the option
        raise ValueError(f"{_option(exc.field)} does not apply to --model {kind}") from None
    if section.m_out == "":  # a model that reads M_out, given no source
        raise ValueError(f"--model {kind} needs one source of M_out: --stage1-checkpoint or --proposals")
    # The trainer's settings: the paper's unless given.
    given = {
        "dataset": args.dataset, "train_sequences": tuple(args.train_sequences),
        "val_sequences": None if args.val_sequences is None else tuple(args.val_sequences),
        "depth_dir": args.depth_dir, "steps": args.steps,
        "batch_size": args.batch_size, "lr": args.lr, "weight_decay": args.weight_decay, "grad_clip": args.grad_clip,
        "warmup_steps": args.warmup_steps, "seed": args.seed,
        "checkpoint_every": args.checkpoint_every, "val_every": args.val_every, "out": args.out,
    }
    cfg = train.TrainConfig(model=section, **{k: v for k, v in given.items() if v is not None})
    try:
        train.train(cfg, resume=args.resume, device=args.device, workers=args.workers, overwrite=args.overwrite)
    except ConfigError as exc:  # name the option, not the field
        raise ValueError(str(exc).replace(f"TrainConfig.{exc.field}", _option(exc.field))) from None
    if os.environ.get("RANK", "0") == "0":
        print(f"model: {cfg.out}/model.pt")
    return 0


def _predict(args) -> int:
    from voxformer_edu import checkpoint, export, files

    kind = checkpoint.load_checkpoint(args.checkpoint)["kind"]
    files.check_writable(args.out, "predictions")  # before any compute
    if not MODELS[kind].semantic:  # stage 1 writes M_out, the proposals
        if args.stage1_checkpoint or args.proposals:
            raise ValueError(f"{args.checkpoint}: an occupancy network writes the proposals itself; "
                             "--stage1-checkpoint and --proposals are for VoxFormer")
        written = export.predict_proposals(args.checkpoint, args.dataset, args.sequences, args.out,
                                           depth_dir=args.depth_dir, device=args.device)
    else:
        written = export.predict_labels(args.checkpoint, args.dataset, args.sequences, args.out,
                                        stage1_checkpoint=args.stage1_checkpoint, proposals_dir=args.proposals,
                                        depth_dir=args.depth_dir, device=args.device)
    folders = sorted({str(p.parent) for p in written})
    print(f"wrote {len(written)} file(s) in {', '.join(folders) or 'no folder'}")
    return 0


def _demo(args) -> int:
    import cv2
    import torch

    from voxformer_edu import demo

    if args.threads < 1:
        raise ValueError(f"--threads must be at least 1, got {args.threads}")
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    demo.run(args.sample, args.out, sequence=args.sequence, stage1_checkpoint=args.stage1_checkpoint,
             stage2_checkpoint=args.checkpoint, real=not args.no_real)
    return 0


class _Removed(argparse.Action):
    """An option that no longer exists: a one-line error naming what replaced it."""

    def __init__(self, option_strings, dest, replacement: str, **kwargs):
        super().__init__(option_strings, dest, nargs="?", help=argparse.SUPPRESS, **kwargs)
        self.replacement = replacement

    def __call__(self, parser, namespace, values, option_string=None):
        parser.exit(2, f"{parser.prog}: error: {option_string} was removed: {self.replacement}\n")


def build_parser() -> argparse.ArgumentParser:
    # allow_abbrev=False everywhere: an abbreviation (or a removed option) is never read as another option
    parser = argparse.ArgumentParser(prog="voxformer-edu", description=__doc__, allow_abbrev=False)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", allow_abbrev=False, help="run the pipeline on the bundled sample and the real KITTI frame; write figures "
                       "and rerun recordings")
    p.add_argument("--sample", default=None,
                   help="SemanticKITTI-layout root of the sample (default: the bundled data_samples/)")
    p.add_argument("--sequence", default="00", help="sequence id inside the sample")
    p.add_argument("--out", default="outputs", help="folder for demo.rrd and the PNG figures")
    p.add_argument("--stage1-checkpoint", default=None, help="stage-1 model.pt (default: the committed tiny one)")
    p.add_argument("--checkpoint", default=None, help="VoxFormer-S model.pt (default: the committed tiny one)")
    p.add_argument("--no-real", action="store_true",
                   help="skip the bundled real KITTI frame (scored against its LiDAR scan, recorded in OUT/real.rrd)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch and OpenCV threads (default 1, as in the notebooks: on a laptop shared with a browser, "
                        "or a loaded machine, more threads oversubscribe the cores and run several times slower)")
    p.set_defaults(func=_demo)

    p = sub.add_parser("synth", allow_abbrev=False, help="generate synthetic street-scene sequences in SemanticKITTI's layout")
    p.add_argument("--out", required=True, help="dataset root to write (ROOT/sequences/XX/...)")
    p.add_argument("--sequences", type=int, default=1, help="number of sequences")
    p.add_argument("--frames", type=int, default=10, help="frames per sequence (every 5th is labelled)")
    p.add_argument("--seed", type=int, default=0, help="seed; sequence XX is drawn from (seed, XX)")
    p.add_argument("--first", type=int, default=0, help="id of the first sequence")
    p.add_argument("--no-stereo", action="store_true", help="skip the stereo depth maps (depth/NNNNNN.npy)")
    p.add_argument("--labelled-only", action="store_true",
                   help="render only the labelled frames (enough for stage 1 and VoxFormer-S, not for -T)")
    p.add_argument("--temporal", action="store_true",
                   help="with --labelled-only: also the left images VoxFormer-T reads (12, 9, 6, 3 frames before "
                        "each labelled one)")
    p.add_argument("--overwrite", action="store_true", help="replace sequences that exist in OUT (else an error)")
    p.set_defaults(func=_synth)

    p = sub.add_parser("train", allow_abbrev=False, help="train a model on a SemanticKITTI-layout dataset (torchrun: several processes)",
                       description="Train one of the models. Options left out take the preset's recipe "
                       "(train.recipe) and the paper's optimiser (TrainConfig). Under torchrun every process runs this "
                       "with DistributedDataParallel.")
    d = TrainConfig()
    p.add_argument("--model", default=None, choices=list(MODELS),
                   help="; ".join(f"{m.kind}: {m.description}" for m in MODELS.values()) + f" ({d.model.kind})")
    p.add_argument("--preset", default=d.model.preset,
                   help="model size: tiny or paper (or another preset of the model's config, e.g. small)")
    p.add_argument("--dataset", required=True, help="dataset root (ROOT/sequences/XX/...)")
    p.add_argument("--train-sequences", nargs="+", required=True, help="sequence ids to train on")
    p.add_argument("--val-sequences", nargs="*", default=None, help="sequence ids to validate on")
    p.add_argument("--depth-dir", default=None, help=f"folder of depth .npy maps in each sequence ({d.depth_dir})")
    p.add_argument("--steps", type=int, default=None, help=f"optimiser steps ({d.steps})")
    p.add_argument("--batch-size", type=int, default=None, help=f"samples per step and process ({d.batch_size})")
    p.add_argument("--lr", type=float, default=None, help=f"peak learning rate ({d.lr})")
    p.add_argument("--weight-decay", type=float, default=None, help=f"AdamW weight decay ({d.weight_decay})")
    p.add_argument("--grad-clip", type=float, default=None, help=f"max gradient norm ({d.grad_clip})")
    p.add_argument("--warmup-steps", type=int, default=None, help=f"linear warm-up steps ({d.warmup_steps})")
    p.add_argument("--pos-weight", type=float, default=None, help="occupancy: BCE weight of occupied voxels (1)")
    p.add_argument("--seed", type=int, default=None, help=f"seed ({d.seed})")
    p.add_argument("--checkpoint-every", type=int, default=None, help=f"steps between checkpoints ({d.checkpoint_every})")
    p.add_argument("--val-every", type=int, default=None, help=f"steps between validations ({d.val_every})")
    p.add_argument("--out", default=None, help=f"folder for checkpoint.pt (resumable) and model.pt ({d.out})")
    p.add_argument("--stage1-checkpoint", default=None,
                   help="VoxFormer: occupancy model.pt giving M_out from the depth maps")
    p.add_argument("--proposals", default=None,
                   help="VoxFormer: root of sequences/XX/proposals/ (from predict with an occupancy checkpoint)")
    p.add_argument("--class-weights", default=None, choices=list(CLASS_WEIGHTS),
                   help="semantic models: Eq. 6's weights from SemanticKITTI's table or the training targets "
                   "(tiny: dataset, paper: semantickitti)")
    p.add_argument("--pretrained", default=None, help="VoxFormer, paper: local torchvision ResNet-50 weights (.pth)")
    p.add_argument("--attention-core", default=None, choices=list(CORES),
                   help="VoxFormer: the implementation of Eq. 3 in its config, equal up to float rounding: reference "
                        "(grid_sample), fast (embedding_bag) or compiled (a C++ CPU kernel built on first use) "
                        "(the preset's: tiny reference, the others fast)")
    p.add_argument("--device", default=None,
                   help="cpu, cuda or cuda:N (default: CUDA when available; torchrun: LOCAL_RANK)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader processes reading the images")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true", help="replace the run in OUT (else a run there is an error)")
    p.add_argument("--stage", action=_Removed, replacement="choose the model with --model occupancy, lmscnet, "
                   "voxformer-s or voxformer-t")
    p.add_argument("--semantic", action=_Removed, replacement="LMSCNet* is --model lmscnet")
    p.add_argument("--temporal", action=_Removed, replacement="VoxFormer-T is --model voxformer-t")
    p.set_defaults(func=_train)

    p = sub.add_parser("predict", allow_abbrev=False, help="export stage 1's proposals or the benchmark predictions of a semantic model",
                       description="What is written follows from the checkpoint's model: an occupancy network writes "
                       "M_out to OUT/sequences/XX/proposals/NNNNNN.bin (packed bits, 128x128x16); VoxFormer or "
                       "LMSCNet* write raw-id labels to OUT/sequences/XX/predictions/NNNNNN.label.")
    p.add_argument("--checkpoint", required=True, help="model.pt of the model to run")
    p.add_argument("--dataset", required=True, help="dataset root (ROOT/sequences/XX/...)")
    p.add_argument("--sequences", nargs="+", required=True, help="sequence ids")
    p.add_argument("--out", required=True, help="root to write sequences/XX/... under")
    p.add_argument("--stage1-checkpoint", default=None,
                   help="VoxFormer: occupancy model.pt giving M_out (default: the one it was trained with)")
    p.add_argument("--proposals", default=None, help="VoxFormer: root of sequences/XX/proposals/ instead")
    p.add_argument("--depth-dir", default="depth", help="folder of depth .npy maps in each sequence")
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: CUDA when available)")
    p.add_argument("--stage", action=_Removed, replacement="the checkpoint names its model; pass it with --checkpoint")
    p.set_defaults(func=_predict)

    p = sub.add_parser("evaluate", allow_abbrev=False, help="score raw-id .label predictions like the benchmark's script")
    p.add_argument("--dataset", required=True, help="root with sequences/XX/voxels/ ground truth")
    p.add_argument("--predictions", required=True, help="root with sequences/XX/predictions/NNNNNN.label")
    p.add_argument("--sequences", nargs="+", required=True, help="sequence ids, e.g. 08")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=_evaluate)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)

    def one_line(message, category, filename, lineno, file=None, line=None):
        print(f"voxformer-edu {args.command}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():
        warnings.showwarning = one_line  # library warnings as one line each, like the errors
        try:
            _check_device(getattr(args, "device", None))
            return args.func(args)
        except (OSError, ValueError) as exc:  # bad files and arguments: a message, not a traceback
            print(f"voxformer-edu {args.command}: error: {_message(exc)}", file=sys.stderr)
            return 2


def _message(exc: BaseException) -> str:
    """An error as one line (an OSError of the system, "[Errno 13] Permission denied: 'x'",
    names its file itself)."""
    return " ".join(str(exc).split()) or type(exc).__name__
