"""Camera images: the sky, sun shadows (`_ShadowMap`), shading, ray-cast stereo cameras,
the sensor (gain, tone curve, vignetting, noise, blur), and `render_frame`."""

from __future__ import annotations

import math

import numpy as np

from voxformer_edu import kitti
from voxformer_edu.geometry import split_projection
from voxformer_edu.synth.config import GROUND_Z, SynthConfig
from voxformer_edu.synth.materials import SurfacePoints, fbm, material_albedo, mix, value_noise
from voxformer_edu.synth.primitives import cast_rays, pinhole_rects, surface_at
from voxformer_edu.synth.scene import Scene

__all__ = ["sky_radiance", "render_frame", "render_left"]

# KITTI's sequences were driven in bright sunshine: sunlit walls near saturation, deep
# shadows, a sky that is white at the horizon and blue overhead.
_SUN_IRRADIANCE = np.array((3.0, 2.85, 2.6), np.float32)  # sun irradiance on a surface facing it
_SKY_IRRADIANCE = np.array((0.16, 0.19, 0.26), np.float32)  # sky light on an upward surface
_GROUND_BOUNCE = np.array((0.06, 0.055, 0.05), np.float32)  # light bounced off the ground
_HAZE_COLOR = np.array((1.25, 1.3, 1.38), np.float32)
_FAR_PLANE_DEPTH = 1000.0  # metres; the ground plane beyond the scene ends here
_FLAT_GROUND_IDS = (40, 44, 48, 49, 72)  # flat slabs: they cast no shadows worth a shadow map


# ----------------------------------------------------------------------------------------
# Light: sky, sun shadows, shading


def sky_radiance(directions, sun, look):
    """Sky radiance (K, 3) seen along unit directions (K, 3); below the horizon: ground."""
    dz = directions[:, 2]
    t = np.clip(dz, 0, 1)[:, None]
    w = 1 - (1 - t) ** 8
    color = np.array((1.5, 1.6, 1.75), np.float32) * (1 - w) + np.array((0.0, 0.22, 1.0), np.float32) * w
    up = dz > 0.02
    if np.any(up):  # clouds on a plane above the camera
        dz_up = np.maximum(dz[up], 0.02)
        cu, cv = directions[up, 0] / dz_up, directions[up, 1] / dz_up
        n = (value_noise(cu * 0.7, cv * 0.7, 201) * 0.6 + value_noise(cu * 2.1, cv * 2.1, 202) * 0.3
             + value_noise(cu * 6, cv * 6, 203) * 0.1)
        cover = np.clip((n - 0.75 + 0.35 * look["clouds"]) * 3.0, 0, 1) * np.clip((dz[up] - 0.02) * 8, 0, 1)
        cloud = np.array((1.55, 1.55, 1.58), np.float32) * (0.8 + 0.3 * n)[:, None]
        color[up] = mix(color[up], cloud, cover * 0.85)
    cos_sun = np.clip(directions @ sun.astype(np.float32), -1, 1)
    color = color + np.array((1.0, 0.9, 0.7), np.float32) * (
        0.5 * np.exp((cos_sun - 1) * 25) + 30 * np.exp((cos_sun - 1) * 4000))[:, None]  # glow and disc of the sun
    below = np.clip(-dz * 20, 0, 1)[:, None]
    return (color * (1 - below) + np.array((0.16, 0.155, 0.15), np.float32) * below).astype(np.float32)


def _environment(directions, sun, look):
    """What mirrors reflect along unit directions (K, 3): sky above a skyline of distant
    facades and the ground below the horizon."""
    color = sky_radiance(directions, sun, look)
    azimuth = np.arctan2(directions[:, 1], directions[:, 0])
    dz = directions[:, 2]
    skyline = (0.08 + 0.3 * value_noise(azimuth * 4.0, np.zeros_like(azimuth), 211)
               + 0.1 * value_noise(azimuth * 25.0, np.ones_like(azimuth), 212))
    facade = np.array((0.26, 0.25, 0.24), np.float32) * (0.5 + 0.9 * value_noise(azimuth * 12.0, dz * 6.0, 213))[:, None]
    w = np.clip((skyline - dz) * 40, 0, 1) * np.clip(dz * 40 + 1, 0, 1)
    return mix(color, facade, w)


