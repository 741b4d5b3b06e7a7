"""Procedural driving scenes as a fine (X, Y, Z) uint8 label volume (nuScenes classes).

Seeded and varied: a main road through the ego position and, usually, a crossing road
(a junction), sidewalks along them, terrain and other-flat patches beside, buildings and
other man-made structures behind the sidewalks, trees, parked and driving vehicles of
every kind on the road, two-wheelers, pedestrians on the sidewalks, barriers and traffic
cones. Coordinates are the LiDAR frame of docs/design.md §3: the sensor at the origin,
the ground at ``ground_z`` below it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeAlias

import numpy as np

from coocc.labels import NUSCENES_LABEL
from coocc.ops.voxelize import grid_shape

BARRIER = NUSCENES_LABEL["barrier"]
BICYCLE = NUSCENES_LABEL["bicycle"]
BUS = NUSCENES_LABEL["bus"]
CAR = NUSCENES_LABEL["car"]
CONSTRUCTION = NUSCENES_LABEL["construction_vehicle"]
MOTORCYCLE = NUSCENES_LABEL["motorcycle"]
PEDESTRIAN = NUSCENES_LABEL["pedestrian"]
CONE = NUSCENES_LABEL["traffic_cone"]
TRAILER = NUSCENES_LABEL["trailer"]
TRUCK = NUSCENES_LABEL["truck"]
DRIVEABLE = NUSCENES_LABEL["driveable_surface"]
OTHER_FLAT = NUSCENES_LABEL["other_flat"]
SIDEWALK = NUSCENES_LABEL["sidewalk"]
TERRAIN = NUSCENES_LABEL["terrain"]
MANMADE = NUSCENES_LABEL["manmade"]
VEGETATION = NUSCENES_LABEL["vegetation"]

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


class Canvas:
    """The volume with helpers that draw in metric coordinates."""

    def __init__(self, grid: SceneGrid, with_instances: bool = False) -> None:
        self.grid = grid
        self.labels = np.zeros(grid.shape, dtype=np.uint8)
        # Which object each solid voxel belongs to (0: none), when the caller tracks them.
        self.instance = np.zeros(grid.shape, dtype=np.uint16) if with_instances else None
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

    def box(
        self, cx: float, cy: float, yaw: float, size: Size, z0: float, label: int, instance: int = 0
    ) -> None:
        """An upright box of (length, width, height) centred at (cx, cy), base at z0."""
        length, width, height = size
        fp = self.footprint(cx, cy, yaw, length, width)
        if fp is None:
            return
        sx, sy, inside = fp
        sz = self.z_slice(z0, z0 + height)
        self.labels[sx, sy, sz][inside] = label
        if self.instance is not None:
            self.instance[sx, sy, sz][inside] = instance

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

    def ellipsoid(
        self, cx: float, cy: float, cz: float, radii: Size, label: int, instance: int = 0
    ) -> None:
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
        window = (slice(ix[0], ix[-1] + 1), slice(iy[0], iy[-1] + 1), slice(iz[0], iz[-1] + 1))
        self.labels[window][d <= 1.0] = label
        if self.instance is not None:
            self.instance[window][d <= 1.0] = instance


def generate_scene(seed: int, grid: SceneGrid | None = None) -> np.ndarray:
    """A seeded street scene: (X, Y, Z) uint8 labels (0 free, 1..16 nuScenes classes)."""
    return generate_scene_and_markings(seed, grid)[0]


@dataclass(frozen=True)
class RoadLayout:
    """The road network in a frame rotated by ``yaw``: u along the main road, v across it."""

    yaw: float
    road_width: float
    walk_width: float  # of the sidewalks along both sides of every road
    has_crossing: bool
    crossing_at: float  # u of the crossing road's centre line
    crossing_width: float

    @property
    def sidewalk_edge(self) -> float:
        """|v| of the main road's sidewalks' outer edge."""
        return self.road_width / 2 + self.walk_width

    def to_xy(self, uu: float, vv: float) -> tuple[float, float]:
        """A road-frame point in LiDAR x, y."""
        cu, su = np.cos(self.yaw), np.sin(self.yaw)
        return float(cu * uu - su * vv), float(su * uu + cu * vv)

    def to_uv(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """LiDAR x, y arrays in the road frame."""
        cu, su = np.cos(self.yaw), np.sin(self.yaw)
        return cu * x + su * y, -su * x + cu * y


def _clear_of_ego(px: float, py: float, margin: float) -> bool:
    """Whether (px, py) lies farther than ``margin`` from the ego (the origin)."""
    return bool(np.hypot(px, py) > margin)


def _draw_road_layout(rng: np.random.Generator) -> RoadLayout:
    """Draws the road network: its heading, road and sidewalk widths, and (usually) a crossing."""
    yaw = rng.uniform(-np.pi, np.pi)
    road_width = rng.uniform(7.0, 12.0)
    walk_width = rng.uniform(2.0, 4.0)
    has_crossing = rng.random() < 0.8
    crossing_at = rng.uniform(-25.0, 25.0)
    crossing_width = rng.uniform(6.0, 10.0)
    return RoadLayout(yaw, road_width, walk_width, has_crossing, crossing_at, crossing_width)


def road_masks(layout: RoadLayout, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The (X, Y) masks of the roads (main road, crossing, junction) and of their sidewalks."""
    roads = np.abs(v) <= layout.road_width / 2
    sidewalks = (np.abs(v) <= layout.sidewalk_edge) & ~roads
    if layout.has_crossing:
        crossing = np.abs(u - layout.crossing_at) <= layout.crossing_width / 2
        crossing_walks = (
            np.abs(u - layout.crossing_at) <= layout.crossing_width / 2 + layout.walk_width
        )
        sidewalks |= crossing_walks & ~crossing
        roads |= crossing
        sidewalks &= ~roads
    return roads, sidewalks


