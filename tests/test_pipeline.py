"""The public pipeline (DESIGN §4): load_model, m_out, predict_frame and the `Pipeline`
with its result on the bundled sample, against the same steps taken by hand."""

from pathlib import Path

import numpy as np
import pytest
import torch

from voxformer_edu import data, geometry, kitti, pipeline
from voxformer_edu.geometry import Camera
from voxformer_edu.model import VoxFormer
from voxformer_edu.grid import BENCHMARK_GRID
from voxformer_edu.model import OFFSETS_T
from voxformer_edu.occupancy import LMSCNet, OccupancyNet, predict_occupancy

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "data_samples"
STAGE1 = REPO / "checkpoints" / "stage1_tiny" / "model.pt"
LMSCNET = REPO / "checkpoints" / "lmscnet_paper" / "model.pt"
VOXFORMER_S = REPO / "checkpoints" / "voxformer_s_tiny" / "model.pt"


@pytest.fixture(scope="module")
def frame():
    """Frame 0 of the sample as an outside tool holds it: full-size image, depth, calibration."""
    calib = kitti.read_calib(kitti.sequence_dir(SAMPLE, "00") / "calib.txt")
    image = kitti.read_image(kitti.frame_path(SAMPLE, "00", kitti.IMAGES_LEFT, 0, ".png"), crop=False)
    depth = kitti.read_depth(kitti.frame_path(SAMPLE, "00", kitti.DEPTH, 0, ".npy"), crop=False)
    return image, depth, calib


def test_load_model_rebuilds_every_committed_model_from_its_file():
    kinds = {STAGE1: ("occupancy", OccupancyNet), LMSCNET: ("lmscnet", LMSCNet),
             VOXFORMER_S: ("voxformer-s", VoxFormer)}
    for path, (kind, network) in kinds.items():
        state = torch.load(path, map_location="cpu", weights_only=True)  # plain tensors and values
        assert state["kind"] == kind and isinstance(state["model_config"], dict)
        model = pipeline.load_model(path)
        assert isinstance(model, network) and not model.training
        for name, tensor in model.state_dict().items():
            assert torch.equal(tensor, state["model"][name]), name
    with pytest.raises(ValueError, match="a 'occupancy' checkpoint .* expected 'voxformer-s'"):
        pipeline.load_model(STAGE1, kind="voxformer-s")


def test_m_out_is_theta_occ_of_the_voxelized_depth(frame):
    image, depth, calib = frame
    stage1 = pipeline.load_model(STAGE1)
    occupancy = pipeline.m_out(stage1, depth, calib)
    assert occupancy.dtype == bool and occupancy.shape == (128, 128, 16) and 0.01 < occupancy.mean() < 0.5
    # by hand: Eq. 1 on the cropped depth, voxelize, Θ_occ, argmax
    points = geometry.depth_to_lidar(depth[:370, :1220], calib["P2"], calib["Tr"])
    with torch.no_grad():
        logits = stage1(torch.from_numpy(geometry.voxelize(points))[None])
    assert np.array_equal(occupancy, predict_occupancy(logits)[0].numpy())


def test_predict_frame_voxformer_s_matches_the_model(frame):
    image, depth, calib = frame
    stage1, stage2 = pipeline.load_model(STAGE1), pipeline.load_model(VOXFORMER_S)
    labels = pipeline.predict_frame(stage2, [image], calib, depth, stage1=stage1)
    assert labels.dtype == np.uint8 and labels.shape == (256, 256, 32) and labels.max() < 20
    occupancy = torch.from_numpy(pipeline.m_out(stage1, depth, calib))[None]
    camera = Camera.from_calib(calib, (370, 1220))
    direct = stage2.predict(torch.from_numpy(np.ascontiguousarray(image[:370, :1220]))[None, None], camera, occupancy)
    assert np.array_equal(labels, direct[0].numpy())
    target = kitti.completion_target(kitti.read_label(kitti.frame_path(SAMPLE, "00", kitti.VOXELS, 0, ".label")))
    assert (labels[target == 9] == 9).mean() > 0.5  # the committed model finds most of the true road


def test_predict_frame_lmscnet_reads_depth_alone(frame):
    image, depth, calib = frame
    lmscnet = pipeline.load_model(LMSCNET)
    labels = pipeline.predict_frame(lmscnet, [], calib, depth)
    with torch.no_grad():
        coarse = lmscnet(torch.from_numpy(pipeline.m_in(depth, calib))[None])[0].argmax(0).numpy()  # (128, 128, 16)
    assert np.array_equal(labels, coarse.repeat(2, 0).repeat(2, 1).repeat(2, 2))


def test_predict_frame_errors_name_the_argument(frame):
    image, depth, calib = frame
    stage1, stage2 = pipeline.load_model(STAGE1), pipeline.load_model(VOXFORMER_S)
    with pytest.raises(ValueError, match="reads M_out; pass stage1"):
        pipeline.predict_frame(stage2, [image], calib, depth)
    with pytest.raises(ValueError, match="reads T=1 images"):
        pipeline.predict_frame(stage2, [image, image], calib, depth, stage1=stage1)
    with pytest.raises(ValueError, match=r"images\[0\]: shape \(300, 1241, 3\) is smaller than the 370 x 1220 crop"):
        pipeline.predict_frame(stage2, [image[:300]], calib, depth, stage1=stage1)
    with pytest.raises(ValueError, match="depth: shape"):
        pipeline.m_out(stage1, depth[:, :1000], calib)
    with pytest.raises(ValueError, match="lidar_to_frame must be"):
        pipeline.predict_frame(stage2, [image], calib, depth, stage1=stage1, lidar_to_frame=np.eye(4))


