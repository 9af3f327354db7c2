"""SemanticKITTI: classes, file formats, calibration and poses (paper §3.1, §4.1).

Everything the benchmark fixes lives here: the voxel grid, the 20 classes with their
colours, the map from raw label ids to train ids (and back), and readers and writers for
the on-disk layout of the semantic scene completion (SSC) benchmark::

    ROOT/sequences/00/calib.txt, poses.txt, image_2/000000.png, image_3/000000.png
    ROOT/sequences/00/voxels/000000.bin .label .invalid .occluded   (every 5th frame)
    ROOT/sequences/00/depth/000000.npy                              (external depth)
    ROOT/sequences/00/predictions/000000.label                      (what we export)

Readers check sizes and values and raise `KittiFormatError` naming the file and what is
wrong; they never fail with a bare reshape error and never remap an unknown id silently.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from voxformer_edu.files import atomic_write
from voxformer_edu.grid import BENCHMARK_GRID, QUERY_GRID

__all__ = [
    "GRID_SHAPE", "VOXEL_SIZE", "VOX_ORIGIN", "N_VOXELS", "IMAGE_CROP", "LARGEST_IMAGE", "LABELLED_EVERY",
    "IGNORE", "SEQUENCE_00_CALIB", "sequence_00_calibration", "CLASS_NAMES", "N_CLASSES", "CLASS_COLORS",
    "LEARNING_MAP", "LEARNING_MAP_INV", "KittiFormatError", "raw_to_train", "train_to_raw", "completion_target",
    "pack_bits", "unpack_bits", "read_bin", "write_bin", "write_proposals", "read_proposals", "read_label", "write_label", "CALIB_KEYS",
    "read_calib", "write_calib", "read_poses", "write_poses", "read_image", "write_image", "image_shape",
    "read_depth", "write_depth", "sequence_name", "sequence_names", "sequence_dir", "frame_name", "IMAGES_LEFT",
    "IMAGES_RIGHT", "VOXELS", "DEPTH", "DEPTH_TRUE", "PROPOSALS", "PREDICTIONS", "frame_path",
    "existing_sequence_dir", "frame_files", "has_labels", "labelled_frames", "downsample_target",
]

# ----------------------------------------------------------------------------------------
# The grid (LiDAR/velodyne frame: x forward, y left, z up; metres)

GRID_SHAPE = BENCHMARK_GRID.shape  # (256, 256, 32) voxels, indexed [x, y, z], z fastest in memory
VOXEL_SIZE = BENCHMARK_GRID.voxel_size  # 0.2 metres per voxel edge
VOX_ORIGIN = BENCHMARK_GRID.origin  # (0, -25.6, -2.0) metres, the outer corner of voxel (0, 0, 0)
N_VOXELS = BENCHMARK_GRID.n_voxels  # 2,097,152
IMAGE_CROP = (370, 1220)  # (rows, cols) kept from the top-left of every image
LARGEST_IMAGE = (376, 1242)  # (rows, cols) of the largest KITTI odometry image (sequence 03 is 375 x 1242)
LABELLED_EVERY = 5  # the SSC ground truth exists for every 5th frame
IGNORE = 255  # train id of voxels that no metric or loss looks at

# ----------------------------------------------------------------------------------------
# Calibration: KITTI odometry sequence 00, row-major 3x4 matrices (pixels; Tr in metres).

SEQUENCE_00_CALIB = {
    "P0": (718.856, 0.0, 607.1928, 0.0, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P1": (718.856, 0.0, 607.1928, -386.1448, 0.0, 718.856, 185.2157, 0.0, 0.0, 0.0, 1.0, 0.0),
    "P2": (718.856, 0.0, 607.1928, 45.38225, 0.0, 718.856, 185.2157, -0.1130887, 0.0, 0.0, 1.0, 0.003779761),
    "P3": (718.856, 0.0, 607.1928, -337.2877, 0.0, 718.856, 185.2157, 2.369057, 0.0, 0.0, 1.0, 0.004915215),
    "Tr": (
        4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02,
        -7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02,
        9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01,
    ),
}


def sequence_00_calibration() -> dict[str, np.ndarray]:
    """KITTI odometry sequence 00's calibration in `read_calib`'s format: the camera of the
    generated scenes (`synth`) and of the tests.

    Returns:
        dict with "P0".."P3": float64 arrays of shape (3, 4) giving the rectified
        projection matrices (pixels), and "Tr": float64 array of shape (4, 4) giving the
        LiDAR -> rectified camera-0 transform (metres).
    """
    calib = {k: np.array(v, dtype=np.float64).reshape(3, 4) for k, v in SEQUENCE_00_CALIB.items()}  # (3, 4)
    tr = np.eye(4)
    tr[:3] = calib["Tr"]
    calib["Tr"] = tr
    return calib


# ----------------------------------------------------------------------------------------
# Classes

CLASS_NAMES = (
    "empty", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person",
    "bicyclist", "motorcyclist", "road", "parking", "sidewalk", "other-ground",
    "building", "fence", "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)
N_CLASSES = len(CLASS_NAMES)  # 20: empty + 19 semantic classes

# RGB, uint8, one row per train id (row 0, empty, is never drawn).
CLASS_COLORS = np.array(
    [
        (255, 255, 255), (100, 150, 245), (100, 230, 245), (30, 60, 150), (80, 30, 180),
        (0, 0, 255), (255, 30, 30), (255, 40, 200), (150, 30, 90), (255, 0, 255),
        (255, 150, 255), (75, 0, 75), (175, 0, 75), (255, 200, 0), (255, 120, 50),
        (0, 175, 0), (135, 60, 0), (150, 240, 80), (255, 240, 150), (255, 0, 0),
    ],
    dtype=np.uint8,
)

# raw SemanticKITTI id -> train id. Raw 1 (outlier), 52 (other-structure) and 99
# (other-object) have no SSC class: they map to IGNORE.
LEARNING_MAP = {
    0: 0, 1: IGNORE, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7,
    32: 8, 40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: IGNORE, 60: 9, 70: 15,
    71: 16, 72: 17, 80: 18, 81: 19, 99: IGNORE, 252: 1, 253: 7, 254: 6, 255: 8,
    256: 5, 257: 5, 258: 4, 259: 5,
}
# train id -> raw id, used to export predictions in the benchmark's raw ids.
LEARNING_MAP_INV = {
    0: 0, 1: 10, 2: 11, 3: 15, 4: 18, 5: 20, 6: 30, 7: 31, 8: 32, 9: 40, 10: 44,
    11: 48, 12: 49, 13: 50, 14: 51, 15: 70, 16: 71, 17: 72, 18: 80, 19: 81,
}


class KittiFormatError(ValueError):
    """A file does not follow the SemanticKITTI layout; the message names file and fault."""


def _lookup_table(mapping: dict[int, int], size: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense lookup table for `mapping` and a boolean mask of the keys it defines."""
    table = np.zeros(size, dtype=np.uint8)
    known = np.zeros(size, dtype=bool)
    for key, value in mapping.items():
        table[key] = value
        known[key] = True
    return table, known


