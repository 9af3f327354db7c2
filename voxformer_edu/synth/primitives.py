"""The world's building blocks: boxes, cylinders and ellipsoids (`Primitives`, a structure
of arrays), their materials, and ray casting against them.

Rays are given by components that are either scalars (shared by all rays) or float32
arrays (one value per ray), in coordinates relative to a reference point so that float32
keeps millimetre precision far from the world origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from voxformer_edu import kitti

__all__ = [
    "BOX", "CYLINDER", "ELLIPSOID",
    "ASPHALT", "PARKING", "PAVING", "GRASS", "GRAVEL", "BRICK", "PLASTER", "CONCRETE", "CAR_PAINT", "CAR_CABIN",
    "TIRE", "BARK", "FOLIAGE", "METAL", "SIGN", "FENCE_WOOD", "FENCE_METAL", "CLOTH", "SKIN", "BUS", "TRUCK_BOX",
    "N_PARAMS", "Primitives", "PrimitiveBuilder", "empty_primitives", "cast_rays", "surface_at", "pinhole_rects",
]

BOX, CYLINDER, ELLIPSOID = 0, 1, 2  # primitive kinds

# Materials: how a surface looks. Plain integers; `materials.material_albedo` looks them up.
(
    ASPHALT, PARKING, PAVING, GRASS, GRAVEL, BRICK, PLASTER, CONCRETE, CAR_PAINT, CAR_CABIN,
    TIRE, BARK, FOLIAGE, METAL, SIGN, FENCE_WOOD, FENCE_METAL, CLOTH, SKIN, BUS, TRUCK_BOX,
) = range(21)
N_PARAMS = 6  # material parameters per primitive (meaning depends on the material)

_FIELDS = ("kind", "center", "half", "yaw", "raw", "material", "color", "params", "seed", "owner")


# ----------------------------------------------------------------------------------------
# Primitives (structure of arrays)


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
        builder = PrimitiveBuilder(np.random.default_rng(0))
        builder.add(kind, tuple(center), tuple(half), float(yaw), raw, material, tuple(color))
        return builder.build()

    def take(self, idx) -> "Primitives":
        """The primitives at integer or boolean index `idx`."""
        return Primitives(*(getattr(self, f)[idx] for f in _FIELDS))

    @staticmethod
    def concat(parts: list["Primitives"]) -> "Primitives":
        return Primitives(*(np.concatenate([getattr(part, f) for part in parts]) for f in _FIELDS))

    def corners(self) -> np.ndarray:
        """Corners of each primitive's bounding box: float64 (N, 8, 3), metres."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        local = signs[None] * self.half[:, None, :]  # (N, 8, 3)
        cos_yaw, sin_yaw = np.cos(self.yaw)[:, None], np.sin(self.yaw)[:, None]
        x = cos_yaw * local[..., 0] - sin_yaw * local[..., 1] + self.center[:, None, 0]
        y = sin_yaw * local[..., 0] + cos_yaw * local[..., 1] + self.center[:, None, 1]
        z = local[..., 2] + self.center[:, None, 2]
        return np.stack([x, y, z], -1)  # (N, 8, 3)


class PrimitiveBuilder:
    """Collects primitives row by row, then freezes them into `Primitives`.

    Every row draws its texture offset from `rng`, so the order in which objects are
    added is part of the scene's seed.
    """

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []

    def add(self, kind, center, half, yaw, raw, material, color, params=(), owner=-1):
        row_params = np.zeros(N_PARAMS, dtype=np.float32)
        row_params[: len(params)] = params
        self.rows.append((kind, center, half, yaw, raw, material, color, row_params, self.rng.uniform(0, 100), owner))

    def box(self, center, half, yaw, raw, material, color, params=(), owner=-1):
        self.add(BOX, center, half, yaw, raw, material, color, params, owner)

    def cylinder(self, center, radius, half_height, raw, material, color, params=(), owner=-1):
        self.add(CYLINDER, center, (radius, radius, half_height), 0.0, raw, material, color, params, owner)

    def ellipsoid(self, center, radii, yaw, raw, material, color, params=(), owner=-1):
        self.add(ELLIPSOID, center, radii, yaw, raw, material, color, params, owner)

    def build(self) -> Primitives:
        if not self.rows:
            return empty_primitives()
        columns = list(zip(*self.rows))
        return Primitives(
            kind=np.array(columns[0], dtype=np.int8),
            center=np.array(columns[1], dtype=np.float64).reshape(-1, 3),  # (N, 3)
            half=np.array(columns[2], dtype=np.float64).reshape(-1, 3),  # (N, 3)
            yaw=np.array(columns[3], dtype=np.float64),
            raw=np.array(columns[4], dtype=np.uint16),
            material=np.array(columns[5], dtype=np.int16),
            color=np.array(columns[6], dtype=np.float32).reshape(-1, 3),  # (N, 3)
            params=np.array(columns[7], dtype=np.float32).reshape(-1, N_PARAMS),  # (N, N_PARAMS)
            seed=np.array(columns[8], dtype=np.float32),
            owner=np.array(columns[9], dtype=np.int32),
        )


