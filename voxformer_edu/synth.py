"""A synthetic street-scene generator in SemanticKITTI's on-disk layout (paper §4.1).

VoxFormer is trained and evaluated on SemanticKITTI (§4.1): stereo images from KITTI
odometry, camera poses, and per-frame semantic scene completion targets on a
256 x 256 x 32 grid of 0.2 m voxels in front of the car. We cannot ship that data, so this
module builds driving sequences that look like it and writes them in exactly its layout::

    OUT/sequences/XX/calib.txt, poses.txt, times.txt
    OUT/sequences/XX/image_2/NNNNNN.png, image_3/NNNNNN.png         (every frame)
    OUT/sequences/XX/voxels/NNNNNN.bin .label .invalid .occluded    (every 5th frame)
    OUT/sequences/XX/depth_true/NNNNNN.npy                          (every 5th frame)

The world
    A scene is a list of analytic primitives: oriented boxes (yaw about z), vertical
    cylinders and ellipsoids (yaw about z), each with a raw SemanticKITTI id and a
    material. The road follows a centreline of straight pieces and gentle arcs, with
    lane markings, parking strips, sidewalks on a raised kerb, crossings, buildings,
    fences, hedges, trees, poles, signs, parked and moving vehicles, people and riders.
    The world frame is the LiDAR frame of frame 0 (x forward, y left, z up, metres); the
    ground is a solid slab whose top (the road) lies `LIDAR_HEIGHT` = 1.73 m below the
    LiDAR, KITTI's velodyne height.

Images (`render_frame`)
    Every pixel of the left (P2) and right (P3) camera is a ray cast against the
    primitives (each primitive only tests the rays of its projected bounding rectangle).
    Surfaces carry procedural textures anchored to the world or to the object, so both
    cameras see the same texture and a stereo matcher finds true disparities. Shading is
    Lambert plus sky light with a sun, sun shadows from an orthographic shadow map, glass
    that mirrors the sky, a sky gradient with clouds and haze. The camera adds blur, a
    gain difference between left and right, and per-camera noise. The true depth is the
    third homogeneous coordinate of P2 [X; 1] (depth along camera 2's optical axis),
    exactly what `geometry.project_to_image` returns, 0 where the ray sees only sky.

Ground truth (`ground_truth`)
    `.label`: a voxel takes the raw id of the primitives that overlap it (exact overlap
    tests for boxes and cylinders, a distance estimate for ellipsoids), so thin things
    (poles, sign plates, fence boards, bicycle frames) still occupy voxels. A voxel
    shared by several primitives takes the class that ranks first in `LABEL_PRIORITY`
    (thin and rare things before the larger things they stand on or lean against).
    A simulated 64-beam LiDAR (HDL-64E-like) sweeps from the current pose and from
    `SynthConfig.future_sweeps` later poses (SemanticKITTI aggregates future scans).
    A voxel is observed by a sweep when its nearest beam passes within half a voxel
    diagonal (0.17 m) of its centre no farther than the beam's return, or when it holds
    a return.
    `.invalid` marks voxels no sweep observes, `.occluded` those the current sweep does
    not observe (so `.occluded` contains `.invalid`), `.bin` the voxels of the current
    sweep's returns. Moving objects are frozen at the current frame for all sweeps.

Determinism
    Every part of a sequence's world (street, ego speed, road, each block side, each
    lane of traffic, ...) draws from its own ``np.random.SeedSequence([seed,
    sequence_id, part, ...])`` and objects are placed one after another along the road,
    so a longer sequence with the same seed starts with exactly the frames of a shorter
    one. Sensor noise comes from ``SeedSequence([seed, sequence_id, 1, frame])`` (images)
    and ``[seed, sequence_id, 2, frame]`` (LiDAR). Only numpy elementwise arithmetic is
    used (no threaded reductions), so the same seed writes the same bytes.

Speed
    On two CPU cores: about 1.2 s for a stereo pair and its depth and about 2.2 s for the
    ground truth of a labelled frame (64 x 2048 LiDAR, 16 sweeps), so about 1.6 s per
    frame over a sequence before the files are written. `SynthConfig.tiny()` trades
    LiDAR resolution for speed in tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from voxformer_edu import kitti
from voxformer_edu.depth import stereo_depth
from voxformer_edu.geometry import split_projection, voxelize

IMAGE_SIZE = (1241, 376)  # (W, H) pixels of a raw KITTI colour image
LIDAR_HEIGHT = 1.73  # metres from the road surface up to the LiDAR (KITTI's velodyne)
GROUND_Z = -LIDAR_HEIGHT  # world z of the road surface
FRAME_DT = 0.1  # seconds between frames (10 Hz)


# ----------------------------------------------------------------------------------------
# Configuration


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


# ----------------------------------------------------------------------------------------
# Primitives (structure of arrays)

BOX, CYLINDER, ELLIPSOID = 0, 1, 2  # primitive kinds

# Materials: how a surface looks. Plain integers; `_albedo` branches on them.
(
    ASPHALT, PARKING, PAVING, GRASS, GRAVEL, BRICK, PLASTER, CONCRETE, CAR_PAINT, CAR_CABIN,
    TIRE, BARK, FOLIAGE, METAL, SIGN, FENCE_WOOD, FENCE_METAL, CLOTH, SKIN, BUS, TRUCK_BOX,
) = range(21)
N_PARAMS = 6  # material parameters per primitive (meaning depends on the material)

# Voxel class priority, first wins: thin and rare things before what they stand on.
LABEL_PRIORITY = (81, 80, 30, 31, 32, 11, 15, 10, 18, 20, 70, 71, 51, 50, 48, 44, 40, 49, 72)
_GROUND_IDS = (40, 44, 48, 49, 72)  # flat slabs: they cast no shadows worth a shadow map


@dataclass
class Primitives:
    """A set of N primitives, one row each.

    kind: int8 (N,) BOX, CYLINDER or ELLIPSOID.
    center: float64 (N, 3) centre in metres. half: float64 (N, 3) half extents (box),
    (r, r, half height) (cylinder) or radii (ellipsoid), metres, in the primitive's axes.
    yaw: float64 (N,) rotation about z (radians) of the primitive's axes.
    raw: uint16 (N,) raw SemanticKITTI id. material: int16 (N,). color: float32 (N, 3)
    base albedo in 0..1. params: float32 (N, N_PARAMS) material parameters.
    seed: float32 (N,) texture offset in metres. owner: int32 (N,) index of the moving
    object a primitive belongs to, -1 for static primitives.
    """

    kind: np.ndarray
    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    raw: np.ndarray
    material: np.ndarray
    color: np.ndarray
    params: np.ndarray
    seed: np.ndarray
    owner: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    @staticmethod
    def single(kind: int, center, half, yaw: float, raw: int, material: int = CONCRETE, color=(0.5, 0.5, 0.5)) -> "Primitives":
        """One primitive: kind BOX/CYLINDER/ELLIPSOID, centre (3,) and half extents (3,) in
        metres (a cylinder's half is (r, r, half height)), yaw in radians, raw id,
        material (default CONCRETE) and albedo colour (3,) in 0..1."""
        if raw not in kitti.LEARNING_MAP:
            raise ValueError(f"Primitives.single: raw id {raw} is not a SemanticKITTI id")
        if kind not in (BOX, CYLINDER, ELLIPSOID):
            raise ValueError(f"Primitives.single: kind must be BOX, CYLINDER or ELLIPSOID, got {kind}")
        if np.shape(center) != (3,) or np.shape(half) != (3,) or not (np.asarray(half) > 0).all():
            raise ValueError(f"Primitives.single: center and half must have 3 values, half > 0; got {center}, {half}")
        b = _Builder(np.random.default_rng(0))
        b.add(kind, tuple(center), tuple(half), float(yaw), raw, material, tuple(color))
        return b.build()

    def take(self, idx) -> "Primitives":
        """The primitives at integer or boolean index `idx`."""
        return Primitives(*(getattr(self, f)[idx] for f in _PRIM_FIELDS))

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        return Primitives(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PRIM_FIELDS))

    def corners(self) -> np.ndarray:
        """Corners of each primitive's bounding box: float64 (N, 8, 3), metres."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        local = signs[None] * self.half[:, None, :]  # (N, 8, 3)
        c, s = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = c * local[..., 0] - s * local[..., 1] + self.center[:, None, 0]
        y = s * local[..., 0] + c * local[..., 1] + self.center[:, None, 1]
        z = local[..., 2] + self.center[:, None, 2]
        return np.stack([x, y, z], -1)  # (N, 8, 3)


_PRIM_FIELDS = ("kind", "center", "half", "yaw", "raw", "material", "color", "params", "seed", "owner")


class _Builder:
    """Collects primitives row by row, then freezes them into `Primitives`."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []

    def add(self, kind, center, half, yaw, raw, material, color, params=(), owner=-1):
        p = np.zeros(N_PARAMS, dtype=np.float32)
        p[: len(params)] = params
        self.rows.append((kind, center, half, yaw, raw, material, color, p, self.rng.uniform(0, 100), owner))

    def box(self, center, half, yaw, raw, material, color, params=(), owner=-1):
        self.add(BOX, center, half, yaw, raw, material, color, params, owner)

    def cylinder(self, center, radius, half_height, raw, material, color, params=(), owner=-1):
        self.add(CYLINDER, center, (radius, radius, half_height), 0.0, raw, material, color, params, owner)

    def ellipsoid(self, center, radii, yaw, raw, material, color, params=(), owner=-1):
        self.add(ELLIPSOID, center, radii, yaw, raw, material, color, params, owner)

    def build(self) -> Primitives:
        if not self.rows:
            return _empty_primitives()
        cols = list(zip(*self.rows))
        return Primitives(
            kind=np.array(cols[0], dtype=np.int8),
            center=np.array(cols[1], dtype=np.float64).reshape(-1, 3),  # (N, 3)
            half=np.array(cols[2], dtype=np.float64).reshape(-1, 3),  # (N, 3)
            yaw=np.array(cols[3], dtype=np.float64),
            raw=np.array(cols[4], dtype=np.uint16),
            material=np.array(cols[5], dtype=np.int16),
            color=np.array(cols[6], dtype=np.float32).reshape(-1, 3),  # (N, 3)
            params=np.array(cols[7], dtype=np.float32).reshape(-1, N_PARAMS),  # (N, N_PARAMS)
            seed=np.array(cols[8], dtype=np.float32),
            owner=np.array(cols[9], dtype=np.int32),
        )


def _empty_primitives() -> Primitives:
    return Primitives(
        np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint16),
        np.zeros(0, np.int16), np.zeros((0, 3), np.float32), np.zeros((0, N_PARAMS), np.float32),
        np.zeros(0, np.float32), np.zeros(0, np.int32),
    )


# ----------------------------------------------------------------------------------------
# Ray casting. Rays are given by components that are either scalars (shared by all rays)
# or float32 arrays (one value per ray), in coordinates relative to a reference point so
# that float32 keeps millimetre precision far from the world origin.

_BOX_EDGES = np.array(
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
)


def _slice(a, sl):
    return a[sl] if isinstance(a, np.ndarray) else a


def _to_local(o, d, c, yaw):
    """Ray origin/direction components into a primitive's axes (centre c, yaw)."""
    co, si = math.cos(yaw), math.sin(yaw)
    px, py, pz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    lo = (co * px + si * py, -si * px + co * py, pz)
    ld = (co * d[0] + si * d[1], -si * d[0] + co * d[1], d[2])
    return lo, ld


def _hit_box(lo, ld, h, eps):
    """Entry distance of rays into an axis-aligned box of half extents h (inf: miss)."""
    t_near = t_far = None
    for a in range(3):
        inv = 1.0 / ld[a]
        t1 = (-h[a] - lo[a]) * inv
        t2 = (h[a] - lo[a]) * inv
        lo_t, hi_t = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = lo_t if t_near is None else np.maximum(t_near, lo_t)
        t_far = hi_t if t_far is None else np.minimum(t_far, hi_t)
    return np.where((t_near <= t_far) & (t_near > eps), t_near, np.inf)


def _hit_cylinder(lo, ld, h, eps):
    """Entry distance into a vertical cylinder of radius h[0] and half height h[2]."""
    r, hz = h[0], h[2]
    a = ld[0] * ld[0] + ld[1] * ld[1]
    b = lo[0] * ld[0] + lo[1] * ld[1]
    c = lo[0] * lo[0] + lo[1] * lo[1] - r * r
    disc = b * b - a * c
    t_side = (-b - np.sqrt(np.maximum(disc, 0))) / a
    z_side = lo[2] + t_side * ld[2]
    t = np.where((disc >= 0) & (np.abs(z_side) <= hz) & (t_side > eps), t_side, np.inf)
    t_cap = np.where(ld[2] < 0, (hz - lo[2]) / ld[2], (-hz - lo[2]) / ld[2])
    xc, yc = lo[0] + t_cap * ld[0], lo[1] + t_cap * ld[1]
    cap_ok = (xc * xc + yc * yc <= r * r) & (t_cap > eps)
    return np.minimum(t, np.where(cap_ok, t_cap, np.inf))


def _hit_ellipsoid(lo, ld, h, eps):
    """Entry distance into an ellipsoid of radii h centred at the local origin."""
    s = [lo[a] / h[a] for a in range(3)]
    e = [ld[a] / h[a] for a in range(3)]
    a = e[0] * e[0] + e[1] * e[1] + e[2] * e[2]
    b = s[0] * e[0] + s[1] * e[1] + s[2] * e[2]
    c = s[0] * s[0] + s[1] * s[1] + s[2] * s[2] - 1.0
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where((disc >= 0) & (t > eps), t, np.inf)


_HIT = (_hit_box, _hit_cylinder, _hit_ellipsoid)


def _cast(prims, ref, rects, origin, dirs, t_best, pid, eps):
    """Z-buffer ray casting: nearest hit of every ray over the primitives of `rects`.

    Args:
        prims: `Primitives` in world coordinates.
        ref: float64 (3,) reference point; origins are given relative to it.
        rects: int array (M, 5) of rows (primitive index, row0, row1, col0, col1): that
            primitive is tested against the rays [row0:row1, col0:col1].
        origin, dirs: 3-tuples of scalars or float32 (H, W) arrays (relative origin,
            direction; the hit distance t is in units of the direction's length).
        t_best: float32 (H, W) distances so far (updated in place), pid: int32 (H, W)
            index of the primitive hit so far (updated in place).
        eps: smallest accepted t.
    """
    centers = (prims.center - ref).tolist()
    halves, yaws, kinds = prims.half.tolist(), prims.yaw.tolist(), prims.kind.tolist()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for p, r0, r1, c0, c1 in rects.tolist():
            sl = (slice(r0, r1), slice(c0, c1))
            o = [_slice(a, sl) for a in origin]
            d = [_slice(a, sl) for a in dirs]
            lo, ld = _to_local(o, d, centers[p], yaws[p])
            t = _HIT[kinds[p]](lo, ld, halves[p], eps)
            tb, pb = t_best[sl], pid[sl]
            if np.ndim(t) < 2:
                t = np.broadcast_to(t, tb.shape)
            better = t < tb
            np.copyto(tb, t, where=better)
            np.copyto(pb, p, where=better)


def _surface(prims, ref, p, t, origin, dirs):
    """Local hit point, face and world normal of rays that hit primitives `p` at `t`.

    Args:
        p: int (K,) primitive index per ray; t: float32 (K,) hit distance.
        origin, dirs: 3-tuples of scalars or float32 (K,) arrays, relative to `ref`.

    Returns:
        local: float32 (K, 3) hit point in the primitive's axes (metres from its centre);
        face: int8 (K,) 0..5 box faces +x, -x, +y, -y, +z, -z (cylinder caps 4/5, side
        6; ellipsoid 7); normal: float32 (K, 3) unit world normal.
    """
    c = (prims.center[p] - ref).astype(np.float32)
    yaw = prims.yaw[p]
    co, si = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    hx, hy, hz = (prims.half[p, a].astype(np.float32) for a in range(3))
    px, py, pz = (origin[a] + t * dirs[a] - c[:, a] for a in range(3))
    lx, ly, lz = co * px + si * py, -si * px + co * py, pz
    kind = prims.kind[p]
    nx, ny, nz = np.zeros_like(lx), np.zeros_like(lx), np.zeros_like(lx)
    face = np.full(len(p), 7, dtype=np.int8)

    q = np.stack([np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz], -1)  # (K, 3)
    axis = np.argmax(q, -1)
    box = kind == BOX
    for a, (l, n) in enumerate(((lx, nx), (ly, ny), (lz, nz))):
        on = box & (axis == a)
        n[on] = np.where(l[on] >= 0, 1.0, -1.0)
        face[on] = 2 * a + (l[on] < 0)

    cyl = kind == CYLINDER
    rxy = np.sqrt(lx * lx + ly * ly)
    side = cyl & (rxy / hx >= np.abs(lz) / hz)
    cap = cyl & ~side
    nx[side], ny[side] = lx[side] / rxy[side], ly[side] / rxy[side]
    face[side] = 6
    nz[cap] = np.where(lz[cap] >= 0, 1.0, -1.0)
    face[cap] = np.where(lz[cap] >= 0, 4, 5)

    ell = kind == ELLIPSOID
    nx[ell], ny[ell], nz[ell] = lx[ell] / hx[ell] ** 2, ly[ell] / hy[ell] ** 2, lz[ell] / hz[ell] ** 2
    norm = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    normal = np.stack([co * nx - si * ny, si * nx + co * ny, nz], -1)  # (K, 3)
    return np.stack([lx, ly, lz], -1), face, normal  # (K, 3)


def _pinhole_rects(prims, cand, eye, rot, K, size, near=0.05):
    """Pixel rectangles covered by the bounding boxes of primitives `cand`.

    Args:
        eye: float64 (3,) camera centre (world); rot: float64 (3, 3) camera-to-world
            rotation (columns: camera x right, y down, z forward in world axes).
        K: (3, 3) intrinsics; size: (W, H).

    Returns:
        int array (M, 5) of (primitive, row0, row1, col0, col1), empty rectangles dropped.
    """
    W, H = size
    if len(cand) == 0:
        return np.zeros((0, 5), dtype=np.int64)
    rel = prims.corners()[cand] - eye  # (N, 8, 3)
    cam = rel[..., 0:1] * rot[0] + rel[..., 1:2] * rot[1] + rel[..., 2:3] * rot[2]  # (N, 8, 3)
    a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]  # (N, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = (near - za) / (zb - za)
    crossing = (za > near) != (zb > near)
    clip = a + np.where(crossing, f, 0.0)[..., None] * (b - a)  # (N, 12, 3)
    pts = np.concatenate([cam, clip], 1)  # (N, 20, 3)
    ok = np.concatenate([cam[..., 2] > near, crossing], 1)  # (N, 20)
    z = np.where(ok, np.maximum(pts[..., 2], near), 1.0)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    big = 1e9
    umin = np.where(ok, u, big).min(1)
    umax = np.where(ok, u, -big).max(1)
    vmin = np.where(ok, v, big).min(1)
    vmax = np.where(ok, v, -big).max(1)
    c0 = np.clip(np.floor(umin), 0, W).astype(np.int64)
    c1 = np.clip(np.ceil(umax) + 1, 0, W).astype(np.int64)
    r0 = np.clip(np.floor(vmin), 0, H).astype(np.int64)
    r1 = np.clip(np.ceil(vmax) + 1, 0, H).astype(np.int64)
    keep = ok.any(1) & (c1 > c0) & (r1 > r0)
    return np.stack([np.asarray(cand)[keep], r0[keep], r1[keep], c0[keep], c1[keep]], 1)  # (M, 5)


