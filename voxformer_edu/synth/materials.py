"""How surfaces look: procedural textures and the albedo, mirror weight and gloss of each
material family (`material_albedo` looks a material up in a table of functions).

Value noise comes from an integer hash (no tables, so any coordinate range works); every
octave fades out once it is finer than the pixel footprint, so far surfaces lose texture
the way a real lens integrates it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from voxformer_edu.synth.primitives import (
    ASPHALT, BARK, BRICK, BUS, CAR_CABIN, CAR_PAINT, CLOTH, CONCRETE, FENCE_METAL, FENCE_WOOD, FOLIAGE, GRASS, GRAVEL,
    METAL, PARKING, PAVING, PLASTER, SIGN, SKIN, TIRE, TRUCK_BOX,
)

__all__ = ["lattice_hash", "cell_value", "value_noise", "fbm", "stripe_cover", "periodic", "mix", "SurfacePoints",
           "material_albedo"]


# ----------------------------------------------------------------------------------------
# Procedural textures


def lattice_hash(ix, iy, seed):
    """Uniform float32 in [0, 1) from integer lattice coordinates (int64 arrays) and a seed."""
    h = ix.astype(np.uint32) * np.uint32(0x8DA6B343) ^ iy.astype(np.uint32) * np.uint32(0xD8163841)
    h ^= np.uint32((int(seed) * 0x9E3779B1) & 0xFFFFFFFF)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x2C1B3C6D)
    h ^= h >> np.uint32(12)
    h *= np.uint32(0x297A2D39)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def cell_value(u, v, seed):
    """Hash of the unit cell holding (u, v): one random value per tile, brick or window."""
    return lattice_hash(np.floor(u).astype(np.int64), np.floor(v).astype(np.int64), seed)


def value_noise(u, v, seed):
    """Smooth value noise in [0, 1) with unit lattice spacing."""
    fu, fv = np.floor(u), np.floor(v)
    iu, iv = fu.astype(np.int64), fv.astype(np.int64)
    tu, tv = (u - fu).astype(np.float32), (v - fv).astype(np.float32)
    su, sv = tu * tu * (3 - 2 * tu), tv * tv * (3 - 2 * tv)  # smoothstep weights
    h00, h10 = lattice_hash(iu, iv, seed), lattice_hash(iu + 1, iv, seed)
    h01, h11 = lattice_hash(iu, iv + 1, seed), lattice_hash(iu + 1, iv + 1, seed)
    return h00 + (h10 - h00) * su + (h01 - h00) * sv + (h00 - h10 - h01 + h11) * su * sv


def fbm(u, v, footprint, seed, octaves):
    """Sum of zero-mean noise octaves ((wavelength m, amplitude), ...), footprint-filtered."""
    out = np.zeros(np.shape(u), dtype=np.float32)
    for k, (wavelength, amplitude) in enumerate(octaves):
        weight = np.clip(wavelength / (2.0 * footprint) - 0.5, 0, 1) * amplitude
        if not np.any(weight > 0):
            continue
        out += weight * (value_noise(u / wavelength + 17.3 * k, v / wavelength - 31.1 * k, seed + 101 * k) - 0.5)
    return out


def stripe_cover(x, half_width, footprint):
    """Fraction of a pixel footprint centred at x that a stripe |x| < half_width covers."""
    return np.clip((np.minimum(x + footprint / 2, half_width) - np.maximum(x - footprint / 2, -half_width)) / footprint, 0, 1)


def periodic(x, period):
    """Offset of x from the nearest multiple of period, in [-period/2, period/2)."""
    return x - period * np.floor(x / period + 0.5)


def mix(a, b, w):
    """(1 - w) a + w b with w (K,) broadcast over colour channels."""
    return a + (b - a) * w[..., None]


# ----------------------------------------------------------------------------------------
# Materials


@dataclass
class SurfacePoints:
    """K surface points of one material, as the renderer found them."""

    world: np.ndarray  # float64 (K, 3) hit points, world frame
    local: np.ndarray  # float32 (K, 3) hit points in the primitive's axes (metres from its centre)
    face: np.ndarray  # int8 (K,) face hit (see `primitives.surface_at`)
    local_normal: np.ndarray  # float32 (K, 3) normals in the primitive's axes
    color: np.ndarray  # float32 (K, 3) the primitive's base albedo
    params: np.ndarray  # float32 (K, N_PARAMS) the primitive's material parameters
    half: np.ndarray  # float32 (K, 3) the primitive's half extents
    seed: np.ndarray  # float32 (K,) the primitive's texture offset, metres
    footprint: np.ndarray  # float32 (K,) pixel footprint, metres


_GLASS = np.array((0.025, 0.028, 0.032), dtype=np.float32)


def _zeros(surface):
    return np.zeros(len(surface.face), dtype=np.float32)


def _road_albedo(material, surface):
    """ASPHALT (lane markings, worn wheel tracks, patches, zebra) and PARKING (bay lines).

    params: ASPHALT (lateral offset, arc length of the slab's centre, edge line offset,
    zebra arc length, line style, lane divider); PARKING (lateral offset, arc length,
    bay length or 0).
    """
    wx, wy = surface.world[:, 0], surface.world[:, 1]
    lx, ly, _ = surface.local.T
    color, params, fp = surface.color, surface.params, surface.footprint
    top = surface.face == 4
    grain = fbm(wx, wy, fp, 11, ((0.02, 0.5), (0.05, 0.4), (0.13, 0.25), (0.4, 0.14), (1.5, 0.14), (6.0, 0.12)))
    speck = (cell_value(wx / 0.025, wy / 0.025, 12) > 0.92) * np.clip(0.05 / fp - 0.5, 0, 1) * 0.5
    albedo = color * (1 + grain + speck)[:, None]
    along, lat = params[:, 1] + lx, params[:, 0] + ly  # arc length and lateral offset on the road
    if material == ASPHALT:
        style, lane, edge, zebra = params[:, 4], np.abs(params[:, 5]), params[:, 2], params[:, 3]
        track = periodic(np.abs(lat) - lane / 2, np.maximum(lane, 1.0))
        worn = (lane > 0) & (np.abs(lat) < np.minimum(edge, 1e3))
        albedo = albedo * (1 - 0.1 * worn * stripe_cover(np.abs(track) - 0.85, 0.3, fp))[:, None]
        patch = cell_value(wx / 3.0 + 0.5, wy / 2.0, 14)
        albedo = albedo * np.where(patch > 0.93, 0.8 + 0.4 * cell_value(wx / 3.0 + 0.5, wy / 2.0, 15), 1.0)[:, None]
        period = np.where(style == 1, 12.0, 9.0)
        dash = np.where(style == 1, 6.0, 3.0)
        dashed = stripe_cover(periodic(along, period), dash / 2, fp)
        white = np.where(style < 2, stripe_cover(lat, 0.06, fp) * dashed, 0)
        white += np.where(params[:, 5] > 0, stripe_cover(np.abs(lat) - lane, 0.06, fp)
                          * stripe_cover(periodic(along, 9.0), 1.5, fp), 0)
        white += stripe_cover(np.abs(lat) - edge, 0.07, fp)
        white += stripe_cover(along - zebra, 1.5, fp) * stripe_cover(periodic(lat, 1.0), 0.25, fp)
        yellow = np.where(style == 2, stripe_cover(np.abs(lat) - 0.12, 0.055, fp), 0)
    else:
        bay = params[:, 2]
        white = np.where(bay > 0, stripe_cover(periodic(along, np.maximum(bay, 1)), 0.06, fp), 0)
        yellow = np.zeros(len(surface.face), dtype=np.float32)
    wear = np.clip(0.75 + 1.5 * fbm(wx, wy, fp, 13, ((0.1, 0.6), (0.5, 0.6))), 0, 1)
    albedo = mix(albedo, np.array((0.72, 0.72, 0.7), np.float32), np.clip(white, 0, 1) * wear * top)
    albedo = mix(albedo, np.array((0.7, 0.52, 0.1), np.float32), np.clip(yellow, 0, 1) * wear * top)
    return albedo, _zeros(surface), _zeros(surface)


def _paving_albedo(material, surface):
    """Square tiles with joints, a kerb stone row, concrete sides. params: (lateral offset,
    arc length, kerb offset, tile size)."""
    wx, wy = surface.world[:, 0], surface.world[:, 1]
    lx, ly, lz = surface.local.T
    color, params, fp = surface.color, surface.params, surface.footprint
    top = surface.face == 4
    along, lat = params[:, 1] + lx, params[:, 0] + ly
    tile = np.maximum(params[:, 3], 0.1)
    tile_value = cell_value(along / tile, lat / tile, 21)
    joint = np.maximum(stripe_cover(periodic(along, tile), 0.006, fp), stripe_cover(periodic(lat, tile), 0.006, fp))
    grain = fbm(wx, wy, fp, 22, ((0.012, 0.3), (0.04, 0.2), (0.15, 0.1), (2.0, 0.1)))
    visible = np.clip(tile / (2 * fp) - 0.5, 0, 1)
    albedo = color * (1 + grain + (tile_value - 0.5) * 0.25 * visible)[:, None]
    albedo = albedo * (1 - 0.45 * joint * visible)[:, None]
    kerb = top & (np.abs(lat) - params[:, 2] >= 0) & (np.abs(lat) - params[:, 2] < 0.2)
    stone = np.array((0.62, 0.61, 0.6), np.float32) * (1 + fbm(wx, wy, fp, 23, ((0.01, 0.4), (0.05, 0.2))))[:, None]
    albedo = np.where(kerb[:, None], stone, albedo)
    side = ~top
    concrete = np.array((0.58, 0.57, 0.55), np.float32) * (
        1 + fbm(lx + wy, lz, fp, 24, ((0.01, 0.3), (0.04, 0.2), (0.3, 0.1))))[:, None]
    albedo = np.where(side[:, None], concrete, albedo)
    return albedo, _zeros(surface), _zeros(surface)


def _grass_albedo(material, surface):
    wx, wy = surface.world[:, 0], surface.world[:, 1]
    color, fp = surface.color, surface.footprint
    top = surface.face == 4
    grain = fbm(wx, wy, fp, 31, ((0.012, 0.7), (0.03, 0.5), (0.1, 0.35), (0.5, 0.25), (2.5, 0.25)))
    patch = np.clip((value_noise(wx / 4.0, wy / 4.0, 32) - 0.62) * 4, 0, 1)  # dry patches
    albedo = mix(color * (1 + grain)[:, None], np.array((0.3, 0.25, 0.16), np.float32) * (1 + grain)[:, None], patch * 0.8)
    albedo = np.where(top[:, None], albedo, np.array((0.25, 0.2, 0.14), np.float32))
    return albedo, _zeros(surface), _zeros(surface)


def _gravel_albedo(material, surface):
    wx, wy = surface.world[:, 0], surface.world[:, 1]
    grain = fbm(wx, wy, surface.footprint, 41, ((0.01, 0.8), (0.03, 0.5), (0.12, 0.2), (1.0, 0.15)))
    return surface.color * (1 + grain)[:, None], _zeros(surface), _zeros(surface)


def _wall_albedo(material, surface):
    """BRICK, PLASTER, CONCRETE walls with windows, shop fronts, a door, and a dark roof.

    params: (window spacing, window width, window height, floor height, ground-floor
    height, shop front 0/1), metres; a wall with spacing 0 has no windows.
    """
    wx, wy = surface.world[:, 0], surface.world[:, 1]
    lx, ly, lz = surface.local.T
    face, color, half, fp, seed = surface.face, surface.color, surface.half, surface.footprint, surface.seed
    along = np.where(face < 2, ly, lx)
    face_half = np.where(face < 2, half[:, 1], half[:, 0])
    z = lz + half[:, 2]  # height above the building's base
    wall_height = 2 * half[:, 2]
    if material == BRICK:
        brick_h, brick_w = 0.075, 0.24
        row = np.floor(z / brick_h)
        shift = 0.5 * brick_w * (row % 2)
        brick_value = cell_value((along + shift + seed) / brick_w, row, 51)
        visible = np.clip(brick_h / (2 * fp) - 0.5, 0, 1)
        mortar = np.maximum(stripe_cover(periodic(z, brick_h), 0.007, fp),
                            stripe_cover(periodic(along + shift, brick_w), 0.007, fp))
        wall = color * (1 + (brick_value - 0.5) * 0.35 * visible + fbm(along, z, fp, 52, ((0.02, 0.15), (1.0, 0.06))))[:, None]
        wall = mix(wall, np.array((0.55, 0.53, 0.5), np.float32), mortar * visible * 0.8)
    elif material == PLASTER:
        wall = color * (1 + fbm(along + seed, z, fp, 53, ((0.05, 0.015), (0.8, 0.03), (3.0, 0.04), (9.0, 0.03))))[:, None]
        wall = np.where((z < 0.5)[:, None], np.array((0.4, 0.39, 0.37), np.float32), wall)  # plinth
    else:
        seams = np.maximum(stripe_cover(periodic(z, 3.0), 0.01, fp), stripe_cover(periodic(along + seed, 1.5), 0.01, fp))
        wall = color * (1 + fbm(along + seed, z, fp, 54, ((0.02, 0.2), (0.1, 0.12), (0.6, 0.08), (3.0, 0.06)))
                        - 0.35 * seams)[:, None]
    wall = wall * (0.84 + 0.16 * np.clip(z / 3.0, 0, 1))[:, None]  # weathering near the ground

    spacing, win_w, win_h, floor_h, ground_h, shop = surface.params.T
    has = spacing > 0  # a wall without window parameters has no windows
    spacing, floor_h = np.where(has, spacing, 1.0), np.where(has, floor_h, 1.0)
    n_cols = np.where(has, np.floor((2 * face_half - 1.0) / spacing), 0)
    a = along + n_cols * spacing / 2
    col = np.floor(a / spacing)
    x_in = a - (col + 0.5) * spacing  # offset from the window column's centre
    in_cols = (n_cols >= 1) & (col >= 0) & (col < n_cols)
    z_in = periodic(z - ground_h - 0.85 - win_h / 2, floor_h)  # offset from the window row's centre
    upper = (z > ground_h) & (z < wall_height - 0.7)
    window = in_cols & upper & (np.abs(x_in) < win_w / 2) & (np.abs(z_in) < win_h / 2)
    frame = window & ((np.abs(x_in) > win_w / 2 - 0.07) | (np.abs(z_in) > win_h / 2 - 0.07))
    shopfront = in_cols & (shop > 0) & (z > 0.45) & (z < ground_h - 0.6) & (np.abs(x_in) < spacing / 2 - 0.25)
    ground_win = in_cols & (shop == 0) & (np.abs(x_in) < win_w / 2) & (np.abs(z - 0.9 - win_h / 2) < win_h / 2)
    door = (in_cols & (col == np.floor(cell_value(seed, face, 55) * np.maximum(n_cols, 1))) & (np.abs(x_in) < 0.55)
            & (z < 2.3))
    glass = (window & ~frame) | shopfront | (ground_win & ~door)
    window_value = cell_value(col + 7.1 * face, np.floor((z - ground_h) / floor_h) + seed, 56)
    inside = np.array((0.06, 0.05, 0.045), np.float32) * (0.5 + 2.5 * window_value)[:, None]
    inside = np.where((window_value > 0.85)[:, None], np.array((0.5, 0.42, 0.3), np.float32), inside)  # curtains
    walls = face < 4
    band = (z > ground_h - 0.3) & (np.abs(periodic(z - ground_h + 0.15, floor_h)) < 0.15) & (z < wall_height - 0.5)
    sill = window & ~frame & (np.abs(z_in + win_h / 2) < 0.1)
    wall = np.where(band[:, None], wall * np.float32(0.82), wall)
    albedo = np.where((walls & glass)[:, None], inside * 0.35 + _GLASS, wall)
    albedo = np.where((walls & sill)[:, None], np.array((0.7, 0.69, 0.66), np.float32), albedo)
    albedo = np.where((walls & frame)[:, None], np.array((0.75, 0.75, 0.72), np.float32), albedo)
    albedo = np.where((walls & door)[:, None], np.array((0.22, 0.13, 0.08), np.float32), albedo)
    mirror = np.where(walls & glass, 0.85, 0.0).astype(np.float32)
    roof = np.array((0.2, 0.19, 0.18), np.float32) * (1 + fbm(wx, wy, fp, 57, ((0.05, 0.2), (1.0, 0.1))))[:, None]
    albedo = np.where(walls[:, None], albedo, roof)
    return albedo, mirror, _zeros(surface)


def _paint(surface):
    """Vehicle paint with a faint large-scale waviness."""
    lx, ly, lz = surface.local.T
    return surface.color * (1 + fbm(lx + surface.seed, lz + ly, surface.footprint, 61, ((0.3, 0.02),)))[:, None]


def _car_body_albedo(material, surface):
    """CAR_PAINT: paint with door seams, lamps, a number plate and black bumper strips."""
    lx, ly, lz = surface.local.T
    face, fp = surface.face, surface.footprint
    hx, hy, hz = surface.half.T
    paint = _paint(surface)
    front, rear, sides = face == 0, face == 1, (face == 2) | (face == 3)
    lamp = (front | rear) & (np.abs(ly) > hy - 0.45) & (np.abs(ly) < hy - 0.1) & (lz > hz - 0.2)
    plate = (front | rear) & (np.abs(ly) < 0.26) & (np.abs(lz + 0.02) < 0.06)
    bumper = (face < 4) & (lz < -hz + 0.12)
    seam = sides & np.maximum(stripe_cover(lx - 0.1 * hx, 0.006, fp), stripe_cover(lx + 0.35 * hx, 0.006, fp)).astype(bool)
    albedo = np.where(bumper[:, None], np.array((0.05, 0.05, 0.05), np.float32), paint)
    albedo = np.where(seam[:, None], paint * 0.4, albedo)
    albedo = np.where((lamp & front)[:, None], np.array((0.8, 0.8, 0.75), np.float32), albedo)
    albedo = np.where((lamp & rear)[:, None], np.array((0.55, 0.04, 0.03), np.float32), albedo)
    albedo = np.where(plate[:, None], np.array((0.8, 0.8, 0.78), np.float32), albedo)
    gloss = np.where(bumper, 0.05, 0.5).astype(np.float32)
    mirror = np.where(bumper | lamp | plate, 0.0, 0.06).astype(np.float32)
    return albedo, mirror, gloss


def _glazed(paint, glass):
    """Paint with windows: tinted glass mirrors part of the sky and shines."""
    albedo = np.where(glass[:, None], _GLASS, paint)
    mirror = np.where(glass, 0.45, 0.06).astype(np.float32)
    gloss = np.where(glass, 0.9, 0.5).astype(np.float32)
    return albedo, mirror, gloss


def _car_cabin_albedo(material, surface):
    """CAR_CABIN: windows between pillars; params[0] > 0 marks a truck's cab (no rear
    window, no middle pillar)."""
    lx, ly, lz = surface.local.T
    face = surface.face
    hx, hy, hz = surface.half.T
    paint = _paint(surface)
    front, rear, sides = face == 0, face == 1, (face == 2) | (face == 3)
    truck = surface.params[:, 0] > 0
    pillar = (np.abs(lx) > hx - 0.12) | ((np.abs(lx - 0.1 * hx) < 0.06) & ~truck)
    glass_side = sides & ~pillar & (lz > np.where(truck, 0.0, -hz + 0.06)) & (lz < hz - 0.07)
    glass_end = ((front | (rear & ~truck)) & (np.abs(ly) < hy - 0.08) & (lz > np.where(truck, -0.1, -hz + 0.05))
                 & (lz < hz - 0.07))
    return _glazed(paint, glass_side | glass_end)


def _bus_albedo(material, surface):
    """BUS: a row of side windows, a windscreen and a dark skirt."""
    lx, ly, lz = surface.local.T
    face = surface.face
    hx, hy, hz = surface.half.T
    paint = _paint(surface)
    front, sides = face == 0, (face == 2) | (face == 3)
    z = lz + hz
    pillar = np.abs(periodic(lx + surface.seed, 1.3)) < 0.08
    glass_side = sides & ~pillar & (z > 0.8) & (z < 2 * hz - 0.35)
    glass_end = front & (np.abs(ly) < hy - 0.12) & (z > 0.7) & (z < 2 * hz - 0.25)
    paint = np.where((z < 0.15)[:, None], np.array((0.08, 0.08, 0.08), np.float32), paint)
    return _glazed(paint, glass_side | glass_end)


def _tire_albedo(material, surface):
    """Black rubber with a metal rim on the wheel's flanks."""
    lx, _, lz = surface.local.T
    rim = (np.sqrt(lx * lx + lz * lz) < 0.55 * surface.half[:, 0]) & (np.abs(surface.local_normal[:, 1]) > 0.5)
    albedo = np.where(rim[:, None], np.array((0.45, 0.45, 0.46), np.float32), np.array((0.035, 0.035, 0.035), np.float32))
    return albedo, _zeros(surface), np.where(rim, 0.4, 0.0).astype(np.float32)


