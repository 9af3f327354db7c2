"""Object templates: each adds the primitives of one object (car, truck, bus, person,
bicycle, motorcycle, tree, bush, lamp, sign, traffic light, building) at a `Pose`, in the
object's axes (local x forward, y left, z up from its ground contact)."""

from __future__ import annotations

import math

import numpy as np

from voxformer_edu.synth.primitives import (
    BARK, BRICK, BUS, CAR_CABIN, CAR_PAINT, CLOTH, CONCRETE, FOLIAGE, METAL, PLASTER, SIGN, SKIN, TIRE, TRUCK_BOX,
)

__all__ = [
    "Pose", "add_car", "add_truck", "add_bus", "add_person", "add_bicycle", "add_motorcycle", "add_tree", "add_bush",
    "add_shrub_bed", "add_lamp", "add_sign", "add_traffic_light", "add_building",
]


class Pose:
    """A placement on the ground: world position of a local origin and a yaw."""

    def __init__(self, x, y, z, yaw):
        self.x, self.y, self.z, self.yaw = float(x), float(y), float(z), float(yaw)
        self.cos_yaw, self.sin_yaw = math.cos(self.yaw), math.sin(self.yaw)

    def point(self, local_x, local_y, local_z):
        """World (x, y, z) of a point given in the pose's axes."""
        return (self.x + self.cos_yaw * local_x - self.sin_yaw * local_y,
                self.y + self.sin_yaw * local_x + self.cos_yaw * local_y, self.z + local_z)


_CAR_PAINTS = (
    (0.82, 0.82, 0.80), (0.62, 0.63, 0.64), (0.05, 0.05, 0.06), (0.25, 0.26, 0.28), (0.55, 0.06, 0.05),
    (0.08, 0.16, 0.45), (0.04, 0.08, 0.22), (0.20, 0.30, 0.22), (0.60, 0.55, 0.45), (0.75, 0.72, 0.68),
)
# How often each paint is drawn: KITTI's German streets are mostly black, grey, silver and
# white cars (seen in the sequence-00 images), with a few coloured ones.
_CAR_PAINT_WEIGHTS = np.array((0.14, 0.17, 0.22, 0.17, 0.05, 0.05, 0.07, 0.03, 0.04, 0.06))
# Car size: KITTI's 3D object benchmark has a mean car of 3.88 m x 1.63 m x 1.53 m (l, w, h);
# compact hatchbacks to estate cars spread around it.
CAR_LENGTH = (3.6, 4.8)  # metres
CAR_WIDTH = (1.6, 1.85)  # metres, without the mirrors
CAR_HEIGHT = (1.4, 1.6)  # metres


def _car_paint(rng):
    return _CAR_PAINTS[rng.choice(len(_CAR_PAINTS), p=_CAR_PAINT_WEIGHTS)]


_BLACK_RUBBER = (0.05, 0.05, 0.05)


# ----------------------------------------------------------------------------------------
# Vehicles and people


def add_car(builder, pose, rng, raw=10, owner=-1):
    length, width, height = rng.uniform(*CAR_LENGTH), rng.uniform(*CAR_WIDTH), rng.uniform(*CAR_HEIGHT)
    paint = _car_paint(rng)
    body_bottom, belt = 0.28, rng.uniform(0.82, 0.95)  # heights of the body's bottom and of the beltline
    builder.box(pose.point(0, 0, (body_bottom + belt) / 2), (length / 2, width / 2, (belt - body_bottom) / 2), pose.yaw,
                raw, CAR_PAINT, paint, (), owner)
    cabin_length = length * rng.uniform(0.48, 0.58)
    builder.box(pose.point(-0.06 * length, 0, (belt + height) / 2), (cabin_length / 2, width / 2 - 0.14, (height - belt) / 2),
                pose.yaw, raw, CAR_CABIN, paint, (), owner)
    for end in (-1, 1):  # bumpers
        builder.box(pose.point(end * (length / 2 + 0.04), 0, 0.42), (0.05, width / 2 - 0.04, 0.11), pose.yaw, raw, METAL,
                    (0.06, 0.06, 0.06), (), owner)
    for side in (-1, 1):  # mirrors
        builder.box(pose.point(-0.06 * length + cabin_length / 2 - 0.1, side * (width / 2 + 0.06), belt + 0.12),
                    (0.06, 0.07, 0.06), pose.yaw, raw, CAR_PAINT, paint, (), owner)
    _add_wheels(builder, pose, (length / 2 - 0.78, -(length / 2 - 0.8)), width / 2 - 0.12, 0.32, 0.11, raw, owner)