_RAW_TO_TRAIN, _RAW_KNOWN = _lookup_table(LEARNING_MAP, 1 << 16)
_TRAIN_TO_RAW = np.array([LEARNING_MAP_INV[t] for t in range(N_CLASSES)], dtype=np.uint16)


def raw_to_train(raw: np.ndarray, source: str = "labels") -> np.ndarray:
    """Map raw SemanticKITTI ids to train ids with `LEARNING_MAP`.

    Args:
        raw: integer array of any shape giving raw ids (0..65535).
        source: name used in the error message (usually the file the ids came from).

    Returns:
        uint8 array of the same shape: train ids 0..19, or 255 for raw 1, 52 and 99.

    Raises:
        KittiFormatError: some ids are not in `LEARNING_MAP`; the message lists them.
    """
    raw = np.asarray(raw)
    if raw.size and (raw.min() < 0 or raw.max() > 0xFFFF):
        raise KittiFormatError(f"{source}: raw ids must lie in 0..65535")
    raw = raw.astype(np.int64)
    unknown = ~_RAW_KNOWN[raw]
    if unknown.any():
        ids = np.unique(raw[unknown])
        raise KittiFormatError(
            f"{source}: {int(unknown.sum())} voxels carry raw ids that SemanticKITTI does not "
            f"define: {ids[:10].tolist()}"
        )
    return _RAW_TO_TRAIN[raw]


