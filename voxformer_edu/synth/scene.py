"""`Scene`, one synthetic driving sequence, and `make_scene`, which draws its street, ego
trajectory, moving objects, sun and camera look from the seed."""

from __future__ import annotations

import math

import numpy as np

from voxformer_edu import kitti
from voxformer_edu.synth.config import GROUND_Z, SynthConfig
from voxformer_edu.synth.layout import Road, Street, add_crossing, add_ground, furnish_block_side, make_traffic, split_blocks
from voxformer_edu.synth.primitives import PrimitiveBuilder, Primitives, empty_primitives

__all__ = ["Scene", "make_scene"]

SIDEWALK_WIDTH = (1.8, 3.4)  # metres; sequence 00's suburban walkways are narrow, about 2-3 m
# Sequence 00 is a two-way residential street, one lane each way with cars parked at both
# kerbs; in its two labelled scans the asphalt is about 7.2 m wide (y from -1.9 to 5.3 m).
# A few streets get two lanes each way, for variety.
TWO_LANE_SHARE = 0.1
VERGE_SHARE = 0.3  # share of street sides with a grass strip at the kerb (sequence 00 has none: trees stand in the walkway)


class Scene:
    """One synthetic driving sequence.

    Attributes:
        seed, sequence_id, n_frames: what it was made from.
        static: `Primitives` of everything that does not move (world frame).
        lidar_poses: float64 (F, 4, 4) pose of the LiDAR at frame f in the world frame,
            which is frame 0's LiDAR frame (so lidar_poses[0] is the identity). F covers
            the sequence and the later poses of the future sweeps.
        sun: float64 (3,) unit vector towards the sun (world).
        gain: float, gain of the right camera relative to the left.
        shadow_cache: dict the renderer fills lazily with what depends only on `static`
            (its shadow casters, shadow-map bounds and tiles); `add_static` clears it.
    """

    def __init__(self, seed, sequence_id, n_frames, static, movers, tracks, road, lidar_poses, sun, look):
        self.seed, self.sequence_id, self.n_frames = int(seed), int(sequence_id), int(n_frames)
        self.static = static
        self._movers = movers  # Primitives in object frames, owner = index into tracks
        self._tracks = tracks  # float64 (M, 5): s0, metres per frame, lateral d, yaw offset, ground z
        self._road = road
        self.lidar_poses = lidar_poses
        self.sun = sun
        self.look = look  # dict of per-sequence appearance values (sky, exposure, gain)
        self.gain = look["gain"]
        self.shadow_cache: dict = {}

    def add_static(self, prims: Primitives) -> None:
        """Add primitives (world frame) to the static world, e.g. a test object."""
        self.static = Primitives.concat([self.static, prims])
        self.shadow_cache.clear()

    def primitives(self, frame: int) -> Primitives:
        """Every primitive at `frame` (moving objects placed along their tracks), world frame."""
        if len(self._movers) == 0:
            return self.static
        return Primitives.concat([self.static, self.moving(frame)])

    def moving(self, frame: int) -> Primitives:
        """The moving objects' primitives at `frame`, world frame (those still on the road)."""
        if len(self._movers) == 0:
            return empty_primitives()
        s0, speed, lateral, yaw_offset, ground_z = self._tracks.T
        s = s0 + speed * frame
        x, y, heading = self._road.at(s, lateral)
        alive = (s > self._road.s[0] + 3) & (s < self._road.s[-1] - 3)
        moved = self._movers.take(alive[self._movers.owner])
        owner = moved.owner
        yaw = heading[owner] + yaw_offset[owner]
        cos_yaw, sin_yaw = np.cos(yaw), np.sin(yaw)
        lx, ly, lz = moved.center.T
        moved.center = np.stack([x[owner] + cos_yaw * lx - sin_yaw * ly, y[owner] + sin_yaw * lx + cos_yaw * ly,
                                 GROUND_Z + ground_z[owner] + lz], -1)  # (N, 3)
        moved.yaw = moved.yaw + yaw
        return moved

    def camera_poses(self) -> np.ndarray:
        """Camera-0 poses of the sequence's frames in frame 0's camera-0 coordinates (KITTI's
        poses.txt): float64 (n_frames, 4, 4), Tr · L_f · inv(Tr) for LiDAR poses L_f."""
        tr = kitti.sequence_00_calibration()["Tr"]
        return tr @ self.lidar_poses[: self.n_frames] @ np.linalg.inv(tr)


