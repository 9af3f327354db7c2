"""Hostile and careless input (docs/robustness.md): each case is the input that once gave a
silent wrong result, a silent overwrite or a traceback, made in tmp_path, and what the
command line does with it now: the exit code, no traceback, one line naming the file or
the option."""

import contextlib
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from voxformer_edu import checkpoint, cli, data, demo, distributed, files, kitti, metrics, pipeline, synth, train

ROOT = Path(__file__).resolve().parent.parent
STAGE1 = ROOT / "checkpoints" / "stage1_tiny" / "model.pt"
LMSCNET = ROOT / "checkpoints" / "lmscnet_paper" / "model.pt"
VOXFORMER_S = ROOT / "checkpoints" / "voxformer_s_tiny" / "model.pt"
CFG = synth.SynthConfig.tiny()
as_root = pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                             reason="root writes into read-only folders")


def run(capsys, *argv) -> tuple[int, str, str]:
    """`voxformer-edu ARGV` in this process: (exit code, stdout, the error or warning lines)."""
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    lines = [line for line in err.replace("\r", "\n").splitlines() if line.startswith("voxformer-edu")]
    assert "Traceback" not in err
    return code, out, "\n".join(lines)


def refused(capsys, *argv, names=()) -> str:
    """Run a command that must fail: exit 2, exactly one error line, naming each of `names`."""
    code, _, err = run(capsys, *argv)
    errors = [line for line in err.splitlines() if ": error: " in line]
    assert code == 2 and len(errors) == 1, err
    for name in names:
        assert str(name) in errors[0], (name, errors[0])
    return errors[0]


def train_args(root, out, *extra):
    return ["train", "--dataset", root, "--train-sequences", "00", "--out", out, "--device", "cpu", *extra]


def predict_args(ckpt, root, out):
    return ["predict", "--checkpoint", ckpt, "--dataset", root, "--sequences", "00", "--out", out, "--device", "cpu"]


def occupancy_state():
    torch.manual_seed(0)
    net = checkpoint.build_model("occupancy", checkpoint.model_config("occupancy", "tiny"))
    return net, {"format": checkpoint.FORMAT, "kind": "occupancy",
                 "model_config": checkpoint.config_to_dict(net.config), "model": net.state_dict()}


# ----------------------------------------------------------------------------------------
# 1. Training settings that silently break it


def test_negative_grad_clip_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--grad-clip", "-1"), names=["--grad-clip", "-1"])
    assert not (tmp_path / "run" / "model.pt").exists()


def test_zero_grad_clip_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--grad-clip", "0"), names=["--grad-clip", "inf"])


def test_nan_grad_clip_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--grad-clip", "nan"), names=["--grad-clip", "nan"])


def test_infinite_grad_clip_means_no_clipping():
    train.check_config(train.TrainConfig(grad_clip=float("inf")))


def test_nan_learning_rate_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--lr", "nan"), names=["--lr"])


def test_divergent_training_stops_before_it_writes_nan_weights(stage1_root, tmp_path, capsys):
    out = tmp_path / "run"
    line = refused(capsys, *train_args(stage1_root, out, "--steps", "3", "--warmup-steps", "1", "--lr", "1e38"),
                   names=["diverged", "step 2", "nan"])
    assert "last checkpoint: none" in line
    assert not (out / "model.pt").exists() and not (out / "checkpoint.pt").exists()


