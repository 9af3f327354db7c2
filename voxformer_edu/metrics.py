"""Benchmark metrics of semantic scene completion (paper §4.1 metrics, §4.2 results).

SemanticKITTI scores a method with one confusion matrix accumulated over every voxel of
every frame of a split (not a mean of per-frame scores). Rows index the prediction,
columns the target, both in train ids 0..19; voxels whose target is 255 (invalid or
unlabelled) are never counted. From that matrix `conf`:

- completion (geometry only, "is the voxel occupied?"):
  precision = Σconf[1:, 1:] / Σconf[1:, :], recall = Σconf[1:, 1:] / Σconf[:, 1:],
  IoU = Σconf[1:, 1:] / (Σconf − conf[0, 0]);
- semantics: IoU_c = tp_c / (tp_c + fp_c + fn_c) for every class c, and mIoU is the mean
  of IoU_c over the 19 semantic classes 1..19 (empty, class 0, is left out).

The paper also scores three volumes ahead of the car: 12.8 m, 25.6 m and 51.2 m deep
(`RANGES`, `crop_to_range`, `RangeMetrics`). `score_label_files` reads exported
predictions from disk like the benchmark's own script and `format_results` prints them
like the paper's Table 1.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from voxformer_edu import kitti
from voxformer_edu.grid import BENCHMARK_GRID, RANGES_M

__all__ = [
    "RANGES", "DEFAULT_RANGES", "crop_to_range", "SSCMetrics", "RangeMetrics", "voxel_errors", "score_label_files",
    "check_scored", "results_to_json", "format_results", "PAPER_TABLE1",
]

# Range (metres ahead of the car) -> ((x_start, x_stop), (y_start, y_stop)) in voxel
# indices of the 256 x 256 x 32 grid (`grid.VoxelGrid.range_slices`); z is always whole.
# Each volume is range x range metres, centred on the car sideways: 12.8 m keeps y in
# [-6.4, 6.4) m.
RANGES = {r: tuple((s.start, s.stop) for s in BENCHMARK_GRID.range_slices(r)[:2]) for r in RANGES_M}
DEFAULT_RANGES = RANGES_M


def _ratio(num, den):
    """num / den elementwise in float64, with 0/0 (and x/0) defined as 0."""
    num = np.asarray(num, dtype=np.float64)
    den = np.asarray(den, dtype=np.float64)
    return np.divide(num, den, out=np.zeros(np.broadcast(num, den).shape), where=den > 0)


def _as_class_ids(x, name: str) -> np.ndarray:
    """A numpy view of integer class ids from a numpy array or torch tensor."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    x = np.asarray(x)
    if not np.issubdtype(x.dtype, np.integer):
        raise TypeError(
            f"{name} has dtype {x.dtype}; expected integer class ids "
            f"(take the argmax over the class axis of scores first)"
        )
    return x


def crop_to_range(grid, range_m):
    """Keep the part of a grid that lies within one evaluation range.

    Args:
        grid: array/tensor of shape (..., X, Y, Z) giving any per-voxel values on a grid
            spanning the SSC volume, indexed [x, y, z] (x forward, y left): the benchmark's
            256 x 256 x 32 (the indices of `RANGES`) or a coarser copy such as the
            128 x 128 x 16 query grid, where every index is scaled by X / 256.
        range_m: 12.8, 25.6 or 51.2 (metres ahead of the car; a key of `RANGES`).

    Returns:
        array/tensor grid[..., x0:x1, y0:y1, :], a view (not a copy): for 256 x 256 x 32
        of shape (..., R, R, 32) with R = range_m / 0.2.
    """
    X, Y, Z = tuple(grid.shape[-3:]) if len(grid.shape) >= 3 else (0, 0, 0)
    GX, GY, GZ = BENCHMARK_GRID.shape
    if not (X and GX % X == 0 and X * GY == Y * GX and X * GZ == Z * GX):
        raise ValueError(
            f"crop_to_range: grid has shape {tuple(grid.shape)}, expected (..., {GX}, {GY}, {GZ}) (the full "
            f"SSC grid) or a coarser copy of it such as (..., {GX // 2}, {GY // 2}, {GZ // 2})"
        )
    try:
        slices = BENCHMARK_GRID.at_shape((X, Y, Z)).range_slices(range_m)
    except (ValueError, TypeError):
        raise ValueError(f"crop_to_range: unknown range {range_m!r}, expected one of {list(RANGES)}") from None
    return grid[(..., *slices)]


