"""Procedural driving scenes as a fine (X, Y, Z) uint8 label volume (nuScenes classes).

Seeded and varied: a main road through the ego position and, usually, a crossing road
(a junction), sidewalks along them, terrain and other-flat patches beside, buildings and
other man-made structures behind the sidewalks, trees, parked and driving vehicles of
every kind on the road, two-wheelers, pedestrians on the sidewalks, barriers and traffic
cones. Coordinates are the LiDAR frame of DESIGN §3: the sensor at the origin, the
ground at ``ground_z`` below it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

from coocc.ops.voxelize import grid_shape

# nuScenes label ids (DESIGN §4).
BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, CONE = 1, 2, 3, 4, 5, 6, 7, 8
TRAILER, TRUCK, DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = (
    9, 10, 11, 12, 13, 14, 15, 16,
)  # fmt: skip

Size: TypeAlias = tuple[float, float, float]
Footprint: TypeAlias = tuple[slice, slice, np.ndarray]

# (length, width, height) in metres of each object class.
SIZES: dict[int, Size] = {
    CAR: (4.5, 1.9, 1.6),
    TRUCK: (8.0, 2.5, 3.2),
    BUS: (11.0, 2.6, 3.3),
    TRAILER: (9.0, 2.5, 3.0),
    CONSTRUCTION: (6.0, 2.8, 3.0),
    MOTORCYCLE: (2.1, 0.8, 1.4),
    BICYCLE: (1.8, 0.6, 1.2),
    PEDESTRIAN: (0.6, 0.6, 1.75),
    BARRIER: (2.0, 0.4, 1.0),
    CONE: (0.4, 0.4, 0.7),
}


@dataclass(frozen=True)
class SceneGrid:
    """The fine volume the scene is drawn into."""

    pc_range: tuple[float, float, float, float, float, float] = (-50, -50, -5, 50, 50, 3)
    voxel_size: float = 0.25
    ground_z: float = -1.8

    @property
    def shape(self) -> tuple[int, int, int]:
        return grid_shape([self.voxel_size] * 3, self.pc_range)


class _Canvas:
    """The volume with helpers that draw in metric coordinates."""

    def __init__(self, grid: SceneGrid) -> None:
        self.grid = grid
        self.labels = np.zeros(grid.shape, dtype=np.uint8)
        vs = grid.voxel_size
        lo = np.array(grid.pc_range[:3])
        self.lo, self.vs = lo, vs
        self.xc = lo[0] + (np.arange(grid.shape[0]) + 0.5) * vs
        self.yc = lo[1] + (np.arange(grid.shape[1]) + 0.5) * vs
        self.zc = lo[2] + (np.arange(grid.shape[2]) + 0.5) * vs

    def z_slice(self, z0: float, z1: float) -> slice:
        k0 = int(np.clip(np.floor((z0 - self.lo[2]) / self.vs), 0, len(self.zc)))
        k1 = int(np.clip(np.ceil((z1 - self.lo[2]) / self.vs), 0, len(self.zc)))
        return slice(k0, k1)

    def footprint(
        self, cx: float, cy: float, yaw: float, length: float, width: float
    ) -> Footprint | None:
        """Column window and the mask of columns inside an oriented rectangle."""
        r = 0.5 * np.hypot(length, width)
        ix = np.nonzero(np.abs(self.xc - cx) <= r)[0]
        iy = np.nonzero(np.abs(self.yc - cy) <= r)[0]
        if not len(ix) or not len(iy):
            return None
        dx = self.xc[ix][:, None] - cx
        dy = self.yc[iy][None, :] - cy
        c, s = np.cos(yaw), np.sin(yaw)
        u, v = c * dx + s * dy, -s * dx + c * dy
        inside = (np.abs(u) <= length / 2) & (np.abs(v) <= width / 2)
        return slice(ix[0], ix[-1] + 1), slice(iy[0], iy[-1] + 1), inside

    def box(self, cx: float, cy: float, yaw: float, size: Size, z0: float, label: int) -> None:
        """An upright box of (length, width, height) centred at (cx, cy), base at z0."""
        length, width, height = size
        fp = self.footprint(cx, cy, yaw, length, width)
        if fp is None:
            return
        sx, sy, inside = fp
        self.labels[sx, sy, self.z_slice(z0, z0 + height)][inside] = label

    def is_free(
        self, cx: float, cy: float, yaw: float, size: Size, z0: float, margin: float
    ) -> bool:
        """No solid voxel above z0 within the box footprint grown by ``margin``."""
        length, width, height = size
        fp = self.footprint(cx, cy, yaw, length + 2 * margin, width + 2 * margin)
        if fp is None:
            return False
        sx, sy, inside = fp
        return not bool(self.labels[sx, sy, self.z_slice(z0, z0 + height)][inside].any())

    def ellipsoid(self, cx: float, cy: float, cz: float, radii: Size, label: int) -> None:
        rx, ry, rz = radii
        ix = np.nonzero(np.abs(self.xc - cx) <= rx)[0]
        iy = np.nonzero(np.abs(self.yc - cy) <= ry)[0]
        iz = np.nonzero(np.abs(self.zc - cz) <= rz)[0]
        if not (len(ix) and len(iy) and len(iz)):
            return
        d = (
            ((self.xc[ix] - cx) / rx)[:, None, None] ** 2
            + ((self.yc[iy] - cy) / ry)[None, :, None] ** 2
            + ((self.zc[iz] - cz) / rz)[None, None, :] ** 2
        )
        sub = self.labels[ix[0] : ix[-1] + 1, iy[0] : iy[-1] + 1, iz[0] : iz[-1] + 1]
        sub[d <= 1.0] = label


def generate_scene(seed: int, grid: SceneGrid | None = None) -> np.ndarray:
    """A seeded street scene: (X, Y, Z) uint8 labels (0 free, 1..16 nuScenes classes)."""
    return generate_scene_and_markings(seed, grid)[0]


def generate_scene_and_markings(
    seed: int, grid: SceneGrid | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The scene and an (X, Y) bool mask of painted lane markings on its roads (dashed
    centre lines and solid edge lines), which the cameras see and the labels do not."""
    grid = grid or SceneGrid()
    rng = np.random.default_rng(seed)
    cv = _Canvas(grid)
    # The ground surface on a voxel boundary: ground below it, objects from it upward.
    lo_z = grid.pc_range[2]
    g = lo_z + round((grid.ground_z - lo_z) / grid.voxel_size) * grid.voxel_size

    # Ground: road network in a rotated frame (u along the main road, v across it).
    yaw = rng.uniform(-np.pi, np.pi)
    cu, su = np.cos(yaw), np.sin(yaw)
    x, y = np.meshgrid(cv.xc, cv.yc, indexing="ij")
    u, v = cu * x + su * y, -su * x + cu * y
    road_w = rng.uniform(7.0, 12.0)
    walk_w = rng.uniform(2.0, 4.0)
    cross = rng.random() < 0.8
    cross_at = rng.uniform(-25.0, 25.0)
    cross_w = rng.uniform(6.0, 10.0)
    main = np.abs(v) <= road_w / 2
    side = (np.abs(v) <= road_w / 2 + walk_w) & ~main
    if cross:
        crossing = np.abs(u - cross_at) <= cross_w / 2
        side |= (np.abs(u - cross_at) <= cross_w / 2 + walk_w) & ~crossing
        main |= crossing
        side &= ~main
    ground = np.full(x.shape, TERRAIN, dtype=np.uint8)
    for _ in range(rng.integers(3, 8)):  # parking lots, traffic islands, rail beds
        px, py, pr = rng.uniform(-45, 45), rng.uniform(-45, 45), rng.uniform(3, 9)
        ground[(x - px) ** 2 + (y - py) ** 2 <= pr**2] = OTHER_FLAT
    ground[side] = SIDEWALK
    ground[main] = DRIVEABLE
    gz = cv.z_slice(g - 2 * grid.voxel_size, g)
    cv.labels[:, :, gz] = ground[:, :, None]
    free_ground = ~(main | side)
    line = 0.6 * grid.voxel_size
    dashes = np.mod(u, 9.0) < 3.0
    markings = (np.abs(v) <= line) & dashes
    markings |= np.abs(np.abs(v) - (road_w / 2 - 0.4)) <= line
    if cross:
        across = np.mod(v, 9.0) < 3.0
        markings |= (np.abs(u - cross_at) <= line) & across
        markings &= ~((np.abs(u - cross_at) <= cross_w / 2) & (np.abs(v) <= road_w / 2))
    markings &= main

    def to_xy(uu: float, vv: float) -> tuple[float, float]:
        return float(cu * uu - su * vv), float(su * uu + cu * vv)

    def clear_of_ego(px: float, py: float, margin: float) -> bool:
        return bool(np.hypot(px, py) > margin)

    # Buildings and other structures behind the sidewalks.
    edge = road_w / 2 + walk_w
    for sign in (-1, 1):
        uu = -50.0
        while uu < 50.0:
            length = rng.uniform(8, 25)
            depth = rng.uniform(8, 16)
            setback = rng.uniform(1.0, 6.0)
            if not (cross and abs(uu + length / 2 - cross_at) < cross_w / 2 + walk_w + length / 2):
                bx, by = to_xy(uu + length / 2, sign * (edge + setback + depth / 2))
                height = rng.uniform(4, 20)
                cv.box(bx, by, yaw, (length, depth, height), g, MANMADE)
            uu += length + rng.uniform(2, 10)
    # Trees on the terrain strips and sidewalk edges.
    for _ in range(rng.integers(15, 40)):
        uu, vv = rng.uniform(-48, 48), rng.choice([-1, 1]) * (edge - rng.uniform(0.3, 1.0))
        tx, ty = (
            to_xy(uu, vv) if rng.random() < 0.6 else (rng.uniform(-48, 48), rng.uniform(-48, 48))
        )
        ix = int((tx - cv.lo[0]) / cv.vs)
        iy = int((ty - cv.lo[1]) / cv.vs)
        if not (0 <= ix < len(cv.xc) and 0 <= iy < len(cv.yc)) or main[ix, iy]:
            continue
        if not clear_of_ego(tx, ty, 4.0):
            continue
        trunk_h = rng.uniform(1.5, 3.0)
        cv.box(tx, ty, 0.0, (0.4, 0.4, trunk_h), g, VEGETATION)
        r = rng.uniform(1.2, 3.0)
        cv.ellipsoid(tx, ty, g + trunk_h + r * 0.8, (r, r, r * 0.9), VEGETATION)
    # Low vegetation patches on terrain.
    bush = free_ground & (rng.random(x.shape) < 0.004)
    for ix, iy in np.argwhere(bush)[:200]:
        cv.ellipsoid(cv.xc[ix], cv.yc[iy], g + 0.4, (0.8, 0.8, 0.6), VEGETATION)

    # Vehicles in lanes (every class at least once), two-wheelers at the kerb.
    lanes = [-road_w / 4, road_w / 4]
    kinds = [CAR, TRUCK, BUS, TRAILER, CONSTRUCTION] + [CAR] * int(rng.integers(4, 12))
    kinds += list(
        rng.choice([CAR, TRUCK, BUS, TRAILER, CONSTRUCTION], size=int(rng.integers(0, 5)))
    )
    for kind in kinds:
        for _ in range(200):  # tries for a free spot
            uu = rng.uniform(-45, 45)
            vv = rng.choice(lanes) + rng.normal(0, 0.3)
            px, py = to_xy(uu, vv)
            heading = yaw + rng.normal(0, 0.05)
            if clear_of_ego(px, py, 2.5 + SIZES[kind][0] / 2) and cv.is_free(
                px, py, heading, SIZES[kind], g, 0.5
            ):
                cv.box(px, py, heading, SIZES[kind], g, kind)
                break
    for kind in [MOTORCYCLE, BICYCLE] * int(rng.integers(1, 4)):
        uu = rng.uniform(-45, 45)
        px, py = to_xy(uu, rng.choice([-1, 1]) * (road_w / 2 - 0.8))
        if clear_of_ego(px, py, 3.0):
            cv.box(px, py, yaw, SIZES[kind], g, kind)
    # Pedestrians on sidewalks, barriers and cones at the roadside.
    for _ in range(int(rng.integers(5, 20))):
        px, py = to_xy(
            rng.uniform(-45, 45),
            rng.choice([-1, 1]) * (road_w / 2 + walk_w * rng.uniform(0.2, 0.8)),
        )
        cv.box(px, py, rng.uniform(0, np.pi), SIZES[PEDESTRIAN], g, PEDESTRIAN)
    for _ in range(int(rng.integers(2, 6))):
        uu, sign = rng.uniform(-40, 40), rng.choice([-1, 1])
        for k in range(int(rng.integers(2, 5))):
            px, py = to_xy(uu + k * 2.1, sign * (road_w / 2 - 0.3))
            if clear_of_ego(px, py, 3.0):
                cv.box(px, py, yaw, SIZES[BARRIER], g, BARRIER)
    for _ in range(int(rng.integers(4, 12))):
        px, py = to_xy(
            rng.uniform(-40, 40), rng.choice([-1, 1]) * (road_w / 2 - rng.uniform(0.3, 1.5))
        )
        if clear_of_ego(px, py, 3.0):
            cv.box(px, py, 0.0, SIZES[CONE], g, CONE)
    return cv.labels, markings