class _ShadowMap:
    """Orthographic depth map along a light direction, in world-anchored tiles.

    A texel stores h, the largest height along the direction of any occluder
    (non-ground primitive) on the line through it; a point is lit when no occluder
    is higher on its line. Static tiles are cached on the scene; moving objects are
    added per frame. Along the sun it gives cast shadows; straight up it tells which
    ground is roofed over (under cars and crowns) and so dims the sky light there, a
    cheap ambient occlusion.

    Texel coordinates (a, b) run along `axis_a`, `axis_b`, two unit vectors orthogonal to
    the light direction, in units of `texel` metres.
    """

    TEXELS = 256  # texels per tile side

    def __init__(self, scene, frame, name, direction, texel, max_range):
        self.scene, self.name, self.texel, self.max_range = scene, name, texel, max_range
        light = np.asarray(direction, dtype=np.float64)
        axis_a = np.array((-light[1], light[0], 0.0)) if abs(light[2]) < 0.99 else np.array((1.0, 0.0, 0.0))
        axis_a /= np.linalg.norm(axis_a)
        self.light, self.axis_a, self.axis_b = light, axis_a, np.cross(light, axis_a)
        cache = scene.shadow_cache
        if "occluders" not in cache:
            cache["occluders"] = scene.static.take(~np.isin(scene.static.raw, _FLAT_GROUND_IDS))
        self.static = cache["occluders"]
        if (name, "bounds") not in cache:
            cache[(name, "bounds")] = self._texel_bounds(self.static)
        self.static_bounds = cache[(name, "bounds")]
        self.dynamic = scene.moving(frame)
        self.dynamic_bounds = self._texel_bounds(self.dynamic)
        self.tiles: dict[tuple[int, int], np.ndarray] = {}

    def _texel_bounds(self, primitives):
        """Texel-space bounds (a_min, a_max, b_min, b_max) of each primitive: (N, 4)."""
        if len(primitives) == 0:
            return np.zeros((0, 4))
        corners = primitives.corners()  # (N, 8, 3)
        a = (corners @ self.axis_a) / self.texel - 0.5
        b = (corners @ self.axis_b) / self.texel - 0.5
        return np.stack([a.min(1), a.max(1), b.min(1), b.max(1)], -1)  # (N, 4)

    def _render_tile(self, primitives, bounds, tile_a, tile_b, base):
        """Heights (N, N) of tile (tile_a, tile_b), at least `base` where given: rays cast
        against the light from 150 m above the ground."""
        N, texel, light = self.TEXELS, self.texel, self.light
        first_a, first_b = tile_a * N, tile_b * N
        centre_a, centre_b = (first_a + N / 2) * texel, (first_b + N / 2) * texel
        ref = centre_a * self.axis_a + centre_b * self.axis_b + (GROUND_Z - centre_b * self.axis_b[2]) / light[2] * light
        lift = 150.0
        h_ref = float(ref @ light) + lift
        offsets = ((np.arange(N) + 0.5 - N / 2) * texel).astype(np.float32)
        origin = tuple(
            (offsets[None, :] * self.axis_a[k] + offsets[:, None] * self.axis_b[k] + lift * light[k]).astype(np.float32)
            for k in range(3))
        dirs = tuple(np.float32(-light[k]) for k in range(3))
        col0 = np.clip(np.floor(bounds[:, 0]) - first_a, 0, N).astype(np.int64)
        col1 = np.clip(np.ceil(bounds[:, 1]) + 1 - first_a, 0, N).astype(np.int64)
        row0 = np.clip(np.floor(bounds[:, 2]) - first_b, 0, N).astype(np.int64)
        row1 = np.clip(np.ceil(bounds[:, 3]) + 1 - first_b, 0, N).astype(np.int64)
        keep = np.nonzero((col1 > col0) & (row1 > row0))[0]
        t_best = (h_ref - base).astype(np.float32) if base is not None else np.full((N, N), np.inf, np.float32)
        prim_id = np.full((N, N), -1, np.int32)
        rects = np.stack([keep, row0[keep], row1[keep], col0[keep], col1[keep]], 1)  # (M, 5)
        cast_rays(primitives, ref, rects, origin, dirs, t_best, prim_id, 0.0)
        return (h_ref - t_best).astype(np.float32)

    def tile(self, tile_a, tile_b):
        """Heights (N, N) of one tile: the cached static tile, with this frame's movers."""
        key = (tile_a, tile_b)
        if key in self.tiles:
            return self.tiles[key]
        cache = self.scene.shadow_cache
        if (self.name, tile_a, tile_b) not in cache:
            cache[(self.name, tile_a, tile_b)] = self._render_tile(self.static, self.static_bounds, tile_a, tile_b, None)
        heights = cache[(self.name, tile_a, tile_b)]
        N, bounds = self.TEXELS, self.dynamic_bounds
        touches = ((bounds[:, 1] >= tile_a * N) & (bounds[:, 0] < (tile_a + 1) * N) & (bounds[:, 3] >= tile_b * N)
                   & (bounds[:, 2] < (tile_b + 1) * N))
        if np.any(touches):
            heights = self._render_tile(self.dynamic, np.where(touches[:, None], bounds, np.array((1e12, -1e12, 1e12, -1e12))),
                                        tile_a, tile_b, heights)
        self.tiles[key] = heights
        return heights

    def visibility(self, points, normals, cos_incidence):
        """Fraction (K,) in [0, 1] of the light reaching points (K, 3) with normals (K, 3)
        at cosines of incidence (K,) (percentage-closer filtering of the 4 nearest texels)."""
        if len(points) == 0:
            return np.zeros(0, np.float32)
        lifted = points + normals * 0.05
        fa, fb = (lifted @ self.axis_a) / self.texel - 0.5, (lifted @ self.axis_b) / self.texel - 0.5
        ia, ib = np.floor(fa).astype(np.int64), np.floor(fb).astype(np.int64)
        wa, wb = (fa - ia).astype(np.float32), (fb - ib).astype(np.float32)
        h = (lifted @ self.light).astype(np.float32)
        tan = np.sqrt(np.maximum(1 - cos_incidence * cos_incidence, 0)) / np.maximum(cos_incidence, 1e-3)
        h = h + np.float32(0.04) + self.texel * 0.7 * np.clip(tan, 0, 4)  # slope-scaled bias
        N = self.TEXELS
        # paste the tiles the texels and their neighbours fall into into one mosaic
        tile_a0, tile_b0 = int(ia.min()) // N, int(ib.min()) // N
        n_a, n_b = (int(ia.max()) + 1) // N - tile_a0 + 1, (int(ib.max()) + 1) // N - tile_b0 + 1
        need = np.zeros(n_a * n_b, dtype=np.int64)
        for step_a in (0, 1):
            for step_b in (0, 1):
                need += np.bincount(((ia + step_a) // N - tile_a0) * n_b + (ib + step_b) // N - tile_b0, minlength=n_a * n_b)
        mosaic = np.full((n_b * N, n_a * N), -np.inf, dtype=np.float32)
        for k in np.nonzero(need)[0].tolist():
            a, b = divmod(k, n_b)
            mosaic[b * N:(b + 1) * N, a * N:(a + 1) * N] = self.tile(a + tile_a0, b + tile_b0)
        ja, jb = ia - tile_a0 * N, ib - tile_b0 * N
        return ((mosaic[jb, ja] <= h) * ((1 - wa) * (1 - wb)) + (mosaic[jb, ja + 1] <= h) * (wa * (1 - wb))
                + (mosaic[jb + 1, ja] <= h) * ((1 - wa) * wb) + (mosaic[jb + 1, ja + 1] <= h) * (wa * wb))


def _shade(primitives, index, world, normal, local, face, view, distance, footprint, sun, look, shadow_maps):
    """Outgoing radiance (K, 3) of K surface points hit on primitives `index` (see
    `SurfacePoints` for the inputs); `shadow_maps` is the pair of `_ShadowMap` (sun, sky)."""
    count = len(index)
    albedo = np.empty((count, 3), np.float32)
    mirror = np.empty(count, np.float32)
    gloss = np.empty(count, np.float32)
    # 1. albedo, mirror weight and gloss, one material at a time
    materials = primitives.material[index]
    order = np.argsort(materials, kind="stable")
    starts = np.searchsorted(materials[order], np.arange(materials.max() + 2)) if count else []
    yaw = primitives.yaw[index]
    cos_yaw, sin_yaw = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    local_normal = np.stack([cos_yaw * normal[:, 0] + sin_yaw * normal[:, 1], -sin_yaw * normal[:, 0] + cos_yaw * normal[:, 1],
                             normal[:, 2]], -1)  # (K, 3)
    for material in range(len(starts) - 1):
        members = order[starts[material]:starts[material + 1]]
        if len(members) == 0:
            continue
        prim = index[members]
        surface = SurfacePoints(
            world=world[members], local=local[members], face=face[members], local_normal=local_normal[members],
            color=primitives.color[prim], params=primitives.params[prim], half=primitives.half[prim].astype(np.float32),
            seed=primitives.seed[prim], footprint=footprint[members],
        )
        albedo[members], mirror[members], gloss[members] = material_albedo(material, surface)
    # 2. sun light where the shadow map sees the point, sky light dimmed under roofs
    sun_map, sky_map = shadow_maps
    sun32 = sun.astype(np.float32)
    cos_sun = normal @ sun32
    lit = np.zeros(count, np.float32)
    near_lit = np.nonzero((cos_sun > 0) & (distance < sun_map.max_range))[0]
    lit[near_lit] = sun_map.visibility(world[near_lit], normal[near_lit], cos_sun[near_lit])
    far_lit = np.nonzero((cos_sun > 0) & (distance >= sun_map.max_range))[0]
    lit[far_lit] = 1.0
    nz = normal[:, 2:3]
    height_on_object = (local[:, 2] + primitives.half[index, 2].astype(np.float32))
    occlusion = np.where(np.abs(normal[:, 2]) < 0.5, 0.55 + 0.45 * np.clip(height_on_object / 1.2, 0, 1),
                         1.0).astype(np.float32)  # walls darken towards their foot
    up = np.nonzero((normal[:, 2] > 0.5) & (distance < sky_map.max_range))[0]
    occlusion[up] *= 0.3 + 0.7 * sky_map.visibility(world[up], normal[up], normal[up, 2])
    ambient = (_SKY_IRRADIANCE * (0.5 + 0.5 * nz) + _GROUND_BOUNCE * (0.5 - 0.5 * nz)) * occlusion[:, None]
    direct = _SUN_IRRADIANCE * (np.maximum(cos_sun, 0) * lit)[:, None]
    radiance = albedo * (ambient + direct)
    # 3. mirrored environment (Fresnel-weighted) and the sun's highlight
    cos_view = np.clip(-(view * normal).sum(1), 0, 1)
    reflected = view + 2 * cos_view[:, None] * normal
    fresnel = 0.12 + 0.88 * (1 - cos_view) ** 5
    environment = _environment(reflected, sun, look)
    radiance += (mirror * fresnel)[:, None] * environment
    halfway = sun32 - view
    halfway /= np.linalg.norm(halfway, axis=1, keepdims=True) + 1e-6
    specular = np.maximum((halfway * normal).sum(1), 0) ** 80
    radiance += (gloss * specular * lit * 6.0)[:, None] * _SUN_IRRADIANCE
    return radiance


# ----------------------------------------------------------------------------------------
# Cameras and the sensor


def _camera_rays(scene, frame, key, size):
    """World position and rays of camera `key` ("P2"/"P3") at `frame`.

    Returns:
        eye: float64 (3,) camera centre (world); rotation: float64 (3, 3) camera-to-world
        rotation; K: (3, 3) intrinsics; dirs: 3-tuple of float32 (H, W) world directions
        K^-1 [u, v, 1] rotated (their camera-z component is 1, so a hit distance along them
        is the depth).
    """
    calib = kitti.sequence_00_calibration()
    K, t = split_projection(calib[key])
    world_from_cam0 = scene.lidar_poses[frame] @ np.linalg.inv(calib["Tr"])
    rotation = world_from_cam0[:3, :3]
    eye = world_from_cam0[:3, :3] @ (-t) + world_from_cam0[:3, 3]
    W, H = size
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0])[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None]
    dirs = tuple((rotation[k, 0] * xn + rotation[k, 1] * yn + rotation[k, 2]).astype(np.float32) for k in range(3))
    return eye, rotation, K, dirs


