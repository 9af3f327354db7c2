"""Tests of the benchmark metrics (voxformer_edu.metrics)."""

import json
import warnings

import numpy as np
import pytest
import torch

from voxformer_edu import kitti, metrics
from voxformer_edu.metrics import (
    RANGES,
    RangeMetrics,
    SSCMetrics,
    crop_to_range,
    score_label_files,
    format_results,
    results_to_json,
)


def random_pair(rng, shape, n_classes=20, ignore_fraction=0.2):
    pred = rng.integers(0, n_classes, shape).astype(np.uint8)
    target = rng.integers(0, n_classes, shape).astype(np.uint8)
    target[rng.random(shape) < ignore_fraction] = 255
    return pred, target


# ----------------------------------------------------------------------------------------
# SSCMetrics


def test_hand_computed_example():
    #                  0  1  2  3  4  5  6  7    8    9 10 11
    target = np.array([0, 0, 0, 1, 1, 1, 2, 2, 255, 255, 0, 1]).reshape(2, 3, 2)
    pred = np.array([0, 1, 0, 1, 1, 2, 2, 0, 1, 0, 2, 0]).reshape(2, 3, 2)
    m = SSCMetrics()
    m.add_batch(pred, target)
    out = m.compute()

    # Evaluated (pred, target) pairs: (0,0) x2, (1,0), (2,0), (1,1) x2, (2,1), (0,1), (2,2), (0,2).
    expected_conf = np.zeros((20, 20), dtype=np.int64)
    expected_conf[:3, :3] = [[2, 1, 1], [1, 2, 0], [1, 1, 1]]  # rows = prediction
    np.testing.assert_array_equal(out["confusion"], expected_conf)
    assert out["n_voxels"] == 10

    # Both occupied: 2 + 1 + 1 = 4; predicted occupied 6; target occupied 6; 10 - 2 not (empty, empty).
    assert out["precision"] == pytest.approx(4 / 6)
    assert out["recall"] == pytest.approx(4 / 6)
    assert out["iou"] == pytest.approx(4 / 8)
    # empty: tp 2, fp 2, fn 2; car: tp 2, fp 1, fn 2; bicycle: tp 1, fp 2, fn 1.
    assert out["iou_per_class"][:3] == pytest.approx([2 / 6, 2 / 5, 1 / 4])
    np.testing.assert_array_equal(out["iou_per_class"][3:], 0.0)
    assert out["miou"] == pytest.approx((2 / 5 + 1 / 4) / 19)
    assert out["iou_per_class"].dtype == np.float64 and out["iou_per_class"].shape == (20,)
    assert all(type(out[k]) is float for k in ("iou", "precision", "recall", "miou"))


def naive_scores(pred, target, n_classes):
    """Per-voxel loop in float64: geometry from occupancy sets, semantics by counting."""
    pairs = [(int(p), int(t)) for p, t in zip(pred.reshape(-1), target.reshape(-1)) if t != 255]  # (N,) each
    both = sum(1 for p, t in pairs if p != 0 and t != 0)
    either = sum(1 for p, t in pairs if p != 0 or t != 0)
    pred_occ = sum(1 for p, _ in pairs if p != 0)
    target_occ = sum(1 for _, t in pairs if t != 0)
    ious = []
    for c in range(n_classes):
        tp = sum(1 for p, t in pairs if p == c and t == c)
        fp = sum(1 for p, t in pairs if p == c and t != c)
        fn = sum(1 for p, t in pairs if p != c and t == c)
        ious.append(tp / (tp + fp + fn) if tp + fp + fn else 0.0)
    return {
        "iou": both / either,
        "precision": both / pred_occ,
        "recall": both / target_occ,
        "iou_per_class": np.array(ious, dtype=np.float64),
        "miou": float(np.mean(ious[1:])),
    }