class SSCMetrics:
    """Confusion matrix of a whole split and the benchmark's scores computed from it.

    Usage::

        metrics = SSCMetrics()
        for pred, target in batches:
            metrics.add_batch(pred, target)
        scores = metrics.compute()  # scores["iou"], scores["miou"], ...

    Attributes:
        n_classes: number of classes including empty (20 for SemanticKITTI).
        confusion: int64 array (n_classes, n_classes); confusion[p, t] counts the voxels
            predicted p whose target is t.
    """

    def __init__(self, n_classes: int = kitti.N_CLASSES):
        if not 2 <= int(n_classes) <= kitti.IGNORE:
            raise ValueError(f"SSCMetrics: n_classes must lie in 2..{kitti.IGNORE}, got {n_classes}")
        self.n_classes = int(n_classes)
        self.confusion = np.zeros((self.n_classes, self.n_classes), dtype=np.int64)

    def reset(self) -> None:
        """Forget every voxel added so far."""
        self.confusion[:] = 0

    def add_batch(self, pred, target) -> None:
        """Count one frame or a batch of frames into the confusion matrix.

        Args:
            pred: integer array/tensor of shape (X, Y, Z) or (B, X, Y, Z) giving the
                predicted train id of every voxel, 0..n_classes-1 (a prediction has no
                ignore value: 255 is an error).
            target: integer array/tensor of the same shape giving the ground-truth train
                ids, 0..n_classes-1, or 255 for voxels that are not evaluated.
        """
        pred = _as_class_ids(pred, "pred")
        target = _as_class_ids(target, "target")
        if pred.shape != target.shape:
            raise ValueError(f"add_batch: pred has shape {pred.shape} but target has shape {target.shape}")
        if pred.ndim not in (3, 4):
            raise ValueError(f"add_batch: pred and target must be (X, Y, Z) or (B, X, Y, Z), got shape {pred.shape}")
        n = self.n_classes
        if pred.size and (pred.min() < 0 or pred.max() >= n):
            bad = np.unique(pred[(pred < 0) | (pred >= n)])[:10].tolist()
            hint = ""
            if kitti.IGNORE in bad:
                hint = " (255 marks ignored voxels of a target; every predicted voxel needs a class)"
            raise ValueError(f"add_batch: pred holds values {bad} outside the train ids 0..{n - 1}{hint}")

        pred = pred.reshape(-1)  # (N,)
        target = target.reshape(-1)  # (N,)
        evaluated = target != kitti.IGNORE
        pred, target = pred[evaluated], target[evaluated]
        if target.size and (target.min() < 0 or target.max() >= n):
            bad = np.unique(target[(target < 0) | (target >= n)])[:10].tolist()
            raise ValueError(f"add_batch: target holds values {bad}; expected train ids 0..{n - 1} or {kitti.IGNORE}")

        cell = pred.astype(np.int64) * n + target  # row-major index of (pred, target)
        self.confusion += np.bincount(cell, minlength=n * n).reshape(n, n)  # (n_classes, n_classes)

    def compute(self) -> dict:
        """Scores of everything added so far, as the benchmark computes them.

        Every ratio whose denominator is 0 is 0 (no NaN, no warning). In particular a
        class that appears in neither the predictions nor the targets gets IoU 0 and
        still counts in the mean over classes 1..19, as in the benchmark's own script
        (it divides by union + a tiny epsilon): a split that lacks a class caps the mIoU
        below 1 even for a perfect prediction.

        Returns:
            dict with
            - "iou", "precision", "recall": completion scores (empty vs occupied), python
              floats in [0, 1];
            - "miou": python float in [0, 1], the mean of iou_per_class[1:];
            - "iou_per_class": float64 array (n_classes,), IoU of each train id (index 0
              is empty's IoU, not part of the mIoU);
            - "confusion": int64 array (n_classes, n_classes), a copy of `confusion`;
            - "n_voxels": python int, the number of evaluated voxels.
        """
        conf = self.confusion
        both_occupied = conf[1:, 1:].sum()
        tp = np.diag(conf)
        fp = conf.sum(axis=1) - tp  # predicted c, target another class
        fn = conf.sum(axis=0) - tp  # target c, predicted another class
        iou_per_class = _ratio(tp, tp + fp + fn)
        return {
            "iou": float(_ratio(both_occupied, conf.sum() - conf[0, 0])),
            "precision": float(_ratio(both_occupied, conf[1:, :].sum())),
            "recall": float(_ratio(both_occupied, conf[:, 1:].sum())),
            "miou": float(iou_per_class[1:].mean()),
            "iou_per_class": iou_per_class,
            "confusion": conf.copy(),
            "n_voxels": int(conf.sum()),
        }