def make_scene(seed: int, sequence_id: int, n_frames: int, config: SynthConfig | None = None) -> Scene:
    """Build the world, the ego trajectory and the moving objects of one sequence.

    Args:
        seed: int giving the dataset seed; each part of the world draws from
            ``np.random.SeedSequence([seed, sequence_id, part, ...])``.
        sequence_id: int >= 0 giving the sequence number.
        n_frames: int >= 1 giving the number of frames to render.
        config: `SynthConfig` (its step range and future sweeps set the trajectory length).

    Returns:
        `Scene`.
    """
    cfg = config or SynthConfig()
    if n_frames < 1:
        raise ValueError(f"make_scene: n_frames must be >= 1, got {n_frames}")
    if not cfg.step_range[0] > 0 or cfg.step_range[1] < cfg.step_range[0]:
        raise ValueError(f"make_scene: step_range must be 0 < min <= max, got {cfg.step_range}")

    def stream(*part):  # an independent stream per part of the world, so that a longer
        # sequence keeps every object of a shorter one with the same seed
        return np.random.default_rng(np.random.SeedSequence([int(seed), int(sequence_id), *part]))

    # 1. cross-section and ego lane
    rng = stream(101)
    lanes = 2 if rng.random() < TWO_LANE_SHARE else 1
    street = Street(
        lane_width=rng.uniform(3.0, 3.6), lanes=lanes, strip_width=rng.uniform(2.1, 2.5),
        sidewalk=(rng.uniform(*SIDEWALK_WIDTH), rng.uniform(*SIDEWALK_WIDTH)),
        verge=tuple(rng.uniform(1.2, 2.5) if rng.random() < VERGE_SHARE else 0.0 for _ in range(2)),
        kerb_height=rng.uniform(0.12, 0.16),
        terrain_height=0.0, line_style=int(rng.choice(3, p=(0.35, 0.35, 0.3))), edge_lines=bool(rng.random() < 0.6),
        bays=bool(rng.random() < 0.5),
    )
    street.terrain_height = street.kerb_height - 0.03
    ego_lane = int(rng.integers(lanes))
    d_ego = -(ego_lane + 0.5) * street.lane_width

    # 2. ego speed (metres per frame): a slow random walk inside step_range
    step_min, step_max = cfg.step_range
    rng = stream(102)
    n_total = n_frames + cfg.future_sweeps * cfg.future_stride + 1
    speed = np.empty(n_total)
    speed[0] = rng.uniform(step_min, step_max)
    target = rng.uniform(step_min, step_max)
    for f in range(1, n_total):
        if rng.random() < 0.02:
            target = rng.uniform(step_min, step_max)
        speed[f] = np.clip(speed[f - 1] + 0.08 * (target - speed[f - 1]) + rng.normal(0, 0.02), step_min, step_max)
    s_ego = np.concatenate([[0.0], np.cumsum(speed[:-1])])

    road = Road(stream(103), -45.0, s_ego[-1] + cfg.render_distance + 60.0, -d_ego)
    x, y, heading = road.at(s_ego, d_ego)
    poses = np.tile(np.eye(4), (n_total, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = (np.cos(heading), -np.sin(heading), np.sin(heading),
                                                                      np.cos(heading))
    poses[:, 0, 3], poses[:, 1, 3] = x, y

    # 3. crossings on straight pieces, block boundaries, segments
    crossings = []  # (s_cross, half_width, walk_width)
    for k, (start, end) in enumerate(road.straights):
        rng = stream(104, k)
        if end - start > 50 and rng.random() < 0.75:
            s_cross = rng.uniform(start + 22, end - 22)
            if s_cross > 22 and s_cross < road.s[-1] - 30 and all(abs(s_cross - c[0]) > 60 for c in crossings):
                half_width = rng.uniform(3.0, 3.6)
                crossings.append((s_cross, half_width, rng.uniform(2.4, 3.5)))
    sides = split_blocks(stream, road, crossings)
    builder = PrimitiveBuilder(stream(107))
    ground_looks = add_ground(builder, road, street, crossings, sides)
    for block_side in sides:
        furnish_block_side(builder, road, street, block_side)
    for k, crossing in enumerate(crossings):
        builder.rng = stream(108, k)
        add_crossing(builder, road, street, crossing, ground_looks)
    static = builder.build()

    # 4. moving objects
    movers, tracks = make_traffic(stream, road, street, d_ego, s_ego, n_frames, cfg.render_distance + 10.0, step_max)

    # 5. sun, sky and camera look
    rng = stream(115)
    elevation, azimuth = math.radians(rng.uniform(25, 55)), rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    look = {
        "gain": 1.0 + rng.uniform(-cfg.gain_spread, cfg.gain_spread),
        "exposure": rng.uniform(0.9, 1.1),
        "haze": rng.uniform(0.8, 1.2),
        "clouds": rng.uniform(0.0, 0.6),  # KITTI was recorded on clear, sunny days
    }
    return Scene(seed, sequence_id, n_frames, static, movers, tracks, road, poses, sun, look)
