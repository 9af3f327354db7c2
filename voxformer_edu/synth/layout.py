"""The street: the road's centreline (`Road`), its cross-section (`Street`), the blocks
along it (`BlockSide`), the ground slabs, what stands on each block side, the cross
streets, and the moving traffic."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from voxformer_edu.synth.config import GROUND_Z
from voxformer_edu.synth.objects import (
    Pose, add_bicycle, add_building, add_bus, add_car, add_lamp, add_motorcycle, add_person, add_sign, add_traffic_light,
    add_shrub_bed, add_tree, add_bush, add_truck,
)
from voxformer_edu.synth.primitives import (
    ASPHALT, FENCE_METAL, FENCE_WOOD, FOLIAGE, GRASS, GRAVEL, PARKING, PAVING, PrimitiveBuilder, empty_primitives,
)

__all__ = ["Road", "Street", "BlockSide", "split_blocks", "add_ground", "furnish_block_side", "add_crossing",
           "make_traffic"]

STREET_TREE_SPACING = (7.0, 12.0)  # metres between street trees of a row (sequence 00: about 8-10 m)
TREE_PIT_LENGTH = (2.0, 5.0)  # metres, length of the shrub bed around a street tree (read off the sequence-00 images)
# What stands along sequence 00 (read off its images and its two labelled scans): houses of
# two to four floors in a nearly closed row, their fronts 5-12 m from the car, with shrub
# beds and hedges before them, and cars parked along both kerbs. Green blocks without
# houses are rare there.
PARK_SHARE = 0.1  # share of the non-city block sides that are green (park), not houses
PARKING_SHARE = {"urban": 0.8, "suburban": 0.7, "park": 0.4}  # share of block sides with a parking strip
HOUSE_FLOORS = (2, 5)  # floors of a residential house, [low, high)
HOUSE_SETBACK = (0.3, 2.5)  # metres from the lot's front to the house
HOUSE_GAP = (2.0, 6.0)  # metres between neighbouring houses
# Vehicles parked at the kerb and the length of kerb each takes (metres). Sequence 00's
# kerbs hold cars only; SemanticKITTI's voxels have about one truck or other-vehicle voxel
# per ten car voxels, and a bus or truck is two to three cars long.
PARKED_VEHICLES = ((add_car, 4.8), (add_bus, 12.5), (add_truck, 10.0), (add_motorcycle, 2.0))
PARKED_VEHICLE_SHARES = (0.95, 0.01, 0.02, 0.02)
PARKING_GAP_SHARE = 0.5  # share of free places along a parking strip (sequence 00's kerbs have gaps between cars)


# ----------------------------------------------------------------------------------------
# The road: a centreline of straight pieces and gentle arcs


class Road:
    """Centreline of the main road, sampled every `ds` metres of arc length s.

    `at(s, d)` gives the world (x, y) of the point d metres to the left of the centreline
    at arc length s, and the road heading there (radians, 0 = world +x).

    Attributes:
        s, x, y, heading: float64 (S,) arc lengths of the samples and the centreline's
            world x, y (metres) and heading (radians) there.
        straights: list of (start, end) arc lengths of the straight pieces.
    """

    def __init__(self, rng: np.random.Generator, s_min: float, s_max: float, y0: float, ds: float = 0.25):
        s = np.arange(s_min, s_max + ds, ds)
        curvature = np.zeros_like(s)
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
            curvature[(s >= pos) & (s < pos + arc)] = math.copysign(1.0 / radius, angle)
            pos += arc
        window = int(round(12.0 / ds))  # 12 m running mean: curvature ramps in like a clothoid
        kernel = np.ones(window) / window
        curvature = np.convolve(np.pad(curvature, (window // 2, window - window // 2 - 1), mode="edge"), kernel, "valid")
        i_zero = int(np.argmin(np.abs(s)))
        heading = np.concatenate([[0.0], np.cumsum(curvature[:-1] * ds)])
        heading -= heading[i_zero]
        dx, dy = np.cos(heading) * ds, np.sin(heading) * ds
        x = np.concatenate([[0.0], np.cumsum(dx[:-1])])
        y = np.concatenate([[0.0], np.cumsum(dy[:-1])])
        self.s, self.x, self.y, self.heading = s, x - x[i_zero] + 0.0, y - y[i_zero] + y0, heading
        self.straights = straights

    def at(self, s, d=0.0):
        """World (x, y) and heading of the point at arc length s, d metres left of the centre."""
        s = np.asarray(s, dtype=np.float64)
        heading = np.interp(s, self.s, self.heading)
        x = np.interp(s, self.s, self.x) - np.sin(heading) * d
        y = np.interp(s, self.s, self.y) + np.cos(heading) * d
        return x, y, heading


@dataclass
class Street:
    """Cross-section of the main road (metres, lateral offsets from the centreline)."""

    lane_width: float  # width of one lane
    lanes: int  # lanes per direction
    strip_width: float  # width of the strip beside the outer lane (parking or road)
    sidewalk: tuple[float, float]  # walkway width on the right (-y) and left (+y) side
    verge: tuple[float, float]  # grass strip between kerb and walkway, right and left (0 = none)
    kerb_height: float  # height of the sidewalk above the road
    terrain_height: float  # height of grass areas above the road
    line_style: int  # centre line: 0/1 white dashes 3-on-9 / 6-on-12, 2 yellow double line
    edge_lines: bool  # solid white line along the outer lane edge
    bays: bool  # parking bays marked on the parking strips

    @property
    def road_edge(self) -> float:
        """Lateral offset of the outer lane edge."""
        return self.lane_width * self.lanes

    @property
    def kerb_line(self) -> float:
        """Lateral offset of the kerb (beyond the strip)."""
        return self.road_edge + self.strip_width


@dataclass
class BlockSide:
    """One side of one block: what stands beyond the kerb between s_start and s_end."""

    s_start: float
    s_end: float
    side: int  # -1 right, +1 left
    kind: str  # "urban", "suburban" or "park"
    parking: bool
    rng: np.random.Generator  # this block side's own stream (objects do not shift when the road grows)


def split_blocks(stream, road, crossings) -> list[BlockSide]:
    """Split the road into blocks (between crossings and at random cuts) and draw each side.

    `stream(*part)` gives the random generator of a part of the world; `crossings` holds
    (s_cross, half_width, walk_width) of each cross street.
    """
    urbanity = stream(105).uniform(0.1, 0.6)  # share of city blocks; the rest residential or green (sequence 00's look)
    edges = [road.s[0]]
    for s_cross, half_width, walk_width in crossings:
        edges += [s_cross - half_width - walk_width, s_cross + half_width + walk_width]
    edges.append(road.s[-1])
    sides = []
    for i in range(0, len(edges), 2):
        start, end = edges[i], edges[i + 1]
        rng = stream(105, i)
        cuts = [start]
        while cuts[-1] + 100 < end:
            cuts.append(cuts[-1] + rng.uniform(40, 90))
        cuts.append(end)
        for j, (s_start, s_end) in enumerate(zip(cuts[:-1], cuts[1:])):
            for side in (-1, 1):
                rng = stream(106, i, j, side + 1)
                draw = rng.random()
                kind = ("urban" if draw < urbanity else
                        "suburban" if draw < urbanity + (1 - urbanity) * (1 - PARK_SHARE) else "park")
                parking = rng.random() < PARKING_SHARE[kind]
                sides.append(BlockSide(s_start, s_end, side, kind, parking, rng))
    return sides


# ----------------------------------------------------------------------------------------
# The ground: road, parking strips, kerbs and sidewalks, verges and grass


def _add_band(builder, road, s_start, s_end, d_lo, d_hi, top, raw, material, color, params=()):
    """A ground slab under the road band [d_lo, d_hi] (lateral metres) between arc lengths
    s_start and s_end, its top `top` metres above the road."""
    mid = 0.5 * (s_start + s_end)
    x, y, heading = road.at(mid, 0.5 * (d_lo + d_hi))
    turn = abs(float(road.at(s_end)[2] - road.at(s_start)[2]))
    overlap = max(abs(d_lo), abs(d_hi)) * turn / 2 + 0.03  # close the wedge between chords on curves
    bottom, z_top = GROUND_Z - 0.5, GROUND_Z + top
    half = (0.5 * (s_end - s_start) + overlap, 0.5 * (d_hi - d_lo), 0.5 * (z_top - bottom))
    builder.box((x, y, 0.5 * (bottom + z_top)), half, heading, raw, material, color, params)


def add_ground(builder, road, street, crossings, sides):
    """Road, parking strips, kerbs and sidewalks, verges and grass along the main road.

    Returns:
        dict of the ground's looks ("asphalt", "paving" colours, paving "tile" size) for
        the cross streets.
    """
    rng = builder.rng
    asphalt = tuple(np.array((0.13, 0.13, 0.135)) * rng.uniform(0.85, 1.15))
    parking_color = tuple(np.array(asphalt) * rng.uniform(1.05, 1.3))
    paving = tuple(np.array((0.5, 0.49, 0.47)) * rng.uniform(0.85, 1.1))
    grass = tuple(np.array((0.2, 0.3, 0.1)) * rng.uniform(0.85, 1.15))
    tile = float(rng.choice((0.25, 0.3, 0.4)))
    lane_divider = street.lane_width if street.lanes == 2 else -street.lane_width  # > 0: dashed lines between lanes
    edge_line = street.road_edge - 0.25 if street.edge_lines else 1e4
    crossing_spans = [(s_cross - half_width - walk_width, s_cross + half_width + walk_width)
                      for s_cross, half_width, walk_width in crossings]
    zebras = [z for s_cross, half_width, walk_width in crossings
              for z in (s_cross - half_width - walk_width - 2.5, s_cross + half_width + walk_width + 2.5)]

    # cut the road into pieces of up to 6 m, also at crossings and block ends
    breaks = set(np.arange(math.ceil(road.s[0] / 6) * 6, road.s[-1], 6.0).tolist())
    breaks |= {road.s[0], road.s[-1]} | {s for span in crossing_spans for s in span} | {side.s_start for side in sides}
    breaks = sorted(breaks)
    cuts = [breaks[0]]
    for s in breaks[1:]:
        if s - cuts[-1] > 0.5 or s == breaks[-1]:
            cuts.append(s)
    road_edge, kerb_line = street.road_edge, street.kerb_line
    for s_start, s_end in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (s_start + s_end)
        if any(span_start - 1e-6 <= mid <= span_end + 1e-6 for span_start, span_end in crossing_spans):
            _add_band(builder, road, s_start, s_end, -kerb_line, kerb_line, 0.0, 40, ASPHALT, asphalt,
                      (0.0, mid, 1e4, 1e6, 3, 0.0))
            continue
        zebra = min(zebras, key=lambda z: abs(z - mid)) if zebras else 1e6
        road_params = (0.0, mid, edge_line, zebra, street.line_style, lane_divider)
        _add_band(builder, road, s_start, s_end, -road_edge, road_edge, 0.0, 40, ASPHALT, asphalt, road_params)
        for block_side in sides:
            if not (block_side.s_start <= mid < block_side.s_end):
                continue
            sign = block_side.side
            i = 0 if sign < 0 else 1  # index into the street's (right, left) widths
            d_lo, d_hi = sorted((sign * road_edge, sign * kerb_line))
            if block_side.parking:
                bay = 5.6 if street.bays else 0.0
                _add_band(builder, road, s_start, s_end, d_lo, d_hi, 0.005, 44, PARKING, parking_color,
                          (0.5 * (d_lo + d_hi), mid, bay))
            else:
                _add_band(builder, road, s_start, s_end, d_lo, d_hi, 0.0, 40, ASPHALT, asphalt,
                          (0.5 * (d_lo + d_hi), mid) + road_params[2:])
            verge_end = kerb_line + street.verge[i]
            if street.verge[i] > 0:
                d_lo, d_hi = sorted((sign * kerb_line, sign * verge_end))
                _add_band(builder, road, s_start, s_end, d_lo, d_hi, street.terrain_height, 72, GRASS, grass)
            walk_end = verge_end + street.sidewalk[i] + (1.2 if block_side.kind == "urban" else 0.0)
            kerb_offset = kerb_line if street.verge[i] == 0 else 1e4
            d_lo, d_hi = sorted((sign * verge_end, sign * walk_end))
            _add_band(builder, road, s_start, s_end, d_lo, d_hi, street.kerb_height, 48, PAVING, paving,
                      (0.5 * (d_lo + d_hi), mid, kerb_offset, tile))
            d_lo, d_hi = sorted((sign * walk_end, sign * 50.0))
            _add_band(builder, road, s_start, s_end, d_lo, d_hi, street.terrain_height, 72, GRASS, grass)

    return {"asphalt": asphalt, "paving": paving, "tile": tile}


# ----------------------------------------------------------------------------------------
# What stands along the road


def furnish_block_side(builder, road, street, block_side: BlockSide):
    """Buildings, vegetation, fences, poles, signs, parked vehicles and people of one block side."""
    streams = block_side.rng.spawn(5)  # one per kind of object, so that one kind never shifts another
    sign, i = block_side.side, (0 if block_side.side < 0 else 1)  # i: index into the street's (right, left) widths
    kerb_line = street.kerb_line
    verge_end = kerb_line + street.verge[i]
    walk_end = verge_end + street.sidewalk[i]
    face_road = math.pi if sign < 0 else 0.0  # local +x of signs faces the traffic of this side
    kerb_z = street.kerb_height
    terrain_z = street.terrain_height

    def place(s, lateral, z=0.0, yaw=0.0):
        """The pose at arc length s, `lateral` metres out from the centreline on this side."""
        x, y, heading = road.at(s, sign * lateral)
        return Pose(x, y, GROUND_Z + z, float(heading) + yaw)

    s_start, s_end = block_side.s_start + 0.5, block_side.s_end - 0.5
    if s_end - s_start < 3:
        return
    taken = []  # arc lengths used on the kerb line

    rng = builder.rng = streams[0]
    # street trees (on the verge, or in the walkway near the kerb), in rows like sequence 00's
    tree_share = 0.5 if block_side.kind == "urban" else 0.85
    if street.verge[i] > 0 or rng.random() < tree_share:
        lateral = kerb_line + street.verge[i] / 2 if street.verge[i] > 0 else kerb_line + 0.7
        z = terrain_z if street.verge[i] > 0 else kerb_z
        pits = street.verge[i] == 0 and rng.random() < 0.9  # planted beds around trees in the walkway
        s = s_start + rng.uniform(1, 6)
        while s < s_end - 1:
            add_tree(builder, place(s, lateral, z), rng)
            if pits:
                add_shrub_bed(builder, place(s, lateral, z), rng.uniform(*TREE_PIT_LENGTH), 1.2, rng.uniform(0.3, 0.8), rng)
            taken.append(s)
            s += rng.uniform(*STREET_TREE_SPACING)
    if street.verge[i] > 0 and rng.random() < 0.85:  # the verge planted with low shrubs, in stretches
        lateral = kerb_line + street.verge[i] / 2
        s = s_start + rng.uniform(0, 3)
        while s < s_end - 2:
            length = min(rng.uniform(4, 15), s_end - s)
            add_shrub_bed(builder, place(s + length / 2, lateral, terrain_z), length, street.verge[i] - 0.3,
                          rng.uniform(0.3, 0.9), rng)
            s += length + rng.uniform(0.8, 4)
    # lamps and signs near the kerb
    lateral = kerb_line + (street.verge[i] / 2 if street.verge[i] > 0 else 0.35)
    z = terrain_z if street.verge[i] > 0 else kerb_z
    s = s_start + rng.uniform(2, 20)
    while s < s_end - 1:
        if all(abs(s - t) > 2 for t in taken):
            add_lamp(builder, place(s, lateral, z), rng, 1)
            taken.append(s)
        s += rng.uniform(25, 38)
    s = s_start + rng.exponential(45)
    while s < s_end:  # objects are placed one after another along s, never by a count drawn
        # for the whole block, so a block that grows keeps the objects it had
        if all(abs(s - t) > 1.5 for t in taken):
            add_sign(builder, place(s, lateral - 0.05, z, face_road), rng)
            taken.append(s)
        s += rng.exponential(45)

    # parked vehicles on the parking strip
    rng = builder.rng = streams[1]
    if block_side.parking:
        s = s_start + rng.uniform(0.5, 4)
        while s < s_end - 2:
            if rng.random() < PARKING_GAP_SHARE:
                s += rng.uniform(4, 10)
                continue
            vehicle = rng.choice(len(PARKED_VEHICLES), p=PARKED_VEHICLE_SHARES)
            template, length = PARKED_VEHICLES[vehicle]
            if s + length > s_end:
                break
            pose = place(s + length / 2, street.road_edge + street.strip_width / 2 + rng.uniform(-0.12, 0.12), 0.0,
                         (0.0 if sign < 0 else math.pi) + rng.uniform(-0.03, 0.03))
            template(builder, pose, rng)
            s += length + rng.uniform(0.5, 2.5)

    # people standing on the walkway, parked bicycles
    rng = builder.rng = streams[2]
    bikes = []
    if street.sidewalk[i] >= 3.2:
        s = s_start + rng.exponential(40)
        while s < s_end - 6:
            for k in range(rng.integers(1, 4)):
                add_bicycle(builder, place(s + 2.0 * k, walk_end - 0.35, kerb_z, rng.choice((0.0, math.pi))), rng)
                bikes.append(s + 2.0 * k)
            s += 6 + rng.exponential(40)
    s = s_start + rng.exponential(40)
    while s < s_end:
        if all(abs(s - t) > 2 for t in bikes):
            add_person(builder, place(s, walk_end - 0.45, kerb_z, rng.uniform(0, 2 * math.pi)), rng)
        s += rng.exponential(40)

    # beyond the walkway
    rng = builder.rng = streams[3]
    if block_side.kind == "urban":
        _add_city_block(builder, rng, place, s_start, s_end, walk_end, terrain_z, sign)
    elif block_side.kind == "suburban":
        _add_suburban_lots(builder, rng, place, s_start, s_end, walk_end + 0.3, terrain_z, sign)
    else:
        _add_park(builder, rng, place, s_start, s_end, walk_end, terrain_z)


def _add_city_block(builder, rng, place, s_start, s_end, walk_end, terrain_z, sign):
    """A row of buildings behind the walkway, with gravel yards and green gaps between some."""
    s = s_start
    while s < s_end - 4:
        width = min(rng.uniform(8, 22), s_end - s)
        if width < 5:
            break
        depth = rng.uniform(10, 16)
        setback = rng.uniform(0, 1.0) if rng.random() < 0.7 else 0.0
        if rng.random() < 0.5:  # a front garden of low shrubs or a hedge
            setback = rng.uniform(2.0, 4.5)
            bed_width = setback - rng.uniform(0.3, 1.0)
            add_shrub_bed(builder, place(s + width / 2, walk_end + bed_width / 2, terrain_z), width - 1.0, bed_width,
                          rng.uniform(0.4, 1.3), rng)
        add_building(builder, rng, place(s + width / 2, walk_end + setback + depth / 2), width, depth, "urban",
                     int(rng.integers(2, 7)), (0, -sign))
        s += width
        if rng.random() < 0.4:
            gap = rng.uniform(1.5, 8)
            if gap > 3 and rng.random() < 0.5:  # a gravel yard between two buildings
                pose = place(min(s + gap / 2, s_end), walk_end + 1.2 + 7.0, 0.0)
                builder.box(pose.point(0, 0, terrain_z - 0.1), (gap / 2, 7.0, 0.11), pose.yaw, 49, GRAVEL,
                            (0.42, 0.4, 0.37))
            elif gap > 4:  # a green gap: a tree or bushes
                add_tree(builder, place(min(s + gap / 2, s_end), walk_end + rng.uniform(3, 8), terrain_z), rng, big=0.8)
                add_bush(builder, place(min(s + rng.uniform(1, gap - 1), s_end), walk_end + rng.uniform(1.5, 3), terrain_z),
                         rng)
            s += gap


def _add_suburban_lots(builder, rng, place, s_start, s_end, lot_front, terrain_z, sign):
    """A row of houses a little back from the walkway, each with a hedge, a fence or
    nothing along its front, a shrub bed before it, and a gravel drive, trees and bushes in
    the gap to the next; `lot_front` is the lots' lateral offset."""
    s = s_start
    while s < s_end - 8:
        width = min(rng.uniform(10, 20), s_end - s - 1)
        if width < 6:
            break
        gap = rng.uniform(*HOUSE_GAP)
        depth = rng.uniform(9, 12)
        setback = rng.uniform(*HOUSE_SETBACK)
        front_start, front_end = s, s + width
        add_building(builder, rng, place(s + width / 2, lot_front + setback + depth / 2), width, depth, "suburban",
                     int(rng.integers(*HOUSE_FLOORS)), (0, -sign))
        if gap > 3.2:  # a gravel drive beside the house
            pose = place(s + width + gap / 2, lot_front + (setback + depth) / 2, 0.0)
            builder.box(pose.point(0, 0, terrain_z - 0.1), (1.4, (setback + depth) / 2, 0.11), pose.yaw, 49, GRAVEL,
                        (0.45, 0.43, 0.4))
        draw = rng.random()
        edge_width = 0.0  # metres of the front taken by a hedge or fence
        if draw < 0.4:  # a hedge
            edge_width, hedge_height = rng.uniform(0.7, 1.1), rng.uniform(0.9, 1.8)
            pose = place(0.5 * (front_start + front_end), lot_front + edge_width / 2, terrain_z)
            builder.box(pose.point(0, 0, hedge_height / 2),
                        (0.5 * (front_end - front_start), edge_width / 2, hedge_height / 2), pose.yaw, 70, FOLIAGE,
                        tuple(np.array((0.13, 0.25, 0.07)) * rng.uniform(0.8, 1.2, 3)), (1.0,))
        elif draw < 0.6:  # a fence
            edge_width, fence_height = 0.1, rng.uniform(1.0, 1.6)
            pose = place(0.5 * (front_start + front_end), lot_front + 0.05, terrain_z)
            wood = rng.random() < 0.6
            builder.box(pose.point(0, 0, fence_height / 2), (0.5 * (front_end - front_start), 0.02, fence_height / 2),
                        pose.yaw, 51, FENCE_WOOD if wood else FENCE_METAL,
                        (0.45, 0.33, 0.22) if wood else (0.2, 0.24, 0.2))
        bed_width = setback - edge_width - 0.3
        if bed_width > 0.5 and rng.random() < 0.8:  # a bed of shrubs before the house
            pose = place(0.5 * (front_start + front_end), lot_front + edge_width + 0.1 + bed_width / 2, terrain_z)
            add_shrub_bed(builder, pose, width - 0.6, bed_width, rng.uniform(0.3, 0.9), rng)
        for _ in range(rng.integers(0, 3)):
            add_tree(builder, place(s + width + rng.uniform(0, gap), lot_front + rng.uniform(1, setback + depth / 2),
                                    terrain_z), rng, big=0.8)
        for _ in range(rng.integers(0, 4)):
            add_bush(builder, place(s + width + rng.uniform(0, gap), lot_front + rng.uniform(0.8, setback + depth),
                                    terrain_z, rng.uniform(0, math.pi)), rng)
        s += width + gap


