"""The trainer's stage 2 on the bundled sample: exact resume, class weights, M_out sources,
proposal files, model rebuild, configuration errors."""

import math
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from voxformer_edu import cli, data, evaluation, export, kitti, losses, pipeline, train
from voxformer_edu.data import SemanticKittiSSC
from voxformer_edu.model import OFFSETS_T, VoxFormer, VoxFormerConfig

SAMPLE = Path(__file__).resolve().parent.parent / "data_samples"
STAGE1 = Path(__file__).resolve().parent.parent / "checkpoints" / "stage1_tiny" / "model.pt"


@pytest.fixture(scope="module")
def proposals(tmp_path_factory):
    """M_out of the sample's two labelled frames as files, from the committed stage-1 model."""
    root = tmp_path_factory.mktemp("proposals")
    export.predict_proposals(STAGE1, SAMPLE, ["00"], root, device="cpu", progress=False)
    return root


def config(out, m_out, model="voxformer-s", options=None, **kw):
    section = train.recipe(model, "tiny", m_out=str(m_out), options=options or {})
    base = dict(dataset=str(SAMPLE), train_sequences=("00",), val_sequences=("00",),
                steps=3, batch_size=1, warmup_steps=1, checkpoint_every=1,
                val_every=100, seed=5, out=str(out))
    base.update(kw)
    return train.TrainConfig(model=section, **base)


@pytest.fixture(scope="module")
def full_run(proposals, tmp_path_factory):
    out = tmp_path_factory.mktemp("stage2_full")
    return config(out, proposals), train.train(config(out, proposals), progress=False, device="cpu")


def test_proposal_files_are_msb_first_packed_bits(tmp_path):
    m = np.zeros((128, 128, 16), bool)
    m[0, 0, 0] = m[127, 127, 15] = m[0, 0, 9] = True  # voxel k = x*128*16 + y*16 + z: 0, 262143, 9
    path = tmp_path / "sequences" / "00" / "proposals" / "000000.bin"
    kitti.write_proposals(path, torch.from_numpy(m))
    raw = path.read_bytes()
    assert len(raw) == 32768 and raw[0] == 0x80 and raw[1] == 0x40 and raw[-1] == 0x01 and sum(raw) == 0x80 + 0x40 + 1
    assert np.array_equal(kitti.read_proposals(path), m)
    assert kitti.frame_path(tmp_path, 0, kitti.PROPOSALS, 0, ".bin") == path
    with pytest.raises(ValueError, match=r"000000.bin\): grid has shape \(256, 256, 32\), expected \(128, 128, 16\)"):
        kitti.write_proposals(path, np.zeros((256, 256, 32), bool))
    path.write_bytes(raw[:100])
    with pytest.raises(kitti.KittiFormatError, match="000000.bin: expected 32768 packed bytes .* 128x128x16 grid"):
        kitti.read_proposals(path)
    with pytest.raises(FileNotFoundError, match="000005.bin: proposals file not found"):
        kitti.read_proposals(path.with_name("000005.bin"))


def test_epoch_sampler_shards_the_global_order():
    it = iter(train.EpochSampler(5, seed=2))
    order = [next(it) for _ in range(14)]
    for rank in (0, 1):
        it = iter(train.EpochSampler(5, seed=2, start=4, rank=rank, world_size=2))
        assert [next(it) for _ in range(5)] == order[4 + rank : 14 : 2]
    with pytest.raises(ValueError, match="rank must lie in 0..1"):
        train.EpochSampler(5, seed=2, rank=2, world_size=2)