# ----------------------------------------------------------------------------------------
# The road: a centreline of straight pieces and gentle arcs


class _Road:
    """Centreline of the main road, sampled every `ds` metres of arc length s.

    `at(s, d)` gives the world (x, y) of the point d metres to the left of the centreline
    at arc length s, and the road heading there (radians, 0 = world +x).
    """

    def __init__(self, rng: np.random.Generator, s_min: float, s_max: float, y0: float, ds: float = 0.25):
        s = np.arange(s_min, s_max + ds, ds)
        kappa = np.zeros_like(s)
        straights = []  # (start, end) of straight pieces, where crossings may go
        pos = s_min
        first = True
        while pos < s_max:
            length = rng.uniform(60, 140) if not first else rng.uniform(70, 150) - s_min
            straights.append((pos, pos + length))
            pos += length
            first = False
            angle = math.radians(rng.uniform(6, 25)) * rng.choice((-1, 1))
            radius = rng.uniform(150, 400)
            arc = abs(angle) * radius
            kappa[(s >= pos) & (s < pos + arc)] = math.copysign(1.0 / radius, angle)
            pos += arc
        width = int(round(12.0 / ds))  # 12 m running mean: curvature ramps in like a clothoid
        kernel = np.ones(width) / width
        kappa = np.convolve(np.pad(kappa, (width // 2, width - width // 2 - 1), mode="edge"), kernel, "valid")
        i0 = int(np.argmin(np.abs(s)))
        heading = np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
        heading -= heading[i0]
        dx, dy = np.cos(heading) * ds, np.sin(heading) * ds
        x = np.concatenate([[0.0], np.cumsum(dx[:-1])])
        y = np.concatenate([[0.0], np.cumsum(dy[:-1])])
        self.s, self.x, self.y, self.heading = s, x - x[i0] + 0.0, y - y[i0] + y0, heading
        self.straights = straights

    def at(self, s, d=0.0):
        """World (x, y) and heading of the point at arc length s, d metres left of the centre."""
        s = np.asarray(s, dtype=np.float64)
        h = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.x) - np.sin(h) * d
        y = np.interp(s, self.s, self.y) + np.cos(h) * d
        return x, y, h


class _Pose:
    """A placement on the ground: world position of a local origin and a yaw."""

    def __init__(self, x, y, z, yaw):
        self.x, self.y, self.z, self.yaw = float(x), float(y), float(z), float(yaw)
        self.c, self.s = math.cos(self.yaw), math.sin(self.yaw)

    def pt(self, lx, ly, lz):
        return (self.x + self.c * lx - self.s * ly, self.y + self.s * lx + self.c * ly, self.z + lz)


# ----------------------------------------------------------------------------------------
# Object templates: each adds the primitives of one object at a pose (local x forward,
# y left, z up from the object's ground contact).

_PAINTS = (
    (0.82, 0.82, 0.80), (0.62, 0.63, 0.64), (0.05, 0.05, 0.06), (0.25, 0.26, 0.28), (0.55, 0.06, 0.05),
    (0.08, 0.16, 0.45), (0.04, 0.08, 0.22), (0.20, 0.30, 0.22), (0.60, 0.55, 0.45), (0.75, 0.72, 0.68),
)


def _car(b, pose, rng, raw=10, owner=-1):
    L, W, H = rng.uniform(3.9, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
    paint = _PAINTS[rng.integers(len(_PAINTS))]
    low, mid = 0.28, rng.uniform(0.82, 0.95)
    b.box(pose.pt(0, 0, (low + mid) / 2), (L / 2, W / 2, (mid - low) / 2), pose.yaw, raw, CAR_PAINT, paint, (), owner)
    cab_l = L * rng.uniform(0.48, 0.58)
    b.box(pose.pt(-0.06 * L, 0, (mid + H) / 2), (cab_l / 2, W / 2 - 0.08, (H - mid) / 2), pose.yaw, raw, CAR_CABIN, paint, (), owner)
    for end in (-1, 1):  # bumpers
        b.box(pose.pt(end * (L / 2 + 0.04), 0, 0.42), (0.05, W / 2 - 0.04, 0.11), pose.yaw, raw, METAL, (0.06, 0.06, 0.06), (), owner)
    for side in (-1, 1):  # mirrors
        b.box(pose.pt(-0.06 * L + cab_l / 2 - 0.1, side * (W / 2 + 0.06), mid + 0.12), (0.06, 0.07, 0.06), pose.yaw, raw,
              CAR_PAINT, paint, (), owner)
    _wheels(b, pose, (L / 2 - 0.78, -(L / 2 - 0.8)), W / 2 - 0.12, 0.32, 0.11, raw, owner)


def _wheels(b, pose, xs, y, r, half_w, raw, owner):
    for x in xs:
        for side in (-1, 1):
            b.ellipsoid(pose.pt(x, side * y, r), (r, half_w, r), pose.yaw, raw, TIRE, (0.05, 0.05, 0.05), (), owner)


def _truck(b, pose, rng, owner=-1):
    L = rng.uniform(7.0, 10.0)
    cab = _PAINTS[rng.integers(len(_PAINTS))]
    box_color = ((0.85, 0.85, 0.83), (0.6, 0.62, 0.65), (0.15, 0.3, 0.6), (0.7, 0.2, 0.1))[rng.integers(4)]
    b.box(pose.pt(L / 2 - 1.1, 0, 1.7), (1.1, 1.22, 1.2), pose.yaw, 18, CAR_CABIN, cab, (1.0,), owner)
    b.box(pose.pt(L / 2 - 1.1, 0, 0.75), (1.15, 1.22, 0.3), pose.yaw, 18, CAR_PAINT, cab, (), owner)
    cargo = L - 2.5
    b.box(pose.pt(-L / 2 + cargo / 2, 0, 2.55), (cargo / 2, 1.27, 1.65), pose.yaw, 18, TRUCK_BOX, box_color, (), owner)
    b.box(pose.pt(-L / 2 + cargo / 2, 0, 0.8), (cargo / 2 - 0.3, 0.9, 0.12), pose.yaw, 18, METAL, (0.1, 0.1, 0.1), (), owner)
    _wheels(b, pose, (L / 2 - 1.2, -L / 2 + 1.6, -L / 2 + 2.7), 1.05, 0.5, 0.16, 18, owner)


def _bus(b, pose, rng, owner=-1):
    """An other-vehicle (raw 20): a bus, or a caravan / camper van."""
    if rng.random() < 0.5:
        L, W, H = rng.uniform(10.5, 12.5), 2.5, 3.0
    else:
        L, W, H = rng.uniform(5.0, 6.5), 2.2, rng.uniform(2.5, 2.9)
    color = ((0.85, 0.8, 0.2), (0.8, 0.8, 0.78), (0.2, 0.45, 0.7), (0.7, 0.15, 0.1))[rng.integers(4)]
    b.box(pose.pt(0, 0, 0.35 + (H - 0.35) / 2), (L / 2, W / 2, (H - 0.35) / 2), pose.yaw, 20, BUS, color, (), owner)
    _wheels(b, pose, (L / 2 - 1.6, -L / 2 + 2.0), W / 2 - 0.2, 0.48, 0.15, 20, owner)


def _person(b, pose, rng, raw=30, owner=-1, seated=False):
    """A person (raw 30) or the rider of a two-wheeler (raw 31/32, `seated`)."""
    h = rng.uniform(1.6, 1.9)
    shirt = ((0.6, 0.1, 0.1), (0.1, 0.2, 0.5), (0.85, 0.85, 0.8), (0.15, 0.15, 0.15), (0.2, 0.45, 0.25), (0.8, 0.6, 0.2))[rng.integers(6)]
    pants = ((0.1, 0.12, 0.2), (0.08, 0.08, 0.08), (0.35, 0.3, 0.25), (0.25, 0.3, 0.45))[rng.integers(4)]
    skin = ((0.85, 0.65, 0.5), (0.6, 0.42, 0.3), (0.35, 0.24, 0.17))[rng.integers(3)]
    leg = 0.47 * h
    if seated:
        hip = 0.95
        for side in (-1, 1):
            b.box(pose.pt(0.1, side * 0.11, (0.35 + hip) / 2), (0.08, 0.07, (hip - 0.35) / 2), pose.yaw, raw, CLOTH, pants, (), owner)
        top = hip + 0.58
    else:
        for side in (-1, 1):
            b.box(pose.pt(0, side * 0.1, leg / 2), (0.08, 0.07, leg / 2), pose.yaw, raw, CLOTH, pants, (), owner)
        hip = leg
        top = hip + 0.3 * h
    b.box(pose.pt(0, 0, (hip + top) / 2), (0.12, 0.21, (top - hip) / 2), pose.yaw, raw, CLOTH, shirt, (), owner)
    for side in (-1, 1):
        b.box(pose.pt(0.05 if seated else 0, side * 0.27, top - 0.3), (0.05, 0.05, 0.29), pose.yaw, raw, CLOTH, shirt, (), owner)
    b.ellipsoid(pose.pt(0, 0, top + 0.14), (0.1, 0.085, 0.12), pose.yaw, raw, SKIN, skin, (), owner)


def _bicycle(b, pose, rng, raw=11, owner=-1):
    frame = ((0.1, 0.1, 0.1), (0.6, 0.05, 0.05), (0.1, 0.3, 0.6), (0.8, 0.8, 0.8))[rng.integers(4)]
    r = 0.34
    for x in (-0.52, 0.52):
        b.ellipsoid(pose.pt(x, 0, r), (r, 0.02, r), pose.yaw, raw, TIRE, (0.05, 0.05, 0.05), (), owner)
    b.box(pose.pt(0.02, 0, 0.76), (0.3, 0.018, 0.018), pose.yaw, raw, METAL, frame, (), owner)
    b.box(pose.pt(0.1, 0, 0.52), (0.28, 0.018, 0.018), pose.yaw, raw, METAL, frame, (), owner)
    b.box(pose.pt(-0.16, 0, 0.6), (0.018, 0.018, 0.26), pose.yaw, raw, METAL, frame, (), owner)
    b.box(pose.pt(0.42, 0, 0.72), (0.018, 0.018, 0.34), pose.yaw, raw, METAL, frame, (), owner)
    b.box(pose.pt(0.42, 0, 1.04), (0.025, 0.27, 0.018), pose.yaw, raw, METAL, (0.1, 0.1, 0.1), (), owner)
    b.box(pose.pt(-0.18, 0, 0.9), (0.12, 0.05, 0.03), pose.yaw, raw, METAL, (0.08, 0.08, 0.08), (), owner)


def _motorcycle(b, pose, rng, raw=15, owner=-1):
    color = _PAINTS[rng.integers(len(_PAINTS))]
    for x in (-0.7, 0.7):
        b.ellipsoid(pose.pt(x, 0, 0.31), (0.31, 0.06, 0.31), pose.yaw, raw, TIRE, (0.05, 0.05, 0.05), (), owner)
    b.box(pose.pt(0.0, 0, 0.66), (0.6, 0.17, 0.2), pose.yaw, raw, CAR_PAINT, color, (), owner)
    b.box(pose.pt(0.62, 0, 1.0), (0.04, 0.34, 0.03), pose.yaw, raw, METAL, (0.1, 0.1, 0.1), (), owner)


def _tree(b, pose, rng, raw_crown=70, big=1.0):
    radius = rng.uniform(1.5, 3.0) * big
    trunk_r = rng.uniform(0.1, 0.2) * (0.7 + 0.3 * big)
    base_h = rng.uniform(2.0, 3.5)
    crown_z = base_h + radius * rng.uniform(0.7, 0.9)
    bark = (0.26, 0.19, 0.13) if rng.random() < 0.7 else (0.42, 0.4, 0.36)
    b.cylinder(pose.pt(0, 0, crown_z / 2), trunk_r, crown_z / 2, 71, BARK, bark)
    leaf = np.array((0.17, 0.3, 0.08)) * rng.uniform(0.8, 1.2, 3)
    b.ellipsoid(pose.pt(0, 0, crown_z), (radius, radius * rng.uniform(0.85, 1.1), radius * rng.uniform(0.8, 1.15)),
                rng.uniform(0, math.pi), raw_crown, FOLIAGE, leaf)
    for _ in range(rng.integers(0, 3)):
        a = rng.uniform(0, 2 * math.pi)
        rr = radius * rng.uniform(0.5, 0.75)
        b.ellipsoid(pose.pt(math.cos(a) * radius * 0.6, math.sin(a) * radius * 0.6, crown_z + rng.uniform(-0.4, 0.6) * radius),
                    (rr, rr, rr * 0.9), a, raw_crown, FOLIAGE, leaf * rng.uniform(0.85, 1.15))


def _bush(b, pose, rng):
    rx = rng.uniform(0.5, 1.3)
    rz = rng.uniform(0.45, 0.9)
    leaf = np.array((0.16, 0.27, 0.08)) * rng.uniform(0.75, 1.2, 3)
    b.ellipsoid(pose.pt(0, 0, rz * 0.75), (rx, rx * rng.uniform(0.7, 1.0), rz), pose.yaw, 70, FOLIAGE, leaf)


def _lamp(b, pose, rng, side):
    """A street lamp on the kerb; `side` +1/-1: the arm reaches over the road (to -y*side)."""
    h = rng.uniform(6.0, 8.0)
    color = (0.42, 0.43, 0.44) if rng.random() < 0.7 else (0.15, 0.22, 0.17)
    b.cylinder(pose.pt(0, 0, h / 2), rng.uniform(0.07, 0.1), h / 2, 80, METAL, color)
    arm = rng.uniform(1.0, 1.8)
    b.box(pose.pt(0, -side * arm / 2, h - 0.05), (0.04, arm / 2, 0.04), pose.yaw, 80, METAL, color)
    b.box(pose.pt(0, -side * arm, h - 0.12), (0.16, 0.3, 0.08), pose.yaw, 80, METAL, (0.7, 0.7, 0.68))


def _sign(b, pose, rng):
    """A traffic sign facing local +x (towards the traffic it is meant for)."""
    h = rng.uniform(2.2, 2.8)
    b.cylinder(pose.pt(0, 0, h / 2), 0.035, h / 2, 80, METAL, (0.5, 0.5, 0.52))
    kind = rng.integers(3)
    if kind == 0:  # round: red ring or blue disc
        r = rng.uniform(0.3, 0.4)
        b.ellipsoid(pose.pt(0.06, 0, h + r - 0.05), (0.015, r, r), pose.yaw, 81, SIGN, (0.9, 0.9, 0.9), (0.0, rng.integers(2)))
    else:  # square (blue) or diamond-like (yellow) plate
        a = rng.uniform(0.28, 0.38)
        b.box(pose.pt(0.06, 0, h + a - 0.05), (0.012, a, a), pose.yaw, 81, SIGN, (0.9, 0.9, 0.9), (1.0, kind - 1))


def _traffic_light(b, pose):
    b.cylinder(pose.pt(0, 0, 1.75), 0.06, 1.75, 80, METAL, (0.3, 0.32, 0.3))
    b.box(pose.pt(0.12, 0, 3.9), (0.12, 0.17, 0.45), pose.yaw, 81, SIGN, (0.08, 0.08, 0.08), (2.0,))


# ----------------------------------------------------------------------------------------
# Scene

_BRICKS = ((0.45, 0.2, 0.14), (0.52, 0.27, 0.18), (0.38, 0.17, 0.13), (0.62, 0.48, 0.32), (0.5, 0.35, 0.28))
_PLASTERS = ((0.82, 0.78, 0.68), (0.85, 0.85, 0.82), (0.8, 0.72, 0.52), (0.78, 0.62, 0.58), (0.7, 0.72, 0.72),
             (0.62, 0.7, 0.75), (0.76, 0.74, 0.6))
_CONCRETES = ((0.55, 0.55, 0.53), (0.62, 0.6, 0.57), (0.45, 0.46, 0.47))


@dataclass
class _Street:
    """Cross-section of the main road (metres, lateral offsets from the centreline)."""

    lane_w: float  # width of one lane
    lanes: int  # lanes per direction
    strip: float  # width of the strip beside the outer lane (parking or road)
    sidewalk: tuple[float, float]  # walkway width on the right (-y) and left (+y) side
    verge: tuple[float, float]  # grass strip between kerb and walkway, right and left (0 = none)
    kerb: float  # height of the sidewalk above the road
    terrain: float  # height of grass areas above the road
    style: int  # centre line: 0/1 white dashes 3-on-9 / 6-on-12, 2 yellow double line
    edge_lines: bool  # solid white line along the outer lane edge
    bays: bool  # parking bays marked on the parking strips

    @property
    def road(self) -> float:
        return self.lane_w * self.lanes

    @property
    def kerb_line(self) -> float:
        return self.road + self.strip


@dataclass
class _Side:
    """One side of one block: what stands beyond the kerb between s0 and s1."""

    s0: float
    s1: float
    side: int  # -1 right, +1 left
    kind: str  # "urban", "suburban" or "park"
    parking: bool
    rng: np.random.Generator  # this block side's own stream (objects do not shift when the road grows)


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
        self._map_cache: dict[tuple, np.ndarray] = {}  # static shadow-map tiles and bounds, filled lazily
        self._occluders = None  # static primitives that cast shadows

    def add_static(self, prims: Primitives) -> None:
        """Add primitives (world frame) to the static world, e.g. a test object."""
        self.static = Primitives.concat([self.static, prims])
        self._map_cache.clear()
        self._occluders = None

    def primitives(self, frame: int) -> Primitives:
        """Every primitive at `frame` (moving objects placed along their tracks), world frame."""
        if len(self._movers) == 0:
            return self.static
        return Primitives.concat([self.static, self._moving(frame)])

    def _moving(self, frame: int) -> Primitives:
        s0, v, d, yaw_off, z = self._tracks.T
        s = s0 + v * frame
        x, y, heading = self._road.at(s, d)
        alive = (s > self._road.s[0] + 3) & (s < self._road.s[-1] - 3)
        m = self._movers.take(alive[self._movers.owner])
        o = m.owner
        yaw = heading[o] + yaw_off[o]
        co, si = np.cos(yaw), np.sin(yaw)
        lx, ly, lz = m.center.T
        m.center = np.stack([x[o] + co * lx - si * ly, y[o] + si * lx + co * ly, GROUND_Z + z[o] + lz], -1)  # (N, 3)
        m.yaw = m.yaw + yaw
        return m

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

    def stream(*key):  # an independent stream per part of the world, so that a longer
        # sequence keeps every object of a shorter one with the same seed
        return np.random.default_rng(np.random.SeedSequence([int(seed), int(sequence_id), *key]))

    # 1. cross-section and ego lane
    rng = stream(101)
    lanes = 1 if rng.random() < 0.7 else 2
    st = _Street(
        lane_w=rng.uniform(3.0, 3.6), lanes=lanes, strip=rng.uniform(2.1, 2.5),
        sidewalk=(rng.uniform(2.4, 4.0), rng.uniform(2.4, 4.0)),
        verge=tuple(rng.uniform(1.0, 2.0) if rng.random() < 0.3 else 0.0 for _ in range(2)),
        kerb=rng.uniform(0.12, 0.16),
        terrain=0.0, style=int(rng.choice(3, p=(0.35, 0.35, 0.3))), edge_lines=bool(rng.random() < 0.6),
        bays=bool(rng.random() < 0.5),
    )
    st.terrain = st.kerb - 0.03
    ego_lane = int(rng.integers(lanes))
    d_ego = -(ego_lane + 0.5) * st.lane_w

    # 2. ego speed (metres per frame): a slow random walk inside step_range
    lo, hi = cfg.step_range
    rng = stream(102)
    n_total = n_frames + cfg.future_sweeps * cfg.future_stride + 1
    v = np.empty(n_total)
    v[0] = rng.uniform(lo, hi)
    target = rng.uniform(lo, hi)
    for f in range(1, n_total):
        if rng.random() < 0.02:
            target = rng.uniform(lo, hi)
        v[f] = np.clip(v[f - 1] + 0.08 * (target - v[f - 1]) + rng.normal(0, 0.02), lo, hi)
    s_ego = np.concatenate([[0.0], np.cumsum(v[:-1])])

    road = _Road(stream(103), -45.0, s_ego[-1] + cfg.render_distance + 60.0, -d_ego)
    x, y, h = road.at(s_ego, d_ego)
    poses = np.tile(np.eye(4), (n_total, 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = np.cos(h), -np.sin(h), np.sin(h), np.cos(h)
    poses[:, 0, 3], poses[:, 1, 3] = x, y

    # 3. crossings on straight pieces, block boundaries, segments
    crossings = []
    for k, (a, b_) in enumerate(road.straights):
        rng = stream(104, k)
        if b_ - a > 50 and rng.random() < 0.75:
            sc = rng.uniform(a + 22, b_ - 22)
            if sc > 22 and sc < road.s[-1] - 30 and all(abs(sc - c[0]) > 60 for c in crossings):
                half = rng.uniform(3.0, 3.6)
                crossings.append((sc, half, rng.uniform(2.4, 3.5)))
    sides = _blocks(stream, road, crossings)
    b = _Builder(stream(107))
    looks = _ground(b, road, st, crossings, sides)
    for side in sides:
        _furnish(b, road, st, side)
    for k, crossing in enumerate(crossings):
        b.rng = stream(108, k)
        _crossing_objects(b, road, st, crossing, looks)
    static = b.build()

    # 4. moving objects
    movers, tracks = _traffic(stream, road, st, d_ego, s_ego, n_frames, cfg.render_distance + 10.0, hi)

    # 5. sun, sky and camera look
    rng = stream(115)
    elev, azim = math.radians(rng.uniform(25, 55)), rng.uniform(0, 2 * math.pi)
    sun = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    look = {
        "gain": 1.0 + rng.uniform(-cfg.gain_spread, cfg.gain_spread),
        "exposure": rng.uniform(0.9, 1.1),
        "haze": rng.uniform(0.8, 1.2),
        "clouds": rng.uniform(0.0, 1.0),
    }
    return Scene(seed, sequence_id, n_frames, static, movers, tracks, road, poses, sun, look)


def _blocks(stream, road, crossings) -> list[_Side]:
    """Split the road into blocks (between crossings and at random cuts) and draw each side."""
    urbanity = stream(105).uniform(0.1, 0.75)  # share of city blocks; the rest residential or green
    edges = [road.s[0]]
    for sc, half, walk in crossings:
        edges += [sc - half - walk, sc + half + walk]
    edges.append(road.s[-1])
    sides = []
    for i in range(0, len(edges), 2):
        a, b = edges[i], edges[i + 1]
        rng = stream(105, i)
        cuts = [a]
        while cuts[-1] + 100 < b:
            cuts.append(cuts[-1] + rng.uniform(40, 90))
        cuts.append(b)
        for j, (s0, s1) in enumerate(zip(cuts[:-1], cuts[1:])):
            for side in (-1, 1):
                rng = stream(106, i, j, side + 1)
                u = rng.random()
                kind = "urban" if u < urbanity else ("suburban" if u < urbanity + (1 - urbanity) * 0.7 else "park")
                parking = rng.random() < (0.75 if kind == "urban" else 0.5)
                sides.append(_Side(s0, s1, side, kind, parking, rng))
    return sides


def _band(b, road, sa, sb, d0, d1, top, raw, material, color, params=()):
    """A ground slab under the road band [d0, d1] (lateral metres) between arc lengths sa, sb."""
    mid = 0.5 * (sa + sb)
    x, y, heading = road.at(mid, 0.5 * (d0 + d1))
    turn = abs(float(road.at(sb)[2] - road.at(sa)[2]))
    ext = max(abs(d0), abs(d1)) * turn / 2 + 0.03  # close the wedge between chords on curves
    bottom, z_top = GROUND_Z - 0.5, GROUND_Z + top
    b.box((x, y, 0.5 * (bottom + z_top)), (0.5 * (sb - sa) + ext, 0.5 * (d1 - d0), 0.5 * (z_top - bottom)),
          heading, raw, material, color, params)


def _ground(b, road, st, crossings, sides):
    """Road, parking strips, kerbs and sidewalks, verges and grass along the main road.

    Returns:
        dict of the ground's looks ("asphalt", "paving" colours, paving "tile" size) for
        the cross streets.
    """
    rng = b.rng
    asphalt = tuple(np.array((0.13, 0.13, 0.135)) * rng.uniform(0.85, 1.15))
    parking_c = tuple(np.array(asphalt) * rng.uniform(1.05, 1.3))
    paving = tuple(np.array((0.5, 0.49, 0.47)) * rng.uniform(0.85, 1.1))
    grass = tuple(np.array((0.2, 0.3, 0.1)) * rng.uniform(0.85, 1.15))
    tile = float(rng.choice((0.25, 0.3, 0.4)))
    lane_div = st.lane_w if st.lanes == 2 else -st.lane_w  # > 0: dashed lines between lanes
    edge = st.road - 0.25 if st.edge_lines else 1e4
    regions = [(sc - half - walk, sc + half + walk) for sc, half, walk in crossings]
    zebras = [z for sc, half, walk in crossings for z in (sc - half - walk - 2.5, sc + half + walk + 2.5)]

    breaks = set(np.arange(math.ceil(road.s[0] / 6) * 6, road.s[-1], 6.0).tolist())
    breaks |= {road.s[0], road.s[-1]} | {v for r in regions for v in r} | {sd.s0 for sd in sides}
    breaks = sorted(breaks)
    cuts = [breaks[0]]
    for v in breaks[1:]:
        if v - cuts[-1] > 0.5 or v == breaks[-1]:
            cuts.append(v)
    W_r, W_c = st.road, st.kerb_line
    for sa, sb in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (sa + sb)
        if any(r0 - 1e-6 <= mid <= r1 + 1e-6 for r0, r1 in regions):
            _band(b, road, sa, sb, -W_c, W_c, 0.0, 40, ASPHALT, asphalt, (0.0, mid, 1e4, 1e6, 3, 0.0))
            continue
        zebra = min(zebras, key=lambda z: abs(z - mid)) if zebras else 1e6
        road_params = (0.0, mid, edge, zebra, st.style, lane_div)
        _band(b, road, sa, sb, -W_r, W_r, 0.0, 40, ASPHALT, asphalt, road_params)
        for sd in sides:
            if not (sd.s0 <= mid < sd.s1):
                continue
            g = sd.side
            i = 0 if g < 0 else 1
            lo, hi = sorted((g * W_r, g * W_c))
            if sd.parking:
                bay = 5.6 if st.bays else 0.0
                _band(b, road, sa, sb, lo, hi, 0.005, 44, PARKING, parking_c, (0.5 * (lo + hi), mid, bay))
            else:
                _band(b, road, sa, sb, lo, hi, 0.0, 40, ASPHALT, asphalt, (0.5 * (lo + hi), mid) + road_params[2:])
            w0 = W_c + st.verge[i]
            if st.verge[i] > 0:
                lo, hi = sorted((g * W_c, g * w0))
                _band(b, road, sa, sb, lo, hi, st.terrain, 72, GRASS, grass)
            w1 = w0 + st.sidewalk[i] + (1.2 if sd.kind == "urban" else 0.0)
            kerb_d = W_c if st.verge[i] == 0 else 1e4
            lo, hi = sorted((g * w0, g * w1))
            _band(b, road, sa, sb, lo, hi, st.kerb, 48, PAVING, paving, (0.5 * (lo + hi), mid, kerb_d, tile))
            lo, hi = sorted((g * w1, g * 50.0))
            _band(b, road, sa, sb, lo, hi, st.terrain, 72, GRASS, grass)

    return {"asphalt": asphalt, "paving": paving, "tile": tile}


def _facade(rng, kind):
    """Material, colour and window parameters of a building wall."""
    u = rng.random()
    if kind == "suburban":
        material = PLASTER if u < 0.65 else BRICK
    else:
        material = BRICK if u < 0.4 else (PLASTER if u < 0.85 else CONCRETE)
    palette = {BRICK: _BRICKS, PLASTER: _PLASTERS, CONCRETE: _CONCRETES}[material]
    color = np.array(palette[rng.integers(len(palette))]) * rng.uniform(0.9, 1.1, 3)
    floor_h = rng.uniform(2.8, 3.3)
    ground_h = rng.uniform(3.2, 4.2) if kind == "urban" else floor_h
    params = (rng.uniform(2.3, 3.4), rng.uniform(0.9, 1.4), rng.uniform(1.2, 1.6), floor_h, ground_h,
              float(kind == "urban" and rng.random() < 0.5))
    return material, tuple(np.clip(color, 0, 1)), params, floor_h, ground_h


def _building(b, rng, pose, width, depth, kind, floors, front):
    """A building of `width` x `depth` (local x, y) metres; its street face looks along
    local axis `front` = (fx, fy) (one of them +-1), where balconies and awnings go."""
    material, color, params, floor_h, ground_h = _facade(rng, kind)
    height = ground_h + floor_h * (floors - 1) + rng.uniform(0.3, 0.9)
    b.box(pose.pt(0, 0, height / 2), (width / 2, depth / 2, height / 2), pose.yaw, 50, material, color, params)
    fx, fy = front
    half_along, half_out = (depth / 2, width / 2) if fx else (width / 2, depth / 2)
    spacing = params[0]
    n_cols = int((2 * half_along - 1.0) // spacing)
    centres = [(c + 0.5) * spacing - n_cols * spacing / 2 for c in range(n_cols)]

    def at_face(along, out, z, size):  # a box on the street face: size = (along, out, up) half extents
        if fx:
            b.box(pose.pt(fx * (half_out + out), along, z), (size[1], size[0], size[2]), pose.yaw, 50, material_of, color_of)
        else:
            b.box(pose.pt(along, fy * (half_out + out), z), size, pose.yaw, 50, material_of, color_of)

    if material != BRICK and floors >= 2 and rng.random() < 0.35:  # balconies
        material_of, color_of = CONCRETE, tuple(np.array(color) * 0.9)
        rail = (0.15, 0.15, 0.16) if rng.random() < 0.5 else tuple(np.array(color) * 0.8)
        parity = int(rng.integers(2))
        depth_b = rng.uniform(0.9, 1.3)
        for n in range(floors - 1):
            z0 = ground_h + n * floor_h
            for c, a in enumerate(centres):
                if c % 2 != parity:
                    continue
                material_of, color_of = CONCRETE, tuple(np.array(color) * 0.9)
                at_face(a, depth_b / 2, z0 - 0.08, (params[1] / 2 + 0.45, depth_b / 2, 0.08))
                material_of, color_of = METAL, rail
                at_face(a, depth_b - 0.02, z0 + 0.5, (params[1] / 2 + 0.45, 0.02, 0.45))
    if params[5] > 0 and rng.random() < 0.6:  # shop awnings
        material_of = CLOTH
        color_of = ((0.55, 0.08, 0.06), (0.1, 0.3, 0.15), (0.08, 0.12, 0.35), (0.7, 0.62, 0.45))[rng.integers(4)]
        for a in centres:
            at_face(a, 0.6, ground_h - 0.45, (spacing / 2 - 0.3, 0.6, 0.05))


def _furnish(b, road, st, sd: _Side):
    """Buildings, vegetation, fences, poles, signs, parked vehicles and people of one block side."""
    streams = sd.rng.spawn(5)  # one per kind of object, so that one kind never shifts another
    g, i = sd.side, (0 if sd.side < 0 else 1)
    W_c = st.kerb_line
    w0 = W_c + st.verge[i]
    w1 = w0 + st.sidewalk[i]
    face_road = math.pi if g < 0 else 0.0  # local +x of signs faces the traffic of this side

    def at(s, lat, z=0.0, yaw=0.0):
        x, y, h = road.at(s, g * lat)
        return _Pose(x, y, GROUND_Z + z, float(h) + yaw)

    s0, s1 = sd.s0 + 0.5, sd.s1 - 0.5
    if s1 - s0 < 3:
        return
    taken = []  # arc lengths used on the kerb line

    rng = b.rng = streams[0]
    # street trees (on the verge, or in the walkway near the kerb when it is wide)
    if st.verge[i] > 0 or (st.sidewalk[i] >= 2.8 and rng.random() < 0.7) or (sd.kind != "urban" and rng.random() < 0.5):
        lat = W_c + st.verge[i] / 2 if st.verge[i] > 0 else W_c + 0.7
        z = st.terrain if st.verge[i] > 0 else st.kerb
        s = s0 + rng.uniform(1, 6)
        while s < s1 - 1:
            _tree(b, at(s, lat, z), rng)
            taken.append(s)
            s += rng.uniform(8, 14)
    # lamps and signs near the kerb
    lat = W_c + (st.verge[i] / 2 if st.verge[i] > 0 else 0.35)
    z = st.terrain if st.verge[i] > 0 else st.kerb
    s = s0 + rng.uniform(2, 20)
    while s < s1 - 1:
        if all(abs(s - t) > 2 for t in taken):
            _lamp(b, at(s, lat, z), rng, 1)
            taken.append(s)
        s += rng.uniform(25, 38)
    s = s0 + rng.exponential(45)
    while s < s1:  # objects are placed one after another along s, never by a count drawn
        # for the whole block, so a block that grows keeps the objects it had
        if all(abs(s - t) > 1.5 for t in taken):
            _sign(b, at(s, lat - 0.05, z, face_road), rng)
            taken.append(s)
        s += rng.exponential(45)

    # parked vehicles on the parking strip
    rng = b.rng = streams[1]
    if sd.parking:
        s = s0 + rng.uniform(0.5, 4)
        while s < s1 - 2:
            if rng.random() < 0.2:
                s += rng.uniform(4, 10)
                continue
            u = rng.random()
            length = 4.8 if u < 0.86 else (12.5 if u < 0.91 else (10.0 if u < 0.94 else 2.0))
            if s + length > s1:
                break
            pose = at(s + length / 2, st.road + st.strip / 2 + rng.uniform(-0.12, 0.12), 0.0,
                      (0.0 if g < 0 else math.pi) + rng.uniform(-0.03, 0.03))
            (_car if u < 0.86 else (_bus if u < 0.91 else (_truck if u < 0.94 else _motorcycle)))(b, pose, rng)
            s += length + rng.uniform(0.5, 2.5)

    # people standing on the walkway, parked bicycles
    rng = b.rng = streams[2]
    bikes = []
    if st.sidewalk[i] >= 3.2:
        s = s0 + rng.exponential(40)
        while s < s1 - 6:
            for k in range(rng.integers(1, 4)):
                _bicycle(b, at(s + 2.0 * k, w1 - 0.35, st.kerb, rng.choice((0.0, math.pi))), rng)
                bikes.append(s + 2.0 * k)
            s += 6 + rng.exponential(40)
    s = s0 + rng.exponential(40)
    while s < s1:
        if all(abs(s - t) > 2 for t in bikes):
            _person(b, at(s, w1 - 0.45, st.kerb, rng.uniform(0, 2 * math.pi)), rng)
        s += rng.exponential(40)

    # beyond the walkway
    rng = b.rng = streams[3]
    if sd.kind == "urban":
        s = s0
        while s < s1 - 4:
            width = min(rng.uniform(8, 22), s1 - s)
            if width < 5:
                break
            depth = rng.uniform(10, 16)
            setback = rng.uniform(0, 1.0) if rng.random() < 0.7 else 0.0
            _building(b, rng, at(s + width / 2, w1 + setback + depth / 2), width, depth, "urban", int(rng.integers(2, 7)),
                      (0, -g))
            s += width
            if rng.random() < 0.4:
                gap = rng.uniform(1.5, 8)
                if gap > 3 and rng.random() < 0.5:  # a gravel yard between two buildings
                    pose = at(min(s + gap / 2, s1), w1 + 1.2 + 7.0, 0.0)
                    b.box(pose.pt(0, 0, st.terrain - 0.1), (gap / 2, 7.0, 0.11), pose.yaw, 49, GRAVEL, (0.42, 0.4, 0.37))
                elif gap > 4:  # a green gap: a tree or bushes
                    _tree(b, at(min(s + gap / 2, s1), w1 + rng.uniform(3, 8), st.terrain), rng, big=0.8)
                    _bush(b, at(min(s + rng.uniform(1, gap - 1), s1), w1 + rng.uniform(1.5, 3), st.terrain), rng)
                s += gap
    elif sd.kind == "suburban":
        lat_p = w1 + 0.3
        s = s0
        while s < s1 - 8:
            lot = min(rng.uniform(14, 24), s1 - s)
            if lot < 8:
                break
            width = rng.uniform(6, max(6.5, min(13, lot - 2)))
            depth = rng.uniform(8, 11)
            setback = rng.uniform(4, 9)
            mid = s + lot / 2 + rng.uniform(-1, 1)
            _building(b, rng, at(mid, lat_p + setback + depth / 2), width, depth, "suburban", int(rng.integers(1, 3)),
                      (0, -g))
            drive = s + rng.uniform(1.5, 3) if rng.random() < 0.5 else s + lot - rng.uniform(1.5, 3)
            pose = at(drive, lat_p + setback / 2, 0.0)
            b.box(pose.pt(0, 0, st.terrain - 0.1), (1.4, setback / 2, 0.11), pose.yaw, 49, GRAVEL, (0.45, 0.43, 0.4))
            u = rng.random()
            a, c = (s, drive - 1.6) if drive - s > 5 else (drive + 1.6, s + lot)
            if c - a > 1:
                if u < 0.4:
                    wdt, hgt = rng.uniform(0.7, 1.1), rng.uniform(0.9, 1.8)
                    pose = at(0.5 * (a + c), lat_p + wdt / 2, st.terrain)
                    b.box(pose.pt(0, 0, hgt / 2), (0.5 * (c - a), wdt / 2, hgt / 2), pose.yaw, 70, FOLIAGE,
                          tuple(np.array((0.13, 0.25, 0.07)) * rng.uniform(0.8, 1.2, 3)), (1.0,))
                elif u < 0.75:
                    hgt = rng.uniform(1.0, 1.6)
                    pose = at(0.5 * (a + c), lat_p + 0.05, st.terrain)
                    wood = rng.random() < 0.6
                    b.box(pose.pt(0, 0, hgt / 2), (0.5 * (c - a), 0.02, hgt / 2), pose.yaw, 51,
                          FENCE_WOOD if wood else FENCE_METAL,
                          (0.45, 0.33, 0.22) if wood else (0.2, 0.24, 0.2))
            for _ in range(rng.integers(0, 3)):
                _tree(b, at(s + rng.uniform(1, lot - 1), lat_p + rng.uniform(2, max(2.5, setback - 1.5)), st.terrain), rng, big=0.8)
            for _ in range(rng.integers(0, 4)):
                _bush(b, at(s + rng.uniform(0.5, lot - 0.5), lat_p + rng.uniform(1.2, setback), st.terrain,
                            rng.uniform(0, math.pi)), rng)
            s += lot
    else:  # park
        if rng.random() < 0.35:
            s = s0
            while s < s1 - 1:  # a metal fence in panels of up to 30 m
                e = min(s + 30, s1)
                pose = at(0.5 * (s + e), w1 + 0.4, st.terrain)
                b.box(pose.pt(0, 0, 0.6), (0.5 * (e - s), 0.02, 0.6), pose.yaw, 51, FENCE_METAL, (0.16, 0.2, 0.16))
                s = e
        s = s0 + rng.uniform(0, 5)
        while s < s1:
            _tree(b, at(s, w1 + rng.uniform(2.5, 25), st.terrain), rng, big=rng.uniform(0.9, 1.3))
            _bush(b, at(s + rng.uniform(0, 8), w1 + rng.uniform(1.5, 20), st.terrain, rng.uniform(0, math.pi)), rng)
            s += rng.uniform(4, 11)


def _crossing_objects(b, road, st, crossing, looks):
    """The cross street's road and sidewalks, traffic lights at the corners, and buildings
    along the cross street."""
    rng = b.rng
    sc, half, walk = crossing
    reach = half + walk
    W_c = st.kerb_line
    asphalt, paving, tile = looks["asphalt"], looks["paving"], looks["tile"]
    h0 = float(road.at(sc)[2])
    yaw = h0 + math.pi / 2  # the cross street's own axis: local x along it
    style = st.style if st.style != 2 else 0
    z_bot = GROUND_Z - 0.5
    for g in (-1, 1):
        x, y, _ = road.at(sc, g * 0.5 * (W_c + 50))
        b.box((x, y, 0.5 * (z_bot + GROUND_Z)), (0.5 * (50 - W_c), half, 0.5 * (GROUND_Z - z_bot)), yaw, 40, ASPHALT,
              asphalt, (0.0, g * 0.5 * (W_c + 50), 1e4, 1e6, style, -half))
        for q in (-1, 1):
            x, y, _ = road.at(sc + q * (half + 0.5 * walk), g * 0.5 * (W_c + 50))
            z_top = GROUND_Z + st.kerb
            b.box((x, y, 0.5 * (z_bot + z_top)), (0.5 * (50 - W_c), 0.5 * walk, 0.5 * (z_top - z_bot)), yaw, 48,
                  PAVING, paving, (-q * (half + 0.5 * walk), g * 0.5 * (W_c + 50), half, tile))
    for g in (-1, 1):
        for q in (-1, 1):
            x, y, h = road.at(sc + q * (reach + 0.5), g * (W_c + 0.4))
            facing = math.pi if q < 0 else 0.0
            _traffic_light(b, _Pose(x, y, GROUND_Z + st.kerb, float(h) + facing))
            lat = W_c + st.sidewalk[0 if g < 0 else 1] + 19.0
            while lat < 46 and rng.random() < 0.8:
                width = rng.uniform(8, 15)
                depth = rng.uniform(10, 14)
                x, y, h = road.at(sc + q * (reach + rng.uniform(0, 1) + depth / 2), g * (lat + width / 2))
                _building(b, rng, _Pose(x, y, GROUND_Z, float(h)), depth, width, "urban", int(rng.integers(2, 6)), (-q, 0))
                lat += width + rng.uniform(0, 3)


def _traffic(stream, road, st, d_ego, s_ego, n_frames, reach, ego_top_speed):
    """Moving objects: oncoming and passing traffic, a car far ahead, cyclists, walkers.

    Returns:
        movers: `Primitives` in object frames (owner = track index);
        tracks: float64 (M, 5) rows (s at frame 0, metres per frame along s, lateral d,
        yaw offset from the road heading, ground height).
    """
    mb = _Builder(stream(109))
    tracks = []
    s_end = float(s_ego[n_frames - 1]) + reach  # objects beyond this are never drawn
    cyclists = st.lane_w >= 3.3

    def add(template, s0, v, d, yaw, z=0.0, **kw):
        template(mb, _Pose(0, 0, 0, 0), mb.rng, owner=len(tracks), **kw)
        tracks.append((s0, v, d, yaw, z))

    def vehicle(s0, v, d, yaw):
        u = mb.rng.random()
        if u < 0.84:
            add(_car, s0, v, d, yaw)
        elif u < 0.89:
            add(_truck, s0, v, d, yaw)
        elif u < 0.94:
            add(_bus, s0, v, d, yaw)
        else:
            add(_motorcycle, s0, v, d, yaw, raw=32)
            add(_person, s0, v, d, yaw, raw=32, seated=True)

    for k in range(st.lanes):  # oncoming lanes, one speed per lane so nobody overlaps
        rng = mb.rng = stream(110, k)
        d = (k + 0.5) * st.lane_w - (0.25 if cyclists and k == st.lanes - 1 else 0.0)
        speed = rng.uniform(0.8, 1.4)
        s = rng.uniform(-10, 30)
        while s < s_end + speed * n_frames:
            vehicle(s, -speed, d, math.pi)
            s += rng.uniform(25, 90)
    for k in range(st.lanes):  # the other lane of the ego direction
        rng = mb.rng = stream(111, k)
        d = -(k + 0.5) * st.lane_w
        if abs(d - d_ego) < 0.1:
            continue
        speed = rng.uniform(0.6, 1.6)
        s = rng.uniform(-60, -20)
        while s < s_end:
            vehicle(s, speed, d, 0.0)
            s += rng.uniform(25, 80)
    rng = mb.rng = stream(112)
    if rng.random() < 0.5:  # a car well ahead in the ego lane, faster than the ego car
        add(_car, rng.uniform(45, 70), ego_top_speed + 0.3, d_ego, 0.0)
    if cyclists:
        rng = mb.rng = stream(113)
        speed = rng.uniform(0.35, 0.6)
        s = rng.uniform(0, 40)
        while s < s_end + speed * n_frames:
            add(_bicycle, s, -speed, st.road - 0.5, math.pi, raw=31)
            add(_person, s, -speed, st.road - 0.5, math.pi, raw=31, seated=True)
            s += rng.uniform(40, 120)
    for i, g in enumerate((-1, 1)):  # walkers, one speed per walkway
        rng = mb.rng = stream(114, i)
        lat = g * (st.kerb_line + st.verge[i] + 0.58 * st.sidewalk[i])
        speed = rng.uniform(0.1, 0.16) * rng.choice((-1, 1))
        s = rng.uniform(-20, 0)
        while s < s_end:
            add(_person, s, speed, lat, 0.0 if speed > 0 else math.pi, st.kerb)
            s += rng.uniform(12, 50)
    if not tracks:
        return _empty_primitives(), np.zeros((0, 5))
    return mb.build(), np.array(tracks, dtype=np.float64).reshape(-1, 5)  # (M, 5)


# ----------------------------------------------------------------------------------------
# Procedural textures. Value noise from an integer hash (no tables, so any coordinate
# range works); every octave fades out once it is finer than the pixel footprint, so far
# surfaces lose texture the way a real lens integrates it.


def _hash(ix, iy, seed):
    """Uniform float32 in [0, 1) from integer lattice coordinates (int64 arrays) and a seed."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343) ^ iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((int(seed) * 0x9E3779B1) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _cell(u, v, seed):
    """Hash of the unit cell holding (u, v): one random value per tile, brick or window."""
    return _hash(np.floor(u).astype(np.int64), np.floor(v).astype(np.int64), seed)


def _noise(u, v, seed):
    """Smooth value noise in [0, 1) with unit lattice spacing."""
    fu, fv = np.floor(u), np.floor(v)
    iu, iv = fu.astype(np.int64), fv.astype(np.int64)
    tu, tv = (u - fu).astype(np.float32), (v - fv).astype(np.float32)
    su, sv = tu * tu * (3 - 2 * tu), tv * tv * (3 - 2 * tv)
    a, b = _hash(iu, iv, seed), _hash(iu + 1, iv, seed)
    c, d = _hash(iu, iv + 1, seed), _hash(iu + 1, iv + 1, seed)
    return a + (b - a) * su + (c - a) * sv + (a - b - c + d) * su * sv


def _fbm(u, v, fp, seed, octaves):
    """Sum of zero-mean noise octaves ((wavelength m, amplitude), ...), footprint-filtered."""
    out = np.zeros(np.shape(u), dtype=np.float32)
    for k, (lam, amp) in enumerate(octaves):
        w = np.clip(lam / (2.0 * fp) - 0.5, 0, 1) * amp
        if not np.any(w > 0):
            continue
        out += w * (_noise(u / lam + 17.3 * k, v / lam - 31.1 * k, seed + 101 * k) - 0.5)
    return out


def _cover(x, half_width, fp):
    """Fraction of a pixel footprint fp centred at x that a stripe |x| < half_width covers."""
    return np.clip((np.minimum(x + fp / 2, half_width) - np.maximum(x - fp / 2, -half_width)) / fp, 0, 1)


def _periodic(x, period):
    """Offset of x from the nearest multiple of period, in [-period/2, period/2)."""
    return x - period * np.floor(x / period + 0.5)


def _mix(a, b, w):
    """(1 - w) a + w b with w (K,) broadcast over colour channels."""
    return a + (b - a) * w[..., None]


_GLASS = np.array((0.025, 0.028, 0.032), dtype=np.float32)


def _albedo(mat, s):
    """Albedo, mirror weight and gloss of K surface points of one material.

    Args:
        mat: the material (int).
        s: dict of per-point arrays: "world" (K, 3) float64 hit points, "local" (K, 3)
            float32 points in primitive axes, "face" (K,) int8, "lnormal" (K, 3) normals in
            primitive axes, "color" (K, 3), "params" (K, N_PARAMS), "half" (K, 3),
            "seed" (K,), "fp" (K,) pixel footprint in metres.

    Returns:
        albedo float32 (K, 3) in 0..1, mirror float32 (K,) in 0..1 (how much of the
        reflected sky a surface shows), gloss float32 (K,) (strength of the sun's highlight).
    """
    wx, wy = s["world"][:, 0], s["world"][:, 1]
    lx, ly, lz = s["local"].T
    face, color, prm, half, fp = s["face"], s["color"], s["params"], s["half"], s["fp"]
    seed = s["seed"]
    K = len(face)
    mirror = np.zeros(K, dtype=np.float32)
    gloss = np.zeros(K, dtype=np.float32)
    top = face == 4

    if mat in (ASPHALT, PARKING):
        grain = _fbm(wx, wy, fp, 11, ((0.02, 0.5), (0.05, 0.4), (0.13, 0.25), (0.4, 0.14), (1.5, 0.14), (6.0, 0.12)))
        speck = (_cell(wx / 0.025, wy / 0.025, 12) > 0.92) * np.clip(0.05 / fp - 0.5, 0, 1) * 0.5
        alb = color * (1 + grain + speck)[:, None]
        along, lat = prm[:, 1] + lx, prm[:, 0] + ly
        if mat == ASPHALT:
            style, lane, edge, zebra = prm[:, 4], np.abs(prm[:, 5]), prm[:, 2], prm[:, 3]
            track = _periodic(np.abs(lat) - lane / 2, np.maximum(lane, 1.0))
            worn = (lane > 0) & (np.abs(lat) < np.minimum(edge, 1e3))
            alb = alb * (1 - 0.1 * worn * _cover(np.abs(track) - 0.85, 0.3, fp))[:, None]
            patch = _cell(wx / 3.0 + 0.5, wy / 2.0, 14)
            alb = alb * np.where(patch > 0.93, 0.8 + 0.4 * _cell(wx / 3.0 + 0.5, wy / 2.0, 15), 1.0)[:, None]
            period = np.where(style == 1, 12.0, 9.0)
            dash = np.where(style == 1, 6.0, 3.0)
            dashed = _cover(_periodic(along, period), dash / 2, fp)
            white = np.where(style < 2, _cover(lat, 0.06, fp) * dashed, 0)
            white += np.where(prm[:, 5] > 0, _cover(np.abs(lat) - lane, 0.06, fp) * _cover(_periodic(along, 9.0), 1.5, fp), 0)
            white += _cover(np.abs(lat) - edge, 0.07, fp)
            white += _cover(along - zebra, 1.5, fp) * _cover(_periodic(lat, 1.0), 0.25, fp)
            yellow = np.where(style == 2, _cover(np.abs(lat) - 0.12, 0.055, fp), 0)
        else:
            bay = prm[:, 2]
            white = np.where(bay > 0, _cover(_periodic(along, np.maximum(bay, 1)), 0.06, fp), 0)
            yellow = np.zeros(K, dtype=np.float32)
        wear = np.clip(0.75 + 1.5 * _fbm(wx, wy, fp, 13, ((0.1, 0.6), (0.5, 0.6))), 0, 1)
        alb = _mix(alb, np.array((0.72, 0.72, 0.7), np.float32), np.clip(white, 0, 1) * wear * top)
        alb = _mix(alb, np.array((0.7, 0.52, 0.1), np.float32), np.clip(yellow, 0, 1) * wear * top)
        return alb, mirror, gloss

    if mat == PAVING:
        along, lat = prm[:, 1] + lx, prm[:, 0] + ly
        tile = np.maximum(prm[:, 3], 0.1)
        tv = _cell(along / tile, lat / tile, 21)
        joint = np.maximum(_cover(_periodic(along, tile), 0.006, fp), _cover(_periodic(lat, tile), 0.006, fp))
        grain = _fbm(wx, wy, fp, 22, ((0.012, 0.3), (0.04, 0.2), (0.15, 0.1), (2.0, 0.1)))
        vis = np.clip(tile / (2 * fp) - 0.5, 0, 1)
        alb = color * (1 + grain + (tv - 0.5) * 0.25 * vis)[:, None]
        alb = alb * (1 - 0.45 * joint * vis)[:, None]
        kerb = top & (np.abs(lat) - prm[:, 2] >= 0) & (np.abs(lat) - prm[:, 2] < 0.2)
        stone = np.array((0.62, 0.61, 0.6), np.float32) * (1 + _fbm(wx, wy, fp, 23, ((0.01, 0.4), (0.05, 0.2))))[:, None]
        alb = np.where(kerb[:, None], stone, alb)
        side = ~top
        conc = np.array((0.58, 0.57, 0.55), np.float32) * (1 + _fbm(lx + wy, lz, fp, 24, ((0.01, 0.3), (0.04, 0.2), (0.3, 0.1))))[:, None]
        alb = np.where(side[:, None], conc, alb)
        return alb, mirror, gloss

    if mat == GRASS:
        g = _fbm(wx, wy, fp, 31, ((0.012, 0.7), (0.03, 0.5), (0.1, 0.35), (0.5, 0.25), (2.5, 0.25)))
        patch = np.clip((_noise(wx / 4.0, wy / 4.0, 32) - 0.62) * 4, 0, 1)
        alb = _mix(color * (1 + g)[:, None], np.array((0.3, 0.25, 0.16), np.float32) * (1 + g)[:, None], patch * 0.8)
        alb = np.where(top[:, None], alb, np.array((0.25, 0.2, 0.14), np.float32))
        return alb, mirror, gloss

    if mat == GRAVEL:
        g = _fbm(wx, wy, fp, 41, ((0.01, 0.8), (0.03, 0.5), (0.12, 0.2), (1.0, 0.15)))
        return color * (1 + g)[:, None], mirror, gloss

    if mat in (BRICK, PLASTER, CONCRETE):
        along = np.where(face < 2, ly, lx)
        face_half = np.where(face < 2, half[:, 1], half[:, 0])
        z = lz + half[:, 2]  # height above the building's base
        wall_h = 2 * half[:, 2]
        if mat == BRICK:
            bh, bw = 0.075, 0.24
            row = np.floor(z / bh)
            shift = 0.5 * bw * (row % 2)
            bid = _cell((along + shift + seed) / bw, row, 51)
            vis = np.clip(bh / (2 * fp) - 0.5, 0, 1)
            mortar = np.maximum(_cover(_periodic(z, bh), 0.007, fp), _cover(_periodic(along + shift, bw), 0.007, fp))
            wall = color * (1 + (bid - 0.5) * 0.35 * vis + _fbm(along, z, fp, 52, ((0.02, 0.15), (1.0, 0.06))))[:, None]
            wall = _mix(wall, np.array((0.55, 0.53, 0.5), np.float32), mortar * vis * 0.8)
        elif mat == PLASTER:
            wall = color * (1 + _fbm(along + seed, z, fp, 53, ((0.05, 0.015), (0.8, 0.03), (3.0, 0.04), (9.0, 0.03))))[:, None]
            wall = np.where((z < 0.5)[:, None], np.array((0.4, 0.39, 0.37), np.float32), wall)
        else:
            seams = np.maximum(_cover(_periodic(z, 3.0), 0.01, fp), _cover(_periodic(along + seed, 1.5), 0.01, fp))
            wall = color * (1 + _fbm(along + seed, z, fp, 54, ((0.02, 0.2), (0.1, 0.12), (0.6, 0.08), (3.0, 0.06))) - 0.35 * seams)[:, None]
        wall = wall * (0.84 + 0.16 * np.clip(z / 3.0, 0, 1))[:, None]  # weathering near the ground
        spacing, win_w, win_h, floor_h, ground_h, shop = prm.T
        has = spacing > 0  # a wall without window parameters has no windows
        spacing, floor_h = np.where(has, spacing, 1.0), np.where(has, floor_h, 1.0)
        n_cols = np.where(has, np.floor((2 * face_half - 1.0) / spacing), 0)
        a = along + n_cols * spacing / 2
        col = np.floor(a / spacing)
        x_in = a - (col + 0.5) * spacing
        in_cols = (n_cols >= 1) & (col >= 0) & (col < n_cols)
        zf = _periodic(z - ground_h - 0.85 - win_h / 2, floor_h)
        upper = (z > ground_h) & (z < wall_h - 0.7)
        window = in_cols & upper & (np.abs(x_in) < win_w / 2) & (np.abs(zf) < win_h / 2)
        frame = window & ((np.abs(x_in) > win_w / 2 - 0.07) | (np.abs(zf) > win_h / 2 - 0.07))
        shopfront = in_cols & (shop > 0) & (z > 0.45) & (z < ground_h - 0.6) & (np.abs(x_in) < spacing / 2 - 0.25)
        ground_win = in_cols & (shop == 0) & (np.abs(x_in) < win_w / 2) & (np.abs(z - 0.9 - win_h / 2) < win_h / 2)
        door = in_cols & (col == np.floor(_cell(seed, face, 55) * np.maximum(n_cols, 1))) & (np.abs(x_in) < 0.55) & (z < 2.3)
        glass = (window & ~frame) | shopfront | (ground_win & ~door)
        wid = _cell(col + 7.1 * face, np.floor((z - ground_h) / floor_h) + seed, 56)
        inside = np.array((0.06, 0.05, 0.045), np.float32) * (0.5 + 2.5 * wid)[:, None]
        inside = np.where((wid > 0.85)[:, None], np.array((0.5, 0.42, 0.3), np.float32), inside)  # curtains
        walls = face < 4
        band = (z > ground_h - 0.3) & (np.abs(_periodic(z - ground_h + 0.15, floor_h)) < 0.15) & (z < wall_h - 0.5)
        sill = window & ~frame & (np.abs(zf + win_h / 2) < 0.1)
        wall = np.where(band[:, None], wall * np.float32(0.82), wall)
        alb = np.where((walls & glass)[:, None], inside * 0.35 + _GLASS, wall)
        alb = np.where((walls & sill)[:, None], np.array((0.7, 0.69, 0.66), np.float32), alb)
        alb = np.where((walls & frame)[:, None], np.array((0.75, 0.75, 0.72), np.float32), alb)
        alb = np.where((walls & door)[:, None], np.array((0.22, 0.13, 0.08), np.float32), alb)
        mirror = np.where(walls & glass, 0.85, 0.0).astype(np.float32)
        roof = np.array((0.2, 0.19, 0.18), np.float32) * (1 + _fbm(wx, wy, fp, 57, ((0.05, 0.2), (1.0, 0.1))))[:, None]
        alb = np.where(walls[:, None], alb, roof)
        return alb, mirror, gloss

    if mat in (CAR_PAINT, CAR_CABIN, BUS):
        paint = color * (1 + _fbm(lx + seed, lz + ly, fp, 61, ((0.3, 0.02),)))[:, None]
        hx, hy, hz = half.T
        front, rear, sides = face == 0, face == 1, (face == 2) | (face == 3)
        if mat == CAR_PAINT:
            lamp = (front | rear) & (np.abs(ly) > hy - 0.45) & (np.abs(ly) < hy - 0.1) & (lz > hz - 0.2)
            plate = (front | rear) & (np.abs(ly) < 0.26) & (np.abs(lz + 0.02) < 0.06)
            bumper = (face < 4) & (lz < -hz + 0.12)
            seam = sides & np.maximum(_cover(lx - 0.1 * hx, 0.006, fp), _cover(lx + 0.35 * hx, 0.006, fp)).astype(bool)
            alb = np.where(bumper[:, None], np.array((0.05, 0.05, 0.05), np.float32), paint)
            alb = np.where(seam[:, None], paint * 0.4, alb)
            alb = np.where((lamp & front)[:, None], np.array((0.8, 0.8, 0.75), np.float32), alb)
            alb = np.where((lamp & rear)[:, None], np.array((0.55, 0.04, 0.03), np.float32), alb)
            alb = np.where(plate[:, None], np.array((0.8, 0.8, 0.78), np.float32), alb)
            gloss = np.where(bumper, 0.05, 0.5).astype(np.float32)
            mirror = np.where(bumper | lamp | plate, 0.0, 0.06).astype(np.float32)
            return alb, mirror, gloss
        if mat == CAR_CABIN:
            truck = prm[:, 0] > 0
            pillar = (np.abs(lx) > hx - 0.12) | ((np.abs(lx - 0.1 * hx) < 0.06) & ~truck)
            glass_side = sides & ~pillar & (lz > np.where(truck, 0.0, -hz + 0.06)) & (lz < hz - 0.07)
            glass_end = (front | (rear & ~truck)) & (np.abs(ly) < hy - 0.08) & (lz > np.where(truck, -0.1, -hz + 0.05)) & (lz < hz - 0.07)
            glass = glass_side | glass_end
        else:
            z = lz + hz
            pillar = np.abs(_periodic(lx + seed, 1.3)) < 0.08
            glass_side = sides & ~pillar & (z > 0.8) & (z < 2 * hz - 0.35)
            glass_end = front & (np.abs(ly) < hy - 0.12) & (z > 0.7) & (z < 2 * hz - 0.25)
            glass = glass_side | glass_end
            paint = np.where((z < 0.15)[:, None], np.array((0.08, 0.08, 0.08), np.float32), paint)
        alb = np.where(glass[:, None], _GLASS, paint)
        mirror = np.where(glass, 1.0, 0.06).astype(np.float32)
        gloss = np.where(glass, 0.9, 0.5).astype(np.float32)
        return alb, mirror, gloss

    if mat == TIRE:
        rim = (np.sqrt(lx * lx + lz * lz) < 0.55 * half[:, 0]) & (np.abs(s["lnormal"][:, 1]) > 0.5)
        alb = np.where(rim[:, None], np.array((0.45, 0.45, 0.46), np.float32), np.array((0.035, 0.035, 0.035), np.float32))
        return alb, mirror, np.where(rim, 0.4, 0.0).astype(np.float32)

    if mat == BARK:
        u = 0.7 * (lx + ly) + seed
        g = _fbm(u, lz, fp, 71, ((0.02, 0.3), (0.06, 0.3), (0.25, 0.15)))
        streak = _noise(u / 0.03, lz / 0.4, 72) - 0.5
        return color * (1 + g + 0.35 * streak * np.clip(0.03 / fp - 0.5, 0, 1))[:, None], mirror, gloss

    if mat == FOLIAGE:
        n = np.abs(s["lnormal"])
        octaves = ((0.04, 0.9), (0.1, 0.7), (0.3, 0.5), (1.0, 0.3))
        g = (n[:, 0] * _fbm(ly + seed, lz, fp, 81, octaves) + n[:, 1] * _fbm(lx - seed, lz, fp, 82, octaves)
             + n[:, 2] * _fbm(lx, ly + seed, fp, 83, octaves)) / (n.sum(1) + 1e-6)
        clump = np.clip(0.55 + 1.4 * g, 0.12, 1.5)
        height = np.clip(0.5 + 0.5 * lz / half[:, 2], 0, 1)
        ao = 0.45 + 0.55 * height
        yellow = (_cell(lx / 0.5 + seed, lz / 0.5, 84) > 0.9) * 0.3
        alb = color * (clump * ao)[:, None] * (1 + yellow[:, None] * np.array((0.6, 0.3, -0.3), np.float32))
        return alb, mirror, gloss

    if mat == METAL:
        return color * (1 + _fbm(lx + ly + seed, lz, fp, 91, ((0.05, 0.06), (0.5, 0.06))))[:, None], mirror, np.full(K, 0.3, np.float32)

    if mat == SIGN:
        shape, variant = prm[:, 0], prm[:, 1]
        front = s["lnormal"][:, 0] > 0.3
        R = half[:, 1]
        r = np.sqrt(ly * ly + lz * lz) / R
        red, white = np.array((0.62, 0.04, 0.04), np.float32), np.array((0.85, 0.85, 0.83), np.float32)
        blue, black = np.array((0.04, 0.15, 0.5), np.float32), np.array((0.04, 0.04, 0.04), np.float32)
        yellow = np.array((0.8, 0.6, 0.05), np.float32)
        round_red = _mix(np.broadcast_to(white, (K, 3)), red, (r > 0.75).astype(np.float32))
        round_red = np.where(((np.abs(lz) < 0.13 * R) & (np.abs(ly) < 0.55 * R) & (r < 0.7))[:, None], black, round_red)
        round_blue = np.where(((np.abs(ly) < 0.12 * R) & (np.abs(lz) < 0.6 * R) & (r < 0.9))[:, None], white, blue)
        square = np.where(((np.abs(ly) > 0.85 * R) | (np.abs(lz) > 0.85 * R))[:, None], white, blue)
        diamond = np.where(((np.abs(ly) + np.abs(lz)) < 0.8 * R)[:, None], yellow, white)
        alb = np.where((shape == 0)[:, None], np.where((variant == 0)[:, None], round_red, round_blue),
                       np.where((variant == 0)[:, None], square, diamond))
        lamp_on = np.floor(seed) % 3
        lamps = np.stack([np.abs(lz - 0.28 * (1 - k)) for k in range(3)], -1)  # (K, 3)
        which = np.argmin(lamps, -1)
        lit = (lamps.min(-1) < 0.09) & (np.abs(ly) < 0.09)
        lamp_col = np.where((which == lamp_on)[:, None], np.array(((0.9, 0.15, 0.1), (0.9, 0.7, 0.1), (0.2, 0.9, 0.4)), np.float32)[which],
                            np.array((0.1, 0.1, 0.1), np.float32))
        light = np.where(lit[:, None], lamp_col, black * 1.5)
        alb = np.where((shape == 2)[:, None], np.where((face == 0)[:, None], light, black * 2), alb)
        alb = np.where((front | (shape == 2))[:, None], alb, np.array((0.45, 0.45, 0.46), np.float32))
        return alb, mirror, gloss

    if mat in (FENCE_WOOD, FENCE_METAL):
        along = np.where(face < 2, ly, lx) + seed
        z = lz + half[:, 2]
        if mat == FENCE_WOOD:
            board = _cell(along / 0.12, 0.0, 101)
            gap = _cover(_periodic(along, 0.12), 0.008, fp)
            grain = _fbm(along, z, fp, 102, ((0.01, 0.2), (0.2, 0.08)))
            alb = color * ((1 + (board - 0.5) * 0.3 + grain) * (1 - 0.6 * gap))[:, None]
        else:
            bar = _cover(_periodic(along, 0.13), 0.015, fp)
            rail = np.maximum(_cover(z - 2 * half[:, 2] + 0.06, 0.03, fp), _cover(z - 0.12, 0.03, fp))
            alb = color * (0.45 + 0.55 * np.maximum(bar, rail))[:, None]
        return alb, mirror, gloss

    if mat == CLOTH:
        return color * (1 + _fbm(lx + seed, lz + ly, fp, 111, ((0.03, 0.2), (0.15, 0.2))))[:, None], mirror, gloss

    if mat == SKIN:
        hair = (lz > 0.3 * half[:, 2]) | (lx < -0.4 * half[:, 0])
        return np.where(hair[:, None], np.array((0.07, 0.05, 0.04), np.float32), color), mirror, gloss

    if mat == TRUCK_BOX:
        along = np.where(face < 2, ly, lx)
        ribs = _cover(_periodic(along + seed, 0.4), 0.02, fp)
        return color * (1 - 0.12 * ribs + _fbm(along, lz, fp, 121, ((0.5, 0.03), (3.0, 0.04))))[:, None], mirror, np.full(K, 0.2, np.float32)

    raise ValueError(f"unknown material {mat}")


# ----------------------------------------------------------------------------------------
# Light: sky, sun shadows, shading

_SUN_E = np.array((2.3, 2.15, 1.9), np.float32)  # sun irradiance on a surface facing it
_SKY_E = np.array((0.2, 0.23, 0.29), np.float32)  # sky light on an upward surface
_GROUND_E = np.array((0.06, 0.055, 0.05), np.float32)  # light bounced off the ground
_HAZE = np.array((1.25, 1.3, 1.38), np.float32)
_FAR_PLANE_DEPTH = 1000.0  # metres; the ground plane beyond the scene ends here


def _sky(d, sun, look):
    """Sky radiance (K, 3) seen along unit directions d (K, 3); below the horizon: ground."""
    dz = d[:, 2]
    t = np.clip(dz, 0, 1)[:, None]
    w = 1 - (1 - t) ** 3
    col = np.array((1.35, 1.4, 1.5), np.float32) * (1 - w) + np.array((0.42, 0.62, 1.05), np.float32) * w
    up = dz > 0.02
    if np.any(up):
        ds = np.maximum(dz[up], 0.02)
        cu, cv = d[up, 0] / ds, d[up, 1] / ds
        n = _noise(cu * 0.7, cv * 0.7, 201) * 0.6 + _noise(cu * 2.1, cv * 2.1, 202) * 0.3 + _noise(cu * 6, cv * 6, 203) * 0.1
        cover = np.clip((n - 0.75 + 0.35 * look["clouds"]) * 3.0, 0, 1) * np.clip((dz[up] - 0.02) * 8, 0, 1)
        cloud = np.array((1.55, 1.55, 1.58), np.float32) * (0.8 + 0.3 * n)[:, None]
        col[up] = _mix(col[up], cloud, cover * 0.85)
    cos_s = np.clip(d @ sun.astype(np.float32), -1, 1)
    col = col + np.array((1.0, 0.9, 0.7), np.float32) * (0.5 * np.exp((cos_s - 1) * 25) + 30 * np.exp((cos_s - 1) * 4000))[:, None]
    below = np.clip(-dz * 20, 0, 1)[:, None]
    return (col * (1 - below) + np.array((0.16, 0.155, 0.15), np.float32) * below).astype(np.float32)


def _environment(d, sun, look):
    """What mirrors reflect along unit directions d (K, 3): sky above a skyline of
    distant facades and the ground below the horizon."""
    col = _sky(d, sun, look)
    az = np.arctan2(d[:, 1], d[:, 0])
    dz = d[:, 2]
    skyline = 0.08 + 0.3 * _noise(az * 4.0, np.zeros_like(az), 211) + 0.1 * _noise(az * 25.0, np.ones_like(az), 212)
    facade = np.array((0.26, 0.25, 0.24), np.float32) * (0.5 + 0.9 * _noise(az * 12.0, dz * 6.0, 213))[:, None]
    w = np.clip((skyline - dz) * 40, 0, 1) * np.clip(dz * 40 + 1, 0, 1)
    return _mix(col, facade, w)


class _ShadowMap:
    """Orthographic depth map along a light direction, in world-anchored tiles.

    A texel stores h, the largest height along the direction of any occluder
    (non-ground primitive) on the line through it; a point is lit when no occluder
    is higher on its line. Static tiles are cached on the scene; moving objects are
    added per frame. Along the sun it gives cast shadows; straight up it tells which
    ground is roofed over (under cars and crowns) and so dims the sky light there, a
    cheap ambient occlusion.
    """

    N = 256  # texels per tile side

    def __init__(self, scene, frame, name, direction, texel, range_m):
        self.scene, self.name, self.ts, self.range = scene, name, texel, range_m
        L = np.asarray(direction, dtype=np.float64)
        e1 = np.array((-L[1], L[0], 0.0)) if abs(L[2]) < 0.99 else np.array((1.0, 0.0, 0.0))
        e1 /= np.linalg.norm(e1)
        self.L, self.e1, self.e2 = L, e1, np.cross(L, e1)
        if scene._occluders is None:
            scene._occluders = scene.static.take(~np.isin(scene.static.raw, _GROUND_IDS))
        self.static = scene._occluders
        if (name, "bounds") not in scene._map_cache:
            scene._map_cache[(name, "bounds")] = self._bounds(self.static)
        self.static_bounds = scene._map_cache[(name, "bounds")]
        dyn = scene._moving(frame) if len(scene._movers) else _empty_primitives()
        self.dynamic, self.dynamic_bounds = dyn, self._bounds(dyn)
        self.tiles: dict[tuple[int, int], np.ndarray] = {}

    def _bounds(self, prims):
        """Texel-space bounds (a_min, a_max, b_min, b_max) of each primitive: (N, 4)."""
        if len(prims) == 0:
            return np.zeros((0, 4))
        c = prims.corners()  # (N, 8, 3)
        a = (c @ self.e1) / self.ts - 0.5
        b = (c @ self.e2) / self.ts - 0.5
        return np.stack([a.min(1), a.max(1), b.min(1), b.max(1)], -1)  # (N, 4)

    def _render(self, prims, bounds, ta, tb, base):
        N, ts, L = self.N, self.ts, self.L
        i0, j0 = ta * N, tb * N
        a_c, b_c = (i0 + N / 2) * ts, (j0 + N / 2) * ts
        ref = a_c * self.e1 + b_c * self.e2 + (GROUND_Z - b_c * self.e2[2]) / L[2] * L
        top = 150.0
        h_ref = float(ref @ L) + top
        rel = ((np.arange(N) + 0.5 - N / 2) * ts).astype(np.float32)
        origin = tuple((rel[None, :] * self.e1[k] + rel[:, None] * self.e2[k] + top * L[k]).astype(np.float32) for k in range(3))
        dirs = tuple(np.float32(-L[k]) for k in range(3))
        c0 = np.clip(np.floor(bounds[:, 0]) - i0, 0, N).astype(np.int64)
        c1 = np.clip(np.ceil(bounds[:, 1]) + 1 - i0, 0, N).astype(np.int64)
        r0 = np.clip(np.floor(bounds[:, 2]) - j0, 0, N).astype(np.int64)
        r1 = np.clip(np.ceil(bounds[:, 3]) + 1 - j0, 0, N).astype(np.int64)
        keep = np.nonzero((c1 > c0) & (r1 > r0))[0]
        t_best = (h_ref - base).astype(np.float32) if base is not None else np.full((N, N), np.inf, np.float32)
        pid = np.full((N, N), -1, np.int32)
        rects = np.stack([keep, r0[keep], r1[keep], c0[keep], c1[keep]], 1)  # (M, 5)
        _cast(prims, ref, rects, origin, dirs, t_best, pid, 0.0)
        return (h_ref - t_best).astype(np.float32)

    def tile(self, ta, tb):
        key = (ta, tb)
        if key in self.tiles:
            return self.tiles[key]
        cache = self.scene._map_cache
        if (self.name, ta, tb) not in cache:
            cache[(self.name, ta, tb)] = self._render(self.static, self.static_bounds, ta, tb, None)
        h = cache[(self.name, ta, tb)]
        N, db = self.N, self.dynamic_bounds
        hit = (db[:, 1] >= ta * N) & (db[:, 0] < (ta + 1) * N) & (db[:, 3] >= tb * N) & (db[:, 2] < (tb + 1) * N)
        if np.any(hit):
            h = self._render(self.dynamic, np.where(hit[:, None], db, np.array((1e12, -1e12, 1e12, -1e12))), ta, tb, h)
        self.tiles[key] = h
        return h

    def visibility(self, points, normals, ndl):
        """Fraction (K,) in [0, 1] of sunlight reaching points (K, 3) with normals (K, 3)
        (percentage-closer filtering of the 4 nearest texels)."""
        if len(points) == 0:
            return np.zeros(0, np.float32)
        q = points + normals * 0.05
        fa, fb = (q @ self.e1) / self.ts - 0.5, (q @ self.e2) / self.ts - 0.5
        ia, ib = np.floor(fa).astype(np.int64), np.floor(fb).astype(np.int64)
        wa, wb = (fa - ia).astype(np.float32), (fb - ib).astype(np.float32)
        h = (q @ self.L).astype(np.float32)
        tan = np.sqrt(np.maximum(1 - ndl * ndl, 0)) / np.maximum(ndl, 1e-3)
        h = h + np.float32(0.04) + self.ts * 0.7 * np.clip(tan, 0, 4)
        N = self.N
        ta0, tb0 = int(ia.min()) // N, int(ib.min()) // N
        na, nb = (int(ia.max()) + 1) // N - ta0 + 1, (int(ib.max()) + 1) // N - tb0 + 1
        need = np.zeros(na * nb, dtype=np.int64)
        for da in (0, 1):
            for db in (0, 1):
                need += np.bincount(((ia + da) // N - ta0) * nb + (ib + db) // N - tb0, minlength=na * nb)
        mosaic = np.full((nb * N, na * N), -np.inf, dtype=np.float32)
        for k in np.nonzero(need)[0].tolist():
            a_, b_ = divmod(k, nb)
            mosaic[b_ * N:(b_ + 1) * N, a_ * N:(a_ + 1) * N] = self.tile(a_ + ta0, b_ + tb0)
        ja, jb = ia - ta0 * N, ib - tb0 * N
        vis = ((mosaic[jb, ja] <= h) * ((1 - wa) * (1 - wb)) + (mosaic[jb, ja + 1] <= h) * (wa * (1 - wb))
               + (mosaic[jb + 1, ja] <= h) * ((1 - wa) * wb) + (mosaic[jb + 1, ja + 1] <= h) * (wa * wb))
        return vis


def _shade(prims, p, world, normal, local, face, view, dist, fp, sun, look, shadow):
    """Outgoing radiance (K, 3) of K surface points (see `_albedo` for the inputs);
    `shadow` is the pair of `_ShadowMap` (sun, sky)."""
    K = len(p)
    albedo = np.empty((K, 3), np.float32)
    mirror = np.empty(K, np.float32)
    gloss = np.empty(K, np.float32)
    mat = prims.material[p]
    order = np.argsort(mat, kind="stable")
    bounds = np.searchsorted(mat[order], np.arange(mat.max() + 2)) if K else []
    yaw = prims.yaw[p]
    co, si = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    lnormal = np.stack([co * normal[:, 0] + si * normal[:, 1], -si * normal[:, 0] + co * normal[:, 1], normal[:, 2]], -1)  # (K, 3)
    for m in range(len(bounds) - 1):
        idx = order[bounds[m]:bounds[m + 1]]
        if len(idx) == 0:
            continue
        q = p[idx]
        s = {"world": world[idx], "local": local[idx], "face": face[idx], "lnormal": lnormal[idx],
             "color": prims.color[q], "params": prims.params[q], "half": prims.half[q].astype(np.float32),
             "seed": prims.seed[q], "fp": fp[idx]}
        albedo[idx], mirror[idx], gloss[idx] = _albedo(m, s)
    sun_map, sky_map = shadow
    sun32 = sun.astype(np.float32)
    ndl = normal @ sun32
    lit = np.zeros(K, np.float32)
    front = np.nonzero((ndl > 0) & (dist < sun_map.range))[0]
    lit[front] = sun_map.visibility(world[front], normal[front], ndl[front])
    far = np.nonzero((ndl > 0) & (dist >= sun_map.range))[0]
    lit[far] = 1.0
    nz = normal[:, 2:3]
    z_obj = (local[:, 2] + prims.half[p, 2].astype(np.float32))
    ao = np.where(np.abs(normal[:, 2]) < 0.5, 0.55 + 0.45 * np.clip(z_obj / 1.2, 0, 1), 1.0).astype(np.float32)
    up = np.nonzero((normal[:, 2] > 0.5) & (dist < sky_map.range))[0]
    ao[up] *= 0.3 + 0.7 * sky_map.visibility(world[up], normal[up], normal[up, 2])
    ambient = (_SKY_E * (0.5 + 0.5 * nz) + _GROUND_E * (0.5 - 0.5 * nz)) * ao[:, None]
    direct = _SUN_E * (np.maximum(ndl, 0) * lit)[:, None]
    rad = albedo * (ambient + direct)
    cos_v = np.clip(-(view * normal).sum(1), 0, 1)
    refl = view + 2 * cos_v[:, None] * normal
    fresnel = 0.12 + 0.88 * (1 - cos_v) ** 5
    env = _environment(refl, sun, look)
    rad += (mirror * fresnel)[:, None] * env
    half_v = sun32 - view
    half_v /= np.linalg.norm(half_v, axis=1, keepdims=True) + 1e-6
    spec = np.maximum((half_v * normal).sum(1), 0) ** 80
    rad += (gloss * spec * lit * 6.0)[:, None] * _SUN_E
    return rad


def _camera(scene, frame, key, size):
    """World position and rays of camera `key` ("P2"/"P3") at `frame`.

    Returns:
        eye: float64 (3,) camera centre (world); rot: float64 (3, 3) camera-to-world
        rotation; K: (3, 3) intrinsics; dirs: 3-tuple of float32 (H, W) world directions
        K^-1 [u, v, 1] rotated (their camera-z component is 1, so a hit distance along them
        is the depth).
    """
    calib = kitti.sequence_00_calibration()
    K, t = split_projection(calib[key])
    world_from_cam0 = scene.lidar_poses[frame] @ np.linalg.inv(calib["Tr"])
    rot = world_from_cam0[:3, :3]
    eye = world_from_cam0[:3, :3] @ (-t) + world_from_cam0[:3, 3]
    W, H = size
    xn = ((np.arange(W) - K[0, 2]) / K[0, 0])[None, :]
    yn = ((np.arange(H) - K[1, 2]) / K[1, 1])[:, None]
    dirs = tuple((rot[k, 0] * xn + rot[k, 1] * yn + rot[k, 2]).astype(np.float32) for k in range(3))
    return eye, rot, K, dirs


def _render_camera(scene, prims, frame, key, cfg, shadow):
    """Linear radiance (H, W, 3) and depth (H, W) of one camera."""
    W, H = cfg.image_size
    eye, rot, K, dirs = _camera(scene, frame, key, cfg.image_size)
    reach = np.linalg.norm(prims.center - eye, axis=1) - np.linalg.norm(prims.half, axis=1)
    cand = np.nonzero(reach < cfg.render_distance)[0]
    rects = _pinhole_rects(prims, cand, eye, rot, K, cfg.image_size)
    plane_z = GROUND_Z - 0.02 - eye[2]
    with np.errstate(divide="ignore"):
        t_plane = np.where(dirs[2] < 0, plane_z / dirs[2], np.inf).astype(np.float32)
    t_plane[t_plane > _FAR_PLANE_DEPTH] = np.inf  # a fraction of a degree below the horizon: sky
    t_best = t_plane.copy()
    pid = np.where(np.isfinite(t_plane), -2, -1).astype(np.int32)
    _cast(prims, eye, rects, (0.0, 0.0, 0.0), dirs, t_best, pid, 0.05)

    flat_pid, flat_t = pid.reshape(-1), t_best.reshape(-1)  # (H*W,)
    d = np.stack([a.reshape(-1) for a in dirs], -1)  # (H*W, 3)
    norm = np.linalg.norm(d, axis=1)
    view = d / norm[:, None]
    rad = np.empty((H * W, 3), np.float32)
    sky = np.nonzero(flat_pid == -1)[0]
    rad[sky] = _sky(view[sky], scene.sun, scene.look)

    hit = np.nonzero(flat_pid >= 0)[0]
    p, t = flat_pid[hit], flat_t[hit]
    rel = d[hit] * t[:, None]
    local, face, normal = _surface(prims, eye, p, t, (0.0, 0.0, 0.0), tuple(d[hit, k] for k in range(3)))
    world = eye + rel.astype(np.float64)
    dist = t * norm[hit]
    cos_v = np.clip(np.abs((view[hit] * normal).sum(1)), 0.25, 1)
    fp = (dist / K[0, 0] / cos_v).astype(np.float32)
    rad[hit] = _shade(prims, p, world, normal, local, face, view[hit], dist, fp, scene.sun, scene.look, shadow)

    ground = np.nonzero(flat_pid == -2)[0]
    if len(ground):
        gw = eye + d[ground].astype(np.float64) * flat_t[ground, None]
        gdist = flat_t[ground] * norm[ground]
        gfp = (gdist / K[0, 0] / np.clip(np.abs(view[ground, 2]), 0.25, 1)).astype(np.float32)
        g = _fbm(gw[:, 0], gw[:, 1], gfp, 301, ((0.05, 0.4), (0.3, 0.3), (2.0, 0.3), (10.0, 0.3)))
        alb = np.array((0.2, 0.24, 0.13), np.float32) * (1 + g)[:, None]
        rad[ground] = alb * (_SKY_E + _SUN_E * np.float32(max(scene.sun[2], 0)))
        dist = np.concatenate([dist, gdist])
        hit = np.concatenate([hit, ground])
    haze = 1 - np.exp(-dist / (700.0 / scene.look["haze"]))
    rad[hit] = _mix(rad[hit], _HAZE, haze.astype(np.float32))
    depth = np.where(flat_pid != -1, flat_t, 0).astype(np.float32).reshape(H, W)  # (H, W)
    return rad.reshape(H, W, 3), depth  # (H, W, 3)


def _blur(img, sigma):
    """Separable Gaussian blur of an (H, W, C) image, edges extended (numpy only)."""
    if sigma <= 0:
        return img
    r = max(1, int(math.ceil(2.5 * sigma)))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k = (k / k.sum()).astype(np.float32)
    H, W = img.shape[:2]
    pad = np.pad(img, ((0, 0), (r, r), (0, 0)), mode="edge")
    out = sum(k[i] * pad[:, i:i + W] for i in range(2 * r + 1))
    pad = np.pad(out, ((r, r), (0, 0), (0, 0)), mode="edge")
    return sum(k[i] * pad[i:i + H] for i in range(2 * r + 1))


def _sensor(rad, gain, exposure, rng, cfg):
    """Linear radiance (H, W, 3) -> uint8 RGB: gain, tone curve and gamma, vignetting,
    signal-dependent sensor noise, then a Gaussian blur that stands for the lens and the
    camera's demosaicing (which also correlates the noise of neighbouring pixels)."""
    H, W = rad.shape[:2]
    y = 1 - np.exp(-1.25 * rad * np.float32(gain * exposure))
    u = np.arange(W, dtype=np.float32) / (W - 1) - 0.5
    v = np.arange(H, dtype=np.float32) / (H - 1) - 0.5
    vignette = 1 - 0.25 * (u[None, :] ** 2 + (v[:, None] * 0.6) ** 2)
    dn = 255.0 * np.power(np.clip(y * vignette[..., None], 0, 1), 1 / 2.2)
    sigma = cfg.noise_sigma * np.sqrt(0.35 + 0.65 * dn.mean(-1, keepdims=True) / 128.0)
    noise = rng.standard_normal((H, W, 1), dtype=np.float32) + 0.25 * rng.standard_normal((H, W, 3), dtype=np.float32)
    dn = _blur(dn + sigma * noise, cfg.blur_sigma)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)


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
    cfg = config or SynthConfig()
    if not 0 <= frame < len(scene.lidar_poses):
        raise ValueError(f"render_frame: frame {frame} outside 0..{len(scene.lidar_poses) - 1}")
    prims = scene.primitives(frame)
    shadow = (_ShadowMap(scene, frame, "sun", scene.sun, cfg.shadow_texel, cfg.shadow_range),
              _ShadowMap(scene, frame, "sky", (0.0, 0.0, 1.0), 0.25, cfg.shadow_range))
    left_rad, depth = _render_camera(scene, prims, frame, "P2", cfg, shadow)
    right_rad, _ = _render_camera(scene, prims, frame, "P3", cfg, shadow)
    rng_l, rng_r = (np.random.default_rng(s) for s in
                    np.random.SeedSequence([scene.seed, scene.sequence_id, 1, frame]).spawn(2))
    jitter = 1 + 0.005 * np.sin(0.7 * frame + scene.sequence_id)
    left = _sensor(left_rad, 1.0, scene.look["exposure"], rng_l, cfg)
    right = _sensor(right_rad, scene.gain * jitter, scene.look["exposure"], rng_r, cfg)
    return left, right, depth


# ----------------------------------------------------------------------------------------
# LiDAR and ground truth


def _beams(cfg):
    """Elevations (B,) and unit directions of a sweep in the sensor frame: 3 x float32 (B, A)."""
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    el = np.linspace(top, bottom, cfg.lidar_beams)
    az = -math.pi + (np.arange(cfg.lidar_azimuth_steps) + 0.5) * (2 * math.pi / cfg.lidar_azimuth_steps)
    ce = np.cos(el)[:, None]
    dirs = (ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], np.sin(el)[:, None] * np.ones_like(az)[None, :])
    return el, tuple(d.astype(np.float32) for d in dirs)


def _panorama_rects(prims, pos, yaw, cfg):
    """(beam, azimuth) rectangles of a sweep from `pos` (world) heading `yaw` that each
    primitive's bounding box can cover: int (M, 5) rows (primitive, r0, r1, c0, c1)."""
    B, A = cfg.lidar_beams, cfg.lidar_azimuth_steps
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    d_el = (top - bottom) / (B - 1)
    d_az = 2 * math.pi / A
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    px, py = pos[0] - prims.center[:, 0], pos[1] - prims.center[:, 1]
    lx, ly = c * px + s * py, -s * px + c * py  # sensor in each primitive's axes
    hx, hy = prims.half[:, 0], prims.half[:, 1]
    d_min = np.hypot(np.maximum(np.abs(lx) - hx, 0), np.maximum(np.abs(ly) - hy, 0))
    foot = prims.corners()[:, [0, 2, 4, 6], :2] - pos[:2]  # (N, 4, 2)
    d_max = np.sqrt((foot ** 2).sum(-1)).max(1)
    near = d_min < cfg.lidar_max_range
    inside = (np.abs(lx) <= hx + 0.3) & (np.abs(ly) <= hy + 0.3)
    az = np.arctan2(foot[..., 1], foot[..., 0]) - yaw  # (N, 4)
    rel = np.angle(np.exp(1j * (az - az[:, :1])))
    lo_az, hi_az = az[:, 0] + rel.min(1), az[:, 0] + rel.max(1)
    c0 = np.floor((lo_az + math.pi) / d_az - 0.5).astype(np.int64)
    c1 = np.ceil((hi_az + math.pi) / d_az - 0.5).astype(np.int64) + 1
    shift = np.floor_divide(c0, A) * A  # bring c0 into [0, A)
    c0, c1 = c0 - shift, c1 - shift
    c0 = np.where(inside, 0, c0)
    c1 = np.where(inside, A, c1)
    z_lo = prims.center[:, 2] - prims.half[:, 2] - pos[2]
    z_hi = prims.center[:, 2] + prims.half[:, 2] - pos[2]
    d_lo, d_hi = np.where(inside, 0.0, d_min), d_max
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, d_lo, d_hi))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, d_lo, d_hi))
    r0 = np.clip(np.floor((top - el_hi) / d_el), 0, B).astype(np.int64)
    r1 = np.clip(np.ceil((top - el_lo) / d_el) + 1, 0, B).astype(np.int64)
    idx = np.arange(len(prims))
    ok = near & (r1 > r0)
    first = np.stack([idx, r0, r1, c0, np.minimum(c1, A)], 1)[ok]  # (M, 5)
    wrap = ok & (c1 > A)
    second = np.stack([idx, r0, r1, np.zeros_like(c0), c1 - A], 1)[wrap]  # (M', 5)
    return np.concatenate([first, second])


def _sweep(prims, pose, cfg):
    """Ranges (B, A) float32 of one LiDAR sweep from `pose` (world from LiDAR, 4 x 4).

    Beams without a return within lidar_max_range hold inf; returns closer than
    lidar_min_range are not seen.
    """
    _, dirs_s = _beams(cfg)
    R = pose[:3, :3]
    dirs = tuple((R[k, 0] * dirs_s[0] + R[k, 1] * dirs_s[1] + R[k, 2] * dirs_s[2]).astype(np.float32) for k in range(3))
    pos = pose[:3, 3]
    rects = _panorama_rects(prims, pos, math.atan2(R[1, 0], R[0, 0]), cfg)
    shape = dirs[0].shape
    t_best = np.full(shape, cfg.lidar_max_range, np.float32)
    pid = np.full(shape, -1, np.int32)
    _cast(prims, pos, rects, (0.0, 0.0, 0.0), dirs, t_best, pid, cfg.lidar_min_range)
    return np.where(pid >= 0, t_best, np.inf).astype(np.float32)


def lidar_sweep(scene: Scene, frame: int, config: SynthConfig | None = None, sensor_frame: int | None = None):
    """The simulated 64-beam sweep (HDL-64E-like) seen at `frame`.

    Args:
        scene: `Scene`.
        frame: int giving the frame whose objects are swept (moving objects frozen there).
        config: `SynthConfig` (beams, elevations, azimuth steps, ranges).
        sensor_frame: int giving the frame whose pose the sensor has (default `frame`).

    Returns:
        float32 array of shape (B, A) giving the range in metres of each beam (rows from
        the top ring down, columns from azimuth -180 degrees, counter-clockwise seen from
        above), inf where a beam has no return.
    """
    cfg = config or SynthConfig()
    sensor = frame if sensor_frame is None else sensor_frame
    for name, f in (("frame", frame), ("sensor_frame", sensor)):
        if not 0 <= f < len(scene.lidar_poses):
            raise ValueError(f"lidar_sweep: {name} {f} outside 0..{len(scene.lidar_poses) - 1}")
    return _sweep(scene.primitives(frame), scene.lidar_poses[sensor], cfg)


def _grid_axes():
    """Voxel-centre coordinates along x, y, z of the SSC grid (LiDAR frame, metres)."""
    return tuple(
        (kitti.VOX_ORIGIN[a] + (np.arange(n) + 0.5) * kitti.VOXEL_SIZE).astype(np.float32)
        for a, n in enumerate(kitti.GRID_SHAPE)
    )


def _observed(ranges, sensor_from_grid, cfg):
    """Voxels (X, Y, Z) bool that a sweep observes: the nearest beam (in elevation and
    azimuth) passes within half a voxel diagonal of the centre, before its return plus
    half a voxel. `sensor_from_grid` (4 x 4) maps grid (LiDAR-frame) points to the sweep's
    sensor frame; `ranges` (B, A) are the sweep's returns."""
    xs, ys, zs = _grid_axes()
    R, t = sensor_from_grid[:3, :3].astype(np.float32), sensor_from_grid[:3, 3].astype(np.float32)
    q = [R[k, 0] * xs[:, None, None] + R[k, 1] * ys[None, :, None] + R[k, 2] * zs[None, None, :] + t[k] for k in range(3)]
    r2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2]
    r = np.sqrt(r2)
    B, A = ranges.shape
    top, bottom = (math.radians(a) for a in cfg.lidar_elevation)
    d_el = (top - bottom) / (B - 1)
    i = np.rint((top - np.arcsin(np.clip(q[2] / np.maximum(r, 1e-6), -1, 1))) / d_el).astype(np.int64)
    j = np.floor((np.arctan2(q[1], q[0]) + math.pi) / (2 * math.pi / A)).astype(np.int64) % A
    ok = (i >= 0) & (i < B)
    i = np.clip(i, 0, B - 1)
    _, dirs = _beams(cfg)
    along = q[0] * dirs[0][i, j] + q[1] * dirs[1][i, j] + q[2] * dirs[2][i, j]
    rv = 0.5 * kitti.VOXEL_SIZE
    reach = np.where(np.isfinite(ranges), ranges, cfg.lidar_max_range)[i, j]
    return ok & (r2 - along * along <= 3 * rv * rv) & (along <= reach + rv) & (along > 0)


