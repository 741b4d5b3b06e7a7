"""The nusc-sim world (docs/design.md §10): driving scenes whose classes show in structure,
not in a colour, a return strength or a size.

Every object is an instance with its own size (ranges that overlap between classes), its
own colours (one palette shared by every class), its own reflectivity (from its colour's
brightness) and a shape that is not a box: vehicles with wheels, cabins, cabs and booms;
pedestrians with legs, torso and head; two-wheelers as thin wheels and frames; tapered
cones; barriers on legs; poles and signs. The ground is a height field with slopes,
undulation and kerbs (sidewalks one voxel above the road), of metric-scale materials whose
colours overlap between classes (asphalt on roads and car parks, paving on sidewalks and
plazas, gravel on terrain and rail beds). Objects reach the range's corners (≈ 70 m), the
ego stands in a lane at a varied offset, and each scene has its own sun (dusk for some).

Frames are docs/design.md §3's LiDAR frame, as in :mod:`coocc.synth.scene`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, TypeAlias

import numpy as np

from coocc.synth.scene import (
    BARRIER,
    BICYCLE,
    BUS,
    CAR,
    CONE,
    CONSTRUCTION,
    DRIVEABLE,
    MANMADE,
    MOTORCYCLE,
    OTHER_FLAT,
    PEDESTRIAN,
    SIDEWALK,
    TERRAIN,
    TRAILER,
    TRUCK,
    VEGETATION,
    Canvas,
    RoadLayout,
    SceneGrid,
    Size,
    lane_markings,
    road_masks,
)

# Ground materials (the camera's texture and the LiDAR's reflectivity of a ground column).
ASPHALT, PAINT, PAVING, GRASS, DIRT, GRAVEL = range(6)
MATERIAL_ALBEDO = np.array(
    [[0.20, 0.20, 0.21], [0.85, 0.85, 0.80], [0.52, 0.50, 0.47], [0.30, 0.40, 0.18],
     [0.40, 0.32, 0.22], [0.46, 0.45, 0.42]], np.float32,
)  # fmt: skip
MATERIAL_REFLECTIVITY = np.array([0.09, 0.60, 0.28, 0.32, 0.20, 0.25], np.float32)

LUMA = np.array([0.3, 0.59, 0.11])  # the weights of a colour's brightness

# One palette for the paint, clothing and plastic of every object class.
PALETTE = np.array(
    [[0.85, 0.85, 0.83], [0.07, 0.07, 0.08], [0.60, 0.61, 0.63], [0.38, 0.38, 0.40],
     [0.60, 0.08, 0.07], [0.10, 0.20, 0.50], [0.06, 0.10, 0.25], [0.12, 0.35, 0.15],
     [0.85, 0.70, 0.10], [0.90, 0.45, 0.08], [0.35, 0.22, 0.12], [0.75, 0.68, 0.52],
     [0.45, 0.62, 0.80], [0.35, 0.15, 0.40]], np.float32,
)  # fmt: skip

# Per-instance size ranges (length, width, height) in metres: [low, high] per axis. The
# vehicle classes overlap in every axis, as do the two-wheelers and barrier / cone.
SIZE_RANGES: dict[int, tuple[Size, Size]] = {
    CAR: ((3.6, 1.6, 1.4), (6.2, 2.2, 2.5)),
    TRUCK: ((4.8, 1.9, 2.0), (10.0, 2.6, 3.6)),
    BUS: ((7.0, 2.3, 2.6), (13.0, 2.7, 3.6)),
    TRAILER: ((4.5, 2.0, 1.8), (12.0, 2.6, 3.8)),
    CONSTRUCTION: ((4.0, 2.0, 2.2), (9.0, 3.0, 3.8)),
    MOTORCYCLE: ((1.7, 0.5, 1.0), (2.4, 0.9, 1.5)),
    BICYCLE: ((1.4, 0.4, 0.9), (1.9, 0.7, 1.3)),
    PEDESTRIAN: ((0.3, 0.45, 1.0), (0.6, 0.8, 1.95)),
    BARRIER: ((0.8, 0.25, 0.6), (3.0, 0.6, 1.2)),
    CONE: ((0.25, 0.25, 0.45), (0.6, 0.6, 1.1)),
}
Spot: TypeAlias = tuple[float, float, float]  # x, y, yaw
VEHICLES = (CAR, TRUCK, BUS, TRAILER, CONSTRUCTION)
OBJECTS = (*VEHICLES, MOTORCYCLE, BICYCLE, PEDESTRIAN, BARRIER, CONE)
POLE = 1  # manmade styles: 0 a building, 1 a pole (street light or sign), 2 a wall
WALL = 2


@dataclass(frozen=True)
class Instances:
    """Per-instance attributes, row i for instance id i (row 0: no instance).

    ``centre`` is the base centre (x, y, z of the ground under it), ``size`` (length along
    ``yaw``, width, height), ``colour`` / ``colour2`` the primary and secondary colours,
    ``reflectivity`` the LiDAR reflectivity of the primary surface, ``style`` a variant of
    the class's shape (e.g. manmade: building, pole, wall)."""

    label: np.ndarray  # (N,) uint8
    centre: np.ndarray  # (N, 3) float64
    yaw: np.ndarray  # (N,) float64
    size: np.ndarray  # (N, 3) float64
    colour: np.ndarray  # (N, 3) float32
    colour2: np.ndarray  # (N, 3) float32
    reflectivity: np.ndarray  # (N,) float32
    style: np.ndarray  # (N,) int8

    def __len__(self) -> int:
        return len(self.label)


