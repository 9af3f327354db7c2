"""benchmarks/ablate.py on the bundled sample: variants train, score and time into the
schema of results/ablations.json, a finished run is not trained again, and notebook 08 states what
the committed results show."""

import argparse
import dataclasses
import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest
import torch

from voxformer_edu import pipeline
from voxformer_edu.model import VoxFormerConfig

RANGES = ("12.8", "25.6", "51.2")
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
    assert payload["runs_made_by"] == [{"command": " ".join(["python", "benchmarks/ablate.py", *argv]),
                                        "commit": payload["commit"]}]  # every run says what made it
    # what each variant trained: the option in the model's config, the raw-depth proposals from M_in
    no_self = pipeline.load_model(runs / "no_self_attention" / "seed_3" / "model.pt")
    assert no_self.config == VoxFormerConfig(**{**VoxFormerConfig.tiny().__dict__, "n_self": 0})
    assert json.loads((runs / "no_self_attention" / "seed_3" / "result.json").read_text())["attention_core"] == \
        no_self.config.attention_core == "reference"  # the tiny preset's core, recorded
    state = torch.load(runs / "m_in_proposals" / "seed_3" / "model.pt", weights_only=True)
    assert Path(state["train_config"]["model"]["m_out"]) == (runs / "raw_depth_proposals").resolve()
    assert state["train_config"]["seed"] == 3
    assert sorted(p.name for p in (runs / "raw_depth_proposals").glob("sequences/00/proposals/*.bin")) == \
        ["000000.bin", "000005.bin"]
    raw = payload["variants"]["m_in"]["runs"][0]["ranges"]["51.2"]
    assert raw["recall"] > 0 and raw["miou"] is None
    # a finished run is kept as it is: its result and model are not written again
    stamps = {p: p.stat().st_mtime_ns for p in runs.rglob("*") if p.suffix in (".json", ".pt")}
    ablate.main(argv)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    # --retime times the trained variants' steps again into their runs, and trains nothing
    models = {p: p.stat().st_mtime_ns for p in stamps if p.suffix == ".pt"}
    ablate.main([*argv, "--retime"])
    assert {p: p.stat().st_mtime_ns for p in models} == models
    retimed = {name: json.loads((runs / name / "seed_3" / "result.json").read_text()) for name in payload["variants"]}
    assert {name for name, run in retimed.items() if "retimed_by" in run} == {"m_in_proposals", "no_self_attention"}
    assert retimed["no_self_attention"]["retimed_by"] == " ".join(["python", "benchmarks/ablate.py", *argv, "--retime"])
    check_schema(json.loads(results.read_text()), ablate)
    # a later sitting with only the results file: runs made alike are written back and kept, not trained again
    later = [*argv[:argv.index("--runs")], "--runs", str(tmp_path / "later"), "--results", str(results)]
    ablate.main(later)
    assert not list((tmp_path / "later").rglob("*.pt"))
    assert json.loads(results.read_text())["variants"] == {
        name: {**variant, "runs": [retimed[name]]} for name, variant in payload["variants"].items()}
    # ...and a run made otherwise (another number of steps) is not: only the untrained raw-depth row matches
    other = ablate.parse_args([*later[:later.index("--runs")], "--steps", "2", "--runs", str(tmp_path / "other"),
                               "--results", str(results)])
    assert [p.parent.parent.name for p in ablate.restore(other)] == ["m_in"]


@pytest.mark.parametrize("recorded, option, message", [
    ({"kernel": "compiled"}, [], r"\['compiled'\] attention core\(s\), the retiming 'reference'"),
    ({"kernel": "torch"}, ["--attention-core", "compiled"], r"\['fast'\] attention core\(s\), the retiming 'compiled'"),
    ({"attention_core": "fast"}, [], r"\['fast'\] attention core\(s\), the retiming 'reference'"),
])
def test_retiming_with_another_attention_core_is_refused(tmp_path, recorded, option, message):
    # result.json files that record a "kernel" ("torch": the fast core) read as their attention core
    ablate = _ablate()
    run = tmp_path / "no_self_attention" / "seed_0"
    run.mkdir(parents=True)
    (run / "result.json").write_text(json.dumps({"seed": 0, "preset": "tiny", **recorded}))
    with pytest.raises(SystemExit, match=r"no_self_attention: its runs used the " + message):
        ablate.main(["--retime", "--variants", "no_self_attention", "--runs", str(tmp_path),
                     "--results", str(tmp_path / "out.json"), *option])


