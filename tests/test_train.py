"""The trainer: schedule, sampler, stage-1 training, exact resume, checkpoints."""

import numpy as np
import pytest
import torch

from voxformer_edu import checkpoint, data, evaluation, kitti, pipeline, train


@pytest.fixture(scope="module")
def root(tmp_path_factory, calib):
    """Two sequences of 2 labelled frames: a wall of depth in front of the camera."""
    root = tmp_path_factory.mktemp("stage1")
    rng = np.random.default_rng(0)
    for seq in (0, 1):
        seq_dir = kitti.sequence_dir(root, seq)
        kitti.write_calib(seq_dir / "calib.txt", calib)
        kitti.write_poses(seq_dir / "poses.txt", np.tile(np.eye(4), (6, 1, 1)))
        for f in (0, 5):
            depth = np.full((376, 1241), 8.0 + 4 * seq + f, np.float32)
            depth[:150] = 0.0  # "sky"
            kitti.write_depth(seq_dir / "depth" / f"{f:06d}.npy", depth)
            raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
            raw[:, :, :2] = 40  # road
            raw[40 + 20 * seq + 5 * f : 44 + 20 * seq + 5 * f, 100:160, :20] = 50  # a building
            kitti.write_label(seq_dir / "voxels" / f"{f:06d}.label", raw)
            kitti.write_bin(seq_dir / "voxels" / f"{f:06d}.invalid", rng.random(kitti.GRID_SHAPE) < 0.01)
    return root


def config(root, out, model="occupancy", **kw):
    base = dict(dataset=str(root), train_sequences=("00",), val_sequences=("01",),
                steps=6, batch_size=2, warmup_steps=2, checkpoint_every=2, val_every=3, out=str(out), seed=3)
    base.update(kw)
    return train.TrainConfig(model=train.recipe(model, "tiny"), **base)


def fresh_occupancy_net():
    torch.manual_seed(0)
    return checkpoint.build_model("occupancy", checkpoint.model_config("occupancy", "tiny"))


def test_lr_schedule():
    cfg = train.TrainConfig(lr=3e-4, steps=100, warmup_steps=10, min_lr_ratio=0.0)
    assert train.lr_at(0, cfg) == pytest.approx(1e-4)
    assert train.lr_at(5, cfg) == pytest.approx(2e-4)
    assert train.lr_at(10, cfg) == pytest.approx(3e-4)
    assert train.lr_at(55, cfg) == pytest.approx(1.5e-4)  # half way down the cosine
    assert train.lr_at(100, cfg) == pytest.approx(0.0)


def test_epoch_sampler_is_a_function_of_position():
    full = train.EpochSampler(5, seed=1)
    it = iter(full)
    first = [next(it) for _ in range(12)]
    assert sorted(first[:5]) == list(range(5)) and sorted(first[5:10]) == list(range(5))
    assert first[:5] != first[5:10]  # a new permutation each epoch
    it = iter(train.EpochSampler(5, seed=1, start=7))
    assert [next(it) for _ in range(5)] == first[7:12]


@pytest.mark.repeatability
def test_resume_continues_exactly(root, tmp_path):
    full = train.train(config(root, tmp_path / "full"), progress=False)
    part = config(root, tmp_path / "part")
    train.train(part, stop_at=4, progress=False)
    assert not (tmp_path / "part" / "model.pt").exists()  # interrupted: no final model yet
    state = torch.load(tmp_path / "part" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 4
    resumed = train.train(part, resume=True, progress=False)
    losses_full = [h["loss"] for h in full["history"] if "loss" in h]
    losses_resumed = [h["loss"] for h in resumed["history"] if "loss" in h]
    assert len(losses_full) == 6 and losses_resumed == losses_full  # bit for bit
    for name, tensor in full["model"].items():
        assert torch.equal(tensor, resumed["model"][name]), name
    vals = [h["val"] for h in full["history"] if "val" in h]
    assert len(vals) == 2 and set(vals[0]) == {"12.8", "25.6", "51.2"}
    model = torch.load(tmp_path / "full" / "model.pt", weights_only=True)
    assert model["step"] == 6 and "optimizer" not in model


def test_resume_refuses_another_config(root, tmp_path):
    train.train(config(root, tmp_path, steps=2), progress=False)
    with pytest.raises(ValueError, match=r"different config \(\['lr'\]\)"):
        train.train(config(root, tmp_path, steps=2, lr=1e-3), resume=True, progress=False)


def test_training_lowers_the_loss(root, tmp_path):
    cfg = config(root, tmp_path, steps=30, lr=3e-3, warmup_steps=1, val_sequences=(), checkpoint_every=100)
    history = train.train(cfg, progress=False)["history"]
    losses = [h["loss"] for h in history]
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:5])


def test_evaluate_stage1_scores_m_in_and_m_out(root):
    frames = data.Stage1Frames(root, ["01"], progress=False)
    assert len(frames) == 2 and frames[0]["m_in"].shape == (256, 256, 32) and frames[0]["m_in"].any()
    scores = evaluation.evaluate_stage1(fresh_occupancy_net(), frames)
    assert set(scores) == {"m_out", "m_in"} and set(scores["m_in"]) == {12.8, 25.6, 51.2}
    assert 0 < scores["m_in"][51.2]["precision"] <= 1
    # with the full targets, M_in is also scored on the benchmark grid: by hand here
    full = data.Stage1Frames(root, ["01"], progress=False, full_target=True)
    scores = evaluation.evaluate_stage1(fresh_occupancy_net(), full)
    tp = fp = fn = 0
    for item in full:
        evaluated = item["target"] != kitti.IGNORE
        truth = evaluated & (item["target"] > 0)
        tp += (item["m_in"] & truth).sum()
        fp += (item["m_in"] & evaluated & ~truth).sum()
        fn += (~item["m_in"] & truth).sum()
    assert scores["m_in_full"][51.2]["iou"] == pytest.approx(tp / (tp + fp + fn))


def test_bad_checkpoint_is_named(tmp_path):
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint.pt: not a readable"):
        checkpoint.load_checkpoint(tmp_path / "checkpoint.pt")
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        checkpoint.load_checkpoint(tmp_path / "none.pt")


def test_semantic_stage1_trains_with_stage2_loss_and_validates_per_class(root, tmp_path):
    """LMSCNet*: Θ_occ with 20 logits, stage 2's loss, validation on the benchmark grid."""
    cfg = config(root, tmp_path, model="lmscnet", steps=20, lr=3e-3, warmup_steps=1, val_every=20, checkpoint_every=100)
    state = train.train(cfg, progress=False)
    losses = [h["loss"] for h in state["history"] if "loss" in h]
    assert np.mean(losses[-5:]) < 0.8 * np.mean(losses[:5])
    assert {"ce_ssc", "sem_scal", "geo_scal"} <= set(state["history"][0])
    assert state["model"]["head.classify.weight"].shape[0] == 20 and state["class_weights"].shape == (20,)
    (val,) = [h["val"] for h in state["history"] if "val" in h]
    net = pipeline.load_model(tmp_path / "model.pt", kind="lmscnet")
    frames = data.Stage1Frames(root, ["01"], progress=False, full_target=True)
    direct = evaluation.evaluate(net, frames)
    assert val["51.2"]["miou"] == pytest.approx(direct[51.2]["miou"]) and direct[51.2]["iou"] > 0