@pytest.mark.repeatability
def test_stage2_resume_continues_exactly(proposals, full_run, tmp_path):
    _, full = full_run
    part = config(tmp_path, proposals)
    train.train(part, stop_at=1, progress=False, device="cpu")
    assert not (tmp_path / "model.pt").exists()
    resumed = train.train(part, resume=True, progress=False, device="cpu")
    steps_full = [h for h in full["history"] if "loss" in h]
    steps_resumed = [h for h in resumed["history"] if "loss" in h]
    assert len(steps_full) == 3 and steps_resumed == steps_full  # every term, bit for bit (dropout included)
    assert set(steps_full[0]) == {"step", "loss", "ce_ssc", "sem_scal", "geo_scal"}
    for h in steps_full:
        assert h["loss"] == pytest.approx(h["ce_ssc"] + h["sem_scal"] + h["geo_scal"], rel=1e-5)
    for name, tensor in full["model"].items():
        assert torch.equal(tensor, resumed["model"][name]), name
    # validation once, at the end, on the benchmark grid with every range and the mIoU
    vals = [h["val"] for h in full["history"] if "val" in h]
    assert len(vals) == 1 and vals == [h["val"] for h in resumed["history"] if "val" in h]
    assert set(vals[0]) == {"12.8", "25.6", "51.2"} and set(vals[0]["51.2"]) == {"iou", "precision", "recall", "miou"}


def test_stage2_checkpoint_rebuilds_the_model(full_run):
    cfg, full = full_run
    state = torch.load(Path(cfg.out) / "model.pt", weights_only=True)
    assert state["step"] == 3 and "optimizer" not in state
    # the config as given, in one spelling, with the proposals recorded relative to the run (a sibling folder)
    recorded = f"../{Path(cfg.model.m_out).name}"
    canonical = asdict(train.canonical_config(cfg))
    section = {"kind": "voxformer-s", **{k: v for k, v in canonical["model"].items() if k != "temporal"}, "m_out": recorded}
    assert state["train_config"] == {**canonical, "model": section}
    saved = train.config_from_record(state["train_config"], Path(cfg.out) / "model.pt")
    assert train.canonical_config(saved) == train.canonical_config(cfg)
    assert state["kind"] == "voxformer-s" and state["model_config"] == asdict(VoxFormerConfig.tiny())
    model = pipeline.load_model(Path(cfg.out) / "model.pt")
    assert isinstance(model, VoxFormer) and model.config == VoxFormerConfig.tiny() and not model.training
    assert state["float16"] == ["queries.table"]  # model.pt is compact; checkpoint.pt keeps float32 for resuming
    for name, tensor in model.state_dict().items():
        trained = full["model"][name].half().float() if name == "queries.table" else full["model"][name]
        assert torch.equal(tensor, trained), name
    # the validation in the history is the trained (float32) model's own score on the sample
    frames = data.Stage2Frames(SAMPLE, ["00"], proposals_dir=cfg.model.m_out, progress=False)
    direct = evaluation.evaluate(pipeline.load_model(Path(cfg.out) / "checkpoint.pt"), frames)
    val = [h["val"] for h in state["history"] if "val" in h][0]
    assert val["51.2"]["miou"] == pytest.approx(direct[51.2]["miou"]) and val["12.8"]["iou"] == pytest.approx(direct[12.8]["iou"])


def test_class_weights_dataset_and_semantickitti(full_run):
    cfg, full = full_run
    assert cfg.model.class_weights == "dataset"  # the tiny preset's choice
    frames = SemanticKittiSSC(SAMPLE, ["00"], depth_dir=None, images=False)
    counts = losses.frequencies_from_targets([frames[i]["target_1_2"] for i in range(len(frames))])
    assert torch.equal(full["class_weights"], losses.class_weights(counts))
    assert int((full["class_weights"] == 0).sum()) == int((counts == 0).sum()) > 0  # classes the sample lacks weigh 0
    paper = train.TrainConfig(model=train.recipe("voxformer-s", "paper", m_out="unused"))
    assert paper.model.class_weights == "semantickitti"
    assert torch.equal(train.stage2_class_weights(paper, frames, "target"),
                       losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES))