def _add_wheels(builder, pose, axle_xs, track_y, radius, half_width, raw, owner):
    """A pair of wheels (left and right, at +-track_y) on each axle at local x in `axle_xs`."""
    for x in axle_xs:
        for side in (-1, 1):
            builder.ellipsoid(pose.point(x, side * track_y, radius), (radius, half_width, radius), pose.yaw, raw, TIRE,
                              _BLACK_RUBBER, (), owner)


def add_truck(builder, pose, rng, owner=-1):
    length = rng.uniform(7.0, 10.0)
    cab_paint = _car_paint(rng)
    cargo_color = ((0.85, 0.85, 0.83), (0.6, 0.62, 0.65), (0.15, 0.3, 0.6), (0.7, 0.2, 0.1))[rng.integers(4)]
    builder.box(pose.point(length / 2 - 1.1, 0, 1.7), (1.1, 1.22, 1.2), pose.yaw, 18, CAR_CABIN, cab_paint, (1.0,), owner)
    builder.box(pose.point(length / 2 - 1.1, 0, 0.75), (1.15, 1.22, 0.3), pose.yaw, 18, CAR_PAINT, cab_paint, (), owner)
    cargo_length = length - 2.5
    builder.box(pose.point(-length / 2 + cargo_length / 2, 0, 2.55), (cargo_length / 2, 1.27, 1.65), pose.yaw, 18,
                TRUCK_BOX, cargo_color, (), owner)
    builder.box(pose.point(-length / 2 + cargo_length / 2, 0, 0.8), (cargo_length / 2 - 0.3, 0.9, 0.12), pose.yaw, 18,
                METAL, (0.1, 0.1, 0.1), (), owner)
    _add_wheels(builder, pose, (length / 2 - 1.2, -length / 2 + 1.6, -length / 2 + 2.7), 1.05, 0.5, 0.16, 18, owner)


def add_bus(builder, pose, rng, owner=-1):
    """An other-vehicle (raw 20): a bus, or a caravan / camper van."""
    if rng.random() < 0.5:
        length, width, height = rng.uniform(10.5, 12.5), 2.5, 3.0
    else:
        length, width, height = rng.uniform(5.0, 6.5), 2.2, rng.uniform(2.5, 2.9)
    color = ((0.85, 0.8, 0.2), (0.8, 0.8, 0.78), (0.2, 0.45, 0.7), (0.7, 0.15, 0.1))[rng.integers(4)]
    builder.box(pose.point(0, 0, 0.35 + (height - 0.35) / 2), (length / 2, width / 2, (height - 0.35) / 2), pose.yaw, 20,
                BUS, color, (), owner)
    _add_wheels(builder, pose, (length / 2 - 1.6, -length / 2 + 2.0), width / 2 - 0.2, 0.48, 0.15, 20, owner)