def test_checkpoint_with_nan_weights_is_refused(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    state["model"]["head.classify.weight"][0] = float("nan")
    torch.save(state, tmp_path / "nan.pt")
    refused(capsys, *predict_args(tmp_path / "nan.pt", stage1_root, tmp_path / "out"),
            names=["nan.pt", "NaN", "head.classify.weight"])


# ----------------------------------------------------------------------------------------
# 2. Silently wrong scores


def _label_pair(root, frame=0):
    """A prediction root that equals the ground truth of ROOT's frame."""
    pred = root.parent / "pred"
    raw = kitti.read_label(kitti.frame_path(root, 0, kitti.VOXELS, frame, ".label"))
    kitti.write_label(kitti.frame_path(pred, 0, kitti.PREDICTIONS, frame, ".label"), raw)
    return pred


def test_stray_label_name_is_refused_by_evaluate(stage1_root, capsys):
    pred = _label_pair(stage1_root)
    voxels = kitti.sequence_dir(stage1_root, 0) / kitti.VOXELS
    (voxels / "0.label").write_bytes((voxels / "000000.label").read_bytes())  # frame 0 a second time
    refused(capsys, "evaluate", "--dataset", stage1_root, "--predictions", pred, "--sequences", "00",
            names=["0.label", "NNNNNN.label"])


def test_stray_label_name_is_refused_by_training(stage1_root, tmp_path, capsys):
    voxels = kitti.sequence_dir(stage1_root, 0) / kitti.VOXELS
    (voxels / "0.label").write_bytes((voxels / "000000.label").read_bytes())
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "1"), names=["0.label"])


def test_hidden_files_in_voxels_are_ignored(stage1_root):
    voxels = kitti.sequence_dir(stage1_root, 0) / kitti.VOXELS
    (voxels / "._000000.label").write_bytes(b"resource fork")  # what macOS leaves on a USB stick
    assert kitti.labelled_frames(stage1_root, 0) == [0]


def test_depth_larger_than_its_image_is_refused(stage1_sequence, tmp_path, capsys):
    root = tmp_path / "data"
    seq = stage1_sequence(root, image=True)
    kitti.write_depth(seq / kitti.DEPTH / "000000.npy", np.full((752, 2482), 8.0, np.float32))  # twice the resolution
    refused(capsys, *train_args(root, tmp_path / "run", "--steps", "1"),
            names=["depth/000000.npy", "752x2482", "376x1241"])


def test_depth_larger_than_any_kitti_image_is_refused_without_an_image(stage1_root, tmp_path, capsys):
    path = kitti.sequence_dir(stage1_root, 0) / kitti.DEPTH / "000000.npy"
    kitti.write_depth(path, np.full((752, 2482), 8.0, np.float32))
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "1"),
            names=["depth/000000.npy", "larger than any KITTI image"])


def test_depth_cropped_like_the_image_is_read(stage1_sequence, tmp_path):
    seq = stage1_sequence(tmp_path / "data", image=True)
    kitti.write_depth(seq / kitti.DEPTH / "000000.npy", np.full(kitti.IMAGE_CROP, 8.0, np.float32))
    item = data.SemanticKittiSSC(tmp_path / "data", ["00"], images=False)[0]
    assert item["depth"].shape == kitti.IMAGE_CROP


def test_sequence_given_twice_is_refused_by_evaluate(stage1_root, capsys):
    pred = _label_pair(stage1_root)
    refused(capsys, "evaluate", "--dataset", stage1_root, "--predictions", pred, "--sequences", "00", "0",
            names=["00 given more than once"])


def test_sequence_given_twice_is_refused_by_training(stage1_root, tmp_path, capsys):
    refused(capsys, "train", "--dataset", stage1_root, "--train-sequences", "0", "00", "--out", tmp_path / "run",
            names=["--train-sequences", "00 given more than once"])


def test_split_without_scored_voxels_is_refused(stage1_root, capsys):
    pred = _label_pair(stage1_root)
    kitti.write_bin(kitti.frame_path(stage1_root, 0, kitti.VOXELS, 0, ".invalid"), np.ones(kitti.GRID_SHAPE, bool))
    refused(capsys, "evaluate", "--dataset", stage1_root, "--predictions", pred, "--sequences", "00",
            names=["no voxel is scored"])


def test_range_without_scored_voxels_is_named_in_a_warning(stage1_root, capsys):
    pred = _label_pair(stage1_root)
    invalid = np.ones(kitti.GRID_SHAPE, bool)
    invalid[200:] = False  # only voxels beyond 40 m are scored: none within 12.8 or 25.6 m
    kitti.write_bin(kitti.frame_path(stage1_root, 0, kitti.VOXELS, 0, ".invalid"), invalid)
    code, out, err = run(capsys, "evaluate", "--dataset", stage1_root, "--predictions", pred, "--sequences", "00")
    assert code == 0 and "mIoU" in out
    assert "warning: " in err and "12.8 m, 25.6 m" in err and "no score" in err