def empty_primitives() -> Primitives:
    """No primitives, with every field's dtype and trailing shape."""
    return Primitives(
        np.zeros(0, np.int8), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint16),
        np.zeros(0, np.int16), np.zeros((0, 3), np.float32), np.zeros((0, N_PARAMS), np.float32),
        np.zeros(0, np.float32), np.zeros(0, np.int32),
    )


# ----------------------------------------------------------------------------------------
# Ray casting

# corner pairs (indices into `Primitives.corners`) joined by the 12 edges of a box
_BOX_EDGES = np.array(
    [(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5), (2, 6), (3, 7)]
)


def _window(component, window):
    """The rays of `window` of one ray component: a scalar is shared by all rays."""
    return component[window] if isinstance(component, np.ndarray) else component


def _to_local(origin, direction, center, yaw):
    """Ray origin/direction components into a primitive's axes (centre, yaw)."""
    cos_yaw, sin_yaw = math.cos(yaw), math.sin(yaw)
    rel_x, rel_y, rel_z = origin[0] - center[0], origin[1] - center[1], origin[2] - center[2]
    local_origin = (cos_yaw * rel_x + sin_yaw * rel_y, -sin_yaw * rel_x + cos_yaw * rel_y, rel_z)
    local_dir = (cos_yaw * direction[0] + sin_yaw * direction[1], -sin_yaw * direction[0] + cos_yaw * direction[1],
                 direction[2])
    return local_origin, local_dir


def _hit_box(origin, direction, half, eps):
    """Entry distance of rays into an axis-aligned box of half extents `half` (inf: miss)."""
    t_near = t_far = None
    for axis in range(3):
        inv = 1.0 / direction[axis]
        t1 = (-half[axis] - origin[axis]) * inv
        t2 = (half[axis] - origin[axis]) * inv
        t_enter, t_leave = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = t_enter if t_near is None else np.maximum(t_near, t_enter)
        t_far = t_leave if t_far is None else np.minimum(t_far, t_leave)
    return np.where((t_near <= t_far) & (t_near > eps), t_near, np.inf)


def _hit_cylinder(origin, direction, half, eps):
    """Entry distance into a vertical cylinder of radius half[0] and half height half[2]."""
    radius, half_height = half[0], half[2]
    # side: a t^2 + 2 b t + c = 0 in the xy plane
    a = direction[0] * direction[0] + direction[1] * direction[1]
    b = origin[0] * direction[0] + origin[1] * direction[1]
    c = origin[0] * origin[0] + origin[1] * origin[1] - radius * radius
    disc = b * b - a * c
    t_side = (-b - np.sqrt(np.maximum(disc, 0))) / a
    z_side = origin[2] + t_side * direction[2]
    t = np.where((disc >= 0) & (np.abs(z_side) <= half_height) & (t_side > eps), t_side, np.inf)
    t_cap = np.where(direction[2] < 0, (half_height - origin[2]) / direction[2], (-half_height - origin[2]) / direction[2])
    x_cap, y_cap = origin[0] + t_cap * direction[0], origin[1] + t_cap * direction[1]
    cap_ok = (x_cap * x_cap + y_cap * y_cap <= radius * radius) & (t_cap > eps)
    return np.minimum(t, np.where(cap_ok, t_cap, np.inf))


