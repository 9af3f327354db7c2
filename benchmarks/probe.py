"""Where is the class known? Linear probes along VoxFormer-S (`voxformer_edu.probes`).

    python benchmarks/probe.py --dataset DATA --train-sequence 08 --test-sequence 09
        [--real ../shared/real_kitti] [--checkpoints voxformer_s_small voxformer_s_small_seed1]
        [--json results/probes.json]

A probe (`probes.LinearProbe`: class-weighted multinomial logistic regression on
standardised features) is fitted on the labelled frames of generated sequences
(`--train-sequence`, one or more) and scored on others' (`--test-sequence`). Probed features:

- image features per 16-px feature cell, labelled by the nearest labelled voxel of the
  256 x 256 x 32 target that projects into the cell (`probes.cell_labels`): EfficientNet-
  Lite0's ImageNet trunk (112 ch), the same trunk with random weights (seeded), and each
  checkpoint's own trunk and F^2D after its FPN. These probes are also scored on the real
  KITTI frames under `--real` (every frame with a scan and point labels; the labels come
  from the scan's labelled points, `lidar.labelled_voxels`, so only cells the LiDAR hits
  are labelled; each sequence's own P2);
- each checkpoint's voxel features on its query grid, labelled by the 1:2 target
  (`probes.block_labels`): the proposed queries before ("queries_in") and after
  ("queries_out") cross-attention, the voxels after self-attention and the logits, at
  the proposed voxels (P, M_out = 1) and, for the last two, at the voxels that start as
  the mask token (R, the rest). Two references: a control, the positional embedding alone
  ("position", E_x + E_y + E_z of the voxel: where it is, the same in every frame; the
  queries_in add the voxel's own table row, also the same in every frame, so neither has
  seen an image), and the model's own argmax, fitted to nothing, over all 20 classes and
  over the 19 semantic ones (what a probe, which never saw "empty", competes with).

Only voxels and cells of a semantic class (1..19) are probed: the question is which class
an occupied voxel has, not whether it is occupied; the model's own argmax may still say
"empty" there, which counts as wrong. Voxels are subsampled per frame (`--voxels-per-frame`
of P and as many of R, uniformly, seeded by the frame), every labelled cell is kept.
Accuracy is over the probed samples; "mean recall" is the mean over the classes present
of the per-class accuracy. One thread throughout.

Reading the numbers: a probe learns from the training frames only (ten labelled frames of
one sequence for 08 -> 09), while the model's head learnt from its whole training set; a
probe on the logits that scores below the model's own argmax on the same voxels is limited
by its training data, not by the features, and bounds what the other probes can show.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from measure import machine
from torch.utils.data import default_collate

from voxformer_edu import data, geometry, kitti, lidar, pipeline, probes, resources
from voxformer_edu.backbone import normalize_images
from voxformer_edu.efficientnet import efficientnet_lite0
from voxformer_edu.grid import BENCHMARK_GRID
from voxformer_edu.kitti import CLASS_NAMES, IGNORE, IMAGE_CROP, N_CLASSES
from voxformer_edu.model import VoxFormer

SPLITS = ("train", "test", "real")
VOXEL_STAGES = (  # (source suffix, feature key, subset): subset P = proposed voxels, R = the rest (mask tokens)
    ("position·P", "position", "P"), ("queries_in", "queries_in", "P"), ("queries_out", "queries_out", "P"),
    ("voxels·P", "voxels", "P"), ("logits·P", "logits", "P"), ("argmax·P", "argmax", "P"),
    ("argmax 1-19·P", "argmax 1-19", "P"),
    ("position·R", "position", "R"), ("voxels·R", "voxels", "R"), ("logits·R", "logits", "R"),
    ("argmax·R", "argmax", "R"), ("argmax 1-19·R", "argmax 1-19", "R"),
)  # "argmax": the model's own class; "argmax 1-19": its best class other than empty, like a probe's


def log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class Bank:
    """Samples per source and split: feature rows (or the model's own predictions) and labels, frame by frame."""

    def __init__(self):
        self.rows: dict[str, dict[str, list]] = {}
        self.labels: dict[str, dict[str, list]] = {}
        self.info: dict[str, dict] = {}  # per source: kind, channels, checkpoint, stage

    def add(self, source: str, split: str, rows, labels, **info) -> None:
        rows = rows.detach().cpu().numpy() if isinstance(rows, torch.Tensor) else np.asarray(rows)
        rows = rows.astype(np.float32 if rows.ndim == 2 else np.int64)  # features (n, C) or predicted classes (n,)
        self.rows.setdefault(source, {}).setdefault(split, []).append(rows)
        self.labels.setdefault(source, {}).setdefault(split, []).append(np.asarray(labels, np.int64))
        self.info.setdefault(source, info)

    def get(self, source: str, split: str):
        if split not in self.rows[source]:
            return None, None
        return np.concatenate(self.rows[source][split]), np.concatenate(self.labels[source][split])


def cell_rows(features: torch.Tensor, labelled: np.ndarray) -> torch.Tensor:
    """(C, Hf, Wf) feature map -> (n, C) rows of the labelled cells (row-major)."""
    C = features.shape[0]
    return features.reshape(C, -1).T[torch.from_numpy(labelled)]  # (n, C)


def draw(candidates: np.ndarray, cap: int, rng: np.random.Generator) -> np.ndarray:
    """At most `cap` of the candidate indices, uniformly without replacement, sorted."""
    if len(candidates) <= cap:
        return candidates
    return np.sort(rng.choice(candidates, cap, replace=False))


def upsample_mask(mask: np.ndarray, grid: tuple, out_shape: tuple) -> np.ndarray:
    """A flat x-major bool mask on `grid` repeated to the finer `out_shape` (whole factors), flat again."""
    m = mask.reshape(grid)
    for axis, (g, n) in enumerate(zip(grid, out_shape)):
        if n % g:
            raise ValueError(f"output grid {out_shape} is not a multiple of the query grid {grid}")
        m = np.repeat(m, n // g, axis=axis)
    return m.reshape(-1)


class Lite0Trunks:
    """EfficientNet-Lite0's stride-16 trunk with its ImageNet weights and with random ones (seeded)."""

    def __init__(self, seed: int):
        torch.manual_seed(seed)
        self.trunks = {"Lite0 ImageNet": efficientnet_lite0(pretrained=True, head=False),
                       "Lite0 random": efficientnet_lite0(pretrained=False, head=False)}

    @torch.no_grad()
    def add(self, bank: Bank, split: str, image: np.ndarray, cells: np.ndarray, labelled: np.ndarray) -> None:
        x = normalize_images(torch.from_numpy(image))[None]  # (1, 3, 370, 1220)
        for name, trunk in self.trunks.items():
            features = trunk.features(x)[0]  # (112, 24, 77)
            bank.add(name, split, cell_rows(features, labelled), cells[labelled], kind="image",
                     channels=features.shape[0], checkpoint=None, stage="trunk")


def add_checkpoint_frame(bank: Bank, split: str, name: str, model: VoxFormer, batch: dict, cells: np.ndarray,
                         labelled: np.ndarray, cap: int, rng: np.random.Generator) -> None:
    """One generated frame through one checkpoint: its image cells and sampled voxels of every stage."""
    c = model.config
    # 1. The features of every stage, one forward pass.
    out = probes.pipeline_features(model, batch["images"], geometry.Camera.from_batch(batch), batch["m_out"])
    for stage, label in (("trunk", "trunk"), ("image", "FPN F^2D")):
        bank.add(f"{name} {label}", split, cell_rows(out[stage][0], labelled), cells[labelled], kind="image",
                 channels=out[stage].shape[1], checkpoint=name, stage=stage)
    # 2. Labels on the query grid; the proposed (P) and the other (R) semantic voxels, subsampled.
    target = batch["target"][0].numpy()
    labels = probes.block_labels(target, c.query_grid)  # (Nq,)
    index = out["index"].cpu().numpy()
    proposed = np.zeros(len(labels), bool)
    proposed[index] = True
    semantic = (labels >= 1) & (labels < N_CLASSES)
    chosen = {"P": draw(np.flatnonzero(semantic & proposed), cap, rng),
              "R": draw(np.flatnonzero(semantic & ~proposed), cap, rng)}
    row_of = np.full(len(labels), -1)
    row_of[index] = np.arange(len(index))  # query voxel -> its row among the proposals
    # 3. The output grid: the same voxels when it is the query grid, else its own draw.
    if tuple(c.output_shape) == tuple(c.query_grid):
        out_labels, out_chosen = labels, chosen
    else:
        out_labels = probes.block_labels(target, c.output_shape)
        out_proposed = upsample_mask(proposed, c.query_grid, c.output_shape)
        out_semantic = (out_labels >= 1) & (out_labels < N_CLASSES)
        out_chosen = {"P": draw(np.flatnonzero(out_semantic & out_proposed), cap, rng),
                      "R": draw(np.flatnonzero(out_semantic & ~out_proposed), cap, rng)}
    # 4. Rows of every stage the model has.
    out["position"] = model.queries.positional_embedding().detach()  # (Nq, d) E_x + E_y + E_z, no image in it
    for suffix, key, subset in VOXEL_STAGES:
        if key in ("queries_in", "queries_out", "voxels", "position") and key not in out:
            continue  # n_cross = 0 or n_self = 0
        if key in ("queries_in", "queries_out"):  # rows of the proposals
            rows, y = out[key][torch.from_numpy(row_of[chosen[subset]])], labels[chosen[subset]]
        elif key in ("voxels", "position"):  # rows of the query grid
            rows, y = out[key][torch.from_numpy(chosen[subset])], labels[chosen[subset]]
        else:  # rows of the output grid
            logits = out["logits"][torch.from_numpy(out_chosen[subset])]  # (n, 20)
            rows = {"logits": logits, "argmax": logits.argmax(1), "argmax 1-19": logits[:, 1:].argmax(1) + 1}[key]
            y = out_labels[out_chosen[subset]]
        own = key.startswith("argmax")
        bank.add(f"{name} {suffix}", split, rows, y, kind="own" if own else "voxel", checkpoint=name, stage=suffix,
                 channels=None if own else rows.shape[1])


def real_frames(root: Path) -> list[tuple[str, int]]:
    """(sequence, frame) of every frame under `root` with a scan and point labels."""
    found = []
    for seq_dir in sorted((root / "sequences").iterdir()):
        if not (seq_dir / lidar.VELODYNE).is_dir():
            continue
        for f in kitti.frame_files(seq_dir / lidar.VELODYNE, ".bin"):
            if kitti.frame_path(root, seq_dir.name, lidar.POINT_LABELS, f, ".label").is_file():
                found.append((seq_dir.name, f))
    return found


def pct(x) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.2f}"


def most_predicted(scores: dict) -> str:
    """The class predicted most often and its share of the samples, e.g. "car 61 %"."""
    c = int(np.argmax(scores["predicted"]))
    return f"{CLASS_NAMES[c]} {100 * scores['predicted'][c] / max(scores['n'], 1):.0f} %"


def jsonable(value):
    """numpy values to lists and floats, NaN to None (strict JSON)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [jsonable(v) for v in np.asarray(value).tolist()] if isinstance(value, np.ndarray) else \
            [jsonable(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return None if math.isnan(value) else float(value)
    if isinstance(value, np.integer):
        return int(value)
    return value


def per_class_table(title: str, scores: dict[str, dict], columns: dict[str, str]) -> list[str]:
    """Markdown: recall per class (rows, classes with samples) and source (columns)."""
    names = list(columns)
    first = scores[names[0]]
    lines = [f"\n### {title}\n", f"| class | n | {' | '.join(columns.values())} |", "|---|---:|" + "---:|" * len(names)]
    for c in range(1, N_CLASSES):
        n = int(first["count"][c])
        if n:
            lines.append(f"| {CLASS_NAMES[c]} | {n} | " + " | ".join(pct(scores[s]["recall"][c]) for s in names) + " |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataset", type=Path, required=True, help="a SemanticKITTI root of generated sequences")
    parser.add_argument("--train-sequence", nargs="+", default=["08"], help="sequences to fit the probes on")
    parser.add_argument("--test-sequence", nargs="+", default=["09"], help="sequences to score them on")
    parser.add_argument("--train-frames", type=int, nargs="*", help="labelled frames of the train sequence (all)")
    parser.add_argument("--test-frames", type=int, nargs="*", help="labelled frames of the test sequence (all)")
    parser.add_argument("--real", type=Path, help="a root of real KITTI frames with scans and point labels")
    parser.add_argument("--checkpoints", nargs="+", default=["voxformer_s_small"],
                        help="VoxFormer-S checkpoints: folders of checkpoints/ or paths of model.pt files")
    parser.add_argument("--stage1", default="stage1_tiny", help="the occupancy network giving M_out")
    parser.add_argument("--voxels-per-frame", type=int, default=4000, help="voxels drawn per frame and subset")
    parser.add_argument("--iterations", type=int, default=100, help="most L-BFGS iterations per probe")
    parser.add_argument("--l2", type=float, default=1e-4, help="L2 penalty on the probe's weights")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, help="write every score here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    find = lambda name: Path(name) if Path(name).is_file() else resources.checkpoint_path(name)  # noqa: E731

    # 1. Models: stage 1, the checkpoints (VoxFormer-S only), the two Lite0 trunks.
    stage1 = pipeline.load_model(find(args.stage1), "cpu", kind="occupancy")
    models = {}
    for name in args.checkpoints:
        try:
            model = pipeline.load_model(find(name), "cpu", kind="voxformer-s")
        except ValueError as exc:
            raise SystemExit(f"probe.py reads VoxFormer-S checkpoints (one image per frame): {exc}") from None
        models[Path(name).parent.name if Path(name).is_file() else name] = model
    lite0 = Lite0Trunks(args.seed)
    bank = Bank()

    # 2. Generated frames: every source's samples, frame by frame.
    t = time.perf_counter()
    forward_s = {name: 0.0 for name in models}
    for split, sequence, wanted in [("train", seq, args.train_frames) for seq in args.train_sequence] + \
                                   [("test", seq, args.test_frames) for seq in args.test_sequence]:
        frames = data.Stage2Frames(args.dataset, [sequence], stage1=stage1, progress=False)
        chosen = [i for i, (_, f) in enumerate(frames.frames.items) if wanted is None or f in wanted]
        if not chosen:
            raise SystemExit(f"{args.dataset} sequence {sequence}: none of the labelled frames {wanted}")
        for i in chosen:
            batch = default_collate([frames[i]])
            frame = int(batch["frame"][0])
            cells = probes.cell_labels(batch["target"][0].numpy(), BENCHMARK_GRID, geometry.Camera.from_batch(batch),
                                       IMAGE_CROP).reshape(-1)  # (Hf·Wf,)
            labelled = cells != IGNORE
            lite0.add(bank, split, batch["images"][0, 0].numpy(), cells, labelled)
            for name, model in models.items():
                rng = np.random.default_rng([args.seed, int(sequence), frame])  # the same voxels for every model
                t_model = time.perf_counter()
                add_checkpoint_frame(bank, split, name, model, batch, cells, labelled, args.voxels_per_frame, rng)
                forward_s[name] += time.perf_counter() - t_model
            log(f"{split} {sequence}/{kitti.frame_name(frame)}: {int(labelled.sum())} labelled cells")
    seconds["generated frames"] = time.perf_counter() - t
    seconds.update({f"generated frames, {name}": s for name, s in forward_s.items()})

    # 3. Real frames: image features only, labelled by the scan's labelled points.
    t = time.perf_counter()
    real = real_frames(args.real) if args.real else []
    for sequence, f in real:
        frame = lidar.read_frame(args.real, sequence, f)
        truth, _ = frame.partial_truth()  # (256, 256, 32) train ids where labelled points fell, 255 elsewhere
        image = np.ascontiguousarray(frame.left[:IMAGE_CROP[0], :IMAGE_CROP[1]])  # (370, 1220, 3) top-left crop
        cells = probes.cell_labels(truth, BENCHMARK_GRID, frame.calib, IMAGE_CROP).reshape(-1)
        labelled = cells != IGNORE
        lite0.add(bank, "real", image, cells, labelled)
        for name, model in models.items():
            out = probes.image_features(model, torch.from_numpy(image)[None])
            for stage, label in (("trunk", "trunk"), ("image", "FPN F^2D")):
                bank.add(f"{name} {label}", "real", cell_rows(out[stage][0], labelled), cells[labelled])
        log(f"real {sequence}/{kitti.frame_name(f)}: {int(labelled.sum())} labelled cells")
    seconds["real frames"] = time.perf_counter() - t

    # 4. Fit every probe on train, score it on every split (the model's argmax is scored as it is).
    t = time.perf_counter()
    results = {}
    for source, info in bank.info.items():
        x_train, y_train = bank.get(source, "train")
        if info["kind"] == "own":
            predict = None
        else:
            probe = probes.LinearProbe(l2=args.l2, iterations=args.iterations).fit(x_train, y_train)
            predict = probe.predict
        scores = {}
        for split in SPLITS:
            x, y = bank.get(source, split)
            if x is not None:
                scores[split] = probes.probe_scores(x if predict is None else predict(x), y)
        results[source] = {**info, "scores": scores}
    seconds["fitting"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t_start

    # 5. Tables.
    print(f"machine: {machine()}; one thread\n")
    print(f"Probes fitted on {args.dataset} sequence {' '.join(args.train_sequence)}, scored on sequence "
          f"{' '.join(args.test_sequence)}"
          + (f" and on {len(real)} real frames ({args.real})" if real else "") + f"; {args.iterations} L-BFGS "
          f"iterations at most, L2 {args.l2:g}, class-weighted; percent.\n")
    has_real = any("real" in r["scores"] for r in results.values())
    print("## Image features per 16-px cell (nearest labelled voxel)\n")
    head = "| source | ch | train cells | train mean recall | test cells | test accuracy | test mean recall |"
    rule = "|---|---:|---:|---:|---:|---:|---:|"
    if has_real:
        head = head + " real cells | real accuracy | real mean recall | real: most predicted |"
        rule += "---:|---:|---:|---|"
    print(head + "\n" + rule)
    image_sources = [s for s, r in results.items() if r["kind"] == "image"]
    for s in image_sources:
        sc = results[s]["scores"]
        row = (f"| {s} | {results[s]['channels']} | {sc['train']['n']} | {pct(sc['train']['mean_recall'])} | "
               f"{sc['test']['n']} | {pct(sc['test']['accuracy'])} | {pct(sc['test']['mean_recall'])} |")
        if has_real:
            row += f" {sc['real']['n']} | {pct(sc['real']['accuracy'])} | {pct(sc['real']['mean_recall'])} | " \
                   f"{most_predicted(sc['real'])} |"
        print(row)
    print("\n## Voxel features per 0.4-m voxel (1:2 target); P proposed, R mask-token voxels\n")
    print("| checkpoint | stage | ch | train voxels | train mean recall | test voxels | test accuracy | "
          "test mean recall |\n|---|---|---:|---:|---:|---:|---:|---:|")
    for s, r in results.items():
        if r["kind"] in ("voxel", "own"):
            sc = r["scores"]
            stage = r["stage"] + (" (the model's own, no probe)" if r["kind"] == "own" else "")
            print(f"| {r['checkpoint']} | {stage} | {r['channels'] or '–'} | {sc['train']['n']} | "
                  f"{pct(sc['train']['mean_recall'])} | {sc['test']['n']} | {pct(sc['test']['accuracy'])} | "
                  f"{pct(sc['test']['mean_recall'])} |")
    print("\n## Recall per class, percent")
    short = {s: s.replace(" FPN F^2D", " FPN") for s in image_sources}
    tested = " ".join(args.test_sequence)
    lines = per_class_table(f"image cells, test sequence {tested}",
                            {s: results[s]["scores"]["test"] for s in image_sources}, short)
    if has_real:
        lines += per_class_table("image cells, real frames", {s: results[s]["scores"]["real"] for s in image_sources},
                                 short)
    for name in models:
        stages = {f"{name} {suffix}": suffix for suffix, _, _ in VOXEL_STAGES if f"{name} {suffix}" in results}
        for subset in ("P", "R"):
            columns = {s: label for s, label in stages.items() if label.endswith(f"·{subset}")
                       or (subset == "P" and label.startswith("queries"))}
            lines += per_class_table(f"{name}, voxels {subset}, test sequence {tested}",
                                     {s: results[s]["scores"]["test"] for s in columns}, columns)
    print("\n".join(lines))
    print("\n## Run time, seconds (one thread)\n\n| part | s |\n|---|---:|")
    for part, s in seconds.items():
        print(f"| {part} | {s:.1f} |")

    # 6. JSON.
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        record = {"machine": machine(), "threads": 1, "args": {k: str(v) if isinstance(v, Path) else v
                                                               for k, v in vars(args).items()},
                  "real_frames": [f"{s}/{kitti.frame_name(f)}" for s, f in real], "class_names": list(CLASS_NAMES),
                  "seconds": seconds, "sources": results}
        args.json.write_text(json.dumps(jsonable(record), indent=1) + "\n")
        log(f"wrote {args.json}")


if __name__ == "__main__":
    main()