def train_to_raw(train: np.ndarray, source: str = "prediction") -> np.ndarray:
    """Map train ids 0..19 to raw ids with `LEARNING_MAP_INV` (for exporting predictions).

    Raises:
        KittiFormatError: an id outside 0..19 (255 included: a prediction has no ignore).
    """
    train = np.asarray(train)
    if train.size and (train.min() < 0 or train.max() >= N_CLASSES):
        bad = np.unique(train[(train < 0) | (train >= N_CLASSES)])
        raise KittiFormatError(f"{source}: train ids must lie in 0..19, found {bad[:10].tolist()}")
    return _TRAIN_TO_RAW[train.astype(np.int64)]


def completion_target(raw: np.ndarray, invalid: np.ndarray | None = None, source: str = "labels") -> np.ndarray:
    """The SSC target: train ids with the benchmark's completion remap.

    Raw 0 stays 0 (empty); the raw ids with no SSC class (1 outlier, 52 other-structure,
    99 other-object: labelled things, not empty space) become 255 through `LEARNING_MAP`;
    voxels flagged invalid (never seen by the sensor along the sequence) become 255.

    Args:
        raw: uint16 array (X, Y, Z) giving raw ids.
        invalid: optional bool array of the same shape from the `.invalid` file.

    Returns:
        uint8 array (X, Y, Z) with values in 0..19 or 255.
    """
    target = raw_to_train(raw, source)
    if invalid is not None:
        if invalid.shape != target.shape:
            raise KittiFormatError(f"{source}: invalid mask has shape {invalid.shape}, labels {target.shape}")
        target[invalid.astype(bool)] = IGNORE
    return target


# ----------------------------------------------------------------------------------------
# Voxel files


def _check_size(path: Path, data: np.ndarray, expected: int, what: str, shape=GRID_SHAPE) -> None:
    if data.size != expected:
        raise KittiFormatError(
            f"{path}: expected {expected} {what} ({expected * data.itemsize} bytes) for a "
            f"{'x'.join(map(str, shape))} grid, found {data.size} "
            f"({data.size * data.itemsize} bytes); the file is truncated or not a voxel file of that grid"
        )


def _write_bytes(path: Path, payload: bytes) -> None:
    atomic_write(path, lambda tmp: tmp.write_bytes(payload))


def pack_bits(grid: np.ndarray) -> np.ndarray:
    """A bool (or 0/1) grid as the bytes of a voxel file: bits MSB-first, x-major (uint8 (N/8,))."""
    return np.packbits(np.asarray(grid).astype(np.uint8).reshape(-1))  # (X*Y*Z/8,)


def unpack_bits(packed: np.ndarray, shape=GRID_SHAPE) -> np.ndarray:
    """The inverse of `pack_bits`: bool array of shape (X, Y, Z)."""
    return np.unpackbits(packed).astype(bool).reshape(shape)  # (X, Y, Z)