def _bark_albedo(material, surface):
    lx, ly, lz = surface.local.T
    fp = surface.footprint
    u = 0.7 * (lx + ly) + surface.seed  # around the trunk
    grain = fbm(u, lz, fp, 71, ((0.02, 0.3), (0.06, 0.3), (0.25, 0.15)))
    streak = value_noise(u / 0.03, lz / 0.4, 72) - 0.5
    albedo = surface.color * (1 + grain + 0.35 * streak * np.clip(0.03 / fp - 0.5, 0, 1))[:, None]
    return albedo, _zeros(surface), _zeros(surface)


def _foliage_albedo(material, surface):
    """Leaf clumps (noise projected along the normal's dominant axes), darker inside and
    below, with a few yellow leaves."""
    lx, ly, lz = surface.local.T
    fp, seed = surface.footprint, surface.seed
    n = np.abs(surface.local_normal)
    octaves = ((0.04, 0.9), (0.1, 0.7), (0.3, 0.5), (1.0, 0.3))
    grain = (n[:, 0] * fbm(ly + seed, lz, fp, 81, octaves) + n[:, 1] * fbm(lx - seed, lz, fp, 82, octaves)
             + n[:, 2] * fbm(lx, ly + seed, fp, 83, octaves)) / (n.sum(1) + 1e-6)
    clump = np.clip(0.5 + 2.0 * grain, 0.08, 1.6)
    gaps = np.clip((value_noise(lx / 0.35 + seed, (ly + lz) / 0.35, 85) - 0.72) * 6, 0, 1)  # deep holes between leaf clumps
    clump = clump * (1 - 0.8 * gaps * np.clip(0.35 / fp - 0.5, 0, 1))
    height = np.clip(0.5 + 0.5 * lz / surface.half[:, 2], 0, 1)
    occlusion = 0.45 + 0.55 * height
    yellow = (cell_value(lx / 0.5 + seed, lz / 0.5, 84) > 0.9) * 0.3
    albedo = surface.color * (clump * occlusion)[:, None] * (1 + yellow[:, None] * np.array((0.6, 0.3, -0.3), np.float32))
    return albedo, _zeros(surface), _zeros(surface)


