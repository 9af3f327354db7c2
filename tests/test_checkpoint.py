"""Checkpoints that name their model (checkpoint.py): the table of models, configs as dicts,
the file round trip, the first format's conversion, and the errors of foreign files."""

import importlib.util
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from voxformer_edu import checkpoint, kitti
from voxformer_edu.model import OFFSETS_T, VoxFormerConfig
from voxformer_edu.occupancy import LMSCNet, LMSCNetConfig, OccupancyConfig, OccupancyNet

ROOT = Path(__file__).resolve().parent.parent


def _convert_script():
    spec = importlib.util.spec_from_file_location("convert_checkpoints", ROOT / "scripts" / "convert_checkpoints.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("kind", list(checkpoint.MODELS))
@pytest.mark.parametrize("preset", ["tiny", "paper"])
def test_configs_round_trip_as_plain_dicts(kind, preset):
    config = checkpoint.model_config(kind, preset)
    assert checkpoint.kind_of(config) == kind
    values = checkpoint.config_to_dict(config)
    assert checkpoint.config_from_dict(type(config), values) == config
    lists = {k: list(v) if isinstance(v, tuple) else v for k, v in values.items()}  # as JSON would give them
    assert checkpoint.config_from_dict(type(config), lists) == config


def test_the_table_of_models():
    lmscnet = checkpoint.model_config("lmscnet", "paper")
    assert type(lmscnet) is LMSCNetConfig and asdict(lmscnet) == {**asdict(OccupancyConfig.paper()), "classes": 20}
    assert checkpoint.model_config("voxformer-t", "tiny").frame_offsets == OFFSETS_T
    assert checkpoint.model_config("voxformer-s", "paper") == VoxFormerConfig.paper()
    assert checkpoint.model_config("voxformer-t", "small") == VoxFormerConfig.small(temporal=True)
    with pytest.raises(ValueError, match="OccupancyConfig has no preset 'small'"):
        checkpoint.model_config("occupancy", "small")
    with pytest.raises(ValueError, match="VoxFormerConfig has no preset 'huge'"):
        checkpoint.model_config("voxformer-s", "huge")
    with pytest.raises(ValueError, match="unknown model 'voxformer'"):
        checkpoint.model_config("voxformer", "tiny")
    with pytest.raises(ValueError, match="the config describes a 'occupancy' model"):
        checkpoint.build_model("lmscnet", OccupancyConfig.tiny())
    with pytest.raises(ValueError, match="LMSCNetConfig: classes must be 20"):
        LMSCNet(LMSCNetConfig(classes=2))


@pytest.mark.parametrize("kind, network", [("occupancy", OccupancyNet), ("lmscnet", LMSCNet),
                                           ("voxformer-s", None), ("voxformer-t", None)])
def test_each_model_says_what_it_reads_and_predicts(kind, network):
    """The protocol (`protocol.PipelineModel`): the kind a model names is the row that built
    it, and what it reads and is scored against follow from the paper's Fig. 2."""
    model = checkpoint.build_model(kind, checkpoint.model_config(kind, "tiny"))
    assert model.kind == kind and (network is None or type(model) is network)
    expected_reads = ("m_in",) if network else ("images", "P2", "Tr", "lidar_to_frame", "m_out")
    assert model.reads == expected_reads
    assert model.scored_against == ("target_1_2" if kind == "occupancy" else "target")
    assert model.target_key == "target_1_2"  # every tiny model's logits are at 1:2
    assert model.class_weighted == (kind != "occupancy")
    with pytest.raises(ValueError, match="needs 'occupancy', got LMSCNet"):
        checkpoint.check_kind(checkpoint.build_model("lmscnet", checkpoint.model_config("lmscnet", "tiny")),
                              "occupancy", "stage 1")


def test_unknown_config_fields_are_named():
    values = {**checkpoint.config_to_dict(OccupancyConfig.tiny()), "depth_bins": 8}
    with pytest.raises(ValueError, match=r"file.pt: OccupancyConfig has no field\(s\) \['depth_bins'\]"):
        checkpoint.config_from_dict(OccupancyConfig, values, "file.pt")


@pytest.mark.parametrize("kind", list(checkpoint.MODELS))
def test_save_and_load_rebuild_the_same_model(kind, tmp_path):
    torch.manual_seed(0)
    model = checkpoint.build_model(kind, checkpoint.model_config(kind, "tiny")).eval()
    checkpoint.save_checkpoint(tmp_path / "m.pt", model, step=7)
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    assert (state["format"], state["kind"], state["step"]) == (checkpoint.FORMAT, kind, 7)
    loaded = checkpoint.load_model(tmp_path / "m.pt")
    assert loaded.config == model.config and not loaded.training
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed


def test_a_compact_file_keeps_the_query_table_in_float16(tmp_path):
    torch.manual_seed(0)
    model = checkpoint.build_model("voxformer-s", VoxFormerConfig.tiny()).eval()
    checkpoint.save_checkpoint(tmp_path / "full.pt", model)
    checkpoint.save_checkpoint(tmp_path / "compact.pt", model, compact=True)
    state = torch.load(tmp_path / "compact.pt", weights_only=True)
    assert state["float16"] == ["queries.table"] and state["model"]["queries.table"].dtype == torch.float16
    table = model.queries.table.detach()
    saved = (tmp_path / "full.pt").stat().st_size - (tmp_path / "compact.pt").stat().st_size
    assert saved >= 2 * table.numel() - 4096  # two bytes fewer per number of the table
    loaded = checkpoint.load_model(tmp_path / "compact.pt")
    assert loaded.queries.table.dtype == torch.float32
    assert torch.equal(loaded.queries.table, table.half().float())
    assert (loaded.queries.table - table).abs().max() <= table.abs().max() * 2.0 ** -11  # float16's rounding
    for name, tensor in model.state_dict().items():  # everything else exactly
        if name != "queries.table":
            assert torch.equal(loaded.state_dict()[name], tensor), name
    with torch.no_grad():
        model.queries.table[0, 0] = 1e5  # beyond float16 (65504): an error, never an inf in the file
    with pytest.raises(ValueError, match=r"bad.pt: queries.table holds values beyond float16's range"):
        checkpoint.save_checkpoint(tmp_path / "bad.pt", model, compact=True)
    occupancy = checkpoint.build_model("occupancy", OccupancyConfig.tiny())
    checkpoint.save_checkpoint(tmp_path / "occ.pt", occupancy, compact=True)  # nothing to halve: all float32
    assert torch.load(tmp_path / "occ.pt", weights_only=True)["float16"] == []

def _old_format(model, stage, semantic=False, temporal=False) -> dict:
    """A checkpoint of the first format: the trainer's settings and a preset name."""
    config = {"stage": stage, "semantic": semantic, "temporal": temporal, "preset": "tiny", "dataset": "data",
              "steps": 3, "stage1_checkpoint": None}
    return {"config": config, "model": model.state_dict(), "step": 3, "history": []}


@pytest.mark.parametrize("kind, stage, flags", [("occupancy", 1, {}), ("lmscnet", 1, {"semantic": True}),
                                                ("voxformer-s", 2, {}), ("voxformer-t", 2, {"temporal": True})])
def test_first_format_is_refused_then_converted(kind, stage, flags, tmp_path):
    torch.manual_seed(1)
    model = checkpoint.build_model(kind, checkpoint.model_config(kind, "tiny")).eval()
    torch.save(_old_format(model, stage, **flags), tmp_path / "old.pt")
    with pytest.raises(ValueError, match="old.pt: a checkpoint of the first format.*convert_checkpoints.py"):
        checkpoint.load_model(tmp_path / "old.pt")
    converted, state = _convert_script().convert(torch.load(tmp_path / "old.pt", weights_only=True))
    checkpoint.save_checkpoint(tmp_path / "new.pt", converted, **state)
    loaded = checkpoint.load_model(tmp_path / "new.pt")
    assert checkpoint.kind_of(loaded.config) == kind and state["train_config"]["model"] == kind
    assert "stage" not in state["train_config"] and state["step"] == 3
    for name, tensor in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], tensor), name
    if stage == 1:  # the same outputs
        m_in = torch.rand(1, *kitti.GRID_SHAPE) < 0.05
        with torch.no_grad():
            assert torch.equal(loaded(m_in), model(m_in))


