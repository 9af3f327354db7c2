"""Writing sequences to disk in SemanticKITTI's layout (`generate_sequence`, `generate`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from voxformer_edu import kitti
from voxformer_edu.depth import stereo_depth
from voxformer_edu.synth.config import FRAME_DT, SynthConfig
from voxformer_edu.synth.labels import ground_truth
from voxformer_edu.synth.render import render_frame
from voxformer_edu.synth.scene import make_scene

__all__ = ["generate_sequence", "generate"]


def generate_sequence(out_root, sequence_id: int, n_frames: int, seed: int, config: SynthConfig | None = None,
                      progress: bool = True, stereo: bool = False, labelled_only: bool = False) -> Path:
    """Render one sequence into OUT/sequences/XX in SemanticKITTI's layout.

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

    Returns:
        Path of the sequence folder.
    """
    cfg = config or SynthConfig()
    calib = kitti.sequence_00_calibration()
    if not 0 <= int(sequence_id) <= 99:
        raise ValueError(f"generate_sequence: sequence_id must lie in 0..99, got {sequence_id}")
    seq_dir = kitti.sequence_dir(out_root, int(sequence_id))
    scene = make_scene(seed, sequence_id, n_frames, cfg)
    kitti.write_calib(seq_dir / "calib.txt", calib)
    kitti.write_poses(seq_dir / "poses.txt", scene.camera_poses())
    times = "".join(f"{FRAME_DT * f:.6e}\n" for f in range(n_frames))
    (seq_dir / "times.txt").write_text(times)
    rendered = range(0, n_frames, kitti.LABELLED_EVERY if labelled_only else 1)
    for frame in tqdm(rendered, desc=f"sequence {int(sequence_id):02d}", disable=not progress, unit="frame"):
        name = kitti.frame_name(frame)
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
    return seq_dir


def generate(out_root, n_sequences: int, n_frames: int, seed: int, first_sequence: int = 0,
             config: SynthConfig | None = None, progress: bool = True, stereo: bool = False,
             labelled_only: bool = False) -> list[Path]:
    """Render sequences first_sequence .. first_sequence + n_sequences - 1 (see
    `generate_sequence`); each is seeded from (seed, its id), so any subset can be
    regenerated alone and comes out bit for bit the same.

    Returns:
        list of the sequence folders.
    """
    if n_sequences < 1 or n_frames < 1:
        raise ValueError(f"generate: n_sequences and n_frames must be >= 1, got {n_sequences}, {n_frames}")
    return [generate_sequence(out_root, first_sequence + i, n_frames, seed, config, progress, stereo, labelled_only)
            for i in range(n_sequences)]
