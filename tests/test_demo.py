"""`voxformer-edu demo` on the bundled sample: outputs, recording contents, clear errors."""

from pathlib import Path

import numpy as np
import pytest

from voxformer_edu import cli, demo, kitti, record, resources

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples"


def test_demo_writes_recording_and_figures(tmp_path, capsys):
    results = demo.run(SAMPLE, tmp_path)
    out = capsys.readouterr().out
    assert "M_out IoU" in out and str(tmp_path / "demo.rrd") in out
    assert "VoxFormer IoU" in out
    for name in ("image.png", "depth.png", "depth_error.png", "bev.png", "bev_stage1.png", "bev_prediction.png",
                 "class_iou.png", "attention.png"):
        assert (tmp_path / name).stat().st_size > 1000, name
    entities = record.read_entities(tmp_path / "demo.rrd")
    for entity in ("world/camera", "world/camera/image", "world/camera/depth", "world/pseudo_points", "world/m_in",
                   "world/m_out", "world/proposals", "world/attention", "world/camera/image/attention",
                   "world/prediction", "world/ground_truth", "world/errors/false_positive",
                   "world/errors/false_negative", "world/errors/wrong_class"):
        assert entity in entities, entity
    assert "Boxes3D:class_ids" in entities["world/ground_truth"] and "Boxes3D:class_ids" in entities["world/prediction"]
    assert "Points2D:positions" in entities["world/camera/image/attention"]
    # correction beats raw depth on the sample, and so does stage 2's completion, at every range
    for r in results["m_in"]:
        assert results["m_out"][r]["iou"] > results["m_in"][r]["iou"]
        assert results["prediction"][r]["iou"] > results["m_in"][r]["iou"] and results["prediction"][r]["miou"] > 0
    # the real frame: recorded, and scored against its scan's partial truth (stage 1 adds recall there too)
    real = results["real"]
    assert "not the benchmark's IoU" in out and str(tmp_path / "real.rrd") in out
    assert real["M_out"]["observed_recall"] > real["M_in"]["observed_recall"]
    assert 0 < real["VoxFormer-S"]["labelled_accuracy"] < 1 and 0 < real["LMSCNet*"]["labelled_accuracy"] < 1
    entities = record.read_entities(tmp_path / "real.rrd")
    for entity in ("world/camera/image", "world/camera/depth", "world/pseudo_points", "world/lidar", "world/m_in",
                   "world/m_out", "world/proposals", "world/prediction", "world/lidar_truth"):
        assert entity in entities, entity
    views = {v["name"] for v in record.read_blueprint(tmp_path / "demo.rrd")}
    assert {"prediction (scored voxels)", "ground truth"} <= views


def test_attention_queries_are_seen_and_spread_near_to_far():
    centres = np.array([[30.0, 0, 0], [5.0, 0, 0], [12.0, 0, 0], [50.0, 0, 0], [2.0, 0, 0]])
    hit = np.array([True, True, True, False, True])
    assert demo.attention_queries(centres, hit, n=3).tolist() == [4, 2, 0]  # x = 2, 12, 30; 50 m unseen
    assert demo.attention_queries(centres, np.zeros(5, bool)).tolist() == []


def test_demo_errors_name_what_is_missing(tmp_path, capsys):
    assert cli.main(["demo", "--sample", str(tmp_path / "nothing"), "--out", str(tmp_path)]) == 2
    assert "no sequences/ folder" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="none.pt: checkpoint not found"):
        demo.run(SAMPLE, tmp_path, stage1_checkpoint=tmp_path / "none.pt")
    with pytest.raises(FileNotFoundError, match="none2.pt: checkpoint not found"):
        demo.run(SAMPLE, tmp_path, stage2_checkpoint=tmp_path / "none2.pt")
    with pytest.raises(ValueError, match="a 'occupancy' checkpoint .* expected 'voxformer-s'"):
        demo.run(SAMPLE, tmp_path, stage2_checkpoint=resources.checkpoint_path("stage1_tiny"), real=False)
    # a corrupt label file is reported by name
    bad = tmp_path / "bad"
    seq = kitti.sequence_dir(bad, 0)
    seq.mkdir(parents=True)
    for f in kitti.sequence_dir(SAMPLE, 0).rglob("*"):
        if f.is_file():
            target = seq / f.relative_to(kitti.sequence_dir(SAMPLE, 0))
            target.parent.mkdir(parents=True, exist_ok=True)
            target.symlink_to(f)
    label = seq / "voxels" / "000000.label"
    label.unlink()
    label.write_bytes(b"\0" * 1000)
    with pytest.raises(kitti.KittiFormatError, match="000000.label"):
        demo.run(bad, tmp_path / "out")
