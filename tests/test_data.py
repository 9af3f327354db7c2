"""The SSC dataset over a hand-written SemanticKITTI layout."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from voxformer_edu import data, kitti


@pytest.fixture()
def root(tmp_path, calib):
    seq = kitti.sequence_dir(tmp_path, 0)
    calib = {**{k: calib["P2"] for k in ("P0", "P1", "P2", "P3")}, "Tr": np.eye(4)}  # sequence 00's P2, Tr = I
    kitti.write_calib(seq / "calib.txt", calib)
    poses = np.tile(np.eye(4), (11, 1, 1))
    poses[:, 2, 3] = np.arange(11) * 1.0  # camera 0 moves 1 m forward (its z) per frame
    kitti.write_poses(seq / "poses.txt", poses)
    rng = np.random.default_rng(0)
    for f in range(11):
        image = np.full((376, 1241, 3), f, np.uint8)
        kitti.write_image(seq / "image_2" / f"{f:06d}.png", image)
        kitti.write_image(seq / "image_3" / f"{f:06d}.png", image + 100)
    for f in (0, 5, 10):
        raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
        raw[:2, :2, :2] = 40  # one road block at the origin corner
        raw[2, 0, 0] = 52  # other-structure: ignored
        kitti.write_label(seq / "voxels" / f"{f:06d}.label", raw)
        invalid = np.zeros(kitti.GRID_SHAPE, bool)
        invalid[4:6, 4:6, 4:6] = True
        kitti.write_bin(seq / "voxels" / f"{f:06d}.invalid", invalid)
        kitti.write_depth(seq / "depth" / f"{f:06d}.npy", rng.uniform(1, 50, (376, 1241)))
    return tmp_path


def test_items_shapes_and_targets(root):
    ds = data.SemanticKittiSSC(root, ["00"], right=True)
    assert len(ds) == 3 and ds.items == [("00", 0), ("00", 5), ("00", 10)]
    item = ds[1]
    assert item["frame"] == 5
    assert item["images"].shape == (1, 370, 1220, 3) and item["images"].dtype == np.uint8
    assert item["images"][0, 0, 0, 0] == 5 and item["image_right"][0, 0, 0] == 105
    assert item["depth"].shape == (370, 1220) and item["depth"].dtype == np.float32
    t = item["target"]
    assert t.shape == (256, 256, 32) and t.dtype == np.uint8
    assert t[0, 0, 0] == 9 and t[2, 0, 0] == 255 and t[4, 4, 4] == 255 and t[10, 10, 10] == 0
    t2 = item["target_1_2"]
    assert t2.shape == (128, 128, 16)
    assert t2[0, 0, 0] == 9 and t2[2, 2, 2] == 255 and t2[1, 0, 0] == 0


def test_temporal_frames_and_poses(root):
    ds = data.SemanticKittiSSC(root, [0], frame_offsets=(0, -12, -9, -6, -3), depth_dir=None)
    first = ds[0]
    assert first["frames"].tolist() == [0, 0, 0, 0, 0]  # before the start: the current frame
    item = ds[2]  # frame 10
    assert item["frames"].tolist() == [10, 10, 1, 4, 7]  # 10 - 12 < 0: the current frame stands in
    assert [int(img[0, 0, 0]) for img in item["images"]] == item["frames"].tolist()
    # with Tr = identity the LiDAR frame is camera 0: frame 10's origin is 3 m ahead of frame 7's
    T = item["lidar_to_frame"]
    assert T.shape == (5, 4, 4)
    np.testing.assert_allclose(T[0], np.eye(4))
    np.testing.assert_allclose(T[4] @ np.array([0, 0, 0, 1.0]), [0, 0, 3.0, 1.0])


def test_collate_to_batches(root):
    loader = DataLoader(data.SemanticKittiSSC(root, ["00"]), batch_size=2)
    batch = next(iter(loader))
    assert batch["images"].shape == (2, 1, 370, 1220, 3) and batch["images"].dtype == torch.uint8
    assert batch["target"].shape == (2, 256, 256, 32)
    assert batch["sequence"] == ["00", "00"]


def test_missing_pieces_are_named(root, tmp_path):
    (kitti.sequence_dir(root, 0) / "depth" / "000005.npy").unlink()
    ds = data.SemanticKittiSSC(root, ["00"])
    with pytest.raises(kitti.KittiFormatError, match="000005.npy: depth map not found"):
        ds[1]
    with pytest.raises(FileNotFoundError, match="sequences/07: sequence not found"):
        data.SemanticKittiSSC(root, ["07"])
    with pytest.raises(FileNotFoundError, match="no sequences/ folder"):
        data.SemanticKittiSSC(tmp_path / "nothing", ["00"])
    with pytest.raises(ValueError, match="must start with 0"):
        data.SemanticKittiSSC(root, ["00"], frame_offsets=(-3, 0))
