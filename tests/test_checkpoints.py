"""The committed checkpoints reproduce their validation numbers (checkpoints/validation.json,
the README's tables) on the validation sequences regenerated here from their seed."""

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from voxformer_edu import checkpoint, synth
from voxformer_edu.model import OFFSETS_T

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.repeatability  # numbers made on another machine, reproduced up to rounding
COMMITTED = json.loads((ROOT / "checkpoints" / "validation.json").read_text())


def _script():
    spec = importlib.util.spec_from_file_location("validate_checkpoints", ROOT / "scripts" / "validate_checkpoints.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def validation_root(tmp_path_factory):
    """The validation sequences, labelled frames only (all that stage 1 and VoxFormer-S read),
    with camera 2's earlier images that VoxFormer-T reads."""
    spec = COMMITTED["validation"]
    first = int(spec["sequences"][0])
    assert [f"{first + i:02d}" for i in range(len(spec["sequences"]))] == spec["sequences"]
    root = tmp_path_factory.mktemp("validation")
    synth.generate(root, len(spec["sequences"]), spec["frames"], spec["seed"], first_sequence=first,
                   progress=False, stereo=True, labelled_only=True,
                   temporal_offsets=OFFSETS_T[1:] if spec.get("temporal") else ())
    return root


def test_committed_checkpoints_load_with_weights_only():
    for name, path in COMMITTED["checkpoints"].items():
        state = torch.load(ROOT / path, map_location="cpu", weights_only=True)
        model = checkpoint.model_from_checkpoint(state)
        assert not model.training and state["kind"] == checkpoint.kind_of(model.config), name
    kinds = {name: torch.load(ROOT / path, weights_only=True)["kind"] for name, path in COMMITTED["checkpoints"].items()}
    assert kinds == {"stage1": "occupancy", "lmscnet": "lmscnet", "voxformer_s": "voxformer-s",
                     "voxformer_s_small": "voxformer-s", "voxformer_s_small_seed1": "voxformer-s",
                     "voxformer_t_small": "voxformer-t", "voxformer_s_lite0": "voxformer-s",
                     "voxformer_s_lite0_seed1": "voxformer-s", "voxformer_s_lite0_finetune": "voxformer-s",
                     "voxformer_s_lite0_finetune_seed1": "voxformer-s"}


def test_validation_numbers_reproduce(validation_root):
    torch.set_num_threads(1)
    results = _script().validate(validation_root, COMMITTED["validation"]["sequences"])
    for model, committed in COMMITTED["results"].items():
        for r, scores in committed["ranges"].items():
            got = results[model]["ranges"][r]
            assert got["n_voxels"] == scores["n_voxels"], (model, r)  # the same evaluated voxels
            for key in ("iou", "precision", "recall", "miou"):
                assert got[key] == pytest.approx(scores[key], abs=2e-3), (model, r, key)
            assert got["iou_per_class"] == pytest.approx(scores["iou_per_class"], abs=1e-2), (model, r)