class RangeMetrics:
    """One `SSCMetrics` per evaluation range, fed whole grids (see `crop_to_range`).

    Args:
        ranges: keys of `RANGES` to score, e.g. (12.8, 25.6, 51.2).
        n_classes: number of classes including empty.
    """

    def __init__(self, ranges=DEFAULT_RANGES, n_classes: int = kitti.N_CLASSES):
        ranges = tuple(float(r) for r in ranges)
        unknown = [r for r in ranges if r not in RANGES]
        if unknown or not ranges:
            raise ValueError(f"RangeMetrics: ranges {list(ranges)} must be a non-empty subset of {list(RANGES)}")
        self.per_range = {r: SSCMetrics(n_classes) for r in ranges}

    def reset(self) -> None:
        """Forget every voxel added so far, in every range."""
        for metrics in self.per_range.values():
            metrics.reset()

    def add_batch(self, pred, target) -> None:
        """Count whole grids into every range.

        Args:
            pred: integer array/tensor of shape (256, 256, 32) or (B, 256, 256, 32) (or a
                coarser copy of the grid, e.g. 128 x 128 x 16) giving predicted train ids 0..19.
            target: integer array/tensor of the same shape giving target train ids 0..19
                or 255 (not evaluated).
        """
        if tuple(pred.shape) != tuple(target.shape):
            raise ValueError(
                f"add_batch: pred has shape {tuple(pred.shape)} but target has shape {tuple(target.shape)}"
            )
        for range_m, metrics in self.per_range.items():
            metrics.add_batch(crop_to_range(pred, range_m), crop_to_range(target, range_m))

    def compute(self) -> dict:
        """{range_m: `SSCMetrics.compute()` dict} for every range, smallest range first."""
        return {r: self.per_range[r].compute() for r in sorted(self.per_range)}


def voxel_errors(prediction, target) -> dict[str, np.ndarray]:
    """Where a prediction is wrong, among the voxels the benchmark evaluates.

    Args:
        prediction: integer (or bool) array of shape (X, Y, Z) giving train ids 0..19
            (bool: occupancy, which has no wrong class), indexed [x, y, z].
        target: uint8 array of the same shape giving train ids, 255 not evaluated.

    Returns:
        {"false_positive": predicted occupied but empty, "false_negative": occupied but
        predicted empty, "wrong_class": both occupied, classes differ}: bool arrays of the
        shape, disjoint, all False where the target is 255.
    """
    prediction, target = np.asarray(prediction), np.asarray(target)
    if prediction.shape != target.shape:
        raise ValueError(f"voxel_errors: prediction {prediction.shape} and target {target.shape} differ in shape")
    evaluated = target != kitti.IGNORE
    truth, occupied = evaluated & (target != 0), evaluated & (prediction != 0)
    return {"false_positive": occupied & ~truth, "false_negative": truth & ~occupied,
            "wrong_class": occupied & truth & (prediction != target)}