def _render_camera(scene, primitives, frame, key, cfg, shadow_maps):
    """Linear radiance (H, W, 3) and depth (H, W) of one camera."""
    W, H = cfg.image_size
    # 1. cast every pixel's ray against the primitives in reach and the ground plane beyond
    eye, rotation, K, dirs = _camera_rays(scene, frame, key, cfg.image_size)
    nearest = np.linalg.norm(primitives.center - eye, axis=1) - np.linalg.norm(primitives.half, axis=1)
    candidates = np.nonzero(nearest < cfg.render_distance)[0]
    rects = pinhole_rects(primitives, candidates, eye, rotation, K, cfg.image_size)
    plane_z = GROUND_Z - 0.02 - eye[2]
    with np.errstate(divide="ignore"):
        t_plane = np.where(dirs[2] < 0, plane_z / dirs[2], np.inf).astype(np.float32)
    t_plane[t_plane > _FAR_PLANE_DEPTH] = np.inf  # a fraction of a degree below the horizon: sky
    t_best = t_plane.copy()
    prim_id = np.where(np.isfinite(t_plane), -2, -1).astype(np.int32)  # -2 ground plane, -1 sky
    cast_rays(primitives, eye, rects, (0.0, 0.0, 0.0), dirs, t_best, prim_id, 0.05)

    flat_id, flat_t = prim_id.reshape(-1), t_best.reshape(-1)  # (H*W,)
    rays = np.stack([component.reshape(-1) for component in dirs], -1)  # (H*W, 3)
    ray_length = np.linalg.norm(rays, axis=1)
    view = rays / ray_length[:, None]
    radiance = np.empty((H * W, 3), np.float32)
    # 2. sky
    sky = np.nonzero(flat_id == -1)[0]
    radiance[sky] = sky_radiance(view[sky], scene.sun, scene.look)

    # 3. primitives
    hit = np.nonzero(flat_id >= 0)[0]
    index, t = flat_id[hit], flat_t[hit]
    rel = rays[hit] * t[:, None]
    local, face, normal = surface_at(primitives, eye, index, t, (0.0, 0.0, 0.0), tuple(rays[hit, k] for k in range(3)))
    world = eye + rel.astype(np.float64)
    distance = t * ray_length[hit]
    cos_view = np.clip(np.abs((view[hit] * normal).sum(1)), 0.25, 1)
    footprint = (distance / K[0, 0] / cos_view).astype(np.float32)
    radiance[hit] = _shade(primitives, index, world, normal, local, face, view[hit], distance, footprint, scene.sun,
                           scene.look, shadow_maps)

    # 4. the grass plane beyond the scene, then haze over everything that is not sky
    ground = np.nonzero(flat_id == -2)[0]
    if len(ground):
        ground_world = eye + rays[ground].astype(np.float64) * flat_t[ground, None]
        ground_distance = flat_t[ground] * ray_length[ground]
        ground_footprint = (ground_distance / K[0, 0] / np.clip(np.abs(view[ground, 2]), 0.25, 1)).astype(np.float32)
        grain = fbm(ground_world[:, 0], ground_world[:, 1], ground_footprint, 301,
                    ((0.05, 0.4), (0.3, 0.3), (2.0, 0.3), (10.0, 0.3)))
        ground_albedo = np.array((0.2, 0.24, 0.13), np.float32) * (1 + grain)[:, None]
        radiance[ground] = ground_albedo * (_SKY_IRRADIANCE + _SUN_IRRADIANCE * np.float32(max(scene.sun[2], 0)))
        distance = np.concatenate([distance, ground_distance])
        hit = np.concatenate([hit, ground])
    haze = 1 - np.exp(-distance / (1800.0 / scene.look["haze"]))
    radiance[hit] = mix(radiance[hit], _HAZE_COLOR, haze.astype(np.float32))
    depth = np.where(flat_id != -1, flat_t, 0).astype(np.float32).reshape(H, W)  # (H, W)
    return radiance.reshape(H, W, 3), depth  # (H, W, 3)


