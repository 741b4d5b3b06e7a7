"""One nusc-sim sample (docs/design.md §10): the scene, physical LiDAR sweeps with ego
motion, lit camera images with their per-pixel classes (the oracle camera), surface GT
scored where a sensor can look, and Occ3D-style visibility masks."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from coocc.labels import IGNORE
from coocc.ops import raycast, traversed
from coocc.synth.annotations import ObjectBoxes
from coocc.synth.sample import (
    SynthSample,
    TargetGrid,
    downsample_labels,
    mask_interior,
    written_calibration,
)
from coocc.synth.scene import SceneGrid
from coocc.synth.sensors import Camera, CameraImage, Sweep, pixel_rays
from coocc.synth.sim_scene import OBJECTS, SimScene, generate_sim_scene
from coocc.synth.sim_sensors import (
    PhysicalLidar,
    draw_exposure,
    ego_blocked,
    render_physical,
    scan_physical,
)


@dataclass(frozen=True)
class SimConfig:
    """What nusc-sim generates (field names shared with :class:`SynthConfig` where the
    CLI overrides them)."""

    scene: SceneGrid
    target: TargetGrid
    cameras: list[Camera]
    lidar: PhysicalLidar = field(default_factory=PhysicalLidar)
    sweeps: int = 3
    sweep_interval: float = 0.05
    ego_speed: tuple[float, float] = (0.0, 14.0)  # m/s range of the ego's speed
    miscalib_rot_deg: float = 0.0
    miscalib_trans_cm: float = 0.0
    ignore_interior: bool = True  # always: the GT is surfaces (the flag is accepted)
    # Seconds around the key frame whose ideal LiDAR sweeps build the GT's observed region
    # (real GT accumulates a sequence's sweeps): voxels none of them nor the cameras
    # observe are unknown.
    gt_sequence: tuple[float, ...] = (-0.5, 0.0, 0.5)


def under_ground(ground_top: np.ndarray, factor: int, z_layers: int) -> np.ndarray:
    """(X', Y', Z') bool: target voxels below the lowest ground surface in their column.

    ``ground_top`` (X, Y) counts each fine column's solid ground voxels; a target column's
    surface layer is the layer of its lowest fine surface, and every layer under it is
    neither seen nor scored."""
    x, y = ground_top.shape[0] // factor, ground_top.shape[1] // factor
    tops = ground_top[: x * factor, : y * factor].reshape(x, factor, y, factor)
    surface_layer = (tops.min(axis=(1, 3)) - 1) // factor
    below: np.ndarray = np.arange(z_layers)[None, None, :] < surface_layer[..., None]
    return below


def make_sim_sample(seed: int, cfg: SimConfig) -> SynthSample:
    rng = np.random.default_rng(seed)
    scene = generate_sim_scene(seed, cfg.scene)
    factor = round(cfg.target.voxel_size / cfg.scene.voxel_size)
    solid = downsample_labels(scene.labels, factor)
    occupancy = mask_interior(solid)
    occupancy[under_ground(scene.ground_top, factor, solid.shape[2])] = IGNORE
    speed = rng.uniform(*cfg.ego_speed)
    origins = np.zeros((cfg.sweeps, 3), np.float32)
    sweeps = []
    for k in range(cfg.sweeps):
        t = -k * cfg.sweep_interval
        origins[k, 0] = speed * t
        sweeps.append(
            scan_physical(scene, cfg.scene, cfg.lidar, rng, origin=tuple(origins[k]), time=t)
        )
    images = [
        render_physical(scene, cfg.scene, cam, rng, draw_exposure(rng, scene.lighting.dusk))
        for cam in cfg.cameras
    ]
    written = written_calibration(cfg.cameras, rng, cfg.miscalib_rot_deg, cfg.miscalib_trans_cm)
    mask_lidar, mask_camera = observed(solid, cfg.target, sweeps, origins, cfg.cameras)
    path = np.zeros((len(cfg.gt_sequence), 3), np.float32)
    path[:, 0] = speed * np.asarray(cfg.gt_sequence)
    accumulated = ideal_lidar_observed(solid, cfg.target, cfg.lidar, path)
    occupancy[~(accumulated | mask_camera)] = IGNORE
    return SynthSample(
        seed, scene.labels, occupancy, sweeps, origins, images, cfg.cameras, written,
        mask_lidar, mask_camera, object_boxes(scene, sweeps[0], images),
    )  # fmt: skip


def object_boxes(scene: SimScene, key: Sweep, images: list[CameraImage]) -> ObjectBoxes:
    """Every object instance of ``scene`` with its key-frame returns and camera pixels."""
    t = scene.instances
    ids = np.flatnonzero(np.isin(t.label, OBJECTS))
    assert key.instances is not None
    points = np.bincount(key.instances, minlength=len(t))
    pixels = np.zeros(len(t), np.int64)
    for img in images:
        assert img.instances is not None
        pixels += np.bincount(img.instances.reshape(-1), minlength=len(t))
    return ObjectBoxes(
        ids.astype(np.int32), t.label[ids].astype(np.uint8), t.centre[ids].astype(np.float32),
        t.size[ids].astype(np.float32), t.yaw[ids].astype(np.float32),
        points[ids].astype(np.int32), pixels[ids].astype(np.int32),
    )  # fmt: skip


def ideal_lidar_observed(
    solid: np.ndarray, target: TargetGrid, lidar: PhysicalLidar, positions: np.ndarray
) -> np.ndarray:
    """(X', Y', Z') bool: the voxels the LiDAR's beams observe from each of ``positions``
    (M, 3) by ray traversal of ``solid``, every beam that clears the ego's body and meets
    a solid voxel within the maximum range returning (no dropout: the ideal sweeps that
    real GT accumulates); beams into the sky observe nothing, as in the real sweeps."""
    volume = (solid > 0).astype(np.uint8)
    axes = lidar.directions()
    clear = ~np.any([ego_blocked(axes, box) for box in lidar.ego_boxes], axis=0)
    axes = axes[clear].astype(np.float32)
    out = np.zeros(volume.shape, bool)
    for position in positions:
        o = np.broadcast_to(position.astype(np.float32), axes.shape).copy()
        vs, rng, far = target.voxel_size, target.pc_range, lidar.max_range
        returns = raycast(volume, o, axes, voxel_size=vs, pc_range=rng, max_distance=far).hit
        out |= traversed(
            volume, o[returns], axes[returns], voxel_size=vs, pc_range=rng, max_distance=far
        )
    return out


def observed(
    solid: np.ndarray,
    target: TargetGrid,
    sweeps: list[Sweep],
    origins: np.ndarray,
    cameras: list[Camera],
) -> tuple[np.ndarray, np.ndarray]:
    """Occ3D's visibility masks by ray traversal over the (X', Y', Z') ``solid`` GT:
    ``mask_lidar`` the voxels the rays from each sweep's origin to its points pass through
    up to their first solid voxel (the endpoint's included); ``mask_camera`` the same for
    the ray through every pixel centre of every camera."""
    vs, rng = target.voxel_size, target.pc_range
    volume = (solid > 0).astype(np.uint8)
    lidar = np.zeros(volume.shape, bool)
    for sweep, origin in zip(sweeps, origins, strict=True):
        d = sweep.points[:, :3] - origin
        reach = float(np.linalg.norm(d, axis=1).max(initial=0.0)) + target.voxel_size
        o = np.broadcast_to(origin.astype(np.float32), d.shape).copy()
        keep = np.linalg.norm(d, axis=1) > 1e-3
        lidar |= traversed(volume, o[keep], np.ascontiguousarray(d[keep], np.float32),
                           voxel_size=vs, pc_range=rng, max_distance=reach)  # fmt: skip
    camera = np.zeros(volume.shape, bool)
    for cam in cameras:
        rays = pixel_rays(cam)
        camera |= traversed(
            volume, np.ascontiguousarray(rays.origins.reshape(-1, 3)),
            np.ascontiguousarray(rays.directions.reshape(-1, 3)), voxel_size=vs, pc_range=rng,
        )  # fmt: skip
    return lidar, camera