def _returns(ranges, grid_from_sensor, cfg, rng):
    """Return points float32 (N, 3) of a sweep in the grid's LiDAR frame, with range noise."""
    _, dirs = _beams(cfg)
    hit = np.isfinite(ranges)
    r = ranges[hit]
    if cfg.lidar_noise > 0:
        r = r + rng.normal(0, cfg.lidar_noise, r.shape).astype(np.float32)
    p = [d[hit] * r for d in dirs]
    R, t = grid_from_sensor[:3, :3], grid_from_sensor[:3, 3]
    return np.stack([R[k, 0] * p[0] + R[k, 1] * p[1] + R[k, 2] * p[2] + t[k] for k in range(3)], -1).astype(np.float32)  # (N, 3)


_RANK = {raw: rank for rank, raw in enumerate(LABEL_PRIORITY)}


def _labels(prims, pose):
    """Raw ids uint16 (X, Y, Z) of the solid occupancy in the LiDAR frame of `pose`.

    A voxel takes the raw id of every primitive that overlaps it; where several do, the
    one first in `LABEL_PRIORITY` wins (primitives are written from the last rank to the
    first). Boxes: separating-axis test of two boxes that differ by a yaw; cylinders:
    exact square-circle test; ellipsoids: a first-order distance estimate against the
    voxel's extent along the surface normal.
    """
    X, Y, Z = kitti.GRID_SHAPE
    hv = 0.5 * kitti.VOXEL_SIZE
    inv = np.linalg.inv(pose)
    R, t = inv[:3, :3], inv[:3, 3]
    center = prims.center @ R.T + t  # (N, 3)
    yaw = prims.yaw - math.atan2(pose[1, 0], pose[0, 0])
    corners = prims.corners() @ R.T + t  # (N, 8, 3)
    origin = np.array(kitti.VOX_ORIGIN)
    lo = np.floor((corners.min(1) - origin) / kitti.VOXEL_SIZE).astype(np.int64)
    hi = np.floor((corners.max(1) - origin) / kitti.VOXEL_SIZE).astype(np.int64) + 1
    lo, hi = np.maximum(lo, 0), np.minimum(hi, (X, Y, Z))
    inside = np.nonzero((hi > lo).all(1))[0]
    rank = np.array([_RANK[int(r)] for r in prims.raw[inside]], dtype=np.int64)
    order = inside[np.lexsort((inside, -rank))]  # last rank first, stable
    xs, ys, zs = _grid_axes()
    label = np.zeros((X, Y, Z), dtype=np.uint16)
    for p in order.tolist():
        (i0, j0, k0), (i1, j1, k1) = lo[p], hi[p]
        dx = xs[i0:i1, None, None] - np.float32(center[p, 0])
        dy = ys[None, j0:j1, None] - np.float32(center[p, 1])
        dz = zs[None, None, k0:k1] - np.float32(center[p, 2])
        hx, hy, hz = prims.half[p]
        c, s = math.cos(yaw[p]), math.sin(yaw[p])
        kind = prims.kind[p]
        z_ok = np.abs(dz) < hv + hz - 1e-4
        if kind == BOX:
            ac, as_ = abs(c), abs(s)
            mask = ((np.abs(dx) < hv + hx * ac + hy * as_ - 1e-4) & (np.abs(dy) < hv + hx * as_ + hy * ac - 1e-4)
                    & (np.abs(c * dx + s * dy) < hx + hv * (ac + as_) - 1e-4)
                    & (np.abs(-s * dx + c * dy) < hy + hv * (ac + as_) - 1e-4) & z_ok)
        elif kind == CYLINDER:
            ex, ey = np.maximum(np.abs(dx) - hv, 0), np.maximum(np.abs(dy) - hv, 0)
            mask = (ex * ex + ey * ey < hx * hx) & z_ok
        else:
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            k0_ = np.sqrt((lx / hx) ** 2 + (ly / hy) ** 2 + (dz / hz) ** 2)
            gx, gy, gz = lx / hx ** 2, ly / hy ** 2, dz / hz ** 2
            k1_ = np.maximum(np.sqrt(gx * gx + gy * gy + gz * gz), 1e-9)
            dist = k0_ * (k0_ - 1) / k1_
            nx, ny = (c * gx - s * gy) / k1_, (s * gx + c * gy) / k1_
            mask = dist < hv * (np.abs(nx) + np.abs(ny) + np.abs(gz / k1_))
        label[i0:i1, j0:j1, k0:k1][mask] = prims.raw[p]
    return label