# ----------------------------------------------------------------------------------------
# 3. Training repeats itself bit for bit at one thread (at two, a run on a loaded machine can differ)

_TRAIN_TWICE = textwrap.dedent("""
    import hashlib, sys, torch
    from voxformer_edu import train
    root, out = sys.argv[1:]
    cfg = train.TrainConfig(model=train.recipe("occupancy", "tiny"), dataset=root, train_sequences=("00",), steps=1,
                            warmup_steps=1, lr=1e-3, checkpoint_every=10, val_every=10, out=out)  # the race: step 1
    state = train.train(cfg, progress=False, device="cpu")
    digest = hashlib.sha1(b"".join(v.numpy().tobytes() for v in state["model"].values()))
    print(torch.get_num_threads(), digest.hexdigest())
""")


def test_two_fresh_trainings_at_one_thread_end_identical(stage1_root, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    runs = [subprocess.Popen([sys.executable, "-c", _TRAIN_TWICE, str(stage1_root), str(tmp_path / f"run{i}")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=ROOT)
            for i in range(2)]  # side by side, as on a shared machine
    results = [r.communicate(timeout=300) for r in runs]
    assert all(r.returncode == 0 for r in runs), [err[-2000:] for _, err in results]
    (threads, first), (_, second) = (out.split() for out, _ in results)
    assert int(threads) == 1 and first == second


def test_mkl_warm_up_leaves_the_results_as_they_are():
    x = torch.rand(5000, dtype=torch.float32) + 0.5
    before = torch.sqrt(x)
    distributed.warm_up_mkl()
    assert torch.equal(torch.sqrt(x), before)  # the warm-up changes no result
    torch.testing.assert_close(before.double(), x.double().sqrt(), rtol=2 ** -23, atol=0)  # and sqrt is still sqrt


# ----------------------------------------------------------------------------------------
# 4. Silent data loss


def test_synth_refuses_an_existing_sequence(tmp_path, capsys):
    seq = kitti.sequence_dir(tmp_path, 0)
    seq.mkdir(parents=True)
    (seq / "calib.txt").write_text("the real sequence 00\n")
    refused(capsys, "synth", "--out", tmp_path, "--frames", "1", "--no-stereo", names=["sequences/00", "--overwrite"])
    assert (seq / "calib.txt").read_text() == "the real sequence 00\n"


def test_synth_overwrite_replaces_the_whole_sequence(tmp_path):
    seq = kitti.sequence_dir(tmp_path, 3)
    (seq / "image_2").mkdir(parents=True)
    (seq / "image_2" / "000009.png").write_bytes(b"a frame of the old sequence")
    synth.generate(tmp_path, 1, 1, seed=0, first_sequence=3, config=CFG, progress=False, overwrite=True)
    assert sorted(p.name for p in (seq / "image_2").iterdir()) == ["000000.png"]  # nothing of the old one
    assert [p.name for p in (tmp_path / "sequences").iterdir()] == ["03"]  # no temporary folder left


def test_synth_into_a_sequence_being_written_is_refused(tmp_path):
    sequences = tmp_path / "sequences"
    with files.FolderLock(sequences, "dataset's sequences folder", name=".03.lock"):
        with pytest.raises(OSError, match=r"in use by process \d+"):
            synth.generate_sequence(tmp_path, 3, 1, seed=0, config=CFG, progress=False)
    assert not (sequences / "03").exists()


def test_train_refuses_a_folder_that_holds_a_run(stage1_root, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "model.pt").write_bytes(b"the finished model of another run")
    refused(capsys, *train_args(stage1_root, out, "--steps", "1"), names=[out, "--resume", "--overwrite"])
    assert (out / "model.pt").read_bytes() == b"the finished model of another run"


def test_train_overwrite_replaces_the_run(stage1_root, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "model.pt").write_bytes(b"the finished model of another run")
    code, _, _ = run(capsys, *train_args(stage1_root, out, "--steps", "1", "--overwrite"))
    assert code == 0 and checkpoint.load_checkpoint(out / "model.pt")["step"] == 1
    assert not (out / ".lock").exists()  # the finished training let go of the folder


def test_second_training_into_one_folder_is_refused(stage1_root, tmp_path, capsys):
    out = tmp_path / "run"
    with files.FolderLock(out, "training output folder"):  # a training running there
        refused(capsys, *train_args(stage1_root, out, "--steps", "1"), names=[out, "in use by process"])
    assert not (out / "checkpoint.pt").exists()


def test_temporary_files_have_names_of_their_own(tmp_path):
    names = []
    for _ in range(2):
        files.atomic_write(tmp_path / "checkpoint.pt", lambda tmp: (names.append(tmp.name), tmp.write_bytes(b"x")))
    assert names[0] != names[1] and str(os.getpid()) in names[0]
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


# ----------------------------------------------------------------------------------------
# 5. A bad --out is found before the compute is spent


def test_train_out_that_is_a_file_is_found_before_the_data(tmp_path, capsys):
    (tmp_path / "out").write_text("a file, not a folder")
    # the dataset does not exist either: the output folder is checked first
    refused(capsys, *train_args(tmp_path / "no-dataset", tmp_path / "out" / "run", "--steps", "1"),
            names=["out/run", "cannot write"])


@contextlib.contextmanager
def read_only_folder(path: Path):
    """`path` created read-only for the block, writable again afterwards (so tmp_path can be removed)."""
    path.mkdir()
    path.chmod(0o500)
    try:
        yield path
    finally:
        path.chmod(0o700)


@as_root
def test_train_read_only_out_is_found_before_the_data(tmp_path, capsys):
    with read_only_folder(tmp_path / "run") as out:
        refused(capsys, *train_args(tmp_path / "no-dataset", out, "--steps", "1"), names=[out, "cannot write"])


@as_root
def test_demo_read_only_out_is_found_before_the_compute(tmp_path, capsys):
    with read_only_folder(tmp_path / "figures") as out:
        refused(capsys, "demo", "--out", out, names=[out, "cannot write"])


def test_demo_out_that_is_a_file_is_found_before_the_compute(tmp_path, capsys):
    (tmp_path / "figures").write_text("a file, not a folder")
    refused(capsys, "demo", "--sample", tmp_path / "no-sample", "--out", tmp_path / "figures",
            names=["figures", "cannot write"])


def test_predict_out_that_is_a_file_is_found_before_the_compute(stage1_root, tmp_path, capsys):
    (tmp_path / "out").write_text("a file, not a folder")
    refused(capsys, *predict_args(STAGE1, tmp_path / "no-dataset", tmp_path / "out"), names=["out", "cannot write"])


# ----------------------------------------------------------------------------------------
# 6. Tracebacks instead of messages


def test_zero_byte_depth_map_is_a_message(stage1_root, tmp_path, capsys):
    path = kitti.sequence_dir(stage1_root, 0) / kitti.DEPTH / "000000.npy"
    path.write_bytes(b"")
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "1"), names=["000000.npy", "empty file"])