def _metal_albedo(material, surface):
    lx, ly, lz = surface.local.T
    grain = fbm(lx + ly + surface.seed, lz, surface.footprint, 91, ((0.05, 0.06), (0.5, 0.06)))
    return surface.color * (1 + grain)[:, None], _zeros(surface), np.full(len(surface.face), 0.3, np.float32)


def _sign_albedo(material, surface):
    """Traffic signs and lights. params: (shape 0 round / 1 plate / 2 traffic light,
    variant: round 0 red ring / 1 blue disc, plate 0 blue square / 1 yellow diamond)."""
    lx, ly, lz = surface.local.T
    face, seed = surface.face, surface.seed
    count = len(face)
    shape, variant = surface.params[:, 0], surface.params[:, 1]
    front = surface.local_normal[:, 0] > 0.3
    R = surface.half[:, 1]
    r = np.sqrt(ly * ly + lz * lz) / R
    red, white = np.array((0.62, 0.04, 0.04), np.float32), np.array((0.85, 0.85, 0.83), np.float32)
    blue, black = np.array((0.04, 0.15, 0.5), np.float32), np.array((0.04, 0.04, 0.04), np.float32)
    yellow = np.array((0.8, 0.6, 0.05), np.float32)
    round_red = mix(np.broadcast_to(white, (count, 3)), red, (r > 0.75).astype(np.float32))
    round_red = np.where(((np.abs(lz) < 0.13 * R) & (np.abs(ly) < 0.55 * R) & (r < 0.7))[:, None], black, round_red)
    round_blue = np.where(((np.abs(ly) < 0.12 * R) & (np.abs(lz) < 0.6 * R) & (r < 0.9))[:, None], white, blue)
    square = np.where(((np.abs(ly) > 0.85 * R) | (np.abs(lz) > 0.85 * R))[:, None], white, blue)
    diamond = np.where(((np.abs(ly) + np.abs(lz)) < 0.8 * R)[:, None], yellow, white)
    albedo = np.where((shape == 0)[:, None], np.where((variant == 0)[:, None], round_red, round_blue),
                   np.where((variant == 0)[:, None], square, diamond))
    # traffic light: three lamps on the front face, one of them lit (chosen by the seed)
    lamp_on = np.floor(seed) % 3
    lamps = np.stack([np.abs(lz - 0.28 * (1 - k)) for k in range(3)], -1)  # (K, 3)
    which = np.argmin(lamps, -1)
    lit = (lamps.min(-1) < 0.09) & (np.abs(ly) < 0.09)
    lamp_color = np.where((which == lamp_on)[:, None],
                          np.array(((0.9, 0.15, 0.1), (0.9, 0.7, 0.1), (0.2, 0.9, 0.4)), np.float32)[which],
                          np.array((0.1, 0.1, 0.1), np.float32))
    light = np.where(lit[:, None], lamp_color, black * 1.5)
    albedo = np.where((shape == 2)[:, None], np.where((face == 0)[:, None], light, black * 2), albedo)
    albedo = np.where((front | (shape == 2))[:, None], albedo, np.array((0.45, 0.45, 0.46), np.float32))  # the plate's back
    return albedo, _zeros(surface), _zeros(surface)


