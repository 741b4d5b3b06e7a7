"""Generator presets: what `coocc synth --preset` names."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from coocc import grids
from coocc.data.formats import occ3d
from coocc.data.formats import semantickitti as kitti
from coocc.synth.sample import SynthConfig, SynthSample, TargetGrid, make_sample
from coocc.synth.scene import SceneGrid
from coocc.synth.sensors import Lidar, kitti_stereo_rig, nuscenes_mounted_rig, nuscenes_rig
from coocc.synth.sim_sample import SimConfig, make_sim_sample
from coocc.synth.sim_sensors import PhysicalLidar

NUSC_RANGE = (-50.0, -50.0, -5.0, 50.0, 50.0, 3.0)
OCC3D_LIDAR_IN_EGO = (0.8, 0.0, 1.8)
"""Where the synthetic rig's LiDAR sits in its ego frame (nuScenes': about 0.94, 0, 1.84),
with the ground (LiDAR frame z = −1.8) at ego z = 0."""


def nusc_tiny() -> SynthConfig:
    """CPU-friendly nuScenes-like: six cameras at 320×180, 0.25 m scene, SurroundOcc GT
    (0.5 m, 200×200×16), 32-beam LiDAR, 3 sweeps."""
    return SynthConfig(
        scene=SceneGrid(NUSC_RANGE, 0.25, -1.8),
        target=TargetGrid(NUSC_RANGE, 0.5),
        cameras=nuscenes_rig(0.2),
        lidar=Lidar(),
        sweeps=3,
    )


def nusc_full() -> SynthConfig:
    """nusc-tiny's scene at nuScenes' real sizes, for the input-pipeline benchmark: six
    1600×900 cameras, 10 sweeps of the 32-beam LiDAR (~34k returns each), SurroundOcc GT
    (0.5 m, 200×200×16)."""
    return dataclasses.replace(nusc_tiny(), cameras=nuscenes_rig(1.0), sweeps=10)


def occ3d_tiny() -> SynthConfig:
    """nusc-tiny's rig on Occ3D-nuScenes' grid: 0.2 m scene, GT at 0.4 m over Occ3D's ego
    range (200×200×16; drawn in the LiDAR frame, the range shifted by the LiDAR's place in
    the ego frame, so the voxels are the same), camera and LiDAR visibility masks."""
    shift = np.array([*OCC3D_LIDAR_IN_EGO, *OCC3D_LIDAR_IN_EGO])
    lidar_range = tuple(float(v) for v in np.asarray(occ3d.PC_RANGE) - shift)
    return SynthConfig(
        scene=SceneGrid(lidar_range, 0.2, -1.8),  # type: ignore[arg-type]
        target=TargetGrid(lidar_range, occ3d.VOXEL_SIZE),  # type: ignore[arg-type]
        cameras=nuscenes_rig(0.2),
        lidar=Lidar(),
        sweeps=3,
        ignore_interior=True,
        visibility_masks=True,
    )


def kitti_like() -> SynthConfig:
    """KITTI-like: the front stereo pair at 620×188, 0.1 m scene, SemanticKITTI GT (0.2 m,
    256×256×32), 64-beam LiDAR (+2° to −24.8°)."""
    return SynthConfig(
        scene=SceneGrid(kitti.PC_RANGE, 0.1, -1.73),
        target=TargetGrid(kitti.PC_RANGE, 0.2),
        cameras=kitti_stereo_rig(0.5),
        lidar=Lidar(beams=64, elevation_deg=(2.0, -24.8), azimuth_steps=2048, max_range=80.0),
        sweeps=1,
    )


def openocc_tiny() -> SynthConfig:
    """nusc-tiny's rig on nuScenes-Occupancy's grid (OpenOccupancy): a 0.2 m scene and GT
    over ±51.2 m × −5…3 m (512×512×40), written as its [z, y, x, label] files; 32-beam
    LiDAR, 3 sweeps."""
    return SynthConfig(
        scene=SceneGrid(grids.NUSC_OCCUPANCY.pc_range, 0.2, -1.8),
        target=TargetGrid(grids.NUSC_OCCUPANCY.pc_range, grids.NUSC_OCCUPANCY.voxel_size),
        cameras=nuscenes_rig(0.2),
        lidar=Lidar(),
        sweeps=3,
    )


def nusc_sim() -> SimConfig:
    """The test bed (docs/design.md §10): nuScenes' layout, six cameras at 400×225 where
    nuScenes mounts them, a physical 32-beam LiDAR on the roof, 3 sweeps, a 0.25 m world,
    SurroundOcc-style surface GT (0.5 m) scored where the sensors look, and Occ3D-style
    visibility masks."""
    return SimConfig(
        scene=SceneGrid(NUSC_RANGE, 0.25, -1.8),
        target=TargetGrid(NUSC_RANGE, 0.5),
        cameras=nuscenes_mounted_rig(0.25),
        lidar=PhysicalLidar(),
        sweeps=3,
    )


PRESETS: dict[str, Callable[[], SynthConfig | SimConfig]] = {
    "nusc-tiny": nusc_tiny, "nusc-full": nusc_full, "occ3d-tiny": occ3d_tiny,
    "kitti": kitti_like, "nusc-sim": nusc_sim, "openocc-tiny": openocc_tiny,
}  # fmt: skip
LAYOUTS = {
    "nusc-tiny": "surroundocc", "nusc-full": "surroundocc", "occ3d-tiny": "occ3d", "kitti": "kitti",
    "nusc-sim": "surroundocc", "openocc-tiny": "nuscenes-occupancy",
}  # fmt: skip
"""The GT layout each preset writes (all but kitti in the nuScenes layout)."""


def generate(seed: int, cfg: SynthConfig | SimConfig) -> SynthSample:
    """One sample of a preset's config."""
    if isinstance(cfg, SimConfig):
        return make_sim_sample(seed, cfg)
    return make_sample(seed, cfg)


def preset(name: str, **overrides: object) -> SynthConfig | SimConfig:
    if name not in PRESETS:
        raise ValueError(
            f"argument 'preset': unknown preset {name!r}; choose from {sorted(PRESETS)}"
        )
    base: SynthConfig | SimConfig = PRESETS[name]()
    return dataclasses.replace(base, **overrides)  # type: ignore[arg-type]