def test_the_attention_core_option_reaches_the_voxformer_variants_only():
    ablate = _ablate()
    no_self = ablate.VARIANTS["no_self_attention"]
    assert ablate.section(no_self, "small", "compiled").options == {"n_self": 0, "attention_core": "compiled"}
    assert ablate.section(no_self, "small", None, m_out="s1.pt").options == {"n_self": 0}
    assert ablate.section(no_self, "small", None, m_out="s1.pt").m_out == "s1.pt"
    assert ablate.section(ablate.VARIANTS["lmscnet"], "paper", "compiled", m_out="s1.pt").options == {}
    assert ablate.attention_core_of(ablate.VARIANTS["voxformer_s"], "small", None) == "fast"
    assert ablate.attention_core_of(ablate.VARIANTS["lmscnet"], "paper", "compiled") is None


def test_unknown_variants_are_refused(capsys):
    with pytest.raises(SystemExit):
        _ablate().main(["--variants", "no_depth"])
    assert "invalid choice: 'no_depth'" in capsys.readouterr().err


# The claims of notebook 08, decided here again from the file, independently of the notebook's code:
# "holds" when every seed of A is above every seed of B, "does not hold" when A's mean is not above
# B's, "within the seed spread" otherwise; a claim of several comparisons takes the worst of them.
VERDICTS = ("holds", "does not hold", "within the seed spread", "not measured yet")


def _runs(payload, name, key, rng="51.2"):
    if name not in payload["variants"]:
        return None
    runs = payload["variants"][name]["runs"]
    return [run["ranges"][rng][key] if key in ("iou", "miou") else run[key] for run in runs]


def _mean(values):
    return sum(values) / len(values)


def _beats(a, b):
    if a is None or b is None:
        return "not measured yet"
    if _mean(a) <= _mean(b):
        return "does not hold"
    return "holds" if min(a) > max(b) else "within the seed spread"


def _worst(verdicts):
    return next((v for v in ("not measured yet", "does not hold", "within the seed spread") if v in verdicts), "holds")


def expected_claims(payload) -> dict:
    r = lambda name, key, rng="51.2": _runs(payload, name, key, rng)  # noqa: E731
    both = lambda a, b: _worst([_beats(r(a, k), r(b, k)) for k in ("iou", "miou")])  # noqa: E731
    ranges = ("12.8", "25.6", "51.2")
    dense = [_beats(r("dense_queries", k), r("voxformer_s", k)) for k in ("iou", "miou")]
    memory = _beats(r("dense_queries", "peak_memory_mib"), r("voxformer_s", "peak_memory_mib"))
    match = ("not measured yet" if "not measured yet" in (*dense, memory)
             else "holds" if "holds" not in dense and memory == "holds" else "does not hold")
    claims = {
        "Depth correction helps": both("voxformer_s", "m_in_proposals"),
        "Occupancy proposals beat random ones at the same count": both("voxformer_s", "random_proposals"),
        "Occupancy proposals match dense queries at lower memory": match,
        "Cross-attention helps": both("voxformer_s", "no_cross_attention"),
        "Self-attention helps": _beats(r("voxformer_s", "miou"), r("no_self_attention", "miou")),
        "VoxFormer-T beats VoxFormer-S": _worst([_beats(r("voxformer_t", "miou", g), r("voxformer_s", "miou", g))
                                                 for g in ranges]),
        "VoxFormer-S beats LMSCNet* in mIoU at every range": _worst(
            [_beats(r("voxformer_s", "miou", g), r("lmscnet", "miou", g)) for g in ranges]),
    }
    if "voxformer_s" in payload["variants"] and "lmscnet" in payload["variants"]:
        margin = [_mean(r("voxformer_s", "miou", g)) - _mean(r("lmscnet", "miou", g)) for g in ranges]
        widest = "holds" if margin[0] == max(margin) else "does not hold"
    else:
        widest = "not measured yet"
    claims["VoxFormer-S's mIoU margin over LMSCNet* is widest at 12.8 m"] = widest
    return claims


def stated_claims(notebook: Path) -> dict:
    """The verdicts that notebook 08's closing text states, {claim: (pretrained, from scratch)}: lines
    `- **CLAIM:** pretrained: VERDICT; from scratch: VERDICT...`."""
    cells = json.loads(notebook.read_text())["cells"]
    text = "".join(cells[-1]["source"]) if cells[-1]["cell_type"] == "markdown" else ""
    verdict = "(" + "|".join(VERDICTS) + ")"
    pattern = re.compile(r"^- \*\*(.+?):\*\* pretrained: " + verdict + "; from scratch: " + verdict + r"\b", re.M)
    return {claim.replace("\\*", "*"): (p, s) for claim, p, s in pattern.findall(text)}  # Markdown's \\* is a *