def _draw_ground(
    cv: Canvas,
    rng: np.random.Generator,
    x: np.ndarray,
    y: np.ndarray,
    roads: np.ndarray,
    sidewalks: np.ndarray,
    ground_top: float,
) -> None:
    """Draws the ground slab: terrain with other-flat patches, the sidewalks and the roads."""
    ground = np.full(x.shape, TERRAIN, dtype=np.uint8)
    for _ in range(rng.integers(3, 8)):  # parking lots, traffic islands, rail beds
        px, py, pr = rng.uniform(-45, 45), rng.uniform(-45, 45), rng.uniform(3, 9)
        ground[(x - px) ** 2 + (y - py) ** 2 <= pr**2] = OTHER_FLAT
    ground[sidewalks] = SIDEWALK
    ground[roads] = DRIVEABLE
    gz = cv.z_slice(ground_top - 2 * cv.grid.voxel_size, ground_top)
    cv.labels[:, :, gz] = ground[:, :, None]


def lane_markings(
    layout: RoadLayout, u: np.ndarray, v: np.ndarray, roads: np.ndarray, voxel_size: float
) -> np.ndarray:
    """The (X, Y) mask of painted dashed centre lines and solid edge lines, none in the junction."""
    line = 0.6 * voxel_size
    dashes = np.mod(u, 9.0) < 3.0
    markings = (np.abs(v) <= line) & dashes
    markings |= np.abs(np.abs(v) - (layout.road_width / 2 - 0.4)) <= line
    if layout.has_crossing:
        across = np.mod(v, 9.0) < 3.0
        markings |= (np.abs(u - layout.crossing_at) <= line) & across
        junction = (np.abs(u - layout.crossing_at) <= layout.crossing_width / 2) & (
            np.abs(v) <= layout.road_width / 2
        )
        markings &= ~junction
    out: np.ndarray = markings & roads
    return out