@pytest.mark.parametrize("shape", [(6, 5, 4), (3, 7, 4, 5)])
@pytest.mark.parametrize("n_classes", [20, 4])
def test_matches_naive_loop(shape, n_classes):
    rng = np.random.default_rng(sum(shape) + n_classes)
    pred, target = random_pair(rng, shape, n_classes)
    m = SSCMetrics(n_classes)
    m.add_batch(pred, target)
    out = m.compute()
    ref = naive_scores(pred, target, n_classes)
    for key in ("iou", "precision", "recall", "miou"):
        assert out[key] == pytest.approx(ref[key], abs=1e-12), key
    np.testing.assert_allclose(out["iou_per_class"], ref["iou_per_class"], atol=1e-12)


def test_ignored_voxels_change_nothing():
    rng = np.random.default_rng(1)
    pred, target = random_pair(rng, (4, 5, 6))
    clean, padded = SSCMetrics(), SSCMetrics()
    clean.add_batch(pred, target)
    extra_pred = rng.integers(0, 20, (4, 5, 6))
    padded.add_batch(np.concatenate([pred, extra_pred]), np.concatenate([target, np.full((4, 5, 6), 255)]))
    a, b = clean.compute(), padded.compute()
    np.testing.assert_array_equal(a["confusion"], b["confusion"])
    assert a["n_voxels"] == b["n_voxels"] == int((target != 255).sum())


def test_absent_class_counts_as_zero_in_the_mean():
    target = np.zeros((4, 4, 4), dtype=np.uint8)
    target[0] = 1
    target[1, 0, 0] = 255
    m = SSCMetrics()
    m.add_batch(target.clip(0, 19), target)  # perfect wherever evaluated
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = m.compute()
    assert out["iou"] == out["precision"] == out["recall"] == 1.0
    assert out["iou_per_class"][0] == 1.0 and out["iou_per_class"][1] == 1.0
    np.testing.assert_array_equal(out["iou_per_class"][2:], 0.0)
    assert out["miou"] == pytest.approx(1 / 19)


def test_zero_over_zero_is_zero_without_warnings():
    m = SSCMetrics()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        empty = m.compute()
        m.add_batch(np.zeros((2, 2, 2), dtype=np.int64), np.zeros((2, 2, 2), dtype=np.int64))  # all empty, all right
        all_empty = m.compute()
    for out in (empty, all_empty):
        assert out["iou"] == out["precision"] == out["recall"] == out["miou"] == 0.0
        assert not np.isnan(out["iou_per_class"]).any()
    assert all_empty["iou_per_class"][0] == 1.0


def test_accumulation_equals_one_big_batch_and_reset():
    rng = np.random.default_rng(2)
    pred, target = random_pair(rng, (5, 8, 6, 4))
    big, parts = SSCMetrics(), SSCMetrics()
    big.add_batch(pred, target)
    for b in range(5):
        parts.add_batch(pred[b], target[b])
    a, c = big.compute(), parts.compute()
    np.testing.assert_array_equal(a["confusion"], c["confusion"])
    assert a["miou"] == c["miou"] and a["iou"] == c["iou"]
    parts.reset()
    assert parts.compute()["n_voxels"] == 0 and not parts.confusion.any()


def test_torch_and_numpy_agree():
    rng = np.random.default_rng(3)
    pred, target = random_pair(rng, (2, 6, 6, 4))
    from_numpy, from_torch = SSCMetrics(), SSCMetrics()
    from_numpy.add_batch(pred, target)
    from_torch.add_batch(torch.from_numpy(pred).long(), torch.from_numpy(target))
    np.testing.assert_array_equal(from_numpy.confusion, from_torch.confusion)