def _fence_albedo(material, surface):
    """FENCE_WOOD: boards with gaps and grain; FENCE_METAL: bars between two rails."""
    lx, ly, lz = surface.local.T
    face, half, fp = surface.face, surface.half, surface.footprint
    along = np.where(face < 2, ly, lx) + surface.seed
    z = lz + half[:, 2]
    if material == FENCE_WOOD:
        board = cell_value(along / 0.12, 0.0, 101)
        gap = stripe_cover(periodic(along, 0.12), 0.008, fp)
        grain = fbm(along, z, fp, 102, ((0.01, 0.2), (0.2, 0.08)))
        albedo = surface.color * ((1 + (board - 0.5) * 0.3 + grain) * (1 - 0.6 * gap))[:, None]
    else:
        bar = stripe_cover(periodic(along, 0.13), 0.015, fp)
        rail = np.maximum(stripe_cover(z - 2 * half[:, 2] + 0.06, 0.03, fp), stripe_cover(z - 0.12, 0.03, fp))
        albedo = surface.color * (0.45 + 0.55 * np.maximum(bar, rail))[:, None]
    return albedo, _zeros(surface), _zeros(surface)


def _cloth_albedo(material, surface):
    lx, ly, lz = surface.local.T
    grain = fbm(lx + surface.seed, lz + ly, surface.footprint, 111, ((0.03, 0.2), (0.15, 0.2)))
    return surface.color * (1 + grain)[:, None], _zeros(surface), _zeros(surface)