def test_foreign_files_get_a_message(tmp_path):
    model = checkpoint.build_model("occupancy", OccupancyConfig.tiny())
    torch.save(model.state_dict(), tmp_path / "bare.pt")
    with pytest.raises(ValueError, match=r"bare.pt: not a voxformer_edu checkpoint \(no \['kind', 'model_config', 'model'\]; a bare state_dict"):
        checkpoint.load_checkpoint(tmp_path / "bare.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    with pytest.raises(ValueError, match="list.pt: not a voxformer_edu checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "list.pt")
    (tmp_path / "text.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="text.pt: not a readable voxformer_edu checkpoint"):
        checkpoint.load_checkpoint(tmp_path / "text.pt")
    with pytest.raises(FileNotFoundError, match="none.pt: checkpoint not found"):
        checkpoint.load_checkpoint(tmp_path / "none.pt")
    checkpoint.save_checkpoint(tmp_path / "m.pt", model)
    state = torch.load(tmp_path / "m.pt", weights_only=True)
    torch.save({**state, "kind": "lmscnet"}, tmp_path / "kind.pt")
    with pytest.raises(ValueError, match="kind.pt: LMSCNetConfig: classes must be 20"):
        checkpoint.load_model(tmp_path / "kind.pt")
    state["model_config"]["encoder_channels"] = (8, 8, 8, 8)
    torch.save(state, tmp_path / "mismatch.pt")
    with pytest.raises(ValueError, match="mismatch.pt: the weights do not fit the occupancy model"):
        checkpoint.load_model(tmp_path / "mismatch.pt")
    torch.save({**state, "kind": "resnet"}, tmp_path / "unknown.pt")
    with pytest.raises(ValueError, match="unknown model 'resnet'"):
        checkpoint.load_checkpoint(tmp_path / "unknown.pt")
