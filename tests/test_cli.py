"""The command line: evaluate on a hand-written layout, errors as messages."""

import json
import subprocess
import sys

import numpy as np
import pytest

from voxformer_edu import cli, kitti


def write_frame(root, seq, frame, raw, invalid=None, folder="voxels"):
    seq_dir = kitti.sequence_dir(root, seq)
    kitti.write_label(seq_dir / folder / f"{frame:06d}.label", raw)
    if folder == "voxels":
        kitti.write_bin(seq_dir / folder / f"{frame:06d}.invalid", np.zeros(kitti.GRID_SHAPE, bool) if invalid is None else invalid)


def test_evaluate_json_round_trip(tmp_path, capsys):
    raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
    raw[0:10, 120:130, 0:2] = 40  # road, inside the 12.8 m volume
    raw[100:110, 0:10, 5:8] = 50  # building, only in the 51.2 m volume
    write_frame(tmp_path / "gt", "08", 0, raw)
    pred = raw.copy()
    pred[100:110, 0:10, 5:8] = 10  # the building predicted as a car: geometry right, class wrong
    write_frame(tmp_path / "pred", "08", 0, pred, folder="predictions")

    code = cli.main(["evaluate", "--dataset", str(tmp_path / "gt"), "--predictions", str(tmp_path / "pred"),
                     "--sequences", "08", "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["iou"] == 1.0 and out["precision"] == 1.0 and out["recall"] == 1.0
    # road IoU 1, building 0 (missed), car 0 (all false positives): mIoU = 1/19
    assert np.isclose(out["miou"], 1 / 19)
    assert out["iou_per_class"][9] == 1.0 and out["iou_per_class"][13] == 0.0
    assert np.isclose(out["ranges"]["12.8"]["miou"], 1 / 19) and out["ranges"]["12.8"]["iou"] == 1.0

    code = cli.main(["evaluate", "--dataset", str(tmp_path / "gt"), "--predictions", str(tmp_path / "pred"),
                     "--sequences", "8"])
    table = capsys.readouterr().out
    assert code == 0 and "mIoU (%)" in table and "road" in table and "100.00" in table


def test_evaluate_missing_prediction_is_a_message(tmp_path, capsys):
    write_frame(tmp_path, "00", 0, np.zeros(kitti.GRID_SHAPE, np.uint16))
    code = cli.main(["evaluate", "--dataset", str(tmp_path), "--predictions", str(tmp_path / "none"), "--sequences", "00"])
    err = capsys.readouterr().err
    assert code == 2
    assert "000000.label: prediction file not found" in err and "Traceback" not in err


def test_module_entry_point():
    out = subprocess.run([sys.executable, "-m", "voxformer_edu", "--help"], capture_output=True, text=True, check=True)
    for command in ("demo", "synth", "train", "predict", "evaluate"):
        assert command in out.stdout


@pytest.mark.parametrize("argv, replacement", [
    (["predict", "--stage", "2", "--checkpoint", "m.pt", "--dataset", "d", "--sequences", "08", "--out", "o"],
     "--stage was removed: the checkpoint names its model"),
    (["train", "--stage", "1", "--dataset", "d", "--train-sequences", "00"], "--stage was removed: choose the model with --model"),
    (["train", "--temporal", "--dataset", "d", "--train-sequences", "00"], "--temporal was removed: VoxFormer-T is --model voxformer-t"),
    (["train", "--semantic", "--dataset", "d", "--train-sequences", "00"], "--semantic was removed: LMSCNet* is --model lmscnet"),
])
def test_a_removed_option_names_its_replacement(argv, replacement, capsys):
    with pytest.raises(SystemExit) as exit:
        cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert exit.value.code == 2 and len(err.splitlines()) == 1 and replacement in err


@pytest.mark.parametrize("argv, option", [
    (["predict", "--stage1", "s.pt", "--checkpoint", "m.pt", "--dataset", "d", "--sequences", "08", "--out", "o"], "--stage1"),
    (["train", "--model", "occupancy", "--dataset", "d", "--train-sequences", "00", "--step", "5"], "--step"),
    (["synth", "--out", "o", "--frame", "3"], "--frame"),
])
def test_abbreviated_options_are_refused(argv, option, capsys):
    """argparse would read --stage1 as --stage1-checkpoint; here only whole option names count."""
    with pytest.raises(SystemExit) as exit:
        cli.main(argv)
    assert exit.value.code == 2 and f"unrecognized arguments: {option}" in capsys.readouterr().err


def test_demo_runs_one_thread_unless_told_otherwise(monkeypatch):
    """One thread, as the notebooks: on a loaded 2-core machine the demo took 81 s with torch's default threads and
    15 s with one."""
    import torch

    from voxformer_edu import demo

    seen = {}
    monkeypatch.setattr(demo, "run", lambda *a, **k: seen.setdefault("threads", torch.get_num_threads()))
    before = torch.get_num_threads()
    try:
        assert cli.main(["demo", "--no-real"]) == 0 and seen["threads"] == 1
        seen.clear()
        assert cli.main(["demo", "--threads", "2"]) == 0 and seen["threads"] == 2
    finally:
        torch.set_num_threads(before)
    assert cli.build_parser().parse_args(["demo"]).threads == 1


@pytest.mark.parametrize("option, core", [([], "reference"), (["--attention-core", "compiled"], "compiled")])
def test_train_attention_core_sets_the_model_option(monkeypatch, option, core):
    """--attention-core is VoxFormerConfig.attention_core through the model section's options; left out,
    the preset's core (tiny: the readable reference)."""
    from voxformer_edu import train

    seen = {}
    monkeypatch.setattr(train, "train", lambda cfg, **kwargs: seen.setdefault("cfg", cfg))
    argv = ["train", "--model", "voxformer-s", "--dataset", "d", "--train-sequences", "00", "--stage1-checkpoint", "s.pt"]
    assert cli.main([*argv, *option]) == 0
    assert seen["cfg"].model.options == ({"attention_core": core} if option else {})
    assert train.configured_model(seen["cfg"]).attention_core == core


def test_train_attention_core_is_for_voxformer_only(capsys):
    code = cli.main(["train", "--model", "lmscnet", "--dataset", "d", "--train-sequences", "00",
                     "--attention-core", "fast"])
    assert code == 2 and "--attention-core applies to --model voxformer-s and voxformer-t only" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", "--model", "voxformer-s", "--dataset", "d", "--train-sequences", "00", "--attention-core", "cuda"])
    assert "argument --attention-core: invalid choice: 'cuda'" in capsys.readouterr().err