# Rows of the paper read off its Tables 4 and 8 (IoU, mIoU in %, training memory in GB), typed here apart from the
# script's PAPER so that a typo in either shows.
PAPER_ROWS_BY_HAND = [
    ("table8", "ours", {"iou": 44.02, "miou": 12.35}),
    ("table8", "without_depth_correction", {"iou": 36.95, "miou": 11.36}),
    ("table8", "without_cross_attention", {"iou": 32.74, "miou": 9.94}),
    ("table8", "without_self_attention", {"iou": 43.73, "miou": 10.70}),
    ("table4", "dense", {"iou": 34.6, "miou": 10.1, "memory_gb": 18.5}),
    ("table4", "random_20", {"iou": 33.5, "miou": 8.9, "memory_gb": 14.9}),
    ("table4", "occupancy", {"iou": 44.0, "miou": 12.4, "memory_gb": 14.6}),
]


def test_the_committed_results_and_notebook_08_agree():
    """Both references' files: the schema, the paper's rows, the image trunk each says it ran, and notebook 08's
    verdicts for both."""
    ablate = _ablate()
    payloads = {ref: json.loads((ROOT / "results" / name).read_text())
                for ref, name in (("pretrained", "ablations.json"), ("scratch", "ablations_scratch_backbone.json"))}
    for payload in payloads.values():
        check_schema(payload, ablate)
        for table, row, expected in PAPER_ROWS_BY_HAND:  # the paper's rows as the file and the script carry them
            assert payload["paper"][table][row] == ablate.PAPER[table][row] == expected, (table, row)
    for name, variant in payloads["pretrained"]["variants"].items():  # the committed recipe, every VoxFormer run
        for run in variant["runs"] if variant["model"] in ("voxformer-s", "voxformer-t") else []:
            assert (run["preset"], run["steps"], run["backbone"], run["pretrained"], run["frozen"]) == (
                "lite0_finetune", 600, "efficientnet-lite0", True, False), name
    for name, variant in payloads["scratch"]["variants"].items():
        for run in variant["runs"] if variant["model"] == "voxformer-s" else []:
            assert (run["preset"], run["steps"], "backbone" in run) == ("small", 400, False), name  # before the records
    # every stated verdict is what the numbers give, and every claim is stated
    expected = {ref: expected_claims(payload) for ref, payload in payloads.items()}
    assert stated_claims(ROOT / "notebooks" / "08_paper_claims.ipynb") == {
        claim: (expected["pretrained"][claim], expected["scratch"][claim]) for claim in expected["pretrained"]}


def test_the_readme_table_is_both_files():
    """The README's ablation table: per variant its IoU / mIoU at 51.2 m in %, means over the seeds, from scratch
    (results/ablations_scratch_backbone.json) and pretrained (results/ablations.json), "not run yet" where missing."""
    readme = (ROOT / "README.md").read_text()

    def cell(payload, name):
        if name not in payload["variants"]:
            return "not run yet"
        runs = payload["variants"][name]["runs"]
        iou, miou = (_mean([run["ranges"]["51.2"][k] or 0 for run in runs]) for k in ("iou", "miou"))
        return f"{100 * iou:.2f} / " + ("–" if payload["variants"][name]["model"] is None else f"{100 * miou:.2f}")

    payloads = [json.loads((ROOT / "results" / name).read_text())
                for name in ("ablations_scratch_backbone.json", "ablations.json")]
    for name in _ablate().VARIANTS:
        cells = r" \| ".join(re.escape(cell(payload, name)) for payload in payloads)
        assert re.search(r"^\| [^|]+ \| " + cells + r" \|", readme, re.M), (name, cells)


def test_claims_are_decided_from_every_seed():
    run = lambda iou, miou: {"ranges": {g: {"iou": iou, "miou": miou} for g in ("12.8", "25.6", "51.2")},  # noqa: E731
                             "peak_memory_mib": 100.0}
    payload = {"variants": {"voxformer_s": {"runs": [run(0.40, 0.12), run(0.42, 0.13)]},
                            "m_in_proposals": {"runs": [run(0.30, 0.10), run(0.32, 0.11)]},  # below every seed
                            "no_cross_attention": {"runs": [run(0.35, 0.125), run(0.36, 0.10)]},  # overlaps in mIoU
                            "no_self_attention": {"runs": [run(0.50, 0.14), run(0.52, 0.15)]}}}  # above
    claims = expected_claims(payload)
    assert claims["Depth correction helps"] == "holds"
    assert claims["Cross-attention helps"] == "within the seed spread"
    assert claims["Self-attention helps"] == "does not hold"
    assert claims["VoxFormer-T beats VoxFormer-S"] == "not measured yet"