def read_bin(path: str | os.PathLike, shape=GRID_SHAPE) -> np.ndarray:
    """Read a packed-bit voxel file (`.bin`, `.invalid`, `.occluded`, or stage-1 proposals).

    The file holds X*Y*Z bits packed MSB-first (262,144 bytes for 256 x 256 x 32): voxel k
    is `(byte[k // 8] >> (7 - k % 8)) & 1`, with k = x*Y*Z + y*Z + z.

    Args:
        shape: (X, Y, Z) of the grid; the SSC grid unless given (e.g. (128, 128, 16)).

    Returns:
        bool array of shape (X, Y, Z), indexed [x, y, z].
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: voxel file not found")
    packed = np.fromfile(path, dtype=np.uint8)
    _check_size(path, packed, int(np.prod(shape)) // 8, "packed bytes", shape)
    return unpack_bits(packed, shape)


def write_bin(path: str | os.PathLike, grid: np.ndarray, shape=GRID_SHAPE) -> None:
    """Write a bool (or 0/1) array of shape `shape` (default 256 x 256 x 32) as a packed-bit voxel file."""
    grid = np.asarray(grid)
    if grid.shape != tuple(shape):
        raise ValueError(f"write_bin({path}): grid has shape {grid.shape}, expected {tuple(shape)}")
    if not np.isin(grid, (0, 1)).all():
        raise ValueError(f"write_bin({path}): grid must hold only 0/1 or booleans")
    _write_bytes(Path(path), pack_bits(grid).tobytes())


def write_proposals(path: str | os.PathLike, occupancy) -> None:
    """Write M_out, a bool (or 0/1) array of shape (128, 128, 16) (a tensor is moved to the
    CPU), as packed bits: the layout of the voxel files (`write_bin`) on the query grid,
    128·128·16 bits MSB-first in 32,768 bytes, voxel k = x·128·16 + y·16 + z at
    (byte[k // 8] >> (7 - k % 8)) & 1. The file is written atomically."""
    if hasattr(occupancy, "detach"):
        occupancy = occupancy.detach().cpu().numpy()
    write_bin(path, np.asarray(occupancy), shape=QUERY_GRID.shape)


def read_proposals(path: str | os.PathLike) -> np.ndarray:
    """Read a file of `write_proposals`: bool array (128, 128, 16), indexed [x, y, z]."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: proposals file not found (write them with `voxformer-edu predict` "
                                "and a stage-1 checkpoint)")
    return read_bin(path, shape=QUERY_GRID.shape)


def read_label(path: str | os.PathLike) -> np.ndarray:
    """Read a `.label` file: 2,097,152 little-endian uint16 raw ids.

    Returns:
        uint16 array of shape (256, 256, 32) giving raw SemanticKITTI ids (not train ids;
        see `completion_target`).
    """
    path = Path(path)
    labels = np.fromfile(path, dtype="<u2")
    if path.stat().st_size % 2:
        raise KittiFormatError(f"{path}: odd number of bytes, a .label file holds uint16 values")
    _check_size(path, labels, N_VOXELS, "uint16 labels")
    return labels.astype(np.uint16).reshape(GRID_SHAPE)  # (X, Y, Z)


def write_label(path: str | os.PathLike, raw: np.ndarray) -> None:
    """Write raw ids, uint16 array (256, 256, 32), as a `.label` file.

    Raises:
        ValueError: wrong shape, or ids that SemanticKITTI does not define (a train-id
        array passed by mistake usually shows up here).
    """
    raw = np.asarray(raw)
    if raw.shape != GRID_SHAPE:
        raise ValueError(f"write_label({path}): labels have shape {raw.shape}, expected {GRID_SHAPE}")
    raw_to_train(raw, f"write_label({path})")
    _write_bytes(Path(path), raw.astype("<u2").reshape(-1).tobytes())


# ----------------------------------------------------------------------------------------
# Calibration, poses, images, depth

CALIB_KEYS = ("P0", "P1", "P2", "P3", "Tr")


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a KITTI odometry `calib.txt`.

    Returns:
        dict with "P0".."P3": float64 (3, 4) rectified projection matrices (pixels), and
        "Tr": float64 (4, 4) velodyne -> rectified camera-0 transform (metres).
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: calibration file not found")
    found: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise KittiFormatError(f"{path}:{lineno}: expected 'KEY: 12 numbers', got {line[:40]!r}")
        key = key.strip()
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: {key} holds a value that is not a number") from None
        if key not in CALIB_KEYS:
            continue
        if values.size != 12:
            raise KittiFormatError(f"{path}:{lineno}: {key} has {values.size} values, expected 12 (a 3x4 matrix)")
        if not np.isfinite(values).all():
            raise KittiFormatError(f"{path}:{lineno}: {key} holds non-finite values")
        found[key] = values.reshape(3, 4)  # row-major 3x4
    missing = [k for k in CALIB_KEYS if k not in found]
    if missing:
        raise KittiFormatError(f"{path}: missing calibration lines {missing}")
    tr = np.eye(4)
    tr[:3] = found["Tr"]
    found["Tr"] = tr
    return found


def write_calib(path: str | os.PathLike, calib: dict[str, np.ndarray]) -> None:
    """Write `calib` (as returned by `read_calib`) in KITTI's text format."""
    lines = []
    for key in CALIB_KEYS:
        mat = np.asarray(calib[key], dtype=np.float64)[:3, :4]
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in mat.reshape(-1)))
    _write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read `poses.txt`: one row-major 3x4 pose per line.

    Returns:
        float64 (F, 4, 4): pose of camera 0 at frame f in camera-0 coordinates of frame 0.
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: poses file not found")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: a value is not a number") from None
        if len(values) != 12:
            raise KittiFormatError(f"{path}:{lineno}: {len(values)} values, expected 12 (a 3x4 pose)")
        rows.append(values)
    if not rows:
        raise KittiFormatError(f"{path}: no poses")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :] = np.array(rows).reshape(-1, 3, 4)  # (F, 3, 4)
    if not np.isfinite(poses).all():
        raise KittiFormatError(f"{path}: poses hold non-finite values")
    return poses


