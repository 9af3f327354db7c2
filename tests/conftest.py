"""Fixtures shared by the tests."""

from __future__ import annotations

import numpy as np
import pytest

from voxformer_edu import kitti


@pytest.fixture(scope="session")
def calib() -> dict[str, np.ndarray]:
    """KITTI odometry sequence 00's calibration, as `kitti.read_calib` returns it (one dict
    for the whole session: a test that changes a matrix copies it first)."""
    return kitti.sequence_00_calibration()


def write_stage1_sequence(root, sequence=0, frames=(0,), image=False):
    """A sequence for stage 1 under ROOT (calibration, poses, depth maps, ground truth): a
    wall of depth in front of the camera, road and a building; `image` adds each frame's
    image_2 PNG (a flat grey 376 x 1241, KITTI's size)."""
    seq_dir = kitti.sequence_dir(root, sequence)
    kitti.write_calib(seq_dir / "calib.txt", kitti.sequence_00_calibration())
    kitti.write_poses(seq_dir / "poses.txt", np.tile(np.eye(4), (max(frames) + 1, 1, 1)))
    rng = np.random.default_rng(0)
    for f in frames:
        depth = np.full((376, 1241), 8.0 + f, np.float32)
        depth[:150] = 0.0  # "sky"
        kitti.write_depth(seq_dir / kitti.DEPTH / f"{f:06d}.npy", depth)
        raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
        raw[:, :, :2] = 40  # road
        raw[40 + 5 * f: 44 + 5 * f, 100:160, :20] = 50  # a building
        kitti.write_label(seq_dir / kitti.VOXELS / f"{f:06d}.label", raw)
        kitti.write_bin(seq_dir / kitti.VOXELS / f"{f:06d}.invalid", rng.random(kitti.GRID_SHAPE) < 0.01)
        if image:
            kitti.write_image(seq_dir / kitti.IMAGES_LEFT / f"{f:06d}.png", np.full((376, 1241, 3), 128, np.uint8))
    return seq_dir


@pytest.fixture
def stage1_root(tmp_path):
    """A fresh SemanticKITTI-layout root for stage 1 (`write_stage1_sequence`): sequence 00,
    one labelled frame; tests may change its files."""
    root = tmp_path / "data"
    write_stage1_sequence(root)
    return root


@pytest.fixture
def sample_copy(tmp_path):
    """The bundled sample's sequence 00 as a tree of links under a fresh root: a test
    replaces a file by unlinking it first, and the bundled files stay as they are."""
    from pathlib import Path

    source = kitti.sequence_dir(Path(__file__).resolve().parent.parent / "data_samples", 0)
    root = tmp_path / "sample"
    seq = kitti.sequence_dir(root, 0)
    for f in source.rglob("*"):
        if f.is_file():
            target = seq / f.relative_to(source)
            target.parent.mkdir(parents=True, exist_ok=True)
            target.symlink_to(f)
    return root


@pytest.fixture
def stage1_sequence():
    """`write_stage1_sequence`, for a test that writes its own root."""
    return write_stage1_sequence


@pytest.fixture(scope="session")
def graph_nodes():
    """The names of every autograd node behind a tensor: which implementation computed it."""
    def names(tensor) -> set[str]:
        seen, todo = set(), [tensor.grad_fn]
        while todo:
            node = todo.pop()
            if node is not None and node not in seen:
                seen.add(node)
                todo.extend(next_node for next_node, _ in node.next_functions)
        return {node.name() for node in seen}

    return names