def add_person(builder, pose, rng, raw=30, owner=-1, seated=False):
    """A person (raw 30) or the rider of a two-wheeler (raw 31/32, `seated`)."""
    height = rng.uniform(1.6, 1.9)
    shirt = ((0.6, 0.1, 0.1), (0.1, 0.2, 0.5), (0.85, 0.85, 0.8), (0.15, 0.15, 0.15), (0.2, 0.45, 0.25),
             (0.8, 0.6, 0.2))[rng.integers(6)]
    pants = ((0.1, 0.12, 0.2), (0.08, 0.08, 0.08), (0.35, 0.3, 0.25), (0.25, 0.3, 0.45))[rng.integers(4)]
    skin = ((0.85, 0.65, 0.5), (0.6, 0.42, 0.3), (0.35, 0.24, 0.17))[rng.integers(3)]
    leg_length = 0.47 * height
    if seated:
        hip_z = 0.95
        for side in (-1, 1):
            builder.box(pose.point(0.1, side * 0.11, (0.35 + hip_z) / 2), (0.08, 0.07, (hip_z - 0.35) / 2), pose.yaw, raw,
                        CLOTH, pants, (), owner)
        shoulder_z = hip_z + 0.58
    else:
        for side in (-1, 1):
            builder.box(pose.point(0, side * 0.1, leg_length / 2), (0.08, 0.07, leg_length / 2), pose.yaw, raw, CLOTH, pants,
                        (), owner)
        hip_z = leg_length
        shoulder_z = hip_z + 0.3 * height
    builder.box(pose.point(0, 0, (hip_z + shoulder_z) / 2), (0.12, 0.21, (shoulder_z - hip_z) / 2), pose.yaw, raw, CLOTH,
                shirt, (), owner)
    for side in (-1, 1):  # arms
        builder.box(pose.point(0.05 if seated else 0, side * 0.27, shoulder_z - 0.3), (0.05, 0.05, 0.29), pose.yaw, raw,
                    CLOTH, shirt, (), owner)
    builder.ellipsoid(pose.point(0, 0, shoulder_z + 0.14), (0.1, 0.085, 0.12), pose.yaw, raw, SKIN, skin, (), owner)


def add_bicycle(builder, pose, rng, raw=11, owner=-1):
    frame_color = ((0.1, 0.1, 0.1), (0.6, 0.05, 0.05), (0.1, 0.3, 0.6), (0.8, 0.8, 0.8))[rng.integers(4)]
    wheel_radius = 0.34
    for x in (-0.52, 0.52):
        builder.ellipsoid(pose.point(x, 0, wheel_radius), (wheel_radius, 0.02, wheel_radius), pose.yaw, raw, TIRE,
                          _BLACK_RUBBER, (), owner)
    builder.box(pose.point(0.02, 0, 0.76), (0.3, 0.018, 0.018), pose.yaw, raw, METAL, frame_color, (), owner)  # top tube
    builder.box(pose.point(0.1, 0, 0.52), (0.28, 0.018, 0.018), pose.yaw, raw, METAL, frame_color, (), owner)  # lower tube
    builder.box(pose.point(-0.16, 0, 0.6), (0.018, 0.018, 0.26), pose.yaw, raw, METAL, frame_color, (), owner)  # seat tube
    builder.box(pose.point(0.42, 0, 0.72), (0.018, 0.018, 0.34), pose.yaw, raw, METAL, frame_color, (), owner)  # fork
    builder.box(pose.point(0.42, 0, 1.04), (0.025, 0.27, 0.018), pose.yaw, raw, METAL, (0.1, 0.1, 0.1), (), owner)  # handlebar
    builder.box(pose.point(-0.18, 0, 0.9), (0.12, 0.05, 0.03), pose.yaw, raw, METAL, (0.08, 0.08, 0.08), (), owner)  # saddle


def add_motorcycle(builder, pose, rng, raw=15, owner=-1):
    color = _car_paint(rng)
    for x in (-0.7, 0.7):
        builder.ellipsoid(pose.point(x, 0, 0.31), (0.31, 0.06, 0.31), pose.yaw, raw, TIRE, _BLACK_RUBBER, (), owner)
    builder.box(pose.point(0.0, 0, 0.66), (0.6, 0.17, 0.2), pose.yaw, raw, CAR_PAINT, color, (), owner)
    builder.box(pose.point(0.62, 0, 1.0), (0.04, 0.34, 0.03), pose.yaw, raw, METAL, (0.1, 0.1, 0.1), (), owner)


# ----------------------------------------------------------------------------------------
# Vegetation and street furniture