def write_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write float (F, 4, 4) or (F, 3, 4) camera-0 poses in KITTI's text format."""
    poses = np.asarray(poses, dtype=np.float64)[:, :3, :4]
    lines = [" ".join(f"{v:.12e}" for v in p.reshape(-1)) for p in poses]
    _write_bytes(Path(path), ("\n".join(lines) + "\n").encode())


def read_image(path: str | os.PathLike, crop: bool = True) -> np.ndarray:
    """Read a KITTI PNG as RGB.

    Args:
        crop: keep only the top-left 370 x 1220 (rows x cols), as the paper does; the
            crop keeps the intrinsics unchanged.

    Returns:
        uint8 array (H, W, 3), RGB.
    """
    import cv2

    path = Path(path)
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise KittiFormatError(f"{path}: missing or not a readable image")
    if crop:
        h, w = IMAGE_CROP
        if bgr.shape[0] < h or bgr.shape[1] < w:
            raise KittiFormatError(f"{path}: image is {bgr.shape[0]}x{bgr.shape[1]}, smaller than the {h}x{w} crop")
        bgr = bgr[:h, :w]
    return np.ascontiguousarray(bgr[..., ::-1])  # BGR -> RGB


def write_image(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write a uint8 (H, W, 3) RGB image as PNG."""
    import cv2

    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_image({path}): expected uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    # level 6: about 15 % smaller than OpenCV's default (1) at 0.1 s per 1241 x 376 image
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise ValueError(f"write_image({path}): PNG encoding failed")
    _write_bytes(Path(path), buf.tobytes())


def image_shape(path: str | os.PathLike) -> tuple[int, int]:
    """(rows, cols) of an image file without decoding it (PNG's header; other formats are
    decoded)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(24)
    if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
        return int.from_bytes(head[20:24], "big"), int.from_bytes(head[16:20], "big")
    return read_image(path, crop=False).shape[:2]


def read_depth(path: str | os.PathLike, crop: bool = True, image_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an external depth map: one float32 `.npy` per frame, (H, W), metres.

    Pixels without a depth hold 0 (or a non-finite value, which is turned into 0). A
    depth map is at its image's resolution, or already cropped to 370 x 1220; any other
    size (one of twice the resolution, say, whose top-left corner is not the crop) is
    refused rather than cropped.

    Args:
        crop: return the top-left 370 x 1220, like the images (the map must hold it, and
            without `image_size` be at most the largest KITTI image, `LARGEST_IMAGE`).
        image_size: (rows, cols) of the frame's image, when known: the map must be of
            that size or the crop's.

    Returns:
        float32 (H, W); cropped to 370 x 1220 like the images when `crop`.
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"{path}: depth map not found")
    if path.stat().st_size == 0:
        raise KittiFormatError(f"{path}: empty file (0 bytes), not a numpy .npy depth map")
    try:
        depth = np.load(path, allow_pickle=False)
    except (ValueError, EOFError, OSError) as exc:  # a truncated, pickled or foreign file
        raise KittiFormatError(f"{path}: not a numpy .npy array ({type(exc).__name__}: {exc})") from None
    if not isinstance(depth, np.ndarray):  # np.load opens an .npz archive as a mapping of arrays
        depth.close()
        raise KittiFormatError(f"{path}: an .npz archive, not a .npy array (save the depth map with np.save)")
    if depth.ndim != 2 or not np.issubdtype(depth.dtype, np.floating):
        raise KittiFormatError(f"{path}: expected a float (H, W) depth map, got {depth.dtype} {depth.shape}")
    h, w = IMAGE_CROP
    if image_size is not None and depth.shape not in (tuple(image_size), IMAGE_CROP):
        raise KittiFormatError(f"{path}: depth is {depth.shape[0]}x{depth.shape[1]}, its image "
                               f"{image_size[0]}x{image_size[1]}: a depth map must be at the image's "
                               f"resolution (or the {h}x{w} crop)")
    if crop and (depth.shape[0] < h or depth.shape[1] < w):
        raise KittiFormatError(f"{path}: depth is {depth.shape}, smaller than the {h}x{w} crop")
    if crop and image_size is None and (depth.shape[0] > LARGEST_IMAGE[0] or depth.shape[1] > LARGEST_IMAGE[1]):
        raise KittiFormatError(f"{path}: depth is {depth.shape[0]}x{depth.shape[1]}, larger than any KITTI image "
                               f"({LARGEST_IMAGE[0]}x{LARGEST_IMAGE[1]}), so its top-left corner would be no crop "
                               f"of its image: a depth map must be at the image's resolution (or the {h}x{w} crop)")
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    if (depth < 0).any():
        raise KittiFormatError(f"{path}: depth holds negative values")
    if crop:
        depth = depth[:h, :w]
    return np.ascontiguousarray(depth)


def write_depth(path: str | os.PathLike, depth: np.ndarray, dtype=np.float32) -> None:
    """Write a depth map, float (H, W) in metres (0 = no depth), as a `.npy` of `dtype`.

    float32 is the usual format of a stereo network's output; float16 halves the file
    (its spacing is 3 cm at 50 m), which `read_depth` reads back as float32.
    """
    depth = np.asarray(depth, dtype=dtype)

    def save(tmp: Path) -> None:
        with open(tmp, "wb") as f:  # a file object: np.save would append ".npy" to the name
            np.save(f, depth)

    atomic_write(path, save)


# ----------------------------------------------------------------------------------------
# Layout


def sequence_name(sequence: str | int) -> str:
    """The folder name of a sequence given as 8, "8" or "08": "08" (other names as given).

    Raises:
        ValueError: an id that is not a plain folder name ("", "..", "a/b").
    """
    name = str(sequence).strip()
    if name.isdigit():
        return f"{int(name):02d}"
    if not name or name in (".", "..") or any(c in name for c in "/\\"):
        raise ValueError(f"sequence {sequence!r}: not a sequence id (e.g. 08)")
    return name


def sequence_names(sequences) -> list[str]:
    """`sequence_name` of each id, in order; an id given twice (8 and "08", say) is an error,
    since it would count its frames twice."""
    if isinstance(sequences, (str, int)):
        sequences = [sequences]
    names = [sequence_name(s) for s in sequences]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise ValueError(f"sequences {list(sequences)}: {', '.join(twice)} given more than once (its frames would "
                         "count twice)")
    return names


def sequence_dir(root: str | os.PathLike, sequence: str | int) -> Path:
    """ROOT/sequences/XX for a sequence given as 8 or "08"."""
    return Path(root) / "sequences" / sequence_name(sequence)


def frame_name(frame: int) -> str:
    """The six-digit file stem of a frame: 5 -> "000005"."""
    return f"{int(frame):06d}"


# The folders of a sequence, by what they hold.
IMAGES_LEFT = "image_2"  # camera 2 (left colour), NNNNNN.png
IMAGES_RIGHT = "image_3"  # camera 3 (right colour), NNNNNN.png
VOXELS = "voxels"  # the SSC ground truth, NNNNNN.bin .label .invalid .occluded (every 5th frame)
DEPTH = "depth"  # external depth maps, NNNNNN.npy (float32 metres, camera 2)
DEPTH_TRUE = "depth_true"  # the generator's true depth, NNNNNN.npy
PROPOSALS = "proposals"  # stage 1's M_out, NNNNNN.bin on the 1:2 grid (`write_proposals`)
PREDICTIONS = "predictions"  # exported predictions, NNNNNN.label (raw ids)


def frame_path(root: str | os.PathLike, sequence: str | int, folder: str, frame: int, suffix: str) -> Path:
    """ROOT/sequences/XX/FOLDER/NNNNNN.SUFFIX, e.g. frame_path(root, 8, VOXELS, 5, ".label")
    is ROOT/sequences/08/voxels/000005.label."""
    return sequence_dir(root, sequence) / folder / f"{frame_name(frame)}{suffix}"


def existing_sequence_dir(root: str | os.PathLike, sequence: str | int) -> Path:
    """ROOT/sequences/XX, checked: a missing sequences/ folder and a missing sequence are
    told apart."""
    if not (Path(root) / "sequences").is_dir():
        raise FileNotFoundError(f"{root}: no sequences/ folder (is this a SemanticKITTI root?)")
    seq_dir = sequence_dir(root, sequence)
    if not seq_dir.is_dir():
        raise FileNotFoundError(f"{seq_dir}: sequence not found")
    return seq_dir


_FRAME_STEM = re.compile(r"[0-9]{6}")


def frame_files(folder: str | os.PathLike, suffix: str) -> list[int]:
    """Frame indices of the FOLDER/NNNNNN.SUFFIX files, sorted.

    Every frame file of the layout has a six-digit name. Another file with that suffix
    (`5.label` beside `000005.label`, `000005 (copy).label`) is refused: read as a frame
    it would count twice or land on a wrong frame, and skipped it would hide a folder that
    is not what it seems. Hidden files (a leading dot) are ignored.
    """
    folder = Path(folder)
    frames, strays = [], []
    for p in folder.glob(f"*{suffix}"):
        if p.name.startswith("."):
            continue
        stem = p.name[: -len(suffix)]
        (frames if _FRAME_STEM.fullmatch(stem) else strays).append(p)
    if strays:
        names = ", ".join(sorted(p.name for p in strays)[:5])
        raise KittiFormatError(f"{folder}: {len(strays)} file(s) not named NNNNNN{suffix} (six digits): {names}; "
                               "move them out of the folder")
    return sorted(int(p.name[:6]) for p in frames)


def has_labels(root: str | os.PathLike, sequence: str | int) -> bool:
    """True when the sequence has a voxels/ folder (a labelled split)."""
    return (sequence_dir(root, sequence) / VOXELS).is_dir()


def labelled_frames(root: str | os.PathLike, sequence: str | int) -> list[int]:
    """Frame indices that have a `voxels/NNNNNN.label`, sorted (`frame_files`: a `.label`
    without a six-digit name is an error)."""
    vox = existing_sequence_dir(root, sequence) / VOXELS
    if not vox.is_dir():
        raise KittiFormatError(f"{vox}: no voxels/ folder (the ground truth of a labelled sequence)")
    return frame_files(vox, ".label")


def downsample_target(target: np.ndarray, factor: int = 2) -> np.ndarray:
    """Downsample an SSC target by `factor` per axis with the VoxFormer release's rule.

    A factor^3 block in which more than 95 % of voxels are empty (0) or ignored (255)
    becomes whichever of 0 and 255 is more frequent in it (255 on a tie); any other block
    takes the most frequent label among its semantic voxels (1..19; the smallest id on a
    tie). With factor 2 a block of 8 is "more than 95 %" only when all 8 are 0 or 255.

    Args:
        target: uint8 array (X, Y, Z) of train ids 0..19 or 255; X, Y, Z divisible by factor.

    Returns:
        uint8 array (X/factor, Y/factor, Z/factor).
    """
    target = np.asarray(target)
    X, Y, Z = target.shape
    f = int(factor)
    if X % f or Y % f or Z % f:
        raise ValueError(f"downsample_target: shape {target.shape} is not divisible by {f}")
    blocks = target.reshape(X // f, f, Y // f, f, Z // f, f).transpose(0, 2, 4, 1, 3, 5)
    blocks = blocks.reshape(X // f, Y // f, Z // f, f**3)  # (x, y, z, f^3)
    semantic = np.stack([(blocks == c).sum(-1) for c in range(1, N_CLASSES)], -1)  # (x, y, z, 19)
    n_empty = (blocks == 0).sum(-1)
    n_ignore = (blocks == IGNORE).sum(-1)
    out = (semantic.argmax(-1) + 1).astype(np.uint8)
    mostly_free = (n_empty + n_ignore) > 0.95 * f**3
    out[mostly_free] = np.where(n_empty > n_ignore, 0, IGNORE)[mostly_free]
    return out