def _hit_ellipsoid(origin, direction, half, eps):
    """Entry distance into an ellipsoid of radii `half` centred at the local origin."""
    scaled_origin = [origin[axis] / half[axis] for axis in range(3)]  # the ellipsoid becomes the unit sphere
    scaled_dir = [direction[axis] / half[axis] for axis in range(3)]
    a = scaled_dir[0] * scaled_dir[0] + scaled_dir[1] * scaled_dir[1] + scaled_dir[2] * scaled_dir[2]
    b = scaled_origin[0] * scaled_dir[0] + scaled_origin[1] * scaled_dir[1] + scaled_origin[2] * scaled_dir[2]
    c = scaled_origin[0] * scaled_origin[0] + scaled_origin[1] * scaled_origin[1] + scaled_origin[2] * scaled_origin[2] - 1.0
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    return np.where((disc >= 0) & (t > eps), t, np.inf)


_HIT_BY_KIND = (_hit_box, _hit_cylinder, _hit_ellipsoid)


def cast_rays(primitives, ref, rects, origin, dirs, t_best, prim_id, eps):
    """Z-buffer ray casting: nearest hit of every ray over the primitives of `rects`.

    Args:
        primitives: `Primitives` in world coordinates.
        ref: float64 (3,) reference point; origins are given relative to it.
        rects: int array (M, 5) of rows (primitive index, row0, row1, col0, col1): that
            primitive is tested against the rays [row0:row1, col0:col1].
        origin, dirs: 3-tuples of scalars or float32 (H, W) arrays (relative origin,
            direction; the hit distance t is in units of the direction's length).
        t_best: float32 (H, W) distances so far (updated in place), prim_id: int32 (H, W)
            index of the primitive hit so far (updated in place).
        eps: smallest accepted t.
    """
    centers = (primitives.center - ref).tolist()
    halves, yaws, kinds = primitives.half.tolist(), primitives.yaw.tolist(), primitives.kind.tolist()
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for index, row0, row1, col0, col1 in rects.tolist():
            window = (slice(row0, row1), slice(col0, col1))
            window_origin = [_window(component, window) for component in origin]
            window_dirs = [_window(component, window) for component in dirs]
            local_origin, local_dirs = _to_local(window_origin, window_dirs, centers[index], yaws[index])
            t = _HIT_BY_KIND[kinds[index]](local_origin, local_dirs, halves[index], eps)
            t_window, id_window = t_best[window], prim_id[window]
            if np.ndim(t) < 2:
                t = np.broadcast_to(t, t_window.shape)
            better = t < t_window
            np.copyto(t_window, t, where=better)
            np.copyto(id_window, index, where=better)