def test_npz_saved_as_npy_is_a_message(stage1_root, tmp_path, capsys):
    path = kitti.sequence_dir(stage1_root, 0) / kitti.DEPTH / "000000.npy"
    with open(path, "wb") as f:
        np.savez(f, depth=np.full((376, 1241), 8.0, np.float32))
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "1"), names=["000000.npy", ".npz"])


def test_checkpoint_that_is_a_bare_state_dict_is_a_message(stage1_root, tmp_path, capsys):
    net, _ = occupancy_state()
    torch.save(net.state_dict(), tmp_path / "bare.pt")
    refused(capsys, *predict_args(tmp_path / "bare.pt", stage1_root, tmp_path / "out"),
            names=["bare.pt", "bare state_dict"])


def test_checkpoint_missing_a_weight_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    del state["model"]["head.classify.weight"]
    torch.save(state, tmp_path / "missing.pt")
    refused(capsys, *predict_args(tmp_path / "missing.pt", stage1_root, tmp_path / "out"),
            names=["missing.pt", "do not fit"])


def test_checkpoint_with_an_extra_weight_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    state["model"]["head.extra.weight"] = torch.zeros(3)
    torch.save(state, tmp_path / "extra.pt")
    refused(capsys, *predict_args(tmp_path / "extra.pt", stage1_root, tmp_path / "out"),
            names=["extra.pt", "do not fit"])