def score_label_files(dataset_root, predictions_root, sequences, ranges=DEFAULT_RANGES) -> dict:
    """Score exported predictions against the SSC ground truth, like the benchmark's script.

    For every labelled frame NNNNNN of every sequence XX (`kitti.labelled_frames`):

    - target: dataset_root/sequences/XX/voxels/NNNNNN.label (raw ids) and NNNNNN.invalid,
      through `kitti.completion_target` (train ids, 255 where not evaluated);
    - prediction: predictions_root/sequences/XX/predictions/NNNNNN.label in raw ids (as
      the benchmark expects them), mapped to train ids with `kitti.raw_to_train`.

    Args:
        dataset_root: path of the SemanticKITTI root (holds sequences/XX/voxels/).
        predictions_root: path of the root holding sequences/XX/predictions/ (may be the
            dataset root itself).
        sequences: sequence ids, e.g. ["08"] or [8]; a single id is accepted too.
        ranges: keys of `RANGES` to score.

    Returns:
        {range_m: `SSCMetrics.compute()` dict}, smallest range first. A range in which
        no voxel is scored (every target 255) scores 0 and is named in a warning.

    Raises:
        KittiFormatError: a sequence without labelled frames, a missing ground-truth
            `.invalid` or prediction file (never skipped), a file of the wrong size, a raw
            id SemanticKITTI does not define, a predicted raw id without a class
            (1, 52, 99 map to 255, which is not a prediction), or a split in which no
            voxel is scored at all.
        ValueError: a sequence given twice (its frames would count twice).
    """
    sequences = kitti.sequence_names(sequences)
    metrics = RangeMetrics(ranges)
    for sequence in sequences:
        frames = kitti.labelled_frames(dataset_root, sequence)
        voxels_dir = kitti.sequence_dir(dataset_root, sequence) / kitti.VOXELS
        if not frames:
            raise kitti.KittiFormatError(f"{voxels_dir}: no NNNNNN.label ground-truth files")
        for frame in frames:
            label_path = kitti.frame_path(dataset_root, sequence, kitti.VOXELS, frame, ".label")
            invalid_path = kitti.frame_path(dataset_root, sequence, kitti.VOXELS, frame, ".invalid")
            prediction_path = kitti.frame_path(predictions_root, sequence, kitti.PREDICTIONS, frame, ".label")
            for path, what in ((invalid_path, "ground-truth invalid mask"), (prediction_path, "prediction")):
                if not path.is_file():
                    raise kitti.KittiFormatError(f"{path}: {what} file not found")
            raw_target = kitti.read_label(label_path)
            target = kitti.completion_target(raw_target, kitti.read_bin(invalid_path), str(label_path))
            raw_prediction = kitti.read_label(prediction_path)
            prediction = kitti.raw_to_train(raw_prediction, source=str(prediction_path))
            unclassed = prediction == kitti.IGNORE
            if unclassed.any():
                ids = np.unique(raw_prediction[unclassed]).tolist()
                raise kitti.KittiFormatError(
                    f"{prediction_path}: {int(unclassed.sum())} voxels carry raw ids {ids}, which have no "
                    f"SSC class (they map to {kitti.IGNORE}); export a class for every voxel"
                )
            metrics.add_batch(prediction, target)
    results = metrics.compute()
    check_scored(results, f"{dataset_root}, sequences {', '.join(sequences)}")
    return results


def check_scored(results: dict, split: str) -> None:
    """Refuse scores of a split in which no voxel is scored (0/0, printed as 0.00), and warn
    of a range without scored voxels (its 0.00 is no score either).

    Args:
        results: {range_m: `SSCMetrics.compute()` dict}.
        split: what was scored, for the messages.
    """
    empty = [r for r, s in results.items() if s["n_voxels"] == 0]
    if len(empty) == len(results):
        raise kitti.KittiFormatError(f"{split}: no voxel is scored (every target voxel is 255, invalid or "
                                     "unlabelled): there is nothing to score")
    if empty:
        warnings.warn(f"{split}: no voxel is scored within {', '.join(f'{r:g} m' for r in empty)}; "
                      "those ranges' 0.00 are no score", stacklevel=3)