@pytest.mark.parametrize(
    "pred, target, n_classes, error, match",
    [
        (np.zeros((2, 3, 4)), np.zeros((2, 3, 4)), 20, TypeError, "pred has dtype float64"),
        (np.zeros((2, 3, 4), int), np.zeros((2, 3, 5), int), 20, ValueError, "pred has shape .* target has shape"),
        (np.zeros((3, 4), int), np.zeros((3, 4), int), 20, ValueError, r"\(X, Y, Z\) or \(B, X, Y, Z\)"),
        (np.full((2, 2, 2), 255), np.zeros((2, 2, 2), int), 20, ValueError, r"pred holds values \[255\].*ignored"),
        (np.full((2, 2, 2), -1), np.zeros((2, 2, 2), int), 20, ValueError, r"pred holds values \[-1\]"),
        (np.zeros((2, 2, 2), int), np.full((2, 2, 2), 7), 5, ValueError, r"target holds values \[7\].*0\.\.4 or 255"),
        (np.zeros((2, 2, 2), int), np.full((2, 2, 2), 20), 20, ValueError, r"target holds values \[20\]"),
        (np.zeros((2, 2, 2), int), np.zeros((2, 2, 2), bool), 20, TypeError, "target has dtype bool"),
    ],
)
def test_bad_inputs_raise(pred, target, n_classes, error, match):
    m = SSCMetrics(n_classes)
    with pytest.raises(error, match=match):
        m.add_batch(pred, target)
    assert not m.confusion.any()


def test_bad_n_classes():
    with pytest.raises(ValueError, match="n_classes"):
        SSCMetrics(1)


# ----------------------------------------------------------------------------------------
# Ranges


@pytest.mark.parametrize("range_m, size, y_start", [(12.8, 64, 96), (25.6, 128, 64), (51.2, 256, 0)])
def test_crop_to_range_indices(range_m, size, y_start):
    X, Y, Z = kitti.GRID_SHAPE
    x_idx, y_idx, z_idx = np.meshgrid(np.arange(X), np.arange(Y), np.arange(Z), indexing="ij")
    index = np.stack([x_idx, y_idx, z_idx])  # (3, X, Y, Z)
    crop = crop_to_range(index, range_m)
    assert crop.shape == (3, size, size, Z)
    np.testing.assert_array_equal(np.unique(crop[0]), np.arange(size))
    np.testing.assert_array_equal(np.unique(crop[1]), np.arange(y_start, y_start + size))
    np.testing.assert_array_equal(np.unique(crop[2]), np.arange(Z))
    # In metres: range_m ahead of the car, range_m wide centred on it.
    x_edges = kitti.VOX_ORIGIN[0] + kitti.VOXEL_SIZE * np.array([crop[0].min(), crop[0].max() + 1])
    y_edges = kitti.VOX_ORIGIN[1] + kitti.VOXEL_SIZE * np.array([crop[1].min(), crop[1].max() + 1])
    np.testing.assert_allclose(x_edges, [0.0, range_m], atol=1e-9)
    np.testing.assert_allclose(y_edges, [-range_m / 2, range_m / 2], atol=1e-9)
    assert crop_to_range(torch.zeros(kitti.GRID_SHAPE), range_m).shape == (size, size, Z)


def test_crop_to_range_errors():
    with pytest.raises(ValueError, match=r"grid has shape \(128, 128, 32\)"):
        crop_to_range(np.zeros((128, 128, 32)), 51.2)
    with pytest.raises(ValueError, match=r"grid has shape \(30,\)"):
        crop_to_range(np.zeros(30), 51.2)
    with pytest.raises(ValueError, match="unknown range 10"):
        crop_to_range(np.zeros(kitti.GRID_SHAPE), 10)
    assert set(RANGES) == {12.8, 25.6, 51.2}


def test_crop_of_the_query_grid_is_the_same_volume():
    # the 1:2 grid cropped to a range covers the voxels that the 1:1 crop covers
    coarse = np.arange(128 * 128 * 16).reshape(128, 128, 16)
    fine = coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)
    for range_m in RANGES:
        np.testing.assert_array_equal(
            crop_to_range(coarse, range_m).repeat(2, 0).repeat(2, 1).repeat(2, 2), crop_to_range(fine, range_m)
        )
    assert crop_to_range(coarse, 12.8).shape == (32, 32, 16)


