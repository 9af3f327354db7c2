"""`voxformer-edu predict`: stage 1's proposal files, the semantic models' benchmark
predictions, and the round trip predict -> evaluate on the bundled sample."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from voxformer_edu import cli, data, evaluation, geometry, kitti, metrics, pipeline
from voxformer_edu.occupancy import predict_occupancy

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples"
STAGE1 = Path(__file__).resolve().parent.parent / "checkpoints" / "stage1_tiny" / "model.pt"


@pytest.fixture(scope="module")
def proposals(tmp_path_factory):
    root = tmp_path_factory.mktemp("proposals")
    assert cli.main(["predict", "--checkpoint", str(STAGE1), "--dataset", str(SAMPLE),
                     "--sequences", "00", "--out", str(root), "--device", "cpu"]) == 0
    return root


@pytest.fixture(scope="module")
def stage2(proposals, tmp_path_factory):
    """A tiny stage-2 model trained for 2 steps through the command line."""
    out = tmp_path_factory.mktemp("stage2")
    assert cli.main(["train", "--model", "voxformer-s", "--dataset", str(SAMPLE), "--train-sequences", "00",
                     "--proposals", str(proposals), "--steps", "2", "--warmup-steps", "1", "--lr", "1e-3",
                     "--out", str(out), "--device", "cpu"]) == 0
    return out / "model.pt"


def test_predict_stage1_writes_m_out(proposals):
    files = sorted((proposals / "sequences" / "00" / "proposals").iterdir())
    assert [f.name for f in files] == ["000000.bin", "000005.bin"]
    assert all(f.stat().st_size == 128 * 128 * 16 // 8 for f in files)
    net = pipeline.load_model(STAGE1)
    frames = data.Stage1Frames(SAMPLE, ["00"], progress=False)
    for f, item in zip(files, frames):
        with torch.no_grad():
            m_out = predict_occupancy(net(torch.from_numpy(item["m_in"])[None]))[0].numpy()
        assert np.array_equal(kitti.read_proposals(f), m_out) and 0.01 < m_out.mean() < 0.5


def test_predict_stage2_then_evaluate(proposals, stage2, tmp_path, capsys):
    state = torch.load(stage2, weights_only=True)
    assert state["kind"] == "voxformer-s" and state["train_config"]["model"]["class_weights"] == "dataset"  # tiny's recipe
    out = tmp_path / "pred"
    assert cli.main(["predict", "--checkpoint", str(stage2), "--proposals", str(proposals),
                     "--dataset", str(SAMPLE), "--sequences", "00", "--out", str(out), "--device", "cpu"]) == 0
    files = sorted((out / "sequences" / "00" / "predictions").iterdir())
    assert [f.name for f in files] == ["000000.label", "000005.label"]
    assert all(f.stat().st_size == 256 * 256 * 32 * 2 for f in files)
    capsys.readouterr()
    assert cli.main(["evaluate", "--dataset", str(SAMPLE), "--predictions", str(out), "--sequences", "00", "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)

    # the same scores computed here, from the model's predictions in train ids
    model = pipeline.load_model(stage2)
    frames = data.Stage2Frames(SAMPLE, ["00"], proposals_dir=proposals, progress=False)
    direct = metrics.RangeMetrics()
    for i, f in enumerate(files):
        b = torch.utils.data.default_collate([frames[i]])
        labels = model.predict(b["images"], geometry.Camera.from_batch(b), b["m_out"])[0].numpy()
        assert np.array_equal(kitti.read_label(f), kitti.train_to_raw(labels))  # raw ids on disk
        direct.add_batch(labels, frames[i]["target"])
    assert scored == metrics.results_to_json(direct.compute())
    assert 0 < scored["iou"] < 1 and scored["n_voxels"] > 0

    # stage 1 on the fly gives the same files, and so does the source recorded in the checkpoint
    for extra, name in (["--stage1-checkpoint", str(STAGE1)], "fly"), ([], "recorded"):
        assert cli.main(["predict", "--checkpoint", str(stage2), *extra, "--dataset", str(SAMPLE),
                         "--sequences", "00", "--out", str(tmp_path / name), "--device", "cpu"]) == 0
        for f in files:
            assert (tmp_path / name / "sequences" / "00" / "predictions" / f.name).read_bytes() == f.read_bytes()


def test_predict_errors_are_messages(proposals, stage2, tmp_path, capsys):
    args = ["--dataset", str(SAMPLE), "--sequences", "00", "--out", str(tmp_path)]
    assert cli.main(["predict", "--checkpoint", str(STAGE1), "--proposals", str(proposals), *args]) == 2
    assert "--stage1-checkpoint and --proposals are for VoxFormer" in capsys.readouterr().err
    assert cli.main(["predict", "--checkpoint", str(stage2), "--stage1-checkpoint", str(stage2), *args]) == 2
    assert "a 'voxformer-s' checkpoint" in capsys.readouterr().err
    assert cli.main(["predict", "--checkpoint", str(stage2), "--stage1-checkpoint", str(STAGE1),
                     "--proposals", str(proposals), *args]) == 2
    assert "not both" in capsys.readouterr().err
    assert cli.main(["predict", "--checkpoint", str(stage2), "--proposals", str(tmp_path / "none"), *args]) == 2
    err = capsys.readouterr().err
    assert "none/sequences/00/proposals/000000.bin: proposals file not found" in err and "Traceback" not in err


def test_lmscnet_baseline_predicts_labels_from_depth(tmp_path, capsys):
    """The semantic stage-1 network (LMSCNet*): trained through the CLI, exported as raw-id
    labels from the depth maps alone, scored by `evaluate` like VoxFormer."""
    out = tmp_path / "lmscnet"
    assert cli.main(["train", "--model", "lmscnet", "--dataset", str(SAMPLE), "--train-sequences", "00",
                     "--steps", "2", "--warmup-steps", "1", "--lr", "1e-3", "--out", str(out), "--device", "cpu"]) == 0
    checkpoint = out / "model.pt"
    assert cli.main(["predict", "--checkpoint", str(checkpoint), "--dataset", str(SAMPLE),
                     "--sequences", "00", "--out", str(tmp_path / "pred"), "--device", "cpu"]) == 0
    capsys.readouterr()
    assert cli.main(["evaluate", "--dataset", str(SAMPLE), "--predictions", str(tmp_path / "pred"),
                     "--sequences", "00", "--json"]) == 0
    scored = json.loads(capsys.readouterr().out)

    # the reference: argmax of the 1:2 logits, each voxel repeated over its 2 x 2 x 2 block
    net = pipeline.load_model(checkpoint, kind="lmscnet")
    frames = data.Stage1Frames(SAMPLE, ["00"], progress=False, full_target=True)
    direct = metrics.RangeMetrics()
    for i in range(len(frames)):
        with torch.no_grad():
            coarse = net(torch.from_numpy(frames[i]["m_in"])[None])[0].argmax(0).numpy()  # (128, 128, 16)
        labels = coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2)  # (256, 256, 32)
        path = tmp_path / "pred" / "sequences" / "00" / "predictions" / f"{5 * i:06d}.label"  # frames 0 and 5
        assert np.array_equal(kitti.read_label(path), kitti.train_to_raw(labels))
        direct.add_batch(labels, frames[i]["target"])
    assert scored == metrics.results_to_json(direct.compute())
    assert evaluation.evaluate(net, frames)[51.2]["miou"] == pytest.approx(scored["miou"])

    # it gives no M_out
    with pytest.raises(ValueError, match=r"needs .occupancy., got LMSCNet\*"):
        pipeline.m_out(net, kitti.read_depth(kitti.frame_path(SAMPLE, "00", kitti.DEPTH, 0, ".npy")),
                       kitti.read_calib(kitti.sequence_dir(SAMPLE, "00") / "calib.txt"))