def test_checkpoint_whose_config_does_not_fit_the_weights_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    state["model_config"]["encoder_channels"] = [8, 8, 8, 8]
    torch.save(state, tmp_path / "mismatch.pt")
    refused(capsys, *predict_args(tmp_path / "mismatch.pt", stage1_root, tmp_path / "out"),
            names=["mismatch.pt", "do not fit"])


def test_checkpoint_config_of_the_wrong_type_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    state["model_config"]["encoder_channels"] = "wide"
    torch.save(state, tmp_path / "typed.pt")
    refused(capsys, *predict_args(tmp_path / "typed.pt", stage1_root, tmp_path / "out"),
            names=["typed.pt", "model_config"])


def test_checkpoint_without_model_config_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    del state["model_config"]
    torch.save(state, tmp_path / "noconfig.pt")
    refused(capsys, *predict_args(tmp_path / "noconfig.pt", stage1_root, tmp_path / "out"),
            names=["noconfig.pt", "model_config"])


def test_checkpoint_kind_that_is_not_a_name_is_a_message(stage1_root, tmp_path, capsys):
    _, state = occupancy_state()
    state["kind"] = ["occupancy"]
    torch.save(state, tmp_path / "kind.pt")
    refused(capsys, *predict_args(tmp_path / "kind.pt", stage1_root, tmp_path / "out"), names=["unknown model"])


def test_pretrained_file_that_is_not_plain_weights_is_a_message(tmp_path, capsys):
    torch.save(torch.nn.Linear(2, 2), tmp_path / "r50.pth")  # a pickled module, not a state dict
    (tmp_path / "proposals").mkdir()
    refused(capsys, "train", "--model", "voxformer-s", "--preset", "paper", "--dataset", tmp_path,
            "--train-sequences", "00", "--proposals", tmp_path / "proposals", "--pretrained", tmp_path / "r50.pth",
            "--out", tmp_path / "run", "--device", "cpu", names=["--pretrained", "r50.pth"])