@dataclass
class GroundTruth:
    """SSC ground truth of one frame, on the 256 x 256 x 32 grid of its LiDAR frame.

    label: uint16 (X, Y, Z) raw SemanticKITTI ids (0 = empty).
    invalid: bool (X, Y, Z) voxels no sweep (current or future) observes.
    occluded: bool (X, Y, Z) voxels the current sweep does not observe.
    bin: bool (X, Y, Z) voxels holding a return of the current sweep.
    points: float32 (N, 3) the current sweep's returns (LiDAR frame, metres).
    """

    label: np.ndarray
    invalid: np.ndarray
    occluded: np.ndarray
    bin: np.ndarray
    points: np.ndarray = field(repr=False)


def ground_truth(scene: Scene, frame: int, config: SynthConfig | None = None) -> GroundTruth:
    """Labels, visibility masks and the voxelized sweep of one frame.

    Moving objects are frozen at `frame` for every sweep (the current one and the
    `future_sweeps` ones from the poses of frames frame + k * future_stride).

    Args:
        scene: `Scene` from `make_scene`.
        frame: int in 0..scene.n_frames-1 giving the frame index.
        config: `SynthConfig` (LiDAR resolution, future sweeps, range noise).

    Returns:
        `GroundTruth` with label, invalid, occluded and bin arrays of shape (256, 256, 32).
    """
    cfg = config or SynthConfig()
    if not 0 <= frame < len(scene.lidar_poses):
        raise ValueError(f"ground_truth: frame {frame} outside 0..{len(scene.lidar_poses) - 1}")
    prims = scene.primitives(frame)
    pose = scene.lidar_poses[frame]
    label = _labels(prims, pose)
    rng = np.random.default_rng(np.random.SeedSequence([scene.seed, scene.sequence_id, 2, frame]))
    ranges = _sweep(prims, pose, cfg)
    points = _returns(ranges, np.eye(4), cfg, rng)
    occupied = voxelize(points)
    seen_now = _observed(ranges, np.eye(4), cfg) | occupied
    seen = seen_now.copy()
    inv = np.linalg.inv(pose)
    for k in range(1, cfg.future_sweeps + 1):
        later = scene.lidar_poses[min(frame + k * cfg.future_stride, len(scene.lidar_poses) - 1)]
        r_k = _sweep(prims, later, cfg)
        seen |= _observed(r_k, np.linalg.inv(later) @ pose, cfg)
        seen |= voxelize(_returns(r_k, inv @ later, replace(cfg, lidar_noise=0.0), rng))
    return GroundTruth(label=label, invalid=~seen, occluded=~seen_now, bin=occupied, points=points)