def test_range_metrics_equal_cropped_ssc_metrics():
    rng = np.random.default_rng(4)
    pred, target = random_pair(rng, (2, *kitti.GRID_SHAPE))
    per_range = RangeMetrics()
    per_range.add_batch(pred, target)
    out = per_range.compute()
    assert list(out) == [12.8, 25.6, 51.2]
    for range_m, scores in out.items():
        ref = SSCMetrics()
        ref.add_batch(crop_to_range(pred, range_m), crop_to_range(target, range_m))
        np.testing.assert_array_equal(scores["confusion"], ref.confusion)
    assert out[51.2]["n_voxels"] == int((target != 255).sum())
    with pytest.raises(ValueError, match="ranges"):
        RangeMetrics((12.8, 30.0))
    with pytest.raises(ValueError, match="pred has shape"):
        per_range.add_batch(pred[0], target)


# ----------------------------------------------------------------------------------------
# Files


def make_frame(rng):
    """A target of classes {empty, car, road, building} with ignored raw ids and invalid voxels."""
    train = rng.choice(np.array([0, 1, 9, 13], dtype=np.uint8), size=kitti.GRID_SHAPE)
    raw = kitti.train_to_raw(train)
    raw[rng.random(kitti.GRID_SHAPE) < 0.05] = 52  # other-structure: ignored
    invalid = rng.random(kitti.GRID_SHAPE) < 0.1
    return raw, invalid


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory):
    """ROOT/sequences/08/voxels with frames 0 and 5, and perfect raw-id predictions."""
    root = tmp_path_factory.mktemp("kitti")
    rng = np.random.default_rng(5)
    vox = kitti.sequence_dir(root, "08") / "voxels"
    for frame in (0, 5):
        raw, invalid = make_frame(rng)
        kitti.write_label(vox / f"{kitti.frame_name(frame)}.label", raw)
        kitti.write_bin(vox / f"{kitti.frame_name(frame)}.invalid", invalid)
        target = kitti.completion_target(raw, invalid)
        perfect = np.where(target == 255, 15, target)  # any class where not evaluated
        prediction_path = root / "sequences/08/predictions" / f"{kitti.frame_name(frame)}.label"
        kitti.write_label(prediction_path, kitti.train_to_raw(perfect))
    return root


def test_evaluate_perfect_predictions(kitti_root):
    results = score_label_files(kitti_root, kitti_root, ["08"])
    assert list(results) == [12.8, 25.6, 51.2]
    for scores in results.values():
        assert scores["iou"] == scores["precision"] == scores["recall"] == 1.0
        assert scores["miou"] == pytest.approx(3 / 19)  # car, road, building; 16 absent classes count 0
    assert results[51.2]["n_voxels"] > results[25.6]["n_voxels"] > results[12.8]["n_voxels"] > 0

    as_json = results_to_json(results)
    assert list(as_json["ranges"]) == ["12.8", "25.6", "51.2"]
    assert json.loads(json.dumps(as_json)) == as_json
    assert as_json["ranges"]["51.2"]["miou"] == pytest.approx(3 / 19) and len(as_json["iou_per_class"]) == 20
    assert as_json["range"] == 51.2 and as_json["miou"] == as_json["ranges"]["51.2"]["miou"]

    table = format_results(results)
    lines = table.splitlines()
    assert lines[0].split() == ["Range", "12.8m", "25.6m", "51.2m"]
    assert lines[1].split() == ["IoU", "(%)", "100.00", "100.00", "100.00"]
    assert lines[4].split() == ["mIoU", "(%)", "15.79", "15.79", "15.79"]
    assert [line.split()[0] for line in lines[6:]] == list(kitti.CLASS_NAMES[1:])
    assert lines[6].split()[1:] == ["100.00"] * 3 and lines[7].split()[1:] == ["0.00"] * 3
    assert format_results(as_json["ranges"]) == table