def _skin_albedo(material, surface):
    """A face, with hair on top and at the back of the head."""
    lx, _, lz = surface.local.T
    hair = (lz > 0.3 * surface.half[:, 2]) | (lx < -0.4 * surface.half[:, 0])
    return np.where(hair[:, None], np.array((0.07, 0.05, 0.04), np.float32), surface.color), _zeros(surface), _zeros(surface)


def _truck_box_albedo(material, surface):
    """A cargo box with vertical ribs."""
    lx, ly, lz = surface.local.T
    along = np.where(surface.face < 2, ly, lx)
    ribs = stripe_cover(periodic(along + surface.seed, 0.4), 0.02, surface.footprint)
    grain = fbm(along, lz, surface.footprint, 121, ((0.5, 0.03), (3.0, 0.04)))
    return surface.color * (1 - 0.12 * ribs + grain)[:, None], _zeros(surface), np.full(len(surface.face), 0.2, np.float32)


_ALBEDO_BY_MATERIAL = {
    ASPHALT: _road_albedo, PARKING: _road_albedo, PAVING: _paving_albedo, GRASS: _grass_albedo,
    GRAVEL: _gravel_albedo, BRICK: _wall_albedo, PLASTER: _wall_albedo, CONCRETE: _wall_albedo,
    CAR_PAINT: _car_body_albedo, CAR_CABIN: _car_cabin_albedo, BUS: _bus_albedo, TIRE: _tire_albedo,
    BARK: _bark_albedo, FOLIAGE: _foliage_albedo, METAL: _metal_albedo, SIGN: _sign_albedo,
    FENCE_WOOD: _fence_albedo, FENCE_METAL: _fence_albedo, CLOTH: _cloth_albedo, SKIN: _skin_albedo,
    TRUCK_BOX: _truck_box_albedo,
}


def material_albedo(material: int, surface: SurfacePoints):
    """Albedo, mirror weight and gloss of K surface points of one material.

    Args:
        material: the material (int, see `primitives`).
        surface: `SurfacePoints` of K points of that material.

    Returns:
        albedo float32 (K, 3) in 0..1, mirror float32 (K,) in 0..1 (how much of the
        reflected sky a surface shows), gloss float32 (K,) (strength of the sun's highlight).
    """
    if material not in _ALBEDO_BY_MATERIAL:
        raise ValueError(f"unknown material {material}")
    return _ALBEDO_BY_MATERIAL[material](material, surface)
