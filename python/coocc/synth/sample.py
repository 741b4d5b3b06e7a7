"""One synthetic sample: scene, LiDAR sweeps with ego motion, camera images, the
occupancy ground truth on the target grid, and the calibration to write (possibly
perturbed, to study robustness to miscalibration)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coocc.data.geometry import perturb_pose
from coocc.labels import IGNORE
from coocc.ops.voxelize import grid_shape
from coocc.synth.annotations import ObjectBoxes
from coocc.synth.scene import SceneGrid, generate_scene_and_markings
from coocc.synth.sensors import Camera, CameraImage, Lidar, Sweep, render, scan
from coocc.synth.visibility import visibility_masks

GENERATOR_VERSION = 1
"""The version of what the generator writes: bump it whenever the bytes ``coocc synth``
writes for a seed change. The README's demo table names the version it was measured on
(``tests/test_readme.py`` compares the two), so a generator change flags the numbers that
must be measured again."""


@dataclass(frozen=True)
class TargetGrid:
    """The ground-truth grid: each target voxel covers `factor`³ fine voxels."""

    pc_range: tuple[float, float, float, float, float, float]
    voxel_size: float

    @property
    def shape(self) -> tuple[int, int, int]:
        return grid_shape([self.voxel_size] * 3, self.pc_range)


@dataclass(frozen=True)
class SynthConfig:
    """What to generate (the presets below fill it)."""

    scene: SceneGrid
    target: TargetGrid
    cameras: list[Camera]
    lidar: Lidar = field(default_factory=Lidar)
    sweeps: int = 1
    sweep_interval: float = 0.05  # seconds between sweeps
    ego_speed: float = 8.0  # m/s along the LiDAR x axis
    miscalib_rot_deg: float = 0.0  # std of the written calibration's rotation error
    miscalib_trans_cm: float = 0.0  # std of the written calibration's translation error
    ignore_interior: bool = False  # solid voxels with no free face neighbour → IGNORE
    visibility_masks: bool = False  # Occ3D's mask_lidar / mask_camera (synth/visibility.py)


@dataclass(frozen=True)
class SynthSample:
    seed: int
    scene: np.ndarray  # (X, Y, Z) fine labels
    occupancy: np.ndarray  # (X', Y', Z') uint8 target-grid GT
    sweeps: list[Sweep]  # sweep 0 is the key frame; points in the *current* LiDAR frame
    sweep_origins: np.ndarray  # (S, 3) sensor position of each sweep, current frame
    images: list[CameraImage]
    cameras: list[Camera]  # the true calibration (what rendered the images)
    written_cam_to_lidar: np.ndarray  # (N, 4, 4) the calibration to write
    mask_lidar: np.ndarray | None = None  # (X', Y', Z') bool, with visibility_masks
    mask_camera: np.ndarray | None = None
    boxes: ObjectBoxes | None = None  # nusc-sim: every object instance's box and counts


def downsample_labels(fine: np.ndarray, factor: int) -> np.ndarray:
    """(X, Y, Z) → (X/f, Y/f, Z/f): free when all f³ fine voxels are free, else the most
    frequent non-free label among them (ties → the smaller label id)."""
    x, y, z = (s // factor for s in fine.shape)
    blocks = fine[: x * factor, : y * factor, : z * factor].reshape(x, factor, y, factor, z, factor)
    blocks = blocks.transpose(0, 2, 4, 1, 3, 5).reshape(x, y, z, factor**3)
    out = np.zeros((x, y, z), dtype=np.uint8)
    flat = blocks.reshape(-1, factor**3)
    solid = np.nonzero(flat.any(axis=1))[0]  # most blocks are empty: vote only where not
    rows = flat[solid].astype(np.int32)
    counts = (rows[:, :, None] == rows[:, None, :]).sum(axis=-1)  # occurrences of each entry
    # Most frequent non-free label, ties to the smaller id: maximise count·256 − label.
    score = np.where(rows > 0, counts * 256 - rows, -(1 << 20))
    pick = rows[np.arange(len(rows)), np.argmax(score, axis=1)]
    out.reshape(-1)[solid] = pick.astype(np.uint8)
    return out


def mask_interior(labels: np.ndarray) -> np.ndarray:
    """Solid voxels whose six face neighbours are all solid (or outside the grid) → IGNORE.

    Real occupancy GT is built from accumulated LiDAR and has surfaces only: the inside of
    a building, a tree crown or the ground below the surface is never observed, so it is
    "not known" (ignored), not a class to predict. Free voxels and surfaces keep their label.
    """
    solid = labels > 0
    padded = np.pad(solid, 1, constant_values=True)  # beyond the grid: no evidence of free
    inner = padded[1:-1, 1:-1, 1:-1].copy()
    for axis in range(3):
        for step in (-1, 1):
            inner &= np.roll(padded, step, axis=axis)[1:-1, 1:-1, 1:-1]
    out = labels.copy()
    out[inner] = IGNORE
    return out


def written_calibration(
    cameras: list[Camera], rng: np.random.Generator, rot_deg: float, trans_cm: float
) -> np.ndarray:
    """(N, 4, 4) the cam_to_lidar poses to write: the true ones, each perturbed by a
    rotation error of std ``rot_deg`` and a translation error of std ``trans_cm``."""
    if not cameras:
        return np.zeros((0, 4, 4), np.float32)
    return np.stack([perturb_pose(c.cam_to_lidar, rng, rot_deg, trans_cm) for c in cameras])


def make_sample(seed: int, cfg: SynthConfig) -> SynthSample:
    rng = np.random.default_rng(seed)
    scene, markings = generate_scene_and_markings(seed, cfg.scene)
    factor = round(cfg.target.voxel_size / cfg.scene.voxel_size)
    if abs(factor * cfg.scene.voxel_size - cfg.target.voxel_size) > 1e-9 or tuple(
        cfg.scene.pc_range
    ) != tuple(cfg.target.pc_range):
        raise ValueError(
            "argument 'cfg': the target grid must cover the scene range with voxels an "
            "integer multiple of the scene's"
        )
    occupancy = downsample_labels(scene, factor)
    solid = occupancy
    if cfg.ignore_interior:
        occupancy = mask_interior(occupancy)
    origins = np.zeros((cfg.sweeps, 3), np.float32)
    sweeps = []
    for k in range(cfg.sweeps):
        t = -k * cfg.sweep_interval
        origins[k, 0] = cfg.ego_speed * t  # the ego drove forward: earlier sweeps behind
        sweeps.append(scan(scene, cfg.scene, cfg.lidar, rng, origin=tuple(origins[k]), time=t))
    images = [render(scene, cfg.scene, cam, rng, markings=markings) for cam in cfg.cameras]
    written = written_calibration(cfg.cameras, rng, cfg.miscalib_rot_deg, cfg.miscalib_trans_cm)
    masks: tuple[np.ndarray | None, np.ndarray | None] = (None, None)
    if cfg.visibility_masks:
        masks = visibility_masks(
            solid, cfg.target.voxel_size, cfg.target.pc_range, origins, cfg.lidar, cfg.cameras
        )
    return SynthSample(
        seed, scene, occupancy, sweeps, origins, images, cfg.cameras, written, *masks
    )
