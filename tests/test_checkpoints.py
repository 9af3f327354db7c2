"""The committed checkpoints load, and reproduce their validation numbers
(checkpoints/validation.json, the README's tables) on the validation sequences regenerated
here from their seed (conftest's `validation_root`). The scoring is shared out between this
file (stage 1 and the models trained from scratch) and test_checkpoints_pretrained.py (the
VoxFormers on ImageNet-pretrained features), so that two test workers score at once."""

import json
from pathlib import Path

import pytest
import torch

from voxformer_edu import checkpoint

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.repeatability  # numbers made on another machine, reproduced up to rounding
COMMITTED = json.loads((ROOT / "checkpoints" / "validation.json").read_text())


def test_committed_checkpoints_load_with_weights_only():
    for name, path in COMMITTED["checkpoints"].items():
        state = torch.load(ROOT / path, map_location="cpu", weights_only=True)
        model = checkpoint.model_from_checkpoint(state)
        assert not model.training and state["kind"] == checkpoint.kind_of(model.config), name
        # the file holds the model its name says: voxformer_s_* a VoxFormer-S, voxformer_t_* a VoxFormer-T
        expected = {"stage1": "occupancy", "lmscnet": "lmscnet"}.get(name, name[:11].replace("_", "-"))
        assert state["kind"] == expected, name
    assert {"stage1", "lmscnet", "voxformer_s", "voxformer_t_small",
            "voxformer_s_lite0_finetune"} <= set(COMMITTED["checkpoints"])


def test_validation_numbers_reproduce_from_scratch(reproduces_validation):
    reproduces_validation(pretrained=False)