def test_temporal_from_stage1_on_the_fly(proposals, tmp_path):
    frames = data.Stage2Frames(SAMPLE, ["00"], OFFSETS_T, stage1=pipeline.load_model(STAGE1), progress=False)
    item = frames[1]
    assert item["images"].shape == (5, 370, 1220, 3) and item["frames"].tolist() == [5, 5, 5, 5, 2]
    # M_out computed here is the one the proposal files hold
    assert np.array_equal(item["m_out"], kitti.read_proposals(kitti.frame_path(proposals, "00", kitti.PROPOSALS, 5, ".bin")))
    cfg = config(tmp_path, STAGE1, model="voxformer-t", steps=1, val_sequences=())
    cfg = replace(cfg, model=replace(cfg.model, class_weights="semantickitti"))
    state = train.train(cfg, progress=False, device="cpu")
    assert np.isfinite(state["history"][0]["loss"])
    assert torch.equal(state["class_weights"], losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES))
    model = pipeline.load_model(tmp_path / "model.pt", kind="voxformer-t")
    assert model.config.frame_offsets == OFFSETS_T


def test_an_ablation_trains_on_raw_depth_proposals_and_scores_with_them(tmp_path):
    root = tmp_path / "m_in"
    written = export.predict_proposals(None, SAMPLE, ["00"], root, progress=False)  # no stage 1: M_in itself
    assert [p.name for p in written] == ["000000.bin", "000005.bin"]
    item = SemanticKittiSSC(SAMPLE, ["00"], images=False, targets=False)[1]
    m_in = data.m_in_of(item)  # (256, 256, 32)
    pooled = m_in.reshape(128, 2, 128, 2, 16, 2).any(axis=(1, 3, 5))  # a 0.4 m voxel is occupied if any of its 8 is
    assert np.array_equal(kitti.read_proposals(written[1]), pooled) and pooled.sum() > 0
    cfg = config(tmp_path / "run", root, steps=1, val_sequences=(), options={"n_self": 0})
    train.train(cfg, progress=False, device="cpu")
    model = pipeline.load_model(tmp_path / "run" / "model.pt")
    assert model.config == VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_self": 0})
    scored = evaluation.evaluate_checkpoint(tmp_path / "run" / "model.pt", SAMPLE, ["00"], device="cpu")  # its proposals
    frames = data.Stage2Frames(SAMPLE, ["00"], proposals_dir=root, progress=False)
    assert scored[51.2]["miou"] == pytest.approx(evaluation.evaluate(model, frames)[51.2]["miou"])
    with pytest.raises(ValueError, match="one source of M_out"):
        evaluation.evaluate_checkpoint(tmp_path / "run" / "model.pt", SAMPLE, ["00"], stage1_checkpoint=STAGE1,
                                       proposals_dir=root)


def test_scoring_or_exporting_classes_of_an_occupancy_network_says_what_to_use():
    with pytest.raises(ValueError, match=r"model.pt \(score an occupancy network with `evaluate_stage1`\): needs "
                                         r"'lmscnet' or 'voxformer-s' or 'voxformer-t', got stage 1"):
        evaluation.evaluate_checkpoint(STAGE1, SAMPLE, ["00"], device="cpu")
    with pytest.raises(ValueError, match=r"\(predictions of classes; `predict_proposals` writes stage 1's M_out\)"):
        export.predict_labels(STAGE1, SAMPLE, ["00"], "unused", device="cpu")


def test_stage2_loss_is_the_release_sum_by_hand():
    """Uniform logits (p = 1/20 for every class) on 4 scored voxels, empty, empty, road, building (and one
    ignored): CE = log 20 whatever the weights; sem_scal per present class c: precision n_c / 4, recall 1/20,
    specificity 19/20; geo_scal: precision 2/4, recall 19/20, specificity 1/20."""
    logits = torch.zeros(1, 20, 5, 1, 1, dtype=torch.float64)
    target = torch.tensor([0, 0, 9, 13, 255]).view(1, 5, 1, 1)
    parts = losses.ssc_loss(logits, target, losses.class_weights(losses.SEMANTIC_KITTI_FREQUENCIES).double())
    log = math.log
    sem = (-log(2 / 4) - log(1 / 4) - log(1 / 4)) / 3 + log(20) - log(19 / 20)
    geo = -log(2 / 4) - log(19 / 20) + log(20)
    expected = {"ce_ssc": log(20), "sem_scal": sem, "geo_scal": geo, "loss": log(20) + sem + geo}
    assert {k: round(float(v), 10) for k, v in parts.items()} == {k: round(v, 10) for k, v in expected.items()}


