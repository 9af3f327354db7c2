"""SemanticKITTI IO: round trips, the exact bit layout, the class maps, bad-input errors."""

import numpy as np
import pytest

from voxformer_edu import kitti

def random_grid(seed, p=0.3):
    return np.random.default_rng(seed).random(kitti.GRID_SHAPE) < p


def test_bin_round_trip(tmp_path):
    grid = random_grid(0)
    kitti.write_bin(tmp_path / "a.bin", grid)
    assert (tmp_path / "a.bin").stat().st_size == 262144
    np.testing.assert_array_equal(kitti.read_bin(tmp_path / "a.bin"), grid)


def test_bin_bit_order_is_msb_first_z_fastest(tmp_path):
    # Voxel k = x*256*32 + y*32 + z sits in byte k // 8 at bit 7 - k % 8.
    grid = np.zeros(kitti.GRID_SHAPE, dtype=bool)
    grid[0, 0, 0] = True  # k = 0 -> byte 0, value 0b10000000
    grid[0, 0, 9] = True  # k = 9 -> byte 1, value 0b01000000
    grid[1, 2, 3] = True  # k = 8192 + 64 + 3 = 8259 -> byte 1032, bit 4 -> 0b00010000
    kitti.write_bin(tmp_path / "a.bin", grid)
    raw = np.fromfile(tmp_path / "a.bin", dtype=np.uint8)
    assert raw[0] == 128 and raw[1] == 64 and raw[1032] == 16
    assert raw.sum() == 128 + 64 + 16


def test_label_round_trip_and_dtype(tmp_path):
    rng = np.random.default_rng(1)
    raw = rng.choice(list(kitti.LEARNING_MAP), size=kitti.GRID_SHAPE).astype(np.uint16)
    kitti.write_label(tmp_path / "a.label", raw)
    assert (tmp_path / "a.label").stat().st_size == 2 * 2097152
    back = kitti.read_label(tmp_path / "a.label")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, raw)
    # little-endian uint16 in z-fastest order
    raw2 = np.zeros(kitti.GRID_SHAPE, np.uint16)
    raw2[0, 0, 1] = 258
    kitti.write_label(tmp_path / "b.label", raw2)
    assert (tmp_path / "b.label").read_bytes()[2:4] == bytes([2, 1])


@pytest.mark.parametrize("nbytes", [0, 100, 262143, 262145])
def test_truncated_bin_names_the_file(tmp_path, nbytes):
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * nbytes)
    with pytest.raises(kitti.KittiFormatError, match="000000.bin.*262144"):
        kitti.read_bin(path)


def test_truncated_label(tmp_path):
    path = tmp_path / "000005.label"
    path.write_bytes(b"\0" * 1000)
    with pytest.raises(kitti.KittiFormatError, match="000005.label.*truncated"):
        kitti.read_label(path)
    path.write_bytes(b"\0" * 1001)
    with pytest.raises(kitti.KittiFormatError, match="odd number of bytes"):
        kitti.read_label(path)


def test_class_tables_match_the_benchmark():
    assert len(kitti.CLASS_NAMES) == 20 and kitti.CLASS_COLORS.shape == (20, 3)
    assert kitti.CLASS_NAMES[13] == "building" and tuple(kitti.CLASS_COLORS[13]) == (255, 200, 0)
    inv = [kitti.LEARNING_MAP_INV[t] for t in range(20)]
    assert inv == [0, 10, 11, 15, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 70, 71, 72, 80, 81]
    # the inverse map is a right inverse of the learning map
    assert all(kitti.LEARNING_MAP[kitti.LEARNING_MAP_INV[t]] == t for t in range(20))
    assert kitti.LEARNING_MAP[252] == 1 and kitti.LEARNING_MAP[259] == 5 and kitti.LEARNING_MAP[60] == 9


def test_completion_target_remap():
    raw = np.zeros(kitti.GRID_SHAPE, np.uint16)
    raw[0, 0, :6] = [0, 10, 52, 99, 1, 40]
    invalid = np.zeros(kitti.GRID_SHAPE, bool)
    invalid[0, 0, 5] = True  # road, but never seen -> ignored
    invalid[0, 1, 0] = True  # empty, never seen -> ignored
    target = kitti.completion_target(raw, invalid)
    assert target.dtype == np.uint8
    assert target[0, 0, :6].tolist() == [0, 1, 255, 255, 255, 255]
    assert target[0, 1, 0] == 255 and target[0, 1, 1] == 0


def test_unknown_raw_ids_are_reported_not_mapped():
    raw = np.zeros((4, 4, 4), np.uint16)
    raw[0, 0, 0] = 7
    raw[1, 1, 1] = 300
    with pytest.raises(kitti.KittiFormatError, match=r"my.label: 2 voxels .* \[7, 300\]"):
        kitti.raw_to_train(raw, "my.label")


def test_train_to_raw_round_trip_and_errors():
    train = np.arange(20).repeat(3)
    np.testing.assert_array_equal(kitti.raw_to_train(kitti.train_to_raw(train)), train)
    with pytest.raises(kitti.KittiFormatError, match="0..19"):
        kitti.train_to_raw(np.array([3, 255]))


def test_write_label_rejects_train_ids_by_mistake(tmp_path):
    train = np.zeros(kitti.GRID_SHAPE, np.uint16)
    train[0, 0, 0] = 14  # train id of fence; 14 is no raw id
    with pytest.raises(kitti.KittiFormatError, match=r"does not define: \[14\]"):
        kitti.write_label(tmp_path / "x.label", train)