def format_results(results: dict) -> str:
    """A text table of scores laid out like the paper's Table 1.

    Args:
        results: {range_m: compute-dict} as returned by `score_label_files` or
            `RangeMetrics.compute` (the "ranges" of `results_to_json` work too).

    Returns:
        The table as one string: a column per range, rows IoU, Precision, Recall, mIoU and
        the IoU of every class 1..19, all in percent with two decimals.
    """
    ranges = sorted(results, key=float)
    n_classes = len(results[ranges[0]]["iou_per_class"])
    names = kitti.CLASS_NAMES if n_classes == kitti.N_CLASSES else [f"class {c}" for c in range(n_classes)]
    rows = [("IoU (%)", "iou"), ("Precision (%)", "precision"), ("Recall (%)", "recall"), ("mIoU (%)", "miou")]
    width = max(len(label) for label in [*(r[0] for r in rows), *names])

    def line(label, values):
        return f"{label:<{width}}" + "".join(f"{v:>10}" for v in values)

    out = [line("Range", [f"{float(r):g}m" for r in ranges])]
    out += [line(label, [f"{100 * results[r][key]:.2f}" for r in ranges]) for label, key in rows]
    out.append("-" * len(out[0]))
    for c in range(1, n_classes):
        out.append(line(names[c], [f"{100 * results[r]['iou_per_class'][c]:.2f}" for r in ranges]))
    return "\n".join(out)


def results_to_json(results: dict) -> dict:
    """Scores as plain python values, ready for `json.dumps`.

    The top level carries the keys of `SSCMetrics.compute` for the largest range present
    (51.2 m, the benchmark's own number), so a tool that reads "iou" or "miou" gets the
    full-volume score; "ranges" holds every range.

    Args:
        results: {range_m: compute-dict} as returned by `score_label_files`.

    Returns:
        {"iou", "precision", "recall", "miou": floats in [0, 1]; "iou_per_class": 20
        floats; "confusion": list of lists of ints (rows = prediction); "n_voxels": int;
        "range": the largest range in metres; "ranges": {"12.8": {same keys}, ...}}.
    """

    def plain(scores):
        return {
            "iou": float(scores["iou"]),
            "precision": float(scores["precision"]),
            "recall": float(scores["recall"]),
            "miou": float(scores["miou"]),
            "iou_per_class": np.asarray(scores["iou_per_class"], dtype=np.float64).tolist(),
            "confusion": np.asarray(scores["confusion"], dtype=np.int64).tolist(),
            "n_voxels": int(scores["n_voxels"]),
        }

    ranges = sorted(results, key=float)
    return {
        **plain(results[ranges[-1]]),
        "range": float(ranges[-1]),
        "ranges": {f"{float(r):g}": plain(results[r]) for r in ranges},
    }