@pytest.mark.parametrize("kind, fields, message", [
    ("voxformer-s", {}, "model.m_out: VoxFormer needs a source of M_out"),
    ("voxformer-s", dict(m_out="p", class_weights="uniform"), "model.class_weights must be one of"),
    ("voxformer-s", dict(m_out="p", pretrained="r50.pth"), "only the paper preset"),
    ("voxformer-s", dict(m_out="p", options={"n_slf": 0}), r"model.options .*'n_slf'"),
    ("voxformer-s", dict(m_out="p", options={"proposals": "all"}), "proposals must be one of"),
    ("occupancy", dict(preset="huge"), "OccupancyConfig has no preset 'huge'"),
    ("occupancy", dict(pos_weight=-1.0), "model.pos_weight must be a number > 0"),
    ("stage3", {}, "model must be one of"),
])
def test_config_errors_name_the_field(kind, fields, message):
    with pytest.raises(ValueError, match=message):
        train.check_config(train.TrainConfig(model=train.model_section(kind, **{"preset": "tiny", **fields})))


@pytest.mark.parametrize("kind, field", [("occupancy", "m_out"), ("occupancy", "pretrained"), ("occupancy", "class_weights"),
                                         ("lmscnet", "pos_weight"), ("lmscnet", "m_out"), ("voxformer-s", "pos_weight")])
def test_a_setting_of_another_model_cannot_be_written(kind, field):
    """Each model's section has only its own settings: the combinations that the flat config
    had to refuse (M_out for stage 1, a BCE weight for a semantic model) do not exist."""
    with pytest.raises(TypeError):
        train.SECTIONS[kind](**{field: "x"})
    with pytest.raises(train.ConfigError, match=f"model.{field} does not apply to model '{kind}'"):
        train.model_section(kind, **{field: "x"})


def test_a_train_config_of_the_flat_layout_is_read():
    """Checkpoints written before the model sections hold one flat dict; it gives the same config."""
    flat = {"model": "voxformer-t", "preset": "small", "dataset": "/d", "train_sequences": ("00",), "val_sequences": (),
            "depth_dir": "depth", "steps": 10, "batch_size": 1, "lr": 1e-3, "weight_decay": 0.01, "grad_clip": 35.0,
            "warmup_steps": 1, "min_lr_ratio": 1e-3, "pos_weight": None, "seed": 1, "checkpoint_every": 100,
            "val_every": 500, "out": "/runs/t", "stage1_checkpoint": "/s1/model.pt", "proposals_dir": None,
            "class_weights": "dataset", "pretrained": None, "model_options": {"n_self": 0}}
    cfg = train.config_from_record(flat, "/runs/t/model.pt")
    assert cfg.model == train.VoxFormerTraining(m_out="/s1/model.pt", temporal=True, preset="small",
                                                options={"n_self": 0}, class_weights="dataset")
    assert cfg.steps == 10 and cfg.out == "/runs/t"


def test_cli_train_errors_are_messages(capsys):
    code = cli.main(["train", "--model", "voxformer-s", "--dataset", str(SAMPLE), "--train-sequences", "00"])
    err = capsys.readouterr().err
    assert code == 2 and "needs one source of M_out: --stage1-checkpoint or --proposals" in err and "Traceback" not in err
    base = ["train", "--dataset", str(SAMPLE), "--train-sequences", "00"]
    for extra, message in [(["--model", "voxformer-s", "--proposals", "p", "--pos-weight", "2"],
                            "--pos-weight does not apply to --model voxformer-s"),
                           (["--model", "occupancy", "--stage1-checkpoint", str(STAGE1)],
                            "--stage1-checkpoint / --proposals does not apply to --model occupancy"),
                           (["--model", "voxformer-s", "--proposals", "p", "--stage1-checkpoint", str(STAGE1)],
                            "give one source of M_out, --stage1-checkpoint or --proposals, not both")]:
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (extra, err)
