"""Writing sequences to disk in SemanticKITTI's layout (`generate_sequence`, `generate`)."""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

import numpy as np
from tqdm import tqdm

from voxformer_edu import files, kitti
from voxformer_edu.depth import stereo_depth
from voxformer_edu.synth.config import FRAME_DT, SynthConfig
from voxformer_edu.synth.labels import ground_truth
from voxformer_edu.synth.render import render_frame, render_left
from voxformer_edu.synth.scene import make_scene

__all__ = ["generate_sequence", "generate"]


def generate_sequence(out_root, sequence_id: int, n_frames: int, seed: int, config: SynthConfig | None = None,
                      progress: bool = True, stereo: bool = False, labelled_only: bool = False,
                      overwrite: bool = False, temporal_offsets: tuple[int, ...] = ()) -> Path:
    """Render one sequence into OUT/sequences/XX in SemanticKITTI's layout.

    The sequence is rendered into a hidden folder beside XX (locked against a second
    writer of the same sequence, `files.FolderLock`) and renamed into place when it is
    complete: OUT/sequences/XX is never half written, and never a mix of two runs. An
    existing XX is refused unless `overwrite`, which replaces it as a whole.

    Writes calib.txt (KITTI sequence 00), poses.txt, times.txt (0.1 s steps), every
    frame's image_2/ and image_3/ PNGs, and for every 5th frame (0, 5, 10, ...) the
    voxels/ .bin .label .invalid .occluded files and depth_true/NNNNNN.npy (and, with
    `stereo`, depth/NNNNNN.npy: `depth.stereo_depth` of the pair, standing in for the
    depth maps of a stereo network).

    Args:
        out_root: path giving the dataset root (OUT); created if missing.
        sequence_id: int in 0..99 giving the sequence number (folder XX).
        n_frames: int >= 1 giving the number of frames.
        seed: int giving the dataset seed (the scene draws from (seed, sequence_id)).
        config: `SynthConfig`, default `SynthConfig()`.
        progress: show a tqdm progress bar.
        stereo: also write the stereo depth of every labelled frame.
        labelled_only: render only the labelled frames (every 5th), the same bytes as in a
            full sequence: enough for stage 1 and VoxFormer-S, not for VoxFormer-T.
        overwrite: replace an existing OUT/sequences/XX (else it is an error).
        temporal_offsets: with `labelled_only`, also camera 2's image (image_2 alone, the
            same bytes as in a full sequence) of the frames at these offsets from every
            labelled frame: the earlier images VoxFormer-T reads (`model.OFFSETS_T`).

    Returns:
        Path of the sequence folder.
    """
    _check_sequence_ids([sequence_id])
    if temporal_offsets and not labelled_only:
        raise ValueError("generate_sequence: temporal_offsets add VoxFormer-T's earlier images to a labelled_only "
                         "sequence (a full sequence has them all)")
    final = kitti.sequence_dir(out_root, int(sequence_id))
    with files.FolderLock(final.parent, "dataset's sequences folder", name=f".{final.name}.lock"):
        _refuse_existing(final, overwrite)
        partial = final.with_name(f".{final.name}.partial-{os.getpid()}-{secrets.token_hex(4)}")
        try:
            _render_sequence(partial, sequence_id, n_frames, seed, config, progress, stereo, labelled_only,
                             temporal_offsets)
            if final.exists():  # overwrite: the old sequence goes as a whole, after the new one is complete
                old = final.with_name(f".{final.name}.old-{os.getpid()}-{secrets.token_hex(4)}")
                final.rename(old)
                partial.rename(final)
                shutil.rmtree(old)
            else:
                partial.rename(final)
        finally:
            if partial.exists():
                shutil.rmtree(partial)
    return final


def _check_sequence_ids(ids) -> None:
    bad = [int(i) for i in ids if not 0 <= int(i) <= 99]
    if bad:
        raise ValueError(f"generate_sequence: sequence_id must lie in 0..99, got {bad[0]}")