@dataclass(frozen=True)
class Lighting:
    """The scene's light: a sun (unit vector towards it) and a sky's ambient term."""

    sun: np.ndarray  # (3,)
    sun_colour: np.ndarray  # (3,)
    ambient: np.ndarray  # (3,)
    dusk: bool


@dataclass(frozen=True)
class SimScene:
    """A generated nusc-sim scene on a (X, Y, Z) fine grid."""

    labels: np.ndarray  # (X, Y, Z) uint8 classes
    instance: np.ndarray  # (X, Y, Z) uint16 instance ids (0 the ground / none)
    instances: Instances
    ground_top: np.ndarray  # (X, Y) int: solid ground voxels in each column, from the bottom
    ground_albedo: np.ndarray  # (X, Y, 3) float32 (material colour × the region's tint)
    ground_reflectivity: np.ndarray  # (X, Y) float32
    ground_material: np.ndarray  # (X, Y) uint8
    lighting: Lighting


def _colour(rng: np.random.Generator) -> np.ndarray:
    base = PALETTE[rng.integers(len(PALETTE))]
    out: np.ndarray = np.clip(base * rng.uniform(0.9, 1.1, 3) * rng.uniform(0.8, 1.15), 0.02, 0.98)
    return out


def reflectivity_of(colour: np.ndarray, rng: np.random.Generator) -> float:
    """A surface's LiDAR reflectivity from its colour's brightness (near-infrared tracks the
    visible loosely): dark paint returns weakly, white strongly, for every class alike."""
    luminance = float(colour @ LUMA)
    return float(np.clip((0.04 + 0.7 * luminance) * rng.uniform(0.7, 1.3), 0.02, 0.9))


class _Row(NamedTuple):
    label: int
    centre: tuple[float, float, float]
    yaw: float
    size: Size
    reflectivity: float
    style: int


class _Builder:
    """The canvas, the ground height field and the growing instance table."""

    def __init__(self, grid: SceneGrid, rng: np.random.Generator) -> None:
        self.cv = Canvas(grid, with_instances=True)
        self.rng = rng
        self.rows: list[_Row] = [_Row(0, (0.0, 0.0, 0.0), 0.0, (0.0, 0.0, 0.0), 0.0, 0)]
        self.colours: list[np.ndarray] = [np.zeros(3, np.float32)]
        self.colours2: list[np.ndarray] = [np.zeros(3, np.float32)]
        self.surface = np.zeros(grid.shape[:2])  # metric z of the ground top per column
        self.ground_top = np.zeros(grid.shape[:2], int)

    def ground_at(self, x: float, y: float) -> float:
        cv = self.cv
        i = int(np.clip((x - cv.lo[0]) / cv.vs, 0, len(cv.xc) - 1))
        j = int(np.clip((y - cv.lo[1]) / cv.vs, 0, len(cv.yc) - 1))
        return float(self.surface[i, j])

    def add(
        self,
        label: int,
        x: float,
        y: float,
        yaw: float,
        size: Size,
        style: int = 0,
        colour: np.ndarray | None = None,
    ) -> tuple[int, float]:
        """A new instance row; returns its id and its base z (the ground under its centre)."""
        z = self.ground_at(x, y)
        c = _colour(self.rng) if colour is None else colour
        self.colours.append(c.astype(np.float32))
        self.colours2.append(_colour(self.rng).astype(np.float32))
        self.rows.append(_Row(label, (x, y, z), yaw, size, reflectivity_of(c, self.rng), style))
        return len(self.rows) - 1, z

    def part(
        self, inst: int, du: float, dv: float, size: Size, dz: float, label: int | None = None
    ) -> None:
        """A box of ``size`` at local offset (du along the instance's yaw, dv across, dz up)."""
        row = self.rows[inst]
        (x, y, z), yaw = row.centre, row.yaw
        c, s = np.cos(yaw), np.sin(yaw)
        self.cv.box(
            x + c * du - s * dv, y + s * du + c * dv, yaw, size, z + dz,
            row.label if label is None else label, inst,
        )  # fmt: skip

    def free(self, x: float, y: float, yaw: float, size: Size, margin: float) -> bool:
        return self.cv.is_free(x, y, yaw, size, self.ground_at(x, y) + 0.05, margin)

    def instances(self) -> Instances:
        rows = self.rows
        return Instances(
            np.array([r.label for r in rows], np.uint8),
            np.array([r.centre for r in rows], np.float64),
            np.array([r.yaw for r in rows], np.float64),
            np.array([r.size for r in rows], np.float64),
            np.stack(self.colours).astype(np.float32),
            np.stack(self.colours2).astype(np.float32),
            np.array([r.reflectivity for r in rows], np.float32),
            np.array([r.style for r in rows], np.int8),
        )