def _add_park(builder, rng, place, s_start, s_end, walk_end, terrain_z):
    """Trees and bushes behind the walkway, sometimes behind a metal fence."""
    if rng.random() < 0.35:
        s = s_start
        while s < s_end - 1:  # a metal fence in panels of up to 30 m
            panel_end = min(s + 30, s_end)
            pose = place(0.5 * (s + panel_end), walk_end + 0.4, terrain_z)
            builder.box(pose.point(0, 0, 0.6), (0.5 * (panel_end - s), 0.02, 0.6), pose.yaw, 51, FENCE_METAL,
                        (0.16, 0.2, 0.16))
            s = panel_end
    s = s_start + rng.uniform(0, 5)
    while s < s_end:
        add_tree(builder, place(s, walk_end + rng.uniform(2.5, 25), terrain_z), rng, big=rng.uniform(0.9, 1.3))
        add_bush(builder, place(s + rng.uniform(0, 8), walk_end + rng.uniform(1.5, 20), terrain_z, rng.uniform(0, math.pi)),
                 rng)
        s += rng.uniform(4, 11)


def add_crossing(builder, road, street, crossing, ground_looks):
    """The cross street's road and sidewalks, traffic lights at the corners, and buildings
    along the cross street. `crossing` is (s_cross, half_width, walk_width): its arc
    length on the main road, the cross street's half width and its sidewalks' width."""
    rng = builder.rng
    s_cross, half_width, walk_width = crossing
    reach = half_width + walk_width
    kerb_line = street.kerb_line
    asphalt, paving, tile = ground_looks["asphalt"], ground_looks["paving"], ground_looks["tile"]
    main_heading = float(road.at(s_cross)[2])
    yaw = main_heading + math.pi / 2  # the cross street's own axis: local x along it
    line_style = street.line_style if street.line_style != 2 else 0
    z_bottom = GROUND_Z - 0.5
    for side in (-1, 1):
        x, y, _ = road.at(s_cross, side * 0.5 * (kerb_line + 50))
        builder.box((x, y, 0.5 * (z_bottom + GROUND_Z)), (0.5 * (50 - kerb_line), half_width, 0.5 * (GROUND_Z - z_bottom)),
                    yaw, 40, ASPHALT, asphalt, (0.0, side * 0.5 * (kerb_line + 50), 1e4, 1e6, line_style, -half_width))
        for end in (-1, 1):
            x, y, _ = road.at(s_cross + end * (half_width + 0.5 * walk_width), side * 0.5 * (kerb_line + 50))
            z_top = GROUND_Z + street.kerb_height
            builder.box((x, y, 0.5 * (z_bottom + z_top)), (0.5 * (50 - kerb_line), 0.5 * walk_width, 0.5 * (z_top - z_bottom)),
                        yaw, 48, PAVING, paving,
                        (-end * (half_width + 0.5 * walk_width), side * 0.5 * (kerb_line + 50), half_width, tile))
    for side in (-1, 1):
        for end in (-1, 1):
            x, y, heading = road.at(s_cross + end * (reach + 0.5), side * (kerb_line + 0.4))
            facing = math.pi if end < 0 else 0.0
            add_traffic_light(builder, Pose(x, y, GROUND_Z + street.kerb_height, float(heading) + facing))
            lateral = kerb_line + street.sidewalk[0 if side < 0 else 1] + 19.0
            while lateral < 46 and rng.random() < 0.8:
                width = rng.uniform(8, 15)
                depth = rng.uniform(10, 14)
                x, y, heading = road.at(s_cross + end * (reach + rng.uniform(0, 1) + depth / 2), side * (lateral + width / 2))
                add_building(builder, rng, Pose(x, y, GROUND_Z, float(heading)), depth, width, "urban",
                             int(rng.integers(2, 6)), (-end, 0))
                lateral += width + rng.uniform(0, 3)


