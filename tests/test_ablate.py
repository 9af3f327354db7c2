"""benchmarks/ablate.py on the bundled sample: variants train, score and time into the
schema of results/ablations.json, and a finished run is not trained again."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from voxformer_edu import pipeline
from voxformer_edu.model import VoxFormerConfig

ROOT = Path(__file__).resolve().parent.parent
SAMPLE = ROOT / "data_samples"


def _ablate():
    sys.path.insert(0, str(ROOT / "benchmarks"))  # the script imports `measure` and `bench_step` beside it
    spec = importlib.util.spec_from_file_location("ablate", ROOT / "benchmarks" / "ablate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["ablate"] = module  # its dataclass looks itself up there
    spec.loader.exec_module(module)
    return module


def check_schema(payload: dict, ablate) -> None:
    """The schema of results/ablations.json (the issue's keys, scores as fractions)."""
    assert {"command", "commit", "machine", "paper", "variants"} <= set(payload)
    for name, variant in payload["variants"].items():
        assert name in ablate.VARIANTS and isinstance(variant["description"], str) and variant["runs"], name
        for run in variant["runs"]:
            assert isinstance(run["seed"], int) and set(run["ranges"]) == {"12.8", "25.6", "51.2"}, name
            for scores in run["ranges"].values():
                for key in ("iou", "precision", "recall"):
                    assert 0 <= scores[key] <= 1, (name, key)
                assert (scores["miou"] is None) == (variant["model"] is None), name  # no mIoU without semantics
                assert scores["miou"] is None or 0 <= scores["miou"] <= 1
            trained = variant["model"] is not None
            for key in ("step_seconds", "peak_memory_mib"):
                assert (isinstance(run[key], float) and run[key] > 0) if trained else run[key] is None, (name, key)


def test_variants_train_score_and_time_into_the_schema(tmp_path):
    ablate = _ablate()
    runs, results = tmp_path / "runs", tmp_path / "ablations.json"
    argv = ["--dataset", str(SAMPLE), "--train-sequences", "00", "--val-sequences", "00", "--seeds", "3",
            "--variants", "m_in_proposals", "no_self_attention", "m_in", "--preset", "tiny", "--steps", "1",
            "--repeats", "1", "--runs", str(runs), "--results", str(results)]
    torch.set_num_threads(1)
    ablate.main(argv)
    payload = json.loads(results.read_text())
    check_schema(payload, ablate)
    assert set(payload["variants"]) == {"m_in_proposals", "no_self_attention", "m_in"}
    assert payload["paper"]["table8"]["without_depth_correction"] == {"iou": 36.95, "miou": 11.36}
    # what each variant trained: the option in the model's config, the raw-depth proposals from M_in
    no_self = pipeline.load_model(runs / "no_self_attention" / "seed_3" / "model.pt")
    assert no_self.config == VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_self": 0})
    state = torch.load(runs / "m_in_proposals" / "seed_3" / "model.pt", weights_only=True)
    assert Path(state["train_config"]["proposals_dir"]) == (runs / "raw_depth_proposals").resolve()
    assert state["train_config"]["seed"] == 3
    assert sorted(p.name for p in (runs / "raw_depth_proposals").glob("sequences/00/proposals/*.bin")) == \
        ["000000.bin", "000005.bin"]
    raw = payload["variants"]["m_in"]["runs"][0]["ranges"]["51.2"]
    assert raw["recall"] > 0 and raw["miou"] is None
    # a finished run is kept as it is: its result and model are not written again
    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.suffix in (".json", ".pt")}
    ablate.main(argv)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps


def test_unknown_variants_are_refused(capsys):
    with pytest.raises(SystemExit):
        _ablate().main(["--variants", "no_depth"])
    assert "invalid choice: 'no_depth'" in capsys.readouterr().err