def test_the_pipeline_returns_every_stage_of_a_frame(frame):
    image, depth, calib = frame
    stage1, stage2 = pipeline.load_model(STAGE1), pipeline.load_model(VOXFORMER_S)
    result = pipeline.Pipeline(stage2, stage1)([image], calib, depth, attention=True)
    assert np.array_equal(result.m_in, pipeline.m_in(depth, calib))
    assert np.array_equal(result.m_out, pipeline.m_out(stage1, depth, calib))
    assert np.array_equal(result.labels, pipeline.predict_frame(stage2, [image], calib, depth, stage1=stage1))
    # the proposals by hand: the tiny model's 0.8 m queries where any of M_out's 0.4 m voxels is occupied
    pooled = geometry.downsample_occupancy(torch.from_numpy(result.m_out)[None])[0].numpy()  # (64, 64, 8)
    centres = BENCHMARK_GRID.at_shape(stage2.config.query_grid).centres()[pooled]  # (Np, 3), x-major order
    assert result.proposals.shape == centres.shape and np.allclose(result.proposals, centres, atol=1e-5)
    M, P = stage2.config.heads, stage2.config.points
    assert result.attention["pixels"].shape[:3] == (1, len(centres), M)  # (T, Np, M, ...)
    assert result.attention["pixels"].shape[-2:] == (P, 2)
    assert result.attention["mask"].all() and result.attention["centres"].shape == (len(centres), 3)
    plain = pipeline.Pipeline(stage2, stage1)([image], calib, depth)
    assert plain.attention is None and np.array_equal(plain.labels, result.labels)


def test_the_pipeline_of_lmscnet_reads_m_in_alone(frame):
    image, depth, calib = frame
    lmscnet, stage1 = pipeline.load_model(LMSCNET), pipeline.load_model(STAGE1)
    result = pipeline.Pipeline(lmscnet)([], calib, depth)
    assert result.m_out is None and result.proposals is None and result.attention is None
    assert np.array_equal(result.labels, pipeline.predict_frame(lmscnet, [], calib, depth))
    # the same frame with its image and a stage 1: the labels do not change, M_out is there to look at
    beside = pipeline.Pipeline(lmscnet, stage1)([image], calib, depth)
    assert np.array_equal(beside.labels, result.labels) and np.array_equal(beside.m_out, pipeline.m_out(stage1, depth, calib))
    with pytest.raises(ValueError, match="lmscnet reads no image: it has no attention samples"):
        pipeline.Pipeline(lmscnet)([image], calib, depth, attention=True)
    with pytest.raises(ValueError, match="voxformer-s reads M_out; pass stage1"):
        pipeline.Pipeline(pipeline.load_model(VOXFORMER_S))
    with pytest.raises(ValueError, match="stage2: needs 'lmscnet' or 'voxformer-s' or 'voxformer-t', got stage 1"):
        pipeline.Pipeline(stage1)
    with pytest.raises(ValueError, match="stage1: needs 'occupancy', got LMSCNet"):
        pipeline.Pipeline(lmscnet, lmscnet)


def test_camera_from_kitti_is_the_datasets_camera():
    """`Camera.from_kitti` (calibration and poses of a frame) gives what the dataset's items hold,
    frames before the sequence's start standing in for the current one."""
    seq = kitti.sequence_dir(SAMPLE, "00")
    calib, poses = kitti.read_calib(seq / "calib.txt"), kitti.read_poses(seq / "poses.txt")
    items = data.SemanticKittiSSC(SAMPLE, ["00"], OFFSETS_T, depth_dir=None, images=False, targets=False)
    for item in (items[0], items[1]):  # frames 0 and 5: the earlier frames fall before the start, but 5 - 3
        camera = Camera.from_kitti(calib, poses, item["frame"], OFFSETS_T)
        assert camera.n_frames == 5 and camera.image_hw == kitti.IMAGE_CROP
        assert torch.equal(camera.lidar_to_frame[0], torch.from_numpy(item["lidar_to_frame"]))
        assert torch.equal(camera.P2[0], torch.from_numpy(calib["P2"]))
    at_start = Camera.from_kitti(calib, poses, 0, OFFSETS_T).lidar_to_frame[0]  # (5, 4, 4): the current frame, 5 times
    assert torch.allclose(at_start, torch.eye(4, dtype=torch.float64).expand(5, 4, 4), atol=1e-12)
    # by hand, frame 5's offset -3: inv(pose_2) · pose_5 in the LiDAR frame
    lidar = np.linalg.inv(calib["Tr"]) @ poses @ calib["Tr"]
    by_hand = np.linalg.inv(lidar[2]) @ lidar[5]
    assert np.allclose(Camera.from_kitti(calib, poses, 5, (0, -3)).lidar_to_frame[0, 1].numpy(), by_hand, atol=1e-12)
    assert not np.allclose(by_hand, np.eye(4))  # the car moves between the two frames
    assert torch.equal(Camera.from_kitti(calib).lidar_to_frame, torch.eye(4, dtype=torch.float64)[None, None])
    with pytest.raises(ValueError, match=r"offsets \(0, -3\) need the sequence's poses"):
        Camera.from_kitti(calib, None, 5, (0, -3))