def _refuse_existing(seq_dir: Path, overwrite: bool) -> None:
    if not overwrite and seq_dir.exists() and (not seq_dir.is_dir() or any(seq_dir.iterdir())):
        raise FileExistsError(f"{seq_dir}: the sequence exists; writing into it would mix two sequences (pass "
                              "--overwrite to replace it, or --first to write other sequence ids)")


def _render_sequence(seq_dir: Path, sequence_id: int, n_frames: int, seed: int, config, progress: bool,
                     stereo: bool, labelled_only: bool, temporal_offsets: tuple[int, ...] = ()) -> None:
    """Write the files of `generate_sequence` into `seq_dir`."""
    cfg = config or SynthConfig()
    calib = kitti.sequence_00_calibration()
    scene = make_scene(seed, sequence_id, n_frames, cfg)
    kitti.write_calib(seq_dir / "calib.txt", calib)
    kitti.write_poses(seq_dir / "poses.txt", scene.camera_poses())
    times = "".join(f"{FRAME_DT * f:.6e}\n" for f in range(n_frames))
    (seq_dir / "times.txt").write_text(times)
    labelled = range(0, n_frames, kitti.LABELLED_EVERY)
    rendered = labelled if labelled_only else range(n_frames)
    earlier = {f + o for f in labelled for o in temporal_offsets if 0 <= f + o < n_frames} - set(labelled)
    for frame in tqdm(sorted({*rendered, *earlier}), desc=f"sequence {int(sequence_id):02d}", disable=not progress,
                      unit="frame"):
        name = kitti.frame_name(frame)
        if frame in earlier:  # an earlier image of VoxFormer-T's, nothing else
            kitti.write_image(seq_dir / "image_2" / f"{name}.png", render_left(scene, frame, cfg))
            continue
        left, right, depth = render_frame(scene, frame, cfg)
        kitti.write_image(seq_dir / "image_2" / f"{name}.png", left)
        kitti.write_image(seq_dir / "image_3" / f"{name}.png", right)
        if frame % kitti.LABELLED_EVERY == 0:
            kitti.write_depth(seq_dir / "depth_true" / f"{name}.npy", depth, dtype=np.float16)
            gt = ground_truth(scene, frame, cfg)
            kitti.write_label(seq_dir / "voxels" / f"{name}.label", gt.label)
            kitti.write_bin(seq_dir / "voxels" / f"{name}.bin", gt.bin)
            kitti.write_bin(seq_dir / "voxels" / f"{name}.invalid", gt.invalid)
            kitti.write_bin(seq_dir / "voxels" / f"{name}.occluded", gt.occluded)
            if stereo:  # on the pixels just written: PNG is lossless
                kitti.write_depth(seq_dir / "depth" / f"{name}.npy", stereo_depth(left, right, calib["P2"], calib["P3"]))


def generate(out_root, n_sequences: int, n_frames: int, seed: int, first_sequence: int = 0,
             config: SynthConfig | None = None, progress: bool = True, stereo: bool = False,
             labelled_only: bool = False, overwrite: bool = False,
             temporal_offsets: tuple[int, ...] = ()) -> list[Path]:
    """Render sequences first_sequence .. first_sequence + n_sequences - 1 (see
    `generate_sequence`); each is seeded from (seed, its id), so any subset can be
    regenerated alone and comes out bit for bit the same.

    Every id is checked (0..99, and not an existing sequence unless `overwrite`) before
    the first is rendered, so a bad range writes nothing.

    Returns:
        list of the sequence folders.
    """
    if n_sequences < 1 or n_frames < 1:
        raise ValueError(f"generate: n_sequences and n_frames must be >= 1, got {n_sequences}, {n_frames}")
    ids = [first_sequence + i for i in range(n_sequences)]
    _check_sequence_ids(ids)
    for i in ids:
        _refuse_existing(kitti.sequence_dir(out_root, i), overwrite)
    files.check_writable(Path(out_root) / "sequences", "dataset")
    return [generate_sequence(out_root, i, n_frames, seed, config, progress, stereo, labelled_only, overwrite,
                              temporal_offsets)
            for i in ids]