@dataclass(frozen=True)
class _Streets:
    """The road layout placed so that the ego (the origin) stands at (ego_u, ego_v) of it."""

    layout: RoadLayout
    ego_u: float
    ego_v: float
    ego_lot: bool = False  # the ego drives through a car park beside the road

    @property
    def lot_far_edge(self) -> float:
        """|v| of the car park's far edge (it spans from the sidewalk, the ego mid-way)."""
        return 2 * abs(self.ego_v) - self.layout.sidewalk_edge if self.ego_lot else 0.0

    def to_uv(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u, v = self.layout.to_uv(x, y)
        return u + self.ego_u, v + self.ego_v

    def to_xy(self, uu: float, vv: float) -> tuple[float, float]:
        return self.layout.to_xy(uu - self.ego_u, vv - self.ego_v)


def _draw_streets(rng: np.random.Generator) -> _Streets:
    """The ego drives along the main road (either way) in one of its lanes, or turns at the
    junction, or drives through a car park beside the road: its place and heading
    relative to the road vary."""
    road_width = rng.uniform(6.0, 20.0)  # two to five lanes
    if rng.random() < 0.55:
        yaw = rng.choice([0.0, np.pi]) + rng.normal(0.0, 0.12)
    else:
        yaw = rng.uniform(-np.pi, np.pi)
    layout = RoadLayout(
        yaw, road_width, rng.uniform(1.5, 6.0), rng.random() < 0.7, rng.uniform(-35.0, 35.0),
        rng.uniform(6.0, 14.0),
    )  # fmt: skip
    if rng.random() < 0.15:
        side = rng.choice([-1.0, 1.0])
        offset = side * (layout.sidewalk_edge + rng.uniform(6.0, 14.0))
        return _Streets(layout, rng.uniform(-10.0, 10.0), offset, ego_lot=True)
    return _Streets(layout, rng.uniform(-10.0, 10.0), rng.uniform(-0.4, 0.4) * road_width)


def _noise2d(x: np.ndarray, y: np.ndarray, scale: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth value noise in [-1, 1] at ``scale`` metres (bilinear over a random lattice)."""
    gx = (x - x.min()) / scale
    gy = (y - y.min()) / scale
    lattice = rng.uniform(-1, 1, (int(gx.max()) + 2, int(gy.max()) + 2))
    i, j = np.floor(gx).astype(int), np.floor(gy).astype(int)
    fx, fy = gx - i, gy - j
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    top = lattice[i, j] * (1 - fx) + lattice[i + 1, j] * fx
    bottom = lattice[i, j + 1] * (1 - fx) + lattice[i + 1, j + 1] * fx
    out: np.ndarray = top * (1 - fy) + bottom * fy
    return out


class _Ground(NamedTuple):
    """What the ground drawing leaves for the objects and the sensors."""

    roads: np.ndarray  # (X, Y) bool
    sidewalks: np.ndarray  # (X, Y) bool
    patches: np.ndarray  # (P, 5) other-flat patches: cx, cy, half extents, material
    albedo: np.ndarray  # (X, Y, 3) float32
    reflectivity: np.ndarray  # (X, Y) float32
    material: np.ndarray  # (X, Y) uint8


def _draw_ground(b: _Builder, streets: _Streets) -> _Ground:
    """The height field (slopes, undulation, kerbs) and the ground's classes and materials,
    drawn into the canvas (the builder keeps the surface heights)."""
    cv, rng, grid = b.cv, b.rng, b.cv.grid
    x, y = np.meshgrid(cv.xc, cv.yc, indexing="ij")
    u, v = streets.to_uv(x, y)
    roads, sidewalks = road_masks(streets.layout, u, v)
    lot = np.zeros(x.shape, bool)
    if streets.ego_lot:  # the car park the ego drives through, up to the sidewalk
        half_v = abs(streets.ego_v) - streets.layout.sidewalk_edge
        lot = (np.abs(u - streets.ego_u) <= rng.uniform(12.0, 30.0)) & (
            np.abs(v - streets.ego_v) <= half_v
        )
        lot &= ~roads & ~sidewalks
    # Slopes along and across the road, undulation, and mounds off the road.
    grade = rng.uniform(-0.04, 0.04)
    cross = rng.uniform(-0.015, 0.015)
    height = grade * u + cross * v + rng.uniform(0.0, 0.5) * _noise2d(x, y, 40.0, rng)
    flat = roads | sidewalks | lot
    height += np.where(flat, 0.0, rng.uniform(0, 0.6) * _noise2d(x, y, 12.0, rng))
    height -= height[np.argmin(np.abs(cv.xc)), np.argmin(np.abs(cv.yc))]
    lo_z = grid.pc_range[2]
    base = round((grid.ground_z - lo_z) / grid.voxel_size)
    top = np.clip(base + np.round(height / grid.voxel_size).astype(int), 1, grid.shape[2] - 8)
    top = top + sidewalks  # kerbs: the sidewalks one voxel above the road
    classes = np.full(x.shape, TERRAIN, np.uint8)
    material = np.where(_noise2d(x, y, 15.0, rng) > 0.2, DIRT, GRASS).astype(np.uint8)
    material[_noise2d(x, y, 25.0, rng) > 0.55] = GRAVEL
    patches = []
    for _ in range(int(rng.integers(3, 8))):  # car parks, plazas, rail beds
        px, py = rng.uniform(-48, 48), rng.uniform(-48, 48)
        ax, ay = rng.uniform(4, 12), rng.uniform(4, 12)
        inside = (np.abs(x - px) <= ax) & (np.abs(y - py) <= ay) & ~roads & ~sidewalks
        classes[inside] = OTHER_FLAT
        kind = rng.choice([ASPHALT, PAVING, GRAVEL], p=[0.5, 0.3, 0.2])
        material[inside] = kind
        patches.append((px, py, ax, ay, kind))
    if lot.any():
        classes[lot] = OTHER_FLAT
        material[lot] = ASPHALT
        xs, ys = x[lot], y[lot]
        patches.append(((xs.max() + xs.min()) / 2, (ys.max() + ys.min()) / 2,
                        (xs.max() - xs.min()) / 2, (ys.max() - ys.min()) / 2, ASPHALT))  # fmt: skip
    classes[sidewalks] = SIDEWALK
    material[sidewalks] = PAVING
    classes[roads] = DRIVEABLE
    material[roads] = ASPHALT
    markings = lane_markings(streets.layout, u, v, roads, grid.voxel_size)
    material[markings] = PAINT
    # Each region's own tint: the same material varies between places.
    tint = 1.0 + 0.12 * _noise2d(x, y, 20.0, rng)[..., None] * rng.uniform(0.5, 1.0, 3)
    albedo = MATERIAL_ALBEDO[material] * tint
    refl = MATERIAL_REFLECTIVITY[material] * rng.uniform(0.85, 1.15)
    z = np.arange(grid.shape[2])[None, None, :]
    solid = z < top[..., None]
    cv.labels[solid] = np.broadcast_to(classes[..., None], solid.shape)[solid]
    b.surface = lo_z + top * grid.voxel_size
    b.ground_top = top
    return _Ground(
        roads, sidewalks, np.asarray(patches), albedo.astype(np.float32),
        refl.astype(np.float32), material,
    )  # fmt: skip


def axle_positions(label: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(R, 3) along-length wheel positions (instance frame) of R vehicles, NaN where a
    vehicle has no such axle: front and rear, a third for long buses and trucks; a trailer
    has its two at the rear."""
    out = np.stack([length / 2 - 0.9, -length / 2 + 0.9, -length / 2 + 2.2], axis=1)
    third = np.isin(label, (BUS, TRUCK)) & (length > 7.5)
    trailer = label == TRAILER
    out[~third & ~trailer, 2] = np.nan
    out[trailer, 0] = np.nan
    return out


def truck_cab(length: np.ndarray) -> np.ndarray:
    """The length of a truck's cab (of each length)."""
    out: np.ndarray = np.minimum(2.2, 0.35 * np.asarray(length))
    return out


def _size(rng: np.random.Generator, label: int) -> Size:
    lo, hi = SIZE_RANGES[label]
    return tuple(float(rng.uniform(a, c)) for a, c in zip(lo, hi, strict=True))  # type: ignore[return-value]


def _vehicle(b: _Builder, label: int, x: float, y: float, yaw: float, size: Size) -> None:
    """Wheels, a body and (by class) a cabin, a cab and cargo box, a raised box or a boom."""
    inst, _ = b.add(label, x, y, yaw, size)
    length, width, height = size
    wheel = (0.6, 0.25, 0.6)
    if label == TRAILER:
        b.part(inst, length / 2 - 1.0, 0.0, (0.25, 0.25, 1.1), 0.0)  # the landing legs
    wheels = axle_positions(np.array([label]), np.array([length]))[0]
    for du in wheels[np.isfinite(wheels)]:
        for side in (-1, 1):
            b.part(inst, du, side * (width / 2 - 0.15), wheel, 0.0)
    if label == CAR:
        b.part(inst, 0.0, 0.0, (length, width, 0.55 * height - 0.3), 0.3)
        b.part(
            inst, -0.05 * length, 0.0, (0.55 * length, width - 0.25, 0.45 * height), 0.55 * height
        )
    elif label == TRUCK:
        cab = float(truck_cab(np.array(length)))
        b.part(inst, length / 2 - cab / 2, 0.0, (cab, width, 0.85 * height - 0.4), 0.4)
        b.part(inst, -cab / 2 - 0.15, 0.0, (length - cab - 0.3, width, height - 0.6), 0.6)
    elif label == BUS:
        b.part(inst, 0.0, 0.0, (length, width, height - 0.35), 0.35)
    elif label == TRAILER:
        b.part(inst, 0.0, 0.0, (length, width, height - 1.1), 1.1)
    else:  # construction: tracks, a body, a cab to one side and a boom reaching forward
        for side in (-1, 1):
            b.part(inst, 0.0, side * (width / 2 - 0.3), (0.75 * length, 0.6, 0.7), 0.0)
        b.part(inst, -0.1 * length, 0.0, (0.6 * length, width, 0.55 * height - 0.7), 0.7)
        b.part(
            inst, -0.15 * length, width / 4, (0.3 * length, width / 2, 0.45 * height), 0.55 * height
        )
        for k in range(6):  # a rising, then falling boom of short boxes
            t = k / 5
            b.part(inst, 0.05 * length + t * 0.5 * length, -width / 4, (0.6, 0.35, 0.4),
                   0.6 * height + (0.6 - abs(t - 0.6)) * 0.7 * height)  # fmt: skip


def _two_wheeler(b: _Builder, label: int, x: float, y: float, yaw: float, size: Size) -> None:
    """Two thin wheels, a frame between them (a motorcycle: an engine block and a seat)."""
    inst, _ = b.add(label, x, y, yaw, size)
    length, width, height = size
    radius = 0.32 if label == BICYCLE else 0.38
    for du in (length / 2 - radius, -length / 2 + radius):
        for k in range(8):  # a ring of small boxes: a wheel seen from the side
            a = 2 * np.pi * k / 8
            b.part(
                inst,
                du + radius * np.cos(a),
                0.0,
                (0.2, 0.2, 0.2),
                radius + radius * np.sin(a) - 0.1,
            )
    b.part(inst, 0.0, 0.0, (length - 2 * radius, 0.2, 0.2), 0.75 * height)
    b.part(inst, length / 2 - radius, 0.0, (0.2, width, 0.2), height - 0.2)  # handlebar
    if label == MOTORCYCLE:
        b.part(inst, 0.0, 0.0, (0.5 * length, 0.6 * width, 0.35 * height), 0.3)


def _pedestrian(b: _Builder, x: float, y: float, yaw: float, size: Size) -> None:
    """Legs, a torso as wide as the person and a head."""
    inst, _ = b.add(PEDESTRIAN, x, y, yaw, size)
    depth, width, height = size
    b.part(inst, 0.0, 0.0, (depth * 0.7, width * 0.55, 0.48 * height), 0.0)
    b.part(inst, 0.0, 0.0, (depth, width, 0.38 * height), 0.48 * height)
    b.part(inst, 0.0, 0.0, (0.25, 0.25, 0.14 * height), 0.86 * height)


def _barrier(b: _Builder, x: float, y: float, yaw: float, size: Size) -> None:
    """A plank on two legs, or a tapered concrete barrier."""
    style = int(b.rng.random() < 0.4)
    inst, _ = b.add(BARRIER, x, y, yaw, size, style=style)
    length, width, height = size
    if style == 0:
        b.part(inst, 0.0, 0.0, (length, 0.25, 0.4 * height), 0.6 * height)
        for du in (-length / 2 + 0.15, length / 2 - 0.15):
            b.part(inst, du, 0.0, (0.2, width, 0.6 * height), 0.0)
    else:
        for k, f in enumerate((1.0, 0.7, 0.45)):
            b.part(inst, 0.0, 0.0, (length, max(width * f, 0.2), height / 3), k * height / 3)


def _cone(b: _Builder, x: float, y: float, size: Size) -> None:
    """A square base and a tapering stack."""
    inst, _ = b.add(CONE, x, y, 0.0, size)
    _, width, height = size
    b.part(inst, 0.0, 0.0, (width, width, 0.1), 0.0)
    for k, f in enumerate((0.8, 0.55, 0.35)):
        b.part(
            inst,
            0.0,
            0.0,
            (max(width * f, 0.2), max(width * f, 0.2), height / 3),
            0.05 + k * height / 3,
        )


def _pole(b: _Builder, x: float, y: float, yaw: float) -> None:
    """A street light (mast, arm, lamp) or a sign pole with its plate: thin manmade."""
    rng = b.rng
    light = rng.random() < 0.5
    height = rng.uniform(6.0, 10.0) if light else rng.uniform(2.2, 3.5)
    grey = np.full(3, rng.uniform(0.3, 0.6), np.float32)
    inst, _ = b.add(MANMADE, x, y, yaw, (0.25, 0.25, height), style=POLE, colour=grey)
    b.part(inst, 0.0, 0.0, (0.2, 0.2, height), 0.0)
    if light:
        arm = rng.uniform(1.0, 2.5)
        b.part(inst, arm / 2, 0.0, (arm, 0.2, 0.2), height - 0.2)
    else:
        b.part(inst, 0.0, 0.0, (0.2, rng.uniform(0.5, 1.2), rng.uniform(0.5, 0.9)), height - 0.3)


def _building(b: _Builder, x: float, y: float, yaw: float, size: Size) -> None:
    inst, _ = b.add(MANMADE, x, y, yaw, size, style=0)
    b.part(inst, 0.0, 0.0, (size[0], size[1], size[2] + 1.0), -1.0)


def _tree(b: _Builder, x: float, y: float) -> None:
    """A trunk and a crown of a few overlapping ellipsoids."""
    rng = b.rng
    trunk = rng.uniform(1.5, 3.5)
    radius = rng.uniform(1.0, 3.2)
    green = np.array([0.16, 0.36, 0.10]) * rng.uniform(0.6, 1.4, 3)
    inst, z = b.add(VEGETATION, x, y, 0.0, (2 * radius, 2 * radius, trunk + 2 * radius),
                    colour=green.astype(np.float32))  # fmt: skip
    b.part(inst, 0.0, 0.0, (0.3, 0.3, trunk + 0.5), 0.0)
    for _ in range(int(rng.integers(1, 4))):
        off = rng.normal(0.0, 0.35 * radius, 3)
        r = radius * rng.uniform(0.6, 1.0)
        b.cv.ellipsoid(x + off[0], y + off[1], z + trunk + r * 0.8 + off[2] * 0.5,
                       (r, r * rng.uniform(0.8, 1.2), r * 0.85), VEGETATION, inst)  # fmt: skip


def _place(
    b: _Builder,
    draw: Callable[[float, float, float, Size], None],
    label: int,
    positions: Callable[[], Spot],
    tries: int = 60,
    margin: float = 0.4,
    clear: float = 3.5,
    size_of: Callable[[], Size] | None = None,
) -> bool:
    """Draws ``label`` at the first free spot ``positions()`` offers: (x, y, yaw), in a size
    drawn from the class's ranges (or ``size_of()``)."""
    for _ in range(tries):
        x, y, yaw = positions()
        size = _size(b.rng, label) if size_of is None else size_of()
        if np.hypot(x, y) < clear + size[0] / 2:
            continue
        if not (abs(x) < 49.5 and abs(y) < 49.5):
            continue
        if b.free(x, y, yaw, size, margin):
            draw(x, y, yaw, size)
            return True
    return False


def generate_sim_scene(seed: int, grid: SceneGrid) -> SimScene:
    """A seeded nusc-sim scene on ``grid`` (its voxel ≤ 0.25 m keeps poles and wheels)."""
    rng = np.random.default_rng(seed)
    b = _Builder(grid, rng)
    streets = _draw_streets(rng)
    lay = streets.layout
    ground = _draw_ground(b, streets)
    roads, sidewalks, patches = ground.roads, ground.sidewalks, ground.patches
    half_road, edge = lay.road_width / 2, lay.sidewalk_edge

    def on(uu: float, vv: float, heading: float = 0.0) -> Spot:
        x, y = streets.to_xy(uu, vv)
        return x, y, float(lay.yaw + heading)

    # Buildings and walls behind the sidewalks, some farther out.
    for side in (-1, 1):
        uu = -70.0
        while uu < 70.0:
            length, depth = rng.uniform(8, 28), rng.uniform(8, 18)
            setback = rng.uniform(0.5, 8.0)
            if streets.ego_lot and side == np.sign(streets.ego_v):  # behind the car park
                setback += streets.lot_far_edge - edge
            cu = uu + length / 2
            near_crossing = lay.has_crossing and abs(cu - lay.crossing_at) < (
                lay.crossing_width / 2 + lay.walk_width + length / 2
            )
            if not near_crossing:
                x, y, yaw = on(cu, side * (edge + setback + depth / 2))
                if rng.random() < 0.15:
                    _building(b, *on(cu, side * (edge + setback + 0.2))[:2], yaw,
                              (length, 0.25, rng.uniform(1.0, 2.2)))  # a wall  # fmt: skip
                    b.rows[-1] = b.rows[-1]._replace(style=WALL)
                else:
                    _building(b, x, y, yaw, (length, depth, rng.uniform(4, 22)))
            uu += length + rng.uniform(2, 12)
    # Street lights and signs along the sidewalks; signs anywhere off the road.
    for side in (-1, 1):
        uu = rng.uniform(-70, -50)
        while uu < 70:

            def kerb(uu: float = uu, side: int = side) -> Spot:
                return on(uu, side * (half_road + 0.4))

            _place(b, lambda x, y, yaw, s: _pole(b, x, y, yaw), MANMADE, kerb, tries=1,
                   margin=0.0, size_of=lambda: (0.4, 0.4, 3.0))  # fmt: skip
            uu += rng.uniform(15, 35)
    # Trees on the sidewalks' outer edge and in the terrain; bushes.
    for _ in range(int(rng.integers(20, 45))):
        if rng.random() < 0.5:
            x, y, _ = on(rng.uniform(-70, 70), rng.choice([-1, 1]) * (edge - rng.uniform(0.3, 1.0)))
        else:
            x, y = rng.uniform(-49, 49), rng.uniform(-49, 49)
        i, j = int((x - b.cv.lo[0]) / b.cv.vs), int((y - b.cv.lo[1]) / b.cv.vs)
        inside = 0 <= i < len(b.cv.xc) and 0 <= j < len(b.cv.yc)
        if inside and not roads[i, j] and np.hypot(x, y) > 4 and b.free(x, y, 0.0, (1, 1, 2), 0.3):
            _tree(b, x, y)
    for _ in range(int(rng.integers(10, 40))):
        x, y = rng.uniform(-49, 49), rng.uniform(-49, 49)
        i, j = int((x - b.cv.lo[0]) / b.cv.vs), int((y - b.cv.lo[1]) / b.cv.vs)
        if not (roads[i, j] or sidewalks[i, j]) and np.hypot(x, y) > 4:
            leaves = (np.array([0.2, 0.4, 0.12]) * rng.uniform(0.6, 1.3, 3)).astype(np.float32)
            inst, z = b.add(VEGETATION, x, y, 0.0, (1.6, 1.6, 1.2), colour=leaves)
            b.cv.ellipsoid(x, y, z + 0.4, tuple(rng.uniform(0.5, 1.2, 3)), VEGETATION, inst)

    # Vehicles: moving in the lanes of both roads, parked at the kerbs and in car parks.
    lanes = [-half_road * 0.5, half_road * 0.5]
    kinds = list(VEHICLES) + [CAR] * int(rng.integers(6, 16))
    kinds += list(rng.choice(VEHICLES, size=int(rng.integers(2, 7))))
    for label in kinds:
        mode = rng.random()
        if mode < 0.5:  # driving in a lane of the main road

            def spot() -> Spot:
                heading = rng.choice([0.0, np.pi]) + rng.normal(0, 0.04)
                return on(rng.uniform(-70, 70), rng.choice(lanes) + rng.normal(0, 0.3), heading)
        elif mode < 0.65 and lay.has_crossing:  # on the crossing road

            def spot() -> Spot:
                x, y, yaw = on(
                    lay.crossing_at + rng.choice([-1, 1]) * lay.crossing_width / 4,
                    rng.uniform(-60, 60),
                    np.pi / 2 + rng.choice([0, np.pi]),
                )
                return x, y, yaw + rng.normal(0, 0.04)  # fmt: skip
        elif mode < 0.85:  # parked at a kerb

            def spot() -> Spot:
                side = rng.choice([-1, 1])
                width = SIZE_RANGES[label][1][1]  # noqa: B023 (called in this iteration)
                return on(rng.uniform(-70, 70), side * (half_road - width / 2 - 0.2),
                          rng.choice([0.0, np.pi]))  # fmt: skip
        elif len(patches):  # in a car park, any heading

            def spot() -> Spot:
                px, py, ax, ay, _ = patches[rng.integers(len(patches))]
                return (px + rng.uniform(-ax, ax), py + rng.uniform(-ay, ay),
                        rng.uniform(-np.pi, np.pi))  # fmt: skip
        else:
            continue
        _place(b, functools.partial(_vehicle, b, label), label, spot)
    # Two-wheelers at the kerbs, on the sidewalks and in traffic.
    for label in [MOTORCYCLE, BICYCLE] * int(rng.integers(2, 6)):

        def spot() -> Spot:
            if rng.random() < 0.6:
                v = rng.choice([-1, 1]) * (half_road + rng.uniform(0.3, lay.walk_width - 0.3))
                return on(rng.uniform(-70, 70), v, rng.uniform(-np.pi, np.pi))
            return on(rng.uniform(-70, 70), rng.choice(lanes) + rng.normal(0, 1.0),
                      rng.choice([0.0, np.pi]))  # fmt: skip

        _place(b, functools.partial(_two_wheeler, b, label), label, spot)
    # Pedestrians on the sidewalks, crossing the roads and in the plazas.
    for _ in range(int(rng.integers(10, 35))):

        def spot() -> Spot:
            r = rng.random()
            if r < 0.65:
                v = rng.choice([-1, 1]) * (half_road + lay.walk_width * rng.uniform(0.15, 0.85))
                return on(rng.uniform(-70, 70), v, rng.uniform(-np.pi, np.pi))
            if r < 0.85 or not len(patches):
                return on(rng.uniform(-70, 70), rng.uniform(-half_road, half_road),
                          rng.uniform(-np.pi, np.pi))  # fmt: skip
            px, py, ax, ay, _ = patches[rng.integers(len(patches))]
            return px + rng.uniform(-ax, ax), py + rng.uniform(-ay, ay), rng.uniform(-np.pi, np.pi)

        _place(b, lambda x, y, yaw, s: _pedestrian(b, x, y, yaw, s), PEDESTRIAN, spot,
               margin=0.2, clear=2.5)  # fmt: skip
    # Work zones: a row of barriers or cones along a lane, and loose cones and barriers.
    for _ in range(int(rng.integers(2, 6))):
        uu, vv = rng.uniform(-60, 60), rng.choice([-1, 1]) * rng.uniform(0.3, half_road - 0.4)
        cones = rng.random() < 0.5
        for k in range(int(rng.integers(3, 8))):

            def spot() -> Spot:
                return on(uu + k * (2.5 if cones else 2.2), vv, 0.0)  # noqa: B023 (called in this iteration)

            if cones:
                _place(b, lambda x, y, yaw, s: _cone(b, x, y, s), CONE, spot, tries=1, margin=0.1)
            else:
                _place(b, lambda x, y, yaw, s: _barrier(b, x, y, yaw, s), BARRIER, spot, tries=1,
                       margin=0.1)  # fmt: skip
    for _ in range(int(rng.integers(4, 12))):

        def spot() -> Spot:
            return on(rng.uniform(-70, 70), rng.uniform(-edge, edge), rng.uniform(-np.pi, np.pi))

        if rng.random() < 0.5:
            _place(b, lambda x, y, yaw, s: _cone(b, x, y, s), CONE, spot, margin=0.1)
        else:
            _place(b, lambda x, y, yaw, s: _barrier(b, x, y, yaw, s), BARRIER, spot, margin=0.1)

    lighting = _lighting(rng)
    assert b.cv.instance is not None
    return SimScene(
        b.cv.labels, b.cv.instance, b.instances(), b.ground_top, ground.albedo,
        ground.reflectivity, ground.material, lighting,
    )  # fmt: skip


def _lighting(rng: np.random.Generator) -> Lighting:
    """A sun at a random azimuth, high by day, low and warm with a dim blue sky at dusk."""
    dusk = bool(rng.random() < 0.2)
    elevation = np.deg2rad(rng.uniform(4, 12) if dusk else rng.uniform(20, 70))
    azimuth = rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                    np.sin(elevation)])  # fmt: skip
    if dusk:
        return Lighting(sun, np.array([0.55, 0.35, 0.2]), np.array([0.12, 0.13, 0.2]), True)
    strength = rng.uniform(0.7, 1.0)
    return Lighting(sun, strength * np.array([1.0, 0.97, 0.9]),
                    rng.uniform(0.3, 0.45) * np.array([0.85, 0.9, 1.0]), False)  # fmt: skip
