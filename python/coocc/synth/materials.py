"""What a nusc-sim surface looks like where a ray meets it (docs/design.md §10): its colour,
its LiDAR reflectivity and whether it is glass — the one description both the cameras and
the LiDAR read, so that the two sensors agree.

The class shows in structure drawn in each instance's own frame: windows, wheels and
lights on vehicles (a window band with pillars on a bus, a windowed cab before a ribbed
cargo box on a truck, ribs on a trailer, hazard stripes on a construction boom), head,
torso, legs and shoes on a pedestrian, banded cones, striped or concrete barriers, façades
with floors of windows, trunks and leafy crowns; the ground in metric-scale textures
(asphalt speckle, paving joints, grass and gravel).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coocc.synth.scene import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONE,
    CONSTRUCTION,
    MANMADE,
    MOTORCYCLE,
    PEDESTRIAN,
    TRAILER,
    TRUCK,
    VEGETATION,
)
from coocc.synth.sim_scene import (
    ASPHALT,
    DIRT,
    GRASS,
    GRAVEL,
    LUMA,
    PAVING,
    POLE,
    VEHICLES,
    WALL,
    SimScene,
    axle_positions,
    truck_cab,
)

GLASS = np.array([0.07, 0.09, 0.11], np.float32)
TYRE = np.array([0.04, 0.04, 0.045], np.float32)
SKIN = np.array([[0.85, 0.66, 0.52], [0.62, 0.45, 0.33], [0.36, 0.25, 0.18]], np.float32)
GLASS_REFLECTIVITY = 0.02  # glass transmits and mirrors the beam: almost nothing returns
BAND_REFLECTIVITY = 0.75  # retro-reflective bands and lamps


@dataclass(frozen=True)
class Surface:
    """Per hit: albedo (R, 3) in [0, 1], reflectivity (R,), glass (R,) and a lamp flag (R,)
    (lamps glow at dusk)."""

    albedo: np.ndarray
    reflectivity: np.ndarray
    glass: np.ndarray
    lamp: np.ndarray


def hash01(ix: np.ndarray, iy: np.ndarray, salt: int) -> np.ndarray:
    """A repeatable pseudo-random value in [0, 1) per integer lattice point."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (salt * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def value_noise(x: np.ndarray, y: np.ndarray, scale: float, salt: int) -> np.ndarray:
    """Smooth noise in [-1, 1] at ``scale`` metres of metric coordinates."""
    gx, gy = x / scale, y / scale
    ix, iy = np.floor(gx), np.floor(gy)
    fx, fy = gx - ix, gy - iy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    a, b = hash01(ix, iy, salt), hash01(ix + 1, iy, salt)
    c, d = hash01(ix, iy + 1, salt), hash01(ix + 1, iy + 1, salt)
    out: np.ndarray = (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy
    return (2 * out - 1).astype(np.float32)


def _luminance(c: np.ndarray) -> np.ndarray:
    out: np.ndarray = c @ LUMA.astype(np.float32)
    return out


def _ground(scene: SimScene, voxel: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    i, j = voxel[:, 0], voxel[:, 1]
    material = scene.ground_material[i, j]
    x, y = p[:, 0], p[:, 1]
    factor = np.ones(len(p), np.float32)
    asphalt = material == ASPHALT
    factor[asphalt] += 0.12 * value_noise(x[asphalt], y[asphalt], 0.6, 1) + 0.1 * (
        hash01(np.floor(x[asphalt] / 0.05), np.floor(y[asphalt] / 0.05), 2) - 0.5
    )
    paving = material == PAVING
    joints = (np.mod(x[paving], 0.5) < 0.04) | (np.mod(y[paving], 0.5) < 0.04)
    tile = hash01(np.floor(x[paving] / 0.5), np.floor(y[paving] / 0.5), 3)
    factor[paving] *= np.where(joints, 0.65, 0.9 + 0.2 * tile)
    grass = material == GRASS
    factor[grass] += 0.25 * value_noise(x[grass], y[grass], 0.3, 4) + 0.15 * value_noise(
        x[grass], y[grass], 2.5, 5
    )
    dirt = material == DIRT
    factor[dirt] += 0.2 * value_noise(x[dirt], y[dirt], 1.0, 6)
    gravel = material == GRAVEL
    factor[gravel] += 0.35 * (
        hash01(np.floor(x[gravel] / 0.06), np.floor(y[gravel] / 0.06), 7) - 0.5
    )
    albedo = scene.ground_albedo[i, j] * factor[:, None]
    return albedo, scene.ground_reflectivity[i, j] * factor


def surfaces(scene: SimScene, voxel: np.ndarray, point: np.ndarray, face: np.ndarray) -> Surface:
    """The surface at R ray hits: ``voxel`` (R, 3) the hit voxels, ``point`` (R, 3) the
    entry points (LiDAR frame), ``face`` (R,) the faces entered (raycast's codes)."""
    n = len(point)
    albedo = np.zeros((n, 3), np.float32)
    refl = np.zeros(n, np.float32)
    glass = np.zeros(n, bool)
    lamp = np.zeros(n, bool)
    inst = scene.instance[voxel[:, 0], voxel[:, 1], voxel[:, 2]].astype(np.int64)
    ground = inst == 0
    if ground.any():
        albedo[ground], refl[ground] = _ground(scene, voxel[ground], point[ground])
    rows = np.nonzero(~ground)[0]
    if not len(rows):
        return Surface(np.clip(albedo, 0, 1), refl, glass, lamp)
    t = scene.instances
    ids = inst[rows]
    label = t.label[ids]
    c, s = np.cos(t.yaw[ids]), np.sin(t.yaw[ids])
    d = point[rows] - t.centre[ids]
    u, v, w = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]
    length, width, height = t.size[ids, 0], t.size[ids, 1], t.size[ids, 2]
    col, col2 = t.colour[ids].copy(), t.colour2[ids]
    out = col.copy()
    is_glass = np.zeros(len(rows), bool)
    is_lamp = np.zeros(len(rows), bool)
    is_retro = np.zeros(len(rows), bool)  # retro-reflective: bright to the LiDAR, not glowing
    dark = np.zeros(len(rows), bool)
    # Which way the face looks in the instance frame: along its length or across it.
    fr = face[rows]
    normal_axis = np.where(fr < 2, 0, np.where(fr < 4, 1, 2))
    along_u = np.abs(np.where(normal_axis == 0, c, np.where(normal_axis == 1, s, 0.0))) > 0.7

    veh = np.isin(label, VEHICLES)
    if veh.any():
        k = np.nonzero(veh)[0]
        uk, wk, lk, hk, wid = u[k], w[k], length[k], height[k], width[k]
        positions = axle_positions(label[k], lk)
        near = np.nanmin(np.abs(uk[:, None] - positions), axis=1) < 0.33
        tyre = near & (wk < 0.62)
        chassis = (wk < 0.32) & ~tyre
        rel = wk / hk
        glass_k = np.zeros(len(k), bool)
        car = label[k] == CAR
        cab_u = uk + 0.05 * lk
        glass_k |= (
            car
            & (rel > 0.6)
            & (rel < 0.95)
            & (np.abs(cab_u) < 0.275 * lk - 0.12)
            & (np.abs(cab_u) > 0.06)
        )
        truck = label[k] == TRUCK
        cab = truck_cab(lk)
        in_cab = uk > lk / 2 - cab
        glass_k |= truck & in_cab & (rel > 0.52) & (rel < 0.8)
        ribs = truck & ~in_cab & (np.mod(uk, 0.8) < 0.08)
        bus = label[k] == BUS
        band = (rel > 0.42) & (rel < 0.82)
        pillars = np.mod(uk, 1.3) < 0.14
        glass_k |= bus & band & ((~pillars & (np.abs(uk) < lk / 2 - 0.3)) | (uk > lk / 2 - 0.3))
        trailer = label[k] == TRAILER
        ribs |= trailer & (np.mod(uk, 0.6) < 0.07)
        cons = label[k] == CONSTRUCTION
        glass_k |= (
            cons & (v[k] > 0) & (rel > 0.62) & (rel < 0.93) & (np.abs(uk + 0.15 * lk) < 0.13 * lk)
        )
        boom = cons & (v[k] < 0) & (rel > 0.58)
        stripes = boom & (np.mod(uk + wk, 0.5) < 0.25)
        tracks = cons & (wk < 0.7) & (np.abs(v[k]) > wid / 2 - 0.6)
        ends = np.abs(uk) > lk / 2 - 0.15
        lights = ends & (rel > 0.3) & (rel < 0.45) & (np.abs(v[k]) > wid / 2 - 0.45)
        ok = out[k]
        ok[truck & ~in_cab] = col2[k][truck & ~in_cab]
        ok[ribs] *= 0.75
        ok[stripes] = np.array([0.08, 0.08, 0.08])
        ok[bus & (rel > 0.3) & (rel < 0.36)] = col2[k][bus & (rel > 0.3) & (rel < 0.36)]
        ok[chassis | tracks] = np.array([0.12, 0.12, 0.12])
        ok[tyre] = TYRE
        ok[glass_k] = GLASS
        front = lights & (uk > 0)
        ok[front] = np.array([0.95, 0.95, 0.85])
        ok[lights & (uk < 0)] = np.array([0.75, 0.05, 0.04])
        out[k] = ok
        is_glass[k] = glass_k
        is_lamp[k] = lights
        dark[k] = tyre
    two = np.isin(label, (BICYCLE, MOTORCYCLE))
    if two.any():
        k = np.nonzero(two)[0]
        r = np.where(label[k] == BICYCLE, 0.32, 0.38)
        centres = np.stack([length[k] / 2 - r, -length[k] / 2 + r], axis=1)
        ring = np.min(np.hypot(u[k][:, None] - centres, (w[k] - r)[:, None]), axis=1)
        wheel = (ring > 0.6 * r) & (ring < 1.3 * r) & (w[k] < 2 * r + 0.1)
        seat = (label[k] == MOTORCYCLE) & (w[k] > 0.55 * height[k]) & (w[k] < 0.8 * height[k])
        ok = out[k]
        ok[seat] = np.array([0.06, 0.06, 0.06])
        ok[wheel] = TYRE
        out[k] = ok
        dark[k] = wheel
    ped = label == PEDESTRIAN
    if ped.any():
        k = np.nonzero(ped)[0]
        rel = w[k] / height[k]
        skin = SKIN[ids[k] % len(SKIN)]
        ok = out[k]
        ok[rel < 0.48] = col2[k][rel < 0.48]
        ok[rel < 0.05] = np.array([0.08, 0.07, 0.07])
        ok[rel > 0.86] = skin[rel > 0.86]
        ok[rel > 0.96] = np.array([0.12, 0.09, 0.07])
        out[k] = ok
    bar = label == BARRIER
    if bar.any():
        k = np.nonzero(bar)[0]
        plank = t.style[ids[k]] == 0
        stripe = plank & (np.mod(u[k] + w[k], 0.6) < 0.3) & (w[k] > 0.6 * height[k])
        legs = plank & (w[k] <= 0.6 * height[k])
        concrete = ~plank
        ok = out[k]
        grey = (0.4 + 0.3 * hash01(ids[k], ids[k], 11))[:, None] * np.array([1.0, 0.98, 0.94])
        ok[concrete] = (
            grey[concrete] * np.where(np.mod(u[k][concrete], 2.0) < 0.05, 0.6, 1.0)[:, None]
        )
        ok[stripe] = col2[k][stripe]
        ok[legs] = np.array([0.2, 0.2, 0.2])
        out[k] = ok
    cone = label == CONE
    if cone.any():
        k = np.nonzero(cone)[0]
        rel = w[k] / height[k]
        band = ((rel > 0.45) & (rel < 0.6)) | ((rel > 0.72) & (rel < 0.82))
        ok = out[k]
        ok[band] = col2[k][band]
        ok[rel < 0.1] = np.array([0.06, 0.06, 0.06])
        out[k] = ok
        is_retro[k] = band
    man = label == MANMADE
    if man.any():
        k = np.nonzero(man)[0]
        style = t.style[ids[k]]
        building = style == 0
        side = face[rows[k]] < 4
        a = np.where(along_u[k], v[k], u[k])  # the coordinate along the façade
        floor_h = 3.0 + 0.6 * hash01(ids[k], ids[k], 12)
        fw = np.mod(w[k], floor_h) / floor_h
        window = (
            building
            & side
            & (w[k] > 0.3)
            & (fw > 0.3)
            & (fw < 0.8)
            & (np.mod(a, 2.6) / 2.6 > np.where(w[k] < floor_h, 0.05, 0.25))
            & (np.mod(a, 2.6) / 2.6 < 0.78)
        )
        roof = building & ~side
        ok = out[k]
        muted = 0.5 * col[k] + 0.5 * np.array([0.62, 0.58, 0.52])
        ok[building] = muted[building]
        ok[roof] = np.array([0.3, 0.3, 0.32])
        ok[window] = GLASS
        pole = style == POLE
        sign = pole & (w[k] > height[k] - 1.2) & (np.abs(v[k]) > 0.12)
        ok[sign] = col2[k][sign]
        wall = style == WALL
        bricks = wall & (np.mod(w[k], 0.25) < 0.03)
        ok[bricks] *= 0.7
        out[k] = ok
        is_glass[k] = window
        is_lamp[k] = pole & (w[k] > height[k] - 0.3) & (u[k] > 0.3)
    veg = label == VEGETATION
    if veg.any():
        k = np.nonzero(veg)[0]
        radial = np.hypot(u[k], v[k])
        trunk = (w[k] < height[k] - length[k]) & (radial < 0.35)
        px, py = point[rows[k], 0] + point[rows[k], 2], point[rows[k], 1]
        leafy = 1.0 + 0.35 * (hash01(np.floor(px / 0.12), np.floor(py / 0.12), 13) - 0.5)
        leafy += 0.2 * value_noise(px, py, 0.7, 14)
        ok = out[k] * leafy[:, None]
        ok[trunk] = np.array([0.3, 0.24, 0.18])
        out[k] = ok
    albedo[rows] = out
    inst_lum = np.maximum(_luminance(col), 1e-3)
    part = t.reflectivity[ids] * _luminance(out) / inst_lum
    part[is_glass] = GLASS_REFLECTIVITY
    part[dark] = np.minimum(part[dark], 0.04)
    part[is_lamp | is_retro] = BAND_REFLECTIVITY
    refl[rows] = part
    glass[rows] = is_glass
    lamp[rows] = is_lamp
    return Surface(np.clip(albedo, 0.0, 1.0), np.clip(refl, 0.0, 1.0), glass, lamp)