# Street trees of KITTI sequence 00 (suburban Karlsruhe), as its images and labelled scans
# show them: a clear trunk of 2.5-4 m, then a forked, irregular crown 4-7 m across whose
# top lies 7-11 m above the road (mostly above the 6.1 m top of the SSC grid).
TREE_CLEAR_TRUNK = (2.5, 4.0)  # metres from the ground to the crown's bottom
TREE_CROWN_RADIUS = (2.0, 3.5)  # metres, horizontal radius of the whole crown
TREE_CROWN_TOP = (7.0, 11.0)  # metres above the ground
# Foliage albedo: KITTI's crowns and planted beds are dark, slightly olive greens.
_LEAF_GREEN = (0.12, 0.21, 0.06)


def add_tree(builder, pose, rng, big=1.0):
    """A street tree: a trunk forking into two or three stems, under a crown of several
    overlapping leaf lobes (an irregular silhouette, not one ball); `big` scales it."""
    clear = rng.uniform(*TREE_CLEAR_TRUNK) * (0.6 + 0.4 * big)
    crown_radius = rng.uniform(*TREE_CROWN_RADIUS) * big
    top = max(rng.uniform(*TREE_CROWN_TOP) * (0.5 + 0.5 * big), clear + 1.6 * crown_radius)
    crown_half_height = 0.5 * (top - clear)
    crown_z = clear + crown_half_height
    trunk_radius = rng.uniform(0.12, 0.22) * (0.7 + 0.3 * big)
    bark = (0.26, 0.21, 0.16) if rng.random() < 0.6 else (0.4, 0.38, 0.34)
    fork_z = clear + rng.uniform(0.0, 0.3) * crown_half_height  # the stems fork inside the crown
    builder.cylinder(pose.point(0, 0, fork_z / 2), trunk_radius, fork_z / 2, 71, BARK, bark)
    for k in range(int(rng.integers(2, 4))):  # stems from the fork up into the crown
        angle = rng.uniform(0, 2 * math.pi)
        reach = crown_radius * rng.uniform(0.15, 0.3)
        stem_top = crown_z + rng.uniform(-0.3, 0.3) * crown_half_height
        builder.cylinder(pose.point(math.cos(angle) * reach * 0.5, math.sin(angle) * reach * 0.5, 0.5 * (fork_z + stem_top)),
                         trunk_radius * rng.uniform(0.5, 0.7), 0.5 * (stem_top - fork_z) + 0.1, 71, BARK, bark)
    leaf_color = np.array(_LEAF_GREEN) * rng.uniform(0.8, 1.25, 3)
    builder.ellipsoid(pose.point(0, 0, crown_z + 0.15 * crown_half_height),
                      (crown_radius * 0.65, crown_radius * 0.6, crown_half_height * 0.7), rng.uniform(0, math.pi), 70,
                      FOLIAGE, leaf_color)
    for _ in range(int(rng.integers(4, 7))):  # lobes around the core, some hanging low
        angle = rng.uniform(0, 2 * math.pi)
        out = crown_radius * rng.uniform(0.35, 0.65)
        lobe_radius = crown_radius * rng.uniform(0.35, 0.55)
        lobe_z = crown_z + rng.uniform(-0.55, 0.6) * crown_half_height
        builder.ellipsoid(pose.point(math.cos(angle) * out, math.sin(angle) * out, lobe_z),
                          (lobe_radius, lobe_radius * rng.uniform(0.7, 1.0), lobe_radius * rng.uniform(0.6, 0.9)), angle, 70,
                          FOLIAGE, leaf_color * rng.uniform(0.8, 1.2))


def add_bush(builder, pose, rng):
    radius_xy = rng.uniform(0.5, 1.3)
    radius_z = rng.uniform(0.45, 0.9)
    leaf_color = np.array(_LEAF_GREEN) * rng.uniform(0.8, 1.25, 3)
    builder.ellipsoid(pose.point(0, 0, radius_z * 0.75), (radius_xy, radius_xy * rng.uniform(0.7, 1.0), radius_z), pose.yaw,
                      70, FOLIAGE, leaf_color)