# ----------------------------------------------------------------------------------------
# Traffic


def make_traffic(stream, road, street, d_ego, s_ego, n_frames, reach, ego_top_speed):
    """Moving objects: oncoming and passing traffic, a car far ahead, cyclists, walkers.

    Returns:
        movers: `Primitives` in object frames (owner = track index);
        tracks: float64 (M, 5) rows (s at frame 0, metres per frame along s, lateral d,
        yaw offset from the road heading, ground height).
    """
    builder = PrimitiveBuilder(stream(109))
    tracks = []
    s_end = float(s_ego[n_frames - 1]) + reach  # objects beyond this are never drawn
    has_cyclists = street.lane_width >= 3.3

    def add(template, s_start, speed, lateral, yaw, z=0.0, **kwargs):
        template(builder, Pose(0, 0, 0, 0), builder.rng, owner=len(tracks), **kwargs)
        tracks.append((s_start, speed, lateral, yaw, z))

    def vehicle(s_start, speed, lateral, yaw):
        draw = builder.rng.random()
        if draw < 0.84:
            add(add_car, s_start, speed, lateral, yaw)
        elif draw < 0.89:
            add(add_truck, s_start, speed, lateral, yaw)
        elif draw < 0.94:
            add(add_bus, s_start, speed, lateral, yaw)
        else:
            add(add_motorcycle, s_start, speed, lateral, yaw, raw=32)
            add(add_person, s_start, speed, lateral, yaw, raw=32, seated=True)

    for k in range(street.lanes):  # oncoming lanes, one speed per lane so nobody overlaps
        rng = builder.rng = stream(110, k)
        lateral = (k + 0.5) * street.lane_width - (0.25 if has_cyclists and k == street.lanes - 1 else 0.0)
        speed = rng.uniform(0.8, 1.4)
        s = rng.uniform(-10, 30)
        while s < s_end + speed * n_frames:
            vehicle(s, -speed, lateral, math.pi)
            s += rng.uniform(25, 90)
    for k in range(street.lanes):  # the other lane of the ego direction
        rng = builder.rng = stream(111, k)
        lateral = -(k + 0.5) * street.lane_width
        if abs(lateral - d_ego) < 0.1:
            continue
        speed = rng.uniform(0.6, 1.6)
        s = rng.uniform(-60, -20)
        while s < s_end:
            vehicle(s, speed, lateral, 0.0)
            s += rng.uniform(25, 80)
    rng = builder.rng = stream(112)
    if rng.random() < 0.5:  # a car well ahead in the ego lane, faster than the ego car
        add(add_car, rng.uniform(45, 70), ego_top_speed + 0.3, d_ego, 0.0)
    if has_cyclists:
        rng = builder.rng = stream(113)
        speed = rng.uniform(0.35, 0.6)
        s = rng.uniform(0, 40)
        while s < s_end + speed * n_frames:
            add(add_bicycle, s, -speed, street.road_edge - 0.5, math.pi, raw=31)
            add(add_person, s, -speed, street.road_edge - 0.5, math.pi, raw=31, seated=True)
            s += rng.uniform(40, 120)
    for i, side in enumerate((-1, 1)):  # walkers, one speed per walkway
        rng = builder.rng = stream(114, i)
        lateral = side * (street.kerb_line + street.verge[i] + 0.58 * street.sidewalk[i])
        speed = rng.uniform(0.1, 0.16) * rng.choice((-1, 1))
        s = rng.uniform(-20, 0)
        while s < s_end:
            add(add_person, s, speed, lateral, 0.0 if speed > 0 else math.pi, street.kerb_height)
            s += rng.uniform(12, 50)
    if not tracks:
        return empty_primitives(), np.zeros((0, 5))
    return builder.build(), np.array(tracks, dtype=np.float64).reshape(-1, 5)  # (M, 5)