def test_the_levers_change_one_thing_and_keep_the_config_consistent():
    ablate = _ablate()
    reference = ablate.section(ablate.VARIANTS["voxformer_s"], "lite0", None, m_out="s1.pt").model_config()
    wide = ablate.section(ablate.LEVERS["wide"], "lite0", None, m_out="s1.pt").model_config()
    wide.check()  # the image features keep the queries' width
    assert (reference.d, reference.ffn_dim, reference.backbone.out_channels) == (32, 64, 32)
    assert (wide.d, wide.ffn_dim, wide.backbone.out_channels) == (64, 128, 64)
    assert dataclasses.replace(wide, d=32, ffn_dim=64, backbone=reference.backbone) == reference
    points = ablate.section(ablate.LEVERS["eight_points"], "lite0", None, m_out="s1.pt").model_config()
    assert dataclasses.replace(points, points=4) == reference and points.points == 8
    two_self = ablate.section(ablate.LEVERS["two_self"], "lite0", None, m_out="s1.pt").model_config()
    assert dataclasses.replace(two_self, n_self=1) == reference and (two_self.n_self, reference.n_cross) == (2, 3)
    tuned = ablate.section(ablate.LEVERS["finetune_last_stage"], "lite0", None, m_out="s1.pt").model_config()
    assert dataclasses.replace(tuned, backbone=reference.backbone) == reference
    assert dataclasses.replace(tuned.backbone, frozen_stages=5) == reference.backbone and tuned.backbone.frozen_stages == 4
    assert tuned == VoxFormerConfig.lite0_finetune()  # the lever is the preset the retrained models use
    assert not set(ablate.LEVERS) & set(ablate.VARIANTS)  # a default run is the paper's table alone


def test_every_run_records_its_image_trunk():
    ablate = _ablate()
    args = argparse.Namespace(runs="runs", stage1_checkpoint="s1.pt", dataset="data", train_sequences=["00"],
                              steps=10, attention_core=None, preset=None)
    side = {name: ablate.image_side(ablate.train_config(name, 0, args, Path("run"))) for name in ("voxformer_s", "lmscnet")}
    assert side["voxformer_s"] == {"backbone": "resnet-18/16", "pretrained": False, "frozen": False}  # small: from scratch
    assert side["lmscnet"] == {"backbone": None, "pretrained": None, "frozen": None}  # reads no image
    args.preset = "lite0"
    assert ablate.image_side(ablate.train_config("voxformer_s", 0, args, Path("run"))) == {
        "backbone": "efficientnet-lite0", "pretrained": True, "frozen": True}
    assert ablate.image_side(ablate.train_config("finetune_last_stage", 0, args, Path("run")))["frozen"] is False


def test_the_research_page_reads_the_lever_table_from_its_file():
    """docs/research.md's lever table is results/levers.json's (means over the seeds), and its claims hold there:
    8 points are below the reference at every range; every seed of Lite0 with its last stage fine-tuned is above
    every seed of the reference in mIoU at every range, and d = 64 above it in IoU and mIoU."""
    payload = json.loads((ROOT / "results" / "levers.json").read_text())
    runs = {name: v["runs"] for name, v in payload["variants"].items()}

    def mean(name, key, r=None):
        return sum(run[key] if r is None else run["ranges"][r][key] for run in runs[name]) / len(runs[name])

    page = (ROOT / "docs" / "research.md").read_text()
    for name in runs:
        label = "`lite0` (the reference)" if name == "voxformer_s" else f"`{name}`"
        row = " | ".join([label, ", ".join(str(run["seed"]) for run in runs[name]),
                          *(" / ".join(f"{100 * mean(name, k, r):.2f}" for r in RANGES) for k in ("iou", "miou")),
                          f"{mean(name, 'step_seconds'):.2f} s", f"{mean(name, 'peak_memory_mib'):.0f} MiB",
                          f"{mean(name, 'step_seconds') / mean('voxformer_s', 'step_seconds'):.2f}"])
        assert f"| {row} |" in page, name
    for r in RANGES:
        assert mean("eight_points", "miou", r) < mean("voxformer_s", "miou", r)
        assert min(run["ranges"][r]["miou"] for run in runs["finetune_last_stage"]) > \
            max(run["ranges"][r]["miou"] for run in runs["voxformer_s"])
        assert min(mean("wide", k, r) - mean("voxformer_s", k, r) for k in ("iou", "miou")) > 0
    assert [run["frozen"] for run in runs["finetune_last_stage"] + runs["voxformer_s"]] == [False, False, True, True]