def _draw_buildings(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws rows of buildings and other man-made structures behind both sidewalks."""
    crossing_reach = layout.crossing_width / 2 + layout.walk_width
    for sign in (-1, 1):
        uu = -50.0
        while uu < 50.0:
            length = rng.uniform(8, 25)
            depth = rng.uniform(8, 16)
            setback = rng.uniform(1.0, 6.0)
            centre_u = uu + length / 2
            on_crossing = (
                layout.has_crossing
                and abs(centre_u - layout.crossing_at) < crossing_reach + length / 2
            )
            if not on_crossing:
                bx, by = layout.to_xy(centre_u, sign * (layout.sidewalk_edge + setback + depth / 2))
                height = rng.uniform(4, 20)
                cv.box(bx, by, layout.yaw, (length, depth, height), ground_top, MANMADE)
            uu += length + rng.uniform(2, 10)


def _draw_trees(
    cv: Canvas,
    rng: np.random.Generator,
    layout: RoadLayout,
    roads: np.ndarray,
    ground_top: float,
) -> None:
    """Draws trees (trunk and crown) along the sidewalks' outer edges and anywhere off the roads."""
    edge = layout.sidewalk_edge
    for _ in range(rng.integers(15, 40)):
        uu, vv = rng.uniform(-48, 48), rng.choice([-1, 1]) * (edge - rng.uniform(0.3, 1.0))
        tx, ty = (
            layout.to_xy(uu, vv)
            if rng.random() < 0.6
            else (rng.uniform(-48, 48), rng.uniform(-48, 48))
        )
        ix = int((tx - cv.lo[0]) / cv.vs)
        iy = int((ty - cv.lo[1]) / cv.vs)
        if not (0 <= ix < len(cv.xc) and 0 <= iy < len(cv.yc)) or roads[ix, iy]:
            continue
        if not _clear_of_ego(tx, ty, 4.0):
            continue
        trunk_h = rng.uniform(1.5, 3.0)
        cv.box(tx, ty, 0.0, (0.4, 0.4, trunk_h), ground_top, VEGETATION)
        r = rng.uniform(1.2, 3.0)
        cv.ellipsoid(tx, ty, ground_top + trunk_h + r * 0.8, (r, r, r * 0.9), VEGETATION)


def _draw_bushes(
    cv: Canvas,
    rng: np.random.Generator,
    roads: np.ndarray,
    sidewalks: np.ndarray,
    ground_top: float,
) -> None:
    """Draws low vegetation patches scattered over the ground off the roads and sidewalks."""
    free_ground = ~(roads | sidewalks)
    bush = free_ground & (rng.random(free_ground.shape) < 0.004)
    for ix, iy in np.argwhere(bush)[:200]:
        cv.ellipsoid(cv.xc[ix], cv.yc[iy], ground_top + 0.4, (0.8, 0.8, 0.6), VEGETATION)


def _draw_vehicles(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws road vehicles, every class at least once, in the main road's two lanes."""
    lanes = [-layout.road_width / 4, layout.road_width / 4]
    kinds = [CAR, TRUCK, BUS, TRAILER, CONSTRUCTION] + [CAR] * int(rng.integers(4, 12))
    kinds += list(
        rng.choice([CAR, TRUCK, BUS, TRAILER, CONSTRUCTION], size=int(rng.integers(0, 5)))
    )
    for kind in kinds:
        for _ in range(200):  # tries for a free spot
            uu = rng.uniform(-45, 45)
            vv = rng.choice(lanes) + rng.normal(0, 0.3)
            px, py = layout.to_xy(uu, vv)
            heading = layout.yaw + rng.normal(0, 0.05)
            if _clear_of_ego(px, py, 2.5 + SIZES[kind][0] / 2) and cv.is_free(
                px, py, heading, SIZES[kind], ground_top, 0.5
            ):
                cv.box(px, py, heading, SIZES[kind], ground_top, kind)
                break


def _draw_two_wheelers(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws motorcycles and bicycles in pairs at the main road's kerbs."""
    for kind in [MOTORCYCLE, BICYCLE] * int(rng.integers(1, 4)):
        uu = rng.uniform(-45, 45)
        px, py = layout.to_xy(uu, rng.choice([-1, 1]) * (layout.road_width / 2 - 0.8))
        if _clear_of_ego(px, py, 3.0):
            cv.box(px, py, layout.yaw, SIZES[kind], ground_top, kind)


def _draw_pedestrians(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws pedestrians, randomly turned, on the main road's sidewalks."""
    for _ in range(int(rng.integers(5, 20))):
        px, py = layout.to_xy(
            rng.uniform(-45, 45),
            rng.choice([-1, 1])
            * (layout.road_width / 2 + layout.walk_width * rng.uniform(0.2, 0.8)),
        )
        cv.box(px, py, rng.uniform(0, np.pi), SIZES[PEDESTRIAN], ground_top, PEDESTRIAN)


def _draw_barriers(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws short rows of barriers along the main road's kerbs."""
    for _ in range(int(rng.integers(2, 6))):
        uu, sign = rng.uniform(-40, 40), rng.choice([-1, 1])
        for k in range(int(rng.integers(2, 5))):
            px, py = layout.to_xy(uu + k * 2.1, sign * (layout.road_width / 2 - 0.3))
            if _clear_of_ego(px, py, 3.0):
                cv.box(px, py, layout.yaw, SIZES[BARRIER], ground_top, BARRIER)


def _draw_cones(
    cv: Canvas, rng: np.random.Generator, layout: RoadLayout, ground_top: float
) -> None:
    """Draws traffic cones on the main road near its kerbs."""
    for _ in range(int(rng.integers(4, 12))):
        px, py = layout.to_xy(
            rng.uniform(-40, 40),
            rng.choice([-1, 1]) * (layout.road_width / 2 - rng.uniform(0.3, 1.5)),
        )
        if _clear_of_ego(px, py, 3.0):
            cv.box(px, py, 0.0, SIZES[CONE], ground_top, CONE)


def generate_scene_and_markings(
    seed: int, grid: SceneGrid | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The scene and an (X, Y) bool mask of painted lane markings on its roads (dashed
    centre lines and solid edge lines), which the cameras see and the labels do not."""
    grid = grid or SceneGrid()
    rng = np.random.default_rng(seed)
    cv = Canvas(grid)
    # The ground surface on a voxel boundary: ground below it, objects from it upward.
    lo_z = grid.pc_range[2]
    ground_top = lo_z + round((grid.ground_z - lo_z) / grid.voxel_size) * grid.voxel_size
    # Each part draws from `rng`, so this order fixes the scene of a seed: keep it.
    layout = _draw_road_layout(rng)
    x, y = np.meshgrid(cv.xc, cv.yc, indexing="ij")
    u, v = layout.to_uv(x, y)
    roads, sidewalks = road_masks(layout, u, v)
    _draw_ground(cv, rng, x, y, roads, sidewalks, ground_top)
    markings = lane_markings(layout, u, v, roads, grid.voxel_size)
    _draw_buildings(cv, rng, layout, ground_top)
    _draw_trees(cv, rng, layout, roads, ground_top)
    _draw_bushes(cv, rng, roads, sidewalks, ground_top)
    _draw_vehicles(cv, rng, layout, ground_top)
    _draw_two_wheelers(cv, rng, layout, ground_top)
    _draw_pedestrians(cv, rng, layout, ground_top)
    _draw_barriers(cv, rng, layout, ground_top)
    _draw_cones(cv, rng, layout, ground_top)
    return cv.labels, markings
