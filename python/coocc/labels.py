"""Label tables of the supported datasets (docs/design.md §3-§4): class names, the SemanticKITTI
learning map, and the paper's colour palettes."""

from __future__ import annotations

import numpy as np

FREE = 0
IGNORE = 255

NUSCENES_CLASSES = (
    "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle", "pedestrian",
    "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat", "sidewalk",
    "terrain", "manmade", "vegetation",
)  # fmt: skip
"""Classes 1..16 of the nuScenes occupancy benchmarks, in label order."""

NUSCENES_OBJECTS = NUSCENES_CLASSES[:10]
"""The object (thing) classes 1..10; the rest are surfaces and structures."""

NUSCENES_LABEL: dict[str, int] = {name: i + 1 for i, name in enumerate(NUSCENES_CLASSES)}
"""nuScenes class name → label id (1..16), derived from `NUSCENES_CLASSES`."""

OCC3D_CLASSES = (*NUSCENES_CLASSES, "others")
"""Classes 1..17 of coocc on Occ3D-nuScenes: the nuScenes classes at their labels, and
Occ3D's class 0 "others" after them as 17 (Occ3D's 17 "free" is coocc's 0)."""

OCC3D_FREE = 17
OCC3D_OTHERS = 0


def occ3d_to_coocc(labels: np.ndarray) -> np.ndarray:
    """Occ3D labels (0 others, 1..16 nuScenes, 17 free) → coocc's (0 free, 1..16, 17
    others): the two ends swap, the rest keep their id. Its own inverse."""
    out = labels.copy()
    out[labels == OCC3D_FREE] = FREE
    out[labels == OCC3D_OTHERS] = len(OCC3D_CLASSES)
    return out


coocc_to_occ3d = occ3d_to_coocc

KITTI_CLASSES = (
    "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip
"""Classes 1..19 of SemanticKITTI SSC, in label order."""

KITTI_LEARNING_MAP = {
    0: 0, 1: 0, 10: 1, 11: 2, 13: 5, 15: 3, 16: 5, 18: 4, 20: 5, 30: 6, 31: 7, 32: 8,
    40: 9, 44: 10, 48: 11, 49: 12, 50: 13, 51: 14, 52: 0, 60: 9, 70: 15, 71: 16, 72: 17,
    80: 18, 81: 19, 99: 0, 252: 1, 253: 7, 254: 6, 255: 8, 256: 5, 257: 5, 258: 4, 259: 5,
}  # fmt: skip
"""SemanticKITTI raw label id → learning class (0 free/unlabelled, 1..19)."""

NUSCENES_PALETTE = np.array(
    [[0, 0, 0], [255, 120, 50], [255, 192, 203], [255, 255, 0], [0, 150, 245], [0, 255, 255],
     [200, 180, 0], [255, 0, 0], [255, 240, 150], [135, 60, 0], [160, 32, 240], [255, 0, 255],
     [139, 137, 137], [75, 0, 75], [150, 240, 80], [213, 213, 213], [0, 175, 0]],
    dtype=np.uint8,
)  # fmt: skip
"""RGB per nuScenes label (row 0 = free), the paper's palette."""

KITTI_PALETTE = np.array(
    [[0, 0, 0], [100, 150, 245], [100, 230, 245], [30, 60, 150], [80, 30, 180], [100, 80, 250],
     [255, 30, 30], [255, 40, 200], [150, 30, 90], [255, 0, 255], [255, 150, 255], [75, 0, 75],
     [175, 0, 75], [255, 200, 0], [255, 120, 50], [0, 175, 0], [135, 60, 0], [150, 240, 80],
     [255, 240, 150], [255, 0, 0]],
    dtype=np.uint8,
)  # fmt: skip
"""RGB per SemanticKITTI label (row 0 = free), the paper's palette."""


OCC3D_PALETTE = np.concatenate([NUSCENES_PALETTE, np.array([[112, 128, 144]], np.uint8)])
"""RGB per coocc label on Occ3D: the nuScenes palette and slate grey for "others"."""


def class_names(dataset: str) -> tuple[str, ...]:
    """Names of labels 1..N of a ``grid.dataset``."""
    return {"kitti": KITTI_CLASSES, "occ3d": OCC3D_CLASSES}.get(dataset, NUSCENES_CLASSES)


def palette(dataset: str) -> np.ndarray:
    """(N + 1, 3) uint8 RGB per label of a ``grid.dataset`` (row 0 free)."""
    return {"kitti": KITTI_PALETTE, "occ3d": OCC3D_PALETTE}.get(dataset, NUSCENES_PALETTE)


def kitti_learning_lut() -> np.ndarray:
    """(65536,) int16 lookup raw id → class, -1 for ids the map does not know."""
    lut = np.full(1 << 16, -1, dtype=np.int16)
    for raw, cls in KITTI_LEARNING_MAP.items():
        lut[raw] = cls
    return lut