def surface_at(primitives, ref, index, t, origin, dirs):
    """Local hit point, face and world normal of rays that hit primitives `index` at `t`.

    Args:
        index: int (K,) primitive index per ray; t: float32 (K,) hit distance.
        origin, dirs: 3-tuples of scalars or float32 (K,) arrays, relative to `ref`.

    Returns:
        local: float32 (K, 3) hit point in the primitive's axes (metres from its centre);
        face: int8 (K,) 0..5 box faces +x, -x, +y, -y, +z, -z (cylinder caps 4/5, side
        6; ellipsoid 7); normal: float32 (K, 3) unit world normal.
    """
    center = (primitives.center[index] - ref).astype(np.float32)
    yaw = primitives.yaw[index]
    cos_yaw, sin_yaw = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
    hx, hy, hz = (primitives.half[index, axis].astype(np.float32) for axis in range(3))
    px, py, pz = (origin[axis] + t * dirs[axis] - center[:, axis] for axis in range(3))
    lx, ly, lz = cos_yaw * px + sin_yaw * py, -sin_yaw * px + cos_yaw * py, pz
    kind = primitives.kind[index]
    nx, ny, nz = np.zeros_like(lx), np.zeros_like(lx), np.zeros_like(lx)
    face = np.full(len(index), 7, dtype=np.int8)

    # boxes: the face of the axis along which the point lies farthest out
    ratio = np.stack([np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz], -1)  # (K, 3)
    dominant = np.argmax(ratio, -1)
    is_box = kind == BOX
    for axis, (coord, normal_axis) in enumerate(((lx, nx), (ly, ny), (lz, nz))):
        on_face = is_box & (dominant == axis)
        normal_axis[on_face] = np.where(coord[on_face] >= 0, 1.0, -1.0)
        face[on_face] = 2 * axis + (coord[on_face] < 0)

    is_cylinder = kind == CYLINDER
    radial = np.sqrt(lx * lx + ly * ly)
    on_side = is_cylinder & (radial / hx >= np.abs(lz) / hz)
    on_cap = is_cylinder & ~on_side
    nx[on_side], ny[on_side] = lx[on_side] / radial[on_side], ly[on_side] / radial[on_side]
    face[on_side] = 6
    nz[on_cap] = np.where(lz[on_cap] >= 0, 1.0, -1.0)
    face[on_cap] = np.where(lz[on_cap] >= 0, 4, 5)

    is_ellipsoid = kind == ELLIPSOID
    nx[is_ellipsoid], ny[is_ellipsoid], nz[is_ellipsoid] = (
        lx[is_ellipsoid] / hx[is_ellipsoid] ** 2, ly[is_ellipsoid] / hy[is_ellipsoid] ** 2,
        lz[is_ellipsoid] / hz[is_ellipsoid] ** 2)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz) + 1e-12
    nx, ny, nz = nx / norm, ny / norm, nz / norm
    normal = np.stack([cos_yaw * nx - sin_yaw * ny, sin_yaw * nx + cos_yaw * ny, nz], -1)  # (K, 3)
    return np.stack([lx, ly, lz], -1), face, normal  # (K, 3)


def pinhole_rects(primitives, candidates, eye, rotation, K, size, near=0.05):
    """Pixel rectangles covered by the bounding boxes of primitives `candidates`.

    Args:
        eye: float64 (3,) camera centre (world); rotation: float64 (3, 3) camera-to-world
            rotation (columns: camera x right, y down, z forward in world axes).
        K: (3, 3) intrinsics; size: (W, H).

    Returns:
        int array (M, 5) of (primitive, row0, row1, col0, col1), empty rectangles dropped.
    """
    W, H = size
    if len(candidates) == 0:
        return np.zeros((0, 5), dtype=np.int64)
    rel = primitives.corners()[candidates] - eye  # (N, 8, 3)
    cam = rel[..., 0:1] * rotation[0] + rel[..., 1:2] * rotation[1] + rel[..., 2:3] * rotation[2]  # (N, 8, 3)
    start, end = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]  # (N, 12, 3)
    z_start, z_end = start[..., 2], end[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        fraction = (near - z_start) / (z_end - z_start)
    crossing = (z_start > near) != (z_end > near)  # edges that cross the near plane are clipped there
    clipped = start + np.where(crossing, fraction, 0.0)[..., None] * (end - start)  # (N, 12, 3)
    points = np.concatenate([cam, clipped], 1)  # (N, 20, 3)
    in_front = np.concatenate([cam[..., 2] > near, crossing], 1)  # (N, 20)
    z = np.where(in_front, np.maximum(points[..., 2], near), 1.0)
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    big = 1e9
    u_min = np.where(in_front, u, big).min(1)
    u_max = np.where(in_front, u, -big).max(1)
    v_min = np.where(in_front, v, big).min(1)
    v_max = np.where(in_front, v, -big).max(1)
    col0 = np.clip(np.floor(u_min), 0, W).astype(np.int64)
    col1 = np.clip(np.ceil(u_max) + 1, 0, W).astype(np.int64)
    row0 = np.clip(np.floor(v_min), 0, H).astype(np.int64)
    row1 = np.clip(np.ceil(v_max) + 1, 0, H).astype(np.int64)
    keep = in_front.any(1) & (col1 > col0) & (row1 > row0)
    return np.stack([np.asarray(candidates)[keep], row0[keep], row1[keep], col0[keep], col1[keep]], 1)  # (M, 5)