def _blur(image, sigma):
    """Separable Gaussian blur of an (H, W, C) image, edges extended (numpy only)."""
    if sigma <= 0:
        return image
    radius = max(1, int(math.ceil(2.5 * sigma)))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    kernel = (kernel / kernel.sum()).astype(np.float32)
    H, W = image.shape[:2]
    padded = np.pad(image, ((0, 0), (radius, radius), (0, 0)), mode="edge")
    out = sum(kernel[i] * padded[:, i:i + W] for i in range(2 * radius + 1))
    padded = np.pad(out, ((radius, radius), (0, 0), (0, 0)), mode="edge")
    return sum(kernel[i] * padded[i:i + H] for i in range(2 * radius + 1))


def _sensor(radiance, gain, exposure, rng, cfg):
    """Linear radiance (H, W, 3) -> uint8 RGB: gain, tone curve and gamma, vignetting,
    signal-dependent sensor noise, then a Gaussian blur that stands for the lens and the
    camera's demosaicing (which also correlates the noise of neighbouring pixels)."""
    H, W = radiance.shape[:2]
    exposed = 1 - np.exp(-1.25 * radiance * np.float32(gain * exposure))
    u = np.arange(W, dtype=np.float32) / (W - 1) - 0.5
    v = np.arange(H, dtype=np.float32) / (H - 1) - 0.5
    vignette = 1 - 0.25 * (u[None, :] ** 2 + (v[:, None] * 0.6) ** 2)
    levels = 255.0 * np.power(np.clip(exposed * vignette[..., None], 0, 1), 1 / 2.2)  # 8-bit grey levels, not rounded
    sigma = cfg.noise_sigma * np.sqrt(0.35 + 0.65 * levels.mean(-1, keepdims=True) / 128.0)
    noise = rng.standard_normal((H, W, 1), dtype=np.float32) + 0.25 * rng.standard_normal((H, W, 3), dtype=np.float32)
    levels = _blur(levels + sigma * noise, cfg.blur_sigma)
    return np.clip(np.rint(levels), 0, 255).astype(np.uint8)