def test_evaluate_imperfect_prediction(kitti_root, tmp_path):
    pred_dir = tmp_path / "sequences/08/predictions"
    for frame in (0, 5):
        kitti.write_label(pred_dir / f"{kitti.frame_name(frame)}.label", np.full(kitti.GRID_SHAPE, 10, np.uint16))
    scores = score_label_files(kitti_root, tmp_path, 8, ranges=(51.2,))[51.2]
    # Every voxel predicted car: recall 1; precision = IoU = share of occupied targets.
    conf = scores["confusion"]
    assert conf[0].sum() == 0 and conf[2:].sum() == 0
    assert scores["recall"] == 1.0
    assert scores["precision"] == pytest.approx(conf[1, 1:].sum() / conf[1].sum())
    assert scores["iou"] == pytest.approx(scores["precision"])
    assert scores["iou_per_class"][1] == pytest.approx(conf[1, 1] / conf[1].sum())


def test_evaluate_missing_prediction_raises(kitti_root, tmp_path):
    kitti.write_label(tmp_path / "sequences/08/predictions/000000.label", np.zeros(kitti.GRID_SHAPE, np.uint16))
    with pytest.raises(kitti.KittiFormatError, match=r"000005\.label: prediction file not found"):
        score_label_files(kitti_root, tmp_path, ["08"])


@pytest.mark.parametrize("raw_id, match", [(52, r"raw ids \[52\].*no SSC class"), (7, r"do(es)? not define: \[7\]")])
def test_evaluate_bad_prediction_ids_raise(kitti_root, tmp_path, raw_id, match):
    pred_dir = tmp_path / "sequences/08/predictions"
    pred_dir.mkdir(parents=True)
    for frame in (0, 5):
        raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
        raw[3, 4, 5] = raw_id
        raw.astype("<u2").tofile(pred_dir / f"{kitti.frame_name(frame)}.label")  # write_label refuses id 7
    with pytest.raises(kitti.KittiFormatError, match=match):
        score_label_files(kitti_root, tmp_path, ["08"])


def test_evaluate_sequence_without_frames(tmp_path):
    (tmp_path / "sequences/08/voxels").mkdir(parents=True)
    with pytest.raises(kitti.KittiFormatError, match="no NNNNNN.label"):
        score_label_files(tmp_path, tmp_path, ["08"])


def test_paper_table1_rows_are_consistent():
    """The transcribed Table 1: 19 classes per row, and each mIoU is the mean of its row
    (to the paper's rounding) for the rows the project compares with."""
    for method in ("VoxFormer-T", "VoxFormer-S", "LMSCNet*", "SSCNet*"):
        for r in (12.8, 25.6, 51.2):
            row = metrics.PAPER_TABLE1[method][r]
            assert len(row["iou_per_class"]) == 19
            assert abs(np.mean(row["iou_per_class"]) - row["miou"]) < 0.01, (method, r)
    assert metrics.PAPER_TABLE1["VoxFormer-S"][51.2]["iou"] == 44.02
    assert metrics.PAPER_TABLE1["LMSCNet*"][12.8]["iou_per_class"][0] == 42.99  # car


def test_voxel_errors_by_hand():
    prediction = np.array([0, 1, 1, 9, 0, 9], np.uint8).reshape(1, 1, 6)
    target = np.array([0, 0, 1, 1, 9, 255], np.uint8).reshape(1, 1, 6)
    errors = metrics.voxel_errors(prediction, target)
    assert errors["false_positive"].ravel().tolist() == [False, True, False, False, False, False]
    assert errors["false_negative"].ravel().tolist() == [False, False, False, False, True, False]
    assert errors["wrong_class"].ravel().tolist() == [False, False, False, True, False, False]
    with pytest.raises(ValueError, match="differ in shape"):
        metrics.voxel_errors(prediction, target[..., :5])