def test_device_tpu_is_a_message(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run")[:-2], "--device", "tpu", names=["--device", "tpu"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_device_cuda_without_cuda_is_a_message(stage1_root, tmp_path, capsys):
    refused(capsys, *predict_args(STAGE1, stage1_root, tmp_path / "out")[:-2], "--device", "cuda",
            names=["--device", "cuda", "not available"])


def test_checkpoint_every_zero_is_a_message(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--checkpoint-every", "0"),
            names=["--checkpoint-every", "0"])


def test_val_every_zero_is_a_message(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--val-every", "0"), names=["--val-every", "0"])


# ----------------------------------------------------------------------------------------
# 7. Messages that mislead


def test_demo_image_smaller_than_the_crop_is_named(sample_copy, tmp_path, capsys):
    image = kitti.sequence_dir(sample_copy, 0) / kitti.IMAGES_LEFT / "000000.png"
    full = kitti.read_image(image, crop=False)
    image.unlink()
    kitti.write_image(image, full[:300, :1000])
    refused(capsys, "demo", "--sample", sample_copy, "--out", tmp_path / "out", names=["image_2/000000.png", "crop"])


def test_demo_stereo_pair_of_two_sizes_is_named(sample_copy, tmp_path, capsys):
    image = kitti.sequence_dir(sample_copy, 0) / kitti.IMAGES_RIGHT / "000000.png"
    full = kitti.read_image(image, crop=False)
    image.unlink()
    kitti.write_image(image, np.pad(full, ((0, 4), (0, 0), (0, 0))))
    refused(capsys, "demo", "--sample", sample_copy, "--out", tmp_path / "out",
            names=["image_3/000000.png", "stereo pair"])


def test_demo_lmscnet_given_as_stage1_is_named(tmp_path, capsys):
    refused(capsys, "demo", "--stage1-checkpoint", LMSCNET, "--out", tmp_path, names=["lmscnet", "'occupancy'"])


def test_zero_byte_checkpoint_is_named(stage1_root, tmp_path, capsys):
    (tmp_path / "empty.pt").write_bytes(b"")
    refused(capsys, *predict_args(tmp_path / "empty.pt", stage1_root, tmp_path / "out"),
            names=["empty.pt", "empty file (0 bytes)"])


def test_missing_sequences_folder_is_named_as_such(tmp_path, capsys):
    (tmp_path / "data").mkdir()
    line = refused(capsys, "evaluate", "--dataset", tmp_path / "data", "--predictions", tmp_path, "--sequences", "00",
                   names=["data: no sequences/ folder"])
    assert "voxels" not in line


def test_missing_sequence_is_named_as_such(stage1_root, capsys):
    refused(capsys, "evaluate", "--dataset", stage1_root, "--predictions", stage1_root, "--sequences", "08",
            names=["sequences/08: sequence not found"])


# ----------------------------------------------------------------------------------------
# 8. Results that depend on the working directory or on spelling


def test_committed_voxformer_finds_its_stage1_from_any_directory(sample_copy, tmp_path, monkeypatch, capsys):
    for name in ("000005.label", "000005.invalid", "000005.bin", "000005.occluded"):
        (kitti.sequence_dir(sample_copy, 0) / kitti.VOXELS / name).unlink()  # one frame is enough
    monkeypatch.chdir(tmp_path)
    code, out, _ = run(capsys, *predict_args(VOXFORMER_S, sample_copy, tmp_path / "pred"))
    assert code == 0 and (tmp_path / "pred" / "sequences" / "00" / "predictions" / "000000.label").is_file()
    assert checkpoint.load_checkpoint(VOXFORMER_S)["train_config"]["stage1_checkpoint"] == "../stage1_tiny/model.pt"


def test_stage1_path_is_recorded_relative_to_a_sibling_run_and_absolute_elsewhere(tmp_path):
    runs = tmp_path / "checkpoints"
    near = train.VoxFormerTraining(m_out=str(runs / "s1" / "model.pt"))
    cfg = train.canonical_config(train.TrainConfig(model=near, out=str(runs / "s2")))
    assert train.recorded_config(cfg)["model"]["m_out"] == "../s1/model.pt"
    far = train.canonical_config(train.TrainConfig(model=train.VoxFormerTraining(m_out="/opt/s1/model.pt"),
                                                   out=str(runs / "s2")))
    assert train.recorded_config(far)["model"]["m_out"] == str(Path("/opt/s1/model.pt").resolve())


def test_resume_accepts_the_same_folder_written_relative_or_absolute(stage1_root, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    base = dict(model=train.recipe("occupancy", "tiny"), dataset=str(stage1_root), train_sequences=("00",), steps=2,
                warmup_steps=1, checkpoint_every=1, val_every=10)
    train.train(train.TrainConfig(**base, out="run"), stop_at=1, progress=False, device="cpu")
    state = train.train(train.TrainConfig(**base, out=str(tmp_path / "run")), resume=True, progress=False,
                        device="cpu")
    assert state["step"] == 2


def test_resume_accepts_sequence_0_for_00(stage1_root, tmp_path):
    base = dict(model=train.recipe("occupancy", "tiny"), dataset=str(stage1_root), steps=2, warmup_steps=1,
                checkpoint_every=1, val_every=10, out=str(tmp_path / "run"))
    train.train(train.TrainConfig(**base, train_sequences=("00",)), stop_at=1, progress=False, device="cpu")
    state = train.train(train.TrainConfig(**base, train_sequences=("0",)), resume=True, progress=False,
                        device="cpu")
    assert state["step"] == 2 and state["train_config"]["train_sequences"] == ("00",)


def test_resume_of_a_checkpoint_of_another_version_is_a_message(stage1_root, tmp_path, capsys):
    out = tmp_path / "run"
    net, state = occupancy_state()
    state.update(train_config={"stage": 1, "dataset": str(stage1_root)}, optimizer={}, step=1, samples=1,
                 history=[], rng=[])
    out.mkdir()
    torch.save(state, out / "checkpoint.pt")
    refused(capsys, *train_args(stage1_root, out, "--steps", "2", "--resume"),
            names=["checkpoint.pt", "train_config"])


# ----------------------------------------------------------------------------------------
# 9. Minor


def test_predict_does_not_read_ground_truth(sample_copy, tmp_path, capsys):
    for f in (0, 5):
        label = kitti.frame_path(sample_copy, 0, kitti.VOXELS, f, ".label")
        label.unlink()
        label.write_bytes(b"\0" * 1000)  # truncated: a reader of the labels would fail
    code, _, _ = run(capsys, *predict_args(STAGE1, sample_copy, tmp_path / "out"))
    assert code == 0 and len(list((tmp_path / "out" / "sequences" / "00" / "proposals").iterdir())) == 2


def test_synth_out_of_range_writes_nothing(tmp_path, capsys):
    refused(capsys, "synth", "--out", tmp_path, "--first", "99", "--sequences", "2", "--frames", "1",
            names=["0..99", "100"])
    assert not (tmp_path / "sequences" / "99").exists()


def test_rerun_hint_is_shell_quoted():
    assert demo.rerun_command(Path("/tmp/my figures/demo.rrd")) == "rerun '/tmp/my figures/demo.rrd'"


# ----------------------------------------------------------------------------------------
# Found the same way


def test_preset_typo_is_refused_not_replaced_by_paper(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--preset", "tinny"), names=["--preset", "tinny"])


def test_sequence_id_with_a_path_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, "predict", "--checkpoint", STAGE1, "--dataset", stage1_root, "--sequences", "../../elsewhere",
            "--out", tmp_path / "out", names=["../../elsewhere", "not a sequence id"])
    assert not (tmp_path / "elsewhere").exists()


def test_negative_workers_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--workers", "-1"), names=["--workers"])


def test_zero_steps_is_refused(stage1_root, tmp_path, capsys):
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "0"), names=["--steps", "0"])


def test_stray_image_name_in_an_unlabelled_split_is_refused(tmp_path):
    seq = kitti.sequence_dir(tmp_path, 0)
    kitti.write_calib(seq / "calib.txt", kitti.sequence_00_calibration())
    kitti.write_poses(seq / "poses.txt", np.tile(np.eye(4), (6, 1, 1)))
    image = np.zeros((376, 1241, 3), np.uint8)
    for name in ("000000.png", "000005.png", "5.png"):
        kitti.write_image(seq / kitti.IMAGES_LEFT / name, image)
    with pytest.raises(kitti.KittiFormatError, match="5.png"):
        data.SemanticKittiSSC(tmp_path, ["00"], depth_dir=None, targets=False)


def test_pickled_depth_map_is_a_message(stage1_root, tmp_path, capsys):
    path = kitti.sequence_dir(stage1_root, 0) / kitti.DEPTH / "000000.npy"
    path.write_bytes(pickle.dumps({"depth": [8.0]}))
    refused(capsys, *train_args(stage1_root, tmp_path / "run", "--steps", "1"), names=["000000.npy", "not a numpy"])


def test_metrics_check_scored_refuses_an_empty_split():
    scores = metrics.RangeMetrics().compute()
    with pytest.raises(kitti.KittiFormatError, match="split x: no voxel is scored"):
        metrics.check_scored(scores, "split x")


def test_predict_frame_refuses_a_depth_map_that_is_no_crop_of_its_image(sample_copy):
    seq = kitti.sequence_dir(sample_copy, 0)
    image = kitti.read_image(seq / kitti.IMAGES_LEFT / "000000.png", crop=False)
    calib = kitti.read_calib(seq / "calib.txt")
    twice = np.zeros((2 * image.shape[0], 2 * image.shape[1]), np.float32)
    with pytest.raises(ValueError, match=r"depth is \(752, 2482\), the current image \(376, 1241\)"):
        pipeline.predict_frame(pipeline.load_model(VOXFORMER_S), [image], calib, twice,
                               stage1=pipeline.load_model(STAGE1))