def add_shrub_bed(builder, pose, length, width, height, rng):
    """A planted bed of low shrubs or ground cover, `length` x `width` (local x, y) metres
    and about `height` tall, with a few mounds that break its flat top."""
    leaf_color = np.array(_LEAF_GREEN) * rng.uniform(0.85, 1.3, 3)
    builder.box(pose.point(0, 0, height / 2), (length / 2, width / 2, height / 2), pose.yaw, 70, FOLIAGE, leaf_color)
    x = -length / 2 + rng.uniform(0.3, 2.0)
    while x < length / 2 - 0.3:
        radius = min(rng.uniform(0.4, 0.9), width / 2 + 0.1)
        builder.ellipsoid(pose.point(x, rng.uniform(-0.2, 0.2) * width, height * 0.9),
                          (radius * rng.uniform(1.0, 1.6), radius, height * rng.uniform(0.35, 0.8)), pose.yaw, 70, FOLIAGE,
                          leaf_color * rng.uniform(0.85, 1.15))
        x += rng.uniform(1.0, 3.0)


def add_lamp(builder, pose, rng, side):
    """A street lamp on the kerb; `side` +1/-1: the arm reaches over the road (to -y*side)."""
    height = rng.uniform(6.0, 8.0)
    color = (0.42, 0.43, 0.44) if rng.random() < 0.7 else (0.15, 0.22, 0.17)
    builder.cylinder(pose.point(0, 0, height / 2), rng.uniform(0.07, 0.1), height / 2, 80, METAL, color)
    arm_length = rng.uniform(1.0, 1.8)
    builder.box(pose.point(0, -side * arm_length / 2, height - 0.05), (0.04, arm_length / 2, 0.04), pose.yaw, 80, METAL,
                color)
    builder.box(pose.point(0, -side * arm_length, height - 0.12), (0.16, 0.3, 0.08), pose.yaw, 80, METAL, (0.7, 0.7, 0.68))


def add_sign(builder, pose, rng):
    """A traffic sign facing local +x (towards the traffic it is meant for)."""
    height = rng.uniform(2.2, 2.8)
    builder.cylinder(pose.point(0, 0, height / 2), 0.035, height / 2, 80, METAL, (0.5, 0.5, 0.52))
    shape = rng.integers(3)
    if shape == 0:  # round: red ring or blue disc
        radius = rng.uniform(0.3, 0.4)
        builder.ellipsoid(pose.point(0.06, 0, height + radius - 0.05), (0.015, radius, radius), pose.yaw, 81, SIGN,
                          (0.9, 0.9, 0.9), (0.0, rng.integers(2)))
    else:  # square (blue) or diamond-like (yellow) plate
        half_size = rng.uniform(0.28, 0.38)
        builder.box(pose.point(0.06, 0, height + half_size - 0.05), (0.012, half_size, half_size), pose.yaw, 81, SIGN,
                    (0.9, 0.9, 0.9), (1.0, shape - 1))


def add_traffic_light(builder, pose):
    builder.cylinder(pose.point(0, 0, 1.75), 0.06, 1.75, 80, METAL, (0.3, 0.32, 0.3))
    builder.box(pose.point(0.12, 0, 3.9), (0.12, 0.17, 0.45), pose.yaw, 81, SIGN, (0.08, 0.08, 0.08), (2.0,))


# ----------------------------------------------------------------------------------------
# Buildings

_BRICKS = ((0.45, 0.2, 0.14), (0.52, 0.27, 0.18), (0.38, 0.17, 0.13), (0.62, 0.48, 0.32), (0.5, 0.35, 0.28))
# Plaster colours; the first three (white and cream) repeat the look of sequence 00's houses.
_PLASTERS = ((0.9, 0.89, 0.86), (0.88, 0.86, 0.8), (0.85, 0.85, 0.82), (0.82, 0.78, 0.68), (0.8, 0.72, 0.52), (0.78, 0.62, 0.58), (0.7, 0.72, 0.72),
             (0.62, 0.7, 0.75), (0.76, 0.74, 0.6))
