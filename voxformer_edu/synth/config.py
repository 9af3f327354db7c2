"""The simulated car's fixed numbers and `SynthConfig`, what the generator renders and how."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["IMAGE_SIZE", "LIDAR_HEIGHT", "GROUND_Z", "FRAME_DT", "SynthConfig"]

IMAGE_SIZE = (1241, 376)  # (W, H) pixels of a raw KITTI colour image
LIDAR_HEIGHT = 1.73  # metres from the road surface up to the LiDAR (KITTI's velodyne)
GROUND_Z = -LIDAR_HEIGHT  # world z of the road surface
FRAME_DT = 0.1  # seconds between frames (10 Hz)


@dataclass
class SynthConfig:
    """What the generator renders and how; the scene itself comes from the seed."""

    image_size: tuple[int, int] = IMAGE_SIZE  # (W, H) pixels; K stays seq 00's, so a smaller size is a top-left crop
    step_range: tuple[float, float] = (0.5, 1.5)  # metres the ego car drives per frame (min, max)
    lidar_beams: int = 64  # laser rings, evenly spread over lidar_elevation
    lidar_elevation: tuple[float, float] = (2.0, -24.8)  # degrees, elevation of the top and the bottom ring
    lidar_azimuth_steps: int = 2048  # firings per revolution (HDL-64E at 10 Hz: about 2000)
    lidar_min_range: float = 2.0  # metres; closer returns are dropped (the car's own body)
    lidar_max_range: float = 80.0  # metres; beams without a return by then see nothing
    lidar_noise: float = 0.01  # metres, std of the range noise of the `.bin` sweep
    future_sweeps: int = 15  # later sweeps that also observe the grid (SemanticKITTI aggregates future scans)
    future_stride: int = 3  # frames between consecutive sweeps
    noise_sigma: float = 2.0  # 8-bit grey levels, std of the sensor noise at mid grey before the blur (per camera)
    blur_sigma: float = 0.8  # pixels, std of the Gaussian blur (lens and demosaicing)
    gain_spread: float = 0.04  # largest relative gain difference of the right camera from the left
    shadow_texel: float = 0.1  # metres per texel of the sun's shadow map
    shadow_range: float = 90.0  # metres; farther surfaces are drawn without cast shadows
    render_distance: float = 160.0  # metres; farther primitives are not drawn (the ground plane goes on)

    @classmethod
    def tiny(cls) -> "SynthConfig":
        """A fast setting for tests: a coarser LiDAR and fewer future sweeps."""
        return cls(lidar_azimuth_steps=512, future_sweeps=2, future_stride=4)