def render_frame(scene: Scene, frame: int, config: SynthConfig | None = None):
    """Render the stereo pair and the true depth of one frame.

    Args:
        scene: `Scene` from `make_scene`.
        frame: int in 0..scene.n_frames-1 giving the frame index.
        config: `SynthConfig` (image size, noise, blur, shadow and drawing ranges).

    Returns:
        left: uint8 array of shape (H, W, 3) giving camera 2's RGB image (image_2).
        right: uint8 array of shape (H, W, 3) giving camera 3's RGB image (image_3).
        depth: float32 array of shape (H, W) giving the true depth along camera 2's optical
            axis in metres (the third coordinate of P2 [X; 1]), 0 where only sky is seen.
    """
    return _render(scene, frame, config or SynthConfig(), right=True)


def render_left(scene: Scene, frame: int, config: SynthConfig | None = None):
    """Camera 2's image of one frame alone, the same bytes as `render_frame`'s `left` in about
    half the time: the earlier frames that VoxFormer-T reads need nothing else.

    Returns:
        uint8 array of shape (H, W, 3) giving camera 2's RGB image (image_2).
    """
    return _render(scene, frame, config or SynthConfig(), right=False)[0]


def _render(scene: Scene, frame: int, cfg: SynthConfig, right: bool):
    """`render_frame`'s (left, right, depth); without `right`, right is None."""
    if not 0 <= frame < len(scene.lidar_poses):
        raise ValueError(f"render_frame: frame {frame} outside 0..{len(scene.lidar_poses) - 1}")
    primitives = scene.primitives(frame)
    shadow_maps = (_ShadowMap(scene, frame, "sun", scene.sun, cfg.shadow_texel, cfg.shadow_range),
                   _ShadowMap(scene, frame, "sky", (0.0, 0.0, 1.0), 0.25, cfg.shadow_range))
    left_radiance, depth = _render_camera(scene, primitives, frame, "P2", cfg, shadow_maps)
    rng_left, rng_right = (np.random.default_rng(s) for s in
                           np.random.SeedSequence([scene.seed, scene.sequence_id, 1, frame]).spawn(2))
    left = _sensor(left_radiance, 1.0, scene.look["exposure"], rng_left, cfg)
    if not right:
        return left, None, depth
    right_radiance, _ = _render_camera(scene, primitives, frame, "P3", cfg, shadow_maps)
    jitter = 1 + 0.005 * np.sin(0.7 * frame + scene.sequence_id)
    right = _sensor(right_radiance, scene.gain * jitter, scene.look["exposure"], rng_right, cfg)
    return left, right, depth