_CONCRETES = ((0.55, 0.55, 0.53), (0.62, 0.6, 0.57), (0.45, 0.46, 0.47))


def _facade(rng, kind):
    """Material, colour and window parameters of a building wall.

    The parameters are (window spacing, window width, window height, floor height,
    ground-floor height, shop front 0/1), metres, as `materials` reads them.
    """
    draw = rng.random()
    if kind == "suburban":
        material = PLASTER if draw < 0.85 else BRICK
    else:
        material = BRICK if draw < 0.3 else (PLASTER if draw < 0.85 else CONCRETE)
    palette = {BRICK: _BRICKS, PLASTER: _PLASTERS, CONCRETE: _CONCRETES}[material]
    pick = rng.integers(len(palette))
    if material == PLASTER and rng.random() < 0.5:  # half the plaster walls white or cream
        pick = rng.integers(3)
    color = np.array(palette[pick]) * rng.uniform(0.93, 1.07, 3)
    floor_height = rng.uniform(2.8, 3.3)
    ground_height = rng.uniform(3.2, 4.2) if kind == "urban" else floor_height
    params = (rng.uniform(2.3, 3.4), rng.uniform(0.9, 1.4), rng.uniform(1.2, 1.6), floor_height, ground_height,
              float(kind == "urban" and rng.random() < 0.5))
    return material, tuple(np.clip(color, 0, 1)), params, floor_height, ground_height


def add_building(builder, rng, pose, width, depth, kind, floors, front):
    """A building of `width` x `depth` (local x, y) metres; its street face looks along
    local axis `front` = (fx, fy) (one of them +-1), where balconies and awnings go."""
    material, color, params, floor_height, ground_height = _facade(rng, kind)
    height = ground_height + floor_height * (floors - 1) + rng.uniform(0.3, 0.9)
    builder.box(pose.point(0, 0, height / 2), (width / 2, depth / 2, height / 2), pose.yaw, 50, material, color, params)
    fx, fy = front
    half_along, half_out = (depth / 2, width / 2) if fx else (width / 2, depth / 2)
    spacing = params[0]
    n_cols = int((2 * half_along - 1.0) // spacing)
    col_centres = [(col + 0.5) * spacing - n_cols * spacing / 2 for col in range(n_cols)]

    def on_face(along, out, z, size, part_material, part_color):
        """A box on the street face: size = (along, out, up) half extents, metres."""
        if fx:
            builder.box(pose.point(fx * (half_out + out), along, z), (size[1], size[0], size[2]), pose.yaw, 50,
                        part_material, part_color)
        else:
            builder.box(pose.point(along, fy * (half_out + out), z), size, pose.yaw, 50, part_material, part_color)

    if material != BRICK and floors >= 2 and rng.random() < 0.35:  # balconies
        rail = (0.15, 0.15, 0.16) if rng.random() < 0.5 else tuple(np.array(color) * 0.8)
        parity = int(rng.integers(2))
        balcony_depth = rng.uniform(0.9, 1.3)
        for floor in range(floors - 1):
            floor_z = ground_height + floor * floor_height
            for col, along in enumerate(col_centres):
                if col % 2 != parity:
                    continue
                on_face(along, balcony_depth / 2, floor_z - 0.08, (params[1] / 2 + 0.45, balcony_depth / 2, 0.08),
                        CONCRETE, tuple(np.array(color) * 0.9))
                on_face(along, balcony_depth - 0.02, floor_z + 0.5, (params[1] / 2 + 0.45, 0.02, 0.45), METAL, rail)
    if params[5] > 0 and rng.random() < 0.6:  # shop awnings
        awning = ((0.55, 0.08, 0.06), (0.1, 0.3, 0.15), (0.08, 0.12, 0.35), (0.7, 0.62, 0.45))[rng.integers(4)]
        for along in col_centres:
            on_face(along, 0.6, ground_height - 0.45, (spacing / 2 - 0.3, 0.6, 0.05), CLOTH, awning)
