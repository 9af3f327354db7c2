"""Command line: `voxformer-edu {demo,synth,train,evaluate}` (also `python -m voxformer_edu`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from voxformer_edu.train import TrainConfig


def _synth(args) -> int:
    from voxformer_edu import depth, kitti, synth

    synth.generate(args.out, args.sequences, args.frames, args.seed, first_sequence=args.first)
    if not args.no_stereo:
        for seq in range(args.first, args.first + args.sequences):
            seq_dir = kitti.sequence_dir(args.out, seq)
            depth.write_stereo_depth(seq_dir, kitti.labelled_frames(args.out, seq))
    print(f"wrote {args.sequences} sequence(s) under {Path(args.out) / 'sequences'}")
    return 0


def _evaluate(args) -> int:
    from voxformer_edu import metrics

    results = metrics.evaluate_predictions(args.dataset, args.predictions, args.sequences)
    if args.json:
        print(json.dumps(metrics.results_to_json(results)))
    else:
        print(metrics.format_results(results))
    return 0


def _train(args) -> int:
    from voxformer_edu import train

    cfg = train.TrainConfig(
        stage=args.stage, preset=args.preset, dataset=args.dataset, train_sequences=tuple(args.train_sequences),
        val_sequences=tuple(args.val_sequences), depth_dir=args.depth_dir, steps=args.steps,
        batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay, grad_clip=args.grad_clip,
        warmup_steps=args.warmup_steps, pos_weight=args.pos_weight, seed=args.seed,
        checkpoint_every=args.checkpoint_every, val_every=args.val_every, out=args.out,
    )
    train.train(cfg, resume=args.resume)
    print(f"model: {cfg.out}/model.pt")
    return 0


def _demo(args) -> int:
    from voxformer_edu import demo

    demo.run(args.sample, args.out, sequence=args.sequence)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="voxformer-edu", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="run the pipeline on the bundled sample; write figures and a rerun recording")
    p.add_argument("--sample", default=str(Path(__file__).resolve().parent.parent / "data_samples"),
                   help="SemanticKITTI-layout root of the sample (default: the bundled data_samples/)")
    p.add_argument("--sequence", default="00", help="sequence id inside the sample")
    p.add_argument("--out", default="outputs", help="folder for demo.rrd and the PNG figures")
    p.set_defaults(func=_demo)

    p = sub.add_parser("synth", help="generate synthetic street-scene sequences in SemanticKITTI's layout")
    p.add_argument("--out", required=True, help="dataset root to write (ROOT/sequences/XX/...)")
    p.add_argument("--sequences", type=int, default=1, help="number of sequences")
    p.add_argument("--frames", type=int, default=10, help="frames per sequence (every 5th is labelled)")
    p.add_argument("--seed", type=int, default=0, help="seed; sequence XX is drawn from (seed, XX)")
    p.add_argument("--first", type=int, default=0, help="id of the first sequence")
    p.add_argument("--no-stereo", action="store_true", help="skip the stereo depth maps (depth/NNNNNN.npy)")
    p.set_defaults(func=_synth)

    p = sub.add_parser("train", help="train a stage on a SemanticKITTI-layout dataset")
    d = TrainConfig()
    p.add_argument("--stage", type=int, default=d.stage, choices=[1], help="1: the occupancy network")
    p.add_argument("--preset", default=d.preset, choices=["tiny", "paper"], help="model size")
    p.add_argument("--dataset", required=True, help="dataset root (ROOT/sequences/XX/...)")
    p.add_argument("--train-sequences", nargs="+", required=True, help="sequence ids to train on")
    p.add_argument("--val-sequences", nargs="*", default=[], help="sequence ids to validate on")
    p.add_argument("--depth-dir", default=d.depth_dir, help="folder of depth .npy maps in each sequence")
    p.add_argument("--steps", type=int, default=d.steps, help="optimiser steps")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr, help="peak learning rate")
    p.add_argument("--weight-decay", type=float, default=d.weight_decay)
    p.add_argument("--grad-clip", type=float, default=d.grad_clip, help="max gradient norm")
    p.add_argument("--warmup-steps", type=int, default=d.warmup_steps)
    p.add_argument("--pos-weight", type=float, default=d.pos_weight, help="stage 1: BCE weight of occupied voxels")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every)
    p.add_argument("--val-every", type=int, default=d.val_every)
    p.add_argument("--out", default=d.out, help="folder for checkpoint.pt (resumable) and model.pt")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.pt")
    p.set_defaults(func=_train)

    p = sub.add_parser("evaluate", help="score raw-id .label predictions like the benchmark's script")
    p.add_argument("--dataset", required=True, help="root with sequences/XX/voxels/ ground truth")
    p.add_argument("--predictions", required=True, help="root with sequences/XX/predictions/NNNNNN.label")
    p.add_argument("--sequences", nargs="+", required=True, help="sequence ids, e.g. 08")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=_evaluate)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (OSError, ValueError) as exc:  # bad files and arguments: a message, not a traceback
        print(f"voxformer-edu {args.command}: error: {exc}", file=sys.stderr)
        return 2