# ----------------------------------------------------------------------------------------
# Writing sequences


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
    seq = kitti.sequence_dir(out_root, int(sequence_id))
    scene = make_scene(seed, sequence_id, n_frames, cfg)
    kitti.write_calib(seq / "calib.txt", calib)
    kitti.write_poses(seq / "poses.txt", scene.camera_poses())
    times = "".join(f"{FRAME_DT * f:.6e}\n" for f in range(n_frames))
    (seq / "times.txt").write_text(times)
    rendered = range(0, n_frames, kitti.LABELLED_EVERY if labelled_only else 1)
    for f in tqdm(rendered, desc=f"sequence {int(sequence_id):02d}", disable=not progress, unit="frame"):
        name = kitti.frame_name(f)
        left, right, depth = render_frame(scene, f, cfg)
        kitti.write_image(seq / "image_2" / f"{name}.png", left)
        kitti.write_image(seq / "image_3" / f"{name}.png", right)
        if f % kitti.LABELLED_EVERY == 0:
            kitti.write_depth(seq / "depth_true" / f"{name}.npy", depth, dtype=np.float16)
            gt = ground_truth(scene, f, cfg)
            kitti.write_label(seq / "voxels" / f"{name}.label", gt.label)
            kitti.write_bin(seq / "voxels" / f"{name}.bin", gt.bin)
            kitti.write_bin(seq / "voxels" / f"{name}.invalid", gt.invalid)
            kitti.write_bin(seq / "voxels" / f"{name}.occluded", gt.occluded)
            if stereo:  # on the pixels just written: PNG is lossless
                kitti.write_depth(seq / "depth" / f"{name}.npy", stereo_depth(left, right, calib["P2"], calib["P3"]))
    return seq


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