# The paper's Table 1 (SemanticKITTI val, camera-based methods), in percent, per range (m):
# IoU, precision, recall, mIoU and the IoU of classes 1..19 in train-id order (car ... traffic-sign).
# LMSCNet* and SSCNet* are the LiDAR networks run on the pseudo point cloud of stereo depth.
PAPER_TABLE1 = {
    "VoxFormer-T": {
        12.8: {"iou": 65.38, "precision": 76.54, "recall": 81.77, "miou": 21.55,
               "iou_per_class": (44.90, 5.22, 2.98, 9.80, 17.21, 4.44, 2.65, 0.00, 75.45, 21.01, 45.39, 0.00, 25.13, 16.17, 43.55, 21.39, 42.82, 20.66, 10.63)},
        25.6: {"iou": 57.69, "precision": 69.95, "recall": 76.70, "miou": 18.42,
               "iou_per_class": (37.46, 2.87, 1.24, 10.38, 10.61, 3.50, 3.92, 0.00, 66.15, 23.96, 34.53, 0.76, 29.45, 11.15, 38.07, 12.75, 39.61, 15.56, 8.09)},
        51.2: {"iou": 44.15, "precision": 62.06, "recall": 60.47, "miou": 13.35,
               "iou_per_class": (26.54, 1.28, 0.56, 7.26, 7.81, 1.93, 1.97, 0.00, 53.57, 19.69, 26.52, 0.42, 19.54, 7.31, 26.10, 6.10, 33.06, 9.15, 4.94)},
    },
    "VoxFormer-S": {
        12.8: {"iou": 65.35, "precision": 77.65, "recall": 80.49, "miou": 17.66,
               "iou_per_class": (39.78, 3.04, 2.84, 7.50, 8.71, 4.10, 6.82, 0.00, 72.40, 10.79, 39.35, 0.00, 17.91, 12.98, 40.50, 15.81, 32.25, 14.47, 6.19)},
        25.6: {"iou": 57.54, "precision": 70.85, "recall": 75.39, "miou": 16.48,
               "iou_per_class": (35.24, 1.48, 1.10, 7.47, 4.98, 3.31, 7.14, 0.00, 65.74, 18.49, 33.20, 1.54, 24.09, 10.63, 34.68, 10.64, 35.08, 11.95, 6.29)},
        51.2: {"iou": 44.02, "precision": 62.32, "recall": 59.99, "miou": 12.35,
               "iou_per_class": (25.79, 0.59, 0.51, 5.63, 3.77, 1.78, 3.32, 0.00, 54.76, 15.50, 26.35, 0.70, 17.65, 7.64, 24.39, 5.08, 29.96, 7.11, 4.18)},
    },
    "MonoScene": {
        12.8: {"iou": 38.42, "precision": 51.22, "recall": 60.60, "miou": 12.25,
               "iou_per_class": (24.34, 0.07, 0.05, 15.44, 1.18, 0.90, 0.54, 0.00, 57.37, 20.04, 27.81, 1.73, 16.67, 7.57, 19.52, 2.02, 31.72, 3.10, 3.69)},
        25.6: {"iou": 38.55, "precision": 51.96, "recall": 59.91, "miou": 12.22,
               "iou_per_class": (24.64, 0.23, 0.20, 13.84, 2.13, 1.37, 1.00, 0.00, 57.11, 18.60, 27.58, 2.00, 15.97, 7.37, 19.68, 2.57, 31.59, 3.79, 2.54)},
        51.2: {"iou": 36.80, "precision": 52.19, "recall": 55.50, "miou": 11.30,
               "iou_per_class": (23.29, 0.28, 0.59, 9.29, 2.63, 2.00, 1.07, 0.00, 55.89, 14.75, 26.50, 1.63, 13.55, 6.60, 17.98, 2.44, 29.84, 3.91, 2.43)},
    },
    "LMSCNet*": {
        12.8: {"iou": 65.52, "precision": 86.51, "recall": 72.98, "miou": 15.69,
               "iou_per_class": (42.99, 0.00, 0.00, 0.76, 0.00, 0.00, 0.00, 0.00, 73.85, 15.63, 42.29, 0.00, 22.46, 5.84, 39.04, 6.32, 41.59, 7.28, 0.00)},
        25.6: {"iou": 54.89, "precision": 82.21, "recall": 62.29, "miou": 14.13,
               "iou_per_class": (35.41, 0.00, 0.00, 3.49, 0.00, 0.00, 0.00, 0.00, 67.56, 13.22, 34.20, 0.00, 27.83, 4.42, 33.32, 3.01, 41.51, 4.43, 0.00)},
        51.2: {"iou": 38.36, "precision": 77.60, "recall": 43.13, "miou": 9.94,
               "iou_per_class": (23.62, 0.00, 0.00, 1.69, 0.00, 0.00, 0.00, 0.00, 54.90, 9.89, 25.43, 0.00, 14.55, 3.27, 20.19, 1.06, 32.30, 2.04, 0.00)},
    },
    "SSCNet*": {
        12.8: {"iou": 59.51, "precision": 65.38, "recall": 86.89, "miou": 16.32,
               "iou_per_class": (37.48, 0.00, 0.00, 10.23, 7.60, 0.00, 0.00, 0.00, 72.27, 15.55, 40.88, 0.00, 18.19, 5.31, 36.34, 13.35, 37.61, 11.36, 3.86)},
        25.6: {"iou": 53.20, "precision": 59.13, "recall": 84.15, "miou": 14.55,
               "iou_per_class": (31.09, 0.00, 0.00, 8.49, 4.55, 0.00, 0.02, 0.00, 65.78, 13.35, 32.84, 0.01, 24.59, 4.53, 33.17, 8.53, 38.46, 8.33, 2.65)},
        51.2: {"iou": 40.93, "precision": 48.77, "recall": 71.80, "miou": 10.27,
               "iou_per_class": (22.32, 0.00, 0.00, 4.69, 2.43, 0.00, 0.01, 0.00, 51.28, 9.07, 22.38, 0.02, 15.20, 3.57, 22.24, 4.33, 31.21, 4.83, 1.49)},
    },
}
