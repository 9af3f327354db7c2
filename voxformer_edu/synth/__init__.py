"""A synthetic street-scene generator in SemanticKITTI's on-disk layout (paper §4.1).

VoxFormer is trained and evaluated on SemanticKITTI (§4.1): stereo images from KITTI
odometry, camera poses, and per-frame semantic scene completion targets on a
256 x 256 x 32 grid of 0.2 m voxels in front of the car. We cannot ship that data, so this
package builds driving sequences that look like it and writes them in exactly its layout::

    OUT/sequences/XX/calib.txt, poses.txt, times.txt
    OUT/sequences/XX/image_2/NNNNNN.png, image_3/NNNNNN.png         (every frame)
    OUT/sequences/XX/voxels/NNNNNN.bin .label .invalid .occluded    (every 5th frame)
    OUT/sequences/XX/depth_true/NNNNNN.npy                          (every 5th frame)

The world (`make_scene`; modules `primitives`, `objects`, `layout`, `scene`)
    A scene is a list of analytic primitives: oriented boxes (yaw about z), vertical
    cylinders and ellipsoids, each with a raw SemanticKITTI id and a material. The road
    follows a centreline of straight pieces and gentle arcs, with lane markings, parking
    strips, sidewalks on a raised kerb, crossings, buildings, fences, hedges, trees,
    poles, signs, parked and moving vehicles, people and riders. The world frame is the
    LiDAR frame of frame 0 (x forward, y left, z up, metres); the road surface lies
    `LIDAR_HEIGHT` = 1.73 m below the LiDAR, KITTI's velodyne height.

Images (`render_frame`; modules `materials`, `render`)
    Every pixel of the left (P2) and right (P3) camera is a ray cast against the
    primitives. Procedural textures are anchored to the world or to the object, so a
    stereo matcher finds true disparities. Lambert and sky light with a sun, shadows
    from a shadow map, glass that mirrors the sky, clouds and haze; then blur, a gain
    difference between the cameras and per-camera noise. The true depth is the third
    homogeneous coordinate of P2 [X; 1], as `geometry.project_to_image` returns it, 0
    where the ray sees only sky.

Ground truth (`ground_truth`, `lidar_sweep`; modules `labels`, `lidar`)
    `.label`: a voxel takes the raw id of the primitives that overlap it, so thin things
    (poles, sign plates, fence boards) still occupy voxels; where several overlap, the
    class first in `LABEL_PRIORITY` wins. A simulated 64-beam LiDAR sweeps from the
    current pose and from `SynthConfig.future_sweeps` later poses; a voxel is observed by
    a sweep when its nearest beam passes within half a voxel diagonal of its centre no
    farther than the beam's return, or when it holds a return. `.invalid`: no sweep
    observes it; `.occluded`: the current sweep does not (so it contains `.invalid`);
    `.bin`: the current sweep's returns. Moving objects are frozen at the current frame.

Determinism
    Every part of a sequence's world (street, ego speed, road, each block side, each lane
    of traffic, ...) draws from its own ``np.random.SeedSequence([seed, sequence_id,
    part, ...])`` and objects are placed one after another along the road, so a longer
    sequence with the same seed starts with exactly the frames of a shorter one. Sensor
    noise comes from ``SeedSequence([seed, sequence_id, 1, frame])`` (images) and
    ``[seed, sequence_id, 2, frame]`` (LiDAR). Only numpy elementwise arithmetic is used,
    so the same seed writes the same bytes (`generate`; module `write`).

Speed
    On two shared CPU cores: about 1.5 s for a stereo pair and its depth and about 2.5 s
    for the ground truth of a labelled frame (64 x 2048 LiDAR, 16 sweeps), and about 3 s
    per frame over a 20-frame sequence, files written. `SynthConfig.tiny()` trades LiDAR
    resolution for speed in tests.
"""

from voxformer_edu.synth.config import FRAME_DT, GROUND_Z, IMAGE_SIZE, LIDAR_HEIGHT, SynthConfig
from voxformer_edu.synth.labels import LABEL_PRIORITY, GroundTruth, ground_truth
from voxformer_edu.synth.lidar import lidar_sweep
from voxformer_edu.synth.primitives import BOX, CYLINDER, ELLIPSOID, Primitives
from voxformer_edu.synth.render import render_frame
from voxformer_edu.synth.scene import Scene, make_scene
from voxformer_edu.synth.write import generate, generate_sequence

__all__ = [
    "IMAGE_SIZE", "LIDAR_HEIGHT", "GROUND_Z", "FRAME_DT", "SynthConfig",
    "BOX", "CYLINDER", "ELLIPSOID", "Primitives", "LABEL_PRIORITY",
    "Scene", "make_scene", "render_frame", "lidar_sweep", "GroundTruth", "ground_truth",
    "generate_sequence", "generate",
]