def calib_dict():
    calib = kitti.sequence_00_calibration()  # with a Tr of our own below
    tr = np.eye(4)
    tr[:3, 3] = [0.1, -0.2, 0.3]
    calib["Tr"] = tr
    return calib


def test_calib_round_trip(tmp_path):
    calib = calib_dict()
    kitti.write_calib(tmp_path / "calib.txt", calib)
    back = kitti.read_calib(tmp_path / "calib.txt")
    assert back["Tr"].shape == (4, 4) and back["P2"].shape == (3, 4)
    for key in kitti.CALIB_KEYS:
        np.testing.assert_allclose(back[key], calib[key], rtol=1e-12)


def test_calib_errors(tmp_path):
    path = tmp_path / "calib.txt"
    kitti.write_calib(path, calib_dict())
    lines = path.read_text().splitlines()
    path.write_text("\n".join(lines[:4]) + "\n")
    with pytest.raises(kitti.KittiFormatError, match=r"calib.txt: missing calibration lines \['Tr'\]"):
        kitti.read_calib(path)
    path.write_text("\n".join(lines[:4] + ["Tr: 1 2 3"]) + "\n")
    with pytest.raises(kitti.KittiFormatError, match="Tr has 3 values, expected 12"):
        kitti.read_calib(path)
    path.write_text("\n".join(lines[:4] + ["Tr: " + " ".join(["nan"] * 12)]) + "\n")
    with pytest.raises(kitti.KittiFormatError, match="non-finite"):
        kitti.read_calib(path)
    with pytest.raises(kitti.KittiFormatError, match="not found"):
        kitti.read_calib(tmp_path / "nothere.txt")


def test_poses_round_trip_and_errors(tmp_path):
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 2, 3] = [0.0, 1.0, 2.5]
    kitti.write_poses(tmp_path / "poses.txt", poses)
    np.testing.assert_allclose(kitti.read_poses(tmp_path / "poses.txt"), poses)
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(kitti.KittiFormatError, match="bad.txt:1: 11 values"):
        kitti.read_poses(tmp_path / "bad.txt")


def test_image_crop_and_round_trip(tmp_path):
    rgb = np.random.default_rng(2).integers(0, 256, (376, 1241, 3), dtype=np.uint8)
    kitti.write_image(tmp_path / "000000.png", rgb)
    np.testing.assert_array_equal(kitti.read_image(tmp_path / "000000.png", crop=False), rgb)
    np.testing.assert_array_equal(kitti.read_image(tmp_path / "000000.png"), rgb[:370, :1220])
    with pytest.raises(kitti.KittiFormatError, match="nothere.png"):
        kitti.read_image(tmp_path / "nothere.png")


def test_depth_read(tmp_path):
    depth = np.full((376, 1241), 7.5, np.float32)
    depth[0, 0] = np.inf
    kitti.write_depth(tmp_path / "d.npy", depth)
    back = kitti.read_depth(tmp_path / "d.npy")
    assert back.shape == (370, 1220) and back.dtype == np.float32
    assert back[0, 0] == 0 and back[1, 1] == 7.5
    np.save(tmp_path / "bad.npy", np.zeros((3, 4, 5), np.float32))
    with pytest.raises(kitti.KittiFormatError, match=r"bad.npy: expected a float \(H, W\)"):
        kitti.read_depth(tmp_path / "bad.npy")


def test_downsample_target_release_rule():
    t = np.zeros((4, 2, 2), np.uint8)
    # block 0 (x 0..1): all empty-or-ignored, 5 ignored vs 3 empty -> 255
    t[0:2].reshape(-1)[:5] = 255
    # block 1 (x 2..3): one car voxel among 7 empty -> car (7/8 = 87.5 % is not > 95 %)
    t[2, 0, 0] = 1
    out = kitti.downsample_target(t)
    assert out.shape == (2, 1, 1)
    assert out[:, 0, 0].tolist() == [255, 1]


def test_downsample_target_majority_and_ties():
    t = np.zeros((2, 2, 2), np.uint8)
    t.reshape(-1)[:] = [9, 9, 13, 13, 13, 0, 255, 255]
    assert kitti.downsample_target(t).item() == 13  # most frequent semantic label
    t.reshape(-1)[:] = [9, 9, 13, 13, 0, 0, 0, 0]
    assert kitti.downsample_target(t).item() == 9  # tie -> smaller id
    t.reshape(-1)[:] = [0, 0, 0, 0, 255, 255, 255, 255]
    assert kitti.downsample_target(t).item() == 255  # tie of empty and ignored -> ignored
    t.reshape(-1)[:] = [0, 0, 0, 0, 0, 255, 255, 255]
    assert kitti.downsample_target(t).item() == 0


def test_downsample_target_naive_reference():
    rng = np.random.default_rng(3)
    t = rng.choice([0, 0, 0, 0, 255, 1, 9, 13], size=(8, 8, 4)).astype(np.uint8)
    out = kitti.downsample_target(t)
    for x in range(4):
        for y in range(4):
            for z in range(2):
                block = t[2 * x : 2 * x + 2, 2 * y : 2 * y + 2, 2 * z : 2 * z + 2].reshape(-1)
                n0, n255 = (block == 0).sum(), (block == 255).sum()
                if n0 + n255 > 0.95 * 8:
                    expected = 0 if n0 > n255 else 255
                else:
                    sem = block[(block > 0) & (block < 255)]
                    expected = np.bincount(sem).argmax()
                assert out[x, y, z] == expected
